"""benchmarks/tables.py: benchmarks/README.md's tables are what their writers make of the results
files (experiments/readme_tables.py checks them with its own), the latest run only, and a
writer refuses a record that lacks a field it needs, naming the field."""

import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name, *path):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, *path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


tables = _load("bench_tables", "benchmarks", "tables.py")

STAMP = {"card": "NVIDIA H100 80GB HBM3", "jax": "0.11.2", "date": "2026-12-22"}


def _throughput(run, method, rate, **kw):
    return {**STAMP, "run": run, "env": "ant", "partition": "8x1", "n_envs": 4096,
            "method": method, "steps_per_sec": rate, **kw}  # fmt: skip


def test_every_benchmarks_table_is_registered_and_is_what_its_writer_writes():
    readme_tables = _load("readme_tables", "experiments", "readme_tables.py")
    with open(os.path.join(ROOT, tables.README)) as f:
        text = f.read()
    for name, (path, write) in tables.TABLES.items():
        assert readme_tables.TABLES[name][0] == path == os.path.join("benchmarks", "README.md")
        table = write()
        assert table.startswith("| card | jax | date |"), name
        assert readme_tables._replace(text, name, table) == text, f"{name} differs: regenerate"


def test_a_record_missing_a_field_stops_its_writer_naming_the_field():
    rec = {**STAMP, "env": "ant", "n_envs": 16, "solver_iterations": 4, "ls_iterations": 4}
    with pytest.raises(ValueError, match="no field 'steps_per_sec'"):
        tables.env_stepping([{**rec, "_file": "env_throughput_cpu.json"}])
    undated = {k: v for k, v in rec.items() if k != "date"}
    with pytest.raises(ValueError, match="env_throughput_cpu.json .*'ant'.*no field 'date'"):
        tables.env_stepping([{**undated, "steps_per_sec": 1.0, "_file": "env_throughput_cpu.json"}])


def test_a_table_shows_the_last_run_and_leaves_code_that_was_not_kept():
    recs = [
        _throughput("a", "raw", 500.0),
        _throughput("a", "model-1+pallas", 400.0, ratio_to_raw=0.8, ratio_to_brax_ppo=None),
        _throughput("b", "raw", 600.0, date="2026-12-23"),
    ]
    table = tables.trainer_throughput(recs)
    assert "600" in table and "500" not in table and "400" not in table and "2026-12-23" in table
    phase = {**STAMP, "env": "ant", "n_envs": 4096, "rollout_length": 16, "samples": 1,
             "ppo_minibatches": 32, "sum_s": 1.0, "iteration_s": 0.9, "_file": "p.json",
             "phases_s": dict.fromkeys(tables.PHASES, 1 / 6)}  # fmt: skip
    dropped = {**phase, "label": "one loop (not kept)", "iteration_s": 0.5}
    table = tables.phase_profile([phase, dropped])
    assert "1000.00 / 900.00" in table and "500.00" not in table


def test_the_per_call_table_keeps_each_call_of_a_robot_apart():
    recs = [
        _throughput("a", "raw", 500.0),
        _throughput("a", "shared+pallas", 450.0, ratio_to_raw=0.9, ratio_to_brax_ppo=None),
        _throughput("b", "raw", 520.0, date="2026-12-23"),
        _throughput("b", "model-1+pallas", 416.0, ratio_to_raw=0.8, ratio_to_brax_ppo=None),
    ]
    rows = tables.throughput_per_call(recs).splitlines()[2:]
    assert len(rows) == 2
    assert "| 500 |" in rows[0] and "450 (0.90 ×, n/a)" in rows[0] and "416" not in rows[0]
    assert "2026-12-23" in rows[1] and "| 520 |" in rows[1] and "**416 (0.80 ×, n/a)**" in rows[1]
    assert "450" not in rows[1]


def test_a_target_holds_or_names_where_it_does_not():
    cells = {("ant", 1024): True, ("ant", 4096): False, ("halfcheetah", 4096): False}
    assert tables._holds(dict.fromkeys(cells, True)) == "**yes**"
    assert tables._holds(dict.fromkeys(cells, False)) == "**no**"
    assert tables._holds({**cells, ("ant", 65536): False}) == (
        "**yes** but Ant at 4,096 / 65,536 envs; HalfCheetah at 4,096 envs"
    )
    ratios = {("ant", 1024): 0.8, ("ant", 4096): 0.74, ("halfcheetah", 1024): 0.79}
    assert tables._by_count(ratios, ("ant", "halfcheetah")) == (
        "Ant 0.80 / 0.74 × at 1,024 / 4,096 envs, HalfCheetah 0.79 × at 1,024 envs"
    )


def test_brax_ppo_rows_show_the_latest_run_per_robot_and_size():
    rec = {**STAMP, "env": "halfcheetah", "physics": "brax", "solver_iterations": 4,
           "ls_iterations": 50, "n_envs": 16, "batch_size": 16, "num_minibatches": 4,
           "num_evals": 4, "steps_per_sec": 1000.0, "wall_steps_per_sec": 400.0,
           "first_eval_s": 90.0, "first_epoch_s": 30.25, "_file": "b.json"}  # fmt: skip
    newer = {**rec, "steps_per_sec": 1500.0, "first_eval_s": None, "date": "2026-12-24"}
    table = tables.brax_ppo([rec, newer])
    assert table.count("\n") == 3 and "1,500 | 400 | 30.2 s |" in table, table
    assert "HalfCheetah, brax physics (4 / 50), 16 envs, batch 16 × 4, 4 evals" in table


def test_the_physics_impl_trainer_table_pairs_warp_with_jax_of_its_own_call():
    """A Warp row's ratio is over the JAX row of the same call, robot, env count and method;
    a Warp row with XLA flags names them and is read against the flagless JAX row; a Warp row
    without a JAX row in its call has no row."""

    def rec(call, impl, rate, raw, flags="", env="ant"):
        return {**STAMP, "call": call, "env": env, "n_envs": 4096, "method": "shared+pallas",
                "physics_impl": impl, "steps_per_sec": rate, "raw_steps_per_sec": raw,
                "xla_flags": flags}  # fmt: skip

    recs = [rec(1, "jax", 100.0, 200.0), rec(1, "warp", 150.0, 400.0),
            rec(1, "warp", 160.0, 410.0, flags="--f=1"), rec(2, "warp", 999.0, 999.0),
            rec(2, "jax", 50.0, 60.0, env="hopper")]  # fmt: skip
    rows = tables.trainer_physics_impl(recs).splitlines()[2:]
    base = "| NVIDIA H100 80GB HBM3 | 0.11.2 | 2026-12-22 | Ant | 4,096 | MAPPO, pallas"
    assert rows == [
        f"{base} | 200 | 400 | 100 | 150 | 1.50 |",
        f"{base} (`--f=1`) | 200 | 410 | 100 | 160 | 1.60 |",
    ]


def test_readme_tables_writes_nothing_when_a_marker_is_missing(tmp_path):
    """A table whose markers a file lacks stops readme_tables.py before any file is written:
    the files keep their text (the other table is not written either)."""
    readme_tables = _load("readme_tables", "experiments", "readme_tables.py")
    doc = tmp_path / "doc.md"
    text = "a\n<!-- one:begin -->\nold\n<!-- one:end -->\nb\n"
    doc.write_text(text)
    specs = {"one": ("doc.md", lambda: "new\n"), "two": ("doc.md", lambda: "x\n")}
    with pytest.raises(SystemExit, match="no <!-- two:begin/end --> markers"):
        readme_tables.write_tables(str(tmp_path), specs)
    assert doc.read_text() == text
    readme_tables.write_tables(str(tmp_path), {"one": specs["one"]})
    assert doc.read_text() == text.replace("old", "new")
