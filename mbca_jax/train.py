"""Train decentralised actors with model-based semivalue credit, Q-Shapley or MAPPO.

    python -m mbca_jax.train --env halfcheetah --semivalue shapley

Paper Algorithm 1, one jitted iteration scanned into chunks, seeds vmapped:

    iteration(ts):                                             (Alg. 1 line)
      batch   = collect(ts)              T steps of E envs      4
      ts, d   = prepare(ts, batch)       normalisers, V, GAE, λ-returns
      ts      = fit_model(ts, d)         f_s, f_r (credit=model) or Q (credit=q)   5-7
      adv     = credit(ts, d)            (T·E, N) semivalues, or shared GAE          8-13
      ts      = update_actors(ts, adv)   all N actors vmapped                         14-16
      ts      = update_critic(ts, d)     V regression on λ-returns                   17-18

The algorithm is `mbca_jax.algorithm` (phases as pure functions of a static setup), the
credit modes `mbca_jax.credit.modes`, acting in the env `mbca_jax.learn.rollout`, the loop around
the compiled chunks (logging, checkpoints, signals, resume) `mbca_jax.run.runner`. This module is
the command line, and keeps their names importable from one place.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

from mbca_jax.algorithm import PHASES, Setup, Trainer, make_setup, make_trainer
from mbca_jax.cli import parse_args
from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.learn.rollout import Batch
from mbca_jax.learn.train_state import Derived, TrainState
from mbca_jax.run import parallel, xla_flags
from mbca_jax.run.runner import RunError, default_out, load_run_config, run, save_actors

__all__ = [
    "TrainState",
    "Trainer",
    "Setup",
    "Batch",
    "Derived",
    "PHASES",
    "RunError",
    "make_setup",
    "make_trainer",
    "run",
    "default_out",
    "load_run_config",
    "save_actors",
    "main",
]


# What --resume OUT may change of OUT's config.json: how far it trains, and how the actors' and
# critic's steps run (a GPU run resumed on a CPU: --fit-kernels xla, not Pallas' interpret mode).
RESUME_OPTIONS = ("total_steps", "fit_kernels")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from mbca_jax.cli import build_parser, old_spellings
    from mbca_jax.run.cache import enable_compile_cache

    xla_flags.for_this_process()
    enable_compile_cache()

    parser = build_parser()
    if "--distributed" in argv:  # before anything touches a JAX backend (config checks do)
        parallel.initialize_distributed()
    if "--resume" in argv or any(a.startswith("--resume=") for a in argv):
        ns = parser.parse_args(argv)
        try:
            cfg = load_run_config(ns.resume)
            changed = {k: getattr(ns, k) for k in RESUME_OPTIONS if getattr(ns, k) is not None}
            cfg = dataclasses.replace(cfg, **changed)
        except (RunError, ConfigError) as e:
            parser.error(str(e))
        given = [
            f.name
            for f in dataclasses.fields(TrainConfig)
            if getattr(ns, f.name) is not None and f.name not in (*RESUME_OPTIONS, "out")
        ]
        given += list(old_spellings(ns))
        if ns.config is not None:
            given.append("config")
        if given:
            parser.error(f"--resume uses the run's own config.json; drop {given}")
        out, resume = ns.resume, True
    else:
        cfg, ns = parse_args(argv, validate=False)
        out, resume = cfg.out, False
    try:  # the one validation, with the one robot the run uses
        env = cfg.checked_env()
    except ConfigError as e:
        parser.error(str(e))
    try:
        result = run(
            cfg, out, resume=resume, quiet=ns.quiet, tensorboard=ns.tensorboard,
            wandb=ns.wandb, devices=ns.devices, env=env,
        )  # fmt: skip
    except RunError as e:
        parser.error(str(e))
    print(
        f"{result['status']}: {result['out']} (metrics.jsonl, checkpoints/, actors.msgpack)",
        flush=True,
    )
    return (
        0 if result["status"] in ("completed",) or result["status"].startswith("interrupted") else 1
    )


if __name__ == "__main__":
    sys.exit(main())
