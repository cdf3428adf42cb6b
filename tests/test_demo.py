"""The README's first command, `python -m mbca_jax.train --env halfcheetah --semivalue shapley`,
visibly learns: the return it prints rises clearly over the run, for several base seeds and
under two kinds of CPU code generation.

Slow (one run is the whole demo, ~3 min on 2 CPU cores; 6 runs here), so it is left out of the
default suite; run it with `python -m pytest -m slow tests/test_demo.py -n 0`.

The printed return of a chunk is the mean over the run's seeds of the episodes that chunk
finished (`metrics.jsonl`'s `episode_return`). "Rises clearly" is the mean of the last 10
chunks' returns against the mean of the first 3 chunks that finished episodes.

Another CPU type rounds floats differently, and over a few hundred iterations with contacts that
gives another run. Most of that difference is XLA's CPU code generation, which follows the
vector instructions the CPU has, so each base seed runs twice: as XLA compiles for this CPU, and
limited to AVX2 (`XLA_FLAGS=--xla_cpu_max_isa=AVX2`: 256-bit vectors, as on an AMD EPYC before
Zen 4 or an Intel CPU without AVX-512), each as the README's command in a subprocess, because
XLA reads its flags once. On a CPU without AVX-512 the two coincide. Measured on a 2-core AMD
EPYC with AVX-512 (family 26), rise of the printed return (last 10 chunks over the first 3
with episodes), base seeds 0, 1, 2:

    409,600 steps (the demo):  this CPU's code 957, 705, 994;  AVX2 1250, 460, 977
    307,200 steps (before):    this CPU's code 906, 462, 748;  AVX2  749, 203, 665

so at 307,200 steps one AVX2 pair barely passed (one seed of a pair may barely move at this
length); the margin is set for a pair whose other seed learns.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from compile_flags import users_flags

from mbca_jax.views.loading import read_metrics

README_COMMAND = ("-m", "mbca_jax.train", "--env", "halfcheetah", "--semivalue", "shapley")
MIN_RISE = 200.0  # printed return, last 10 chunks over the first 3 with episodes
CODEGEN = {"this-cpu": None, "avx2": "AVX2"}  # --xla_cpu_max_isa (None: XLA's own choice)


def printed_returns(out: str) -> list[float]:
    """The return each chunk's progress line printed (chunks that finished episodes)."""
    return [r["episode_return"] for r in read_metrics(out) if r["episode_return"] is not None]


def run_demo(seed: int, out: str, max_isa: str | None) -> None:
    """The README's command with `--seed seed --out out`, in a subprocess (XLA reads its flags
    once per process) whose XLA compiles for `max_isa` at its default optimisation level."""
    env = {**os.environ, "XLA_FLAGS": users_flags(os.environ.get("XLA_FLAGS", ""))}
    if max_isa is not None:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_cpu_max_isa={max_isa}".strip()
    args = [*README_COMMAND, "--seed", str(seed), "--out", out, "--quiet"]
    subprocess.run([sys.executable, *args], env=env, check=True, timeout=1800)


@pytest.mark.slow
@pytest.mark.parametrize("codegen", list(CODEGEN))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_readme_demo_visibly_learns(seed, codegen, tmp_path):
    out = str(tmp_path / "demo")
    run_demo(seed, out, CODEGEN[codegen])
    ret = printed_returns(out)
    assert len(ret) >= 20, ret
    first, last = float(np.mean(ret[:3])), float(np.mean(ret[-10:]))
    assert last - first > MIN_RISE, (first, last, np.round(ret))
