"""Steady-state env-steps/sec of the whole training loop (collect, model fit, credit, PPO,
critic) per credit method, against raw MJX stepping of the same envs on the same device.

    python benchmarks/trainer_throughput.py --envs halfcheetah --n-envs 4096 \
        --methods shared,model-1,model-0,q-1 --out benchmarks/results/trainer_throughput_gpu.json

A method is `shared` (MAPPO), `model-M` (MB-Shapley with M samples, 0 = exact) or `q-M`
(Q-Shapley). Compile time is measured on its own (AOT); the timed call comes after two warm-up
calls that feed the chunk its own output (no recompilation inside the timed region).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp

from mbca_jax.config import TrainConfig
from mbca_jax.envs import DEFAULT_PARTITION
from mbca_jax.train import make_trainer


def raw_rate(cfg: TrainConfig, steps: int) -> float:
    env = cfg.make_env()
    e = cfg.num_envs

    @jax.jit
    def rollout(state, key):
        def f(s, k):
            a = jax.random.uniform(k, (e, env.n_agents, env.act_dim), minval=-1, maxval=1)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward.mean()

        return jax.lax.scan(f, state, jax.random.split(key, steps))

    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), e))
    for i in range(2):
        s, r = rollout(s, jax.random.PRNGKey(i))
    jax.block_until_ready(r)
    t = time.perf_counter()
    s, r = rollout(s, jax.random.PRNGKey(9))
    jax.block_until_ready(r)
    return e * steps / (time.perf_counter() - t)


def method_config(base: TrainConfig, method: str) -> TrainConfig:
    if method == "shared":
        return dataclasses.replace(base, credit="shared")
    credit, m = method.split("-")
    return dataclasses.replace(base, credit=credit, samples=int(m))


def measure(cfg: TrainConfig) -> dict:
    tr = make_trainer(cfg)
    ts = tr.init_seeds(jax.random.PRNGKey(0))
    t = time.perf_counter()
    compiled = tr.chunk.lower(ts).compile()
    compile_s = time.perf_counter() - t
    for _ in range(2):
        ts, m = compiled(ts)
    jax.block_until_ready(m)
    times = []
    for _ in range(2):
        t = time.perf_counter()
        ts, m = compiled(ts)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    dt = min(times)
    steps = cfg.seeds * cfg.steps_per_iteration * cfg.iterations_per_chunk
    mem = None
    try:
        stats = jax.devices()[0].memory_stats() or {}
        mem = stats.get("peak_bytes_in_use", 0) / 2**30 or None
    except Exception:  # noqa: BLE001 - CPU has no memory stats
        pass
    return {
        "steps_per_sec": steps / dt,
        "compile_s": compile_s,
        "seconds_per_iteration": dt / cfg.iterations_per_chunk,
        "peak_mem_gb": mem,
        "finite": bool(all(bool(jnp.all(v)) for k, v in m.items() if k.startswith("finite_"))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--partition", default=None)
    ap.add_argument("--n-envs", default="1024,4096")
    ap.add_argument("--methods", default="shared,model-1,model-3,model-5,model-0,q-1")
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=4, help="iterations per timed chunk")
    ap.add_argument("--model-minibatch-size", type=int, default=2048)
    ap.add_argument("--credit-chunk", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    card = jax.devices()[0].device_kind
    out = args.out or f"benchmarks/results/trainer_throughput_{jax.devices()[0].platform}.json"
    records = json.load(open(out)) if os.path.exists(out) else []
    for env in args.envs.split(","):
        for n in (int(x) for x in args.n_envs.split(",")):
            base = TrainConfig(
                env=env,
                partition=args.partition,
                num_envs=n,
                rollout_length=args.rollout_length,
                iterations_per_chunk=args.iterations,
                model_minibatch_size=args.model_minibatch_size,
                credit_chunk=args.credit_chunk,
                total_steps=1,
            )
            raw = raw_rate(base, args.rollout_length * args.iterations)
            print(f"{env} {n} envs: raw MJX stepping {raw:,.0f} steps/s", flush=True)
            for method in args.methods.split(","):
                cfg = method_config(base, method)
                r = measure(cfg)
                rec = {
                    "card": card,
                    "jax": jax.__version__,
                    "date": time.strftime("%Y-%m-%d"),
                    "env": env,
                    "partition": args.partition or DEFAULT_PARTITION[env],
                    "n_envs": n,
                    "method": method,
                    "rollout_length": args.rollout_length,
                    "model_minibatch_size": args.model_minibatch_size,
                    **r,
                    "raw_steps_per_sec": raw,
                    "ratio_to_raw": r["steps_per_sec"] / raw,
                    "brax_ppo_steps_per_sec": None,
                }
                records.append(rec)
                print(
                    f"  {method:8s} {r['steps_per_sec']:>12,.0f} steps/s  {rec['ratio_to_raw']:.2f} x raw"
                    f"  compile {r['compile_s']:.1f}s  iter {r['seconds_per_iteration'] * 1e3:.1f} ms"
                    f"  mem {r['peak_mem_gb']}",
                    flush=True,
                )
                with open(out, "w") as f:
                    json.dump(records, f, indent=1)


if __name__ == "__main__":
    main()
