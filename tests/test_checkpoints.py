"""Checkpoints (jaxtrack.checkpoints): exact round trip of params, optimiser state and PRNG keys; keeping the newest
N; atomic saves; a truncated checkpoint detected and the previous one used; another config refused by name."""

from __future__ import annotations

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxtrack.checkpoints import CheckpointManager, differing_keys, verify
from jaxtrack.errors import ConfigError

IDENTITY = {"config": {"optimiser": {"learning_rate": 0.05, "steps": 10}, "tune": {"params": ["a", "b"]}},
            "experiment_sha256": "abc"}


class State(NamedTuple):
    raw: dict
    opt_state: object
    key: jax.Array
    step: jax.Array


def _state(seed=0):
    raw = {"controller.force_p": jnp.asarray(0.2 + seed), "controller.position_p[0,1]": jnp.array([30.0, 31.0 + seed])}
    optimiser = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2))
    opt_state = optimiser.init(raw)
    grads = jax.tree.map(lambda x: x * 0.37 + 0.1, raw)
    _, opt_state = optimiser.update(grads, opt_state, raw)
    return State(raw, opt_state, jax.random.split(jax.random.key(seed))[1], jnp.asarray(seed, jnp.int32))


def _assert_same(a, b):
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    assert tree_a == tree_b
    for x, y in zip(leaves_a, leaves_b):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_is_exact_including_the_prng_key(tmp_path):
    manager = CheckpointManager(tmp_path, identity=IDENTITY, keep=3)
    state = _state(3)
    manager.save(3, state, {"train_wall_s": 1.5})
    restored = manager.restore_latest(_state(0))
    assert restored.step == 3 and restored.metadata == {"train_wall_s": 1.5}
    _assert_same(restored.state, state)
    assert restored.state.raw["controller.force_p"].dtype == jnp.float64  # float64 kept (tests run in x64)
    # the restored key draws exactly what the saved one draws
    np.testing.assert_array_equal(jax.random.normal(restored.state.key, (4,)), jax.random.normal(state.key, (4,)))
    meta = json.loads((manager.path(3) / "meta.json").read_text())
    assert meta["identity"] == IDENTITY and len(meta["identity_sha256"]) == 64
    assert any("key_impl" in leaf for leaf in meta["leaves"])


def test_keeps_the_newest_n_and_ignores_staging_directories(tmp_path):
    manager = CheckpointManager(tmp_path, identity=IDENTITY, keep=2)
    for step in range(1, 6):
        manager.save(step, _state(step))
    assert manager.steps() == [4, 5]
    # a save killed half-way leaves only a hidden staging directory: never listed, removed by the next manager
    stale = tmp_path / ".step_00000006.tmp-12345"
    (stale / "state").mkdir(parents=True)
    assert CheckpointManager(tmp_path, identity=IDENTITY, keep=2).steps() == [4, 5]
    assert not stale.exists()
    assert manager.restore_latest(_state(0)).step == 5


def test_truncated_latest_checkpoint_is_detected_and_the_previous_used(tmp_path):
    warnings = []
    manager = CheckpointManager(tmp_path, identity=IDENTITY, keep=3, warn=warnings.append)
    manager.save(1, _state(1))
    manager.save(2, _state(2))
    assert verify(manager.path(2)) is None
    largest = max((p for p in (manager.path(2) / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    data = largest.read_bytes()
    largest.write_bytes(data[: len(data) // 2])
    assert "truncated" in verify(manager.path(2))
    restored = manager.restore_latest(_state(0))
    assert restored.step == 1
    _assert_same(restored.state, _state(1))
    assert len(warnings) == 1 and "step_00000002" in warnings[0] and "step_00000001" in warnings[0]
    assert "truncated" in warnings[0]
    # set aside (kept for inspection, no longer listed), and the next save of step 2 works
    assert manager.steps() == [1] and (tmp_path / "step_00000002.damaged").is_dir()
    manager.save(2, _state(2))
    assert manager.restore_latest(_state(0)).step == 2


def test_altered_or_missing_file_is_detected(tmp_path):
    manager = CheckpointManager(tmp_path, identity=IDENTITY)
    manager.save(1, _state(1))
    meta = manager.path(1) / "meta.json"
    meta.write_text(meta.read_text().replace('"step": 1', '"step": 7'))
    assert "altered" in verify(manager.path(1))
    manager.save(2, _state(2))
    (manager.path(2) / "state" / "_METADATA").unlink()
    assert "missing" in verify(manager.path(2))
    warnings = []
    manager.warn = warnings.append
    assert manager.restore_latest(_state(0)) is None  # both damaged: nothing to resume from
    assert len(warnings) == 2


def test_another_config_is_refused_naming_the_differing_keys(tmp_path):
    CheckpointManager(tmp_path, identity=IDENTITY).save(1, _state(1))
    other = json.loads(json.dumps(IDENTITY))
    other["config"]["optimiser"]["learning_rate"] = 0.1
    other["config"]["tune"]["params"] = ["a"]
    with pytest.raises(ConfigError) as error:
        CheckpointManager(tmp_path, identity=other).restore_latest(_state(0))
    message = str(error.value)
    assert "\n" not in message
    assert "config.optimiser.learning_rate" in message and "config.tune.params" in message
    assert "config.optimiser.steps" not in message
    assert differing_keys({"a": {"b": 1}}, {"a": {"b": 1, "c": 2}}) == ["a.c"]
