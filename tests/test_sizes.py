"""mbca_jax.run.sizes: sizes that cannot run are refused before anything is allocated."""

import dataclasses
import math

import jax
import numpy as np
import pytest

from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.run import sizes

CFG = TrainConfig(env="ant", num_envs=8, rollout_length=4, model_minibatch_size=16)


def test_env_state_bytes_is_the_reset_states_size():
    env = CFG.checked_env()
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    want = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    assert sizes.env_state_bytes(env) == want > 1000


def test_min_chunk_bytes_adds_envs_transitions_and_credit_layers():
    env = CFG.checked_env()
    n, o, a, s = env.n_agents, env.obs_dim, env.act_dim, env.state_dim
    per_t = (2 * n * o + 2 * s + 2 * n * a + n + 7) * 4
    layer = CFG.steps_per_iteration * 2 * n * 128 * 4  # M = 1: 2n coalitions, 128 wide
    want = CFG.num_seeds * (2 * 8 * sizes.env_state_bytes(env) + 32 * per_t + 2 * layer)
    assert sizes.min_chunk_bytes(CFG, env) == want
    mappo = dataclasses.replace(CFG, credit="shared")  # no credit pass
    assert sizes.min_chunk_bytes(mappo, env) == want - CFG.num_seeds * 2 * layer


def test_check_memory_refuses_a_chunk_beyond_the_device(monkeypatch):
    env = CFG.checked_env()
    need = sizes.min_chunk_bytes(CFG, env)
    monkeypatch.setattr(sizes, "memory_limit", lambda device=None: (need - 1, "a small card"))
    with pytest.raises(ConfigError, match="--num-envs.*a small card"):
        sizes.check_memory(CFG, env)
    sizes.check_memory(CFG, env, num_devices=2)  # half of it on each of two devices
    monkeypatch.setattr(sizes, "memory_limit", lambda device=None: (None, "unknown"))
    sizes.check_memory(CFG, env)  # nothing known: nothing refused


def test_check_int32_names_the_flag_of_the_array_too_large():
    env = CFG.checked_env()
    n, o = env.n_agents, env.obs_dim
    fits = (2**31 - 1) // (n * o)  # transitions per array at the limit
    ok = dataclasses.replace(CFG, num_seeds=1, num_envs=fits, rollout_length=1, credit="shared")
    sizes.check_int32(ok, n, o)
    with pytest.raises(ConfigError, match="--num-envs"):
        sizes.check_int32(dataclasses.replace(ok, num_envs=fits + 1), n, o)
    with pytest.raises(ConfigError, match="--rollout-length"):
        sizes.check_int32(dataclasses.replace(ok, num_envs=1, rollout_length=fits + 1), n, o)
    exact = dataclasses.replace(CFG, num_seeds=1, num_samples=0, num_envs=2**14, rollout_length=8)
    assert 2**14 * 8 * 2**8 * 128 > 2**31  # 256 coalitions per state, 128 wide
    with pytest.raises(ConfigError, match="--credit-chunk"):
        sizes.check_int32(exact, n, o)
    sizes.check_int32(dataclasses.replace(exact, credit_chunk=2**10), n, o)
    assert math.prod((2**10, 2**8, 128)) < 2**31 and np.int32(2**31 - 1) > 0
