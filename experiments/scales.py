"""The sizes of `run_figure.py --scale` (gpu, proxy, cpu): one place for the scripts that run
figures and the ones that read their results (no JAX import, so a reader stays light)."""

from __future__ import annotations

SCALES = {
    "gpu": dict(
        seeds=5,
        total_steps=10_000_000,
        num_envs=4096,
        rollout_length=16,
        iterations_per_chunk=10,
        model_minibatch_size=2048,
    ),
    "proxy": dict(
        seeds=2,
        total_steps=500_000,
        num_envs=256,
        rollout_length=16,
        iterations_per_chunk=10,
        model_minibatch_size=512,
    ),
    "cpu": dict(
        seeds=3,
        total_steps=200_000,
        num_envs=16,
        rollout_length=64,
        iterations_per_chunk=5,
        model_minibatch_size=64,
    ),
}
