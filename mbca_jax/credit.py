"""Per-agent credit: coalition values (model or Q) turned into semivalue advantages.

Coalition C of agents acts, the others take the default action d (the paper's zeros; or,
beyond the paper, e.g. each policy's mean action at that state):
    ã = where(mask, a, d)                                     (K, B, N, A)
    model (MB-*):   v(C) = f_r(s, ã) + γ (1 - term) V(s + f_s(s, ã))
    q (Q-Shapley):  v(C) = Q(s, ã)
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

from mbca_jax import semivalues

Array = jax.Array

__all__ = ["mask_actions", "model_coalition_values", "q_coalition_values", "semivalue_credit"]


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
) -> Array:
    """v(C) = f_r(s, ã) + γ V(s + f_s(s, ã)) for masks (K, B, N) -> (K, B).

    states (B, S), actions (B, N, A); `not_terminal` (B,) zeroes the bootstrap of transitions
    that terminated; `default` (B, N, A) the actions of agents outside C (None: zeros).
    reward_fn/dynamics_fn take (s, ã) with broadcastable leading dims.
    """
    a_tilde = mask_actions(actions, masks, default)
    r = reward_fn(states, a_tilde)  # (K, B)
    s_next = states + dynamics_fn(states, a_tilde)  # (K, B, S)
    boot = value_fn(s_next)
    if not_terminal is not None:
        boot = boot * not_terminal
    return r + gamma * boot


def q_coalition_values(
    q_fn: Callable[[Array, Array], Array],
    states: Array,
    actions: Array,
    masks: Array,
    default: Array | None = None,
) -> Array:
    """v(C) = Q(s, ã) for masks (K, B, N) -> (K, B); `default` as in model_coalition_values."""
    return q_fn(states, mask_actions(actions, masks, default))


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
