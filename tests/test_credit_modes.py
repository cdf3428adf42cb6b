"""Credit modes (mbca_jax.credit.modes): one interface for model, q and shared, and the
options beyond the paper as pieces that compose onto it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax.config import TrainConfig
from mbca_jax.credit import games as credit_lib
from mbca_jax.credit import modes as credit_modes
from mbca_jax.credit import semivalues
from mbca_jax.credit.semivalues import semivalue_p
from mbca_jax.learn.train_state import Derived

B, N, A, S = 6, 3, 2, 5
CFG = TrainConfig(
    env="halfcheetah", partition="2x3", num_envs=4, rollout_length=4, model_minibatch_size=16
)


def _derived(key=0) -> Derived:
    k = jax.random.split(jax.random.PRNGKey(key), 5)
    return Derived(
        s=jax.random.normal(k[0], (B, S)),
        a_env=jax.random.uniform(k[1], (B, N, A), minval=-1, maxval=1),
        delta=jnp.zeros((B, S)),
        r=jnp.zeros(B),
        ret=jax.random.normal(k[2], (B,)),
        gae_adv=jax.random.normal(k[3], (B,)),
        trace=jax.random.normal(k[4], (B,)),
        not_terminal=jnp.ones(B),
        a_default=None,
        horizon=None,
    )


def _additive_game(weights: np.ndarray) -> credit_modes.Game:
    """A game whose v(C) is the sum of its members' actions times `weights` (N,): agent i's
    every semivalue is then its own term."""

    def values(ts, value):
        return lambda s, a, x, masks: jnp.einsum(
            "kbn,bn->kb", masks.astype(jnp.float32), a[..., 0] * weights
        )

    return credit_modes.Game(values, lambda d: {"default": d.a_default})


def test_semivalue_advantage_of_an_additive_game_is_each_agents_own_term():
    w = np.array([1.0, -2.0, 0.5], np.float32)
    d = _derived()
    for name in ("shapley", "banzhaf", "loo"):
        adv = credit_modes.semivalue_advantage(_additive_game(w), semivalues.weights(name, N), 0)
        got = adv(None, jax.random.PRNGKey(0), d, None)
        np.testing.assert_allclose(got, d.a_env[..., 0] * w, atol=1e-5)


def test_observed_grand_replaces_v_of_n_only():
    """v(N) becomes d.ret, every other coalition keeps the game's value: against a loop over
    all 2^N coalitions."""
    w = np.array([1.0, -2.0, 0.5], np.float32)
    d = _derived()
    game = credit_modes.observed_grand(_additive_game(w))
    assert set(game.extra(d)) == {"default", "grand"}
    masks = semivalues.all_coalitions(N)[:, None, :].repeat(B, axis=1)  # (K, B, N)
    got = game.values(None, None)(d.s, d.a_env, game.extra(d), masks)
    for k in range(masks.shape[0]):
        m = np.asarray(masks[k, 0])
        want = d.ret if m.all() else (np.asarray(d.a_env[..., 0]) * w * m).sum(-1)
        np.testing.assert_allclose(got[k], want, atol=1e-5)


def test_with_trace_adds_its_weight_of_the_trace_to_every_agent():
    d = _derived()
    base = lambda ts, key, d, value: jnp.arange(B * N, dtype=jnp.float32).reshape(B, N)
    got = credit_modes.with_trace(base, 0.25)(None, None, d, None)
    np.testing.assert_allclose(got, base(0, 0, d, 0) + 0.25 * np.asarray(d.trace)[:, None])


def test_on_gae_adds_each_agents_semivalue_deviation_from_the_team_mean():
    """On the additive game (φ_i = w_i a_i): A_i = A^GAE + β (w_i a_i - mean_j w_j a_j), and
    the team's total is n A^GAE."""
    w = np.array([1.0, -2.0, 0.5], np.float32)
    d = _derived()
    adv = credit_modes.semivalue_advantage(_additive_game(w), semivalues.weights("shapley", N), 0)
    got = np.asarray(credit_modes.on_gae(adv, 0.5)(None, jax.random.PRNGKey(0), d, None))
    phi = np.asarray(d.a_env[..., 0]) * w
    want = np.asarray(d.gae_adv)[:, None] + 0.5 * (phi - phi.mean(1, keepdims=True))
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(got.sum(1), N * np.asarray(d.gae_adv), atol=1e-5)


def test_shared_advantage_broadcasts_gae():
    d = _derived()
    got = credit_modes.shared_advantage(N)(None, None, d, None)
    np.testing.assert_array_equal(got, np.broadcast_to(np.asarray(d.gae_adv)[:, None], (B, N)))


@pytest.mark.parametrize(
    "fields, learns",
    [
        (dict(credit="model"), {"dynamics", "reward"}),
        (dict(credit="q"), {"q"}),
        (dict(credit="shared"), set()),
    ],
)
def test_make_gives_each_mode_its_learned_functions(fields, learns):
    cfg = dataclasses.replace(CFG, **fields)
    env = cfg.checked_env()
    mode = credit_modes.make(cfg, env)
    assert set(mode.init(jax.random.PRNGKey(0))) == learns
    assert (mode.fit_loss is None) == (not learns)


def test_the_papers_model_credit_is_the_plain_composition():
    """With no option beyond the paper, `make` values coalitions exactly as
    credit.model_coalition_values and credits them with credit.semivalue_credit."""
    from mbca_jax import algorithm
    from mbca_jax.learn import networks as nets
    from mbca_jax.learn import normalization as norm
    from mbca_jax.learn.train_state import TrainState

    cfg = dataclasses.replace(CFG, num_samples=0, dynamics_hidden=(16,), reward_hidden=(16,))
    env = cfg.checked_env()
    setup = algorithm.make_setup(cfg, env)
    n, a_dim, s_dim = env.n_agents, env.act_dim, env.state_dim
    k = jax.random.split(jax.random.PRNGKey(2), 6)
    d = _derived()._replace(
        s=jax.random.normal(k[0], (B, s_dim)),
        a_env=jax.random.uniform(k[1], (B, n, a_dim), minval=-1, maxval=1),
        not_terminal=(jax.random.uniform(k[2], (B,)) > 0.3).astype(jnp.float32),
        trace=None,
    )
    stats = lambda x: norm.update_stats(norm.init_stats(x.shape[1:]), x, axes=(0,))
    ts = TrainState(  # what the credit reads: the learned functions and their normalisers
        actor=None, actor_opt=None, critic=nets.critic_init(k[3], s_dim, (8,)), critic_opt=None,
        model=setup.mode.init(k[4]), model_opt=None, obs_stats=None, state_stats=stats(d.s),
        delta_stats=stats(jax.random.normal(k[5], (B, s_dim))), reward_stats=stats(d.ret),
        return_stats=stats(d.gae_adv), env=None, full_episode=None, key=None, iteration=None,
    )  # fmt: skip
    value = lambda s: algorithm.value(setup, ts, ts.critic, s)
    got = setup.mode.advantage(ts, jax.random.PRNGKey(3), d, value)
    dstats = credit_modes.model_stats(ts, ts.delta_stats)
    rstats = credit_modes.model_stats(ts, ts.reward_stats)
    f_r = lambda s, a: nets.reward_apply(ts.model["reward"], s, a, rstats)
    f_s = lambda s, a: nets.dynamics_apply(ts.model["dynamics"], s, a, dstats)
    fn = lambda s, a, x, masks: credit_lib.model_coalition_values(
        f_r, f_s, value, s, a, masks, cfg.gamma, x["not_terminal"], x["default"]
    )
    extra = {"not_terminal": d.not_terminal, "default": None}
    p = semivalue_p(cfg.semivalue, n)
    want = credit_lib.semivalue_credit(fn, jax.random.PRNGKey(3), d.s, d.a_env, extra, p, 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert float(jnp.std(want)) > 1e-3  # a game in which the agents' credits differ


def test_ctrl_cost_advantage_is_each_agents_own_control_cost():
    """c_i = -w Σ_k a_ik², against a loop over states, agents and action slots; inside
    `on_gae` it gives A^GAE + β (c_i - mean_j c_j)."""
    d = _derived()
    w = 0.5
    got = np.asarray(credit_modes.ctrl_cost_advantage(w)(None, None, d, None))
    a = np.asarray(d.a_env, np.float64)
    want = np.zeros((B, N))
    for b in range(B):
        for i in range(N):
            for k in range(A):
                want[b, i] -= w * a[b, i, k] ** 2
    np.testing.assert_allclose(got, want, rtol=1e-6)
    mixed = np.asarray(
        credit_modes.on_gae(credit_modes.ctrl_cost_advantage(w), 2.0)(None, None, d, None)
    )
    gae = np.asarray(d.gae_adv, np.float64)[:, None]
    np.testing.assert_allclose(mixed, gae + 2.0 * (want - want.mean(1, keepdims=True)), rtol=1e-5)


def test_permuted_across_states_gives_every_agent_another_states_credit():
    """The rows of the inner advantage (same key) permuted: each state's row is some state's
    row, every row used once, not in place for this batch and key; a fresh key permutes anew."""
    d = _derived()
    base = lambda ts, key, d, value: jax.random.normal(key, (B, N))
    key = jax.random.PRNGKey(7)
    inner = np.asarray(base(None, key, d, None))
    got = np.asarray(credit_modes.permuted_across_states(base)(None, key, d, None))
    rows = [int(np.flatnonzero((inner == got[b]).all(1))[0]) for b in range(B)]
    assert sorted(rows) == list(range(B)) and rows != list(range(B))
    np.testing.assert_array_equal(got, inner[rows])
    other = np.asarray(
        credit_modes.permuted_across_states(base)(None, jax.random.PRNGKey(8), d, None)
    )
    assert not np.array_equal(np.sort(other, 0), np.sort(got, 0))  # another inner draw
