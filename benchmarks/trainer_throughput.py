"""Steady-state env-steps/sec of the whole training loop (collect, model fit, credit, PPO,
critic) per credit method, against raw MJX stepping of the same envs on the same device.

    python benchmarks/trainer_throughput.py --envs halfcheetah --n-envs 4096 \\
        --methods shared,model-1,model-0,q-1 --out benchmarks/results/trainer_throughput_gpu.json

A method is `shared` (MAPPO), `model-M` (MB-Shapley with M samples, 0 = exact) or `q-M`
(Q-Shapley). Per method: `init_s` is the first (compiling) call of the jitted init,
`compile_s` the ahead-of-time lowering + compilation of the scanned chunk alone; the timed
calls come after warm-up calls that feed the chunk its own output (no recompilation inside the
timed region); `steps_per_sec` is the best of the timed calls. `peak_mem_gb` is the compiled
chunk's device footprint from XLA's memory analysis (arguments + outputs + temporaries +
code - aliased), a per-program number that does not depend on what ran before in the process;
`process_peak_mem_gb` is the allocator's peak since the process started (None on CPU).
compare.py is the script that puts these next to raw stepping and Brax's PPO.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp

from mbca_jax.config import TrainConfig
from mbca_jax.envs import DEFAULT_PARTITION
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.cache import enable_compile_cache
from mbca_jax.run.hardware import card_name
from mbca_jax.run.records import stamp
from mbca_jax.train import make_trainer

METHODS = ("shared", "model-1", "model-3", "model-5", "model-0", "q-1")
MODEL_MINIBATCH_SIZE = 8192  # figure 1's (experiments/gpu_overall.sh)


def use_compile_cache(path: str) -> None:
    """JAX's persistent compilation cache in `path`. Programs that lower to the same HLO are
    compiled once: the init of `model-1`, `model-3`, `model-5` and `model-0` (the chunks of
    different methods differ, so `compile_s` stays a cold compilation in a fresh `path`)."""
    enable_compile_cache(path, min_compile_time_s=0.0, min_entry_size_bytes=0, override=True)


def base_config(
    env: str,
    n_envs: int,
    partition: str | None = None,
    rollout_length: int = 16,
    iterations: int = 4,
    model_minibatch_size: int = MODEL_MINIBATCH_SIZE,
    credit_chunk: int = 0,
    num_minibatches: int = 0,
    seeds: int = 1,
    physics_impl: str = "jax",
) -> TrainConfig:
    """The benchmark's training config: one seed of `n_envs` envs (the batch raw stepping is
    timed at) and figure 1's learning settings, model minibatches of 8192 (capped at one
    iteration's batch) and the trainer's automatic PPO minibatch count (`num_minibatches` 0:
    32 at 4096 envs x 16 steps)."""
    return TrainConfig(
        env=env,
        partition=partition,
        num_seeds=seeds,
        num_envs=n_envs,
        rollout_length=rollout_length,
        iterations_per_chunk=iterations,
        model_minibatch_size=min(model_minibatch_size, n_envs * rollout_length),
        credit_chunk=credit_chunk,
        num_minibatches=num_minibatches,
        physics_impl=physics_impl,
        total_steps=1,
    )


PALLAS = "+pallas"  # a method name's suffix: --fit-kernels pallas


def parse_method(method: str) -> tuple[str, int]:
    """(credit, samples) of a method name: "shared" -> ("shared", 1), "model-M" / "q-M" ->
    (credit, M) with M >= 0 (0: exact), each optionally with the suffix "+pallas"
    (`--fit-kernels pallas`); ValueError naming the accepted forms otherwise."""
    method = method.removesuffix(PALLAS)
    if method == "shared":
        return "shared", 1
    credit, _, m = method.partition("-")
    if credit in ("model", "q") and m.isdigit():
        return credit, int(m)
    raise ValueError(
        f"method {method!r}: expected shared, model-M or q-M (M coalitions per agent, 0 = exact),"
        f" optionally ending in {PALLAS}"
    )


def check_methods(ap: argparse.ArgumentParser, methods: str) -> None:
    """Exit through `ap.error` naming the first bad name of a comma list of methods ('' or
    empty items allowed: none)."""
    for method in filter(None, methods.split(",")):
        try:
            parse_method(method)
        except ValueError as e:
            ap.error(f"--methods: {e}")


def method_config(base: TrainConfig, method: str) -> TrainConfig:
    """`base` with the credit method `method` ("shared", "model-M", "q-M", each with an optional
    "+pallas": the actors' and critic's steps as Pallas kernels)."""
    credit, samples = parse_method(method)
    base = dataclasses.replace(base, fit_kernels="pallas" if method.endswith(PALLAS) else "xla")
    if credit == "shared":
        return dataclasses.replace(base, credit="shared")
    return dataclasses.replace(base, credit=credit, num_samples=samples)


def program_mem_gb(compiled: Any) -> float | None:
    """Device memory of one compiled program in GiB, from XLA's memory analysis."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - backends without the analysis
        return None
    if ma is None:
        return None
    total = (
        ma.argument_size_in_bytes
        + ma.output_size_in_bytes
        + ma.temp_size_in_bytes
        + ma.generated_code_size_in_bytes
        - ma.alias_size_in_bytes
    )
    return total / 2**30


def process_peak_mem_gb() -> float | None:
    """The device allocator's peak since the process started, GiB (None on CPU)."""
    try:
        stats = jax.local_devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001 - CPU has no memory stats
        return None
    peak = stats.get("peak_bytes_in_use")
    return peak / 2**30 if peak else None


def measure(
    cfg: TrainConfig, warmup: int = 2, repeats: int = 2, devices: int = 1
) -> dict[str, Any]:
    """Compile and time `cfg`'s scanned chunk (see module doc for the fields), sharded over
    `devices` devices when > 1 (mbca_jax.run.parallel)."""
    tr = make_trainer(cfg)
    if devices > 1:
        from mbca_jax.run import parallel

        tr = parallel.shard_trainer(tr, parallel.make_mesh(cfg, devices))
    t = time.perf_counter()
    ts = jax.block_until_ready(tr.init_seeds(jax.random.PRNGKey(0)))
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    compiled = tr.chunk.lower(ts).compile()
    compile_s = time.perf_counter() - t
    m = None
    for _ in range(warmup):
        ts, m = compiled(ts)
    jax.block_until_ready(m)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        ts, m = compiled(ts)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    dt = min(times)
    steps = cfg.num_seeds * cfg.steps_per_iteration * cfg.iterations_per_chunk
    return {
        "steps_per_sec": steps / dt,
        "compile_s": compile_s,
        "init_s": init_s,
        "seconds_per_iteration": dt / cfg.iterations_per_chunk,
        "peak_mem_gb": program_mem_gb(compiled),
        "process_peak_mem_gb": process_peak_mem_gb(),
        "finite": bool(all(bool(jnp.all(v)) for k, v in m.items() if k.startswith("finite_"))),
    }


def key_fields(env: str, partition: str, n_envs: int, method: str) -> dict[str, Any]:
    """The fields every benchmark record starts with: card, versions, date and what ran."""
    return {
        **stamp(card_name()),
        "env": env,
        "partition": partition,
        "n_envs": n_envs,
        "method": method,
    }


def record(cfg: TrainConfig, method: str, r: dict[str, Any]) -> dict[str, Any]:
    """One JSON record: card, versions, date, the config's scale and `r`."""
    part = cfg.partition or DEFAULT_PARTITION[cfg.env]
    part = part if isinstance(part, str) else json.dumps(part)
    return {
        **key_fields(cfg.env, part, cfg.num_envs, method),
        "seeds": cfg.num_seeds,
        "rollout_length": cfg.rollout_length,
        "iterations_per_chunk": cfg.iterations_per_chunk,
        "model_minibatch_size": cfg.model_minibatch_size,
        "ppo_minibatches": cfg.ppo_minibatches,
        "credit_chunk": cfg.credit_chunk,  # states per credit pass (0: all at once)
        "solver_iterations": cfg.resolved().solver_iterations,
        "ls_iterations": cfg.ls_iterations,
        "physics_impl": cfg.physics_impl,
        # the user's XLA flags (those beside the package's own, which every process sets)
        "xla_flags": os.environ.get("XLA_FLAGS", "")
        .replace(f"{xla_flags.CPU_SCHEDULER_FLAG}=false", "")
        .strip(),
        **r,
    }


def fmt(rec: dict[str, Any]) -> str:
    """One table line of a method record."""
    mem = rec["peak_mem_gb"]
    return (
        f"  {rec['method']:8s} {rec['steps_per_sec']:>12,.0f} steps/s"
        f"  compile {rec['compile_s']:6.1f}s  init {rec['init_s']:5.1f}s"
        f"  iter {rec['seconds_per_iteration'] * 1e3:8.1f} ms"
        f"  mem {'-' if mem is None else f'{mem:.3f} GB'}"
    )


def raw_steps_per_sec(base: TrainConfig, steps: int) -> float:
    """Raw stepping of `base`'s envs on its physics implementation, `steps` control steps a
    call: env_throughput.py's rollout on MJX-JAX, physics_impl.py's on MJX-Warp (its default
    per-world contact and constraint budgets)."""
    if base.physics_impl == "warp":
        import physics_impl

        ns = argparse.Namespace(steps=steps, repeats=2, naconmax=32, njmax=256)
        row = physics_impl.measure(base.env, "warp", base.num_envs, ns)
        if row["env_steps_per_s"] is None:
            raise SystemExit(f"MJX-Warp raw stepping failed: {row['error']}")
        return row["env_steps_per_s"]
    import env_throughput

    solver = base.resolved()  # the robot's own solver where the config leaves it unset
    return env_throughput.measure(
        base.env, base.num_envs, steps, solver.solver_iterations, solver.ls_iterations
    )["steps_per_sec"]


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    from mbca_jax.run import records as results

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--partition", default=None)
    ap.add_argument("--n-envs", default="1024,4096")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=4, help="iterations per timed chunk")
    ap.add_argument("--model-minibatch-size", type=int, default=MODEL_MINIBATCH_SIZE)
    ap.add_argument("--num-minibatches", type=int, default=0, help="PPO's; 0: automatic")
    ap.add_argument("--credit-chunk", type=int, default=0)
    ap.add_argument(
        "--physics-impl",
        default="jax",
        choices=("jax", "warp"),
        help="the MJX implementation the envs step on (raw stepping timed on the same one)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    check_methods(ap, args.methods)
    out = args.out or f"benchmarks/results/trainer_throughput_{jax.devices()[0].platform}.json"
    records = results.load(out)
    for env in args.envs.split(","):
        for n in (int(x) for x in args.n_envs.split(",")):
            base = base_config(
                env,
                n,
                args.partition,
                args.rollout_length,
                args.iterations,
                args.model_minibatch_size,
                args.credit_chunk,
                args.num_minibatches,
                physics_impl=args.physics_impl,
            )
            raw = raw_steps_per_sec(base, args.rollout_length * args.iterations)
            print(
                f"{env} {n} envs: raw MJX stepping ({args.physics_impl}) {raw:,.0f} steps/s",
                flush=True,
            )
            for method in args.methods.split(","):
                cfg = method_config(base, method)
                rec = record(cfg, method, measure(cfg))
                rec.update(
                    raw_steps_per_sec=raw,
                    ratio_to_raw=rec["steps_per_sec"] / raw,
                    brax_ppo_steps_per_sec=None,
                )
                records.append(rec)
                print(f"{fmt(rec)}  {rec['ratio_to_raw']:.2f} x raw", flush=True)
                results.save(out, records)


if __name__ == "__main__":
    main()
