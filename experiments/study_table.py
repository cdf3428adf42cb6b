"""Every run of a scale in one table per robot, each method against MAPPO on the same settings.

    python experiments/study_table.py experiments/results/*.json --scale paper
    python experiments/study_table.py experiments/results/solver_*_cpu.json --scale proxy \
        --out experiments/results/study_proxy.json

A row is one method: the runs (of any input file) with the same label up to a " base seed K"
suffix, robot and settings, their seeds pooled; a base seed run again (on another card: other
float rounding; on the same one: another run of the same program) is a replicate of the same
seeds, not new seeds, so it starts a second row of that method. Settings are every
TrainConfig field that is not the credit's (`CREDIT_FIELDS`) or bookkeeping (`IGNORED_FIELDS`);
the column "settings" lists those that differ from both the scale's batch and step count and
TrainConfig's defaults.
Its MAPPO is the run of `credit=shared` with the same robot and settings, restricted to the base
seeds the row has (so both sides ran on the same seeds); p is the one-sided Mann–Whitney
probability that MAPPO's seeds rank at least as low as they do if the row's method were no better
(small p: the row is higher), exact up to 100,000 splits of the pooled seeds, else from that
many random ones. Final return and AUC are plot_figures.py's (mean of the last 10 % of log
points; mean over all).
A run counts once it logged its scale's steps, whatever its status (one stopped after its last
log point has all its data). A run recorded twice (the same robot and per-seed returns, in two
files or under two labels) counts once, under the label met first.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from plot_figures import BASE_SEED, run_card, seed_scores  # noqa: E402
from scales import SCALES as RUN_SCALES  # noqa: E402
from scales import scale_sizes  # noqa: E402

from mbca_jax.config import FIELD_GROUPS, TrainConfig, renamed  # noqa: E402
from mbca_jax.envs import solver_defaults  # noqa: E402

# What makes a credit method; a MAPPO run differs from the row's method only in these: the
# config's credit group, and the advantage normalisation's scope (which splits credit shares).
CREDIT_FIELDS = frozenset(FIELD_GROUPS["credit"]) | {"adv_norm_scope"}
# Not settings of the learning problem: the base seed, logging, checkpoints, the step cap
# (runs stop at their rollout multiple), the seed count, and how the fits' optimizer steps are
# compiled (`fit_kernels`: the same arithmetic in another summation order; a record made
# before the field existed reads as its default).
IGNORED_FIELDS = frozenset(
    {
        "seed",
        "num_seeds",
        "out",
        "checkpoint_every",
        "keep_checkpoints",
        "iterations_per_chunk",
        "fit_kernels",
    }
)


def _batch(scale: str, num_minibatches: int, env: str | None = None) -> dict:
    """`run_figure.py --scale`'s batch and step count (robot `env`'s own where it has one),
    with the PPO minibatch count it makes."""
    sizes = RUN_SCALES[scale] if env is None else scale_sizes(scale, env)
    return {
        **{k: sizes[k] for k in ("num_envs", "rollout_length", "total_steps")},
        "num_minibatches": num_minibatches,
    }


# Each scale's batch and step count, the smallest env steps per seed of its runs, and whether a
# run of another env count belongs to it (paper: 10 M env steps per seed define it, the batch is
# one of the settings; the smaller scales are told apart by their batch).
_RUN_SCALE = {"paper": ("gpu", 32), "proxy": ("proxy", 32), "cpu": ("cpu", 4)}  # run_figure's
SCALES = {
    "paper": (_batch(*_RUN_SCALE["paper"]), 10_000_000, True),
    "proxy": (_batch(*_RUN_SCALE["proxy"]), 500_000, False),
    "cpu": (_batch(*_RUN_SCALE["cpu"]), 100_000, False),
}
# TrainConfig's defaults as a stored run reads them: records store the config as it ran
# (`TrainConfig.resolved`), so a record that names no physics implementation ran on MJX-JAX.
DEFAULTS = {f.name: f.default for f in dataclasses.fields(TrainConfig)} | {"physics_impl": "jax"}


def _hashable(v: object) -> object:
    return tuple(_hashable(x) for x in v) if isinstance(v, (list, tuple)) else v


def run_config(result: dict, run: dict) -> dict:
    """A stored run's whole config: today's defaults for fields newer than the run, the
    result's env, the run's fields under today's names (`config.renamed`)."""
    return {**DEFAULTS, "env": result["env"], **renamed(run["config"])}


def settings(config: dict) -> tuple[tuple[str, object], ...]:
    """The run's learning settings (defaults filled in for fields newer than the run; an
    automatic PPO minibatch count, 0, as the count it makes at the run's batch)."""
    full = {**DEFAULTS, **config}
    if not full["solver_iterations"]:  # the robot's own, as the run ran it
        full["solver_iterations"] = solver_defaults(full["env"])["solver_iterations"]
    if not full["num_minibatches"]:
        batch = dataclasses.replace(
            TrainConfig(), num_envs=full["num_envs"], rollout_length=full["rollout_length"]
        )
        full["num_minibatches"] = batch.ppo_minibatches
    return tuple(
        (k, _hashable(full[k]))
        for k in sorted(DEFAULTS)
        if k not in CREDIT_FIELDS and k not in IGNORED_FIELDS
    )


def mann_whitney_greater(x: list[float], y: list[float], max_splits: int = 100_000) -> float:
    """One-sided p = P(U >= U_obs) of the Mann–Whitney U of x over y under the null of
    exchangeability (every split of the pooled values equally likely; ties count half): exact
    over all splits when there are at most `max_splits`, else over that many random ones."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) == 0 or len(y) == 0:
        return float("nan")
    pooled = np.concatenate([x, y])

    def u(idx: tuple[int, ...]) -> float:
        a = pooled[list(idx)]
        b = np.delete(pooled, list(idx))
        return float((a[:, None] > b[None]).sum() + 0.5 * (a[:, None] == b[None]).sum())

    observed = u(tuple(range(len(x))))
    if math.comb(len(pooled), len(x)) <= max_splits:
        splits = itertools.combinations(range(len(pooled)), len(x))
    else:
        rng = np.random.default_rng(0)
        splits = (tuple(rng.permutation(len(pooled))[: len(x)]) for _ in range(max_splits))
    hits = [u(s) >= observed - 1e-9 for s in splits]
    return sum(hits) / len(hits)


def _row_key(groups: dict, key: tuple, seed: int, card: str, file: str) -> tuple:
    """The key of the row a run of `key` joins: of the rows whose base `seed` is unrun, one
    with runs from the same `file`, else from the same `card`, else the first; a new one when
    every row has run it (a seed run again, on any card, is a replicate row)."""
    free = []
    for replica in itertools.count():
        row = groups.get((*key, replica))
        if row is None:
            break
        if seed not in row["by_base_seed"]:
            free.append((file not in row["files"], card not in row["cards"], replica))
    return (*key, min(free)[2] if free else replica)


def load_rows(paths: list[str], scale: str) -> list[dict]:
    """One row per method and settings, base seeds pooled, of the runs at `scale`."""
    batch, min_steps, any_batch = SCALES[scale]
    groups: dict[tuple, dict] = {}
    seen: set[tuple] = set()
    for path in paths:
        with open(path) as f:
            result = json.load(f)
        if not isinstance(result, dict) or "runs" not in result:
            continue  # a Brax reference list, or another kind of file
        for run in result["runs"]:
            if "config" not in run or "label" not in run:
                continue  # not a trainer run (credit_fidelity.py's records)
            if not run.get("metrics"):
                continue
            cfg = run_config(result, run)
            other_batch = cfg["num_envs"] != batch["num_envs"] and not any_batch
            if other_batch or run["metrics"][-1]["env_steps"] < min_steps:
                continue
            final, auc = seed_scores(run["metrics"])
            label = BASE_SEED.sub("", run["label"])
            once = (result["env"], tuple(np.round(final, 6)), tuple(np.round(auc, 6)))
            if once in seen:
                continue
            seen.add(once)
            card = run_card(run, result)
            key = (result["env"], label, settings(cfg))
            row = groups.setdefault(
                _row_key(groups, key, cfg["seed"], card, os.path.basename(path)),
                {
                    "env": result["env"],
                    "method": label,
                    "credit": cfg["credit"],
                    "settings": key[2],
                    "cards": [],
                    "files": [],
                    "by_base_seed": {},
                },
            )
            if card not in row["cards"]:
                row["cards"].append(card)
            if os.path.basename(path) not in row["files"]:
                row["files"].append(os.path.basename(path))
            base = row["by_base_seed"].setdefault(
                cfg["seed"], {"card": card, "final": [], "auc": []}
            )
            base["final"] += final.tolist()
            base["auc"] += auc.tolist()
    rows = list(groups.values())
    for row in rows:
        row.update(pooled(row, sorted(row["by_base_seed"])))
    for row in rows:
        row.update(against_mappo(row, rows))
    return rows


def pooled(row: dict, bases: list[int]) -> dict[str, list[float]]:
    """The row's per-seed final returns and AUCs over `bases`, in that order."""
    by = row["by_base_seed"]
    return {k: [v for b in bases for v in by[b][k]] for k in ("final", "auc")}


def against_mappo(row: dict, rows: list[dict]) -> dict:
    """MAPPO's seeds on the row's robot, settings and base seeds, and the two p values; of
    several such MAPPO rows, one that ran on a card of the row's comes first, and of those one
    from a file of the row's (a replicate's MAPPO is the one run beside it)."""
    if row["credit"] == "shared":
        return {"mappo": None, "p_final": None, "p_auc": None}
    nearest_first = sorted(
        rows,
        key=lambda other: (
            not set(other["cards"]) & set(row["cards"]),
            not set(other["files"]) & set(row["files"]),
        ),
    )
    for other in nearest_first:
        if other["credit"] != "shared" or other["env"] != row["env"]:
            continue
        if other["settings"] != row["settings"]:
            continue
        bases = [b for b in sorted(row["by_base_seed"]) if b in other["by_base_seed"]]
        if not bases:
            continue
        mine, theirs = pooled(row, bases), pooled(other, bases)
        return {
            "mappo": other["method"],
            "mappo_final": float(np.mean(theirs["final"])),
            "n": (len(mine["final"]), len(theirs["final"])),
            "p_final": mann_whitney_greater(mine["final"], theirs["final"]),
            "p_auc": mann_whitney_greater(mine["auc"], theirs["auc"]),
        }
    return {"mappo": None, "p_final": None, "p_auc": None}


def differs(row: dict, scale: str) -> str:
    """The row's settings that are neither the scale's batch nor TrainConfig's defaults (for
    the row's robot: its own solver iterations)."""
    batch = _batch(*_RUN_SCALE[scale], env=row["env"])
    defaults = {**DEFAULTS, **solver_defaults(row["env"])}
    out = []
    for k, v in row["settings"]:
        if k == "env" or v == batch.get(k, _hashable(defaults[k])):
            continue
        out.append(f"{k}={list(v) if isinstance(v, tuple) else v}")
    return " ".join(out)


def table(rows: list[dict], env: str, scale: str) -> str:
    """One robot's rows as markdown, each settings block with its MAPPO first."""
    head = (
        f"| {env}, {scale} scale | settings | card | seeds | final return | per seed | AUC "
        "| MAPPO's final on its seeds | p (final / AUC) |\n|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in sorted(
        (r for r in rows if r["env"] == env),
        key=lambda r: (differs(r, scale), r["credit"] != "shared", r["method"]),
    ):
        vs, p = "", ""
        if r["p_final"] is not None:
            vs = f"{r['mappo_final']:.1f} ({r['n'][1]} seeds)"
            p = f"{r['p_final']:.3f} / {r['p_auc']:.3f}"
        lines.append(
            f"| {r['method']} | {differs(r, scale)} | {', '.join(r['cards'])} | {len(r['final'])} "
            f"| {np.mean(r['final']):.1f} ± {np.std(r['final']):.1f} "
            f"| {', '.join(f'{v:.0f}' for v in r['final'])} | {np.mean(r['auc']):.1f} | {vs} | {p} |"
        )
    return head + "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("paths", nargs="+", help="run_figure.py result files")
    ap.add_argument("--scale", choices=sorted(SCALES), default="paper")
    ap.add_argument("--out", help="write the rows as JSON here")
    args = ap.parse_args()
    missing = [p for p in args.paths if not os.path.isfile(p)]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    rows = load_rows(args.paths, args.scale)
    if not rows:
        ap.error(f"no completed {args.scale}-scale runs in {', '.join(args.paths)}")
    for env in sorted({r["env"] for r in rows}):
        print(table(rows, env, args.scale))
    if args.out:
        keep = ("env", "method", "credit", "cards", "files", "final", "auc", "mappo")
        keep += ("mappo_final", "p_final", "p_auc")
        with open(args.out, "w") as f:
            json.dump(
                [{**{k: r.get(k) for k in keep}, "settings": differs(r, args.scale)} for r in rows],
                f,
                indent=1,
            )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
