"""Work beside other work on a GPU: a function as an async computation on a stream of its own.

XLA runs one program's kernels on one stream, one after another. A computation annotated for
another stream (`jax.experimental.compute_on`, XLA's stream annotation) runs beside the ones it
does not depend on, and the first consumer of its outputs waits for it. Off a GPU the
annotation is ignored: the same computation, in the program's order.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import jax
from jax.experimental import compute_on as _compute_on

__all__ = ["beside"]


def beside(fn: Callable, stream: int = 1) -> Callable:
    """`fn` (positional pytree arguments -> pytree) as an async computation on GPU stream
    `stream` (1, 2, ...; the program's own kernels run on stream 0)."""
    if stream < 1:
        raise ValueError(f"stream must be >= 1 (0 is the program's own), got {stream}")
    compute_type = f"gpu_stream:{stream}"
    first = next(iter(inspect.signature(_compute_on.compute_on).parameters))
    if first == "compute_type":  # the context manager: the jitted call inside it is annotated
        try:
            with _compute_on.compute_on(compute_type):
                pass
        except ValueError:  # jax versions that name streams "stream:N"
            compute_type = f"stream:{stream}"
        jitted = jax.jit(fn)

        def run(*args):
            with _compute_on.compute_on(compute_type):
                return jitted(*args)

        return run
    # jax versions where compute_on wraps a function
    wrap = getattr(_compute_on, "compute_on2", _compute_on.compute_on)
    kwargs = {"compute_type": compute_type}
    if "out_memory_spaces" in inspect.signature(wrap).parameters:
        kwargs["out_memory_spaces"] = jax.memory.Space.Device
    return wrap(fn, **kwargs)
