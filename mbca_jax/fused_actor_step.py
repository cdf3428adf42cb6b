"""The actors' PPO epochs with each optimizer step as three Pallas kernels (Alg. 1 lines 14-16).

XLA runs one PPO step of the stacked actors (forward, backward of the clipped surrogate, global
norm clipping, Adam) as ~45-56 kernels of 1.6-2.9 us each (benchmarks/kernel_profile.py, H100);
here it is three:

  1. `_grad_kernel`, grid (N, nb): agent i's forward and backward on row block j of the
     minibatch, written as partial gradients and partial statistics;
  2. `_reduce_kernel`, grid (N,): agent i's partials summed (plus the entropy bonus's gradient),
     its squared gradient norm and the running sums of the statistics;
  3. `_adam_kernel`, grid (N,): the global norm over all agents, clipping, Adam on agent i.

The arithmetic is that of `algorithm._actor_loss` + `optax.chain(clip_by_global_norm, adam)`:
the same minibatches (one permutation per epoch from `jax.random.split(key, epochs)`, as in
`ppo.minibatch_epochs`), the same loss (Eq. 2's clipped surrogate summed over agents, averaged
over the minibatch, minus the entropy bonus), the same update. Every width is zero-padded to a
power of two >= 16 for the GPU (Triton) lowering; padded weights get zero gradients and stay
zero. On a CPU the kernels run in Pallas' interpret mode (slow, for tests).

Shapes: B batch, N agents, O local obs dim, A action dim, L layers; "padded agent-major" arrays
are (N, B, O_p) etc.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from mbca_jax import networks as nets

Array = jax.Array

_LOG_2PI = math.log(2.0 * math.pi)
_B1, _B2, _EPS = 0.9, 0.999, 1e-8  # optax.adam's defaults (algorithm.make_setup uses them)


def padded(d: int) -> int:
    """The width a dimension of `d` is padded to: the next power of two, at least 16."""
    return max(16, 1 << max(0, int(d) - 1).bit_length())


def _pad_to(x: Array, shape: Sequence[int]) -> Array:
    return jnp.pad(x, [(0, t - s) for s, t in zip(x.shape, shape, strict=True)])


def _dot(a: Array, b: Array, trans_a: bool = False, trans_b: bool = False) -> Array:
    return plgpu.dot(a, b, trans_a=trans_a, trans_b=trans_b)


# -- the kernels ---------------------------------------------------------------------------------
def _grad_kernel(
    n_layers: int, rows: int, mb_size: int, clip_eps: float, learn_std: bool, *refs: Any
) -> None:
    """Partial gradients of agent i = program_id(0) on rows [off + j*rows, off + (j+1)*rows)."""
    off_ref, obs_ref, act_ref, lpo_ref, adv_ref, log_std_ref, mask_ref = refs[:7]
    w_refs, b_refs = refs[7 : 7 + n_layers], refs[7 + n_layers : 7 + 2 * n_layers]
    outs = refs[7 + 2 * n_layers :]
    dw_refs, db_refs = outs[:n_layers], outs[n_layers : 2 * n_layers]
    dls_ref, surr_ref, kl_ref, clip_ref = outs[2 * n_layers :]
    i, j = pl.program_id(0), pl.program_id(1)
    rows_at = pl.ds(off_ref[0] + j * rows, rows)

    hs = [obs_ref[i, rows_at, :]]  # layer inputs, (R, width)
    ws = [w[i] for w in w_refs]
    for w, b in zip(ws, b_refs, strict=True):
        hs.append(jnp.tanh(_dot(hs[-1], w) + b[i][None, :]))
    mean = hs.pop()  # (R, A_p): the tanh output layer's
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
        dls_ref[i, j] = jnp.sum(d_lp[:, None] * (z * z - 1.0), axis=0) * mask
    else:
        dls_ref[i, j] = jnp.zeros_like(log_std)
    d = d_lp[:, None] * z * inv_std[None, :] * mask[None, :] * (1.0 - mean * mean)
    for layer in reversed(range(n_layers)):
        h = hs[layer]
        dw_refs[layer][i, j] = _dot(h, d, trans_a=True)
        db_refs[layer][i, j] = jnp.sum(d, axis=0)
        if layer:
            d = _dot(d, ws[layer], trans_b=True) * (1.0 - h * h)


def _sum_blocks(part: Any, i: Array, n_blocks: int) -> Array:
    """sum_j part[i, j]: chunks of up to 8 row blocks loaded at once (a power of two)."""
    chunk = math.gcd(n_blocks, 8)
    body = lambda c, s: s + jnp.sum(part[i, pl.ds(c * chunk, chunk)], axis=0)
    first = jnp.sum(part[i, pl.ds(0, chunk)], axis=0)
    return jax.lax.fori_loop(1, n_blocks // chunk, body, first)


def _reduce_kernel(
    n_layers: int, n_blocks: int, entropy_coef: float, learn_std: bool, split: bool, *refs: Any
) -> None:
    """Agent i's gradient (its partials summed), squared norms and statistics' running sums;
    with `split`, program (i, k) does leaf k of agent i (k = n_leaves: the statistics)."""
    n_leaves = 2 * n_layers + 1
    parts, (log_std_ref, mask_ref, acc_in) = refs[: n_leaves + 3], refs[n_leaves + 3 : n_leaves + 6]
    outs = refs[n_leaves + 6 :]
    grad_refs, sq_ref, acc_ref = outs[:n_leaves], outs[n_leaves], outs[-1]
    i = pl.program_id(0)
    mask = mask_ref[i]

    def leaf(k: int) -> Array:
        g = _sum_blocks(parts[k], i, n_blocks)
        if k == n_leaves - 1 and learn_std:  # log_std: the entropy bonus' gradient
            g = g - entropy_coef * mask
        grad_refs[k][i] = g
        return jnp.sum(g * g)

    def stats() -> None:
        ent = jnp.sum(mask * (0.5 + 0.5 * _LOG_2PI + log_std_ref[i]))
        for k, part in enumerate(parts[n_leaves:]):  # surrogate, kl, clipped: (N, nb)
            acc_ref[k, i] = acc_in[k, i] + _sum_blocks(part, i, n_blocks)
        acc_ref[3, i] = acc_in[3, i] + ent

    if not split:
        for k in range(n_leaves):
            sq_ref[i, k] = leaf(k)
        stats()
        return
    j = pl.program_id(1)
    for k in range(n_leaves):

        @pl.when(j == k)
        def _(k=k):
            sq_ref[i, k] = leaf(k)

    pl.when(j == n_leaves)(stats)


def _adam_kernel(
    n_leaves: int, n_agents: int, lr: float, max_norm: float, split: bool, *refs: Any
) -> None:
    """Clipping by the global norm over all agents, then Adam on agent i's leaves (with
    `split`, program (i, k) on agent i's leaf k)."""
    bc_ref, sq_ref = refs[:2]
    grads = refs[2 : 2 + n_leaves]
    params, mus, nus = (refs[2 + k * n_leaves : 2 + (k + 1) * n_leaves] for k in (1, 2, 3))
    outs = refs[2 + 4 * n_leaves :]
    new_p, new_mu, new_nu = (outs[k * n_leaves : (k + 1) * n_leaves] for k in range(3))
    i = pl.program_id(0)
    sq = jnp.float32(0.0)
    for a in range(n_agents):
        for k in range(n_leaves):
            sq = sq + sq_ref[a, k]
    keep = jnp.sqrt(sq) < max_norm
    g_norm = jnp.sqrt(jnp.where(keep, 1.0, sq))
    bc1, bc2 = bc_ref[0], bc_ref[1]  # 1 - b^count

    def leaf(k: int) -> None:
        g = grads[k][i]
        g = jnp.where(keep, g, (g / g_norm) * max_norm)
        mu = (1.0 - _B1) * g + _B1 * mus[k][i]
        nu = (1.0 - _B2) * (g * g) + _B2 * nus[k][i]
        update = (mu / bc1) / (jnp.sqrt(nu / bc2) + _EPS)
        new_p[k][i] = params[k][i] - lr * update
        new_mu[k][i] = mu
        new_nu[k][i] = nu

    if not split:
        for k in range(n_leaves):
            leaf(k)
        return
    for k in range(n_leaves):
        pl.when(pl.program_id(1) == k)(functools.partial(leaf, k))


# -- the step and the epochs -----------------------------------------------------------------
def _leaves(actor: nets.ActorParams) -> list[Array]:
    p = actor.net["params"]
    names = sorted((k for k in p if k.startswith("hidden_")), key=lambda k: int(k.split("_")[1]))
    layers = [p[k] for k in names] + [p["out"]]
    return [lay["kernel"] for lay in layers] + [lay["bias"] for lay in layers] + [actor.log_std]


def _with_leaves(actor: nets.ActorParams, leaves: Sequence[Array]) -> nets.ActorParams:
    p = actor.net["params"]
    n_layers = len(p)
    names = [f"hidden_{k}" for k in range(n_layers - 1)] + ["out"]
    net = {
        "params": {
            name: {"kernel": leaves[k], "bias": leaves[n_layers + k]}
            for k, name in enumerate(names)
        }
    }
    return nets.ActorParams(net=net, log_std=leaves[-1])


def _pad_leaves(leaves: Sequence[Array]) -> tuple[Array, ...]:
    return tuple(_pad_to(x, (x.shape[0], *(padded(d) for d in x.shape[1:]))) for x in leaves)


def _unpad_leaves(leaves: Sequence[Array], like: Sequence[Array]) -> list[Array]:
    return [x[tuple(slice(0, d) for d in ref.shape)] for x, ref in zip(leaves, like, strict=True)]


def _adam_state(opt_state: Any) -> optax.ScaleByAdamState:
    (adam,) = [
        s
        for s in jax.tree.leaves(opt_state, is_leaf=lambda s: isinstance(s, optax.ScaleByAdamState))
        if isinstance(s, optax.ScaleByAdamState)
    ]
    return adam


def _replace_adam(opt_state: Any, adam: optax.ScaleByAdamState) -> Any:
    return jax.tree.map(
        lambda s: adam if isinstance(s, optax.ScaleByAdamState) else s,
        opt_state,
        is_leaf=lambda s: isinstance(s, optax.ScaleByAdamState),
    )


def make_step(
    n_agents: int,
    widths: Sequence[int],
    mb_size: int,
    *,
    clip_eps: float,
    entropy_coef: float,
    lr: float,
    max_grad_norm: float,
    learn_std: bool = True,
    rows: int = 64,
    num_warps: int = 4,
    split: bool = True,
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
      split: the reduction and Adam kernels take one program per agent and leaf (else one per
        agent).
      interpret: run the kernels in Pallas' interpret mode (CPU).

    Returns:
      step(off, data, leaves, mu, nu, acc, bc) -> (leaves, mu, nu, acc): `off` (1,) int32 the
      minibatch's first row in the epoch's shuffled padded agent-major `data` (obs, act, logp,
      adv, mask); `bc` (2,) = 1 - (b1, b2)^count after the step; `acc` (4, N) running sums of
      the surrogate, the k3 KL estimate, the clipped count and the entropy.
    """
    if mb_size % rows:
        raise ValueError(f"minibatch of {mb_size} rows is not a multiple of the row block {rows}")
    n_layers, n_blocks = len(widths) - 1, mb_size // rows
    f32 = jnp.float32
    shapes = [(n_agents, n_blocks, a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)]
    shapes += [(n_agents, n_blocks, b) for b in widths[1:]] + [(n_agents, n_blocks, widths[-1])]
    part_shapes = [jax.ShapeDtypeStruct(s, f32) for s in shapes]
    part_shapes += [jax.ShapeDtypeStruct((n_agents, n_blocks), f32)] * 3
    leaf_shapes = [jax.ShapeDtypeStruct((s[0], *s[2:]), f32) for s in shapes]
    params = dict(interpret=interpret, compiler_params=None)
    if not interpret:
        params["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    grads = pl.pallas_call(
        functools.partial(_grad_kernel, n_layers, rows, mb_size, clip_eps, learn_std),
        out_shape=part_shapes,
        grid=(n_agents, n_blocks),
        name="actor_ppo_grads",
        **params,
    )
    n_leaves = 2 * n_layers + 1
    reduce = pl.pallas_call(
        functools.partial(_reduce_kernel, n_layers, n_blocks, entropy_coef, learn_std, split),
        out_shape=[
            *leaf_shapes,
            jax.ShapeDtypeStruct((n_agents, n_leaves), f32),
            jax.ShapeDtypeStruct((4, n_agents), f32),
        ],
        grid=(n_agents, n_leaves + 1) if split else (n_agents,),
        input_output_aliases={n_leaves + 5: n_leaves + 1},
        name="actor_ppo_reduce",
        **params,
    )
    adam = pl.pallas_call(
        functools.partial(_adam_kernel, n_leaves, n_agents, lr, max_grad_norm, split),
        out_shape=[*leaf_shapes] * 3,
        grid=(n_agents, n_leaves) if split else (n_agents,),
        input_output_aliases={2 + n_leaves + k: k for k in range(3 * n_leaves)},
        name="actor_ppo_adam",
        **params,
    )

    def step(off, data, leaves, mu, nu, acc, bc):
        obs, act, logp, adv, mask = data
        log_std = leaves[-1]
        parts = grads(off, obs, act, logp, adv, log_std, mask, *leaves[:-1])
        *g, sq, acc = reduce(*parts, log_std, mask, acc)
        out = adam(bc, sq, *g, *leaves, *mu, *nu)
        return (
            tuple(out[:n_leaves]),
            tuple(out[n_leaves : 2 * n_leaves]),
            tuple(out[2 * n_leaves :]),
            acc,
        )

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
    split: bool = True,
    interpret: bool | None = None,
) -> tuple[tuple[nets.ActorParams, Any], dict[str, Array]]:
    """`ppo.minibatch_epochs` of `algorithm._actor_loss` with `optax.chain(clip_by_global_norm,
    adam)`, each step three Pallas kernels (see the module docstring).

    Args:
      key: PRNG key, split into one permutation per epoch as `ppo.minibatch_epochs` does.
      data: obs (B, N, O), action (B, N, A), logp (B, N), adv (B, N).
      actor, opt_state: the actors and their optimizer state (the chain's).
      act_mask: (N, A) 1 where an action slot drives a joint.
      rows, num_warps, split: `make_step`'s; the row block taken is gcd(rows, minibatch).
      interpret: None = interpret mode unless the default backend is a GPU.

    Returns:
      ((actor, opt_state), info) with info's actor_loss, approx_kl, clip_fraction, entropy
      averaged over all steps, as `update_actors` reports them.
    """
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    batch, n_agents, obs_dim = data["obs"].shape
    act_dim = data["action"].shape[-1]
    chex.assert_shape(data["action"], (batch, n_agents, act_dim))
    chex.assert_shape([data["logp"], data["adv"]], (batch, n_agents))
    chex.assert_shape([act_mask, actor.log_std], (n_agents, act_dim))
    if batch % num_minibatches:
        raise ValueError(f"batch {batch} is not divisible by num_minibatches={num_minibatches}")
    mb_size = batch // num_minibatches
    leaves = _leaves(actor)
    widths = [padded(obs_dim)] + [padded(w.shape[-1]) for w in leaves[: len(leaves) // 2]]
    step = make_step(
        n_agents, widths, mb_size, clip_eps=clip_eps, entropy_coef=entropy_coef, lr=lr,
        max_grad_norm=max_grad_norm, learn_std=not fixed_std, rows=math.gcd(rows, mb_size),
        num_warps=num_warps, split=split, interpret=interpret,
    )  # fmt: skip
    o_p, a_p = widths[0], widths[-1]
    agent_major = lambda x, width: _pad_to(jnp.moveaxis(x, 1, 0), (n_agents, batch, width))
    packed = (
        agent_major(data["obs"], o_p),
        agent_major(data["action"], a_p),
        data["logp"].T,
        data["adv"].T,
    )
    mask = _pad_to(act_mask.astype(jnp.float32), (n_agents, a_p))
    adam = _adam_state(opt_state)
    n_steps = num_epochs * num_minibatches
    counts = adam.count + 1 + jnp.arange(n_steps, dtype=adam.count.dtype)
    bc = jnp.stack([1.0 - _B1**counts, 1.0 - _B2**counts], axis=-1).astype(jnp.float32)
    bc = bc.reshape(num_epochs, num_minibatches, 2)
    offs = (jnp.arange(num_minibatches, dtype=jnp.int32) * mb_size)[:, None]

    def epoch(carry, xs):
        epoch_key, bc_e = xs
        perm = jax.random.permutation(epoch_key, batch)
        shuffled = (*(jnp.take(x, perm, axis=1) for x in packed), mask)

        def minibatch(c, xs_m):
            off, bc_m = xs_m
            return step(off, shuffled, *c, bc_m), None

        return jax.lax.scan(minibatch, carry, (offs, bc_e))[0], None

    carry = (
        _pad_leaves(leaves),
        _pad_leaves(_leaves(adam.mu)),
        _pad_leaves(_leaves(adam.nu)),
        jnp.zeros((4, n_agents), jnp.float32),
    )
    carry, _ = jax.lax.scan(epoch, carry, (jax.random.split(key, num_epochs), bc))
    new, mu, nu, acc = carry
    unpad = lambda xs: _with_leaves(actor, _unpad_leaves(xs, leaves))
    new_adam = adam._replace(count=counts[-1], mu=unpad(mu), nu=unpad(nu))
    surr, kl, clipped, ent = acc / n_steps  # per-step means, (N,) each
    info = {
        "actor_loss": -jnp.sum(surr) / mb_size - entropy_coef * jnp.sum(ent),
        "approx_kl": jnp.mean(kl) / mb_size,
        "clip_fraction": jnp.mean(clipped) / mb_size,
        "entropy": jnp.mean(ent),
    }
    return (unpad(new), _replace_adam(opt_state, new_adam)), info
