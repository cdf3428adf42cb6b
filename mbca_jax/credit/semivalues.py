"""Semivalue credit assignment kernels (paper Eq. (semivalue)).

For agents N = {0..n-1}, coalition values v and a size distribution p (p_c >= 0, sum p_c = 1):

    psi_i = sum_{c=0}^{n-1} p_c * mean_{C subset N\\{i}, |C| = c} [v(C u {i}) - v(C)].

Coalitions are boolean masks (..., n) (True = agent in the coalition); in ``values``
arrays they are indexed by bitmask (bit j of the index set <=> agent j in C).

API (n and num_samples are Python ints, static under ``jax.jit``; p is a name or a vector):

* ``weights(name_or_p, n, *, size=None) -> (n,)``: "shapley", "banzhaf", "loo", "size"
  or a validated custom p.
* ``exact(values (..., 2**n), p) -> (..., n)``: exact semivalues, one matmul with a static
  (2**n, n) weight matrix (p enters linearly, so p may be traced).
* ``all_coalitions(n) -> (2**n, n)`` and ``sample_coalitions(key, n, p, M) -> (n, M, n)``
  (row i: coalitions of the other agents, size ~ p, uniform given the size).
* ``monte_carlo(value_fn, key, n, p, M) -> (..., n)``; ``value_fn: (K, n) -> (K, ...)``.
  The SAME sampled coalitions are shared by every entry of the batch axes ``...`` of one call
  (cheap, and correct per entry, but the estimates' errors are correlated across the batch).
* ``monte_carlo_per_state(value_fn, key, n, p, M, batch_size) -> (B, ..., n)``;
  ``value_fn: (K, B, n) -> (K, B, ...)``: every state b gets its own coalitions, as in the
  paper (sampled per timestep).
* ``exact_from_fn(value_fn, n, p)``: (K=2**n, n) masks -> exact semivalues (..., n).
* ``credit_per_state(value_fn, key, n, p, num_samples, batch_size) -> (B, ..., n)``: the
  trainer's entry point, same value_fn as ``monte_carlo_per_state``; ``num_samples=0`` means
  exact (value_fn then gets the 2**n coalitions broadcast to (2**n, B, n)).

In every estimator ALL K coalitions go through ONE ``value_fn`` call. For the samplers
K = 2*n*M and the masks are ordered ``masks.reshape(2, n, M, ...)``: [0, i, m] = C_im u {i},
[1, i, m] = C_im (C_im never contains i).

Exact vs. sampled. Sampling costs 2*n*M coalition values per state, enumeration 2**n, and
enumeration gives every agent's EXACT semivalue (no variance). HalfCheetah (n=6): exact = 64
values vs 12*M (M=5: 60); Ant (n=8): 256 vs 16*M (M=5: 80). The cost is linear in K
(benchmarks/semivalue_kernels.py; its measurements: benchmarks/README.md, "Semivalue
kernels"), so for n=6 exact costs about as much as M=5 sampling, for n=8 as M=16, and beyond
n ~ 12 enumeration is unaffordable. ``exact`` itself is small next to the value computation
(a (B, 2**n) @ (2**n, n) matmul, run at HIGHEST precision so marginal differences are not lost
to TF32 on GPU); sampling adds the pairwise ranking of n keys.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from mbca_jax.errors import ConfigError

Array = jax.Array
PLike = str | ArrayLike | Sequence[float]
ValueFn = Callable[[Array], Array]

NAMES = ("shapley", "banzhaf", "loo", "size")

__all__ = [
    "NAMES",
    "all_coalitions",
    "credit_per_state",
    "exact",
    "exact_from_fn",
    "monte_carlo",
    "monte_carlo_per_state",
    "sample_coalitions",
    "weights",
]


def _is_traced(x: object) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_n(n: int) -> None:
    if not isinstance(n, int | np.integer) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")


def weights(name: PLike, n: int, *, size: int | None = None) -> Array:
    """Size distribution p_c, c = 0..n-1, float32 (n,).

    ``name`` is one of "shapley" (1/n), "banzhaf" (C(n-1, c) / 2**(n-1)), "loo" (all mass at
    c = n-1), "size" (all mass at c = ``size``), or a custom p (length n, non-negative,
    finite, summing to 1 within 1e-6). A traced custom p is passed through (shape-checked only).
    """
    _check_n(n)
    if isinstance(name, str):
        if size is not None and name != "size":
            raise ValueError(f"size= is only used with 'size', got name {name!r}")
        if name == "shapley":
            p = np.full(n, 1.0 / n)
        elif name == "banzhaf":
            p = np.array([math.comb(n - 1, c) for c in range(n)], np.float64) / 2.0 ** (n - 1)
        elif name == "loo":
            p = np.zeros(n)
            p[n - 1] = 1.0
        elif name == "size":
            if size is None or not isinstance(size, int | np.integer) or not 0 <= size <= n - 1:
                raise ValueError(
                    f"'size' needs an integer size in 0..{n - 1} (= 0..n-1), got {size!r}"
                )
            p = np.zeros(n)
            p[size] = 1.0
        else:
            raise ValueError(f"unknown semivalue {name!r}; allowed: {NAMES} or a p vector")
        return jnp.asarray(p, jnp.float32)
    if size is not None:
        raise ValueError("size= is only used with name 'size', not with a custom p vector")
    if _is_traced(name):
        chex.assert_shape(name, (n,))
        return jnp.asarray(name, jnp.float32)
    p = np.asarray(name, np.float64)
    if p.shape != (n,):
        raise ValueError(f"custom p must have shape ({n},) (p_c for c = 0..n-1), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"custom p must be finite, got {p}")
    if np.any(p < 0):
        raise ValueError(f"custom p must be non-negative, got {p}")
    if abs(p.sum() - 1.0) > 1e-6:
        raise ValueError(f"custom p must sum to 1 (within 1e-6), sums to {float(p.sum()):.6g}")
    return jnp.asarray(p, jnp.float32)


def _p_vector(p: PLike, n: int) -> Array:
    """Name or vector -> validated float32 (n,) (traced vectors are only shape-checked)."""
    return weights(p, n)


def all_coalitions(n: int) -> Array:
    """All 2**n coalitions as bool (2**n, n) in bitmask order: [k, j] = bit j of k."""
    _check_n(n)
    return jnp.asarray(_all_coalitions_np(n))


@functools.cache
def _all_coalitions_np(n: int) -> np.ndarray:
    k = np.arange(2**n, dtype=np.int64)
    return ((k[:, None] >> np.arange(n)) & 1).astype(bool)


@functools.cache
def _exact_tables(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Static tables for W[mask, i] = sign * p[c] / C(n-1, c).

    c = |mask| - 1 if i in mask ("with i" side, sign +1) else |mask| (sign -1).
    Returns (c index int32 (2**n, n), sign float32 (2**n, n), 1 / C(n-1, c) float64 (n,)).
    """
    members = _all_coalitions_np(n)
    popcount = members.sum(axis=1, keepdims=True)
    cidx = np.where(members, popcount - 1, popcount).astype(np.int32)
    sign = np.where(members, 1.0, -1.0).astype(np.float32)
    inv_binom = np.array([1.0 / math.comb(n - 1, c) for c in range(n)], np.float64)
    return cidx, sign, inv_binom


def _weight_matrix(n: int, p: PLike, dtype: jnp.dtype) -> Array:
    """(2**n, n) matrix W with psi = values @ W. Linear in p (a static gather of p / binom)."""
    cidx, sign, inv_binom = _exact_tables(n)
    pv = _p_vector(p, n)
    if _is_traced(pv):
        scaled = pv.astype(dtype) * jnp.asarray(inv_binom, dtype)
        return jnp.asarray(sign, dtype) * scaled[cidx]
    w = sign.astype(np.float64) * (np.asarray(pv, np.float64) * inv_binom)[cidx]
    return jnp.asarray(w, dtype)


def _n_from_num_coalitions(num: int) -> int:
    if num < 2 or num & (num - 1):
        raise ValueError(
            f"values.shape[-1] must be 2**n (n >= 1) coalition values in bitmask order, got {num}"
        )
    return num.bit_length() - 1


def exact(values: ArrayLike, p: PLike) -> Array:
    """Exact semivalues of all agents: values (..., 2**n) -> psi (..., n).

    ``values[..., k]`` is v(C) for the coalition with bitmask k. ``p`` is a name or (n,) vector
    (may be traced). One matmul with a (2**n, n) weight matrix, HIGHEST precision.
    """
    values = jnp.asarray(values)
    if values.ndim < 1:
        raise ValueError("values must have shape (..., 2**n)")
    n = _n_from_num_coalitions(values.shape[-1])
    dtype = values.dtype if jnp.issubdtype(values.dtype, jnp.floating) else jnp.float32
    w = _weight_matrix(n, p, dtype)
    psi = jnp.matmul(values.astype(dtype), w, precision=jax.lax.Precision.HIGHEST)
    chex.assert_shape(psi, (*values.shape[:-1], n))
    return psi


def _sample_without(key: Array, n: int, p: PLike, batch_shape: tuple[int, ...]) -> Array:
    """Coalitions of the others: bool (n, *batch_shape, n); row i never contains agent i.

    Size c ~ Categorical(p); members = the c lowest-ranked of the other n-1 agents under
    random uint32 keys (ties broken by index), i.e. a uniform c-subset.
    """
    pv = _p_vector(p, n)
    k_size, k_perm = jax.random.split(key)
    sizes = jax.random.categorical(k_size, jnp.log(pv), shape=(n, *batch_shape))
    bits = jax.random.bits(k_perm, (n, *batch_shape, n), jnp.uint32)
    ones = (1,) * len(batch_shape)
    other = ~jnp.eye(n, dtype=bool)  # [i, j]: j != i
    idx = jnp.arange(n)
    bj, bk = bits[..., :, None], bits[..., None, :]
    before = (bk < bj) | ((bk == bj) & (idx[None, :] < idx[:, None]))  # [.., j, k]: k before j
    before &= other.reshape(n, *ones, 1, n)
    rank = before.sum(axis=-1)  # rank of j among the other agents: a permutation of 0..n-2
    members = (rank < sizes[..., None]) & other.reshape(n, *ones, n)
    return members


def sample_coalitions(key: Array, n: int, p: PLike, num_samples: int) -> Array:
    """Sampled coalitions bool (n, num_samples, n): [i, m] is a coalition of N \\ {i}."""
    _check_n(n)
    out = _sample_without(key, n, p, (num_samples,))
    chex.assert_shape(out, (n, num_samples, n))
    return out


def _with_and_without(without: Array, n: int) -> Array:
    """(n, ..., n) coalitions without i -> (2, n, ..., n): [0] = C u {i}, [1] = C."""
    eye = jnp.eye(n, dtype=bool).reshape(n, *(1,) * (without.ndim - 2), n)
    return jnp.stack([without | eye, without])


def monte_carlo(value_fn: ValueFn, key: Array, n: int, p: PLike, num_samples: int) -> Array:
    """Sampled semivalues (..., n), coalitions shared across the batch axes ``...``.

    ``value_fn``: bool masks (K, n), K = 2*n*num_samples -> values (K, ...); called once.
    Unbiased: the mean over sampled C ~ p of v(C u {i}) - v(C).
    """
    _check_n(n)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    without = sample_coalitions(key, n, p, num_samples)
    masks = _with_and_without(without, n).reshape(2 * n * num_samples, n)
    vals = value_fn(masks)
    chex.assert_axis_dimension(vals, 0, 2 * n * num_samples)
    vals = vals.reshape(2, n, num_samples, *vals.shape[1:])
    psi = (vals[0] - vals[1]).mean(axis=1)  # (n, ...)
    return jnp.moveaxis(psi, 0, -1)


def monte_carlo_per_state(
    value_fn: ValueFn, key: Array, n: int, p: PLike, num_samples: int, batch_size: int
) -> Array:
    """Sampled semivalues (B, ..., n) with independent coalitions for every state b.

    ``value_fn``: bool masks (K, B, n), K = 2*n*num_samples -> values (K, B, ...); called once.
    """
    _check_n(n)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    k = 2 * n * num_samples
    without = _sample_without(key, n, p, (num_samples, batch_size))  # (n, M, B, n)
    masks = _with_and_without(without, n).reshape(k, batch_size, n)
    vals = value_fn(masks)
    chex.assert_tree_shape_prefix(vals, (k, batch_size))
    vals = vals.reshape(2, n, num_samples, *vals.shape[1:])
    psi = (vals[0] - vals[1]).mean(axis=1)  # (n, B, ...)
    return jnp.moveaxis(psi, 0, -1)


def exact_from_fn(value_fn: ValueFn, n: int, p: PLike) -> Array:
    """Exact semivalues (..., n); ``value_fn``: all_coalitions(n) (2**n, n) -> (2**n, ...)."""
    vals = value_fn(all_coalitions(n))
    chex.assert_axis_dimension(vals, 0, 2**n)
    return exact(jnp.moveaxis(vals, 0, -1), p)


def credit_per_state(
    value_fn: ValueFn, key: Array, n: int, p: PLike, num_samples: int, batch_size: int
) -> Array:
    """Per-agent credit (B, ..., n); ``value_fn``: masks (K, B, n) -> (K, B, ...), one call.

    ``num_samples >= 1``: ``monte_carlo_per_state`` (K = 2*n*num_samples).
    ``num_samples == 0``: exact, K = 2**n (the masks are ``all_coalitions`` broadcast over B;
    ``key`` is unused).
    """
    if num_samples == 0:
        _check_n(n)
        masks = jnp.broadcast_to(all_coalitions(n)[:, None, :], (2**n, batch_size, n))
        vals = value_fn(masks)
        chex.assert_tree_shape_prefix(vals, (2**n, batch_size))
        return exact(jnp.moveaxis(vals, 0, -1), p)
    return monte_carlo_per_state(value_fn, key, n, p, num_samples, batch_size)


# -- the --semivalue flag -------------------------------------------------------------------
_SEMIVALUE_RE = re.compile(r"^(shapley|banzhaf|loo|size-(\d+))$")
_NUMBER = r"\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?\s*"
_P_VECTOR_RE = re.compile(rf"^{_NUMBER}(,{_NUMBER})*$")  # a user's own p: "0.5,0,0,0,0,0.5"


def parse_semivalue(semivalue: str) -> tuple[str, Any]:
    """A `--semivalue` value, parsed once: ("shapley" | "banzhaf" | "loo", None), ("size", K)
    or ("p", [p_0, ..., p_(n-1)]) for a user's own size distribution. ConfigError if none."""
    m = _SEMIVALUE_RE.match(semivalue)
    if m is not None:
        return ("size", int(m.group(2))) if m.group(2) is not None else (semivalue, None)
    if _P_VECTOR_RE.match(semivalue):
        return "p", [float(x) for x in semivalue.split(",")]
    raise ConfigError(
        "--semivalue",
        f"unknown semivalue {semivalue!r}; allowed: shapley, banzhaf, loo, size-K, "
        "or p_0,...,p_(n-1) (comma-separated coalition-size weights summing to 1)",
    )


def semivalue_p(semivalue: str, n: int):
    """The size distribution p (n,) of a semivalue flag value."""
    kind, arg = parse_semivalue(semivalue)
    if kind == "p":
        return weights(arg, n)
    if kind == "size":
        return weights("size", n, size=arg)
    return weights(kind, n)
