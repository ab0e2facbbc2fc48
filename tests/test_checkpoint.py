"""Checkpoints: atomic, safe to load (weights_only), RNG states and object sets round-trip exactly."""

import os
import random

import numpy as np
import pytest
import torch

from datagen.objects import load_object_set
from yolopose.checkpoint import (
    CheckpointError,
    atomic_save,
    build_checkpoint,
    capture_rng_state,
    load_checkpoint,
    load_trained_model,
    meta_from_state,
    meta_to_state,
    restore_rng_state,
    unwrap_model,
)
from yolopose.config import builtin_config, load_train_config
from yolopose.model.detector import build_model

SMALL = builtin_config("small")


@pytest.fixture(scope="module")
def meta():
    return load_object_set("builtin", [1, 2, 3]).meta()


def _draws():
    return (random.random(), random.gauss(0, 1), np.random.rand(3).tolist(), np.random.randn(), torch.rand(3).tolist())


def test_rng_state_round_trip_continues_every_stream():
    random.gauss(0, 1)  # leaves a cached gaussian in python's state
    np.random.randn()
    state = capture_rng_state()
    first = _draws()
    restore_rng_state(state)
    assert _draws() == first


def test_meta_round_trip(meta):
    back = meta_from_state(meta_to_state(meta))
    assert back.names == meta.names and back.models_info == meta.models_info
    for name in ("obj_ids", "diameters", "symmetric", "bbox_min", "bbox_size", "keypoints_ibb", "model_points"):
        np.testing.assert_array_equal(getattr(back, name), getattr(meta, name))


def test_checkpoint_loads_with_weights_only_and_rebuilds_the_model(tmp_path, meta):
    config = load_train_config(SMALL, ["data.sources.0.path=/nowhere"])
    model = build_model(config.model, meta)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model(torch.rand(1, 3, 96, 128), torch.eye(3)[None] * 100).get("pred_logits").sum().backward()
    optimizer.step()
    training = {"optimizer": optimizer.state_dict(), "rng": [capture_rng_state()], "progress": {"step": 1}}
    path = tmp_path / "ckpt" / "last.pt"
    atomic_save(build_checkpoint(model=model, config_json=config.model_dump_json(), meta=meta, training=training), path)
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]  # no temp file left behind
    state = torch.load(path, weights_only=True)
    assert state["training"]["progress"]["step"] == 1
    restored, config_back, meta_back = load_trained_model(path)
    assert config_back == config and not restored.training
    assert np.array_equal(meta_back.obj_ids, meta.obj_ids)
    for (name, a), b in zip(model.state_dict().items(), restored.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_unwrap_model_removes_compile_wrapper(meta):
    config = load_train_config(SMALL, ["data.sources.0.path=/nowhere"])
    model = build_model(config.model, meta)
    assert unwrap_model(torch.compile(model)) is model


def test_bad_checkpoints_raise_one_line_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(CheckpointError, match=rf"^{garbage} is not a checkpoint \(neither a torch zip archive"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)
    with pytest.raises(CheckpointError, match="not a yolopose checkpoint"):
        load_checkpoint(foreign)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(foreign.read_bytes()[:-200])
    with pytest.raises(CheckpointError, match=rf"^{truncated} is a damaged torch zip archive") as info:
        load_checkpoint(truncated)
    assert "\n" not in str(info.value)


class _RunsACommand:
    def __reduce__(self):
        return (os.system, ("echo this must never run",))


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_a_checkpoint_holding_code_is_refused_without_advice_to_load_it_unsafely(tmp_path, zip_format):
    path = tmp_path / "evil.pt"
    torch.save({"model": _RunsACommand()}, path, _use_new_zipfile_serialization=zip_format)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert message.startswith(f"{path} is not a yolopose checkpoint: it holds Python objects"), message
    assert "system" in message and "weights_only" not in message and "\n" not in message
