"""One iteration's actor and critic fits, XLA's optimizer steps against the Pallas kernels of
`--fit-kernels pallas` (mbca_jax.kernels.actor_step, fused_critic_step), on the robot's shapes at
a config's batch and minibatches.

Both sides get the same data (random, of the trainer's shapes: B = num_envs x rollout_length
transitions, the robot's N, O, A and S, the config's widths), the same key (so the same
minibatches) and run the fit's epochs x minibatches steps in one jitted call; the table gives ms
per call (best of --repeats), us per optimizer step, and the largest difference of the
parameters after the call (float rounding in other orders; on a GPU both sides' dots are TF32).

    python benchmarks/fit_steps.py                        # GPU: both robots at figure 1's 4096
    python benchmarks/fit_steps.py --envs ant --n-envs 8 --rows 8 --out /tmp/f.json   # CPU

Records ({card, jax, date, env, partition, n_envs, fit, batch, minibatches, steps, rows,
num_warps, split, xla_ms, pallas_ms, xla_us_per_step, pallas_us_per_step, speedup,
max_param_diff}) replace older ones with the same card / env / partition / n_envs / fit / rows /
num_warps / split in --out (`split`: the reduction and Adam kernels take one program per net
and leaf, as the package does; False: one per net, an earlier layout); --profile adds each
side's kernels per step, busy time and costliest kernels (`kernels`).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import os
import sys
import types

import jax
import jax.numpy as jnp
import optax

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import profiler as kp  # noqa: E402  (the trace reading)
from semivalue_kernels import timeit  # noqa: E402

from mbca_jax import algorithm, envs  # noqa: E402
from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.envs import DEFAULT_PARTITION  # noqa: E402
from mbca_jax.kernels import actor_step as fas  # noqa: E402
from mbca_jax.kernels import critic_step as fcs  # noqa: E402
from mbca_jax.learn import networks as nets  # noqa: E402
from mbca_jax.learn import ppo  # noqa: E402
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402
from mbca_jax.run.records import load, save, stamp  # noqa: E402

DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results", "fit_steps_gpu.json")
FITS = ("actor", "critic")


def actor_problem(cfg: TrainConfig, env, rows: int, warps: int, key: jax.Array):
    """(xla, pallas, args): the two jitted (key, data, params, opt) -> ((params, opt), info)
    of the actors' PPO epochs and their arguments."""
    n, o, a, b = env.n_agents, env.obs_dim, env.act_dim, cfg.steps_per_iteration
    k = jax.random.split(key, 5)
    actor = nets.actor_init(k[0], n, o, a, cfg.actor_hidden, init_log_std=cfg.init_log_std)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.actor_lr))
    mask = jnp.asarray(env.action_mask, jnp.float32)
    obs = jax.random.normal(k[1], (b, n, o))
    mean = nets.actor_apply(actor, obs)
    act = mean + jnp.exp(actor.log_std) * jax.random.normal(k[2], mean.shape)
    logp = ppo.gaussian_log_prob(mean, actor.log_std, act, mask)
    logp = logp + 0.05 * jax.random.normal(k[3], logp.shape)  # behaviour policy != current
    data = {"obs": obs, "action": act, "logp": logp, "adv": jax.random.normal(k[4], (b, n))}
    setup = types.SimpleNamespace(cfg=cfg, act_mask=mask)
    update = functools.partial(algorithm._fit, tx, functools.partial(algorithm._actor_loss, setup))
    xla = lambda key, data, actor, opt: ppo.minibatch_epochs(
        key, data, cfg.ppo_epochs, cfg.ppo_minibatches, update, (actor, opt)
    )
    pallas = lambda key, data, actor, opt: fas.actor_epochs(
        key, data, actor, opt, mask, num_epochs=cfg.ppo_epochs,
        num_minibatches=cfg.ppo_minibatches, clip_eps=cfg.clip_eps,
        entropy_coef=cfg.entropy_coef, lr=cfg.actor_lr, max_grad_norm=cfg.max_grad_norm,
        fixed_std=cfg.fixed_std, rows=rows, num_warps=warps,
    )  # fmt: skip
    return jax.jit(xla), jax.jit(pallas), (data, actor, tx.init(actor))


def critic_problem(cfg: TrainConfig, env, rows: int, warps: int, key: jax.Array):
    """As `actor_problem`, for the critic's regression on λ-returns."""
    k = jax.random.split(key, 3)
    critic = nets.critic_init(k[0], env.state_dim, cfg.critic_hidden)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.critic_lr))
    b = cfg.steps_per_iteration
    data = {"s": jax.random.normal(k[1], (b, env.state_dim)), "ret": jax.random.normal(k[2], (b,))}
    loss = lambda p, mb: (ppo.value_loss(nets.critic_apply(p, mb["s"]), mb["ret"]), {})
    update = functools.partial(algorithm._fit, tx, loss)
    xla = lambda key, data, critic, opt: ppo.minibatch_epochs(
        key, data, cfg.critic_epochs, cfg.ppo_minibatches, update, (critic, opt)
    )
    pallas = lambda key, data, critic, opt: fcs.critic_epochs(
        key, data["s"], data["ret"], critic, opt, num_epochs=cfg.critic_epochs,
        num_minibatches=cfg.ppo_minibatches, lr=cfg.critic_lr,
        max_grad_norm=cfg.max_grad_norm, rows=rows, num_warps=warps,
    )  # fmt: skip
    return jax.jit(xla), jax.jit(pallas), (data, critic, tx.init(critic))


def measure(
    env_name: str, n_envs: int, fit: str, rows: int, warps: int, repeats: int, profile: bool
) -> dict:
    cfg = TrainConfig(
        env=env_name, partition=DEFAULT_PARTITION[env_name], num_envs=n_envs, num_seeds=1
    )
    env = envs.make(cfg.env, partition=cfg.partition)
    make = actor_problem if fit == "actor" else critic_problem
    xla, pallas, (data, params, opt) = make(cfg, env, rows, warps, jax.random.PRNGKey(0))
    args = (jax.random.PRNGKey(1), data, params, opt)
    (xp, _), _ = xla(*args)
    (pp, _), _ = pallas(*args)
    diff = max(jax.tree.leaves(jax.tree.map(lambda x, y: float(jnp.max(jnp.abs(x - y))), xp, pp)))
    epochs = cfg.ppo_epochs if fit == "actor" else cfg.critic_epochs
    steps = epochs * cfg.ppo_minibatches
    xla_ms, pallas_ms = (1e3 * min(timeit(f, *args, repeats=repeats)) for f in (xla, pallas))
    kernels = {}
    if profile:
        for name, fn in (("xla", xla), ("pallas", pallas)):
            names = kp.hlo_instruction_names(fn, args) if jax.default_backend() == "cpu" else None
            summary = kp.summarize(kp.kernel_events(kp.trace_one(fn, args), names), steps)
            kernels[name] = {k: summary[k] for k in ("kernels_per_step", "busy_ms", "span_ms")}
            kernels[name]["top"] = summary["top"][:8]
    return {
        **stamp(card_name()),
        "env": env_name,
        "partition": DEFAULT_PARTITION[env_name],
        "n_envs": n_envs,
        "fit": fit,
        "batch": cfg.steps_per_iteration,
        "minibatches": cfg.ppo_minibatches,
        "steps": steps,
        "rows": rows,
        "num_warps": warps,
        "split": True,
        "xla_ms": xla_ms,
        "pallas_ms": pallas_ms,
        "xla_us_per_step": 1e3 * xla_ms / steps,
        "pallas_us_per_step": 1e3 * pallas_ms / steps,
        "speedup": xla_ms / pallas_ms,
        "max_param_diff": diff,
        **({"kernels": kernels} if kernels else {}),
    }


KEY = ("card", "env", "partition", "n_envs", "fit", "rows", "num_warps", "split")
HEADER = (
    f"{'env':12} {'fit':6} {'rows':>5} {'warps':>5} {'steps':>6} {'xla ms':>8} "
    f"{'pallas ms':>9} {'xla us/step':>11} {'pallas us/step':>14} {'speedup':>7} {'max diff':>9}"
)


def line(r: dict) -> str:
    return (
        f"{r['env']:12} {r['fit']:6} {r['rows']:>5} {r['num_warps']:>5} {r['steps']:>6} "
        f"{r['xla_ms']:>8.2f} {r['pallas_ms']:>9.2f} {r['xla_us_per_step']:>11.1f} "
        f"{r['pallas_us_per_step']:>14.1f} {r['speedup']:>7.2f} {r['max_param_diff']:>9.2e}"
    )


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--fits", default=",".join(FITS))
    ap.add_argument("--n-envs", type=int, default=4096)
    ap.add_argument("--rows", default="64", help="row blocks of the gradient kernels to try")
    ap.add_argument("--warps", default="4", help="Triton warps per program to try")
    ap.add_argument("--profile", action="store_true", help="trace one call of each: kernels")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=DEFAULT_OUT)
    args = ap.parse_args()
    if bad := set(args.fits.split(",")) - set(FITS):
        ap.error(f"--fits: unknown {sorted(bad)}; known: {', '.join(FITS)}")
    records = load(args.out)
    print(HEADER)
    for env, fit, rows, warps in itertools.product(
        args.envs.split(","),
        args.fits.split(","),
        [int(r) for r in args.rows.split(",")],
        [int(w) for w in args.warps.split(",")],
    ):
        r = measure(env, args.n_envs, fit, rows, warps, args.repeats, args.profile)
        records = [x for x in records if tuple(x.get(k) for k in KEY) != tuple(r[k] for k in KEY)]
        records.append(r)
        save(args.out, records)
        print(line(r), flush=True)
        for side, k in r.get("kernels", {}).items():
            top = ", ".join(
                f"{t['name'][:32]} {t['count']}x {t['total_ms']:.2f} ms" for t in k["top"][:4]
            )
            print(f"    {side}: {k['kernels_per_step']:.1f} kernels/step, busy {k['busy_ms']:.2f} "
                  f"of {k['span_ms']:.2f} ms: {top}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
