"""Multi-agent MJX robots: `make(name, partition=None, **options)`.

>>> env = make("halfcheetah")                 # 6 agents, one per actuated joint
>>> env = make("ant", partition="4x2")        # one agent per leg
>>> back, front = ["bthigh", "bshin", "bfoot"], ["fthigh", "fshin", "ffoot"]
>>> env = make("halfcheetah", partition=[back, front])  # same as partition="2x3"
>>> env = make("walker2d", partition="2x3")   # one agent per leg (MaMuJoCo's Walker2d 2x3)
>>> env = make("reacher")                     # 2 agents: shoulder and elbow (MaMuJoCo's 2x1)
>>> env = make("humanoid", partition="9|8")   # upper body against legs (MaMuJoCo's 9|8)
>>> env = make("ant", physics_impl="warp")     # stepped on MJX-Warp (needs warp-lang)
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from importlib import resources
from typing import Any

import mujoco

from mbca_jax.envs.locomotion import EnvState, MultiAgentEnv, TaskSpec
from mbca_jax.envs.partition import Layout, derive_layout, preset_partition
from mbca_jax.envs.physics import CHOICES as PHYSICS_CHOICES
from mbca_jax.envs.physics import IMPLS as PHYSICS_IMPLS
from mbca_jax.envs.physics import auto_impl as physics_auto
from mbca_jax.envs.physics import missing as physics_missing

__all__ = [
    "make",
    "task_spec",
    "ENVS",
    "PARTITIONS",
    "EnvState",
    "MultiAgentEnv",
    "Layout",
    "SOLVER_DEFAULTS",
    "solver_defaults",
    "PHYSICS_IMPLS",
    "physics_missing",
    "physics_auto",
    "PHYSICS_CHOICES",
]

# Brax's MuJoCo models (brax/envs/assets/*.xml) with their tasks' rewards, termination and reset
# (brax/envs/half_cheetah.py, ant.py, swimmer.py; Hopper and Walker2d as Gymnasium's v5 tasks,
# gymnasium/envs/mujoco/hopper_v5.py, walker2d_v5.py, whose weights Brax's hopper.py and
# walker2d.py share; Reacher as reacher_v5.py, whose code's control weight is 1 where its
# docstring says 0.1; Humanoid and HumanoidStandup as humanoid_v5.py, humanoidstandup_v5.py;
# docs/GUIDE.md's table lists each).
_PLANAR_V5 = TaskSpec(
    ctrl_cost_weight=1e-3,
    healthy_reward=1.0,
    terminate_when_unhealthy=True,
    healthy_open=True,
    healthy_reward_on_termination=False,
    reset_noise_scale=5e-3,
    frame_skip=4,
    qvel_noise="uniform",
)
_SPECS: dict[str, tuple[str, TaskSpec]] = {
    "halfcheetah": ("half_cheetah.xml", TaskSpec(ctrl_cost_weight=0.1)),
    "ant": (
        "ant.xml",
        TaskSpec(
            ctrl_cost_weight=0.5,
            healthy_reward=1.0,
            terminate_when_unhealthy=True,
            healthy_z_range=(0.2, 1.0),
        ),
    ),
    "swimmer": ("swimmer.xml", TaskSpec(ctrl_cost_weight=1e-4, frame_skip=4, qvel_noise="uniform")),
    "hopper": (
        "hopper.xml",
        dataclasses.replace(
            _PLANAR_V5,
            healthy_z_range=(0.7, float("inf")),
            healthy_angle_range=(-0.2, 0.2),
            healthy_state_range=(-100.0, 100.0),
        ),
    ),
    "walker2d": (
        "walker2d.xml",
        dataclasses.replace(
            _PLANAR_V5, healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0)
        ),
    ),
    "reacher": (
        "reacher.xml",
        TaskSpec(
            forward_reward_weight=0.0,
            ctrl_cost_weight=1.0,
            reach_bodies=("fingertip", "target"),
            distance_reward_weight=1.0,
            target_radius=0.2,
            reset_noise_scale=0.1,
            qvel_noise="uniform",
            qvel_noise_scale=5e-3,
            frame_skip=2,
            episode_length=50,
        ),
    ),
    "humanoid": (
        "humanoid.xml",
        TaskSpec(
            forward_reward_weight=1.25,
            forward_velocity="com",
            ctrl_cost_weight=0.1,
            ctrl_cost_on_ctrl=True,
            contact_cost_weight=5e-7,
            contact_cost_max=10.0,
            healthy_reward=5.0,
            terminate_when_unhealthy=True,
            healthy_z_range=(1.0, 2.0),
            healthy_open=True,
            healthy_reward_on_termination=False,
            reset_noise_scale=1e-2,
            qvel_noise="uniform",
            body_obs=True,
        ),
    ),
    "humanoidstandup": (
        "humanoidstandup.xml",
        TaskSpec(
            forward_reward_weight=0.0,
            height_reward_weight=1.0,
            healthy_reward=1.0,
            ctrl_cost_weight=0.1,
            ctrl_cost_on_ctrl=True,
            contact_cost_weight=0.5e-6,
            contact_cost_max=10.0,
            reset_noise_scale=1e-2,
            qvel_noise="uniform",
            body_obs=True,
        ),
    ),
}
ENVS = tuple(_SPECS)
_ALIASES = {
    "half_cheetah": "halfcheetah",
    "cheetah": "halfcheetah",
    "walker": "walker2d",
    "humanoid_standup": "humanoidstandup",
}
# MaMuJoCo's names (gymnasium_robotics/envs/multiagent_mujoco/obsk.py), each derived from the
# model (partition.preset_partition); the one-agent-per-joint presets are ours.
PARTITIONS = {
    "halfcheetah": ("6x1", "2x3"),
    "ant": ("8x1", "4x2", "2x4", "2x4d"),
    "swimmer": ("2x1",),
    "hopper": ("3x1",),
    "walker2d": ("6x1", "2x3"),
    "reacher": ("2x1",),
    "humanoid": ("17x1", "9|8"),
    "humanoidstandup": ("17x1", "9|8"),
}
DEFAULT_PARTITION = {n: p[0] for n, p in PARTITIONS.items()}  # one agent per actuated joint

# Each robot's solver settings unless overridden: Newton with 4 line-search steps and 2
# iterations (HalfCheetah, Swimmer, Hopper, Reacher), 4 (Ant, Walker2d, Humanoid) or 8
# (HumanoidStandup, lying on the floor: at 4 one of 16 rows leaves MuJoCo C by 0.01 in qpos in
# one step, at 8 by < 2e-7). Each matches MuJoCo C with the
# models' own settings (4 or 8 iterations, 50 line-search steps) to float32 in one step
# (docs/GUIDE.md "Physics settings", tests/test_envs.py::test_one_step_matches_mujoco_c); on
# Ant at 2 iterations no method walks in the paper's 10 M steps, at 4 MAPPO does
# (experiments/RESULTS.md, "Paper scale on 4 solver iterations"); Walker2d at 2 leaves C by
# more than 1e-3 in qpos on a fifth of the teacher-forced steps (worst 0.05), at 4 by < 2e-6.
SOLVER_DEFAULTS = {
    "halfcheetah": {"solver_iterations": 2, "ls_iterations": 4},
    "ant": {"solver_iterations": 4, "ls_iterations": 4},
    "swimmer": {"solver_iterations": 2, "ls_iterations": 4},
    "hopper": {"solver_iterations": 2, "ls_iterations": 4},
    "walker2d": {"solver_iterations": 4, "ls_iterations": 4},
    "reacher": {"solver_iterations": 2, "ls_iterations": 4},
    "humanoid": {"solver_iterations": 4, "ls_iterations": 4},
    "humanoidstandup": {"solver_iterations": 8, "ls_iterations": 4},
}

_OPTIONS = (
    "obs_depth",
    "root_obs",
    "contact_forces",
    "body_obs",
    "episode_length",
    "n_frames",
    "solver_iterations",
    "ls_iterations",
    "reset_noise_scale",
    "ctrl_cost_weight",
    "healthy_reward",
    "terminate_when_unhealthy",
    "healthy_z_range",
    "healthy_angle_range",
    "healthy_state_range",
    "forward_reward_weight",
    "distance_reward_weight",
    "physics_impl",
    "nconmax",
    "njmax",
)


# MuJoCo 4 warns that the `settotalmass` compiler attribute of Brax's half_cheetah.xml is
# deprecated (printed on every start, and written to MUJOCO_LOG.TXT in the working folder);
# the attribute still scales the masses exactly as before, so that one warning is dropped.
_KNOWN_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def load_model(name: str) -> mujoco.MjModel:
    """Brax's MuJoCo model of `name` with its own (MuJoCo C) solver settings. MuJoCo's
    warnings while compiling it reach Python's `warnings` (not stderr or MUJOCO_LOG.TXT),
    except the known `settotalmass` deprecation."""
    xml = resources.files("brax") / "envs" / "assets" / _SPECS[name][0]
    caught: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(caught.append)
    try:
        model = mujoco.MjModel.from_xml_path(str(xml))
    finally:
        mujoco.set_mju_user_warning(previous)
    for msg in caught:
        if not msg.startswith(_KNOWN_WARNINGS):
            warnings.warn(f"MuJoCo: {msg}", stacklevel=2)
    return model


def canonical_name(name: str) -> str:
    key = _ALIASES.get(str(name).lower(), str(name).lower())
    if key not in _SPECS:
        raise ValueError(f"unknown env {name!r}; allowed: {', '.join(ENVS)}")
    return key


def task_spec(name: str) -> TaskSpec:
    """The reward and termination settings of robot `name` before any option changes them."""
    return _SPECS[canonical_name(name)][1]


def solver_defaults(name: str) -> dict[str, int]:
    """Robot `name`'s solver settings unless overridden (`SOLVER_DEFAULTS`)."""
    return dict(SOLVER_DEFAULTS[canonical_name(name)])


def _checked_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
    """`make`'s options over the robot's solver defaults; ValueError for an unknown option or
    a count out of range."""
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"unknown env option(s) {unknown}; allowed: {', '.join(_OPTIONS)}")
    opts = {**solver_defaults(name), **options}
    for k in ("episode_length", "n_frames", "solver_iterations", "ls_iterations"):
        if k in opts and int(opts[k]) < 1:
            raise ValueError(f"{k} must be a positive integer, got {opts[k]!r}")
    for k in ("nconmax", "njmax"):
        if opts.get(k) is not None and int(opts[k]) < 0:
            raise ValueError(f"{k} must be None (the model's most) or >= 0, got {opts[k]!r}")
    return opts


def make(
    name: str, partition: str | Sequence[Sequence[str]] | None = None, **options: Any
) -> MultiAgentEnv:
    """A multi-agent robot.

    Args:
      name: "halfcheetah", "ant", "swimmer", "hopper", "walker2d", "reacher", "humanoid" or
        "humanoidstandup".
      partition: a preset (`PARTITIONS`: "6x1", "2x3" for halfcheetah; "8x1", "4x2", "2x4",
        "2x4d" for ant; "2x1" swimmer; "3x1" hopper; "6x1", "2x3" walker2d; "2x1" reacher; "17x1",
        "9|8" humanoid and humanoidstandup), or a list of lists of joint names (one list per
        agent). Default: one agent per joint.
      **options: obs_depth (1), root_obs (True), contact_forces (False), body_obs (None:
        the task's, on for Humanoid and HumanoidStandup: Gymnasium's body quantities in the
        state and each agent's own in its observation, `derive_layout`), episode_length
        (the task's: 1000, Reacher 50), n_frames (the task's frame skip: 5, Swimmer, Hopper and
        Walker2d 4, Reacher 2),
        solver_iterations and ls_iterations (`SOLVER_DEFAULTS`: Ant, Walker2d, Humanoid 4 / 4,
        HumanoidStandup 8 / 4, the others 2 / 4),
        reset_noise_scale, ctrl_cost_weight, healthy_reward, terminate_when_unhealthy,
        healthy_z_range, healthy_angle_range, healthy_state_range, forward_reward_weight,
        distance_reward_weight (the task's defaults, `task_spec(name)`),
        physics_impl ("jax": MJX's JAX implementation; "warp": MJX-Warp, `envs.physics`),
        nconmax and njmax (warp's contacts and constraint rows per world; default the
        model's most, `physics.world_sizes`).
    """
    name = canonical_name(name)
    opts = _checked_options(name, options)
    m = load_model(name)
    m.opt.iterations = int(opts["solver_iterations"])
    m.opt.ls_iterations = int(opts["ls_iterations"])

    if partition is None:
        partition = DEFAULT_PARTITION[name]
    if isinstance(partition, str):
        groups = preset_partition(m, partition, name)
    else:
        groups = [list(g) if not isinstance(g, str) else [g] for g in partition]
    task = _SPECS[name][1]
    layout = derive_layout(
        m,
        groups,
        obs_depth=int(opts.get("obs_depth", 1)),
        root_obs=bool(opts.get("root_obs", True)),
        contact_forces=bool(opts.get("contact_forces", False)),
        task_obs=task.task_obs,
        body_obs=bool(task.body_obs if opts.get("body_obs") is None else opts["body_obs"]),
    )
    task_fields = {
        k: opts[k]
        for k in (
            "reset_noise_scale",
            "ctrl_cost_weight",
            "healthy_reward",
            "terminate_when_unhealthy",
            "healthy_z_range",
            "healthy_angle_range",
            "healthy_state_range",
            "forward_reward_weight",
            "distance_reward_weight",
        )
        if k in opts
    }
    if task_fields:
        task = dataclasses.replace(task, **task_fields)
    return MultiAgentEnv(
        name,
        m,
        layout,
        task,
        n_frames=int(opts.get("n_frames", task.frame_skip)),
        episode_length=int(opts.get("episode_length", task.episode_length)),
        contact_forces=bool(opts.get("contact_forces", False)),
        physics_impl=str(opts.get("physics_impl", "jax")),
        nconmax=opts.get("nconmax"),
        njmax=opts.get("njmax"),
    )
