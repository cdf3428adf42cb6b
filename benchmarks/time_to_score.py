"""Time to a score: wall-clock seconds from launch until the seeds' mean evaluation return first
reaches a target, for Brax PPO, MAPPO and the best credit of a robot, one process, one card.

    python benchmarks/time_to_score.py --envs halfcheetah,ant \\
        --out benchmarks/results/time_to_score.json --plot benchmarks/results/time_to_score.png
    python benchmarks/time_to_score.py --envs halfcheetah --cpu-smoke --out /tmp/tts.json  # CI

Methods (`--methods`): `brax-ppo` (benchmarks/brax_ppo.py, Brax's published hyperparameters on
mbca_jax's physics; its own deterministic evaluation after each epoch, one process per seed,
each seed's clock from its own launch), `mappo` (`--credit shared`), `model` (the robot's best
model-based credit measured, `MODEL_CREDIT`: MB-Shapley's semivalue shared out on MAPPO's
advantage) and `best` (the shipped `best-<env>` config, which may be model-free), each trainer
method with the figure 1 scale of `figure1-<env>` (its env count unless `--n-envs`) and seeds
vmapped in one program, evaluated every `--eval-every`
chunks: the actors' deterministic mean return over `--eval-envs` envs per seed
(`rollout.episode_returns`), the evaluation's own seconds counted, as Brax's are. Launch is
the call that builds and compiles, so `seconds` includes compilation; `compile_s` says how
much of it that was.

Targets: `brax-final`, Brax PPO's mean evaluation return at its 10.5 M-step budget
(`BRAX_STEPS`) in this call, and `mappo-90`, 0.9 x MAPPO's mean final evaluation return in this
call. `--brax-final`, `--mappo-final` (one value, or env=value pairs) give them instead, e.g. to
time one method alone; `--targets-from FILE` takes a results file's, e.g. to time MJX-Warp runs
against MJX-JAX's targets. A method that never reaches a target has `seconds` null. Rows: env,
method, credit, physics_impl, card, jax, date, target, target_return, seconds, compile_s,
n_envs, seeds (and the curve: [seconds, env steps per seed, mean evaluation return]).

A robot's methods may run in several calls of one warm machine (a call has 600 s; one robot's
three methods take longer): `--merge A.json,B.json` puts their curves together and reads every
target again from them, as if one call had run them all; each row keeps its file's card, jax
and date.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mbca_jax.config import TrainConfig  # noqa: E402
from mbca_jax.learn import rollout  # noqa: E402
from mbca_jax.run import config_file, xla_flags  # noqa: E402
from mbca_jax.run import records as results  # noqa: E402
from mbca_jax.run.hardware import card_name  # noqa: E402

TARGETS = ("brax-final", "mappo-90")
BRAX_STEPS = 10_485_760  # Brax PPO's budget per seed: brax-final is its return at this many steps
# The best model-based credit measured per robot (experiments/RESULTS.md, "Is it the model?" and
# the suite): the full value v(C) shared out on HalfCheetah, the reward part on Ant.
MODEL_CREDIT = {
    "halfcheetah": dict(credit="model", credit_share_beta=1.0),
    "ant": dict(credit="model", credit_share_beta=1.0, credit_bootstrap="none"),
}
# The CI smoke: tiny sizes on a CPU (the numbers mean nothing; the path is what runs).
SMOKE = dict(num_seeds=1, num_envs=4, rollout_length=8, total_steps=64, iterations_per_chunk=1,
             episode_length=16, model_minibatch_size=16, num_minibatches=2, ppo_epochs=1,
             critic_epochs=1, actor_hidden=(8,), critic_hidden=(8,), dynamics_hidden=(16,),
             reward_hidden=(16,))  # fmt: skip


def first_reach(curve: list[list[float]], target: float) -> float | None:
    """The seconds of the first curve point [seconds, steps, return] whose return reaches
    `target`; None if none does."""
    return next((t for t, _, r in curve if r >= target), None)


def trainer_config(
    env: str, method: str, n_envs: int | None, smoke: bool, physics_impl: str = "jax"
) -> TrainConfig:
    """`method`'s config: figure 1's scale on `env`, MAPPO, the robot's best model-based credit
    or its best credit (ValueError for another method or a robot `model` has no credit for)."""
    if method not in ("mappo", "model", "best"):
        raise ValueError(f"unknown method {method!r}: brax-ppo, mappo, model or best")
    if method == "model" and env not in MODEL_CREDIT:
        raise ValueError(f"no model-based credit measured for {env!r}: {', '.join(MODEL_CREDIT)}")
    fields = config_file.load_fields(f"{'best' if method == 'best' else 'figure1'}-{env}")
    if method == "mappo":
        fields = {**fields, "credit": "shared"}
    if method == "model":
        fields = {**fields, **MODEL_CREDIT[env]}
    fields = {**fields, "physics_impl": physics_impl}
    if smoke:
        fields = {**fields, **SMOKE}
    if n_envs:
        fields["num_envs"] = n_envs
    return TrainConfig(**fields).validate()


def time_trainer(
    cfg: TrainConfig, eval_envs: int, eval_every: int, eval_steps: int, label: str = ""
) -> dict:
    """Trains `cfg` from launch, evaluating every `eval_every` chunks; the record with the
    curve [seconds since launch, env steps per seed, seeds' mean evaluation return]. With a
    `label`, each evaluation prints one progress line."""
    from mbca_jax.run import runner

    env = cfg.checked_env()
    steps = eval_steps or env.episode_length

    def one_seed(actor, stats, key):
        return rollout.episode_returns(cfg, env, actor, stats, key, num_envs=eval_envs, steps=steps)

    evaluate = jax.jit(jax.vmap(one_seed))
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 12345), cfg.num_seeds)
    curve: list[list[float]] = []
    t0 = time.perf_counter()

    def on_chunk(ts, rec):
        if (rec["iteration"] // cfg.iterations_per_chunk) % eval_every:
            return
        ret, _ = evaluate(ts.actor, ts.obs_stats, keys)
        curve.append([time.perf_counter() - t0, rec["env_steps"], float(np.mean(ret))])
        if label:
            t, n, r = curve[-1]
            print(f"{label}: {t:6.1f} s  {n:>12,} steps  return {r:8.1f}", flush=True)

    with tempfile.TemporaryDirectory() as out:
        res = runner.run(cfg, os.path.join(out, "run"), quiet=True, env=env, on_chunk=on_chunk)
    return {"curve": curve, "compile_s": res["compile_s"], "n_envs": cfg.num_envs,
            "seeds": cfg.num_seeds,
            "config": res["config"].resolved().to_json()}  # fmt: skip


def brax_timed(recs: list[dict]) -> dict:
    """The timed record of Brax PPO's runs so far: the curve at each evaluation all reached,
    the seeds' mean seconds since their launch, env steps, the seeds' mean evaluation return."""
    points = min(len(r["eval_curve"]) for r in recs)
    curve = [
        [statistics.mean(r["eval_wall_s"][i] for r in recs), recs[0]["eval_curve"][i][0],
         statistics.mean(r["eval_curve"][i][1] for r in recs)]
        for i in range(points)
    ]  # fmt: skip
    compile_s = statistics.mean(r["compile_s"] for r in recs)
    return {"curve": curve, "compile_s": compile_s, "n_envs": recs[0]["n_envs"],
            "seeds": len(recs)}  # fmt: skip


def time_brax(
    env: str,
    seeds: list[int],
    n_envs: int | None,
    smoke: bool,
    num_evals: int | None = None,
    on_seed: Callable[[dict], None] | None = None,
) -> dict:
    """Brax PPO per seed (brax_ppo.run), `brax_timed` of all; `on_seed` gets the timed record
    of the seeds done after each (a call cut short keeps them)."""
    import brax_ppo

    kw = dict(num_envs=4, batch_size=4, num_minibatches=2, num_timesteps=2048, num_evals=3,
              num_eval_envs=2) if smoke else dict(num_envs=n_envs, num_timesteps=BRAX_STEPS,
                                                  num_evals=num_evals)  # fmt: skip
    recs = []
    for s in seeds:
        recs.append(brax_ppo.run(env, physics="mbca", seed=s, **kw))
        print(f"{env} brax-ppo seed {s}: {recs[-1]['total_s']:.0f} s", flush=True)
        if on_seed is not None:
            on_seed(brax_timed(recs))
    return brax_timed(recs)


def final_return(timed: dict[str, dict], method: str) -> float | None:
    """`method`'s last evaluation return in this call, None if it did not run. Brax PPO's is
    its last within BRAX_STEPS: Brax trains whole epochs, so its last evaluation can pass the
    budget (10 evaluations of 2048 envs end at 11.8 M steps)."""
    curve = timed.get(method, {}).get("curve") or []
    if method == "brax-ppo":
        curve = [p for p in curve if p[1] <= BRAX_STEPS] or curve
    return curve[-1][2] if curve else None


def target_values(text: str) -> dict[str, float]:
    """A target flag's values: "2536" (every robot: key "") or "ant=672,halfcheetah=2536"."""
    try:
        if "=" not in text:
            return {"": float(text)}
        return {k: float(v) for k, v in (kv.split("=", 1) for kv in text.split(","))}
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected a return (2536) or env=return pairs (ant=672,halfcheetah=2536)"
        ) from None


def per_env(values: dict[str, float] | None, env: str) -> float | None:
    """`env`'s value of a target flag (target_values), None if it gives none."""
    return None if not values else values.get(env, values.get(""))


def targets_of(args: argparse.Namespace, env: str, timed: dict[str, dict]) -> dict[str, float]:
    """brax-final and mappo-90 on `env`, those known: --targets-from's rows, else the flags'
    (--brax-final, --mappo-final), else this call's curves'."""
    brax = per_env(args.brax_final, env)
    mappo = per_env(args.mappo_final, env)
    brax = final_return(timed, "brax-ppo") if brax is None else brax
    mappo = final_return(timed, "mappo") if mappo is None else mappo
    out = {"brax-final": brax, "mappo-90": None if mappo is None else 0.9 * mappo}
    if args.targets_from:
        rows = results.load(args.targets_from)
        out.update({r["target"]: r["target_return"] for r in rows if r["env"] == env})
    return {k: v for k, v in out.items() if v is not None}


def rows_of(
    env: str, timed: dict[str, dict], targets: dict[str, float], stamp: dict[str, str]
) -> list[dict]:
    """One row per method and target; `stamp`: card, jax, date (records.stamp), a method's own
    (`timed[m]["stamp"]`, a merged file's) where it has one."""
    out = []
    for method, t in timed.items():
        config = t.get("config", {})
        for name, target in targets.items():
            out.append({
                "env": env, "method": method, "credit": config.get("credit", "brax-ppo"),
                "physics_impl": config.get("physics_impl", "jax"), **t.get("stamp", stamp),
                "target": name, "target_return": target,
                "seconds": first_reach(t["curve"], target), "compile_s": t["compile_s"],
                "n_envs": t["n_envs"], "seeds": t.get("seeds"), "curve": t["curve"],
            })  # fmt: skip
    return out


def table_names() -> tuple[dict[str, str], dict[str, str]]:
    """The tables' names of the methods and physics implementations (benchmarks/tables.py's
    METHOD_NAMES, PHYSICS_NAMES), that module loaded by its path: a plain `import tables` may
    find PyTables."""
    import importlib.util

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tables.py")
    spec = importlib.util.spec_from_file_location("benchmark_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.METHOD_NAMES, module.PHYSICS_NAMES


def plot(rows: list[dict], path: str, also: list[dict] = ()) -> dict[str, list[str]]:
    """Evaluation return against wall-clock seconds, one panel per robot, `rows`' targets
    dashed; `also`'s curves (e.g. another physics implementation's file) drawn dotted beside
    them, a method's curves in one colour. Where the curves are of several implementations,
    each label names its own. Returns each panel's labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, impl_names = table_names()
    impls = {r.get("physics_impl", "jax") for r in [*rows, *also]}
    envs = sorted({r["env"] for r in rows})
    colour = {m: f"C{i}" for i, m in enumerate(dict.fromkeys(r["method"] for r in [*rows, *also]))}
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), squeeze=False)
    labels: dict[str, list[str]] = {env: [] for env in envs}
    for ax, env in zip(axes[0], envs, strict=True):
        for style, group in (("-", rows), (":", also)):
            seen = set()
            for r in group:
                if r["env"] != env or r["method"] in seen:
                    continue
                seen.add(r["method"])
                label = names.get(r["method"], r["method"])
                if len(impls) > 1:
                    label += f", {impl_names[r.get('physics_impl', 'jax')]}"
                t, _, ret = zip(*r["curve"], strict=True) if r["curve"] else ((), (), ())
                ax.plot(t, ret, ls=style, marker=".", color=colour[r["method"]], label=label)
                labels[env].append(label)
        for target in sorted({r["target_return"] for r in rows if r["env"] == env}):
            ax.axhline(target, ls="--", lw=0.8, color="k")
        ax.set(xlabel="seconds since launch", ylabel="mean evaluation return", title=env)
        ax.legend(fontsize=8)
    fig.suptitle(", ".join(sorted({r["card"] for r in [*rows, *also]})), fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return labels


def merged(paths: list[str]) -> dict[str, dict[str, dict]]:
    """{env: {method: timed}} from the rows of several files (each method's curve once, the
    latest file's where several have it): the input of rows_of. ValueError where one robot's
    rows mix physics implementations (their targets would cross)."""
    out: dict[str, dict[str, dict]] = {}
    for path in paths:
        for r in results.load(path):
            impls = {r.get("physics_impl", "jax")} | {
                t["config"]["physics_impl"] for t in out.get(r["env"], {}).values()
            }
            if len(impls) > 1:
                raise ValueError(
                    f"{r['env']}'s rows mix physics implementations ({', '.join(sorted(impls))}):"
                    " merge each one's files apart, --targets-from to time one against the"
                    " other's targets"
                )
            t = {"curve": r["curve"], "compile_s": r["compile_s"], "n_envs": r["n_envs"],
                 "seeds": r.get("seeds"),
                 "config": {"credit": r["credit"], "physics_impl": r.get("physics_impl", "jax")},
                 "stamp": {k: r[k] for k in ("card", "jax", "date")}}  # fmt: skip
            out.setdefault(r["env"], {})[r["method"]] = t
    return out


def save_rows(
    args: argparse.Namespace,
    rows: list[dict],
    env: str,
    timed: dict[str, dict],
    stamp: dict[str, str],
    method: str,
    partial: dict | None = None,
) -> None:
    """`rows` and env's rows so far saved, with the targets known so far; `partial`: `method`'s
    record so far (Brax PPO's seeds done), in place of its entry of `timed`."""
    done = timed if partial is None else {**timed, method: partial}
    results.save(args.out, rows + rows_of(env, done, targets_of(args, env, done), stamp))


def time_method(
    args: argparse.Namespace,
    env: str,
    method: str,
    count: int | None,
    on_seed: Callable[[dict], None] | None = None,
) -> dict:
    """One method's timed record on `env` (Brax PPO's per seed, each seed's partial record to
    `on_seed`; the trainer's seeds vmapped)."""
    if method == "brax-ppo":
        seeds = list(range(args.seeds or (1 if args.cpu_smoke else 5)))
        return time_brax(env, seeds, count, args.cpu_smoke, args.brax_evals, on_seed)
    cfg = trainer_config(env, method, count, args.cpu_smoke, args.physics_impl)
    if args.seeds:
        cfg = dataclasses.replace(cfg, num_seeds=args.seeds).validate()
    return time_trainer(cfg, args.eval_envs, args.eval_every, args.eval_steps, f"{env} {method}")


def print_table(rows: list[dict]) -> None:
    print("| env | method | target | target return | seconds | compile s | envs |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        s = "never" if r["seconds"] is None else f"{r['seconds']:.0f}"
        print(
            f"| {r['env']} | {r['method']} | {r['target']} | {r['target_return']:.0f} | {s} "
            f"| {r['compile_s']:.0f} | {r['n_envs']} |"
        )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", default="halfcheetah,ant")
    ap.add_argument(
        "--methods",
        default="mappo,model,best,brax-ppo",
        help="in this order (the trainer's first: a call cut short keeps them)",
    )
    ap.add_argument(
        "--brax-evals",
        type=int,
        default=None,
        help="Brax PPO's evaluations per run (default: its published, e.g. 20)",
    )
    ap.add_argument("--n-envs", default="", help="method=count, e.g. brax-ppo=2048,mappo=4096")
    ap.add_argument("--seeds", type=int, default=None, help="default: the configs' (5)")
    ap.add_argument("--eval-every", type=int, default=4, help="chunks between evaluations")
    ap.add_argument("--eval-envs", type=int, default=16, help="evaluation envs per seed")
    ap.add_argument("--eval-steps", type=int, default=0, help="default: the episode length")
    ap.add_argument("--physics-impl", default="jax", choices=("jax", "warp"))
    ap.add_argument(
        "--brax-final", type=target_values, help='e.g. 2536, or "ant=672,halfcheetah=2536"'
    )
    ap.add_argument(
        "--mappo-final", type=target_values, help="MAPPO's final return (as --brax-final)"
    )
    ap.add_argument(
        "--targets-from", default=None, help="a results file whose rows' targets are used"
    )
    ap.add_argument("--merge", default="", help="A.json,B.json: no runs, their curves joined")
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny sizes (CI's CPU path)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--plot", default=None)
    ap.add_argument(
        "--plot-also", default="", help="A.json,...: their curves drawn dotted in --plot"
    )
    args = ap.parse_args(argv)
    named = [
        p for p in [*args.merge.split(","), *args.plot_also.split(","), args.targets_from] if p
    ]
    missing = [p for p in named if not os.path.isfile(p)]
    if missing:
        ap.error(f"no such results file: {', '.join(missing)}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    rows: list[dict] = []
    if args.merge:
        try:
            groups = merged(args.merge.split(","))
        except ValueError as e:
            raise SystemExit(f"time_to_score.py: error: {e}") from None
        for env, timed in groups.items():
            rows += rows_of(env, timed, targets_of(args, env, timed), {})  # the files' stamps
        return finish(args, rows)
    xla_flags.for_this_process()  # before the first JAX computation
    n_envs = dict(kv.split("=") for kv in args.n_envs.split(",") if kv)
    stamp = results.stamp(card_name())
    for env in args.envs.split(","):
        timed: dict[str, dict] = {}
        for method in args.methods.split(","):
            count = int(n_envs[method]) if method in n_envs else None
            save = functools.partial(save_rows, args, rows, env, timed, stamp, method)
            timed[method] = time_method(args, env, method, count, save)
            curve = timed[method]["curve"]
            print(f"{env} {method}: {len(curve)} evaluations, last {curve[-1] if curve else None}",
                  flush=True)  # fmt: skip
            save_rows(args, rows, env, timed, stamp, method)  # a cut call keeps them
        rows += rows_of(env, timed, targets_of(args, env, timed), stamp)
    finish(args, rows)


def finish(args: argparse.Namespace, rows: list[dict]) -> None:
    """The table printed, the rows saved, the plot drawn."""
    print_table(rows)
    results.save(args.out, rows)
    if args.plot:
        also = [r for p in args.plot_also.split(",") if p for r in results.load(p)]
        plot(rows, args.plot, also)


if __name__ == "__main__":
    main()
