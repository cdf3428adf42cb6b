"""The learned functions' regression epochs (f_s and f_r of MB credit, or Q-Shapley's Q; Alg. 1
lines 5-7) with each optimizer step as two Pallas kernels instead of XLA's ~80
(benchmarks/kernel_profile.py, H100):

  1. `_grad_kernel`, grid (nets, nb): forward and backward of net i's squared error on row
     block j, partial gradients (1, nb, ...) per parameter leaf and the partial sum of squares;
  2. fused_fit's `make_tiled_adam`: the partials' sum and optax.adam (no clipping, as the
     trainer's `model_tx`) on tiles of each leaf, so the 128 x 128 layers' reduction spreads
     over many programs.

The nets share one input, the normalised (s, a), and one optimizer; net k regresses its own
targets (B, T_k) in its output's units: the loss is sum_k mean over rows and T_k of
(net_k(x) - y_k)^2, `credit_modes._model_loss` (`_q_loss`) written on normalised targets. The
targets are zero-padded to the padded output width: the padded output columns are exactly 0
(zero weights), so their error is 0 and no mask is needed.

Shapes: B batch, D input dim (S + N*A); the kernels see (1, B, D_p) and (1, B, T_p) each.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import chex
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from mbca_jax import fused_fit as ff

Array = jax.Array


def _grad_kernel(
    n_layers: tuple[int, ...], out_dims: tuple[int, ...], rows: int, mb_size: int,
    activation: str, *refs: Any,
) -> None:  # fmt: skip
    """Program (i, j): net i's partial gradients and sum of squared errors on rows
    [off + j*rows, off + (j+1)*rows)."""
    n_nets = len(n_layers)
    off_ref, x_ref, y_refs = refs[0], refs[1], refs[2 : 2 + n_nets]
    rest, starts = refs[2 + n_nets :], [0]
    for n in n_layers:
        starts.append(starts[-1] + 2 * n)
    leaves = [rest[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
    outs = rest[starts[-1] :]
    parts = [outs[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
    sse_refs = outs[starts[-1] :]
    i, j = pl.program_id(0), pl.program_id(1)
    rows_at = pl.ds(off_ref[0] + j * rows, rows)

    def net(k: int) -> None:
        w_refs, b_refs = leaves[k][: n_layers[k]], leaves[k][n_layers[k] :]
        dw_refs, db_refs = parts[k][: n_layers[k]], parts[k][n_layers[k] :]
        ws = [w[0] for w in w_refs]
        hs = ff.forward(x_ref[0, rows_at, :], ws, b_refs, 0, activation)
        err = hs[-1] - y_refs[k][0, rows_at, :]  # (R, T_p); 0 in the padded columns
        sse_refs[k][0, j] = jnp.sum(err * err)
        d = err * (2.0 / (mb_size * out_dims[k]))
        ff.backprop(d, hs, ws, dw_refs, db_refs, 0, j, activation)

    for k in range(n_nets):
        pl.when(i == k)(functools.partial(net, k))


def make_step(
    widths: tuple[tuple[int, ...], ...],
    out_dims: tuple[int, ...],
    mb_size: int,
    *,
    lr: float,
    activation: str = "relu",
    rows: int = 64,
    tile_rows: int = 8,
    num_warps: int = 4,
    interpret: bool = False,
):
    """One Adam step of every net as two `pallas_call`s.

    Args:
      widths: per net its padded layer widths (D_p, H_1, ..., T_p); every net's D_p the same.
      out_dims: per net its unpadded output width T_k (the loss' mean).
      mb_size: minibatch rows, a multiple of `rows`.
      lr: Adam's learning rate; activation: the nets' hidden activation.
      rows, tile_rows, num_warps: the gradient kernel's row block, the update's tile rows,
        Triton warps per program (GPU); interpret: Pallas' interpret mode (CPU).

    Returns:
      step(off, data, carry, bc) -> carry, `data` = the epoch's shuffled (inputs, *targets),
      `carry` = (leaves, mu, nu, acc): every net's `mlp_leaves` in turn, (1, ...) each, and the
      (nets, 1) running sums of squared errors.
    """
    if mb_size % rows:
        raise ValueError(f"minibatch of {mb_size} rows is not a multiple of the row block {rows}")
    if len({w[0] for w in widths}) != 1:
        raise ValueError(f"the nets must share their input width, got {widths}")
    n_blocks, f32 = mb_size // rows, jnp.float32
    shapes = [s for w in widths for s in ff.mlp_leaf_shapes(w)]
    n_layers = tuple(len(w) - 1 for w in widths)
    grads = pl.pallas_call(
        functools.partial(_grad_kernel, n_layers, tuple(out_dims), rows, mb_size, activation),
        out_shape=[jax.ShapeDtypeStruct((1, n_blocks, *s), f32) for s in shapes]
        + [jax.ShapeDtypeStruct((1, n_blocks), f32)] * len(widths),
        grid=(len(widths), n_blocks),
        name="model_grads",
        **ff.call_params(num_warps, interpret),
    )
    update = ff.make_tiled_adam(
        shapes, n_blocks, len(widths), lr=lr, tile_rows=tile_rows, num_warps=num_warps,
        interpret=interpret,
    )  # fmt: skip

    def step(off, data, carry, bc):
        leaves, mu, nu, acc = carry
        return update(grads(off, *data, *leaves), leaves, mu, nu, acc, bc)

    return step


def regression_epochs(
    key: Array,
    inputs: Array,
    targets: Mapping[str, Array],
    params: Mapping[str, Any],
    opt_state: Any,
    *,
    num_epochs: int,
    num_minibatches: int,
    lr: float,
    activation: str = "relu",
    rows: int = 64,
    tile_rows: int = 8,
    num_warps: int = 4,
    interpret: bool | None = None,
) -> tuple[tuple[dict[str, Any], Any], dict[str, Array]]:
    """`ppo.minibatch_epochs` of sum_k mean((net_k(inputs) - targets[k])^2) with optax.adam,
    each step two Pallas kernels (see the module docstring).

    Args:
      key: PRNG key, split into one permutation per epoch as `ppo.minibatch_epochs` does.
      inputs: (B, D) what every net sees.
      targets: name -> (B, T) net `name`'s regression targets, in its output's units.
      params: name -> the net's flax variables (an `MLP`'s), the keys of `targets`.
      opt_state: optax.adam's state of `params`.
      rows, tile_rows, num_warps: `make_step`'s; the row block taken is gcd(rows, minibatch).
      interpret: None = interpret mode unless the default backend is a GPU.

    Returns:
      ((params, opt_state), {name: its mean squared error averaged over all steps}).
    """
    batch, in_dim = inputs.shape
    names = list(params)
    if set(names) != set(targets):
        raise ValueError(f"targets {sorted(targets)} do not name the nets {sorted(names)}")
    chex.assert_tree_shape_prefix(list(targets.values()), (batch,))
    mb_size, rows = ff.minibatch_rows(batch, num_minibatches, rows)
    net_leaves = [[x[None] for x in ff.mlp_leaves(params[n])] for n in names]
    widths = tuple(ff.mlp_widths(in_dim, leaves) for leaves in net_leaves)
    out_dims = tuple(targets[n].shape[-1] for n in names)
    step = make_step(
        widths, out_dims, mb_size, lr=lr, activation=activation, rows=rows,
        tile_rows=tile_rows, num_warps=num_warps, interpret=ff.default_interpret(interpret),
    )  # fmt: skip
    packed = (
        ff.pad_to(inputs, (batch, widths[0][0]))[None],
        *(ff.pad_to(targets[n], (batch, w[-1]))[None] for n, w in zip(names, widths, strict=True)),
    )
    adam = ff.adam_state(opt_state)
    flat = lambda tree: ff.pad_leaves([x[None] for n in names for x in ff.mlp_leaves(tree[n])])
    flat_leaves = [x for leaves in net_leaves for x in leaves]
    acc = jnp.zeros((len(names), 1), jnp.float32)
    carry = (ff.pad_leaves(flat_leaves), flat(adam.mu), flat(adam.nu), acc)
    new, mu, nu, sse = ff.epochs(
        key, packed, (), step, carry, adam.count,
        num_epochs=num_epochs, num_minibatches=num_minibatches,
    )  # fmt: skip

    def unpad(xs):
        xs, out, at = ff.unpad_leaves(xs, flat_leaves), {}, 0
        for n, leaves in zip(names, net_leaves, strict=True):
            out[n] = ff.mlp_from_leaves([x[0] for x in xs[at : at + len(leaves)]])
            at += len(leaves)
        return out

    n_steps = num_epochs * num_minibatches
    new_adam = adam._replace(count=adam.count + n_steps, mu=unpad(mu), nu=unpad(nu))
    losses = {n: sse[k, 0] / (mb_size * out_dims[k] * n_steps) for k, n in enumerate(names)}
    return (unpad(new), ff.replace_adam(opt_state, new_adam)), losses
