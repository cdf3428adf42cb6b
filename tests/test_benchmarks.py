"""The benchmark scripts: the throughput comparison (compare.py: ratios only within one run,
records keyed by the trainer settings they were measured at), the profiler's three modes
(profiler.py --by phase|stage|kernel), cost growth, the semivalue kernels, the fits' steps,
physics fidelity and scaling, and the CPU path of each end to end."""

import importlib
import importlib.util
import json
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(os.path.dirname(HERE), "benchmarks")
sys.path.insert(0, BENCH)
compare = importlib.import_module("compare")
tt = importlib.import_module("trainer_throughput")


def _rec(run, method, rate, **kw):
    rec = {"card": "cpu: X", "run": run, "env": "ant", "partition": "8x1", "n_envs": 16}
    return {**rec, "method": method, "steps_per_sec": rate, **dict.fromkeys(compare.SETTINGS), **kw}


def test_ratios_come_from_the_records_own_run():
    settings = {"seeds": 1, "model_minibatch_size": 64, "ppo_minibatches": 4}
    old = _rec(None, "shared", 50.0, ratio_to_raw=0.25, **settings)  # stored, from no known run
    records = [
        _rec(None, "raw", 200.0),
        old,
        _rec("a", "raw", 100.0),
        _rec("b", "raw", 400.0),
        _rec("b", "brax-ppo", 160.0),
        _rec("a", "shared", 80.0, **settings),
        _rec("b", "shared", 80.0, **settings),
    ]
    compare.fill_derived(records, "cpu: X", "a")
    compare.fill_derived(records, "cpu: X", "b")
    a, b = records[-2], records[-1]
    assert a["ratio_to_raw"] == pytest.approx(0.8) and a["ratio_to_brax_ppo"] is None
    assert b["ratio_to_raw"] == pytest.approx(0.2) and b["ratio_to_brax_ppo"] == pytest.approx(0.5)
    assert old["ratio_to_raw"] == 0.25  # a record of no run keeps what it stored
    assert compare.runs(records) == [("cpu: X", None), ("cpu: X", "a"), ("cpu: X", "b")]


def test_records_of_other_settings_are_kept_and_not_skipped():
    ns = compare.parse_args(
        ["--n-envs", "16", "--num-minibatches", "4", "--model-minibatch-size", "64"]
    )
    four = compare.settings_of("trainer", "halfcheetah", 16, "shared", ns)
    assert four == {"seeds": 1, "model_minibatch_size": 64, "ppo_minibatches": 4}
    auto = compare.settings_of(
        "trainer", "halfcheetah", 16, "shared", compare.parse_args(["--n-envs", "16"])
    )
    # figure 1's defaults: model minibatches 8192 capped at the batch (16 x 16), automatic PPO count
    assert auto["model_minibatch_size"] == 256 and auto["ppo_minibatches"] == 4
    assert compare.settings_of("raw", "halfcheetah", 16, "raw", ns) == dict.fromkeys(
        compare.SETTINGS
    )
    records = [_rec("a", "shared", 1.0, **four)]
    compare.upsert(records, _rec("a", "shared", 2.0, **{**four, "ppo_minibatches": 8}))
    assert [r["steps_per_sec"] for r in records] == [1.0, 2.0]  # another key: both kept
    compare.upsert(records, _rec("a", "shared", 3.0, **four))
    assert sorted(r["steps_per_sec"] for r in records) == [2.0, 3.0]  # same key: replaced


def test_skip_existing_matches_the_physics_solver():
    """A record made on another solver (Ant's 2 / 4 against its 4 / 4 default) is not taken
    for the item; Brax's own physics has nothing to match."""
    assert compare.solver_match("raw", "ant", "raw") == {"solver_iterations": 4}
    assert compare.solver_match("trainer", "halfcheetah", "model-1") == {"solver_iterations": 2}
    assert compare.solver_match("brax", "ant", "brax-ppo-default") == {}
    old = _rec("a", "raw", 1.0, solver_iterations=2)
    want = dict(card="cpu: X", env="ant", n_envs=16, method="raw")
    assert compare.find([old], **want) is old
    assert compare.find([old], **want, **compare.solver_match("raw", "ant", "raw")) is None
    cfg = compare.trainer_config("ant", 16, "model-1", compare.parse_args(["--n-envs", "16"]))
    assert tt.record(cfg, "model-1", {})["solver_iterations"] == 4  # trainer records say it


def test_trainer_records_name_the_physics_implementation():
    """`--physics-impl` reaches the trainer's config and its record; raw stepping is timed on
    the same implementation (MJX-JAX here: a positive rate at a tiny size)."""
    warp = tt.base_config("halfcheetah", 4, physics_impl="warp")
    assert warp.physics_impl == "warp"
    assert tt.record(warp, "shared", {})["physics_impl"] == "warp"
    jax_base = tt.base_config("halfcheetah", 4)
    assert tt.record(jax_base, "shared", {})["physics_impl"] == "jax"
    assert tt.raw_steps_per_sec(jax_base, 2) > 0


@pytest.mark.slow  # two cold compiles: 2-3 min on 2 cores (`python -m pytest -m slow ...`)
def test_compare_measures_raw_and_trainer_on_cpu(tmp_path, monkeypatch):
    """The CPU path, CI-sized: raw stepping and MAPPO's chunk, one run, ratio from it."""
    out = tmp_path / "tp.json"
    cache = os.environ.get("MBCA_JAX_CACHE", os.path.join(os.path.dirname(HERE), ".jax_cache"))
    argv = [
        "--envs", "halfcheetah", "--n-envs", "4", "--methods", "shared", "--no-brax",
        "--rollout-length", "4", "--iterations", "1", "--raw-steps", "4", "--repeats", "1",
        "--cache-dir", cache, "--out", str(out),
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["compare.py", *argv])
    compare.main()
    raw, shared = json.loads(out.read_text())
    assert raw["method"] == "raw" and shared["method"] == "shared"
    assert raw["run"] == shared["run"] and "error" not in shared
    assert shared["seeds"] == 1 and shared["model_minibatch_size"] == 16
    assert shared["ratio_to_raw"] == pytest.approx(shared["steps_per_sec"] / raw["steps_per_sec"])
    assert shared["finite"] is True


def test_a_bad_method_name_is_refused_before_anything_runs(capsys):
    assert compare.tt.parse_method("model-3") == ("model", 3)
    assert compare.tt.parse_method("q-0") == ("q", 0)
    assert compare.tt.parse_method("shared") == ("shared", 1)
    assert compare.tt.parse_method("model-1+pallas") == ("model", 1)
    base = compare.tt.base_config("ant", 64)
    assert compare.tt.method_config(base, "model-1+pallas").fit_kernels == "pallas"
    assert compare.tt.method_config(base, "model-1").fit_kernels == "xla"
    for bad in ("model", "model-x", "mappo", "q-1-2", "model-1+triton"):
        with pytest.raises(ValueError, match="expected shared, model-M or q-M"):
            compare.tt.parse_method(bad)
    with pytest.raises(SystemExit):
        compare.parse_args(["--methods", "shared,model-one"])
    assert "--methods: method 'model-one'" in capsys.readouterr().err
    assert compare.parse_args(["--methods", ""]).methods == ""  # none: raw and Brax only


@pytest.mark.filterwarnings("ignore:JAXopt is no longer maintained", "ignore:Brax System")
def test_brax_env_takes_mbca_jax_physics_and_a_given_solver():
    """brax_ppo.py's env: `--physics mbca` copies the robot's MuJoCo options (Ant's 4 / 4), a
    given solver iteration count replaces the default; Brax's own physics takes none."""
    brax_ppo = importlib.import_module("brax_ppo")
    from mbca_jax.envs import solver_defaults

    default = brax_ppo.make_env("ant", "mbca")
    assert int(default.sys.opt.iterations) == solver_defaults("ant")["solver_iterations"] == 4
    assert int(brax_ppo.make_env("ant", "mbca", solver_iterations=2).sys.opt.iterations) == 2
    with pytest.raises(ValueError, match="mbca only"):
        brax_ppo.make_env("ant", "brax", solver_iterations=2)
    with pytest.raises(ValueError, match="physics must be one of"):
        brax_ppo.make_env("ant", "mujoco")


def _profile():
    """benchmarks/profiler.py (named apart from the standard library's `profile`, which a
    benchmarks/profile.py would shadow for every script there)."""
    import profiler

    return profiler


# profiler.py's CPU paths share one configuration, so the phases compiled by one are read from
# the compilation cache by the next
TINY_PROFILE = ["--env", "halfcheetah", "--n-envs", "2", "--rollout-length", "3",
                "--model-minibatch-size", "6", "--repeats", "1"]  # fmt: skip
PHASES = ["collect", "prepare", "model fit", "credit", "actor", "critic"]


def test_profile_by_phase_on_cpu(tmp_path, capsys):
    """profiler.py --by phase, CI-sized: each phase timed alone, their sum, the fused iteration
    and raw stepping of the same 2 envs x 3 steps, in the table and in one record."""
    prof = _profile()
    out = tmp_path / "pp.json"
    rec = prof.main(["--by", "phase", *TINY_PROFILE, "--label", "x", "--out", str(out)])
    assert list(rec["phases_s"]) == PHASES and all(t > 0 for t in rec["phases_s"].values())
    assert rec["sum_s"] == pytest.approx(sum(rec["phases_s"].values()))
    assert rec["iteration_s"] > 0 and rec["raw_stepping_s"] > 0
    assert (rec["env"], rec["n_envs"], rec["rollout_length"], rec["label"]) == (
        "halfcheetah", 2, 3, "x"
    )  # fmt: skip
    assert (rec["credit"], rec["samples"], rec["model_minibatch_size"]) == ("model", 1, 6)
    assert {"card", "jax", "date", "ppo_minibatches", "fit_kernels"} <= set(rec)
    assert json.loads(out.read_text()) == [rec]
    printed = capsys.readouterr().out
    assert "halfcheetah 2 envs x 3 steps, credit=model M=1" in printed and "by phase" in printed
    rows = {line.split()[0] for line in printed.splitlines() if line.endswith(" %")}
    assert rows == {"collect", "prepare", "model", "credit", "actor", "critic"}
    assert "fused iteration" in printed and "raw stepping of the same 2 x 3 steps" in printed


def test_profile_by_stage_samples_what_collect_samples_on_cpu(tmp_path, monkeypatch, capsys):
    """profiler.py --by stage, CI-sized: its log-prob stage samples the actions
    `rollout.collect` samples (same keys, same log-probs: the stages time collect's own
    work); `main` prints a row per stage and writes one record with each stage's ratio to raw
    (timings given, the four stages compile ~2 min on a slow 2-core CPU)."""
    import jax
    import numpy as np

    from mbca_jax.config import TrainConfig
    from mbca_jax.train import make_trainer

    prof = _profile()
    cfg = TrainConfig(env="halfcheetah", num_envs=2, rollout_length=3, num_seeds=1, total_steps=1,
                      model_minibatch_size=6)  # fmt: skip
    tr = make_trainer(cfg)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    fns = prof.stage_fns(tr, ts)
    assert tuple(fns) == prof.STAGES
    key = jax.random.PRNGKey(1)
    ((end, _), batch), (state, logp) = (
        jax.jit(fns[k])(ts.env, key) for k in ("collect", "log-prob")
    )
    assert logp.shape == (3, 2, tr.env.n_agents)
    np.testing.assert_allclose(logp, batch.log_prob, rtol=1e-6)
    np.testing.assert_allclose(state.global_obs, end.global_obs, rtol=1e-6)

    times = dict(zip(prof.STAGES, (0.5, 0.6, 0.7, 0.8), strict=True))
    monkeypatch.setattr(prof, "profile_stages", lambda cfg, repeats, rounds: times)
    out = tmp_path / "cp.json"
    argv = ["--by", "stage", "--env", "ant", "--n-envs", "8", "--label", "x", "--out", str(out)]
    rec = prof.main(argv)
    assert rec["stages_s"] == times and rec["env"] == "ant" and rec["label"] == "x"
    assert (rec["n_envs"], rec["rollout_length"], rec["rounds"]) == (8, 16, 3)
    assert rec["ratio_to_raw"] == pytest.approx(
        {"raw": 1.0, "policy": 0.5 / 0.6, "log-prob": 0.5 / 0.7, "collect": 0.5 / 0.8}
    )
    assert json.loads(out.read_text()) == [rec]
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    assert rows == [  # stage, ms/call, env-steps/s of 8 x 16 steps, x raw
        ["raw", "500.00", "256", "1.00"],
        ["policy", "600.00", "213", "0.83"],
        ["log-prob", "700.00", "183", "0.71"],
        ["collect", "800.00", "160", "0.62"],
    ]


def test_profile_by_kernel_reads_a_gpu_trace_streams_only():
    """profiler.py --by kernel: a GPU trace's kernels are the complete events on the device's
    stream threads (not its derived 'XLA Ops' rows, not the host); busy time counts overlaps
    once."""
    kp = _profile()
    meta = lambda pid, tid, kind, name: {"ph": "M", "pid": pid, "tid": tid, "name": kind,
                                         "args": {"name": name}}  # fmt: skip
    ev = lambda pid, tid, name, ts, dur: {"ph": "X", "pid": pid, "tid": tid, "name": name,
                                          "ts": ts, "dur": dur}  # fmt: skip
    trace = {"traceEvents": [
        meta(1, 0, "process_name", "/device:GPU:0"), meta(2, 0, "process_name", "/host:CPU"),
        meta(1, 7, "thread_name", "Stream #7(Compute)"), meta(1, 9, "thread_name", "XLA Ops"),
        ev(1, 7, "loop_add_fusion.3", 0.0, 2.0), ev(1, 7, "gemm", 1.0, 2.0),
        ev(1, 7, "loop_add_fusion.4", 10.0, 1.0), ev(1, 9, "add", 0.0, 11.0),
        ev(2, 0, "loop_add_fusion.3", 0.0, 50.0),
    ]}  # fmt: skip
    kernels = kp.kernel_events(trace)
    assert [k["name"] for k in kernels] == ["loop_add_fusion.3", "gemm", "loop_add_fusion.4"]
    s = kp.summarize(kernels, steps=3)
    assert (s["kernels"], s["kernels_per_step"]) == (3, 1.0)
    assert s["busy_ms"] == pytest.approx(4e-3) and s["span_ms"] == pytest.approx(11e-3)
    assert s["top"][0] == {"name": "loop_add_fusion", "count": 2, "total_ms": pytest.approx(3e-3)}
    assert kp.union_length([(0, 2), (1, 3), (5, 6), (5.5, 5.7)]) == pytest.approx(4.0)
    assert s["kinds"] == {"elementwise": {"per_step": pytest.approx(2 / 3), "total_ms": pytest.approx(3e-3)},
                          "gemm": {"per_step": pytest.approx(1 / 3), "total_ms": pytest.approx(2e-3)}}  # fmt: skip
    names = {"void potrf_cta_lower_batch<float, float, 16>": "solver", "MakeBatchPointers": "solver",
             "gemm_fusion_dot_general_12": "gemm", "input_reduce_fusion_17": "reduction",
             "loop_dynamic_update_slice_fusion_2": "update-slice", "memcpy32_post": "copy",
             "loop_add_fusion_4": "elementwise", "DeviceRadixSortOnesweepKernel": "sort",
             "fit_reduce": "pallas-fit", "actor_ppo_grads": "pallas-fit", "mystery": "other"}  # fmt: skip
    assert {n: kp.kind_of(n) for n in names} == names
    table = kp.kernel_table({"gemm call": {"wall_ms": 1.0, "steps": 3, **s}})
    assert table.splitlines()[1].split() == ["gemm", "call", "1.00", "3", "3", "1.0", "0.00",
                                             "0.36", "1.3"]  # fmt: skip


def test_profile_by_kernel_counts_each_phases_thunks_on_cpu(tmp_path, capsys):
    """profiler.py --by kernel, CI-sized, on the CPU: raw stepping and every phase run kernels,
    each optimizer step of the actors' and critic's fits at least one; a table row per call,
    one record written and each traced call's trace kept. (The fused iteration, one more
    compile, is left out with --calls; an unknown name is refused.)"""
    from mbca_jax.config import TrainConfig

    kp = _profile()
    out, traces = tmp_path / "kp.json", tmp_path / "traces"
    names = ["raw stepping", *PHASES]
    argv = ["--by", "kernel", *TINY_PROFILE, "--trace-dir", str(traces),
            "--calls", ",".join(names), "--out", str(out)]  # fmt: skip
    rec = kp.main(argv)
    ph = rec["phases"]
    assert list(ph) == names
    assert sorted(os.listdir(traces)) == sorted(
        n.replace(" ", "_") + ".trace.json.gz" for n in names
    )
    assert all(p["kernels"] > 0 and 0 < p["busy_share"] <= 1 + 1e-9 for p in ph.values())
    assert ph["actor"]["steps"] == rec["ppo_minibatches"] * 4
    assert ph["collect"]["steps"] == ph["raw stepping"]["steps"] == 3
    assert ph["actor"]["kernels"] >= ph["actor"]["steps"]
    assert ph["critic"]["kernels"] >= ph["critic"]["steps"]
    assert ph["collect"]["kernels"] > ph["raw stepping"]["kernels"]  # + the actors and the batch
    for p in ph.values():  # every kernel is of one kind
        assert sum(k["per_step"] for k in p["kinds"].values()) * p["steps"] == pytest.approx(
            p["kernels"]
        )
    assert json.loads(out.read_text()) == [rec]
    printed = capsys.readouterr().out.splitlines()
    assert printed[1].split()[:3] == ["phase", "wall", "ms"]
    for line, name in zip(printed[2:9], names, strict=True):  # name, wall ms, steps, kernels
        assert line.startswith(name) and int(line[len(name) :].split()[2]) == ph[name]["kernels"]
    assert any(line.startswith("actor per step: ") for line in printed)
    with pytest.raises(ValueError, match="unknown calls"):
        kp.profile_kernels(TrainConfig(env="halfcheetah"), 1, only=["actor", "actors"])


def test_cost_growth_counts_coalitions_and_reuses_points(tmp_path, monkeypatch):
    """cost_growth.py's CPU path with the trainer's timing stubbed (no compile): each point
    records its agents and coalition values per state (2·n·M sampled, 2^n exact), a second run
    with --reuse takes the points the first wrote instead of measuring them, and the plot is
    written."""
    cg = importlib.import_module("cost_growth")
    calls = []

    def fake_measure(cfg, warmup, repeats):
        calls.append((cfg.partition, cfg.credit, cfg.num_samples))
        return {"steps_per_sec": 1e3, "seconds_per_iteration": 0.01 * (1 + len(calls))}

    monkeypatch.setattr(cg.tt, "measure", fake_measure)
    monkeypatch.setattr(cg.tt, "use_compile_cache", lambda path: None)  # keep the suite's cache
    argv = ["--n-envs", "4", "--partitions", "2x4,8x1", "--methods", "shared,model-1,model-0"]
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    monkeypatch.setattr(sys, "argv", ["cost_growth.py", *argv, "--out", str(first)])
    cg.main()
    recs = {(r["partition"], r["method"]): r for r in json.loads(first.read_text())}
    assert len(calls) == 6 and all(r["reused_from"] is None for r in recs.values())
    want = {("2x4", "model-1"): (2, 2 * 2 * 1), ("2x4", "model-0"): (2, 2**2),
            ("8x1", "model-1"): (8, 2 * 8 * 1), ("8x1", "model-0"): (8, 2**8)}  # fmt: skip
    for k, (n, coalitions) in want.items():
        assert (recs[k]["n_agents"], recs[k]["coalitions_per_state"]) == (n, coalitions), k
    assert (tmp_path / "a.png").stat().st_size > 0
    monkeypatch.setattr(sys, "argv", ["cost_growth.py", *argv, "--reuse", str(first),
                                      "--out", str(second)])  # fmt: skip
    cg.main()
    again = {(r["partition"], r["method"]): r for r in json.loads(second.read_text())}
    assert len(calls) == 6, "a point the reused file holds was measured again"
    assert all(r["reused_from"] == "a.json" for r in again.values())
    assert {k: r["seconds_per_iteration"] for k, r in again.items()} == {
        k: r["seconds_per_iteration"] for k, r in recs.items()
    }
    monkeypatch.setattr(sys, "argv", ["cost_growth.py", *argv, "--out", str(second)])
    cg.main()
    assert len(calls) == 6, "a point --out already holds was measured again"
    monkeypatch.setattr(sys, "argv", ["cost_growth.py", *argv, "--fit-kernels", "pallas",
                                      "--partitions", "8x1", "--out", str(second)])  # fmt: skip
    cg.main()
    assert len(calls) == 9 and all(c[0] == "8x1" for c in calls[6:])
    pallas = [r for r in json.loads(second.read_text()) if r["method"].endswith("+pallas")]
    assert sorted(r["method"] for r in pallas) == ["model-0+pallas", "model-1+pallas",
                                                   "shared+pallas"]  # fmt: skip


def test_cost_growth_env_counts_table_and_plot(tmp_path, monkeypatch):
    """cost_growth.py --env-counts: from compare.py records, the last run with raw stepping
    at two env counts or more, each method's env-steps/s and its ratio to that run's raw row
    per env count, and the plot."""
    cg = importlib.import_module("cost_growth")

    def rec(run, n, method, rate):
        return {"card": "c", "run": run, "env": "ant", "partition": "8x1", "n_envs": n,
                "method": method, "steps_per_sec": rate}  # fmt: skip

    records = [rec("old", 1024, "raw", 1.0), rec("old", 4096, "raw", 1.0)]
    records += [
        rec("new", 1024, "raw", 200.0),
        rec("new", 4096, "raw", 400.0),
        rec("new", 1024, "model-1+pallas", 150.0),
        rec("new", 4096, "model-1+pallas", 340.0),
        rec("late", 4096, "raw", 9.0),
    ]  # fmt: skip; "late" has one env count
    src = tmp_path / "tt.json"
    src.write_text(json.dumps(records))
    monkeypatch.setattr(sys, "argv", ["cost_growth.py", "--env-counts", str(src),
                                      "--out", str(tmp_path / "cg.json")])  # fmt: skip
    cg.main()
    run = cg.env_count_run(json.loads(src.read_text()), "ant")
    table = cg.env_count_table(run, "ant", str(tmp_path / "x.png"))
    assert "run new" in table
    assert "| raw | 200 | 400 |" in table
    assert "| model-1+pallas | 150 (0.75) | 340 (0.85) |" in table
    (png,) = tmp_path.glob("cost_growth_env_counts_ant*.png")  # _gpu: card "c" is no CPU
    assert png.stat().st_size > 0
    with pytest.raises(ValueError, match="two env counts"):
        cg.env_count_run(records[-1:], "ant")


def test_semivalue_kernels_cpu_path(tmp_path, monkeypatch):
    """semivalue_kernels.py, CI-sized (64 states, HalfCheetah's 6 agents): one record per
    run (M = 1, exact, the plain-MLP baseline) with its coalition values per state and the
    MLPs' matmul FLOPs per value, and rates that follow from its own timing."""
    sk = importlib.import_module("semivalue_kernels")
    out = tmp_path / "sk.json"
    argv = ["--n", "6", "--samples", "1,0", "--states", "64", "--repeats", "1",
            "--matmul-size", "64", "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["semivalue_kernels.py", *argv])
    sk.main()
    recs = {r["samples"]: r for r in json.loads(out.read_text())}
    assert set(recs) == {1, 0, "plain"}
    assert {m: r["coalitions_per_state"] for m, r in recs.items()} == {1: 12, 0: 64, "plain": 64}
    sd, n = 17, 6  # f_s 4x128 -> 17, f_r 3x128 -> 1, V 3x32 on the state
    fpv = 2 * ((sd + n) * 128 + 3 * 128 * 128 + 128 * sd)
    fpv += 2 * ((sd + n) * 128 + 2 * 128 * 128 + 128)
    fpv += 2 * (sd * 32 + 2 * 32 * 32 + 32)
    for m, r in recs.items():
        assert r["flops_per_coalition_value"] == fpv and r["state_dim"] == sd
        assert r["coalition_values_per_sec"] == pytest.approx(
            64 * r["coalitions_per_state"] / r["seconds"]
        )
        assert (r["semivalues_per_sec"] is None) == (m == "plain")


def test_fit_steps_cpu_path(tmp_path, monkeypatch):
    """fit_steps.py, CI-sized (Ant: 8 agents, 8 envs x 16 steps, the Pallas kernels in
    interpret mode): a record per fit, the same parameters after the iteration's 16 steps on
    both sides, rates from its own timing, and each side's kernels traced."""
    fs = importlib.import_module("fit_steps")
    out = tmp_path / "fs.json"
    argv = ["--envs", "ant", "--n-envs", "8", "--rows", "8", "--repeats", "1", "--profile",
            "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["fit_steps.py", *argv])
    fs.main()
    recs = json.loads(out.read_text())
    assert [r["fit"] for r in recs] == ["actor", "critic"]
    for r in recs:
        assert (r["batch"], r["minibatches"], r["steps"], r["rows"]) == (128, 4, 16, 8)
        assert r["max_param_diff"] < 1e-5
        assert r["xla_us_per_step"] == pytest.approx(1e3 * r["xla_ms"] / 16)
        assert r["speedup"] == pytest.approx(r["xla_ms"] / r["pallas_ms"])
        assert r["kernels"]["xla"]["kernels_per_step"] > 0
        assert r["kernels"]["pallas"]["busy_ms"] > 0


def test_scaling_cpu_path(tmp_path, monkeypatch):
    """scaling.py, CI-sized, on the one CPU device (several devices: tests/test_parallel.py):
    one weak-scaling record whose efficiency is 1 by definition and whose rate is its own
    timing of the trainer's finite chunk."""
    sc = importlib.import_module("scaling")
    out = tmp_path / "sc.json"
    argv = ["--devices", "1,2", "--credit", "shared", "--n-envs-per-device", "4",
            "--rollout-length", "4", "--iterations", "1", "--model-minibatch-size", "8",
            "--repeats", "1", "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["scaling.py", *argv])
    sc.main()
    (rec,) = json.loads(out.read_text())  # 2 devices are not visible here: skipped
    assert (rec["devices"], rec["n_envs"], rec["scaling"]) == (1, 4, "weak")
    assert rec["efficiency"] == 1.0 and rec["finite"]
    assert rec["steps_per_sec"] == pytest.approx(16 / rec["seconds_per_iteration"])


def test_time_to_score_reads_the_first_point_at_each_target():
    tts = importlib.import_module("time_to_score")
    curve = [[10.0, 100, -5.0], [20.0, 200, 3.0], [30.0, 300, 2.0], [40.0, 400, 9.0]]
    assert tts.first_reach(curve, 2.5) == 20.0  # the first point at or above, not the last
    assert tts.first_reach(curve, 9.0) == 40.0 and tts.first_reach(curve, 9.5) is None
    timed = {
        "mappo": {"curve": curve, "compile_s": 5.0, "n_envs": 4, "config": {"credit": "shared"}}
    }
    target = {"mappo-90": 0.9 * tts.final_return(timed, "mappo")}
    rows = tts.rows_of("ant", timed, target, {"card": "c", "jax": "0", "date": "d"})
    assert [(r["target"], r["seconds"], r["credit"]) for r in rows] == [
        ("mappo-90", 40.0, "shared")
    ]
    assert tts.final_return(timed, "brax-ppo") is None


def test_time_to_score_merges_calls_and_reads_every_target_again(tmp_path):
    """--merge: the curves of two calls' files joined per robot; brax-final is Brax PPO's
    final from one file, mappo-90 MAPPO's from the other, each method's seconds read again;
    the files' card, jax and date kept, not this machine's."""
    tts = importlib.import_module("time_to_score")
    stamp = {"card": "H", "jax": "0.11.2", "date": "2026-12-25"}

    def row(method, credit, curve):
        return {"env": "ant", "method": method, "credit": credit, **stamp, "target": "x",
                "target_return": 0.0, "seconds": None, "compile_s": 1.0, "n_envs": 8,
                "curve": curve}  # fmt: skip

    mappo = [[10.0, 1, 100.0], [20.0, 2, 500.0], [30.0, 3, 1000.0]]
    brax = [[5.0, 1, 50.0], [40.0, 2, 300.0]]
    model = [[15.0, 1, 320.0], [25.0, 2, 950.0]]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([row("mappo", "shared", mappo), row("model", "model", model)]))
    b.write_text(json.dumps([row("brax-ppo", "brax-ppo", brax)]))
    out = tmp_path / "m.json"
    tts.main(["--merge", f"{a},{b}", "--out", str(out)])
    got = {(r["method"], r["target"]): (r["target_return"], r["seconds"]) for r in
           json.loads(out.read_text())}  # fmt: skip
    assert got == {
        ("mappo", "brax-final"): (300.0, 20.0), ("mappo", "mappo-90"): (900.0, 30.0),
        ("model", "brax-final"): (300.0, 15.0), ("model", "mappo-90"): (900.0, 25.0),
        ("brax-ppo", "brax-final"): (300.0, 40.0), ("brax-ppo", "mappo-90"): (900.0, None),
    }  # fmt: skip
    assert {(r["card"], r["jax"], r["date"]) for r in json.loads(out.read_text())} == {
        tuple(stamp.values())
    }
    with pytest.raises(ValueError, match="no model-based credit"):
        tts.trainer_config("swimmer", "model", None, True)


def test_time_to_score_targets_per_robot_from_flags_or_a_file(tmp_path, capsys):
    """brax-final is Brax PPO's return at BRAX_STEPS, not an evaluation past it; --brax-final
    ant=V sets Ant's alone; --targets-from times other runs (Warp's) against a file's targets;
    each row keeps its file's physics_impl and stamp; a bad target value, a missing file and a
    merge of one robot's rows from both implementations are refused."""
    tts = importlib.import_module("time_to_score")
    over = tts.BRAX_STEPS + 1

    def row(env, method, curve, date, impl="jax"):
        return {"env": env, "method": method, "credit": method, "physics_impl": impl,
                "card": "H", "jax": "0.11.2", "date": date, "target": "x", "target_return": 0.0,
                "seconds": None, "compile_s": 1.0, "n_envs": 8, "seeds": 3, "curve": curve}  # fmt: skip

    brax = [[50.0, 0, 10.0], [90.0, tts.BRAX_STEPS, 200.0], [99.0, over, 260.0]]
    mappo = [[20.0, 1, 150.0], [30.0, 2, 250.0], [40.0, 3, 400.0]]
    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "m.json"
    a.write_text(json.dumps([row("halfcheetah", "brax-ppo", brax, "d1"),
                             row("halfcheetah", "mappo", mappo, "d2"),
                             row("ant", "mappo", mappo, "d2")]))  # fmt: skip
    tts.main(["--merge", str(a), "--brax-final", "ant=120", "--out", str(out)])
    got = {(r["env"], r["method"], r["target"]): (r["target_return"], r["seconds"], r["date"])
           for r in json.loads(out.read_text())}  # fmt: skip
    assert got[("halfcheetah", "mappo", "brax-final")] == (200.0, 30.0, "d2")
    assert got[("halfcheetah", "brax-ppo", "brax-final")] == (200.0, 90.0, "d1")
    assert got[("ant", "mappo", "brax-final")] == (120.0, 20.0, "d2")
    assert got[("ant", "mappo", "mappo-90")] == (pytest.approx(360.0), 40.0, "d2")
    warp = [[10.0, 1, 210.0], [15.0, 2, 380.0]]
    b.write_text(json.dumps([row("ant", "mappo", warp, "d3", impl="warp")]))
    w = tmp_path / "w.json"
    tts.main(["--merge", str(b), "--targets-from", str(out), "--out", str(w)])
    rows = json.loads(w.read_text())
    assert [(r["target"], r["target_return"], r["seconds"], r["physics_impl"]) for r in rows] == [
        ("brax-final", 120.0, 10.0, "warp"), ("mappo-90", pytest.approx(360.0), 15.0, "warp")
    ]  # fmt: skip
    png = tmp_path / "w.png"
    tts.main(["--merge", str(a), "--brax-final", "ant=120", "--out", str(out), "--plot", str(png),
              "--plot-also", str(w)])  # fmt: skip
    assert png.stat().st_size > 1000
    labels = tts.plot(json.loads(out.read_text()), str(png), also=rows)
    assert labels["ant"] == ["MAPPO, MJX-JAX", "MAPPO, MJX-Warp"]
    assert tts.plot(json.loads(out.read_text()), str(png))["ant"] == ["MAPPO"]  # one physics
    with pytest.raises(SystemExit) as stop:
        tts.parse_args(["--brax-final", "ant:672", "--out", str(w)])
    assert stop.value.code == 2 and "env=return pairs" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="ant's rows mix physics implementations"):
        tts.main(["--merge", f"{a},{b}", "--out", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit):
        tts.main(["--merge", f"{a},{tmp_path / 'none.json'}", "--out", str(w)])
    assert "no such results file" in capsys.readouterr().err


def test_time_to_score_saves_brax_ppo_after_every_seed(tmp_path, monkeypatch):
    """A call cut during Brax PPO's third seed keeps the first two: the file holds their
    rows (seeds 2, the mean curve of the two) as soon as the second ends."""
    tts = importlib.import_module("time_to_score")
    brax_ppo = importlib.import_module("brax_ppo")
    out = tmp_path / "tts.json"

    def fake_run(env, physics, seed, **kw):
        if seed == 2:
            raise KeyboardInterrupt  # the call's limit
        return {"eval_curve": [[100, 10.0 + seed], [200, 20.0 + seed]], "eval_wall_s": [1.0, 3.0],
                "compile_s": 0.5, "n_envs": 4, "total_s": 3.0}  # fmt: skip

    monkeypatch.setattr(brax_ppo, "run", fake_run)
    with pytest.raises(KeyboardInterrupt):
        tts.main(["--envs", "ant", "--methods", "brax-ppo", "--seeds", "3", "--out", str(out)])
    rows = json.loads(out.read_text())
    assert [(r["method"], r["target"], r["seeds"]) for r in rows] == [("brax-ppo", "brax-final", 2)]
    assert rows[0]["curve"] == [[1.0, 100, 10.5], [3.0, 200, 20.5]]
    assert rows[0]["target_return"] == 20.5 and rows[0]["seconds"] == 3.0


def test_time_to_score_cpu_path(tmp_path, capsys):
    """time_to_score.py CI-sized (MAPPO alone, a given Brax target): rows with every field
    the results file names, the seconds those of the evaluations' own clock, a plot, and a
    progress line per evaluation."""
    tts = importlib.import_module("time_to_score")
    out, png = tmp_path / "tts.json", tmp_path / "tts.png"
    argv = ["--envs", "halfcheetah", "--methods", "mappo", "--cpu-smoke", "--eval-every", "1",
            "--eval-envs", "2", "--eval-steps", "8", "--brax-final=-1e9", "--out", str(out),
            "--plot", str(png)]  # fmt: skip
    tts.main(argv)
    rows = json.loads(out.read_text())
    assert [r["target"] for r in rows] == ["brax-final", "mappo-90"]
    fields = {"env", "method", "credit", "card", "jax", "target", "target_return", "seconds",
              "compile_s", "n_envs"}  # fmt: skip
    for r in rows:
        assert fields <= set(r) and (r["env"], r["method"], r["credit"]) == (
            "halfcheetah",
            "mappo",
            "shared",
        )
        assert len(r["curve"]) == 2 and r["compile_s"] > 0  # 2 chunks of 32 env steps
    brax = rows[0]
    assert brax["seconds"] == brax["curve"][0][0]  # any return reaches -1e9 at the first point
    assert rows[1]["target_return"] == pytest.approx(0.9 * rows[1]["curve"][-1][2])
    assert png.stat().st_size > 1000
    progress = [ln for ln in capsys.readouterr().out.splitlines() if "steps  return" in ln]
    assert [ln.split(":")[0] for ln in progress] == ["halfcheetah mappo"] * 2


def test_physics_impl_cpu_rows_and_a_warp_row_that_says_why(tmp_path):
    """physics_impl.py on the CPU: MJX-JAX's row measures stepping; without warp-lang (or an
    NVIDIA GPU) the warp row has no rate and says why, so a GPU-less run still ends."""
    pi = importlib.import_module("physics_impl")
    out = tmp_path / "p.json"
    pi.main(["--envs", "swimmer", "--impls", "jax,warp", "--n-envs", "2", "--steps", "2",
             "--repeats", "1", "--out", str(out)])  # fmt: skip
    jax_row, warp_row = json.loads(out.read_text())
    assert (jax_row["env"], jax_row["impl"], jax_row["n_envs"]) == ("swimmer", "jax", 2)
    assert jax_row["env_steps_per_s"] > 0 and jax_row["compile_s"] > 0
    assert jax_row["frame_skip"] == 4 and "_qpos" not in jax_row
    if pi.warp_version() is None:
        assert warp_row["env_steps_per_s"] is None and "warp" in warp_row["error"].lower()
    for key in ("card", "jax", "date", "warp"):
        assert key in jax_row and key in warp_row
