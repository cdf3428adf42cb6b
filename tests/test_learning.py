"""Learning tests: the trainer on HalfCheetah (test_train.py's LEARN runs: one per credit mode
and variant, 2 seeds, 8 chunks of 5 iterations; ~1-3 min each on a 2-core CPU) and MAPPO on
every other robot (LEARN's shapes; the humanoids 4 of its chunks). A file of their own, so
pytest-xdist (one file per worker) trains them beside the rest of test_train.py."""

import dataclasses

import jax
import numpy as np
import pytest
from test_train import CREDITS, LEARN, VARIANTS, _trained, check_finite_metrics, train_chunks


@pytest.mark.parametrize("credit", CREDITS)
def test_every_credit_mode_runs_with_finite_metrics_on_halfcheetah(credit):
    check_finite_metrics(*_trained("halfcheetah", credit), credit)


def test_seeds_give_distinct_results():
    _, ts, m = _trained("halfcheetah", "model")
    for leaf in jax.tree.leaves(ts.actor):
        assert leaf.shape[0] == 2
        if leaf.size > 2 * 8:  # weight matrices (a constant log-std init may coincide)
            assert not np.allclose(leaf[0], leaf[1])
    assert not np.allclose(m["mean_reward"][:, 0], m["mean_reward"][:, 1])
    returns = m["episode_return_sum"].sum(axis=(0, 2)) / m["episodes"].sum(axis=(0, 2))
    assert returns[0] != returns[1]


# Mean reward per step (all envs and steps of a chunk) of the first chunk (iterations 1-5) vs
# the last two chunks (iterations 31-40), per seed. Measured on a 2-core Intel Xeon, 3 base
# keys x 2 seeds each (rise of the last two chunks over the first; initial policies ~ -0.3 per
# step):
#   model  0.24 .. 0.40 (seed-pair means 0.28-0.35)
#   shared 0.32 .. 0.49 (0.41-0.45)
#   no learning (actor_lr=1e-9, shared): -0.03 .. 0.05 (pair means 0.01-0.05); a fixed
#   policy's chunk means scatter by ~0.03.
# With model_epochs=1 model rose 0.14-0.27; with actor_lr=1e-3 it became erratic (-0.09 .. 0.6).
# On a 2-core AMD EPYC (same packages, other float rounding), the default key only:
#   q 0.903 and 0.439 with Q fitted like the other learned functions (normalised input and
#   target, the critic's step count; the raw-target Q with f_s/f_r's steps rose 0.16 .. 0.29 on
#   the Xeon, 0.272 and 0.003 here); loo-observed-grand 0.689 and 0.563; model-team-adv-norm
#   0.496 and 0.515; model and shared kept every seed above 0.05.
# The ranges in this file were measured with the chunk at XLA's level 3; the tests compile it at
# level 1 (compile_flags.LEARN_OPT), where on the EPYC every rise was at least twice its threshold
# (each seed's and the pair's mean): key 0 gave
# model 0.411 / 0.389, q 0.403 / 0.226, shared 0.301 / 0.388, loo-observed-grand 0.593 / 0.497,
# model-team-adv-norm 0.266 / 0.341, ctrl-cost-control 0.361 / 0.589, key 1 q 0.866 / 0.430
# (the other robots': beside their tests).
MIN_RISE_MEAN = 0.12  # mean over the 2 seeds: ~4 sd of the no-learning pair mean above it
MIN_RISE_EACH = 0.05  # and every seed improves by more than a fixed policy's scatter


# The default run trains the paper's credits and the shipped best-halfcheetah credit (the
# control-cost share-out); the two research variants, ~1 min of compiling each, under -m slow.
DEFAULT_VARIANTS = ("ctrl-cost-control",)


@pytest.mark.parametrize(
    "credit",
    [*CREDITS]
    + [pytest.param(v, marks=() if v in DEFAULT_VARIANTS else pytest.mark.slow) for v in VARIANTS],
)
def test_every_credit_mode_raises_the_return(credit):
    _, _, m = _trained("halfcheetah", credit)
    per_chunk = m["mean_reward"].mean(axis=2)  # (chunks, seeds)
    rise = per_chunk[-2:].mean(axis=0) - per_chunk[0]
    msg = f"{credit}: mean reward per step by chunk (rows) and seed:\n{np.round(per_chunk, 3)}"
    assert rise.mean() > MIN_RISE_MEAN, msg
    assert np.all(rise > MIN_RISE_EACH), msg


def _mappo_rises(env: str, **fields) -> tuple[np.ndarray, np.ndarray, str]:
    """MAPPO on `env` at LEARN's shapes: per seed, the rise of the mean reward per step and of
    the mean episode return of the last two chunks over the first chunk's, and a message with
    both per chunk and seed."""
    cfg = dataclasses.replace(LEARN, env=env, credit="shared", **fields)
    _, _, m = train_chunks(cfg, learn_opt=True)
    per_chunk = m["mean_reward"].mean(axis=2)  # (chunks, seeds)
    returns = m["episode_return_sum"].sum(axis=2) / m["episodes"].sum(axis=2)
    rise = per_chunk[-2:].mean(axis=0) - per_chunk[0]
    return_rise = returns[-2:].mean(axis=0) - returns[0]
    msg = (
        f"{env} MAPPO, per chunk and seed: reward per step\n{np.round(per_chunk, 3)}\n"
        f"episode return\n{np.round(returns, 1)}"
    )
    return rise, return_rise, msg


# MAPPO on Swimmer at LEARN's shapes, measured on a 2-core AMD EPYC, 3 base keys x 2 seeds: the
# mean reward per step of the last two chunks rose 0.164 .. 0.185 over the first chunk's; with
# no learning (actor_lr=1e-9) 0.005 and -0.001.
# At level 1, key 0: 0.180 and 0.171.
SWIM_MIN_RISE = 0.08  # every seed: half the smallest rise measured, 16 x the no-learning one


def test_mappo_learns_to_swim():
    rise, _, msg = _mappo_rises("swimmer")
    assert np.all(rise > SWIM_MIN_RISE), msg


# MAPPO on Hopper and Walker2d at LEARN's shapes (episodes of 100 steps), measured on a 2-core
# AMD EPYC, 3 base keys x 2 seeds (each run ~5-10 s once compiled, ~25 s with the compile):
# the mean reward per step of the last two chunks rose over the first chunk's by
#   hopper   1.170 .. 1.299 (first chunk ~1.0), the mean episode return 168.6 .. 202.2 (from ~30)
#   walker2d 1.068 .. 1.268 (first chunk ~0.3), the mean episode return 130.8 .. 150.1 (from ~7)
# and with no learning (actor_lr=1e-9) by -0.036 .. 0.047 / -1.9 .. 2.0 (hopper) and
# -0.023 .. 0.006 / -0.4 .. 0.5 (walker2d).
# Every seed: about half the smallest rise measured, over 10 x the largest no-learning one.
# At level 1: hopper key 0 1.252 / 1.231 (returns 186.2 / 188.9); walker2d key 0 1.330 / 1.063
# (153.6 / 129.9), key 1 1.151 / 1.154 (139.0 / 140.2).
PLANAR_MIN_RISE = {"hopper": (0.6, 80.0), "walker2d": (0.5, 65.0)}  # per step, per episode


@pytest.mark.parametrize("env", PLANAR_MIN_RISE)
def test_mappo_learns_to_hop_and_walk(env):
    rise, return_rise, msg = _mappo_rises(env)
    min_step, min_return = PLANAR_MIN_RISE[env]
    assert np.all(rise > min_step), msg
    assert np.all(return_rise > min_return), msg


# MAPPO on Reacher at LEARN's shapes with Gymnasium's 50-step episodes, measured on a 2-core
# AMD EPYC, 3 base keys x 2 seeds (each run ~35 s with the compile): the mean reward per step
# of the last two chunks rose over the first chunk's (~-0.80) by 0.109 .. 0.333, the mean
# episode return by 5.0 .. 16.4 (from ~-40); with no learning (actor_lr=1e-9) by -0.005 .. 0.022
# and -0.6 .. 0.9. Every seed: about half the smallest rise measured.
# At level 1: key 0 0.118 / 0.334 (5.4 / 16.4), key 1 0.272 / 0.131 (13.3 / 6.0).
REACH_MIN_RISE = (0.05, 2.5)  # per step, per episode


def test_mappo_learns_to_reach():
    rise, return_rise, msg = _mappo_rises("reacher", episode_length=50)
    assert np.all(rise > REACH_MIN_RISE[0]), msg
    assert np.all(return_rise > REACH_MIN_RISE[1]), msg


# The humanoids train 4 of LEARN's 8 chunks (20 iterations; episodes of 100 steps), Gymnasium's
# 348-entry state and each agent's body quantities: most of a run is its compile (~40 s), and 4
# chunks already rise far above a fixed policy. Measured on a 2-core AMD EPYC, 3 base keys (seed
# 0, 1, 2) x 2 seeds, each run ~55-85 s with the compile.
HUMANOID_CHUNKS = 4


def _humanoid_rises(env: str) -> tuple[np.ndarray, np.ndarray, str]:
    steps = HUMANOID_CHUNKS * LEARN.iterations_per_chunk * LEARN.num_envs * LEARN.rollout_length
    return _mappo_rises(env, total_steps=steps)


# Humanoid: the mean episode return of the last two chunks rose over the first chunk's (~110-128:
# the humanoid falls within ~25 steps) by 96.0 .. 133.3; the mean reward per step barely moves
# (-0.04 .. 0.22: a standing step pays ~5 either way). With no learning (actor_lr=1e-9) the
# return rose by 2.5 .. 5.3. Every seed: half the smallest rise measured, ~9 x the largest
# no-learning one.
# At level 1, key 0: 132.4 and 118.0.
HUMANOID_MIN_RETURN_RISE = 48.0


def test_mappo_learns_to_stay_up_as_a_humanoid():
    _, return_rise, msg = _humanoid_rises("humanoid")
    assert np.all(return_rise > HUMANOID_MIN_RETURN_RISE), msg


# HumanoidStandup: the mean reward per step of the last two chunks rose over the first chunk's
# (~30.5: lying, z / 0.003) by 5.9 .. 28.4, the mean episode return by 538.5 .. 2535.9; with no
# learning (actor_lr=1e-9) by -0.48 .. -0.22 and -14.0 .. 14.7. Every seed: under half the
# smallest rise measured, ~17 x the largest no-learning return rise.
# At level 1: key 0 14.8 / 6.3 (1252.6 / 599.6), key 1 27.7 / 5.9 (2412.3 / 542.7).
STANDUP_MIN_RISE = (2.5, 250.0)  # per step, per episode


def test_mappo_learns_to_sit_up_as_a_humanoid():
    rise, return_rise, msg = _humanoid_rises("humanoidstandup")
    assert np.all(rise > STANDUP_MIN_RISE[0]), msg
    assert np.all(return_rise > STANDUP_MIN_RISE[1]), msg
