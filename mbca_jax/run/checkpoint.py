"""Orbax checkpoints of the (seed-batched) TrainState, each leaf named by its path in the
state (readable without this code, restorable by a later version that adds fields); saves are
atomic, so a process killed while writing leaves the previous checkpoint loadable."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["Checkpointer", "leaf_name"]

# `save` waits for each checkpoint to be written (so a finished chunk is on disk); orbax adds
# that wait to the next save's "waiting for the previous save" and logs a warning advising to
# checkpoint less often once it passes 1 s (a slow disk or CPU). That wait is ours, not a
# backlog: the warning is dropped, orbax's other messages pass.
_OWN_WAIT = "Waiting for previous save to complete"


class _DropOwnWait(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_OWN_WAIT)


def _drop_own_wait_warning() -> None:
    log = logging.getLogger("absl")
    if not any(isinstance(f, _DropOwnWait) for f in log.filters):
        log.addFilter(_DropOwnWait())


def leaf_name(path: tuple) -> str:
    """A leaf's name in a checkpoint: its path in the state, e.g. "actor.w.0" or
    "env.data.qpos" (attribute, key and index names joined by dots)."""
    parts = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def _named_leaves(state: Any) -> tuple[list[str], list[Any], Any]:
    """The state's leaf names (`leaf_name`), leaves and tree structure, from one flatten."""
    pairs, treedef = jax.tree_util.tree_flatten_with_path(state)
    return [leaf_name(p) for p, _ in pairs], [x for _, x in pairs], treedef


def _by_path(state: Any) -> dict[str, Any]:
    """The state's leaves by name; orbax refuses zero-size arrays (MJX data has some), so
    those are left out and restored as empty arrays."""
    names, leaves, _ = _named_leaves(state)
    return {n: x for n, x in zip(names, leaves, strict=True) if x.size > 0}


class Checkpointer:
    """Checkpoints under `directory`, indexed by chunk number (the newest `keep` are kept)."""

    def __init__(self, directory: str, keep: int = 2):
        _drop_own_wait_warning()
        self.directory = os.path.abspath(directory)
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
            item_handlers=ocp.StandardCheckpointHandler(),  # so metadata reads need no save
        )

    def latest(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, step: int, state: Any) -> None:
        self._mngr.save(step, args=ocp.args.StandardSave(_by_path(state)), force=True)
        self._mngr.wait_until_finished()

    def restore(self, step: int, like: Any, fresh: Callable[[], Any] | None = None) -> Any:
        """Restores checkpoint `step` into the structure, shapes and dtypes of `like`: a state
        or its abstract shapes (`jax.eval_shape`, so nothing needs compiling to resume).

        Leaves are matched by their path in the state (`leaf_name`), so a later version
        whose state adds a field restores an older checkpoint: the leaves it lacks come from
        `fresh()` (the state a new run starts from; needed only then). A checkpoint keyed by
        leaf index (the trainer's earlier format) is read by index. Raises ValueError when the
        checkpoint does not fit `like` (a leaf it holds that the state has not, another shape
        or dtype, or leaves missing and no `fresh`)."""
        names, leaves, treedef = _named_leaves(like)
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        stored = self._stored(step)
        if stored and all(k.isdigit() for k in stored):  # keyed by leaf index
            names = [f"{i:05d}" for i in range(len(leaves))]
        wanted = {n: x for n, x in zip(names, leaves, strict=True) if x.size > 0}
        missing = sorted(set(wanted) - set(stored))
        self._check_fits(step, stored, wanted, missing, fresh is not None)
        abstract = {
            n: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device)
            for n, x in wanted.items()
            if n in stored
        }
        saved = self._mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        new = dict(zip(names, jax.tree.leaves(fresh()), strict=True)) if missing else {}
        # Restored arrays come back committed to a device; hand them over as plain
        # (uncommitted) arrays like the fresh state's, so the chunk lowers to the same program
        # and a resumed run reuses the compilation cache.
        # Zero-size leaves are not saved; an empty array of the right shape is the same.
        out = [
            jnp.asarray(
                np.asarray(saved[n]) if n in saved
                else np.asarray(new[n]) if n in new
                else np.zeros(x.shape, x.dtype)
            )
            for n, x in zip(names, leaves, strict=True)
        ]  # fmt: skip
        return jax.tree.unflatten(treedef, out)

    def _stored(self, step: int) -> dict[str, Any]:
        meta = self._mngr.item_metadata(step)
        return dict(meta.items()) if hasattr(meta, "items") else {}

    @staticmethod
    def _check_fits(step: int, stored: dict, wanted: dict, missing: list, can_fill: bool) -> None:
        """ValueError unless checkpoint `step`'s leaves are the state's, or some of them with
        the rest to come from a fresh state (checked on the metadata, before orbax reads
        anything: a failed orbax read leaves noisy threads)."""
        extra = sorted(set(stored) - set(wanted))
        if extra or (missing and not can_fill):
            raise ValueError(
                f"checkpoint {step} has {len(stored)} arrays, the state has {len(wanted)}"
                + (f"; the state has no {extra[:3]}" if extra else "")
                + (f"; the checkpoint has no {missing[:3]}" if missing else "")
                + " (saved by another version of the trainer, or another configuration)"
            )
        for k, x in wanted.items():
            if k not in stored:
                continue
            m = stored[k]
            canon = jax.dtypes.canonicalize_dtype  # int64 is stored as int32 without x64
            if tuple(m.shape) != tuple(x.shape) or canon(m.dtype) != canon(x.dtype):
                raise ValueError(
                    f"checkpoint {step} leaf {k} is {np.dtype(m.dtype)}{list(m.shape)}, "
                    f"expected {np.dtype(x.dtype)}{list(x.shape)}"
                )

    def close(self) -> None:
        self._mngr.close()
