"""The trainer's data: the state one seed carries from iteration to iteration (a pytree),
and one iteration's flattened transitions."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from flax import struct

from mbca_jax.envs import EnvState
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm

__all__ = ["TrainState", "Derived"]


@struct.dataclass
class TrainState:
    """Everything one seed's training carries from iteration to iteration (a pytree)."""

    actor: nets.ActorParams
    actor_opt: Any
    critic: Any
    critic_opt: Any
    model: Any  # the credit mode's learned functions: {"dynamics", "reward"} | {"q"} | {}
    model_opt: Any
    obs_stats: norm.RunningStats  # local observations (N, O)
    state_stats: norm.RunningStats  # global state (S,)
    delta_stats: norm.RunningStats  # s' - s (S,)
    reward_stats: norm.RunningStats  # r ()
    return_stats: norm.RunningStats  # λ-returns () (targets of Q, and of V with value_norm)
    env: EnvState  # (E,) batched environments
    full_episode: jax.Array  # (E,) bool: the env's current episode started at a reset
    key: jax.Array
    iteration: jax.Array  # () int32


class Derived(NamedTuple):
    """One iteration's data flattened (B = T*E), with what the phases derive from it."""

    s: jax.Array  # (B, S) states
    a_env: jax.Array  # (B, N, A) actions as applied (clipped, padding zeroed)
    delta: jax.Array  # (B, S) s' - s
    r: jax.Array  # (B,) rewards
    ret: jax.Array  # (B,) λ-returns (critic and Q targets)
    gae_adv: jax.Array  # (B,) GAE advantages (MAPPO)
    trace: jax.Array | None  # (B,) γλ A^λ_{t+1}, added to v(N) (credit_lambda > 0)
    not_terminal: jax.Array  # (B,) 1 - terminated
    a_default: jax.Array | None  # (B, N, A) actions of agents outside a coalition; None: zeros
    horizon: tuple[jax.Array, jax.Array, jax.Array] | None  # (B, H-1, N, A), (B, H), (B, H)
    env_state: Any = None  # (B,) EnvState before each step (--credit-control oracle), else None
