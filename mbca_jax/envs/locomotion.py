"""Multi-agent MJX robots: Brax's HalfCheetah, Ant, Swimmer, Hopper, Walker2d, Reacher, Humanoid
and HumanoidStandup models with Gymnasium's v5 rewards, one agent per set of actuated joints.

`MultiAgentEnv.reset(key) -> EnvState` and `MultiAgentEnv.step(state, actions) -> EnvState`
are pure, jit- and vmap-able functions of a single environment (vmap them for a batch).
Episodes auto-reset: on a step that ends an episode (`done`), the returned state already holds
the first observation of a fresh episode, while `next_global_obs`, `reward` and
`episode_return` still describe the step that ended it (what a trainer needs to bootstrap on
truncation and to fit a dynamics model on true transitions).

Every leaf of the state has a fixed dtype and no weak type from `reset` on, so a jitted rollout
fed its own output never compiles again.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mbca_jax.envs.partition import Layout
from mbca_jax.envs.physics import Physics, mjx  # (mjx imported there, without its notice)
from mbca_jax.envs.physics import make as make_physics

__all__ = ["EnvState", "MultiAgentEnv", "TaskSpec"]


@struct.dataclass
class EnvState:
    """State of one environment (add leading axes with vmap).

    Shapes: obs (N, O) local, zero-padded; global_obs / next_global_obs (S,); scalars otherwise.
    """

    data: mjx.Data  # MJX physics data (qpos, qvel, ...)
    obs: jax.Array  # (N, O) local observations of the current (possibly reset) state
    global_obs: jax.Array  # (S,) global state of the current (possibly reset) state
    next_global_obs: jax.Array  # (S,) global state reached by the last step, before any reset
    reward: jax.Array  # () float32 reward of the last step
    done: jax.Array  # () bool: the last step ended the episode (terminated or truncated)
    terminated: jax.Array  # () bool: ended by failure (no bootstrap)
    truncated: jax.Array  # () bool: ended by the time limit (bootstrap from next_global_obs)
    step_count: jax.Array  # () int32 steps taken in the current episode
    episode_return: jax.Array  # () float32 return of the episode so far (finished one if done)
    episode_length: jax.Array  # () int32 length of the episode so far (finished one if done)
    key: jax.Array  # (2,) uint32 PRNG key for auto-resets


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Reward, termination and reset of a locomotion task (Brax's definitions, which are
    Gymnasium's v5 weights; docs/GUIDE.md lists each task's with its source)."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.1
    healthy_reward: float = 0.0
    terminate_when_unhealthy: bool = False
    # The health rule: a finite state with (where the task has the range) the root's height
    # above the floor, the angle of its one hinge (planar robots' pitch) and every other entry
    # of the global state (qpos without the root's horizontal position and height, qvel) inside
    # these ranges; open ranges (lo < x < hi, Gymnasium's Hopper and Walker2d) or closed ones
    # (lo <= x <= hi, Brax's Ant).
    healthy_z_range: tuple[float, float] | None = None
    healthy_angle_range: tuple[float, float] | None = None
    healthy_state_range: tuple[float, float] | None = None
    healthy_open: bool = False
    # Whether the step that terminates still pays the healthy reward (Brax's Ant) or only
    # healthy steps do (Gymnasium v5: healthy_reward · is_healthy).
    healthy_reward_on_termination: bool = True
    reset_noise_scale: float = 0.1
    frame_skip: int = 5  # physics steps per control step
    qvel_noise: str = "normal"  # reset velocities: scale * N(0, 1), or "uniform" in ±scale
    qvel_noise_scale: float | None = None  # the velocities' scale; None: reset_noise_scale
    episode_length: int = 1000  # steps before an episode is truncated, unless overridden
    # A reaching task (Reacher): the names of the tip body and the target body. The reward adds
    # -distance_reward_weight · |xpos[tip] - xpos[target]| (the bodies' positions as MuJoCo
    # leaves them after the step, like Gymnasium's get_body_com), the global state and the
    # root's state end with xpos[tip] - xpos[target], and at reset the target body's two slide
    # joints are drawn uniformly in a disk of radius target_radius around the origin, at rest.
    reach_bodies: tuple[str, str] | None = None
    distance_reward_weight: float = 1.0
    target_radius: float = 0.0
    # The forward velocity: of the root's x joint ("root"), or of the whole model's centre of
    # mass ("com": Σ body_mass · xipos / Σ body_mass, Gymnasium's Humanoid mass_center).
    forward_velocity: str = "root"
    # The control cost on the actuators' controls (Σ ctrl², each in its ctrlrange: Gymnasium's
    # Humanoid's np.square(data.ctrl)) instead of on the actions in [-1, 1].
    ctrl_cost_on_ctrl: bool = False
    # The contact cost: contact_cost_weight · Σ cfrc_ext² (unclipped, every body), clipped
    # above at contact_cost_max (Gymnasium's Humanoid contact_cost, HumanoidStandup impact).
    contact_cost_weight: float = 0.0
    contact_cost_max: float = float("inf")
    # HumanoidStandup's uph_cost: height_reward_weight · (the root's z qpos) / physics timestep.
    height_reward_weight: float = 0.0
    # Gymnasium's Humanoid observation: the global state goes on with the bodies' cinert, cvel,
    # the non-root dofs' qfrc_actuator and the unclipped cfrc_ext, and each agent observes its
    # own bodies' and dofs' (`partition.derive_layout`'s body_obs; the env option overrides it).
    body_obs: bool = False

    @property
    def task_obs(self) -> int:
        """How many entries the task appends to the global state (the tip-to-target vector)."""
        return 3 if self.reach_bodies is not None else 0


def _strong(tree: Any) -> Any:
    """Drop weak types, keeping dtypes: the state's avals are then fixed."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.asarray(x).dtype), tree)


def _reach_target(name: str, m: mujoco.MjModel, task: TaskSpec):
    """(fingertip and target body ids, the target's two slides' qpos and qvel addresses) of a
    reaching task; None for what the task has not. ValueError naming the robot for bodies or
    slides the model lacks."""
    reach, target_qpos, target_qvel = None, None, None
    if task.reach_bodies is not None:
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in task.reach_bodies]
        if min(ids) < 0:
            raise ValueError(f"{name}: reach bodies {task.reach_bodies} are not all bodies")
        reach = tuple(ids)
    if task.target_radius > 0.0:
        target = reach[1] if reach else -1
        slides = [
            j
            for j in range(m.njnt)
            if m.jnt_bodyid[j] == target and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE
        ]
        if len(slides) != 2:
            raise ValueError(f"{name}: a target radius needs a target body with two slides")
        target_qpos = np.array([m.jnt_qposadr[j] for j in slides])
        target_qvel = np.array([m.jnt_dofadr[j] for j in slides])
    return reach, target_qpos, target_qvel


def _check_task(name: str, task: TaskSpec, layout: Layout, has_angle: bool) -> None:
    """ValueError naming the robot where the task asks for what its root lacks (`has_angle`:
    the global state holds the root's one hinge)."""
    if task.healthy_angle_range is not None and not has_angle:
        raise ValueError(f"{name}: a healthy angle range needs a root with one hinge joint")
    if task.forward_velocity not in ("root", "com"):
        raise ValueError(f"{name}: forward_velocity is 'root' or 'com'")
    if task.height_reward_weight != 0.0 and layout.z_qpos < 0:
        raise ValueError(f"{name}: a height reward needs a root with a height joint")
    if task.forward_reward_weight != 0.0 and layout.x_qpos < 0 and task.forward_velocity == "root":
        raise ValueError(f"{name}: a forward reward needs a root with a joint along x")


class MultiAgentEnv:
    """A multi-agent MJX robot. Build with `mbca_jax.envs.make`.

    Attributes: n_agents, obs_dim, act_dim, state_dim, agent_joints, agent_actuators,
    mj_model (the `mujoco.MjModel`, with the solver settings used), physics (the `Physics` it
    steps on: MJX's JAX or MJX-Warp, `physics_impl`), mjx_model (its `mjx.Model`), layout, dt.
    """

    def __init__(
        self,
        name: str,
        mj_model: mujoco.MjModel,
        layout: Layout,
        task: TaskSpec,
        *,
        n_frames: int = 5,
        episode_length: int = 1000,
        contact_forces: bool = False,
        physics_impl: str = "jax",
        nconmax: int | None = None,
        njmax: int | None = None,
    ):
        self.name = name
        self.mj_model = mj_model
        self.layout = layout
        self.task = task
        self.n_frames = int(n_frames)
        self.episode_length = int(episode_length)
        self.contact_forces = bool(contact_forces)
        self.physics: Physics = make_physics(
            physics_impl,
            mj_model,
            self.n_frames,
            external_forces=self.contact_forces
            or layout.body_obs
            or task.contact_cost_weight != 0.0,
            nconmax=nconmax,
            njmax=njmax,
        )
        self.mjx_model = self.physics.model
        self.dt = float(mj_model.opt.timestep) * self.n_frames
        self._init_qpos = np.asarray(mj_model.qpos0, dtype=np.float32)
        lo, hi = np.asarray(mj_model.actuator_ctrlrange, dtype=np.float32).T
        limited = np.asarray(mj_model.actuator_ctrllimited, dtype=bool)
        self._ctrl_lo = np.where(limited, lo, -1.0).astype(np.float32)
        self._ctrl_hi = np.where(limited, hi, 1.0).astype(np.float32)
        self._obs_index = np.maximum(layout.obs_index, 0)
        self._obs_mask = layout.obs_index >= 0
        self._act_mask = layout.action_mask.astype(np.float32)
        # Positions of the root's height and angle in the global state (-1: none), and of the
        # rest (what healthy_state_range bounds), also as indices into concat(qpos, qvel).
        state_index = np.asarray(layout.state_index)
        where_z = np.flatnonzero(state_index == layout.z_qpos)
        self._z_state = int(where_z[0]) if where_z.size else -1
        where_angle = np.flatnonzero(state_index == layout.angle_qpos)
        self._angle_state = int(where_angle[0]) if where_angle.size else -1
        # (qpos and qvel entries only: body quantities and task entries have no health range)
        qpos_qvel = self.mj_model.nq + self.mj_model.nv
        self._rest_state = np.array(
            [i for i, src in enumerate(state_index) if i != self._z_state and src < qpos_qvel]
        )
        self._rest_source = state_index[self._rest_state]
        _check_task(name, task, layout, has_angle=self._angle_state >= 0)
        masses = np.asarray(mj_model.body_mass, dtype=np.float64)
        self._mass_share = (masses / masses.sum()).astype(np.float32)
        self._reach, self._target_qpos, self._target_qvel = _reach_target(name, mj_model, task)

    # -- shapes -----------------------------------------------------------------------------
    n_agents = property(lambda self: self.layout.n_agents)
    obs_dim = property(lambda self: self.layout.obs_dim)
    act_dim = property(lambda self: self.layout.act_dim)
    state_dim = property(lambda self: self.layout.state_dim)
    agent_joints = property(lambda self: self.layout.agent_joints)
    agent_actuators = property(lambda self: self.layout.agent_actuators)
    action_mask = property(lambda self: self.layout.action_mask)

    def __repr__(self) -> str:
        return (
            f"MultiAgentEnv({self.name!r}, n_agents={self.n_agents}, obs_dim={self.obs_dim}, "
            f"act_dim={self.act_dim}, state_dim={self.state_dim}, agents={self.agent_joints})"
        )

    # -- observations -----------------------------------------------------------------------
    def _source(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        cfrc: jax.Array,
        task: jax.Array | None = None,
        body: jax.Array | None = None,
    ) -> jax.Array:
        """The flat source vector the layout indexes (`partition.source_offsets`)."""
        parts = [qpos, qvel, cfrc.reshape(-1)]
        parts += [x for x in (task, body) if x is not None]
        return jnp.concatenate(parts)

    def _body(self, data: mjx.Data) -> jax.Array | None:
        """The flat body terms (cinert, cvel, qfrc_actuator) of data after a step, where the
        layout observes them (else None)."""
        if not self.layout.body_obs:
            return None
        cinert, cvel, qfrc = self.physics.body_quantities(data)
        return jnp.concatenate([cinert.reshape(-1), cvel.reshape(-1), qfrc])

    def _fresh(self, data: mjx.Data) -> tuple[mjx.Data, jax.Array | None]:
        """A state no step has seen (a reset's): data with its bodies' inertial positions where
        the task reads them, and its flat body terms where the layout observes them (else
        None): cinert and cvel of its qpos and qvel, as Gymnasium's reset leaves them
        (mj_forward), and no actuator force (zero controls drive motors with none)."""
        if not self.layout.body_obs:
            return self._with_kinematics(data), None
        xipos, cinert, cvel = self.physics.body_frames(data.qpos, data.qvel)
        if self.task.forward_velocity == "com":
            data = data.replace(xipos=xipos)
        none = jnp.zeros((self.mj_model.nv,), jnp.float32)
        return data, jnp.concatenate([cinert.reshape(-1), cvel.reshape(-1), none])

    def _tip_to_target(self, xpos: jax.Array) -> jax.Array | None:
        """A reaching task's xpos[tip] - xpos[target] (3,) from body positions (nbody, 3)."""
        if self._reach is None:
            return None
        return xpos[self._reach[0]] - xpos[self._reach[1]]

    def _fresh_tip_to_target(self, data: mjx.Data) -> jax.Array | None:
        """The tip-to-target vector of data's qpos (forward kinematics), for a reset state."""
        if self._reach is None:
            return None
        return self._tip_to_target(self.physics.kinematics(data).xpos)

    def _observe(self, src: jax.Array) -> tuple[jax.Array, jax.Array]:
        obs = jnp.where(self._obs_mask, src[self._obs_index], 0.0)
        return obs, src[self.layout.state_index]

    def observe(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """(obs (N, obs_dim), global state (S,)) of `data` after a step, as `step` observes
        the state of an episode that goes on: `data` of any env of the same robot, read
        through this env's layout (one compiled physics step serves every partition)."""
        cfrc = self._contact(data)
        tip_to_target = self._tip_to_target(data.xpos)
        return self._observe(
            self._source(data.qpos, data.qvel, cfrc, tip_to_target, self._body(data))
        )

    def _external_forces(self, data: mjx.Data) -> jax.Array:
        """cfrc_ext (nbody, 6) of data after a step, unclipped (`Physics.external_forces`, as
        Gymnasium's do_simulation calls mj_rnePostConstraint after its physics steps)."""
        return self.physics.external_forces(data)

    def _contact(self, data: mjx.Data, raw: jax.Array | None = None) -> jax.Array:
        """cfrc_ext (nbody, 6) as observed: unclipped with body quantities (Gymnasium's
        Humanoid), clipped to [-1, 1] for `contact_forces` (Ant's), zeros where unobserved."""
        if not (self.contact_forces or self.layout.body_obs):
            return jnp.zeros((self.mj_model.nbody, 6), jnp.float32)
        cfrc = self._external_forces(data) if raw is None else raw
        return cfrc if self.layout.body_obs else jnp.clip(cfrc, -1.0, 1.0)

    def contact_cost(self, cfrc: jax.Array) -> jax.Array:
        """The task's contact cost of unclipped external forces (..., nbody, 6) -> (...,)."""
        t = self.task
        cost = t.contact_cost_weight * jnp.sum(jnp.square(cfrc), axis=(-2, -1))
        return jnp.minimum(cost, t.contact_cost_max)

    def _com_x(self, xipos: jax.Array) -> jax.Array:
        """The x of the model's centre of mass from the bodies' inertial frames (nbody, 3)."""
        return jnp.sum(self._mass_share * xipos[:, 0])

    def _with_kinematics(self, data: mjx.Data) -> mjx.Data:
        """data with the bodies' positions of its qpos, where the task reads them at the start
        of a step (the centre of mass of a reset state, as Gymnasium's mj_forward leaves it)."""
        if self.task.forward_velocity != "com":
            return data
        return data.replace(xipos=self.physics.kinematics(data).xipos)

    def _initial_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        k1, k2 = jax.random.split(key)
        s = self.task.reset_noise_scale
        qpos = self._init_qpos + jax.random.uniform(k1, (self.mj_model.nq,), minval=-s, maxval=s)
        nv = self.mj_model.nv
        if self.task.qvel_noise_scale is not None:
            s = self.task.qvel_noise_scale
        if self.task.qvel_noise == "uniform":
            qvel = jax.random.uniform(k2, (nv,), minval=-s, maxval=s)
        else:
            qvel = s * jax.random.normal(k2, (nv,))
        if self._target_qpos is not None:  # uniform in the disk, at rest
            k_r, k_a = jax.random.split(jax.random.fold_in(key, 1))
            r = self.task.target_radius * jnp.sqrt(jax.random.uniform(k_r))
            angle = 2.0 * jnp.pi * jax.random.uniform(k_a)
            xy = jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle)])
            qpos = qpos.at[self._target_qpos].set(xy)
            qvel = qvel.at[self._target_qvel].set(0.0)
        return qpos, qvel

    def _unit_quaternions(self, qpos: jax.Array) -> jax.Array:
        """qpos (nq,) with the quaternion of every free and ball joint divided by its norm, by
        MJX's formula (`mjx._src.math.normalize`, as its kinematics applies it)."""
        m = self.mj_model
        for j in range(m.njnt):
            adr = int(m.jnt_qposadr[j])
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                adr += 3
            elif m.jnt_type[j] != mujoco.mjtJoint.mjJNT_BALL:
                continue
            q = qpos[adr : adr + 4]
            is_zero = jnp.allclose(q, 0.0)
            n = jnp.where(is_zero, 0.0, jnp.linalg.norm(jnp.where(is_zero, 1.0, q)))
            qpos = qpos.at[adr : adr + 4].set(q / (n + 1e-6 * (n == 0.0)))
        return qpos

    # -- API --------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        """A fresh episode: qpos = qpos0 + U(-0.1, 0.1), qvel = 0.1 N(0, 1) (Brax's reset).

        Only qpos (its root quaternion made unit, as `mjx.forward` would) and qvel are set:
        the physics step computes every derived quantity from them, as after `step`'s auto-reset, so
        the trajectory is what calling `mjx.forward` here gave, and the reset compiles in a
        fraction of the time (forward is most of a physics step's program)."""
        key, init_key = jax.random.split(key)
        qpos, qvel = self._initial_qpos_qvel(init_key)
        qpos = self._unit_quaternions(qpos)  # what mjx.forward writes back into qpos
        data, body = self._fresh(self.physics.make_data().replace(qpos=qpos, qvel=qvel))
        zeros = jnp.zeros((self.mj_model.nbody, 6))
        src = self._source(data.qpos, data.qvel, zeros, self._fresh_tip_to_target(data), body)
        obs, gobs = self._observe(src)
        f32 = jnp.zeros((), jnp.float32)
        state = EnvState(
            data=data,
            obs=obs,
            global_obs=gobs,
            next_global_obs=gobs,
            reward=f32,
            done=jnp.zeros((), bool),
            terminated=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            step_count=jnp.zeros((), jnp.int32),
            episode_return=f32,
            episode_length=jnp.zeros((), jnp.int32),
            key=key,
        )
        return _strong(state)

    def check_actions(self, actions: jax.Array) -> None:
        want = (self.n_agents, self.act_dim)
        if tuple(actions.shape) != want:
            raise ValueError(
                f"actions of one {self.name} env must have shape (n_agents, act_dim) = {want}, "
                f"got {tuple(actions.shape)} (vmap over env batches)"
            )

    def actions_to_ctrl(self, actions: jax.Array) -> jax.Array:
        """(N, A) actions in [-1, 1] (clipped) -> (nu,) ctrl in each actuator's ctrlrange."""
        a = jnp.clip(actions, -1.0, 1.0).reshape(-1)[self.layout.ctrl_source]
        return self._ctrl_lo + 0.5 * (a + 1.0) * (self._ctrl_hi - self._ctrl_lo)

    def _batched_ctrl(self, actions: jax.Array) -> jax.Array:
        """actions_to_ctrl over leading axes: (..., N, A) -> (..., nu)."""
        lead = actions.shape[:-2]
        a = jnp.clip(actions, -1.0, 1.0).reshape(*lead, -1)[..., self.layout.ctrl_source]
        return self._ctrl_lo + 0.5 * (a + 1.0) * (self._ctrl_hi - self._ctrl_lo)

    def ctrl_cost(self, actions: jax.Array) -> jax.Array:
        """The reward's control cost (...,) of actions (..., N, A): ctrl_cost_weight · Σ a²
        over the actuated slots, actions clipped to [-1, 1] as `step` applies them (Σ ctrl²
        of the controls they give, for a task with `ctrl_cost_on_ctrl`)."""
        if self.task.ctrl_cost_on_ctrl:
            ctrl = self._batched_ctrl(actions)
            return self.task.ctrl_cost_weight * jnp.sum(jnp.square(ctrl), axis=-1)
        a_real = jnp.where(self._act_mask > 0, jnp.clip(actions, -1.0, 1.0), 0.0)
        return self.task.ctrl_cost_weight * jnp.sum(jnp.square(a_real), axis=(-2, -1))

    def forward_reward(
        self, reward: jax.Array, actions: jax.Array, terminated: jax.Array | None = None
    ) -> jax.Array:
        """forward_reward_weight · x-velocity, recovered from step rewards (...,) and the
        actions (..., N, A) given to `step`: reward − healthy reward + control cost (on a
        reaching task, which has no forward reward, the distance term; on Humanoid the forward
        term minus the contact cost, on HumanoidStandup the height reward minus it). Exact for
        every finite step of these tasks (a non-terminating one is taken as healthy) given
        `terminated` (...,) where the task pays no healthy reward on the step that terminates
        (Gymnasium v5's Hopper, Walker2d); without it every step is taken as paid."""
        healthy = self.task.healthy_reward
        if terminated is not None and not self._pays_on_termination:
            healthy = jnp.where(terminated, 0.0, healthy)
        return reward - healthy + self.ctrl_cost(actions)

    @property
    def _pays_on_termination(self) -> bool:
        """Whether every step pays the healthy reward, the terminating one included."""
        t = self.task
        return bool(t.terminate_when_unhealthy and t.healthy_reward_on_termination)

    @property
    def _has_height_range(self) -> bool:
        """Whether the task has a healthy height range and the global state holds the root's z."""
        return self.task.healthy_z_range is not None and self._z_state >= 0

    @property
    def terminates(self) -> bool:
        """Whether an unhealthy state ends the episode (Ant: torso height out of range;
        Hopper, Walker2d: also the torso's angle, Hopper's other state entries)."""
        t = self.task
        ranged = self._has_height_range or t.healthy_angle_range is not None
        ranged = ranged or t.healthy_state_range is not None
        return bool(t.terminate_when_unhealthy and ranged)

    def _in_range(self, x: jax.Array, bounds: tuple[float, float]) -> jax.Array:
        lo, hi = bounds
        if self.task.healthy_open:
            return (x > lo) & (x < hi)
        return (x >= lo) & (x <= hi)

    def _ranges_hold(self, z: jax.Array, angle: jax.Array, rest: jax.Array) -> jax.Array | None:
        """The task's health ranges on the root's height qpos z (...,), its angle (...,) and
        the rest of the global state (..., R) -> (...,) bool; None for a task without any."""
        t = self.task
        tests = []
        if self._has_height_range:
            tests.append(self._height_ok(z))
        if t.healthy_angle_range is not None:
            tests.append(self._in_range(angle, t.healthy_angle_range))
        if t.healthy_state_range is not None:
            tests.append(jnp.all(self._in_range(rest, t.healthy_state_range), axis=-1))
        if not tests:
            return None
        ok = tests[0]
        for more in tests[1:]:
            ok = ok & more
        return ok

    def healthy_state(self, global_state: jax.Array) -> jax.Array:
        """The task's health rule on global states (..., S) -> (...,) bool: finite and, where
        the task has them, the root's height, its angle and the other entries inside their
        healthy ranges (`TaskSpec`). On a true step that stayed finite,
        `healthy_state(next_global_obs)` is `~terminated` (what `step` decides from qpos and
        qvel); on a model's predicted state it is the termination the model predicts."""
        chex.assert_axis_dimension(global_state, -1, self.state_dim)
        healthy = jnp.all(jnp.isfinite(global_state), axis=-1)
        ranges = self._ranges_hold(
            global_state[..., self._z_state],
            global_state[..., self._angle_state],
            global_state[..., self._rest_state],
        )
        if ranges is not None:
            healthy = healthy & ranges
        return healthy

    def height_outside(self, global_state: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Which end of the task's healthy height range global states (..., S) are beyond:
        (below, above), each (...,) bool; all False for a task without the range (what a
        terminating step ended on: a fall, or the torso leaving the range upwards)."""
        chex.assert_axis_dimension(global_state, -1, self.state_dim)
        if not self._has_height_range:
            none = jnp.zeros(global_state.shape[:-1], bool)
            return none, none
        lo, hi = self.task.healthy_z_range
        z = self._height(global_state[..., self._z_state])
        if self.task.healthy_open:
            return z <= lo, z >= hi
        return z < lo, z > hi

    def _height(self, z: jax.Array) -> jax.Array:
        """The root's height above the floor from its height qpos z (...,)."""
        offset = self.layout.z_offset
        return z if offset == 0.0 else z + jnp.float32(offset)

    def _height_ok(self, z: jax.Array) -> jax.Array:
        """The root's height qpos z (...,) inside the task's healthy range."""
        return self._in_range(self._height(z), self.task.healthy_z_range)

    def _reward(self, data0, data, actions, healthy, tip_to_target):
        """The step's reward from the physics before (`data0`) and after (`data`) it: forward
        velocity (of the root, or of the centre of mass where the task says so; 0 for a fixed
        base), the healthy reward, minus the control cost, minus the contact cost, plus the
        height reward, minus the distance to the target, each where the task has it; and the
        raw external forces when the contact cost read them (else None)."""
        t, lay = self.task, self.layout
        if t.forward_velocity == "com":
            # Both centres as MuJoCo leaves xipos: at the start of each step's last physics
            # step (the reset state's own after a reset), as Gymnasium's mass_center reads them.
            x_velocity = (self._com_x(data.xipos) - self._com_x(data0.xipos)) / self.dt
            forward = t.forward_reward_weight * x_velocity
        elif lay.x_qpos >= 0:
            x_velocity = (data.qpos[lay.x_qpos] - data0.qpos[lay.x_qpos]) / self.dt
            forward = t.forward_reward_weight * x_velocity
        else:
            forward = jnp.zeros((), jnp.float32)  # a fixed base (checked: no forward weight)
        ctrl_cost = self.ctrl_cost(actions)
        healthy_reward = (
            t.healthy_reward if self._pays_on_termination else t.healthy_reward * healthy
        )
        reward = forward + healthy_reward - ctrl_cost
        raw_cfrc = None
        if t.contact_cost_weight != 0.0:
            raw_cfrc = self._external_forces(data)
            reward = reward - self.contact_cost(raw_cfrc)
        if t.height_reward_weight != 0.0:
            timestep = float(self.mj_model.opt.timestep)
            reward = reward + t.height_reward_weight * data.qpos[lay.z_qpos] / timestep
        if tip_to_target is not None:
            reward = reward - t.distance_reward_weight * jnp.linalg.norm(tip_to_target)
        return reward, raw_cfrc

    def _auto_reset(self, key, data, done, cfrc, tip_to_target, body):
        """The physics of finished episodes reset (cheap: qpos/qvel only; mjx.step recomputes
        every derived quantity from them) and the observations of the states that follow:
        (key, data, obs, global obs)."""
        key, init_key = jax.random.split(key)
        qpos0, qvel0 = self._initial_qpos_qvel(init_key)
        qpos = jnp.where(done, qpos0, data.qpos)
        qvel = jnp.where(done, qvel0, data.qvel)
        data = data.replace(
            qpos=qpos,
            qvel=qvel,
            qacc_warmstart=jnp.where(done, 0.0, data.qacc_warmstart),
            time=jnp.where(done, 0.0, data.time),
        )
        if self.task.forward_velocity == "com" or body is not None:
            fresh, fresh_body = self._fresh(data.replace(qpos=qpos0, qvel=qvel0))
            if self.task.forward_velocity == "com":
                data = data.replace(xipos=jnp.where(done, fresh.xipos, data.xipos))
            if body is not None:
                body = jnp.where(done, fresh_body, body)
        if tip_to_target is not None:
            fresh_tip = self._fresh_tip_to_target(data.replace(qpos=qpos0))
            tip_to_target = jnp.where(done, fresh_tip, tip_to_target)
        obs, gobs = self._observe(
            self._source(qpos, qvel, jnp.where(done, 0.0, cfrc), tip_to_target, body)
        )
        return key, data, obs, gobs

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        """One control step (`n_frames` physics steps) with actions (N, A); auto-resets."""
        self.check_actions(actions)
        actions = actions.astype(jnp.float32)
        t = self.task
        lay = self.layout
        ctrl = self.actions_to_ctrl(actions)
        data0 = state.data.replace(ctrl=ctrl)
        data = self.physics.step(data0)  # n_frames physics steps
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        healthy = finite
        ranges = self._ranges_hold(
            data.qpos[lay.z_qpos],
            data.qpos[lay.angle_qpos],
            jnp.concatenate([data.qpos, data.qvel])[self._rest_source],
        )
        if ranges is not None:
            healthy = healthy & ranges
        tip_to_target = self._tip_to_target(data.xpos)
        reward, raw_cfrc = self._reward(data0, data, actions, healthy, tip_to_target)
        reward = jnp.where(finite, reward, 0.0)
        terminated = ~finite | (~healthy if t.terminate_when_unhealthy else jnp.zeros((), bool))
        step_count = state.step_count + 1
        truncated = (step_count >= self.episode_length) & ~terminated
        done = terminated | truncated

        cfrc = self._contact(data, raw_cfrc)
        body = self._body(data)
        src = self._source(data.qpos, data.qvel, cfrc, tip_to_target, body)
        _, next_gobs = self._observe(src)
        next_gobs = jnp.where(finite, next_gobs, 0.0)

        key, data, obs, gobs = self._auto_reset(state.key, data, done, cfrc, tip_to_target, body)

        prev_return = jnp.where(state.done, 0.0, state.episode_return)
        prev_length = jnp.where(state.done, 0, state.episode_length)
        new = EnvState(
            data=data,
            obs=obs,
            global_obs=gobs,
            next_global_obs=next_gobs,
            reward=reward,
            done=done,
            terminated=terminated,
            truncated=truncated,
            step_count=jnp.where(done, 0, step_count),
            episode_return=prev_return + reward,
            episode_length=prev_length + 1,
            key=key,
        )
        return jax.tree.map(lambda n, o: jax.lax.convert_element_type(n, o.dtype), new, state)
