"""What the fused optimizer steps share (kernels.actor_step, kernels.critic_step): each minibatch step
of a fit as three Pallas kernels instead of XLA's dozens (benchmarks/README.md, "Kernels per phase").

  1. a gradient kernel, grid (N, nb), of the fit's own (forward, loss, backward of net i on row
     block j): partial gradients (N, nb, ...) per parameter leaf and partial statistics (N, nb);
  2. `_reduce_kernel`, grid (N, leaves + 1): program (i, k) sums leaf k's partials of net i and
     its squared norm; program (i, leaves) the statistics' running sums;
  3. `_adam_kernel`, grid (N, leaves): optax's `clip_by_global_norm` (the norm over all nets'
     leaves) and `adam` on leaf k of net i.

N nets are stacked on a leading axis (the actors; the critic is N = 1). Every width is
zero-padded to a power of two >= 16 for the GPU (Triton) lowering: padded weights get zero
gradients and stay zero. On a CPU the kernels run in Pallas' interpret mode (slow, for tests).
Leaves are ordered [kernel_0 .. kernel_{L-1}, bias_0 .. bias_{L-1}, extra leaves].
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

Array = jax.Array

B1, B2, EPS = 0.9, 0.999, 1e-8  # Adam's constants, every optimizer's (algorithm.make_setup)


def padded(d: int) -> int:
    """The width a dimension of `d` is padded to: the next power of two, at least 16."""
    return max(16, 1 << max(0, int(d) - 1).bit_length())


def pad_to(x: Array, shape: Sequence[int]) -> Array:
    return jnp.pad(x, [(0, t - s) for s, t in zip(x.shape, shape, strict=True)])


def mlp_widths(in_dim: int, leaves: Sequence[Array]) -> tuple[int, ...]:
    """Padded layer widths (D_0, D_1, .., D_L) of an MLP whose `mlp_leaves` (stacked or not)
    are `leaves` and whose input has `in_dim` features."""
    kernels = leaves[: len(leaves) // 2]
    return (padded(in_dim), *(padded(w.shape[-1]) for w in kernels))


def mlp_leaf_shapes(widths: Sequence[int]) -> list[tuple[int, ...]]:
    """The padded shapes of an MLP's `mlp_leaves` (kernels, then biases) of layer `widths`."""
    kernels = [(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)]
    return kernels + [(b,) for b in widths[1:]]


def minibatch_rows(batch: int, num_minibatches: int, rows: int) -> tuple[int, int]:
    """(rows per minibatch, the row block that divides it: gcd(rows, minibatch)); ValueError
    when the batch does not split into `num_minibatches`."""
    if batch % num_minibatches:
        raise ValueError(f"batch {batch} is not divisible by num_minibatches={num_minibatches}")
    mb_size = batch // num_minibatches
    return mb_size, math.gcd(rows, mb_size)


def default_interpret(interpret: bool | None) -> bool:
    """`interpret`, or for None: interpret mode unless JAX's default backend is a GPU."""
    return jax.default_backend() != "gpu" if interpret is None else interpret


def call_params(num_warps: int, interpret: bool) -> dict[str, Any]:
    """`pallas_call` keywords: interpret mode, or Triton's warps on a GPU."""
    if interpret:
        return {"interpret": True}
    return {"compiler_params": plgpu.CompilerParams(num_warps=num_warps, num_stages=1)}


def _dot(a: Array, b: Array, trans_a: bool = False, trans_b: bool = False) -> Array:
    return plgpu.dot(a, b, trans_a=trans_a, trans_b=trans_b)


# -- in-kernel pieces of the gradient kernels ------------------------------------------------------
def forward(x: Array, ws: Sequence[Array], b_refs: Sequence[Any], i: Array) -> list[Array]:
    """Layer inputs of a tanh MLP on rows x (R, D_0): [x, h_1, .., h_{L-1}, pre-activation of
    the output layer]."""
    hs = [x]
    for layer, (w, b) in enumerate(zip(ws, b_refs, strict=True)):
        pre = _dot(hs[-1], w) + b[i][None, :]
        hs.append(pre if layer == len(ws) - 1 else jnp.tanh(pre))
    return hs


def backprop(
    d: Array, hs: Sequence[Array], ws: Sequence[Array], dw_refs: Sequence[Any],
    db_refs: Sequence[Any], i: Array, j: Array,
) -> None:  # fmt: skip
    """Writes the partial gradients of net i on row block j: `d` (R, D_L) is d loss / d output
    pre-activation, `hs` the inputs of each layer (`forward`'s, its last entry unused)."""
    for layer in reversed(range(len(ws))):
        h = hs[layer]
        dw_refs[layer][i, j] = _dot(h, d, trans_a=True)
        db_refs[layer][i, j] = jnp.sum(d, axis=0)
        if layer:
            d = _dot(d, ws[layer], trans_b=True) * (1.0 - h * h)


# -- the reduction and the update ---------------------------------------------------------------
def _sum_blocks(part: Any, i: Array, n_blocks: int) -> Array:
    """sum_j part[i, j]: chunks of up to 8 row blocks loaded at once (a power of two)."""
    chunk = math.gcd(n_blocks, 8)
    body = lambda c, s: s + jnp.sum(part[i, pl.ds(c * chunk, chunk)], axis=0)
    first = jnp.sum(part[i, pl.ds(0, chunk)], axis=0)
    return jax.lax.fori_loop(1, n_blocks // chunk, body, first)


def _reduce_kernel(n_leaves: int, n_blocks: int, n_stats: int, track: bool, *refs: Any) -> None:
    """Program (i, k < n_leaves): net i's gradient leaf k and its squared norm; program
    (i, n_leaves): the statistics' running sums (and the tracked vector's, where there is one)."""
    parts, stat_parts = refs[:n_leaves], refs[n_leaves : n_leaves + n_stats]
    rest = list(refs[n_leaves + n_stats :])
    tracked = rest.pop(0) if track else None
    acc_in = rest.pop(0)
    track_in = rest.pop(0) if track else None
    grad_refs, (sq_ref, acc_ref, *track_out) = rest[:n_leaves], rest[n_leaves:]
    i, k = pl.program_id(0), pl.program_id(1)
    for leaf in range(n_leaves):

        @pl.when(k == leaf)
        def _(leaf=leaf):
            g = _sum_blocks(parts[leaf], i, n_blocks)
            grad_refs[leaf][i] = g
            sq_ref[i, leaf] = jnp.sum(g * g)

    @pl.when(k == n_leaves)
    def _():
        for s, part in enumerate(stat_parts):
            acc_ref[s, i] = acc_in[s, i] + _sum_blocks(part, i, n_blocks)
        if track:
            track_out[0][i] = track_in[i] + tracked[i]


def _adam_kernel(n_leaves: int, n_nets: int, lr: float, max_norm: float, *refs: Any) -> None:
    """Program (i, k): clipping by the global norm over every net's leaves, then Adam on leaf k
    of net i."""
    bc_ref, sq_ref = refs[:2]
    grads, params, mus, nus = (refs[2 + n * n_leaves : 2 + (n + 1) * n_leaves] for n in range(4))
    outs = refs[2 + 4 * n_leaves :]
    new_p, new_mu, new_nu = (outs[n * n_leaves : (n + 1) * n_leaves] for n in range(3))
    i, k = pl.program_id(0), pl.program_id(1)
    sq = jnp.float32(0.0)
    for net in range(n_nets):
        for leaf in range(n_leaves):
            sq = sq + sq_ref[net, leaf]
    keep = jnp.sqrt(sq) < max_norm
    g_norm = jnp.sqrt(jnp.where(keep, 1.0, sq))
    bc1, bc2 = bc_ref[0], bc_ref[1]  # 1 - b^count

    def update(leaf: int) -> None:
        g = grads[leaf][i]
        g = jnp.where(keep, g, (g / g_norm) * max_norm)
        mu = (1.0 - B1) * g + B1 * mus[leaf][i]
        nu = (1.0 - B2) * (g * g) + B2 * nus[leaf][i]
        new_p[leaf][i] = params[leaf][i] - lr * ((mu / bc1) / (jnp.sqrt(nu / bc2) + EPS))
        new_mu[leaf][i] = mu
        new_nu[leaf][i] = nu

    for leaf in range(n_leaves):
        pl.when(k == leaf)(functools.partial(update, leaf))


def make_update(
    n_nets: int,
    leaf_shapes: Sequence[tuple[int, ...]],
    n_blocks: int,
    n_stats: int,
    track_width: int = 0,
    *,
    lr: float,
    max_grad_norm: float,
    num_warps: int = 4,
    interpret: bool = False,
) -> Callable:
    """Kernels 2 and 3 of a step: update(parts, tracked, leaves, mu, nu, acc, bc) -> (leaves,
    mu, nu, acc), with `parts` the gradient kernel's outputs (leaf partials, then `n_stats`
    statistics' partials (N, nb)), `tracked` an (N, track_width) vector whose running sum `acc`
    keeps too (None for width 0), `leaves`, `mu`, `nu` (N, *leaf_shape) each, `acc` = (running
    sums of the statistics (n_stats, N), of `tracked` (N, track_width) or None), `bc` (2,) =
    1 - (b1, b2)^count after the step."""
    f32, n_leaves, track = jnp.float32, len(leaf_shapes), track_width > 0
    leaves_out = [jax.ShapeDtypeStruct((n_nets, *s), f32) for s in leaf_shapes]
    params = call_params(num_warps, interpret)
    acc_at = n_leaves + n_stats + int(track)  # acc's index among reduce's inputs
    reduce = pl.pallas_call(
        functools.partial(_reduce_kernel, n_leaves, n_blocks, n_stats, track),
        out_shape=[
            *leaves_out,
            jax.ShapeDtypeStruct((n_nets, n_leaves), f32),
            jax.ShapeDtypeStruct((n_stats, n_nets), f32),
            *([jax.ShapeDtypeStruct((n_nets, track_width), f32)] if track else []),
        ],
        grid=(n_nets, n_leaves + 1),
        input_output_aliases={
            acc_at: n_leaves + 1,
            **({acc_at + 1: n_leaves + 2} if track else {}),
        },
        name="fit_reduce",
        **params,
    )
    adam = pl.pallas_call(
        functools.partial(_adam_kernel, n_leaves, n_nets, lr, max_grad_norm),
        out_shape=leaves_out * 3,
        grid=(n_nets, n_leaves),
        input_output_aliases={2 + n_leaves + k: k for k in range(3 * n_leaves)},
        name="fit_adam",
        **params,
    )

    def update(parts, tracked, leaves, mu, nu, acc, bc):
        acc_stats, acc_track = acc
        extra = (tracked, acc_stats, acc_track) if track else (acc_stats,)
        out = reduce(*parts, *extra)
        g, sq, acc_stats = out[:n_leaves], out[n_leaves], out[n_leaves + 1]
        new = adam(bc, sq, *g, *leaves, *mu, *nu)
        acc = (acc_stats, out[n_leaves + 2] if track else None)
        k = n_leaves
        return tuple(new[:k]), tuple(new[k : 2 * k]), tuple(new[2 * k :]), acc

    return update


# -- the epochs --------------------------------------------------------------------------------
def epochs(
    key: Array,
    packed: Sequence[Array],
    fixed: Sequence[Array],
    step: Callable,
    carry: Any,
    count: Array,
    *,
    num_epochs: int,
    num_minibatches: int,
) -> Any:
    """`ppo.minibatch_epochs`' loop for a fused step: one permutation of the batch per epoch
    from `jax.random.split(key, num_epochs)` (the same minibatches as there), applied to the
    row axis 1 of every array of `packed` (N, B, ...); then `step(off, shuffled + fixed, carry,
    bc)` for each minibatch, `off` (1,) its first row, `bc` Adam's bias corrections for step
    count + 1, + 2, ...; returns the last carry."""
    batch = packed[0].shape[1]
    mb_size = batch // num_minibatches
    n_steps = num_epochs * num_minibatches
    counts = count + 1 + jnp.arange(n_steps, dtype=count.dtype)
    bc = jnp.stack([1.0 - B1**counts, 1.0 - B2**counts], axis=-1).astype(jnp.float32)
    bc = bc.reshape(num_epochs, num_minibatches, 2)
    offs = (jnp.arange(num_minibatches, dtype=jnp.int32) * mb_size)[:, None]

    def epoch(carry, xs):
        epoch_key, bc_e = xs
        perm = jax.random.permutation(epoch_key, batch)
        shuffled = (*(jnp.take(x, perm, axis=1) for x in packed), *fixed)
        minibatch = lambda c, xs_m: (step(xs_m[0], shuffled, c, xs_m[1]), None)
        return jax.lax.scan(minibatch, carry, (offs, bc_e))[0], None

    return jax.lax.scan(epoch, carry, (jax.random.split(key, num_epochs), bc))[0]


# -- parameters and optimizer state --------------------------------------------------------------
def mlp_leaves(net: Any) -> list[Array]:
    """[kernel_0 .. kernel_{L-1}, bias_0 .. bias_{L-1}] of an `MLP`'s variables."""
    p = net["params"]
    n_hidden = sum(1 for k in p if k.startswith("hidden_"))
    layers = [p[f"hidden_{k}"] for k in range(n_hidden)] + [p["out"]]
    return [lay["kernel"] for lay in layers] + [lay["bias"] for lay in layers]


def mlp_from_leaves(leaves: Sequence[Array]) -> dict[str, Any]:
    """The inverse of `mlp_leaves`."""
    n_layers = len(leaves) // 2
    names = [f"hidden_{k}" for k in range(n_layers - 1)] + ["out"]
    return {
        "params": {
            name: {"kernel": leaves[k], "bias": leaves[n_layers + k]}
            for k, name in enumerate(names)
        }
    }


def pad_leaves(leaves: Sequence[Array]) -> tuple[Array, ...]:
    """Every axis but the leading (net) one padded to `padded`."""
    return tuple(pad_to(x, (x.shape[0], *(padded(d) for d in x.shape[1:]))) for x in leaves)


def unpad_leaves(leaves: Sequence[Array], like: Sequence[Array]) -> list[Array]:
    return [x[tuple(slice(0, d) for d in ref.shape)] for x, ref in zip(leaves, like, strict=True)]


def adam_state(opt_state: Any) -> optax.ScaleByAdamState:
    """The one `ScaleByAdamState` in an optax state (the chain's)."""
    is_adam = lambda s: isinstance(s, optax.ScaleByAdamState)
    (adam,) = [s for s in jax.tree.leaves(opt_state, is_leaf=is_adam) if is_adam(s)]
    return adam


def replace_adam(opt_state: Any, adam: optax.ScaleByAdamState) -> Any:
    is_adam = lambda s: isinstance(s, optax.ScaleByAdamState)
    return jax.tree.map(lambda s: adam if is_adam(s) else s, opt_state, is_leaf=is_adam)
