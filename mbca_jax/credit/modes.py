"""Credit modes: how the trainer turns one global reward into each agent's advantage.

A `CreditMode` has one interface, whatever it learns:

    params = mode.init(key)                      its learned functions ({} when none)
    loss   = mode.fit_loss(ts)                   (params, minibatch) -> (loss, info), or None
    adv    = mode.advantage(ts, key, d, value)   (B, N) per-agent advantages (Alg. 1 l. 8-13)
    mode.needs                                   the data its extensions need derived

`make` builds the configured mode once from the credit's base and extensions
(`credit_extensions.from_config`):

    model  (MB-*)       the semivalue of v(C) = f_r(s, ã) + γ V(s + f_s(s, ã))
    q      (Q-Shapley)  the semivalue of v(C) = Q(s, ã)
    shared (MAPPO)      every agent gets the shared GAE advantage

The options beyond the paper are pieces composed onto a mode, each a small function that its
extension (`credit_extensions`) applies:
`observed_grand` (v(N) := the observed λ-return), `with_trace` (the λ-trace added to v(N)),
`on_gae` (MAPPO's advantage plus the semivalue's deviation from the team mean),
the model's `horizon` and `termination` rules (in `model_game`). With no option set, `make`
composes the paper's method and nothing else. Control arms for what the model's φ adds inside
`on_gae`: `ctrl_cost_advantage` (each agent's own control cost, no model),
`permuted_across_states` (φ of other states) and `oracle_game` (the simulator's own v(C)).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mbca_jax.credit import extensions as ext_lib
from mbca_jax.credit import games as credit_lib
from mbca_jax.credit.semivalues import semivalue_p
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.learn.train_state import Derived, TrainState

Array = jax.Array
ValueFn = Callable[[Array], Array]  # V(s): (..., S) -> (...), raw returns
CoalitionValueFn = Callable[[Array, Array, Any, Array], Array]  # (s, a, extra, masks) -> (K, b)
AdvantageFn = Callable[[TrainState, Array, Derived, ValueFn], Array]  # -> (B, N)
LossFn = Callable[[Any, dict], tuple[Array, dict]]

__all__ = [
    "CreditMode",
    "Game",
    "make",
    "model_game",
    "q_game",
    "oracle_game",
    "observed_grand",
    "semivalue_advantage",
    "with_trace",
    "on_gae",
    "shared_advantage",
    "ctrl_cost_advantage",
    "permuted_across_states",
    "model_stats",
]


class CreditMode(NamedTuple):
    """One credit mode: what it learns each iteration and how it credits the agents."""

    init: Callable[[Array], dict]  # key -> parameters of its learned functions ({} for none)
    fit_loss: Callable[[TrainState], LossFn] | None  # ts -> minibatch loss; None: no fit
    advantage: AdvantageFn  # (ts, key, d, V) -> (B, N), before advantage normalisation
    # what the iteration derives for it beyond the paper's data (algorithm.prepare)
    needs: ext_lib.DataNeeds = ext_lib.DataNeeds()


class Game(NamedTuple):
    """The cooperative game of a batch of states: its coalition values and the per-state data
    they need (`extra`, a pytree with leading axis B)."""

    values: Callable[[TrainState, ValueFn], CoalitionValueFn]
    extra: Callable[[Derived], dict]


def model_stats(ts: TrainState, target: norm.RunningStats) -> nets.ModelStats:
    """The normalisers of a learned function of (s, a): the state's running statistics in,
    `target`'s out."""
    return nets.ModelStats(
        state=nets.Normalizer(ts.state_stats.mean, norm.std(ts.state_stats)),
        target=nets.Normalizer(target.mean, norm.std(target)),
    )


def _extra(d: Derived) -> dict:
    return {"not_terminal": d.not_terminal, "default": d.a_default, "horizon": d.horizon}


# -- the learned functions ---------------------------------------------------------------------
def _model_init(cfg: Any, env: Any) -> Callable[[Array], dict]:
    s_dim, n, a_dim = env.state_dim, env.n_agents, env.act_dim

    def init(key: Array) -> dict:
        kd, kr = jax.random.split(key)
        return {
            "dynamics": nets.dynamics_init(kd, s_dim, n, a_dim, cfg.dynamics_hidden),
            "reward": nets.reward_init(kr, s_dim, n, a_dim, cfg.reward_hidden),
        }

    return init


def _model_loss(ts: TrainState) -> LossFn:
    """f_s and f_r regression (Alg. 1 lines 5-7), each in its target's normalised units."""
    dstats, rstats = model_stats(ts, ts.delta_stats), model_stats(ts, ts.reward_stats)

    def loss(params: Any, mb: dict) -> tuple[Array, dict]:
        pred = nets.dynamics_apply(params["dynamics"], mb["s"], mb["a"], dstats)
        l_s = jnp.mean(jnp.square((pred - mb["delta"]) / dstats.target.std))
        pr = nets.reward_apply(params["reward"], mb["s"], mb["a"], rstats)
        l_r = jnp.mean(jnp.square((pr - mb["r"]) / rstats.target.std))
        return l_s + l_r, {"model_loss_state": l_s, "model_loss_reward": l_r}

    return loss


def _q_init(cfg: Any, env: Any) -> Callable[[Array], dict]:
    s_dim, n, a_dim = env.state_dim, env.n_agents, env.act_dim
    return lambda key: {"q": nets.q_init(key, s_dim, n, a_dim, cfg.q_hidden)}


def _q_loss(ts: TrainState) -> LossFn:
    """Q regression on λ-returns, like f_r: normalised state in, normalised λ-return out."""
    qstats = model_stats(ts, ts.return_stats)

    def loss(params: Any, mb: dict) -> tuple[Array, dict]:
        q = nets.q_apply(params["q"], mb["s"], mb["a"], qstats)
        l_q = jnp.mean(jnp.square((q - mb["ret"]) / qstats.target.std))
        return l_q, {"q_loss": l_q}

    return loss


# -- games ----------------------------------------------------------------------------------
def model_game(
    gamma: float, horizon: int = 1, termination: str = "observed", env=None, bootstrap: bool = True
) -> Game:
    """v(C) = f_r(s, ã) + γ V(s + f_s(s, ã)) (the paper; `credit.model_coalition_values`);
    without `bootstrap`, f_r(s, ã) alone (`--credit-bootstrap none`).

    horizon H > 1: the model rolls on H - 1 more steps with the recorded actions
    (`credit.model_rollout_coalition_values`). termination "model": each coalition's bootstrap
    is cut where its own predicted state breaks `env.healthy_state`, not the recorded end."""
    predicted = termination == "model"

    def values(ts: TrainState, value: ValueFn) -> CoalitionValueFn:
        dstats, rstats = model_stats(ts, ts.delta_stats), model_stats(ts, ts.reward_stats)
        f_r = lambda s, a: nets.reward_apply(ts.model["reward"], s, a, rstats)
        f_s = lambda s, a: nets.dynamics_apply(ts.model["dynamics"], s, a, dstats)
        if horizon > 1:
            return lambda s, a, x, masks: credit_lib.model_rollout_coalition_values(
                f_r, f_s, value, s, a, masks, gamma, *x["horizon"], x["default"]
            )
        return lambda s, a, x, masks: credit_lib.model_coalition_values(
            f_r, f_s, value, s, a, masks, gamma,
            None if predicted else x["not_terminal"],
            x["default"],
            env.healthy_state if predicted else None,
            bootstrap,
        )  # fmt: skip

    return Game(values, _extra)


def q_game() -> Game:
    """v(C) = Q(s, ã) (Q-Shapley; `credit.q_coalition_values`)."""

    def values(ts: TrainState, value: ValueFn) -> CoalitionValueFn:
        qstats = model_stats(ts, ts.return_stats)
        q = lambda s, a: nets.q_apply(ts.model["q"], s, a, qstats)
        return lambda s, a, x, masks: credit_lib.q_coalition_values(q, s, a, masks, x["default"])

    return Game(values, _extra)


def oracle_game(env: Any, gamma: float, bootstrap: bool) -> Game:
    """v(C) = r(s, ã), the simulator's own reward for one step from the recorded env state with
    coalition C's actions ã (the others at the default), plus γ (1 - term) V(s'(ã)) with the
    bootstrap: what a perfect model would give (`--credit-control oracle`; no learned model).
    The K coalitions of a batch of states step one after another (lax.map), each vmapped
    over the states."""
    v_step = jax.vmap(env.step)

    def values(ts: TrainState, value: ValueFn) -> CoalitionValueFn:
        def fn(s: Array, a: Array, x: dict, masks: Array) -> Array:
            def one(mask: Array) -> Array:  # (b, N) -> (b,)
                a_tilde = credit_lib.mask_actions(a, mask[None], x["default"])[0]
                new = v_step(x["env_state"], a_tilde)
                if not bootstrap:
                    return new.reward
                live = 1.0 - new.terminated.astype(jnp.float32)
                return new.reward + gamma * live * value(new.next_global_obs)

            return jax.lax.map(one, masks)

        return fn

    return Game(values, lambda d: {**_extra(d), "env_state": d.env_state})


def observed_grand(game: Game) -> Game:
    """The same game with v(N) := the observed λ-return `d.ret` (beyond the paper;
    `credit.with_observed_grand`)."""
    values = lambda ts, value: credit_lib.with_observed_grand(game.values(ts, value))
    return Game(values, lambda d: {**game.extra(d), "grand": d.ret})


# -- advantages -----------------------------------------------------------------------------
def semivalue_advantage(game: Game, p: Array, samples: int, chunk: int = 0) -> AdvantageFn:
    """Each agent's semivalue (size distribution p (n,)) of `game` at every state, exact
    (samples 0) or from `samples` coalitions per agent (paper Alg. 1 lines 8-13)."""

    def advantage(ts: TrainState, key: Array, d: Derived, value: ValueFn) -> Array:
        values = game.values(ts, value)
        return credit_lib.semivalue_credit(
            values, key, d.s, d.a_env, game.extra(d), p, samples, chunk
        )

    return advantage


def with_trace(advantage: AdvantageFn, weight: float) -> AdvantageFn:
    """`advantage` plus `weight` times the observed λ-trace `d.trace` (B,) for every agent.
    As part of v(N) (weight p_(n-1)): v(N) enters agent i's semivalue only as v((N \\ i) ∪ i),
    the exact semivalue's change, added in full also when coalitions are sampled (its
    expectation there). Shared (weight 1): every agent gets the whole trace."""

    def traced(ts: TrainState, key: Array, d: Derived, value: ValueFn) -> Array:
        return advantage(ts, key, d, value) + weight * d.trace[:, None]

    return traced


def on_gae(advantage: AdvantageFn, beta: float) -> AdvantageFn:
    """MAPPO's shared GAE advantage plus `beta` times each agent's `advantage` (B, N) relative
    to the team's mean (beyond the paper): A_i = A^GAE + β (φ_i - (1/n) Σ_j φ_j). The team's
    total is MAPPO's, n A^GAE; the semivalue only moves credit between agents."""

    def mixed(ts: TrainState, key: Array, d: Derived, value: ValueFn) -> Array:
        phi = advantage(ts, key, d, value)
        return d.gae_adv[:, None] + beta * (phi - jnp.mean(phi, axis=1, keepdims=True))

    return mixed


def ctrl_cost_advantage(ctrl_cost_weight: float) -> AdvantageFn:
    """Each agent's own control cost c_i = -w Σ_k a_ik² (B, N) of the applied actions `d.a_env`
    (B, N, A; clipped, unused slots zero) and the task's weight w: the additive per-agent term of
    the reward, with no model. The control arm of `on_gae` (`--credit-control ctrl-cost`)."""

    def advantage(ts: TrainState, key: Array, d: Derived, value: ValueFn) -> Array:
        return -ctrl_cost_weight * jnp.sum(jnp.square(d.a_env), axis=-1)

    return advantage


def permuted_across_states(advantage: AdvantageFn) -> AdvantageFn:
    """`advantage` (B, N) with its rows permuted at random (a fresh permutation per call): every
    agent gets its credit of another state of the batch, the same values and size, but no
    information about the state it acted in (`--credit-control noise`). The inner advantage
    sees the same key as without the permutation."""

    def permuted(ts: TrainState, key: Array, d: Derived, value: ValueFn) -> Array:
        phi = advantage(ts, key, d, value)
        return phi[jax.random.permutation(jax.random.fold_in(key, 1), phi.shape[0])]

    return permuted


def shared_advantage(n: int) -> AdvantageFn:
    """MAPPO: the shared GAE advantage (B,) broadcast to every agent (B, N)."""
    return lambda ts, key, d, value: jnp.broadcast_to(d.gae_adv[:, None], (d.gae_adv.shape[0], n))


def make(cfg: Any, env: Any) -> CreditMode:
    """The credit mode of `cfg` on `env`: its base and extensions
    (`credit_extensions.from_config`, checked there) composed; the one place the trainer reads
    the credit. A `Control` of ctrl-cost or oracle replaces the semivalue's game (no model is
    fitted); every other extension applies itself in order, the game's before the
    advantage's."""
    base, exts = ext_lib.from_config(cfg)
    n = env.n_agents
    if isinstance(base, ext_lib.Shared):
        return CreditMode(lambda key: {}, None, shared_advantage(n), ext_lib.data_needs(exts))
    p = semivalue_p(cfg.semivalue, n)
    ctx = {"p": p, "n": n}
    control = next((e.kind for e in exts if isinstance(e, ext_lib.Control)), None)
    if control == "ctrl-cost":  # model-free: nothing to fit
        advantage = ctrl_cost_advantage(env.task.ctrl_cost_weight)
        init, fit_loss = (lambda key: {}), None
    else:
        if control == "oracle":  # the simulator values the coalitions: nothing to fit
            opts = ext_lib.model_game_options(exts)
            game, init, fit_loss = oracle_game(env, cfg.gamma, opts.bootstrap), (lambda k: {}), None
        elif isinstance(base, ext_lib.Paper):
            opts = ext_lib.model_game_options(exts)
            game = model_game(cfg.gamma, opts.horizon, opts.termination, env, opts.bootstrap)
            init, fit_loss = _model_init(cfg, env), _model_loss
        else:
            init, fit_loss, game = _q_init(cfg, env), _q_loss, q_game()
        for ext in exts:
            game = ext.game(game, ctx)
        advantage = semivalue_advantage(game, p, cfg.num_samples, cfg.credit_chunk)
    for ext in exts:
        advantage = ext.advantage(advantage, ctx)
    return CreditMode(init, fit_loss, advantage, ext_lib.data_needs(exts))
