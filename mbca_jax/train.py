"""The trainer: paper Algorithm 1 as one jitted iteration, iterations in `jax.lax.scan` chunks.

    iteration(ts):                                             (Alg. 1 line)
      batch   = collect(ts)              T steps of E envs      4
      ts      = update_normalisers(ts, batch)
      ts      = fit_model(ts, batch)     f_s, f_r (credit=model) or Q (credit=q)   5-7
      adv     = credit(ts, batch)        (T·E, N) semivalues, or shared GAE          8-13
      ts      = ppo(ts, batch, adv)      all N actors vmapped                         14-16
      ts      = fit_critic(ts, batch)    V regression on λ-returns                   17-18
    chunk(ts) = lax.scan(iteration, ts, length=iterations_per_chunk)
    seeds     = jax.vmap(chunk) over the whole TrainState

The Python loop (`run`) only calls compiled chunks, logs, checkpoints and writes metrics.

    python -m mbca_jax.train --env halfcheetah --semivalue shapley
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mbca_jax import credit as credit_lib
from mbca_jax import networks as nets
from mbca_jax import normalization as norm
from mbca_jax import parallel, ppo
from mbca_jax.checkpoint import Checkpointer
from mbca_jax.config import ConfigError, TrainConfig, parse_args, semivalue_p
from mbca_jax.envs import EnvState, MultiAgentEnv
from mbca_jax.runs import agent_labels

Array = jax.Array

__all__ = ["TrainState", "Trainer", "make_trainer", "run", "main", "PHASES"]

PHASES = ("collect", "model fit", "credit", "actor", "critic")


@struct.dataclass
class TrainState:
    """Everything one seed's training carries from iteration to iteration (a pytree)."""

    actor: nets.ActorParams
    actor_opt: Any
    critic: Any
    critic_opt: Any
    model: Any  # {"dynamics", "reward"} (credit=model) | {"q"} (credit=q) | {} (shared)
    model_opt: Any
    obs_stats: norm.RunningStats  # local observations (N, O)
    state_stats: norm.RunningStats  # global state (S,)
    delta_stats: norm.RunningStats  # s' - s (S,)
    reward_stats: norm.RunningStats  # r ()
    return_stats: norm.RunningStats  # λ-returns () (targets of Q, and of V with value_norm)
    env: EnvState  # (E,) batched environments
    full_episode: Array  # (E,) bool: the env's current episode started at a reset (not staggered)
    key: Array
    iteration: Array  # () int32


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


class Trainer(NamedTuple):
    """Compiled pieces of one configuration (all pure functions of a TrainState)."""

    config: TrainConfig
    env: MultiAgentEnv
    init: Callable[[Array], TrainState]  # key -> TrainState (one seed)
    iteration: Callable[[TrainState], tuple[TrainState, dict]]  # one seed, one iteration
    chunk: Callable[[TrainState], tuple[TrainState, dict]]  # vmapped seeds, scanned iterations
    init_seeds: Callable[[Array], TrainState]  # key -> TrainState with a leading seed axis
    phases: dict[str, Callable]  # the iteration's phases, one seed each (for profiling)
    chunk_fn: Callable[[TrainState], tuple[TrainState, dict]]  # `chunk` before jit
    init_seeds_fn: Callable[[Array], TrainState]  # `init_seeds` before jit
    value: Callable[[TrainState, Array], Array]  # V(s) (..., S) -> (...): critic on normalised s


class Derived(NamedTuple):
    """Flattened (B = T*E) training data derived from a Batch."""

    s: Array  # (B, S) states
    a_env: Array  # (B, N, A) actions as applied (clipped, padding zeroed)
    delta: Array  # (B, S) s' - s
    r: Array  # (B,) rewards
    ret: Array  # (B,) λ-returns (critic and Q targets)
    gae_adv: Array  # (B,) GAE advantages (MAPPO)
    trace: Array | None  # (B,) γλ A^λ_{t+1}, added to v(N) (credit_lambda > 0)
    not_terminal: Array  # (B,) 1 - terminated
    a_default: Array | None  # (B, N, A) policy means for agents outside a coalition; None: zeros
    horizon: tuple[Array, Array, Array] | None  # (B, H-1, N, A), (B, H), (B, H): H-step credit


def _finite(tree: Any) -> Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def _std(stats: norm.RunningStats) -> Array:
    """A running statistic's standard deviation, floored for constant inputs."""
    return jnp.sqrt(stats.var) + 1e-6


def _flat(x: Array) -> Array:
    """(T, E, ...) -> (T*E, ...)."""
    return x.reshape(-1, *x.shape[2:])


def make_trainer(cfg: TrainConfig, env: MultiAgentEnv | None = None) -> Trainer:
    """Builds the pure functions of `cfg` (validated first)."""
    cfg.validate()
    env = env or cfg.make_env()
    n, o, a_dim, s_dim = env.n_agents, env.obs_dim, env.act_dim, env.state_dim
    e, t_len = cfg.num_envs, cfg.rollout_length
    b = e * t_len
    act_mask = jnp.asarray(env.action_mask, jnp.float32)  # (N, A)
    p = None if cfg.credit == "shared" else semivalue_p(cfg.semivalue, n)

    actor_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.actor_lr))
    critic_tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.critic_lr))
    model_tx = optax.adam(cfg.model_lr)
    v_reset = jax.vmap(env.reset)
    v_step = jax.vmap(env.step)

    def norm_state(ts: TrainState, s: Array) -> Array:
        return norm.normalize(ts.state_stats, s) if cfg.obs_norm else s

    def value(ts: TrainState, critic: Any, s: Array) -> Array:
        v = nets.critic_apply(critic, norm_state(ts, s))
        if cfg.value_norm:  # the critic's output is in units of the λ-returns' running stats
            v = v * _std(ts.return_stats) + ts.return_stats.mean
        return v

    def model_stats(ts: TrainState, target: norm.RunningStats) -> nets.ModelStats:
        return nets.ModelStats(
            state=nets.Normalizer(ts.state_stats.mean, _std(ts.state_stats)),
            target=nets.Normalizer(target.mean, _std(target)),
        )

    def stagger(env_state: EnvState, key: Array) -> EnvState:
        """Start every env at a random point of its time limit, so episodes end at all times
        (not all E together). Each env's first, shortened episode is left out of the return
        statistics (TrainState.full_episode)."""
        offset = jax.random.randint(key, (e,), 0, cfg.episode_length, dtype=jnp.int32)
        return env_state.replace(step_count=offset)

    # -- init ------------------------------------------------------------------------------
    def init(key: Array) -> TrainState:
        k_actor, k_critic, k_model, k_env, k_stagger, key = jax.random.split(key, 6)
        actor = nets.actor_init(
            k_actor, n, o, a_dim, cfg.actor_hidden, init_log_std=cfg.init_log_std
        )
        critic = nets.critic_init(k_critic, s_dim, cfg.critic_hidden)
        if cfg.credit == "model":
            kd, kr = jax.random.split(k_model)
            model = {
                "dynamics": nets.dynamics_init(kd, s_dim, n, a_dim, cfg.dynamics_hidden),
                "reward": nets.reward_init(kr, s_dim, n, a_dim, cfg.reward_hidden),
            }
        elif cfg.credit == "q":
            model = {"q": nets.q_init(k_model, s_dim, n, a_dim, cfg.q_hidden)}
        else:
            model = {}
        return TrainState(
            actor=actor,
            actor_opt=actor_tx.init(actor),
            critic=critic,
            critic_opt=critic_tx.init(critic),
            model=model,
            model_opt=model_tx.init(model),
            obs_stats=norm.init_stats((n, o)),
            state_stats=norm.init_stats((s_dim,)),
            delta_stats=norm.init_stats((s_dim,)),
            reward_stats=norm.init_stats(()),
            return_stats=norm.init_stats(()),
            env=stagger(v_reset(jax.random.split(k_env, e)), k_stagger),
            full_episode=jnp.zeros((e,), bool),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
        )

    # -- collect (Alg. 1 line 4) ------------------------------------------------------------
    def collect(ts: TrainState, key: Array) -> tuple[tuple[EnvState, Array], Batch]:
        log_std = nets.actor_log_std(ts.actor, cfg.fixed_std)

        def step(carry: tuple[EnvState, Array], k: Array):
            env_state, full = carry
            obs = norm.normalize(ts.obs_stats, env_state.obs) if cfg.obs_norm else env_state.obs
            mean = nets.actor_apply(ts.actor, obs)
            action = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
            logp = ppo.gaussian_log_prob(mean, log_std, action, act_mask)
            new = v_step(env_state, action)
            tr = Batch(
                obs=obs,
                raw_obs=env_state.obs,
                state=env_state.global_obs,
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
            )
            return (new, full | new.done), tr

        return jax.lax.scan(step, (ts.env, ts.full_episode), jax.random.split(key, t_len))

    # -- model fit (Alg. 1 lines 5-7) ----------------------------------------------------------
    def fit_model(ts: TrainState, key: Array, s, a, delta, r, returns) -> tuple[TrainState, dict]:
        if cfg.credit == "shared":
            return ts, {}
        dstats, rstats = model_stats(ts, ts.delta_stats), model_stats(ts, ts.reward_stats)
        qstats = model_stats(ts, ts.return_stats)

        def loss_fn(params, mb):
            if cfg.credit == "model":
                pred = nets.dynamics_apply(params["dynamics"], mb["s"], mb["a"], dstats)
                l_s = jnp.mean(jnp.square((pred - mb["delta"]) / dstats.target.std))
                pr = nets.reward_apply(params["reward"], mb["s"], mb["a"], rstats)
                l_r = jnp.mean(jnp.square((pr - mb["r"]) / rstats.target.std))
                return l_s + l_r, {"model_loss_state": l_s, "model_loss_reward": l_r}
            # Like f_r: normalised state in, normalised λ-return out, loss in those units.
            q = nets.q_apply(params["q"], mb["s"], mb["a"], qstats)
            l_q = jnp.mean(jnp.square((q - mb["ret"]) / qstats.target.std))
            return l_q, {"q_loss": l_q}

        def update(carry, mb):
            params, opt = carry
            (_, info), g = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
            upd, opt = model_tx.update(g, opt, params)
            return (optax.apply_updates(params, upd), opt), info

        data = {"s": s, "a": a, "delta": delta, "r": r, "ret": returns}
        epochs, minibatches = cfg.model_fit_schedule
        (params, opt), info = ppo.minibatch_epochs(
            key, data, epochs, minibatches, update, (ts.model, ts.model_opt)
        )
        return ts.replace(model=params, model_opt=opt), info

    # -- credit (Alg. 1 lines 8-13) ---------------------------------------------------------
    def coalition_values(ts: TrainState):
        if cfg.credit == "model":
            dstats, rstats = model_stats(ts, ts.delta_stats), model_stats(ts, ts.reward_stats)
            f_r = lambda s, a: nets.reward_apply(ts.model["reward"], s, a, rstats)
            f_s = lambda s, a: nets.dynamics_apply(ts.model["dynamics"], s, a, dstats)
            v = lambda s: value(ts, ts.critic, s)
            if cfg.credit_horizon > 1:
                return lambda s, a, x, masks: credit_lib.model_rollout_coalition_values(
                    f_r, f_s, v, s, a, masks, cfg.gamma, *x["horizon"], x["default"]
                )
            # The bootstrap is cut by the recorded end, or by each coalition's predicted state.
            predicted = cfg.credit_termination == "model"
            return lambda s, a, x, masks: credit_lib.model_coalition_values(
                f_r, f_s, v, s, a, masks, cfg.gamma,
                None if predicted else x["not_terminal"],
                x["default"],
                env.healthy_state if predicted else None,
            )  # fmt: skip
        qstats = model_stats(ts, ts.return_stats)
        q = lambda s, a: nets.q_apply(ts.model["q"], s, a, qstats)
        return lambda s, a, x, masks: credit_lib.q_coalition_values(q, s, a, masks, x["default"])

    # -- the phases of one iteration --------------------------------------------------------
    def prepare(ts: TrainState, batch: Batch) -> tuple[TrainState, Derived]:
        """Flattened transitions, normaliser updates, V, GAE and λ-returns (Alg. 1 line 4)."""
        s, s_next = _flat(batch.state), _flat(batch.next_state)
        applied = jnp.clip(batch.action, -1.0, 1.0) * act_mask  # (T, E, N, A): what the env applied
        a_env = _flat(applied)
        delta = s_next - s
        r = _flat(batch.reward)
        # Normalisers: updated with this batch before any fit (the actors' inputs were
        # normalised with the previous stats at collection and are stored as such).
        ts = ts.replace(
            state_stats=norm.update_stats(ts.state_stats, s, axes=(0,)),
            delta_stats=norm.update_stats(ts.delta_stats, delta, axes=(0,)),
            reward_stats=norm.update_stats(ts.reward_stats, r, axes=(0,)),
        )
        values = value(ts, ts.critic, batch.state)  # (T, E)
        next_values = value(ts, ts.critic, batch.next_state)
        gae_adv, returns = ppo.gae(
            batch.reward,
            values,
            next_values,
            batch.terminated,
            batch.truncated,
            cfg.gamma,
            cfg.gae_lambda,
        )
        ts = ts.replace(return_stats=norm.update_stats(ts.return_stats, _flat(returns), axes=(0,)))
        if cfg.credit_lambda > 0:
            # γλ(1 - cut_t) A^λ_{t+1} = A^λ_t - δ_t: the trace beyond the one-step value.
            lam_adv, _ = ppo.gae(
                batch.reward, values, next_values, batch.terminated, batch.truncated,
                cfg.gamma, cfg.credit_lambda,
            )  # fmt: skip
            one_step = ppo.td_errors(batch.reward, values, next_values, batch.terminated, cfg.gamma)
            trace = _flat(lam_adv - one_step)
        else:
            trace = None
        d = Derived(
            s=s,
            a_env=a_env,
            delta=delta,
            r=r,
            ret=_flat(returns),
            gae_adv=_flat(gae_adv),
            trace=trace,
            not_terminal=1.0 - _flat(batch.terminated).astype(jnp.float32),
            a_default=(
                jnp.clip(_flat(batch.mean), -1.0, 1.0) * act_mask
                if cfg.default_action == "mean"
                else None
            ),
            horizon=(
                tuple(
                    _flat(x)
                    for x in credit_lib.horizon_data(
                        applied,
                        batch.terminated,
                        batch.truncated,
                        cfg.credit_horizon,
                    )
                )
                if cfg.credit_horizon > 1
                else None
            ),
        )
        return ts, d

    def fit(ts: TrainState, key: Array, d: Derived) -> tuple[TrainState, dict]:
        """Model fit (f_s, f_r or Q; Alg. 1 lines 5-7)."""
        return fit_model(ts, key, d.s, d.a_env, d.delta, d.r, d.ret)

    def credit(ts: TrainState, key: Array, d: Derived) -> tuple[Array, Array]:
        """Per-agent advantages (B, N) (Alg. 1 lines 8-13) and their mean |.| before
        normalisation."""
        if cfg.credit == "shared":
            adv = jnp.broadcast_to(d.gae_adv[:, None], (b, n))
        else:
            values = coalition_values(ts)
            extra = {"not_terminal": d.not_terminal, "default": d.a_default, "horizon": d.horizon}
            if cfg.credit_grand == "observed":
                values = credit_lib.with_observed_grand(values)
                extra["grand"] = d.ret
            adv = credit_lib.semivalue_credit(
                values, key, d.s, d.a_env, extra, p, cfg.samples, cfg.credit_chunk
            )
            if d.trace is not None:
                # grand: v(N) += trace; v(N) enters agent i's semivalue only as
                # v((N \ i) ∪ i), with weight p_(n-1): the exact semivalue's change, added in
                # full also when coalitions are sampled (its expectation there).
                # shared: every agent gets the whole trace.
                weight = p[n - 1] if cfg.credit_trace == "grand" else 1.0
                adv = adv + weight * d.trace[:, None]
        credit_abs = jnp.mean(jnp.abs(adv))
        if cfg.adv_norm:
            adv = ppo.normalize_advantages(adv, axis=0)
        return adv, credit_abs

    def update_actors(
        ts: TrainState, key: Array, batch: Batch, adv: Array
    ) -> tuple[TrainState, dict]:
        """PPO-clip update of every actor with its own credit (Alg. 1 lines 14-16)."""

        def actor_update(carry, mb):
            params, opt = carry

            def loss_fn(params):
                log_std = nets.actor_log_std(params, cfg.fixed_std)
                mean = nets.actor_apply(params, mb["obs"])
                logp = ppo.gaussian_log_prob(mean, log_std, mb["action"], act_mask)
                ent = ppo.gaussian_entropy(log_std, act_mask)
                return ppo.ppo_actor_loss(
                    logp, mb["logp"], mb["adv"], cfg.clip_eps, ent, cfg.entropy_coef
                )

            (loss, info), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
            upd, opt = actor_tx.update(g, opt, params)
            return (optax.apply_updates(params, upd), opt), {
                "actor_loss": loss,
                "approx_kl": info["approx_kl"],
                "clip_fraction": info["clip_fraction"],
                "entropy": info["entropy"],
            }

        ppo_data = {
            "obs": _flat(batch.obs),
            "action": _flat(batch.action),
            "logp": _flat(batch.log_prob),
            "adv": adv,
        }
        (actor, actor_opt), info = ppo.minibatch_epochs(
            key,
            ppo_data,
            cfg.ppo_epochs,
            cfg.ppo_minibatches,
            actor_update,
            (ts.actor, ts.actor_opt),
        )
        if cfg.actor_warmup_iterations > 0:  # keep the actors while the model/critic warm up
            hold = ts.iteration < cfg.actor_warmup_iterations
            keep = lambda old, new: jax.tree.map(lambda a, b: jnp.where(hold, a, b), old, new)
            actor, actor_opt = keep(ts.actor, actor), keep(ts.actor_opt, actor_opt)
        return ts.replace(actor=actor, actor_opt=actor_opt), info

    def update_critic(ts: TrainState, key: Array, d: Derived) -> tuple[TrainState, dict]:
        """Critic regression on λ-returns (Alg. 1 lines 17-18)."""

        def critic_loss(critic: Any, s: Array, ret: Array) -> Array:
            pred = value(ts, critic, s)
            if cfg.value_norm:  # in the critic's own (normalised) units
                pred, ret = pred / _std(ts.return_stats), ret / _std(ts.return_stats)
            return ppo.value_loss(pred, ret)

        def critic_update(carry, mb):
            params, opt = carry
            loss, g = jax.value_and_grad(lambda c: critic_loss(c, mb["s"], mb["ret"]))(params)
            upd, opt = critic_tx.update(g, opt, params)
            return (optax.apply_updates(params, upd), opt), {"critic_loss": loss}

        (critic, critic_opt), info = ppo.minibatch_epochs(
            key,
            {"s": d.s, "ret": d.ret},
            cfg.critic_epochs,
            cfg.ppo_minibatches,
            critic_update,
            (ts.critic, ts.critic_opt),
        )
        return ts.replace(critic=critic, critic_opt=critic_opt), info

    # -- one iteration ----------------------------------------------------------------------
    def iteration(ts: TrainState) -> tuple[TrainState, dict]:
        key, k_collect, k_model, k_credit, k_ppo, k_critic = jax.random.split(ts.key, 6)
        (env_state, full_episode), batch = collect(ts, k_collect)
        ts = ts.replace(env=env_state, full_episode=full_episode, key=key)
        ts, d = prepare(ts, batch)
        ts, model_info = fit(ts, k_model, d)
        adv, credit_abs = credit(ts, k_credit, d)
        ts, actor_info = update_actors(ts, k_ppo, batch, adv)
        ts, critic_info = update_critic(ts, k_critic, d)
        ts = ts.replace(
            obs_stats=norm.update_stats(ts.obs_stats, _flat(batch.raw_obs), axes=(0,)),
            iteration=ts.iteration + 1,
        )

        done = (batch.done & batch.full_episode).astype(jnp.float32)
        a_real = jnp.abs(jnp.clip(batch.action, -1.0, 1.0)) * act_mask
        metrics = {
            "episode_return_sum": jnp.sum(batch.episode_return * done),
            "episodes": jnp.sum(done),
            "mean_reward": jnp.mean(batch.reward),
            # Ant's healthy reward alone earns ~1 per step standing still: forward motion
            # on its own says whether the robot walks.
            "mean_forward_reward": jnp.mean(env.forward_reward(batch.reward, batch.action)),
            "mean_abs_action": jnp.sum(a_real) / (jnp.sum(act_mask) * b),
            "credit_abs_mean": credit_abs,
            "policy_std": jnp.mean(jnp.exp(ts.actor.log_std)),
            "model_loss_state": model_info.get("model_loss_state", jnp.float32(jnp.nan)),
            "model_loss_reward": model_info.get("model_loss_reward", jnp.float32(jnp.nan)),
            "q_loss": model_info.get("q_loss", jnp.float32(jnp.nan)),
            **critic_info,
            **actor_info,
            "finite_collect": _finite((batch.reward, batch.state)),
            "finite_model fit": _finite((ts.model, model_info)),
            "finite_credit": _finite(adv),
            "finite_actor": _finite((ts.actor, actor_info)),
            "finite_critic": _finite((ts.critic, critic_info)),
        }
        return ts, metrics

    def chunk(ts: TrainState) -> tuple[TrainState, dict]:
        return jax.lax.scan(lambda c, _: iteration(c), ts, None, length=cfg.iterations_per_chunk)

    def init_seeds(key: Array) -> TrainState:
        return jax.vmap(init)(jax.random.split(key, cfg.seeds))

    return Trainer(
        config=cfg,
        env=env,
        init=init,
        iteration=iteration,
        # No buffer donation: run() must still hold the last good state when a chunk comes
        # back non-finite (a donated input is deleted, on CPU too).
        chunk=jax.jit(jax.vmap(chunk)),
        init_seeds=jax.jit(init_seeds),
        chunk_fn=jax.vmap(chunk),
        init_seeds_fn=init_seeds,
        value=lambda ts, s: value(ts, ts.critic, s),
        phases={
            "collect": collect,
            "prepare": prepare,
            "model fit": fit,
            "credit": credit,
            "actor": update_actors,
            "critic": update_critic,
        },
    )


# -- the Python loop: chunks, logging, checkpoints ---------------------------------------------
class RunError(RuntimeError):
    """A run that cannot start or continue (exit status 2 from the CLI)."""


def _chunk_record(cfg: TrainConfig, m: dict, chunk_index: int) -> dict:
    """Host-side summary of one chunk's metrics (leaves (seeds, K))."""
    ep_sum = m["episode_return_sum"].sum(axis=1)
    ep_cnt = m["episodes"].sum(axis=1)
    per_seed = [float(s / c) if c > 0 else None for s, c in zip(ep_sum, ep_cnt, strict=True)]
    done = [x for x in per_seed if x is not None]
    iteration = (chunk_index + 1) * cfg.iterations_per_chunk
    rec = {
        "iteration": iteration,
        "env_steps": iteration * cfg.steps_per_iteration,
        "episode_return": float(np.mean(done)) if done else None,
        "episode_return_per_seed": per_seed,
        "episodes": int(ep_cnt.sum()),
    }
    skip = {"episode_return_sum", "episodes"}
    for k, v in m.items():
        if k in skip or k.startswith("finite_"):
            continue
        last = np.asarray(v)[:, -1]
        rec[k] = float(np.nanmean(last)) if np.isfinite(last).any() else None
    # Mean reward per env step of each seed (logged from the first chunk on, also before any
    # 1000-step episode has ended): for bands over seeds.
    rec["mean_reward_per_seed"] = [float(x) for x in np.asarray(m["mean_reward"])[:, -1]]
    return rec


def _first_nonfinite(m: dict) -> str | None:
    """The phase that first produced a non-finite value in a chunk's metrics (leaves
    (seeds, K)): the earliest iteration with a bad flag, and in it the earliest phase (a NaN
    born in the critic update spreads to the next iteration's credit, which is not the cause)."""
    first: tuple[int, int, str] | None = None
    for order, phase in enumerate(PHASES):
        flags = m.get(f"finite_{phase}")
        if flags is None:
            continue
        bad = ~np.all(np.asarray(flags).reshape(-1, np.shape(flags)[-1]), axis=0)  # (K,)
        if bad.any():
            cand = (int(np.argmax(bad)), order, phase)
            first = cand if first is None or cand < first else first
    return None if first is None else first[2]


def _fmt_eta(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}"


def default_out(cfg: TrainConfig) -> str:
    semivalue = cfg.semivalue
    if "," in semivalue:  # a custom p vector
        semivalue = "p" + "_".join(x.strip() for x in semivalue.split(","))
    tag = cfg.credit if cfg.credit == "shared" else f"{cfg.credit}-{semivalue}-m{cfg.samples}"
    return os.path.join("runs", f"{cfg.env}-{tag}-{time.strftime('%Y%m%d-%H%M%S')}")


def _num_devices(cfg: TrainConfig, devices: int | None) -> int:
    """`devices` checked against the batch, or (None) the most devices the batch divides into."""
    if devices is not None:
        try:
            parallel.plan(cfg, devices)
        except ConfigError as e:
            raise RunError(str(e)) from None
        return devices
    for d in range(jax.device_count(), 1, -1):
        try:
            parallel.plan(cfg, d)
            return d
        except ConfigError:
            continue
    return 1


def _prepare_out(cfg: TrainConfig, out: str, resume: bool) -> None:
    cfg_path = os.path.join(out, "config.json")
    if resume:
        return
    if os.path.exists(cfg_path):
        raise RunError(f"--out {out} already holds a run; pass --resume {out} or another --out")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunError(f"--out {out} is a file; --out names a folder for the run's files")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as e:
        raise RunError(f"--out {out} is not writable ({e.strerror})") from None
    with open(cfg_path, "w") as f:
        json.dump(cfg.to_json(), f, indent=1)


def load_run_config(out: str) -> TrainConfig:
    path = os.path.join(out, "config.json")
    if not os.path.isfile(path):
        raise RunError(f"--resume {out}: no run there (config.json not found)")
    with open(path) as f:
        return TrainConfig.from_json(json.load(f))


def save_actors(out: str, ts: TrainState) -> str:
    """Final decentralised actors of every seed (+ their observation normaliser)."""
    from flax import serialization

    path = os.path.join(out, "actors.msgpack")
    payload = jax.device_get({"actor": ts.actor._asdict(), "obs_stats": ts.obs_stats._asdict()})
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))
    os.replace(tmp, path)
    return path


class _ProgressBar:
    """A progress bar with ETA kept on the last line of a terminal; log lines print above it."""

    def __init__(self, stream, width: int = 30):
        self.stream, self.width, self._bar = stream, width, ""

    def line(self, text: str) -> None:
        self.stream.write("\r\x1b[K" + text + "\n" + self._bar)
        self.stream.flush()

    def show(self, done: int, total: int, eta_s: float) -> None:
        filled = int(self.width * done / max(1, total))
        pct = 100.0 * done / max(1, total)
        self._bar = (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {pct:5.1f}%  chunk {done}/{total}"
            f"  ETA {_fmt_eta(eta_s)}"
        )
        self.stream.write("\r\x1b[K" + self._bar)
        self.stream.flush()

    def close(self) -> None:
        if self._bar:
            self.stream.write("\n")
            self.stream.flush()


def _tensorboard_writer(out: str, start_chunk: int, cfg: TrainConfig):
    """A tensorboardX writer on OUT/tensorboard; a resumed run purges the events it redoes."""
    from tensorboardX import SummaryWriter

    purge = start_chunk * cfg.iterations_per_chunk * cfg.steps_per_iteration or None
    return SummaryWriter(os.path.join(out, "tensorboard"), purge_step=purge)


def _tensorboard_write(writer, rec: dict) -> None:
    """Every numeric field of a metrics record as a scalar at x = env steps (per seed too)."""
    step = rec["env_steps"]
    for k, v in rec.items():
        if k in ("env_steps", "iteration"):
            continue
        if isinstance(v, int | float) and np.isfinite(v):
            writer.add_scalar(k, v, step)
    for i, v in enumerate(rec.get("episode_return_per_seed") or []):
        if v is not None:
            writer.add_scalar(f"episode_return_per_seed/{i}", v, step)
    writer.flush()


class _StopFlag:
    """SIGINT/SIGTERM finish the current chunk, checkpoint and exit cleanly."""

    def __init__(self):
        self.signal: int | None = None

    def __enter__(self):
        self._old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in self._old:
            signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signal is not None:  # second signal: give up now
            raise KeyboardInterrupt
        self.signal = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def run(
    cfg: TrainConfig,
    out: str | None = None,
    *,
    resume: bool = False,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
    tensorboard: bool = False,
    devices: int | None = None,
) -> dict:
    """Trains `cfg`, writing OUT/config.json, metrics.jsonl, checkpoints/ and actors.msgpack
    (and OUT/tensorboard/ event files with `tensorboard`).

    Returns a summary dict (out, env_steps, final record, status). With `resume`, continues
    from OUT's last checkpoint and rewrites metrics.jsonl from there (same numbers as an
    uninterrupted run). Progress goes to `log` (default: stdout, with a progress bar when
    stdout is a terminal, plain lines otherwise). `devices` > 1 shards the seeds and envs over
    that many devices (mbca_jax.parallel); None uses as many of them as the batch divides into.
    """
    bar = _ProgressBar(sys.stdout) if log is None and not quiet and sys.stdout.isatty() else None
    log = log or (bar.line if bar else (lambda s: print(s, flush=True)))
    say = (lambda s: None) if quiet else log
    out = out or default_out(cfg)
    num_devices = _num_devices(cfg, devices)
    _prepare_out(cfg, out, resume)
    trainer = make_trainer(cfg)
    if num_devices > 1:
        trainer = parallel.shard_trainer(trainer, parallel.make_mesh(cfg, num_devices))
    metrics_path = os.path.join(out, "metrics.jsonl")
    ckpt = Checkpointer(os.path.join(out, "checkpoints"), keep=cfg.keep_checkpoints)

    t0 = time.time()
    key = jax.random.PRNGKey(cfg.seed)
    start_chunk = 0
    records: list[str] = []
    if not resume:
        ts = trainer.init_seeds(key)
    else:
        last = ckpt.latest()
        if last is None:
            ckpt.close()
            raise RunError(f"--resume {out}: no checkpoint to resume from")
        try:  # into the abstract state: nothing is compiled before the checkpoint is checked
            ts = ckpt.restore(last, jax.eval_shape(trainer.init_seeds, key))
        except (ValueError, KeyError, TypeError) as e:
            ckpt.close()  # orbax's background threads, before the process exits
            raise RunError(
                f"--resume {out}: checkpoint {last} does not fit its config.json ({e})"
            ) from None
        start_chunk = last + 1
        if os.path.exists(metrics_path):
            with open(metrics_path) as f:
                keep_iter = start_chunk * cfg.iterations_per_chunk
                records = [
                    ln for ln in f if ln.strip() and json.loads(ln)["iteration"] <= keep_iter
                ]
        with open(metrics_path, "w") as f:
            f.writelines(records)
        say(f"resuming {out} at chunk {start_chunk}/{cfg.num_chunks}")

    env = trainer.env
    say(
        f"{cfg.env} {len(env.agent_joints)} agents ({', '.join(agent_labels(env))})"
        f", credit={cfg.credit}"
        + ("" if cfg.credit == "shared" else f" semivalue={cfg.semivalue} samples={cfg.samples}")
        + f", {cfg.seeds} seed(s) x {cfg.num_envs} envs, {cfg.num_iterations} iterations"
        f" of {cfg.steps_per_iteration} steps -> {cfg.num_iterations * cfg.steps_per_iteration:,}"
        f" env steps per seed, PPO {cfg.ppo_minibatches} minibatches x {cfg.ppo_epochs} epochs"
        f"; out={out}" + (f"; {num_devices} devices" if num_devices > 1 else "")
    )
    for note in cfg.advice(env.n_agents):
        say(f"note: {note}")
    tc = time.time()
    compiled = trainer.chunk.lower(ts).compile()
    compile_s = time.time() - tc
    say(f"compiled one chunk ({cfg.iterations_per_chunk} iterations) in {compile_s:.1f} s")

    status = "completed"
    rec: dict = {}
    steps_per_chunk = cfg.steps_per_iteration * cfg.iterations_per_chunk * cfg.seeds
    run_t0 = time.time()
    writer = _tensorboard_writer(out, start_chunk, cfg) if tensorboard else None
    with _StopFlag() as stop, open(metrics_path, "a") as mf:
        for c in range(start_chunk, cfg.num_chunks):
            tc = time.time()
            new_ts, m = compiled(ts)
            m = jax.device_get(m)
            dt = time.time() - tc
            bad = _first_nonfinite(m)
            if bad is not None:
                status = f"non-finite values in phase '{bad}' at chunk {c}"
                log(
                    f"error: {status}; stopping. The last good checkpoint "
                    f"({ckpt.latest()}) is kept in {ckpt.directory}"
                )
                break
            ts = new_ts
            rec = _chunk_record(cfg, m, c)
            rec["steps_per_sec"] = steps_per_chunk / dt
            rec["wall_time"] = time.time() - t0
            if c == start_chunk:
                rec["compile_s"] = compile_s
            mf.write(json.dumps(rec) + "\n")
            mf.flush()
            if writer is not None:
                _tensorboard_write(writer, rec)
            if (c + 1) % cfg.checkpoint_every == 0 or c == cfg.num_chunks - 1 or stop.signal:
                ckpt.save(c, ts)
            done_chunks = c + 1 - start_chunk
            eta = (time.time() - run_t0) / done_chunks * (cfg.num_chunks - c - 1)
            ret = rec["episode_return"]
            say(
                f"[{c + 1}/{cfg.num_chunks}] steps {rec['env_steps']:,}  return "
                + (f"{ret:8.1f}" if ret is not None else "     n/a")
                + f"  reward/step {rec['mean_reward']:.3f}  |a| {rec['mean_abs_action']:.3f}"
                f"  critic {rec['critic_loss']:.3g}"
                f"  {rec['steps_per_sec']:,.0f} steps/s  ETA {_fmt_eta(eta)}"
            )
            if bar is not None:
                bar.show(c + 1, cfg.num_chunks, eta)
            if stop.signal:
                status = f"interrupted by signal {stop.signal}"
                if ckpt.latest() != c:
                    ckpt.save(c, ts)
                log(f"{status}: checkpoint {c} saved; continue with --resume {out}")
                break
    ckpt.close()
    if writer is not None:
        writer.close()
    if bar is not None:
        bar.close()
    save_actors(out, ts)
    return {"out": out, "status": status, "final": rec, "compile_s": compile_s}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from mbca_jax.cache import enable_compile_cache
    from mbca_jax.config import build_parser

    enable_compile_cache()

    parser = build_parser()
    if "--distributed" in argv:  # before anything touches a JAX backend (config checks do)
        parallel.initialize_distributed()
    if "--resume" in argv or any(a.startswith("--resume=") for a in argv):
        ns = parser.parse_args(argv)
        try:
            cfg = load_run_config(ns.resume)
            if ns.total_steps is not None:
                cfg = dataclasses.replace(cfg, total_steps=ns.total_steps)
            cfg.validate()
        except (RunError, ConfigError) as e:
            parser.error(str(e))
        given = [
            f.name
            for f in dataclasses.fields(TrainConfig)
            if getattr(ns, f.name) is not None and f.name not in ("total_steps", "out")
        ]
        if given:
            parser.error(f"--resume uses the run's own config.json; drop {given}")
        out, resume = ns.resume, True
    else:
        cfg, ns = parse_args(argv)
        out, resume = cfg.out, False
    try:
        result = run(
            cfg, out, resume=resume, quiet=ns.quiet, tensorboard=ns.tensorboard, devices=ns.devices
        )
    except RunError as e:
        parser.error(str(e))
    print(
        f"{result['status']}: {result['out']} (metrics.jsonl, checkpoints/, actors.msgpack)",
        flush=True,
    )
    return (
        0 if result["status"] in ("completed",) or result["status"].startswith("interrupted") else 1
    )


if __name__ == "__main__":
    sys.exit(main())
