"""mbca_jax.kernels.actor_step and critic_step: the actors' PPO epochs and the critic's
regression as Pallas kernels (interpret mode on the CPU) against XLA's `ppo.minibatch_epochs`
of `algorithm._actor_loss` / `_critic_loss` with the trainer's clipped Adam: the same
parameters, optimizer state and statistics after several steps."""

import dataclasses
import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mbca_jax import algorithm
from mbca_jax.kernels import actor_step as fas
from mbca_jax.kernels import fit as ff
from mbca_jax.learn import networks as nets
from mbca_jax.learn import ppo

N, OBS, A, HIDDEN, BATCH, EPOCHS, MINIBATCHES = 3, 5, 2, (8, 8), 64, 2, 4


def _problem(max_norm: float):
    k = jax.random.split(jax.random.PRNGKey(0), 7)
    actor = nets.actor_init(k[0], N, OBS, A, HIDDEN)
    actor = actor._replace(log_std=actor.log_std + 0.1 * jax.random.normal(k[6], (N, A)))
    mask = jnp.ones((N, A)).at[0, A - 1].set(0.0)  # agent 0 drives one joint: a padded slot
    tx = optax.chain(optax.clip_by_global_norm(max_norm), optax.adam(3e-3))
    obs = jax.random.normal(k[1], (BATCH, N, OBS))
    mean = nets.actor_apply(actor, obs)
    act = mean + 0.6 * jax.random.normal(k[2], mean.shape)
    logp = ppo.gaussian_log_prob(mean, actor.log_std, act, mask)
    logp = logp + 0.3 * jax.random.normal(k[3], logp.shape)  # ratios outside the clip range
    data = {"obs": obs, "action": act, "logp": logp, "adv": jax.random.normal(k[4], (BATCH, N))}
    return k[5], data, actor, tx, mask


@pytest.mark.parametrize(
    "fixed_std,entropy_coef,max_norm",
    [(False, 0.01, 0.5), (True, 0.0, 100.0)],  # clipping active / inactive
)
def test_pallas_actor_epochs_match_xla(fixed_std, entropy_coef, max_norm):
    key, data, actor, tx, mask = _problem(max_norm)
    opt = tx.init(actor)
    cfg = types.SimpleNamespace(fixed_std=fixed_std, clip_eps=0.2, entropy_coef=entropy_coef)
    loss = functools.partial(algorithm._actor_loss, types.SimpleNamespace(cfg=cfg, act_mask=mask))
    update = functools.partial(algorithm._fit, tx, loss)
    (ref, ref_opt), ref_info = jax.jit(
        lambda: ppo.minibatch_epochs(key, data, EPOCHS, MINIBATCHES, update, (actor, opt))
    )()
    (got, got_opt), info = jax.jit(
        lambda: fas.actor_epochs(
            key,
            data,
            actor,
            opt,
            mask,
            num_epochs=EPOCHS,
            num_minibatches=MINIBATCHES,
            clip_eps=0.2,
            entropy_coef=entropy_coef,
            lr=3e-3,
            max_grad_norm=max_norm,
            fixed_std=fixed_std,
            rows=8,
        )  # fmt: skip
    )()
    assert jax.tree.structure((got, got_opt)) == jax.tree.structure((ref, ref_opt))
    moved = jax.tree.leaves(
        jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ref.net, actor.net)
    )
    assert min(moved) > 1e-4  # every layer took real steps...
    for a, b in zip(jax.tree.leaves((got, got_opt)), jax.tree.leaves((ref, ref_opt)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6)  # ...and the same ones
    assert int(ff.adam_state(got_opt).count) == EPOCHS * MINIBATCHES
    if fixed_std:
        np.testing.assert_array_equal(got.log_std, actor.log_std)
    assert float(ref_info["clip_fraction"]) > 0.1
    for name in ("actor_loss", "approx_kl", "clip_fraction", "entropy"):
        np.testing.assert_allclose(info[name], ref_info[name], rtol=1e-5, atol=1e-7)


def test_padded_widths_and_row_block_check():
    assert [ff.padded(d) for d in (1, 9, 16, 17, 32, 33)] == [16, 16, 16, 32, 32, 64]
    with pytest.raises(ValueError, match="not a multiple of the row block"):
        fas.make_step(2, (16, 16, 16), 24, clip_eps=0.2, entropy_coef=0.0, lr=1e-3,
                      max_grad_norm=0.5, rows=16, interpret=True)  # fmt: skip


def test_pallas_fit_kernels_need_minibatches_of_16s():
    from test_train import TINY  # 32 transitions per iteration

    from mbca_jax.config import ConfigError

    dataclasses.replace(TINY, fit_kernels="pallas", num_minibatches=2).validate_fields()
    with pytest.raises(ConfigError, match="multiple of 16 transitions, got 8"):
        dataclasses.replace(TINY, fit_kernels="pallas", num_minibatches=4).validate_fields()


def test_pallas_critic_update_matches_xla():
    """algorithm.update_critic with --fit-kernels pallas (kernels.critic_step on the normalised
    states, targets in the critic's units of --value-norm) against XLA's: the same critic,
    optimizer state and loss after two epochs' minibatches, with running state and return
    statistics that are not the identity (without --value-norm: test_golden's pallas case)."""
    from test_train import TINY

    from mbca_jax import train
    from mbca_jax.learn import normalization as norm
    from mbca_jax.learn.train_state import Derived

    cfg = dataclasses.replace(TINY, value_norm=True, critic_epochs=2)
    tr = {k: train.make_trainer(dataclasses.replace(cfg, fit_kernels=k)) for k in ("xla", "pallas")}
    ts = jax.jit(tr["xla"].init)(jax.random.PRNGKey(0))
    k = jax.random.split(jax.random.PRNGKey(1), 4)
    batch, sd = cfg.steps_per_iteration, ts.state_stats.mean.shape[-1]
    s = 2.0 + 3.0 * jax.random.normal(k[0], (batch, sd))
    ret = 5.0 + 4.0 * jax.random.normal(k[1], (batch,))
    ts = ts.replace(
        state_stats=norm.RunningStats(jnp.full((sd,), 1.5), jnp.full((sd,), 4.0), jnp.float32(9)),
        return_stats=norm.RunningStats(jnp.float32(4.0), jnp.float32(9.0), jnp.float32(9)),
    )
    d = Derived(*([None] * len(Derived._fields)))._replace(s=s, ret=ret)
    got, ref = (jax.jit(tr[x].phases["critic"])(ts, k[2], d) for x in ("pallas", "xla"))
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), ref[0].critic, ts.critic)
    assert min(jax.tree.leaves(moved)) > 1e-4
    for a, b in zip(
        jax.tree.leaves((got[0].critic, got[0].critic_opt)),
        jax.tree.leaves((ref[0].critic, ref[0].critic_opt)),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6)
    np.testing.assert_allclose(got[1]["critic_loss"], ref[1]["critic_loss"], rtol=1e-5)


@pytest.mark.parametrize("n,obs_dim,act_dim", [(8, 14, 1), (2, 30, 4)])
def test_kernels_lower_for_a_gpu(n, obs_dim, act_dim):
    """The GPU (Triton) lowering of both fits' kernels, done here on the CPU (what interpret
    mode does not check: power-of-two blocks, Triton's types): Ant 8x1 and a two-agent
    partition with four joints each."""
    from mbca_jax.kernels import critic_step as fcs

    b, sd = 1024, 27
    actor = nets.actor_init(jax.random.PRNGKey(0), n, obs_dim, act_dim)
    critic = nets.critic_init(jax.random.PRNGKey(0), sd)
    tx = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(3e-4))
    data = {"obs": jnp.zeros((b, n, obs_dim)), "action": jnp.zeros((b, n, act_dim)),
            "logp": jnp.zeros((b, n)), "adv": jnp.zeros((b, n))}  # fmt: skip
    kw = dict(num_epochs=2, num_minibatches=4, lr=3e-4, max_grad_norm=0.5, interpret=False)
    actor_fit = lambda k, d, p, s: fas.actor_epochs(
        k, d, p, s, jnp.ones((n, act_dim)), clip_eps=0.2, entropy_coef=0.01, **kw
    )
    critic_fit = lambda k, x, y, p, s: fcs.critic_epochs(k, x, y, p, s, **kw)
    key = jax.random.PRNGKey(1)
    lowered = [
        jax.jit(actor_fit).trace(key, data, actor, tx.init(actor)),
        jax.jit(critic_fit).trace(key, jnp.zeros((b, sd)), jnp.zeros(b), critic, tx.init(critic)),
    ]
    for traced in lowered:
        text = traced.lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("triton") >= 3  # the three kernels' Triton calls
