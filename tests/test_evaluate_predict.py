"""`yolopose evaluate` and `yolopose predict` on a real checkpoint and real shards: the files, their content, errors."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from datagen.format.shards import DatasetReader
from tests.test_train import train_tiny
from yolopose.checkpoint import load_trained_model
from yolopose.cli import main
from yolopose.evaluate.evaluator import evaluate_checkpoint, evaluation_data_config, evaluation_loader
from yolopose.evaluate.inference import infer, per_image
from yolopose.predict import model_batch, shard_inputs


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("evaluate")
    return train_tiny(root, sequences=2, frames=3, steps=2)


def test_evaluate_writes_tables_metrics_curve_and_bop_csv(trained, tmp_path, capsys):
    checkpoint, data = trained
    out = tmp_path / "eval"
    assert main(["evaluate", str(checkpoint), str(data), "--out", str(out), "--score-threshold", "0.0",
                 "--workers", "0", "--device", "cpu"]) == 0  # fmt: skip
    assert "AUC ADD-S" in capsys.readouterr().out
    names = {"table.md", "table.csv", "metrics.json", "accuracy_curve.png", "yolopose_synth-test.csv",
             "instances.csv", "images.csv", "bop_table.md", "bop_table.csv"}  # fmt: skip
    assert {p.name for p in out.iterdir()} == names
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_images"] == 6 and metrics["score_threshold"] == 0.0
    assert metrics["AR_MSSD"] is not None and metrics["AR_VSD"] is None  # BOP's AR; VSD needs --models
    assert metrics["cardinality_error"] is not None
    assert metrics["intervals"]["scenes"] == 2 and metrics["intervals"]["auc_adds"]["low"] is not None
    assert metrics["inference_time_ms"]["images"] == 4  # the first 2 batches (of 1) are timing warm-up
    rows = (out / "yolopose_synth-test.csv").read_text().splitlines()
    assert rows[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(rows) > 1 and all(len(r.split(",")) == 7 for r in rows[1:])
    assert "MEAN" in (out / "table.md").read_text()


def test_one_inference_pass_gives_the_evaluation_and_the_diagnosis(trained, tmp_path):
    """yolopose.evaluate.diagnose.evaluate_and_diagnose: the figures of evaluate_checkpoint and of a diagnose pass,
    from one pass over the same batches."""
    from yolopose.evaluate.diagnose import diagnose_summary, evaluate_and_diagnose

    checkpoint, data = trained
    alone = evaluate_checkpoint(checkpoint, data, tmp_path / "alone", batch_size=8, score_threshold=0.0, device="cpu")
    result, poses = evaluate_and_diagnose(checkpoint, data, tmp_path / "one_pass", max_frames=None, threshold=0.0)
    assert {p.name for p in (tmp_path / "one_pass").iterdir()} == {p.name for p in (tmp_path / "alone").iterdir()}
    # Equal to rounding: torch's CPU kernels split their sums by the thread count, which follows the free cores
    # (yolopose.runtime.follow_free_cores) and may differ between passes. NaN: a class or column without values.
    assert result.class_mean == pytest.approx(alone.class_mean, rel=1e-6, nan_ok=True)
    assert result.cardinality_error == alone.cardinality_error and result.n_images == alone.n_images == 6
    assert np.allclose(result.add_s, alone.add_s, rtol=1e-6, atol=0.0, equal_nan=True)
    # The diagnosis medians are float32 pixel figures, whose sums follow the thread count too: a few float32 ulps
    # apart (up to a few 1e-6 relative on a 0.22 px spread).
    assert poses == pytest.approx(diagnose_summary(checkpoint, data, None, 0.0), rel=1e-5, nan_ok=True)


def test_predict_on_shards_writes_json_and_overlays(trained, tmp_path):
    checkpoint, data = trained
    out = tmp_path / "pred"
    assert main(["predict", str(checkpoint), str(data), "--out", str(out), "--max-frames", "2",
                 "--score-threshold", "0.0", "--device", "cpu"]) == 0  # fmt: skip
    jsons = sorted(out.glob("*.json"))
    assert len(jsons) == 2 and len(list(out.glob("*.png"))) == 2
    record = json.loads(jsons[0].read_text())
    assert record["detections"], "a threshold of 0 keeps every query's best class"
    # The first images are the inference loop's timing warm-up: no time, and the reason, instead of a -1.
    assert record["time_s"] is None and "warm the model up" in record["time_s_note"]
    det = record["detections"][0]
    assert det["obj_id"] in (1, 2, 3) and len(det["keypoints_2d"]) == 32
    assert np.allclose(np.asarray(det["R"]) @ np.asarray(det["R"]).T, np.eye(3), atol=1e-4)
    overlay = cv2.imread(str(out / f"{record['image']}.png"))
    assert overlay.shape[0] >= 480  # small images are drawn upscaled
    greenish = (overlay[..., 1] > 150) & (overlay[..., 0] < 100) & (overlay[..., 2] < 100)
    blueish = (overlay[..., 0] > 200) & (overlay[..., 1] < 150) & (overlay[..., 2] < 100)
    assert greenish.sum() > 50 and blueish.sum() > 50  # ground truth in green, predictions in blue


def test_predict_on_image_files_needs_a_camera(trained, tmp_path):
    checkpoint, _ = trained
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "frame.png"), np.full((96, 128, 3), 127, np.uint8))
    out = tmp_path / "pred"
    assert main(["predict", str(checkpoint), str(images), "--out", str(out), "--device", "cpu"]) == 2
    assert not out.exists()
    camera = ["--camera", "213.4", "213.5", "62.6", "48.3", "--score-threshold", "0.0"]
    assert main(["predict", str(checkpoint), str(images), "--out", str(out), *camera, "--device", "cpu"]) == 0
    assert json.loads((out / "frame.json").read_text())["image"] == "frame"
    assert (out / "frame.png").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["evaluate", "{tmp}/missing.pt", "{data}", "--out", "{tmp}/out"], "does not exist"),
        (["evaluate", "{ckpt}", "{tmp}", "--out", "{tmp}/out"], "manifest"),
        (["predict", "{ckpt}", "{tmp}/nothing", "--out", "{tmp}/out"], "does not exist"),
        (["evaluate", "{ckpt}", "{data}", "--out", "{tmp}/out", "--score-threshold", "2"], "--score-threshold"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(trained, tmp_path, capsys, args, message):
    checkpoint, data = trained
    assert main([a.format(tmp=tmp_path, data=data, ckpt=checkpoint) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("yolopose: error: ") and err.count("\n") == 1 and message in err
    assert not (tmp_path / "out").exists()


def test_cli_process_reports_bad_input_without_traceback(trained, tmp_path):
    checkpoint, _ = trained
    argv = ["evaluate", str(checkpoint), str(tmp_path), "--out", str(tmp_path / "out")]
    result = subprocess.run([sys.executable, "-m", "yolopose.cli", *argv], capture_output=True, text=True)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_usage_errors_are_one_line_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "ckpt.pt", "data"])  # --out missing
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err


def test_predict_feeds_the_model_what_the_evaluation_loader_serves(trained):
    checkpoint, data = trained
    model, config, _ = load_trained_model(checkpoint)
    loader = evaluation_loader(config, evaluation_data_config(data), batch_size=1, workers=0)
    item = next(shard_inputs(loader.dataset.datasets[0]))
    images, K, targets = model_batch(item, tuple(config.model.input_size))
    served_images, served_K, served_targets = next(iter(loader))
    assert (int(served_targets[0]["scene_id"]), int(served_targets[0]["im_id"])) == (item.scene_id, item.im_id)
    assert torch.equal(images, served_images) and torch.equal(K, served_K)
    # The one loop runs both; predict's target is the original image, so its detections are in its pixels.
    assert targets[0]["image_size"].tolist() == list(item.image.shape[:2])
    (_, predicted), (_, evaluated) = (
        next(per_image(infer(model, batches, torch.device("cpu")))) for batches in ([(images, K, targets)], loader)
    )
    np.testing.assert_array_equal(predicted.R, evaluated.R)
    scale = item.image.shape[1] / images.shape[-1]
    np.testing.assert_allclose(predicted.keypoints_2d, evaluated.keypoints_2d * scale, rtol=1e-5, atol=1e-3)


def test_evaluation_and_prediction_never_import_training():
    code = (
        "import sys, yolopose.evaluate.evaluator, yolopose.predict, yolopose.checkpoint, yolopose.runtime; "
        "print(sorted(m for m in sys.modules if m.startswith('yolopose.train')))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def _ground_truth_as_results(reader: DatasetReader, frames: range) -> list[str]:
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for i in frames:
        scene_id, im_id, _, labels = reader.labels(i)
        for k in range(len(labels)):
            R = " ".join(f"{v:.9g}" for v in labels.R[k].reshape(9))
            t = " ".join(f"{v * 1000:.9g}" for v in labels.t[k])
            rows.append(f"{scene_id},{im_id},{labels.obj_id[k]},0.9,{R},{t},0.05")
    return rows


def test_evaluate_scores_another_methods_bop_csv(trained, tmp_path, capsys):
    """A results CSV instead of a checkpoint: the ground truth written as results scores 100 with no cardinality
    error; leaving out one image's rows counts its instances as missed."""
    _, data = trained
    reader = DatasetReader(data)
    exact = tmp_path / "other-method_ycbv-test.csv"
    exact.write_text("\n".join(_ground_truth_as_results(reader, range(len(reader)))) + "\n")
    assert main(["evaluate", str(exact), str(data), "--out", str(tmp_path / "exact")]) == 0
    metrics = json.loads((tmp_path / "exact" / "metrics.json").read_text())
    assert metrics["n_images"] == len(reader) and metrics["cardinality_error"] == 0.0
    assert metrics["class_mean"]["auc_adds"] > 99.9 and metrics["class_mean"]["auc_add_s"] > 99.9
    assert "AUC ADD-S" in capsys.readouterr().out

    missing = tmp_path / "missing.csv"
    missing.write_text("\n".join(_ground_truth_as_results(reader, range(1, len(reader)))) + "\n")
    assert main(["evaluate", str(missing), str(data), "--out", str(tmp_path / "missing")]) == 0
    metrics = json.loads((tmp_path / "missing" / "metrics.json").read_text())
    assert metrics["cardinality_error"] == pytest.approx(len(reader.labels(0)[3]) / len(reader))

    unknown = tmp_path / "bad.csv"
    unknown.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,99,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n")
    assert main(["evaluate", str(unknown), str(data), "--out", str(tmp_path / "bad")]) == 2
    assert "object ids [99] are not in the object set" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
