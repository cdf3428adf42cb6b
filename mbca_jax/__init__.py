"""mbca_jax: multi-agent model-based credit assignment for MJX locomotion, in JAX."""

import os as _os

__version__ = "0.1.0"

# XLA:CPU (jaxlib 0.10) deadlocks on MJX Ant stepped under vmap at >= ~384 envs: every thread
# parks and the first result never arrives (300 envs run; tests/test_envs.py has the case).
# Its concurrency-optimised scheduler is the cause: without it the same programs run at the
# same speed (Ant 7.5 k env-steps/s at 64 and 512 envs on 2 cores), while
# --xla_cpu_multi_thread_eigen=false does not help. XLA reads XLA_FLAGS when JAX creates
# its first backend, so this works when mbca_jax is imported before any JAX computation.
# MBCA_JAX_KEEP_XLA_FLAGS=1 leaves XLA_FLAGS alone; a value the user gave is never replaced.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if not _os.environ.get("MBCA_JAX_KEEP_XLA_FLAGS") and _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=false").strip()
