"""The credit controls' table: per robot and settings, every arm's final return and how it is
earned, against MAPPO and against the model-free control-cost shaping.

    python experiments/controls_table.py experiments/results/controls_ant_*.json \
        [--out experiments/results/controls_ant.json]

An arm is a run_figure.py run (labels up to a " base seed K" suffix pooled), read up to the env
steps that every arm of its robot and settings reached; its control is
`--credit-control` (ctrl-cost, noise) or none. Columns: final return (plot_figures.py's mean of
the last 10 % of log points per seed; mean ± std over seeds), forward reward, control cost and
env steps per ended episode over the same points, and the one-sided Mann–Whitney p of the arm
above MAPPO and above the ctrl-cost control on the base seeds both ran (study_table.py's).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot_figures import BASE_SEED, run_card, summarise  # noqa: E402
from study_table import mann_whitney_greater, run_config, settings  # noqa: E402


def _runs(paths: list[str]) -> list[tuple[dict, dict]]:
    """(file, run) of every run, each run's log points cut at the env steps that every run of
    its robot and settings reached (a run stopped early is compared where it stopped)."""
    pairs = []
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        pairs += [(result, run) for run in result.get("runs", []) if run.get("metrics")]
    keys = [(res["env"], settings(run_config(res, run))) for res, run in pairs]
    reached: dict[tuple, int] = {}
    for key, (_, run) in zip(keys, pairs, strict=True):
        last = run["metrics"][-1]["env_steps"]
        reached[key] = min(reached.get(key, last), last)
    return [
        (res, {**run, "metrics": [m for m in run["metrics"] if m["env_steps"] <= reached[key]]})
        for key, (res, run) in zip(keys, pairs, strict=True)
    ]


def arms(paths: list[str]) -> list[dict]:
    """One arm per robot, settings and label, its base seeds pooled (per-seed finals, and the
    seed-weighted means of the other columns), at the env steps all arms reached."""
    out: dict[tuple, dict] = {}
    for result, run in _runs(paths):
        cfg = run_config(result, run)
        s = summarise(run, result["figure"], result["env"], run_card(run, result))
        key = (result["env"], settings(cfg), BASE_SEED.sub("", run["label"]))
        arm = out.setdefault(
            key,
            {"env": key[0], "settings": key[1], "method": key[2], "credit": cfg["credit"],
             "control": s["control"], "cards": [], "by_base_seed": {}, "summaries": []},
        )  # fmt: skip
        if s["card"] not in arm["cards"]:
            arm["cards"].append(s["card"])
        arm["by_base_seed"][s["base_seed"]] = s["final_returns"]
        arm["summaries"].append(s)
    return list(out.values())


def _mean(arm: dict, field: str) -> float | None:
    vals = [(s[field], s["seeds"]) for s in arm["summaries"] if s[field] is not None]
    return float(np.average([v for v, _ in vals], weights=[n for _, n in vals])) if vals else None


def p_above(arm: dict, other: dict | None) -> float | None:
    """p of `arm`'s finals above `other`'s on the base seeds both ran; None without any."""
    if other is None or other is arm:
        return None
    bases = sorted(set(arm["by_base_seed"]) & set(other["by_base_seed"]))
    if not bases:
        return None
    mine = [v for b in bases for v in arm["by_base_seed"][b]]
    theirs = [v for b in bases for v in other["by_base_seed"][b]]
    return mann_whitney_greater(mine, theirs)


def rows(all_arms: list[dict]) -> list[dict]:
    """Every arm with its columns; MAPPO and the ctrl-cost control of its robot and settings
    as the two references."""
    out = []
    for arm in all_arms:
        peers = [a for a in all_arms if a["env"] == arm["env"] and a["settings"] == arm["settings"]]
        mappo = next((a for a in peers if a["credit"] == "shared"), None)
        ctrl = next((a for a in peers if a["control"] == "ctrl-cost"), None)
        finals = [v for b in sorted(arm["by_base_seed"]) for v in arm["by_base_seed"][b]]
        out.append(
            {
                "env": arm["env"],
                "method": arm["method"],
                "control": arm["control"],
                "cards": arm["cards"],
                "env_steps": min(s["env_steps"] for s in arm["summaries"]),
                "base_seeds": sorted(arm["by_base_seed"]),
                "final_returns": finals,
                "final_mean": float(np.mean(finals)),
                "final_std": float(np.std(finals)),
                "forward_per_step": _mean(arm, "mean_forward_reward"),
                "ctrl_cost_per_step": _mean(arm, "ctrl_cost_per_step"),
                "steps_per_episode": _mean(arm, "steps_per_episode"),
                "mean_abs_action": _mean(arm, "mean_abs_action"),
                "p_vs_mappo": p_above(arm, mappo),
                "p_vs_ctrl_cost": p_above(arm, ctrl),
            }
        )
    return out


def _f(x: float | None, spec: str) -> str:
    return "" if x is None else format(x, spec)


def table(rs: list[dict], env: str) -> str:
    head = (
        f"| {env} | card | seeds | env steps | final return | forward / step | ctrl cost / step "
        "| steps / episode | mean abs a | p vs MAPPO | p vs ctrl-cost |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    order = lambda r: (r["control"] is not None, r["p_vs_mappo"] is not None, r["method"])
    lines = [
        f"| {r['method']} | {', '.join(r['cards'])} | {len(r['final_returns'])} "
        f"| {r['env_steps']:,} "
        f"| {r['final_mean']:.1f} ± {r['final_std']:.1f} | {_f(r['forward_per_step'], '.2f')} "
        f"| {_f(r['ctrl_cost_per_step'], '.3f')} | {_f(r['steps_per_episode'], '.0f')} "
        f"| {_f(r['mean_abs_action'], '.3f')} | {_f(r['p_vs_mappo'], '.4f')} "
        f"| {_f(r['p_vs_ctrl_cost'], '.4f')} |"
        for r in sorted((r for r in rs if r["env"] == env), key=order)
    ]
    return head + "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("paths", nargs="+", help="run_figure.py result files")
    ap.add_argument("--out", help="write the rows as JSON here")
    args = ap.parse_args()
    missing = [p for p in args.paths if not os.path.isfile(p)]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    rs = rows(arms(args.paths))
    for env in sorted({r["env"] for r in rs}):
        print(table(rs, env))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rs, f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
