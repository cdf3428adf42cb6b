"""The critic's regression epochs with each optimizer step as three Pallas kernels (Alg. 1 lines
17-18): `_grad_kernel` (grid (1, nb): forward and backward of 0.5 (V(s) - y)^2 on row block j)
and kernels.fit's reduction and Adam kernels.

The arithmetic is that of `algorithm._critic_loss` + `optax.chain(clip_by_global_norm, adam)`
over the same minibatches (`kernels.fit.epochs`): the caller passes the critic's inputs (the
normalised states, where `obs_norm`) and targets (the λ-returns, in the critic's units where
`value_norm`: (G - mean) / std, the same loss as (V std + mean) / std - G / std).

Shapes: B batch, S state dim; the kernels see (1, B, S_p) and (1, B).
"""

from __future__ import annotations

import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from mbca_jax.kernels import fit as ff

Array = jax.Array


def _grad_kernel(n_layers: int, rows: int, mb_size: int, *refs: Any) -> None:
    """Partial gradients on rows [off + j*rows, off + (j+1)*rows); column 0 of the (padded)
    output layer is V."""
    off_ref, s_ref, y_ref, col_ref = refs[:4]
    w_refs, b_refs = refs[4 : 4 + n_layers], refs[4 + n_layers : 4 + 2 * n_layers]
    outs = refs[4 + 2 * n_layers :]
    dw_refs, db_refs, sse_ref = outs[:n_layers], outs[n_layers : 2 * n_layers], outs[-1]
    i, j = pl.program_id(0), pl.program_id(1)
    rows_at = pl.ds(off_ref[0] + j * rows, rows)
    ws = [w[i] for w in w_refs]
    hs = ff.forward(s_ref[i, rows_at, :], ws, b_refs, i)
    err = col_ref[i][None, :] * (hs[-1] - y_ref[i, rows_at][:, None])  # (R, D_p), column 0
    sse_ref[i, j] = jnp.sum(err * err)
    ff.backprop(err / mb_size, hs, ws, dw_refs, db_refs, i, j)


def make_step(
    widths: tuple[int, ...],
    mb_size: int,
    *,
    lr: float,
    max_grad_norm: float,
    rows: int = 64,
    num_warps: int = 4,
    interpret: bool = False,
):
    """One regression step of the critic (padded layer widths (S_p, H_1, ..., 16)) as three
    `pallas_call`s: step(off, data, carry, bc) -> carry, `data` = the epoch's shuffled
    (inputs, targets) and the output column mask, `carry` = (leaves, mu, nu, acc) as in
    `fused_fit.make_update` (one statistic: the sum of squared errors)."""
    if mb_size % rows:
        raise ValueError(f"minibatch of {mb_size} rows is not a multiple of the row block {rows}")
    n_layers, n_blocks = len(widths) - 1, mb_size // rows
    shapes = ff.mlp_leaf_shapes(widths)
    f32 = jnp.float32
    grads = pl.pallas_call(
        functools.partial(_grad_kernel, n_layers, rows, mb_size),
        out_shape=[jax.ShapeDtypeStruct((1, n_blocks, *s), f32) for s in shapes]
        + [jax.ShapeDtypeStruct((1, n_blocks), f32)],
        grid=(1, n_blocks),
        name="critic_grads",
        **ff.call_params(num_warps, interpret),
    )
    update = ff.make_update(
        1, shapes, n_blocks, 1, lr=lr, max_grad_norm=max_grad_norm, num_warps=num_warps,
        interpret=interpret,
    )  # fmt: skip

    def step(off, data, carry, bc):
        leaves, mu, nu, acc = carry
        return update(grads(off, *data, *leaves), None, leaves, mu, nu, acc, bc)

    return step


def critic_epochs(
    key: Array,
    inputs: Array,
    targets: Array,
    critic: Any,
    opt_state: Any,
    *,
    num_epochs: int,
    num_minibatches: int,
    lr: float,
    max_grad_norm: float,
    rows: int = 64,
    num_warps: int = 4,
    interpret: bool | None = None,
) -> tuple[tuple[Any, Any], dict[str, Array]]:
    """`ppo.minibatch_epochs` of 0.5 mean (critic(inputs) - targets)^2 with
    `optax.chain(clip_by_global_norm, adam)`, each step three Pallas kernels.

    Args:
      key: PRNG key, split into one permutation per epoch as `ppo.minibatch_epochs` does.
      inputs: (B, S) what the critic sees; targets: (B,) in its output's units.
      critic, opt_state: its flax variables and optimizer state (the chain's).
      rows, num_warps: the row block taken is gcd(rows, minibatch); Triton warps (GPU).
      interpret: None = interpret mode unless the default backend is a GPU.

    Returns:
      ((critic, opt_state), {"critic_loss": the loss averaged over all steps}).
    """
    batch, state_dim = inputs.shape
    chex.assert_shape(targets, (batch,))
    mb_size, rows = ff.minibatch_rows(batch, num_minibatches, rows)
    stack = lambda tree: [x[None] for x in ff.mlp_leaves(tree)]  # one net: N = 1
    leaves = stack(critic)
    widths = ff.mlp_widths(state_dim, leaves)
    step = make_step(
        widths, mb_size, lr=lr, max_grad_norm=max_grad_norm, rows=rows, num_warps=num_warps,
        interpret=ff.default_interpret(interpret),
    )  # fmt: skip
    packed = (ff.pad_to(inputs, (batch, widths[0]))[None], targets[None])
    col = jnp.zeros((1, widths[-1]), jnp.float32).at[0, 0].set(1.0)
    adam = ff.adam_state(opt_state)
    acc = (jnp.zeros((1, 1), jnp.float32), None)
    carry = (
        ff.pad_leaves(leaves),
        ff.pad_leaves(stack(adam.mu)),
        ff.pad_leaves(stack(adam.nu)),
        acc,
    )
    new, mu, nu, (sse, _) = ff.epochs(
        key, packed, (col,), step, carry, adam.count,
        num_epochs=num_epochs, num_minibatches=num_minibatches,
    )  # fmt: skip
    unpad = lambda xs: ff.mlp_from_leaves([x[0] for x in ff.unpad_leaves(xs, leaves)])
    n_steps = num_epochs * num_minibatches
    new_adam = adam._replace(count=adam.count + n_steps, mu=unpad(mu), nu=unpad(nu))
    info = {"critic_loss": 0.5 * sse[0, 0] / (mb_size * n_steps)}
    return (unpad(new), ff.replace_adam(opt_state, new_adam)), info
