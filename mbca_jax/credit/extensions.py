"""Credit as a type and a tuple of extensions, composed optax-style.

A run's credit is a base, `Paper` (MB-*, the semivalues of the learned one-step model), `Q`
(Q-Shapley) or `Shared` (MAPPO), and a tuple of `Extension`s, each a small frozen dataclass
that checks itself against the base and the others (`check`) and applies itself to the credit
(`data`, `model_game`, `game`, `advantage`). The paper's method is `Paper` with no extension.

    base, extensions = from_config(cfg)      # validated; ConfigError naming the flag
    needs = data_needs(extensions)           # what the iteration derives for the credit

`credit_modes.make` composes them into the trainer's `CreditMode`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

from mbca_jax.errors import ConfigError

__all__ = [
    "Paper", "Q", "Shared", "Extension", "Horizon", "PredictedTermination", "RewardOnly",
    "MeanDefault", "ObservedGrand", "Trace", "OnGae", "Control", "DataNeeds", "ModelGame",
    "from_config", "data_needs", "base_of", "BASES",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Paper:
    """The paper's credit: each agent's semivalue of v(C) = f_r(s, ã) + γ V(s + f_s(s, ã))."""

    name: ClassVar[str] = "model"
    fits_model: ClassVar[bool] = True  # learns f_s and f_r each iteration
    values_coalitions: ClassVar[bool] = True  # a semivalue of coalition values
    game_name: ClassVar[str] = "model coalition values f_r + γV(s + f_s)"

    @staticmethod
    def learned_hidden(cfg: Any) -> tuple[int, ...]:
        """Hidden widths of what it learns (f_s, then f_r)."""
        return tuple(cfg.dynamics_hidden) + tuple(cfg.reward_hidden)

    @staticmethod
    def fit_schedule(cfg: Any) -> tuple[int, int]:
        """(epochs, minibatches per epoch) of its fit each iteration."""
        return cfg.model_epochs, cfg.model_minibatches

    @staticmethod
    def label(semivalue_name: str, samples: int) -> str:
        return f"MB-{semivalue_name} ({'exact' if samples == 0 else f'm{samples}'})"


@dataclasses.dataclass(frozen=True)
class Q:
    """Q-Shapley: the semivalue of v(C) = Q(s, ã), a model-free Q critic, fitted with the
    critic's own schedule (as many optimizer steps as V)."""

    name: ClassVar[str] = "q"
    fits_model: ClassVar[bool] = False
    values_coalitions: ClassVar[bool] = True
    game_name: ClassVar[str] = "Q coalition values"

    @staticmethod
    def learned_hidden(cfg: Any) -> tuple[int, ...]:
        return tuple(cfg.q_hidden)

    @staticmethod
    def fit_schedule(cfg: Any) -> tuple[int, int]:
        return cfg.critic_epochs, cfg.ppo_minibatches

    @staticmethod
    def label(semivalue_name: str, samples: int) -> str:
        return f"Q-{semivalue_name}"


@dataclasses.dataclass(frozen=True)
class Shared:
    """MAPPO: every agent gets the shared GAE advantage."""

    name: ClassVar[str] = "shared"
    fits_model: ClassVar[bool] = False
    values_coalitions: ClassVar[bool] = False
    game_name: ClassVar[str] = ""

    @staticmethod
    def learned_hidden(cfg: Any) -> tuple[int, ...]:
        return ()

    @staticmethod
    def fit_schedule(cfg: Any) -> tuple[int, int]:
        return 0, 0

    @staticmethod
    def label(semivalue_name: str, samples: int) -> str:
        return "MAPPO"


Base = Paper | Q | Shared
BASES = {b.name: b for b in (Paper, Q, Shared)}


def base_of(credit: str) -> Base:
    """The base of a `--credit` value (model, q, shared)."""
    return BASES[credit]()


class DataNeeds(NamedTuple):
    """What the iteration derives for the credit beyond the paper's (`algorithm.prepare`)."""

    trace_lambda: float = 0.0  # > 0: the observed λ-trace (Derived.trace)
    horizon: int = 1  # > 1: each state's recorded future (Derived.horizon)
    mean_default: bool = False  # the policies' mean actions as the default (Derived.a_default)
    env_state: bool = False  # each step's env state (Derived.env_state)


class ModelGame(NamedTuple):
    """The options of the learned model's game (`credit_modes.model_game`)."""

    bootstrap: bool = True  # + γ V(s + f_s(s, ã)) in v(C)
    horizon: int = 1
    termination: str = "observed"


def _model_or_q_without_trace(flag: str, base: Any, exts: tuple, what: str, why: str) -> None:
    """ConfigError unless the base learns a game (model or q) and no `Trace` is set."""
    tr = _has(exts, Trace)
    if isinstance(base, Shared) or tr is not None:
        raise ConfigError(
            flag,
            f"{what}is for --credit model|q with --credit-lambda 0 ({why}; got --credit "
            f"{base.name}, --credit-lambda {tr.lam if tr else 0.0})",
        )


@dataclasses.dataclass(frozen=True)
class Extension:
    """One option beyond the paper. Hooks default to leaving the credit as it is."""

    flag: ClassVar[str] = ""

    def check(self, base: Base, exts: tuple[Extension, ...]) -> None:
        """ConfigError (naming `flag`) where this extension does not go with `base` or `exts`."""

    def data(self, needs: DataNeeds) -> DataNeeds:
        return needs

    def model_game(self, opts: ModelGame) -> ModelGame:
        return opts

    def game(self, game: Any, ctx: dict) -> Any:
        return game

    def advantage(self, advantage: Any, ctx: dict) -> Any:
        return advantage


def _modes():
    """credit_modes, whose pieces the extensions apply (imported late: it imports this)."""
    from mbca_jax.credit import modes as credit_modes

    return credit_modes


def _has(exts: tuple[Extension, ...], kind: type) -> Extension | None:
    return next((e for e in exts if isinstance(e, kind)), None)


@dataclasses.dataclass(frozen=True)
class Horizon(Extension):
    """v(C) from an H-step model rollout with the recorded actions (`--credit-horizon H`)."""

    steps: int
    flag: ClassVar[str] = "--credit-horizon"

    def check(self, base, exts):
        if not isinstance(base, Paper):
            raise ConfigError(
                self.flag, f"is for --credit model only (got --credit {base.name}); leave it at 1"
            )

    def data(self, needs):
        return needs._replace(horizon=self.steps)

    def model_game(self, opts):
        return opts._replace(horizon=self.steps)


@dataclasses.dataclass(frozen=True)
class PredictedTermination(Extension):
    """v(C)'s bootstrap cut where C's own predicted state breaks the health rule
    (`--credit-termination model`)."""

    flag: ClassVar[str] = "--credit-termination"

    def check(self, base, exts):
        h = _has(exts, Horizon)
        if not isinstance(base, Paper) or h is not None:
            raise ConfigError(
                self.flag,
                "model is for --credit model with --credit-horizon 1 (got --credit "
                f"{base.name}, --credit-horizon {h.steps if h else 1})",
            )

    def model_game(self, opts):
        return opts._replace(termination="model")


@dataclasses.dataclass(frozen=True)
class RewardOnly(Extension):
    """v(C) = f_r(s, ã) alone, no bootstrap (`--credit-bootstrap none`)."""

    flag: ClassVar[str] = "--credit-bootstrap"

    def check(self, base, exts):
        h, t = _has(exts, Horizon), _has(exts, PredictedTermination)
        if not isinstance(base, Paper) or h is not None or t is not None:
            raise ConfigError(
                self.flag,
                "none is for --credit model with --credit-horizon 1 and --credit-termination "
                f"observed (got --credit {base.name}, --credit-horizon {h.steps if h else 1}, "
                f"--credit-termination {'model' if t else 'observed'})",
            )

    def model_game(self, opts):
        return opts._replace(bootstrap=False)


@dataclasses.dataclass(frozen=True)
class MeanDefault(Extension):
    """Agents outside a coalition take their policy's mean action (`--default-action mean`)."""

    flag: ClassVar[str] = "--default-action"

    def data(self, needs):
        return needs._replace(mean_default=True)


@dataclasses.dataclass(frozen=True)
class ObservedGrand(Extension):
    """v(N) := the observed λ-return (`--credit-grand observed`)."""

    flag: ClassVar[str] = "--credit-grand"

    def check(self, base, exts):
        why = "the observed λ-return already holds the trace"
        _model_or_q_without_trace(self.flag, base, exts, "observed ", why)

    def game(self, game, ctx):
        return _modes().observed_grand(game)


@dataclasses.dataclass(frozen=True)
class Trace(Extension):
    """The observed λ-trace added to v(N) (`--credit-lambda L`): agent i gets p_(n-1) of it,
    or all of it with `shared` (`--credit-trace shared`)."""

    lam: float
    shared: bool = False
    flag: ClassVar[str] = "--credit-lambda"

    def check(self, base, exts):
        if isinstance(base, Shared):
            raise ConfigError(
                self.flag, "is for --credit model|q (MAPPO's trace is --gae-lambda); leave it at 0"
            )

    def data(self, needs):
        return needs._replace(trace_lambda=self.lam)

    def advantage(self, advantage, ctx):
        weight = 1.0 if self.shared else ctx["p"][ctx["n"] - 1]
        return _modes().with_trace(advantage, weight)


@dataclasses.dataclass(frozen=True)
class OnGae(Extension):
    """MAPPO's advantage plus β times each agent's semivalue minus the team's mean
    (`--credit-share-beta B`)."""

    beta: float
    flag: ClassVar[str] = "--credit-share-beta"

    def check(self, base, exts):
        why = "a trace shared by every agent cancels in φ_i - mean_j φ_j"
        _model_or_q_without_trace(self.flag, base, exts, "", why)

    def advantage(self, advantage, ctx):
        return _modes().on_gae(advantage, self.beta)


@dataclasses.dataclass(frozen=True)
class Control(Extension):
    """A control arm for φ inside `OnGae` (`--credit-control ctrl-cost|noise|oracle`):
    ctrl-cost, each agent's own control cost (no model); noise, φ permuted across states;
    oracle, v(C) by the simulator's own step (no model)."""

    kind: str
    flag: ClassVar[str] = "--credit-control"

    def check(self, base, exts):
        if _has(exts, OnGae) is None:
            raise ConfigError(
                self.flag,
                f"{self.kind} replaces the semivalue φ of --credit-share-beta B: give B > 0",
            )

    def data(self, needs):
        return needs._replace(env_state=self.kind == "oracle")

    def advantage(self, advantage, ctx):
        """noise: the semivalue of other states (before `OnGae` shares it out)."""
        return _modes().permuted_across_states(advantage) if self.kind == "noise" else advantage


def from_config(cfg: Any) -> tuple[Base, tuple[Extension, ...]]:
    """The credit of a TrainConfig whose fields hold valid values: its base and extensions,
    in the order they apply, each checked (ConfigError naming the flag)."""
    base = base_of(cfg.credit)
    exts: list[Extension] = []
    if cfg.credit_horizon > 1:
        exts.append(Horizon(cfg.credit_horizon))
    if cfg.credit_termination == "model":
        exts.append(PredictedTermination())
    if cfg.credit_bootstrap == "none":
        exts.append(RewardOnly())
    if cfg.default_action == "mean" and not isinstance(base, Shared):
        exts.append(MeanDefault())
    if cfg.credit_grand == "observed":
        exts.append(ObservedGrand())
    if cfg.credit_lambda > 0:
        exts.append(Trace(cfg.credit_lambda, shared=cfg.credit_trace == "shared"))
    if cfg.credit_control != "none":  # changes φ, so before OnGae shares it out
        exts.append(Control(cfg.credit_control))
    if cfg.credit_share_beta > 0:
        exts.append(OnGae(cfg.credit_share_beta))
    out = tuple(exts)
    for ext in out:
        ext.check(base, out)
    return base, out


def data_needs(exts: tuple[Extension, ...]) -> DataNeeds:
    needs = DataNeeds()
    for ext in exts:
        needs = ext.data(needs)
    return needs


def model_game_options(exts: tuple[Extension, ...]) -> ModelGame:
    opts = ModelGame()
    for ext in exts:
        opts = ext.model_game(opts)
    return opts
