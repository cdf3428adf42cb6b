"""MJX-Warp (`physics_impl="warp"`, `--physics-impl warp`) on the CPU against MJX's JAX
implementation (HalfCheetah; Walker2d; Ant with its contact forces; Humanoid 17x1 with its
body quantities, read from either implementation's data): the same reset, the same trajectories
from the same key and actions (also under vmap and nested vmap, whose worlds share MJX-Warp's
contact list), one trainer chunk; and the one-line refusal where warp-lang is missing, the one
test here that runs without it.

The warp tests are skipped where warp-lang cannot be imported. MJX-Warp's first CPU compile
builds MuJoCo Warp's kernels (~40 s, then cached by warp under ~/.cache/warp); each program
here is built once for the module (`_rollout`).
"""

import dataclasses
import functools

import jax
import numpy as np
import pytest
from test_train import TINY

from mbca_jax import train
from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.envs import make, physics

needs_warp = pytest.mark.skipif(
    not physics.warp_importable(), reason='MJX-Warp needs warp-lang: pip install -e ".[warp]"'
)

# 8 Newton iterations: where the solver converges on these robots (16 or 50 change nothing), so
# the two implementations solve the same contact problems. At the robots' own budgets
# (HalfCheetah 2, Ant 4) the solver stops short at some contact onsets, and the two stop at
# different points (as MuJoCo C with 2 iterations parts from C with 4 there): one step from the
# same state then differs by up to O(1) on those steps (a median of 2e-2 in HalfCheetah's
# observations, 3e-5 in Ant's). Each stays as faithful to MuJoCo C
# (experiments/physics_fidelity.py --physics-impl warp).
ITERATIONS = 8
ENVS, STEPS = 6, 20
ROBOTS = {"halfcheetah": {}, "ant": {"contact_forces": True}, "humanoid": {}, "walker2d": {}}
# Tolerances (float32 on both; different kernels sum in different orders, and MuJoCo Warp's
# solver is its own code): one step from the same state agrees to 2e-4 in the observations
# (joint velocities, Ant's clipped contact forces) and 7e-6 in the rewards, measured on these
# keys and actions at every step: bounds 5x and 15x that. Free runs start 1e-7 apart in qpos,
# stay within 3e-4 for 5 steps (bound 1e-3), and then part as fast as MJX-JAX parts from itself
# when its reset qpos is scaled by 1 + 1e-7 (the contacts amplify any float32 difference:
# 0.4 in HalfCheetah's observations by step 20, for both); warp's free run may part from jax's
# by at most CHAOS_FACTOR times that perturbed run's largest difference.
ONE_STEP_OBS_ATOL, ONE_STEP_REWARD_ATOL = 1e-3, 1e-4
FREE_STEPS, FREE_OBS_ATOL, CHAOS_FACTOR = 5, 1e-3, 10.0


@functools.cache
def _env(name: str, impl: str):
    return make(name, physics_impl=impl, solver_iterations=ITERATIONS, **ROBOTS[name])


def _actions(env) -> np.ndarray:
    rng = np.random.default_rng(1)
    shape = (STEPS, ENVS, env.n_agents, env.act_dim)
    return rng.uniform(-1, 1, shape).astype(np.float32)


@functools.cache
def _rollout(name: str, impl: str, batch: str = "flat", qpos_scale: float = 1.0):
    """reset + STEPS steps of ENVS envs from the same keys and actions: batch "flat" (one
    vmap), "nested" (2 x 3: a vmap of vmaps, as seeds x envs in the trainer) or "one" (env 4
    alone, no vmap); the reset qpos scaled by `qpos_scale`. Numpy: (final state, reset obs,
    (obs, reward, done, overflowed) of every step, every step's state before it)."""
    env = _env(name, impl)
    step, reset = env.step, env.reset
    for _ in range({"flat": 1, "nested": 2, "one": 0}[batch]):
        step, reset = jax.vmap(step), jax.vmap(reset)
    keys, acts = jax.random.split(jax.random.PRNGKey(0), ENVS), _actions(env)
    if batch == "nested":
        keys, acts = keys.reshape(2, 3, 2), acts.reshape(STEPS, 2, 3, *acts.shape[2:])
    elif batch == "one":
        keys, acts = keys[4], acts[:, 4]

    def run(keys, acts):
        s0 = reset(keys)
        s0 = s0.replace(data=s0.data.replace(qpos=s0.data.qpos * qpos_scale))

        def body(s, a):
            new = step(s, a)
            over = env.physics.overflowed(new.data)
            return new, ((new.obs, new.reward, new.done, over), s)

        s, (out, before) = jax.lax.scan(body, s0, acts)
        return s, s0.obs, out, before

    state, obs0, out, before = jax.device_get(jax.jit(run)(keys, acts))
    if batch == "nested":
        flat = lambda x: x.reshape(x.shape[0], ENVS, *x.shape[3:])  # noqa: E731
        obs0, out = obs0.reshape(ENVS, *obs0.shape[2:]), tuple(map(flat, out))
    return state, obs0, out, before


@functools.cache
def _one_steps_on_warp(name: str):
    """Every step of the jax rollout taken again on warp from jax's state before it (its
    qpos, qvel, warm start, time and the bodies' inertial positions, where Humanoid's
    centre-of-mass velocity starts, in warp data; the rest of the env state as it was): the
    (STEPS, ENVS) new states, a nested vmap over steps and envs."""
    env = _env(name, "warp")
    before = _rollout(name, "jax")[3]

    def one(state, a):
        d = state.data
        fields = dict(qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart, time=d.time)
        fields["xipos"] = d.xipos
        return env.step(state.replace(data=env.physics.make_data().replace(**fields)), a)

    return jax.device_get(jax.jit(jax.vmap(jax.vmap(one)))(before, _actions(env)))


@needs_warp
@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_warp_steps_the_robot_as_jax_does(name):
    """Same key, same actions: the same reset observations (physics-free: qpos, qvel); every
    step from jax's state gives the observations (Ant's with its contact forces), rewards and
    dones jax's gave; free runs agree for 5 steps and part no faster than float32 chaos
    (above); no world ran out of contact slots."""
    _, obs0_j, (obs_j, rew_j, done_j, _), _ = _rollout(name, "jax")
    _, obs0_w, (obs_w, rew_w, done_w, over_w), _ = _rollout(name, "warp")
    np.testing.assert_array_equal(obs0_w, obs0_j)
    one = _one_steps_on_warp(name)
    np.testing.assert_allclose(one.obs, obs_j, rtol=0, atol=ONE_STEP_OBS_ATOL)
    np.testing.assert_allclose(one.reward, rew_j, rtol=0, atol=ONE_STEP_REWARD_ATOL)
    np.testing.assert_array_equal(one.done, done_j)
    np.testing.assert_allclose(obs_w[:FREE_STEPS], obs_j[:FREE_STEPS], rtol=0, atol=FREE_OBS_ATOL)
    np.testing.assert_array_equal(done_w, done_j)
    obs_p = _rollout(name, "jax", qpos_scale=1.0 + 1e-7)[2][0]
    assert np.abs(obs_w - obs_j).max() <= CHAOS_FACTOR * np.abs(obs_p - obs_j).max()
    assert not over_w.any()


@needs_warp
def test_nested_vmap_and_one_env_step_the_worlds_as_one_vmap_does():
    """Ant on warp vmapped over 6 envs, over 2 x 3 (a vmap of vmaps) and one env alone (env
    4, no vmap): the same trajectories, no overflow although all 6 worlds' contacts share one
    list while they step, and every state keeps one world's contact list (nconmax slots)."""
    flat_state, obs0, flat, _ = _rollout("ant", "warp")
    nested_state, obs0_n, nested, _ = _rollout("ant", "warp", "nested")
    one_state, obs0_1, one, _ = _rollout("ant", "warp", "one")
    np.testing.assert_array_equal(obs0_n, obs0)
    np.testing.assert_array_equal(obs0_1, obs0[4])
    for a, b, c in zip(flat, nested, one, strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-6)
        np.testing.assert_allclose(c, a[:, 4], rtol=0, atol=1e-6)
    assert not (flat[3].any() or nested[3].any() or one[3].any())
    warp = _env("ant", "warp").physics
    nconmax = warp.nconmax
    assert nconmax == 4  # Ant's four feet touch the floor (physics.world_sizes)
    # The contact list 6 worlds step on is the one MJX-Warp makes for them.
    six = warp._make(6)._impl
    for k, v in warp._shared_fields(6).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(getattr(six, k)), err_msg=k)
    for state in (flat_state, nested_state, one_state):
        assert state.data._impl.contact__dist.shape == (nconmax,)
    assert nested_state.data.qpos.shape == (2, 3, flat_state.data.qpos.shape[-1])


def test_warp_without_warp_lang_is_one_config_error(monkeypatch, capsys, tmp_path):
    """Where warp-lang cannot be imported (here: the import check says so), --physics-impl
    warp is refused by the config check, before anything is built or compiled, with the
    install line; the command line exits 2 with that one line and writes nothing; envs.make
    refuses it too. An unknown implementation is refused by name."""
    monkeypatch.setattr(physics, "warp_importable", lambda: False)
    with pytest.raises(ConfigError, match='pip install -e ".\\[warp\\]"') as e:
        TrainConfig(physics_impl="warp").validate_fields()
    assert e.value.flag == "--physics-impl"
    TrainConfig(physics_impl="jax").validate_fields()
    with pytest.raises(ConfigError, match="allowed: jax, warp"):
        TrainConfig(physics_impl="wrap").validate_fields()
    with pytest.raises(RuntimeError, match="mujoco-mjx\\[warp\\]"):
        make("halfcheetah", physics_impl="warp")
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        train.main(["--physics-impl", "warp", "--out", str(out), "--quiet"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--physics-impl" in err[0] and "pip install" in err[0], err
    assert not out.exists()


def test_auto_runs_the_measured_robots_on_warp_on_a_single_gpu_with_warp_lang(monkeypatch):
    """physics_impl "auto" (the default) is warp for HalfCheetah and Ant on one GPU where
    warp-lang imports, jax otherwise (a CPU, several devices, no warp-lang, another robot);
    `resolved` names the choice (config.json's), the robot is built on it, and an explicit
    implementation stays as given."""
    from mbca_jax.envs import build

    monkeypatch.setattr(physics, "warp_importable", lambda: True)
    assert physics.auto_impl("halfcheetah", "gpu", 1) == "warp"
    assert physics.auto_impl("ant", "gpu", 1) == "warp"
    assert physics.auto_impl("hopper", "gpu", 1) == "jax"
    assert physics.auto_impl("ant", "gpu", 2) == "jax"
    assert physics.auto_impl("ant", "cpu", 1) == "jax"
    monkeypatch.setattr(physics, "warp_importable", lambda: False)
    assert physics.auto_impl("ant", "gpu", 1) == "jax"
    cfg = TrainConfig(env="ant")
    assert cfg.physics_impl == "auto" and cfg.resolved().physics_impl == "jax"  # this CPU
    assert build.env_options(cfg)["physics_impl"] == "jax"
    import mbca_jax.envs

    monkeypatch.setattr(
        mbca_jax.envs, "physics_auto", lambda robot, backend, n: (robot, backend, n)
    )
    here = ("ant", jax.default_backend(), jax.device_count())
    assert TrainConfig(env="Ant").resolved().physics_impl == here  # the canonical name, here
    assert TrainConfig(env="ant", physics_impl="jax").resolved().physics_impl == "jax"


def test_warp_on_several_devices_is_refused_naming_the_fix():
    """`--devices 2` with warp is one ConfigError naming the fix (GSPMD would not partition
    its FFI step), raised before the visible devices are counted; one device plans as before.
    (`--devices` unset: the runner takes the most devices `plan` accepts, so one for warp.)"""
    from mbca_jax.run import parallel

    warp = dataclasses.replace(TINY, physics_impl="warp")  # plan reads the field alone
    assert parallel.plan(warp, 1) == (1, 1)
    with pytest.raises(ConfigError, match="warp runs on one device") as e:
        parallel.plan(warp, 2)
    assert e.value.flag == "--physics-impl" and "--devices 1" in str(e.value)
    assert parallel.plan(dataclasses.replace(warp, physics_impl="jax"), 1) == (1, 1)


# test_train.py's TINY (2 seeds x 4 envs x 8 steps, episodes of 10 steps, so envs auto-reset
# inside the chunk; the smallest networks) on HalfCheetah's own 2 / 4 solver, one chunk.
TINY_WARP = dataclasses.replace(
    TINY, env="halfcheetah", solver_iterations=0, total_steps=2 * 4 * 8, physics_impl="warp"
)


@needs_warp
def test_one_trainer_chunk_on_warp_has_finite_metrics():
    """One chunk of MB-Shapley training on MJX-Warp (seeds x envs: a nested vmap of its step):
    every phase finite, finite losses, episodes finished, finite parameters."""
    cfg = TINY_WARP
    trainer = train.make_trainer(cfg)
    assert trainer.env.physics.impl == "warp"
    ts, m = trainer.chunk(trainer.init_seeds(jax.random.PRNGKey(0)))
    m = jax.device_get(m)
    for phase in train.PHASES:
        assert np.all(m[f"finite_{phase}"]), phase
    for key in ("critic_loss", "actor_loss", "mean_reward", "model_loss_state"):
        assert np.all(np.isfinite(m[key])), key
    assert np.all(m["episodes"].sum(axis=-1) > 0), "no episode finished"
    assert np.all(np.asarray(ts.iteration) == cfg.iterations_per_chunk)
    for leaf in jax.tree.leaves((ts.actor, ts.critic, ts.model)):
        assert np.all(np.isfinite(leaf))
