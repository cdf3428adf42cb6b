"""Plots and tables of the paper's figures from experiments/run_figure.py outputs.

    python experiments/plot_figures.py experiments/results/overall_*.json

For every input file (one figure on one robot): a PNG of episode return against env steps
(mean ± std over seeds), for the overall figure also the mean reward per step (seen before
the first episode ends), mean |action| (paper figure 2) and, where a file's runs logged it
(`mean_forward_reward`), the forward-velocity part of the reward per step; appends
records to experiments/results/summary.json and prints a markdown table (final return, AUC).

    python experiments/plot_figures.py experiments/results/brax_ppo_reference.json
    python experiments/plot_figures.py experiments/results/overall_ant.json \
        --reference experiments/results/brax_ppo_reference.json

A `benchmarks/brax_ppo.py --seeds ...` output (a JSON list, one record per seed) gives the
reference rows instead: Brax's single-agent PPO with the full observation, on mbca_jax's physics
(figure `overall`) or Brax's own (`overall-brax-physics`). Its final return is each seed's last
evaluation (Brax's deterministic policy, mean over its evaluation envs' 1000-step episodes), not
the training episodes the trainer's rows average, so its AUC is left empty. `--reference` also
draws those evaluations (markers, dashed) in the return panel of the same robot's figure.
"""

from __future__ import annotations

import argparse
import json
import os
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mbca_jax.config import renamed  # noqa: E402


def seed_curves(metrics: list[dict], key: str = "episode_return_per_seed"):
    """env_steps (P,), values (P, S) with NaN where a seed finished no episode."""
    steps = np.array([m["env_steps"] for m in metrics], dtype=float)
    vals = np.array([[np.nan if v is None else v for v in m[key]] for m in metrics], dtype=float)
    return steps, vals


def smooth_ffill(vals: np.ndarray) -> np.ndarray:
    """Carry the last finished-episode value forward over chunks with none."""
    out = vals.copy()
    for j in range(out.shape[1]):
        last = np.nan
        for i in range(out.shape[0]):
            if np.isnan(out[i, j]):
                out[i, j] = last
            else:
                last = out[i, j]
    return out


def run_card(run: dict, result: dict) -> str:
    """The card a run ran on: its own (run_figure.py records it), else its file's."""
    return run.get("card", result.get("card", ""))


def tail_points(n_points: int) -> int:
    """How many of a run's last log points its final return averages: the last 10 %."""
    return max(1, n_points // 10)


def seed_scores(metrics: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed final return (mean over the last 10 % of log points) and AUC (area under the
    curve / steps = mean return over training), (S,) each."""
    _, vals = seed_curves(metrics)
    vals = smooth_ffill(vals)
    return np.nanmean(vals[-tail_points(len(vals)) :], axis=0), np.nanmean(vals, axis=0)


def summarise(run: dict, figure: str, env: str, card: str, file: str | None = None) -> dict:
    """One run's summary record; `file` (the results file's name) is part of its key."""
    steps = [m["env_steps"] for m in run["metrics"]]
    tail = tail_points(len(steps))
    final, auc = seed_scores(run["metrics"])
    cfg = renamed(run["config"])  # a record saved before the renames reads as today's
    abs_a = [m["mean_abs_action"] for m in run["metrics"]]
    return {
        "figure": figure,
        "env": env,
        "partition": cfg["partition"] or default_partition(env),
        "method": run["label"],
        "credit": cfg["credit"],
        "semivalue": None if cfg["credit"] == "shared" else cfg["semivalue"],
        "samples": None if cfg["credit"] == "shared" else cfg["num_samples"],
        "seeds": cfg["num_seeds"],
        "env_steps": int(steps[-1]),
        "final_return_mean": float(np.nanmean(final)),
        "final_return_std": float(np.nanstd(final)),
        "auc_mean": float(np.nanmean(auc)),
        "mean_abs_action": float(np.mean(abs_a[-tail:])),
        # forward-velocity part of the reward per step (None for runs logged before it)
        "mean_forward_reward": forward_reward(run["metrics"], tail),
        "steps_per_sec": float(np.median([m["steps_per_sec"] for m in run["metrics"]])),
        "card": card,
        "file": file,
        # the seeds' own finals (to recompute a p value), the base seed they come from, and
        # the credit's control arm (`--credit-control`) where it has one
        "base_seed": cfg.get("seed", 0),
        "final_returns": [float(v) for v in final],
        "control": None if cfg.get("credit_control", "none") == "none" else cfg["credit_control"],
        "ctrl_cost_per_step": ctrl_cost_per_step(run["metrics"], tail, env),
        "steps_per_episode": steps_per_episode(run["metrics"], tail, cfg),
    }


FWD = "mean_forward_reward"


def default_partition(env: str) -> str:
    """The robot's default partition preset (what a run without --partition used)."""
    from mbca_jax.envs import DEFAULT_PARTITION

    return DEFAULT_PARTITION[env]


def ctrl_cost_per_step(metrics: list[dict], tail: int, env: str) -> float | None:
    """The control cost per env step over the last `tail` log points: forward reward +
    healthy reward paid − reward (the reward's own split, `MultiAgentEnv.forward_reward`).
    The healthy reward is paid on every step, or, where the task pays none on the step that
    terminates (Gymnasium v5's Hopper, Walker2d, Humanoid), on the steps that did not
    terminate (the `terminated` rate per step). None where a point lacks the forward reward or
    that rate."""
    from mbca_jax.envs import task_spec

    last = metrics[-tail:]
    if not logged(last, FWD):
        return None
    spec = task_spec(env)
    healthy = spec.healthy_reward
    every_step = not spec.terminate_when_unhealthy or spec.healthy_reward_on_termination
    if every_step or healthy == 0.0:
        paid = [healthy] * len(last)
    elif logged(last, "terminated"):
        paid = [healthy * (1.0 - m["terminated"]) for m in last]
    else:
        return None
    cost = [m[FWD] + h - m["mean_reward"] for m, h in zip(last, paid, strict=True)]
    return float(np.mean(cost))


def steps_per_episode(metrics: list[dict], tail: int, cfg: dict) -> float | None:
    """Env steps per ended episode over the last `tail` log points: each point's env steps of
    all seeds (its chunk) over the whole episodes ended in it; in steady state, the mean episode
    length. None where no episode ended or the config lacks the batch."""
    need = ("num_envs", "rollout_length", "iterations_per_chunk", "num_seeds")
    last = metrics[-tail:]
    if any(k not in cfg for k in need) or not all(m.get("episodes") for m in last):
        return None
    per_point = (
        cfg["num_envs"] * cfg["rollout_length"] * cfg["iterations_per_chunk"] * cfg["num_seeds"]
    )
    return float(per_point * len(last) / sum(m["episodes"] for m in last))


def logged(metrics: list[dict], key: str) -> bool:
    """Whether every log point holds `key` (runs logged before a metric existed lack it)."""
    return all(m.get(key) is not None for m in metrics)


def forward_reward(metrics: list[dict], tail: int) -> float | None:
    """Mean `mean_forward_reward` over the last `tail` log points; None if any lacks it."""
    last = metrics[-tail:]
    return float(np.mean([m[FWD] for m in last])) if logged(last, FWD) else None


REFERENCE = "Brax PPO (single agent, full observation)"


def is_reference(data: object) -> bool:
    """Whether a loaded JSON is brax_ppo.py's output (a list of records) rather than a
    run_figure.py result (a dict)."""
    return isinstance(data, list) and all(isinstance(r, dict) and "eval_curve" in r for r in data)


def is_results(data: object) -> bool:
    """Whether a loaded JSON is a run_figure.py result: runs with their configs and metrics."""
    runs = data.get("runs") if isinstance(data, dict) else None
    return isinstance(runs, list) and all("config" in r and "metrics" in r for r in runs)


def reference_curves(records: list[dict], env: str, physics: str = "mbca"):
    """env_steps (P,), eval returns (P, S) of the records of `env` on `physics`, one column per
    seed (the evaluations of every seed share their steps: the same schedule); None if none."""
    recs = [r for r in records if r["env"] == env and r["physics"] == physics]
    if not recs:
        return None
    if len({solver(r) for r in recs}) > 1:
        raise ValueError(f"{env}: records of several solvers {sorted({solver(r) for r in recs})}")
    curves = [np.asarray(r["eval_curve"], dtype=float) for r in recs]
    steps = curves[0][:, 0]
    for c in curves[1:]:
        if c.shape != curves[0].shape or not np.array_equal(c[:, 0], steps):
            raise ValueError(f"{env}: the seeds' evaluations are at different env steps")
    return steps, np.stack([c[:, 1] for c in curves], axis=1)


def solver(record: dict) -> tuple[int, int] | None:
    """(solver iterations, line-search iterations) of a brax_ppo.py record, if it names them."""
    if "solver_iterations" not in record:
        return None
    return int(record["solver_iterations"]), int(record["ls_iterations"])


def reference_rows(records: list[dict]) -> list[dict]:
    """Summary rows of brax_ppo.py records: one per robot, physics, solver and card over its
    seeds; the method names the solver (so a robot's references on two solvers are two rows).

    Final return: each seed's last evaluation return, mean ± std over seeds."""
    rows = []
    group = lambda r: (r["env"], r["physics"], r["card"], solver(r))  # noqa: E731
    for env, physics, card, iters in sorted(
        {group(r) for r in records}, key=lambda g: (*g[:3], g[3] or ())
    ):
        recs = [r for r in records if group(r) == (env, physics, card, iters)]
        steps, vals = reference_curves(recs, env, physics)
        seeds = [r["seed"] for r in recs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{env} {physics} {card}: seed repeated in {seeds}")
        final = vals[-1]
        rows.append(
            {
                "figure": "overall" if physics == "mbca" else "overall-brax-physics",
                "env": env,
                "partition": "single agent",
                "method": REFERENCE + (f", solver {iters[0]} / {iters[1]}" if iters else ""),
                "solver_iterations": iters and iters[0],
                "ls_iterations": iters and iters[1],
                "credit": "brax-ppo",
                "semivalue": None,
                "samples": None,
                "seeds": len(recs),
                "seed_values": seeds,
                "env_steps": int(steps[-1]),
                "final_return_mean": float(np.mean(final)),
                "final_return_std": float(np.std(final)),
                "final_return_per_seed": [float(v) for v in final],
                "auc_mean": None,  # evaluations, not training episodes: not comparable
                "mean_abs_action": None,
                "mean_forward_reward": None,
                "steps_per_sec": float(np.median([r["steps_per_sec"] for r in recs])),
                "card": card,
                "reference": True,
            }
        )
    return rows


BASE_SEED = re.compile(r" base seed \d+$")
PER_SEED = ("episode_return_per_seed", "mean_reward_per_seed")
MEANS = ("mean_abs_action", "mean_reward", FWD)


def pool_base_seeds(runs: list[dict]) -> list[dict]:
    """Runs whose labels differ only by a " base seed K" suffix (the same method on other
    seeds, `--set seed=K`) as one run of all their seeds, for one line per method in a plot.
    Per-seed metrics are concatenated, the others averaged weighted by seeds; runs whose log
    points differ, or that lack a field, stay apart."""
    groups: dict[str, list[dict]] = {}
    for run in runs:
        groups.setdefault(BASE_SEED.sub("", run["label"]), []).append(run)
    out = []
    for label, group in groups.items():
        steps = [[m["env_steps"] for m in r["metrics"]] for r in group]
        fields = [k for k in (*PER_SEED, *MEANS) if all(logged(r["metrics"], k) for r in group)]
        if len(group) == 1 or any(st != steps[0] for st in steps) or PER_SEED[0] not in fields:
            out += group
            continue
        n = [len(r["metrics"][0][PER_SEED[0]]) for r in group]
        metrics = []
        for points in zip(*(r["metrics"] for r in group), strict=True):
            m = {"env_steps": points[0]["env_steps"]}
            for k in fields:
                if k in PER_SEED:
                    m[k] = [v for p in points for v in p[k]]
                else:
                    m[k] = float(np.average([p[k] for p in points], weights=n))
            metrics.append(m)
        seeds = sorted(r["config"]["seed"] for r in group)
        out.append(
            {**group[0], "label": f"{label} ({sum(n)} seeds, base {seeds})", "metrics": metrics}
        )
    return out


def nan_mean_std(vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over seeds of (P, S) values, NaN ignored; NaN, without numpy's warning,
    at the log points where no seed has a value (before the first whole episode ends)."""
    mu, sd = np.full(len(vals), np.nan), np.full(len(vals), np.nan)
    seen = ~np.isnan(vals).all(axis=1)
    mu[seen], sd[seen] = np.nanmean(vals[seen], axis=1), np.nanstd(vals[seen], axis=1)
    return mu, sd


def plot(result: dict, path: str, reference: list[dict] | None = None) -> None:
    figure = result["figure"]
    runs = pool_base_seeds(result["runs"])
    has_fwd = any(logged(r["metrics"], FWD) for r in runs)
    ncols = (4 if has_fwd else 3) if figure.startswith(("overall", "controls")) else 1
    # Many lines: the legend goes below the panels, in columns, and the figure grows for it.
    below = len(runs) > 6
    legend_rows = -(-len(runs) // min(ncols, 3)) if below else 0
    fig, axes = plt.subplots(1, ncols, figsize=(6 * ncols, 4 + 0.22 * legend_rows), squeeze=False)
    if len(runs) > 10:  # more lines than the default colour cycle has colours
        for ax in axes[0]:
            ax.set_prop_cycle(color=plt.cm.tab20(np.arange(20)))
    for run in runs:
        steps, vals = seed_curves(run["metrics"])
        vals = smooth_ffill(vals)
        mu, sd = nan_mean_std(vals)
        (line,) = axes[0, 0].plot(steps, mu, label=run["label"])
        axes[0, 0].fill_between(steps, mu - sd, mu + sd, color=line.get_color(), alpha=0.2)
        if ncols >= 3:
            # Reward per step is logged from the first chunk on, also where no episode has
            # ended yet (1000-step episodes on thousands of envs): mean ± std over seeds.
            if all("mean_reward_per_seed" in m for m in run["metrics"]):
                _, rs = seed_curves(run["metrics"], "mean_reward_per_seed")
                rmu, rsd = rs.mean(axis=1), rs.std(axis=1)
                axes[0, 1].plot(steps, rmu, color=line.get_color(), label=run["label"])
                axes[0, 1].fill_between(
                    steps, rmu - rsd, rmu + rsd, color=line.get_color(), alpha=0.2
                )
            else:  # runs logged before the per-seed field: the mean over seeds only
                r = [m["mean_reward"] for m in run["metrics"]]
                axes[0, 1].plot(steps, r, color=line.get_color(), label=run["label"])
            a = [m["mean_abs_action"] for m in run["metrics"]]
            axes[0, 2].plot(steps, a, color=line.get_color(), label=run["label"])
            if ncols == 4 and logged(run["metrics"], FWD):
                fwd = [m[FWD] for m in run["metrics"]]
                axes[0, 3].plot(steps, fwd, color=line.get_color(), label=run["label"])
    ref = reference_curves(reference, result["env"]) if reference else None
    if ref is not None:
        rsteps, rvals = ref
        rmu, rsd = rvals.mean(axis=1), rvals.std(axis=1)
        axes[0, 0].errorbar(
            rsteps, rmu, yerr=rsd, fmt="o--", color="k", capsize=3, label=f"{REFERENCE}, eval"
        )
    axes[0, 0].set(xlabel="env steps", ylabel="episode return", title=f"{result['env']}: {figure}")
    if below:
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(ncols, 3), fontsize=8)
    else:
        axes[0, 0].legend(fontsize=8)
    if ncols >= 3:
        axes[0, 1].set(xlabel="env steps", ylabel="mean reward per step", title="reward")
        axes[0, 2].set(xlabel="env steps", ylabel="mean |action|", title="average actions")
    if ncols == 4:
        axes[0, 3].set(
            xlabel="env steps", ylabel="forward reward per step", title="forward velocity part"
        )
    cards = sorted({run_card(r, result) for r in result["runs"]})
    fig.suptitle(f"mean ± std over seeds, {' + '.join(cards)}", fontsize=9)
    fig.tight_layout(
        rect=(0, (0.22 * legend_rows + 0.3) / fig.get_figheight() if below else 0, 1, 1)
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fmt(x: float | None, spec: str) -> str:
    """`x` formatted, or an empty cell for None."""
    return "" if x is None else format(x, spec)


def merge_records(summary: list[dict], rows: list[dict]) -> list[dict]:
    """`summary` with each record of `rows` in place of the one of its run, the others appended.

    A run is (file, figure, env, method, card, env_steps): two results files may hold a method
    of the same name, figure and robot (another study at another scale), and both records stay;
    a record of a re-plotted file that the file no longer holds (a run replaced by a longer
    one) goes.
    Replacing in place keeps the file's order, so re-plotting an unchanged results file rewrites
    summary.json byte for byte.
    """
    key = lambda r: (  # noqa: E731
        r.get("file"),
        r["figure"],
        r["env"],
        r["method"],
        r["card"],
        r["env_steps"],
    )
    new = {key(r): r for r in rows}
    files = {r.get("file") for r in rows}  # a file's records are what it holds now
    merged = [new.pop(key(r), r) for r in summary if key(r) in new or r.get("file") not in files]
    return merged + [r for r in rows if key(r) in new]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("results", nargs="+")
    ap.add_argument("--summary", default="experiments/results/summary.json")
    ap.add_argument(
        "--reference", default=None, help="brax_ppo.py output drawn in each figure's return panel"
    )
    ap.add_argument(
        "--no-plots", action="store_true", help="only the summary records and tables, no PNGs"
    )
    args = ap.parse_args()
    summary = json.load(open(args.summary)) if os.path.exists(args.summary) else []
    reference = json.load(open(args.reference)) if args.reference else None
    if reference is not None and not is_reference(reference):
        ap.error(f"--reference {args.reference}: not a brax_ppo.py output (a JSON list)")
    for path in args.results:
        result = json.load(open(path))
        if is_reference(result):
            rows = reference_rows(result)
            png = None
        elif not is_results(result):
            print(f"{path}: not a run_figure.py or brax_ppo.py output; left out")
            continue
        else:
            png = os.path.splitext(path)[0] + ".png"
            if not args.no_plots:
                plot(result, png, reference)
            name = os.path.basename(path)
            rows = [
                summarise(r, result["figure"], result["env"], run_card(r, result), name)
                for r in result["runs"]
            ]
        summary = merge_records(summary, rows)
        print(f"\n{png or path}\n")
        print("| method | seeds | env steps | final return | AUC (mean return) | mean abs action |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['method']}{' (' + r['env'] + ')' if png is None else ''} | {r['seeds']} "
                f"| {r['env_steps']:,} | {r['final_return_mean']:.1f} ± {r['final_return_std']:.1f} "
                f"| {fmt(r['auc_mean'], '.1f')} | {fmt(r['mean_abs_action'], '.3f')} |"
            )
    with open(args.summary, "w") as f:
        json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
