"""Configuration: groups that own their fields, validation without and with the robot, and
the robot built once per run."""

import dataclasses
import json

import jax
import pytest

from mbca_jax import algorithm, config, envs, kernels, train
from mbca_jax.config import FIELD_GROUPS, ConfigError, TrainConfig
from mbca_jax.envs.build import env_options, from_config
from mbca_jax.run import runner

# One bad value per group, each caught by its own group's check alone.
BAD = {
    "environment": {
        "env": "unicycle",
        "episode_length": -1,
        "ctrl_cost_scale": -1.0,
        "obs_depth": -1,
        "solver_iterations": -1,
    },
    "credit": {
        "credit": "oracle",
        "semivalue": "owen",
        "num_samples": -1,
        "credit_lambda": 2.0,
        "credit_grand": "both",
        "model_minibatch_size": 0,
        "q_hidden": (),
    },
    "ppo": {"gamma": 1.5, "clip_eps": 0.0, "actor_lr": 0.0, "entropy_coef": -1.0, "ppo_epochs": 0},
    "run": {"num_envs": 0, "num_seeds": 0, "total_steps": -5, "keep_checkpoints": 0},
}


def test_every_field_belongs_to_exactly_one_group():
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    grouped = [name for group in FIELD_GROUPS.values() for name in group]
    assert sorted(grouped) == sorted(fields)
    assert set(config._FIELD_CHECKS) == set(FIELD_GROUPS)
    cfg = TrainConfig()
    assert cfg.group("ppo")["gamma"] == cfg.gamma and "gamma" not in cfg.group("credit")


@pytest.mark.parametrize("group", sorted(BAD))
def test_each_group_checks_its_own_fields(group):
    """A bad value of a group's field fails that group's check, with its flag named, and
    passes every other group's."""
    for name, bad in BAD[group].items():
        assert name in FIELD_GROUPS[group]
        cfg = dataclasses.replace(TrainConfig(), **{name: bad})
        with pytest.raises(ConfigError) as e:
            config._FIELD_CHECKS[group](cfg)
        assert e.value.flag == "--" + name.replace("_", "-"), (name, e.value)
        others = [g for g in config._FIELD_CHECKS if g not in (group, "run")]
        if group != "run":  # the others read the run's batch size, so only run's break them
            for g in others:
                config._FIELD_CHECKS[g](cfg)


def test_automatic_fields_are_resolved_in_saved_configs(tmp_path):
    """solver_iterations 0 (the default) runs each robot's solver (Ant 4, HalfCheetah 2),
    episode_length 0 the task's episodes (1000; Reacher 50) and num_minibatches 0 the
    automatic PPO minibatch count, physics_impl and fit_kernels auto what is chosen here (jax
    and xla on this CPU); `resolved()` writes those, which is what a run's config.json holds;
    given values are kept."""
    for env, its, steps in (("ant", 4, 1000), ("halfcheetah", 2, 1000), ("reacher", 2, 50)):
        cfg = TrainConfig(env=env)  # 1,024 transitions an iteration: 16 minibatches
        assert cfg.solver_iterations == 0 and cfg.resolved().solver_iterations == its
        assert cfg.episode_length == 0 and cfg.resolved().episode_length == steps
        assert cfg.num_minibatches == 0 and cfg.resolved().num_minibatches == 16
        assert env_options(cfg)["solver_iterations"] == its
        assert env_options(cfg)["episode_length"] == steps == from_config(cfg).episode_length
        assert envs.solver_defaults(env)["solver_iterations"] == its
        runner._prepare_out(cfg, str(tmp_path / env), resume=False)
        saved = TrainConfig.from_json(json.loads((tmp_path / env / "config.json").read_text()))
        want = dict(solver_iterations=its, episode_length=steps, num_minibatches=16,
                    physics_impl="jax", fit_kernels="xla")  # fmt: skip
        assert saved == dataclasses.replace(cfg, **want)
        assert saved.resolved() is saved
    three = TrainConfig(env="ant", solver_iterations=3, num_minibatches=8, episode_length=7,
                        physics_impl="jax", fit_kernels="xla")  # fmt: skip
    assert three.resolved() is three and env_options(three)["solver_iterations"] == 3
    assert env_options(three)["episode_length"] == 7
    assert TrainConfig(env="ant", solver_iterations=3).resolved().solver_iterations == 3


def test_auto_fit_kernels_are_pallas_on_one_gpu_only():
    """--fit-kernels auto (the default): the Pallas kernels where one GPU is visible and the
    PPO minibatches fit their 16-row blocks; XLA's steps on a CPU, on several devices (GSPMD
    does not partition the kernels) and for other minibatches; xla and pallas as given."""
    cfg = TrainConfig(num_envs=64, rollout_length=16, num_minibatches=4)  # 256 rows each
    assert cfg.fit_kernels == "auto"
    assert kernels.resolve(cfg, "gpu", 1).fit_kernels == "pallas"
    assert kernels.resolve(cfg, "gpu", 2).fit_kernels == "xla"
    assert kernels.resolve(cfg, "cpu", 1).fit_kernels == "xla"
    assert kernels.resolve(cfg, "tpu", 1).fit_kernels == "xla"
    odd = dataclasses.replace(cfg, num_envs=63, model_minibatch_size=63)  # 4 minibatches of 252
    odd.validate_fields()
    assert kernels.resolve(odd, "gpu", 1).fit_kernels == "xla"
    for given in ("xla", "pallas"):
        fixed = dataclasses.replace(cfg, fit_kernels=given)
        assert (
            kernels.resolve(fixed, "gpu", 1) is fixed and kernels.resolve(fixed, "cpu", 8) is fixed
        )
    with pytest.raises(config.ConfigError, match="--fit-kernels"):
        dataclasses.replace(cfg, fit_kernels="triton").validate_fields()
    here = kernels.resolve(cfg, jax.default_backend(), jax.device_count()).fit_kernels
    assert cfg.on_this_machine().fit_kernels == cfg.resolved().fit_kernels == here
    pinned = dataclasses.replace(cfg, fit_kernels="pallas", physics_impl="jax")
    assert pinned.on_this_machine() is pinned


def test_model_minibatches_are_checked_only_where_f_s_and_f_r_are_fit():
    """MAPPO and Q-Shapley fit no f_s, f_r (Q takes the critic's minibatches), so a batch
    smaller than --model-minibatch-size (default 64) is refused for MB credit alone."""
    small = TrainConfig(num_envs=4, rollout_length=4, num_minibatches=1)  # 16 transitions
    for credit in ("shared", "q"):
        dataclasses.replace(small, credit=credit).validate_fields()
    with pytest.raises(ConfigError, match="--model-minibatch-size: 64 exceeds the batch of 16"):
        dataclasses.replace(small, credit="model").validate_fields()


def test_robot_checks_need_the_robot_and_fields_do_not():
    """A partition naming a joint the robot lacks passes the field checks and fails where the
    robot is built; a size-K beyond the agents fails against a given robot, not a new one."""
    cfg = TrainConfig(partition=(("bthigh",), ("nope",)))
    assert cfg.validate_fields() is cfg
    with pytest.raises(ConfigError, match="nope") as e:
        cfg.checked_env()
    assert e.value.flag == "--partition"
    env = TrainConfig().checked_env()
    with pytest.raises(ConfigError, match="size-K"):
        TrainConfig(semivalue="size-6").validate(env=env)


def test_one_cli_run_validates_once_and_builds_the_robot_once(monkeypatch, tmp_path):
    """`python -m mbca_jax.train` checks the config once and builds the MuJoCo robot once:
    the robot it validated against is the one the trainer gets."""
    built, handed, checked = [], [], []
    real_make, real_fields = envs.make, TrainConfig.validate_fields

    def counting_fields(self):
        checked.append(self)
        return real_fields(self)

    def counting_make(*args, **kw):
        built.append(args)
        return real_make(*args, **kw)

    class Stop(Exception):
        pass

    def trainer_stub(cfg, env=None):
        handed.append(env)
        algorithm.make_trainer(cfg, env)  # validates against env; compiles nothing
        raise Stop

    monkeypatch.setattr(envs, "make", counting_make)
    monkeypatch.setattr(TrainConfig, "validate_fields", counting_fields)
    monkeypatch.setattr(runner, "make_trainer", trainer_stub)
    with pytest.raises(Stop):
        train.main(["--env", "ant", "--out", str(tmp_path / "run"), "--quiet"])
    assert len(built) == 1 and len(checked) == 1 and handed[0] is not None
    assert handed[0].n_agents == 8
