"""The trainer's outputs against recorded references (tests/golden/, made by
tests/golden/record.py): every credit mode and option beyond the paper, same config and seed
-> the same metrics.jsonl (timings aside) and the same final actors. A refactor of the trainer
must keep these passing.

The references are the programs the tests compile (XLA's optimisation level 0,
compile_flags.py), recorded on one CPU type (a 2-core AMD EPYC, Zen 3). Another CPU rounds
floats differently (XLA's CPU code generation), which a few training iterations with contacts
amplify, so values are compared to a relative 2e-3 (absolute 1e-4) rather than bit for bit:
compiled for AVX instead of AVX2 on that machine, every case stays inside (the actors move by
at most 1.4e-5), while the same programs at XLA's default level 3 part from these by up to 7 %
in two cases (model_default_mean, model_banzhaf_lambda_shared_trace), so the level is part of
the reference. The episode returns are compared to a relative 1e-2: they average the few
episodes that finished in a chunk, so an episode that ends one step apart moves them in a jump.
A behavioural change (another key split, a term dropped or added) moves them far more, and
moves the losses and actors too.
"""

import dataclasses
import json

import numpy as np
import pytest
from golden.record import CASES, case_config, outputs, path

from mbca_jax.config import TrainConfig

RTOL, ATOL = 2e-3, 1e-4
EPISODE_RTOL = 1e-2
EPISODE_FIELDS = ("episode_return", "episode_return_per_seed")


def _close(a, b, rtol: float = RTOL) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y, rtol) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool | str) or isinstance(b, bool | str):
        return a == b
    return bool(np.isclose(a, b, rtol=rtol, atol=ATOL, equal_nan=True))


def _rtol(key: str) -> float:
    return EPISODE_RTOL if key in EPISODE_FIELDS else RTOL


def _reference(label: str) -> dict:
    with open(path(label)) as f:
        ref = json.load(f)
    # (a recorded config.json still loads: fields added since take their defaults)
    assert TrainConfig.from_json(ref["config"]) == case_config(label), (
        "the case changed: re-record (record.py)"
    )
    return ref


@pytest.mark.parametrize("label", list(CASES))
def test_trainer_matches_its_recorded_outputs(label):
    _assert_matches(outputs(case_config(label)), _reference(label), label)


def test_pallas_fit_kernels_keep_the_recorded_outputs():
    """--fit-kernels pallas (fused_actor_step and fused_critic_step, interpret mode here) in
    the whole trainer: the recorded outputs of XLA's steps, to the same tolerances."""
    cfg = dataclasses.replace(case_config("model"), fit_kernels="pallas")
    _assert_matches(outputs(cfg), _reference("model"), "model, pallas fit kernels")


def _assert_matches(got: dict, ref: dict, label: str) -> None:
    assert len(got["records"]) == len(ref["records"])
    for i, (g, r) in enumerate(zip(got["records"], ref["records"], strict=True)):
        assert set(g) == set(r), (i, sorted(set(g) ^ set(r)))
        bad = {k: (g[k], r[k]) for k in r if not _close(g[k], r[k], _rtol(k))}
        assert not bad, (label, i, bad)
    for j, (g, r) in enumerate(zip(got["actor_leaves"], ref["actor_leaves"], strict=True)):
        np.testing.assert_allclose(g, r, rtol=RTOL, atol=ATOL, err_msg=f"{label} actor leaf {j}")
