"""Tests of the trainer (mbca_jax.train) on the real MJX robots, on CPU.

Compiling one trainer chunk costs ~40-60 s on a 2-core CPU, so every compiled configuration is
built once per module (`_trained`) and shared by the tests that need it:

* LEARN (halfcheetah, one per credit mode, 2 seeds, 8 chunks of 5 iterations): the learning
  tests of test_learning.py (a file of its own, so pytest-xdist trains them on one worker while
  the other runs the rest of this file);
* TINY (ant, one per credit mode): the finite-metrics tests on ant; the shared-credit one is
  also what `run()` trains in the files/resume tests (same program -> JAX's persistent
  compilation cache, see conftest.py, serves it without a second compile). Resuming does
  compile once more: the state restored from a checkpoint is committed to the device, which
  gives a (numerically identical) program with sharding annotations.
"""

import dataclasses
import functools
import json
import math
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest
from compile_flags import LEARN_OPT

from mbca_jax import train
from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.credit import modes as credit_modes
from mbca_jax.credit.semivalues import semivalue_p
from mbca_jax.envs.build import from_config
from mbca_jax.learn import networks as nets
from mbca_jax.learn import normalization as norm
from mbca_jax.run import runner, sizes

CREDITS = ("model", "q", "shared")
# Credit variants beyond the paper that the learning test also trains (label -> fields).
VARIANTS = {
    "loo-observed-grand": dict(credit="model", semivalue="loo", credit_grand="observed"),
    "model-team-adv-norm": dict(credit="model", adv_norm_scope="team"),
    "ctrl-cost-control": dict(credit="model", credit_share_beta=1.0, credit_control="ctrl-cost"),
}

# Plumbing: the smallest networks and batches the checks need; episodes of 10 steps finish;
# the cheaper 2-iteration solver (Ant's default is 4: the trainer's checks need no walking
# gait, and tests/golden recorded these shapes on it).
TINY = TrainConfig(
    env="ant",
    solver_iterations=2,
    num_seeds=2,
    num_envs=4,
    rollout_length=8,
    episode_length=10,
    iterations_per_chunk=2,
    total_steps=3 * 2 * 4 * 8,  # 3 chunks
    num_minibatches=2,
    ppo_epochs=1,
    critic_epochs=1,
    model_minibatch_size=16,
    actor_hidden=(8,),
    critic_hidden=(8,),
    dynamics_hidden=(16,),
    reward_hidden=(16,),
    q_hidden=(16,),
)

# Learning: halfcheetah with short episodes; library defaults (paper networks and learning
# rates, num_samples=1 Shapley) except model_epochs=4 (4 passes of f_s/f_r or Q over each batch
# instead of 1: with 1 the model-based credit learns about half as fast here).
LEARN = TrainConfig(
    env="halfcheetah",
    num_seeds=2,
    num_envs=16,
    rollout_length=64,
    episode_length=100,
    iterations_per_chunk=5,
    total_steps=8 * 5 * 16 * 64,  # 8 chunks = 40 iterations
    model_epochs=4,
)

REQUIRED_FIELDS = (
    "env_steps",
    "iteration",
    "episode_return",
    "episode_return_per_seed",
    "mean_abs_action",
    "mean_forward_reward",
    "terminated",
    "critic_loss",
    "model_loss_state",
    "model_loss_reward",
    "steps_per_sec",
    "wall_time",
)
TIMING_FIELDS = ("steps_per_sec", "wall_time", "compile_s")


@functools.cache
def _trained(env: str, credit: str):
    """(trainer, final TrainState, metrics of every chunk stacked to (chunks, seeds, K))."""
    base = LEARN if env == "halfcheetah" else TINY
    cfg = dataclasses.replace(base, **VARIANTS.get(credit, dict(credit=credit)))
    return train_chunks(cfg, learn_opt=base is LEARN)


def train_chunks(cfg: TrainConfig, learn_opt: bool):
    """`cfg` trained chunk by chunk: (trainer, final TrainState, metrics (chunks, seeds, K)).
    `learn_opt`: the chunk at XLA's optimisation level 1, the programs the learning margins
    were measured on (the other tests' programs compile at level 0, compile_flags.py)."""
    trainer = train.make_trainer(cfg)
    chunk = jax.jit(trainer.chunk_fn, compiler_options=LEARN_OPT) if learn_opt else trainer.chunk
    ts = trainer.init_seeds(jax.random.PRNGKey(cfg.seed))
    chunks = []
    for _ in range(cfg.num_chunks):
        ts, m = chunk(ts)
        chunks.append(jax.device_get(m))
    metrics = {k: np.stack([c[k] for c in chunks]) for k in chunks[0]}
    return trainer, jax.device_get(ts), metrics


# ------------------------------------------------------------------ every mode runs


# ant first: its TINY programs are the ones test_views.py and test_robust.py train again,
# which, run on the other xdist worker, then find them in the compilation cache.
# (HalfCheetah's LEARN runs are checked the same way in test_learning.py, which pytest-xdist
# runs beside this file.)
@pytest.mark.parametrize("credit", CREDITS)
def test_every_credit_mode_runs_with_finite_metrics(credit):
    check_finite_metrics(*_trained("ant", credit), credit)


def check_finite_metrics(trainer, ts, m, credit: str) -> None:
    """Every phase finite, every loss of the mode's learned functions finite and >= 0 (NaN for
    the ones it does not fit), |a| in (0, 1], the forward reward consistent with the control
    cost, episodes finished, the final parameters finite."""
    cfg = trainer.config
    k = cfg.iterations_per_chunk
    assert m["critic_loss"].shape == (cfg.num_chunks, cfg.num_seeds, k)
    for phase in train.PHASES:
        assert np.all(m[f"finite_{phase}"]), phase
    for key in ("critic_loss", "actor_loss", "approx_kl", "entropy", "mean_reward"):
        assert np.all(np.isfinite(m[key])), key
    assert np.all(m["critic_loss"] >= 0)
    model_keys = {"model": ("model_loss_state", "model_loss_reward"), "q": ("q_loss",)}
    for key in ("model_loss_state", "model_loss_reward", "q_loss"):
        if key in model_keys.get(credit, ()):
            assert np.all(np.isfinite(m[key]) & (m[key] >= 0)), key
        else:  # not fitted in this mode: logged as NaN -> null in metrics.jsonl
            assert np.all(np.isnan(m[key])), key
    assert np.all((m["mean_abs_action"] > 0) & (m["mean_abs_action"] <= 1))
    # Forward reward = reward - healthy reward + control cost, and by Jensen the mean control
    # cost is at least w * (active slots) * mean|a|^2.
    task = trainer.env.task
    ctrl = m["mean_forward_reward"] - m["mean_reward"] + task.healthy_reward
    floor = task.ctrl_cost_weight * trainer.env.action_mask.sum() * m["mean_abs_action"] ** 2
    assert np.all(ctrl >= floor * (1 - 1e-4) - 1e-5)
    assert np.all(np.isfinite(m["credit_abs_mean"]) & (m["credit_abs_mean"] > 0))
    ended = m["terminated_below"] + m["terminated_above"]  # per env step, <= 1 in all
    assert np.all((m["terminated_below"] >= 0) & (m["terminated_above"] >= 0) & (ended <= 1))
    # every termination counted once; Ant's end only on its height range (or a non-finite step)
    assert np.all((m["terminated"] >= ended - 1e-6) & (m["terminated"] <= 1))
    if trainer.env.name == "ant":
        np.testing.assert_allclose(m["terminated"], ended, atol=1e-6)
    if not trainer.env.terminates:
        assert not ended.any()
    assert np.all(m["episodes"].sum(axis=(0, 2)) > 0), "no episode finished"
    assert np.all(np.isfinite(m["episode_return_sum"]))
    assert np.all(np.asarray(ts.iteration) == cfg.num_iterations)
    for leaf in jax.tree.leaves((ts.actor, ts.critic, ts.model)):
        assert np.all(np.isfinite(leaf))


def test_seeds_give_distinct_results():
    """The two seeds of every ant program differ (HalfCheetah's: test_learning.py)."""
    for credit in CREDITS:
        _, ts, m = _trained("ant", credit)
        w = jax.tree.leaves(ts.critic)
        assert any(not np.allclose(x[0], x[1]) for x in w)
        assert not np.allclose(m["mean_reward"][:, 0], m["mean_reward"][:, 1])


# ------------------------------------------------------------------ run(): files and resume


RUN_CFG = dataclasses.replace(TINY, credit="shared", total_steps=2 * 2 * 4 * 8)  # 2 chunks


def _records(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run") / "full")
    result = train.run(RUN_CFG, out, quiet=True)
    return out, result


def test_run_writes_config_metrics_checkpoints_and_actors(full_run):
    out, result = full_run
    assert result["status"] == "completed"
    with open(os.path.join(out, "config.json")) as f:
        saved = TrainConfig.from_json(json.load(f))
    # --fit-kernels and --physics-impl auto (the defaults) are saved as what ran: XLA's steps
    # and MJX-JAX on a CPU
    assert RUN_CFG.fit_kernels == RUN_CFG.physics_impl == "auto"
    ran = dataclasses.replace(RUN_CFG, fit_kernels="xla", physics_impl="jax")
    assert saved == ran == result["config"]
    recs = _records(out)
    assert [r["iteration"] for r in recs] == [2, 4]
    assert [r["env_steps"] for r in recs] == [64, 128]
    for r in recs:
        for field in REQUIRED_FIELDS:
            assert field in r, field
        assert len(r["episode_return_per_seed"]) == RUN_CFG.num_seeds
        assert len(r["mean_reward_per_seed"]) == RUN_CFG.num_seeds
        assert np.mean(r["mean_reward_per_seed"]) == pytest.approx(r["mean_reward"], rel=1e-5)
        assert r["mean_reward_per_seed"][0] != r["mean_reward_per_seed"][1]
        assert 0 < r["mean_abs_action"] <= 1
        assert math.isfinite(r["critic_loss"]) and r["steps_per_sec"] > 0
        assert r["model_loss_state"] is None and r["model_loss_reward"] is None  # shared
    assert "compile_s" in recs[0]
    assert recs[-1]["episode_return"] is not None
    assert result["final"] == recs[-1]
    ckpts = os.listdir(os.path.join(out, "checkpoints"))
    assert "1" in ckpts, ckpts  # the last chunk's checkpoint

    from flax import serialization

    with open(os.path.join(out, "actors.msgpack"), "rb") as f:
        actors = serialization.msgpack_restore(f.read())
    assert set(actors) == {"actor", "obs_stats"}
    n_agents = from_config(RUN_CFG).n_agents
    for leaf in jax.tree.leaves(actors["actor"]):
        assert leaf.shape[:2] == (RUN_CFG.num_seeds, n_agents)
        assert np.all(np.isfinite(leaf))


def test_resume_equals_uninterrupted(full_run, tmp_path):
    out_full, _ = full_run
    out = str(tmp_path / "resumed")
    short = dataclasses.replace(RUN_CFG, total_steps=RUN_CFG.total_steps // 2)  # 1 chunk
    assert train.run(short, out, quiet=True)["status"] == "completed"
    assert len(_records(out)) == 1
    assert train.run(RUN_CFG, out, resume=True, quiet=True)["status"] == "completed"
    full, resumed = _records(out_full), _records(out)
    assert len(full) == len(resumed) == 2
    for a, b in zip(full, resumed, strict=True):
        strip = lambda r: {k: v for k, v in r.items() if k not in TIMING_FIELDS}
        assert strip(a) == strip(b)
    # The final actors are the same too.
    with open(os.path.join(out_full, "actors.msgpack"), "rb") as f1:
        with open(os.path.join(out, "actors.msgpack"), "rb") as f2:
            assert f1.read() == f2.read()


def test_nonfinite_chunk_stops_and_keeps_last_good_state(tmp_path, monkeypatch):
    """A chunk with non-finite values is not logged; the run stops with a status naming the
    phase, keeps checkpoint 0 and still writes the (last good) actors."""
    calls = []

    def fake_first_nonfinite(m):
        calls.append(1)
        return "critic" if len(calls) == 2 else None

    monkeypatch.setattr(runner, "_first_nonfinite", fake_first_nonfinite)
    out = str(tmp_path / "bad")
    logs = []
    result = train.run(RUN_CFG, out, quiet=True, log=logs.append)
    assert result["status"] == "non-finite values in phase 'critic' at chunk 1"
    assert len(_records(out)) == 1
    assert any("non-finite" in line for line in logs)
    assert os.listdir(os.path.join(out, "checkpoints")) == ["0"]
    assert os.path.exists(os.path.join(out, "actors.msgpack"))


# ------------------------------------------------------------------ CLI


def _cli(*args, cwd=None):
    # The same persistent compilation cache as this process (conftest.py), so a CLI run of a
    # program compiled here does not compile again.
    cache = {
        "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or "",
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
    }
    return subprocess.Popen(
        [sys.executable, "-m", "mbca_jax.train", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
        env={**os.environ, "JAX_PLATFORMS": "cpu", **cache},
    )


def _wait(proc, timeout=120):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def test_cli_help_documents_the_flags():
    rc, out, err = _wait(_cli("--help"))
    assert rc == 0, err
    for flag in (
        "--env",
        "--partition",
        "--credit",
        "--semivalue",
        "--num-samples",
        "--num-seeds",
        "--num-envs",
        "--total-steps",
        "--out",
        "--resume",
        "--actor-hidden",
    ):
        assert flag in out, flag
    assert "shapley" in out and "MAPPO" in out
    # each flag's default is stated once, as the config's value (not argparse's None)
    assert "(default: None)" not in out
    assert "Failed to import" not in out  # mujoco-mjx's warp notice is filtered
    assert out.count("(default: 16)") == 1 and "(default: 409600)" in out


BAD_VALUES = [
    (("--num-envs", "0"), "--num-envs"),
    (("--credit", "foo"), "--credit"),
    (("--env", "halfcheetah", "--semivalue", "size-9"), "--semivalue"),
    (("--num-minibatches", "3"), "--num-minibatches"),  # 16 * 64 = 1024 not divisible by 3
    (("--partition", "bthigh;nope"), "--partition"),
    (("--num-envs", "x"), "--num-envs"),
    # 16 x 50 = 800 transitions: 800 // 64 = 12 minibatches do not divide them
    (("--rollout-length", "50", "--num-envs", "16"), "--model-minibatch-size"),
    (("--default-action", "ones"), "--default-action"),
    # sizes that cannot run: an array beyond int32, a chunk beyond the host's memory (9 M
    # envs' physics states), refused before anything is allocated
    (("--rollout-length", "100000000"), "--rollout-length"),
    (
        ("--env", "ant", "--credit", "shared", "--num-envs", "9000000", "--rollout-length", "1"),
        "--num-envs",
    ),
]


def cli_in_process(args, monkeypatch, capsys) -> tuple[int, str]:
    """`python -m mbca_jax.train ARGS` as `train.main(ARGS)` in this process (no imports to
    pay; the test process's own compilation cache kept): its exit code and stderr."""
    from mbca_jax.run import cache

    monkeypatch.setattr(cache, "enable_compile_cache", lambda *a, **k: None)
    capsys.readouterr()
    try:
        code = train.main(list(args))
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def check_bad_values(cases, tmp_path, monkeypatch, capsys) -> None:
    """Each (args, flag): exit 2 with one stderr line naming flag, nothing written. The first
    in a process of its own, as a user runs it (whatever importing prints counts); the rest
    through `cli_in_process`."""
    (first, first_flag), *rest = cases
    rc, _, err = _wait(_cli(*first, cwd=tmp_path))
    results = [(first_flag, rc, err)]
    monkeypatch.chdir(tmp_path)
    results += [(flag, *cli_in_process(args, monkeypatch, capsys)) for args, flag in rest]
    for flag, rc, err in results:
        lines = err.strip().splitlines()
        assert rc == 2, (flag, err)
        assert len(lines) == 1, (flag, err)
        assert flag in lines[0] and "Traceback" not in err, (flag, err)
    assert os.listdir(tmp_path) == []  # nothing was written (no runs/ directory)


def test_cli_bad_values_exit_2_with_one_line(tmp_path, monkeypatch, capsys):
    check_bad_values(BAD_VALUES, tmp_path, monkeypatch, capsys)


def test_cli_refuses_an_out_holding_a_run(full_run, tmp_path):
    out_full, _ = full_run
    before = {
        name: open(os.path.join(out_full, name), "rb").read()
        for name in ("config.json", "metrics.jsonl", "actors.msgpack")
    }
    listing = sorted(os.listdir(out_full))
    bad_resume = str(tmp_path / "nothing-here")
    procs = [
        _cli("--out", out_full, "--num-envs", "4", "--quiet"),
        _cli("--resume", bad_resume),
        _cli("--resume", out_full, "--num-envs", "8"),  # the run's own config is used
        _cli("--resume", out_full, "--seeds", "3"),  # an old spelling is a training flag too
    ]
    results = [_wait(p) for p in procs]
    needles = ["--out", "--resume", "--resume", "--resume"]
    for (rc, _, err), needle in zip(results, needles, strict=True):
        assert rc == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert sorted(os.listdir(out_full)) == listing
    for name, data in before.items():
        assert open(os.path.join(out_full, name), "rb").read() == data, name
    assert not os.path.exists(bad_resume)


def test_cli_resume_extends_total_steps(full_run, tmp_path):
    """--resume OUT --total-steps N continues the run in OUT to N steps; the records of the
    chunks it already had stay as they were. --fit-kernels xla there resumes a run whose
    config.json names the Pallas steps (a GPU run) with XLA's, and config.json records both
    changes."""
    out_full, _ = full_run
    out = str(tmp_path / "extended")
    shutil.copytree(out_full, out)
    cfg_path = os.path.join(out, "config.json")
    saved = json.load(open(cfg_path))
    assert saved["fit_kernels"] == "xla"  # auto, as it ran on the CPU
    json.dump({**saved, "fit_kernels": "pallas"}, open(cfg_path, "w"))  # as a GPU run records
    steps = RUN_CFG.total_steps * 3 // 2  # 3 chunks
    rc, stdout, err = _wait(
        _cli("--resume", out, "--total-steps", str(steps), "--fit-kernels", "xla", "--quiet"), 300
    )
    assert rc == 0, err
    assert "completed" in stdout
    assert json.load(open(cfg_path)) == {**saved, "total_steps": steps}
    strip = lambda r: {k: v for k, v in r.items() if k not in TIMING_FIELDS}
    full, extended = _records(out_full), _records(out)
    assert [r["iteration"] for r in extended] == [2, 4, 6]
    assert [strip(r) for r in extended[:2]] == [strip(r) for r in full]
    assert sorted(os.listdir(os.path.join(out, "checkpoints")))[-1] == "2"


def test_cli_config_file_a_runs_config_json_trains_the_same_run_again(full_run, tmp_path):
    """--config OUT/config.json --out NEW: a run's own config.json is a run file (its --out
    overridden by the flag), and the run it describes gives the same records."""
    out_full, _ = full_run
    out = str(tmp_path / "again")
    cfg_file = os.path.join(out_full, "config.json")
    rc, stdout, err = _wait(_cli("--config", cfg_file, "--out", out, "--quiet"), 300)
    assert rc == 0, err
    strip = lambda r: {k: v for k, v in r.items() if k not in TIMING_FIELDS}
    assert [strip(r) for r in _records(out)] == [strip(r) for r in _records(out_full)]
    assert {**json.load(open(os.path.join(out, "config.json"))), "out": None} == {
        **json.load(open(cfg_file)),
        "out": None,
    }


# ------------------------------------------------------------------ progress, TensorBoard, W&B


def _tfrecords(path):
    """The serialized records of a TFRecord file (TensorBoard's event file format)."""
    import struct

    data, out, i = open(path, "rb").read(), [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        out.append(data[i + 12 : i + 12 + n])
        i += 12 + n + 4
    return out


def test_tensorboard_events_hold_the_metrics(tmp_path, capsys):
    from tensorboardX.proto import event_pb2

    out = str(tmp_path / "tb")
    assert train.run(RUN_CFG, out, tensorboard=True)["status"] == "completed"
    printed = capsys.readouterr().out
    assert "\r" not in printed and "ETA" in printed  # not a terminal: plain lines, no bar
    files = os.listdir(os.path.join(out, "tensorboard"))
    assert len(files) == 1 and files[0].startswith("events.out.tfevents")
    scalars: dict[str, list] = {}
    for raw in _tfrecords(os.path.join(out, "tensorboard", files[0])):
        ev = event_pb2.Event.FromString(raw)
        for v in ev.summary.value:
            scalars.setdefault(v.tag, []).append((ev.step, v.simple_value))
    recs = _records(out)
    assert [s for s, _ in scalars["critic_loss"]] == [r["env_steps"] for r in recs]
    np.testing.assert_allclose(
        [v for _, v in scalars["critic_loss"]], [r["critic_loss"] for r in recs], rtol=1e-6
    )
    assert {
        "episode_return",
        "mean_abs_action",
        "steps_per_sec",
        "episode_return_per_seed/1",
    } <= set(scalars)


def _wandb_records(run_dir: str) -> tuple[dict, list[dict]]:
    """The config and the history rows (one per `log` call) of an offline W&B run, read from
    its .wandb file: a 7-byte header, then 32 KiB blocks of records (crc32, length, type; types
    1 whole, 2-4 first/middle/last part), each a wandb_internal_pb2.Record."""
    import struct

    from wandb.proto import wandb_internal_pb2

    (name,) = [f for f in os.listdir(run_dir) if f.endswith(".wandb")]
    data = open(os.path.join(run_dir, name), "rb").read()
    pos, block, raw, part = 7, 32768, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7]) if left >= 7 else (0, 0, 0)
        if left < 7 or (length == 0 and kind == 0):  # the block's padding
            pos += left
            continue
        part += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            raw.append(part)
            part = b""
    config, rows = {}, []
    key = lambda item: item.key or "/".join(item.nested_key)
    for r in raw:
        rec = wandb_internal_pb2.Record()
        rec.ParseFromString(r)
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            config.update({key(i): json.loads(i.value_json) for i in rec.run.config.update})
        elif kind == "history":
            rows.append({key(i): json.loads(i.value_json) for i in rec.history.item})
    return config, rows


def test_wandb_offline_run_holds_the_config_and_every_chunks_metrics(tmp_path, monkeypatch):
    """--wandb PROJECT with WANDB_MODE=offline: OUT/wandb holds the run with the run's config
    and one history row per chunk, at its env steps, with the chunk's metrics."""
    pytest.importorskip("wandb", reason="the wandb extra: pip install -e '.[wandb]'")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = str(tmp_path / "wb")
    assert train.run(RUN_CFG, out, quiet=True, wandb="mbca-test")["status"] == "completed"
    (run_dir,) = [d for d in os.listdir(os.path.join(out, "wandb")) if d.startswith("offline-run")]
    run_dir = os.path.join(out, "wandb", run_dir)
    config, rows = _wandb_records(run_dir)
    assert config["num_envs"] == RUN_CFG.num_envs and config["credit"] == RUN_CFG.credit
    recs = _records(out)
    assert [r["env_steps"] for r in rows] == [r["env_steps"] for r in recs]
    for row, rec in zip(rows, recs, strict=True):
        assert row["critic_loss"] == pytest.approx(rec["critic_loss"], rel=1e-6)
        for i, v in enumerate(rec["episode_return_per_seed"]):
            if v is not None:
                assert row[f"episode_return_per_seed/{i}"] == pytest.approx(v, rel=1e-6)
    assert open(os.path.join(out, "wandb_id")).read().strip() in run_dir


def test_wandb_without_the_extra_is_a_one_line_error(tmp_path, monkeypatch):
    """Without wandb importable, --wandb stops before anything is written, naming the extra."""
    import builtins

    real_import = builtins.__import__

    def no_wandb(name, *args, **kwargs):
        if name == "wandb" or name.startswith("wandb."):
            raise ImportError("No module named 'wandb'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_wandb)
    out = str(tmp_path / "nowb")
    with pytest.raises(runner.RunError, match=r"--wandb needs the wandb extra.*\[wandb\]"):
        train.run(RUN_CFG, out, quiet=True, wandb="p")
    assert not os.path.exists(out)


def test_progress_bar_keeps_the_bar_below_the_log_lines():
    import io

    s = io.StringIO()
    bar = runner._ProgressBar(s, width=10)
    bar.show(3, 10, 75.0)
    bar.line("[4/10] steps 128")
    bar.show(4, 10, 60.0)
    bar.close()
    text = s.getvalue()
    assert "[###.......]  30.0%  chunk 3/10  ETA 0:01:15" in text
    # A log line clears the bar's line, prints, and redraws the bar under it.
    assert "\r\x1b[K[4/10] steps 128\n[###.......]" in text
    assert text.endswith("[####......]  40.0%  chunk 4/10  ETA 0:01:00\n")


def test_actor_warmup_holds_the_actors_while_model_and_critic_learn():
    cfg = dataclasses.replace(TINY, credit="model", num_seeds=1, actor_warmup_iterations=2)
    trainer = train.make_trainer(cfg)
    ts0 = trainer.init_seeds(jax.random.PRNGKey(0))
    ts1, _ = trainer.chunk(ts0)  # iterations 0, 1: warm-up
    ts2, _ = trainer.chunk(ts1)  # iterations 2, 3: the actors learn
    same = lambda a, b: all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    assert same(ts0.actor, ts1.actor) and same(ts0.actor_opt, ts1.actor_opt)
    assert not same(ts0.critic, ts1.critic) and not same(ts0.model, ts1.model)
    assert not same(ts1.actor, ts2.actor)


def test_q_critic_takes_the_critics_optimizer_steps():
    """Q-Shapley's Q is fitted on the critic's schedule (critic_epochs x ppo_minibatches Adam
    steps per iteration), not f_s/f_r's (model_epochs x batch / model_minibatch_size)."""
    trainer, ts, _ = _trained("ant", "q")
    cfg = trainer.config
    assert cfg.model_fit_schedule == (cfg.critic_epochs, cfg.ppo_minibatches) == (1, 2)
    assert (cfg.model_epochs, cfg.model_minibatches) == (4, 2)  # f_s/f_r's would be 4 x 2
    count = lambda opt: np.asarray(optax.tree_utils.tree_get(opt, "count"))
    want = cfg.num_iterations * cfg.critic_epochs * cfg.ppo_minibatches
    np.testing.assert_array_equal(count(ts.model_opt), want)
    np.testing.assert_array_equal(count(ts.critic_opt), want)
    # f_s/f_r keep their own schedule
    m_trainer, m_ts, _ = _trained("ant", "model")
    assert m_trainer.config.model_fit_schedule == (4, 2)
    np.testing.assert_array_equal(count(m_ts.model_opt), cfg.num_iterations * 4 * 2)


def _fit_returns_far_from_zero(trainer, ts, phase: str, steps: int = 150):
    """Runs `phase` ("model fit" or "critic") `steps` times on one synthetic batch of B = 32
    states far from N(0, 1) whose λ-return is 500 + 50 z (z the first state dim, standardised),
    with the state and return normalisers set to that batch. Returns (ts, last info, s, a,
    ret)."""
    n, a_dim, s_dim = trainer.env.n_agents, trainer.env.act_dim, trainer.env.state_dim
    ks, ka = jax.random.split(jax.random.PRNGKey(3))
    s = 3.0 + 2.0 * jax.random.normal(ks, (32, s_dim))
    a = jax.random.uniform(ka, (32, n, a_dim), minval=-1, maxval=1)
    ret = 500.0 + 50.0 * (s[:, 0] - 3.0) / 2.0
    zeros = np.zeros(32, np.float32)
    d = train.Derived(
        s=s, a_env=a, delta=np.zeros_like(s), r=zeros, ret=ret, gae_adv=zeros, trace=None,
        not_terminal=zeros + 1, a_default=None, horizon=None,
    )  # fmt: skip
    stats = lambda x: norm.update_stats(norm.init_stats(x.shape[1:]), x, axes=(0,))
    ts = ts.replace(state_stats=stats(s), return_stats=stats(ret))
    fit = jax.jit(trainer.phases[phase])
    for i in range(steps):
        ts, info = fit(ts, jax.random.PRNGKey(i), d)
    return ts, info, s, a, ret


def _normalisers(state: norm.RunningStats, target: norm.RunningStats) -> nets.ModelStats:
    std = lambda st: np.sqrt(st.var) + 1e-6
    return nets.ModelStats(
        state=nets.Normalizer(state.mean, std(state)),
        target=nets.Normalizer(target.mean, std(target)),
    )


def test_q_critic_regresses_normalised_returns():
    """Q sees the normalised state and fits the λ-return normalised by its running stats, so a
    return far from 0 (Ant's ~1000) is fitted in a few steps, and its values come back in raw
    return units: Q(s, a) ≈ 500 + 50 z after 300 Adam steps on B = 32 transitions."""
    trainer, ts, _ = _trained("ant", "q")
    one = jax.tree.map(lambda x: x[0], ts)
    one, info, s, a, ret = _fit_returns_far_from_zero(trainer, one, "model fit")
    q = nets.q_apply(one.model["q"], s, a, _normalisers(one.state_stats, one.return_stats))
    assert float(info["q_loss"]) < 0.2  # in units of the return's variance
    assert abs(float(np.mean(q)) - 500.0) < 10.0
    assert np.corrcoef(np.asarray(q), np.asarray(ret))[0, 1] > 0.9


def test_value_norm_critic_regresses_normalised_returns():
    """--value-norm: the critic predicts the λ-return in units of its running stats (loss in
    those units) and `value` maps it back, so V(s) ≈ 500 + 50 z after 300 Adam steps where
    the raw-target critic (the default) is still far from 500."""
    cfg = dataclasses.replace(TINY, credit="shared", num_seeds=1)
    got = {}
    for value_norm in (False, True):
        trainer = train.make_trainer(dataclasses.replace(cfg, value_norm=value_norm))
        ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        ts, info, s, _, ret = _fit_returns_far_from_zero(trainer, ts, "critic")
        got[value_norm] = np.asarray(trainer.value(ts, s)), float(info["critic_loss"])
    v, loss = got[True]
    assert loss < 0.2  # in units of the return's variance
    assert abs(float(np.mean(v)) - 500.0) < 10.0
    assert np.corrcoef(v, np.asarray(ret))[0, 1] > 0.9
    assert abs(float(np.mean(got[False][0])) - 500.0) > 100.0


@functools.cache
def _first_chunk(cfg: TrainConfig) -> dict:
    """Metrics (seeds, K) of the first chunk of `cfg` from the key _trained uses; TINY's own
    first chunk (any credit) comes from _trained, compiled once for every test."""
    if dataclasses.replace(cfg, credit=TINY.credit) == TINY:
        return {k: v[0] for k, v in _trained("ant", cfg.credit)[2].items()}
    trainer = train.make_trainer(cfg)
    _, m = trainer.chunk(trainer.init_seeds(jax.random.PRNGKey(cfg.seed)))
    return jax.device_get(m)


@pytest.mark.parametrize("credit", ["model", "q"])
def test_default_action_mean_changes_the_credit_not_the_data(credit):
    """--default-action mean: same init and same collected data as zeros (the first
    iteration's rollout is made before any credit), finite metrics, but other credit: agents
    outside a coalition act at their policy's mean instead of standing still."""
    cfg0 = dataclasses.replace(TINY, credit=credit)
    m0, m1 = _first_chunk(cfg0), _first_chunk(dataclasses.replace(cfg0, default_action="mean"))
    for phase in train.PHASES:
        assert np.all(m1[f"finite_{phase}"]), phase
    # same first rollout (iteration 0 of every seed)
    np.testing.assert_array_equal(m0["mean_reward"][:, 0], m1["mean_reward"][:, 0])
    np.testing.assert_array_equal(m0["mean_abs_action"][:, 0], m1["mean_abs_action"][:, 0])
    assert np.all(m1["credit_abs_mean"] > 0)
    assert not np.allclose(m0["credit_abs_mean"], m1["credit_abs_mean"])


def test_auto_ppo_minibatches_are_about_64_transitions_4_to_32_dividing_the_batch():
    assert TrainConfig().num_minibatches == 0  # auto is the default
    assert TrainConfig().ppo_minibatches == 16  # 1,024 transitions
    assert TrainConfig(num_envs=256, rollout_length=16).ppo_minibatches == 32  # the CPU proxy
    assert TrainConfig(num_envs=4096, rollout_length=16).ppo_minibatches == 32  # the GPU runs
    assert TrainConfig(num_envs=4, rollout_length=8).ppo_minibatches == 4  # at least 4
    assert TrainConfig(num_envs=100, rollout_length=30).ppo_minibatches == 30  # 3,000: divisor
    assert TrainConfig(num_envs=3, rollout_length=1).ppo_minibatches == 3
    assert TrainConfig(num_minibatches=2).ppo_minibatches == 2  # an explicit count is kept
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="--num-minibatches"):
            TrainConfig(num_minibatches=bad).validate()


def test_advice_flags_a_slow_model_fit_and_huge_ppo_minibatches_only():
    assert sizes.advice(TrainConfig()) == []  # CPU defaults: 16 minibatches of 64, PPO's of 64
    assert (
        sizes.advice(TrainConfig(num_envs=4096, rollout_length=16, model_minibatch_size=8192)) == []
    )
    # 65,536 transitions, model minibatches of 64, 4 PPO minibatches (the default before auto)
    big = TrainConfig(num_envs=4096, rollout_length=16, num_minibatches=4)
    model_note, ppo_note = sizes.advice(big)
    assert "4,096 sequential optimizer steps" in model_note
    assert "--model-minibatch-size 8192" in model_note
    assert "minibatches of 16,384" in ppo_note and "--num-minibatches 32" in ppo_note
    tuned = {"num_minibatches": 32, "model_minibatch_size": 8192}
    assert sizes.advice(TrainConfig(num_envs=4096, rollout_length=16, **tuned)) == []
    shared = TrainConfig(num_envs=4096, rollout_length=16, credit="shared", num_minibatches=32)
    assert sizes.advice(shared) == []  # MAPPO fits no model
    assert (
        sizes.advice(TrainConfig(num_envs=128, rollout_length=16, num_minibatches=4)) == []
    )  # 512
    (proxy,) = sizes.advice(TrainConfig(num_envs=256, rollout_length=16, num_minibatches=4))
    assert "minibatches of 1,024" in proxy and "--num-minibatches 32" in proxy
    (odd,) = sizes.advice(TrainConfig(num_envs=100, rollout_length=30, num_minibatches=1))
    assert "--num-minibatches 30" in odd  # 3,000 transitions: the largest divisor <= 32
    pallas = TrainConfig(fit_kernels="pallas")
    assert sizes.advice(pallas, backend="gpu") == [] and sizes.advice(pallas) == []
    (interpret,) = sizes.advice(pallas, backend="cpu")
    assert "interpret mode" in interpret and "--fit-kernels xla" in interpret


def test_advice_flags_a_credit_pass_that_may_exhaust_memory():
    """The H100 case: Ant 8x1 exact credit at 16384 envs x 16 steps (256 coalitions x 262,144
    states x 128 units x 4 B = 34.4 GB a layer) ran out of memory; 4096 envs (8.6 GB) ran."""
    tuned = {"num_minibatches": 128, "model_minibatch_size": 8192, "num_samples": 0}
    big = TrainConfig(env="ant", num_seeds=1, num_envs=16384, rollout_length=16, **tuned)
    assert big.coalition_values_per_state(8) == 256
    assert sizes.credit_layer_gb(big, 8) == pytest.approx(256 * 262144 * 128 * 4 / 1e9)
    (note,) = sizes.advice(big, 8)
    assert "256 coalitions for each of 262,144 states" in note
    assert "--credit-chunk 16384" in note  # 2.1 GB a layer: largest divisor under 4 GB
    chunked = dataclasses.replace(big, credit_chunk=16384)
    assert sizes.credit_layer_gb(chunked, 8) == pytest.approx(sizes.credit_layer_gb(big, 8) / 16)
    assert (
        sizes.advice(chunked, 8) == [] and sizes.advice(big) == []
    )  # no agent count: no memory check
    assert sizes.advice(dataclasses.replace(big, num_envs=4096), 8) == []
    # seeds multiply the pass (vmapped): 5 seeds x 4096 envs exact on Ant is flagged
    (seeds,) = sizes.advice(dataclasses.replace(big, num_envs=4096, num_seeds=5), 8)
    assert "327,680 states" in seeds and "--credit-chunk 4096" in seeds
    sampled = dataclasses.replace(big, num_samples=1)  # 2 n M = 16 coalitions: 2.1 GB
    assert sampled.coalition_values_per_state(8) == 16 and sizes.advice(sampled, 8) == []
    assert sizes.advice(dataclasses.replace(big, credit="shared"), 8) == []  # MAPPO values none
    q = dataclasses.replace(big, credit="q", q_hidden=(64,))  # Q's width, not the model's
    assert sizes.credit_layer_gb(q, 8) == pytest.approx(sizes.credit_layer_gb(big, 8) / 2)


def test_credit_horizon_changes_the_credit_not_the_data():
    """--credit-horizon 3: the model rolls on two more steps in v(C); same first rollout,
    finite phases, other credit. Bad values are refused with the flag's name."""
    cfg0 = dataclasses.replace(TINY, credit="model")
    m0, m1 = _first_chunk(cfg0), _first_chunk(dataclasses.replace(cfg0, credit_horizon=3))
    for phase in train.PHASES:
        assert np.all(m1[f"finite_{phase}"]), phase
    np.testing.assert_array_equal(m0["mean_reward"][:, 0], m1["mean_reward"][:, 0])
    assert np.all(m1["credit_abs_mean"] > 0)
    assert not np.allclose(m0["credit_abs_mean"], m1["credit_abs_mean"])
    for bad in (
        dict(credit_horizon=0),
        dict(credit_horizon=2, credit="shared"),
        dict(credit_horizon=TINY.rollout_length + 1),
    ):
        with pytest.raises(ConfigError, match="--credit-horizon"):
            dataclasses.replace(TINY, **bad).validate()


def _random_batch(tr, ts, seed: int, live: bool = False):
    """A random batch of collect's shapes (no physics to compile); live: no episode ends."""
    _, shapes = jax.eval_shape(tr.phases["collect"], ts, jax.random.PRNGKey(4))
    keys = iter(jax.random.split(jax.random.PRNGKey(seed), len(shapes)))
    batch = jax.tree.map(lambda x: jax.random.normal(next(keys), x.shape).astype(x.dtype), shapes)
    if live:
        none = np.zeros(batch.reward.shape, bool)
        batch = batch._replace(terminated=none, truncated=none)
    return batch


def test_credit_lambda_adds_the_observed_trace_to_the_grand_coalition():
    """--credit-lambda λ: each agent's credit gains p_(n-1) · γλ A^λ_{t+1}, the λ-trace of
    the observed TD errors after step t (cut at episode ends), checked against a loop over
    the rollout; Shapley gets 1/n of it, size-0 credit none; --credit-trace shared gives every
    agent all of it. Bad values are refused."""
    lam = 0.9
    cfg = dataclasses.replace(TINY, credit="model", credit_lambda=lam, adv_norm=False)
    tr = train.make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(3))
    batch = _random_batch(tr, ts, 4)  # with episode ends put inside it:
    ends = np.zeros(batch.reward.shape, bool)
    ends[2, 0] = ends[5, 1] = ends[0, 3] = True
    batch = batch._replace(
        terminated=np.asarray(ends & (np.arange(ends.shape[1]) == 1)),
        truncated=np.asarray(ends & (np.arange(ends.shape[1]) != 1)),
    )
    ts, d = jax.jit(tr.phases["prepare"])(ts, batch)
    credit = jax.jit(tr.phases["credit"])
    key = jax.random.PRNGKey(5)
    with_trace, _ = credit(ts, key, d)
    # The same credit mode without the trace piece (credit_lambda 0) on the same data.
    plain = train.make_trainer(dataclasses.replace(cfg, credit_lambda=0.0))
    without, _ = jax.jit(plain.phases["credit"])(ts, key, d)

    # The trace by brute force: sum_k>=1 (γλ)^k δ_{t+k}, stopped after an episode's last step.
    v = np.asarray(tr.value(ts, batch.state), np.float64)
    v_next = np.asarray(tr.value(ts, batch.next_state), np.float64)
    term = np.asarray(batch.terminated, np.float64)
    cut = np.maximum(term, np.asarray(batch.truncated, np.float64))
    delta = np.asarray(batch.reward) + cfg.gamma * (1 - term) * v_next - v
    t_len, n_envs = delta.shape
    want = np.zeros_like(delta)
    for e in range(n_envs):
        for t in range(t_len):
            w = 1.0
            for k in range(1, t_len - t):
                if cut[t + k - 1, e]:
                    break
                w *= cfg.gamma * lam
                want[t, e] += w * delta[t + k, e]
    n = tr.env.n_agents
    np.testing.assert_allclose(np.asarray(d.trace), want.reshape(-1), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        np.asarray(with_trace - without), np.repeat(want.reshape(-1, 1) / n, n, 1), atol=1e-4
    )
    assert np.abs(want).max() > 1e-3
    # --credit-trace shared: every agent gets the whole trace, whatever the semivalue.
    shared = train.make_trainer(dataclasses.replace(cfg, credit_trace="shared"))
    with_shared, _ = jax.jit(shared.phases["credit"])(ts, key, d)
    np.testing.assert_allclose(
        np.asarray(with_shared - without), np.repeat(want.reshape(-1, 1), n, 1), atol=1e-4
    )

    size0 = dataclasses.replace(cfg, semivalue="size-0")
    assert semivalue_p(size0.semivalue, n)[n - 1] == 0.0  # its credit ignores v(N)
    for bad in (dict(credit_lambda=-0.1), dict(credit_lambda=1.5), dict(credit="shared")):
        with pytest.raises(ConfigError, match="--credit-lambda"):
            dataclasses.replace(cfg, **bad).validate()
    for bad in (dict(credit_trace="all"), dict(credit_trace="shared", credit_lambda=0.0)):
        with pytest.raises(ConfigError, match="--credit-trace"):
            dataclasses.replace(cfg, **bad).validate()


def test_credit_on_gae_adds_the_semivalues_deviation_from_the_team_mean_to_gae():
    """--credit-share-beta β: A_i = A^GAE + β (φ_i - mean_j φ_j), φ the plain semivalue credit on
    the same data and key and A^GAE MAPPO's shared advantage (its credit phase on that data);
    the agents' advantages sum to n A^GAE. Bad values and combinations are refused."""
    beta = 0.5
    cfg = dataclasses.replace(TINY, credit="model", adv_norm=False)
    plain = train.make_trainer(cfg)
    ts = jax.jit(plain.init)(jax.random.PRNGKey(3))
    ts, d = jax.jit(plain.phases["prepare"])(ts, _random_batch(plain, ts, 8))
    key = jax.random.PRNGKey(5)
    phi = np.asarray(jax.jit(plain.phases["credit"])(ts, key, d)[0], np.float64)
    mixed_tr = train.make_trainer(dataclasses.replace(cfg, credit_share_beta=beta))
    mixed = np.asarray(jax.jit(mixed_tr.phases["credit"])(ts, key, d)[0], np.float64)
    mappo = train.make_trainer(dataclasses.replace(cfg, credit="shared"))
    gae = np.asarray(jax.jit(mappo.phases["credit"])(ts, key, d)[0], np.float64)
    np.testing.assert_allclose(gae, np.repeat(np.asarray(d.gae_adv)[:, None], phi.shape[1], 1))
    want = gae + beta * (phi - phi.mean(1, keepdims=True))
    np.testing.assert_allclose(mixed, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(mixed.sum(1), gae.sum(1), rtol=1e-4, atol=1e-4)
    assert np.abs(phi - phi.mean(1, keepdims=True)).max() > 1e-3  # the semivalue moved credit
    for bad in (
        dict(credit_share_beta=-1.0),
        dict(credit_share_beta=float("inf")),
        dict(credit_share_beta=1.0, credit="shared"),
        dict(credit_share_beta=1.0, credit_lambda=0.9),
    ):
        with pytest.raises(ConfigError, match="--credit-share-beta"):
            dataclasses.replace(cfg, **bad).validate()


def test_credit_controls_replace_the_semivalue_inside_credit_on_gae():
    """--credit-control: ctrl-cost gives A_i = A^GAE + β (c_i - mean_j c_j), c_i = -w Σ a_i²
    over agent i's applied actions (summed by hand here; the agents' costs add up to the env's
    own control cost) and fits no model; noise gives the share-out's advantage with the states
    permuted (same data and key: every row is one of its rows, each used once). Misuse is
    refused."""
    beta = 1.0
    cfg = dataclasses.replace(
        TINY, credit="model", adv_norm=False, credit_share_beta=beta, credit_bootstrap="none"
    )
    share = train.make_trainer(cfg)
    ts = jax.jit(share.init)(jax.random.PRNGKey(3))
    ts, d = jax.jit(share.phases["prepare"])(ts, _random_batch(share, ts, 8, live=True))
    key = jax.random.PRNGKey(5)
    shared_out = np.asarray(jax.jit(share.phases["credit"])(ts, key, d)[0], np.float64)

    ctrl = train.make_trainer(dataclasses.replace(cfg, credit_control="ctrl-cost"))
    assert ctrl.init(jax.random.PRNGKey(0)).model == {}  # no learned model
    got = np.asarray(jax.jit(ctrl.phases["credit"])(ts, key, d)[0], np.float64)
    env, a = ctrl.env, np.asarray(d.a_env, np.float64)
    w = env.task.ctrl_cost_weight
    c = np.zeros(a.shape[:2])
    for b in range(a.shape[0]):
        for i in range(env.n_agents):
            for k in np.flatnonzero(np.asarray(env.action_mask)[i]):
                c[b, i] -= w * a[b, i, k] ** 2
    np.testing.assert_allclose(-c.sum(1), np.asarray(env.ctrl_cost(d.a_env)), rtol=1e-5)
    gae = np.asarray(d.gae_adv, np.float64)[:, None]
    np.testing.assert_allclose(
        got, gae + beta * (c - c.mean(1, keepdims=True)), rtol=1e-4, atol=1e-6
    )
    assert np.abs(c - c.mean(1, keepdims=True)).max() > 1e-3

    noise = train.make_trainer(dataclasses.replace(cfg, credit_control="noise"))
    got = np.asarray(jax.jit(noise.phases["credit"])(ts, key, d)[0], np.float64)
    dev, got_dev = shared_out - gae, got - gae[np.arange(len(gae))]
    # got = A^GAE + β (φ_perm - mean φ_perm): its deviation from A^GAE is a permutation of
    # the share-out's deviation rows
    rows = [int(np.argmin(np.abs(dev - r).sum(1))) for r in got_dev]
    np.testing.assert_allclose(got_dev, dev[rows], rtol=1e-4, atol=1e-5)
    assert sorted(rows) == list(range(len(rows))) and rows != list(range(len(rows)))
    for bad in (
        dict(credit_control="oracles"),
        dict(credit_control="oracle", credit_share_beta=0.0),
    ):
        with pytest.raises(ConfigError, match="--credit-control"):
            dataclasses.replace(cfg, **bad).validate()


def test_credit_control_oracle_values_coalitions_by_the_simulators_own_step():
    """--credit-control oracle, leave-one-out, reward part: φ_i = r(s, a) - r(s, a with a_i at
    the default 0), each reward from stepping the recorded env state in the simulator (a
    jitted single-env step per state and agent here); inside --credit-share-beta. No model is
    fitted, and the full coalition's reward is the recorded one."""
    cfg = dataclasses.replace(
        TINY, credit="model", semivalue="loo", adv_norm=False, credit_share_beta=1.0,
        credit_bootstrap="none", credit_control="oracle",
    )  # fmt: skip
    tr = train.make_trainer(cfg)
    assert tr.init(jax.random.PRNGKey(0)).model == {}
    ts = jax.jit(tr.init)(jax.random.PRNGKey(3))
    _, batch = jax.jit(tr.phases["collect"])(ts, jax.random.PRNGKey(4))
    ts, d = jax.jit(tr.phases["prepare"])(ts, batch)
    got = np.asarray(jax.jit(tr.phases["credit"])(ts, jax.random.PRNGKey(5), d)[0], np.float64)
    step, env = jax.jit(tr.env.step), tr.env
    n, b = env.n_agents, d.r.shape[0]
    phi = np.zeros((b, n))
    for j in range(b):
        state = jax.tree.map(lambda x, j=j: x[j], d.env_state)
        full = float(step(state, d.a_env[j]).reward)
        assert full == pytest.approx(float(d.r[j]), rel=1e-4, abs=1e-4)  # the recorded step
        for i in range(n):
            phi[j, i] = full - float(step(state, d.a_env[j].at[i].set(0.0)).reward)
    gae = np.asarray(d.gae_adv, np.float64)[:, None]
    np.testing.assert_allclose(got, gae + phi - phi.mean(1, keepdims=True), rtol=1e-3, atol=1e-4)
    assert np.abs(phi - phi.mean(1, keepdims=True)).max() > 1e-3


def test_credit_bootstrap_none_values_each_coalition_by_the_reward_model_alone():
    """--credit-bootstrap none: v(C) = f_r(s, ã), without γ V(s + f_s(s, ã)). Under
    leave-one-out agent i's credit is then f_r(s, a) - f_r(s, a with a_i at the default, 0),
    computed here from the reward model by hand; with the bootstrap it differs. Misuse is
    refused."""
    cfg = dataclasses.replace(
        TINY, credit="model", semivalue="loo", adv_norm=False, credit_bootstrap="none"
    )
    tr = train.make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(3))
    ts, d = jax.jit(tr.phases["prepare"])(ts, _random_batch(tr, ts, 8, live=True))
    key = jax.random.PRNGKey(5)
    phi = np.asarray(jax.jit(tr.phases["credit"])(ts, key, d)[0], np.float64)
    stats = credit_modes.model_stats(ts, ts.reward_stats)
    f_r = lambda a: np.asarray(nets.reward_apply(ts.model["reward"], d.s, a, stats), np.float64)
    n = tr.env.n_agents
    want = np.stack([f_r(d.a_env) - f_r(d.a_env.at[:, i].set(0.0)) for i in range(n)], 1)
    np.testing.assert_allclose(phi, want, rtol=1e-4, atol=1e-5)
    assert np.abs(want).max() > 1e-3
    boot = train.make_trainer(dataclasses.replace(cfg, credit_bootstrap="value"))
    with_boot = np.asarray(jax.jit(boot.phases["credit"])(ts, key, d)[0], np.float64)
    assert np.abs(with_boot - phi).max() > 1e-3  # the bootstrap term is not zero here
    for bad in (
        dict(credit_bootstrap="zero"),
        dict(credit="q"),
        dict(credit_termination="model"),
        dict(credit_horizon=2),
    ):
        with pytest.raises(ConfigError, match="--credit-bootstrap"):
            dataclasses.replace(cfg, **bad).validate()


def test_adv_norm_scope_team_divides_every_agents_credit_by_one_std():
    """--adv-norm-scope team: the credit phase returns the raw semivalues (those of
    --no-adv-norm on the same data and key), each agent's centred, divided by one std for
    the team; the default scope gives each agent unit std. Misuse is refused."""
    cfg = dataclasses.replace(TINY, credit="model", semivalue="loo")
    tr = {
        s: train.make_trainer(dataclasses.replace(cfg, adv_norm_scope=s)) for s in ("agent", "team")
    }
    raw_tr = train.make_trainer(dataclasses.replace(cfg, adv_norm=False))
    ts = jax.jit(raw_tr.init)(jax.random.PRNGKey(3))
    ts, d = jax.jit(raw_tr.phases["prepare"])(ts, _random_batch(raw_tr, ts, 7, live=True))
    key = jax.random.PRNGKey(5)
    raw = np.asarray(jax.jit(raw_tr.phases["credit"])(ts, key, d)[0], np.float64)
    team = np.asarray(jax.jit(tr["team"].phases["credit"])(ts, key, d)[0])
    agent = np.asarray(jax.jit(tr["agent"].phases["credit"])(ts, key, d)[0])
    centred = raw - raw.mean(0)
    assert centred.std(0).max() > 1.5 * centred.std(0).min()  # agents' credits differ in scale
    np.testing.assert_allclose(team, centred / np.sqrt(centred.var(0).mean()), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(agent, centred / centred.std(0), rtol=1e-4, atol=1e-5)
    for bad in (dict(adv_norm_scope="seed"), dict(adv_norm_scope="team", adv_norm=False)):
        with pytest.raises(ConfigError, match="--adv-norm-scope"):
            dataclasses.replace(cfg, **bad).validate()


def test_credit_termination_model_cuts_each_coalitions_bootstrap_by_its_predicted_state():
    """--credit-termination model applies Ant's health rule to s + f_s(s, ã) of every
    coalition. With the torso height far out of range in a batch (and not changing, so the
    fitted-delta normaliser keeps the model's predicted height there), every coalition's
    bootstrap is cut: the credit equals the observed mode's with every step terminated. With
    it at a healthy 0.55 it equals the observed mode's with no step terminated. Misuse is
    refused."""
    cfg = dataclasses.replace(TINY, credit="model", adv_norm=False)
    observed = train.make_trainer(cfg)
    model = train.make_trainer(dataclasses.replace(cfg, credit_termination="model"))
    ts = jax.jit(observed.init)(jax.random.PRNGKey(3))
    batch = _random_batch(observed, ts, 6, live=True)
    gz = observed.env.layout.state_index.tolist().index(observed.env.layout.z_qpos)
    prepare = jax.jit(observed.phases["prepare"])
    credit_obs, credit_model = jax.jit(observed.phases["credit"]), jax.jit(model.phases["credit"])
    key = jax.random.PRNGKey(5)
    for height in (5.0, 0.55):
        b = batch._replace(
            state=batch.state.at[..., gz].set(height),
            next_state=batch.next_state.at[..., gz].set(height),
        )
        ts_h, d = prepare(ts, b)
        got = np.asarray(credit_model(ts_h, key, d)[0])
        live = np.asarray(credit_obs(ts_h, key, d)[0])
        cut = d._replace(not_terminal=np.zeros_like(d.not_terminal))
        cut = np.asarray(credit_obs(ts_h, key, cut)[0])
        assert not np.allclose(live, cut, atol=1e-3)  # the bootstrap matters to the credit
        np.testing.assert_allclose(got, cut if height > 1 else live, rtol=1e-5, atol=1e-5)

    for bad in (dict(credit_termination="predicted"), dict(credit="q", credit_termination="model"),
                dict(credit_termination="model", credit_horizon=2)):  # fmt: skip
        with pytest.raises(ConfigError, match="--credit-termination"):
            dataclasses.replace(cfg, **bad).validate()
