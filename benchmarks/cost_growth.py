"""How the cost of mbca_jax's model credit grows: seconds per training iteration (collect, model
fit, credit, PPO, critic; `trainer_throughput.measure`) against the number of agents (Ant
2x4, 4x2, 8x1: 2, 4, 8 agents), against the samples M per agent (1, 3, 5) and exact (M = 0,
all 2^n coalitions), with `shared` (MAPPO, no credit) as the floor. Writes JSON and a PNG.

    python benchmarks/cost_growth.py --reuse benchmarks/results/trainer_throughput.json  # GPU
    python benchmarks/cost_growth.py --n-envs 16 \\
        --reuse benchmarks/results/trainer_throughput_cpu.json                         # CPU

Coalition values per state: 2·n·M sampled, 2^n exact (Ant 2x4: 4, 4x2: 16, 8x1: 256).
`--fit-kernels pallas` times every method with the actors' and critic's steps as Pallas kernels
(method names "model-1+pallas", ...). `--reuse FILE` takes points that FILE already holds
(compare.py's Ant 8x1 records: same card, env, partition, env count, method, rollout length,
iterations per chunk and model minibatch size) instead of measuring them again; a point --out
already holds for this card is not measured again either; `--deadline-s` skips points that
would not finish in time, as in compare.py.

Against the env count, from one compare.py run (raw stepping and the trainer back to back):

    python benchmarks/compare.py --envs ant --n-envs 1024,4096,16384,65536 --no-brax \
        --no-brax-default --methods shared+pallas,model-1+pallas \
        --out benchmarks/results/trainer_throughput_envcounts_gpu.json
    python benchmarks/cost_growth.py --env-counts benchmarks/results/trainer_throughput_envcounts_gpu.json

prints env-steps/s and × raw per env count and method, and plots both
(`cost_growth_env_counts_<env>_gpu.png` beside --out; `_cpu` for a CPU's records).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from typing import Any

import jax

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import compare  # noqa: E402
import trainer_throughput as tt  # noqa: E402

from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.envs.build import from_config  # noqa: E402
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402

PARTITIONS = ("2x4", "4x2", "8x1")
METHODS = ("shared", "model-1", "model-3", "model-5", "model-0")  # without tt.PALLAS
MATCH = ("card", "env", "partition", "n_envs", "method", "rollout_length")
MATCH_CFG = ("seeds", "iterations_per_chunk", "model_minibatch_size", "ppo_minibatches")


def reusable(records: list[dict[str, Any]], want: dict[str, Any]) -> dict[str, Any] | None:
    """The last record of `records` measuring the same point as `want`."""
    keys = MATCH + MATCH_CFG
    hits = [
        r
        for r in records
        if all(r.get(k) == want[k] for k in keys) and r.get("steps_per_sec") and "error" not in r
    ]
    return hits[-1] if hits else None


def config(
    env: str, partition: str, n_envs: int, method: str, args: argparse.Namespace
) -> TrainConfig:
    """The TrainConfig a point times."""
    base = tt.base_config(
        env,
        n_envs,
        partition,
        args.rollout_length,
        args.iterations,
        args.model_minibatch_size,
        num_minibatches=args.num_minibatches,
    )
    return tt.method_config(base, method)


def point(
    cfg: TrainConfig, want: dict[str, Any], args: argparse.Namespace, old: list[dict[str, Any]]
) -> dict[str, Any]:
    """One point of `cfg` (`want`: its record without measurements): reused from `old` when
    it holds it, else measured."""
    n_agents = from_config(cfg).n_agents
    hit = reusable(old, want)
    if hit:
        rec = {**hit, "reused_from": os.path.basename(args.reuse)}
    else:
        try:
            rec = {**want, **tt.measure(cfg, args.warmup, args.repeats), "reused_from": None}
        except Exception as e:  # noqa: BLE001 - record the failure and go on
            rec = {**want, "steps_per_sec": None, "seconds_per_iteration": None}
            rec.update(error=repr(e), reused_from=None)
    rec.update(n_agents=n_agents, coalitions_per_state=cfg.coalition_values_per_state(n_agents))
    return rec


def label(method: str) -> str:
    """The legend's name of a method ("+pallas" dropped: one plot holds one kind of step)."""
    method = method.removesuffix(tt.PALLAS)
    return {"shared": "shared (no credit)", "model-0": "exact"}.get(method, f"M = {method[6:]}")


def ms(r: dict[str, Any]) -> float:
    return r["seconds_per_iteration"] * 1e3


def plot(records: list[dict[str, Any]], path: str, title: str) -> None:
    """Two panels: ms per iteration against agents (one line per method) and against
    coalition values per state (one line per partition; exact boxed, shared dotted)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in records if r.get("seconds_per_iteration")]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for method in METHODS:
        pts = sorted(
            (r["n_agents"], ms(r)) for r in ok if r["method"].removesuffix(tt.PALLAS) == method
        )
        if pts:
            ax1.plot(*zip(*pts, strict=True), marker="o", label=label(method))
    ax1.set(xscale="log", xlabel="agents (Ant 2x4, 4x2, 8x1)", ylabel="ms per iteration")
    ax1.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax1.set_xticks([2, 4, 8], ["2", "4", "8"])
    ax1.legend()
    for part in PARTITIONS:
        mine = [r for r in ok if r["partition"] == part]
        rs = sorted(
            (r for r in mine if not r["method"].startswith("shared")),
            key=lambda r: r["coalitions_per_state"],
        )
        if not rs:
            continue
        xs = [r["coalitions_per_state"] for r in rs]
        (line,) = ax2.plot(xs, [ms(r) for r in rs], marker="o", label=part)
        color = line.get_color()
        for r in rs:
            if r["method"].removesuffix(tt.PALLAS) == "model-0":
                ax2.plot(r["coalitions_per_state"], ms(r), "s", ms=11, mfc="none", color=color)
        for r in mine:
            if r["method"].startswith("shared"):
                ax2.axhline(ms(r), ls=":", color=color)
    ax2.set(xscale="log", xlabel="coalition values per state (2nM sampled; boxed: exact, 2^n)")
    ax2.set(ylabel="ms per iteration (dotted: shared)")
    ax2.legend(title="partition")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def env_count_run(records: list[dict[str, Any]], env: str) -> list[dict[str, Any]]:
    """The records of `env` made in the last compare.py run (file order) that measured raw
    stepping at two env counts or more; ValueError when no run did."""
    for card, run in reversed(compare.runs(records)):
        mine = [r for r in records if (r["card"], r.get("run"), r["env"]) == (card, run, env)]
        if run and len({r["n_envs"] for r in mine if r["method"] == "raw"}) >= 2:
            compare.fill_derived(records, card, run)
            return mine
    raise ValueError(f"no compare.py run of {env} with raw stepping at two env counts or more")


def env_count_table(run: list[dict[str, Any]], env: str, png: str) -> str:
    """Markdown table of env-steps/s (and × raw) against the env count for each method of
    `run` (`env_count_run`'s records), and its plot at `png` (env-steps/s and × raw, log env
    count)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = [r for r in run if r.get("steps_per_sec")]
    counts = sorted({r["n_envs"] for r in mine})
    methods = list(
        dict.fromkeys(r["method"] for r in sorted(mine, key=lambda r: r["method"] != "raw"))
    )
    at = {(r["method"], r["n_envs"]): r for r in mine}
    head = f"{mine[0]['card']}, {env}, run {mine[0]['run']}: env-steps/s (× raw)"
    lines = [head, "", "| method | " + " | ".join(f"{n:,} envs" for n in counts) + " |"]
    lines.append("|---|" + "---|" * len(counts))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for m in methods:
        cells = []
        for n in counts:
            r = at.get((m, n))
            if r is None:
                cells.append("–")
                continue
            ratio = r.get("ratio_to_raw") if m != "raw" else None
            cells.append(f"{r['steps_per_sec']:,.0f}" + (f" ({ratio:.2f})" if ratio else ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
        pts = [(n, at[m, n]) for n in counts if (m, n) in at]
        ax1.plot([n for n, _ in pts], [r["steps_per_sec"] for _, r in pts], marker="o", label=m)
        if m != "raw":
            rs = [(n, r["ratio_to_raw"]) for n, r in pts if r.get("ratio_to_raw")]
            if rs:
                ax2.plot(*zip(*rs, strict=True), marker="o", label=m)
    ax2.axhline(0.85, ls=":", color="grey", label="0.85 × raw")
    for ax in (ax1, ax2):
        ax.set_xscale("log", base=2)
        ax.set_xticks(counts, [f"{n:,}" for n in counts])
        ax.set_xlabel("envs")
        ax.legend()
    ax1.set(yscale="log", ylabel="env-steps/s")
    ax2.set(ylabel="× raw stepping (same run)")
    fig.suptitle(head, fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return "\n".join(lines)


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    on_gpu = jax.devices()[0].platform == "gpu"
    suffix = "" if on_gpu else f"_{jax.devices()[0].platform}"
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="ant")
    ap.add_argument("--partitions", default=",".join(PARTITIONS))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument(
        "--fit-kernels",
        choices=("xla", "pallas"),
        default="xla",
        help="pallas: every method with the actors' and critic's steps as Pallas kernels",
    )
    ap.add_argument("--n-envs", type=int, default=4096 if on_gpu else 16)
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=4, help="iterations per timed chunk")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--model-minibatch-size", type=int, default=tt.MODEL_MINIBATCH_SIZE)
    ap.add_argument("--num-minibatches", type=int, default=0, help="PPO's; 0: automatic")
    ap.add_argument("--reuse", default=None, help="records to take matching points from")
    ap.add_argument("--deadline-s", type=float, default=0.0, help="0: no deadline")
    ap.add_argument("--out", default=os.path.join(HERE, "results", f"cost_growth{suffix}.json"))
    ap.add_argument(
        "--env-counts",
        default=None,
        metavar="JSON",
        help="only table and plot compare.py's records in JSON against the env count",
    )
    args = ap.parse_args()
    if args.env_counts:
        run = env_count_run(compare.load(args.env_counts), args.env)
        kind = "_cpu" if run[0]["card"].startswith("cpu") else "_gpu"  # the records' device
        name = f"cost_growth_env_counts_{args.env}{kind}.png"
        png = os.path.join(os.path.dirname(os.path.abspath(args.out)), name)
        os.makedirs(os.path.dirname(png), exist_ok=True)
        print(env_count_table(run, args.env, png))
        print(f"wrote {png}")
        return
    methods = [
        m + tt.PALLAS if args.fit_kernels == "pallas" and not m.endswith(tt.PALLAS) else m
        for m in args.methods.split(",")
    ]
    tt.check_methods(ap, ",".join(methods))
    pallas = all(m.endswith(tt.PALLAS) for m in methods)  # the plot's kind of step
    tt.use_compile_cache(tempfile.mkdtemp(prefix="mbca_cc_"))
    old = compare.load(args.reuse) if args.reuse else []
    records = compare.load(args.out)
    deadline = compare.Deadline(args.deadline_s)
    card = card_name()
    print(f"{card}, jax {jax.__version__}; {args.env}, {args.n_envs} envs", flush=True)
    for part in args.partitions.split(","):
        for method in methods:
            cfg = config(args.env, part, args.n_envs, method, args)
            want = tt.record(cfg, method, {})
            if reusable(records, want):  # same card: `want` names this one
                print(f"{part} {method:8s} (already in {os.path.basename(args.out)})")
                continue
            if not deadline.fits("trainer"):
                print(f"{part} {method:8s} skipped (deadline): {deadline.left():.0f}s left")
                continue
            t = time.perf_counter()
            rec = point(cfg, want, args, old)
            if not rec["reused_from"]:
                deadline.done("trainer", time.perf_counter() - t)
            compare.upsert(records, rec)
            compare.save(args.out, records)
            spi = rec.get("seconds_per_iteration")
            print(
                f"{part} {method:8s} {rec['coalitions_per_state']:4d} coalitions/state"
                f"  {'-' if spi is None else f'{spi * 1e3:9.1f}'} ms/iteration"
                f"  {rec.get('error') or ''}{'(reused)' if rec['reused_from'] else ''}",
                flush=True,
            )
    mine = [
        r
        for r in records
        if r["card"] == card
        and r["n_envs"] == args.n_envs
        and r["method"].endswith(tt.PALLAS) == pallas
    ]
    png = os.path.splitext(args.out)[0] + ".png"
    steps = f"{args.n_envs} envs x {args.rollout_length} steps"
    kind = ", Pallas fit kernels" if pallas else ""
    plot(mine, png, f"mbca_jax model credit, {args.env}, {steps} per iteration{kind}, {card}")
    print(f"wrote {args.out} and {png}")


if __name__ == "__main__":
    main()
