"""Data-parallel training over several devices (and hosts) with `jax.sharding`.

The seed-batched TrainState is laid out on a 2-D device mesh ("seeds", "envs"):

    every leaf             (S, ...)      split over "seeds"
    ts.env, full_episode   (S, E, ...)   split over "seeds" and "envs"

S % seed_shards == 0 and E % env_shards == 0 with seed_shards * env_shards = devices; seeds
are split first (independent seeds never talk to each other), the envs of one seed next. The
same jitted chunk is then compiled with these shardings (GSPMD): XLA runs each device's envs
locally and inserts the all-reduces of the gradients, minibatch gathers and statistics that
the single-device program implies, so D devices compute the same numbers as one device at the
same global batch (up to float summation order).

Several hosts: call `initialize_distributed()` (or pass `--distributed` to the CLI) in every
process first; the mesh then spans every process's devices.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mbca_jax.config import ConfigError, TrainConfig

__all__ = [
    "split_devices",
    "plan",
    "make_mesh",
    "state_shardings",
    "shard_trainer",
    "initialize_distributed",
]

AXES = ("seeds", "envs")


def split_devices(seeds: int, num_envs: int, num_devices: int) -> tuple[int, int]:
    """(seed_shards, env_shards): seeds split as far as they go, then each seed's envs.
    ConfigError('--devices') when the envs do not divide."""
    if num_devices < 1:
        raise ConfigError("--devices", f"must be >= 1, got {num_devices}")
    seed_shards = math.gcd(seeds, num_devices)
    env_shards = num_devices // seed_shards
    if num_envs % env_shards:
        raise ConfigError(
            "--devices",
            f"{num_devices} devices split {seeds} seed(s) {seed_shards} ways and need "
            f"--num-envs divisible by {env_shards}, got {num_envs}",
        )
    return seed_shards, env_shards


def plan(cfg: TrainConfig, num_devices: int) -> tuple[int, int]:
    """`split_devices` for `cfg`, also checking that `num_devices` devices are visible and that
    `cfg` may be split over them (`--fit-kernels pallas` and `--physics-impl warp` run on one
    device)."""
    if cfg.fit_kernels == "pallas" and num_devices > 1:
        raise ConfigError(
            "--fit-kernels",
            "pallas runs on one device: GSPMD does not partition its kernels (custom calls), "
            "so each device would run every seed's fits; use --devices 1 or --fit-kernels xla",
        )
    if cfg.resolved().physics_impl == "warp" and num_devices > 1:
        raise ConfigError(
            "--physics-impl",
            "warp runs on one device: its step is an XLA FFI call that GSPMD does not "
            "partition, and its contacts are one list for the whole batch, with no seed or env "
            "axis to shard; use --devices 1 or --physics-impl jax",
        )
    available = jax.device_count()
    if num_devices > available:
        raise ConfigError(
            "--devices", f"{num_devices} requested but only {available} device(s) are visible"
        )
    return split_devices(cfg.num_seeds, cfg.num_envs, num_devices)


def make_mesh(cfg: TrainConfig, num_devices: int | None = None) -> Mesh:
    """A ("seeds", "envs") mesh over the first `num_devices` devices (default: all)."""
    num_devices = num_devices or jax.device_count()
    shape = plan(cfg, num_devices)
    devices = np.asarray(jax.devices()[:num_devices]).reshape(shape)
    return Mesh(devices, AXES)


def state_shardings(mesh: Mesh, ts: Any) -> Any:
    """NamedShardings for a seed-batched TrainState (or its abstract shapes)."""
    by_seed = NamedSharding(mesh, P("seeds"))
    by_env = NamedSharding(mesh, P("seeds", "envs"))
    sh = jax.tree.map(lambda _: by_seed, ts)
    env_sh = jax.tree.map(lambda x: by_env if x.ndim >= 2 else by_seed, ts.env)
    return sh.replace(env=env_sh, full_episode=by_env)


def shard_trainer(trainer: Any, mesh: Mesh) -> Any:
    """The Trainer with `chunk` and `init_seeds` compiled for `mesh` (same numbers)."""
    key = jax.random.PRNGKey(0)
    abstract = jax.eval_shape(trainer.init_seeds, key)
    ts_sh = state_shardings(mesh, abstract)
    _, m_abstract = jax.eval_shape(trainer.chunk_fn, abstract)
    # Metrics are small: replicated, so every host can read them.
    m_sh = jax.tree.map(lambda _: NamedSharding(mesh, P()), m_abstract)
    chunk = jax.jit(trainer.chunk_fn, in_shardings=(ts_sh,), out_shardings=(ts_sh, m_sh))
    init_seeds = jax.jit(trainer.init_seeds_fn, out_shardings=ts_sh)
    return trainer._replace(chunk=chunk, init_seeds=init_seeds)


def initialize_distributed(**kwargs: Any) -> None:
    """`jax.distributed.initialize` (cluster settings auto-detected, e.g. SLURM, or passed as
    coordinator_address=, num_processes=, process_id=); call it before anything else in JAX."""
    jax.distributed.initialize(**kwargs)
