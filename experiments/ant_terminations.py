"""How Ant episodes end under uniform random actions: torso below the healthy height range (a
fall, z < 0.2) or above it (thrown up, z > 1.0), per physics solver setting, in MJX (the
trainer's env) and in MuJoCo C (`mj_step`, the reference simulator) on the same model.

    python experiments/ant_terminations.py --out experiments/results/ant_terminations_cpu.json

Each row: `--envs` envs x `--steps` control steps (5 physics steps each) with actions drawn
uniformly from [-1, 1] per step, episodes reset as the env does (qpos0 + U(-0.1, 0.1),
qvel 0.1 N(0, 1)), the 1000-step limit never reached. Rates are per env step, so rows with
different env counts compare.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

from mbca_jax import envs  # noqa: E402
from mbca_jax.run import xla_flags  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))
from trainer_throughput import card_name  # noqa: E402

SOLVERS = ((2, 4), (4, 50), (1, 4))  # mbca_jax's default, the XML's, Brax's Ant PPO


def mjx_row(iterations: int, ls_iterations: int, n_envs: int, steps: int) -> dict:
    """Terminations below / above and torso height quantiles of the MJX env."""
    env = envs.make("ant", solver_iterations=iterations, ls_iterations=ls_iterations)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n_envs))
    shape = (n_envs, env.n_agents, env.act_dim)

    def body(s, key):
        a = jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)
        s = jax.vmap(env.step)(s, a)
        below, above = env.height_outside(s.next_global_obs)
        z = s.next_global_obs[:, env._z_state]
        return s, (s.terminated & below, s.terminated & above, z)

    keys = jax.random.split(jax.random.PRNGKey(1), steps)
    t = time.perf_counter()
    _, (below, above, z) = jax.jit(lambda s: jax.lax.scan(body, s, keys))(state)
    return row("mjx", iterations, ls_iterations, n_envs, steps, below, above, z, t)


def mujoco_row(iterations: int, ls_iterations: int, n_envs: int, steps: int) -> dict:
    """The same count with MuJoCo C stepping the same model one env at a time."""
    m = envs.load_model("ant")
    m.opt.iterations, m.opt.ls_iterations = iterations, ls_iterations
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lo, hi = envs.task_spec("ant").healthy_z_range

    def reset() -> None:
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m.qpos0 + rng.uniform(-0.1, 0.1, m.nq)
        d.qvel[:] = 0.1 * rng.standard_normal(m.nv)

    below, above, z = (np.zeros((steps, n_envs)) for _ in range(3))
    t = time.perf_counter()
    for e in range(n_envs):
        reset()
        for s in range(steps):
            d.ctrl[:] = rng.uniform(-1.0, 1.0, m.nu)
            for _ in range(5):
                mujoco.mj_step(m, d)
            z[s, e] = d.qpos[2]
            below[s, e], above[s, e] = z[s, e] < lo, z[s, e] > hi
            if below[s, e] or above[s, e]:
                reset()
    return row("mujoco", iterations, ls_iterations, n_envs, steps, below, above, z, t)


def row(sim, iterations, ls_iterations, n_envs, steps, below, above, z, t0) -> dict:
    below, above, z = (np.asarray(x, dtype=float) for x in (below, above, z))
    n = n_envs * steps
    return {
        "simulator": sim,
        "solver_iterations": iterations,
        "ls_iterations": ls_iterations,
        "envs": n_envs,
        "steps": steps,
        "below_per_step": float(below.sum() / n),
        "above_per_step": float(above.sum() / n),
        "mean_episode_steps": float(n / max(below.sum() + above.sum(), 1.0)),
        "z_median": float(np.median(z)),
        "z_p99": float(np.percentile(z, 99)),
        "z_max": float(z.max()),
        "seconds": time.perf_counter() - t0,
    }


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", type=int, default=64, help="MJX envs (MuJoCo C: a quarter)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = [mjx_row(i, ls, args.envs, args.steps) for i, ls in SOLVERS]
    rows += [mujoco_row(i, ls, max(args.envs // 4, 1), args.steps) for i, ls in SOLVERS[:2]]
    print(
        "| simulator | solver | envs x steps | ended below / step | above / step | "
        "mean episode | torso z median / p99 / max |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['simulator']} | {r['solver_iterations']} / {r['ls_iterations']} "
            f"| {r['envs']} x {r['steps']} | {r['below_per_step']:.4f} | {r['above_per_step']:.4f} "
            f"| {r['mean_episode_steps']:.0f} | {r['z_median']:.2f} / {r['z_p99']:.2f} / "
            f"{r['z_max']:.2f} |"
        )
    if args.out:
        meta = {"card": card_name(), "jax": jax.__version__, "mujoco": mujoco.__version__}
        with open(args.out, "w") as f:
            json.dump({**meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
