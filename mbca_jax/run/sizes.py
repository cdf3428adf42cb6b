"""Sizes that cannot run, refused before anything is compiled or allocated, and advice on
sizes that run slowly.

Two checks, both one-line `ConfigError`s like every other bad value:

* `check_int32` (`config.check_int32`, with the config's own checks): JAX indexes arrays with
  int32, so a seed batch (seeds x envs x steps), an
  array of one iteration's data or one credit pass's hidden layer of more than 2^31 - 1
  elements cannot be built;
* `check_memory`: a lower bound of what one chunk must hold at once (every env's physics
  state twice, the iteration's transitions, the credit pass's two widest hidden layers),
  against the memory of the device JAX runs on (the host's, on a CPU). A run refused here
  cannot run; one admitted may still run out (XLA needs more than the lower bound).

`advice` gives the hints a run prints at its start: settings that run but are likely slow,
learn slowly, or may exhaust the accelerator's memory.
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np

from mbca_jax.config import (
    INT32_MAX,
    ConfigError,
    TrainConfig,
    check_int32,
    largest_divisor_at_most,
)

__all__ = ["INT32_MAX", "check_int32", "env_state_bytes", "min_chunk_bytes", "memory_limit",
           "check_memory", "credit_layer_gb", "advice"]  # fmt: skip

_F32 = 4


def env_state_bytes(env: Any) -> int:
    """Bytes of one env's state (its MJX data and observations), traced, not computed."""
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(shapes))


def min_chunk_bytes(cfg: TrainConfig, env: Any) -> int:
    """A lower bound of the bytes one chunk holds at once, for every seed: each env's state
    twice (the scan's carry and its next), one iteration's transitions (`rollout.Batch`:
    observations raw and normalised, states before and after, actions sampled and mean, and the
    per-step scalars) and two of the credit pass's widest hidden layers."""
    n, o, a, s = env.n_agents, env.obs_dim, env.act_dim, env.state_dim
    per_transition = (2 * n * o + 2 * s + 2 * n * a + n + 7) * _F32
    envs = 2 * cfg.num_envs * env_state_bytes(env)
    batch = cfg.steps_per_iteration * per_transition
    layer = cfg.credit_pass_states * cfg.coalition_values_per_state(n) * cfg.credit_width * _F32
    return cfg.num_seeds * (envs + batch + 2 * layer)


def memory_limit(device: Any = None) -> tuple[int | None, str]:
    """(bytes, what they are) of the device JAX runs on: the accelerator allocator's limit,
    or on a CPU the host's physical memory; None where neither can be read."""
    device = device or jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        return (int(limit) if limit else None), f"{device.device_kind}'s memory for JAX"
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "this host's memory"
    except (ValueError, OSError, AttributeError):
        return None, "this host's memory"


def check_memory(cfg: TrainConfig, env: Any, num_devices: int = 1, device: Any = None) -> None:
    """ConfigError where one chunk needs more than the device has (`min_chunk_bytes`, shared
    over `num_devices`)."""
    need = min_chunk_bytes(cfg, env) / num_devices
    limit, what = memory_limit(device)
    if limit is not None and need > limit:
        raise ConfigError(
            "--num-envs",
            f"one chunk needs at least {need / 1e9:,.1f} GB per device ({cfg.num_seeds} seeds x "
            f"{cfg.num_envs:,} envs x {cfg.rollout_length} steps), more than {what} "
            f"({limit / 1e9:,.1f} GB): use fewer envs, steps or seeds"
            + (", or --credit-chunk" if cfg.coalition_values_per_state(env.n_agents) else ""),
        )


# advice(): flag credit passes above this many GB per hidden layer, suggest a chunk below TARGET
CREDIT_LAYER_GB_ADVICE = 16.0
CREDIT_LAYER_GB_TARGET = 4.0


def credit_layer_gb(cfg: TrainConfig, n_agents: int) -> float:
    """GB of one hidden layer's activations in one credit pass: every seed's states of a pass
    (`credit_chunk`, or the whole batch) x coalitions per state x the widest hidden layer of
    f_s, f_r (or Q), float32. The compiled program holds about two such layers
    (benchmarks/README.md, "Cost growth")."""
    states = cfg.credit_pass_states * cfg.num_seeds
    return states * cfg.coalition_values_per_state(n_agents) * cfg.credit_width * 4 / 1e9


def advice(cfg: TrainConfig, n_agents: int | None = None, backend: str | None = None) -> list[str]:
    """Hints about settings that run but are likely slow, learn slowly, or may run out of
    accelerator memory (printed at the start of a run; `n_agents` enables the memory one,
    `backend`, JAX's default backend, the one on Pallas kernels without a GPU)."""
    notes = []
    if cfg.fit_kernels == "pallas" and backend not in (None, "gpu"):
        notes.append(
            f"--fit-kernels pallas on {backend}: without a GPU its kernels run in Pallas' "
            "interpret mode, many times slower than --fit-kernels xla (for tests; a run "
            "resumes with XLA's steps by --resume OUT --fit-kernels xla)"
        )
    gb = 0.0 if n_agents is None else credit_layer_gb(cfg, n_agents)
    if gb > CREDIT_LAYER_GB_ADVICE:
        states = cfg.credit_pass_states
        per_state = gb / states
        chunk = largest_divisor_at_most(
            cfg.steps_per_iteration, max(1, int(CREDIT_LAYER_GB_TARGET / per_state))
        )
        notes.append(
            f"one credit pass values {cfg.coalition_values_per_state(n_agents):,} "
            f"coalitions for each of {states * cfg.num_seeds:,} states at once (~{gb:.0f} GB "
            "per hidden layer, about twice that in all), which may exhaust the accelerator's "
            f"memory; --credit-chunk {chunk} evaluates {chunk:,} states per seed at a time "
            f"(~{per_state * chunk:.1f} GB per layer)"
        )
    steps = cfg.model_minibatches * cfg.model_epochs
    if cfg.credit_base.fits_model and cfg.model_minibatches > 256:
        good = max(64, cfg.steps_per_iteration // 8)
        notes.append(
            f"the model fit makes {steps:,} sequential optimizer steps per iteration "
            f"({cfg.model_minibatches:,} minibatches of {cfg.model_minibatch_size} x "
            f"{cfg.model_epochs} epochs); at this batch --model-minibatch-size {good} "
            "is much faster (benchmarks/README.md)"
        )
    ppo_mb = cfg.ppo_minibatch_size
    good = largest_divisor_at_most(
        cfg.steps_per_iteration, max(32, cfg.steps_per_iteration // 2048)
    )
    if ppo_mb > 512 and good > cfg.ppo_minibatches:
        notes.append(
            f"PPO takes {cfg.ppo_epochs * cfg.ppo_minibatches} gradient steps per iteration "
            f"on minibatches of {ppo_mb:,} transitions; more minibatches "
            f"(--num-minibatches {good}) likely learn much faster per env step "
            '(experiments/RESULTS.md, "PPO minibatch count")'
        )
    return notes
