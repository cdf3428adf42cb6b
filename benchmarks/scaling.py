"""Data-parallel scaling of the trainer: env-steps/sec on 1, 2, 4, 8 ... devices.

    python benchmarks/scaling.py --devices 1,2,4,8 --n-envs-per-device 4096 --out FILE.json

Weak scaling (default): every device keeps `--n-envs-per-device` envs, so the global batch
grows with the device count; `--strong` keeps the global batch at the 1-device size instead.
Efficiency = steps/sec on D devices / (D x steps/sec on 1 device). On a CPU, try it with
XLA_FLAGS=--xla_force_host_platform_device_count=4 (virtual devices sharing the cores: a
check that sharding works, not a speed-up).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from trainer_throughput import measure  # noqa: E402

from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.run import records as results  # noqa: E402
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="halfcheetah")
    ap.add_argument("--credit", default="model")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--devices", default="1,2,4,8", help="device counts (those visible are run)")
    ap.add_argument("--n-envs-per-device", type=int, default=4096)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=4, help="iterations per timed chunk")
    ap.add_argument("--model-minibatch-size", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--strong", action="store_true", help="fixed global batch")
    ap.add_argument("--out", default="benchmarks/results/scaling.json")
    args = ap.parse_args()

    counts = [d for d in map(int, args.devices.split(",")) if d <= jax.device_count()]
    base = TrainConfig(
        env=args.env,
        physics_impl="jax",  # Warp runs on one device (run.parallel.plan)
        credit=args.credit,
        num_samples=args.samples,
        num_seeds=args.seeds,
        rollout_length=args.rollout_length,
        iterations_per_chunk=args.iterations,
        model_minibatch_size=args.model_minibatch_size,
        num_minibatches=4,
    )
    records, one = [], None
    print(f"{'devices':>7} {'n_envs':>8} {'steps/s':>12} {'efficiency':>10} {'compile s':>9}")
    for d in counts:
        n_envs = args.n_envs_per_device * (1 if args.strong else d)
        cfg = dataclasses.replace(base, num_envs=n_envs)
        res = measure(cfg, repeats=args.repeats, devices=d)
        one = one or res["steps_per_sec"] / d
        eff = res["steps_per_sec"] / (d * one)
        rec = {
            **results.stamp(card_name()),
            "env": args.env,
            "credit": args.credit,
            "samples": args.samples,
            "devices": d,
            "n_envs": n_envs,
            "seeds": args.seeds,
            "scaling": "strong" if args.strong else "weak",
            "efficiency": eff,
            **res,
        }
        records.append(rec)
        print(
            f"{d:>7} {n_envs:>8} {res['steps_per_sec']:>12,.0f} {eff:>10.2f} {res['compile_s']:>9.1f}"
        )
    results.save(args.out, records)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
