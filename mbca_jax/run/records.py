"""The JSON result files of benchmarks/ and experiments/: a list of records, rewritten whole
after each measurement so a killed run keeps what it has."""

from __future__ import annotations

import json
import os
import time
from typing import Any

import jax


def load(path: str) -> list[dict[str, Any]]:
    """The records in `path` ([] when it does not exist)."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return json.load(f)


def save(path: str, records: list[dict[str, Any]]) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(records, f, indent=1)


def stamp(card: str) -> dict[str, str]:
    """The fields every record starts with: the machine, jax's version, the date."""
    return {"card": card, "jax": jax.__version__, "date": time.strftime("%Y-%m-%d")}
