"""Per-agent credit: coalition values (model or Q) turned into semivalue advantages.

Coalition C of agents acts, the others take the default action d (the paper's zeros; or,
beyond the paper, e.g. each policy's mean action at that state):
    ã = where(mask, a, d)                                     (K, B, N, A)
    model (MB-*):   v(C) = f_r(s, ã) + γ (1 - term) V(s + f_s(s, ã))
    model, horizon H > 1 (beyond the paper): the model rolls on H - 1 more steps with the
        recorded actions of all agents, v(C) = Σ_k γ^k r̂_k + γ^H V(ŝ_H), cut at episode ends
    q (Q-Shapley):  v(C) = Q(s, ã)
    observed grand coalition (beyond the paper, `with_observed_grand`): v(N) = the observed
        λ-return, the other coalitions as above
All K coalitions of all B states are evaluated in ONE batched pass (optionally split over the
states in chunks with `lax.map` to bound memory), then `semivalues.credit_per_state` turns them
into each agent's semivalue, its PPO advantage (paper Alg. 1, lines 8-13).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp

from mbca_jax.credit import semivalues

Array = jax.Array

__all__ = [
    "horizon_data",
    "mask_actions",
    "model_coalition_values",
    "model_rollout_coalition_values",
    "q_coalition_values",
    "semivalue_credit",
    "with_observed_grand",
]


def mask_actions(actions: Array, masks: Array, default: Array | None = None) -> Array:
    """ã: actions (B, N, A), masks (K, B, N) bool -> (K, B, N, A): an agent's own action
    inside C, `default` (B, N, A) outside it (None: zeros, the paper's default action)."""
    chex.assert_rank(actions, 3)
    chex.assert_equal_shape_suffix([masks, actions[..., 0]], 2)
    if default is None:
        return jnp.where(masks[..., None], actions[None], 0.0)
    chex.assert_equal_shape([default, actions])
    return jnp.where(masks[..., None], actions[None], default[None])


def model_coalition_values(
    reward_fn: Callable[[Array, Array], Array],
    dynamics_fn: Callable[[Array, Array], Array],
    value_fn: Callable[[Array], Array],
    states: Array,
    actions: Array,
    masks: Array,
    gamma: float,
    not_terminal: Array | None = None,
    default: Array | None = None,
    healthy_fn: Callable[[Array], Array] | None = None,
    bootstrap: bool = True,
) -> Array:
    """v(C) = f_r(s, ã) + γ V(s + f_s(s, ã)) for masks (K, B, N) -> (K, B).

    states (B, S), actions (B, N, A); `not_terminal` (B,) zeroes the bootstrap of transitions
    that terminated (the observed end, the same for every coalition); `default` (B, N, A) the
    actions of agents outside C (None: zeros). `healthy_fn` maps predicted next states
    (K, B, S) to (K, B) bool: with it, each coalition's bootstrap is also zeroed where its own
    predicted next state ends the episode (the task's termination rule on the model's state).
    reward_fn/dynamics_fn take (s, ã) with broadcastable leading dims. Without `bootstrap`
    (`--credit-bootstrap none`): v(C) = f_r(s, ã), without evaluating f_s or V.
    """
    a_tilde = mask_actions(actions, masks, default)
    r = reward_fn(states, a_tilde)  # (K, B)
    if not bootstrap:
        return r
    s_next = states + dynamics_fn(states, a_tilde)  # (K, B, S)
    boot = value_fn(s_next)
    if not_terminal is not None:
        boot = boot * not_terminal
    if healthy_fn is not None:
        healthy = healthy_fn(s_next)
        chex.assert_equal_shape([healthy, boot])
        boot = jnp.where(healthy, boot, 0.0)
    return r + gamma * boot


def horizon_data(
    actions: Array, terminated: Array, truncated: Array, horizon: int
) -> tuple[Array, Array, Array]:
    """What an H-step model rollout from each (t, e) of a rollout needs, from its records.

    actions (T, E, N, A), terminated/truncated (T, E) bool -> future (T, E, H-1, N, A): the
    recorded actions at t+1..t+H-1; alive (T, E, H): 1 where step t+k is still in the episode
    of step t and inside the rollout (k = 0 always); not_terminal (T, E, H): 1 - terminated at
    t+k. Beyond the rollout's end or an episode's end the entries are zeros (alive = 0).
    """
    chex.assert_rank(actions, 4)
    chex.assert_equal_shape([terminated, truncated, actions[..., 0, 0]])
    t = actions.shape[0]
    done = jnp.logical_or(terminated, truncated)

    def shift(x: Array, k: int) -> Array:  # x[t + k], zeros past the end
        pad = jnp.zeros((min(k, t), *x.shape[1:]), x.dtype)
        return jnp.concatenate([x[k:], pad])[:t]

    ones = jnp.ones(done.shape, jnp.float32)
    alive = [ones]
    for k in range(1, horizon):  # t+k continues t's episode iff t+k < T and t+k-1 did not end
        alive.append(alive[-1] * shift(1.0 - done.astype(jnp.float32), k - 1) * shift(ones, k))
    future = [shift(actions, k) * alive[k][..., None, None] for k in range(1, horizon)]
    not_terminal = [
        shift(1.0 - terminated.astype(jnp.float32), k) * alive[k] for k in range(horizon)
    ]
    if future:
        future = jnp.stack(future, axis=2)
    else:
        future = jnp.zeros((*actions.shape[:2], 0, *actions.shape[2:]), actions.dtype)
    return future, jnp.stack(alive, axis=2), jnp.stack(not_terminal, axis=2)


def model_rollout_coalition_values(
    reward_fn: Callable[[Array, Array], Array],
    dynamics_fn: Callable[[Array, Array], Array],
    value_fn: Callable[[Array], Array],
    states: Array,
    actions: Array,
    masks: Array,
    gamma: float,
    future: Array,
    alive: Array,
    not_terminal: Array,
    default: Array | None = None,
) -> Array:
    """H-step coalition values for masks (K, B, N) -> (K, B) (see `horizon_data`):

        ŝ_0 = s, ŝ_{k+1} = ŝ_k + f_s(ŝ_k, a_k), r̂_k = f_r(ŝ_k, a_k), a_0 = ã (the coalition's
        actions, the default outside it), a_k = future[k-1] (every agent's recorded action);
        v(C) = Σ_k γ^k alive_k r̂_k + Σ_k γ^(k+1) (alive_k - alive_(k+1)) nt_k V(ŝ_(k+1)),

    i.e. the model's return until the horizon or the episode's end, then the critic (no
    bootstrap after a termination). states (B, S), actions (B, N, A), future (B, H-1, N, A),
    alive and not_terminal (B, H). H = 1 is `model_coalition_values`.
    """
    h = alive.shape[-1]
    chex.assert_shape(future, (actions.shape[0], h - 1, *actions.shape[1:]))
    chex.assert_equal_shape([alive, not_terminal])
    k_, b = masks.shape[:2]
    s = jnp.broadcast_to(states, (k_, *states.shape))
    a = mask_actions(actions, masks, default)
    total = jnp.zeros((k_, b), states.dtype)
    for k in range(h):
        if k:
            a = jnp.broadcast_to(future[:, k - 1], (k_, *actions.shape))
        total = total + gamma**k * alive[:, k] * reward_fn(s, a)
        s = s + dynamics_fn(s, a)
        last = alive[:, k] - (alive[:, k + 1] if k + 1 < h else 0.0)
        total = total + gamma ** (k + 1) * last * not_terminal[:, k] * value_fn(s)
    return total


def q_coalition_values(
    q_fn: Callable[[Array, Array], Array],
    states: Array,
    actions: Array,
    masks: Array,
    default: Array | None = None,
) -> Array:
    """v(C) = Q(s, ã) for masks (K, B, N) -> (K, B); `default` as in model_coalition_values."""
    return q_fn(states, mask_actions(actions, masks, default))


def with_observed_grand(
    coalition_value_fn: Callable[[Array, Array, Any, Array], Array],
) -> Callable[[Array, Array, Any, Array], Array]:
    """The same coalition values, except v(N) := the observed value `extra["grand"]` (b,)
    (beyond the paper: the trainer passes the λ-return its critic regresses on, so the grand
    coalition is valued by what happened and only the counterfactual coalitions by the model
    or Q). Leave-one-out credit becomes G^λ - v(N \\ i): the shared return minus a baseline
    that does not depend on agent i's action. Masks (K, b, N) -> values (K, b)."""

    def fn(states: Array, actions: Array, extra: Any, masks: Array) -> Array:
        values = coalition_value_fn(states, actions, extra, masks)
        grand = extra["grand"]
        chex.assert_shape(grand, (states.shape[0],))
        return jnp.where(jnp.all(masks, axis=-1), grand[None], values)

    return fn


def semivalue_credit(
    coalition_value_fn: Callable[[Array, Array, Array], Array],
    key: Array,
    states: Array,
    actions: Array,
    extra: Any,
    p: Array,
    num_samples: int,
    chunk: int = 0,
) -> Array:
    """Each agent's semivalue at each state: (B, N).

    coalition_value_fn(states (b, S), actions (b, N, A), extra, masks (K, b, N)) -> (K, b)
    where `extra` is per-state side data, an array or pytree of arrays with leading dim b
    (e.g. not-terminal flags (b,), default actions (b, N, A)). `num_samples` = 0 means exact
    (all 2^N coalitions). `chunk` > 0 evaluates `chunk` states at a time.
    """
    b, n = actions.shape[0], actions.shape[1]
    chex.assert_shape(states, (b, None))
    for leaf in jax.tree.leaves(extra):
        chex.assert_axis_dimension(leaf, 0, b)

    def credit(key, s, a, x):
        fn = lambda masks: coalition_value_fn(s, a, x, masks)
        return semivalues.credit_per_state(fn, key, n, p, num_samples, s.shape[0])

    if chunk <= 0 or chunk >= b:
        out = credit(key, states, actions, extra)
    else:
        c = b // chunk
        keys = jax.random.split(key, c)
        split = lambda x: x.reshape(c, chunk, *x.shape[1:])
        out = jax.lax.map(
            lambda args: credit(*args),
            (keys, split(states), split(actions), jax.tree.map(split, extra)),
        ).reshape(b, n)
    chex.assert_shape(out, (b, n))
    return out
