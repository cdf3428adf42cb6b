"""Tests for mbca_jax.learn.ppo and mbca_jax.learn.normalization."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.learn import ppo

gae = jax.jit(ppo.gae, static_argnames=("gamma", "lam"))


def _rng(seed=0):
    return np.random.default_rng(seed)


# ------------------------------------------------------------------ Gaussian


def test_gaussian_log_prob_matches_reference_with_mask():
    rng = _rng(0)
    mean = rng.normal(size=(4, 3, 2)).astype(np.float32)
    log_std = rng.normal(size=(3, 2)).astype(np.float32) * 0.3
    act = rng.normal(size=(4, 3, 2)).astype(np.float32)
    mask = np.array([[1, 1], [1, 0], [1, 0]], bool)  # agents 1, 2 have one real action dim
    std = np.exp(log_std)
    dens = -0.5 * np.log(2 * np.pi * std**2) - (act - mean) ** 2 / (2 * std**2)
    np.testing.assert_allclose(
        ppo.gaussian_log_prob(mean, log_std, act), dens.sum(-1), rtol=1e-5, atol=1e-5
    )
    lp = ppo.gaussian_log_prob(mean, log_std, act, mask)
    assert lp.shape == (4, 3)
    np.testing.assert_allclose(lp, (dens * mask).sum(-1), rtol=1e-5, atol=1e-5)
    # Padded dims do not matter at all, also as a float mask.
    act2 = act.copy()
    act2[:, 1:, 1] += 100.0
    lp2 = ppo.gaussian_log_prob(mean, log_std, act2, mask.astype(np.float32))
    np.testing.assert_allclose(lp2, lp, rtol=1e-6)


def test_gaussian_entropy_closed_form():
    log_std = np.array([[0.1, -0.4], [0.3, 5.0]], np.float32)
    mask = np.array([[1, 1], [1, 0]], np.float32)
    per_dim = 0.5 * np.log(2 * np.pi * np.e * np.exp(2 * log_std))
    np.testing.assert_allclose(ppo.gaussian_entropy(log_std), per_dim.sum(-1), rtol=1e-6)
    ent = ppo.gaussian_entropy(log_std, mask)
    assert ent.shape == (2,)
    np.testing.assert_allclose(ent, (per_dim * mask).sum(-1), rtol=1e-6)


# ------------------------------------------------------------------ GAE


def _gae_loop(r, v, nv, term, trunc, gamma, lam):
    t_len, e_len = r.shape
    adv = np.zeros_like(r)
    for e in range(e_len):
        running = 0.0
        for t in reversed(range(t_len)):
            boot = 0.0 if term[t, e] else nv[t, e]
            delta = r[t, e] + gamma * boot - v[t, e]
            if term[t, e] or trunc[t, e]:
                running = delta
            else:
                running = delta + gamma * lam * running
            adv[t, e] = running
    return adv, adv + v


def test_gae_matches_python_loop_with_terminations_and_truncations():
    rng = _rng(1)
    shape = (12, 3)
    r, v, nv = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    term = rng.random(shape) < 0.15
    trunc = (rng.random(shape) < 0.15) & ~term
    assert term.any() and trunc.any()
    adv, ret = gae(r, v, nv, term, trunc, gamma=0.97, lam=0.9)
    ref_adv, ref_ret = _gae_loop(r, v, nv, term, trunc, 0.97, 0.9)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_gae_lambda_one_is_discounted_return_minus_value():
    rng = _rng(2)
    t_len, gamma = 7, 0.9
    r = rng.normal(size=(t_len, 2)).astype(np.float32)
    v = rng.normal(size=(t_len, 2)).astype(np.float32)
    v_last = rng.normal(size=(2,)).astype(np.float32)
    nv = np.concatenate([v[1:], v_last[None]], 0)
    zeros = np.zeros_like(r, bool)
    adv, ret = gae(r, v, nv, zeros, zeros, gamma=gamma, lam=1.0)
    disc = np.array(
        [
            sum(gamma**k * r[t + k] for k in range(t_len - t)) + gamma ** (t_len - t) * v_last
            for t in range(t_len)
        ]
    )
    np.testing.assert_allclose(adv, disc - v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, disc, rtol=1e-5, atol=1e-5)


def test_gae_truncation_bootstraps_termination_does_not():
    r = np.array([[1.0], [2.0], [3.0]], np.float32)
    v = np.array([[0.5], [0.25], [0.125]], np.float32)
    nv = np.array([[10.0], [20.0], [30.0]], np.float32)  # V of the true (pre-reset) next state
    trunc = np.array([[False], [True], [False]])
    term = np.array([[False], [False], [True]])
    gamma, lam = 0.5, 0.8
    adv, _ = gae(r, v, nv, term, trunc, gamma=gamma, lam=lam)
    a2 = 3.0 - 0.125  # terminated: no bootstrap
    a1 = 2.0 + gamma * 20.0 - 0.25  # truncated: bootstrap, trace cut (a2 not used)
    a0 = 1.0 + gamma * 10.0 - 0.5 + gamma * lam * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)


# ------------------------------------------------------------------ actor loss


def test_ppo_actor_loss_hand_computed():
    lp_old = np.zeros((2, 2), np.float32)
    ratios = np.array([[1.5, 0.7], [0.9, 1.1]], np.float32)
    lp_new = np.log(ratios)
    adv = np.array([[1.0, -2.0], [-1.0, 3.0]], np.float32)
    ent = np.array([0.3, 0.5], np.float32)
    eps, c_ent = 0.2, 0.01
    loss, info = ppo.ppo_actor_loss(lp_new, lp_old, adv, eps, ent, c_ent)
    # agent 0: min(1.5*1, 1.2*1)=1.2 ; min(0.9*-1, 0.9*-1)=-0.9 -> mean 0.15
    # agent 1: min(0.7*-2, 0.8*-2)=-1.6 ; min(1.1*3, 1.1*3)=3.3 -> mean 0.85
    policy = -(0.15 + 0.85)
    np.testing.assert_allclose(info["policy_loss"], policy, rtol=1e-5)
    np.testing.assert_allclose(loss, policy - c_ent * ent.sum(), rtol=1e-5)
    np.testing.assert_allclose(info["clip_fraction"], 0.5)
    kl = ((ratios - 1) - np.log(ratios)).mean(0)
    np.testing.assert_allclose(info["approx_kl_per_agent"], kl, rtol=1e-5)
    np.testing.assert_allclose(info["approx_kl"], kl.mean(), rtol=1e-5)


def test_agent_i_advantage_only_moves_agent_i():
    n, o, a, b = 3, 4, 2, 16
    params = jax.jit(nets.actor_init, static_argnums=(1, 2, 3))(jax.random.key(0), n, o, a)
    k1, k2 = jax.random.split(jax.random.key(1))
    obs = jax.random.normal(k1, (b, n, o))
    act = jax.random.normal(k2, (b, n, a))
    mask = jnp.array([[1, 1], [1, 0], [1, 1]], jnp.float32)

    def loss_fn(p, adv):
        lp = ppo.gaussian_log_prob(nets.actor_apply(p, obs), p.log_std, act, mask)
        lp_old = jax.lax.stop_gradient(lp) - 0.1  # ratios exp(0.1): inside the clip range
        ent = ppo.gaussian_entropy(p.log_std, mask)
        return ppo.ppo_actor_loss(lp, lp_old, adv, 0.2, ent, 0.0)[0]

    grad_fn = jax.jit(jax.grad(loss_fn))
    col = jnp.linspace(-1.0, 1.0, b)
    for i in range(n):
        adv = jnp.zeros((b, n)).at[:, i].set(col)
        g = grad_fn(params, adv)
        for j in range(n):
            norms = [float(jnp.abs(leaf[j]).sum()) for leaf in jax.tree.leaves(g)]
            if j == i:
                assert sum(norms) > 0
            else:
                assert sum(norms) == 0.0
    g = grad_fn(params, jnp.zeros((b, n)).at[:, 1].set(col))
    assert float(g.log_std[1, 1]) == 0.0  # padded dim never gets gradient


def test_normalize_advantages_per_agent():
    rng = _rng(3)
    adv = rng.normal(size=(8, 5, 3)) * np.array([1.0, 10.0, 0.1]) + np.array([3.0, -2.0, 0.0])
    out = np.asarray(ppo.normalize_advantages(jnp.asarray(adv, jnp.float32)))
    np.testing.assert_allclose(out.mean((0, 1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(out.std((0, 1)), 1.0, rtol=1e-4)
    out0 = np.asarray(ppo.normalize_advantages(jnp.asarray(adv[:, 0], jnp.float32), axis=0))
    np.testing.assert_allclose(out0.std(0), 1.0, rtol=1e-4)


def test_normalize_advantages_team_scope_keeps_each_agents_share():
    """scope "team": each column centred, all divided by sqrt(mean_i var_i), by brute force;
    the ratio of two agents' stds survives, and a shared advantage (MAPPO) comes out as
    with the per-agent scope."""
    rng = _rng(4)
    scale = np.array([1.0, 10.0, 0.1])
    adv = rng.normal(size=(8, 5, 3)) * scale + np.array([3.0, -2.0, 0.0])
    out = np.asarray(ppo.normalize_advantages(jnp.asarray(adv, jnp.float32), scope="team"))
    centred = adv - adv.mean((0, 1))
    want = centred / np.sqrt(np.mean([np.mean(centred[..., i] ** 2) for i in range(3)]))
    np.testing.assert_allclose(out, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.mean((0, 1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.mean(out.var((0, 1))), 1.0, rtol=1e-4)
    s_in, s_out = adv.std((0, 1)), out.std((0, 1))
    np.testing.assert_allclose(s_out / s_out[0], s_in / s_in[0], rtol=1e-4)
    shared = np.repeat(adv[..., :1], 3, axis=-1).astype(np.float32)
    np.testing.assert_allclose(
        ppo.normalize_advantages(jnp.asarray(shared), scope="team"),
        ppo.normalize_advantages(jnp.asarray(shared), scope="agent"),
        rtol=1e-5, atol=1e-6,
    )  # fmt: skip
    with pytest.raises(ValueError, match="scope"):
        ppo.normalize_advantages(jnp.asarray(adv), scope="seed")


def test_value_loss():
    np.testing.assert_allclose(ppo.value_loss(jnp.array([1.0, 2.0]), jnp.array([0.0, 0.0])), 1.25)


# ------------------------------------------------------------------ minibatch epochs


def test_minibatch_epochs_visits_each_sample_once_per_epoch_and_shuffles():
    b, n_epochs, n_mb = 12, 3, 4
    data = {"idx": jnp.arange(b), "x": jnp.ones((b, 2))}

    def update(carry, mb):
        counts, order, step = carry
        assert mb["idx"].shape == (b // n_mb,) and mb["x"].shape == (b // n_mb, 2)
        counts = counts.at[step // n_mb, mb["idx"]].add(1)
        order = order.at[step].set(mb["idx"])
        return (counts, order, step + 1), {"m": jnp.float32(step)}

    carry0 = (
        jnp.zeros((n_epochs, b), jnp.int32),
        jnp.zeros((n_epochs * n_mb, b // n_mb), jnp.int32),
        jnp.int32(0),
    )
    run = jax.jit(lambda k, c: ppo.minibatch_epochs(k, data, n_epochs, n_mb, update, c))
    (counts, order, step), metrics = run(jax.random.key(0), carry0)
    np.testing.assert_array_equal(counts, np.ones((n_epochs, b)))
    assert int(step) == n_epochs * n_mb
    np.testing.assert_allclose(metrics["m"], (n_epochs * n_mb - 1) / 2)
    order = np.asarray(order).reshape(n_epochs, b)
    assert not np.array_equal(order[0], np.arange(b))
    assert not np.array_equal(order[0], order[1])


def test_minibatch_epochs_rejects_bad_sizes():
    with pytest.raises(ValueError, match="divisible"):
        ppo.minibatch_epochs(jax.random.key(0), jnp.zeros(10), 1, 3, lambda c, m: (c, {}), 0)
    with pytest.raises(ValueError, match="disagree"):
        ppo.minibatch_epochs(
            jax.random.key(0), (jnp.zeros(8), jnp.zeros(6)), 1, 2, lambda c, m: (c, {}), 0
        )


def test_minibatch_epochs_fits_linear_regression():
    k1, k2 = jax.random.split(jax.random.key(2))
    x = jax.random.normal(k1, (256, 3))
    w_true = jnp.array([1.0, -2.0, 0.5])
    y = x @ w_true + 0.3 + 0.01 * jax.random.normal(k2, (256,))
    opt = optax.adam(3e-2)
    params = {"w": jnp.zeros(3), "b": jnp.zeros(())}

    def mse(p, xb, yb):
        return ppo.value_loss(xb @ p["w"] + p["b"], yb)

    def update(carry, mb):
        p, s = carry
        loss, g = jax.value_and_grad(mse)(p, mb["x"], mb["y"])
        u, s = opt.update(g, s, p)
        return (optax.apply_updates(p, u), s), {"loss": loss}

    @jax.jit
    def fit(key, carry):
        return ppo.minibatch_epochs(key, {"x": x, "y": y}, 20, 8, update, carry)

    loss0 = float(mse(params, x, y))
    (p, _), metrics = fit(jax.random.key(3), (params, opt.init(params)))
    loss1 = float(mse(p, x, y))
    assert loss1 < 0.01 * loss0 and float(metrics["loss"]) < loss0
    np.testing.assert_allclose(p["w"], w_true, atol=0.05)


# ------------------------------------------------------------------ running stats


@pytest.mark.parametrize(
    "stat_shape,batch_shape,axes",
    [((3, 4), (5, 2, 3, 4), None), ((6,), (10, 6), None), ((6,), (6, 7), 1)],
)
def test_running_stats_merge_equals_concatenation(stat_shape, batch_shape, axes):
    rng = _rng(4)
    batches = [
        (rng.normal(size=batch_shape) * 3.0 + 1000.0 + i).astype(np.float32) for i in range(4)
    ]
    stats = norm.init_stats(stat_shape)
    update = jax.jit(norm.update_stats, static_argnames="axes")
    for bt in batches:
        stats = update(stats, bt, axes=axes)
    cat_axis = 0 if axes is None else axes
    allb = np.concatenate(batches, axis=cat_axis).astype(np.float64)
    red = tuple(range(allb.ndim - len(stat_shape))) if axes is None else (axes,)
    np.testing.assert_allclose(stats.mean, allb.mean(red), rtol=1e-6)
    np.testing.assert_allclose(stats.var, allb.var(red), rtol=1e-3)
    assert float(stats.count) == math.prod(allb.shape[i] for i in red)
    assert stats.mean.dtype == stats.var.dtype == stats.count.dtype == jnp.float32


def test_normalize_whitens_and_clips():
    rng = _rng(5)
    x = (rng.normal(size=(500, 2, 3)) * 4.0 - 7.0).astype(np.float32)
    stats = norm.update_stats(norm.init_stats((2, 3)), x)
    y = np.asarray(norm.normalize(stats, x, clip=None))
    np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(y.std(0), 1.0, rtol=1e-4)
    far = np.asarray(norm.normalize(stats, x + 1e4))
    assert far.max() == 10.0
    identity = norm.normalize(norm.init_stats((3,)), jnp.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(identity, [1.0, -2.0, 3.0], rtol=1e-6)
    with pytest.raises(ValueError):
        norm.update_stats(norm.init_stats((3,)), jnp.zeros((4, 5)))
