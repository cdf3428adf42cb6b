"""Run files: a TrainConfig as TOML or JSON (`python -m mbca_jax.train --config FILE`).

A file holds TrainConfig's fields by name, flat or in tables named by the field groups
(`[environment]`, `[credit]`, `[ppo]`, `[run]`); a run's own `config.json` is one. FILE is a
path, or the name of a configuration shipped in the package (`mbca_jax/configs/NAME.toml`,
listed by `shipped()`). Unknown fields and values of the wrong type raise `ConfigError`
naming the file and the field, as a bad flag does.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from typing import Any

from mbca_jax.config import FIELD_GROUPS, ConfigError, TrainConfig, renamed

__all__ = ["CONFIG_DIR", "shipped", "resolve", "load_fields"]

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
_FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}
_DEFAULTS = TrainConfig()


def shipped() -> dict[str, str]:
    """The package's configurations: name -> the first line of its description."""
    out = {}
    for name in sorted(os.listdir(CONFIG_DIR)):
        if name.endswith(".toml"):
            with open(os.path.join(CONFIG_DIR, name)) as f:
                first = f.readline().lstrip("# ").strip()
            out[name[: -len(".toml")]] = first
    return out


def resolve(path: str) -> str:
    """`path` itself where it is a file, else the shipped configuration of that name."""
    if os.path.isfile(path):
        return path
    own = os.path.join(CONFIG_DIR, f"{path}.toml")
    if os.path.isfile(own):
        return own
    names = ", ".join(shipped())
    raise ConfigError("--config", f"{path}: no such file, nor a shipped config ({names})")


def _read(path: str) -> dict[str, Any]:
    with open(path, "rb") as f:
        raw = f.read()
    try:
        if path.endswith(".json"):
            return json.loads(raw)
        return tomllib.loads(raw.decode())
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError("--config", f"{path}: not valid {_kind(path)} ({e})") from None


def _kind(path: str) -> str:
    return "JSON" if path.endswith(".json") else "TOML"


def _flat(path: str, data: Any) -> dict[str, Any]:
    """Top-level fields, with the group tables' fields lifted out of them."""
    if not isinstance(data, dict):
        raise ConfigError("--config", f"{path}: expected a table of TrainConfig fields")
    out: dict[str, Any] = {}
    for key, value in renamed(data, path).items():
        if key in FIELD_GROUPS and isinstance(value, dict):
            value = renamed(value, path)
            unknown = sorted(set(value) - set(FIELD_GROUPS[key]))
            if unknown:
                raise ConfigError("--config", f"{path}: [{key}] has no fields {unknown}")
            out.update(value)
        else:
            out[key] = value
    unknown = sorted(set(out) - set(_FIELDS))
    if unknown:
        raise ConfigError("--config", f"{path}: unknown fields {unknown}")
    return out


def _typed(path: str, name: str, value: Any) -> Any:
    """`value` as field `name` holds it (lists as tuples), or ConfigError."""
    default = getattr(_DEFAULTS, name)
    flag = "--" + name.replace("_", "-")
    bad = lambda want: ConfigError(flag, f"{path}: {name} must be {want}, got {value!r}")
    if name == "partition":
        if value is None or isinstance(value, str):
            return value
        if isinstance(value, list) and all(
            isinstance(g, list) and all(isinstance(j, str) for j in g) for g in value
        ):
            return tuple(tuple(g) for g in value)
        raise bad("a preset name or a list of lists of joint names")
    if name == "out":
        if value is None or isinstance(value, str):
            return value
        raise bad("a path")
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise bad("true or false")
    if isinstance(default, tuple):
        if isinstance(value, list) and all(
            isinstance(x, int) and not isinstance(x, bool) for x in value
        ):
            return tuple(value)
        raise bad("a list of integers")
    if isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad("an integer")
    if isinstance(default, float):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise bad("a number")
    if isinstance(value, str):
        return value
    raise bad("a string")


def load_fields(path: str) -> dict[str, Any]:
    """The TrainConfig fields of run file `path` (or of a shipped config's name), typed."""
    path = resolve(path)
    return {k: _typed(path, k, v) for k, v in _flat(path, _read(path)).items()}
