"""The physics a robot steps on: MJX's JAX implementation (`"jax"`, the default, any device) or
MJX-Warp (`"warp"`: MuJoCo Warp's kernels called through XLA's FFI, on an NVIDIA GPU or the
CPU; needs warp-lang, `pip install "mujoco-mjx[warp]"`).

`make(impl, mj_model, ...)` gives a `Physics`: `make_data()` (one world's data at qpos0),
`step(data)` (the control step's physics steps), `kinematics(data)`, `external_forces(data)`
(cfrc_ext after a step), `body_quantities(data)` (cinert, cvel, qfrc_actuator after a step),
`body_frames(qpos, qvel)` (xipos, cinert and cvel of a state no step has seen, a reset's) and
`overflowed(data)` (whether the step ran out of contact slots). Each is a pure, jit- and
vmap-able function of one world's data, and the env reads the same quantities from either
implementation (qpos, qvel, xpos, xipos, cfrc_ext, cinert, cvel, qfrc_actuator), so the env
itself never asks which one it runs on.

MJX-Warp keeps the contacts of all the worlds it steps at once in one list (`naconmax`
contacts, shared by a vmapped batch rather than batched with it): a list sized for one world
overflows as soon as several step together (their contacts are dropped and the bodies sink
through the floor). `WarpPhysics.step` therefore has a vmap rule of its own: under any number
of nested vmaps it flattens the batch into W worlds, steps them on a scratch list of
W · nconmax contacts, and returns the data with its own one-world list, so a state's shapes
never depend on how it is batched. The list is scratch: collision detection rewrites it from
qpos at every physics step, and nothing reads it after the step.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco-mjx 3.17 prints "Failed to import warp: ..." to stdout at import whenever its optional
# Warp backend is absent (always on CPU without warp-lang): noise on every command, and it
# corrupts stdout that users parse. Keep anything else it prints.
with contextlib.redirect_stdout(io.StringIO()) as _mjx_stdout:
    import mujoco.mjx.warp as _mjx_warp
    from mujoco import mjx
for _line in _mjx_stdout.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line)

__all__ = [
    "AUTO_WARP", "CHOICES", "IMPLS", "INSTALL", "Physics", "WarpPhysics", "auto_impl", "make",
    "missing", "world_sizes",
]  # fmt: skip

IMPLS = ("jax", "warp")
CHOICES = (*IMPLS, "auto")  # a config's physics_impl: an implementation, or auto_impl's choice
# The robots on which MJX-Warp is measured faster than MJX-JAX on a GPU and learning no worse
# (benchmarks/README.md, "MJX-JAX against MJX-Warp"): "auto" runs them on warp where it can.
AUTO_WARP = ("halfcheetah", "ant")
INSTALL = {"warp": 'pip install "mujoco-mjx[warp]" (or this package\'s pip install -e ".[warp]")'}


def warp_importable() -> bool:
    """Whether warp-lang and MJX's copy of MuJoCo Warp imported (MJX tries at its import)."""
    return bool(_mjx_warp.WARP_INSTALLED) and _mjx_warp.mujoco_warp is not None


def auto_impl(robot: str, backend: str, device_count: int) -> str:
    """What physics_impl "auto" runs `robot` (a canonical name) on where JAX's default backend
    is `backend` with `device_count` devices visible: "warp" for a robot of AUTO_WARP on a single
    GPU where warp-lang imports (Warp runs on one device, `run.parallel.plan`), else "jax"."""
    fast = backend == "gpu" and device_count == 1 and warp_importable()
    return "warp" if fast and robot in AUTO_WARP else "jax"


def missing(impl: str) -> str | None:
    """Why physics `impl` cannot run in this process, as one sentence naming the fix; None
    where it can (an unknown name is the caller's to refuse)."""
    if impl == "warp" and not warp_importable():
        return f"warp needs warp-lang, which cannot be imported here: {INSTALL['warp']}"
    return None


def world_sizes(mj_model: mujoco.MjModel) -> tuple[int, int]:
    """(contacts, constraint rows) one world of the model can have at most: the sizes of
    MJX-JAX's own data of it, which holds a slot for every contact of every geom pair that may
    collide (each pair's collision function's most) and a row for every contact's, joint
    limit's, friction loss's and equality's constraint. MJX-Warp's per-world defaults."""
    d = mjx.make_data(mj_model, impl="jax")
    return int(d._impl.contact.dist.shape[0]), int(d._impl.efc_J.shape[0])


class Physics:
    """One robot's physics on MJX's JAX implementation: `n_frames` physics steps a step.

    Attributes: impl ("jax"), mj_model, model (the `mjx.Model`), n_frames."""

    impl = "jax"

    def __init__(self, mj_model: mujoco.MjModel, n_frames: int, external_forces: bool = False):
        del external_forces  # computed on request (`external_forces`)
        self.mj_model = mj_model
        self.n_frames = int(n_frames)
        self.model = mjx.put_model(mj_model)
        self._smooth = self.model  # the JAX model `body_frames` runs on

    def make_data(self) -> mjx.Data:
        """One world's data at qpos0, at rest, nothing derived yet (`mjx.make_data`)."""
        return mjx.make_data(self.model)

    def step(self, data: mjx.Data) -> mjx.Data:
        """`n_frames` physics steps (`mjx.step`) of one world's data."""
        return self._frames(data)

    def _frames(self, data: mjx.Data) -> mjx.Data:
        def physics(d, _):
            return mjx.step(self.model, d), None

        return jax.lax.scan(physics, data, None, length=self.n_frames)[0]

    def kinematics(self, data: mjx.Data) -> mjx.Data:
        """data with the bodies' frames (xpos, xipos, ...) of its qpos (`mjx.kinematics`)."""
        return mjx.kinematics(self.model, data)

    def body_quantities(self, data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(cinert (nbody, 10), cvel (nbody, 6), qfrc_actuator (nv,)) as a step leaves them:
        of the last physics step's forward pass, as MuJoCo C's mj_step leaves them in mjData
        (what Gymnasium's Humanoid observes). Both implementations keep cinert in the
        backend's part of Data."""
        return data._impl.cinert, data.cvel, data.qfrc_actuator

    def body_frames(self, qpos: jax.Array, qvel: jax.Array) -> tuple[jax.Array, ...]:
        """(xipos (nbody, 3), cinert (nbody, 10), cvel (nbody, 6)) of qpos (nq,) and qvel
        (nv,): MuJoCo's kinematics, com_pos and com_vel (what mj_forward computes of them), on
        MJX's JAX functions whichever implementation steps (they are the same formulas)."""
        d = mjx.make_data(self._smooth, impl="jax").replace(qpos=qpos, qvel=qvel)
        d = mjx.com_vel(self._smooth, mjx.com_pos(self._smooth, mjx.kinematics(self._smooth, d)))
        return d.xipos, d._impl.cinert, d.cvel

    def overflowed(self, data: mjx.Data) -> jax.Array:
        """Whether the last step of data's world ran out of contact or constraint slots: never
        on JAX, whose data holds a slot for every contact the model can have () bool."""
        return jnp.zeros(jnp.shape(data.time), bool)

    def external_forces(self, data: mjx.Data) -> jax.Array:
        """cfrc_ext (nbody, 6) of data after a step, unclipped (`mjx.rne_postconstraint`, as
        Gymnasium's do_simulation calls mj_rnePostConstraint after its physics steps)."""
        data = mjx.rne_postconstraint(self.model, data)
        # MJX 3.17 keeps cfrc_ext in the backend's part of Data (reading `data.cfrc_ext` is
        # deprecated there); older MJX has it on Data itself.
        impl = getattr(data, "_impl", None)
        return impl.cfrc_ext if hasattr(impl, "cfrc_ext") else data.cfrc_ext


def _is_shared(path: tuple) -> bool:
    """Whether a leaf of MJX-Warp data (by its tree path) is shared by the worlds stepped
    together (the contact list and its counters) rather than one per world."""
    names = [getattr(k, "name", None) for k in path]
    return len(names) > 1 and names[0] == "_impl" and names[1] in _mjx_warp.types.DATA_NON_VMAP


def _with_shared(data: mjx.Data, shared: dict[str, Any]) -> mjx.Data:
    """data with the shared fields (`_is_shared`, and their sizes) of `shared`."""
    return data.replace(_impl=data._impl.replace(**shared))


def _shared_of(data: mjx.Data) -> dict[str, Any]:
    return {k: getattr(data._impl, k) for k in _mjx_warp.types.DATA_NON_VMAP}


def _quiet_warp() -> None:
    """Warp's banner and its line per loaded kernel module go to stdout at INFO level: keep
    them out of the commands' output (warnings, e.g. a contact overflow, still print)."""
    import warp

    warp.config.quiet = True
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)


def _solver_limits() -> int:
    """MuJoCo Warp's overflow bits of a solver that stopped at its iteration budget: the robots'
    budgets are small on purpose (2-8 Newton iterations, 4 line-search steps), not an overflow."""
    kinds = _mjx_warp.mjwp_types.OverflowType
    return int(kinds.ITERATIONS | kinds.LS_ITERATIONS)


def _warp_model(mj_model: mujoco.MjModel, external_forces: bool) -> mjx.Model:
    """The MJX-Warp model: cfrc_ext computed in each forward pass where the env reads it, and
    no warning printed (every step) when the solver stops at its iteration budget."""
    model = mjx.put_model(mj_model, impl="warp")
    opt_impl = model.opt._impl.replace(
        run_rne_postconstraint=bool(external_forces),
        warn_overflow=int(model.opt._impl.warn_overflow) & ~_solver_limits(),
    )
    return model.replace(opt=model.opt.replace(_impl=opt_impl))


class WarpPhysics(Physics):
    """One robot's physics on MJX-Warp. Every world holds up to `nconmax` contacts and `njmax`
    constraint rows (default: `world_sizes`, the model's own most); the external forces are
    computed in each step's forward pass where asked for (MuJoCo Warp's
    `run_rne_postconstraint`, what `mjx.rne_postconstraint` computes after a step for JAX)."""

    impl = "warp"

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        n_frames: int,
        external_forces: bool = False,
        nconmax: int | None = None,
        njmax: int | None = None,
    ):
        reason = missing("warp")
        if reason is not None:
            raise RuntimeError(reason)
        _quiet_warp()
        self.mj_model = mj_model
        self.n_frames = int(n_frames)
        ncon, nefc = world_sizes(mj_model)
        self.nconmax = ncon if nconmax is None else int(nconmax)
        self.njmax = nefc if njmax is None else int(njmax)
        self.has_external_forces = bool(external_forces)
        self.model = _warp_model(mj_model, external_forces)
        self._smooth = mjx.put_model(mj_model, impl="jax")
        self._one: dict[str, Any] | None = None  # one world's shared fields
        self._step = jax.custom_batching.custom_vmap(self._worlds_step)
        self._step.def_vmap(self._batched_step)

    def _make(self, worlds: int) -> mjx.Data:
        return mjx.make_data(
            self.mj_model, impl="warp", naconmax=self.nconmax * worlds, njmax=self.njmax
        )

    def make_data(self) -> mjx.Data:
        return self._make(1)

    def _shared_fields(self, worlds: int) -> dict[str, Any]:
        """The shared fields of `worlds` worlds stepped together: one world's contact list
        (host constants, made once, eagerly even while tracing) repeated `worlds` times, what
        `mjx.make_data` gives for `worlds` · nconmax contacts (its slots start uniform)."""
        if self._one is None:
            with jax.ensure_compile_time_eval():
                one = _shared_of(self.make_data())
            self._one = {k: np.asarray(v) if isinstance(v, jax.Array) else v
                         for k, v in one.items()}  # fmt: skip
        if worlds == 1:
            return self._one
        n = self.nconmax * worlds
        tiled = {
            k: jnp.tile(v, (worlds,) + (1,) * (v.ndim - 1))
            for k, v in self._one.items()
            if k.startswith("contact__") and v.shape[0] == self.nconmax > 0
        }
        return {**self._one, **tiled, "naconmax": n, "naccdmax": n}

    def step(self, data: mjx.Data) -> mjx.Data:
        return self._step(data)

    def _worlds_step(self, data: mjx.Data) -> mjx.Data:
        """`n_frames` physics steps of the worlds of data (one, or W along a leading axis of
        every per-world field) on a contact list for all of them; the data's own list back."""
        worlds = 1 if data.qpos.ndim == 1 else data.qpos.shape[0]
        out = self._frames(_with_shared(data, self._shared_fields(worlds)))
        return _with_shared(out, _shared_of(data))

    def _batched_step(self, axis_size: int, in_batched: Any, data: mjx.Data):
        """The vmap rule: each per-world field batched (broadcast where it is not), the batch
        and the worlds of any inner vmap flattened into one leading axis, stepped by
        `self._step` (which an outer vmap batches in turn), and split back."""
        (batched,) = in_batched
        inner = data.qpos.ndim - int(batched.qpos) == 2  # an inner vmap's worlds, explicit

        def flat(path, x, b):
            if _is_shared(path):
                return x
            x = x if b else jnp.broadcast_to(x, (axis_size, *x.shape))
            return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:]) if inner else x

        def split(path, y, x, b):
            if _is_shared(path):
                return y
            return y.reshape(axis_size, *(x.shape[1:] if b else x.shape))

        out = self._step(jax.tree_util.tree_map_with_path(flat, data, batched))
        out = jax.tree_util.tree_map_with_path(split, out, data, batched)
        out_batched = jax.tree_util.tree_map_with_path(lambda p, _: not _is_shared(p), out)
        return out, out_batched

    def kinematics(self, data: mjx.Data) -> mjx.Data:
        one = _with_shared(data, self._shared_fields(1))  # MJX-Warp checks the list's size
        return _with_shared(mjx.kinematics(self.model, one), _shared_of(data))

    def overflowed(self, data: mjx.Data) -> jax.Array:
        """Whether the last step of data's world ran out of contact or constraint slots
        (MuJoCo Warp's overflow bits, the solver's budget aside) () bool."""
        return (data._impl.overflow & ~_solver_limits()) != 0

    def external_forces(self, data: mjx.Data) -> jax.Array:
        if not self.has_external_forces:
            raise ValueError("this physics was made without external_forces")
        return data._impl.cfrc_ext


def make(
    impl: str,
    mj_model: mujoco.MjModel,
    n_frames: int,
    *,
    external_forces: bool = False,
    nconmax: int | None = None,
    njmax: int | None = None,
) -> Physics:
    """The physics of `mj_model` on `impl` ("jax" or "warp"); `external_forces`: the env reads
    cfrc_ext; nconmax, njmax: warp's contacts and constraint rows per world (None: the model's
    most, `world_sizes`; ignored by jax). ValueError for an unknown impl, RuntimeError (naming
    the fix) for one that cannot be imported here."""
    if impl not in IMPLS:
        raise ValueError(f"unknown physics_impl {impl!r}; allowed: {', '.join(IMPLS)}")
    if impl == "jax":
        return Physics(mj_model, n_frames, external_forces)
    return WarpPhysics(mj_model, n_frames, external_forces, nconmax=nconmax, njmax=njmax)
