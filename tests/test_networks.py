"""Tests for mbca_jax.learn.networks: stacked actors, critic, dynamics/reward/Q models."""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax.learn import networks as nets

N, OBS, A, S = 3, 5, 2, 7

actor_apply = jax.jit(nets.actor_apply)
critic_apply = jax.jit(nets.critic_apply)
dynamics_apply = jax.jit(nets.dynamics_apply)
reward_apply = jax.jit(nets.reward_apply)
q_apply = jax.jit(nets.q_apply)


actor_init = jax.jit(nets.actor_init, static_argnums=(1, 2, 3), static_argnames="out_init_scale")


@pytest.fixture(scope="module")
def actor():
    return actor_init(jax.random.key(0), N, OBS, A)


@jax.jit
def _init_models(key):
    k = jax.random.split(key, 4)
    return {
        "critic": nets.critic_init(k[0], S),
        "dynamics": nets.dynamics_init(k[1], S, N, A),
        "reward": nets.reward_init(k[2], S, N, A),
        "q": nets.q_init(k[3], S, N, A),
    }


@pytest.fixture(scope="module")
def models():
    return _init_models(jax.random.key(1))


def _kernel_shapes(params):
    p = params["params"]
    names = sorted(k for k in p if k.startswith("hidden_")) + ["out"]
    return [tuple(p[k]["kernel"].shape) for k in names]


def _normal(key, shape):
    return jax.random.normal(jax.random.key(key), shape)


def test_actor_params_stacked_distinct_and_paper_sizes(actor):
    assert isinstance(actor, nets.ActorParams)
    for leaf in jax.tree.leaves(actor):
        assert leaf.shape[0] == N
    assert _kernel_shapes(actor.net) == [(N, OBS, 32), (N, 32, 32), (N, 32, 32), (N, 32, A)]
    np.testing.assert_array_equal(actor.log_std, np.full((N, A), nets.DEFAULT_INIT_LOG_STD))
    for name in ("hidden_0", "out"):
        k = np.asarray(actor.net["params"][name]["kernel"])
        for i in range(N):
            for j in range(i + 1, N):
                assert not np.allclose(k[i], k[j])
    # Small output init (0.01) keeps the initial means near zero.
    assert np.abs(np.asarray(actor.net["params"]["out"]["kernel"])).max() < 0.05


@pytest.mark.parametrize("lead", [(), (4,), (2, 3)])
def test_actor_output_shape_and_range(actor, lead):
    obs = 3.0 * _normal(2, (*lead, N, OBS))
    mean = actor_apply(actor, obs)
    assert mean.shape == (*lead, N, A)
    assert np.all(np.abs(np.asarray(mean)) < 1.0)


def test_actor_agent_independence_and_per_agent_loop():
    # Larger output scale so outputs are far from 0 and changes are visible.
    params = actor_init(jax.random.key(3), N, OBS, A, out_init_scale=1.0)
    obs = _normal(4, (6, N, OBS))
    mean = np.asarray(actor_apply(params, obs))
    for j in range(N):
        pert = obs.at[:, j, :].add(1.0)
        mean_p = np.asarray(actor_apply(params, pert))
        for i in range(N):
            if i == j:
                assert not np.allclose(mean_p[:, i], mean[:, i])
            else:
                np.testing.assert_array_equal(mean_p[:, i], mean[:, i])
    module = nets.MLP((32, 32, 32), A, activation="tanh", out_activation="tanh")
    for i in range(N):
        ref = module.apply(nets.unstack_agent(params.net, i), obs[:, i, :])
        np.testing.assert_allclose(mean[:, i], ref, rtol=1e-5, atol=1e-6)


def test_actor_rejects_wrong_agent_count(actor):
    with pytest.raises(AssertionError):
        nets.actor_apply(actor, jnp.zeros((4, N + 1, OBS)))


def test_fixed_std_gets_zero_gradient(actor):
    obs, act = _normal(5, (4, N, OBS)), _normal(6, (4, N, A))

    def loss(p, fixed):
        mean = nets.actor_apply(p, obs)
        log_std = nets.actor_log_std(p, fixed_std=fixed)
        return jnp.sum(((act - mean) * jnp.exp(-log_std)) ** 2 + log_std)

    assert np.all(np.asarray(jax.grad(loss)(actor, True).log_std) == 0.0)
    assert np.all(np.asarray(jax.grad(loss)(actor, False).log_std) != 0.0)


def test_model_layer_sizes_match_paper(models):
    d_in = S + N * A
    assert _kernel_shapes(models["critic"]) == [(S, 32), (32, 32), (32, 32), (32, 1)]
    assert _kernel_shapes(models["dynamics"]) == [(d_in, 128)] + [(128, 128)] * 3 + [(128, S)]
    assert _kernel_shapes(models["reward"]) == [(d_in, 128)] + [(128, 128)] * 2 + [(128, 1)]
    assert _kernel_shapes(models["q"]) == [(d_in, 128)] + [(128, 128)] * 2 + [(128, 1)]
    for p in models.values():
        for leaf in jax.tree.leaves(p["params"]):
            assert leaf.dtype == jnp.float32
        assert all(np.all(np.asarray(p["params"][k]["bias"]) == 0) for k in p["params"])


def test_critic_broadcasts_over_leading_dims(models):
    s = _normal(7, (2, 3, S))
    v = critic_apply(models["critic"], s)
    assert v.shape == (2, 3)
    ref = np.stack([np.asarray(critic_apply(models["critic"], s[k])) for k in range(2)])
    np.testing.assert_allclose(v, ref, rtol=1e-5, atol=1e-6)
    assert critic_apply(models["critic"], s[0, 0]).shape == ()


@pytest.mark.parametrize("name", ["dynamics", "reward", "q"])
def test_models_broadcast_over_coalitions(models, name):
    apply = {"dynamics": dynamics_apply, "reward": reward_apply, "q": q_apply}[name]
    params = models[name]
    k_, b_ = 4, 5
    s = _normal(8, (k_, b_, S))
    a = _normal(9, (k_, b_, N, A))
    out = np.asarray(apply(params, s, a))
    expect_tail = (S,) if name == "dynamics" else ()
    assert out.shape == (k_, b_, *expect_tail)
    for k in range(k_):
        for b in range(b_):
            ref = apply(params, s[k, b], a[k, b])
            np.testing.assert_allclose(out[k, b], ref, rtol=1e-5, atol=1e-5)
    # A shared state batch (B, S) broadcasts against coalition actions (K, B, N, A).
    out_shared = np.asarray(apply(params, s[0], a))
    ref_shared = np.asarray(apply(params, jnp.broadcast_to(s[0], s.shape), a))
    np.testing.assert_allclose(out_shared, ref_shared, rtol=1e-6, atol=1e-6)


def test_model_input_is_state_then_flat_actions():
    s = jnp.arange(S, dtype=jnp.float32)
    a = jnp.arange(N * A, dtype=jnp.float32).reshape(N, A) + 100
    x = nets.model_input(s, a)
    np.testing.assert_array_equal(x, np.concatenate([np.arange(S), np.arange(N * A) + 100]))


def test_dynamics_and_reward_stats(models):
    s = _normal(10, (64, S)) * 5 + 2
    a = jnp.tanh(_normal(11, (64, N, A)))
    delta = _normal(12, (64, S)) * 0.1
    r = _normal(13, (64,)) * 3
    d_stats = nets.make_model_stats(s, delta)
    r_stats = nets.make_model_stats(s, r)
    assert d_stats.state.mean.shape == (S,) and d_stats.target.std.shape == (S,)
    assert r_stats.target.mean.shape == () and r_stats.target.std.shape == ()

    raw = functools.partial(nets.MLP, activation="relu")
    x = nets.model_input((s - d_stats.state.mean) / d_stats.state.std, a)
    net_d = raw((128,) * 4, S).apply(models["dynamics"], x)
    np.testing.assert_allclose(
        dynamics_apply(models["dynamics"], s, a, d_stats),
        net_d * d_stats.target.std + d_stats.target.mean,
        rtol=1e-5,
        atol=1e-5,
    )
    net_r = raw((128,) * 3, 1).apply(models["reward"], x)[..., 0]
    np.testing.assert_allclose(
        reward_apply(models["reward"], s, a, r_stats),
        net_r * r_stats.target.std + r_stats.target.mean,
        rtol=1e-5,
        atol=1e-5,
    )


def test_mlp_options():
    x = jnp.ones((2, 4))
    for init in ("orthogonal", "lecun"):
        m = nets.MLP((8,), 3, activation="relu", kernel_init=init, kernel_init_scale=0.5)
        assert jax.eval_shape(m.init, jax.random.key(0), x)["params"]["out"]["kernel"].shape == (
            8,
            3,
        )
    m = nets.MLP((8,), 3, kernel_init="lecun", out_init_scale=2.0)
    k = jax.jit(m.init)(jax.random.key(0), jnp.ones((1, 64)))["params"]["hidden_0"]["kernel"]
    assert 0.5 < float(jnp.std(k)) * 8.0 < 1.5  # lecun: std ~ 1/sqrt(fan_in)
    with pytest.raises(ValueError):
        nets.MLP((8,), 3, activation="gelu").init(jax.random.key(0), x)
    with pytest.raises(ValueError):
        nets.MLP((8,), 3, kernel_init="xavier").init(jax.random.key(0), x)
    p = jax.eval_shape(lambda k: nets.critic_init(k, S, hidden=(16, 8)), jax.random.key(0))
    assert nets.mlp_layer_sizes(p) == ((16, 8), 1)
    assert jax.eval_shape(nets.critic_apply, p, jnp.zeros((3, S))).shape == (3,)


def test_orthogonal_init_is_orthogonal_without_lapack():
    """W^T W = I (or W W^T = I for wide matrices), with the gain applied; the jaxpr has no
    LAPACK call (the QR-based initialiser deadlocked XLA CPU on 2 cores)."""
    from mbca_jax.learn.networks import orthogonal_init

    for shape in [(32, 32), (17, 32), (145, 128), (128, 6)]:
        w = orthogonal_init(2.0)(jax.random.PRNGKey(3), shape)
        gram = w.T @ w if shape[0] >= shape[1] else w @ w.T
        np.testing.assert_allclose(gram, 4.0 * np.eye(gram.shape[0]), atol=1e-5)
    jaxpr = str(jax.make_jaxpr(lambda k: orthogonal_init()(k, (8, 8)))(jax.random.PRNGKey(0)))
    assert not re.search(r"\bqr\b|geqrf|householder|\beigh\b|\bsvd\b", jaxpr)
