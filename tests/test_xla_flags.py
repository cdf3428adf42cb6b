"""mbca_jax.run.xla_flags: the flags the package's programs set for their own process, and none
set on import."""

import subprocess
import sys

from mbca_jax.run import xla_flags


def test_for_this_process_turns_the_cpu_scheduler_off_and_keeps_what_the_user_gave():
    env = {}
    xla_flags.for_this_process(env)
    assert env["XLA_FLAGS"] == f"{xla_flags.CPU_SCHEDULER_FLAG}=false"
    env = {"XLA_FLAGS": "--a=1"}
    xla_flags.for_this_process(env)
    assert env["XLA_FLAGS"] == f"--a=1 {xla_flags.CPU_SCHEDULER_FLAG}=false"
    mine = {"XLA_FLAGS": f"{xla_flags.CPU_SCHEDULER_FLAG}=true"}
    xla_flags.for_this_process(mine)
    assert mine["XLA_FLAGS"] == f"{xla_flags.CPU_SCHEDULER_FLAG}=true"  # the user's value
    keep = {xla_flags.KEEP_ENV: "1"}
    xla_flags.for_this_process(keep)
    assert "XLA_FLAGS" not in keep
    assert not xla_flags.add_flag("--a", "2", {"XLA_FLAGS": "--a=1"})


_IMPORT_ALL = """
import os, pkgutil, importlib
import mbca_jax
names = [m.name for m in pkgutil.walk_packages(mbca_jax.__path__, "mbca_jax.")]
for name in names:
    if name.rsplit(".", 1)[-1] != "__main__":
        importlib.import_module(name)
print(len(names), os.environ.get("XLA_FLAGS"))
"""


def test_importing_every_module_sets_no_xla_flag():
    env = {"PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", _IMPORT_ALL], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    count, flags = out.stdout.split()[-2:]
    assert int(count) > 20 and flags == "None", out.stdout
