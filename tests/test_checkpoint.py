"""Checkpointer: exact round trip (zero-size leaves included), retention, and a restored state
that lowers to the same program as a fresh one (so a resumed run reuses compiled code)."""

import os

import jax
import jax.numpy as jnp
import numpy as np

from mbca_jax.checkpoint import Checkpointer


def _state(seed: int):
    k = jax.random.PRNGKey(seed)
    return {
        "w": jax.random.normal(k, (3, 4)),
        "i": jnp.arange(5, dtype=jnp.int32),
        "flag": jnp.array([True, False]),
        "key": k,
        "empty": jnp.zeros((0, 2)),  # MJX data has such leaves; orbax refuses to save them
    }


def test_round_trip_is_exact_and_keeps_dtypes(tmp_path):
    ck = Checkpointer(str(tmp_path / "ckpt"), keep=2)
    st = _state(0)
    ck.save(0, st)
    back = ck.restore(0, jax.tree.map(jnp.zeros_like, st))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(back), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ck.close()


def test_keeps_the_newest_and_reports_latest(tmp_path):
    ck = Checkpointer(str(tmp_path / "ckpt"), keep=2)
    for step in range(4):
        ck.save(step, _state(step))
    assert ck.latest() == 3
    assert sorted(os.listdir(tmp_path / "ckpt")) == ["2", "3"]
    back = ck.restore(3, _state(0))
    np.testing.assert_array_equal(np.asarray(back["w"]), np.asarray(_state(3)["w"]))
    ck.close()


def test_restored_state_lowers_like_a_fresh_one(tmp_path):
    fn = jax.jit(lambda t: jax.tree.map(lambda x: x + 1 if x.dtype != bool else ~x, t))
    fresh = fn(_state(0))  # a jit output, like the trainer's initial state
    ck = Checkpointer(str(tmp_path / "ckpt"))
    ck.save(0, fresh)
    back = ck.restore(0, fresh)
    assert fn.lower(back).as_text() == fn.lower(fresh).as_text()
    committed = jax.device_put(back, jax.devices()[0])  # what orbax hands back by itself
    assert fn.lower(committed).as_text() != fn.lower(fresh).as_text()
    ck.close()


def test_the_wait_for_each_save_logs_no_warning(tmp_path, monkeypatch, caplog):
    """`save` waits for its checkpoint; orbax counts that wait against the next save and warns
    past a threshold (1 s; 0 here, so it would warn on every save). That warning does not
    reach the user; orbax's other warnings do."""
    import orbax.checkpoint.checkpoint_manager as ocm
    from absl import logging as absl_logging

    monkeypatch.setattr(ocm, "_WAIT_FOR_PREV_SAVE_WARNING_THRESHOLD_SECS", -1.0)
    ck = Checkpointer(str(tmp_path / "ckpt"), keep=2)
    with caplog.at_level("WARNING", logger="absl"):
        for step in range(3):
            ck.save(step, _state(step))
        absl_logging.warning("another orbax warning")
    ck.close()
    messages = [r.getMessage() for r in caplog.records]
    assert "another orbax warning" in messages
    assert not any("previous save" in m for m in messages), messages
