"""ONNX export of a real checkpoint: onnxruntime matches PyTorch within 1e-4 at another batch size, the file carries
its object set, and postprocessing onnxruntime's outputs (the docs' example included) gives PyTorch's detections."""

import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from tests.test_train import train_tiny
from yolopose.checkpoint import load_trained_model
from yolopose.cli import main
from yolopose.data.dataset import PoseDataset, SourceConfig
from yolopose.evaluate.inference import infer
from yolopose.export import (
    OUTPUT_NAMES,
    ExportedForward,
    check_parity,
    example_inputs,
    postprocess_outputs,
    read_onnx_metadata,
)
from yolopose.predict import InputImage, model_batch, shard_inputs

DOCS_TRAINING = Path(__file__).resolve().parents[1] / "docs" / "training.md"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    return train_tiny(root, sequences=1, frames=2, steps=1)[0]


def test_export_cli_writes_a_graph_with_parity(checkpoint, tmp_path, capsys):
    out = tmp_path / "model.onnx"
    assert main(["export", str(checkpoint), str(out)]) == 0
    assert "max abs diff" in capsys.readouterr().out
    model, config, _ = load_trained_model(checkpoint)
    hw = tuple(config.model.input_size)
    diffs = check_parity(model, out, hw, batch=3)
    assert set(diffs) == set(OUTPUT_NAMES)
    assert max(diffs.values()) <= 1e-4, diffs

    runtime = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    images, K = example_inputs(hw, batch=1, seed=5)
    logits, boxes, keypoints, R, t, *_ = runtime.run(None, {"images": images.numpy(), "K": K.numpy()})
    n, o = config.model.num_queries, 3 + 1
    assert logits.shape == (1, n, o) and boxes.shape == (1, n, 4) and keypoints.shape == (1, n, 32, 2)
    assert R.shape == (1, n, 3, 3) and t.shape == (1, n, 3)
    with torch.no_grad():
        expected = ExportedForward(model)(images, K)
    np.testing.assert_allclose(t, expected[4].numpy(), atol=1e-4)
    # Standard ONNX only (no runtime-specific contrib ops), so any ONNX runtime can load the graph.
    assert {node.domain for node in onnx.load(str(out)).graph.node} <= {"", "ai.onnx"}


def test_export_of_a_missing_checkpoint_is_exit_2(tmp_path):
    assert main(["export", str(tmp_path / "missing.pt"), str(tmp_path / "m.onnx")]) == 2
    assert not (tmp_path / "m.onnx").exists()


@pytest.fixture(scope="module")
def exported(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "yolopose.onnx"
    assert main(["export", str(checkpoint), str(out)]) == 0
    return out


def test_the_file_carries_the_object_set_input_size_and_keypoints(checkpoint, exported):
    _, config, meta = load_trained_model(checkpoint)
    stored = read_onnx_metadata(exported)
    assert stored["obj_ids"] == meta.obj_ids.tolist() == [1, 2, 3] and stored["names"] == list(meta.names)
    assert stored["input_size"] == list(config.model.input_size) and stored["keypoints"] == "ibb32"
    np.testing.assert_allclose(stored["keypoints_3d_m"], meta.keypoints("ibb32"), atol=1e-6)
    runtime = onnxruntime.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    assert read_onnx_metadata(runtime) == stored


def test_postprocessing_onnxruntime_outputs_gives_the_pytorch_detections(checkpoint, exported):
    model, config, meta = load_trained_model(checkpoint)
    dataset = PoseDataset(
        SourceConfig(path=checkpoint.parents[1] / "shards"), config.data, "ibb32", input_size=config.model.input_size
    )
    item = next(shard_inputs(dataset))
    images, K_input, targets = model_batch(item, tuple(config.model.input_size))
    (expected,) = next(infer(model, [(images, K_input, targets)], torch.device("cpu"))).detections
    runtime = onnxruntime.InferenceSession(str(exported), providers=["CPUExecutionProvider"])
    outputs = runtime.run(None, {"images": images.float().numpy() / 255.0, "K": K_input.numpy()})
    (got,) = postprocess_outputs(outputs, meta.obj_ids, item.K[None], np.array([item.image.shape[:2]]), 0.0)
    assert len(got) == len(expected) == config.model.num_queries  # threshold 0: every query
    np.testing.assert_array_equal(got.obj_id, expected.obj_id)
    for name in ("score", "bbox", "R", "t", "keypoints_2d"):
        np.testing.assert_allclose(getattr(got, name), getattr(expected, name), atol=2e-3, err_msg=name)


def test_the_onnxruntime_example_of_the_docs_runs(checkpoint, exported, tmp_path, monkeypatch):
    text = DOCS_TRAINING.read_text(encoding="utf-8")
    example = text[text.index("## Export") :].split("```python\n", 1)[1].split("```", 1)[0]
    model, config, _ = load_trained_model(checkpoint)
    dataset = PoseDataset(
        SourceConfig(path=checkpoint.parents[1] / "shards"), config.data, "ibb32", input_size=config.model.input_size
    )
    frame = next(shard_inputs(dataset)).image
    cv2.imwrite(str(tmp_path / "image.png"), cv2.cvtColor(cv2.resize(frame, (640, 480)), cv2.COLOR_RGB2BGR))
    shutil.copy(exported, tmp_path / "yolopose.onnx")
    monkeypatch.chdir(tmp_path)
    printed = []
    monkeypatch.setattr("builtins.print", lambda *args, **kwargs: printed.append(" ".join(map(str, args))))
    namespace: dict = {}
    exec(compile(example, str(DOCS_TRAINING), "exec"), namespace)
    # The example prepared the input as `yolopose predict` does: the same detections as PyTorch on that image.
    image, K = namespace["image"], namespace["K"]
    item = InputImage("image", image, K, 0, 0, None)
    batch = model_batch(item, tuple(config.model.input_size))
    for threshold, got in ((0.5, namespace["detections"]), (0.0, None)):
        (expected,) = next(infer(model, [batch], torch.device("cpu"), score_threshold=threshold)).detections
        if got is None:
            (got,) = postprocess_outputs(namespace["outputs"], [1, 2, 3], K[None], [image.shape[:2]], threshold)
        np.testing.assert_array_equal(got.obj_id, expected.obj_id)
        np.testing.assert_allclose(got.t, expected.t, atol=2e-3)
    assert len(printed) == len(namespace["detections"])
    assert all(line.split(" (obj ")[0] in namespace["meta"]["names"] for line in printed)
