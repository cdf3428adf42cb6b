"""experiments/plot_figures.py: the figure PNGs and the summary.json records it writes,
from a hand-made run_figure.py result whose final returns and AUC are known."""

import importlib.util
import json
import os
import re
import sys
import warnings

import numpy as np
import pytest
from PIL import Image

from mbca_jax import kernels
from mbca_jax.run import hardware

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location(
    "plot_figures", os.path.join(_ROOT, "experiments", "plot_figures.py")
)
plot_figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(plot_figures)

FIELDS = {
    "figure",
    "env",
    "partition",
    "method",
    "credit",
    "semivalue",
    "samples",
    "seeds",
    "env_steps",
    "final_return_mean",
    "final_return_std",
    "auc_mean",
    "mean_abs_action",
    "card",
}


def _run(label, credit, per_seed, reward_per_seed=False):
    """A run_figure.py run record: one log point per row of per_seed (None = no episode);
    reward_per_seed: also the per-seed reward and the forward reward of newer runs' records
    (a band in the plot, and a fourth panel)."""
    metrics = [
        {
            "env_steps": 1000 * (i + 1),
            "episode_return_per_seed": row,
            "mean_abs_action": 0.5,
            "mean_reward": 0.1 * i,
            "steps_per_sec": 100.0,
            **(
                {"mean_reward_per_seed": [0.05 * i, 0.15 * i], "mean_forward_reward": 0.2 * i}
                if reward_per_seed
                else {}
            ),
        }
        for i, row in enumerate(per_seed)
    ]
    config = {"credit": credit, "semivalue": "shapley", "samples": 1, "seeds": 2, "partition": None}
    return {"label": label, "config": config, "metrics": metrics}


def test_summary_records_and_figure(tmp_path, monkeypatch, capsys):
    result = {
        "figure": "overall",
        "env": "ant",
        "card": "test card",
        "runs": [
            # seed 1 finishes no episode at the first two points: carried forward from NaN,
            # then its first value; final = the last point (10 % of 3 points, at least one)
            _run("MB-Shapley", "model", [[1.0, None], [3.0, None], [5.0, 7.0]], True),
            _run("MAPPO", "shared", [[2.0, 4.0], [2.0, 4.0], [2.0, 4.0]]),
            # a run merged in from another card names its own (newer run_figure.py records)
            {**_run("MB-Loo", "model", [[1.0, 1.0]]), "card": "other card"},
        ],
    }
    path = tmp_path / "overall_ant.json"
    path.write_text(json.dumps(result))
    summary = tmp_path / "summary.json"
    summary.write_text(
        json.dumps([{"figure": "old", "env": "ant", "method": "x", "card": "c", "env_steps": 1}])
    )
    monkeypatch.setattr(sys, "argv", ["plot_figures", str(path), "--summary", str(summary)])
    plot_figures.main()

    rows = json.loads(summary.read_text())
    assert rows[0]["figure"] == "old"  # earlier records of other runs are kept
    new = {r["method"]: r for r in rows[1:]}
    assert set(new) == {"MB-Shapley", "MAPPO", "MB-Loo"}
    assert new.pop("MB-Loo")["card"] == "other card"
    for r in new.values():
        assert FIELDS <= set(r), FIELDS - set(r)
        assert r["card"] == "test card" and r["env_steps"] == 3000 and r["partition"] == "8x1"
    mb, mappo = new["MB-Shapley"], new["MAPPO"]
    assert mb["final_return_mean"] == pytest.approx(6.0)  # seeds 5 and 7
    assert mb["final_return_std"] == pytest.approx(1.0)
    # AUC: mean over points per seed (seed 0: 3; seed 1: only its one value, 7), then seeds
    assert mb["auc_mean"] == pytest.approx(np.mean([3.0, 7.0]))
    assert mappo["final_return_mean"] == pytest.approx(3.0) and mappo["semivalue"] is None
    assert mb["mean_forward_reward"] == pytest.approx(0.4)  # the last point's, as final
    assert mappo["mean_forward_reward"] is None  # an older run that did not log it
    assert "| MB-Shapley | 2 | 3,000 | 6.0 ± 1.0 |" in capsys.readouterr().out

    # return, reward, |a| panels, and forward reward as one run logged it (24 x 4 inches)
    with Image.open(tmp_path / "overall_ant.png") as im:
        assert im.size[0] > 5 * im.size[1]

    before = summary.read_text()
    plot_figures.main()  # the same file again replaces its records in place, adding none
    assert summary.read_text() == before

    # a changed run replaces its record where it was; another run's record is appended
    result["runs"][1]["metrics"][-1]["episode_return_per_seed"] = [8.0, 8.0]
    result["runs"].append(_run("MB-Banzhaf", "model", [[1.0, 1.0]]))
    path.write_text(json.dumps(result))
    plot_figures.main()
    after = json.loads(summary.read_text())
    assert [r["method"] for r in after] == [r["method"] for r in rows] + ["MB-Banzhaf"]
    assert after[[r["method"] for r in after].index("MAPPO")]["final_return_mean"] == 8.0


_rf_spec = importlib.util.spec_from_file_location(
    "run_figure", os.path.join(_ROOT, "experiments", "run_figure.py")
)
run_figure = importlib.util.module_from_spec(_rf_spec)
_rf_spec.loader.exec_module(run_figure)


def test_seed_band_is_nan_without_a_warning_before_the_first_episode():
    """The return band's mean and std over seeds: NaN where no seed finished an episode (no
    numpy warning), the finished seeds' where some did."""
    vals = np.array([[np.nan, np.nan], [1.0, np.nan], [1.0, 3.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mu, sd = plot_figures.nan_mean_std(vals)
    np.testing.assert_array_equal(mu, [np.nan, 1.0, 2.0])
    np.testing.assert_array_equal(sd, [np.nan, 0.0, 1.0])


def test_plot_pools_the_base_seeds_of_one_method(tmp_path):
    """Runs that differ only by " base seed K" become one line of all their seeds (per-seed
    metrics joined, the others averaged by seeds); other methods and runs logged at other
    steps stay apart; the plot of many lines is written."""
    a0 = _run("MB mb32", "model", [[1.0, 2.0], [3.0, 4.0]], reward_per_seed=True)
    a2 = _run("MB mb32 base seed 2", "model", [[5.0, 6.0], [7.0, None]], reward_per_seed=True)
    a2["metrics"][1]["mean_abs_action"] = 0.9
    a0["config"]["seed"], a2["config"]["seed"] = 0, 2
    other = _run("MAPPO mb32 base seed 2", "shared", [[0.0, 0.0], [1.0, 1.0]])
    longer = _run("MAPPO mb32", "shared", [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    pooled = plot_figures.pool_base_seeds([a0, a2, other, longer])
    assert [r["label"] for r in pooled] == [
        "MB mb32 (4 seeds, base [0, 2])", "MAPPO mb32 base seed 2", "MAPPO mb32",
    ]  # fmt: skip
    got = pooled[0]["metrics"]
    assert [m["episode_return_per_seed"] for m in got] == [
        [1.0, 2.0, 5.0, 6.0],
        [3.0, 4.0, 7.0, None],
    ]
    assert got[1]["mean_reward_per_seed"] == [0.05, 0.15, 0.05, 0.15]
    assert got[1]["mean_abs_action"] == pytest.approx(0.7)  # (0.5 * 2 + 0.9 * 2) / 4
    runs = [_run(f"M{i}", "shared", [[1.0, 2.0], [3.0, 4.0]], True) for i in range(12)]
    result = {"figure": "overall-study", "env": "ant", "card": "cpu", "runs": runs}
    plot_figures.plot(result, str(tmp_path / "many.png"))
    assert Image.open(tmp_path / "many.png").size[1] > 440  # grown for the legend below


def test_run_figure_set_overrides_the_method_and_scales_differ():
    """--set wins over a method's own fields (a semivalue variant of MB-Shapley), says which it
    changed, and rejects unknown fields; the scale presets are the sizes the docstring states."""
    extra = run_figure.parse_sets(
        ["semivalue=0,0.2,0.2,0.2,0.2,0.2", "gae_lambda=0", "actor_hidden=[16,16]"]
    )
    assert extra == {
        "semivalue": "0,0.2,0.2,0.2,0.2,0.2",
        "gae_lambda": 0,
        "actor_hidden": [16, 16],
    }
    base = run_figure.TrainConfig(env="halfcheetah", **run_figure.SCALES["cpu"])
    cfg, overridden = run_figure.method_config(base, run_figure.METHODS["MB-Shapley"], extra)
    assert (cfg.credit, cfg.semivalue, cfg.gae_lambda) == ("model", extra["semivalue"], 0)
    assert cfg.actor_hidden == (16, 16)
    assert overridden == ["semivalue"]
    cfg, overridden = run_figure.method_config(base, run_figure.METHODS["MAPPO"], extra)
    assert cfg.credit == "shared" and overridden == []
    with pytest.raises(SystemExit, match="TrainConfig field"):
        run_figure.parse_sets(["no_such_field=1"])
    with pytest.raises(SystemExit, match="field=value"):
        run_figure.parse_sets(["gae_lambda"])
    sizes = {k: (v["num_envs"], v["rollout_length"]) for k, v in run_figure.SCALES.items()}
    assert sizes == {"gpu": (4096, 16), "proxy": (256, 16), "cpu": (16, 64)}


def test_run_figure_stops_at_the_sooner_of_the_budget_and_the_deadline():
    """--time-budget-s counts from the compile's end, --deadline-s from the process's start:
    the stop comes at the sooner one, never before the trainer's handler (1 s), never at all
    without either (a budget of 0 is none)."""
    delay = run_figure.stop_delay
    assert delay(None, None, 50.0) is None
    assert delay(0.0, None, 50.0) is None  # --time-budget-s 0: no budget
    assert delay(300.0, None, 50.0) == 300.0  # the budget alone: compile time does not count
    assert delay(None, 500.0, 120.0) == 380.0  # what is left of the deadline
    assert delay(300.0, 500.0, 120.0) == 300.0
    assert delay(300.0, 500.0, 300.0) == 200.0  # a slow compile: the deadline comes first
    assert delay(None, 500.0, 650.0) == 1.0  # already past: one chunk, then the stop
    assert delay(0.5, None, 0.0) == 1.0


def test_run_figure_checks_every_methods_config_before_any_trains():
    """A --set field one method rejects stops the command before the first method trains,
    naming that method; fields every method takes give every method's config."""
    base = run_figure.TrainConfig(env="halfcheetah", **run_figure.SCALES["cpu"])
    methods = {k: run_figure.METHODS[k] for k in ("MB-Loo", "MB-Shapley", "MAPPO")}
    with pytest.raises(SystemExit, match=r"nothing ran:\n  MAPPO: --credit-grand") as e:
        run_figure.method_configs(base, methods, {"credit_grand": "observed"})
    assert "MB-Loo" not in str(e.value) and "MB-Shapley" not in str(e.value)
    got = run_figure.method_configs(base, methods, {"gamma": 0.97})
    assert list(got) == list(methods)
    assert {label: (cfg.credit, cfg.gamma) for label, (cfg, _) in got.items()} == {
        "MB-Loo": ("model", 0.97),
        "MB-Shapley": ("model", 0.97),
        "MAPPO": ("shared", 0.97),
    }


def test_run_figure_out_joins_only_a_file_of_its_own_figure_and_robot(tmp_path, capsys):
    path = str(tmp_path / "overall_ant.json")
    assert run_figure.load_results(path, "overall", "ant") == {"runs": []}
    with open(path, "w") as f:
        json.dump({"figure": "overall", "env": "ant", "runs": [{"label": "MAPPO"}]}, f)
    assert run_figure.load_results(path, "overall", "ant")["runs"] == [{"label": "MAPPO"}]
    assert "already holds MAPPO" in capsys.readouterr().out
    for figure, env in (("overall", "halfcheetah"), ("sizes", "ant")):
        with pytest.raises(SystemExit, match="pass another --out"):
            run_figure.load_results(path, figure, env)


def test_run_figure_record_as_names_the_study_its_runs_join(tmp_path, monkeypatch, capsys):
    """--record-as: the file records that figure name (a study of figure 1's methods stays out
    of figure 1's table), a later run of the study joins it, and a run without it is told to
    pass it. The trainer is a stand-in that writes one metrics record."""

    def fake_run(cfg, out, log):
        os.makedirs(out)
        with open(os.path.join(out, "metrics.jsonl"), "w") as f:
            f.write(json.dumps({"env_steps": 1024, "episode_return": float(cfg.seed)}) + "\n")
        return {"status": "completed", "compile_s": 0.0, "config": kernels.resolve(cfg, "cpu", 1)}

    monkeypatch.setattr(run_figure, "run", fake_run)
    path = str(tmp_path / "solver_ant.json")
    base = ["run_figure", "--env", "ant", "--methods", "MAPPO", "--scale", "cpu", "--out", path]
    study = ["--record-as", "overall-solver-proxy", "--set", "solver_iterations=4"]
    for extra in (["--label-suffix", " 4/4"], ["--label-suffix", " 4/4 base 2", "--set", "seed=2"]):
        monkeypatch.setattr(sys, "argv", base + study + extra)
        run_figure.main()
    with open(path) as f:
        results = json.load(f)
    assert (results["figure"], results["env"]) == ("overall-solver-proxy", "ant")
    cards = {r["card"] for r in results["runs"]}
    assert cards == {results["card"]} == {f"cpu: {hardware.cpu_model()}"}  # JAX on the CPU here
    assert [r["label"] for r in results["runs"]] == ["MAPPO 4/4", "MAPPO 4/4 base 2"]
    assert [r["config"]["solver_iterations"] for r in results["runs"]] == [4, 4]
    assert [r["config"]["fit_kernels"] for r in results["runs"]] == ["xla", "xla"]  # as it ran
    assert [r["metrics"][0]["episode_return"] for r in results["runs"]] == [0.0, 2.0]
    monkeypatch.setattr(sys, "argv", base)
    with pytest.raises(SystemExit, match="--record-as overall-solver-proxy"):
        run_figure.main()


def _brax_record(env, physics, seed, evals, card="test card"):
    """A brax_ppo.py record: evaluations [step, return] after each epoch (the first at 0)."""
    curve = [[1000 * i, float(v)] for i, v in enumerate(evals)]
    return {
        "env": env,
        "physics": physics,
        "seed": seed,
        "card": card,
        "eval_curve": curve,
        "eval_episode_reward": curve[-1][1],
        "steps_per_sec": 10.0 * (seed + 1),
    }


def test_brax_reference_rows_and_panel(tmp_path, monkeypatch, capsys):
    """brax_ppo.py output -> one row per robot and physics (final = each seed's last
    evaluation, mean ± std), the reference drawn in the figure of the same robot."""
    records = [
        _brax_record("ant", "mbca", 1, [-50, 800, 2000]),
        _brax_record("ant", "mbca", 2, [-60, 700, 3000]),
        _brax_record("ant", "brax", 1, [-40, 900, 4000]),
        _brax_record("halfcheetah", "mbca", 1, [0, 100, 200]),
    ]
    ref = tmp_path / "brax_ppo_reference.json"
    ref.write_text(json.dumps(records))
    result = {"figure": "overall", "env": "ant", "card": "test card"}
    result["runs"] = [_run("MAPPO", "shared", [[2.0, 4.0], [2.0, 4.0]])]
    fig = tmp_path / "overall_ant.json"
    fig.write_text(json.dumps(result))
    summary = tmp_path / "summary.json"
    argv = ["plot_figures", str(ref), str(fig), "--summary", str(summary), "--reference", str(ref)]
    monkeypatch.setattr(sys, "argv", argv)
    plot_figures.main()

    rows = json.loads(summary.read_text())
    refs = {(r["env"], r["figure"]): r for r in rows if r.get("reference")}
    assert set(refs) == {
        ("ant", "overall"),
        ("ant", "overall-brax-physics"),
        ("halfcheetah", "overall"),
    }
    ant = refs["ant", "overall"]
    assert FIELDS <= set(ant), FIELDS - set(ant)
    assert ant["seeds"] == 2 and ant["seed_values"] == [1, 2] and ant["env_steps"] == 2000
    assert ant["final_return_mean"] == pytest.approx(2500.0)
    assert ant["final_return_std"] == pytest.approx(500.0)
    assert ant["auc_mean"] is None and ant["steps_per_sec"] == pytest.approx(25.0)
    assert refs["ant", "overall-brax-physics"]["final_return_mean"] == pytest.approx(4000.0)
    assert [r["method"] for r in rows if not r.get("reference")] == ["MAPPO"]
    out = capsys.readouterr().out
    assert f"| {plot_figures.REFERENCE} (ant) | 2 | 2,000 | 2500.0 ± 500.0 |  |  |" in out
    # The figure's panel holds MAPPO's line and the reference's errorbar (its label in the
    # legend); drawn from the records of the figure's robot on mbca_jax's physics only.
    steps, vals = plot_figures.reference_curves(records, "ant")
    assert steps.tolist() == [0, 1000, 2000] and vals[:, 1].tolist() == [-60, 700, 3000]
    assert (tmp_path / "overall_ant.png").exists()

    with pytest.raises(ValueError, match="seed repeated"):
        plot_figures.reference_rows(records[:1] * 2)
    # Records that name their solver: one row per solver, the method names it.
    two = [
        {**records[0], "solver_iterations": 2, "ls_iterations": 4},
        {**records[1], "solver_iterations": 4, "ls_iterations": 4},
    ]
    methods = [r["method"] for r in plot_figures.reference_rows(two)]
    assert methods == [f"{plot_figures.REFERENCE}, solver {i} / 4" for i in (2, 4)]
    with pytest.raises(ValueError, match="several solvers"):
        plot_figures.reference_curves(two, "ant")
    shifted = _brax_record("ant", "mbca", 3, [0, 1, 2, 3])
    with pytest.raises(ValueError, match="different env steps"):
        plot_figures.reference_rows([records[0], shifted])
    monkeypatch.setattr(sys, "argv", ["plot_figures", str(fig), "--reference", str(fig)])
    with pytest.raises(SystemExit):
        plot_figures.main()


def test_cpu_model_reads_proc_cpuinfo_or_falls_back(monkeypatch, tmp_path):
    """The CPU's model line of /proc/cpuinfo; without one, platform.processor(), else
    "unknown"."""
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t: avx\n")
    assert hardware.cpu_model(str(info)) == "Test CPU 9000"
    info.write_text("processor\t: 0\n")
    monkeypatch.setattr(hardware.platform, "processor", lambda: "")
    assert hardware.cpu_model(str(info)) == "unknown"
    assert hardware.cpu_model(str(tmp_path / "missing")) == "unknown"


_spec_st = importlib.util.spec_from_file_location(
    "study_table", os.path.join(_ROOT, "experiments", "study_table.py")
)
study_table = importlib.util.module_from_spec(_spec_st)
_spec_st.loader.exec_module(study_table)


def test_mann_whitney_greater_against_every_permutation():
    """The exact one-sided p equals the share of all relabellings of the pooled values whose U
    is at least the observed one (ties count half), counted over permutations."""
    import itertools

    def by_permutations(x, y):
        pooled = list(x) + list(y)

        def u(a, b):
            return sum((p > q) + 0.5 * (p == q) for p in a for q in b)

        obs = u(x, y)
        perms = list(itertools.permutations(pooled))
        return sum(u(p[: len(x)], p[len(x) :]) >= obs - 1e-9 for p in perms) / len(perms)

    mw = study_table.mann_whitney_greater
    for x, y in [([3.0, 5.0, 1.0], [2.0, 4.0]), ([1.0, 1.0, 2.0], [1.0, 0.5]), ([0.0], [1.0, 2.0])]:
        assert mw(x, y) == pytest.approx(by_permutations(x, y))
    assert mw([9, 8, 7, 6], [1, 2, 3, 4, 5, 0]) == pytest.approx(1 / 210)  # every seed above
    assert mw([0, 1], [2, 3]) == 1.0
    assert mw([1.0, 1.0], [1.0, 1.0]) == 1.0
    x, y = [3.0, 5.0, 1.0, 4.5, 7.0], [2.0, 4.0, 0.5, 6.0, 2.5]  # 252 splits
    assert abs(mw(x, y, max_splits=200) - mw(x, y)) < 0.1  # 200 random splits: near exact


def test_study_table_pools_base_seeds_and_pairs_each_method_with_its_mappo(tmp_path, capsys):
    """Rows pool a method's base seeds; each MB row is tested against the MAPPO of the same
    settings on the base seeds both have; a credit field (credit_lambda) does not split
    settings, a physics one (solver_iterations) or a longer run does; runs below the scale are
    left out; a run recorded twice counts once; the CLI prints one table per robot and names a
    missing file."""

    def run(label, credit, seed, finals, **cfg):
        r = _run(label, credit, [finals] * 10)
        for i, m in enumerate(r["metrics"]):
            m["env_steps"] = 10_240 * (i + 1)  # 102,400 at the end: the cpu scale
        cfg = {"total_steps": 200_000, **cfg}
        r["config"].update(num_envs=16, rollout_length=64, num_minibatches=4, seed=seed, **cfg)
        return r

    s3 = {"solver_iterations": 3}
    runs = [
        run("MAPPO", "shared", 0, [10.0, 11.0]),
        run("MAPPO base seed 2", "shared", 2, [12.0, 13.0]),
        run("MB", "model", 0, [20.0, 21.0], credit_lambda=0.95),
        run("MAPPO s3", "shared", 0, [30.0, 31.0], **s3),
        run("MB s3", "model", 0, [1.0, 2.0], **s3),
        run("MB s3 base seed 4", "model", 4, [3.0, 4.0], **s3),  # no MAPPO on base seed 4
    ]
    short = run("MB short", "model", 0, [5.0, 5.0])
    short["metrics"] = short["metrics"][:5]
    paths = []
    longer = run("MB long", "model", 0, [6.0, 6.0], total_steps=400_000)  # logs the same steps
    for name, rs in [("a.json", runs), ("b.json", [runs[2], short, longer])]:  # runs[2] twice
        paths.append(str(tmp_path / name))
        with open(paths[-1], "w") as f:
            json.dump({"figure": "overall", "env": "ant", "card": "cpu", "runs": rs}, f)
    rows = {r["method"]: r for r in study_table.load_rows(paths, "cpu")}
    assert sorted(rows) == ["MAPPO", "MAPPO s3", "MB", "MB long", "MB s3"]
    assert rows["MAPPO"]["final"] == [10.0, 11.0, 12.0, 13.0]
    assert rows["MB"]["mappo"] == "MAPPO" and rows["MB"]["n"] == (2, 2)  # base seed 0 only
    assert rows["MB"]["p_final"] == pytest.approx(1 / 6) and rows["MB"]["mappo_final"] == 10.5
    assert rows["MB s3"]["final"] == [1.0, 2.0, 3.0, 4.0]
    assert rows["MB s3"]["mappo"] == "MAPPO s3" and rows["MB s3"]["p_final"] == 1.0
    assert rows["MAPPO"]["p_final"] is None
    assert study_table.differs(rows["MB s3"], "cpu") == "solver_iterations=3"
    assert study_table.differs(rows["MB"], "cpu") == ""
    assert rows["MB long"]["mappo"] is None  # no MAPPO ran as long
    # Of two MAPPO rows of the same settings, the one on the MB row's own card is its pair,
    # whichever file comes first.
    elsewhere = run("MAPPO s3 on a GPU", "shared", 0, [50.0, 51.0], **s3)
    with open(tmp_path / "gpu.json", "w") as f:
        json.dump(
            {"figure": "overall", "env": "ant", "card": "NVIDIA H100", "runs": [elsewhere]}, f
        )
    both = {
        r["method"]: r for r in study_table.load_rows([str(tmp_path / "gpu.json"), *paths], "cpu")
    }
    assert both["MB s3"]["mappo"] == "MAPPO s3" and both["MB s3"]["mappo_final"] == 30.5
    # The same label and base seed rerun on another card is a replicate, not new seeds: a row
    # of its own, paired with the MAPPO of its card.
    again = [
        run("MAPPO s3", "shared", 0, [35.0, 36.0], **s3),
        run("MB s3", "model", 0, [7.0, 8.0], **s3),
    ]
    with open(tmp_path / "h200.json", "w") as f:
        json.dump({"figure": "overall", "env": "ant", "card": "NVIDIA H200", "runs": again}, f)
    replicas = [
        r for r in study_table.load_rows([*paths, str(tmp_path / "h200.json")], "cpu")
        if r["method"] == "MB s3"
    ]  # fmt: skip
    assert [(r["cards"], r["final"], r["mappo_final"]) for r in replicas] == [
        (["cpu"], [1.0, 2.0, 3.0, 4.0], 30.5),
        (["NVIDIA H200"], [7.0, 8.0], 35.5),
    ]
    # Rerun on the same card (another file) it is a replicate too, paired with its own file's
    # MAPPO; pooling it would count base seed 0's seeds twice.
    with open(tmp_path / "rerun.json", "w") as f:
        json.dump({"figure": "overall", "env": "ant", "card": "cpu", "runs": again}, f)
    replicas = [
        r for r in study_table.load_rows([str(tmp_path / "rerun.json"), *paths], "cpu")
        if r["method"] in ("MB s3", "MAPPO s3")
    ]  # fmt: skip
    assert [(r["method"], r["final"], r.get("mappo_final")) for r in replicas] == [
        ("MAPPO s3", [35.0, 36.0], None),
        ("MB s3", [7.0, 8.0], 35.5),
        ("MAPPO s3", [30.0, 31.0], None),
        ("MB s3", [1.0, 2.0, 3.0, 4.0], 30.5),
    ]
    assert study_table.SCALES["proxy"][0] == {  # run_figure.py --scale proxy's, read from it
        "num_envs": 256, "rollout_length": 16, "total_steps": 500_000, "num_minibatches": 32
    }  # fmt: skip
    assert study_table.differs(rows["MB long"], "cpu") == "total_steps=400000"
    # The paper scale is its step count: a 10 M-step run on another env count is one of its
    # rows, with the env count among its settings; the cpu scale leaves out other batches.
    # Ant's paper scale is 1024 envs x 10,485,760 steps on its own 4 solver iterations, so such
    # a run differs in nothing and one of HalfCheetah's batch (4096 envs, 10 M steps, 2
    # iterations) names all three.
    paper = run("MAPPO 2048 envs", "shared", 0, [40.0, 41.0], solver_iterations=0)
    paper["config"]["num_envs"] = 2048
    ant_paper = run("MAPPO ant", "shared", 0, [42.0, 43.0], solver_iterations=4)
    old_batch = run("MAPPO 4096", "shared", 0, [44.0, 45.0], solver_iterations=2)
    gpu = {"rollout_length": 16, "num_minibatches": 32}
    ant_paper["config"].update(num_envs=1024, total_steps=10_485_760, **gpu)
    old_batch["config"].update(num_envs=4096, total_steps=10_000_000, **gpu)
    for r in (paper, ant_paper, old_batch):
        for i, m in enumerate(r["metrics"]):
            m["env_steps"] = 1_048_576 * (i + 1)
    with open(tmp_path / "c.json", "w") as f:
        runs_c = [paper, ant_paper, old_batch]
        json.dump({"figure": "overall", "env": "ant", "card": "cpu", "runs": runs_c}, f)
    rows_paper = {
        r["method"]: r for r in study_table.load_rows([str(tmp_path / "c.json")], "paper")
    }
    assert sorted(rows_paper) == ["MAPPO 2048 envs", "MAPPO 4096", "MAPPO ant"]
    assert "num_envs=2048" in study_table.differs(rows_paper["MAPPO 2048 envs"], "paper").split()
    assert study_table.differs(rows_paper["MAPPO ant"], "paper") == ""
    assert study_table.differs(rows_paper["MAPPO 4096"], "paper") == (
        "num_envs=4096 solver_iterations=2 total_steps=10000000"
    )
    assert study_table.load_rows([str(tmp_path / "c.json")], "cpu") == []
    assert run_figure.scale_sizes("gpu", "ant")["num_envs"] == 1024
    assert run_figure.scale_sizes("gpu", "halfcheetah") == run_figure.SCALES["gpu"]

    argv = sys.argv
    try:
        sys.argv = ["study_table.py", *paths, "--scale", "cpu", "--out", str(tmp_path / "t.json")]
        study_table.main()
        out = capsys.readouterr().out
        assert "| ant, cpu scale |" in out and "| MB s3 | solver_iterations=3 |" in out
        assert len(json.load(open(tmp_path / "t.json"))) == 5
        sys.argv = ["study_table.py", str(tmp_path / "none.json")]
        with pytest.raises(SystemExit):
            study_table.main()
        assert "no such file" in capsys.readouterr().err
    finally:
        sys.argv = argv


_spec_ct = importlib.util.spec_from_file_location(
    "controls_table", os.path.join(_ROOT, "experiments", "controls_table.py")
)
controls_table = importlib.util.module_from_spec(_spec_ct)
_spec_ct.loader.exec_module(controls_table)


def test_controls_table_tests_each_arm_against_mappo_and_the_ctrl_cost_control(tmp_path, capsys):
    """Arms pool their base seeds; p is study_table's Mann–Whitney on the base seeds both ran,
    against MAPPO and against the ctrl-cost control of the same robot and settings; the summary
    columns: control cost = forward + healthy − reward (Ant's healthy reward 1), env steps per
    ended episode = a point's env steps of all seeds over its episodes."""

    def run(label, credit, seed, finals, control="none", fwd=3.0, reward=3.5):
        r = _run(label, credit, [finals] * 10)
        for m in r["metrics"]:
            m.update(mean_forward_reward=fwd, mean_reward=reward, episodes=4)
        r["config"].update(
            seed=seed, credit_control=control, num_envs=16, rollout_length=8,
            iterations_per_chunk=5, seeds=2,
        )  # fmt: skip
        return r

    runs = [
        run("MAPPO base seed 1000", "shared", 1000, [10.0, 11.0]),
        run("MAPPO base seed 1002", "shared", 1002, [12.0, 13.0]),
        run("share base seed 1000", "model", 1000, [20.0, 21.0], fwd=2.0, reward=2.75),
        run("share base seed 1002", "model", 1002, [22.0, 23.0], fwd=2.0, reward=2.75),
        run("ctrl base seed 1000", "model", 1000, [15.0, 16.0], control="ctrl-cost"),
        run("ctrl base seed 1002", "model", 1002, [17.0, 30.0], control="ctrl-cost"),
        run("noise base seed 1000", "model", 1000, [5.0, 6.0], control="noise"),
    ]
    longer = dict(runs[0]["metrics"][-1], env_steps=11_000, episode_return_per_seed=[99.0, 99.0])
    runs[0]["metrics"].append(longer)  # logged past the others: read where they stopped
    path = tmp_path / "controls_ant.json"
    path.write_text(json.dumps({"figure": "controls", "env": "ant", "card": "c", "runs": runs}))
    rows = {r["method"]: r for r in controls_table.rows(controls_table.arms([str(path)]))}
    share_name, ctrl_name = "MB-Shapley full value on GAE", "ctrl-cost shaping on GAE"
    noise_name = "MB-Shapley permuted on GAE"  # arms are named by their settings, not labels
    assert sorted(rows) == sorted(["MAPPO", share_name, ctrl_name, noise_name])
    share, ctrl, noise = rows[share_name], rows[ctrl_name], rows[noise_name]
    assert share["final_returns"] == [20.0, 21.0, 22.0, 23.0] and share["base_seeds"] == [
        1000,
        1002,
    ]
    mw = study_table.mann_whitney_greater
    assert share["p_vs_mappo"] == pytest.approx(mw([20, 21, 22, 23], [10, 11, 12, 13]))
    assert share["p_vs_ctrl_cost"] == pytest.approx(mw([20, 21, 22, 23], [15, 16, 17, 30]))
    assert noise["p_vs_mappo"] == pytest.approx(mw([5, 6], [10, 11]))  # base seed 1000 only
    assert ctrl["control"] == "ctrl-cost" and ctrl["p_vs_ctrl_cost"] is None
    assert rows["MAPPO"]["p_vs_mappo"] is None
    assert rows["MAPPO"]["final_returns"] == [10.0, 11.0, 12.0, 13.0]
    assert rows["MAPPO"]["env_steps"] == share["env_steps"] == 10_000
    assert share["ctrl_cost_per_step"] == pytest.approx(2.0 + 1.0 - 2.75)
    assert share["steps_per_episode"] == pytest.approx(16 * 8 * 5 * 2 / 4)
    summary = plot_figures.summarise(runs[4], "controls", "ant", "c")
    runs[0]["metrics"].pop()
    assert summary["control"] == "ctrl-cost" and summary["base_seed"] == 1000
    assert summary["final_returns"] == [15.0, 16.0]
    assert plot_figures.summarise(runs[0], "controls", "ant", "c")["control"] is None
    import subprocess

    out = subprocess.run(
        [sys.executable, os.path.join(_ROOT, "experiments", "controls_table.py"), str(path)],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert f"| {share_name} | c | 4 | 10,000 | 21.5 ± 1.1 | 2.00 | 0.250 | 320 |" in out


def test_ctrl_cost_split_pays_the_healthy_reward_only_where_the_task_does():
    """reward = forward + healthy paid − control cost: Ant pays its healthy reward (1) on every
    step; Hopper (Gymnasium v5) not on the step that terminates, so the terminations per step
    (`terminated`) come off it; a Hopper record without that rate gives None."""
    point = {"mean_forward_reward": 2.0, "mean_reward": 2.5, "terminated": 0.1}
    ant = plot_figures.ctrl_cost_per_step([point] * 3, 2, "ant")
    assert ant == pytest.approx(2.0 + 1.0 - 2.5)
    hopper = plot_figures.ctrl_cost_per_step([point] * 3, 2, "hopper")
    assert hopper == pytest.approx(2.0 + 1.0 * (1 - 0.1) - 2.5)
    old = {k: v for k, v in point.items() if k != "terminated"}
    assert plot_figures.ctrl_cost_per_step([old] * 3, 2, "hopper") is None
    cheetah = plot_figures.ctrl_cost_per_step([old] * 3, 2, "halfcheetah")  # no healthy reward
    assert cheetah == pytest.approx(2.0 - 2.5)


def test_controls_table_gives_a_short_arm_its_own_table_and_joins_arm_files(tmp_path):
    """An arm that stopped before 90 % of its group's budget (the oracle) leaves the main table
    and gets one at its env steps, every arm read there; --join labels runs by their arm."""

    def run(credit, steps, final, **cfg):
        r = _run("x", credit, [[final, final]] * steps)
        r["config"].update(seed=1000, num_envs=16, rollout_length=8, iterations_per_chunk=5, **cfg)
        return r

    runs = [
        run("shared", 20, 10.0),
        run("model", 20, 12.0, credit_share_beta=0.5, credit_bootstrap="none"),
        run("model", 5, 30.0, credit_share_beta=1.0, credit_control="oracle"),
    ]
    paths = []
    for i, r in enumerate(runs):
        paths.append(str(tmp_path / f"arm{i}.json"))
        with open(paths[-1], "w") as f:
            json.dump({"figure": "controls", "env": "ant", "card": "c", "runs": [r]}, f)
    main = {r["method"]: r for r in controls_table.rows(controls_table.arms(paths))}
    assert sorted(main) == ["MAPPO", "MB-Shapley reward part on GAE, β 0.5"]
    full = runs[0]["metrics"][-1]["env_steps"]
    assert main["MAPPO"]["env_steps"] == full
    (short,) = controls_table.short_budgets(paths)
    assert short == ("ant", runs[2]["metrics"][-1]["env_steps"]) and short[1] < full
    at = {r["method"]: r for r in controls_table.rows(controls_table.arms(paths, short))}
    oracle = at["simulator's full value on GAE (oracle)"]
    assert {r["env_steps"] for r in at.values()} == {short[1]} and len(at) == 3
    assert oracle["final_returns"] == [30.0, 30.0] and oracle["p_vs_mappo"] < 0.5
    joined = tmp_path / "joined.json"
    controls_table.join(paths, str(joined))
    labels = [r["label"] for r in json.loads(joined.read_text())["runs"]]
    assert labels == [
        "MAPPO base seed 1000",
        "MB-Shapley reward part on GAE, β 0.5 base seed 1000",
        "simulator's full value on GAE (oracle) base seed 1000",
    ]
    with open(paths[1], "w") as f:  # another card: not one arm file of the same call
        json.dump({"figure": "controls", "env": "ant", "card": "d", "runs": [runs[1]]}, f)
    with pytest.raises(SystemExit, match="differ"):
        controls_table.join(paths, str(joined))


def test_the_readme_and_results_tables_are_what_readme_tables_writes():
    """README.md's and RESULTS.md's generated tables equal what experiments/readme_tables.py
    writes from the results files (run it after new results)."""
    spec = importlib.util.spec_from_file_location(
        "readme_tables", os.path.join(_ROOT, "experiments", "readme_tables.py")
    )
    readme_tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(readme_tables)
    assert readme_tables.differing() == []
    # and the check can fail: a table changed by hand differs
    text = readme_tables.results_table()
    assert (
        readme_tables._replace(
            "<!-- results-table:begin -->\nx\n<!-- results-table:end -->", "results-table", text
        )
        != text
    )


def _quoted_but_not_generated(summary: str, generated: str) -> list[str]:
    """The "mean ± std" pairs and "p 0.xx" values of `summary` that no value of `generated`
    rounds to (at the decimals quoted)."""
    number = r"\d+(?:,\d{3})*(?:\.\d+)?"
    pair = re.compile(rf"(-?{number}) ± ({number})")
    value = lambda x: float(x.replace(",", ""))  # noqa: E731
    places = lambda x: len(x.split(".")[1]) if "." in x else 0  # noqa: E731
    held = [(value(a), value(b)) for a, b in pair.findall(generated)]
    fractions = [float(x) for x in re.findall(r"(?<![\d.])0\.\d+", generated)]
    missing = [
        f"{a} ± {b}"
        for a, b in pair.findall(summary)
        if not any(
            round(x, places(a)) == value(a) and round(y, places(b)) == value(b) for x, y in held
        )
    ]
    missing += [
        f"p {p}"
        for p in re.findall(r"p (0\.\d+)", summary)
        if not any(round(x, places(p)) == float(p) for x in fractions)
    ]
    return missing


def test_the_results_summary_quotes_only_what_the_generated_tables_hold():
    """RESULTS.md's question-and-answer summary is prose, written by hand: every "mean ± std"
    and p value it quotes must be a value of README's or RESULTS' generated tables, rounded
    as quoted, so the summary cannot keep a number a rewritten table no longer holds."""
    texts = []
    for name in ("experiments/RESULTS.md", "README.md"):
        with open(os.path.join(_ROOT, name)) as f:
            texts.append(f.read().replace("−", "-"))
    results = texts[0]
    summary = results[results.index("| question | answer |") : results.index("## Scales")]
    blocks = re.findall(r"<!-- (\S+):begin -->\n(.*?)<!-- \1:end -->", "\n".join(texts), re.S)
    generated = "\n".join(body for _, body in blocks)
    assert len(re.findall(" ± ", summary)) >= 20  # the summary still quotes results
    assert _quoted_but_not_generated(summary, generated) == []
    # and the check can fail: a number no table holds, a p no table holds
    assert _quoted_but_not_generated("3511 ± 136, p 0.0251", generated) == [
        "3511 ± 136",
        "p 0.0251",
    ]


def test_a_results_table_row_naming_a_missing_run_is_an_error_naming_file_and_label(
    tmp_path, monkeypatch
):
    """A results_tables.py spec whose row names a label its file lacks (alone or pooled with
    one it has) fails naming the file and the label: a table never drops a row."""
    spec = importlib.util.spec_from_file_location(
        "results_tables", os.path.join(_ROOT, "experiments", "results_tables.py")
    )
    results_tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(results_tables)
    monkeypatch.setattr(results_tables, "RESULTS", str(tmp_path))
    result = {
        "figure": "overall",
        "env": "ant",
        "card": "test card",
        "runs": [_run("MAPPO", "shared", [[2.0, 4.0], [3.0, 5.0]])],
    }
    (tmp_path / "rows_ant.json").write_text(json.dumps(result))
    Table, final = results_tables.Table, results_tables.final
    head = "| method | final return | AUC |"
    cols = (final(), results_tables.AUC)
    ok = Table(head, cols, (("MAPPO", "rows_ant.json", "MAPPO"),))
    assert results_tables.render(ok).splitlines()[2] == "| MAPPO | 4.0 ± 1.0 | 3.5 |"
    for labels in ("MB-Loo", ("MAPPO", "MB-Loo")):
        bad = Table(
            head, cols, (("MAPPO", "rows_ant.json", "MAPPO"), ("MB", "rows_ant.json", labels))
        )
        with pytest.raises(LookupError, match=r"rows_ant.json: no run labelled 'MB-Loo'"):
            results_tables.render(bad)


def test_a_replotted_file_replaces_its_records_of_runs_it_no_longer_holds():
    """A run rerun to more env steps replaces its record; other files' records stay."""
    old = {
        "file": "a.json",
        "figure": "f",
        "env": "ant",
        "method": "m",
        "card": "c",
        "env_steps": 5,
    }
    other = {**old, "file": "b.json"}
    new = {**old, "env_steps": 9}
    assert plot_figures.merge_records([old, other], [new]) == [other, new]
    assert plot_figures.merge_records([new, other], [new]) == [new, other]


def test_summary_records_of_two_files_with_the_same_method_both_stay(tmp_path, monkeypatch):
    """Two results files holding a method of the same name, figure, robot, card and steps (two
    studies at one scale) give two records, each keyed by its file, not one overwriting the
    other; re-plotting either replaces only its own."""
    summary = tmp_path / "summary.json"
    paths = []
    for name, finals in (("study_a.json", [1.0, 2.0]), ("study_b.json", [5.0, 6.0])):
        path = tmp_path / name
        run = _run("MAPPO", "shared", [finals] * 3)
        path.write_text(json.dumps({"figure": "overall", "env": "ant", "card": "c", "runs": [run]}))
        paths.append(str(path))
    for p in (*paths, paths[0]):
        monkeypatch.setattr(
            sys, "argv", ["plot_figures", p, "--summary", str(summary), "--no-plots"]
        )
        plot_figures.main()
    rows = json.loads(summary.read_text())
    assert [(r["file"], r["final_return_mean"]) for r in rows] == [
        ("study_a.json", 1.5),
        ("study_b.json", 5.5),
    ]
    assert not (tmp_path / "study_a.png").exists()  # --no-plots


def test_physics_fidelity_cpu_path(tmp_path, monkeypatch):
    """physics_fidelity.py, CI-sized (HalfCheetah, 10 control steps, the model's own solver
    4 / 50): one record in which MJX follows MuJoCo C, one step from C's states and free-running
    for 10 steps, as closely as in the recorded 200-step rows (|dq| 1.2e-5 and 7.7e-6 there;
    the 1-iteration solver's are 0.15 and 0.09)."""
    spec = importlib.util.spec_from_file_location(
        "physics_fidelity", os.path.join(_ROOT, "experiments", "physics_fidelity.py")
    )
    pf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pf)
    out = tmp_path / "pf.json"
    argv = ["--steps", "10", "--settings", "4:50", "--envs", "halfcheetah", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", ["physics_fidelity.py", *argv])
    pf.main()
    (r,) = json.loads(out.read_text())
    assert (r["env"], r["iterations"], r["ls_iterations"], r["steps"]) == ("halfcheetah", 4, 50, 10)
    assert 0 <= r["one_step_qpos_err_median"] <= r["one_step_qpos_err_max"] < 1e-4
    assert 0 <= r["free_run_qpos_err"]["10"] < 1e-3
    assert abs(r["forward_velocity_mean_c"] - r["forward_velocity_mean_mjx"]) < 1e-2


def _device_script(name: str, out, check: bool = True, **settings: str):
    """Run experiments/NAME (a device command) here, its results into `out`: the venv's
    python3 first on PATH and the repo on PYTHONPATH, whatever the caller's shell holds."""
    import subprocess

    path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")])
    pythonpath = os.pathsep.join([_ROOT, os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PATH": path, "PYTHONPATH": pythonpath, "OUT": str(out), **settings}
    script = os.path.join(_ROOT, "experiments", name)
    return subprocess.run(["bash", script], env=env, cwd=_ROOT, check=check, capture_output=True,
                          text=True, timeout=600)  # fmt: skip


def test_gpu_controls_script_runs_an_arm_on_the_cpu(tmp_path):
    """experiments/gpu_controls.sh, the device command of the controls, at a tiny size: the
    arm's results file (its settings, label and base seed) and the call's one log; CALL_S's
    deadline (here 1 s after the call's start) stops the arm after its first chunks and keeps
    its file, and a CALL_S within MARGIN_S is refused before anything runs; run_figure.py
    refuses an --out folder that does not exist before it trains."""
    import subprocess

    _device_script("gpu_controls.sh", tmp_path, ENV="halfcheetah", ARMS="ctrl-cost", SEEDS="1",
                   NUM_ENVS="4", TOTAL_STEPS="100000", CHUNK="1", MODEL_MB="64",
                   TAG=" tiny 4/4", BASE_SEED="7", CALL_S="61", MARGIN_S="60")  # fmt: skip
    short = _device_script("gpu_controls.sh", tmp_path, False, ARMS="mappo", CALL_S="50",
                           MARGIN_S="60", TAG=" refused")  # fmt: skip
    assert short.returncode == 2 and "leaves no training time" in short.stderr
    assert sorted(os.listdir(tmp_path)) == [
        "controls_halfcheetah_ctrl-cost_tiny_4-4.json",
        "controls_halfcheetah_tiny_4-4.log",
    ]
    result = json.loads((tmp_path / "controls_halfcheetah_ctrl-cost_tiny_4-4.json").read_text())
    (run,) = result["runs"]
    assert run["label"] == "MB-Shapley ctrl-cost tiny 4/4 base seed 7"
    assert run["status"] == "interrupted by signal 2" and 0 < run["env_steps"] < 100000
    cfg = run["config"]
    assert (cfg["credit_control"], cfg["credit_share_beta"], cfg["seed"]) == ("ctrl-cost", 1.0, 7)
    assert controls_table.arm_name(study_table.run_config(result, run)) == (
        "ctrl-cost shaping on GAE"
    )
    bad = subprocess.run(
        [sys.executable, os.path.join(_ROOT, "experiments", "run_figure.py"),
         "--out", str(tmp_path / "missing" / "x.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert bad.returncode == 2 and "no folder" in bad.stderr


def test_gpu_suite_script_runs_a_task_on_the_cpu(tmp_path):
    """experiments/gpu_suite.sh, the device command of the MaMuJoCo suite, at a tiny size: the
    (task, arm) results file (the partition, the share-out's fields, label and base seed) and
    the call's one log; a call of more than 7 (task, arm) processes is refused before it runs."""

    tiny = dict(SEEDS="1", NUM_ENVS="4", TOTAL_STEPS="128", CHUNK="1", MODEL_MB="64", TAG=" tiny")
    _device_script("gpu_suite.sh", tmp_path, TASKS="walker2d:2x3", ARMS="share", **tiny)
    assert sorted(os.listdir(tmp_path)) == [
        "suite_walker2d_2x3_share_tiny.json",
        "suite_walker2d_2x3_tiny.log",
    ]
    result = json.loads((tmp_path / "suite_walker2d_2x3_share_tiny.json").read_text())
    assert (result["figure"], result["env"]) == ("suite", "walker2d")
    (run,) = result["runs"]
    assert run["label"] == "MB-Shapley share 2x3 tiny base seed 2000"
    cfg = run["config"]
    assert (cfg["partition"], cfg["seed"], cfg["num_seeds"]) == ("2x3", 2000, 1)
    assert (cfg["credit_share_beta"], cfg["credit_bootstrap"]) == (1.0, "value")
    assert controls_table.arm_name(study_table.run_config(result, run)) == (
        "MB-Shapley full value on GAE"
    )
    many = "hopper:3x1 swimmer:2x1 reacher:2x1 ant:2x4"
    bad = _device_script("gpu_suite.sh", tmp_path, False, TASKS=many, ARMS="mappo share", **tiny)
    assert bad.returncode == 2 and "at most 7" in bad.stderr
    assert sorted(os.listdir(tmp_path)) == [
        "suite_walker2d_2x3_share_tiny.json",
        "suite_walker2d_2x3_tiny.log",
    ]


def test_suite_table_has_a_row_per_task_with_results_or_references(tmp_path):
    """experiments/suite_table.py: every task of PARTITIONS a row (empty cells without runs), a
    task's MAPPO and share-out read where both stopped, p above MAPPO, and the published MAPPO
    (a number, or a learning curve's steps) with its numbered source."""
    spec = importlib.util.spec_from_file_location(
        "suite_table", os.path.join(_ROOT, "experiments", "suite_table.py")
    )
    suite_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite_table)

    def write(name, credit, finals, points, **cfg):
        r = _run("x", credit, [finals] * points)
        r["config"].update(partition="2x3", seed=2000, num_envs=16, rollout_length=8, **cfg)
        doc = {"figure": "suite", "env": "walker2d", "card": "NVIDIA H200", "runs": [r]}
        (tmp_path / name).write_text(json.dumps(doc))

    write("suite_walker2d_2x3_mappo.json", "shared", [10.0, 11.0, 12.0], 20)
    write("suite_walker2d_2x3_share.json", "model", [20.0, 21.0, 22.0], 10, credit_share_beta=1.0)
    refs = {"records": [
        {"env": "walker2d", "partition": "2x3", "method": "MAPPO", "return": None,
         "steps": 10_000_000, "source": "curves, somewhere"},
        {"env": "hopper", "partition": "3x1", "method": "MAPPO", "return": 3456.7,
         "steps": 5_000_000, "source": "a table, elsewhere"},
    ]}  # fmt: skip
    (tmp_path / "suite_references.json").write_text(json.dumps(refs))
    lines = suite_table.table(folder=str(tmp_path)).splitlines()
    rows = [ln for ln in lines if ln.startswith("| ") and not ln.startswith("| task")]
    tasks = [t for parts in suite_table.PARTITIONS.values() for t in parts]
    assert len(rows) == len(tasks) == 15
    p = study_table.mann_whitney_greater([20, 21, 22], [10, 11, 12])
    walker = next(r for r in rows if r.startswith("| Walker2d 2x3 |"))
    assert walker == (
        f"| Walker2d 2x3 | 11 ± 1 | MB-Shapley full value on GAE | 21 ± 1 | {p:.2f} | 3 / 3 "
        "| 0.01 M | H200 | curve only, 10 M steps [2] |"
    )  # read at the share-out's 10,000 steps, where both stopped
    assert "| Hopper 3x1 |  |  |  |  |  |  |  | 3457, 5 M steps [1] |" in rows
    assert "| Humanoid 9\\|8 |  |  |  |  |  |  |  |  |" in rows
    assert lines[-2:] == ["- [1] a table, elsewhere", "- [2] curves, somewhere"]  # table order
    empty = tmp_path / "empty"
    empty.mkdir()
    assert all(ln.endswith("|  |  |  |  |  |  |  |  |") for ln in suite_table.table(
        folder=str(empty)).splitlines()[2:])  # fmt: skip


def test_suite_table_keeps_warp_runs_for_the_physics_table(tmp_path):
    """Runs on MJX-Warp stay out of the suite's table (its physics is MJX-JAX's) and make the
    physics table's rows: each arm against its MJX-JAX twin of the same settings, p each way;
    an arm without a twin, none."""
    spec = importlib.util.spec_from_file_location(
        "suite_table", os.path.join(_ROOT, "experiments", "suite_table.py")
    )
    suite_table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite_table)

    def write(name, credit, finals, impl, **cfg):
        r = _run("x", credit, [finals] * 10)
        r["config"].update(partition="3x1", seed=2000, num_envs=16, rollout_length=8,
                           physics_impl=impl, **cfg)  # fmt: skip
        doc = {"figure": "suite", "env": "hopper", "card": "NVIDIA H100", "runs": [r]}
        (tmp_path / name).write_text(json.dumps(doc))

    write("suite_hopper_3x1_mappo.json", "shared", [10.0, 11.0, 12.0], "jax")
    write("suite_hopper_3x1_mappo_warp.json", "shared", [30.0, 31.0, 32.0], "warp")
    write("suite_hopper_3x1_share_warp.json", "model", [5.0, 6.0], "warp", credit_share_beta=1.0)
    hopper = [ln for ln in suite_table.table(folder=str(tmp_path)).splitlines()
              if ln.startswith("| Hopper 3x1 |")]  # fmt: skip
    assert hopper == ["| Hopper 3x1 | 11 ± 1 |  |  |  | 3 | 0.01 M | H100 |  |"]  # 3 seeds
    rows = suite_table.impl_table(folder=str(tmp_path)).splitlines()[2:]
    up = study_table.mann_whitney_greater([30, 31, 32], [10, 11, 12])
    assert rows == [
        f"| Hopper 3x1 | MAPPO | 11 ± 1 | 31 ± 1 | {up:.2g} | 1.00 | 3 / 3 | 0.01 M | H100 |"
    ]  # the share-out ran on Warp alone: no row


def test_controls_table_gives_each_settings_of_a_robot_its_own_table(tmp_path):
    """A robot's arms at two solver settings make two tables, each arm tested against the MAPPO
    of its own settings, each title naming the settings in which it differs."""

    def run(credit, final, iters):
        r = _run("x", credit, [[final, final + 1.0]] * 10)
        r["config"].update(
            seed=1000, num_envs=16, rollout_length=8, iterations_per_chunk=5,
            solver_iterations=iters, ls_iterations=4,
        )  # fmt: skip
        if credit == "model":
            r["config"].update(credit_share_beta=1.0)
        return r

    runs = [run("shared", 10.0, 2), run("model", 20.0, 2), run("shared", 30.0, 4),
            run("model", 5.0, 4)]  # fmt: skip
    path = tmp_path / "controls_halfcheetah.json"
    path.write_text(
        json.dumps({"figure": "controls", "env": "halfcheetah", "card": "c", "runs": runs})
    )
    rs = controls_table.rows(controls_table.arms([str(path)]))
    (g2, t2), (g4, t4) = controls_table.titles(rs, "halfcheetah")
    assert (t2, t4) == ("halfcheetah, 2 / 4 solver", "halfcheetah, 4 / 4 solver")
    share = {dict(r["settings"])["solver_iterations"]: r for r in rs if r["method"] != "MAPPO"}
    mw = study_table.mann_whitney_greater
    assert share[2]["p_vs_mappo"] == pytest.approx(mw([20, 21], [10, 11]))
    assert share[4]["p_vs_mappo"] == pytest.approx(mw([5, 6], [30, 31]))
    t_2, t_4 = controls_table.tables(rs, "halfcheetah")
    assert t_2.startswith("| halfcheetah, 2 / 4 solver |") and "| 20.5 ± 0.5 |" in t_2
    assert "| 20.5 ± 0.5 |" not in t_4 and "| 30.5 ± 0.5 |" in t_4
    one = [r for r in rs if r["settings"] == g2]
    assert controls_table.titles(one, "halfcheetah") == [(g2, "halfcheetah")]
    oracle = run("model", 40.0, 4)  # a short arm on 4 / 4: its table holds 4 / 4's arms alone
    oracle["metrics"] = oracle["metrics"][:3]
    oracle["config"].update(credit_control="oracle")
    path.write_text(json.dumps({"figure": "controls", "env": "halfcheetah", "card": "c",
                                "runs": [*runs, oracle]}))  # fmt: skip
    (short,) = controls_table.short_budgets([str(path)])
    at = controls_table.rows(controls_table.arms([str(path)], short))
    assert sorted(r["final_mean"] for r in at) == [5.5, 30.5, 40.5]
