"""The throughput comparison, one device, one run, back to back: for each env and env count,

  (1) raw MJX stepping of mbca_jax's envs (`env_throughput.measure`: jit(vmap(step)) in
      lax.scan, random actions; the robot's default solver, `envs.SOLVER_DEFAULTS`): the ceiling;
  (2) Brax's own single-agent PPO on Brax's MJX env (`brax_ppo.py`, in a child process so its
      jax shim and peak memory stay its own), once per env on exactly mbca_jax's physics and
      env count (`brax-ppo`, at --brax-n-envs: 4096, the README's GPU command) and once on
      Brax's own physics and published env count (`brax-ppo-default`);
  (3) mbca_jax's trainer per credit method (`trainer_throughput.measure`): shared (MAPPO),
      model-M (MB-Shapley, M samples, 0 = exact), q-1 (Q-Shapley), any of them with the
      suffix +pallas (the actors' and critic's steps as Pallas kernels, `--fit-kernels
      pallas`), one seed at figure 1's learning settings unless told (model minibatches 8192,
      automatic PPO minibatches),

then the ratios (3)/(1) and (3)/(2) and a table.

    python benchmarks/compare.py                               # GPU: 1024,4096,16384 envs
    python benchmarks/compare.py --n-envs 16 --brax-batch-size 16 --brax-minibatches 4 \\
        --out benchmarks/results/trainer_throughput_cpu.json   # CPU, tiny
    python benchmarks/compare.py --table benchmarks/results/trainer_throughput.json

Records ({card, jax, date, env, partition, n_envs, method, steps_per_sec, compile_s,
peak_mem_gb, raw_steps_per_sec, brax_ppo_steps_per_sec} and extras, one per card / env /
partition / env count / method / trainer settings (seeds, model and PPO minibatches), `method`
being "raw", "brax-ppo", "brax-ppo-default" or a credit method) replace older ones with the
same key in --out. Each record names its `run` (start time and host of one compare.py
process), and its derived fields (the ratios) are computed from that run's raw and Brax rows
alone, so every ratio compares measurements of one machine, back to back. `--skip-existing`
measures only what --out lacks (in any run, on the same physics solver) and `--deadline-s`
skips what would not finish in time (estimated from the longest measurement of the same kind
so far), so a part cut short can be run again to finish; a row whose reference was measured in
another run gets no ratio.

Brax is timed without its evaluator by default (`--brax-evals` to keep it): the trainer's
numbers have no evaluation in them either. On a GPU, JAX's preallocation is turned off here
(XLA_PYTHON_CLIENT_PREALLOCATE=false) so the Brax child process finds the memory it needs.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import brax_ppo  # noqa: E402
import env_throughput  # noqa: E402
import trainer_throughput as tt  # noqa: E402

from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.envs import DEFAULT_PARTITION, solver_defaults  # noqa: E402
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402
from mbca_jax.run.records import load, save  # noqa: E402

SETTINGS = ("seeds", "model_minibatch_size", "ppo_minibatches")  # a trainer record's (raw: None)
KEY = ("card", "run", "env", "partition", "n_envs", "method", *SETTINGS)
SINGLE = "single-agent"
GUESS_S = {"raw": 30.0, "brax": 90.0, "trainer": 45.0}  # before any measurement of a kind


def key_of(rec: dict[str, Any]) -> tuple:
    return tuple(rec.get(k) for k in KEY)


def upsert(records: list[dict[str, Any]], rec: dict[str, Any]) -> None:
    """Replace the record with `rec`'s key, or append `rec`."""
    k = key_of(rec)
    records[:] = [r for r in records if key_of(r) != k] + [rec]


def find(records: list[dict[str, Any]], **match: Any) -> dict[str, Any] | None:
    """The last record whose fields equal `match` and that holds a measurement."""
    hits = [
        r
        for r in records
        if all(r.get(k) == v for k, v in match.items()) and r.get("steps_per_sec")
    ]
    return hits[-1] if hits else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a and b else None


def fill_derived(records: list[dict[str, Any]], card: str, run: str | None = None) -> None:
    """Set raw_steps_per_sec, brax_ppo_steps_per_sec (mbca_jax physics; the same env count
    where measured, else the env count it was measured at, brax_ppo_n_envs),
    brax_ppo_default_steps_per_sec and the ratios on every record of `card` made in `run`
    (one compare.py process), from that run's references only."""
    for r in records:
        if r.get("card") != card or r.get("run") != run:
            continue
        same = {"card": card, "run": run, "env": r["env"]}
        raw = find(records, **same, n_envs=r["n_envs"], method="raw")
        brax = find(records, **same, n_envs=r["n_envs"], method="brax-ppo")
        brax = brax or find(records, **same, method="brax-ppo")
        default = find(records, **same, method="brax-ppo-default")
        raw_rate = raw and raw["steps_per_sec"]
        if r["method"] == "brax-ppo-default":
            raw_rate = r.get("brax_raw_steps_per_sec")  # Brax's env, physics and env count
        r["raw_steps_per_sec"] = raw_rate
        r["brax_ppo_steps_per_sec"] = brax and brax["steps_per_sec"]
        r["brax_ppo_n_envs"] = brax and brax["n_envs"]
        r["brax_ppo_default_steps_per_sec"] = default and default["steps_per_sec"]
        r["ratio_to_raw"] = _ratio(r.get("steps_per_sec"), raw_rate)
        r["ratio_to_brax_ppo"] = _ratio(r.get("steps_per_sec"), r["brax_ppo_steps_per_sec"])
        r["ratio_to_brax_ppo_default"] = _ratio(
            r.get("steps_per_sec"), r["brax_ppo_default_steps_per_sec"]
        )


common = tt.key_fields  # the key fields and versions of a record made here


def raw_record(env: str, n_envs: int, steps: int) -> dict[str, Any]:
    """(1): raw stepping of mbca_jax's env with its default solver settings."""
    solver = solver_defaults(env)
    it, ls = solver["solver_iterations"], solver["ls_iterations"]
    r = env_throughput.measure(env, n_envs, steps, it, ls)
    return {
        **common(env, DEFAULT_PARTITION[env], n_envs, "raw"),
        "steps_per_sec": r["steps_per_sec"],
        "compile_s": r["compile_s"],
        "peak_mem_gb": None,
        "steps_per_call": steps,
        "solver_iterations": it,
        "ls_iterations": ls,
    }


def default_brax_envs(env: str, args: argparse.Namespace) -> int:
    """Env count of `brax-ppo-default`: the published one unless --brax-default-envs."""
    return args.brax_default_envs or brax_ppo.PUBLISHED[env]["num_envs"]


def brax_record(
    env: str, physics: str, n_envs: int, args: argparse.Namespace, timeout_s: float | None
) -> dict[str, Any]:
    """(2): Brax PPO in a child process (`brax_ppo.py`); its record, renamed to this file's
    key ("brax-ppo" for mbca_jax's physics, "brax-ppo-default" for Brax's own)."""
    kw = brax_ppo.PUBLISHED[env]
    n = n_envs
    batch = args.brax_batch_size or kw["batch_size"]
    minibatches = args.brax_minibatches or kw["num_minibatches"]
    per_step = batch * minibatches * kw["unroll_length"] * kw["action_repeat"]
    cmd = [
        sys.executable,
        os.path.join(HERE, "brax_ppo.py"),
        f"--envs={env}",
        f"--physics={physics}",
        f"--num-envs={n}",
        f"--batch-size={batch}",
        f"--num-minibatches={minibatches}",
        f"--num-evals={args.brax_epochs + 1}",
        f"--num-timesteps={args.brax_epochs * args.brax_train_steps * per_step}",
        f"--num-eval-envs={args.brax_eval_envs}",
    ]
    if not args.brax_evals:
        cmd.append("--no-evals")
    if physics == "brax" and args.brax_raw_steps:
        cmd.append(f"--raw-steps={args.brax_raw_steps}")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "brax.json")
        proc = subprocess.run(
            [*cmd, f"--out={out}"], capture_output=True, text=True, timeout=timeout_s
        )
        if proc.returncode:
            raise RuntimeError(f"brax_ppo.py exited {proc.returncode}: {proc.stderr[-2000:]}")
        (r,) = load(out)
    method = "brax-ppo" if physics == "mbca" else "brax-ppo-default"
    if "raw_steps_per_sec" in r:
        r["brax_raw_steps_per_sec"] = r.pop("raw_steps_per_sec")
    return {**r, **common(env, SINGLE, n, method), "jax": r["jax"], "date": r["date"]}


def trainer_config(env: str, n_envs: int, method: str, args: argparse.Namespace) -> TrainConfig:
    """The config (3) times for credit `method`."""
    base = tt.base_config(
        env,
        n_envs,
        None,
        args.rollout_length,
        args.iterations,
        args.model_minibatch_size,
        args.credit_chunk,
        args.num_minibatches,
    )
    return tt.method_config(base, method)


def trainer_record(env: str, n_envs: int, method: str, args: argparse.Namespace) -> dict:
    """(3): mbca_jax's trainer with credit `method`."""
    cfg = trainer_config(env, n_envs, method, args)
    return tt.record(cfg, method, tt.measure(cfg, args.warmup, args.repeats))


def settings_of(kind: str, env: str, n_envs: int, method: str, args) -> dict[str, Any]:
    """The SETTINGS fields a record of this item has (None for raw stepping and Brax)."""
    if kind != "trainer":
        return dict.fromkeys(SETTINGS)
    rec = tt.record(trainer_config(env, n_envs, method, args), method, {})
    return {k: rec[k] for k in SETTINGS}


def solver_match(kind: str, env: str, method: str) -> dict[str, Any]:
    """The physics solver's iteration count a record of this item has: the robot's default
    (`envs.SOLVER_DEFAULTS`) for raw stepping, the trainer and Brax PPO on mbca_jax's physics;
    nothing to match for Brax's own physics (`brax-ppo-default`)."""
    if method == "brax-ppo-default":
        return {}
    return {"solver_iterations": solver_defaults(env)["solver_iterations"]}


class Deadline:
    """Skips work that would not finish by `seconds` after start (0: never skips), judging
    each kind of work by the longest one of that kind so far."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.start = time.perf_counter()
        self.longest: dict[str, float] = {}

    def left(self) -> float | None:
        """Seconds left (None without a deadline)."""
        return self.seconds - (time.perf_counter() - self.start) if self.seconds else None

    def fits(self, kind: str) -> bool:
        left = self.left()
        return left is None or left > self.longest.get(kind, GUESS_S[kind])

    def done(self, kind: str, seconds: float) -> None:
        self.longest[kind] = max(self.longest.get(kind, 0.0), seconds)


def plan(args: argparse.Namespace) -> list[tuple[str, str, int, str]]:
    """(kind, env, n_envs, method) in the order they run."""
    items: list[tuple[str, str, int, str]] = []
    for env in args.envs.split(","):
        for n in (int(x) for x in args.n_envs.split(",")):
            if not args.no_raw:
                items.append(("raw", env, n, "raw"))
            if not args.no_brax and str(n) in args.brax_n_envs.split(","):
                items.append(("brax", env, n, "brax-ppo"))
            items += [("trainer", env, n, m) for m in args.methods.split(",") if m]
        if not (args.no_brax or args.no_brax_default):
            items.append(("brax", env, default_brax_envs(env, args), "brax-ppo-default"))
    return items


def run_item(
    kind: str, env: str, n: int, method: str, args: argparse.Namespace, left_s: float | None
) -> dict[str, Any]:
    """Measure one planned item; a failure becomes a record with its error."""
    makers: dict[str, Callable[[], dict[str, Any]]] = {
        "raw": lambda: raw_record(env, n, args.raw_steps),
        "brax": lambda: brax_record(
            env, "mbca" if method == "brax-ppo" else "brax", n, args, left_s and max(left_s, 60)
        ),
        "trainer": lambda: trainer_record(env, n, method, args),
    }
    try:
        return makers[kind]()
    except Exception as e:  # noqa: BLE001 - record the failure and go on
        part = SINGLE if kind == "brax" else DEFAULT_PARTITION[env]
        rec = {**common(env, part, n, method), **settings_of(kind, env, n, method, args)}
        return {**rec, "steps_per_sec": None, "error": repr(e)}


def _num(x: float | None, spec: str) -> str:
    return "–" if x is None else format(x, spec)


def runs(records: list[dict[str, Any]]) -> list[tuple[str, str | None]]:
    """The (card, run) pairs of `records`, in file order."""
    return list(dict.fromkeys((r["card"], r.get("run")) for r in records))


def table(records: list[dict[str, Any]], card: str, run: str | None = None) -> str:
    """Markdown table of `card`'s records made in `run`."""
    lines = [
        f"{card}, run {run or 'unrecorded (ratios as stored)'}",
        "",
        "| env | n_envs | method | PPO / model minibatches | env-steps/s | × raw | × Brax PPO"
        " | compile s | peak GB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    order = {"raw": 0, "brax-ppo": 1, "brax-ppo-default": 2}
    rows = sorted(
        (r for r in records if r.get("card") == card and r.get("run") == run),
        key=lambda r: (
            r["env"], r["n_envs"], order.get(r["method"], 3), r["method"],
            r.get("ppo_minibatches") or 0, r.get("model_minibatch_size") or 0,
        ),
    )  # fmt: skip
    for r in rows:
        rate = _num(r.get("steps_per_sec"), ",.0f") if not r.get("error") else "failed"
        mb = (
            f"{r['ppo_minibatches']} / {r['model_minibatch_size']}"
            if r.get("ppo_minibatches")
            else ""
        )
        lines.append(
            f"| {r['env']} | {r['n_envs']:,} | {r['method']} | {mb} | {rate}"
            f" | {_num(r.get('ratio_to_raw'), '.2f')}"
            f" | {_num(r.get('ratio_to_brax_ppo'), '.2f')}"
            f" | {_num(r.get('compile_s'), '.1f')} | {_num(r.get('peak_mem_gb'), '.2f')} |"
        )
    return "\n".join(lines)


def default_out() -> str:
    suffix = "" if jax.devices()[0].platform == "gpu" else f"_{jax.devices()[0].platform}"
    return os.path.join(HERE, "results", f"trainer_throughput{suffix}.json")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (`argv`, default sys.argv[1:])."""
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--n-envs", default="1024,4096,16384")
    ap.add_argument("--methods", default=",".join(tt.METHODS), help="'' for none")
    ap.add_argument("--no-raw", action="store_true")
    ap.add_argument("--no-brax", action="store_true")
    ap.add_argument(
        "--no-brax-default", action="store_true", help="no Brax PPO on Brax's own physics"
    )
    ap.add_argument("--raw-steps", type=int, default=100, help="control steps per raw call")
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=4, help="iterations per timed chunk")
    ap.add_argument("--warmup", type=int, default=1, help="untimed chunk calls after compile")
    ap.add_argument("--repeats", type=int, default=2, help="timed chunk calls (best counts)")
    ap.add_argument("--model-minibatch-size", type=int, default=tt.MODEL_MINIBATCH_SIZE)
    ap.add_argument("--num-minibatches", type=int, default=0, help="PPO's; 0: automatic")
    ap.add_argument("--credit-chunk", type=int, default=0)
    ap.add_argument(
        "--brax-n-envs",
        default="4096",
        help="env counts (among --n-envs) at which brax-ppo runs (default: mbca_jax's 4096)",
    )
    ap.add_argument(
        "--brax-raw-steps", type=int, default=0, help="also time raw stepping of Brax's env"
    )
    ap.add_argument("--brax-epochs", type=int, default=3, help="the first one compiles")
    ap.add_argument("--brax-train-steps", type=int, default=1, help="training steps per epoch")
    ap.add_argument("--brax-batch-size", type=int, default=None, help="default: published")
    ap.add_argument("--brax-minibatches", type=int, default=None, help="default: published")
    ap.add_argument("--brax-default-envs", type=int, default=None, help="default: published")
    ap.add_argument("--brax-evals", action="store_true", help="run Brax's evaluator too")
    ap.add_argument("--brax-eval-envs", type=int, default=128)
    ap.add_argument("--skip-existing", action="store_true")
    ap.add_argument("--deadline-s", type=float, default=0.0, help="0: no deadline")
    ap.add_argument("--cache-dir", default=None, help="compilation cache (default: fresh tmp)")
    ap.add_argument("--out", default=None, help="default: results/trainer_throughput[_cpu].json")
    ap.add_argument("--table", default=None, metavar="JSON", help="only print JSON's table")
    args = ap.parse_args(argv)
    tt.check_methods(ap, args.methods)
    return args


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    args = parse_args()
    if args.table:
        records = load(args.table)
        for card, run in runs(records):
            if run is not None:
                fill_derived(records, card, run)
            print(table(records, card, run), end="\n\n")
        return
    out = args.out or default_out()
    tt.use_compile_cache(args.cache_dir or tempfile.mkdtemp(prefix="mbca_cc_"))
    card = card_name()
    run = f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {platform.node()}"  # ratios stay within it
    print(f"{card}, jax {jax.__version__}, run {run}; writing {out}", flush=True)
    records = load(out)
    deadline = Deadline(args.deadline_s)
    items = plan(args)
    if not args.no_brax:
        brax_at = {n for _, _, n, method in items if method == "brax-ppo"}
        skipped = {int(x) for x in args.n_envs.split(",")} - brax_at
        if skipped:
            print(f"brax-ppo not run at {','.join(map(str, sorted(skipped)))} envs "
                  "(not in --brax-n-envs)", flush=True)  # fmt: skip
    for kind, env, n, method in items:
        part = SINGLE if kind == "brax" else DEFAULT_PARTITION[env]
        label = f"{env:11s} {n:6d} {method:16s}"
        if args.skip_existing and find(
            records, card=card, env=env, partition=part, n_envs=n, method=method,
            **settings_of(kind, env, n, method, args), **solver_match(kind, env, method),
        ):  # fmt: skip
            print(f"{label} (already in {os.path.basename(out)})", flush=True)
            continue
        if not deadline.fits(kind):
            print(f"{label} skipped (deadline): {deadline.left():.0f}s left", flush=True)
            continue
        t = time.perf_counter()
        rec = {**run_item(kind, env, n, method, args, deadline.left()), "run": run}
        deadline.done(kind, time.perf_counter() - t)
        upsert(records, rec)
        fill_derived(records, card, run)
        save(out, records)
        rate = _num(rec.get("steps_per_sec"), ",.0f")
        extra = rec.get("error") or (
            f"compile {_num(rec.get('compile_s'), '.1f')}s"
            f"  mem {_num(rec.get('peak_mem_gb'), '.3f')} GB"
            f"  x raw {_num(rec.get('ratio_to_raw'), '.2f')}"
            f"  x brax {_num(rec.get('ratio_to_brax_ppo'), '.2f')}"
        )
        print(f"{label} {rate:>11s} steps/s  {extra}  [{time.perf_counter() - t:.0f}s]", flush=True)
    print()
    print(table(records, card, run))


if __name__ == "__main__":
    main()
