"""The name of the machine a measurement ran on, for results files and plot titles."""

from __future__ import annotations

import platform

import jax

__all__ = ["card_name", "cpu_model"]


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name from `cpuinfo` (e.g. "AMD EPYC"), else `platform.processor()`,
    else "unknown"."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def card_name() -> str:
    """The accelerator's name (`device_kind`, e.g. "NVIDIA H200"), or "cpu: <CPU model>" when
    JAX runs on the CPU."""
    dev = jax.devices()[0]
    return dev.device_kind if dev.platform != "cpu" else f"cpu: {cpu_model()}"
