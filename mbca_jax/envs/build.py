"""The robot a `TrainConfig` describes (read duck-typed: envs sit below the config's layer)."""

from __future__ import annotations

from typing import Any

from mbca_jax import envs
from mbca_jax.envs.locomotion import MultiAgentEnv
from mbca_jax.errors import ConfigError

__all__ = ["env_options", "from_config", "agent_labels"]


def env_options(cfg: Any) -> dict[str, Any]:
    """`envs.make`'s options from a config's environment fields, its automatic (0)
    `solver_iterations` and `episode_length` and its `physics_impl="auto"` as
    `TrainConfig.resolved` gives them (the robot's own solver, the task's episodes, the
    implementation chosen here)."""
    run = cfg.resolved()  # the automatic fields as they run
    return {
        "obs_depth": cfg.obs_depth,
        "root_obs": cfg.root_obs,
        "contact_forces": cfg.contact_forces,
        "body_obs": {"task": None, "on": True, "off": False}[cfg.body_obs],
        "episode_length": run.episode_length,
        "solver_iterations": run.solver_iterations,
        "ls_iterations": cfg.ls_iterations,
        "physics_impl": run.physics_impl,
        "ctrl_cost_weight": envs.task_spec(cfg.env).ctrl_cost_weight * cfg.ctrl_cost_scale,
    }


def from_config(cfg: Any) -> MultiAgentEnv:
    """The robot of `cfg` (its `env`, `partition` and environment fields), with MuJoCo's
    compiler warnings (e.g. on Brax's half_cheetah.xml) held back so that a bad partition is
    one `ConfigError` line. The fields are not validated here (`TrainConfig.checked_env`)."""
    import mujoco

    old_warning = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda msg: None)
    try:
        return envs.make(cfg.env, partition=cfg.partition, **env_options(cfg))
    except ValueError as e:
        raise ConfigError("--partition", str(e)) from None
    finally:
        mujoco.set_mju_user_warning(old_warning)


def agent_labels(env: MultiAgentEnv) -> list[str]:
    """One label per agent: its joints' names joined by '+' (N,)."""
    return ["+".join(j) for j in env.agent_joints]
