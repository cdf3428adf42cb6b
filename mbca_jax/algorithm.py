"""The algorithm: paper Algorithm 1 as pure functions of a static `Setup` and a TrainState.

    iteration(setup, ts):                                                    (Alg. 1 line)
      batch   = collect(setup, ts, key)       T sampled steps of E envs                4
      ts, d   = prepare(setup, ts, batch)     normalisers, V, GAE, λ-returns           4
      ts      = fit_model(setup, ts, key, d)  the credit mode's f_s, f_r or Q        5-7
      adv     = credit(setup, ts, key, d)     (B, N) per-agent advantages           8-13
      ts      = update_actors(setup, ts, ...) PPO-clip, all N actors vmapped       14-16
      ts      = update_critic(setup, ts, ...) V regression on λ-returns            17-18
    chunk(setup, ts) = lax.scan(iteration, ts, length=iterations_per_chunk)
    make_trainer(cfg) = these bound to one setup, seeds vmapped, chunk jitted

How credit is assigned (model, q, shared and the options beyond the paper) is the
`credit_modes.CreditMode` in the setup; the loop around the chunks (logging, checkpoints,
resume) is `mbca_jax.run.runner`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mbca_jax.config import TrainConfig
from mbca_jax.credit import games as credit_lib
from mbca_jax.credit import modes as credit_modes
from mbca_jax.envs import EnvState, MultiAgentEnv
from mbca_jax.kernels import actor_step as fused_actor_step
from mbca_jax.kernels import critic_step as fused_critic_step
from mbca_jax.kernels.fit import B1, B2, EPS
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.learn import ppo, rollout
from mbca_jax.learn.rollout import Batch
from mbca_jax.learn.train_state import Derived, TrainState

Array = jax.Array

__all__ = [
    "Setup",
    "Trainer",
    "make_setup",
    "make_trainer",
    "init",
    "collect",
    "prepare",
    "fit_model",
    "credit",
    "update_actors",
    "update_critic",
    "iteration",
    "chunk",
    "PHASES",
]

PHASES = ("collect", "model fit", "credit", "actor", "critic")


class Setup(NamedTuple):
    """What one configuration fixes before anything is traced (static under jit)."""

    cfg: TrainConfig
    env: MultiAgentEnv
    act_mask: Array  # (N, A) 1 where an action slot drives a joint
    mode: credit_modes.CreditMode
    actor_tx: optax.GradientTransformation
    critic_tx: optax.GradientTransformation
    model_tx: optax.GradientTransformation


def make_setup(cfg: TrainConfig, env: MultiAgentEnv) -> Setup:
    """The setup of a validated `cfg` on its robot `env`."""
    adam = lambda lr: optax.adam(lr, b1=B1, b2=B2, eps=EPS)  # the fused steps' constants too
    clipped_adam = lambda lr: optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam(lr))
    return Setup(
        cfg=cfg,
        env=env,
        act_mask=jnp.asarray(env.action_mask, jnp.float32),
        mode=credit_modes.make(cfg, env),
        actor_tx=clipped_adam(cfg.actor_lr),
        critic_tx=clipped_adam(cfg.critic_lr),
        model_tx=adam(cfg.model_lr),
    )


def _finite(tree: Any) -> Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


def _flat(x: Array) -> Array:
    """(T, E, ...) -> (T*E, ...), also for zero-size arrays (MJX data has some)."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def _critic_input(cfg: TrainConfig, ts: TrainState, s: Array) -> Array:
    """What the critic sees of states s (..., S): normalised by their running statistics."""
    return norm.normalize(ts.state_stats, s) if cfg.obs_norm else s


def value(setup: Setup, ts: TrainState, critic: Any, s: Array) -> Array:
    """V(s) (..., S) -> (...) in raw returns: the critic on the normalised state (and, with
    `value_norm`, its output mapped from the λ-returns' normalised units)."""
    cfg = setup.cfg
    v = nets.critic_apply(critic, _critic_input(cfg, ts, s))
    if cfg.value_norm:
        v = v * norm.std(ts.return_stats) + ts.return_stats.mean
    return v


# -- init --------------------------------------------------------------------------------------
def _stagger(env: MultiAgentEnv, env_state: EnvState, key: Array) -> EnvState:
    """Start every env (E,) at a random point of its time limit, so episodes end at all times
    (not all E together). Each env's first, shortened episode is left out of the return
    statistics (TrainState.full_episode)."""
    (num_envs,) = env_state.step_count.shape
    offset = jax.random.randint(key, (num_envs,), 0, env.episode_length, dtype=jnp.int32)
    return env_state.replace(step_count=offset)


def init(setup: Setup, key: Array) -> TrainState:
    """One seed's initial TrainState."""
    cfg, env = setup.cfg, setup.env
    n, o, a_dim, s_dim = env.n_agents, env.obs_dim, env.act_dim, env.state_dim
    k_actor, k_critic, k_model, k_env, k_stagger, key = jax.random.split(key, 6)
    actor = nets.actor_init(k_actor, n, o, a_dim, cfg.actor_hidden, init_log_std=cfg.init_log_std)
    critic = nets.critic_init(k_critic, s_dim, cfg.critic_hidden)
    model = setup.mode.init(k_model)
    env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
    return TrainState(
        actor=actor,
        actor_opt=setup.actor_tx.init(actor),
        critic=critic,
        critic_opt=setup.critic_tx.init(critic),
        model=model,
        model_opt=setup.model_tx.init(model),
        obs_stats=norm.init_stats((n, o)),
        state_stats=norm.init_stats((s_dim,)),
        delta_stats=norm.init_stats((s_dim,)),
        reward_stats=norm.init_stats(()),
        return_stats=norm.init_stats(()),
        env=_stagger(env, env_state, k_stagger),
        full_episode=jnp.zeros((cfg.num_envs,), bool),
        key=key,
        iteration=jnp.zeros((), jnp.int32),
    )


# -- the phases of one iteration ---------------------------------------------------------------
def collect(setup: Setup, ts: TrainState, key: Array) -> tuple[tuple[EnvState, Array], Batch]:
    """T sampled steps of the E envs (Alg. 1 line 4; `rollout.collect`)."""
    cfg = setup.cfg
    return rollout.collect(
        setup.env, ts.actor, ts.obs_stats, ts.env, ts.full_episode, key,
        length=cfg.rollout_length, obs_norm=cfg.obs_norm, fixed_std=cfg.fixed_std,
        keep_state=setup.mode.needs.env_state,
    )  # fmt: skip


def _trace(
    cfg: TrainConfig, lam: float, batch: Batch, values: Array, next_values: Array
) -> Array | None:
    """γλ(1 - cut_t) A^λ_{t+1} = A^λ_t - δ_t (the credit's `Trace` λ), flattened (B,): the
    observed trace beyond the one-step value; None without it (λ = 0)."""
    if lam <= 0:
        return None
    lam_adv, _ = ppo.gae(
        batch.reward, values, next_values, batch.terminated, batch.truncated, cfg.gamma, lam
    )
    one_step = ppo.td_errors(batch.reward, values, next_values, batch.terminated, cfg.gamma)
    return _flat(lam_adv - one_step)


def _default_actions(mean_default: bool, batch: Batch, act_mask: Array) -> Array | None:
    """(B, N, A) actions of agents outside a coalition: the policies' means (the credit's
    `MeanDefault`), or None for the paper's zeros."""
    if not mean_default:
        return None
    return jnp.clip(_flat(batch.mean), -1.0, 1.0) * act_mask


def _horizon(h: int, applied: Array, batch: Batch) -> tuple[Array, ...] | None:
    """The recorded future of each state for an H-step model rollout (`credit.horizon_data`,
    flattened; the credit's `Horizon`), or None for the paper's one-step model (h = 1)."""
    if h <= 1:
        return None
    data = credit_lib.horizon_data(applied, batch.terminated, batch.truncated, h)
    return tuple(_flat(x) for x in data)


def prepare(setup: Setup, ts: TrainState, batch: Batch) -> tuple[TrainState, Derived]:
    """Flattened transitions, normaliser updates, V, GAE and λ-returns (Alg. 1 line 4)."""
    cfg, act_mask = setup.cfg, setup.act_mask
    s, s_next = _flat(batch.state), _flat(batch.next_state)
    applied = jnp.clip(batch.action, -1.0, 1.0) * act_mask  # (T, E, N, A): what the env applied
    delta = s_next - s
    r = _flat(batch.reward)
    # Normalisers: updated with this batch before any fit (the actors' inputs were normalised
    # with the previous stats at collection and are stored as such).
    ts = ts.replace(
        state_stats=norm.update_stats(ts.state_stats, s, axes=(0,)),
        delta_stats=norm.update_stats(ts.delta_stats, delta, axes=(0,)),
        reward_stats=norm.update_stats(ts.reward_stats, r, axes=(0,)),
    )
    values = value(setup, ts, ts.critic, batch.state)  # (T, E)
    next_values = value(setup, ts, ts.critic, batch.next_state)
    gae_adv, returns = ppo.gae(
        batch.reward, values, next_values, batch.terminated, batch.truncated,
        cfg.gamma, cfg.gae_lambda,
    )  # fmt: skip
    ts = ts.replace(return_stats=norm.update_stats(ts.return_stats, _flat(returns), axes=(0,)))
    d = Derived(
        s=s,
        a_env=_flat(applied),
        delta=delta,
        r=r,
        ret=_flat(returns),
        gae_adv=_flat(gae_adv),
        trace=_trace(cfg, setup.mode.needs.trace_lambda, batch, values, next_values),
        not_terminal=1.0 - _flat(batch.terminated).astype(jnp.float32),
        a_default=_default_actions(setup.mode.needs.mean_default, batch, act_mask),
        horizon=_horizon(setup.mode.needs.horizon, applied, batch),
        env_state=None if batch.env_state is None else jax.tree.map(_flat, batch.env_state),
    )
    return ts, d


def _fit(tx, loss_fn, carry, mb):
    """One optimizer step of `loss_fn` (params, minibatch) -> (loss, info) on `mb`."""
    params, opt = carry
    (_, info), g = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
    upd, opt = tx.update(g, opt, params)
    return (optax.apply_updates(params, upd), opt), info


def fit_model(setup: Setup, ts: TrainState, key: Array, d: Derived) -> tuple[TrainState, dict]:
    """The credit mode's learned functions, `model_fit_schedule` epochs x minibatches (Alg. 1
    lines 5-7); nothing for a mode without one (MAPPO)."""
    if setup.mode.fit_loss is None:
        return ts, {}
    update = functools.partial(_fit, setup.model_tx, setup.mode.fit_loss(ts))
    data = {"s": d.s, "a": d.a_env, "delta": d.delta, "r": d.r, "ret": d.ret}
    epochs, minibatches = setup.cfg.model_fit_schedule
    (params, opt), info = ppo.minibatch_epochs(
        key, data, epochs, minibatches, update, (ts.model, ts.model_opt)
    )
    return ts.replace(model=params, model_opt=opt), info


def credit(setup: Setup, ts: TrainState, key: Array, d: Derived) -> tuple[Array, Array]:
    """Per-agent advantages (B, N) of the credit mode (Alg. 1 lines 8-13), normalised with
    `adv_norm` (per agent or for the team: `adv_norm_scope`), and their mean |.| before
    normalisation."""
    adv = setup.mode.advantage(ts, key, d, lambda s: value(setup, ts, ts.critic, s))
    credit_abs = jnp.mean(jnp.abs(adv))
    if setup.cfg.adv_norm:
        adv = ppo.normalize_advantages(adv, axis=0, scope=setup.cfg.adv_norm_scope)
    return adv, credit_abs


def _actor_loss(setup: Setup, params: nets.ActorParams, mb: dict) -> tuple[Array, dict]:
    cfg = setup.cfg
    log_std = nets.actor_log_std(params, cfg.fixed_std)
    mean = nets.actor_apply(params, mb["obs"])
    logp = ppo.gaussian_log_prob(mean, log_std, mb["action"], setup.act_mask)
    ent = ppo.gaussian_entropy(log_std, setup.act_mask)
    loss, info = ppo.ppo_actor_loss(
        logp, mb["logp"], mb["adv"], cfg.clip_eps, ent, cfg.entropy_coef
    )
    return loss, {
        "actor_loss": loss,
        **{k: info[k] for k in ("approx_kl", "clip_fraction", "entropy")},
    }


def update_actors(
    setup: Setup, ts: TrainState, key: Array, batch: Batch, adv: Array
) -> tuple[TrainState, dict]:
    """PPO-clip update of every actor with its own credit (Alg. 1 lines 14-16). With
    `actor_warmup_iterations`, the actors are kept as they were for the first iterations."""
    cfg = setup.cfg
    data = {
        "obs": _flat(batch.obs),
        "action": _flat(batch.action),
        "logp": _flat(batch.log_prob),
        "adv": adv,
    }
    if cfg.fit_kernels == "pallas":
        (actor, actor_opt), info = fused_actor_step.actor_epochs(
            key, data, ts.actor, ts.actor_opt, setup.act_mask, num_epochs=cfg.ppo_epochs,
            num_minibatches=cfg.ppo_minibatches, clip_eps=cfg.clip_eps,
            entropy_coef=cfg.entropy_coef, lr=cfg.actor_lr, max_grad_norm=cfg.max_grad_norm,
            fixed_std=cfg.fixed_std,
        )  # fmt: skip
    else:
        update = functools.partial(_fit, setup.actor_tx, functools.partial(_actor_loss, setup))
        (actor, actor_opt), info = ppo.minibatch_epochs(
            key, data, cfg.ppo_epochs, cfg.ppo_minibatches, update, (ts.actor, ts.actor_opt)
        )
    if cfg.actor_warmup_iterations > 0:
        hold = ts.iteration < cfg.actor_warmup_iterations
        keep = lambda old, new: jax.tree.map(lambda a, b: jnp.where(hold, a, b), old, new)
        actor, actor_opt = keep(ts.actor, actor), keep(ts.actor_opt, actor_opt)
    return ts.replace(actor=actor, actor_opt=actor_opt), info


def _critic_loss(setup: Setup, ts: TrainState, critic: Any, mb: dict) -> tuple[Array, dict]:
    pred, ret = value(setup, ts, critic, mb["s"]), mb["ret"]
    if setup.cfg.value_norm:  # in the critic's own (normalised) units
        pred, ret = pred / norm.std(ts.return_stats), ret / norm.std(ts.return_stats)
    loss = ppo.value_loss(pred, ret)
    return loss, {"critic_loss": loss}


def update_critic(setup: Setup, ts: TrainState, key: Array, d: Derived) -> tuple[TrainState, dict]:
    """Critic regression on λ-returns (Alg. 1 lines 17-18)."""
    cfg = setup.cfg
    if cfg.fit_kernels == "pallas":  # the same loss on the critic's own inputs and units
        s = _critic_input(cfg, ts, d.s)
        ret = d.ret
        if cfg.value_norm:
            ret = (ret - ts.return_stats.mean) / norm.std(ts.return_stats)
        (critic, critic_opt), info = fused_critic_step.critic_epochs(
            key, s, ret, ts.critic, ts.critic_opt, num_epochs=cfg.critic_epochs,
            num_minibatches=cfg.ppo_minibatches, lr=cfg.critic_lr,
            max_grad_norm=cfg.max_grad_norm,
        )  # fmt: skip
        return ts.replace(critic=critic, critic_opt=critic_opt), info
    update = functools.partial(_fit, setup.critic_tx, functools.partial(_critic_loss, setup, ts))
    (critic, critic_opt), info = ppo.minibatch_epochs(
        key,
        {"s": d.s, "ret": d.ret},
        cfg.critic_epochs,
        cfg.ppo_minibatches,
        update,
        (ts.critic, ts.critic_opt),
    )
    return ts.replace(critic=critic, critic_opt=critic_opt), info


# -- one iteration -----------------------------------------------------------------------------
def _metrics(setup, ts, batch, adv, credit_abs, model_info, actor_info, critic_info) -> dict:
    """One iteration's metrics (scalars), with a finiteness flag per phase."""
    env, act_mask = setup.env, setup.act_mask
    done = (batch.done & batch.full_episode).astype(jnp.float32)
    a_real = jnp.abs(jnp.clip(batch.action, -1.0, 1.0)) * act_mask
    nan = jnp.float32(jnp.nan)
    below, above = env.height_outside(batch.next_state)
    return {
        "episode_return_sum": jnp.sum(batch.episode_return * done),
        "episodes": jnp.sum(done),
        "mean_reward": jnp.mean(batch.reward),
        # Ant's healthy reward alone earns ~1 per step standing still: forward motion on its
        # own says whether the robot walks.
        "mean_forward_reward": jnp.mean(
            env.forward_reward(batch.reward, batch.action, batch.terminated)
        ),
        # Episodes ended per env step by the torso below / above the healthy range (Ant: a
        # fall, or leaving the range upwards); 0 for a task without one.
        "terminated_below": jnp.mean(batch.terminated & below),
        "terminated_above": jnp.mean(batch.terminated & above),
        # Episodes ended per env step by any termination (Hopper's and Walker2d's angle and
        # state ranges too): the steps that pay no healthy reward where the task says so.
        "terminated": jnp.mean(batch.terminated),
        "mean_abs_action": jnp.sum(a_real) / (jnp.sum(act_mask) * batch.reward.size),
        "credit_abs_mean": credit_abs,
        "policy_std": jnp.mean(jnp.exp(ts.actor.log_std)),
        **{k: model_info.get(k, nan) for k in ("model_loss_state", "model_loss_reward", "q_loss")},
        **critic_info,
        **actor_info,
        "finite_collect": _finite((batch.reward, batch.state)),
        "finite_model fit": _finite((ts.model, model_info)),
        "finite_credit": _finite(adv),
        "finite_actor": _finite((ts.actor, actor_info)),
        "finite_critic": _finite((ts.critic, critic_info)),
    }


def iteration(setup: Setup, ts: TrainState) -> tuple[TrainState, dict]:
    """One iteration of Algorithm 1 for one seed."""
    key, k_collect, k_model, k_credit, k_ppo, k_critic = jax.random.split(ts.key, 6)
    (env_state, full_episode), batch = collect(setup, ts, k_collect)
    ts = ts.replace(env=env_state, full_episode=full_episode, key=key)
    ts, d = prepare(setup, ts, batch)
    ts, model_info = fit_model(setup, ts, k_model, d)
    adv, credit_abs = credit(setup, ts, k_credit, d)
    ts, actor_info = update_actors(setup, ts, k_ppo, batch, adv)
    ts, critic_info = update_critic(setup, ts, k_critic, d)
    ts = ts.replace(
        obs_stats=norm.update_stats(ts.obs_stats, _flat(batch.raw_obs), axes=(0,)),
        iteration=ts.iteration + 1,
    )
    metrics = _metrics(setup, ts, batch, adv, credit_abs, model_info, actor_info, critic_info)
    return ts, metrics


def chunk(setup: Setup, ts: TrainState) -> tuple[TrainState, dict]:
    """`iterations_per_chunk` iterations of one seed in one lax.scan."""
    step = lambda c, _: iteration(setup, c)
    return jax.lax.scan(step, ts, None, length=setup.cfg.iterations_per_chunk)


# -- bound to one configuration ----------------------------------------------------------------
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


def make_trainer(cfg: TrainConfig, env: MultiAgentEnv | None = None) -> Trainer:
    """The algorithm's functions bound to `cfg`. Without `env`, `cfg` is validated and its
    robot built here; `env` is the robot of a `cfg` already validated with it
    (`env = cfg.checked_env()`, as `runner.run` does), used as it is. `fit_kernels="auto"` is
    decided here for this machine (`TrainConfig.on_this_machine`); `Trainer.config` says what
    runs."""
    if env is None:
        env = cfg.checked_env()
    cfg = cfg.on_this_machine()  # --fit-kernels auto (physics "auto" as the env was built)
    setup = make_setup(cfg, env)
    bind = lambda f: functools.partial(f, setup)
    init_seeds = lambda key: jax.vmap(bind(init))(jax.random.split(key, cfg.num_seeds))
    chunk_fn = jax.vmap(bind(chunk))
    return Trainer(
        config=cfg,
        env=env,
        init=bind(init),
        iteration=bind(iteration),
        # No buffer donation: the runner must still hold the last good state when a chunk
        # comes back non-finite (a donated input is deleted, on CPU too).
        chunk=jax.jit(chunk_fn),
        init_seeds=jax.jit(init_seeds),
        chunk_fn=chunk_fn,
        init_seeds_fn=init_seeds,
        value=lambda ts, s: value(setup, ts, ts.critic, s),
        phases={
            "collect": bind(collect),
            "prepare": bind(prepare),
            "model fit": bind(fit_model),
            "credit": bind(credit),
            "actor": bind(update_actors),
            "critic": bind(update_critic),
        },
    )
