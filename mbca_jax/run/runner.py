"""The run loop around the algorithm: compiled chunks, metrics, progress, checkpoints,
signals, TensorBoard and resume (the algorithm itself is `mbca_jax.algorithm`).

    result = run(cfg, "runs/x")              # OUT/config.json, metrics.jsonl, checkpoints/,
    result = run(cfg, "runs/x", resume=True) # actors.msgpack; resume continues bit-identically
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np

from mbca_jax.algorithm import PHASES, Trainer, make_trainer
from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.credit.semivalues import parse_semivalue
from mbca_jax.envs.build import agent_labels
from mbca_jax.learn.train_state import TrainState
from mbca_jax.run import parallel, sizes, tracking
from mbca_jax.run.checkpoint import Checkpointer

__all__ = ["RunError", "run", "default_out", "load_run_config", "save_actors"]


class RunError(RuntimeError):
    """A run that cannot start or continue (exit status 2 from the CLI)."""


def _chunk_record(cfg: TrainConfig, m: dict, chunk_index: int) -> dict:
    """Host-side summary of one chunk's metrics (leaves (seeds, K))."""
    ep_sum = m["episode_return_sum"].sum(axis=1)
    ep_cnt = m["episodes"].sum(axis=1)
    per_seed = [float(s / c) if c > 0 else None for s, c in zip(ep_sum, ep_cnt, strict=True)]
    done = [x for x in per_seed if x is not None]
    iteration = (chunk_index + 1) * cfg.iterations_per_chunk
    rec = {
        "iteration": iteration,
        "env_steps": iteration * cfg.steps_per_iteration,
        "episode_return": float(np.mean(done)) if done else None,
        "episode_return_per_seed": per_seed,
        "episodes": int(ep_cnt.sum()),
    }
    skip = {"episode_return_sum", "episodes"}
    for k, v in m.items():
        if k in skip or k.startswith("finite_"):
            continue
        last = np.asarray(v)[:, -1]
        rec[k] = float(np.nanmean(last)) if np.isfinite(last).any() else None
    # Mean reward per env step of each seed (logged from the first chunk on, also before any
    # 1000-step episode has ended): for bands over seeds.
    rec["mean_reward_per_seed"] = [float(x) for x in np.asarray(m["mean_reward"])[:, -1]]
    return rec


def _first_nonfinite(m: dict) -> str | None:
    """The phase that first produced a non-finite value in a chunk's metrics (leaves
    (seeds, K)): the earliest iteration with a bad flag, and in it the earliest phase (a NaN
    born in the critic update spreads to the next iteration's credit, which is not the cause)."""
    first: tuple[int, int, str] | None = None
    for order, phase in enumerate(PHASES):
        flags = m.get(f"finite_{phase}")
        if flags is None:
            continue
        bad = ~np.all(np.asarray(flags).reshape(-1, np.shape(flags)[-1]), axis=0)  # (K,)
        if bad.any():
            cand = (int(np.argmax(bad)), order, phase)
            first = cand if first is None or cand < first else first
    return None if first is None else first[2]


def _fmt_eta(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}"


def default_out(cfg: TrainConfig) -> str:
    kind, _ = parse_semivalue(cfg.semivalue)
    semivalue = (
        "p" + "_".join(x.strip() for x in cfg.semivalue.split(","))
        if kind == "p"
        else cfg.semivalue
    )
    coalitions = cfg.credit_base.values_coalitions
    tag = f"{cfg.credit}-{semivalue}-m{cfg.num_samples}" if coalitions else cfg.credit
    return os.path.join("runs", f"{cfg.env}-{tag}-{time.strftime('%Y%m%d-%H%M%S')}")


def _num_devices(cfg: TrainConfig, devices: int | None) -> int:
    """`devices` checked against the batch, or (None) the most devices the batch divides into."""
    if devices is not None:
        try:
            parallel.plan(cfg, devices)
        except ConfigError as e:
            raise RunError(str(e)) from None
        return devices
    for d in range(jax.device_count(), 1, -1):
        try:
            parallel.plan(cfg, d)
            return d
        except ConfigError:
            continue
    return 1


def _prepare_out(cfg: TrainConfig, out: str, resume: bool) -> None:
    cfg_path = os.path.join(out, "config.json")
    if resume:
        return
    if os.path.exists(cfg_path):
        raise RunError(f"--out {out} already holds a run; pass --resume {out} or another --out")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunError(f"--out {out} is a file; --out names a folder for the run's files")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write_test")
        with open(probe, "w") as f:
            f.write("")
        os.remove(probe)
    except OSError as e:
        raise RunError(f"--out {out} is not writable ({e.strerror})") from None
    write_run_config(cfg, out)


def write_run_config(cfg: TrainConfig, out: str) -> None:
    """OUT/config.json: `cfg` as it runs (`TrainConfig.resolved`)."""
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(cfg.resolved().to_json(), f, indent=1)


def load_run_config(out: str) -> TrainConfig:
    path = os.path.join(out, "config.json")
    if not os.path.isfile(path):
        raise RunError(f"--resume {out}: no run there (config.json not found)")
    with open(path) as f:
        return TrainConfig.from_json(json.load(f))


def save_actors(out: str, ts: TrainState) -> str:
    """Final decentralised actors of every seed (+ their observation normaliser)."""
    from flax import serialization

    path = os.path.join(out, "actors.msgpack")
    payload = jax.device_get({"actor": ts.actor._asdict(), "obs_stats": ts.obs_stats._asdict()})
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))
    os.replace(tmp, path)
    return path


class _ProgressBar:
    """A progress bar with ETA kept on the last line of a terminal; log lines print above it."""

    def __init__(self, stream, width: int = 30):
        self.stream, self.width, self._bar = stream, width, ""

    def line(self, text: str) -> None:
        self.stream.write("\r\x1b[K" + text + "\n" + self._bar)
        self.stream.flush()

    def show(self, done: int, total: int, eta_s: float) -> None:
        filled = int(self.width * done / max(1, total))
        pct = 100.0 * done / max(1, total)
        self._bar = (
            f"[{'#' * filled}{'.' * (self.width - filled)}] {pct:5.1f}%  chunk {done}/{total}"
            f"  ETA {_fmt_eta(eta_s)}"
        )
        self.stream.write("\r\x1b[K" + self._bar)
        self.stream.flush()

    def close(self) -> None:
        if self._bar:
            self.stream.write("\n")
            self.stream.flush()


def _trackers(cfg: TrainConfig, out: str, start_chunk: int, tensorboard: bool,
              wandb: str | None, resume: bool) -> tuple:  # fmt: skip
    """The run's trackers: TensorBoard (a resumed run purges the events it redoes), W&B."""
    out_trackers: list = []
    if tensorboard:
        purge = start_chunk * cfg.iterations_per_chunk * cfg.steps_per_iteration or None
        out_trackers.append(tracking.TensorBoard(out, purge))
    if wandb is not None:
        out_trackers.append(tracking.WandB(out, wandb, cfg.resolved().to_json(), resume))
    return tuple(out_trackers)


class _StopFlag:
    """SIGINT/SIGTERM finish the current chunk, checkpoint and exit cleanly."""

    def __init__(self):
        self.signal: int | None = None

    def __enter__(self):
        self._old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in self._old:
            signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signal is not None:  # second signal: give up now
            raise KeyboardInterrupt
        self.signal = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _restore(
    trainer: Trainer, ckpt: Checkpointer, out: str, metrics_path: str
) -> tuple[TrainState, int]:
    """The TrainState of OUT's last checkpoint and the chunk to continue from; metrics.jsonl
    is cut back to that chunk."""
    cfg = trainer.config
    last = ckpt.latest()
    if last is None:
        ckpt.close()
        raise RunError(f"--resume {out}: no checkpoint to resume from")
    try:  # into the abstract state: nothing is compiled before the checkpoint is checked
        key = jax.random.PRNGKey(cfg.seed)
        fresh = lambda: trainer.init_seeds(key)  # noqa: E731  (fields the checkpoint lacks)
        ts = ckpt.restore(last, jax.eval_shape(trainer.init_seeds, key), fresh)
    except (ValueError, KeyError, TypeError) as e:
        ckpt.close()  # orbax's background threads, before the process exits
        raise RunError(
            f"--resume {out}: checkpoint {last} does not fit its config.json ({e})"
        ) from None
    start_chunk = last + 1
    records: list[str] = []
    if os.path.exists(metrics_path):
        with open(metrics_path) as f:
            keep_iter = start_chunk * cfg.iterations_per_chunk
            records = [ln for ln in f if ln.strip() and json.loads(ln)["iteration"] <= keep_iter]
    with open(metrics_path, "w") as f:
        f.writelines(records)
    return ts, start_chunk


def _header(cfg: TrainConfig, env, out: str, num_devices: int) -> str:
    """The run's first line: robot, agents by joint name, credit, batch and schedule."""
    return (
        f"{cfg.env} {len(env.agent_joints)} agents ({', '.join(agent_labels(env))})"
        f", credit={cfg.credit}"
        + (
            f" semivalue={cfg.semivalue} samples={cfg.num_samples}"
            if cfg.credit_base.values_coalitions
            else ""
        )
        + f", {cfg.num_seeds} seed(s) x {cfg.num_envs} envs, {cfg.num_iterations} iterations"
        f" of {cfg.steps_per_iteration} steps -> {cfg.num_iterations * cfg.steps_per_iteration:,}"
        f" env steps per seed, PPO {cfg.ppo_minibatches} minibatches x {cfg.ppo_epochs} epochs"
        f"; out={out}"
        + (f"; {num_devices} devices" if num_devices > 1 else "")
        + ("; fit kernels: pallas" if cfg.fit_kernels == "pallas" else "")
        + ("; physics: MJX-Warp" if cfg.resolved().physics_impl == "warp" else "")
    )


def _progress_line(cfg: TrainConfig, c: int, rec: dict, eta: float) -> str:
    ret = rec["episode_return"]
    return (
        f"[{c + 1}/{cfg.num_chunks}] steps {rec['env_steps']:,}  return "
        + (f"{ret:8.1f}" if ret is not None else "     n/a")
        + f"  reward/step {rec['mean_reward']:.3f}  |a| {rec['mean_abs_action']:.3f}"
        f"  critic {rec['critic_loss']:.3g}"
        f"  {rec['steps_per_sec']:,.0f} steps/s  ETA {_fmt_eta(eta)}"
    )


class _Loop(NamedTuple):
    """What the chunk loop writes to and reports through."""

    out: str
    ckpt: Checkpointer
    metrics: Any  # the open metrics.jsonl
    trackers: tuple  # tracking.TensorBoard / WandB: each chunk's record goes to each
    bar: _ProgressBar | None
    say: Callable[[str], None]  # progress (silent with quiet)
    log: Callable[[str], None]  # errors and interruptions (always)
    on_chunk: Callable[[TrainState, dict], None] | None  # called with each logged chunk's state


def _train_chunks(
    cfg: TrainConfig,
    compiled,
    ts: TrainState,
    start_chunk: int,
    times: tuple[float, float],
    io: _Loop,
) -> tuple[TrainState, dict, str]:
    """Runs the compiled chunks from `start_chunk` on; `times` = (the run's start, its compile
    seconds). Returns the last good state, the last metrics record and the run's status."""
    t0, compile_s = times
    status, rec = "completed", {}
    steps_per_chunk = cfg.steps_per_iteration * cfg.iterations_per_chunk * cfg.num_seeds
    run_t0 = time.time()
    with _StopFlag() as stop:
        for c in range(start_chunk, cfg.num_chunks):
            tc = time.time()
            new_ts, m = compiled(ts)
            m = jax.device_get(m)
            dt = time.time() - tc
            bad = _first_nonfinite(m)
            if bad is not None:
                status = f"non-finite values in phase '{bad}' at chunk {c}"
                io.log(
                    f"error: {status}; stopping. The last good checkpoint "
                    f"({io.ckpt.latest()}) is kept in {io.ckpt.directory}"
                )
                break
            ts = new_ts
            rec = _chunk_record(cfg, m, c)
            rec["steps_per_sec"] = steps_per_chunk / dt
            rec["wall_time"] = time.time() - t0
            if c == start_chunk:
                rec["compile_s"] = compile_s
            io.metrics.write(json.dumps(rec) + "\n")
            io.metrics.flush()
            for tracker in io.trackers:
                tracker.write(rec)
            if io.on_chunk is not None:
                io.on_chunk(ts, rec)
            if (c + 1) % cfg.checkpoint_every == 0 or c == cfg.num_chunks - 1 or stop.signal:
                io.ckpt.save(c, ts)
            eta = (time.time() - run_t0) / (c + 1 - start_chunk) * (cfg.num_chunks - c - 1)
            io.say(_progress_line(cfg, c, rec, eta))
            if io.bar is not None:
                io.bar.show(c + 1, cfg.num_chunks, eta)
            if stop.signal:
                status = f"interrupted by signal {stop.signal}"
                if io.ckpt.latest() != c:
                    io.ckpt.save(c, ts)
                io.log(f"{status}: checkpoint {c} saved; continue with --resume {io.out}")
                break
    return ts, rec, status


def _checked(cfg: TrainConfig, env: Any, devices: int | None, wandb: str | None):
    """(robot, device count) of a run, checked before anything is written, allocated or
    compiled: the config against its robot (built here unless given), the memory one chunk
    needs, the wandb extra if asked for; RunError naming what cannot run."""
    try:
        env = cfg.checked_env() if env is None else env
        num_devices = _num_devices(cfg, devices)
        sizes.check_memory(cfg, env, num_devices)
        if wandb is not None:
            tracking.check_wandb()
    except (ConfigError, ImportError) as e:
        raise RunError(str(e)) from None
    return env, num_devices


def run(
    cfg: TrainConfig,
    out: str | None = None,
    *,
    resume: bool = False,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
    tensorboard: bool = False,
    wandb: str | None = None,
    devices: int | None = None,
    on_chunk: Callable[[TrainState, dict], None] | None = None,
    env: Any = None,
) -> dict:
    """Trains `cfg`, writing OUT/config.json, metrics.jsonl, checkpoints/ and actors.msgpack
    (and OUT/tensorboard/ event files with `tensorboard`, a Weights & Biases run in project
    `wandb` under OUT/wandb with `wandb`).

    Returns a summary dict (out, final record, status, compile_s, and the config as it ran:
    `fit_kernels` and `physics_impl` "auto" decided, `TrainConfig.on_this_machine`). With
    `resume`, continues from OUT's last checkpoint and rewrites metrics.jsonl from there (same
    numbers as an uninterrupted run). Progress goes to `log` (default: stdout, with a progress
    bar when stdout is a terminal, plain lines otherwise). `devices` > 1 shards the seeds and
    envs over that many devices (mbca_jax.run.parallel); None uses as many of them as the batch
    divides into.
    `on_chunk(ts, record)` is called after each chunk is logged, with its TrainState (seed axis
    leading), e.g. to evaluate the actors as training goes.
    `env` is the robot of a `cfg` validated with it (`cfg.checked_env()`); without it, `cfg`
    is validated and its robot built here, once for the whole run.
    """
    bar = _ProgressBar(sys.stdout) if log is None and not quiet and sys.stdout.isatty() else None
    log = log or (bar.line if bar else (lambda s: print(s, flush=True)))
    say = (lambda s: None) if quiet else log
    out = out or default_out(cfg)
    env, num_devices = _checked(cfg, env, devices, wandb)
    cfg = cfg.on_this_machine()  # fit kernels and physics as config.json says
    _prepare_out(cfg, out, resume)
    trainer = make_trainer(cfg, env)
    if num_devices > 1:
        trainer = parallel.shard_trainer(trainer, parallel.make_mesh(cfg, num_devices))
    metrics_path = os.path.join(out, "metrics.jsonl")
    ckpt = Checkpointer(os.path.join(out, "checkpoints"), keep=cfg.keep_checkpoints)
    t0 = time.time()
    if resume:
        ts, start_chunk = _restore(trainer, ckpt, out, metrics_path)
        write_run_config(cfg, out)  # with what the resume changed (--total-steps, --fit-kernels)
        say(f"resuming {out} at chunk {start_chunk}/{cfg.num_chunks}")
    else:
        ts, start_chunk = trainer.init_seeds(jax.random.PRNGKey(cfg.seed)), 0
    say(_header(cfg, env, out, num_devices))
    for note in sizes.advice(cfg, env.n_agents, jax.default_backend()):
        say(f"note: {note}")
    tc = time.time()
    compiled = trainer.chunk.lower(ts).compile()
    compile_s = time.time() - tc
    say(f"compiled one chunk ({cfg.iterations_per_chunk} iterations) in {compile_s:.1f} s")
    trackers = _trackers(cfg, out, start_chunk, tensorboard, wandb, resume)
    with open(metrics_path, "a") as mf:
        io = _Loop(out, ckpt, mf, trackers, bar, say, log, on_chunk)
        ts, rec, status = _train_chunks(cfg, compiled, ts, start_chunk, (t0, compile_s), io)
    ckpt.close()
    for tracker in trackers:
        tracker.close()
    if bar is not None:
        bar.close()
    save_actors(out, ts)
    return {"out": out, "status": status, "final": rec, "compile_s": compile_s, "config": cfg}
