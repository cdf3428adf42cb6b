"""JAX's persistent compilation cache for the command-line tools.

A second run of the same configuration (or a resume) then loads its compiled programs from
disk instead of compiling again (on CPU ~30-60 s per program). The cache lives in
`$MBCA_JAX_CACHE` (default `~/.cache/mbca_jax/xla`); `MBCA_JAX_CACHE=` (empty) turns it off,
and a cache already chosen through JAX's own `JAX_COMPILATION_CACHE_DIR` is left alone.
"""

from __future__ import annotations

import os

import jax

__all__ = ["enable_compile_cache"]


def enable_compile_cache() -> str | None:
    """Turns the persistent cache on (see the module docstring); returns its directory."""
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = os.environ.get(
        "MBCA_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "mbca_jax", "xla")
    )
    if not path:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
