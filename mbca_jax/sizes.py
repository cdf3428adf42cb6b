"""Sizes that cannot run, refused before anything is compiled or allocated.

Two checks, both one-line `ConfigError`s like every other bad value:

* `check_int32`: JAX indexes arrays with int32, so a seed batch (seeds x envs x steps), an
  array of one iteration's data or one credit pass's hidden layer of more than 2^31 - 1
  elements cannot be built;
* `check_memory`: a lower bound of what one chunk must hold at once (every env's physics
  state twice, the iteration's transitions, the credit pass's two widest hidden layers),
  against the memory of the device JAX runs on (the host's, on a CPU). A run refused here
  cannot run; one admitted may still run out (XLA needs more than the lower bound).
"""

from __future__ import annotations

import math
import os
from typing import Any

import jax
import numpy as np

from mbca_jax.config import ConfigError, TrainConfig

__all__ = ["INT32_MAX", "check_int32", "env_state_bytes", "min_chunk_bytes", "memory_limit",
           "check_memory"]  # fmt: skip

INT32_MAX = 2**31 - 1
_F32 = 4


def check_int32(cfg: TrainConfig, n_agents: int, obs_dim: int) -> None:
    """ConfigError where an array of one chunk would have more than 2^31 - 1 elements: the
    seeds' transitions of one iteration (their local observations the largest), or one credit
    pass's hidden layer (states x coalitions per state x width)."""
    batch = cfg.seeds * cfg.steps_per_iteration
    if batch * max(1, n_agents * obs_dim) > INT32_MAX:
        raise ConfigError(
            "--num-envs" if cfg.num_envs >= cfg.rollout_length else "--rollout-length",
            f"seeds x num_envs x rollout_length = {batch:,} transitions of {n_agents} x "
            f"{obs_dim} observations exceed 2^31 - 1 elements per array (JAX's int32 "
            "indexing): use fewer envs, steps or seeds",
        )
    layer = cfg.seeds * cfg.credit_pass_states * cfg.coalition_values_per_state(n_agents)
    if layer * cfg.credit_width > INT32_MAX:
        raise ConfigError(
            "--credit-chunk",
            f"one credit pass values {layer:,} coalitions at once ({cfg.credit_width} units wide), "
            "more than 2^31 - 1 elements per hidden layer: give --credit-chunk a smaller "
            "divisor of num_envs x rollout_length (or fewer --samples)",
        )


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
    return cfg.seeds * (envs + batch + 2 * layer)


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
            f"one chunk needs at least {need / 1e9:,.1f} GB per device ({cfg.seeds} seeds x "
            f"{cfg.num_envs:,} envs x {cfg.rollout_length} steps), more than {what} "
            f"({limit / 1e9:,.1f} GB): use fewer envs, steps or seeds"
            + (", or --credit-chunk" if cfg.coalition_values_per_state(env.n_agents) else ""),
        )
