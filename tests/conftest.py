"""Test setup: JAX's persistent compilation cache, so repeated compiles of the same
jitted function (across test modules and runs) are read from disk."""

import os

import jax

_CACHE = os.environ.get(
    "MBCA_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
