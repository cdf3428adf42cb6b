"""XLA's CPU backend at its lowest optimisation level for the test processes (conftest.py) and
for recording the golden references (golden/record.py), so both build the same programs.

Compiling dominates the suite: at --xla_backend_optimization_level=0 (XLA's default is 3) a
TINY trainer chunk compiles in ~20 s instead of ~35 s on a 2-core CPU, and runs slower. It
must be set before JAX creates its backend; the subprocesses the tests start inherit it.
XLA_FLAGS that already name a level are left alone.
"""

from mbca_jax.run.xla_flags import add_flag

OPT_FLAG = "--xla_backend_optimization_level"
# XLA's default level, for programs that execute far more than they compile (test_train's
# LEARN runs, through jax.jit's compiler_options): the programs users run.
FULL_OPT = {"xla_backend_optimization_level": 3}


def lowest_opt_level() -> None:
    add_flag(OPT_FLAG, "0")


def users_flags(flags: str) -> str:
    """`flags` (an XLA_FLAGS value) without the optimisation level: a subprocess that must run
    what users run (the README demo) compiles at XLA's default."""
    return " ".join(f for f in flags.split() if not f.startswith(OPT_FLAG))
