"""One iteration's actor, critic and model (f_s + f_r) fits, XLA's optimizer steps against the
Pallas kernels of `--fit-kernels pallas` (mbca_jax.fused_actor_step, fused_critic_step,
fused_model_step), on the robot's shapes at a config's batch and minibatches.

Both sides get the same data (random, of the trainer's shapes: B = num_envs x rollout_length
transitions, the robot's N, O, A and S, the config's widths), the same key (so the same
minibatches) and run the fit's epochs x minibatches steps in one jitted call; the table gives ms
per call (best of --repeats), us per optimizer step, and the largest difference of the
parameters after the call (float rounding in other orders; on a GPU both sides' dots are TF32).

    python benchmarks/fit_steps.py                        # GPU: both robots at figure 1's 4096
    python benchmarks/fit_steps.py --envs ant --n-envs 8 --rows 8 --model-minibatch-size 16 \
        --out /tmp/f.json                                 # CPU (interpret mode)

Records ({card, jax, date, env, partition, n_envs, fit, batch, minibatches, steps, rows,
num_warps, split, tile_rows, xla_ms, pallas_ms, xla_us_per_step, pallas_us_per_step, speedup,
max_param_diff}) replace older ones with the same card / env / partition / n_envs / fit / rows /
num_warps / split / tile_rows in --out (`split`: the reduction and Adam kernels take one
program per net and leaf, as the package does; False: one per net, an earlier layout;
`tile_rows`: the model's update kernel's tile, None for the other fits); --profile adds each
side's kernels per step, busy time and costliest kernels (`kernels`). The model fit takes
figure 1's model minibatches (--model-minibatch-size, 8192) and `model_epochs`.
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import kernel_profile as kp  # noqa: E402
from records import load, save, stamp  # noqa: E402
from semivalue_kernels import timeit  # noqa: E402

from mbca_jax import algorithm, credit_modes, envs, ppo  # noqa: E402
from mbca_jax import fused_actor_step as fas  # noqa: E402
from mbca_jax import fused_critic_step as fcs  # noqa: E402
from mbca_jax import fused_model_step as fms  # noqa: E402
from mbca_jax import networks as nets  # noqa: E402
from mbca_jax import normalization as norm  # noqa: E402
from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.hardware import card_name  # noqa: E402

DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "results", "fit_steps_gpu.json")
PARTITIONS = {"halfcheetah": "6x1", "ant": "8x1"}
FITS = ("actor", "critic", "model")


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


def model_problem(cfg: TrainConfig, env, rows: int, warps: int, key: jax.Array, tile_rows: int = 8):
    """As `actor_problem`, for f_s and f_r: XLA's `credit_modes._model_loss` against
    `fused_model_step` on `_model_regression`'s targets, running statistics that are not the
    identity."""
    n, a_dim, sd, b = env.n_agents, env.act_dim, env.state_dim, cfg.steps_per_iteration
    k = jax.random.split(key, 6)
    mode = credit_modes.make(cfg, env)
    params = mode.init(k[0])
    tx = optax.adam(cfg.model_lr)
    stats = lambda shape, v: norm.RunningStats(jnp.zeros(shape), jnp.full(shape, v), 100.0)
    ts = types.SimpleNamespace(
        state_stats=stats((sd,), 2.0), delta_stats=stats((sd,), 0.5), reward_stats=stats((), 1.5)
    )
    data = {
        "s": jax.random.normal(k[1], (b, sd)),
        "a": jnp.tanh(jax.random.normal(k[2], (b, n, a_dim))),
        "delta": 0.5 * jax.random.normal(k[3], (b, sd)),
        "r": jax.random.normal(k[4], (b,)),
    }
    update = functools.partial(algorithm._fit, tx, credit_modes._model_loss(ts))
    epochs, minibatches = cfg.model_fit_schedule
    xla = lambda key, data, params, opt: ppo.minibatch_epochs(
        key, data, epochs, minibatches, update, (params, opt)
    )

    def pallas(key, data, params, opt):
        d = types.SimpleNamespace(s=data["s"], a_env=data["a"], delta=data["delta"], r=data["r"])
        reg = credit_modes._model_regression(ts, d)
        return fms.regression_epochs(
            key, reg.inputs, reg.targets, params, opt, num_epochs=epochs,
            num_minibatches=minibatches, lr=cfg.model_lr, rows=rows, tile_rows=tile_rows,
            num_warps=warps,
        )  # fmt: skip

    return jax.jit(xla), jax.jit(pallas), (data, params, tx.init(params))


def measure(
    env_name: str, n_envs: int, fit: str, rows: int, warps: int, repeats: int, profile: bool,
    tile_rows: int = 8, model_minibatch_size: int = 8192,
) -> dict:  # fmt: skip
    cfg = TrainConfig(
        env=env_name, partition=PARTITIONS[env_name], num_envs=n_envs, seeds=1,
        model_minibatch_size=model_minibatch_size,
    )  # fmt: skip
    env = envs.make(cfg.env, partition=cfg.partition)
    key = jax.random.PRNGKey(0)
    if fit == "model":
        xla, pallas, (data, params, opt) = model_problem(cfg, env, rows, warps, key, tile_rows)
    else:
        make = actor_problem if fit == "actor" else critic_problem
        xla, pallas, (data, params, opt) = make(cfg, env, rows, warps, key)
    args = (jax.random.PRNGKey(1), data, params, opt)
    (xp, _), _ = xla(*args)
    (pp, _), _ = pallas(*args)
    diff = max(jax.tree.leaves(jax.tree.map(lambda x, y: float(jnp.max(jnp.abs(x - y))), xp, pp)))
    epochs, minibatches = {
        "actor": (cfg.ppo_epochs, cfg.ppo_minibatches),
        "critic": (cfg.critic_epochs, cfg.ppo_minibatches),
        "model": cfg.model_fit_schedule,
    }[fit]
    steps = epochs * minibatches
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
        "partition": PARTITIONS[env_name],
        "n_envs": n_envs,
        "fit": fit,
        "batch": cfg.steps_per_iteration,
        "minibatches": minibatches,
        "steps": steps,
        "rows": rows,
        "num_warps": warps,
        "split": True,
        "tile_rows": tile_rows if fit == "model" else None,
        "xla_ms": xla_ms,
        "pallas_ms": pallas_ms,
        "xla_us_per_step": 1e3 * xla_ms / steps,
        "pallas_us_per_step": 1e3 * pallas_ms / steps,
        "speedup": xla_ms / pallas_ms,
        "max_param_diff": diff,
        **({"kernels": kernels} if kernels else {}),
    }


KEY = ("card", "env", "partition", "n_envs", "fit", "rows", "num_warps", "split", "tile_rows")
HEADER = (
    f"{'env':12} {'fit':6} {'rows':>5} {'warps':>5} {'tile':>4} {'steps':>6} {'xla ms':>8} "
    f"{'pallas ms':>9} {'xla us/step':>11} {'pallas us/step':>14} {'speedup':>7} {'max diff':>9}"
)


def line(r: dict) -> str:
    return (
        f"{r['env']:12} {r['fit']:6} {r['rows']:>5} {r['num_warps']:>5} "
        f"{r.get('tile_rows') or '-':>4} {r['steps']:>6} "
        f"{r['xla_ms']:>8.2f} {r['pallas_ms']:>9.2f} {r['xla_us_per_step']:>11.1f} "
        f"{r['pallas_us_per_step']:>14.1f} {r['speedup']:>7.2f} {r['max_param_diff']:>9.2e}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument("--fits", default=",".join(FITS))
    ap.add_argument("--n-envs", type=int, default=4096)
    ap.add_argument("--rows", default="64", help="row blocks of the gradient kernels to try")
    ap.add_argument("--warps", default="4", help="Triton warps per program to try")
    ap.add_argument("--tile-rows", default="8", help="the model update's tile rows to try")
    ap.add_argument("--model-minibatch-size", type=int, default=8192)
    ap.add_argument("--profile", action="store_true", help="trace one call of each: kernels")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=DEFAULT_OUT)
    args = ap.parse_args()
    if bad := set(args.fits.split(",")) - set(FITS):
        ap.error(f"--fits: unknown {sorted(bad)}; known: {', '.join(FITS)}")
    records = load(args.out)
    print(HEADER)
    ints = lambda text: [int(x) for x in text.split(",")]
    for env, fit, rows, warps, tile in itertools.product(
        args.envs.split(","),
        args.fits.split(","),
        ints(args.rows),
        ints(args.warps),
        ints(args.tile_rows),
    ):
        if fit != "model" and tile != ints(args.tile_rows)[0]:
            continue  # the tile is the model's alone
        r = measure(
            env, args.n_envs, fit, rows, warps, args.repeats, args.profile, tile,
            args.model_minibatch_size,
        )  # fmt: skip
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
