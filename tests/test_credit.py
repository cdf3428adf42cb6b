"""Tests for mbca_jax.credit.games: coalition values (model / Q) and their semivalue credit.

Pure functions only (no environments): problems whose credit is known in closed form, and the
coalition masks / values checked against explicit loops.
"""

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax.credit import games as credit
from mbca_jax.credit import semivalues
from mbca_jax.learn import networks as nets

N, A, S, B = 4, 2, 3, 6  # agents, action dims per agent, state dims, states
GAMMA = 0.9
SEMIVALUES = ("shapley", "banzhaf", "loo")


def _data(seed=0, b=B):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(b, S)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(b, N, A)).astype(np.float32)
    return jnp.asarray(states), jnp.asarray(actions)


def _p(name, n=N):
    return semivalues.weights(name, n)


# Toy one-step models with known credit: f_s = 0 and a constant V, so v(C) = f_r(s, ã) + γ·3.
def _zero_dynamics(s, a):
    return jnp.zeros((*a.shape[:-2], s.shape[-1]), s.dtype)


def _const_value(s):
    return jnp.full(s.shape[:-1], 3.0, s.dtype)


@functools.partial(jax.jit, static_argnames=("reward_fn", "semivalue", "samples", "chunk"))
def _model_credit(reward_fn, states, actions, semivalue, samples, key=None, chunk=0):
    """credit.semivalue_credit on model coalition values, as the trainer wires it (jitted)."""

    def coalition_values(s, a, nt, masks):
        return credit.model_coalition_values(
            reward_fn, _zero_dynamics, _const_value, s, a, masks, GAMMA, nt
        )

    key = jax.random.PRNGKey(0) if key is None else key
    not_term = jnp.ones(states.shape[:1])
    return credit.semivalue_credit(
        coalition_values, key, states, actions, not_term, _p(semivalue), samples, chunk
    )


# ------------------------------------------------------------------ known truth


W = np.random.default_rng(42).normal(size=(N, A)).astype(np.float32)


def _additive_reward(s, a):
    # A state term that no coalition changes, plus sum_i w_i · a_i.
    return 0.3 * jnp.sum(s, -1) + jnp.sum(jnp.asarray(W) * a, axis=(-2, -1))


@pytest.mark.parametrize("semivalue", SEMIVALUES)
@pytest.mark.parametrize("samples", [0, 1, 3])
def test_additive_reward_credits_each_agent_its_own_term(semivalue, samples):
    """f_r = sum_i w_i a_i, f_s = 0, V const: every marginal is w_i a_i, so every semivalue
    (exact or sampled, any key) is exactly each agent's own term."""
    states, actions = _data(1)
    want = np.sum(W * np.asarray(actions), axis=-1)  # (B, N)
    for k in range(3 if samples else 1):
        got = _model_credit(
            _additive_reward, states, actions, semivalue, samples, jax.random.PRNGKey(k)
        )
        assert got.shape == (B, N)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _pair_reward(s, a):
    return a[..., 0, 0] * a[..., 1, 0]  # needs agents 0 and 1 together; agents 2, 3 are null


@pytest.mark.parametrize("semivalue,share", [("shapley", 0.5), ("banzhaf", 0.5), ("loo", 1.0)])
def test_pair_interaction_exact(semivalue, share):
    """f_r = a_0 a_1: Shapley and Banzhaf give agents 0 and 1 half each (P(partner in C) = 1/2),
    leave-one-out gives each the full product, null agents get 0."""
    states, actions = _data(2)
    x = np.asarray(actions[:, 0, 0] * actions[:, 1, 0])
    want = np.stack([share * x, share * x, 0 * x, 0 * x], axis=-1)
    got = _model_credit(_pair_reward, states, actions, semivalue, 0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    if semivalue == "shapley":  # efficiency: the agents' credit sums to v(N) - v(∅)
        np.testing.assert_allclose(np.sum(got, -1), x, rtol=1e-5, atol=1e-6)


def test_pair_interaction_loo_sampled_is_exact():
    """loo puts all mass on the coalition N \\ {i}: one sample already is the exact value."""
    states, actions = _data(3)
    x = np.asarray(actions[:, 0, 0] * actions[:, 1, 0])
    for k in range(3):
        got = _model_credit(_pair_reward, states, actions, "loo", 1, jax.random.PRNGKey(k))
        np.testing.assert_allclose(got[:, :2], np.stack([x, x], -1), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(got[:, 2:], 0.0)


@pytest.mark.parametrize("semivalue", ["shapley", "banzhaf"])
def test_pair_interaction_monte_carlo_mean_over_keys(semivalue):
    """The sampled estimate is unbiased: its mean over many keys is x/2 for agents 0 and 1.

    Each (key, state, sample) gives x·Bernoulli(1/2); with 2000 keys x 4 samples the std of the
    mean is 0.5/sqrt(8000) = 0.0056 x, so a 0.03 x tolerance is > 5 sigma. Null agents: the
    marginal of an agent the reward does not depend on is exactly 0 for every coalition.
    """
    states, actions = _data(4, b=4)
    x = np.asarray(actions[:, 0, 0] * actions[:, 1, 0])
    fn = jax.jit(jax.vmap(lambda k: _model_credit(_pair_reward, states, actions, semivalue, 4, k)))
    got = np.asarray(fn(jax.random.split(jax.random.PRNGKey(7), 2000)))  # (keys, B, N)
    np.testing.assert_array_equal(got[..., 2:], 0.0)
    mean = got.mean(0)
    np.testing.assert_allclose(mean[:, 0] / x, 0.5, atol=0.03)
    np.testing.assert_allclose(mean[:, 1] / x, 0.5, atol=0.03)
    # Individual estimates are genuinely random (the test is not vacuous) and lie in {0, .., x}.
    assert np.std(got[:, 0, 0]) > 0.1 * abs(x[0])
    frac = got[..., :2] / x[None, :, None]
    assert np.all((frac > -1e-5) & (frac < 1 + 1e-5))


# ------------------------------------------------------------------ masks and values


def test_mask_actions_matches_loop():
    _, actions = _data(5)
    masks = np.asarray(semivalues.all_coalitions(N))  # (2^N, N)
    masks_b = np.broadcast_to(masks[:, None, :], (2**N, B, N))
    got = np.asarray(credit.mask_actions(actions, jnp.asarray(masks_b)))
    assert got.shape == (2**N, B, N, A)
    a = np.asarray(actions)
    for k, m in enumerate(masks):
        want = np.zeros_like(a)
        for i in range(N):
            if m[i]:
                want[:, i, :] = a[:, i, :]
        np.testing.assert_array_equal(got[k], want)


def test_mask_of_one_agent_changes_exactly_its_actuators():
    _, actions = _data(6)
    a = np.asarray(actions)
    full = np.ones((1, B, N), bool)
    for i in range(N):
        only_i = np.zeros((1, B, N), bool)
        only_i[..., i] = True
        all_but_i = full.copy()
        all_but_i[..., i] = False
        # {i}: agent i's actuators are its actions, everyone else's are zero.
        got = np.asarray(credit.mask_actions(actions, jnp.asarray(only_i)))[0]
        np.testing.assert_array_equal(got[:, i], a[:, i])
        np.testing.assert_array_equal(np.delete(got, i, axis=1), 0.0)
        # Dropping i from N changes agent i's actuators and nobody else's.
        with_i = np.asarray(credit.mask_actions(actions, jnp.asarray(full)))[0]
        without_i = np.asarray(credit.mask_actions(actions, jnp.asarray(all_but_i)))[0]
        changed = np.any(with_i != without_i, axis=-1)  # (B, N)
        np.testing.assert_array_equal(changed, np.eye(N, dtype=bool)[i][None].repeat(B, 0))


def test_mask_actions_per_state_masks():
    """Masks may differ per state (the sampled case): row b of coalition k uses masks[k, b]."""
    _, actions = _data(7)
    rng = np.random.default_rng(0)
    masks = rng.random((5, B, N)) < 0.5
    got = np.asarray(credit.mask_actions(actions, jnp.asarray(masks)))
    np.testing.assert_array_equal(got, np.where(masks[..., None], np.asarray(actions)[None], 0))


@functools.cache
def _nets():
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    return {
        "reward": nets.reward_init(k[0], S, N, A, (8,)),
        "dynamics": nets.dynamics_init(k[1], S, N, A, (8,)),
        "critic": nets.critic_init(k[2], S, (8,)),
        "q": nets.q_init(k[3], S, N, A, (8,)),
    }


def _f_r(s, a):
    return nets.reward_apply(_nets()["reward"], s, a)


def _f_s(s, a):
    return nets.dynamics_apply(_nets()["dynamics"], s, a)


def _v(s):
    return nets.critic_apply(_nets()["critic"], s)


def _q(s, a):
    return nets.q_apply(_nets()["q"], s, a)


def test_model_values_of_grand_and_empty_coalition():
    """v(N) = f_r(s, a) + γ V(s + f_s(s, a)) with the unmasked actions; v(∅) uses zeros."""
    states, actions = _data(8)
    masks = jnp.asarray(np.stack([np.ones((B, N), bool), np.zeros((B, N), bool)]))
    got = np.asarray(credit.model_coalition_values(_f_r, _f_s, _v, states, actions, masks, GAMMA))
    assert got.shape == (2, B)
    zeros = jnp.zeros_like(actions)
    v_all = _f_r(states, actions) + GAMMA * _v(states + _f_s(states, actions))
    v_none = _f_r(states, zeros) + GAMMA * _v(states + _f_s(states, zeros))
    np.testing.assert_allclose(got[0], v_all, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[1], v_none, rtol=1e-5, atol=1e-6)
    assert not np.allclose(got[0], got[1])  # the actions matter in these nets


def test_model_values_every_coalition_matches_loop():
    states, actions = _data(9)
    masks = np.broadcast_to(np.asarray(semivalues.all_coalitions(N))[:, None], (2**N, B, N))
    got = np.asarray(
        credit.model_coalition_values(_f_r, _f_s, _v, states, actions, jnp.asarray(masks), GAMMA)
    )
    a = np.asarray(actions)
    for k in range(2**N):
        a_t = jnp.asarray(a * masks[k][..., None])
        want = _f_r(states, a_t) + GAMMA * _v(states + _f_s(states, a_t))
        np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-6)


def test_terminal_flags_zero_the_bootstrap():
    states, actions = _data(10)
    masks = np.broadcast_to(np.asarray(semivalues.all_coalitions(N))[:, None], (2**N, B, N))
    masks = jnp.asarray(masks)
    not_term = jnp.asarray([1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    got = np.asarray(
        credit.model_coalition_values(_f_r, _f_s, _v, states, actions, masks, GAMMA, not_term)
    )
    live = np.asarray(credit.model_coalition_values(_f_r, _f_s, _v, states, actions, masks, GAMMA))
    reward_only = np.asarray(_f_r(states, credit.mask_actions(actions, masks)))
    term = np.asarray(not_term) == 0
    np.testing.assert_allclose(got[:, term], reward_only[:, term], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got[:, ~term], live[:, ~term], rtol=1e-6, atol=1e-6)
    assert not np.allclose(live[:, term], reward_only[:, term])


def test_predicted_termination_zeroes_each_coalitions_own_bootstrap():
    """healthy_fn on each coalition's predicted next state: a loop over all 2^N coalitions,
    with the rule "first state dimension of s + f_s(s, ã) below its median" as the end."""
    states, actions = _data(11)
    masks = np.broadcast_to(np.asarray(semivalues.all_coalitions(N))[:, None], (2**N, B, N))
    a = np.asarray(actions)
    nexts = [np.asarray(states + _f_s(states, jnp.asarray(a * m[..., None]))) for m in masks]
    cut = float(np.median(np.stack(nexts)[..., 0]))
    healthy_fn = lambda s_next: s_next[..., 0] >= cut
    got = np.asarray(
        credit.model_coalition_values(
            _f_r, _f_s, _v, states, actions, jnp.asarray(masks), GAMMA, healthy_fn=healthy_fn
        )
    )
    ended = np.zeros((2**N, B), bool)
    for k in range(2**N):
        a_t = jnp.asarray(a * masks[k][..., None])
        ended[k] = nexts[k][:, 0] < cut
        boot = np.where(ended[k], 0.0, np.asarray(_v(jnp.asarray(nexts[k]))))
        want = np.asarray(_f_r(states, a_t)) + GAMMA * boot
        np.testing.assert_allclose(got[k], want, rtol=1e-5, atol=1e-6)
    # The cut differs between coalitions of one state (else it would be the observed flag).
    assert (ended.any(0) & ~ended.all(0)).any()


@pytest.mark.parametrize("semivalue", SEMIVALUES)
@pytest.mark.parametrize("chunk", [2, 4])
def test_chunked_equals_unchunked_exact(semivalue, chunk):
    states, actions = _data(11, b=8)
    not_term = jnp.asarray([1, 1, 0, 1, 1, 1, 0, 1], jnp.float32)

    def cv(s, a, nt, masks):
        return credit.model_coalition_values(_f_r, _f_s, _v, s, a, masks, GAMMA, nt)

    key = jax.random.PRNGKey(0)
    whole = credit.semivalue_credit(cv, key, states, actions, not_term, _p(semivalue), 0, 0)
    parts = jax.jit(
        lambda s, a, nt: credit.semivalue_credit(cv, key, s, a, nt, _p(semivalue), 0, chunk)
    )(states, actions, not_term)
    assert parts.shape == (8, N)
    np.testing.assert_allclose(parts, whole, rtol=1e-5, atol=1e-6)
    # The credit is per state: each state's credit is its own exact semivalue.
    vals = np.asarray(
        cv(
            states,
            actions,
            not_term,
            jnp.broadcast_to(semivalues.all_coalitions(N)[:, None], (2**N, 8, N)),
        )
    )
    np.testing.assert_allclose(whole, semivalues.exact(vals.T, _p(semivalue)), rtol=1e-5, atol=1e-6)


def test_chunked_monte_carlo_shape_and_validity():
    """Sampled credit in chunks: right shape, finite, and exact on the additive problem."""
    states, actions = _data(12, b=8)
    got = _model_credit(_additive_reward, states, actions, "shapley", 2, chunk=4)
    np.testing.assert_allclose(got, np.sum(W * np.asarray(actions), -1), rtol=1e-5, atol=1e-5)


def test_q_coalition_values_equal_q_of_masked_actions():
    states, actions = _data(13)
    rng = np.random.default_rng(1)
    masks = rng.random((7, B, N)) < 0.5
    masks[0] = True
    masks[1] = False
    got = np.asarray(credit.q_coalition_values(_q, states, actions, jnp.asarray(masks)))
    assert got.shape == (7, B)
    a = np.asarray(actions)
    for k in range(7):
        for b in range(B):
            a_t = jnp.asarray(a[b] * masks[k, b][:, None])
            np.testing.assert_allclose(got[k, b], _q(states[b], a_t), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[0], _q(states, actions), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[1], _q(states, jnp.zeros_like(actions)), rtol=1e-5, atol=1e-6)


def test_q_credit_on_additive_q_is_each_agents_term():
    """Q-Shapley through semivalue_credit: an additive Q credits each agent its own term."""
    states, actions = _data(14)

    def cv(s, a, nt, masks):
        return credit.q_coalition_values(_additive_reward, s, a, masks)

    want = np.sum(W * np.asarray(actions), -1)
    for samples in (0, 2):
        got = credit.semivalue_credit(
            cv, jax.random.PRNGKey(1), states, actions, jnp.ones(B), _p("shapley"), samples
        )
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ default action


def test_mask_actions_default_fills_agents_outside_the_coalition():
    states, actions = _data(15)
    default = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, size=(B, N, A)), jnp.float32)
    masks = np.random.default_rng(4).random((5, B, N)) < 0.5
    got = np.asarray(credit.mask_actions(actions, jnp.asarray(masks), default))
    want = np.where(masks[..., None], np.asarray(actions)[None], np.asarray(default)[None])
    np.testing.assert_array_equal(got, want)
    with pytest.raises(AssertionError):  # chex: a default of another shape
        credit.mask_actions(actions, jnp.asarray(masks), default[:, :1])


@pytest.mark.parametrize("semivalue", SEMIVALUES)
@pytest.mark.parametrize("samples,chunk", [(0, 0), (2, 3)])
def test_default_action_mean_credits_the_deviation(semivalue, samples, chunk):
    """With default action d (e.g. the policy's mean) an additive reward credits each agent
    w_i · (a_i - d_i): its deviation from the default, not its action's size. Extra per-state
    data is a pytree (not-terminal flags and defaults), split by `chunk` as the states are."""
    states, actions = _data(16)
    default = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, size=(B, N, A)), jnp.float32)

    def cv(s, a, x, masks):
        return credit.model_coalition_values(
            _additive_reward, _zero_dynamics, _const_value, s, a, masks, GAMMA,
            x["not_terminal"], x["default"],
        )  # fmt: skip

    extra = {"not_terminal": jnp.ones(B), "default": default}
    got = jax.jit(
        lambda k: credit.semivalue_credit(
            cv, k, states, actions, extra, _p(semivalue), samples, chunk
        )
    )(jax.random.PRNGKey(2))
    want = np.sum(W * (np.asarray(actions) - np.asarray(default)), -1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # the default at the agents' own actions gives every agent zero credit
    same = {"not_terminal": jnp.ones(B), "default": actions}
    zero = credit.semivalue_credit(
        cv, jax.random.PRNGKey(2), states, actions, same, _p(semivalue), 0
    )
    np.testing.assert_allclose(zero, 0.0, atol=1e-5)


# ------------------------------------------------------------------ H-step model credit


def _horizon_reference(actions, terminated, truncated, h):
    """horizon_data by explicit loops."""
    t_, e_ = terminated.shape
    future = np.zeros((t_, e_, h - 1, *actions.shape[2:]), np.float32)
    alive = np.zeros((t_, e_, h), np.float32)
    nt = np.zeros((t_, e_, h), np.float32)
    for t in range(t_):
        for e in range(e_):
            for k in range(h):
                if t + k >= t_ or any(
                    terminated[t + j, e] or truncated[t + j, e] for j in range(k)
                ):
                    break
                alive[t, e, k] = 1.0
                nt[t, e, k] = 1.0 - terminated[t + k, e]
                if k:
                    future[t, e, k - 1] = actions[t + k, e]
    return future, alive, nt


@pytest.mark.parametrize("h", [1, 2, 4, 9])
def test_horizon_data_matches_loops(h):
    rng = np.random.default_rng(h)
    t_, e_ = 7, 3
    actions = rng.normal(size=(t_, e_, N, A)).astype(np.float32)
    terminated = rng.random((t_, e_)) < 0.15
    truncated = rng.random((t_, e_)) < 0.15
    got = credit.horizon_data(
        jnp.asarray(actions), jnp.asarray(terminated), jnp.asarray(truncated), h
    )
    for g, w in zip(got, _horizon_reference(actions, terminated, truncated, h), strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)


def _nonlinear_models(seed=0):
    rng = np.random.default_rng(seed)
    wr = jnp.asarray(rng.normal(size=(S + N * A,)), jnp.float32)
    wd = jnp.asarray(rng.normal(size=(S + N * A, S)) * 0.3, jnp.float32)
    wv = jnp.asarray(rng.normal(size=(S,)), jnp.float32)

    def inputs(s, a):
        s = jnp.broadcast_to(s, (*a.shape[:-2], s.shape[-1]))
        return jnp.concatenate([s, a.reshape(*a.shape[:-2], -1)], -1)

    f_r = lambda s, a: jnp.tanh(inputs(s, a) @ wr)
    f_s = lambda s, a: jnp.sin(inputs(s, a) @ wd)
    v = lambda s: jnp.cos(s @ wv)
    return f_r, f_s, v


def test_rollout_coalition_values_match_a_loop_and_h1_is_the_paper():
    f_r, f_s, v = _nonlinear_models()
    rng = np.random.default_rng(7)
    t_, e_, h = 5, 2, 3
    states = rng.normal(size=(t_ * e_, S)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(t_, e_, N, A)).astype(np.float32)
    terminated, truncated = rng.random((t_, e_)) < 0.2, rng.random((t_, e_)) < 0.2
    future, alive, nt = (
        np.asarray(x).reshape(t_ * e_, *x.shape[2:])
        for x in credit.horizon_data(
            jnp.asarray(actions), jnp.asarray(terminated), jnp.asarray(truncated), h
        )
    )
    a0 = actions.reshape(t_ * e_, N, A)
    masks = rng.random((6, t_ * e_, N)) < 0.5
    got = credit.model_rollout_coalition_values(
        f_r, f_s, v, jnp.asarray(states), jnp.asarray(a0), jnp.asarray(masks), GAMMA,
        jnp.asarray(future), jnp.asarray(alive), jnp.asarray(nt),
    )  # fmt: skip
    want = np.zeros(masks.shape[:2], np.float32)
    for c in range(masks.shape[0]):
        for b in range(masks.shape[1]):
            s = jnp.asarray(states[b])
            a = jnp.asarray(np.where(masks[c, b][:, None], a0[b], 0.0))
            total = 0.0
            for k in range(h):
                if not alive[b, k]:
                    break
                if k:
                    a = jnp.asarray(future[b, k - 1])
                total += GAMMA**k * float(f_r(s, a))
                s = s + f_s(s, a)
                if k == h - 1 or not alive[b, k + 1]:
                    total += GAMMA ** (k + 1) * nt[b, k] * float(v(s))
            want[c, b] = total
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    one = [x[:, :1] for x in (alive, nt)]
    h1 = credit.model_rollout_coalition_values(
        f_r, f_s, v, jnp.asarray(states), jnp.asarray(a0), jnp.asarray(masks), GAMMA,
        jnp.asarray(future[:, :0]), *map(jnp.asarray, one),
    )  # fmt: skip
    paper = credit.model_coalition_values(
        f_r, f_s, v, jnp.asarray(states), jnp.asarray(a0), jnp.asarray(masks), GAMMA,
        jnp.asarray(nt[:, 0]),
    )  # fmt: skip
    np.testing.assert_allclose(h1, paper, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("semivalue", SEMIVALUES)
def test_rollout_credit_of_a_linear_model_is_each_agents_own_effect(semivalue):
    """Additive reward w·a + 0.3 Σs, linear dynamics Δs = D a, linear V = u·s, no episode end:
    agent i's first action enters r̂_0 as w_i·a_i and every later ŝ_k as D_i a_i, so its credit
    (any semivalue) is w_i·a_i + (0.3 Σ_(k=1..H-1) γ^k) Σ D_i a_i + γ^H u·D_i a_i."""
    h = 3
    states, actions = _data(21)
    rng = np.random.default_rng(22)
    d = rng.normal(size=(N, A, S)).astype(np.float32)
    u = rng.normal(size=(S,)).astype(np.float32)
    f_s = lambda s, a: jnp.einsum("...na,nas->...s", a, jnp.asarray(d))
    v = lambda s: s @ jnp.asarray(u)
    future = jnp.asarray(rng.uniform(-1, 1, size=(B, h - 1, N, A)), jnp.float32)
    ones = jnp.ones((B, h))

    def cv(s, a, x, masks):
        return credit.model_rollout_coalition_values(
            _additive_reward, f_s, v, s, a, masks, GAMMA, x["future"], x["alive"], x["nt"]
        )

    extra = {"future": future, "alive": ones, "nt": ones}
    got = credit.semivalue_credit(
        cv, jax.random.PRNGKey(0), states, actions, extra, _p(semivalue), 0
    )
    moved = np.einsum("bna,nas->bns", np.asarray(actions), d)  # D_i a_i per agent
    later = 0.3 * sum(GAMMA**k for k in range(1, h))
    want = np.sum(W * np.asarray(actions), -1) + later * moved.sum(-1) + GAMMA**h * moved @ u
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------ observed grand coalition


def _coalition_loop_semivalue(value_of, p):
    """φ_i = Σ_{C ⊆ N \\ i} p_|C| / C(n-1, |C|) · (v(C ∪ i) - v(C)), by explicit loop over
    coalitions; value_of(mask tuple) -> (B,) values."""
    out = np.zeros((B, N))
    for i in range(N):
        others = [j for j in range(N) if j != i]
        for size in range(N):
            for c in itertools.combinations(others, size):
                without = tuple(j in c for j in range(N))
                with_i = tuple(j in c or j == i for j in range(N))
                w = float(p[size]) / math.comb(N - 1, size)
                out[:, i] += w * (value_of(with_i) - value_of(without))
    return out


@pytest.mark.parametrize("semivalue", SEMIVALUES)
@pytest.mark.parametrize("samples", [0, 1])
def test_observed_grand_replaces_only_v_of_n(semivalue, samples):
    """with_observed_grand: v(N) is the observed value g (B,), every other coalition keeps the
    model's; the semivalue then matches a loop over coalitions with that one value replaced,
    and leave-one-out credit is g - v(N \\ i) exactly (also from one sample)."""
    states, actions = _data(5)
    g = jnp.asarray(np.random.default_rng(9).normal(size=B).astype(np.float32)) * 10.0

    def model_values(s, a, x, masks):
        return credit.model_coalition_values(
            _pair_reward, _zero_dynamics, _const_value, s, a, masks, GAMMA, x["not_terminal"]
        )

    fn = credit.with_observed_grand(model_values)
    extra = {"not_terminal": jnp.ones(B), "grand": g}
    one = lambda m: np.asarray(
        model_values(states, actions, extra, jnp.broadcast_to(jnp.asarray(m), (1, B, N)))[0]
    )
    full = (True,) * N
    value_of = lambda m: np.asarray(g) if m == full else one(m)
    np.testing.assert_allclose(
        np.asarray(fn(states, actions, extra, jnp.ones((1, B, N), bool))[0]), g
    )
    got = credit.semivalue_credit(fn, jax.random.PRNGKey(1), states, actions, extra,
                                  _p(semivalue), samples)  # fmt: skip
    if samples == 0 or semivalue == "loo":
        want = _coalition_loop_semivalue(value_of, _p(semivalue))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    if semivalue == "loo":
        loo = np.stack([np.asarray(g) - one(tuple(j != i for j in range(N))) for i in range(N)], 1)
        np.testing.assert_allclose(got, loo, rtol=1e-5, atol=1e-4)
    # against the model's own v(N): only the terms through v(N) move, by p_(n-1) (g - v̂(N))
    if samples == 0:
        base = credit.semivalue_credit(model_values, jax.random.PRNGKey(1), states, actions,
                                       extra, _p(semivalue), 0)  # fmt: skip
        shift = float(_p(semivalue)[N - 1]) * (np.asarray(g) - one(full))
        np.testing.assert_allclose(got - base, np.repeat(shift[:, None], N, 1), atol=1e-4)
