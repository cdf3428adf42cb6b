"""Test setup: XLA's CPU backend at its lowest optimisation level, and JAX's persistent
compilation cache, so repeated compiles of the same jitted function (across test modules and
runs) are read from disk."""

import os

# Compiling dominates the suite: at --xla_backend_optimization_level=0 (XLA's default is 3) a
# TINY trainer chunk compiles in ~20 s instead of ~35 s on a 2-core CPU, and runs slower. Set
# before JAX creates its backend, so every test process and the subprocesses they start
# inherit it. The learning runs, which execute far more than they compile, build their
# programs at level 3 through `compiler_options` (test_train.FULL_OPT), so they are the same
# programs as outside the tests. XLA_FLAGS that already name a level are left alone.
OPT_FLAG = "--xla_backend_optimization_level"
if OPT_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {OPT_FLAG}=0".strip()

from mbca_jax.cache import enable_compile_cache  # noqa: E402

_CACHE = os.environ.get(
    "MBCA_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
enable_compile_cache(_CACHE, min_compile_time_s=0.0, min_entry_size_bytes=-1, override=True)

# `python -m pytest` runs the files on 2 workers (pytest-xdist, `--dist loadfile`: each file's
# module-level trainers stay in one process; a worker takes the next file when it is down to
# two pending tests) in this order, so the longest files start first and the two workers
# finish close together: test_train.py (most compiles; the others reuse its TINY programs
# through the compilation cache) on one, test_learning.py (HalfCheetah's learning runs) on the
# other, then test_parallel.py (a 4-device subprocess), test_views.py and test_robust.py.
_FIRST = (
    "test_train.py",
    "test_learning.py",
    "test_parallel.py",
    "test_views.py",
    "test_robust.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(_FIRST)))  # stable within a rank
