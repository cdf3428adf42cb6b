"""The generated tables of README.md, experiments/RESULTS.md and docs/GUIDE.md (results from
the results files, RESULTS.md's through results_tables.py's specs; the flags from the trainer's
--help), written between their markers (`<!-- NAME:begin -->` ... `<!-- NAME:end -->`), never by
hand.

    python experiments/readme_tables.py           # rewrite the tables
    python experiments/readme_tables.py --check   # exit 1 naming each table that differs

A CI test runs the check (tests/test_experiments.py), so a table and its JSON cannot part.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import re
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
sys.path.insert(0, HERE)
import controls_table  # noqa: E402
import demo_runs  # noqa: E402
import results_tables  # noqa: E402
import suite_table  # noqa: E402
from plot_figures import seed_scores  # noqa: E402

# Paper figure 1's runs: (file, label) per robot, label for the table.
FIGURE1 = {
    "halfcheetah": "overall_mb32_halfcheetah_h200.json",
    "ant": "overall_solver4_ant_h200.json",
}
FIGURE1_ROWS = [
    ("MAPPO", {"halfcheetah": "MAPPO mb32", "ant": "MAPPO mb32 solver 4/4 1024 envs"}),
    ("MB-Shapley (the paper's method)", {"halfcheetah": "MB-Shapley mb32",
                                         "ant": "MB-Shapley mb32 solver 4/4 1024 envs"}),
    ("MB-Banzhaf", {"halfcheetah": "MB-Banzhaf mb32", "ant": "MB-Banzhaf mb32 solver 4/4 1024 envs"}),
    ("MB-Loo", {"halfcheetah": "MB-Loo mb32", "ant": "MB-Loo mb32 solver 4/4 1024 envs"}),
    ("Q-Shapley", {"halfcheetah": "Q-Shapley mb32 q-normalised",
                   "ant": "Q-Shapley mb32 solver 4/4 1024 envs"}),
]  # fmt: skip
CONTROLS = {  # the controls' result files per robot
    "halfcheetah": (
        "controls_halfcheetah_h100.json",
        "controls_halfcheetah_h200.json",
        "controls_halfcheetah_solver4_h100.json",
    ),
    "ant": ("controls_ant_h200.json", "controls_ant_proxy_cpu.json"),
}
CONTROL_ROWS = [
    ("MAPPO", {"halfcheetah": "MAPPO", "ant": "MAPPO"}),
    ("MB-Shapley shared out on MAPPO's advantage (HalfCheetah its full value, Ant its reward part)",
     {"halfcheetah": "MB-Shapley full value on GAE", "ant": "MB-Shapley reward part on GAE"}),
    ("each agent's control cost shared out, no model", {"halfcheetah": "ctrl-cost shaping on GAE",
                                                        "ant": "ctrl-cost shaping on GAE"}),
    ("MB-Shapley's φ permuted across states", {"ant": "MB-Shapley permuted on GAE"}),
]  # fmt: skip
ROBOTS = ("halfcheetah", "ant")


def _load(name: str) -> dict:
    with open(os.path.join(RESULTS, name)) as f:
        return json.load(f)


def _figure1_cell(result: dict, label: str) -> str:
    run = next(r for r in result["runs"] if r["label"] == label)
    final, _ = seed_scores(run["metrics"])
    return f"{np.mean(final):.0f} ± {np.std(final):.0f}"


def _main_controls(env: str) -> list[dict]:
    """The controls' rows of robot `env` at the settings of its first results file (the
    README's column; RESULTS has a table per settings)."""
    rs = controls_table.rows(controls_table.arms(_controls_paths(env)))
    return [r for r in rs if r["settings"] == rs[0]["settings"]]


def results_table() -> str:
    """README's table: paper figure 1's methods, then the controls on unseen seeds."""
    fig = {env: _load(name) for env, name in FIGURE1.items()}
    ctl = {env: _main_controls(env) for env in ROBOTS}
    steps = {env: f"{ctl[env][0]['env_steps'] / 1e6:.2f} M" for env in ROBOTS}
    shown = {env: [r for r in ctl[env] if r["method"] in {lab.get(env) for _, lab in CONTROL_ROWS}]
             for env in ROBOTS}  # fmt: skip
    ccards = {env: ", ".join(sorted({c for r in shown[env] for c in r["cards"]})) for env in ROBOTS}
    cards = {env: fig[env]["card"] for env in ROBOTS}
    lines = [
        "| final return ± std over seeds | HalfCheetah 6x1 | Ant 8x1 |",
        "|---|---|---|",
        f"| *paper figure 1: 5 seeds, base seed 0* | 2 / 4 solver, 4096 envs, 10 M steps, "
        f"{cards['halfcheetah']} | 4 / 4 solver, 1024 envs, 10.5 M steps, {cards['ant']} |",
    ]
    for name, labels in FIGURE1_ROWS:
        cells = [_figure1_cell(fig[env], labels[env]) for env in ROBOTS]
        lines.append(f"| {name} | {' | '.join(cells)} |")
    lines.append(
        f"| *controls: 8 seeds, base seed 1000 (p above MAPPO / above the ctrl-cost shaping)* | 2 / 4, 4096 envs, "
        f"{steps['halfcheetah']} steps, {ccards['halfcheetah']} | 4 / 4, 1024 envs, "
        f"{steps['ant']} steps, {ccards['ant']} |"
    )
    for name, labels in CONTROL_ROWS:
        cells = []
        for env in ROBOTS:
            row = next((r for r in ctl[env] if r["method"] == labels.get(env)), None)
            if row is None:
                cells.append("")
                continue
            keys = ("p_vs_mappo", "p_vs_ctrl_cost") if row["p_vs_mappo"] is not None else ()
            ps = [f"{row[k]:.2g}" for k in keys if row[k] is not None]  # MAPPO: no p
            p = f" (p {' / '.join(ps)})" if ps else ""
            cells.append(f"{row['final_mean']:.0f} ± {row['final_std']:.0f}{p}")
        lines.append(f"| {name} | {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def _controls_paths(env: str | None = None) -> list[str]:
    return [os.path.join(RESULTS, n) for e in ROBOTS if env in (None, e) for n in CONTROLS[e]]


def controls_tables() -> str:
    """RESULTS.md's controls section: controls_table.py's table per robot, then one per short
    arm (the oracle's smaller budget)."""
    paths = _controls_paths()
    rs = controls_table.rows(controls_table.arms(paths))
    tables = [t for env in ROBOTS for t in controls_table.tables(rs, env)]
    for env, steps in controls_table.short_budgets(paths):
        at = controls_table.rows(controls_table.arms(paths, (env, steps)))
        tables.append(controls_table.table(at, env, f"{env} at {steps:,} steps"))
    return "\n".join(tables)


# The README's throughput table: one benchmarks/compare.py call (its rows per env and env count)
THROUGHPUT = os.path.join(ROOT, "benchmarks", "results", "trainer_throughput_fit_kernels_gpu.json")
THROUGHPUT_COLUMNS = [("halfcheetah", 4096), ("ant", 4096), ("halfcheetah", 16384), ("ant", 16384)]
THROUGHPUT_ROWS = [  # (row label, compare.py's method, ratios shown)
    ("raw MJX stepping (the ceiling)", "raw", ()),
    ("Brax PPO, same physics", "brax-ppo", ("raw",)),
    ("MAPPO", "shared+pallas", ("raw", "brax")),
    ("MB-Shapley M = 1", "model-1+pallas", ("raw", "brax")),
]


def throughput_table() -> str:
    """The README's throughput table: env-steps/s of raw stepping, Brax PPO and the trainer at
    figure 1's settings, with the ratios to raw stepping and Brax PPO of the same call."""
    with open(THROUGHPUT) as f:
        recs = {(r["env"], r["n_envs"], r["method"]): r for r in json.load(f)}
    (card,) = {r["card"] for r in recs.values()}
    names = {"halfcheetah": "HalfCheetah", "ant": "Ant"}
    head = [f"{names[e]} 6x1, {n} envs" if e == "halfcheetah" else f"{names[e]} 8x1, {n} envs"
            for e, n in THROUGHPUT_COLUMNS]  # fmt: skip
    short = card.split()[1] if card.startswith("NVIDIA") else card
    lines = [f"| {short}, env-steps/s (× raw, × Brax PPO) | " + " | ".join(head) + " |",
             "|---" * (len(head) + 1) + "|"]  # fmt: skip
    for label, method, ratios in THROUGHPUT_ROWS:
        cells = []
        for env, n in THROUGHPUT_COLUMNS:
            r = recs[(env, n, method)]
            sps = r["steps_per_sec"]
            parts = {"raw": sps / r["raw_steps_per_sec"], "brax": sps / r["brax_ppo_steps_per_sec"]}
            shown = ", ".join(f"{parts[k]:.2f} ×" for k in ratios)
            cell = f"{sps:,.0f}" + (f" ({shown})" if shown else "")
            cells.append(f"**{cell}**" if method.startswith("model") else cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def flags_table() -> str:
    """docs/GUIDE.md's flag table: the trainer's --help as a table."""
    from mbca_jax.cli import flag_table

    return flag_table()


# docs/GUIDE.md's physics settings: (robot, solver iterations, line-search steps, label)
PHYSICS_SETTINGS = [
    ("halfcheetah", 4, 50, "4 / 50 (MuJoCo)"),
    ("halfcheetah", 2, 4, "**2 / 4 (ours)**"),
    ("halfcheetah", 1, 4, "1 / 4"),
    ("ant", 4, 50, "4 / 50 (MuJoCo)"),
    ("ant", 4, 4, "**4 / 4 (ours)**"),
    ("ant", 2, 4, "2 / 4"),
    ("ant", 1, 4, "1 / 4 (Brax's MJX Ant)"),
]
PHYSICS_ENVS = 16  # the env count of the speed column


def physics_settings_table() -> str:
    """docs/GUIDE.md's solver table: physics_fidelity.py's one-step errors against MuJoCo C
    (physics_fidelity_cpu.json) and env_throughput.py's CPU speed at 16 envs (the latest record
    of each setting in env_throughput_cpu.json, benchmarks/tables.py's `latest`)."""
    fidelity = _load("physics_fidelity_cpu.json")
    speeds = bench_tables.latest(
        bench_tables.records("env_throughput_cpu.json"),
        lambda r: (r["env"], r["solver_iterations"], r["ls_iterations"], r["n_envs"]),
    )
    names = {"halfcheetah": "HalfCheetah", "ant": "Ant"}
    lines = [
        "| robot | iterations / ls | one-step qpos err | worst step | one-step qvel err "
        f"| env-steps/s, CPU, {PHYSICS_ENVS} envs | measured |",
        "|---|---|---|---|---|---|---|",
    ]
    for env, it, ls, label in PHYSICS_SETTINGS:
        setting = {"env": env, "iterations": it, "ls_iterations": ls}
        err = [r for r in fidelity if all(r[k] == v for k, v in setting.items())]
        latest = speeds.get((env, it, ls, PHYSICS_ENVS))
        if len(err) != 1 or latest is None:
            raise LookupError(f"{env} {it} / {ls}: {len(err)} fidelity records, speed {latest}")
        (e,) = err
        lines.append(
            f"| {names[env]} | {label} | {e['one_step_qpos_err_median']:.1e} "
            f"| {e['one_step_qpos_err_max']:.2g} "
            f"| {e['one_step_qvel_err_median']:.1e} | {latest['steps_per_sec']:,.0f} | {latest['date']} |"
        )
    return "\n".join(lines) + "\n"


DEMO = "demo_cpu.json"  # demo_runs.py's records of the README's demo
CODE_NAMES = {"this-cpu": "this CPU", "avx2": "AVX2"}  # demo_runs.py's --codegen


def demo_expectation() -> str:
    """The README's line of what the demo prints: how many of demo_runs.py's runs rose
    (`demo_runs.rose`), the range of the first and last printed returns, and the runs that did
    not rise, with the runs' base seeds, codes and machine."""
    recs = _load(DEMO)
    rose = [r for r in recs if demo_runs.rose(r)]
    flat = [r for r in recs if not demo_runs.rose(r)]
    (card,) = {r["card"].removeprefix("cpu: ") for r in recs}
    (jax_version,) = {r["jax"] for r in recs}
    seeds = ", ".join(map(str, sorted({r["seed"] for r in recs})))
    codes = " and for ".join(CODE_NAMES[c] for c in dict.fromkeys(r["codegen"] for r in recs))
    n = lambda x: results_tables.num(x, "+.0f")  # noqa: E731
    span = lambda rs, k: f"{n(min(r[k] for r in rs))} to {n(max(r[k] for r in rs))}"  # noqa: E731
    text = (
        f"Measured (`experiments/demo_runs.py`: base seeds {seeds}, XLA's code for {codes}; "
        f"{card}, jax {jax_version}): the first printed returns are {span(recs, 'first')}; "
        f"in {len(rose)} of {len(recs)} runs the last 10 chunks' mean rose to {span(rose, 'last')}"
    )
    if flat:
        stuck = "; ".join(
            f"base seed {r['seed']} on {CODE_NAMES[r['codegen']]}'s code ended at {n(r['last'])} "
            f"(its seeds {' and '.join(n(v) for v in r['last_per_seed'])})"
            for r in flat
        )
        text += f"; {stuck}"
    return text + ".\n"


RESULTS_MD = os.path.join("experiments", "RESULTS.md")
TABLES = {  # marker name -> (file, writer)
    "results-table": ("README.md", results_table),
    "throughput-table": ("README.md", throughput_table),
    "flags-table": (os.path.join("docs", "GUIDE.md"), flags_table),
    "physics-settings": (os.path.join("docs", "GUIDE.md"), physics_settings_table),
    "demo-expectation": ("README.md", demo_expectation),
    "controls-table": (RESULTS_MD, controls_tables),
    "suite-table": (RESULTS_MD, suite_table.table),  # gpu_suite.sh's runs, suite_references.json
    "suite-physics-impl": (os.path.join("benchmarks", "README.md"), suite_table.impl_table),
    # RESULTS.md's other results tables: results_tables.py's specs
    **{
        name: (RESULTS_MD, functools.partial(results_tables.render, spec))
        for name, spec in results_tables.SPECS.items()
    },
}
_bench = importlib.util.spec_from_file_location("bench", os.path.join(ROOT, "benchmarks/tables.py"))
_bench.loader.exec_module(bench_tables := importlib.util.module_from_spec(_bench))
TABLES.update(bench_tables.TABLES)  # benchmarks/README.md's tables


def _replace(text: str, name: str, table: str) -> str:
    pattern = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.S)
    if not pattern.search(text):
        raise SystemExit(f"no <!-- {name}:begin/end --> markers")
    return pattern.sub(lambda m: m.group(1) + table + m.group(2), text)


def differing(root: str = ROOT) -> list[str]:
    """The tables whose text in their file is not what this script writes."""
    out = []
    for name, (path, write) in TABLES.items():
        with open(os.path.join(root, path)) as f:
            text = f.read()
        if _replace(text, name, write()) != text:
            out.append(f"{path}: {name}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--check", action="store_true", help="exit 1 if a table differs")
    args = ap.parse_args()
    if args.check:
        bad = differing()
        if bad:
            raise SystemExit(
                "tables differ from their results (run readme_tables.py): " + ", ".join(bad)
            )
        print("every table matches its results")
        return
    write_tables()


def write_tables(root: str = ROOT, tables: dict | None = None) -> None:
    """Every table of `tables` (default TABLES) written between its markers; every file's new
    text is made before any is written, so a missing marker (SystemExit) changes no file."""
    texts: dict[str, str] = {}
    for name, (path, write) in (TABLES if tables is None else tables).items():
        if path not in texts:
            with open(os.path.join(root, path)) as f:
                texts[path] = f.read()
        texts[path] = _replace(texts[path], name, write())
    for path, text in texts.items():
        with open(os.path.join(root, path), "w") as f:
            f.write(text)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
