"""Orbax checkpoints of the (seed-batched) TrainState; saves are atomic, so a process killed
while writing leaves the previous checkpoint loadable."""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["Checkpointer"]


class Checkpointer:
    """Checkpoints under `directory`, indexed by chunk number (the newest `keep` are kept)."""

    def __init__(self, directory: str, keep: int = 2):
        self.directory = os.path.abspath(directory)
        self._mngr = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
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
        """Restores checkpoint `step` into the structure, shapes and dtypes of `like`."""
        leaves, treedef = jax.tree.flatten(like)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, self._to_saved(like))
        saved = self._mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        # Restored arrays come back committed to a device; hand them over as plain
        # (uncommitted) arrays like the fresh state's, so the chunk lowers to the same program
        # and a resumed run reuses the compilation cache.
        out = []
        for i, x in enumerate(leaves):
            y = np.asarray(saved.get(f"{i:05d}", x))
            if y.shape != x.shape or y.dtype != x.dtype:
                raise ValueError(
                    f"checkpoint {step} leaf {i} is {y.dtype}{list(y.shape)}, "
                    f"expected {x.dtype}{list(x.shape)}"
                )
            out.append(jnp.asarray(y))
        return jax.tree.unflatten(treedef, out)

    def close(self) -> None:
        self._mngr.close()
