"""Where one training iteration's time goes, three ways (`--by`), on the configuration the
flags set (one seed; `--env`, `--n-envs`, `--rollout-length`, `--credit`, `--samples`, ...):

    phase   each phase of an iteration (collect / prepare / model fit / credit / actor /
            critic) jitted alone on the inputs it gets in the iteration, against the fused
            iteration and raw stepping of the same E envs x T steps (collect's floor).
    stage   collection against raw stepping: the same E envs x T steps from the same state,
            each stage adding one part of `rollout.collect`:
              raw        jit(vmap(env.step)) in lax.scan, uniform random actions
              policy     + the actors' means on normalised local obs, Gaussian sampling
              log-prob   + each agent's log-prob, stored (T, E, N)
              collect    `rollout.collect` itself: + every Batch field stored (T, E, ...)
    kernel  the device's kernels per phase, read from a `jax.profiler` trace of one call of
            raw stepping (the stage `raw`), each phase and the fused iteration: kernels,
            kernels per sequential step (optimizer steps, or the rollout's env steps), busy
            time (union of the kernels' intervals) against the span from the first kernel's
            start to the last one's end, the kernels of each kind per step (GEMMs,
            reductions, elementwise, copies, ...) and every kernel name with its count and
            time. On a GPU a kernel is a complete event on the device's streams; on a CPU,
            one of XLA's thunks (named like an instruction of the call's compiled program,
            loops left out). Busy well below 1 with many short kernels: the device waits on
            launches; close to 1, on the kernels. Tracing stretches the span of a call of
            tens of thousands of kernels (collect), so its busy share reads low.

    python benchmarks/profiler.py --by phase --env halfcheetah --n-envs 4096      # GPU
    python benchmarks/profiler.py --by stage --env ant --n-envs 4096
    python benchmarks/profiler.py --by kernel --env ant --n-envs 4096 --trace-dir traces/
    python benchmarks/profiler.py --by kernel --env ant --n-envs 8 --rollout-length 4  # CPU

Every call is compiled and warmed up twice, then timed (median of --repeats calls,
block_until_ready); `stage` times the stages in --rounds rounds over the stages in turn and
keeps each stage's fastest round, so a drift of the machine does not fall on the stages timed
last. Prints a table and appends one JSON record to --out (default
benchmarks/results/{phase,collect,kernel}_profile_<platform>.json; --label names the code's
version in it); --trace-dir keeps `kernel`'s raw traces (<name>.trace.json.gz, for
ui.perfetto.dev).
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
import statistics
import tempfile
import time
from collections.abc import Callable, Iterable
from typing import Any

import env_throughput
import jax
import jax.numpy as jnp

from mbca_jax.config import TrainConfig
from mbca_jax.learn import networks as nets
from mbca_jax.learn import ppo, rollout  # noqa: E402
from mbca_jax.learn.train_state import TrainState
from mbca_jax.run import (
    records,
    xla_flags,  # noqa: E402
)
from mbca_jax.run.hardware import card_name
from mbca_jax.train import Trainer, make_trainer

# ---------------------------------------------------------------- configuration and timing


def add_config_args(ap: argparse.ArgumentParser) -> None:
    """The flags that set the profiled configuration."""
    ap.add_argument("--env", default="halfcheetah")
    ap.add_argument("--n-envs", type=int, default=16)
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--credit", default="model")
    ap.add_argument("--semivalue", default="shapley")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--model-minibatch-size", type=int, default=8192, help="figure 1's")
    ap.add_argument("--num-minibatches", type=int, default=0, help="PPO's; 0: automatic")
    ap.add_argument("--fit-kernels", default="xla", help="xla | pallas (the trainer's flag)")


def config(args: argparse.Namespace) -> TrainConfig:
    """One seed of the configuration the flags of `add_config_args` give."""
    return TrainConfig(
        env=args.env,
        physics_impl="jax",  # the phases beside raw MJX-JAX stepping (env_throughput.py)
        num_envs=args.n_envs,
        rollout_length=args.rollout_length,
        credit=args.credit,
        semivalue=args.semivalue,
        num_samples=args.samples,
        model_minibatch_size=min(args.model_minibatch_size, args.n_envs * args.rollout_length),
        num_minibatches=args.num_minibatches,
        fit_kernels=args.fit_kernels,
        num_seeds=1,
        total_steps=1,
    )


def config_fields(args: argparse.Namespace, cfg: TrainConfig) -> dict:
    """The configuration a `phase` or `kernel` record was measured at."""
    return {
        "label": args.label,
        "env": args.env,
        "n_envs": args.n_envs,
        "rollout_length": args.rollout_length,
        "credit": args.credit,
        "samples": args.samples,
        "model_minibatch_size": cfg.model_minibatch_size,
        "ppo_minibatches": cfg.ppo_minibatches,
        "fit_kernels": cfg.fit_kernels,
    }


def timed(fn, *args, repeats: int = 5) -> tuple[float, object]:
    """Median seconds of `repeats` calls of `fn(*args)` after two warm-up calls, and an
    output."""
    out = None
    for _ in range(2):
        out = fn(*args)
    jax.block_until_ready(out)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
    ts.sort()
    return ts[len(ts) // 2], out


# ------------------------------------------------------------------------------ --by phase


def phase_calls(tr: Trainer) -> dict[str, tuple[Callable, tuple]]:
    """Each phase of one iteration of `tr` jitted alone, with the inputs it gets in the
    iteration (the phases run once here, in order, each on its predecessors' outputs), and the
    fused iteration on the state before the actor and critic updates: name -> (jitted fn,
    args)."""
    ph = tr.phases
    calls: dict[str, tuple[Callable, tuple]] = {}

    def add(name: str, fn: Callable, *args):
        calls[name] = (jax.jit(fn), args)
        return calls[name][0](*args)

    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    (env_state, full), batch = add("collect", ph["collect"], ts, key)
    ts = ts.replace(env=env_state, full_episode=full)
    ts, d = add("prepare", ph["prepare"], ts, batch)
    ts, _ = add("model fit", ph["model fit"], ts, key, d)
    adv, _ = add("credit", ph["credit"], ts, key, d)
    add("actor", ph["actor"], ts, key, batch, adv)
    add("critic", ph["critic"], ts, key, d)
    calls["iteration"] = (jax.jit(tr.iteration), (ts,))  # compiled where it is first called
    return calls


def profile_phases(cfg: TrainConfig, repeats: int) -> dict:
    """Seconds per call of each phase (`phases_s`), their sum and the fused iteration's."""
    times = {
        name: timed(fn, *args, repeats=repeats)[0]
        for name, (fn, args) in phase_calls(make_trainer(cfg)).items()
    }
    t_iter = times.pop("iteration")
    return {"phases_s": times, "sum_s": sum(times.values()), "iteration_s": t_iter}


def raw_stepping_s(cfg: TrainConfig) -> float:
    """Seconds of raw stepping (random actions, `env_throughput`) of cfg's E envs x T steps."""
    c = cfg.resolved()
    r = env_throughput.measure(
        c.env, c.num_envs, c.rollout_length, c.solver_iterations, c.ls_iterations
    )
    return r["seconds_per_call"]


def phase_table(r: dict, n_envs: int, length: int) -> str:
    """ms and share of each phase, their sum against the fused iteration, and (where
    measured) collect and the iteration against raw stepping."""
    rows = [
        f"  {k:10s} {v * 1e3:9.2f} ms  {100 * v / r['sum_s']:5.1f} %"
        for k, v in r["phases_s"].items()
    ]
    rows.append(
        f"  {'sum':10s} {r['sum_s'] * 1e3:9.2f} ms;  fused iteration {r['iteration_s'] * 1e3:.2f} ms"
    )
    if "raw_stepping_s" in r:
        raw = r["raw_stepping_s"]
        rows.append(
            f"  raw stepping of the same {n_envs} x {length} steps {raw * 1e3:.2f} ms: "
            f"collect {r['phases_s']['collect'] / raw:.2f} x, "
            f"iteration {r['iteration_s'] / raw:.2f} x"
        )
    return "\n".join(rows)


def by_phase(args: argparse.Namespace, cfg: TrainConfig) -> tuple[str, dict]:
    r = profile_phases(cfg, args.repeats)
    if not args.no_raw:
        r["raw_stepping_s"] = raw_stepping_s(cfg)
    table = phase_table(r, args.n_envs, args.rollout_length)
    return table, {**config_fields(args, cfg), **r}


# ------------------------------------------------------------------------------ --by stage

STAGES = ("raw", "policy", "log-prob", "collect")


def stage_fns(tr: Trainer, ts: TrainState) -> dict[str, Callable]:
    """The STAGES as functions (env_state, key) -> outputs, for one seed's TrainState `ts`."""
    cfg, env = tr.config, tr.env
    v_step = jax.vmap(env.step)
    log_std = nets.actor_log_std(ts.actor, cfg.fixed_std)
    mask = jnp.asarray(env.action_mask, jnp.float32)
    length = cfg.rollout_length

    def policy_action(state, k):
        obs = rollout.observe(ts.obs_stats, state.obs, cfg.obs_norm)
        mean = nets.actor_apply(ts.actor, obs)
        return mean, mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)

    def raw_body(state, k):
        shape = (state.reward.shape[0], env.n_agents, env.act_dim)
        return v_step(state, jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)), None

    def policy_body(state, k):
        return v_step(state, policy_action(state, k)[1]), None

    def logp_body(state, k):
        mean, action = policy_action(state, k)
        return v_step(state, action), ppo.gaussian_log_prob(mean, log_std, action, mask)

    def scanned(body):
        return lambda state, key: jax.lax.scan(body, state, jax.random.split(key, length))

    def collect(state, key):
        return rollout.collect(
            env, ts.actor, ts.obs_stats, state, ts.full_episode, key,
            length=length, obs_norm=cfg.obs_norm, fixed_std=cfg.fixed_std,
        )  # fmt: skip

    bodies = {"raw": raw_body, "policy": policy_body, "log-prob": logp_body}
    return {**{k: scanned(b) for k, b in bodies.items()}, "collect": collect}


def profile_stages(cfg: TrainConfig, repeats: int, rounds: int) -> dict[str, float]:
    """Seconds per call of each stage from the same initial state: every stage compiled and
    warmed up first, then `rounds` rounds over the stages in turn (median of `repeats` calls
    each); a stage's time is its fastest round."""
    tr = make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    fns = {name: jax.jit(fn) for name, fn in stage_fns(tr, ts).items()}
    for f in fns.values():
        for _ in range(2):
            jax.block_until_ready(f(ts.env, key))
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, f in fns.items():
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                jax.block_until_ready(f(ts.env, key))
                times.append(time.perf_counter() - t)
            best[name] = min(best[name], statistics.median(times))
    return best


def stage_table(stages: dict[str, float], steps: int) -> str:
    rows = [f"  {'stage':9s} {'ms/call':>9s} {'env-steps/s':>12s} {'x raw':>6s}"]
    for name, s in stages.items():
        rows.append(f"  {name:9s} {s * 1e3:9.2f} {steps / s:12,.0f} {stages['raw'] / s:6.2f}")
    return "\n".join(rows)


def by_stage(args: argparse.Namespace, cfg: TrainConfig) -> tuple[str, dict]:
    stages = profile_stages(cfg, args.repeats, args.rounds)
    rec = {
        "label": args.label,
        "env": args.env,
        "n_envs": args.n_envs,
        "rollout_length": args.rollout_length,
        "rounds": args.rounds,
        "stages_s": stages,
        "ratio_to_raw": {k: stages["raw"] / v for k, v in stages.items()},
    }
    return stage_table(stages, args.n_envs * args.rollout_length), rec


# ----------------------------------------------------------------------------- --by kernel


def sequential_steps(cfg: TrainConfig) -> dict[str, int]:
    """The sequential steps of each call: env steps of the rollout, optimizer steps of a fit,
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
    """Raw stepping of the same envs from the same state (the stage `raw`: collect's floor),
    the phases and the fused iteration: name -> (jitted fn, args)."""
    tr = make_trainer(cfg)
    calls = phase_calls(tr)
    ts, key = calls["collect"][1]
    raw = stage_fns(tr, ts)["raw"]
    return {"raw stepping": (jax.jit(raw), (ts.env, key)), **calls}


def profile_kernels(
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
        wall, _ = timed(fn, *args, repeats=repeats)
        names = hlo_instruction_names(fn, args) if jax.default_backend() == "cpu" else None
        keep = trace_dir and os.path.join(trace_dir, name.replace(" ", "_") + ".trace.json.gz")
        kernels = kernel_events(trace_one(fn, args, keep), names)
        out[name] = {"wall_ms": 1e3 * wall, "steps": steps[name], **summarize(kernels, steps[name])}
    return out


def kernel_table(phases: dict[str, dict]) -> str:
    """One row per call (wall ms, steps, kernels, per step, busy ms and share, µs a kernel),
    then each call's kinds per step and its four costliest kernels."""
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
            per_kind = (
                f"{k} {v['per_step']:.1f} ({v['total_ms']:.2f} ms)" for k, v in p["kinds"].items()
            )
            rows.append(f"{name} per step: " + ", ".join(per_kind))
    for name, p in phases.items():
        if p["top"]:
            top = (f"{t['name']} x{t['count']} {t['total_ms']:.2f} ms" for t in p["top"][:4])
            rows.append(f"{name}: " + "; ".join(top))
    return "\n".join(rows)


def by_kernel(args: argparse.Namespace, cfg: TrainConfig) -> tuple[str, dict]:
    only = args.calls.split(",") if args.calls else None
    phases = profile_kernels(cfg, args.repeats, args.trace_dir, only)
    if not any(p["kernels"] for p in phases.values()):
        raise SystemExit(
            "the traces hold no kernels (on a GPU the profiler needs CUPTI: "
            "pip's nvidia-cuda-cupti)"
        )
    return kernel_table(phases), {**config_fields(args, cfg), "phases": phases}


# ------------------------------------------------------------------------------------ main

MODES = {  # --by: (measure, the results file's stem)
    "phase": (by_phase, "phase_profile"),
    "stage": (by_stage, "collect_profile"),
    "kernel": (by_kernel, "kernel_profile"),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--by", choices=tuple(MODES), default="phase")
    add_config_args(ap)
    ap.add_argument("--repeats", type=int, default=5, help="timed calls (per round for stage)")
    ap.add_argument("--rounds", type=int, default=3, help="stage: rounds over the stages")
    ap.add_argument("--no-raw", action="store_true", help="phase: skip raw stepping")
    ap.add_argument("--trace-dir", default=None, help="kernel: keep the raw traces here")
    ap.add_argument(
        "--calls", default=None, help="kernel: a comma-separated subset, e.g. 'collect,actor'"
    )
    ap.add_argument("--label", default="", help="stored in the record (e.g. the code's version)")
    ap.add_argument(
        "--out", default=None, help="default: benchmarks/results/<mode's file>_<platform>.json"
    )
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    xla_flags.for_this_process()  # before the first JAX computation
    args = parse_args(argv)
    cfg = config(args)
    measure, stem = MODES[args.by]
    table, fields = measure(args, cfg)
    card = card_name()
    print(
        f"{args.env} {args.n_envs} envs x {args.rollout_length} steps, credit={args.credit} "
        f"M={args.samples} on {card}, by {args.by}"
    )
    print(table)
    rec = {**records.stamp(card), **fields}
    out = args.out or f"benchmarks/results/{stem}_{jax.default_backend()}.json"
    records.save(out, records.load(out) + [rec])
    return rec


if __name__ == "__main__":
    main()
