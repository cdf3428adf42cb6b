"""Spec of `mbca_jax.envs`: physics against MuJoCo C, the agent <-> joint mapping, layouts,
errors, compilation and episode bookkeeping.

Compiling an MJX step takes ~7-18 s on a CPU, so compiled functions are shared: one
`Robot` per robot (default env, its jitted reset, one jitted vmapped step and one rollout),
and one jitted step per extra env configuration (`_stepper`). Every step function is only ever
called on a batch of exactly `B` envs (`_run` pads smaller batches), so each compiles once.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mbca_jax.envs import DEFAULT_PARTITION, PARTITIONS, SOLVER_DEFAULTS, load_model, make
from mbca_jax.envs.build import from_config

# The tests run tiny batches, so compile time is all that matters: LLVM without optimization
# compiles an MJX step in half the time (~7 s instead of ~14 s on this CPU). Same HLO, same
# semantics; only the machine code is slower.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

# HumanoidStandup (Humanoid's model lying down, another ~1 min of compiles) has its own test.
ROBOTS = ("halfcheetah", "ant", "swimmer", "hopper", "walker2d", "reacher", "humanoid")
B = 48  # batch size of every jitted step (also the number of teacher-forced steps)
# An uneven custom partition: agent 1 has two padded action slots. The same env also checks
# truncation (episode_length=5), which saves one compile.
PAD_PARTITION = (("bthigh", "bshin", "bfoot", "fthigh"), ("fshin", "ffoot"))
PAD_EPISODE = 5


# ----------------------------------------------------------------------------- shared pieces


# Batches are assembled on the host with numpy (eager jnp ops on the ~100 leaves of mjx.Data
# would compile one small program per leaf shape) and handed to jitted functions as jax arrays
# (`_dev`), so every call of a step function sees the same argument types.


def _tile(state, n):
    return jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], n, axis=0), state)


def _stack(states):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *states)


def _row(batch, i):
    return jax.tree.map(lambda x: np.asarray(x)[i], batch)


def _dev(tree):
    return jax.device_put(tree)


def _run(step, states, actions):
    """`step` (jit(vmap(env.step))) on n <= B envs, padded to B rows by repeating the last;
    returns the n rows as numpy."""
    n = int(np.shape(actions)[0])
    assert n <= B
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], B - n, axis=0)])
    states = jax.tree.map(lambda x: pad(np.asarray(x)), states)
    out = step(_dev(states), _dev(pad(np.asarray(actions, np.float32))))
    return jax.tree.map(lambda x: np.asarray(x)[:n], out)


def _adapt(env, state):
    """A single-env state of another env of the same robot as a fresh episode of `env` (same
    physics, `obs` shaped for env's partition; `step` never reads the incoming obs)."""
    zero_f, zero_i, no = np.float32(0), np.int32(0), np.bool_(False)
    return state.replace(
        obs=np.zeros((env.n_agents, env.obs_dim), np.float32),
        done=no,
        terminated=no,
        truncated=no,
        step_count=zero_i,
        episode_return=zero_f,
        episode_length=zero_i,
    )


class Robot:
    """The default env of one robot and its compiled functions."""

    def __init__(self, name: str):
        self.name = name
        self.env = env = make(name)
        self.reset = _jit(env.reset)
        self.step = _jit(jax.vmap(env.step))

        def rollout(state, key, length=10):
            def body(carry, _):
                s, k = carry
                k, sub = jax.random.split(k)
                a = jax.random.uniform(
                    sub, s.obs.shape[:1] + (env.n_agents, env.act_dim), minval=-1.0, maxval=1.0
                )
                s = jax.vmap(env.step)(s, a)
                return (s, k), s.reward

            (state, key), rewards = jax.lax.scan(body, (state, key), None, length=length)
            return state, key, rewards

        self.rollout = _jit(rollout)

    @functools.cached_property
    def settled(self):
        """Reset, then 10 zero-action steps: the robot has landed on the floor."""
        s = _tile(self.reset(jax.random.PRNGKey(0)), B)
        zeros = np.zeros((B, self.env.n_agents, self.env.act_dim), np.float32)
        for _ in range(10):
            s = _run(self.step, s, zeros)
        assert not bool(s.done.any())
        return _row(s, 0)


_ROBOTS: dict[str, Robot] = {}
_STEPPERS: dict[tuple, tuple] = {}


def _robot(name: str) -> Robot:
    if name not in _ROBOTS:
        _ROBOTS[name] = Robot(name)
    return _ROBOTS[name]


def _stepper(name, partition=None, **options):
    """An env of another configuration and its jit(vmap(step)), built once per session."""
    key = (name, partition, tuple(sorted(options.items())))
    if key not in _STEPPERS:
        env = make(name, partition=partition, **options)
        _STEPPERS[key] = env, _jit(jax.vmap(env.step))
    return _STEPPERS[key]


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request) -> Robot:
    return _robot(request.param)


def _qadr(m, joint):
    return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _vadr(m, joint):
    return int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _jname(m, j):
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(j))


def _c_rollout(m, qpos, qvel, ctrls, n_frames):
    """MuJoCo C: qpos, qvel, qacc_warmstart before/after each control step (T+1 rows)."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m, d)
    out = [[d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy()]]
    for u in ctrls:
        d.ctrl[:] = u
        for _ in range(n_frames):
            mujoco.mj_step(m, d)
        out.append([d.qpos.copy(), d.qvel.copy(), d.qacc_warmstart.copy()])
    return tuple(np.array(x) for x in zip(*out, strict=True))


# ----------------------------------------------------------------------------- physics

# Seeds of the teacher-forced comparison. With ant's seed 3 the C trajectory stays healthy
# (torso z in [0.5, 0.84]) for all 48 steps, so no row is lost to an auto-reset (seeds 0-2 leave
# [0.2, 1.0]: Brax's ant torso has no collision geometry and can sink below the floor). Under
# random actions the hopper falls within 11-32 steps (seeds 0-7, MuJoCo C); with its seed 4 the
# first 32 rows stay healthy (the rest start fallen, terminate and are left out); walker2d's
# seed 0 stays healthy for all 48.
TF_SEED = {
    "halfcheetah": 0,
    "ant": 3,
    "swimmer": 0,
    "hopper": 4,
    "walker2d": 0,
    "reacher": 0,
    "humanoid": 0,
}
TF_MIN_ROWS = {"hopper": 30, "humanoid": 20}  # B for the others


def _teacher_forced_errors(robot: Robot, step, seed: int):
    """From MuJoCo C's state (qpos, qvel, warm start) at each of B steps of a C rollout with
    the XML's own solver settings, one env.step vs one C control step. Per-step max-abs errors
    of qpos and qvel, over the steps the env did not end (an auto-reset replaces the state)."""
    env = robot.env
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (B, env.n_agents, env.act_dim)).astype(np.float32)
    s0 = robot.reset(jax.random.PRNGKey(seed))
    ctrls = np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts)), np.float64)
    q_c, v_c, w_c = _c_rollout(
        load_model(robot.name),
        np.asarray(s0.data.qpos, np.float64),
        np.asarray(s0.data.qvel, np.float64),
        ctrls,
        env.n_frames,
    )
    f32 = lambda x: np.asarray(x, np.float32)
    batch = _tile(s0, B)
    batch = batch.replace(
        data=batch.data.replace(
            qpos=f32(q_c[:-1]), qvel=f32(v_c[:-1]), qacc_warmstart=f32(w_c[:-1])
        )
    )
    out = _run(step, batch, acts)
    keep = ~np.asarray(out.done)
    err_q = np.abs(np.asarray(out.data.qpos, np.float64) - q_c[1:]).max(axis=1)
    err_v = np.abs(np.asarray(out.data.qvel, np.float64) - v_c[1:]).max(axis=1)
    return err_q[keep], err_v[keep]


def test_loading_a_robot_prints_no_known_mujoco_warning(capfd, tmp_path, monkeypatch):
    """Brax's half_cheetah.xml uses the deprecated `settotalmass`: MuJoCo's warning about it
    reaches neither the terminal nor a MUJOCO_LOG.TXT, and the mass is still scaled to 14."""
    monkeypatch.chdir(tmp_path)
    capfd.readouterr()
    m = load_model("halfcheetah")
    out, err = capfd.readouterr()
    assert "settotalmass" not in out + err, out + err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert float(np.sum(m.body_mass)) == pytest.approx(14.0)
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own handler is back


def test_solver_defaults():
    # The env runs Newton with 4 line-search steps and 2 iterations (HalfCheetah, Swimmer,
    # Hopper, Reacher) or 4 (Ant, Walker2d); MuJoCo C's reference (load_model) keeps the XML's
    # (4 or, Swimmer, 8 iterations, Reacher MuJoCo's default 100; 50 line-search steps).
    its_of = {"halfcheetah": 2, "ant": 4, "swimmer": 2, "hopper": 2, "walker2d": 4, "reacher": 2}
    its_of |= {"humanoid": 4, "humanoidstandup": 8}
    assert SOLVER_DEFAULTS == {
        n: {"solver_iterations": its, "ls_iterations": 4} for n, its in its_of.items()
    }
    for name in its_of:
        env = make(name)
        its = its_of[name]
        assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (its, 4)
        ref = load_model(name)
        xml_its = {"swimmer": 8, "reacher": 100, "humanoid": 8, "humanoidstandup": 8}.get(name, 4)
        assert (ref.opt.iterations, ref.opt.ls_iterations) == (xml_its, 50)
    assert make("ant", solver_iterations=3, ls_iterations=7).mj_model.opt.iterations == 3


def test_one_step_matches_mujoco_c(robot):
    # Measured at 2 iterations (seeds above; Ant's default is 4, closer still): median qpos /
    # qvel error 1.4e-7 / 5.5e-6 (halfcheetah), 4.1e-7 / 1.2e-5 (ant). The tail is heavy: 12% (halfcheetah) / 19% (ant) of steps are off by more
    # than 1e-3 in qpos (worst 0.2 / 0.05): contact onsets, where 2 Newton iterations do not
    # converge. MuJoCo C itself with 2 iterations leaves C with 4 at exactly these steps, so
    # this is the solver setting, not MJX. Hence the median.
    # Hopper at 2 iterations (its default) and walker2d at 4 (its default): median qpos / qvel
    # error 9.9e-9 / 5.0e-7 and 1.1e-7 / 1.3e-5, worst qpos 1.1e-7 and 1.9e-6; walker2d at 2
    # has Ant's heavy tail (19% of steps above 1e-3, worst 0.05), hence its 4.
    err_q, err_v = _teacher_forced_errors(robot, robot.step, TF_SEED[robot.name])
    assert len(err_q) >= TF_MIN_ROWS.get(robot.name, B)  # rows whose episode did not end
    assert np.median(err_q) < 1e-4, np.median(err_q)
    assert np.median(err_v) < 1e-3, np.median(err_v)


def test_one_solver_iteration_is_not_enough():
    # Why no robot's default is 1 iteration: with 1, Ant's one-step qvel error has median 0.42
    # (qpos 8e-3; the test above would fail); with 2 it is 1.2e-5, with its default 4 smaller.
    # (physics_fidelity.py, from zero warm starts, measured a median of 1.16.)
    robot = _robot("ant")
    env1, step1 = _stepper("ant", solver_iterations=1)
    assert env1.mj_model.opt.iterations == 1
    _, err_v1 = _teacher_forced_errors(robot, step1, TF_SEED["ant"])
    _, err_v2 = _teacher_forced_errors(robot, robot.step, TF_SEED["ant"])
    assert len(err_v1) >= B // 2
    assert np.median(err_v1) > 1e-1, np.median(err_v1)
    assert np.median(err_v1) > 1000 * np.median(err_v2)


# The free run checks what env.step carries from step to step (warm start, time), the same code
# for every robot: HalfCheetah and Ant in the default run, the others (one compile each at their
# XML's solver settings) under -m slow; every robot's physics against C, one step at a time, is
# test_one_step_matches_mujoco_c's.
FREE_RUN_DEFAULT = ("halfcheetah", "ant")


@pytest.mark.parametrize(
    "name",
    [n if n in FREE_RUN_DEFAULT else pytest.param(n, marks=pytest.mark.slow) for n in ROBOTS],
)
def test_free_run_matches_mujoco_c(name):
    """10 control steps of env.step (carrying its own state: warm start, time) against MuJoCo
    C with the same solver settings as the XML (4 iterations, 50 line-search steps)."""
    robot = _robot(name)
    m_c = load_model(robot.name)
    env, step = _stepper(
        robot.name, solver_iterations=m_c.opt.iterations, ls_iterations=m_c.opt.ls_iterations
    )
    n_envs, horizon = 4, 10
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (horizon, n_envs, env.n_agents, env.act_dim)).astype(np.float32)
    s0 = _stack([_adapt(env, robot.reset(jax.random.PRNGKey(10 + e))) for e in range(n_envs)])
    s, q_x = s0, []
    for t in range(horizon):
        s = _run(step, s, acts[t])
        assert not bool(s.done.any())
        q_x.append(np.asarray(s.data.qpos, np.float64))
    q_x = np.stack(q_x, axis=1)  # (E, T, nq)
    worst = 0.0
    for e in range(n_envs):
        ctrls = np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts[:, e])), np.float64)
        q_c, _, _ = _c_rollout(
            m_c, np.asarray(s0.data.qpos[e]), np.asarray(s0.data.qvel[e]), ctrls, env.n_frames
        )
        worst = max(worst, float(np.abs(q_x[e] - q_c[1:]).max()))
    # Measured on these 4 starts: worst 6.4e-6 (halfcheetah), 3.1e-5 (ant); on 6 other starts
    # per robot up to 3e-4 (halfcheetah, after a contact event at step 8). 1e-3 leaves a 3x
    # margin over the worst seen. The env's default solver (2 iterations) is not checked here:
    # on 5 of these 8 starts it leaves C by 0.01-0.26 within 10 steps, from the first contact
    # onset it does not converge on (see test_one_step_matches_mujoco_c).
    assert worst < 1e-3, worst


# ----------------------------------------------------------------------------- agent mapping

MAPPING_CASES = [(n, p) for n in ROBOTS for p in PARTITIONS[n]] + [("halfcheetah", PAD_PARTITION)]
MAPPING_IDS = [f"{n}-{p if isinstance(p, str) else 'uneven'}" for n, p in MAPPING_CASES]
# Stepped by their own step where that step is compiled anyway (each robot's default, the uneven
# one, Humanoid's 9|8 shared with test_humanoid_observation_is_gymnasiums); the other presets
# (the same physics, other maps) are driven through their robot's default step with the same
# ctrl and observed by `env.observe` (test_observe_is_what_step_observes ties it to `step`),
# and step themselves under -m slow.
OWN_STEP = {(n, DEFAULT_PARTITION[n]) for n in ROBOTS} | {("halfcheetah", PAD_PARTITION)}
OWN_STEP |= {("humanoid", "9|8")}
STEPPED_CASES = [
    pytest.param(n, p, True, id=i)
    for (n, p), i in zip(MAPPING_CASES, MAPPING_IDS, strict=True)
    if (n, p) in OWN_STEP
] + [
    pytest.param(n, p, own, id=f"{i}-{'own-step' if own else 'default-step'}", marks=marks)
    for (n, p), i in zip(MAPPING_CASES, MAPPING_IDS, strict=True)
    if (n, p) not in OWN_STEP
    for own, marks in ((False, ()), (True, pytest.mark.slow))
]
# Robots with presets observed through their default step.
OBSERVED_ROBOTS = sorted({n for n, p in MAPPING_CASES if (n, p) not in OWN_STEP})


def _mapping_env(name, partition):
    if partition == PAD_PARTITION:
        return _stepper(name, PAD_PARTITION, episode_length=PAD_EPISODE)
    default = DEFAULT_PARTITION[name]
    if partition == default:
        return _robot(name).env, _robot(name).step
    return _stepper(name, partition)


def _default_actions(env, default, acts):
    """acts (n, N, A) of `env` as actions of `default` (the same robot's default env): every
    actuator's action moved from env's slot for it to default's."""
    slot = {u: (i, k) for i, us in enumerate(env.agent_actuators) for k, u in enumerate(us)}
    out = np.zeros((len(acts), default.n_agents, default.act_dim), np.float32)
    for i, us in enumerate(default.agent_actuators):
        for k, u in enumerate(us):
            out[:, i, k] = acts[(slice(None), *slot[u])]
    return out


def _ctrl(env, acts):
    return np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts)))


def _mapping_step(name, env, step, acts):
    """acts (n, N, A) of `env` stepped from the robot's settled state: (done, qpos, qvel, obs)
    by `step` (env's own), or, without it, by the robot's default step on the same ctrl
    (exactly) with env's observation of the stepped state."""
    robot = _robot(name)
    if step is not None:
        out = _run(step, _tile(_adapt(env, robot.settled), len(acts)), acts)
        return out.done, out.data.qpos, out.data.qvel, out.obs
    physics = lambda e: (type(e.physics), e.n_frames, e.mj_model.opt.iterations, e.mj_model.nv)
    assert physics(env) == physics(robot.env)
    default_acts = _default_actions(env, robot.env, acts)
    np.testing.assert_array_equal(_ctrl(env, acts), _ctrl(robot.env, default_acts))
    out = _run(robot.step, _tile(robot.settled, len(acts)), default_acts)
    obs, _ = jax.jit(jax.vmap(env.observe))(_dev(out.data))
    return out.done, out.data.qpos, out.data.qvel, obs


@pytest.mark.parametrize("name", OBSERVED_ROBOTS)
def test_observe_is_what_step_observes(name):
    """`env.observe` of a stepped state is the obs and global state `step` gave it (episodes
    that go on), on the robot's default env and the uneven HalfCheetah one."""
    cases = [_mapping_env(name, DEFAULT_PARTITION[name])]
    if name == "halfcheetah":
        cases.append(_mapping_env(name, PAD_PARTITION))
    rng = np.random.default_rng(7)
    for env, step in cases:
        acts = rng.uniform(-1, 1, (4, env.n_agents, env.act_dim)).astype(np.float32)
        out = _run(step, _tile(_adapt(env, _robot(name).settled), len(acts)), acts)
        assert not bool(out.done.any())
        obs, gobs = jax.jit(jax.vmap(env.observe))(_dev(out.data))
        np.testing.assert_array_equal(np.asarray(obs), out.obs)
        np.testing.assert_array_equal(np.asarray(gobs), out.global_obs)


def test_hand_checked_mappings():
    hc = make("halfcheetah")
    assert hc.agent_joints == (
        ("bthigh",),
        ("bshin",),
        ("bfoot",),
        ("fthigh",),
        ("fshin",),
        ("ffoot",),
    )
    assert hc.agent_actuators == ((0,), (1,), (2,), (3,), (4,), (5,))
    ant = make("ant")
    # Ant's XML lists the hip_4 motor first: agent 0 (hip_1) is driven by actuator 2.
    assert ant.agent_joints[0] == ("hip_1",)
    assert ant.agent_actuators[0] == (2,)
    a = np.zeros((ant.n_agents, ant.act_dim), np.float32)
    a[0, 0] = 1.0
    np.testing.assert_array_equal(np.asarray(ant.actions_to_ctrl(a)), np.eye(8)[2])


@pytest.mark.parametrize("name,partition,own_step", STEPPED_CASES)
def test_agent_drives_and_observes_its_own_joints(name, partition, own_step):
    """+1 on one action slot for one step (all others 0) from a settled state moves that slot's
    own joint most; every agent observes its own joints' qpos and qvel; obs padding is 0."""
    env, step = (
        _mapping_env(name, partition) if own_step else (make(name, partition=partition), None)
    )
    m = env.mj_model
    slots = [(i, k) for i in range(env.n_agents) for k in range(len(env.agent_actuators[i]))]
    acts = np.zeros((1 + len(slots), env.n_agents, env.act_dim), np.float32)
    for r, (i, k) in enumerate(slots, start=1):
        acts[r, i, k] = 1.0
    done, qpos, qvel, obs = (np.asarray(x) for x in _mapping_step(name, env, step, acts))
    assert not bool(done.any())

    actuated = sorted({int(m.actuator_trnid[u, 0]) for u in range(m.nu)})
    adr = np.array([m.jnt_qposadr[j] for j in actuated])
    for r, (i, k) in enumerate(slots, start=1):
        moved = actuated[int(np.argmax(np.abs(qpos[r, adr] - qpos[0, adr])))]
        driven = int(m.actuator_trnid[env.agent_actuators[i][k], 0])
        assert moved == driven, (name, partition, i, k, _jname(m, moved), _jname(m, driven))
        assert _jname(m, moved) == env.agent_joints[i][k]

    for i, joints in enumerate(env.agent_joints):
        n_own = len(joints)
        for s, joint in enumerate(joints):
            qa, va = _qadr(m, joint), _vadr(m, joint)
            assert env.layout.obs_index[i, s] == qa
            assert env.layout.obs_index[i, n_own + s] == m.nq + va
            np.testing.assert_array_equal(obs[:, i, s], qpos[:, qa])
            np.testing.assert_array_equal(obs[:, i, n_own + s], qvel[:, va])
    pad = env.layout.obs_index < 0
    assert (obs[:, pad] == 0).all()
    if name == "halfcheetah" and partition in ("6x1", PAD_PARTITION):
        assert pad.any()  # these layouts have padding to check


# ----------------------------------------------------------------------------- layouts


@pytest.mark.parametrize("name,partition", MAPPING_CASES, ids=MAPPING_IDS)
def test_partition_covers_every_actuator_once(name, partition):
    env = make(name, partition=partition)
    m = env.mj_model
    flat = [u for acts in env.agent_actuators for u in acts]
    assert sorted(flat) == list(range(m.nu))
    assert env.n_agents == len(env.agent_joints) == len(env.agent_actuators)
    for i, (joints, acts) in enumerate(zip(env.agent_joints, env.agent_actuators, strict=True)):
        assert [_jname(m, m.actuator_trnid[u, 0]) for u in acts] == list(joints)
        row = env.layout.action_index[i]
        assert list(row[: len(acts)]) == list(acts) and (row[len(acts) :] == -1).all()
        np.testing.assert_array_equal(env.action_mask[i], row >= 0)
        for k, u in enumerate(acts):  # one slot drives exactly its actuator
            a = np.zeros((env.n_agents, env.act_dim), np.float32)
            a[i, k] = 1.0
            top = m.actuator_ctrlrange[u, 1]  # +1 is the top of the range (Humanoid's 0.4)
            np.testing.assert_allclose(np.asarray(env.actions_to_ctrl(a)), np.eye(m.nu)[u] * top)
    assert env.act_dim == max(len(a) for a in env.agent_actuators)
    horizontal = {"ant": 2, "swimmer": 2, "reacher": 0, "humanoid": 2}.get(name, 1)  # root x, y
    # Humanoid's body quantities (Gymnasium's): cinert, cvel, cfrc_ext of every body but the
    # world, qfrc_actuator of every dof but the free joint's 6
    body = (10 + 6 + 6) * (m.nbody - 1) + (m.nv - 6) if name == "humanoid" else 0
    assert env.layout.body_obs == (name == "humanoid")
    assert env.state_dim == (m.nq - horizontal) + m.nv + env.task.task_obs + body


def test_custom_partition_equals_preset():
    back, front = ["bthigh", "bshin", "bfoot"], ["fthigh", "fshin", "ffoot"]
    legs = [[f"hip_{k}", f"ankle_{k}"] for k in (1, 2, 3, 4)]
    for name, groups, preset in [("halfcheetah", [back, front], "2x3"), ("ant", legs, "4x2")]:
        a, b = make(name, partition=groups).layout, make(name, partition=preset).layout
        for f in a.__dataclass_fields__:
            x, y = getattr(a, f), getattr(b, f)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y, err_msg=f)
            else:
                assert x == y, f
    # A single joint name per agent may be given as a string.
    assert make("halfcheetah", partition=[back[0], *back[1:], *front]).layout.agent_joints == (
        make("halfcheetah").layout.agent_joints
    )


def test_action_padding_is_ignored():
    env, step = _stepper("halfcheetah", PAD_PARTITION, episode_length=PAD_EPISODE)
    assert env.act_dim == 4 and env.action_mask.tolist() == [[True] * 4, [True, True, False, False]]
    start = _adapt(env, _robot("halfcheetah").settled)
    rng = np.random.default_rng(0)
    base = rng.uniform(-1, 1, (env.n_agents, env.act_dim)).astype(np.float32)
    variants = []
    for fill in (0.0, 0.9, -7.0, np.inf, np.nan):
        a = base.copy()
        a[1, 2:] = fill
        variants.append(a)
    out = _run(step, _tile(start, len(variants)), np.stack(variants))
    for r in range(1, len(variants)):
        for path, x in jax.tree_util.tree_leaves_with_path(out):
            np.testing.assert_array_equal(
                np.asarray(x[r]), np.asarray(x[0]), err_msg=jax.tree_util.keystr(path)
            )


def test_reset_sets_qpos_with_a_unit_root_quaternion_and_qvel_only(robot):
    """reset = Brax's noise on qpos0 and qvel, the free joint's quaternion made unit (what
    mjx.forward wrote back into qpos before reset stopped calling it); nothing else is
    computed: mjx.step derives the rest from qpos and qvel. (That the trajectory is unchanged
    bit for bit is pinned by tests/test_golden.py.)"""
    env, key = robot.env, jax.random.PRNGKey(7)
    s = robot.reset(key)
    qpos, qvel = env._initial_qpos_qvel(jax.random.split(key)[1])
    qpos, qvel, got = np.asarray(qpos), np.asarray(qvel), np.asarray(s.data.qpos)
    # (jitted against eager: the noise agrees to float rounding, not bit for bit)
    np.testing.assert_allclose(np.asarray(s.data.qvel), qvel, rtol=1e-6, atol=1e-7)
    m = env.mj_model
    free = [int(m.jnt_qposadr[j]) + 3 for j in range(m.njnt) if m.jnt_type[j] == 0]
    quat = np.zeros(m.nq, bool)
    for adr in free:
        quat[adr : adr + 4] = True
        q = qpos[adr : adr + 4].astype(np.float64)
        np.testing.assert_allclose(got[adr : adr + 4], q / np.linalg.norm(q), atol=1e-6)
        assert abs(np.linalg.norm(got[adr : adr + 4].astype(np.float64)) - 1.0) < 1e-6
    np.testing.assert_allclose(got[~quat], qpos[~quat], rtol=1e-6, atol=1e-7)
    assert len(free) == (robot.name in ("ant", "humanoid"))  # halfcheetah's root is planar
    assert float(np.abs(np.asarray(s.data.qacc_warmstart)).max()) == 0.0


def test_shapes_and_dtypes_under_vmap(robot):
    env = robot.env
    zeros = np.zeros((B, env.n_agents, env.act_dim), np.float32)
    out = robot.step(_dev(_tile(robot.settled, B)), _dev(zeros))
    assert out.obs.shape == (B, env.n_agents, env.obs_dim) and out.obs.dtype == jnp.float32
    assert out.global_obs.shape == out.next_global_obs.shape == (B, env.state_dim)
    for f in ("reward", "episode_return"):
        assert getattr(out, f).shape == (B,) and getattr(out, f).dtype == jnp.float32
    for f in ("done", "terminated", "truncated"):
        assert getattr(out, f).shape == (B,) and getattr(out, f).dtype == jnp.bool_
    for f in ("step_count", "episode_length"):
        assert getattr(out, f).shape == (B,) and getattr(out, f).dtype == jnp.int32
    assert out.data.qpos.shape == (B, env.mj_model.nq)
    assert env.action_mask.shape == (env.n_agents, env.act_dim)


# ----------------------------------------------------------------------------- errors


def test_helpful_errors():
    with pytest.raises(ValueError, match=r"unknown env 'pusher'; allowed: halfcheetah, ant"):
        make("pusher")
    with pytest.raises(
        ValueError, match=r"unknown partition '3x3' for ant; allowed: 8x1, 4x2, 2x4"
    ):
        make("ant", partition="3x3")
    with pytest.raises(ValueError, match=r"allowed: 6x1, 2x3"):
        make("halfcheetah", partition="8x1")
    with pytest.raises(ValueError, match=r"misses actuated joints \['ffoot'\]"):
        make("halfcheetah", partition=[["bthigh", "bshin", "bfoot"], ["fthigh", "fshin"]])
    with pytest.raises(ValueError, match=r"'bshin' is in agents 0 and 1: repeated"):
        make("halfcheetah", partition=[["bthigh", "bshin", "bfoot"], ["bshin", "fthigh"]])
    with pytest.raises(ValueError, match=r"'knee' in agent 0 is not a joint of this robot"):
        make("halfcheetah", partition=[["knee"]])
    with pytest.raises(
        ValueError, match=r"'rootx' in agent 1 is not actuated; actuated joints: bthigh"
    ):
        make("halfcheetah", partition=[["bthigh"], ["rootx"]])
    with pytest.raises(
        ValueError, match=r"unknown env option\(s\) \['gravity'\]; allowed: obs_depth"
    ):
        make("ant", gravity=0)
    for bad in (0, -3):
        with pytest.raises(ValueError, match=r"episode_length must be a positive integer"):
            make("ant", episode_length=bad)
    with pytest.raises(ValueError, match=r"non-empty list of non-empty lists of joint names"):
        make("ant", partition=[[]])
    env = make("halfcheetah")
    state = _robot("halfcheetah").settled
    with pytest.raises(
        ValueError, match=r"must have shape \(n_agents, act_dim\) = \(6, 1\), got \(6,\)"
    ):
        env.step(state, jnp.zeros(6))
    with pytest.raises(ValueError, match=r"got \(6, 2\)"):
        jax.vmap(env.step)(_tile(state, 2), jnp.zeros((2, 6, 2)))


# ----------------------------------------------------------------------------- compilation


def _assert_strong(state):
    for path, x in jax.tree_util.tree_leaves_with_path(state):
        assert not jax.typeof(x).weak_type, jax.tree_util.keystr(path)


def test_no_weak_types(robot):
    s = robot.reset(jax.random.PRNGKey(3))
    _assert_strong(s)
    zeros = np.zeros((B, robot.env.n_agents, robot.env.act_dim), np.float32)
    _assert_strong(robot.step(_dev(_tile(s, B)), _dev(zeros)))


# HalfCheetah's in the default run; every robot's scan of its own step is also compiled by its
# learning test (test_learning.py), and every robot's step fed its own output below.
@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=() if n == "halfcheetah" else pytest.mark.slow) for n in ROBOTS]
)
def test_rollout_fed_its_own_output_compiles_once(name):
    robot = _robot(name)
    state = _dev(_tile(robot.reset(jax.random.PRNGKey(4)), 4))
    key = jax.random.PRNGKey(5)
    for _ in range(3):
        state, key, rewards = robot.rollout(state, key)
    jax.block_until_ready(rewards)
    assert rewards.shape == (10, 4) and bool(jnp.isfinite(rewards).all())
    assert robot.rollout._cache_size() == 1


def test_step_from_reset_then_own_output_compiles_once(robot):
    # A fresh jit of the same function (its executable comes from the persistent cache): its
    # own cache must hold one entry after being fed a reset state and then its own outputs.
    step = _jit(jax.vmap(robot.env.step))
    s = _dev(_tile(robot.reset(jax.random.PRNGKey(6)), B))
    a = _dev(np.zeros((B, robot.env.n_agents, robot.env.act_dim), np.float32))
    for _ in range(3):
        s = step(s, a)
    assert step._cache_size() == 1


# ----------------------------------------------------------------------------- episodes


def _root_moved(start, z: int, moves) -> list:
    """Copies of state `start` with the free root's height (qpos[z]) and orientation
    (qpos[z+1:z+5]) set as each (height, quaternion) of `moves` says (None: kept)."""
    rows = []
    for height, quat in moves:
        qpos = start.data.qpos.copy()
        if height is not None:
            qpos[z] = height
        if quat is not None:
            qpos[z + 1 : z + 5] = quat
        rows.append(start.replace(data=start.data.replace(qpos=qpos)))
    return rows


def test_ant_terminates_out_of_healthy_range_and_auto_resets():
    robot = _robot("ant")
    env, m = robot.env, robot.env.mj_model
    z = _qadr(m, "root") + 2
    start = robot.settled
    # Too low: z = 0.1 upside down. (Right side up, the feet would be pushed out of the floor
    # to z > 0.2 within the step; upside down nothing pushes back, as the torso has no
    # collision geometry.) Too high: z = 1.3. Unchanged: healthy.
    rows = _root_moved(start, z, ((0.1, [0.0, 1.0, 0.0, 0.0]), (1.3, None), (None, None)))
    out = _run(robot.step, _stack(rows), np.zeros((3, env.n_agents, env.act_dim)))
    done, term, trunc = (np.asarray(x) for x in (out.done, out.terminated, out.truncated))
    np.testing.assert_array_equal(done, [True, True, False])
    np.testing.assert_array_equal(term, [True, True, False])
    np.testing.assert_array_equal(trunc, [False, False, False])
    qz = np.asarray(out.data.qpos[:, z])
    assert (np.abs(qz[:2] - m.qpos0[z]) <= 0.1 + 1e-6).all(), qz  # fresh: qpos0 + U(-0.1, 0.1)
    np.testing.assert_array_equal(np.asarray(out.step_count), [0, 0, 11])
    np.testing.assert_array_equal(np.asarray(out.episode_length), [11, 11, 11])
    # next_global_obs is the state the step reached (global obs drops x, y: z comes first).
    gz = env.layout.state_index.tolist().index(z)
    assert abs(float(out.next_global_obs[0, gz]) - 0.1) < 0.05
    assert abs(float(out.global_obs[0, gz]) - qz[0]) < 1e-6
    # The health rule on global states (what --credit-termination model applies to the
    # model's predicted states) agrees with the step's own decision, and flags non-finite.
    assert env.terminates
    np.testing.assert_array_equal(np.asarray(env.healthy_state(out.next_global_obs)), ~term)
    s = np.asarray(out.next_global_obs[2])
    probe = np.stack([s] * 5)
    probe[:, gz] = [0.2, 1.0, 0.19, 1.01, 0.5]
    probe[4, -1] = np.nan
    np.testing.assert_array_equal(
        np.asarray(env.healthy_state(probe)), [True, True, False, False, False]
    )
    below, above = (np.asarray(x) for x in env.height_outside(probe))
    np.testing.assert_array_equal(below, [False, False, True, False, False])
    np.testing.assert_array_equal(above, [False, False, False, True, False])
    below, above = (np.asarray(x) for x in env.height_outside(out.next_global_obs))
    np.testing.assert_array_equal(below, [True, False, False])  # the upside-down drop
    np.testing.assert_array_equal(above, [False, True, False])  # the torso set at 1.3
    cheetah = _robot("halfcheetah")
    assert not cheetah.env.terminates
    below, above = cheetah.env.height_outside(np.zeros((2, cheetah.env.state_dim)) - 100.0)
    assert below.shape == (2,) and not np.asarray(below | above).any()  # no height rule
    far = np.asarray(cheetah.reset(jax.random.PRNGKey(0)).global_obs) + 100.0
    assert bool(cheetah.env.healthy_state(far))  # no height rule: any finite state is healthy


def test_truncation_at_episode_length():
    robot = _robot("halfcheetah")
    env, step = _stepper("halfcheetah", PAD_PARTITION, episode_length=PAD_EPISODE)
    zeros = lambda e: np.zeros((1, e.n_agents, e.act_dim))
    s = _tile(_adapt(env, robot.settled), 1)
    ref = _tile(_adapt(robot.env, robot.settled), 1)  # same physics, no time limit
    rewards = []
    for t in range(1, PAD_EPISODE + 1):
        s, ref = _run(step, s, zeros(env)), _run(robot.step, ref, zeros(robot.env))
        rewards.append(float(s.reward[0]))
        assert bool(s.done[0]) == (t == PAD_EPISODE) and not bool(s.terminated[0])
        assert bool(s.truncated[0]) == (t == PAD_EPISODE)
    assert int(s.episode_length[0]) == PAD_EPISODE and int(s.step_count[0]) == 0
    # next_global_obs: the pre-reset state, as reached by the env without a time limit.
    np.testing.assert_allclose(s.next_global_obs[0], ref.global_obs[0], atol=1e-5)
    assert np.abs(np.asarray(s.next_global_obs[0] - s.global_obs[0])).max() > 0.1
    qpos = np.asarray(s.data.qpos[0])
    assert np.abs(qpos - env.mj_model.qpos0).max() <= 0.1 + 1e-6  # a fresh episode
    np.testing.assert_allclose(s.episode_return[0], sum(rewards), rtol=1e-5, atol=1e-5)
    s = _run(step, s, zeros(env))  # ... that continues
    assert not bool(s.done[0]) and int(s.step_count[0]) == 1 and int(s.episode_length[0]) == 1
    np.testing.assert_allclose(s.episode_return[0], s.reward[0], rtol=1e-6)


def _c_tip_to_target(m, qpos, qvel, ctrl, n_frames):
    """MuJoCo C: xpos[fingertip] - xpos[target] after one control step (as MuJoCo leaves xpos
    after mj_step: Gymnasium's get_body_com)."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m, d)
    d.ctrl[:] = ctrl
    for _ in range(n_frames):
        mujoco.mj_step(m, d)
    return d.body("fingertip").xpos - d.body("target").xpos


def _c_contact_cost(m_env, start, acts, env, weight=5e-7):
    """MuJoCo C, the env's solver settings, from each start row's qpos, qvel and warm start:
    min(weight · Σ cfrc_ext², 10) after one control step (Gymnasium's contact cost), and the
    qpos reached."""
    ctrls = np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts)), np.float64)
    out, qpos = [], []
    for r in range(len(acts)):
        d = mujoco.MjData(m_env)
        d.qpos[:], d.qvel[:] = start.data.qpos[r], start.data.qvel[r]
        d.qacc_warmstart[:] = start.data.qacc_warmstart[r]
        mujoco.mj_forward(m_env, d)
        d.ctrl[:] = ctrls[r]
        for _ in range(env.n_frames):
            mujoco.mj_step(m_env, d)
        mujoco.mj_rnePostConstraint(m_env, d)
        out.append(min(weight * float(np.sum(d.cfrc_ext**2)), 10.0))
        qpos.append(d.qpos.copy())
    return np.array(out), np.array(qpos)


def test_rewards(robot):
    env, m = robot.env, robot.env.mj_model
    rng = np.random.default_rng(7)
    acts = rng.uniform(-1.5, 1.5, (B, env.n_agents, env.act_dim)).astype(np.float32)
    start = _tile(robot.settled, B)
    out = _run(robot.step, start, acts)
    keep = ~np.asarray(out.done)
    assert keep.sum() >= B // 2
    ctrl = (np.clip(acts, -1, 1) ** 2 * env.action_mask).sum(axis=(1, 2))
    if robot.name == "reacher":  # no forward reward: minus the fingertip's distance to the target
        ctrls = np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts)), np.float64)
        c_model = load_model("reacher")
        velocity = -np.array(
            [
                np.linalg.norm(
                    _c_tip_to_target(
                        c_model, start.data.qpos[r], start.data.qvel[r], ctrls[r], env.n_frames
                    )
                )
                for r in range(B)
            ]
        )
    elif robot.name == "humanoid":  # 1.25 x the centre of mass's x-velocity, minus contact cost
        share = m.body_mass / m.body_mass.sum()
        com = lambda d: np.asarray(d.xipos)[:, :, 0] @ share
        velocity = 1.25 * (com(out.data) - com(start.data)) / env.dt
        ctrl = (np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts))) ** 2).sum(axis=1)
        velocity -= _c_contact_cost(m, start, acts, env)[0]
    else:
        x = _qadr(m, {"ant": "root", "swimmer": "slider1"}.get(robot.name, "rootx"))
        velocity = (np.asarray(out.data.qpos[:, x]) - np.asarray(start.data.qpos[:, x])) / env.dt
    # each task's weights (Gymnasium v5, as Brax's): forward 1, control cost 0.1 / 0.5 / 1e-4 /
    # 1e-3 / 1e-3 / 1 (Reacher) / 0.1 (Humanoid, on ctrl in ±0.4), healthy reward 0 / 1 / 0 /
    # 1 / 1 / 0 / 5 (the kept rows did not end: healthy)
    healthy, w = {
        "halfcheetah": (0.0, 0.1),
        "ant": (1.0, 0.5),
        "swimmer": (0.0, 1e-4),
        "hopper": (1.0, 1e-3),
        "walker2d": (1.0, 1e-3),
        "reacher": (0.0, 1.0),
        "humanoid": (5.0, 0.1),
    }[robot.name]
    want = velocity + healthy - w * ctrl
    # Humanoid's contact cost is MuJoCo C's, whose contact forces leave MJX's by up to ~2e-3
    # of cost (3 of these 48 rows, at contact onsets; the others agree to 1e-5).
    tol = 5e-3 if robot.name == "humanoid" else 1e-4
    np.testing.assert_allclose(np.asarray(out.reward)[keep], want[keep], rtol=1e-4, atol=tol)
    forward = np.asarray(env.forward_reward(out.reward, jnp.asarray(acts)))
    np.testing.assert_allclose(forward[keep], velocity[keep], rtol=1e-4, atol=tol)
    np.testing.assert_allclose(out.episode_return, out.reward + start.episode_return, rtol=1e-6)


def test_ctrl_cost_scale_scales_the_task_control_cost():
    """--ctrl-cost-scale k multiplies the task's control-cost weight (and so the reward's
    control term); 1 leaves the task as published; bad values are refused."""
    from mbca_jax.config import ConfigError, TrainConfig
    from mbca_jax.envs import task_spec

    acts = jnp.full((3, 8, 1), 0.5)
    for name, weight in (("halfcheetah", 0.1), ("ant", 0.5)):
        assert task_spec(name).ctrl_cost_weight == weight
        base = from_config(TrainConfig(env=name))
        assert base.task.ctrl_cost_weight == weight
        env = from_config(TrainConfig(env=name, ctrl_cost_scale=0.25))
        assert env.task.ctrl_cost_weight == pytest.approx(0.25 * weight)
        a = acts[:, : env.n_agents, : env.act_dim]
        np.testing.assert_allclose(env.ctrl_cost(a), 0.25 * base.ctrl_cost(a), rtol=1e-6)
        assert from_config(TrainConfig(env=name, ctrl_cost_scale=0.0)).task.ctrl_cost_weight == 0
    for bad in (-0.5, float("nan"), float("inf"), True):
        with pytest.raises(ConfigError, match="--ctrl-cost-scale"):
            TrainConfig(ctrl_cost_scale=bad).validate()


def test_ant_contact_forces_in_obs():
    robot = _robot("ant")
    env, step = _stepper("ant", contact_forces=True)
    m, base = env.mj_model, robot.env
    bodies = [
        sorted({int(m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]) for j in js})
        for js in env.agent_joints
    ]
    assert env.obs_dim == base.obs_dim + 6 * max(len(b) for b in bodies)
    out = _run(step, _tile(_adapt(env, robot.settled), 1), np.zeros((1, env.n_agents, env.act_dim)))
    ref = _run(robot.step, _tile(robot.settled, 1), np.zeros((1, base.n_agents, base.act_dim)))
    obs = np.asarray(out.obs[0])
    assert np.isfinite(obs).all()
    np.testing.assert_allclose(obs[:, : base.obs_dim], np.asarray(ref.obs[0]), atol=1e-5)
    for i, bs in enumerate(bodies):
        src = env.layout.obs_index[i, base.obs_dim :]
        assert src.tolist() == [m.nq + m.nv + 6 * b + c for b in bs for c in range(6)]
    forces = obs[:, base.obs_dim :]
    assert (np.abs(forces) <= 1).all()  # clipped to [-1, 1]
    assert np.abs(forces).max() > 0  # the settled ant stands on its feet


def test_shared_functions_compiled_once():
    # Every use above fed the shared step functions the same argument types (after the first
    # call, their own outputs): each holds exactly one compiled executable.
    steps = [r.step for r in _ROBOTS.values()] + [st for _, st in _STEPPERS.values()]
    assert all(f._cache_size() <= 1 for f in steps), [f._cache_size() for f in steps]
    assert all(r.rollout._cache_size() <= 1 for r in _ROBOTS.values())


_MANY_ENVS = """
import os
from mbca_jax.run import xla_flags
assert "XLA_FLAGS" not in os.environ  # importing the package sets nothing
xla_flags.for_this_process()  # what every command line of the package does first
import jax, jax.numpy as jnp
from mbca_jax import envs
env = envs.make("ant")
s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 512))
s = jax.jit(jax.vmap(env.step))(s, jnp.zeros((512, env.n_agents, env.act_dim)))
print("ok", bool(jnp.isfinite(s.reward).all()))
"""


def test_ant_steps_512_envs_on_cpu_without_deadlock():
    """XLA:CPU's concurrency-optimised scheduler deadlocks on this step at >= ~384 envs (all
    threads parked, nothing returns); the package's programs turn it off for their process
    (mbca_jax/run/xla_flags.py), importing the package does not. In a fresh process because XLA
    reads its flags once."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MBCA_JAX_KEEP_XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    try:
        res = subprocess.run(
            [sys.executable, "-c", _MANY_ENVS], env=env, capture_output=True, text=True, timeout=300
        )
    except subprocess.TimeoutExpired:
        pytest.fail("a vmapped Ant step over 512 envs did not return in 300 s (XLA:CPU deadlock)")
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[-2:] == ["ok", "True"], res.stdout[-500:]


def test_swimmer_never_terminates_truncates_and_names_its_partitions():
    """Swimmer (Gymnasium v5's task on Brax's model): no health rule, so it never terminates,
    even under actions far beyond the limits; it is truncated at its episode length; 4 physics
    steps per control step; velocities reset uniformly in ±0.1; an unknown preset is refused
    naming the one it has. (Its default env's step, from a fresh episode's state 3 steps
    before the episode length.)"""
    robot = _robot("swimmer")
    env, step = robot.env, robot.step
    assert env.layout.agent_joints == make("swimmer", partition="2x1").layout.agent_joints
    assert not env.terminates and env.n_frames == 4 and env.dt == pytest.approx(0.04)
    last = np.int32(env.episode_length - 3)
    state = _tile(robot.reset(jax.random.PRNGKey(1)).replace(step_count=last), 1)
    ends = []
    for _ in range(3):
        state = _run(step, state, np.full((1, env.n_agents, env.act_dim), 50.0))
        ends.append((bool(state.terminated[0]), bool(state.truncated[0])))
    assert ends == [(False, False), (False, False), (False, True)]
    qvel = np.stack(
        [
            np.asarray(jax.jit(env.reset)(k).data.qvel)
            for k in jax.random.split(jax.random.PRNGKey(2), 64)
        ]
    )
    assert np.abs(qvel).max() <= 0.1 and np.abs(qvel).max() > 0.09  # uniform, not normal
    with pytest.raises(ValueError, match="unknown partition '3x1' for swimmer; allowed: 2x1"):
        make("swimmer", partition="3x1")


def test_hopper_terminates_when_unhealthy_apart_from_truncation():
    """Hopper-v5's health rule (gymnasium/envs/mujoco/hopper_v5.py): the torso's height above
    the floor in (0.7, inf), its angle in (-0.2, 0.2) and every other state entry (qpos
    without x and z, qvel) in (-100, 100), open ranges; an unhealthy step terminates (not
    truncated, auto-resets) and pays no healthy reward (v5), a healthy one pays 1. The settled
    state moved to one step before the episode length: its next step also truncates the
    healthy rows, both ends in one batch, kept apart."""
    robot = _robot("hopper")
    env, step = robot.env, robot.step
    m = env.mj_model
    x, z, angle = (_qadr(m, j) for j in ("rootx", "rootz", "rooty"))
    assert int(robot.settled.step_count) == 10 and env.terminates
    last = np.int32(env.episode_length - 1)
    start = robot.settled.replace(step_count=last, episode_length=last)
    assert env.layout.z_offset == pytest.approx(1.25)  # Brax's rootz has no ref: z = qpos + 1.25
    rows = []
    # tilted forward / back beyond 0.2; airborne at 150 m/s (only the state range breaks);
    # 500 m along x (x is not part of the state: healthy); unchanged (healthy).
    for edit in ({angle: 0.3}, {angle: -0.3}, {z: 0.1, "vx": 150.0}, {x: 500.0}, {}):
        qpos, qvel = start.data.qpos.copy(), start.data.qvel.copy()
        for k, val in edit.items():
            if k == "vx":
                qvel[_vadr(m, "rootx")] = val
            elif k == z:
                qpos[z] += val
            else:
                qpos[k] = val
        rows.append(start.replace(data=start.data.replace(qpos=qpos, qvel=qvel)))
    batch = _stack(rows)
    acts = np.zeros((len(rows), env.n_agents, env.act_dim), np.float32)
    out = _run(step, batch, acts)
    term, trunc, done = (np.asarray(x_) for x_ in (out.terminated, out.truncated, out.done))
    np.testing.assert_array_equal(term, [True, True, True, False, False])
    np.testing.assert_array_equal(trunc, [False, False, False, True, True])
    np.testing.assert_array_equal(done, [True] * 5)
    # Rewards: x-velocity (MuJoCo C, same start and zero actions) + 1 only on healthy steps.
    velocity = []
    for r in rows:
        q_c, _, _ = _c_rollout(
            load_model("hopper"), r.data.qpos, r.data.qvel, np.zeros((1, m.nu)), env.n_frames
        )
        velocity.append((q_c[1, x] - q_c[0, x]) / env.dt)
    velocity = np.array(velocity)
    np.testing.assert_allclose(out.reward, velocity + ~term, rtol=1e-4, atol=2e-2)
    forward = env.forward_reward(out.reward, jnp.asarray(acts), out.terminated)
    np.testing.assert_allclose(forward, velocity, rtol=1e-4, atol=2e-2)
    # The health rule on global states agrees with the step's, and its ranges are open.
    np.testing.assert_array_equal(np.asarray(env.healthy_state(out.next_global_obs)), ~term)
    state = list(env.layout.state_index)
    gz, ga, gv = state.index(z), state.index(angle), state.index(m.nq + _vadr(m, "thigh_joint"))
    probes = {
        (ga, 0.2): False,
        (ga, -0.2): False,
        (ga, 0.199): True,
        (gz, 0.7 - 1.25): False,  # at the floor's 0.7
        (gz, 0.71 - 1.25): True,
        (gz, 150.0): True,  # no upper height, and z is not in the state range
        (gv, 100.0): False,
        (gv, -99.9): True,
        (gv, np.nan): False,
    }
    probe = np.stack([np.asarray(out.next_global_obs[4])] * len(probes))
    for i, (k, val) in enumerate(probes):
        probe[i, k] = val
    np.testing.assert_array_equal(np.asarray(env.healthy_state(probe)), list(probes.values()))
    below, above = (np.asarray(b) for b in env.height_outside(probe))
    np.testing.assert_array_equal(below, [k == (gz, 0.7 - 1.25) for k in probes])
    assert not above.any()
    # Every row auto-reset: qpos0 + U(±5e-3); the ended episodes were episode_length long.
    assert np.abs(np.asarray(out.data.qpos) - m.qpos0).max() <= 5e-3 + 1e-6
    np.testing.assert_array_equal(np.asarray(out.step_count), [0] * 5)
    np.testing.assert_array_equal(np.asarray(out.episode_length), [env.episode_length] * 5)


def test_walker2d_health_rule():
    """Walker2d-v5's: the torso's height in (0.8, 2.0) and its angle in (-1, 1), open; no state
    range (any finite velocity is healthy)."""
    robot = _robot("walker2d")
    env, m = robot.env, robot.env.mj_model
    state = list(env.layout.state_index)
    gz, ga = state.index(_qadr(m, "rootz")), state.index(_qadr(m, "rooty"))
    gv = state.index(m.nq + _vadr(m, "thigh_left_joint"))
    base = np.asarray(robot.reset(jax.random.PRNGKey(0)).global_obs)
    probes = {
        (ga, 1.0): False,
        (ga, -0.999): True,
        (gz, 0.8 - 1.25): False,
        (gz, 2.0 - 1.25): False,
        (gz, 1.99 - 1.25): True,
        (gv, 1e4): True,
        (gv, np.inf): False,
    }
    probe = np.stack([base] * len(probes))
    for i, (k, val) in enumerate(probes):
        probe[i, k] = val
    assert env.terminates and bool(env.healthy_state(base))
    np.testing.assert_array_equal(np.asarray(env.healthy_state(probe)), list(probes.values()))
    below, above = (np.asarray(b) for b in env.height_outside(probe))
    np.testing.assert_array_equal(below, [k == (gz, 0.8 - 1.25) for k in probes])
    np.testing.assert_array_equal(above, [k == (gz, 2.0 - 1.25) for k in probes])


# MaMuJoCo's partitions (gymnasium_robotics/envs/multiagent_mujoco/obsk.py,
# get_parts_and_edges), by joint name; within an agent ours lists its joints in tree order.
MAMUJOCO = {
    ("halfcheetah", "6x1"): [["bthigh"], ["bshin"], ["bfoot"], ["fthigh"], ["fshin"], ["ffoot"]],
    ("halfcheetah", "2x3"): [["bthigh", "bshin", "bfoot"], ["fthigh", "fshin", "ffoot"]],
    ("ant", "4x2"): [[f"hip_{k}", f"ankle_{k}"] for k in (1, 2, 3, 4)],
    ("ant", "2x4"): [
        ["hip_1", "ankle_1", "hip_2", "ankle_2"],
        ["hip_3", "ankle_3", "hip_4", "ankle_4"],
    ],
    ("ant", "2x4d"): [
        ["hip_1", "ankle_1", "hip_4", "ankle_4"],
        ["hip_2", "ankle_2", "hip_3", "ankle_3"],
    ],
    ("swimmer", "2x1"): [["rot2"], ["rot3"]],
    ("hopper", "3x1"): [["thigh_joint"], ["leg_joint"], ["foot_joint"]],
    ("walker2d", "2x3"): [
        ["foot_joint", "leg_joint", "thigh_joint"],
        ["foot_left_joint", "leg_left_joint", "thigh_left_joint"],
    ],
    ("reacher", "2x1"): [["joint0"], ["joint1"]],
    ("humanoid", "9|8"): [
        ["abdomen_x", "abdomen_y", "abdomen_z"]
        + [
            f"{side}_{j}" for side in ("right", "left") for j in ("shoulder1", "shoulder2", "elbow")
        ],
        [f"{side}_{j}" for side in ("right", "left") for j in ("hip_x", "hip_y", "hip_z", "knee")],
    ],
}
MAMUJOCO[("humanoidstandup", "9|8")] = MAMUJOCO[("humanoid", "9|8")]


def test_presets_are_mamujocos_partitions_and_bad_names_are_refused():
    for (name, preset), parts in MAMUJOCO.items():
        got = make(name, partition=preset).agent_joints
        assert [set(a) for a in got] == [set(p) for p in parts], (name, preset, got)
    assert make("walker2d", partition="2x3").agent_joints[0] == (
        "thigh_joint",
        "leg_joint",
        "foot_joint",
    )
    assert make("Walker2d").name == make("walker").name == "walker2d"  # MaMuJoCo's label, too
    assert make("Hopper", partition="3x1").n_agents == 3
    assert make("walker2d").n_agents == 6  # default: one agent per joint (6x1)
    for name, bad, allowed in (
        ("hopper", "2x3", "3x1"),
        ("walker2d", "3x1", "6x1, 2x3"),
        ("reacher", "1x2", "2x1"),
        ("humanoid", "2x8", "17x1, 9|8"),
        ("humanoidstandup", "8|9", "17x1, 9|8"),
    ):
        with pytest.raises(ValueError, match=f"^unknown partition '{bad}' for {name}; allowed: "):
            make(name, partition=bad)
        try:
            make(name, partition=bad)
        except ValueError as e:
            assert str(e) == (
                f"unknown partition '{bad}' for {name}; allowed: {allowed} "
                "or a list of lists of joint names"
            )
    with pytest.raises(ValueError, match=r"a healthy angle range needs a root with one hinge"):
        make("ant", healthy_angle_range=(-1.0, 1.0))


def test_reacher_reaches_for_a_target_in_a_disk_and_never_terminates():
    """Reacher-v5 (gymnasium/envs/mujoco/reacher_v5.py) on Brax's model: a fixed base (the
    world body is the root; the target's slides, which no actuator drives, are the root's
    state), the arm's qpos reset in qpos0 ± 0.1 and qvel in ± 0.005 (uniform), the target
    uniformly in the disk of radius 0.2 at rest; every agent observes the target's position and
    the fingertip-to-target vector, which also ends the global state; 50-step episodes, never
    terminated; 2 physics steps per control step; no forward reward."""
    robot = _robot("reacher")
    env, m = robot.env, robot.env.mj_model
    assert env.layout.x_qpos == env.layout.z_qpos == env.layout.angle_qpos == -1
    assert not env.terminates and env.episode_length == 50
    assert env.n_frames == 2 and env.dt == pytest.approx(0.02)
    assert env.n_agents == 2 and env.agent_joints == (("joint0",), ("joint1",))
    tx, ty = _qadr(m, "target_x"), _qadr(m, "target_y")
    vx, vy = _vadr(m, "target_x"), _vadr(m, "target_y")
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    resets = jax.jit(jax.vmap(env.reset))(keys)
    qpos, qvel = np.asarray(resets.data.qpos), np.asarray(resets.data.qvel)
    radius = np.hypot(qpos[:, tx], qpos[:, ty])
    assert radius.max() < 0.2 and radius.max() > 0.19
    assert 0.4 < np.mean(radius < 0.2 / np.sqrt(2)) < 0.6  # uniform in area: half inside r/sqrt 2
    assert (qvel[:, [vx, vy]] == 0).all()
    arm_q, arm_v = qpos[:, [_qadr(m, "joint0"), _qadr(m, "joint1")]], np.delete(qvel, [vx, vy], 1)
    assert np.abs(arm_q).max() <= 0.1 and np.abs(arm_q).max() > 0.09
    assert np.abs(arm_v).max() <= 5e-3 and np.abs(arm_v).max() > 4.5e-3
    # The observed tip-to-target vector at reset is the reset state's (MuJoCo C's kinematics).
    src = env.layout.source_size - 3
    assert env.layout.state_index[-3:].tolist() == [src, src + 1, src + 2]
    for r in range(4):
        d = mujoco.MjData(m)
        d.qpos[:] = qpos[r]
        mujoco.mj_kinematics(m, d)
        want = d.body("fingertip").xpos - d.body("target").xpos
        got = np.asarray(resets.global_obs[r, -3:])
        np.testing.assert_allclose(got, want, atol=1e-6)
        for i in range(env.n_agents):  # every agent: target position, tip-to-target
            row = env.layout.obs_index[i].tolist()
            np.testing.assert_array_equal(resets.obs[r, i, row.index(tx)], qpos[r, tx])
            np.testing.assert_allclose(resets.obs[r, i, -3:], want, atol=1e-6)
    # 50 steps of random actions: never terminated, truncated at 50, then a fresh target whose
    # vector in the new episode's observation is fresh too.
    step = _jit(jax.vmap(env.step))
    s = _dev(_tile(robot.reset(jax.random.PRNGKey(5)), B))
    rng = np.random.default_rng(0)
    ends = []
    for _ in range(50):
        acts = rng.uniform(-1, 1, (B, env.n_agents, env.act_dim)).astype(np.float32)
        s = step(s, _dev(acts))
        ends.append((bool(s.terminated.any()), bool(s.truncated.all())))
    assert ends == [(False, False)] * 49 + [(False, True)]
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos[0])
    mujoco.mj_kinematics(m, d)
    want = d.body("fingertip").xpos - d.body("target").xpos
    np.testing.assert_allclose(np.asarray(s.global_obs[0, -3:]), want, atol=1e-6)
    assert np.abs(np.asarray(s.next_global_obs[0, -3:]) - want).max() > 1e-3  # the old episode's
    # forward_reward on a task without one recovers the distance term: -|tip - target|.
    dist = -np.linalg.norm(np.asarray(s.next_global_obs[:, -3:]), axis=1)
    np.testing.assert_allclose(env.forward_reward(s.reward, _dev(acts)), dist, atol=1e-5)
    with pytest.raises(ValueError, match="a forward reward needs a root with a joint along x"):
        make("reacher", forward_reward_weight=1.0)


def test_humanoid_health_rule_and_centre_of_mass_reward():
    """Humanoid-v5 (gymnasium/envs/mujoco/humanoid_v5.py): healthy while the torso's z is in
    the open (1.0, 2.0); an unhealthy step terminates (not truncated) and pays no healthy
    reward; qpos and qvel reset uniformly in ± 1e-2; the bodies' inertial positions at reset
    are the reset state's (MuJoCo C's kinematics), so the first step's centre-of-mass velocity
    starts from the right place."""
    robot = _robot("humanoid")
    env, m = robot.env, robot.env.mj_model
    assert env.terminates and env.n_frames == 5 and env.dt == pytest.approx(0.015)
    z = _qadr(m, "root") + 2
    start = robot.settled
    # Below (upside down: only the feet collide, so nothing pushes the torso back above 1.0
    # within the step), above, unchanged (healthy).
    rows = _root_moved(start, z, ((0.95, [0.0, 1.0, 0.0, 0.0]), (2.05, None), (None, None)))
    acts = np.zeros((3, env.n_agents, env.act_dim), np.float32)
    out = _run(robot.step, _stack(rows), acts)
    np.testing.assert_array_equal(np.asarray(out.terminated), [True, True, False])
    assert not np.asarray(out.truncated).any()
    forward = np.asarray(env.forward_reward(out.reward, jnp.asarray(acts), out.terminated))
    np.testing.assert_allclose(np.asarray(out.reward) - forward, [0.0, 0.0, 5.0], atol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(env.healthy_state(out.next_global_obs)), ~np.asarray(out.terminated)
    )
    gz = env.layout.state_index.tolist().index(z)
    probe = np.stack([np.asarray(out.next_global_obs[2])] * 4)
    probe[:, gz] = [1.0, 1.01, 1.99, 2.0]
    np.testing.assert_array_equal(np.asarray(env.healthy_state(probe)), [False, True, True, False])
    # The terminated rows auto-reset: qpos0 ± 1e-2 (the quaternion made unit by the step).
    fresh = np.asarray(out.data.qpos[:2])
    assert np.abs(fresh[:, :3] - m.qpos0[:3]).max() <= 1e-2 + 1e-6
    for r in range(2):  # xipos of the fresh state = its kinematics (the next step's COM start)
        d = mujoco.MjData(m)
        d.qpos[:] = fresh[r]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(np.asarray(out.data.xipos[r]), d.xipos, atol=1e-5)
        # and its observed body quantities are mj_forward's (no contact or actuator force yet)
        d.qvel[:] = np.asarray(out.data.qvel[r])
        mujoco.mj_forward(m, d)
        want = _gymnasium_humanoid_obs(m, d)
        np.testing.assert_allclose(np.asarray(out.global_obs[r]), want, atol=1e-4)
    s = robot.reset(jax.random.PRNGKey(2))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(np.asarray(s.data.xipos), d.xipos, atol=1e-5)
    qvel = np.stack(
        [np.asarray(robot.reset(k).data.qvel) for k in jax.random.split(jax.random.PRNGKey(3), 32)]
    )
    assert np.abs(qvel).max() <= 1e-2 and np.abs(qvel).max() > 9e-3  # uniform, not normal


def _gymnasium_humanoid_obs(m, d) -> np.ndarray:
    """Humanoid-v5's observation (gymnasium/envs/mujoco/humanoid_v5.py `_get_obs`, its
    defaults): qpos[2:], qvel, cinert[1:], cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]."""
    return np.concatenate(
        [
            d.qpos[2:],
            d.qvel,
            d.cinert[1:].ravel(),
            d.cvel[1:].ravel(),
            d.qfrc_actuator[6:],
            d.cfrc_ext[1:].ravel(),
        ]
    )


def test_humanoid_observation_is_gymnasiums():
    """Humanoid's global state is Gymnasium's 348-entry observation, computed by MuJoCo C from
    the same state and controls (after each control step: the last physics step's cinert,
    cvel, qfrc_actuator and mj_rnePostConstraint's cfrc_ext; at reset, mj_forward's); on 9|8
    each agent observes, after the root's state, its own joints' bodies' cfrc_ext, cvel and
    cinert, then its own dofs' qfrc_actuator (MaMuJoCo's Humanoid categories); and
    `body_obs=False` keeps qpos and qvel alone (45)."""
    env, step = _stepper("humanoid", "9|8")
    m = env.mj_model
    assert env.state_dim == 348 and make("humanoid", body_obs=False).state_dim == 45
    start = _adapt(env, _robot("humanoid").settled)
    n = 4
    rng = np.random.default_rng(5)
    acts = rng.uniform(-1, 1, (n, env.n_agents, env.act_dim)).astype(np.float32)
    out = _run(step, _tile(start, n), acts)
    assert not np.asarray(out.done).any()
    ctrls = np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts)), np.float64)
    for r in range(n):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = start.data.qpos, start.data.qvel
        d.qacc_warmstart[:] = start.data.qacc_warmstart
        d.ctrl[:] = ctrls[r]
        for _ in range(env.n_frames):
            mujoco.mj_step(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        want = _gymnasium_humanoid_obs(m, d)
        got = np.asarray(out.next_global_obs[r])
        scale = np.maximum(np.abs(want), 1.0)
        np.testing.assert_array_less(np.abs(got - want) / scale, 1e-3)
        assert np.abs(d.qfrc_actuator[6:]).min() > 0 and np.abs(d.cfrc_ext[1:]).max() > 1.0
        nq = len(env.layout.root_state_index)
        for i, joints in enumerate(env.agent_joints):
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
            bodies = sorted({int(m.jnt_bodyid[j]) for j in ids})
            own = np.concatenate(
                [d.cfrc_ext[bodies].ravel(), d.cvel[bodies].ravel(), d.cinert[bodies].ravel()]
                + [d.qfrc_actuator[[int(m.jnt_dofadr[j]) for j in ids]]]
            )
            head = 2 * len(joints) + len(env.layout.neighbours[i]) + nq
            obs = np.asarray(out.obs[r, i])
            np.testing.assert_allclose(obs[head : head + len(own)], own, rtol=1e-3, atol=1e-3)
            assert (obs[head + len(own) :] == 0).all()  # padding
    # A fresh episode's: mj_forward's of its qpos and qvel, no contact or actuator force yet.
    s = jax.jit(env.reset)(jax.random.PRNGKey(4))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(s.data.qpos), np.asarray(s.data.qvel)
    mujoco.mj_forward(m, d)
    want = _gymnasium_humanoid_obs(m, d)
    np.testing.assert_allclose(np.asarray(s.global_obs), want, atol=1e-4)


def test_humanoidstandup_rewards_height_and_never_terminates():
    """HumanoidStandup-v5 (humanoidstandup_v5.py): reward = z / (physics timestep) + 1 -
    0.1 Σ ctrl² - min(5e-7 Σ cfrc_ext², 10) (hand-computed from MuJoCo C, started from the
    env's state), never terminated, even on the floor; 8 solver iterations (at 4 one of 16
    rows leaves MuJoCo C by 0.01 in qpos within a step)."""
    env, step = _stepper("humanoidstandup")
    m = env.mj_model
    assert not env.terminates and env.n_agents == 17
    n = 8
    s = _dev(_tile(jax.jit(env.reset)(jax.random.PRNGKey(0)), B))
    zeros = _dev(np.zeros((B, env.n_agents, env.act_dim), np.float32))
    for _ in range(10):  # lying on the floor
        s = step(s, zeros)
    start = _row(jax.tree.map(np.asarray, s), slice(0, n))
    rng = np.random.default_rng(3)
    acts = rng.uniform(-1, 1, (n, env.n_agents, env.act_dim)).astype(np.float32)
    out = _run(step, start, acts)
    assert not np.asarray(out.done).any()
    z = np.asarray(out.data.qpos[:, 2])
    assert (z < 0.5).all()  # on the floor: no health rule ends it
    contact, q_c = _c_contact_cost(m, start, acts, env, weight=0.5e-6)
    np.testing.assert_allclose(z, q_c[:, 2], atol=1e-5)  # MJX's height is MuJoCo C's
    assert contact.max() > 0.01  # it lies on the floor
    ctrl = (np.asarray(jax.vmap(env.actions_to_ctrl)(jnp.asarray(acts))) ** 2).sum(axis=1)
    want = q_c[:, 2] / m.opt.timestep + 1.0 - 0.1 * ctrl - contact
    np.testing.assert_allclose(np.asarray(out.reward), want, rtol=1e-4, atol=1e-3)
