"""Roll out a run's decentralised actors alone (deterministic means) and report return and
mean |action|.

    python -m mbca_jax.views.evaluate RUN_DIR [--num-envs 16] [--steps 1000] [--seed 0]

Each agent acts on its own local observation only (decentralised execution); no critic,
model or global state is used.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from mbca_jax.config import TrainConfig
from mbca_jax.envs.build import from_config
from mbca_jax.errors import OneLineParser
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.learn import rollout
from mbca_jax.run import xla_flags
from mbca_jax.run.cache import enable_compile_cache

__all__ = ["load_actors", "evaluate", "main"]


def load_actors(out: str) -> tuple[TrainConfig, nets.ActorParams, norm.RunningStats]:
    """The run's config and its final actors/obs normaliser (leading seed axis)."""
    with open(os.path.join(out, "config.json")) as f:
        cfg = TrainConfig.from_json(json.load(f))
    with open(os.path.join(out, "actors.msgpack"), "rb") as f:
        raw = serialization.msgpack_restore(f.read())
    actor = nets.ActorParams(net=raw["actor"]["net"], log_std=jnp.asarray(raw["actor"]["log_std"]))
    stats = norm.RunningStats(**{k: jnp.asarray(v) for k, v in raw["obs_stats"].items()})
    return cfg, jax.tree.map(jnp.asarray, actor), stats


def evaluate(
    cfg: TrainConfig,
    actor: nets.ActorParams,
    obs_stats: norm.RunningStats,
    *,
    num_envs: int = 16,
    steps: int | None = None,
    seed: int = 0,
) -> dict:
    """Deterministic rollouts of every seed's actors: mean return of the first episode of
    each env (episodes cut at `steps`, default the episode length) and mean |action|."""
    env = from_config(cfg)
    steps = steps or env.episode_length

    def one_seed(actor, stats, key):
        return rollout.episode_returns(cfg, env, actor, stats, key, num_envs=num_envs, steps=steps)

    keys = jax.random.split(jax.random.PRNGKey(seed), cfg.num_seeds)
    ret, abs_a = jax.jit(jax.vmap(one_seed))(actor, obs_stats, keys)
    ret, abs_a = np.asarray(ret), np.asarray(abs_a)
    return {
        "episode_return": float(ret.mean()),
        "episode_return_per_seed": ret.mean(axis=1).tolist(),
        "episode_return_std": float(ret.mean(axis=1).std()),
        "mean_abs_action": float(abs_a.sum() / max(1, steps) / abs_a.size),
        "num_envs": num_envs,
        "steps": steps,
    }


def main(argv: Sequence[str] | None = None) -> int:
    xla_flags.for_this_process()
    enable_compile_cache()
    ap = OneLineParser(
        prog="python -m mbca_jax.views.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "out",
        metavar="RUN_DIR",
        help="a run directory written by python -m mbca_jax.train (evaluation.json goes there)",
    )
    ap.add_argument("--num-envs", type=int, default=16, help="episodes (one per env) per seed")
    ap.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per episode (default: the run's episode length)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not os.path.isfile(os.path.join(args.out, "actors.msgpack")):
        ap.error(f"{args.out}: no actors.msgpack (is it a finished run directory?)")
    if args.num_envs < 1 or (args.steps is not None and args.steps < 1):
        ap.error("--num-envs and --steps must be positive")
    try:
        cfg, actor, stats = load_actors(args.out)
    except (OSError, ValueError, TypeError, KeyError) as e:  # unreadable or foreign run files
        ap.error(f"{args.out}: cannot load the run ({type(e).__name__}: {e})")
    res = evaluate(cfg, actor, stats, num_envs=args.num_envs, steps=args.steps, seed=args.seed)
    print(json.dumps(res))
    with open(os.path.join(args.out, "evaluation.json"), "w") as f:
        json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
