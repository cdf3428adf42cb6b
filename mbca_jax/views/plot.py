"""Learning curves of one or more runs, overlaid.

    python -m mbca_jax.views.plot RUN_DIR [RUN_DIR ...] --out curves.png [--labels a,b] [--smooth K]

Reads each RUN_DIR/metrics.jsonl and config.json (written by python -m mbca_jax.train) and
draws six panels against env steps (per seed): episode return (mean ± std over seeds), mean
|action|, critic loss, model losses (f_s solid, f_r dashed), Q loss and actor loss. Losses use
a log scale where all their values are positive. Runs are labelled from their config
("MB-Shapley (m1)", "Q-Shapley", "MAPPO") unless --labels is given. From Python:

    from mbca_jax.views.plot import plot_runs
    plot_runs(["runs/a", "runs/b"], "curves.png", labels=["A", "B"])
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mbca_jax.views.loading import (  # noqa: E402
    OneLineParser,
    ViewError,
    check_out,
    read_config,
    read_metrics,
    run_label,
    save_figure,
)

__all__ = ["plot_runs", "draw_runs", "seed_curves", "smooth", "main", "FIGSIZE", "DPI"]

FIGSIZE = (15.0, 8.0)  # inches; at DPI 100 a 1500 x 800 image
DPI = 100
MARKERS_UP_TO = 30  # curves of at most this many points get a marker at each
_FORMATS = (".png", ".pdf", ".svg", ".jpg")
# (title, [(metric key, line style)], log scale allowed)
_PANELS = (
    ("episode return", [("episode_return_per_seed", "-")], False),
    ("mean |action|", [("mean_abs_action", "-")], False),
    ("critic loss", [("critic_loss", "-")], True),
    (
        "model loss (f_s solid, f_r dashed)",
        [("model_loss_state", "-"), ("model_loss_reward", "--")],
        True,
    ),
    ("Q loss", [("q_loss", "-")], True),
    ("actor loss", [("actor_loss", "-")], True),
)


def _num(v) -> float:
    return np.nan if v is None else float(v)


def seed_curves(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """env_steps (P,) and values (P, S) of `key` (NaN where null or missing); a scalar metric
    gives S = 1."""
    steps = np.array([r["env_steps"] for r in records], dtype=float)
    rows = []
    for r in records:
        v = r.get(key)
        rows.append([_num(x) for x in v] if isinstance(v, list) else [_num(v)])
    width = max(len(row) for row in rows)
    vals = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        vals[i, : len(row)] = row
    return steps, vals


def smooth(vals: np.ndarray, k: int) -> np.ndarray:
    """Trailing mean over the last `k` points of each column, ignoring NaN: (P, S) -> (P, S)."""
    if k <= 1:
        return vals
    out = np.full_like(vals, np.nan)
    for i in range(len(vals)):
        win = vals[max(0, i - k + 1) : i + 1]
        ok = np.isfinite(win)
        cnt = ok.sum(axis=0)
        out[i] = np.where(cnt > 0, np.where(ok, win, 0.0).sum(axis=0) / np.maximum(cnt, 1), np.nan)
    return out


def _mean_std(vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN-aware mean and std over the seed axis of (P, S)."""
    ok = np.isfinite(vals)
    cnt = ok.sum(axis=1)
    z = np.where(ok, vals, 0.0)
    mu = np.where(cnt > 0, z.sum(axis=1) / np.maximum(cnt, 1), np.nan)
    var = np.where(ok, (vals - mu[:, None]) ** 2, 0.0).sum(axis=1) / np.maximum(cnt, 1)
    return mu, np.where(cnt > 0, np.sqrt(var), np.nan)


def _default_labels(run_dirs: Sequence[str], configs: list[dict]) -> list[str]:
    labels = [run_label(c) for c in configs]
    envs = {c.get("env") for c in configs}
    if len(envs) > 1:
        labels = [f"{lab}, {c.get('env')}" for lab, c in zip(labels, configs, strict=True)]
    seen: dict[str, int] = {}
    out = []
    for lab in labels:  # same method twice: number them
        seen[lab] = seen.get(lab, 0) + 1
        out.append(lab if labels.count(lab) == 1 else f"{lab} #{seen[lab]}")
    return out


def plot_runs(
    run_dirs: Sequence[str],
    out: str,
    labels: Sequence[str] | None = None,
    smooth_k: int = 1,
    dpi: int = DPI,
) -> str:
    """Writes the learning-curve figure of `run_dirs` to `out` (png/pdf/svg/jpg) and returns
    its path. Raises ViewError on a missing run or an unwritable `out`."""
    if not run_dirs:
        raise ViewError("give at least one RUN_DIR")
    if labels is not None and len(labels) != len(run_dirs):
        raise ViewError(f"--labels: {len(labels)} label(s) for {len(run_dirs)} run(s)")
    if smooth_k < 1:
        raise ViewError(f"--smooth must be >= 1, got {smooth_k}")
    records = [read_metrics(d) for d in run_dirs]
    configs = [read_config(d) for d in run_dirs]
    check_out(out, _FORMATS)
    labels = list(labels) if labels is not None else _default_labels(run_dirs, configs)
    return save_figure(draw_runs(records, labels, smooth_k, dpi), out, dpi)


def draw_runs(
    records: Sequence[list[dict]], labels: Sequence[str], smooth_k: int = 1, dpi: int = DPI
) -> plt.Figure:
    """The figure of `plot_runs` from each run's metrics records (one list per run)."""
    fig, axes = plt.subplots(2, 3, figsize=FIGSIZE, dpi=dpi)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (title, series, log_ok) in zip(axes.flat, _PANELS, strict=True):
        positive, any_data = True, False
        for i, (recs, label) in enumerate(zip(records, labels, strict=True)):
            color = colors[i % len(colors)]
            for key, style in series:
                steps, vals = seed_curves(recs, key)
                vals = smooth(vals, smooth_k)
                mu, sd = _mean_std(vals)
                if not np.isfinite(mu).any():
                    continue
                any_data = True
                positive &= bool(np.all(mu[np.isfinite(mu)] > 0))
                # Few log points (a short run): mark each, so a single point still shows.
                few = np.isfinite(mu).sum() <= MARKERS_UP_TO
                ax.plot(
                    steps,
                    mu,
                    style,
                    color=color,
                    label=label if style == "-" else None,
                    marker="o" if few else None,
                    markersize=4,
                )
                if vals.shape[1] > 1:
                    ax.fill_between(steps, mu - sd, mu + sd, color=color, alpha=0.2, lw=0)
        ax.set_title(title)
        ax.set_xlabel("env steps (per seed)")
        ax.grid(alpha=0.3)
        if not any_data:
            ax.text(
                0.5,
                0.5,
                "not logged by these runs",
                ha="center",
                va="center",
                transform=ax.transAxes,
                color="gray",
            )
        elif log_ok and positive:
            ax.set_yscale("log")
    axes.flat[0].set_ylabel("mean ± std over seeds")
    axes.flat[0].legend(loc="best", fontsize="small")
    if smooth_k > 1:
        fig.suptitle(f"trailing mean over {smooth_k} chunks")
    return fig


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="python -m mbca_jax.views.plot",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories to overlay")
    p.add_argument("--out", required=True, help="image to write (.png, .pdf, .svg, .jpg)")
    p.add_argument(
        "--labels",
        default=None,
        help="comma-separated legend labels, one per RUN_DIR "
        "(default: the method from each config.json)",
    )
    p.add_argument(
        "--smooth",
        type=int,
        default=1,
        metavar="K",
        help="trailing mean over K chunks of each seed's curve (default 1: none)",
    )
    p.add_argument("--dpi", type=int, default=DPI, help=f"pixels per inch (default {DPI})")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    labels = [s.strip() for s in args.labels.split(",")] if args.labels is not None else None
    try:
        path = plot_runs(args.run_dirs, args.out, labels, args.smooth, args.dpi)
    except ViewError as e:
        p.fail(e)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
