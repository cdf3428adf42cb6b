"""mbca_jax.streams and what runs on its streams: the same results in any grouping (on a CPU
the stream annotations are ignored; the programs' data flow is what is tested here, the
trainer's whole outputs in tests/test_golden.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax import envs, rollout, streams
from mbca_jax import networks as nets
from mbca_jax import normalization as norm


def test_beside_computes_what_the_function_computes():
    f = lambda x, tree: {"y": jnp.sin(x) @ tree["w"], "n": tree["n"] + 1}
    x, tree = jnp.arange(6.0).reshape(2, 3), {"w": jnp.ones((3, 2)), "n": jnp.int32(4)}
    got = jax.jit(streams.beside(f, stream=2))(x, tree)
    want = f(x, tree)
    np.testing.assert_array_equal(got["y"], want["y"])
    assert int(got["n"]) == 5
    assert "_xla_stream_annotation" in jax.jit(streams.beside(f)).lower(x, tree).as_text()
    with pytest.raises(ValueError, match="stream must be >= 1"):
        streams.beside(f, stream=0)


def test_collect_in_parts_gives_the_same_batch():
    """--collect-parts: the envs in groups, the sampling noise drawn for all at once, so the
    batch and final states are those of one group of all envs (to the rounding of XLA code
    compiled for another batch size)."""
    env = envs.make("halfcheetah")
    n = 4
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    actor = nets.actor_init(jax.random.PRNGKey(1), env.n_agents, env.obs_dim, env.act_dim, (8,))
    stats = norm.init_stats((env.n_agents, env.obs_dim))
    run = jax.jit(
        lambda s, full, key, parts: rollout.collect(
            env, actor, stats, s, full, key, length=3, obs_norm=True, fixed_std=False,
            parts=parts,
        ),
        static_argnums=3,
    )  # fmt: skip
    full = jnp.zeros((n,), bool)
    one = run(state, full, jax.random.PRNGKey(2), 1)
    two = run(state, full, jax.random.PRNGKey(2), 2)
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(two), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-3)  # contacts amplify rounding
    assert one[1].action.shape == (3, n, env.n_agents, env.act_dim)
    with pytest.raises(ValueError, match="divide the 4 envs"):
        run(state, full, jax.random.PRNGKey(2), 3)
