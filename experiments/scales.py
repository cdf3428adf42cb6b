"""The sizes of `run_figure.py --scale` (gpu, proxy, cpu): one place for the scripts that run
figures and the ones that read their results (no JAX import, so a reader stays light)."""

from __future__ import annotations

SCALES = {
    "gpu": dict(
        num_seeds=5,
        total_steps=10_000_000,
        num_envs=4096,
        rollout_length=16,
        iterations_per_chunk=10,
        model_minibatch_size=2048,
    ),
    "proxy": dict(
        num_seeds=2,
        total_steps=500_000,
        num_envs=256,
        rollout_length=16,
        iterations_per_chunk=10,
        model_minibatch_size=512,
    ),
    "cpu": dict(
        num_seeds=3,
        total_steps=200_000,
        num_envs=16,
        rollout_length=64,
        iterations_per_chunk=5,
        model_minibatch_size=64,
    ),
}

# A robot's own sizes at a scale, over the scale's: Ant's paper-scale batch is a quarter of the
# envs per seed (1024 x 16, so 640 policy iterations in 10,485,760 steps instead of 160; with
# 4096 envs MAPPO ends at 2444, with 1024 at 3415: experiments/RESULTS.md, "Paper scale on 4
# solver iterations").
ROBOT_SCALES = {"gpu": {"ant": dict(num_envs=1024, total_steps=10_485_760)}}


def scale_sizes(scale: str, env: str) -> dict:
    """`run_figure.py --scale`'s sizes for robot `env`."""
    return {**SCALES[scale], **ROBOT_SCALES.get(scale, {}).get(env, {})}
