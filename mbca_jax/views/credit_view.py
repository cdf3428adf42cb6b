"""Per-agent credit of a trained policy's rollout: a heatmap of each agent's credit over time
above the agents' actions over time.

    python -m mbca_jax.views.credit_view RUN_DIR --out credit.png [--steps 200] [--seed-index 0]

The final TrainState is restored from RUN_DIR/checkpoints as `mbca_jax.run.runner.run` restores it;
one env is rolled out with the actors' means (as mbca_jax.views.render does) and the credit of its
(state, action) pairs is computed by the trainer's own phases (`prepare`, then `credit`) with
the run's model, critic and normalisers:

* credit=model (MB-*): each agent's semivalue of v(C) = f_r(s, ã) + γ V(s + f_s(s, ã)),
* credit=q (Q-Shapley): each agent's semivalue of v(C) = Q(s, ã),
* credit=shared (MAPPO): the shared GAE advantage, the same for every agent.

Credits are shown before the per-batch advantage normalisation PPO applies (`adv_norm`), with
the run's semivalue and number of sampled coalitions (`samples`; 0 = exact). Also writes the
arrays to OUT with the suffix .npz: credit (T, N), actions (T, N, A), action_mask (N, A),
reward (T,), done (T,), agents (N,) joint names, action_joints (N, A), method, kind.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from mbca_jax.run import xla_flags
from mbca_jax.run.cache import enable_compile_cache
from mbca_jax.views.loading import OneLineParser, ViewError, check_out, save_figure

__all__ = ["CreditView", "compute_credit", "plot_credit", "credit_view", "main"]

_FORMATS = (".png", ".pdf", ".svg", ".jpg")


class CreditView(NamedTuple):
    """The arrays behind the figure (T steps, N agents, A action slots per agent)."""

    credit: np.ndarray  # (T, N) each agent's credit (advantage before normalisation)
    actions: np.ndarray  # (T, N, A) actions applied (actor means, clipped, padding zeroed)
    action_mask: np.ndarray  # (N, A) bool: slot drives an actuator
    reward: np.ndarray  # (T,)
    done: np.ndarray  # (T,) bool
    agents: list[str]  # (N,) each agent's joints joined by '+'
    action_joints: list[list[str]]  # (N, A) joint of each action slot ('' = padding)
    method: str  # "MB-Shapley (m1)", "Q-Shapley", "MAPPO"
    kind: str  # what `credit` holds, in words


def _batch(roll, b_cls):
    """The trainer's time-major Batch (T, E=1, ...) of a rollout (fields the credit phases
    do not read are zeros)."""
    import jax.numpy as jnp

    e = lambda x: jnp.asarray(x)[:, None]
    t = roll.reward.shape[0]
    z = jnp.zeros((t, 1))
    return b_cls(
        obs=e(roll.obs),
        raw_obs=e(roll.obs),
        state=e(roll.state),
        next_state=e(roll.next_state),
        action=e(roll.action),
        mean=e(roll.action),  # the view acts with the means
        log_prob=jnp.zeros((t, 1, roll.action.shape[1])),
        reward=e(roll.reward),
        terminated=e(roll.terminated),
        truncated=e(roll.truncated),
        done=e(roll.done),
        episode_return=z,
        full_episode=jnp.zeros((t, 1), bool),
    )


def _kind(cfg) -> str:
    if not cfg.credit_base.values_coalitions:
        return "MAPPO's shared GAE advantage (the same for every agent)"
    from mbca_jax.views.loading import semivalue_name

    m = (
        "exact"
        if cfg.num_samples == 0
        else f"{cfg.num_samples} sampled coalition{'s' * (cfg.num_samples > 1)} per agent and step"
    )
    return f"{semivalue_name(cfg.semivalue)} values of {cfg.credit_base.game_name} ({m})"


def compute_credit(
    run_dir: str, steps: int = 200, seed_index: int = 0, seed: int = 0
) -> CreditView:
    """Rolls out seed `seed_index`'s final actors in one env (reset key `seed`) for `steps`
    steps and computes every agent's credit at every step with the trainer's phases."""
    import jax
    import jax.numpy as jnp

    from mbca_jax import algorithm
    from mbca_jax.learn.rollout import Batch
    from mbca_jax.views import loading as runs

    cfg = runs.train_config(run_dir)
    if not 0 <= seed_index < cfg.num_seeds:
        raise ViewError(f"--seed-index {seed_index}: the run has {cfg.num_seeds} seed(s)")
    if steps < 1:
        raise ViewError(f"--steps must be >= 1, got {steps}")
    # Raw credits: no advantage normalisation; all states in one pass (credit_chunk only
    # bounds memory). Neither changes the TrainState's structure.
    trainer = algorithm.make_trainer(dataclasses.replace(cfg, adv_norm=False, credit_chunk=0))
    env = trainer.env
    ts = runs.seed_slice(runs.restore_train_state(run_dir, trainer), seed_index)
    key_roll, key_credit = jax.random.split(jax.random.PRNGKey(seed))
    roll = runs.rollout(cfg, env, ts.actor, ts.obs_stats, steps, key_roll)
    batch = _batch(roll, Batch)
    n = env.n_agents

    @jax.jit
    def credit(ts, key, batch):
        _, d = trainer.phases["prepare"](ts, batch)
        if not cfg.credit_base.values_coalitions:  # the trainer broadcasts GAE the same way
            return jnp.broadcast_to(d.gae_adv[:, None], (d.gae_adv.shape[0], n)), d.a_env
        adv, _ = trainer.phases["credit"](ts, key, d)
        return adv, d.a_env

    adv, a_env = jax.device_get(credit(ts, key_credit, batch))
    return CreditView(
        credit=np.asarray(adv, np.float32),
        actions=np.asarray(a_env, np.float32),
        action_mask=np.asarray(env.action_mask, bool),
        reward=roll.reward,
        done=roll.done,
        agents=runs.agent_labels(env),
        action_joints=runs.action_labels(env),
        method=runs.run_label(cfg.to_json()),
        kind=_kind(cfg),
    )


def plot_credit(view: CreditView, out: str, title: str = "", dpi: int = 100) -> str:
    """Figure: credit heatmap (agents x steps, diverging around 0) above the actions heatmap
    (one row per actuated joint) and the reward per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, n = view.credit.shape
    rows = [
        (i, j) for i in range(n) for j in range(view.action_mask.shape[1]) if view.action_mask[i, j]
    ]
    acts = np.stack([view.actions[:, i, j] for i, j in rows], axis=0)  # (rows, T)
    fig, (ax_c, ax_a, ax_r) = plt.subplots(
        3,
        1,
        figsize=(10, 2.2 + 0.32 * (n + len(rows))),
        sharex=True,
        gridspec_kw={"height_ratios": [n, len(rows), max(2, 0.4 * n)]},
        dpi=dpi,
    )
    lim = float(np.nanmax(np.abs(view.credit))) or 1.0
    im = ax_c.imshow(
        view.credit.T, aspect="auto", cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest"
    )
    ax_c.set_yticks(range(n), view.agents, fontsize="small")
    ax_c.set_title(title or f"{view.method}: {view.kind}", fontsize="medium")
    fig.colorbar(im, ax=ax_c, label="credit", pad=0.01)
    im = ax_a.imshow(acts, aspect="auto", cmap="PuOr_r", vmin=-1, vmax=1, interpolation="nearest")
    ax_a.set_yticks(range(len(rows)), [view.action_joints[i][j] for i, j in rows], fontsize="small")
    ax_a.set_title("actions (actor means)", fontsize="medium")
    fig.colorbar(im, ax=ax_a, label="action", pad=0.01)
    ax_r.plot(np.arange(t), view.reward, color="k", lw=1)
    for s in np.flatnonzero(view.done):
        ax_r.axvline(s, color="r", lw=0.8, ls="--")
    ax_r.set_ylabel("reward")
    ax_r.set_xlabel("step" + (" (red: episode ends)" if view.done.any() else ""))
    ax_r.grid(alpha=0.3)
    # Keep the reward axis as wide as the heatmaps (they have colorbars).
    fig.colorbar(im, ax=ax_r, pad=0.01).ax.set_visible(False)
    return save_figure(fig, out, dpi)


def save_npz(view: CreditView, path: str) -> str:
    """The view's arrays as a self-contained .npz (no reference to the run directory)."""
    width = max(len(j) for row in view.action_joints for j in row) or 1
    np.savez(
        path,
        credit=view.credit,
        actions=view.actions,
        action_mask=view.action_mask,
        reward=view.reward,
        done=view.done,
        agents=np.array(view.agents),
        action_joints=np.array(view.action_joints, dtype=f"<U{width}"),
        method=np.array(view.method),
        kind=np.array(view.kind),
    )
    return path


def credit_view(
    run_dir: str, out: str, steps: int = 200, seed_index: int = 0, seed: int = 0
) -> dict:
    """Computes the credit of a rollout of RUN_DIR and writes `out` (figure) and the .npz
    beside it. Returns {out, npz, steps, agents, method}."""
    from mbca_jax.views import loading as runs

    runs.read_config(run_dir)  # a missing run is named before anything else
    check_out(out, _FORMATS)
    view = compute_credit(run_dir, steps, seed_index, seed)
    title = f"{view.method} (seed {seed_index}): {view.kind}"
    plot_credit(view, out, title)
    npz = save_npz(view, os.path.splitext(out)[0] + ".npz")
    return {"out": out, "npz": npz, "steps": steps, "agents": view.agents, "method": view.method}


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbca_jax.views.credit_view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a finished run of python -m mbca_jax.train")
    p.add_argument(
        "--out",
        required=True,
        help="figure to write (.png, .pdf, .svg, .jpg); the .npz goes beside it",
    )
    p.add_argument("--steps", type=int, default=200, help="rollout steps (default 200)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (default 0)")
    p.add_argument(
        "--seed", type=int, default=0, help="PRNG seed of the env reset and coalition sampling"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    xla_flags.for_this_process()
    enable_compile_cache()
    p = build_parser()
    a = p.parse_args(argv)
    try:
        res = credit_view(a.run_dir, a.out, a.steps, a.seed_index, a.seed)
    except ViewError as e:
        p.fail(e)
    print(
        f"wrote {res['out']} and {res['npz']}: {res['method']}, {res['steps']} steps x {len(res['agents'])} agents"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
