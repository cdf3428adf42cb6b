"""Credit as a type and extensions (mbca_jax.credit.extensions): each flag beyond the paper is
one frozen extension that checks itself against the base and the others; the paper's method
is the base with none. (That the composed credit trains as before: tests/test_golden.py.)"""

import dataclasses

import pytest

from mbca_jax.config import ConfigError, TrainConfig
from mbca_jax.credit import extensions as ext

CFG = TrainConfig(env="ant", num_envs=4, rollout_length=8, model_minibatch_size=16)


def _of(**fields):
    return ext.from_config(dataclasses.replace(CFG, **fields))


def test_the_papers_method_is_the_base_with_no_extension():
    assert _of() == (ext.Paper(), ())
    assert _of(credit="q") == (ext.Q(), ())
    assert _of(credit="shared", default_action="mean") == (ext.Shared(), ())  # nothing to apply
    assert ext.data_needs(()) == ext.DataNeeds() and ext.model_game_options(()) == ext.ModelGame()


def test_each_flag_is_its_extension_and_says_what_it_needs():
    base, exts = _of(
        credit_horizon=3, default_action="mean", credit_lambda=0.5, credit_trace="shared"
    )
    assert exts == (ext.Horizon(3), ext.MeanDefault(), ext.Trace(0.5, shared=True))
    assert ext.data_needs(exts) == ext.DataNeeds(trace_lambda=0.5, horizon=3, mean_default=True)
    assert ext.model_game_options(exts) == ext.ModelGame(horizon=3)
    _, exts = _of(credit_bootstrap="none", credit_share_beta=1.0, credit_control="oracle")
    assert exts == (ext.RewardOnly(), ext.Control("oracle"), ext.OnGae(1.0))  # φ, then shared out
    assert ext.data_needs(exts).env_state and not ext.model_game_options(exts).bootstrap
    _, exts = _of(credit_termination="model", credit_grand="observed")
    assert exts == (ext.PredictedTermination(), ext.ObservedGrand())
    assert ext.model_game_options(exts).termination == "model"
    with pytest.raises(dataclasses.FrozenInstanceError):
        ext.OnGae(1.0).beta = 2.0


@pytest.mark.parametrize(
    "fields, flag",
    [
        (dict(credit="q", credit_horizon=2), "--credit-horizon"),
        (dict(credit_termination="model", credit_horizon=2), "--credit-termination"),
        (dict(credit="shared", credit_termination="model"), "--credit-termination"),
        (dict(credit_bootstrap="none", credit_termination="model"), "--credit-bootstrap"),
        (dict(credit="q", credit_bootstrap="none"), "--credit-bootstrap"),
        (dict(credit_grand="observed", credit_lambda=0.9), "--credit-grand"),
        (dict(credit="shared", credit_lambda=0.9), "--credit-lambda"),
        (dict(credit="shared", credit_share_beta=1.0), "--credit-share-beta"),
        (dict(credit_share_beta=1.0, credit_lambda=0.9), "--credit-share-beta"),
        (dict(credit_control="noise"), "--credit-control"),
    ],
)
def test_an_extension_refuses_what_it_does_not_go_with(fields, flag):
    with pytest.raises(ConfigError, match=flag):
        _of(**fields)
    with pytest.raises(ConfigError, match=flag):  # the config's own validation says the same
        dataclasses.replace(CFG, **fields).validate_fields()
