"""How close the learned credit of a trained run is to the credit the simulator itself
would give: a diagnostic of model error (why does a method underperform?).

    python -m mbca_jax.views.credit_fidelity RUN_DIR [--out fidelity.json] [--seed-index 0]

The final TrainState of RUN_DIR (a `--credit model` or `--credit q` run) collects one
iteration of data as in training (its envs, its sampling policy). At every (t, env) every
coalition C of agents is valued twice, with the run's critic V in both:

* learned (what the trainer uses): v̂(C) = f_r(s, ã) + γ (1 - term) V(s + f_s(s, ã)) for a
  `--credit model` run, v̂(C) = Q(s, ã) for a `--credit q` run (Q-Shapley),
* simulator (the truth the model stands in for): v*(C) = r(s, ã) + γ (1 - term*) V(s'(ã)),
  by stepping the MJX env itself from the recorded physics state with ã,

where ã keeps C's actions and gives the others the default action zero. Both tables go
through the EXACT semivalue of the run's --semivalue (all 2^n coalitions, no sampling noise),
and for a model run the same again with γ = 0 (the reward model f_r alone). Reported per
agent: the correlation of the learned credit with the simulator's over all states,
R² = 1 - Σ(φ̂ - φ*)² / Σ(φ* - mean φ*)², the fraction of states where the signs agree, and
the two credits' standard deviations.
A state counts only where the simulator reproduces the recorded reward, both in the replay
that recovers its physics state and in its full coalition's step (a GPU's rounding, grown by
contacts, can move a replay off the recording); the share kept is reported, and the
measurement fails below half.
A `--credit-lambda` run is compared on its one-step semivalue (its trace is observed returns,
not modelled), a `--credit-share-beta` run on the semivalue it shares out, a `--credit-control
noise` run on its model's semivalue before the permutation; `--credit-control ctrl-cost` and
`oracle` runs fit no model and are refused. Also reported: the share of states whose step
ended the episode and the share where the simulator's coalitions disagree on whether it ends.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from mbca_jax.run import xla_flags
from mbca_jax.run.cache import enable_compile_cache
from mbca_jax.views.loading import OneLineParser, ViewError, check_out

__all__ = ["agreement", "credit_fidelity", "kept_mean", "main", "on_recording"]

# The replay runs the collection's batched step again, inside another program: on a CPU it
# matches (the tests keep every state), but a GPU's fused collection rounds differently and
# contacts grow that step by step, so a GPU replay keeps only part of the recording
# (experiments/RESULTS.md, "Credit fidelity"). The full coalition steps each state inside yet
# another batch shape (lax.map over states, vmap over coalitions), whose rounding contacts can
# grow past REPLAY_TOL in a step's reward: hence the looser FULL_RTOL.
REPLAY_TOL = 1e-3  # absolute, in reward units
FULL_RTOL = 1e-2  # relative to max(1, |recorded reward|)
MIN_KEPT = 0.5  # below this share of states kept, the measurement fails


def agreement(model: np.ndarray, truth: np.ndarray) -> dict[str, list[float]]:
    """Per-agent agreement of credits (B, N) with reference credits (B, N)."""
    model, truth = np.asarray(model, np.float64), np.asarray(truth, np.float64)
    if model.shape != truth.shape or model.ndim != 2:
        raise ValueError(f"credits must both be (B, N), got {model.shape} and {truth.shape}")
    dm, dt = model - model.mean(0), truth - truth.mean(0)
    denom = np.sqrt((dm**2).sum(0) * (dt**2).sum(0))
    corr = np.where(denom > 0, (dm * dt).sum(0) / np.where(denom > 0, denom, 1.0), np.nan)
    ss = (dt**2).sum(0)
    r2 = np.where(ss > 0, 1.0 - ((model - truth) ** 2).sum(0) / np.where(ss > 0, ss, 1.0), np.nan)
    return {
        "corr": corr.tolist(),
        "r2": r2.tolist(),
        "sign_agreement": (np.sign(model) == np.sign(truth)).mean(0).tolist(),
        "std_model": model.std(0).tolist(),
        "std_simulator": truth.std(0).tolist(),
    }


def kept_mean(x: Any, kept: Any) -> Any:
    """Mean of x (B,) over the kept states (kept (B,) bool); 0 where none is kept."""
    import jax.numpy as jnp

    k = kept.astype(jnp.float32)
    return jnp.sum(x.astype(jnp.float32) * k) / jnp.maximum(jnp.sum(k), 1.0)


def on_recording(replayed: Any, recorded: Any, tol: float = REPLAY_TOL) -> Any:
    """(T, E) bool: True where env e's replay has reproduced the recorded reward within `tol`
    at step t and at every step before it (rewards (T, E)); once off, an env stays off, since
    its later states are no longer the recorded ones."""
    import jax.numpy as jnp

    off = jnp.abs(jnp.asarray(replayed) - jnp.asarray(recorded)) > tol
    return jnp.cumsum(off, axis=0) == 0


def _exact_config(run_dir: str, cfg, seed_index: int):
    """The run's config as fidelity measures it: exact, raw (unnormalised) one-step credit.
    A --credit-lambda, --credit-grand observed, --credit-bootstrap none or --credit-share-beta run
    is measured on its one-step model semivalue (with the bootstrap): the trace, the observed
    v(N) and the GAE advantage are observed returns, the same for the learned and the
    simulator's credit; the reward part is measured on its own beside it."""
    if not cfg.credit_base.values_coalitions:
        raise ViewError(
            f"{run_dir}: --credit {cfg.credit}; fidelity needs a --credit model or q run"
        )
    if cfg.default_action != "zeros" or cfg.credit_horizon != 1:
        raise ViewError(
            f"{run_dir}: only one-step credit with the zero default action (default action "
            "zeros, horizon 1)"
        )
    if cfg.credit_control in ("ctrl-cost", "oracle"):
        raise ViewError(
            f"{run_dir}: --credit-control {cfg.credit_control} learns no v(C) (no model is "
            "fitted), so there is no learned credit to compare with the simulator's"
        )
    if not 0 <= seed_index < cfg.num_seeds:
        raise ViewError(f"--seed-index {seed_index}: the run has {cfg.num_seeds} seed(s)")
    return dataclasses.replace(
        cfg,
        adv_norm=False,
        credit_chunk=0,
        num_samples=0,
        credit_lambda=0.0,
        credit_trace="grand",
        credit_grand="model",
        credit_bootstrap="value",
        credit_share_beta=0.0,
        credit_control="none",  # a noise run's model: its φ before the permutation
    )


def _summary(cfg, env, res: dict) -> dict[str, Any]:
    """The result dict of `credit_fidelity` from the measured arrays `res`."""
    from mbca_jax.views import loading as runs

    return {
        "env": cfg.env,
        "partition": cfg.to_json()["partition"],
        "method": runs.run_label(cfg.to_json()),
        "agents": runs.agent_labels(env),
        "states": int(res["full"][0].shape[0]),
        "gamma": cfg.gamma,
        "credit_lambda": cfg.credit_lambda,  # > 0: the numbers are of the one-step part
        "recorded_reward_max_error": float(res["recorded_reward_error"]),
        "kept_fraction": res["kept_fraction"],  # of the collected states, those `states` counts
        # Share of states whose recorded step ended the episode, and share where the
        # simulator's coalitions disagree on whether it ends (what a per-coalition
        # termination, --credit-termination model, can credit at all).
        "ended_fraction": float(res["ended"]),  # of the kept states, like the split
        "coalition_split_end_fraction": float(res["split"]),
        "full": agreement(*res["full"]),
        "reward_only": agreement(*res["reward_only"]) if "reward_only" in res else None,
    }


def _replay(env: Any, start: Any, actions: Any) -> tuple[Any, Any]:
    """The collection stepped again from its first states `start` (E, ...) with its actions
    (T, E, N, A): each pre-step physics state, flattened to (B = T·E, ...), and the replay's
    rewards (T, E)."""
    import jax

    v_step = jax.vmap(env.step)

    def replay(state, a):
        new = v_step(state, a)
        return new, (state, new.reward)

    _, (states, rewards) = jax.lax.scan(replay, start, actions)
    flat = lambda x: x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])  # some leaves are empty
    return jax.tree.map(flat, states), rewards


def _coalition_steps(env: Any, states: Any, actions: Any, masks: Any) -> tuple[Any, Any, Any]:
    """Every coalition's one simulator step from each state, the others' actions zero:
    rewards (B, K), next global observations (B, K, S), terminated (B, K). lax.map over the
    states, vmap over the coalitions (a doubly vmapped env.step is far slower on XLA:CPU); on a
    GPU 256 states a step, since one at a time leaves it idle."""
    import jax
    import jax.numpy as jnp

    def coalitions(state_a):
        state, a = state_a

        def one(mask):
            new = env.step(state, jnp.where(mask[:, None], a, 0.0))
            return new.reward, new.next_global_obs, new.terminated

        return jax.vmap(one)(masks)

    per_step = None if jax.default_backend() == "cpu" else 256
    return jax.lax.map(coalitions, (states, actions), batch_size=per_step)


@functools.lru_cache(maxsize=4)
def _measurement(exact: Any) -> tuple[Any, dict[str, tuple[float, str]], Any]:
    """For the measured config `exact` (`_exact_config`): its trainer, the parts measured
    (name -> (the simulator's bootstrap γ, the learned credit's --credit-bootstrap)) and the
    jitted measure(ts, key) -> arrays of one iteration. Built once per config, so measuring
    several seeds or runs of one config traces the simulator's coalition steps once."""
    import jax
    import jax.numpy as jnp

    from mbca_jax import algorithm
    from mbca_jax.credit import semivalues
    from mbca_jax.credit.semivalues import semivalue_p

    parts = {"full": (exact.gamma, "value")}
    if exact.credit_base.fits_model:
        parts["reward_only"] = (0.0, "none")
    trainers = {
        name: algorithm.make_trainer(dataclasses.replace(exact, credit_bootstrap=boot))
        for name, (_, boot) in parts.items()
    }
    trainer = trainers["full"]
    env, n = trainer.env, trainer.env.n_agents
    p = jnp.asarray(semivalue_p(exact.semivalue, n))
    masks = semivalues.all_coalitions(n)  # (K, N)

    @jax.jit
    def measure(ts, key):
        k_collect, k_credit = jax.random.split(key)
        _, batch = trainer.phases["collect"](ts, k_collect)
        states, rewards = _replay(env, ts.env, batch.action)
        on_track = on_recording(rewards, batch.reward).reshape(-1)  # (B,)
        ts_p, d = trainer.phases["prepare"](ts, batch)
        r, s2, term = _coalition_steps(env, states, d.a_env, masks)
        v2 = trainer.value(ts_p, s2)  # r, term (B, K); s2 (B, K, S)
        full_error = jnp.abs(r[:, -1] - d.r)  # mask 2^n-1 = all
        kept = on_track & (full_error <= FULL_RTOL * jnp.maximum(1.0, jnp.abs(d.r)))
        out = {"kept": kept, "recorded_reward_error": jnp.max(jnp.where(kept, full_error, 0.0))}
        out["ended"] = kept_mean(term[:, -1], kept)
        out["split"] = kept_mean(jnp.any(term, axis=1) & ~jnp.all(term, axis=1), kept)
        for name, (g, _) in parts.items():
            truth = semivalues.exact(r + g * (1.0 - term.astype(r.dtype)) * v2, p)
            model, _ = trainers[name].phases["credit"](ts_p, k_credit, d)
            out[name] = (model, truth)
        return out

    return trainer, parts, measure


def credit_fidelity(run_dir: str, seed_index: int = 0, seed: int = 0) -> dict[str, Any]:
    """Learned vs simulator credit of one iteration of RUN_DIR's final TrainState (see module
    docstring). Returns {env, partition, method, agents, states, gamma, full, reward_only,
    recorded_reward_max_error}: `full` and `reward_only` are `agreement` dicts (`reward_only`
    None for a Q run: Q has no reward part of its own)."""
    import jax

    from mbca_jax.views import loading as runs

    cfg = runs.train_config(run_dir)
    trainer, parts, measure = _measurement(_exact_config(run_dir, cfg, seed_index))
    env = trainer.env
    ts = runs.seed_slice(runs.restore_train_state(run_dir, trainer), seed_index)
    res = jax.device_get(measure(ts, jax.random.PRNGKey(seed)))
    kept = np.asarray(res.pop("kept"))
    res["kept_fraction"] = float(kept.mean())
    if res["kept_fraction"] < MIN_KEPT:
        raise RuntimeError(
            "the simulator did not reproduce the collected rewards: only "
            f"{res['kept_fraction']:.1%} of the states did (needs {MIN_KEPT:.0%})"
        )
    for name in parts:
        res[name] = tuple(np.asarray(x)[kept] for x in res[name])
    return _summary(cfg, env, res)


def table(res: dict[str, Any]) -> str:
    """Markdown table of a credit_fidelity result."""
    rows = [
        f"{res['method']} on {res['env']}, {res['states']} states: "
        "learned credit vs simulator credit"
        + (" (one-step part; the run adds a λ-trace)" if res["credit_lambda"] else ""),
        "| agent | corr | R² | sign agree | std learned | std sim | corr (reward only) |",
        "|---|---|---|---|---|---|---|",
    ]
    f, r = res["full"], res["reward_only"]
    for i, name in enumerate(res["agents"]):
        reward = f"{r['corr'][i]:.2f}" if r else "-"
        rows.append(
            f"| {name} | {f['corr'][i]:.2f} | {f['r2'][i]:.2f} | {f['sign_agreement'][i]:.2f} | "
            f"{f['std_model'][i]:.3g} | {f['std_simulator'][i]:.3g} | {reward} |"
        )
    rows.append(
        f"\nepisode ended at {res['ended_fraction']:.4f} of the states; the simulator's "
        f"coalitions disagree on the end at {res['coalition_split_end_fraction']:.4f}; "
        f"{res['kept_fraction']:.1%} of the collected states reproduced by the simulator"
    )
    return "\n".join(rows)


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbca_jax.views.credit_fidelity",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "run_dir", metavar="RUN_DIR", help="a run of python -m mbca_jax.train --credit model (or q)"
    )
    p.add_argument("--out", default=None, help="JSON to write (default: print only)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (default 0)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the collection")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    xla_flags.for_this_process()
    enable_compile_cache()
    p = build_parser()
    a = p.parse_args(argv)
    try:
        if a.out:
            check_out(a.out, (".json",))
        res = credit_fidelity(a.run_dir, a.seed_index, a.seed)
    except ViewError as e:
        p.fail(e)
    print(table(res))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
