"""Test setup: JAX's persistent compilation cache, so repeated compiles of the same
jitted function (across test modules and runs) are read from disk."""

import os

from mbca_jax.cache import enable_compile_cache

_CACHE = os.environ.get(
    "MBCA_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
enable_compile_cache(_CACHE, min_compile_time_s=0.0, min_entry_size_bytes=-1, override=True)
