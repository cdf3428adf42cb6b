"""Tests of the views of a run: learning curves (mbca_jax.views.plot), rollout videos
(mbca_jax.views.render), per-agent credit (mbca_jax.views.credit_view) and its fidelity to the simulator
(mbca_jax.views.credit_fidelity).

One tiny CPU training run (Ant, MB-Shapley, 2 seeds, tests/test_train.py's TINY shapes so the
persistent compilation cache of conftest.py serves its chunk) is shared by every test.
"""

import ctypes.util
import dataclasses
import json
import os
import shutil
import subprocess
import sys

import imageio.v2 as imageio
import imageio.v3 as iio
import jax
import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image
from test_train import TINY

from mbca_jax import train
from mbca_jax.envs.build import from_config
from mbca_jax.views import credit_fidelity, credit_view, evaluate, plot, render
from mbca_jax.views import loading as runs

# tests/test_train.py's TINY configuration with credit=model, 2 chunks.
CFG = dataclasses.replace(TINY, credit="model", total_steps=2 * 2 * 4 * 8)
STEPS, WIDTH, HEIGHT = 8, 96, 64


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("views") / "run")
    assert train.run(CFG, out, quiet=True)["status"] == "completed"
    return out


def _cli(module, *args, env=None):
    """`python -m module args` with this process's compilation cache; (rc, stdout, stderr)."""
    cache = {
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir or "",
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
    }
    env = {**os.environ, **cache, **(env or {})}
    env = {k: v for k, v in env.items() if v is not None}
    return subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _wait(proc, timeout=180):
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _error_lines(err: str) -> list[str]:
    """stderr without MuJoCo's and mjx's import chatter."""
    skip = ("warp", "settotalmass")
    return [ln for ln in err.strip().splitlines() if ln.strip() and not any(s in ln for s in skip)]


# ------------------------------------------------------------------ labels


def test_run_labels():
    assert runs.run_label(CFG.to_json()) == "MB-Shapley (m1)"
    assert runs.run_label({"credit": "model", "semivalue": "banzhaf", "samples": 0}) == (
        "MB-Banzhaf (exact)"
    )
    assert runs.run_label({"credit": "q", "semivalue": "shapley", "samples": 1}) == "Q-Shapley"
    assert runs.run_label({"credit": "shared", "semivalue": "shapley"}) == "MAPPO"


# ------------------------------------------------------------------ plot


def test_plot_overlays_two_runs(run_dir, tmp_path, capsys):
    out = str(tmp_path / "curves.png")
    assert plot.main([run_dir, run_dir, "--out", out, "--labels", "a,b", "--smooth", "2"]) == 0
    assert capsys.readouterr().out.strip() == out
    with Image.open(out) as img:
        assert img.format == "PNG"
        assert img.size == (plot.FIGSIZE[0] * plot.DPI, plot.FIGSIZE[1] * plot.DPI)
        assert np.asarray(img.convert("L")).std() > 10  # not blank
    # From Python, default labels.
    assert plot.plot_runs([run_dir], str(tmp_path / "one.png")) == str(tmp_path / "one.png")
    with pytest.raises(runs.ViewError, match="--labels"):
        plot.plot_runs([run_dir, run_dir], str(tmp_path / "x.png"), labels=["only one"])


def test_plot_marks_the_points_of_a_short_run(run_dir):
    """A run of one or a few log points (a line alone would draw nothing) gets a marker at
    each point; a long curve gets none."""
    recs = runs.read_metrics(run_dir)  # 2 chunks
    long = [{**recs[-1], "env_steps": 100 * i} for i in range(1, plot.MARKERS_UP_TO + 2)]
    for records, marker in ((recs[:1], "o"), (recs, "o"), (long, "None")):
        fig = plot.draw_runs([records], ["run"])
        returns = fig.axes[0].lines[0]
        assert returns.get_marker() == marker and len(returns.get_xdata()) == len(records)
        plt.close(fig)


def test_plot_bad_input_exits_2_with_one_line(run_dir, tmp_path):
    missing = str(tmp_path / "no-run-here")
    not_dir = tmp_path / "a-file"
    not_dir.write_text("")
    cases = [
        ((missing, "--out", str(tmp_path / "p.png")), missing),
        ((run_dir, "--out", str(not_dir / "p.png")), "--out"),  # folder is a file
        ((run_dir, "--out", str(tmp_path / "p.txt")), "--out"),
        ((run_dir,), "--out"),
    ]
    procs = [(needle, _cli("mbca_jax.views.plot", *args)) for args, needle in cases]  # in parallel
    for needle, proc in procs:
        rc, _, err = _wait(proc, 60)
        lines = _error_lines(err)
        assert rc == 2, err
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err
    assert not (tmp_path / "p.png").exists()


# ------------------------------------------------------------------ render


def _frames_mp4(path):
    with imageio.get_reader(path, format="FFMPEG") as r:
        return np.stack(list(r.iter_data()))


@pytest.mark.filterwarnings("ignore:os.fork")  # imageio-ffmpeg starts ffmpeg to read the MP4
def test_render_writes_mp4_and_gif(run_dir, tmp_path):
    for ext, read in ((".gif", lambda p: iio.imread(p, index=None)), (".mp4", _frames_mp4)):
        out = str(tmp_path / f"rollout{ext}")
        res = render.render_run(run_dir, out, steps=STEPS, width=WIDTH, height=HEIGHT)
        assert res["frames"] == STEPS and np.isfinite(res["return"])
        frames = read(out)
        assert frames.shape[:3] == (STEPS, HEIGHT, WIDTH), frames.shape
        assert frames[..., :3].std() > 10  # a scene, not a blank image
        assert not np.array_equal(frames[0], frames[-1])  # captions (and the robot) change


def _has_osmesa() -> bool:
    return ctypes.util.find_library("OSMesa") is not None


@pytest.mark.skipif(
    not _has_osmesa(),
    reason="OSMesa (CPU offscreen rendering) is not installed: `apt-get install libosmesa6` "
    "to test render's fallback from EGL to it",
)
def test_render_cli_falls_back_from_egl_to_osmesa(run_dir, tmp_path):
    """With MUJOCO_GL unset and EGL broken (an EGL device that does not exist), the renderer
    is made with OSMesa in the same process; with MUJOCO_GL=egl set by the user it is not,
    and the command exits 2 naming what to install."""
    out = str(tmp_path / "fallback.gif")
    broken_egl = {"MUJOCO_EGL_DEVICE_ID": "999"}
    fallback = _cli(
        "mbca_jax.views.render",
        run_dir,
        "--out",
        out,
        "--steps",
        str(STEPS),
        "--width",
        "32",
        "--height",
        "32",
        env={**broken_egl, "MUJOCO_GL": None},
    )
    honoured = _cli(
        "mbca_jax.views.render",
        run_dir,
        "--out",
        str(tmp_path / "no.gif"),
        env={**broken_egl, "MUJOCO_GL": "egl"},
    )
    rc, stdout, err = _wait(honoured)
    lines = _error_lines(err)
    assert rc == 2, err
    assert len(lines) == 1 and "libosmesa6" in lines[0] and "MUJOCO_GL" in lines[0], err
    assert not (tmp_path / "no.gif").exists()
    rc, stdout, err = _wait(fallback)
    assert rc == 0, err
    assert "MUJOCO_GL=osmesa" in stdout and f"{STEPS} frames" in stdout, stdout
    assert iio.imread(out, index=None).shape[0] == STEPS


def test_render_bad_input(run_dir, tmp_path):
    with pytest.raises(runs.ViewError, match="no such directory"):
        render.render_run(str(tmp_path / "nothing"), str(tmp_path / "r.gif"))
    with pytest.raises(runs.ViewError, match="--out"):
        render.render_run(run_dir, str(tmp_path / "r.avi"))
    with pytest.raises(runs.ViewError, match="--seed-index"):
        render.render_run(run_dir, str(tmp_path / "r.gif"), seed_index=CFG.num_seeds)
    with pytest.raises(runs.ViewError, match="cameras"):
        render.render_run(run_dir, str(tmp_path / "r.gif"), camera="nope")


# ------------------------------------------------------------------ evaluate


def test_evaluate_deterministic_actors(run_dir, capsys):
    """`python -m mbca_jax.views.evaluate OUT`: the actors alone, deterministic means; one result per
    seed, the same twice for the same --seed, written to OUT/evaluation.json."""
    import json

    args = [run_dir, "--num-envs", "2", "--steps", str(STEPS)]
    assert evaluate.main(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with open(os.path.join(run_dir, "evaluation.json")) as f:
        assert json.load(f) == first
    assert len(first["episode_return_per_seed"]) == CFG.num_seeds
    assert np.isfinite(first["episode_return_per_seed"]).all()
    assert 0.0 < first["mean_abs_action"] <= 1.0  # tanh means, padded action slots excluded
    assert first["steps"] == STEPS and first["num_envs"] == 2
    assert evaluate.main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == first
    # the two seeds' actors differ, so their returns do
    assert first["episode_return_per_seed"][0] != first["episode_return_per_seed"][1]


def test_evaluate_bad_input_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main([str(tmp_path)])
    assert e.value.code == 2
    assert "no actors.msgpack" in capsys.readouterr().err
    (tmp_path / "actors.msgpack").write_bytes(b"not msgpack")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        evaluate.main([str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load the run" in err[0]


# ------------------------------------------------------------------ credit view


def test_credit_view_png_and_npz(run_dir, tmp_path):
    out = str(tmp_path / "credit.png")
    res = credit_view.credit_view(run_dir, out, steps=STEPS)
    assert res["method"] == "MB-Shapley (m1)"
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size[0] > 200 and img.size[1] > 200
    z = np.load(os.path.splitext(out)[0] + ".npz")
    env = from_config(CFG)
    n, a = env.n_agents, env.act_dim
    assert z["credit"].shape == (STEPS, n)
    assert z["actions"].shape == (STEPS, n, a)
    assert np.all(np.isfinite(z["credit"])) and np.all(np.isfinite(z["actions"]))
    assert list(z["agents"]) == ["+".join(j) for j in env.agent_joints]
    assert str(z["method"]) == "MB-Shapley (m1)"
    # Model credit is per agent: the agents' semivalues differ (MAPPO's would all coincide).
    assert not np.allclose(z["credit"], z["credit"][:, :1])
    # The same arrays from Python (deterministic given the seed).
    view = credit_view.compute_credit(run_dir, STEPS)
    np.testing.assert_allclose(view.credit, z["credit"], rtol=1e-6, atol=1e-8)


def test_credit_view_matches_the_trainers_semivalue_call(run_dir):
    """The view's credit equals credit.semivalue_credit called as make_trainer does (the
    model coalition values of the restored state, the run's p and samples)."""
    from mbca_jax.credit import games as credit_lib
    from mbca_jax.credit.semivalues import semivalue_p
    from mbca_jax.learn import networks as nets
    from mbca_jax.learn import normalization as norm

    trainer = train.make_trainer(CFG)
    ts = runs.seed_slice(runs.restore_train_state(run_dir, trainer), 0)
    key_roll, key_credit = jax.random.split(jax.random.PRNGKey(0))
    roll = runs.rollout(CFG, trainer.env, ts.actor, ts.obs_stats, STEPS, key_roll)
    std = lambda st: jax.numpy.sqrt(st.var) + 1e-6
    stats = lambda target: nets.ModelStats(
        state=nets.Normalizer(ts.state_stats.mean, std(ts.state_stats)),
        target=nets.Normalizer(target.mean, std(target)),
    )
    f_r = lambda s, a: nets.reward_apply(ts.model["reward"], s, a, stats(ts.reward_stats))
    f_s = lambda s, a: nets.dynamics_apply(ts.model["dynamics"], s, a, stats(ts.delta_stats))
    v = lambda s: nets.critic_apply(ts.critic, norm.normalize(ts.state_stats, s))
    values = lambda s, a, nt, m: credit_lib.model_coalition_values(
        f_r, f_s, v, s, a, m, CFG.gamma, nt
    )
    a_env = np.clip(roll.action, -1, 1) * np.asarray(trainer.env.action_mask, np.float32)
    p = semivalue_p(CFG.semivalue, trainer.env.n_agents)
    not_terminal = 1.0 - roll.terminated.astype(np.float32)
    want = jax.jit(
        lambda k, s, a, nt: credit_lib.semivalue_credit(values, k, s, a, nt, p, CFG.num_samples)
    )(key_credit, roll.state, a_env, not_terminal)
    got = credit_view.compute_credit(run_dir, STEPS).credit
    np.testing.assert_allclose(got, np.asarray(want), rtol=1e-4, atol=1e-6)


def test_credit_view_bad_input_exits_2(tmp_path):
    missing = str(tmp_path / "none")
    rc, _, err = _wait(
        _cli("mbca_jax.views.credit_view", missing, "--out", str(tmp_path / "c.png"))
    )
    lines = _error_lines(err)
    assert rc == 2 and len(lines) == 1 and missing in lines[0], err


@pytest.mark.parametrize(
    "module",
    [
        "mbca_jax.views.plot",
        "mbca_jax.views.render",
        "mbca_jax.views.credit_view",
        "mbca_jax.views.evaluate",
        "mbca_jax.views.credit_fidelity",
    ],
)
def test_help(module):
    rc, out, err = _wait(_cli(module, "--help"), 60)
    assert rc == 0, err
    flag = (
        "--num-envs" if module == "mbca_jax.views.evaluate" else "--out"
    )  # evaluate writes in RUN_DIR
    assert flag in out and "RUN_DIR" in out and "python -m " + module in out


# ------------------------------------------------------------------ credit fidelity


def test_agreement_of_credits():
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(50, 3))
    same = credit_fidelity.agreement(truth, truth)
    np.testing.assert_allclose(same["corr"], 1.0)
    np.testing.assert_allclose(same["r2"], 1.0)
    np.testing.assert_allclose(same["sign_agreement"], 1.0)
    flipped = credit_fidelity.agreement(-truth, truth)
    np.testing.assert_allclose(flipped["corr"], -1.0)
    np.testing.assert_allclose(
        flipped["r2"], 1.0 - 4.0 * (truth**2).sum(0) / ((truth - truth.mean(0)) ** 2).sum(0)
    )
    half = credit_fidelity.agreement(0.5 * truth, truth)  # right direction, half the size
    np.testing.assert_allclose(half["corr"], 1.0)
    assert np.all(np.asarray(half["r2"]) < 1.0)
    np.testing.assert_allclose(half["std_model"], 0.5 * np.asarray(half["std_simulator"]))
    with pytest.raises(ValueError, match="both be"):
        credit_fidelity.agreement(truth, truth[:, :2])


def test_on_recording_drops_an_env_from_its_first_step_off_the_recording():
    recorded = np.zeros((4, 3), np.float32)  # (T, E)
    replayed = recorded.copy()
    replayed[1, 0] = 5e-3  # env 0 leaves the recording at t = 1 ...
    replayed[2, 0] = 0.0  # ... and stays dropped though its reward matches again
    replayed[3, 2] = -2e-3  # env 2 at the last step only
    replayed[:, 1] = 9e-4  # env 1 within the tolerance throughout
    kept = np.asarray(credit_fidelity.on_recording(replayed, recorded))
    expected = np.array([[1, 1, 1], [0, 1, 1], [0, 1, 1], [0, 1, 0]], bool)
    np.testing.assert_array_equal(kept, expected)
    assert np.asarray(credit_fidelity.on_recording(replayed, recorded, tol=1e-2)).all()


def test_end_fractions_count_the_kept_states_only():
    ended = np.array([1, 1, 0, 0, 0], bool)
    kept = np.array([1, 0, 1, 1, 0], bool)  # one of the three kept states ended
    assert float(credit_fidelity.kept_mean(ended, kept)) == pytest.approx(1 / 3)
    assert float(credit_fidelity.kept_mean(ended, np.zeros(5, bool))) == 0.0


def test_credit_fidelity_steps_the_simulator_for_every_coalition(run_dir):
    """The simulator's full coalition reproduces the collected rewards; every agent gets
    finite agreement numbers for the full value and the reward part."""
    res = credit_fidelity.credit_fidelity(run_dir)
    assert res["env"] == "ant" and len(res["agents"]) == 8
    assert res["states"] == CFG.num_envs * CFG.rollout_length  # on a CPU every state is kept
    assert res["kept_fraction"] == 1.0
    assert res["recorded_reward_max_error"] < 1e-4
    for part in ("full", "reward_only"):
        for k, v in res[part].items():
            assert len(v) == 8, k
        assert np.all(np.isfinite(res[part]["sign_agreement"]))
        assert np.all(np.asarray(res[part]["std_simulator"]) > 0)
    assert 0.0 <= res["coalition_split_end_fraction"] <= 1.0
    assert 0.0 <= res["ended_fraction"] <= 1.0
    assert "agent" in credit_fidelity.table(res) and "disagree" in credit_fidelity.table(res)


def test_credit_fidelity_needs_a_model_or_q_run(run_dir, tmp_path):
    cfg = dict(runs.read_config(run_dir), credit="shared")
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(runs.ViewError, match="needs a --credit model or q run"):
        credit_fidelity.credit_fidelity(str(tmp_path))
    cfg = dict(runs.read_config(run_dir), credit_horizon=2)
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(runs.ViewError, match="horizon 1"):
        credit_fidelity.credit_fidelity(str(tmp_path))
    for control in ("ctrl-cost", "oracle"):  # fit no model: nothing learned to compare
        cfg = dict(runs.read_config(run_dir), credit_share_beta=1.0, credit_control=control)
        (tmp_path / "config.json").write_text(json.dumps(cfg))
        with pytest.raises(runs.ViewError, match=f"--credit-control {control} learns no v"):
            credit_fidelity.credit_fidelity(str(tmp_path))


def test_credit_fidelity_of_a_lambda_or_noise_share_out_run_is_its_one_step_semivalue(
    run_dir, tmp_path
):
    """A --credit-lambda run is measured on its one-step semivalue, a share-out run of the
    noise control on its model's semivalue before the permutation: the same run's state
    labelled λ = 0.9 (shared trace), or β 1 with `--credit-control noise`, gives the same
    numbers as the plain run, from the same measurement (built once: both are measured on the
    plain run's config)."""
    relabelled = {
        "lam": {"credit_lambda": 0.9, "credit_trace": "shared"},
        "noise": {"credit_share_beta": 1.0, "credit_control": "noise"},
    }
    base = credit_fidelity.credit_fidelity(run_dir)
    built = credit_fidelity._measurement.cache_info().misses
    for name, fields in relabelled.items():
        copy = str(tmp_path / name)
        shutil.copytree(run_dir, copy)
        with open(os.path.join(copy, "config.json"), "w") as f:
            json.dump(dict(runs.read_config(run_dir), **fields), f)
        res = credit_fidelity.credit_fidelity(copy)
        if name == "lam":
            assert res["credit_lambda"] == 0.9 and base["credit_lambda"] == 0.0
            assert "one-step part" in credit_fidelity.table(res)
        for part in ("full", "reward_only"):
            for k in base[part]:
                np.testing.assert_allclose(res[part][k], base[part][k], rtol=1e-5, atol=1e-6)
    assert credit_fidelity._measurement.cache_info().misses == built


def test_credit_fidelity_of_a_q_run(tmp_path):
    """Q-Shapley's credit, v(C) = Q(s, ã), against the simulator's: the full value only."""
    out = str(tmp_path / "q")
    cfg = dataclasses.replace(CFG, credit="q")  # test_train's TINY q chunk, from the cache
    assert train.run(cfg, out, quiet=True)["status"] == "completed"
    res = credit_fidelity.credit_fidelity(out)
    assert res["method"] == "Q-Shapley" and res["reward_only"] is None
    assert res["recorded_reward_max_error"] < 1e-4
    assert np.all(np.isfinite(res["full"]["sign_agreement"]))
    assert np.all(np.asarray(res["full"]["std_simulator"]) > 0)
    assert "| - |" in credit_fidelity.table(res)
