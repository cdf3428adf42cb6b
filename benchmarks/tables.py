"""The tables of benchmarks/README.md, each written from its JSON records in benchmarks/results/:
one table per question, the latest run only, every row naming its card, jax and date.

`TABLES` maps a marker name to (file, writer); experiments/readme_tables.py writes and checks
them with its own tables (`python experiments/readme_tables.py [--check]`). A writer takes
the records of its files (`records(...)`), so a test can hand it any records; a record that
lacks a field the table needs stops it with a ValueError naming the field.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")
README = os.path.join("benchmarks", "README.md")
STAMP = ("card", "jax", "date")
ROBOTS = {
    "halfcheetah": "HalfCheetah", "ant": "Ant", "hopper": "Hopper", "walker2d": "Walker2d",
    "swimmer": "Swimmer", "reacher": "Reacher", "humanoid": "Humanoid",
    "humanoidstandup": "HumanoidStandup",
}  # fmt: skip
NOT_KEPT = "not kept"  # in a record's label or variant: a code version the trainer left

Record = dict[str, Any]


def records(*names: str) -> list[Record]:
    """The records of the results files `names`, in file order."""
    out = []
    for name in names:
        with open(os.path.join(RESULTS, name)) as f:
            out += [{**r, "_file": name} for r in json.load(f)]
    return out


def need(recs: Iterable[Record], fields: str) -> None:
    """Raise a ValueError naming the first field (of `STAMP` and the space-separated `fields`)
    a record lacks."""
    for r in recs:
        for k in (*STAMP, *fields.split()):
            if k not in r:
                shown = {k: r[k] for k in ("env", "method", "n_envs") if k in r}
                raise ValueError(f"{r.get('_file', 'a record')} {shown}: no field {k!r}")


def latest(recs: Iterable[Record], key: Callable[[Record], Any]) -> dict[Any, Record]:
    """The last record per key, in the order of those records."""
    out: dict[Any, Record] = {}
    for r in recs:
        out.pop(key(r), None)
        out[key(r)] = r
    return out


def last_run(recs: list[Record], group: Callable[[Record], Any]) -> list[Record]:
    """Per group, the records of the last `run` holding that group."""
    runs = latest(recs, group)
    return [r for r in recs if r.get("run") == runs[group(r)].get("run")]


def kept(recs: Iterable[Record]) -> list[Record]:
    """The records of the code the trainer runs (none labelled "not kept")."""
    return [r for r in recs if NOT_KEPT not in f"{r.get('label', '')} {r.get('variant', '')}"]


def stamp(rs: Iterable[Record]) -> list[str]:
    """The card, jax and date cells of a row made of the records `rs`."""
    rs = list(rs)
    cells = [[r["card"] for r in rs], [r["jax"] for r in rs], [r["date"][:10] for r in rs]]
    return [" / ".join(dict.fromkeys(c)) for c in cells]


def md(head: list[str], rows: list[list[str]]) -> str:
    """A markdown table, card, jax and date first."""
    lines = [
        "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"
        for cells in [["card", "jax", "date", *head], *rows]
    ]
    lines.insert(1, "|---" * (len(head) + 3) + "|")
    return "\n".join(lines) + "\n"


def sci(x: float, digits: int = 3) -> str:
    """`x` as 3.08e8."""
    m, e = f"{x:.{digits - 1}e}".split("e")
    return f"{m}e{int(e)}"


def robot(r: Record) -> str:
    return f"{ROBOTS.get(r['env'], r['env'])} {r['partition']}"


def env_stepping(recs: list[Record]) -> str:
    """Raw stepping: env-steps/s per card, robot and solver setting against the env count."""
    need(recs, "env n_envs solver_iterations ls_iterations steps_per_sec")
    cells = latest(
        recs,
        lambda r: (r["card"], r["env"], r["solver_iterations"], r["ls_iterations"], r["n_envs"]),
    )
    counts = sorted({r["n_envs"] for r in recs})
    groups: dict[tuple, dict[int, Record]] = {}
    for (card, env, it, ls, n), r in cells.items():
        groups.setdefault((card, env, it, ls), {})[n] = r
    order = {k: i for i, k in enumerate(dict.fromkeys((r["card"], r["env"]) for r in recs))}
    rows = []
    for (_, env, it, ls), by_n in sorted(groups.items(), key=lambda g: (order[g[0][:2]], g[0])):
        rates = [f"{by_n[n]['steps_per_sec']:,.0f}" if n in by_n else "" for n in counts]
        rows.append([*stamp(by_n.values()), env, f"{it} / {ls}", *rates])
    return md(["env", "solver", *(f"{n} envs" for n in counts)], rows)


def _samples_order(r: Record) -> tuple:
    m = r["samples"]
    return (m == "plain", m == 0, m if isinstance(m, int) else 0)


def _rate(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else sci(x, digits)


SEMIVALUE_PARTS = [  # (header, one record's part of a cell)
    ("M", lambda r: "exact" if r["samples"] == 0 else str(r["samples"])),
    ("coalition values / state", lambda r: str(r["coalitions_per_state"])),
    ("ms", lambda r: f"{1e3 * r['seconds']:.1f}"),
    ("coalition values/s", lambda r: _rate(r["coalition_values_per_sec"])),
    ("semivalues/s", lambda r: _rate(r["semivalues_per_sec"], 2)),
    ("TFLOP/s", lambda r: f"{r['tflops']:.1f}" if r["tflops"] >= 1 else f"{r['tflops']:.3f}"),
    ("× matmul floor", lambda r: f"{r['ratio_to_floor']:.2f}"),
]
DTYPES = {"float32": "f32", "bfloat16": "bf16"}
SEMIVALUE_RATES = "coalition_values_per_sec semivalues_per_sec tflops ratio_to_floor"


def semivalue_kernels(recs: list[Record]) -> str:
    """Shapley credit's kernels per card, dtype and agent count, a cell part per M."""
    need(recs, "dtype n samples states coalitions_per_state seconds " + SEMIVALUE_RATES)
    cells = latest(recs, lambda r: (r["card"], r["dtype"], r["n"], r["samples"]))
    groups: dict[tuple, list[Record]] = {}
    for key, r in cells.items():
        groups.setdefault(key[:3], []).append(r)
    rows = []
    for (_, dtype, n), rs in groups.items():
        rs.sort(key=_samples_order)
        parts = [" / ".join(part(r) for r in rs) for _, part in SEMIVALUE_PARTS]
        rows.append([*stamp(rs), DTYPES.get(dtype, dtype), str(n), f"{rs[0]['states']:,}", *parts])
    return md(["dtype", "n", "states", *(h for h, _ in SEMIVALUE_PARTS)], rows)


def _times(r: Record | None, ratios: tuple[str, ...], bold: bool = False) -> str:
    """env-steps/s with the record's ratios in brackets ("n/a" where it holds none)."""
    if r is None:
        return ""
    shown = ", ".join("n/a" if r.get(k) is None else f"{r[k]:.2f} ×" for k in ratios)
    cell = f"{r['steps_per_sec']:,.0f}" + (f" ({shown})" if shown else "")
    return f"**{cell}**" if bold else cell


THROUGHPUT_COLUMNS = [  # (header, method, ratios, bold)
    ("raw", "raw", (), False),
    ("Brax PPO", "brax-ppo", ("ratio_to_raw",), False),
    ("MAPPO, XLA's steps", "shared", ("ratio_to_raw", "ratio_to_brax_ppo"), False),
    ("MAPPO, pallas", "shared+pallas", ("ratio_to_raw", "ratio_to_brax_ppo"), False),
    ("MB-Shapley M = 1, XLA's steps", "model-1", ("ratio_to_raw", "ratio_to_brax_ppo"), False),
    ("MB-Shapley M = 1, pallas", "model-1+pallas", ("ratio_to_raw", "ratio_to_brax_ppo"), True),
]


def trainer_throughput(recs: list[Record]) -> str:
    """compare.py's rows per robot and env count from the last run that measured them."""
    need(recs, "run env partition n_envs method steps_per_sec")
    last = last_run(recs, lambda r: (r["env"], r["n_envs"]))
    return _throughput_table(rs for _, rs in _grouped(last, "env", "n_envs"))


def throughput_per_call(recs: list[Record]) -> str:
    """compare.py's rows per robot, env count and call: one row for each device call, so a robot
    measured over two calls shows both (ratios only within a call), the latest call last."""
    need(recs, "run env partition n_envs method steps_per_sec")
    return _throughput_table(rs for _, rs in _grouped(recs, "env", "n_envs", "run"))


def _throughput_table(groups: Iterable[list[Record]]) -> str:
    """A row of THROUGHPUT_COLUMNS per group of one robot's, one env count's records."""
    rows = []
    for rs in groups:
        by = {r["method"]: r for r in rs}
        cells = [_times(by.get(m), ratios, bold) for _, m, ratios, bold in THROUGHPUT_COLUMNS]
        rows.append([*stamp(rs), robot(rs[0]), f"{rs[0]['n_envs']:,}", *cells])
    return md(["robot", "n_envs", *(c[0] for c in THROUGHPUT_COLUMNS)], rows)


def _grouped(recs: list[Record], *keys: str) -> list[tuple[tuple, list[Record]]]:
    """`recs` grouped by `keys`, groups in the order they first appear."""
    out: dict[tuple, list[Record]] = {}
    for r in recs:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return list(out.items())


def training_10m(recs: list[Record]) -> str:
    """Figure 1's 10 M-step runs: MAPPO and MB-Shapley, the latest per robot."""
    need(recs, "env method steps_per_sec_all_seeds_median compile_s wall_s")
    pick = latest(
        (r for r in recs if r["method"] in ("MAPPO", "MB-Shapley")),
        lambda r: (r["env"], r["method"]),
    )
    rows = []
    for (env, method), r in sorted(
        pick.items(), key=lambda kv: (list(ROBOTS).index(kv[0][0]), kv[0][1] != "MAPPO")
    ):
        sps = r["steps_per_sec_all_seeds_median"]
        mappo = pick[(env, "MAPPO")]["steps_per_sec_all_seeds_median"]
        rows.append(
            [
                *stamp([r]),
                env,
                method + (" M = 1" if r.get("samples") == 1 else ""),
                f"{sps:,.0f}",
                f"{sps / mappo:.2f}",
                f"{r['compile_s']:.1f}",
                f"{r['wall_s']:.1f}",
            ]
        )
    return md(
        ["env", "method", "env-steps/s (all 5 seeds)", "× MAPPO", "chunk compile s", "wall s"], rows
    )


PHASES = ("collect", "prepare", "model fit", "credit", "actor", "critic")


def phase_profile(recs: list[Record]) -> str:
    """profiler.py --by phase: per results file, its latest record of the trainer's code."""
    need(recs, "env n_envs rollout_length samples ppo_minibatches phases_s sum_s iteration_s")
    rows = []
    for r in latest(kept(recs), lambda r: r["_file"]).values():
        ph, total = r["phases_s"], r["sum_s"]
        raw = r.get("raw_stepping_s")
        m = "exact" if r["samples"] == 0 else f"M = {r['samples']}"
        rows.append(
            [
                *stamp([r]),
                f"{r['env']}, {r['n_envs']} × {r['rollout_length']}, {m}",
                str(r["ppo_minibatches"]),
                *(f"{1e3 * ph[p]:.2f} ({100 * ph[p] / total:.1f} %)" for p in PHASES),
                f"{1e3 * total:.2f} / {1e3 * r['iteration_s']:.2f}",
                "n/a" if raw is None else f"{1e3 * raw:.2f}",
            ]
        )
    return md(
        ["env, E × T, credit", "PPO minibatches", *PHASES, "sum / fused iteration", "raw stepping"],
        rows,
    )


def collect_profile(recs: list[Record]) -> str:
    """profiler.py --by stage: ms per stage, the latest per robot and env count."""
    need(recs, "env n_envs rollout_length rounds stages_s ratio_to_raw")
    rows = []
    for r in latest(recs, lambda r: (r["env"], r["n_envs"], r["rollout_length"])).values():
        st = r["stages_s"]
        rows.append(
            [
                *stamp([r]),
                f"{r['env']}, {r['n_envs']} × {r['rollout_length']}",
                str(r["rounds"]),
                *(f"{1e3 * v:.2f}" for v in st.values()),
                f"{r['ratio_to_raw']['collect']:.2f}",
            ]
        )
    stages = list(recs[-1]["stages_s"])
    return md(["env, E × T", "rounds", *stages, "collect × raw"], rows)


KERNEL_PHASES = {
    "model fit": "model fit (f_s, f_r)",
    "actor": "actor (PPO)",
    "iteration": "fused iteration",
}


def _steps(phase: str, steps: int) -> str:
    if phase == "iteration":
        return ""
    if phase in ("raw stepping", "collect"):
        return f"{steps} env steps"
    return f"{steps} Adam steps" if steps > 1 else str(steps)


def _kernels(p: Record) -> str:
    per = p["kernels_per_step"]
    if p["steps"] == 1:
        return f"{p['kernels']:,}"
    return f"{p['kernels']:,} ({per:,.0f})" if per >= 10 else f"{p['kernels']:,} ({per:.1f})"


def kernel_profile(recs: list[Record]) -> str:
    """profiler.py --by kernel: per phase, each robot's latest profile of the trainer's code."""
    need(recs, "env phases")
    pick = list(latest(kept(recs), lambda r: r["env"]).values())
    head = ["phase", "sequential steps"]
    for r in pick:
        name = ROBOTS.get(r["env"], r["env"])
        head += [f"{name} ms", f"{name} kernels (per step)", f"{name} busy"]
    rows = []
    for phase, p0 in pick[0]["phases"].items():
        row = [*stamp(pick), KERNEL_PHASES.get(phase, phase), _steps(phase, p0["steps"])]
        for r in pick:
            p = r["phases"][phase]
            row += [f"{p['wall_ms']:.2f}", _kernels(p), f"{p['busy_share']:.2f}"]
        rows.append(row)
    return md(head, rows)


def fit_steps(recs: list[Record]) -> str:
    """fit_steps.py: µs per optimizer step both ways, the latest per robot and fit (the fits
    the trainer runs as kernels; records with a `commit` are kernels it left)."""
    need(recs, "env partition fit steps xla_us_per_step pallas_us_per_step speedup")
    mine = (r for r in recs if "commit" not in r and r["fit"] in ("actor", "critic"))
    rows = []
    for r in latest(mine, lambda r: (r["env"], r["fit"])).values():
        k = r.get("kernels") or {}

        def cell(side: str, r: Record = r, k: dict = k) -> str:
            per = k.get(side, {}).get("kernels_per_step")
            return f"{r[side + '_us_per_step']:.1f} ({'n/a' if per is None else f'{per:.1f}'})"

        rows.append(
            [
                *stamp([r]),
                robot(r),
                {"actor": "actors' PPO"}.get(r["fit"], r["fit"]),
                str(r["steps"]),
                cell("xla"),
                cell("pallas"),
                f"{r['speedup']:.2f} ×",
            ]
        )
    return md(
        [
            "robot",
            "fit",
            "steps",
            "XLA µs / step (kernels)",
            "Pallas µs / step (kernels)",
            "speed-up",
        ],
        rows,
    )


COST_COLUMNS = [
    ("shared", "shared"),
    ("M = 1", "model-1"),
    ("M = 3", "model-3"),
    ("M = 5", "model-5"),
    ("exact", "model-0"),
]


def cost_growth(recs: list[Record]) -> str:
    """cost_growth.py: ms per iteration per partition and method (coalition values/state)."""
    need(recs, "partition n_agents method seconds_per_iteration coalitions_per_state")
    cells = latest(recs, lambda r: (r["partition"], r["method"].split("+")[0]))
    rows = []
    for part in sorted({p for p, _ in cells}, key=lambda p: cells[(p, "shared")]["n_agents"]):
        rs = [cells.get((part, m)) for _, m in COST_COLUMNS]
        shown = [r for r in rs if r]
        row = [*stamp(shown), part, str(shown[0]["n_agents"])]
        for r in rs:
            ms = "" if r is None else f"{1e3 * r['seconds_per_iteration']:.1f}"
            k = r and r["coalitions_per_state"]
            row.append(f"{ms} ({k})" if k else ms)
        rows.append(row)
    return md(["partition", "agents", *(c[0] for c in COST_COLUMNS)], rows)


ENV_COUNT_ROWS = [
    ("raw", "raw"),
    ("shared+pallas", "shared+pallas (MAPPO)"),
    ("model-1+pallas", "model-1+pallas (MB-Shapley)"),
]


def env_counts(recs: list[Record]) -> str:
    """compare.py against the env count: env-steps/s (× raw), each robot's last run."""
    need(recs, "run env n_envs method steps_per_sec ratio_to_raw")
    run = last_run(recs, lambda r: r["env"])
    counts = sorted({r["n_envs"] for r in run})
    rows = []

    def cell(r: Record | None) -> str:
        if r is None:
            return ""
        ratio = "" if r["method"] == "raw" else f" ({r['ratio_to_raw']:.2f})"
        return f"{r['steps_per_sec']:,.0f}{ratio}"

    for (env,), rs in _grouped(run, "env"):
        for method, label in ENV_COUNT_ROWS:
            by_n = {r["n_envs"]: r for r in rs if r["method"] == method}
            cells = [cell(by_n.get(n)) for n in counts]
            rows.append([*stamp(by_n.values()), ROBOTS.get(env, env), label, *cells])
    return md(["robot", "method", *(f"{n:,} envs" for n in counts)], rows)


def scaling(recs: list[Record]) -> str:
    """scaling.py: env-steps/s and efficiency per device count."""
    need(recs, "devices n_envs steps_per_sec efficiency")
    return md(
        ["devices", "n_envs", "env-steps/s", "efficiency"],
        [
            [
                *stamp([r]),
                str(r["devices"]),
                str(r["n_envs"]),
                f"{r['steps_per_sec']:,.0f}",
                f"{r['efficiency']:.2f}",
            ]
            for r in latest(recs, lambda r: (r["card"], r["scaling"], r["devices"])).values()
        ],
    )


METHOD_NAMES = {
    "mappo": "MAPPO", "brax-ppo": "Brax PPO", "best": "best credit",
    "model": "MB-Shapley share-out",
}  # fmt: skip


PHYSICS_NAMES = {"jax": "MJX-JAX", "warp": "MJX-Warp"}
TIME_TO_SCORE_HEAD = ["env", "method", "physics", "envs / seed", "seeds", "target",
                      "target return", "seconds (compile)"]  # fmt: skip


def time_to_score(recs: list[Record]) -> str:
    """time_to_score.py: seconds to each target per robot, method and physics implementation."""
    need(recs, "env method n_envs seeds target target_return seconds compile_s")
    rows = []
    impl = lambda r: r.get("physics_impl", "jax")  # noqa: E731
    for r in latest(recs, lambda r: (r["env"], r["method"], impl(r), r["target"])).values():
        s = "not reached" if r["seconds"] is None else f"{r['seconds']:.0f}"
        rows.append(
            [
                *stamp([r]),
                r["env"],
                METHOD_NAMES.get(r["method"], r["method"]),
                PHYSICS_NAMES[impl(r)],
                str(r["n_envs"]),
                str(r["seeds"]),
                r["target"],
                f"{r['target_return']:.0f}",
                f"{s} ({r['compile_s']:.0f})",
            ]
        )
    return md(TIME_TO_SCORE_HEAD, rows)


def trainer_physics_impl(recs: list[Record]) -> str:
    """trainer_throughput.py --physics-impl: the trainer and raw stepping on MJX-JAX and
    MJX-Warp, per device call (`call`), robot, env count and method (THROUGHPUT_COLUMNS' names)."""
    need(recs, "call env n_envs method physics_impl steps_per_sec raw_steps_per_sec xla_flags")
    fields = ("call", "env", "n_envs", "method", "physics_impl", "xla_flags")
    cells = latest(recs, lambda r: tuple(r[k] for k in fields))
    names = {method: header for header, method, *_ in THROUGHPUT_COLUMNS}
    rate = lambda r, k: f"{r[k]:,.0f}"  # noqa: E731
    rows = []
    for (call, env, n, method, impl, flags), wp in cells.items():
        jx = cells.get((call, env, n, method, "jax", ""))
        if impl != "warp" or jx is None:
            continue
        rows.append([
            *stamp([jx, wp]), ROBOTS.get(env, env), f"{n:,}",
            names.get(method, method) + (f" (`{flags}`)" if flags else ""),
            rate(jx, "raw_steps_per_sec"), rate(wp, "raw_steps_per_sec"),
            rate(jx, "steps_per_sec"), rate(wp, "steps_per_sec"),
            f"{wp['steps_per_sec'] / jx['steps_per_sec']:.2f}",
        ])  # fmt: skip
    head = ["robot", "envs", "method", "raw, JAX", "raw, Warp", "trainer, JAX", "trainer, Warp",
            "trainer Warp / JAX"]  # fmt: skip
    return md(head, rows)


def physics_impl(recs: list[Record]) -> str:
    """physics_impl.py: MJX-JAX against MJX-Warp per robot and env count."""
    need(recs, "env impl n_envs env_steps_per_s")
    cells = latest(recs, lambda r: (r["env"], r["n_envs"], r["impl"]))
    rows = []
    for env, n in dict.fromkeys((e, n) for e, n, _ in cells):
        jx, wp = cells.get((env, n, "jax")), cells.get((env, n, "warp"))
        rate = [("" if r is None else f"{r['env_steps_per_s']:,.0f}") for r in (jx, wp)]
        ratio = f"{wp['env_steps_per_s'] / jx['env_steps_per_s']:.1f}" if jx and wp else ""
        rows.append([*stamp(r for r in (jx, wp) if r), env, str(n), *rate, ratio])
    return md(["env", "envs", "MJX-JAX env-steps/s", "MJX-Warp env-steps/s", "Warp / JAX"], rows)


def brax_ppo(recs: list[Record]) -> str:
    """brax_ppo.py: Brax PPO's own env-steps/s (`training/sps`), with evaluation counted, and
    its first evaluation and first epoch (compile included), per robot, physics and size."""
    need(recs, "env physics n_envs batch_size num_minibatches num_evals steps_per_sec")
    cells = latest(recs, lambda r: (r["card"], r["env"], r["physics"], r["n_envs"]))
    rows = []
    for r in cells.values():
        run = (f"{ROBOTS.get(r['env'], r['env'])}, {r['physics']} physics "
               f"({r['solver_iterations']} / {r['ls_iterations']}), {r['n_envs']} envs, "
               f"batch {r['batch_size']} × {r['num_minibatches']}, {r['num_evals']} evals")  # fmt: skip
        first = "" if r["first_eval_s"] is None else f"{r['first_eval_s']:.0f} s / "
        rows.append([*stamp([r]), run, f"{r['steps_per_sec']:,.0f}",
                     f"{r['wall_steps_per_sec']:,.0f}", f"{first}{r['first_epoch_s']:.1f} s"])  # fmt: skip
    return md(["run", "env-steps/s (`training/sps`)", "counting evaluation",
               "first eval / first epoch"], rows)  # fmt: skip


def _runs(recs: list[Record], method: str, envs: tuple[str, ...]) -> dict:
    """{(env, n_envs): record} of `method`'s records of `envs`, each robot's last run."""
    run = last_run([r for r in recs if r["env"] in envs], lambda r: r["env"])
    return {(r["env"], r["n_envs"]): r for r in run if r["method"] == method}


def _by_count(values: dict, envs: tuple[str, ...]) -> str:
    """ "Ant 0.80 / 0.74 × at 1024 / 4096 envs, HalfCheetah …" of {(env, n): ratio}."""
    parts = []
    for env in envs:
        ns = sorted(n for e, n in values if e == env)
        ratios = " / ".join(f"{values[(env, n)]:.2f}" for n in ns)
        parts.append(f"{ROBOTS[env]} {ratios} × at {' / '.join(f'{n:,}' for n in ns)} envs")
    return ", ".join(parts)


def _holds(ok: dict) -> str:
    """ "**yes**", "**no**", or "**yes** but Ant at 16,384 / 65,536 envs" of {(env, n): bool}."""
    if all(ok.values()):
        return "**yes**"
    if not any(ok.values()):
        return "**no**"
    failing: dict[str, list[str]] = {}
    for (e, n), v in ok.items():
        if not v:
            failing.setdefault(ROBOTS[e], []).append(f"{n:,}")
    return "**yes** but " + "; ".join(f"{e} at {' / '.join(ns)} envs" for e, ns in failing.items())


FIGURE1_CELLS = (("halfcheetah", 4096), ("ant", 4096), ("halfcheetah", 16384), ("ant", 16384))
ENV_COUNT_ROBOTS = ("ant", "halfcheetah")


def targets(recs: list[Record]) -> str:
    """The targets, each read from its table's records: MB-Shapley's ratios to raw stepping,
    Brax PPO and MAPPO (compare.py), the credit phase's share of an iteration (profiler.py),
    exact credit against plain MLP evaluations (semivalue_kernels.py), the solver's speed-up
    (env_throughput.py)."""
    by_file: dict[str, list[Record]] = {}
    for r in recs:
        by_file.setdefault(r["_file"], []).append(r)
    fig = by_file["trainer_throughput_fit_kernels_gpu.json"]
    counts = by_file["trainer_throughput_envcounts_gpu.json"]
    rows = []

    run = last_run(fig, lambda r: (r["env"], r["n_envs"]))
    got = {(r["env"], r["n_envs"]): r for r in run if r["method"] == "model-1+pallas"}
    fig_recs = [got[c] for c in FIGURE1_CELLS]
    raw = {c: got[c]["ratio_to_raw"] for c in FIGURE1_CELLS}
    brax = {c: got[c]["ratio_to_brax_ppo"] for c in FIGURE1_CELLS}
    for target, values, floor in (
        ("MB-Shapley M = 1 ≥ 0.85 × raw stepping at figure 1's settings", raw, 0.85),
        ("MB-Shapley ≥ 1.0 × Brax PPO, identical physics and env count", brax, 1.0),
    ):
        reading = (f"4096 envs: {values[FIGURE1_CELLS[0]]:.2f} × (HalfCheetah), "
                   f"{values[FIGURE1_CELLS[1]]:.2f} × (Ant); 16384: {values[FIGURE1_CELLS[2]]:.2f} ×, "
                   f"{values[FIGURE1_CELLS[3]]:.2f} × (with the Pallas fit kernels)")  # fmt: skip
        rows.append([*stamp(fig_recs), target, reading,
                     _holds({c: v >= floor for c, v in values.items()}), "Trainer throughput"])  # fmt: skip
    mb = _runs(counts, "model-1+pallas", ENV_COUNT_ROBOTS)
    mappo = _runs(counts, "shared+pallas", ENV_COUNT_ROBOTS)
    to_raw = {c: r["ratio_to_raw"] for c, r in mb.items()}
    to_mappo = {c: r["steps_per_sec"] / mappo[c]["steps_per_sec"] for c, r in mb.items()}
    for target, values, floor in (
        ("MB-Shapley ≥ 0.70 × raw stepping", to_raw, 0.70),
        ("MB-Shapley within 15 % of MAPPO", to_mappo, 0.85),
    ):
        ok = dict(sorted({c: v >= floor for c, v in values.items()}.items()))
        rows.append([*stamp(mb.values()), target,
                     _by_count(values, ENV_COUNT_ROBOTS), _holds(ok), "Cost against the env count"])  # fmt: skip
    (ph,) = latest(kept(by_file["phase_profile_gpu.json"]), lambda r: r["_file"]).values()
    share = ph["phases_s"]["credit"] / ph["sum_s"]
    m = "exact" if ph["samples"] == 0 else f"M = {ph['samples']}"
    rows.append([*stamp([ph]), "credit phase ≤ 15 % of an iteration",
                 f"{100 * share:.1f} % ({ROBOTS[ph['env']]}, {ph['n_envs']} envs, {m})",
                 "**yes**" if share <= 0.15 else "**no**", "One iteration by phase"])  # fmt: skip
    sv = latest(by_file["semivalue_kernels_gpu.json"] + by_file["semivalue_kernels_bf16_gpu.json"],
                lambda r: (r["dtype"], r["n"], r["samples"]))  # fmt: skip
    pairs = [(d, n, sv[(d, n, 0)]["seconds"] / sv[(d, n, "plain")]["seconds"])
             for d, n, m in sv if m == "plain" and (d, n, 0) in sv]  # fmt: skip
    reading = "; ".join(f"{DTYPES[d]} n = {n}: {x:.3f} ×" for d, n, x in pairs)
    sv_recs = [sv[(d, n, m)] for d, n, _ in pairs for m in (0, "plain")]
    rows.append([*stamp(sv_recs), "exact semivalue kernels ≤ 1.02 × the time of the plain MLP evaluations",
                 f"exact credit / plain MLPs: {reading}",
                 "**yes**" if all(x <= 1.02 for *_, x in pairs) else "**no**",
                 "Semivalue kernels"])  # fmt: skip
    speed = latest(by_file["env_throughput_cpu.json"],
                   lambda r: (r["env"], r["solver_iterations"], r["ls_iterations"], r["n_envs"]))  # fmt: skip
    before, after = speed[("halfcheetah", 4, 50, 16)], speed[("halfcheetah", 2, 4, 16)]
    rows.append([*stamp([before, after]), "the biggest speedup, before and after on one card",
                 f"physics solver 4 / 50 → 2 / 4: raw stepping {before['steps_per_sec']:,.0f} → "
                 f"{after['steps_per_sec']:,.0f} env-steps/s at 16 envs "
                 f"({after['steps_per_sec'] / before['steps_per_sec']:.1f} ×)",
                 "measured", "Raw env stepping"])  # fmt: skip
    lines = [md(["target", "latest reading", "holds?", "section"], rows).rstrip("\n")]
    per_iter = {c: r["seconds_per_iteration"] for c, r in mb.items()}
    per_iter_mappo = {c: r["seconds_per_iteration"] for c, r in mappo.items()}
    a, h = ("ant", 4096), ("halfcheetah", 4096)
    allow = {c: 1e3 * per_iter[c] * to_raw[c] / 0.85 for c in (a, h)}
    lines += [
        "",
        f"At 4096 envs 0.85 × raw allows {allow[a]:.1f} ms (Ant) and {allow[h]:.1f} ms "
        f"(HalfCheetah) per iteration; MAPPO with the kernels takes {1e3 * per_iter_mappo[a]:.1f} "
        f"and {1e3 * per_iter_mappo[h]:.1f}, MB-Shapley {1e3 * per_iter[a]:.1f} and "
        f"{1e3 * per_iter[h]:.1f}: trimming the model fit and credit "
        f"({1e3 * (per_iter[a] - per_iter_mappo[a]):.1f} and "
        f"{1e3 * (per_iter[h] - per_iter_mappo[h]):.1f} ms over MAPPO) cannot reach it alone.",
    ]
    return "\n".join(lines) + "\n"


def _from(write: Callable[[list[Record]], str], *names: str) -> Callable[[], str]:
    return lambda: write(records(*names))


SPECS = {  # marker name -> (writer, its results files)
    "bench-env-stepping": (env_stepping, "env_throughput_cpu.json", "env_throughput_gpu.json"),
    "bench-semivalue-kernels": (
        semivalue_kernels,
        "semivalue_kernels_cpu.json",
        "semivalue_kernels_gpu.json",
        "semivalue_kernels_bf16_gpu.json",
    ),
    "bench-trainer-throughput": (trainer_throughput, "trainer_throughput_fit_kernels_gpu.json"),
    "bench-suite-throughput": (throughput_per_call, "trainer_throughput_suite_gpu.json"),
    "bench-training-10m": (training_10m, "training_10m_gpu.json"),
    "bench-phase-profile": (phase_profile, "phase_profile_gpu.json", "phase_profile_cpu.json"),
    "bench-collect-profile": (collect_profile, "collect_profile_gpu.json"),
    "bench-kernel-profile": (kernel_profile, "kernel_profile_gpu.json"),
    "bench-fit-steps": (fit_steps, "fit_steps_gpu.json"),
    "bench-cost-growth": (cost_growth, "cost_growth_figure1_gpu.json"),
    "bench-env-counts": (env_counts, "trainer_throughput_envcounts_gpu.json"),
    "bench-scaling": (scaling, "scaling_cpu.json"),
    "bench-time-to-score": (time_to_score, "time_to_score.json"),
    "bench-time-to-score-warp": (time_to_score, "time_to_score_warp.json"),
    "bench-physics-impl": (physics_impl, "physics_impl_gpu.json"),
    "bench-trainer-physics-impl": (
        trainer_physics_impl,
        "trainer_throughput_physics_impl_gpu.json",
    ),
    "bench-brax-ppo-cpu": (brax_ppo, "brax_ppo_cpu.json"),
    "bench-targets": (
        targets,
        "trainer_throughput_fit_kernels_gpu.json",
        "trainer_throughput_envcounts_gpu.json",
        "phase_profile_gpu.json",
        "semivalue_kernels_gpu.json",
        "semivalue_kernels_bf16_gpu.json",
        "env_throughput_cpu.json",
    ),
}
TABLES = {name: (README, _from(write, *files)) for name, (write, *files) in SPECS.items()}
