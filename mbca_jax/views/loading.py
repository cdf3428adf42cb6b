"""Shared loading helpers of the views (plot, render, credit_view): a run directory's files,
method labels, a deterministic one-env rollout of the trained actors and the restored
TrainState.

    from mbca_jax.views import loading as runs
    cfg = runs.read_config("runs/x")                 # config.json as a dict
    recs = runs.read_metrics("runs/x")               # metrics.jsonl as a list of dicts
    runs.run_label(cfg)                              # "MB-Shapley (m1)", "MAPPO", "Q-Shapley"
    roll = runs.rollout(tcfg, env, actor, obs_stats, steps=100, key=jax.random.PRNGKey(0))

Importing this module is light (no JAX); the functions that need JAX import it. Problems a
user can fix (a missing file, an unwritable output) raise `ViewError` with one
line; the command lines turn it into exit status 2.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from mbca_jax.envs.build import agent_labels  # re-exported: the views' labels
from mbca_jax.errors import OneLineParser  # re-exported: the views' parsers

__all__ = [
    "ViewError",
    "OneLineParser",
    "read_config",
    "read_metrics",
    "run_label",
    "check_out",
    "save_figure",
    "rollout",
    "seed_slice",
    "restore_train_state",
    "action_labels",
    "agent_labels",
]


class ViewError(RuntimeError):
    """A problem with the user's input (one line; exit status 2 from the CLIs)."""


# -- files ------------------------------------------------------------------------------------
def _need_file(run_dir: str, name: str) -> str:
    path = os.path.join(run_dir, name)
    if not os.path.isfile(path):
        what = "no such directory" if not os.path.isdir(run_dir) else f"no {name}"
        raise ViewError(f"{run_dir}: {what} (expected a run directory of python -m mbca_jax.train)")
    return path


def read_config(run_dir: str) -> dict[str, Any]:
    """RUN_DIR/config.json as a dict."""
    with open(_need_file(run_dir, "config.json")) as f:
        return json.load(f)


def read_metrics(run_dir: str) -> list[dict[str, Any]]:
    """RUN_DIR/metrics.jsonl: one dict per chunk (at least one)."""
    path = _need_file(run_dir, "metrics.jsonl")
    with open(path) as f:
        try:
            recs = [json.loads(line) for line in f if line.strip()]
        except json.JSONDecodeError as e:
            raise ViewError(f"{path}: not JSON lines ({e.msg} at line {e.lineno})") from None
    if not recs:
        raise ViewError(f"{path}: empty (the run logged no chunk yet)")
    return recs


def train_config(run_dir: str):
    """RUN_DIR/config.json as a TrainConfig."""
    from mbca_jax.config import TrainConfig

    return TrainConfig.from_json(read_config(run_dir))


_SEMIVALUE_NAMES = {"shapley": "Shapley", "banzhaf": "Banzhaf", "loo": "LOO"}


def semivalue_name(semivalue: str) -> str:
    """Display name of a --semivalue value: "Shapley", "Banzhaf", "LOO", "Size-2"."""
    return _SEMIVALUE_NAMES.get(semivalue, semivalue.capitalize())


def run_label(cfg: dict[str, Any]) -> str:
    """Method name of a run's config: "MB-Shapley (m1)", "MB-Banzhaf (exact)", "Q-Shapley",
    "MAPPO"."""
    from mbca_jax.config import renamed
    from mbca_jax.credit.extensions import base_of

    cfg = renamed(cfg)  # a config.json saved before the renames
    base = base_of(cfg.get("credit", "model"))
    return base.label(
        semivalue_name(str(cfg.get("semivalue", "shapley"))), int(cfg.get("num_samples", 1))
    )


def save_figure(fig: Any, out: str, dpi: int) -> str:
    """Lays out and writes a matplotlib figure to `out` (ViewError if it cannot), closes it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    try:
        fig.savefig(out, dpi=dpi)
    except OSError as e:
        raise ViewError(f"--out {out}: cannot write ({e.strerror})") from None
    finally:
        plt.close(fig)
    return out


def check_out(out: str, suffixes: tuple[str, ...]) -> str:
    """Checks that `out` ends in one of `suffixes` and can be written (creating its folder).
    Returns the lower-case suffix."""
    ext = os.path.splitext(out)[1].lower()
    if ext not in suffixes:
        raise ViewError(f"--out {out}: the name must end in {' or '.join(suffixes)}")
    folder = os.path.dirname(os.path.abspath(out))
    try:
        os.makedirs(folder, exist_ok=True)
        probe = os.path.join(folder, f".write_test_{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise ViewError(f"--out {out}: not writable ({e.strerror})") from None
    if os.path.isdir(out):
        raise ViewError(f"--out {out}: is a directory")
    return ext


# -- labels -----------------------------------------------------------------------------------
def action_labels(env) -> list[list[str]]:
    """(N, A) joint name driven by each action slot ('' for padding)."""
    import mujoco

    m = env.mj_model
    out = []
    for row in np.asarray(env.layout.action_index):
        names = []
        for act in row:
            if act < 0:
                names.append("")
            else:
                jnt = int(m.actuator_trnid[act, 0])
                names.append(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, jnt) or f"j{jnt}")
        out.append(names)
    return out


# -- rollouts ---------------------------------------------------------------------------------
def seed_slice(tree: Any, index: int) -> Any:
    """Drops the leading seed axis of every leaf, keeping seed `index`."""
    import jax

    return jax.tree.map(lambda x: x[index], tree)


def rollout(cfg, env, actor, obs_stats, steps: int, key: Any):
    """`mbca_jax.learn.rollout.rollout`: ONE env for `steps` steps with the actors' means (no seed
    axis in `actor`, `obs_stats`) -> a `Rollout` of numpy arrays."""
    from mbca_jax.learn import rollout as rollout_lib

    return rollout_lib.rollout(cfg, env, actor, obs_stats, steps, key)


# -- the trainer's state ----------------------------------------------------------------------
def restore_train_state(run_dir: str, trainer) -> Any:
    """The final TrainState (leading seed axis) of RUN_DIR/checkpoints, restored as
    `mbca_jax.train.run` does (into the structure of `trainer.init_seeds`)."""
    import jax

    from mbca_jax.run.checkpoint import Checkpointer

    directory = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(directory):
        raise ViewError(f"{run_dir}: no checkpoints/ (expected a run of python -m mbca_jax.train)")
    cfg = trainer.config
    # The structure only: shapes/dtypes without running (or compiling) the env resets.
    shapes = jax.eval_shape(trainer.init_seeds, jax.random.PRNGKey(cfg.seed))
    ckpt = Checkpointer(directory, keep=cfg.keep_checkpoints)
    try:
        last = ckpt.latest()
        if last is None:
            raise ViewError(f"{directory}: no checkpoint saved")
        try:
            return ckpt.restore(last, shapes)
        except ValueError as e:  # shapes of the checkpoint differ from config.json's
            raise ViewError(
                f"{directory}: checkpoint {last} does not match config.json ({e})"
            ) from None
    finally:
        ckpt.close()
