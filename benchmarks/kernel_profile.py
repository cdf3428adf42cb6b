"""The device's kernels per training phase, read from a `jax.profiler` trace: how many kernels
each phase runs, how much of its time the device is busy, and where that time goes.

    python benchmarks/kernel_profile.py --env ant --n-envs 4096          # GPU, figure 1's settings
    python benchmarks/kernel_profile.py --env ant --n-envs 8 --rollout-length 4   # CPU, tiny

Raw stepping of the same envs from the same state (collect_profile.py's first stage: collect's
floor), then phase_profile.py's phases (each jitted alone on the inputs it gets in an
iteration, `phase_profile.phase_calls`, with the same configuration flags) and the fused
iteration. Each is warmed up, timed (median of --repeats calls), then traced for one call. On a
GPU the trace's kernels are the events on the device's streams; on a CPU, XLA's thunks (events
named like an instruction of the call's compiled program, loops left out). Per call: kernels,
kernels per sequential step (its optimizer steps, or the rollout's env steps), the busy time
(union of the kernels' intervals) against the span from the first kernel's start to the last
one's end, the kernels of each kind per step (GEMMs, reductions, elementwise, copies, ...)
and every kernel name with its count and time. Busy well below 1 with many short
kernels means the device waits on launches; close to 1, on the kernels themselves. Tracing
stretches the span of a call with tens of thousands of kernels (collect), so its busy share
reads low. Prints a table and appends one JSON record to --out; --trace-dir keeps the raw
traces (<name>.trace.json.gz, for ui.perfetto.dev).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable
from typing import Any

import collect_profile
import jax
import phase_profile
import records

from mbca_jax.config import TrainConfig
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name
from mbca_jax.train import make_trainer


def sequential_steps(cfg: TrainConfig) -> dict[str, int]:
    """The sequential steps of each phase: env steps of the rollout, optimizer steps of a fit,
    1 where the phase is one pass (and for the fused iteration)."""
    c = cfg.resolved()
    epochs, minibatches = c.model_fit_schedule
    return {
        "raw stepping": c.rollout_length,
        "collect": c.rollout_length,
        "prepare": 1,
        "model fit": epochs * minibatches,
        "credit": 1,
        "actor": c.ppo_epochs * c.ppo_minibatches,
        "critic": c.critic_epochs * c.ppo_minibatches,
        "iteration": 1,
    }


def union_length(intervals: Iterable[tuple[float, float]]) -> float:
    """Total length covered by (start, end) intervals (overlaps and nesting counted once)."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def kernel_events(trace: dict[str, Any], hlo_names: set[str] | None = None) -> list[dict]:
    """The kernels of a Chrome-format trace (`traceEvents`): complete events on the streams of
    a `/device:` process (a GPU's kernels and copies), or, where the trace has none, the host's
    events whose name is one of `hlo_names` (XLA's CPU thunks). Each as {name, ts, dur} (µs)."""
    ev = trace["traceEvents"]
    procs = {
        e["pid"]: e["args"]["name"]
        for e in ev
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    threads = {
        (e["pid"], e["tid"]): e["args"]["name"]
        for e in ev
        if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    done = [e for e in ev if e.get("ph") == "X" and "dur" in e]
    device = [
        e
        for e in done
        if procs.get(e["pid"], "").startswith("/device:")
        and "stream" in threads.get((e["pid"], e["tid"]), "").lower()
    ]
    if not device and hlo_names:
        device = [e for e in done if e["name"] in hlo_names]
    return [{"name": e["name"], "ts": float(e["ts"]), "dur": float(e["dur"])} for e in device]


KINDS = (  # (kind, substrings of a kernel's name), the first match wins
    # --fit-kernels pallas: mbca_jax.kernels.fit's kernels (their pallas_call names)
    ("pallas-fit", ("actor_ppo_grads", "critic_grads", "fit_reduce", "fit_adam")),
    # cuSOLVER / batched cuBLAS and the pointer arrays they are called with
    ("solver", ("potrf", "trsm", "getrf", "getrs", "syevj", "batchpointers")),
    ("gemm", ("gemm", "xmma", "cutlass", "cublas")),
    ("reduction", ("reduce",)),
    ("update-slice", ("dynamic_update_slice",)),
    ("copy", ("memcpy", "memset", "copy")),
    ("sort", ("sort",)),
    ("elementwise", ("loop_", "input_", "wrapped_")),
)


def kind_of(name: str) -> str:
    """The kind of a kernel by its name (KINDS), "other" where none matches."""
    low = name.lower()
    return next((k for k, subs in KINDS if any(x in low for x in subs)), "other")


def kinds(top: list[dict], steps: int) -> dict[str, dict[str, float]]:
    """Kernels per sequential step and total time (ms) of each kind, from `summarize`'s
    per-name table."""
    out: dict[str, dict[str, float]] = {}
    for t in top:
        k = out.setdefault(kind_of(t["name"]), {"per_step": 0.0, "total_ms": 0.0})
        k["per_step"] += t["count"] / steps
        k["total_ms"] += t["total_ms"]
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["total_ms"]))


def summarize(kernels: list[dict], steps: int) -> dict[str, Any]:
    """Count, busy time and span (ms), busy share, kernels per step, mean kernel time (µs),
    the kernels of each kind (`kinds`) and every kernel name (trailing `.N` dropped) with its
    count and time, costliest first, of one traced call."""
    if not kernels:
        return {"kernels": 0, "busy_ms": 0.0, "span_ms": 0.0, "busy_share": None, "kinds": {},
                "top": []}  # fmt: skip
    busy = union_length((k["ts"], k["ts"] + k["dur"]) for k in kernels) / 1e3
    span = (max(k["ts"] + k["dur"] for k in kernels) - min(k["ts"] for k in kernels)) / 1e3
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for k in kernels:
        by_name[re.sub(r"\.\d+$", "", k["name"])].append(k["dur"])
    ranked = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))
    top = [{"name": n, "count": len(d), "total_ms": sum(d) / 1e3} for n, d in ranked]
    return {
        "kernels": len(kernels),
        "kernels_per_step": len(kernels) / steps,
        "busy_ms": busy,
        "span_ms": span,
        "busy_share": busy / span if span > 0 else None,
        "mean_kernel_us": 1e3 * busy / len(kernels),
        "kinds": kinds(top, steps),
        "top": top,
    }


CONTROL_FLOW = ("while", "conditional", "call")  # thunks that only run nested ones


def hlo_instruction_names(fn, args) -> set[str]:
    """The names of `fn`'s compiled instructions, control flow left out (the CPU trace names
    its thunks so, and a loop's thunk spans the thunks it runs)."""
    names = set()
    for line in fn.lower(*args).compile().as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.-]+) = .*?\s([a-z][\w-]*)\(", line)
        if m and m.group(2) not in CONTROL_FLOW:
            names.add(m.group(1))
    return names


def trace_one(fn, args, keep_as: str | None = None) -> dict[str, Any]:
    """One call of `fn(*args)` under the profiler: the trace as loaded JSON (its file copied
    to `keep_as` where given)."""
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            jax.block_until_ready(fn(*args))
        (path,) = glob.glob(os.path.join(tmp, "plugins/profile/*/*.trace.json.gz"))
        if keep_as:
            os.makedirs(os.path.dirname(os.path.abspath(keep_as)), exist_ok=True)
            shutil.copyfile(path, keep_as)
        with gzip.open(path) as f:
            return json.load(f)


def calls_to_profile(cfg: TrainConfig) -> dict[str, tuple[Callable, tuple]]:
    """Raw stepping of the same envs from the same state (collect's floor, collect_profile's
    first stage), the phases and the fused iteration: name -> (jitted fn, args)."""
    tr = make_trainer(cfg)
    calls = phase_profile.phase_calls(tr)
    ts, key = calls["collect"][1]
    raw = collect_profile.stage_fns(tr, ts)["raw"]
    return {"raw stepping": (jax.jit(raw), (ts.env, key)), **calls}


def profile(
    cfg: TrainConfig,
    repeats: int,
    trace_dir: str | None = None,
    only: Iterable[str] | None = None,
) -> dict[str, dict]:
    """Per call of `calls_to_profile` (those named in `only`, where given): its median wall
    time (ms) and the summary of one traced call (the traces kept in `trace_dir` as
    <name>.trace.json.gz where given)."""
    steps = sequential_steps(cfg)  # one entry per call, in calls_to_profile's order
    only = list(steps) if only is None else list(only)
    if unknown := sorted(set(only) - set(steps)):
        raise ValueError(f"unknown calls {unknown}; known: {', '.join(steps)}")
    out = {}
    for name, (fn, args) in calls_to_profile(cfg).items():
        if name not in only:
            continue
        wall, _ = phase_profile.timed(fn, *args, repeats=repeats)
        names = hlo_instruction_names(fn, args) if jax.default_backend() == "cpu" else None
        keep = trace_dir and os.path.join(trace_dir, name.replace(" ", "_") + ".trace.json.gz")
        kernels = kernel_events(trace_one(fn, args, keep), names)
        out[name] = {"wall_ms": 1e3 * wall, "steps": steps[name], **summarize(kernels, steps[name])}
    return out


def table(phases: dict[str, dict]) -> str:
    rows = [
        f"{'phase':12s} {'wall ms':>9s} {'steps':>6s} {'kernels':>8s} {'/step':>7s} "
        f"{'busy ms':>9s} {'busy':>5s} {'µs/kernel':>9s}"
    ]
    for name, p in phases.items():
        if not p["kernels"]:
            rows.append(f"{name:12s} {p['wall_ms']:9.2f} {p['steps']:6d} {0:8d}")
            continue
        rows.append(
            f"{name:12s} {p['wall_ms']:9.2f} {p['steps']:6d} {p['kernels']:8d} "
            f"{p['kernels_per_step']:7.1f} {p['busy_ms']:9.2f} {p['busy_share']:5.2f} "
            f"{p['mean_kernel_us']:9.1f}"
        )
    for name, p in phases.items():
        if p["kinds"]:
            rows.append(
                f"{name} per step: "
                + ", ".join(
                    f"{k} {v['per_step']:.1f} ({v['total_ms']:.2f} ms)"
                    for k, v in p["kinds"].items()
                )
            )
    for name, p in phases.items():
        if p["top"]:
            rows.append(
                f"{name}: "
                + "; ".join(
                    f"{t['name']} x{t['count']} {t['total_ms']:.2f} ms" for t in p["top"][:4]
                )
            )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    phase_profile.add_config_args(ap)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--trace-dir", default=None, help="keep the raw traces here (default: discarded)"
    )
    ap.add_argument(
        "--calls", default=None, help="comma-separated subset, e.g. 'collect,actor' (default: all)"
    )
    ap.add_argument("--label", default="", help="stored in the record (e.g. the code's version)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = phase_profile.config(args)
    card = card_name()
    only = args.calls.split(",") if args.calls else None
    phases = profile(cfg, args.repeats, args.trace_dir, only)
    if not any(p["kernels"] for p in phases.values()):
        raise SystemExit(
            "the traces hold no kernels (on a GPU the profiler needs CUPTI: "
            "pip's nvidia-cuda-cupti)"
        )
    print(
        f"{args.env} {args.n_envs} envs x {args.rollout_length} steps, credit={args.credit} "
        f"M={args.samples} on {card}"
    )
    print(table(phases))
    rec = {**records.stamp(card), **phase_profile.config_fields(args, cfg), "phases": phases}
    out = args.out or f"benchmarks/results/kernel_profile_{jax.default_backend()}.json"
    records.save(out, records.load(out) + [rec])
    return rec


if __name__ == "__main__":
    main()
