"""Orbax checkpoints of the (seed-batched) TrainState; saves are atomic, so a process killed
while writing leaves the previous checkpoint loadable."""

from __future__ import annotations

import logging
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["Checkpointer"]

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

    @staticmethod
    def _to_saved(state: Any) -> dict[str, Any]:
        # Orbax refuses zero-size arrays (MJX data has some): store the others by leaf index.
        leaves = jax.tree.leaves(state)
        return {f"{i:05d}": x for i, x in enumerate(leaves) if x.size > 0}

    def save(self, step: int, state: Any) -> None:
        self._mngr.save(step, args=ocp.args.StandardSave(self._to_saved(state)), force=True)
        self._mngr.wait_until_finished()

    def restore(self, step: int, like: Any) -> Any:
        """Restores checkpoint `step` into the structure, shapes and dtypes of `like`: a state
        or its abstract shapes (`jax.eval_shape`, so nothing needs compiling to resume).
        Raises ValueError when the checkpoint does not fit `like`."""
        leaves, treedef = jax.tree.flatten(like)
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = {
            k: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device)
            for k, x in self._to_saved(like).items()
        }
        self._check_fits(step, abstract)
        saved = self._mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        # Restored arrays come back committed to a device; hand them over as plain
        # (uncommitted) arrays like the fresh state's, so the chunk lowers to the same program
        # and a resumed run reuses the compilation cache.
        # Zero-size leaves are not saved; an empty array of the right shape is the same.
        out = [
            jnp.asarray(np.asarray(saved[f"{i:05d}"]) if x.size else np.zeros(x.shape, x.dtype))
            for i, x in enumerate(leaves)
        ]
        return jax.tree.unflatten(treedef, out)

    def _check_fits(self, step: int, abstract: dict[str, Any]) -> None:
        """ValueError unless checkpoint `step` holds exactly these leaves (checked on the
        metadata, before orbax reads anything: a failed orbax read leaves noisy threads)."""
        meta = self._mngr.item_metadata(step)
        stored = dict(meta.items()) if hasattr(meta, "items") else {}
        if set(stored) != set(abstract):
            raise ValueError(
                f"checkpoint {step} has {len(stored)} arrays, the state has {len(abstract)} "
                "(saved by another version of the trainer, or another configuration)"
            )
        for k, x in abstract.items():
            m = stored[k]
            canon = jax.dtypes.canonicalize_dtype  # int64 is stored as int32 without x64
            if tuple(m.shape) != tuple(x.shape) or canon(m.dtype) != canon(x.dtype):
                raise ValueError(
                    f"checkpoint {step} leaf {int(k)} is {np.dtype(m.dtype)}{list(m.shape)}, "
                    f"expected {np.dtype(x.dtype)}{list(x.shape)}"
                )

    def close(self) -> None:
        self._mngr.close()
