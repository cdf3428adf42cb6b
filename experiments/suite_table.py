"""The MaMuJoCo task suite's table: per task (robot and partition preset, every one of
`mbca_jax.envs.PARTITIONS`), MAPPO's final return, each other arm's (the model's share-out) with
its p above MAPPO, and the MAPPO numbers published for the task (suite_references.json).

    python experiments/suite_table.py [experiments/results/suite_*.json ...]

The runs are gpu_suite.sh's (run_figure.py files recorded as figure "suite"; default: every
such file in experiments/results). A task's arms of one settings group are read up to the env
steps that all of them reached (a capped arm cuts the group); final return = plot_figures.py's
`seed_scores` (mean of the last 10 % of log points per seed), mean ± std over the seeds of
every base seed; p = study_table.py's one-sided Mann–Whitney of the arm's seeds above MAPPO's
on the base seeds both ran. A task without runs keeps its row, its cells empty. A reference
without a number (published as a learning curve only) shows its step count alone.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
REFERENCES = "suite_references.json"
sys.path.insert(0, HERE)
from controls_table import arm_name, p_above  # noqa: E402
from plot_figures import is_results, seed_scores  # noqa: E402
from study_table import run_config, settings  # noqa: E402

from mbca_jax.envs import PARTITIONS  # noqa: E402

NAMES = {
    "halfcheetah": "HalfCheetah",
    "ant": "Ant",
    "swimmer": "Swimmer",
    "hopper": "Hopper",
    "walker2d": "Walker2d",
    "reacher": "Reacher",
    "humanoid": "Humanoid",
    "humanoidstandup": "HumanoidStandup",
}


def suite_files(folder: str = RESULTS) -> list[str]:
    """The suite's results files in `folder`: run_figure.py results recorded as "suite"."""
    out = []
    for path in sorted(glob.glob(os.path.join(folder, "suite_*.json"))):
        with open(path) as f:
            data = json.load(f)
        if is_results(data) and data.get("figure") == "suite":
            out.append(path)
    return out


def _partition(cfg: dict) -> str:
    part = cfg.get("partition")
    if part is None:
        return PARTITIONS[cfg["env"]][0]  # a run without --partition: the robot's default
    return part if isinstance(part, str) else json.dumps(part)


def arms(paths: list[str]) -> dict[tuple, list[dict]]:
    """Per task and settings, (robot, partition, settings), its arms: one per credit (MAPPO,
    each share-out, each control), base seeds pooled, every run read up to the env steps that
    all of the group's runs reached."""
    groups: dict[tuple, list] = {}
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        for run in result.get("runs", []):
            if run.get("metrics"):
                cfg = run_config(result, run)
                key = (result["env"], _partition(cfg), settings(cfg))
                groups.setdefault(key, []).append((result, run, cfg))
    out: dict[tuple, list[dict]] = {}
    for key, members in groups.items():
        cut = min(run["metrics"][-1]["env_steps"] for _, run, _ in members)
        by_name: dict[str, dict] = {}
        for result, run, cfg in members:
            metrics = [m for m in run["metrics"] if m["env_steps"] <= cut]
            name = arm_name(cfg)
            arm = by_name.setdefault(
                name,
                {"method": name, "credit": cfg["credit"], "cards": [], "by_base_seed": {},
                 "env_steps": metrics[-1]["env_steps"]},
            )  # fmt: skip
            card = run.get("card", result.get("card", ""))
            if card not in arm["cards"]:
                arm["cards"].append(card)
            finals = [float(v) for v in seed_scores(metrics)[0]]
            arm["by_base_seed"].setdefault(cfg["seed"], []).extend(finals)
            arm["env_steps"] = min(arm["env_steps"], metrics[-1]["env_steps"])
        out[key] = list(by_name.values())
    return out


def finals(arm: dict) -> list[float]:
    return [v for b in sorted(arm["by_base_seed"]) for v in arm["by_base_seed"][b]]


def _cell(arm: dict | None) -> str:
    if arm is None:
        return ""
    f = finals(arm)
    return f"{np.mean(f):.0f} ± {np.std(f):.0f}" if len(f) > 1 else f"{f[0]:.0f}"


def _pval(p: float) -> str:
    return f"{p:.2f}" if p >= 0.095 else f"{p:.{1 if p < 0.0095 else 2}g}"


def _card(name: str) -> str:
    return name.split()[1] if name.startswith("NVIDIA ") else name


def references(folder: str = RESULTS) -> list[dict]:
    """The published MAPPO records of suite_references.json (none without the file)."""
    path = os.path.join(folder, REFERENCES)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return json.load(f)["records"]


HEAD = (
    "| task | MAPPO | arm | arm's final | p above MAPPO | seeds | env steps | card "
    "| published MAPPO |\n|---|---|---|---|---|---|---|---|---|\n"
)


def table(paths: list[str] | None = None, folder: str = RESULTS) -> str:
    """The suite's markdown table, then the references' sources as numbered notes."""
    groups = arms(suite_files(folder) if paths is None else paths)
    refs = references(folder)
    sources: list[str] = []
    lines = []
    for env, parts in PARTITIONS.items():
        for part in parts:
            cites = []
            for r in (r for r in refs if (r["env"], r["partition"]) == (env, part)):
                if r["source"] not in sources:
                    sources.append(r["source"])
                n = sources.index(r["source"]) + 1
                value = "curve only" if r["return"] is None else f"{r['return']:.0f}"
                cites.append(f"{value}, {r['steps'] / 1e6:g} M steps [{n}]")
            task = f"{NAMES[env]} {part}".replace("|", "\\|")
            tail = "; ".join(cites)
            found = [
                v for (e, p, st), v in groups.items()
                if (e, p) == (env, part) and _impl(st) == "jax"  # the suite's physics
            ]  # fmt: skip
            if not found:
                lines.append(f"| {task} |  |  |  |  |  |  |  | {tail} |")
            for group in found:
                mappo = next((a for a in group if a["credit"] == "shared"), None)
                others = [a for a in group if a is not mappo] or [None]
                for arm in others:
                    shown = [a for a in (mappo, arm) if a is not None]
                    p = p_above(arm, mappo) if arm is not None else None
                    seeds = " / ".join(str(len(finals(a))) for a in shown)
                    steps = min(a["env_steps"] for a in shown)
                    cards = ", ".join(sorted({_card(c) for a in shown for c in a["cards"]}))
                    lines.append(
                        f"| {task} | {_cell(mappo)} | {arm['method'] if arm else ''} "
                        f"| {_cell(arm)} | {'' if p is None else _pval(p)} | {seeds} "
                        f"| {steps / 1e6:.2f} M | {cards} | {tail} |"
                    )
    notes = [f"- [{i}] {s}" for i, s in enumerate(sources, 1)]
    return HEAD + "\n".join(lines) + "\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")


def _impl(settings_key: tuple) -> str:
    return dict(settings_key).get("physics_impl", "jax")


IMPL_HEAD = (
    "| task | arm | MJX-JAX | MJX-Warp | p Warp above JAX | p JAX above Warp | seeds | env steps "
    "| card |\n|---|---|---|---|---|---|---|---|---|\n"
)


def impl_table(paths: list[str] | None = None, folder: str = RESULTS) -> str:
    """MJX-Warp against MJX-JAX in learning: each task and arm run on both with otherwise the
    same settings and base seeds, each side's final return (mean ± std over the seeds) and the
    one-sided Mann–Whitney p of each side above the other."""
    groups = arms(suite_files(folder) if paths is None else paths)
    lines = []
    for (env, part, st), warp in groups.items():
        if _impl(st) != "warp":
            continue
        twin = tuple((k, "jax" if k == "physics_impl" else v) for k, v in st)
        jax_arms = {a["method"]: a for a in groups.get((env, part, twin), [])}
        for arm in warp:
            other = jax_arms.get(arm["method"])
            if other is None:
                continue
            seeds = f"{len(finals(other))} / {len(finals(arm))}"
            steps = min(a["env_steps"] for a in (arm, other))
            cards = ", ".join(sorted({_card(c) for a in (arm, other) for c in a["cards"]}))
            lines.append(
                f"| {NAMES[env]} {part} | {arm['method']} | {_cell(other)} | {_cell(arm)} "
                f"| {_pval(p_above(arm, other))} | {_pval(p_above(other, arm))} | {seeds} "
                f"| {steps / 1e6:.2f} M | {cards} |"
            )
    return IMPL_HEAD + "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("paths", nargs="*", help="gpu_suite.sh results files (default: the suite's)")
    args = ap.parse_args()
    missing = [p for p in args.paths if not os.path.isfile(p)]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    print(table(args.paths or None))


if __name__ == "__main__":
    main()
