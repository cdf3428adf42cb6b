"""Records the trainer's reference outputs that tests/test_golden.py compares against.

    python tests/golden/record.py [CASE ...]   # rewrites tests/golden/trainer_<case>.json

Each file holds one configuration (tests/test_train.py's TINY shapes, one credit mode or
option), the non-timing fields of every metrics.jsonl record of `train.run` on it, and the
final actor parameters of every seed, from programs compiled at XLA's optimisation level 0 as
the tests compile them (compile_flags.py). Record them from code whose behaviour is the reference:
a change meant to keep behaviour (a refactor) must leave them matching; a change meant to alter
it re-records them in the same commit and says why.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile

import jax
import numpy as np
from flax import serialization

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tests/ (for test_train's TINY)

from compile_flags import lowest_opt_level  # noqa: E402

lowest_opt_level()  # the tests' programs (compile_flags.py), before JAX creates its backend
from test_train import TIMING_FIELDS, TINY  # noqa: E402

from mbca_jax import train  # noqa: E402

# label -> TrainConfig fields over TINY (every credit mode, and each option beyond the paper)
CASES: dict[str, dict] = {
    "model": dict(credit="model"),
    "q": dict(credit="q"),
    "shared": dict(credit="shared"),
    "model_default_mean": dict(credit="model", default_action="mean"),
    "model_horizon3": dict(credit="model", credit_horizon=3),
    "model_banzhaf_lambda_shared_trace": dict(
        credit="model", semivalue="banzhaf", credit_lambda=0.9, credit_trace="shared"
    ),
    "model_credit_on_gae": dict(credit="model", credit_share_beta=1.0),
    "model_loo_observed_grand_termination_warmup_ctrl_fixed_std": dict(
        credit="model",
        semivalue="loo",
        credit_grand="observed",
        credit_termination="model",
        actor_warmup_iterations=1,
        ctrl_cost_scale=0.5,
        fixed_std=True,
    ),
}


def case_config(label: str) -> train.TrainConfig:
    return dataclasses.replace(TINY, **CASES[label])


def outputs(cfg: train.TrainConfig) -> dict:
    """Non-timing metrics records and final actor leaves of `train.run(cfg)`."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        assert train.run(cfg, out, quiet=True)["status"] == "completed"
        with open(os.path.join(out, "metrics.jsonl")) as f:
            records = [json.loads(line) for line in f if line.strip()]
        with open(os.path.join(out, "actors.msgpack"), "rb") as f:
            actors = serialization.msgpack_restore(f.read())["actor"]
    records = [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in records]
    leaves = [np.asarray(x, np.float64).ravel().tolist() for x in jax.tree.leaves(actors)]
    return {"records": records, "actor_leaves": leaves}


def path(label: str) -> str:
    return os.path.join(HERE, f"trainer_{label}.json")


def main() -> None:
    labels = sys.argv[1:] or list(CASES)  # or only the cases named
    for label in labels:
        cfg = case_config(label)
        rec = {"config": cfg.to_json(), **outputs(cfg)}
        with open(path(label), "w") as f:
            json.dump(rec, f)
        print(f"{path(label)}: {len(rec['records'])} records")


if __name__ == "__main__":
    main()
