"""Multi-agent PPO pieces as small pure functions: Gaussian log-prob/entropy with padded action
dims, GAE, the per-agent clipped surrogate, advantage normalisation, value loss and a generic
epochs x minibatches driver (used for model fitting, critic regression and actor updates).

Shapes: T time, E envs, B batch, N agents, A (padded) action dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp

Array = jax.Array
PyTree = Any

_LOG_2PI = math.log(2.0 * math.pi)

ADV_NORM_SCOPES = ("agent", "team")  # advantage normalisation: per agent, or over the team


def gaussian_log_prob(
    mean: Array, log_std: Array, actions: Array, act_mask: Array | None = None
) -> Array:
    """Per-agent log-density of a diagonal Gaussian, summed over action dims.

    Args:
      mean: (..., N, A) means.
      log_std: log standard deviations broadcastable to mean, typically (N, A).
      actions: (..., N, A).
      act_mask: optional (N, A) bool/float; dims where it is 0 (padding) contribute nothing.

    Returns:
      (..., N) log pi^i(a^i | o^i).
    """
    chex.assert_equal_shape([mean, actions])
    log_std = jnp.broadcast_to(log_std, mean.shape)
    z = (actions - mean) * jnp.exp(-log_std)
    lp = -0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI
    if act_mask is not None:
        lp = jnp.where(jnp.broadcast_to(act_mask, lp.shape).astype(bool), lp, 0.0)
    return jnp.sum(lp, axis=-1)


def gaussian_entropy(log_std: Array, act_mask: Array | None = None) -> Array:
    """Per-agent entropy of a diagonal Gaussian: log_std (..., N, A) -> (..., N).

    Padded dims (act_mask 0) are excluded.
    """
    ent = 0.5 + 0.5 * _LOG_2PI + log_std
    if act_mask is not None:
        ent = jnp.where(jnp.broadcast_to(act_mask, ent.shape).astype(bool), ent, 0.0)
    return jnp.sum(ent, axis=-1)


def td_errors(
    rewards: Array, values: Array, next_values: Array, dones: Array, gamma: float
) -> Array:
    """One-step TD errors delta_t = r_t + gamma * (1 - done_t) * next_values_t - values_t,
    all (T, E, ...) (the arguments as in `gae`)."""
    return rewards + gamma * (1.0 - dones.astype(values.dtype)) * next_values - values


def gae(
    rewards: Array,
    values: Array,
    next_values: Array,
    dones: Array,
    truncations: Array,
    gamma: float,
    lam: float,
) -> tuple[Array, Array]:
    """Generalised advantage estimation with a reverse lax.scan over time.

    Args:
      rewards: (T, E) r_t.
      values: (T, E) V(s_t).
      next_values: (T, E) V(s_{t+1}) of the true next observation of step t, taken BEFORE any
        auto-reset (so truncated episodes bootstrap from their real final state).
      dones: (T, E) terminations (bool/float): s_{t+1} is terminal, no bootstrap.
      truncations: (T, E) time-limit truncations (bool/float): bootstrap from next_values[t].
      gamma: discount.
      lam: GAE lambda.

    Semantics:
      delta_t = r_t + gamma * (1 - done_t) * next_values_t - values_t
      A_t     = delta_t + gamma * lam * (1 - (done_t or trunc_t)) * A_{t+1},  A_T = 0,
    i.e. the trace is cut at every episode boundary; the last step of the rollout bootstraps
    from next_values[T-1] (unless terminated). Trailing dims beyond (T, E) are allowed.

    Returns:
      (advantages (T, E), returns = advantages + values (T, E)).
    """
    chex.assert_equal_shape([rewards, values, next_values, dones, truncations])
    dtype = values.dtype
    term = dones.astype(dtype)
    cut = jnp.maximum(term, truncations.astype(dtype))
    deltas = td_errors(rewards, values, next_values, dones, gamma)

    def step(next_adv: Array, xs: tuple[Array, Array]) -> tuple[Array, Array]:
        delta, c = xs
        adv = delta + gamma * lam * (1.0 - c) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros_like(values[0]), (deltas, cut), reverse=True)
    return adv, adv + values


def ppo_actor_loss(
    log_prob_new: Array,
    log_prob_old: Array,
    advantages: Array,
    clip_eps: float,
    entropy: Array,
    entropy_coef: float,
) -> tuple[Array, dict[str, Array]]:
    """Per-agent PPO-clip loss (to minimise).

    Args:
      log_prob_new: (B, N) log pi^i_theta(a^i | o^i) under the current parameters.
      log_prob_old: (B, N) the same under the behaviour parameters (no gradient taken).
      advantages: (B, N) agent i uses column i (for MAPPO broadcast one shared advantage).
      clip_eps: ratio clipping epsilon.
      entropy: (N,) per-agent policy entropies.
      entropy_coef: entropy bonus coefficient.

    The clipped surrogate is averaged over the batch and SUMMED over agents: each agent owns its
    parameters, so agent i's gradient is exactly its single-agent PPO gradient, independent of N
    (a mean would scale it by 1/N, which matters with global-norm gradient clipping).

    Returns:
      (loss scalar, info) with info: policy_loss, entropy (mean over agents), approx_kl and
      clip_fraction (means over agents), approx_kl_per_agent (N,).
    """
    chex.assert_rank([log_prob_new, log_prob_old, advantages], 2)
    chex.assert_equal_shape([log_prob_new, log_prob_old, advantages])
    chex.assert_shape(entropy, (log_prob_new.shape[-1],))
    log_prob_old = jax.lax.stop_gradient(log_prob_old)
    advantages = jax.lax.stop_gradient(advantages)
    log_ratio = log_prob_new - log_prob_old
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(
        ratio * advantages, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    )
    policy_loss = -jnp.sum(jnp.mean(surrogate, axis=0))
    loss = policy_loss - entropy_coef * jnp.sum(entropy)
    ratio_sg = jax.lax.stop_gradient(ratio)
    kl = jnp.mean((ratio_sg - 1.0) - jax.lax.stop_gradient(log_ratio), axis=0)  # k3 estimator
    info = {
        "policy_loss": policy_loss,
        "entropy": jnp.mean(entropy),
        "approx_kl": jnp.mean(kl),
        "approx_kl_per_agent": kl,
        "clip_fraction": jnp.mean((jnp.abs(ratio_sg - 1.0) > clip_eps).astype(jnp.float32)),
    }
    return loss, info


def normalize_advantages(
    adv: Array,
    axis: int | Sequence[int] | None = None,
    eps: float = 1e-8,
    scope: str = "agent",
) -> Array:
    """Normalisation of adv (..., N): each agent column gets zero mean, and

    - scope "agent": unit std of its own, a_i <- (a_i - mean a_i) / std a_i (the default);
    - scope "team": one std for all columns, the root mean of the agents' variances, so the
      team's advantages have unit variance and agent i keeps its share of the credit
      (std a_i / std a_j is unchanged). With one advantage for all agents (MAPPO) both agree.

    `axis` are the batch axes reduced over; None = all axes but the last (agent) one.
    """
    if scope not in ADV_NORM_SCOPES:
        raise ValueError(f"scope must be one of {ADV_NORM_SCOPES}, got {scope!r}")
    if axis is None:
        axis = tuple(range(adv.ndim - 1))
    centred = adv - jnp.mean(adv, axis=axis, keepdims=True)
    var = jnp.mean(jnp.square(centred), axis=axis, keepdims=True)  # (1.., N)
    if scope == "team":
        var = jnp.mean(var, axis=-1, keepdims=True)
    return centred / (jnp.sqrt(var) + eps)


def value_loss(pred: Array, target: Array) -> Array:
    """0.5 * mean((pred - target)^2) over all elements; target gets no gradient."""
    chex.assert_equal_shape([pred, target])
    return 0.5 * jnp.mean(jnp.square(pred - jax.lax.stop_gradient(target)))


def minibatch_epochs(
    key: Array,
    data: PyTree,
    num_epochs: int,
    num_minibatches: int,
    update_fn: Callable[[Any, PyTree], tuple[Any, PyTree]],
    carry: Any,
) -> tuple[Any, PyTree]:
    """Runs `update_fn` over shuffled minibatches for several epochs (lax.scan inside lax.scan).

    Args:
      key: PRNG key; one permutation of the batch per epoch.
      data: pytree whose leaves share a leading batch axis B.
      num_epochs: passes over the data.
      num_minibatches: minibatches per epoch, each of size B // num_minibatches.
      update_fn: (carry, minibatch) -> (carry, metrics); minibatch leaves are (B/M, ...).
      carry: initial carry (e.g. (params, opt_state)).

    Returns:
      (final carry, metrics averaged over all epochs and minibatches).

    Raises:
      ValueError: if the leaves disagree on B or B % num_minibatches != 0.
    """
    leaves = jax.tree.leaves(data)
    if not leaves:
        raise ValueError("data has no leaves")
    sizes = {int(x.shape[0]) for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"data leaves disagree on the batch axis: sizes {sorted(sizes)}")
    (batch,) = sizes
    if num_minibatches <= 0 or batch % num_minibatches != 0:
        raise ValueError(
            f"batch size {batch} is not divisible by num_minibatches={num_minibatches}"
        )
    mb_size = batch // num_minibatches

    def epoch(carry: Any, epoch_key: Array) -> tuple[Any, PyTree]:
        perm = jax.random.permutation(epoch_key, batch)
        shuffled = jax.tree.map(
            lambda x: jnp.take(x, perm, axis=0).reshape(num_minibatches, mb_size, *x.shape[1:]),
            data,
        )
        return jax.lax.scan(update_fn, carry, shuffled)

    carry, metrics = jax.lax.scan(epoch, carry, jax.random.split(key, num_epochs))
    metrics = jax.tree.map(lambda m: jnp.mean(m, axis=(0, 1)), metrics)
    return carry, metrics
