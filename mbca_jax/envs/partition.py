"""The multi-agent view of a MuJoCo robot, derived from its `MjModel`.

Nothing here is a hand-typed index list: every agent, address and neighbourhood is read off
the model (``actuator_trnid``, ``jnt_qposadr``, ``jnt_dofadr``, ``jnt_bodyid``,
``body_parentid``), so an agent always observes the joints it drives.

Vocabulary
- *actuated joint*: a joint driven by an actuator (``actuator_trnid[u, 0]``).
- *root joints*: the joints of the root body (the torso): a free joint (Ant) or slides and a
  hinge (HalfCheetah). They are nobody's to drive; their state is the paper's "root agent"
  observation, given to every agent when ``root_obs`` is on.
- *fixed base*: a model with several jointed children of the world body (Reacher: the arm and
  its target) has the world body as its root: no root joints, and the joints no actuator
  drives (the target's slides) take their place in the root's state.
- *limb*: the actuated joints in the subtree of one child body of the root body.
- *joint tree*: actuated joints plus a root node; a joint's parent is the nearest actuated
  joint on an ancestor body (or the root). ``obs_depth`` counts hops in this tree.

Sources of observation entries are indices into the flat vector
``concat(qpos, qvel, cfrc_ext.ravel(), task entries)``, followed where the layout has body
quantities (`body_obs`) by ``cinert.ravel(), cvel.ravel(), qfrc_actuator`` (see
`Layout.source_size`, `source_offsets`).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

__all__ = ["Layout", "derive_layout", "joint_name", "preset_partition", "source_offsets"]


def joint_name(m: mujoco.MjModel, j: int) -> str:
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static index tables of a partitioned robot (numpy, host side).

    Shapes: N agents, A = max actuators per agent (act_dim), O = obs_dim, S = state_dim.
    """

    agent_joints: tuple[tuple[str, ...], ...]  # joint names per agent
    agent_actuators: tuple[tuple[int, ...], ...]  # actuator ids per agent
    action_index: np.ndarray  # (N, A) int: actuator id of each action slot, -1 = padding
    ctrl_source: np.ndarray  # (nu,) int: flat index (agent * A + slot) feeding each actuator
    obs_index: np.ndarray  # (N, O) int: source index of each obs entry, -1 = padding
    state_index: np.ndarray  # (S,) int: source indices of the global state
    root_state_index: np.ndarray  # (R,) int: source indices of the root's state
    neighbours: tuple[tuple[str, ...], ...]  # joints (not own) each agent observes the qpos of
    x_qpos: int  # qpos address of the root's forward (x) position, -1 when it has none
    z_qpos: int  # qpos address of the root's height, -1 when the root has none
    z_offset: float  # the root's height above the floor is qpos[z_qpos] + z_offset
    angle_qpos: int  # qpos address of the root's one hinge (planar robots' pitch), -1: none
    source_size: int  # len(concat(qpos, qvel, cfrc_ext.ravel(), task entries[, body terms]))
    body_obs: bool = False  # whether the source ends with cinert, cvel and qfrc_actuator

    @property
    def n_agents(self) -> int:
        return self.action_index.shape[0]

    @property
    def act_dim(self) -> int:
        return self.action_index.shape[1]

    @property
    def obs_dim(self) -> int:
        return self.obs_index.shape[1]

    @property
    def state_dim(self) -> int:
        return self.state_index.shape[0]

    @property
    def action_mask(self) -> np.ndarray:
        """(N, A) bool: True where an action slot drives an actuator."""
        return self.action_index >= 0


def source_offsets(m: mujoco.MjModel, task_obs: int = 0) -> dict[str, int]:
    """Where each quantity starts in the flat source vector: qpos, qvel, cfrc_ext (nbody x 6),
    the task's entries, then (with body quantities) cinert (nbody x 10), cvel (nbody x 6) and
    qfrc_actuator (nv); "end" is the source's size with them."""
    out = {"qpos": 0, "qvel": m.nq, "cfrc_ext": m.nq + m.nv}
    out["task"] = out["cfrc_ext"] + 6 * m.nbody
    out["cinert"] = out["task"] + task_obs
    out["cvel"] = out["cinert"] + 10 * m.nbody
    out["qfrc_actuator"] = out["cvel"] + 6 * m.nbody
    out["end"] = out["qfrc_actuator"] + m.nv
    return out


def _body_rows(bodies: Sequence[int], off: dict[str, int]) -> list[int]:
    """Source indices of bodies' cfrc_ext, cvel and cinert (MaMuJoCo's category order)."""
    rows = [off["cfrc_ext"] + 6 * b + c for b in bodies for c in range(6)]
    rows += [off["cvel"] + 6 * b + c for b in bodies for c in range(6)]
    return rows + [off["cinert"] + 10 * b + c for b in bodies for c in range(10)]


def _body_state(m: mujoco.MjModel, off: dict[str, int]) -> list[int]:
    """The global state's body quantities, Gymnasium's Humanoid order (humanoid_v5.py
    `_get_obs`): cinert and cvel of every body but the world, qfrc_actuator of every dof but
    the root joints', cfrc_ext of every body but the world."""
    root = _root_body(m)  # the world body (a fixed base) has no dofs
    first = int(m.body_dofadr[root])
    root_dofs = set(range(first, first + int(m.body_dofnum[root])))
    bodies = range(1, m.nbody)
    rows = [off["cinert"] + 10 * b + c for b in bodies for c in range(10)]
    rows += [off["cvel"] + 6 * b + c for b in bodies for c in range(6)]
    rows += [off["qfrc_actuator"] + v for v in range(m.nv) if v not in root_dofs]
    return rows + [off["cfrc_ext"] + 6 * b + c for b in bodies for c in range(6)]


def _root_body(m: mujoco.MjModel) -> int:
    """The robot's root: the one jointed child of the world body (a floating torso), or the
    world body itself (0) where there are several (a fixed base beside free objects)."""
    children = [b for b in range(1, m.nbody) if m.body_parentid[b] == 0 and m.body_jntnum[b] > 0]
    if not children:
        raise ValueError("expected a jointed child of the world body (the robot's root)")
    return children[0] if len(children) == 1 else 0


def _ancestors(m: mujoco.MjModel, b: int) -> list[int]:
    out = []
    while b != 0:
        b = int(m.body_parentid[b])
        out.append(b)
    return out


def _actuated_joints(m: mujoco.MjModel) -> dict[int, list[int]]:
    """joint id -> actuator ids driving it (joint transmissions only)."""
    out: dict[int, list[int]] = collections.defaultdict(list)
    for u in range(m.nu):
        if int(m.actuator_trntype[u]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError(
                f"actuator {u} does not drive a joint; only joint actuators are supported"
            )
        out[int(m.actuator_trnid[u, 0])].append(u)
    return dict(out)


def _limb_of(m: mujoco.MjModel, root: int, j: int) -> int:
    """The child body of the root whose subtree holds joint j."""
    b = int(m.jnt_bodyid[j])
    while int(m.body_parentid[b]) != root:
        b = int(m.body_parentid[b])
        if b == 0:
            raise ValueError(f"joint {joint_name(m, j)} is not below the root body")
    return b


def preset_partition(m: mujoco.MjModel, preset: str, env_name: str = "") -> list[list[str]]:
    """Partition named ``"{agents}x{joints}"`` derived from the kinematic tree.

    - ``Kx1``: one agent per actuated joint (tree order).
    - ``Lxk`` with L = number of limbs: one agent per limb (subtree of a root child).
    - ``2xk`` when the robot has more than two limbs: the limbs grouped by the side of the
      body they lie on (sign of their lateral offset from the root, y), e.g. Ant's 2x4.
    - ``2xkd`` likewise by the sign of their forward offset (x): MaMuJoCo's name for Ant's
      "diagonal" pairs (legs 1 and 4 against 2 and 3).
    - ``K|L`` when the tree of actuated joints branches at more than one body: the upper body
      (K joints) against the legs (L): the joints in the subtrees of the children of the deepest
      branching body (Humanoid's pelvis: hips and knees) against all others (abdomen, arms),
      MaMuJoCo's Humanoid ``9|8``.
    """
    actuated = sorted(_actuated_joints(m))
    root = _root_body(m)
    limbs: dict[int, list[int]] = collections.defaultdict(list)
    for j in actuated:
        limbs[_limb_of(m, root, j)].append(j)
    names = {j: joint_name(m, j) for j in actuated}

    candidates: dict[str, list[list[int]]] = {f"{len(actuated)}x1": [[j] for j in actuated]}
    sizes = {len(v) for v in limbs.values()}
    if len(limbs) > 1 and len(sizes) == 1:
        candidates[f"{len(limbs)}x{sizes.pop()}"] = [limbs[b] for b in sorted(limbs)]
    if len(limbs) > 2 and len(limbs) % 2 == 0:
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for axis, suffix in ((1, ""), (0, "d")):
            sides: dict[bool, list[int]] = collections.defaultdict(list)
            for b in sorted(limbs):
                first = min(limbs[b])
                offset = d.xpos[m.jnt_bodyid[first]] - d.xpos[root]
                sides[bool(offset[axis] > 0)].extend(limbs[b])
            if len(sides) == 2 and len(sides[True]) == len(sides[False]):
                candidates[f"2x{len(sides[True])}{suffix}"] = [
                    sorted(sides[True]),
                    sorted(sides[False]),
                ]
    split = _legs_split(m, actuated)
    if split is not None:
        upper, lower = split
        candidates[f"{len(upper)}|{len(lower)}"] = [upper, lower]
    if preset not in candidates:
        where = f" for {env_name}" if env_name else ""
        raise ValueError(
            f"unknown partition {preset!r}{where}; allowed: {', '.join(candidates)} "
            "or a list of lists of joint names"
        )
    return [[names[j] for j in group] for group in candidates[preset]]


def _legs_split(m: mujoco.MjModel, actuated: Sequence[int]) -> tuple[list, list] | None:
    """(upper, lower) actuated joints split below the deepest body at which their tree
    branches (two or more children whose subtrees hold actuated joints), or None where the
    tree branches at fewer than two bodies."""
    holders: dict[int, set[int]] = collections.defaultdict(set)  # body -> children holding
    for j in actuated:
        b = int(m.jnt_bodyid[j])
        while b != 0:
            parent = int(m.body_parentid[b])
            holders[parent].add(b)
            b = parent
    branches = [b for b, kids in holders.items() if len(kids) >= 2]
    if len(branches) < 2:
        return None
    hip = max(branches, key=lambda b: (len(_ancestors(m, b)), -b))

    def below_hip(j: int) -> bool:
        return hip in _ancestors(m, int(m.jnt_bodyid[j]))

    lower = [j for j in actuated if below_hip(j)]
    upper = [j for j in actuated if not below_hip(j)]
    return upper, lower


def _joint_tree_distances(m: mujoco.MjModel, actuated: Sequence[int]) -> dict[int, dict[int, int]]:
    """Hop distances between actuated joints in the joint tree (root node = -1)."""
    by_body: dict[int, list[int]] = collections.defaultdict(list)
    for j in actuated:
        by_body[int(m.jnt_bodyid[j])].append(j)
    adj: dict[int, set[int]] = collections.defaultdict(set)
    for j in actuated:
        b = int(m.jnt_bodyid[j])
        same = [k for k in by_body[b] if k < j]
        parent = same[-1] if same else -1
        if not same:
            for a in _ancestors(m, b):
                if by_body.get(a):
                    parent = by_body[a][-1]
                    break
        adj[j].add(parent)
        adj[parent].add(j)
    dist: dict[int, dict[int, int]] = {}
    for j in actuated:
        seen = {j: 0}
        queue = collections.deque([j])
        while queue:
            k = queue.popleft()
            for nb in adj[k]:
                if nb not in seen:
                    seen[nb] = seen[k] + 1
                    queue.append(nb)
        dist[j] = seen
    return dist


def _check_partition(m: mujoco.MjModel, partition, by_name: dict[str, int]) -> None:
    """Every actuated joint in exactly one agent, and nothing else."""
    all_names = {joint_name(m, j): j for j in range(m.njnt)}
    if not isinstance(partition, (list, tuple)) or not all(
        isinstance(g, (list, tuple)) and g and all(isinstance(n, str) for n in g) for g in partition
    ):
        raise ValueError("a partition is a non-empty list of non-empty lists of joint names")
    seen: dict[str, int] = {}
    for i, group in enumerate(partition):
        for name in group:
            if name not in by_name:
                kind = "is not actuated" if name in all_names else "is not a joint of this robot"
                raise ValueError(
                    f"joint {name!r} in agent {i} {kind}; actuated joints: {', '.join(by_name)}"
                )
            if name in seen:
                raise ValueError(f"joint {name!r} is in agents {seen[name]} and {i}: repeated")
            seen[name] = i
    missing = [n for n in by_name if n not in seen]
    if missing:
        raise ValueError(
            f"partition misses actuated joints {missing}; every actuator needs an agent"
        )


class _Root(NamedTuple):
    horizontal: set[int]  # qpos addresses of the root's horizontal position
    x_qpos: int
    z_qpos: int
    z_offset: float
    angle_qpos: int
    state_index: np.ndarray  # (S,) the global state's source indices
    root_state_index: np.ndarray  # the root's state (height, orientation, velocities)


def _height_offset(m: mujoco.MjModel, root: int, z_qpos: int) -> float:
    """The root body's height above the world origin minus qpos[z_qpos], at qpos0: 0 for a
    free joint (its qpos is the position), the body's own offset for a slide joint without a
    `ref` (Brax's planar robots: their torso starts at z = 1.25 with qpos 0)."""
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return float(d.xpos[root][2] - m.qpos0[z_qpos])


def _root(m: mujoco.MjModel, task_obs: int = 0) -> _Root:
    """The root's joints: the global state is qpos minus the root's horizontal position, then
    qvel, then `task_obs` task entries (the source's last); the root's own state is what
    `root_obs` adds to every agent's observation: the root joints' state (on a fixed base, the
    state of the joints no actuator drives), then the task entries."""
    root = _root_body(m)
    root_joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == root]
    if root == 0:
        driven = set(_actuated_joints(m))
        state_joints = [j for j in range(m.njnt) if j not in driven]
    else:
        state_joints = root_joints
    nq, nv = m.nq, m.nv
    horizontal: set[int] = set()
    x_qpos, z_qpos = -1, -1
    for j in root_joints:
        adr = int(m.jnt_qposadr[j])
        if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE):
            horizontal |= {adr, adr + 1}
            x_qpos, z_qpos = adr, adr + 2
        elif int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
            axis = np.asarray(m.jnt_axis[j])
            if abs(axis[2]) < 1e-6:
                horizontal.add(adr)
                if abs(axis[0]) > 0.5:
                    x_qpos = adr
            elif abs(axis[2]) > 1 - 1e-6:
                z_qpos = adr
    hinges = [j for j in root_joints if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)]
    angle_qpos = int(m.jnt_qposadr[hinges[0]]) if len(hinges) == 1 else -1
    z_offset = _height_offset(m, root, z_qpos) if z_qpos >= 0 else 0.0
    tail = nq + nv + 6 * m.nbody  # the task entries follow cfrc_ext in the source
    task = [tail + k for k in range(task_obs)]
    state_index = np.array(
        [q for q in range(nq) if q not in horizontal] + [nq + v for v in range(nv)] + task
    )
    root_q, root_v = [], []
    for j in state_joints:
        adr, dadr = int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])
        width_q = {0: 7, 1: 4}.get(int(m.jnt_type[j]), 1)
        width_v = {0: 6, 1: 3}.get(int(m.jnt_type[j]), 1)
        root_q += [q for q in range(adr, adr + width_q) if q not in horizontal]
        root_v += [nq + v for v in range(dadr, dadr + width_v)]
    return _Root(
        horizontal,
        x_qpos,
        z_qpos,
        z_offset,
        angle_qpos,
        state_index,
        np.array(root_q + root_v + task, dtype=np.int64),
    )


def _agent_rows(
    m, partition, by_name, act_of, root_state_index, obs_depth, root_obs, contact_forces, body
):
    """Per agent: its observation's source indices, its actuators, its observed neighbours
    (`body`: the source offsets where the agents observe their bodies' quantities, or None)."""
    qvel0, cfrc0 = m.nq, m.nq + m.nv
    dist = _joint_tree_distances(m, sorted(act_of))
    rows, act_rows, neighbours = [], [], []
    for group in partition:
        joints = [by_name[n] for n in group]
        own = set(joints)
        near = sorted(
            {
                k
                for j in joints
                for k, d in dist[j].items()
                if k >= 0 and k not in own and d <= obs_depth
            }
        )
        idx = [int(m.jnt_qposadr[j]) for j in joints] + [
            qvel0 + int(m.jnt_dofadr[j]) for j in joints
        ]
        idx += [int(m.jnt_qposadr[k]) for k in near]
        if root_obs:
            idx += root_state_index.tolist()
        bodies = sorted({int(m.jnt_bodyid[j]) for j in joints})
        if body is not None:  # the body terms (their cfrc_ext among them), own dofs' forces
            idx += _body_rows(bodies, body)
            idx += [body["qfrc_actuator"] + int(m.jnt_dofadr[j]) for j in joints]
        elif contact_forces:
            idx += [cfrc0 + 6 * b + c for b in bodies for c in range(6)]
        rows.append(idx)
        act_rows.append([u for j in joints for u in act_of[j]])
        neighbours.append(tuple(joint_name(m, k) for k in near))
    return rows, act_rows, neighbours


def _padded(rows: Sequence[Sequence[int]]) -> np.ndarray:
    """Rows of indices as one (len(rows), longest) int array, padded with -1."""
    out = np.full((len(rows), max(len(r) for r in rows)), -1, dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


def derive_layout(
    m: mujoco.MjModel,
    partition: Sequence[Sequence[str]],
    *,
    obs_depth: int = 1,
    root_obs: bool = True,
    contact_forces: bool = False,
    task_obs: int = 0,
    body_obs: bool = False,
) -> Layout:
    """Index tables for `partition` (joint names per agent) of model `m`.

    Local observation of an agent, in order: its own joints' qpos, their qvel, the qpos of
    actuated joints within `obs_depth` hops (not its own), the root's state (if `root_obs`),
    and the external contact forces ``cfrc_ext`` of its own joints' bodies (if
    `contact_forces`). The global state is the standard single-agent observation: qpos without
    the root's horizontal position, then qvel, then the `task_obs` entries a task appends to
    the source (Reacher's fingertip-to-target vector), which every agent sees with the root's
    state.

    `body_obs` (Gymnasium's Humanoid observation, MaMuJoCo's Humanoid categories): the global
    state goes on with cinert and cvel of every body, qfrc_actuator of every dof but the
    root's and cfrc_ext of every body (the world body left out), 348 entries on Humanoid; an
    agent observes, after the root's state, its own joints' bodies' cfrc_ext, cvel and
    cinert, then its own dofs' qfrc_actuator (in place of `contact_forces`' cfrc_ext).
    """
    if obs_depth < 0:
        raise ValueError(f"obs_depth must be >= 0, got {obs_depth}")
    act_of = _actuated_joints(m)
    by_name = {joint_name(m, j): j for j in act_of}
    _check_partition(m, partition, by_name)
    root = _root(m, task_obs)
    off = source_offsets(m, task_obs)
    state_index = root.state_index
    if body_obs:
        state_index = np.concatenate([state_index, np.array(_body_state(m, off), np.int64)])
    for j in act_of:
        if int(m.jnt_type[j]) not in (
            int(mujoco.mjtJoint.mjJNT_HINGE),
            int(mujoco.mjtJoint.mjJNT_SLIDE),
        ):
            raise ValueError(f"actuated joint {joint_name(m, j)} is not a hinge or slide joint")
    body = off if body_obs else None
    rows, act_rows, neighbours = _agent_rows(
        m, partition, by_name, act_of, root.root_state_index, obs_depth, root_obs,
        contact_forces, body,
    )  # fmt: skip
    obs_index, action_index = _padded(rows), _padded(act_rows)
    act_dim = action_index.shape[1]
    ctrl_source = np.zeros(m.nu, dtype=np.int64)
    for i in range(len(rows)):
        for s, u in enumerate(action_index[i]):
            if u >= 0:
                ctrl_source[u] = i * act_dim + s

    return Layout(
        agent_joints=tuple(tuple(g) for g in partition),
        agent_actuators=tuple(tuple(a) for a in act_rows),
        action_index=action_index,
        ctrl_source=ctrl_source,
        obs_index=obs_index,
        state_index=state_index,
        root_state_index=root.root_state_index,
        neighbours=tuple(neighbours),
        x_qpos=root.x_qpos,
        z_qpos=root.z_qpos,
        z_offset=root.z_offset,
        angle_qpos=root.angle_qpos,
        source_size=off["end"] if body_obs else off["cinert"],
        body_obs=bool(body_obs),
    )
