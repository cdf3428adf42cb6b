"""Running mean/variance normaliser as pure functions over a `RunningStats` pytree.

Works for local observations (..., N, O) with per-(agent, dim) stats of shape (N, O) and for the
global state (..., S) with stats of shape (S,). Everything is float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class RunningStats(NamedTuple):
    """mean (*shape), var (*shape) population variance, count () float32 samples seen."""

    mean: Array
    var: Array
    count: Array


def init_stats(shape: Sequence[int]) -> RunningStats:
    """Empty stats: mean 0, var 1, count 0 (so `normalize` is the identity until updated)."""
    shape = tuple(shape)
    return RunningStats(
        mean=jnp.zeros(shape, jnp.float32),
        var=jnp.ones(shape, jnp.float32),
        count=jnp.zeros((), jnp.float32),
    )


def update_stats(
    stats: RunningStats, batch: Array, axes: int | Sequence[int] | None = None
) -> RunningStats:
    """Merges a batch into the stats (Chan et al.'s parallel update of mean and M2).

    Args:
      stats: current stats with mean/var of shape X.
      batch: (..., *X) samples.
      axes: the batch axes to reduce over; None = the leading batch.ndim - len(X) axes. The
        remaining axes must have shape X.

    Returns:
      Stats equal (up to float32 rounding) to the mean / population variance of all samples seen.
    """
    batch = jnp.asarray(batch, jnp.float32)
    if axes is None:
        axes = tuple(range(batch.ndim - stats.mean.ndim))
    elif isinstance(axes, int):
        axes = (axes,)
    axes = tuple(a % batch.ndim for a in axes)
    kept = tuple(d for i, d in enumerate(batch.shape) if i not in axes)
    if kept != stats.mean.shape:
        raise ValueError(
            f"batch {batch.shape} reduced over axes {axes} gives {kept}, stats are "
            f"{stats.mean.shape}"
        )
    if axes != tuple(range(len(axes))):
        batch = jnp.moveaxis(batch, axes, tuple(range(len(axes))))
    red = tuple(range(len(axes)))
    n_b = jnp.float32(math.prod(batch.shape[i] for i in red))
    b_mean = jnp.mean(batch, axis=red)
    b_var = jnp.mean(jnp.square(batch - b_mean), axis=red)  # two-pass within the batch
    total = stats.count + n_b
    delta = b_mean - stats.mean
    frac = n_b / total
    mean = stats.mean + delta * frac
    m2 = stats.var * stats.count + b_var * n_b + jnp.square(delta) * stats.count * frac
    return RunningStats(mean=mean, var=m2 / total, count=total)


def normalize(stats: RunningStats, x: Array, clip: float | None = 10.0, eps: float = 1e-8) -> Array:
    """(x - mean) / sqrt(var + eps), clipped to [-clip, clip] (None = no clip); x (..., *X)."""
    y = (x - stats.mean) / jnp.sqrt(stats.var + eps)
    if clip is not None:
        y = jnp.clip(y, -clip, clip)
    return y


def std(stats: RunningStats, floor: float = 1e-6) -> Array:
    """The statistics' standard deviation sqrt(var) + `floor` (floored for constant inputs)."""
    return jnp.sqrt(stats.var) + floor
