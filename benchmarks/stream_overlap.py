"""Can a fit run beside collection on a second GPU stream? Each fit of one iteration (the
critic's regression, the model's f_s/f_r fit, the actors' PPO) timed alone, after collection in
one program, and beside it: the fit wrapped in `jax.experimental.compute_on.compute_on2(...,
compute_type="gpu_stream:1")` (XLA's stream annotation), which XLA runs as an async computation
on a stream of its own. Collection at a few thousand envs is thousands of small kernels that
leave most of the card's SMs idle (kernel_profile.py), so a fit beside it may cost little.

    python benchmarks/stream_overlap.py --env ant --n-envs 4096 --fit-kernels pallas   # GPU
    python benchmarks/stream_overlap.py --env ant --n-envs 8 --rollout-length 4          # CPU

Every call runs --iterations iterations in one `lax.scan` (as a training chunk does): collect
the envs' T steps from the carried state and, on the same inputs every time (one real
iteration's batch, from phase_profile.phase_calls), step the fit's parameters from the carried
ones. Timed: collection alone, the fit alone, both one after the other, both with the fit on
stream 1. `hidden` = (collect + fit - beside) / fit: 1 where the fit costs nothing beside
collection, 0 where the two still run one after the other.

With --parts P (2, 4, ...), collection itself: the E envs collected in one scan against P
scans of E / P envs each, part i on stream i + 1 (the envs are independent; the actors and
their inputs are the same). On a CPU the annotation is ignored (the check that the script
runs). Prints a table and appends records to --out.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import jax
import jax.numpy as jnp
import phase_profile
import records

from mbca_jax import rollout, streams
from mbca_jax.hardware import card_name
from mbca_jax.train import make_trainer

FITS = {  # fit -> (phase, the TrainState fields it steps)
    "critic": ("critic", ("critic", "critic_opt")),
    "model fit": ("model fit", ("model", "model_opt")),
    "actor": ("actor", ("actor", "actor_opt")),
}


def on_stream(fn: Callable, stream: int) -> Callable:
    """`fn` as an async computation on GPU stream `stream` (ignored off a GPU)."""
    return streams.beside(fn, stream)


def programs(tr, fit: str, iterations: int) -> tuple[dict[str, Callable], tuple]:
    """name -> jitted (ts, inputs) -> ts over `iterations` scanned iterations, and the args."""
    calls = phase_profile.phase_calls(tr)
    phase, fields = FITS[fit]
    fit_fn, fit_args = calls[phase]
    ts = fit_args[0]  # the state the fit got in its iteration
    key = calls["collect"][1][1]
    rest = fit_args[1:]

    def collect(ts):
        (env_state, full), _ = tr.phases["collect"](ts, key)
        return ts.replace(env=env_state, full_episode=full)

    def step_fit(ts, rest):
        new = tr.phases[phase](ts, *rest)[0]
        return {f: getattr(new, f) for f in fields}

    def scanned(body):
        def run(ts, rest):
            return jax.lax.scan(lambda c, _: (body(c, rest), None), ts, None, length=iterations)[0]

        return jax.jit(run)

    beside_fit = on_stream(step_fit, 1)
    bodies = {
        "collect": lambda ts, rest: collect(ts),
        "fit": lambda ts, rest: ts.replace(**step_fit(ts, rest)),
        "after": lambda ts, rest: collect(ts).replace(**step_fit(ts, rest)),
        "beside": lambda ts, rest: collect(ts).replace(**beside_fit(ts, rest)),
    }
    return {name: scanned(body) for name, body in bodies.items()}, (ts, rest)


def split_programs(tr, parts: int, iterations: int) -> tuple[dict[str, Callable], tuple]:
    """name -> jitted ts -> (ts, reward sum): `rollout.collect` of all envs in one scan ("one
    stream") or with `parts` (each group on its own stream, "parts"), `iterations` times in a
    scan."""
    cfg, env = tr.config, tr.env
    ts, key = phase_profile.phase_calls(tr)["collect"][1]
    if cfg.num_envs % parts:
        raise SystemExit(f"--parts {parts} must divide --n-envs {cfg.num_envs}")

    def collect(ts, p):
        (env_state, full), batch = rollout.collect(
            env, ts.actor, ts.obs_stats, ts.env, ts.full_episode, key,
            length=cfg.rollout_length, obs_norm=cfg.obs_norm, fixed_std=cfg.fixed_std, parts=p,
        )  # fmt: skip
        # the reward keeps the batch's stores in the program
        return ts.replace(env=env_state, full_episode=full), jnp.sum(batch.reward)

    def scanned(p):
        def run(ts):
            return jax.lax.scan(lambda c, _: collect(c, p), ts, None, length=iterations)

        return jax.jit(run)

    return {"one stream": scanned(1), "parts": scanned(parts)}, (ts,)


def measure_split(args: argparse.Namespace) -> dict:
    cfg = phase_profile.config(args)
    tr = make_trainer(cfg)
    fns, fn_args = split_programs(tr, args.parts, args.iterations)
    ms = {
        name: 1e3 * phase_profile.timed(fn, *fn_args, repeats=args.repeats)[0] / args.iterations
        for name, fn in fns.items()
    }
    steps = cfg.num_envs * cfg.rollout_length
    return {
        **records.stamp(card_name()),
        **phase_profile.config_fields(args, tr.config),
        "fit": f"collect in {args.parts} parts",
        "parts": args.parts,
        "iterations": args.iterations,
        "ms_per_iteration": ms,
        "env_steps_per_s": {k: 1e3 * steps / v for k, v in ms.items()},
        "speedup": ms["one stream"] / ms["parts"],
    }


def measure(args: argparse.Namespace, fit: str) -> dict:
    cfg = phase_profile.config(args)
    tr = make_trainer(cfg)
    fns, fn_args = programs(tr, fit, args.iterations)
    ms = {
        name: 1e3 * phase_profile.timed(fn, *fn_args, repeats=args.repeats)[0] / args.iterations
        for name, fn in fns.items()
    }
    hlo = fns["beside"].lower(*fn_args).compile().as_text()
    return {
        **records.stamp(card_name()),
        **phase_profile.config_fields(args, tr.config),
        "fit": fit,
        "iterations": args.iterations,
        "ms_per_iteration": ms,
        "hidden": (ms["collect"] + ms["fit"] - ms["beside"]) / ms["fit"],
        "after_minus_parts_ms": ms["after"] - ms["collect"] - ms["fit"],
        "annotated_in_program": "_xla_stream_annotation" in hlo,
        "async_in_program": "async-start" in hlo or "call-start" in hlo,
    }


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    phase_profile.add_config_args(ap)
    ap.add_argument("--fits", default="critic,model fit,actor")
    ap.add_argument("--iterations", type=int, default=4, help="per call, as a chunk's scan")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--parts", type=int, default=0, help="collection in P parts instead")
    ap.add_argument("--label", default="")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rows = []
    if args.parts:
        r = measure_split(args)
        m = r["ms_per_iteration"]
        print(f"{args.env}: collect {m['one stream']:.2f} ms on one stream, {m['parts']:.2f} ms "
              f"in {args.parts} parts on their own streams ({r['speedup']:.2f} x)")  # fmt: skip
        if args.out:
            records.save(args.out, records.load(args.out) + [r])
        return [r]
    print(f"{'env':12} {'fit':10} {'collect':>8} {'fit':>7} {'after':>8} {'beside':>8} "
          f"{'hidden':>7}  (ms per iteration)")  # fmt: skip
    for fit in args.fits.split(","):
        r = measure(args, fit)
        rows.append(r)
        m = r["ms_per_iteration"]
        print(f"{args.env:12} {fit:10} {m['collect']:8.2f} {m['fit']:7.2f} {m['after']:8.2f} "
              f"{m['beside']:8.2f} {r['hidden']:7.2f}  async in program: {r['async_in_program']}",
              flush=True)  # fmt: skip
        if args.out:
            records.save(args.out, records.load(args.out) + [r])
    return rows


if __name__ == "__main__":
    main()
