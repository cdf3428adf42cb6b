"""Checkpointer: exact round trip (zero-size leaves included), retention, and a restored state
that lowers to the same program as a fresh one (so a resumed run reuses compiled code)."""

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mbca_jax.run.checkpoint import Checkpointer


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


class _Old(NamedTuple):
    w: jax.Array
    empty: jax.Array


class _New(NamedTuple):  # a later version's state: one field more
    w: jax.Array
    empty: jax.Array
    extra: dict


def test_leaves_are_named_by_their_path_in_the_state(tmp_path):
    ck = Checkpointer(str(tmp_path / "ckpt"))
    ck.save(0, {"actor": _Old(jnp.ones(3), jnp.zeros((0,))), "it": [jnp.int32(4)]})
    assert sorted(ck._stored(0)) == ["actor.w", "it.0"]  # the empty leaf is not stored
    ck.close()


def test_a_later_state_with_a_new_field_restores_an_older_checkpoint(tmp_path):
    """The leaves the checkpoint has come from it, the new field from the fresh state; without
    a fresh state, or with a leaf the state no longer has, it does not fit."""
    ck = Checkpointer(str(tmp_path / "ckpt"))
    ck.save(0, _Old(jnp.arange(3.0), jnp.zeros((0, 2))))
    fresh = _New(jnp.zeros(3), jnp.zeros((0, 2)), {"a": jnp.full((2,), 7.0)})
    back = ck.restore(0, jax.eval_shape(lambda: fresh), lambda: fresh)
    np.testing.assert_array_equal(back.w, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(back.extra["a"], [7.0, 7.0])
    assert back.empty.shape == (0, 2)
    with pytest.raises(ValueError, match="checkpoint has no"):
        ck.restore(0, fresh)
    ck.save(1, fresh)
    with pytest.raises(ValueError, match="the state has no"):
        ck.restore(1, _Old(jnp.zeros(3), jnp.zeros((0, 2))))
    ck.close()


def test_a_checkpoint_keyed_by_leaf_index_still_restores(tmp_path):
    """The trainer's earlier format: leaves by their index in the flattened state."""
    import orbax.checkpoint as ocp

    st = _state(1)
    legacy = {f"{i:05d}": x for i, x in enumerate(jax.tree.leaves(st)) if x.size > 0}
    ck = Checkpointer(str(tmp_path / "ckpt"))
    ck._mngr.save(0, args=ocp.args.StandardSave(legacy), force=True)
    ck._mngr.wait_until_finished()
    back = ck.restore(0, _state(0))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ck.close()
