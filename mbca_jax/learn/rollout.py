"""The decentralised policies acting in the environment, and every rollout built on them.

    observe(stats, obs, obs_norm)            local observations as the actors see them
    collect(env, actor, stats, ...)          training: E envs, T sampled steps -> Batch (Alg. 1 l. 4)
    rollout(cfg, env, actor, stats, ...)     one env, deterministic means -> Rollout (views)
    episode_returns(cfg, env, actor, ...)    E envs, deterministic means -> returns (evaluation)

Each agent acts on its own local observation only (decentralised execution): no critic,
model or global state enters an action. Training, evaluation, rendering and the credit views
all act through `observe` and `networks.actor_apply` here.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mbca_jax.envs import EnvState, MultiAgentEnv
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.learn import ppo

Array = jax.Array

__all__ = ["Batch", "Rollout", "observe", "collect", "rollout", "episode_returns"]


class Batch(NamedTuple):
    """One iteration's data, time-major (T, E, ...)."""

    obs: Array  # (T, E, N, O) local obs as the actors saw them (normalised at collection)
    raw_obs: Array  # (T, E, N, O) local obs before normalisation
    state: Array  # (T, E, S) global state s_t
    next_state: Array  # (T, E, S) s_{t+1} before auto-reset
    action: Array  # (T, E, N, A) sampled (unclipped) actions
    mean: Array  # (T, E, N, A) the policies' mean actions
    log_prob: Array  # (T, E, N)
    reward: Array  # (T, E)
    terminated: Array  # (T, E)
    truncated: Array  # (T, E)
    done: Array  # (T, E)
    episode_return: Array  # (T, E) return of the finished episode where done
    full_episode: Array  # (T, E) bool: that episode ran its whole course (counts in statistics)
    env_state: EnvState | None = None  # (T, E) each step's env before it (`keep_state`), else None


class Rollout(NamedTuple):
    """A deterministic rollout of one env, T steps. Index t is the state the actors saw at
    step t and what followed from their action."""

    qpos: np.ndarray  # (T, nq) physics state at step t (before the action)
    qvel: np.ndarray  # (T, nv)
    obs: np.ndarray  # (T, N, O) local observations, raw (not normalised)
    state: np.ndarray  # (T, S) global state s_t
    next_state: np.ndarray  # (T, S) s_{t+1} before any auto-reset
    action: np.ndarray  # (T, N, A) actor means (what the env applied, in (-1, 1))
    reward: np.ndarray  # (T,) reward of step t
    terminated: np.ndarray  # (T,) bool
    truncated: np.ndarray  # (T,) bool
    done: np.ndarray  # (T,) bool: step t ended an episode (the env then auto-reset)


def observe(obs_stats: norm.RunningStats, obs: Array, obs_norm: bool) -> Array:
    """Local observations (..., N, O) as the actors see them: normalised by the running
    statistics where `obs_norm`, else as they come."""
    return norm.normalize(obs_stats, obs) if obs_norm else obs


def collect(
    env: MultiAgentEnv,
    actor: nets.ActorParams,
    obs_stats: norm.RunningStats,
    env_state: EnvState,
    full_episode: Array,
    key: Array,
    *,
    length: int,
    obs_norm: bool,
    fixed_std: bool,
    keep_state: bool = False,
) -> tuple[tuple[EnvState, Array], Batch]:
    """`length` steps of the batched envs `env_state` (E,) with actions sampled from the
    Gaussian policies (paper Alg. 1 line 4). `full_episode` (E,) marks envs whose current
    episode began at a reset. Returns the final (env state, full_episode) and the Batch (with
    `keep_state`, each step's env state before it: what the simulator's own credit steps from)."""
    act_mask = jnp.asarray(env.action_mask, jnp.float32)
    v_step = jax.vmap(env.step)
    log_std = nets.actor_log_std(actor, fixed_std)

    def step(carry: tuple[EnvState, Array], k: Array):
        state, full = carry
        obs = observe(obs_stats, state.obs, obs_norm)
        mean = nets.actor_apply(actor, obs)
        action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
        logp = ppo.gaussian_log_prob(mean, log_std, action, act_mask)
        new = v_step(state, action)
        tr = Batch(
            obs=obs,
            raw_obs=state.obs,
            state=state.global_obs,
            next_state=new.next_global_obs,
            action=action,
            mean=mean,
            log_prob=logp,
            reward=new.reward,
            terminated=new.terminated,
            truncated=new.truncated,
            done=new.done,
            episode_return=new.episode_return,
            full_episode=full,
            env_state=state if keep_state else None,
        )
        return (new, full | new.done), tr

    return jax.lax.scan(step, (env_state, full_episode), jax.random.split(key, length))


def rollout(cfg: Any, env: MultiAgentEnv, actor, obs_stats, steps: int, key: Array) -> Rollout:
    """Rolls out ONE env for `steps` steps with the actors' means (no seed axis in `actor`,
    `obs_stats`; `cfg.obs_norm` as in training); jit + lax.scan."""

    def step(state, _):
        a = nets.actor_apply(actor, observe(obs_stats, state.obs, cfg.obs_norm))
        new = env.step(state, a)
        out = (
            state.data.qpos,
            state.data.qvel,
            state.obs,
            state.global_obs,
            new.next_global_obs,
            a,
            new.reward,
            new.terminated,
            new.truncated,
            new.done,
        )
        return new, out

    @jax.jit
    def run(key):
        return jax.lax.scan(step, env.reset(key), None, length=steps)[1]

    return Rollout(*(np.asarray(x) for x in jax.device_get(run(key))))


def episode_returns(
    cfg: Any, env: MultiAgentEnv, actor, obs_stats, key: Array, *, num_envs: int, steps: int
) -> tuple[Array, Array]:
    """One seed's deterministic rollouts of `num_envs` envs for `steps` steps: the return of
    each env's first episode (num_envs,) and its summed mean |action| over the steps it
    lived (num_envs,). Traceable (vmap over seeds)."""
    mask = jnp.asarray(env.action_mask, jnp.float32)
    state = jax.vmap(env.reset)(jax.random.split(key, num_envs))

    def step(carry, _):
        state, ret, alive, abs_a = carry
        a = nets.actor_apply(actor, observe(obs_stats, state.obs, cfg.obs_norm))
        state = jax.vmap(env.step)(state, a)
        ret = ret + alive * state.reward
        abs_a = abs_a + alive * jnp.sum(jnp.abs(a) * mask, axis=(-2, -1)) / jnp.sum(mask)
        alive = alive * (1.0 - state.done.astype(jnp.float32))
        return (state, ret, alive, abs_a), None

    z = jnp.zeros(num_envs)
    (_, ret, _, abs_a), _ = jax.lax.scan(step, (state, z, jnp.ones(num_envs), z), None, steps)
    return ret, abs_a
