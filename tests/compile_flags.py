"""XLA's CPU backend at its lowest optimisation level for the test processes (conftest.py) and
for recording the golden references (golden/record.py), so both build the same programs.

Compiling dominates the suite: at --xla_backend_optimization_level=0 (XLA's default is 3) a
TINY trainer chunk compiles in ~20 s instead of ~35 s on a 2-core CPU, and runs slower. It
must be set before JAX creates its backend; the subprocesses the tests start inherit it.
XLA_FLAGS that already name a level are left alone.
"""

from mbca_jax.run.xla_flags import add_flag

OPT_FLAG = "--xla_backend_optimization_level"
# The learning runs' trainer chunk (test_train's train_chunks, through jax.jit's
# compiler_options): it executes far more than it compiles. Level 1 runs it as fast as XLA's
# default level 3 and compiles it in three quarters of the time (LEARN's MB-Shapley chunk on a
# 2-core AMD EPYC: 47 s against 62 s, 3.1 s against 5.7 s a chunk, beside another job; at
# level 0 MAPPO's chunk ran 9.1 s against level 1's 2.4 s). Their init_seeds runs once and
# compiles at the suite's level 0 (MB-Shapley's: 4.8 s against 17.2 s at level 3).
LEARN_OPT = {"xla_backend_optimization_level": 1}


def lowest_opt_level() -> None:
    add_flag(OPT_FLAG, "0")


def users_flags(flags: str) -> str:
    """`flags` (an XLA_FLAGS value) without the optimisation level: a subprocess that must run
    what users run (the README demo) compiles at XLA's default."""
    return " ".join(f for f in flags.split() if not f.startswith(OPT_FLAG))
