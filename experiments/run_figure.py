"""Run one paper figure's methods on one robot (seeds vmapped in one program per method) and
collect every run's metrics into ONE JSON file (easy to bring back from a GPU machine).

    python experiments/run_figure.py --figure overall --env halfcheetah --num-seeds 5 \
        --total-steps 10000000 --out experiments/results/overall_halfcheetah.json

Figures (paper §5): overall (MB-Shapley, MB-Banzhaf, MB-Loo, Q-Shapley, MAPPO; its mean |a|
is figure 2), sizes (p_c = 1_{c=x} for each x, Shapley, Banzhaf), samples (MB-Shapley and
MB-Banzhaf with M = 1, 3, 5 and exact). Plot with experiments/plot_figures.py.

Sizes come from --scale (default: gpu when JAX runs on a GPU, else cpu); any size flag given
overrides its preset:
    gpu    4096 envs x 16 steps, 10 M steps per seed, 5 seeds (the paper's figure 1); Ant
           1024 envs x 16 steps, 10,485,760 steps (4 x the policy iterations: it walks)
    proxy  256 envs x 16 steps, 0.5 M steps, 2 seeds: the GPU batch's shape on a CPU (~3-10 min
           per method on 2 cores)
    cpu    16 envs x 64 steps, 0.2 M steps, 3 seeds (~2-6 min per method on 2 cores)
--set field=value changes a TrainConfig field for every method, after the method's own fields
(so `--methods MB-Shapley --set semivalue=0,0.2,0.2,0.2,0.2,0.2 --label-suffix " no c0"` runs a
semivalue variant); it says so when it overrides one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from scales import SCALES, scale_sizes  # noqa: E402

from mbca_jax.config import ConfigError, TrainConfig, renamed  # noqa: E402
from mbca_jax.envs.build import from_config
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402
from mbca_jax.train import run  # noqa: E402

METHODS = {
    "MB-Shapley": {"credit": "model", "semivalue": "shapley"},
    "MB-Banzhaf": {"credit": "model", "semivalue": "banzhaf"},
    "MB-Loo": {"credit": "model", "semivalue": "loo"},
    "Q-Shapley": {"credit": "q", "semivalue": "shapley"},
    "MAPPO": {"credit": "shared"},
}


def parse_sets(pairs: list[str]) -> dict:
    """`--set field=value` pairs → {field: value}; a value is JSON where it parses, else a string
    (so `--set semivalue=banzhaf` and `--set semivalue=0,0.5,0.5` both work)."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    out = {}
    for kv in pairs:
        k, sep, v = kv.partition("=")
        k = next(iter(renamed({k: None}, "--set")))  # an old field name, with a warning
        if not sep or k not in fields:
            raise SystemExit(f"--set {kv!r}: expected field=value with a TrainConfig field")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def method_config(base: TrainConfig, fields: dict, extra: dict) -> tuple[TrainConfig, list[str]]:
    """One method's validated config: `base`, then the method's `fields`, then the `--set`
    fields `extra`; also the method fields that `extra` changed."""
    overridden = sorted(k for k in extra if k in fields and extra[k] != fields[k])
    cfg = TrainConfig.from_json({**base.to_json(), **fields, **extra})  # lists → tuples
    return cfg.validate(), overridden


def method_configs(
    base: TrainConfig, methods: dict[str, dict], extra: dict
) -> dict[str, tuple[TrainConfig, list[str]]]:
    """`method_config` of every method, all checked before any trains: a `--set` that one of
    them rejects (a credit-only field with MAPPO, say) stops the whole command at once, naming
    each method and its config error, rather than after the methods before it have trained."""
    out, bad = {}, []
    for label, fields in methods.items():
        try:
            out[label] = method_config(base, fields, extra)
        except ConfigError as e:
            bad.append(f"{label}: {e}")
    if bad:
        raise SystemExit("--set does not suit every method; nothing ran:\n  " + "\n  ".join(bad))
    return out


def figure_methods(figure: str, n_agents: int) -> dict[str, dict]:
    if figure == "overall":
        return METHODS
    if figure == "sizes":
        out = {f"1(c={k})": {"credit": "model", "semivalue": f"size-{k}"} for k in range(n_agents)}
        return {**out, "MB-Shapley": METHODS["MB-Shapley"], "MB-Banzhaf": METHODS["MB-Banzhaf"]}
    if figure == "samples":
        return {
            f"{name} M={'exact' if m == 0 else m}": {**METHODS[name], "num_samples": m}
            for name in ("MB-Shapley", "MB-Banzhaf")
            for m in (1, 3, 5, 0)
        }
    raise SystemExit(f"unknown figure {figure!r}; allowed: overall, sizes, samples")


def load_results(path: str, figure: str, env: str) -> dict:
    """The results file that new runs join: `{"runs": []}` if there is none yet. An existing
    file of another figure or robot is refused (its runs would be relabelled); one of the same
    figure and robot is kept, and the runs already in it are named (a new run replaces the one
    with its label)."""
    if not os.path.exists(path):
        return {"runs": []}
    with open(path) as f:
        results = json.load(f)
    for key, want in (("figure", figure), ("env", env)):
        have = results.get(key)
        if have is not None and have != want:
            raise SystemExit(
                f"--out {path} holds {key} {have!r}, not {want!r}: pass another --out"
                + (" or --record-as " + have if key == "figure" else "")
            )
    labels = [r["label"] for r in results.get("runs", [])]
    if labels:
        print(f"--out {path} already holds {', '.join(labels)}; new runs join them", flush=True)
    results.setdefault("runs", [])
    return results


def stop_delay(
    time_budget_s: float | None, deadline_s: float | None, elapsed_s: float
) -> float | None:
    """Seconds from a run's compile's end until its stop (None: it runs to the end): the
    training budget (None or 0: none), or what is left of the process's wall-clock deadline
    (`elapsed_s` since the process started), whichever is sooner; at least 1 s, so the stop
    lands after the trainer's Ctrl-C handler is in place (a deadline already past ends the run
    after one chunk)."""
    delays = [d for d in (time_budget_s or None,
                          None if deadline_s is None else deadline_s - elapsed_s)
              if d is not None]  # fmt: skip
    return max(min(delays), 1.0) if delays else None


def main() -> None:
    started = time.time()
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--figure", default="overall")
    ap.add_argument("--env", default="halfcheetah")
    ap.add_argument(
        "--methods", default=None, help="comma-separated subset of the figure's methods"
    )
    ap.add_argument(
        "--scale",
        choices=sorted(SCALES),
        default=None,
        help="size preset (see above); default gpu on a GPU, else cpu",
    )
    for flag in SCALES["gpu"]:
        ap.add_argument("--" + flag.replace("_", "-"), type=int, default=None)
    ap.add_argument(
        "--set", action="append", default=[], help="extra TrainConfig field=value (JSON value)"
    )
    ap.add_argument(
        "--time-budget-s",
        type=float,
        default=None,
        help="per method: after this many seconds of training (compile excluded) the run stops "
        "at its next chunk boundary (as on Ctrl-C) and its curve so far is kept",
    )
    ap.add_argument(
        "--deadline-s",
        type=float,
        default=None,
        help="wall-clock seconds from this process's start, compiles included: a run still "
        "training then stops at its next chunk boundary and its curve so far is kept (a run "
        "still compiling stops after its first chunk), so the results file is written within "
        "a device call's limit",
    )
    ap.add_argument(
        "--label-suffix",
        default="",
        help="appended to every method's label (e.g. ' mb32' for a --set variant), so variants "
        "and the library defaults can share one results file and one plot",
    )
    ap.add_argument(
        "--record-as",
        default=None,
        help="the figure name the results file (and summary.json) records, default --figure: "
        "e.g. overall-solver-proxy for a study run with figure 1's methods, so its runs stay "
        "out of figure 1's table and later runs of the study join the same file",
    )
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):  # before anything trains: the results would be lost at the end
        ap.error(f"--out {args.out}: no folder {folder}")
    record_as = args.record_as or args.figure
    scale = args.scale or ("gpu" if jax.default_backend() == "gpu" else "cpu")
    sizes = {
        k: v if getattr(args, k) is None else getattr(args, k)
        for k, v in scale_sizes(scale, args.env).items()
    }
    print(f"scale {scale}: " + ", ".join(f"{k}={v}" for k, v in sizes.items()), flush=True)
    # MJX-JAX unless --set physics_impl=...: the results' tables compare runs on one physics
    base = TrainConfig(env=args.env, physics_impl="jax", **sizes)
    extra = parse_sets(args.set)
    methods = figure_methods(args.figure, from_config(base).n_agents)
    if args.methods:
        chosen = args.methods.split(",")
        unknown = sorted(set(chosen) - set(methods))
        if unknown:
            raise SystemExit(f"unknown methods {unknown}; {args.figure} has: {', '.join(methods)}")
        methods = {k: methods[k] for k in chosen}
    methods = {label + args.label_suffix: fields for label, fields in methods.items()}
    results = load_results(args.out, record_as, args.env)
    card = card_name()
    results.update(figure=record_as, env=args.env, card=card)
    for label, (cfg, overridden) in method_configs(base, methods, extra).items():
        if overridden:
            print(f"{label}: --set overrides the method's {', '.join(overridden)}", flush=True)
        tmp = tempfile.mkdtemp()
        t = time.time()
        timers: list[threading.Timer] = []

        def log(line: str, timers: list[threading.Timer] = timers) -> None:
            print(line, flush=True)
            if line.startswith("compiled one chunk") and not timers:
                # The stop is the same clean one as Ctrl-C (finish the chunk, checkpoint, keep
                # the curve so far).
                delay = stop_delay(args.time_budget_s, args.deadline_s, time.time() - started)
                if delay is not None:
                    kill = (os.getpid(), signal.SIGINT)
                    timers.append(threading.Timer(delay, os.kill, kill))
                    timers[0].start()

        try:
            res = run(cfg, os.path.join(tmp, "run"), log=log)
        finally:
            for timer in timers:
                timer.cancel()
        with open(os.path.join(tmp, "run", "metrics.jsonl")) as f:
            records = [json.loads(ln) for ln in f if ln.strip()]
        shutil.rmtree(tmp, ignore_errors=True)
        results["runs"] = [r for r in results["runs"] if r["label"] != label]
        results["runs"].append(
            {
                "label": label,
                "card": card,
                "config": res["config"].resolved().to_json(),  # fit kernels as they ran
                "status": res["status"],
                "compile_s": res["compile_s"],
                "wall_s": time.time() - t,
                "env_steps": records[-1]["env_steps"] if records else 0,
                "metrics": records,
            }
        )
        with open(args.out, "w") as f:
            json.dump(results, f)
        print(f"== {label}: {res['status']} in {time.time() - t:.0f} s", flush=True)


if __name__ == "__main__":
    main()
