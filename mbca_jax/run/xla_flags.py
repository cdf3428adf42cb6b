"""XLA flags that the package's programs set for their own process, never on import.

XLA:CPU (jaxlib 0.10) deadlocks on MJX Ant stepped under vmap at a few hundred envs: every
thread parks and the first result never arrives (docs/GUIDE.md gives the sizes). Its concurrency-optimised scheduler
is the cause; without it the same programs run at the same speed, while
--xla_cpu_multi_thread_eigen=false does not help (docs/GUIDE.md, Implementation notes). XLA
reads XLA_FLAGS when JAX creates its first backend, so a program calls `for_this_process()`
before its first JAX computation: every command line of the package and its scripts does.
A library user stepping Ant on a CPU at many envs calls it the same way, or sets the flag.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

__all__ = ["CPU_SCHEDULER_FLAG", "KEEP_ENV", "add_flag", "for_this_process"]

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
KEEP_ENV = "MBCA_JAX_KEEP_XLA_FLAGS"  # set to 1: XLA_FLAGS is left as it is


def add_flag(flag: str, value: str, environ: MutableMapping[str, str] | None = None) -> bool:
    """Appends `flag=value` to `environ`'s XLA_FLAGS (default os.environ) unless the flag is
    already named there (a value the user gave is kept); whether it was added."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if flag in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {flag}={value}".strip()
    return True


def for_this_process(environ: MutableMapping[str, str] | None = None) -> None:
    """The flags the package's programs run with (the CPU scheduler off), unless
    MBCA_JAX_KEEP_XLA_FLAGS is set; call before the first JAX computation."""
    environ = os.environ if environ is None else environ
    if not environ.get(KEEP_ENV):
        add_flag(CPU_SCHEDULER_FLAG, "false", environ)
