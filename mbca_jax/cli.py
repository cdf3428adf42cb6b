"""The trainer's command line: one flag per `TrainConfig` field (its help from the field's
metadata), `--config FILE` under them, and the run's own switches (resume, devices, tracking).

`python -m mbca_jax.train` parses with `parse_args`; docs/GUIDE.md's flag table is `flag_table`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from collections.abc import Sequence
from typing import Any

from mbca_jax.config import RENAMED, TrainConfig
from mbca_jax.errors import ConfigError, OneLineParser

__all__ = ["build_parser", "parse_args", "flag_table", "old_spellings"]


def _partition_arg(s: str):
    s = s.strip()
    if s.startswith("["):
        try:
            v = json.loads(s)
        except json.JSONDecodeError as e:
            raise argparse.ArgumentTypeError(f"not valid JSON ({e.msg})") from None
        if not isinstance(v, list):
            raise argparse.ArgumentTypeError("a JSON partition is a list of lists of joint names")
        return tuple(tuple(g) if isinstance(g, list) else (g,) for g in v)
    if ";" in s or "," in s:  # "bthigh,bshin,bfoot;fthigh,fshin,ffoot"
        return tuple(tuple(x.strip() for x in g.split(",") if x.strip()) for g in s.split(";"))
    return s


def _hidden_arg(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in s.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _field_argument(f: dataclasses.Field, default: Any) -> dict[str, Any]:
    """argparse's keywords for TrainConfig field `f`: its type and its help with the default
    written in (argparse's own would all read None: the flags default to None, "not given")."""
    kw: dict[str, Any] = {"help": f.metadata["help"], "dest": f.name, "default": None}
    if isinstance(default, bool):
        kw["action"] = argparse.BooleanOptionalAction
    elif f.name == "partition":
        kw["type"] = _partition_arg
    elif isinstance(default, tuple):
        kw["type"] = _hidden_arg
    elif isinstance(default, int | float):
        kw["type"] = type(default)
    if isinstance(default, tuple):
        kw["help"] += f" (default: {','.join(map(str, default))})"
    elif default is not None and f.name != "partition":  # (--out says its default in words)
        kw["help"] += f" (default: {default})"
    return kw


def build_parser(prog: str = "python -m mbca_jax.train") -> argparse.ArgumentParser:
    """The trainer's parser: a flag per TrainConfig field (and its spelling before a rename,
    hidden), then --config, --resume and the run's own switches."""
    p = OneLineParser(
        prog=prog,
        description="Train decentralised actors on a multi-agent MJX robot with model-based "
        "semivalue credit assignment (MB-Shapley/Banzhaf/Loo), Q-Shapley or MAPPO.",
    )
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        kw = _field_argument(f, getattr(defaults, f.name))
        p.add_argument("--" + f.name.replace("_", "-"), **kw)
        old = next((o for o, n in RENAMED.items() if n == f.name), None)
        if old is not None:  # the spelling before the rename, for one release
            p.add_argument("--" + old.replace("_", "-"), **{**kw, "dest": f"_old_{old}",
                                                           "help": argparse.SUPPRESS})  # fmt: skip
    _run_arguments(p)
    return p


def _run_arguments(p: argparse.ArgumentParser) -> None:
    """--config, --resume and the switches of a run that are not TrainConfig fields."""
    from mbca_jax.run import config_file

    names = ", ".join(config_file.shipped())
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="a run file: TOML or JSON of these fields (flat or in [environment], [credit], "
        "[ppo], [run] tables; a run's own config.json is one), or a shipped config's name: "
        f"{names} (mbca_jax/configs/); flags given beside it override its values",
    )
    p.add_argument(
        "--resume",
        default=None,
        metavar="OUT",
        help="continue the run in OUT from its last checkpoint (its config.json is used; "
        "--total-steps may extend it, --fit-kernels may change how its fits' steps run)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        metavar="N",
        help="shard the seeds and envs over N devices (default: all visible devices that the "
        "seeds x envs batch divides over; results match one device at the same batch)",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (one process per host, cluster settings "
        "auto-detected, e.g. SLURM); --devices then counts the devices of every host",
    )
    p.add_argument(
        "--tensorboard",
        action="store_true",
        help="also write TensorBoard event files to OUT/tensorboard (tensorboard --logdir OUT)",
    )
    p.add_argument(
        "--wandb",
        default=None,
        metavar="PROJECT",
        help="also log the run to Weights & Biases project PROJECT (files under OUT/wandb; "
        "WANDB_MODE=offline keeps them on disk); needs the wandb extra: pip install -e '.[wandb]'",
    )


def flag_table() -> str:
    """Every flag of `python -m mbca_jax.train` as a markdown table (flag, default, what it
    does): the text of --help, for docs/GUIDE.md (`experiments/readme_tables.py` writes it)."""
    rows = ["| flag | default | what it does |", "|---|---|---|"]
    for action in build_parser()._actions:
        if not action.option_strings or action.dest == "help" or action.help == argparse.SUPPRESS:
            continue
        flag = " / ".join(f"`{o}`" for o in action.option_strings)
        field = next((f for f in dataclasses.fields(TrainConfig) if f.name == action.dest), None)
        default = "" if field is None else getattr(TrainConfig(), field.name)
        if isinstance(default, tuple):
            default = ",".join(map(str, default))
        text = (action.help or "").replace("|", "\\|").replace("\n", " ")
        text = re.sub(r" \(default: [^)]*\)$", "", text)
        rows.append(f"| {flag} | {'' if default is None else f'`{default}`'} | {text} |")
    return "\n".join(rows) + "\n"


def old_spellings(ns: argparse.Namespace) -> dict[str, Any]:
    """{old field name: value} of the flags given in their spelling before a rename
    (`config.RENAMED`; `build_parser` keeps each under the hidden dest `_old_<name>`)."""
    return {old: v for old in RENAMED if (v := getattr(ns, f"_old_{old}")) is not None}


def parse_args(
    argv: Sequence[str] | None = None, *, validate: bool = True
) -> tuple[TrainConfig, argparse.Namespace]:
    """Parses flags (over `--config FILE`'s fields) into a validated TrainConfig (exits with
    status 2 on a bad value). With
    `validate=False` the config is returned as given (the trainer's CLI validates it once,
    with `checked_env`, and trains on the robot that builds)."""
    from mbca_jax.run import config_file

    parser = build_parser()
    ns = parser.parse_args(argv)
    given = {
        f.name: getattr(ns, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(ns, f.name) is not None
    }
    for old, value in old_spellings(ns).items():  # with a deprecation line each
        new = RENAMED[old]
        old_flag, new_flag = ("--" + n.replace("_", "-") for n in (old, new))
        if new in given:
            parser.error(f"{old_flag} and {new_flag} are one flag: give {new_flag}")
        sys.stderr.write(f"{parser.prog}: warning: {old_flag} is now {new_flag} "
                         "(the old spelling goes in the next release)\n")  # fmt: skip
        given[new] = value
    try:
        if ns.config is not None:  # the file's fields, the flags given over them
            given = {**config_file.load_fields(ns.config), **given}
        cfg = TrainConfig(**given)
        if validate:
            cfg.validate()
    except ConfigError as e:
        parser.error(str(e))
    return cfg, ns
