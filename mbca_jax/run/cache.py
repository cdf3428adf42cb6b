"""JAX's persistent compilation cache, set up in one place for the CLIs, benchmarks and tests.

A second run of the same configuration (or a resume) then loads its compiled programs from
disk instead of compiling again (on a CPU, compiling is most of a short run's time). The CLIs use
`$MBCA_JAX_CACHE` (default `~/.cache/mbca_jax/xla`); `MBCA_JAX_CACHE=` (empty) turns it off,
and a cache already chosen through JAX's own `JAX_COMPILATION_CACHE_DIR` is left alone.
"""

from __future__ import annotations

import os

import jax

__all__ = ["default_cache_dir", "enable_compile_cache"]


def default_cache_dir() -> str | None:
    """`$MBCA_JAX_CACHE`, else `~/.cache/mbca_jax/xla`; None when `MBCA_JAX_CACHE` is empty."""
    path = os.environ.get(
        "MBCA_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "mbca_jax", "xla")
    )
    return path or None


def enable_compile_cache(
    path: str | None = None,
    *,
    min_compile_time_s: float = 1.0,
    min_entry_size_bytes: int | None = None,
    override: bool = False,
) -> str | None:
    """Turns the persistent cache on and returns its directory (None: left off).

    Args:
      path: the cache directory; None means `default_cache_dir()`.
      min_compile_time_s: programs that compiled faster than this are not stored (0: all).
      min_entry_size_bytes: programs smaller than this are not stored (-1 or 0: all);
        None keeps JAX's default.
      override: replace a directory JAX already has (from `JAX_COMPILATION_CACHE_DIR` or an
        earlier call); by default that one is kept and returned.
    """
    if jax.config.jax_compilation_cache_dir and not override:
        return jax.config.jax_compilation_cache_dir
    path = path if path is not None else default_cache_dir()
    if not path:
        return None
    settings: list[tuple[str, object]] = [
        ("jax_compilation_cache_dir", path),
        ("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s)),
    ]
    if min_entry_size_bytes is not None:
        settings.append(("jax_persistent_cache_min_entry_size_bytes", int(min_entry_size_bytes)))
    for name, value in settings:
        try:
            jax.config.update(name, value)
        except (AttributeError, KeyError, ValueError) as e:  # another jax: run uncached
            print(f"compilation cache: {name} not set ({e!r})", flush=True)
    return path
