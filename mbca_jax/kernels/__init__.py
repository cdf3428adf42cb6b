"""Pallas kernels of the actors' and critic's optimizer steps (`--fit-kernels pallas`) and the
one place that decides which steps a run uses."""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["FIT_KERNELS", "PALLAS_ROWS", "resolve"]

FIT_KERNELS = ("auto", "xla", "pallas")  # how the actors' and critic's optimizer steps run
PALLAS_ROWS = 16  # the Pallas fit kernels' PPO minibatches: a multiple of this many transitions


def resolve(cfg: Any, backend: str, device_count: int) -> Any:
    """`cfg` with `fit_kernels` as it runs where JAX's default backend is `backend` with
    `device_count` devices visible: "auto" becomes pallas on a single GPU where the PPO
    minibatches are a multiple of `PALLAS_ROWS` transitions (the kernels' row blocks), xla
    otherwise (several devices: GSPMD does not partition the kernels); xla and pallas stay."""
    if cfg.fit_kernels != "auto":
        return cfg
    fits = cfg.ppo_minibatch_size % PALLAS_ROWS == 0
    pallas = backend == "gpu" and device_count == 1 and fits
    return dataclasses.replace(cfg, fit_kernels="pallas" if pallas else "xla")
