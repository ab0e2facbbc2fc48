"""ONNX export of a real checkpoint; onnxruntime matches PyTorch within 1e-4 at another batch size."""

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from tests.test_train import SMALL, TINY, make_dataset
from yolopose.checkpoint import load_trained_model
from yolopose.cli import main
from yolopose.config import load_train_config
from yolopose.export import OUTPUT_NAMES, ExportedForward, check_parity, example_inputs
from yolopose.train.trainer import LAST, train


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    data = make_dataset(root / "shards", sequences=1, frames=2)
    config = load_train_config(SMALL, [*TINY, f"data.sources.0.path={data}", f"run.dir={root / 'run'}",
                                       "schedule.max_steps=1"])  # fmt: skip
    train(config)
    return root / "run" / LAST


def test_export_cli_writes_a_graph_with_parity(checkpoint, tmp_path, capsys):
    out = tmp_path / "model.onnx"
    assert main(["export", str(checkpoint), str(out)]) == 0
    assert "max abs diff" in capsys.readouterr().out
    model, config, _ = load_trained_model(checkpoint)
    hw = tuple(config.data.input_size)
    diffs = check_parity(model, out, hw, batch=3)
    assert set(diffs) == set(OUTPUT_NAMES)
    assert max(diffs.values()) <= 1e-4, diffs

    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    images, K = example_inputs(hw, batch=1, seed=5)
    logits, boxes, keypoints, R, t, *_ = session.run(None, {"images": images.numpy(), "K": K.numpy()})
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
