"""Where collection's time goes beyond the physics: the same E envs x T steps from the same
state, each stage adding one part of `rollout.collect` to raw stepping.

    raw        jit(vmap(env.step)) in lax.scan, uniform random actions (collect's floor)
    policy     + the actors' means on normalised local obs, Gaussian sampling
    log-prob   + each agent's log-prob, stored (T, E, N)
    collect    `rollout.collect` itself: + every Batch field stored (T, E, ...)

    python benchmarks/collect_profile.py --env ant --n-envs 4096 --rollout-length 16

Each stage is one jitted function of (env state, key). All are compiled and warmed up twice,
then timed in --rounds rounds over the stages in turn (median of --repeats calls each,
block_until_ready); each stage keeps its fastest round. Prints a table and appends a JSON
record to --out.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import records

from mbca_jax.config import TrainConfig
from mbca_jax.learn import networks as nets
from mbca_jax.learn import ppo, rollout  # noqa: E402
from mbca_jax.learn.train_state import TrainState
from mbca_jax.run import xla_flags  # noqa: E402
from mbca_jax.run.hardware import card_name
from mbca_jax.train import Trainer, make_trainer

STAGES = ("raw", "policy", "log-prob", "collect")


def stage_fns(tr: Trainer, ts: TrainState) -> dict[str, Callable]:
    """The STAGES as functions (env_state, key) -> outputs, for one seed's TrainState `ts`."""
    cfg, env = tr.config, tr.env
    v_step = jax.vmap(env.step)
    log_std = nets.actor_log_std(ts.actor, cfg.fixed_std)
    mask = jnp.asarray(env.action_mask, jnp.float32)
    length = cfg.rollout_length

    def policy_action(state, k):
        obs = rollout.observe(ts.obs_stats, state.obs, cfg.obs_norm)
        mean = nets.actor_apply(ts.actor, obs)
        return mean, mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)

    def raw_body(state, k):
        shape = (state.reward.shape[0], env.n_agents, env.act_dim)
        return v_step(state, jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)), None

    def policy_body(state, k):
        return v_step(state, policy_action(state, k)[1]), None

    def logp_body(state, k):
        mean, action = policy_action(state, k)
        return v_step(state, action), ppo.gaussian_log_prob(mean, log_std, action, mask)

    def scanned(body):
        return lambda state, key: jax.lax.scan(body, state, jax.random.split(key, length))

    def collect(state, key):
        return rollout.collect(
            env, ts.actor, ts.obs_stats, state, ts.full_episode, key,
            length=length, obs_norm=cfg.obs_norm, fixed_std=cfg.fixed_std,
        )  # fmt: skip

    bodies = {"raw": raw_body, "policy": policy_body, "log-prob": logp_body}
    return {**{k: scanned(b) for k, b in bodies.items()}, "collect": collect}


def profile(cfg: TrainConfig, repeats: int, rounds: int) -> dict[str, float]:
    """Seconds per call of each stage from the same initial state: every stage compiled and
    warmed up first, then `rounds` rounds over the stages in turn (median of `repeats` calls
    each); a stage's time is its fastest round, so a drift of the machine during the run
    does not fall on the stages timed last."""
    tr = make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    fns = {name: jax.jit(fn) for name, fn in stage_fns(tr, ts).items()}
    for f in fns.values():
        for _ in range(2):
            jax.block_until_ready(f(ts.env, key))
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, f in fns.items():
            times = []
            for _ in range(repeats):
                t = time.perf_counter()
                jax.block_until_ready(f(ts.env, key))
                times.append(time.perf_counter() - t)
            best[name] = min(best[name], statistics.median(times))
    return best


def main(argv: list[str] | None = None) -> dict:
    xla_flags.for_this_process()  # before the first JAX computation
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--env", default="halfcheetah")
    ap.add_argument("--n-envs", type=int, default=16)
    ap.add_argument("--rollout-length", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per stage and round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over the stages in turn")
    ap.add_argument("--label", default="", help="stored in the record (e.g. the code's version)")
    ap.add_argument(
        "--out", default=None, help="default: benchmarks/results/collect_profile_<platform>.json"
    )
    args = ap.parse_args(argv)
    cfg = TrainConfig(
        env=args.env, num_envs=args.n_envs, rollout_length=args.rollout_length, seeds=1,
        total_steps=1, model_minibatch_size=min(64, args.n_envs * args.rollout_length),
    )  # fmt: skip
    stages = profile(cfg, args.repeats, args.rounds)
    card = card_name()
    steps = args.n_envs * args.rollout_length
    print(f"{args.env} {args.n_envs} envs x {args.rollout_length} steps on {card}")
    print(f"  {'stage':9s} {'ms/call':>9s} {'env-steps/s':>12s} {'x raw':>6s}")
    for name, s in stages.items():
        print(f"  {name:9s} {s * 1e3:9.2f} {steps / s:12,.0f} {stages['raw'] / s:6.2f}")
    rec = {
        **records.stamp(card),
        "label": args.label,
        "env": args.env,
        "n_envs": args.n_envs,
        "rollout_length": args.rollout_length,
        "rounds": args.rounds,
        "stages_s": stages,
        "ratio_to_raw": {k: stages["raw"] / v for k, v in stages.items()},
    }
    out = args.out or f"benchmarks/results/collect_profile_{jax.devices()[0].platform}.json"
    records.save(out, records.load(out) + [rec])
    return rec


if __name__ == "__main__":
    main()
