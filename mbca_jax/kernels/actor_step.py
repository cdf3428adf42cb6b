"""The actors' PPO epochs with each optimizer step as three Pallas kernels (Alg. 1 lines 14-16).

XLA runs one PPO step of the stacked actors (forward, backward of the clipped surrogate, global
norm clipping, Adam) as dozens of small kernels (benchmarks/README.md, "Kernels per phase"); here
it is `_grad_kernel` (grid (N, nb): agent i's forward and backward on row block j) and
kernels.fit's reduction and Adam kernels.

The arithmetic is that of `algorithm._actor_loss` + `optax.chain(clip_by_global_norm, adam)`:
the same minibatches (`kernels.fit.epochs`), the same loss (Eq. 2's clipped surrogate summed over
agents, averaged over the minibatch, minus the entropy bonus), the same update.

Shapes: B batch, N agents, O local obs dim, A action dim; the kernels see padded agent-major
arrays (N, B, O_p), (N, B, A_p), (N, B).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from mbca_jax.kernels import fit as ff
from mbca_jax.learn import networks as nets

Array = jax.Array

_LOG_2PI = math.log(2.0 * math.pi)
N_STATS = 3  # the surrogate, the k3 KL estimate, the clipped count: sums over rows


def _grad_kernel(
    n_layers: int, rows: int, mb_size: int, clip_eps: float, entropy_coef: float,
    learn_std: bool, *refs: Any,
) -> None:  # fmt: skip
    """Partial gradients of agent i = program_id(0) on rows [off + j*rows, off + (j+1)*rows)
    (each of the mb_size / rows blocks takes its share of the entropy bonus' gradient)."""
    off_ref, obs_ref, act_ref, lpo_ref, adv_ref, mask_ref = refs[:6]
    w_refs, b_refs = refs[6 : 6 + n_layers], refs[6 + n_layers : 6 + 2 * n_layers]
    log_std_ref = refs[6 + 2 * n_layers]
    outs = refs[7 + 2 * n_layers :]
    dw_refs, db_refs = outs[:n_layers], outs[n_layers : 2 * n_layers]
    dls_ref, surr_ref, kl_ref, clip_ref = outs[2 * n_layers :]
    i, j = pl.program_id(0), pl.program_id(1)
    rows_at = pl.ds(off_ref[0] + j * rows, rows)

    ws = [w[i] for w in w_refs]
    hs = ff.forward(obs_ref[i, rows_at, :], ws, b_refs, i)
    mean = jnp.tanh(hs[-1])  # (R, A_p)
    log_std, mask = log_std_ref[i], mask_ref[i]  # (A_p,)
    inv_std = jnp.exp(-log_std)
    z = (act_ref[i, rows_at, :] - mean) * inv_std[None, :]
    lp = jnp.sum(mask[None, :] * (-0.5 * z * z - log_std[None, :] - 0.5 * _LOG_2PI), axis=1)
    log_ratio = lp - lpo_ref[i, rows_at]
    ratio = jnp.exp(log_ratio)
    adv = adv_ref[i, rows_at]
    surr1, surr2 = ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv
    # d min(surr1, surr2) / d ratio (a tie inside the clip range counts both halves: adv)
    d_lp = -jnp.where(surr1 <= surr2, adv, 0.0) * ratio / mb_size  # d loss / d log pi, (R,)
    surr_ref[i, j] = jnp.sum(jnp.minimum(surr1, surr2))
    kl_ref[i, j] = jnp.sum((ratio - 1.0) - log_ratio)
    clip_ref[i, j] = jnp.sum(jnp.where(jnp.abs(ratio - 1.0) > clip_eps, 1.0, 0.0))
    if learn_std:
        d_ls = jnp.sum(d_lp[:, None] * (z * z - 1.0), axis=0) * mask
        dls_ref[i, j] = d_ls - (entropy_coef * rows / mb_size) * mask
    else:
        dls_ref[i, j] = jnp.zeros_like(log_std)
    d = d_lp[:, None] * z * inv_std[None, :] * mask[None, :] * (1.0 - mean * mean)
    ff.backprop(d, hs, ws, dw_refs, db_refs, i, j)


def make_step(
    n_agents: int,
    widths: tuple[int, ...],
    mb_size: int,
    *,
    clip_eps: float,
    entropy_coef: float,
    lr: float,
    max_grad_norm: float,
    learn_std: bool = True,
    rows: int = 64,
    num_warps: int = 4,
    interpret: bool = False,
):
    """One PPO optimizer step of N stacked actors as three `pallas_call`s.

    Args:
      n_agents: N.
      widths: padded layer widths (O_p, H_1, ..., A_p).
      mb_size: minibatch rows; a multiple of `rows`.
      clip_eps, entropy_coef, lr, max_grad_norm: the config's PPO and Adam settings.
      learn_std: False with `fixed_std` (log_std gets no gradient).
      rows: row block of the gradient kernel.
      num_warps: Triton warps per program (GPU).
      interpret: run the kernels in Pallas' interpret mode (CPU).

    Returns:
      step(off, data, carry, bc) -> carry, `data` = the epoch's shuffled (obs, act, logp, adv)
      and the (N, A_p) action mask, `carry` = (leaves, mu, nu, acc) (`kernels.fit.make_update`;
      the tracked vector is log_std, for the entropy).
    """
    if mb_size % rows:
        raise ValueError(f"minibatch of {mb_size} rows is not a multiple of the row block {rows}")
    n_layers, n_blocks = len(widths) - 1, mb_size // rows
    shapes = [*ff.mlp_leaf_shapes(widths), (widths[-1],)]  # the net's leaves, log_std
    f32 = jnp.float32
    grads = pl.pallas_call(
        functools.partial(_grad_kernel, n_layers, rows, mb_size, clip_eps, entropy_coef, learn_std),
        out_shape=[jax.ShapeDtypeStruct((n_agents, n_blocks, *s), f32) for s in shapes]
        + [jax.ShapeDtypeStruct((n_agents, n_blocks), f32)] * N_STATS,
        grid=(n_agents, n_blocks),
        name="actor_ppo_grads",
        **ff.call_params(num_warps, interpret),
    )
    update = ff.make_update(
        n_agents, shapes, n_blocks, N_STATS, widths[-1], lr=lr, max_grad_norm=max_grad_norm,
        num_warps=num_warps, interpret=interpret,
    )  # fmt: skip

    def step(off, data, carry, bc):
        leaves, mu, nu, acc = carry
        parts = grads(off, *data, *leaves)
        return update(parts, leaves[-1], leaves, mu, nu, acc, bc)

    return step


def actor_epochs(
    key: Array,
    data: dict[str, Array],
    actor: nets.ActorParams,
    opt_state: Any,
    act_mask: Array,
    *,
    num_epochs: int,
    num_minibatches: int,
    clip_eps: float,
    entropy_coef: float,
    lr: float,
    max_grad_norm: float,
    fixed_std: bool = False,
    rows: int = 64,
    num_warps: int = 4,
    interpret: bool | None = None,
) -> tuple[tuple[nets.ActorParams, Any], dict[str, Array]]:
    """`ppo.minibatch_epochs` of `algorithm._actor_loss` with `optax.chain(clip_by_global_norm,
    adam)`, each step three Pallas kernels (see the module docstring).

    Args:
      key: PRNG key, split into one permutation per epoch as `ppo.minibatch_epochs` does.
      data: obs (B, N, O), action (B, N, A), logp (B, N), adv (B, N).
      actor, opt_state: the actors and their optimizer state (the chain's).
      act_mask: (N, A) 1 where an action slot drives a joint.
      rows, num_warps: `make_step`'s; the row block taken is gcd(rows, minibatch).
      interpret: None = interpret mode unless the default backend is a GPU.

    Returns:
      ((actor, opt_state), info) with info's actor_loss, approx_kl, clip_fraction, entropy
      averaged over all steps, as `update_actors` reports them.
    """
    batch, n_agents, obs_dim = data["obs"].shape
    act_dim = data["action"].shape[-1]
    chex.assert_shape(data["action"], (batch, n_agents, act_dim))
    chex.assert_shape([data["logp"], data["adv"]], (batch, n_agents))
    chex.assert_shape([act_mask, actor.log_std], (n_agents, act_dim))
    mb_size, rows = ff.minibatch_rows(batch, num_minibatches, rows)
    leaves = [*ff.mlp_leaves(actor.net), actor.log_std]
    widths = ff.mlp_widths(obs_dim, leaves[:-1])
    step = make_step(
        n_agents, widths, mb_size, clip_eps=clip_eps, entropy_coef=entropy_coef, lr=lr,
        max_grad_norm=max_grad_norm, learn_std=not fixed_std, rows=rows, num_warps=num_warps,
        interpret=ff.default_interpret(interpret),
    )  # fmt: skip
    a_p = widths[-1]
    packed, mask = _packed(data, act_mask, widths[0], a_p)
    adam = ff.adam_state(opt_state)
    to_leaves = lambda p: ff.pad_leaves([*ff.mlp_leaves(p.net), p.log_std])
    acc = (jnp.zeros((N_STATS, n_agents), jnp.float32), jnp.zeros((n_agents, a_p), jnp.float32))
    carry = (ff.pad_leaves(leaves), to_leaves(adam.mu), to_leaves(adam.nu), acc)
    new, mu, nu, (stats, log_std_sum) = ff.epochs(
        key, packed, (mask,), step, carry, adam.count,
        num_epochs=num_epochs, num_minibatches=num_minibatches,
    )  # fmt: skip

    def unpad(xs):
        *net, log_std = ff.unpad_leaves(xs, leaves)
        return nets.ActorParams(net=ff.mlp_from_leaves(net), log_std=log_std)

    n_steps = num_epochs * num_minibatches
    new_adam = adam._replace(count=adam.count + n_steps, mu=unpad(mu), nu=unpad(nu))
    info = _info(stats / n_steps, log_std_sum / n_steps, mask, mb_size, entropy_coef)
    return (unpad(new), ff.replace_adam(opt_state, new_adam)), info


def _packed(data: dict[str, Array], act_mask: Array, o_p: int, a_p: int):
    """The kernels' inputs: obs (N, B, O_p), action (N, B, A_p), logp and adv (N, B), agent
    major and padded to the kernels' widths; and the padded action mask (N, A_p)."""
    batch, n_agents = data["logp"].shape
    agent_major = lambda x, width: ff.pad_to(jnp.moveaxis(x, 1, 0), (n_agents, batch, width))
    packed = (
        agent_major(data["obs"], o_p),
        agent_major(data["action"], a_p),
        data["logp"].T,
        data["adv"].T,
    )
    return packed, ff.pad_to(act_mask.astype(jnp.float32), (n_agents, a_p))


def _info(stats: Array, mean_log_std: Array, mask: Array, mb_size: int, entropy_coef: float):
    """`update_actors`' info from the per-step means of the kernels' statistics (surrogate,
    KL, clipped count; (3, N)) and of log_std (N, A_p): the entropy is affine in log_std, so
    its mean over the steps is that of the mean log_std."""
    surr, kl, clipped = stats
    ent = jnp.sum(mask * (0.5 + 0.5 * _LOG_2PI + mean_log_std), axis=-1)
    return {
        "actor_loss": -jnp.sum(surr) / mb_size - entropy_coef * jnp.sum(ent),
        "approx_kl": jnp.mean(kl) / mb_size,
        "clip_fraction": jnp.mean(clipped) / mb_size,
        "entropy": jnp.mean(ent),
    }
