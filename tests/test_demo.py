"""The README's first command, `python -m mbca_jax.train --env halfcheetah --semivalue shapley`,
visibly learns: the return it prints rises clearly over the run, for several base seeds.

Slow (one run is the whole demo, ~3 min on 2 CPU cores), so it is left out of the default
suite; run it with `python -m pytest -m slow tests/test_demo.py -n 0`.

The printed return of a chunk is the mean over the run's seeds of the episodes that chunk
finished (`metrics.jsonl`'s `episode_return`). "Rises clearly" is the mean of the last 10
chunks' returns against the mean of the first 3 chunks that finished episodes. Measured on a
2-core AMD EPYC (the demo's defaults, base seeds 0, 1, 2): -253 -> +448, -212 -> +406,
-244 -> +282 (rises of 701, 618, 526). Per seed, last 10 chunks: 893 and 4, 609 and 204,
-72 and 637: one seed in a pair may barely move at this length, so the margin is set for a pair
whose other seed learns. The CPU defaults before
(16 envs x 64 steps, 1 seed, 0.2 M steps) went -235 -> -193 on this machine.
"""

import dataclasses

import numpy as np
import pytest

from mbca_jax import train
from mbca_jax.config import TrainConfig
from mbca_jax.runs import read_metrics

DEMO = TrainConfig(env="halfcheetah", semivalue="shapley")  # the CLI's defaults
MIN_RISE = 200.0  # printed return, last 10 chunks over the first 3 with episodes


def printed_returns(out: str) -> list[float]:
    """The return each chunk's progress line printed (chunks that finished episodes)."""
    return [r["episode_return"] for r in read_metrics(out) if r["episode_return"] is not None]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_readme_demo_visibly_learns(seed, tmp_path):
    out = str(tmp_path / "demo")
    assert train.run(dataclasses.replace(DEMO, seed=seed), out, quiet=True)["status"] == (
        "completed"
    )
    ret = printed_returns(out)
    assert len(ret) >= 20, ret
    first, last = float(np.mean(ret[:3])), float(np.mean(ret[-10:]))
    assert last - first > MIN_RISE, (first, last, np.round(ret))
