"""Time one training iteration by phase (collect / prepare / model fit / credit / actor /
critic), each phase jitted alone on the same inputs, against the whole fused iteration and raw
stepping of the same E envs x T steps (collect's floor; benchmarks/collect_profile.py splits
collect's share beyond it).

    python benchmarks/phase_profile.py --env halfcheetah --n-envs 4096 --credit model --samples 1

Each phase is warmed up twice before timing (median of --repeats calls, block_until_ready).
Prints a table and appends JSON records to --out (with --label, e.g. the code's version).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import env_throughput
import jax
import records

from mbca_jax.config import TrainConfig
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name
from mbca_jax.train import Trainer, make_trainer


def timed(fn, *args, repeats: int = 5) -> tuple[float, object]:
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


def profile(cfg: TrainConfig, repeats: int) -> dict:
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


def add_config_args(ap: argparse.ArgumentParser) -> None:
    """The flags that set the profiled configuration (shared with kernel_profile.py)."""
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
        num_envs=args.n_envs,
        rollout_length=args.rollout_length,
        credit=args.credit,
        semivalue=args.semivalue,
        samples=args.samples,
        model_minibatch_size=min(args.model_minibatch_size, args.n_envs * args.rollout_length),
        num_minibatches=args.num_minibatches,
        fit_kernels=args.fit_kernels,
        seeds=1,
        total_steps=1,
    )


def config_fields(args: argparse.Namespace, cfg: TrainConfig) -> dict:
    """The configuration a record was measured at (with `--label`, the code's version)."""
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


def main() -> None:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_args(ap)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-raw", action="store_true", help="skip raw stepping")
    ap.add_argument("--label", default="", help="stored in the record (e.g. the code's version)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = config(args)
    r = profile(cfg, args.repeats)
    if not args.no_raw:
        r["raw_stepping_s"] = raw_stepping_s(cfg)
    card = card_name()
    print(
        f"{args.env} {args.n_envs} envs x {args.rollout_length} steps, credit={args.credit} "
        f"M={args.samples} on {card}"
    )
    for k, v in r["phases_s"].items():
        print(f"  {k:10s} {v * 1e3:9.2f} ms  {100 * v / r['sum_s']:5.1f} %")
    print(
        f"  {'sum':10s} {r['sum_s'] * 1e3:9.2f} ms;  fused iteration {r['iteration_s'] * 1e3:.2f} ms"
    )
    if "raw_stepping_s" in r:
        raw = r["raw_stepping_s"]
        print(
            f"  raw stepping of the same {args.n_envs} x {args.rollout_length} steps "
            f"{raw * 1e3:.2f} ms: collect {r['phases_s']['collect'] / raw:.2f} x, "
            f"iteration {r['iteration_s'] / raw:.2f} x"
        )
    rec = {**records.stamp(card), **config_fields(args, cfg), **r}
    out = args.out or f"benchmarks/results/phase_profile_{jax.devices()[0].platform}.json"
    records.save(out, records.load(out) + [rec])


if __name__ == "__main__":
    main()
