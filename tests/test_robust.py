"""Robust runs: bad input, non-finite numbers, interrupts with real processes,
kill -9 while a checkpoint is written, reproducibility and flat host memory.

Every run here trains `RUN_CFG` of test_train.py (or a copy differing only in run length or a
learning rate), so the compiled chunk mostly comes from the persistent compilation cache.
"""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from test_train import RUN_CFG, TIMING_FIELDS, _cli, _records, _wait, check_bad_values

from mbca_jax import train
from mbca_jax.run.checkpoint import Checkpointer


def _flags(cfg) -> list[str]:
    """CLI flags that rebuild `cfg` exactly (so a subprocess compiles the same program)."""
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if v is None or f.name == "out":
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + flag[2:])
        elif isinstance(v, tuple):
            out += [flag, ",".join(map(str, v))]
        else:
            out += [flag, str(v)]
    return out


def _strip(records):
    return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in records]


@pytest.fixture(scope="module")
def one_chunk_run(tmp_path_factory):
    """A finished 1-chunk run of RUN_CFG (its checkpoint 0 is the 'last good' state)."""
    out = str(tmp_path_factory.mktemp("robust") / "one")
    cfg = dataclasses.replace(RUN_CFG, total_steps=RUN_CFG.total_steps // 2)
    assert train.run(cfg, out, quiet=True)["status"] == "completed"
    return out


# ------------------------------------------------------------------ bad input


BAD = [
    (("--num-seeds", "0"), "--num-seeds"),
    (("--total-steps", "-5"), "--total-steps"),
    (("--num-samples", "-1"), "--num-samples"),
    (("--rollout-length", "0"), "--rollout-length"),
    (("--semivalue", "0.5,0.6,0,0,0,0"), "--semivalue"),  # p sums to 1.1
    (("--semivalue", "0.5,0.5"), "--semivalue"),  # 2 weights for 6 agents
    (("--env", "unicycle"), "--env"),
    (("--partition", "9x9"), "--partition"),
]


def test_bad_sizes_and_p_vectors_exit_2_with_one_line(tmp_path, monkeypatch, capsys):
    check_bad_values(BAD, tmp_path, monkeypatch, capsys)


def test_unwritable_out_exits_2(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    under, onto = (
        _cli("--out", str(out), "--num-envs", "4", "--quiet") for out in (blocker / "run", blocker)
    )
    rc, _, err = _wait(under)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "--out" in lines[0] and "not writable" in lines[0], err
    rc, _, err = _wait(onto)  # --out names the file itself
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and f"--out {blocker} is a file" in lines[0], err
    assert blocker.read_text() == "not a directory"


def test_resume_of_a_run_whose_config_does_not_fit_its_checkpoints(one_chunk_run, tmp_path):
    """config.json edited to other network sizes: one line naming --resume, nothing written."""
    out = str(tmp_path / "edited")
    shutil.copytree(one_chunk_run, out)
    path = os.path.join(out, "config.json")
    cfg = json.load(open(path))
    cfg["critic_hidden"] = [16]
    json.dump(cfg, open(path, "w"))
    before = {
        name: open(os.path.join(out, name), "rb").read()
        for name in os.listdir(out)
        if os.path.isfile(os.path.join(out, name))
    }
    rc, _, err = _wait(_cli("--resume", out))
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert "--resume" in lines[0] and "does not fit" in lines[0] and "Traceback" not in err, err
    for name, data in before.items():
        assert open(os.path.join(out, name), "rb").read() == data, name


# ------------------------------------------------------------------ non-finite numbers


def test_absurd_learning_rate_stops_naming_the_phase(one_chunk_run, tmp_path):
    """A real divergence: the run resumed with critic_lr=1e38 overflows the critic in its next
    chunk. The CLI names the phase, exits 1, logs no bad chunk and keeps checkpoint 0."""
    out = str(tmp_path / "diverge")
    shutil.copytree(one_chunk_run, out)
    path = os.path.join(out, "config.json")
    cfg = json.load(open(path))
    cfg["critic_lr"], cfg["total_steps"] = 1e38, RUN_CFG.total_steps
    json.dump(cfg, open(path, "w"))
    rc, stdout, err = _wait(_cli("--resume", out), 300)
    assert rc == 1, (stdout, err)
    assert "non-finite values in phase 'critic' at chunk 1" in stdout + err, stdout + err
    assert len(_records(out)) == 1
    ckpt = Checkpointer(os.path.join(out, "checkpoints"))
    assert ckpt.latest() == 0
    ckpt.close()


# ------------------------------------------------------------------ interrupts


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_finishes_the_chunk_checkpoints_and_resumes(sig, tmp_path):
    out = str(tmp_path / "sig")
    long = dataclasses.replace(RUN_CFG, total_steps=RUN_CFG.total_steps * 500)  # 1000 chunks
    proc = _cli(*_flags(long), "--out", out)
    t0 = time.time()
    while not os.path.exists(os.path.join(out, "metrics.jsonl")) or not _records(out):
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < 240, "no chunk finished in 240 s"
        time.sleep(0.2)
    proc.send_signal(sig)
    rc, stdout, err = _wait(proc)
    assert rc == 0, (stdout, err)
    assert f"interrupted by signal {int(sig)}" in stdout, stdout
    agents = "ant 8 agents (hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4)"
    assert agents in stdout, stdout  # joints by name
    recs = _records(out)
    assert 1 <= len(recs) < 1000
    last_chunk = len(recs) - 1
    ckpt = Checkpointer(os.path.join(out, "checkpoints"))
    assert ckpt.latest() == last_chunk
    ckpt.close()
    # It resumes from there: two more chunks, and the old records stay as they were.
    target = (last_chunk + 3) * long.iterations_per_chunk * long.steps_per_iteration
    rc, stdout, err = _wait(_cli("--resume", out, "--total-steps", str(target), "--quiet"), 300)
    assert rc == 0, err
    assert [r["iteration"] for r in _records(out)] == [2 * (i + 1) for i in range(last_chunk + 3)]
    assert _strip(_records(out)[: len(recs)]) == _strip(recs)


_SAVER = textwrap.dedent(
    """
    import sys, numpy as np
    from mbca_jax.run.checkpoint import Checkpointer
    ckpt = Checkpointer(sys.argv[1], keep=2)
    step = (ckpt.latest() or 0) + 1
    while True:  # ~64 MB per checkpoint, every leaf filled with its step number
        ckpt.save(step, {"a": np.full((4, 1 << 22), step, np.float32), "b": np.arange(5) + step})
        print(step, flush=True)
        step += 1
    """
)


def test_kill_9_while_writing_a_checkpoint_leaves_the_previous_loadable(tmp_path):
    d = str(tmp_path / "ckpts")
    like = {"a": np.zeros((4, 1 << 22), np.float32), "b": np.arange(5)}
    mid_write = 0
    for _ in range(10):  # until 3 kills landed inside a save
        proc = subprocess.Popen(
            [sys.executable, "-c", _SAVER, d],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "JAX_PLATFORMS": "cpu"},
        )
        written = int(proc.stdout.readline())  # checkpoint `written` is complete
        tmp = f"{written + 1}.orbax-checkpoint-tmp"
        t0 = time.time()
        while not any(name.startswith(tmp) for name in os.listdir(d)):  # the next one begins
            assert time.time() - t0 < 60 and proc.poll() is None
            time.sleep(0.002)
        proc.kill()  # kill -9 while checkpoint written + 1 is being written
        proc.wait()
        names = os.listdir(d)
        inside = any(n.startswith(tmp) for n in names) and str(written + 1) not in names
        mid_write += inside
        ckpt = Checkpointer(d, keep=2)
        step = ckpt.latest()
        assert step == (written if inside else written + 1), (step, written, names)
        state = ckpt.restore(step, like)
        assert np.all(state["a"] == step) and np.all(state["b"] == np.arange(5) + step)
        ckpt.close()
        if mid_write == 3:
            break
    assert mid_write == 3, f"only {mid_write} of 10 kills landed inside a save"


# ------------------------------------------------------------------ reproducibility, memory


def test_same_seed_and_config_give_identical_metrics(one_chunk_run, tmp_path):
    cfg = dataclasses.replace(RUN_CFG, total_steps=RUN_CFG.total_steps // 2)
    out = str(tmp_path / "again")
    assert train.run(cfg, out, quiet=True)["status"] == "completed"
    assert _strip(_records(out)) == _strip(_records(one_chunk_run))
    with open(os.path.join(out, "actors.msgpack"), "rb") as f1:
        with open(os.path.join(one_chunk_run, "actors.msgpack"), "rb") as f2:
            assert f1.read() == f2.read()


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def test_host_memory_stays_flat_over_many_chunks(tmp_path):
    chunks = 60
    cfg = dataclasses.replace(
        RUN_CFG, total_steps=RUN_CFG.total_steps // 2 * chunks, checkpoint_every=10
    )
    rss = []
    result = train.run(cfg, str(tmp_path / "long"), log=lambda s: rss.append(_rss_mb()))
    assert result["status"] == "completed"
    per_chunk = rss[-chunks:]  # one log line per chunk after the start-up lines
    growth = np.median(per_chunk[-10:]) - np.median(per_chunk[10:20])
    assert growth < 15.0, f"host RSS grew {growth:.1f} MB over {chunks - 20} chunks: {per_chunk}"


def test_a_users_own_p_vector_is_the_semivalue_it_names():
    from mbca_jax.cli import parse_args
    from mbca_jax.credit import semivalues
    from mbca_jax.credit.semivalues import semivalue_p

    cfg, _ = parse_args(["--semivalue", "0,0,0,0,0,1"])
    np.testing.assert_array_equal(semivalue_p(cfg.semivalue, 6), semivalues.weights("loo", 6))
    cfg, _ = parse_args(["--semivalue", ".5, 0, 0, 0, 0, 5e-1"])
    np.testing.assert_allclose(semivalue_p(cfg.semivalue, 6), [0.5, 0, 0, 0, 0, 0.5])
    assert "-p.5_0_0_0_0_5e-1-" in train.default_out(cfg)
