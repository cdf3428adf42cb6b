"""The credit controls' table: per robot and settings, every arm's final return and how it is
earned, against MAPPO and against the model-free control-cost shaping.

    python experiments/controls_table.py experiments/results/controls_ant_*.json \
        [--out experiments/results/controls_ant.json]
    python experiments/controls_table.py OUT/controls_ant_*.json --join controls_ant_h200.json

An arm is a run_figure.py run (labels up to a " base seed K" suffix pooled), read up to the env
steps that every full-budget arm of its robot and settings reached; its control is
`--credit-control` (ctrl-cost, noise, oracle) or none. An arm that stopped before 90 % of its
group's budget (the oracle, which steps every coalition) is left out of that table and gets
one of its own, every arm read up to its env steps. Columns: final return (plot_figures.py's mean of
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
from plot_figures import run_card, summarise  # noqa: E402
from study_table import mann_whitney_greater, run_config, settings  # noqa: E402


def _pairs(paths: list[str]) -> list[tuple[dict, dict, tuple]]:
    """(file, run, (robot, settings)) of every run with log points."""
    out = []
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        out += [(result, run, (result["env"], settings(run_config(result, run))))
                for run in result.get("runs", []) if run.get("metrics")]  # fmt: skip
    return out


def _last(run: dict) -> int:
    return run["metrics"][-1]["env_steps"]


def _full_budget(pairs: list[tuple[dict, dict, tuple]]) -> dict[tuple, int]:
    """Per robot and settings, the env steps every full-budget run reached; a run that stopped
    before 90 % of its group's longest is short (an expensive arm on a smaller budget)."""
    longest: dict[tuple, int] = {}
    for _, run, key in pairs:
        longest[key] = max(longest.get(key, 0), _last(run))
    reached: dict[tuple, int] = {}
    for _, run, key in pairs:
        if _last(run) >= 0.9 * longest[key]:
            reached[key] = min(reached.get(key, _last(run)), _last(run))
    return reached


def short_budgets(paths: list[str]) -> list[tuple[str, int]]:
    """(robot, env steps) of every short run, the budgets of the tables beside the main one."""
    pairs = _pairs(paths)
    reached = _full_budget(pairs)
    return sorted({(key[0], _last(run)) for _, run, key in pairs if _last(run) < reached[key]})


def _runs(paths: list[str], at: tuple[str, int] | None = None) -> list[tuple[dict, dict]]:
    """(file, run) of every run that reached the table's env steps, its log points cut there:
    the steps every full-budget run of its robot and settings reached, or a short arm's
    (robot, budget) `at` (the arms of that robot and the short arm's settings, compared where
    it stopped)."""
    pairs = _pairs(paths)
    reached = _full_budget(pairs)
    # a short arm's table holds the arms of its own robot and settings
    groups = {key for _, run, key in pairs if at is not None and (key[0], _last(run)) == at}
    out = []
    for res, run, key in pairs:
        if at is not None and key not in groups:
            continue
        cut = reached[key] if at is None else at[1]
        if _last(run) >= cut:
            out.append(
                (res, {**run, "metrics": [m for m in run["metrics"] if m["env_steps"] <= cut]})
            )
    return out


CONTROL_NAMES = {
    "ctrl-cost": "ctrl-cost shaping on GAE",
    "noise": "MB-{semivalue} permuted on GAE",
    "oracle": "simulator's {part} on GAE (oracle)",
}


def arm_name(cfg: dict) -> str:
    """The arm's name from its credit settings (so runs of one arm pool whatever their label):
    MAPPO, or what is shared out on MAPPO's advantage with its β and model horizon."""
    if cfg["credit"] == "shared":
        return "MAPPO"
    part = "reward part" if cfg.get("credit_bootstrap") == "none" else "full value"
    sv = {"shapley": "Shapley", "banzhaf": "Banzhaf", "loo": "Loo"}.get(
        cfg["semivalue"], cfg["semivalue"]
    )
    control = cfg.get("credit_control", "none")
    name = CONTROL_NAMES.get(control, "MB-{semivalue} {part} on GAE").format(
        semivalue=sv, part=part
    )
    beta = cfg.get("credit_share_beta", 0.0)
    extras = [f"β {beta:g}"] if beta not in (0.0, 1.0) else []
    extras += [f"horizon {cfg['credit_horizon']}"] if cfg.get("credit_horizon", 1) > 1 else []
    return name + (f", {', '.join(extras)}" if extras else "")


def arms(paths: list[str], at: tuple[str, int] | None = None) -> list[dict]:
    """One arm per robot, settings and label, its base seeds pooled (per-seed finals, and the
    seed-weighted means of the other columns), at the env steps all full-budget arms reached
    (or at a short arm's (robot, env steps) `at`, for the arms of its robot and settings that
    reached it)."""
    out: dict[tuple, dict] = {}
    for result, run in _runs(paths, at):
        cfg = run_config(result, run)
        s = summarise(run, result["figure"], result["env"], run_card(run, result))
        key = (result["env"], settings(cfg), arm_name(cfg))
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
                "settings": arm["settings"],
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


def table(rs: list[dict], env: str, title: str | None = None) -> str:
    head = (
        f"| {title or env} | card | seeds | env steps | final return | forward / step | ctrl cost / step "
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


SETTING_NAMES = {  # how a title names a setting that differs between a robot's tables
    "solver_iterations": "{} / {ls_iterations} solver",  # the line search's beside it
    "num_envs": "{:,} envs",
    "total_steps": "{:,} steps",
    "rollout_length": "rollouts of {}",
    "model_minibatch_size": "model minibatches of {}",
    "num_minibatches": "{} PPO minibatches",
}


def titles(rs: list[dict], env: str) -> list[tuple[tuple, str]]:
    """(settings, title) of each table of robot `env`: one per settings its arms ran, in the
    order they first appear, titled by the robot and, where it has more than one, the
    settings in which that table differs from the others."""
    groups = list(dict.fromkeys(r["settings"] for r in rs if r["env"] == env))
    if len(groups) <= 1:
        return [(g, env) for g in groups]
    shared = set.intersection(*(set(g) for g in groups))
    out = []
    for g in groups:
        differs = {k for k, v in g if (k, v) not in shared}
        if "solver_iterations" in differs:  # its name gives the line search's too
            differs.discard("ls_iterations")
        names = [SETTING_NAMES.get(k, k + " {}").format(v, **dict(g)) for k, v in g if k in differs]
        out.append((g, f"{env}, {', '.join(names)}"))
    return out


def tables(rs: list[dict], env: str) -> list[str]:
    """`table` of robot `env` per settings its arms ran (`titles`)."""
    return [
        table([r for r in rs if r["settings"] == g], env, title) for g, title in titles(rs, env)
    ]


def join(paths: list[str], out: str) -> None:
    """One results file of the runs of `paths` (per-arm files of one robot and card, as
    gpu_controls.sh writes them), each run labelled by its arm and base seed."""
    joined: dict = {}
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        head = {k: v for k, v in result.items() if k != "runs"}
        if joined and head != {k: v for k, v in joined.items() if k != "runs"}:
            raise SystemExit(f"{path}: figure, robot or card differ from {paths[0]}'s")
        joined = {**head, "runs": joined.get("runs", [])}
        for run in result["runs"]:
            cfg = run_config(result, run)
            joined["runs"].append({**run, "label": f"{arm_name(cfg)} base seed {cfg['seed']}"})
    with open(out, "w") as f:
        json.dump(joined, f, indent=1)
    print(f"wrote {out}: {', '.join(r['label'] for r in joined['runs'])}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("paths", nargs="+", help="run_figure.py result files")
    ap.add_argument("--out", help="write the rows as JSON here")
    ap.add_argument("--join", metavar="FILE", help="write the runs into one results file instead")
    args = ap.parse_args()
    missing = [p for p in args.paths if not os.path.isfile(p)]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    if args.join:
        return join(args.paths, args.join)
    rs = rows(arms(args.paths))
    for env in sorted({r["env"] for r in rs}):
        print("\n".join(tables(rs, env)))
    for env, steps in short_budgets(args.paths):
        print(table(rows(arms(args.paths, (env, steps))), env, f"{env} at {steps:,} steps"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump([{k: v for k, v in r.items() if k != "settings"} for r in rs], f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
