"""Tests for mbca_jax.credit.semivalues (exact + Monte-Carlo semivalues)."""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax.credit import semivalues as sv

# ---------------------------------------------------------------- helpers


def _bitmask(masks: jax.Array) -> jax.Array:
    n = masks.shape[-1]
    return (masks.astype(jnp.int32) << jnp.arange(n, dtype=jnp.int32)).sum(-1)


def _shared_fn(table: jax.Array):
    """Game table (..., 2**n) -> value_fn: masks (K, n) -> (K, ...)."""
    return lambda masks: jnp.moveaxis(table[..., _bitmask(masks)], -1, 0)


def _per_state_fn(table: jax.Array):
    """Game table (B, 2**n) -> value_fn: masks (K, B, n) -> (K, B)."""
    return lambda masks: table[jnp.arange(table.shape[0])[None, :], _bitmask(masks)]


def _brute(values: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Paper's Eq. (semivalue) with python floats: values (B, 2**n) -> (B, n)."""
    b, m = values.shape
    n = m.bit_length() - 1
    out = np.zeros((b, n))
    for bi in range(b):
        v = [float(x) for x in values[bi]]
        for i in range(n):
            others = [j for j in range(n) if j != i]
            total = 0.0
            for c in range(n):
                for coal in itertools.combinations(others, c):
                    k = sum(1 << j for j in coal)
                    total += float(p[c]) / math.comb(n - 1, c) * (v[k | (1 << i)] - v[k])
            out[bi, i] = total
    return out


def _game(n: int, fn) -> np.ndarray:
    """Characteristic function over players 0..n-1 -> table (2**n,) in bitmask order."""
    return np.array([fn({j for j in range(n) if k >> j & 1}) for k in range(2**n)], np.float32)


def _all_p(n: int, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    ps = [(name, np.asarray(sv.weights(name, n))) for name in ("shapley", "banzhaf", "loo")]
    ps += [(f"size{k}", np.asarray(sv.weights("size", n, size=k))) for k in range(n)]
    q = rng.random(n)
    ps.append(("custom", q / q.sum()))
    return ps


# Module-level jitted kernels, shared across tests (n, num_samples static; p traced).
_exact_jit = jax.jit(sv.exact)
_sample_jit = jax.jit(sv.sample_coalitions, static_argnums=(1, 3))


@functools.partial(jax.jit, static_argnums=(3, 4))
def _mc_many(keys, table, p, n, m):
    return jax.vmap(lambda k: sv.monte_carlo(_shared_fn(table), k, n, p, m))(keys)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _mc_per_state_many(keys, table, p, n, m):
    fn = _per_state_fn(table)
    return jax.vmap(lambda k: sv.monte_carlo_per_state(fn, k, n, p, m, table.shape[0]))(keys)


# ---------------------------------------------------------------- weights


def test_weights_named():
    np.testing.assert_allclose(sv.weights("shapley", 4), [0.25] * 4)
    np.testing.assert_allclose(sv.weights("banzhaf", 4), [1 / 8, 3 / 8, 3 / 8, 1 / 8])
    np.testing.assert_array_equal(sv.weights("loo", 3), [0, 0, 1])
    np.testing.assert_array_equal(sv.weights("size", 4, size=1), [0, 1, 0, 0])
    np.testing.assert_array_equal(sv.weights("banzhaf", 1), [1])
    for name in ("shapley", "banzhaf", "loo"):
        w = sv.weights(name, 7)
        assert w.shape == (7,) and w.dtype == jnp.float32
        np.testing.assert_allclose(float(w.sum()), 1.0, atol=1e-6)


def test_weights_custom_and_errors():
    p = sv.weights([0.2, 0.3, 0.5], 3)
    assert p.dtype == jnp.float32
    np.testing.assert_allclose(p, [0.2, 0.3, 0.5])
    sv.weights(np.full(3, 1 / 3), 3)
    sv.weights(jnp.array([0.0, 1.0]), 2)
    bad = [
        (("owen", 3), {}, "allowed"),
        (("size", 3), {}, "0..2"),
        (("size", 3), {"size": 3}, "0..2"),
        (("size", 3), {"size": -1}, "0..2"),
        (("shapley", 0), {}, ">= 1"),
        (([0.5, 0.5], 3), {}, "shape"),
        (([1.5, -0.5], 2), {}, "non-negative"),
        (([0.5, 0.4], 2), {}, "sum to 1"),
        (([np.nan, 1.0], 2), {}, "finite"),
    ]
    for args, kw, msg in bad:
        with pytest.raises(ValueError, match=msg):
            sv.weights(*args, **kw)


# ---------------------------------------------------------------- exact


def test_all_coalitions():
    c = sv.all_coalitions(3)
    assert c.shape == (8, 3) and c.dtype == jnp.bool_
    np.testing.assert_array_equal(c[5], [True, False, True])
    np.testing.assert_array_equal(_bitmask(sv.all_coalitions(6)), np.arange(64))


@pytest.mark.parametrize("n", range(1, 9))
def test_exact_matches_brute_force(n):
    rng = np.random.default_rng(n)
    values = rng.normal(size=(3, 2**n)).astype(np.float32)
    for name, p in _all_p(n, rng):
        want = _brute(values, p)
        np.testing.assert_allclose(sv.exact(values, p), want, atol=2e-5, err_msg=name)
        if name in ("shapley", "banzhaf", "loo"):
            np.testing.assert_allclose(sv.exact(values, name), want, atol=2e-5, err_msg=name)
    # jit with a traced p (one n suffices for the traced path)
    if n in (1, 5):
        p = _all_p(n, rng)[-1][1]
        np.testing.assert_allclose(_exact_jit(values, p), _brute(values, p), atol=2e-5)


def test_exact_bad_shapes():
    for m in (1, 6, 12):
        with pytest.raises(ValueError, match="2\\*\\*n"):
            sv.exact(np.zeros((2, m)), "shapley")
    with pytest.raises(ValueError, match="shape"):
        sv.exact(np.zeros(8), [0.5, 0.5])


def test_axioms():
    n = 5
    rng = np.random.default_rng(0)
    v = rng.normal(size=(4, 2**n)).astype(np.float32)
    w = rng.normal(size=(4, 2**n)).astype(np.float32)
    psi = sv.exact(v, "shapley")
    np.testing.assert_allclose(psi.sum(-1), v[:, -1] - v[:, 0], atol=1e-5)  # efficiency
    # symmetry: v depends on players 1 and 3 only through |C & {1,3}|
    sym = _game(n, lambda s: len(s & {1, 3}) ** 2 + 3.0 * (0 in s) - (4 in s) * len(s))
    # null player: player 2 never changes the value
    null = _game(n, lambda s: float(len(s - {2}) ** 2 + (0 in s and 1 in s)))
    for name, p in _all_p(n, rng):
        ps = sv.exact(sym, p)
        np.testing.assert_allclose(ps[1], ps[3], atol=1e-5, err_msg=name)
        np.testing.assert_allclose(sv.exact(null, p)[2], 0.0, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(
            sv.exact(2.0 * v - 3.0 * w, p), 2.0 * sv.exact(v, p) - 3.0 * sv.exact(w, p), atol=1e-4
        )


def test_textbook_games():
    # glove game: player 0 holds a left glove, players 1, 2 right gloves
    glove = _game(3, lambda s: min(len(s & {0}), len(s & {1, 2})))
    np.testing.assert_allclose(sv.exact(glove, "shapley"), [2 / 3, 1 / 6, 1 / 6], atol=1e-6)
    np.testing.assert_allclose(sv.exact(glove, "banzhaf"), [3 / 4, 1 / 4, 1 / 4], atol=1e-6)
    # majority game, 5 players, quota 3
    maj = _game(5, lambda s: float(len(s) >= 3))
    np.testing.assert_allclose(sv.exact(maj, "shapley"), [1 / 5] * 5, atol=1e-6)
    np.testing.assert_allclose(sv.exact(maj, "banzhaf"), [6 / 16] * 5, atol=1e-6)
    # weighted voting [quota 4; 3, 1, 1, 1]: player 0 pivotal unless first -> Shapley 3/4
    wv = _game(4, lambda s: float(sum((3, 1, 1, 1)[j] for j in s) >= 4))
    np.testing.assert_allclose(sv.exact(wv, "shapley"), [3 / 4, 1 / 12, 1 / 12, 1 / 12], atol=1e-6)
    # unanimity game u_T, T = {0, 2, 3} in n = 6
    t = {0, 2, 3}
    una = _game(6, lambda s: float(t <= s))
    members = np.array([j in t for j in range(6)], np.float32)
    np.testing.assert_allclose(sv.exact(una, "shapley"), members / 3, atol=1e-6)
    np.testing.assert_allclose(sv.exact(una, "banzhaf"), members / 4, atol=1e-6)
    np.testing.assert_allclose(sv.exact(una, "loo"), members, atol=1e-6)


# ---------------------------------------------------------------- sampling


def test_sample_coalitions_distribution():
    n, num = 5, 20000
    p = np.array([0.1, 0.2, 0.3, 0.25, 0.15], np.float32)
    s = np.asarray(_sample_jit(jax.random.key(0), n, p, num))
    assert s.shape == (n, num, n) and s.dtype == np.bool_
    for i in range(n):
        assert not s[i, :, i].any()
        sizes = s[i].sum(-1)
        freq = np.bincount(sizes, minlength=n) / num
        np.testing.assert_array_less(np.abs(freq - p), 5 * np.sqrt(p * (1 - p) / num) + 1e-9)
        for c in range(1, n):
            sub = s[i, sizes == c]
            q = c / (n - 1)
            incl = np.delete(sub.mean(0), i)
            se = np.sqrt(q * (1 - q) / len(sub))
            np.testing.assert_array_less(np.abs(incl - q), 5 * se + 1e-9)
    # degenerate distributions are hit exactly
    s = np.asarray(_sample_jit(jax.random.key(1), n, sv.weights("size", n, size=2), 64))
    assert (s.sum(-1) == 2).all()
    s = np.asarray(_sample_jit(jax.random.key(2), n, sv.weights("loo", n), 8))
    np.testing.assert_array_equal(s, np.broadcast_to(~np.eye(n, dtype=bool)[:, None], s.shape))


# ---------------------------------------------------------------- Monte Carlo


@pytest.mark.parametrize("name", ["shapley", "banzhaf", "size1", "custom"])
def test_monte_carlo_unbiased(name):
    n, m, nkeys = 4, 2, 2000
    rng = np.random.default_rng(1)
    p = dict(_all_p(n, rng))[name]
    table = jnp.asarray(rng.normal(size=(3, 2**n)), jnp.float32)
    want = np.asarray(sv.exact(table, p))
    keys = jax.random.split(jax.random.key(3), nkeys)
    for est in (_mc_many(keys, table, p, n, m), _mc_per_state_many(keys, table, p, n, m)):
        est = np.asarray(est)
        assert est.shape == (nkeys, 3, n)
        tol = 5 * est.std(0) / np.sqrt(nkeys) + 1e-5
        np.testing.assert_array_less(np.abs(est.mean(0) - want), tol)


def test_monte_carlo_loo_exact_and_vmap():
    n, b = 4, 3
    rng = np.random.default_rng(2)
    table = jnp.asarray(rng.normal(size=(b, 2**n)), jnp.float32)
    want = sv.exact(table, "loo")
    p = np.asarray(sv.weights("loo", n))
    keys = jax.random.split(jax.random.key(0), 2)
    np.testing.assert_allclose(_mc_many(keys, table, p, n, 1)[1], want, atol=1e-6)
    np.testing.assert_allclose(_mc_per_state_many(keys, table, p, n, 2)[0], want, atol=1e-6)
    # vmap over states (each its own key) == per-state, and same key == shared coalitions
    p = np.asarray(sv.weights("shapley", n))
    per = jax.jit(jax.vmap(lambda k, t: sv.monte_carlo(_shared_fn(t), k, n, p, 2)))
    same = per(jnp.stack([keys[0]] * b), table)
    np.testing.assert_allclose(same, _mc_many(keys, table, p, n, 2)[0], atol=1e-6)
    assert per(jax.random.split(keys[1], b), table).shape == (b, n)


def test_single_value_fn_call_and_mask_shapes():
    n, m, b = 3, 2, 5
    rng = np.random.default_rng(3)
    table = jnp.asarray(rng.normal(size=(b, 2**n)), jnp.float32)
    seen = []

    def counted(fn):
        def f(masks):
            seen.append((masks.shape, masks.dtype))
            return fn(masks)

        return f

    shared = jax.jit(lambda k: sv.monte_carlo(counted(_shared_fn(table)), k, n, "shapley", m))
    assert shared(jax.random.key(0)).shape == (b, n)
    assert seen == [((2 * n * m, n), jnp.bool_)]
    seen.clear()
    per = counted(_per_state_fn(table))
    out = jax.jit(lambda k: sv.monte_carlo_per_state(per, k, n, "banzhaf", m, b))(jax.random.key(0))
    assert out.shape == (b, n) and seen == [((2 * n * m, b, n), jnp.bool_)]
    seen.clear()
    out = jax.jit(lambda k: sv.credit_per_state(per, k, n, "banzhaf", 0, b))(jax.random.key(0))
    assert seen == [((2**n, b, n), jnp.bool_)]
    np.testing.assert_allclose(out, sv.exact(table, "banzhaf"), atol=1e-6)
    seen.clear()
    out = sv.exact_from_fn(counted(_shared_fn(table)), n, "shapley")
    assert seen == [((2**n, n), jnp.bool_)]
    np.testing.assert_allclose(out, sv.exact(table, "shapley"), atol=1e-6)
