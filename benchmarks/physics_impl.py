"""Raw physics throughput of MJX's two implementations on the robots' own models: MJX-JAX
(`impl="jax"`, what the trainer runs) against MJX-Warp (`impl="warp"`, needs warp-lang and an
NVIDIA GPU), in one process, one card.

Per (robot, impl, env count): the robot's MjModel as `envs.make` builds it (its solver
settings), `n_envs` worlds from `qpos0` with small uniform noise, `--steps` control steps of
`frame_skip` physics steps each inside one jitted `lax.scan`, fixed per-world random controls.
Compile + first call, one warm-up call, then the median of `--repeats` timed calls
(`block_until_ready`). `env_steps_per_s` counts control steps (as benchmarks/env_throughput.py
does). The jax and warp rows of a robot start from the same states and controls; `max_qpos_diff`
is the largest |qpos_warp - qpos_jax| after the first call on the first 64 worlds (float32 on
both: a sanity check of the same physics, not a fidelity test).

    python benchmarks/physics_impl.py --out benchmarks/results/physics_impl_gpu.json   # a GPU
    python benchmarks/physics_impl.py --impls jax --n-envs 4 --steps 10 --out /tmp/p.json  # CPU

Rows: env, impl, n_envs, env_steps_per_s, compile_s, card, jax, date (and warp's version);
an impl that cannot run here gets a row with `env_steps_per_s` null and the reason in `error`.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mbca_jax import envs  # noqa: E402
from mbca_jax.run import (
    records,  # noqa: E402
    xla_flags,  # noqa: E402
)
from mbca_jax.run.hardware import card_name  # noqa: E402


def warp_version() -> str | None:
    """warp-lang's version, or None where it is not installed."""
    try:
        import warp

        return warp.__version__
    except Exception:  # noqa: BLE001 (an import of a CUDA library may fail in many ways)
        return None


def initial_data(m: Any, impl: str, n_envs: int, naconmax: int, njmax: int, seed: int = 0):
    """`n_envs` MJX data of model `m` for `impl`, qpos0 + U(-0.01, 0.01), and (n_envs, nu)
    random controls in the actuators' ranges: the same for both impls at the same seed."""
    from mujoco import mjx

    rng = np.random.default_rng(seed)
    qpos = m.qpos0[None] + rng.uniform(-0.01, 0.01, (n_envs, m.nq))
    lo, hi = m.actuator_ctrlrange.T
    ctrl = rng.uniform(lo, hi, (n_envs, m.nu))
    kw = {"naconmax": naconmax * n_envs, "njmax": njmax} if impl == "warp" else {}

    @jax.jit
    @jax.vmap
    def make(q, c):
        d = mjx.make_data(m, impl=impl, **kw)
        return d.replace(qpos=q.astype(jnp.float32), ctrl=c.astype(jnp.float32))

    return jax.block_until_ready(make(jnp.asarray(qpos), jnp.asarray(ctrl)))


def make_rollout(mx: Any, steps: int, frame_skip: int, impl: str):
    """jit of data -> data: `steps` control steps of `frame_skip` physics steps, every world
    at once (vmapped for jax; warp's FFI steps the batch itself)."""
    from mujoco import mjx

    step = functools.partial(mjx.step, mx)
    batched = jax.vmap(step) if impl == "jax" else step

    def control_step(d, _):
        d, _ = jax.lax.scan(lambda x, _: (batched(x), None), d, None, length=frame_skip)
        return d, None

    def rollout(d):
        return jax.lax.scan(control_step, d, None, length=steps)[0]

    options = {"xla_gpu_graph_min_graph_size": 1} if impl == "warp" else None
    return jax.jit(rollout, compiler_options=options)


def measure(name: str, impl: str, n_envs: int, args: argparse.Namespace) -> dict[str, Any]:
    """One row: compile, warm up, then the median of the timed calls; the first 64 worlds'
    qpos after the first call in `_qpos` (for the jax/warp comparison)."""
    from mujoco import mjx

    env = envs.make(name)
    m = env.mj_model
    row: dict[str, Any] = {"env": name, "impl": impl, "n_envs": n_envs, "steps": args.steps,
                           "frame_skip": env.n_frames}  # fmt: skip
    try:
        mx = mjx.put_model(m, impl=impl)
        d = initial_data(m, impl, n_envs, args.naconmax, args.njmax)
        roll = make_rollout(mx, args.steps, env.n_frames, impl)
        t0 = time.perf_counter()
        out = jax.block_until_ready(roll(d))
        row["compile_s"] = time.perf_counter() - t0
        row["_qpos"] = np.asarray(out.qpos[:64])
        jax.block_until_ready(roll(d))  # warm-up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(roll(d))
            times.append(time.perf_counter() - t0)
        row["env_steps_per_s"] = n_envs * args.steps / statistics.median(times)
    except Exception as e:  # noqa: BLE001 (the row says why this impl cannot run here)
        row["env_steps_per_s"] = None
        row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
    return row


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--impls", default="jax,warp")
    ap.add_argument("--n-envs", default="4096,16384")
    ap.add_argument("--steps", type=int, default=1000, help="control steps per timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--naconmax", type=int, default=32, help="warp: contacts per world")
    ap.add_argument("--njmax", type=int, default=256, help="warp: constraint rows per world")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    xla_flags.for_this_process()
    card = card_name()
    stamp = {**records.stamp(card), "warp": warp_version()}
    rows: list[dict[str, Any]] = []
    print(f"{'env':<12} {'impl':<5} {'n_envs':>7} {'env-steps/s':>13} {'compile s':>10}  note")
    for name in args.envs.split(","):
        for n in (int(x) for x in args.n_envs.split(",")):
            qpos = {}
            for impl in args.impls.split(","):
                row = {**stamp, **measure(name, impl, n, args)}
                if "_qpos" in row:
                    qpos[impl] = row.pop("_qpos")
                rows.append(row)
                if {"jax", "warp"} <= set(qpos):  # the warp row of this robot and env count
                    diff = float(np.max(np.abs(qpos["warp"] - qpos["jax"])))
                    next(r for r in rows[::-1] if r["impl"] == "warp")["max_qpos_diff"] = diff
                records.save(args.out, rows)
                sps = row["env_steps_per_s"]
                print(
                    f"{name:<12} {impl:<5} {n:>7} "
                    f"{'-' if sps is None else f'{sps:,.0f}':>13} "
                    f"{row.get('compile_s', float('nan')):>10.1f}  "
                    f"{row.get('error', '')}",
                    flush=True,
                )
    print(f"wrote {args.out} ({card}, jax {jax.__version__}, warp {stamp['warp']})")


if __name__ == "__main__":
    main()
