"""Experiment trackers of a run beside metrics.jsonl: TensorBoard event files (`--tensorboard`)
and Weights & Biases (`--wandb PROJECT`, the optional `wandb` extra). Each gets every chunk's
record: its numeric fields as scalars at x = env steps per seed, and the per-seed returns."""

from __future__ import annotations

import os
import uuid
from typing import Any

import numpy as np

__all__ = ["TensorBoard", "WandB", "check_wandb", "scalars"]


def scalars(rec: dict) -> dict[str, float]:
    """A metrics record's finite numeric fields (env steps and iteration left out, they are the
    x axis) and `episode_return_per_seed/i` for each seed that finished an episode."""
    out = {
        k: float(v)
        for k, v in rec.items()
        if k not in ("env_steps", "iteration")
        and isinstance(v, int | float)
        and not isinstance(v, bool)
        and np.isfinite(v)
    }
    for i, v in enumerate(rec.get("episode_return_per_seed") or []):
        if v is not None:
            out[f"episode_return_per_seed/{i}"] = float(v)
    return out


class TensorBoard:
    """tensorboardX event files in OUT/tensorboard; a resumed run purges the events it redoes."""

    def __init__(self, out: str, purge_step: int | None):
        from tensorboardX import SummaryWriter

        self._writer = SummaryWriter(os.path.join(out, "tensorboard"), purge_step=purge_step)

    def write(self, rec: dict) -> None:
        for k, v in scalars(rec).items():
            self._writer.add_scalar(k, v, rec["env_steps"])
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def check_wandb() -> None:
    """ImportError with what to install when the `wandb` extra is absent."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ImportError(
            "--wandb needs the wandb extra: pip install -e '.[wandb]' (or pip install wandb)"
        ) from None


class WandB:
    """A Weights & Biases run in project `project` with the run's config, its files under
    OUT/wandb; a resumed run continues the same W&B run (its id is kept in OUT/wandb_id).
    WANDB_MODE=offline writes it to disk only (`wandb sync` uploads it later)."""

    def __init__(self, out: str, project: str, config: dict[str, Any], resume: bool):
        import wandb

        id_path = os.path.join(out, "wandb_id")
        run_id = None
        if resume and os.path.exists(id_path):
            with open(id_path) as f:
                run_id = f.read().strip()
        self._run = wandb.init(
            project=project,
            dir=out,
            config=config,
            id=run_id or uuid.uuid4().hex[:8],
            resume="allow",
            name=os.path.basename(os.path.abspath(out)),
        )
        with open(id_path, "w") as f:
            f.write(self._run.id)

    def write(self, rec: dict) -> None:
        self._run.log({"env_steps": rec["env_steps"], **scalars(rec)})

    def close(self) -> None:
        self._run.finish()
