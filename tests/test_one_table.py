"""One table per model: scoring a model's own BOP CSV gives the table of scoring its checkpoint (the CSV holds every
detection the AUCs score; the score threshold is the cardinality error's), and honest timing for too few frames."""

import json

import pytest

from tests.test_train import train_tiny
from yolopose.checkpoint import load_trained_model
from yolopose.cli import builtin_configs_text, main
from yolopose.config import BUILTIN_CONFIG_DIR


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("one_table")
    return train_tiny(root, sequences=1, frames=4, steps=2)


def test_evaluating_the_csv_equals_evaluating_the_checkpoint(trained, tmp_path, capsys):
    checkpoint, data = trained
    common = ["--score-threshold", "0.5", "--device", "cpu", "--workers", "0"]
    assert main(["evaluate", str(checkpoint), str(data), "--out", str(tmp_path / "ckpt"), *common]) == 0
    csv = tmp_path / "ckpt" / "yolopose_synth-test.csv"
    rows = csv.read_text().splitlines()[1:]
    queries = load_trained_model(checkpoint)[1].model.num_queries
    assert len(rows) == 4 * queries  # every query of every image, whatever its score
    assert min(float(row.split(",")[3]) for row in rows) < 0.5  # below the threshold too
    assert main(["evaluate", str(csv), str(data), "--out", str(tmp_path / "csv"), "--score-threshold", "0.5"]) == 0
    by_checkpoint, by_csv = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("ckpt", "csv"))
    # The CSV holds t as float32 millimetres: the errors agree to float32 rounding, the AUCs (percent) to 1e-4.
    assert by_csv["class_mean"] == pytest.approx(by_checkpoint["class_mean"], abs=1e-4)
    assert by_csv["cardinality_error"] == by_checkpoint["cardinality_error"]
    printed = capsys.readouterr().out.splitlines()
    summaries = [line for line in printed if line.startswith("AUC ADD-S") and "ms/frame" in line]
    assert len(summaries) == 2 and summaries[0].rsplit("  ", 1)[0] == summaries[1].rsplit("  ", 1)[0]


def test_too_few_frames_to_time_say_so_instead_of_nan(trained, tmp_path, capsys):
    checkpoint, data = trained
    args = ["--max-frames", "2", "--device", "cpu", "--workers", "0"]
    assert main(["evaluate", str(checkpoint), str(data), "--out", str(tmp_path / "e"), *args]) == 0
    out, err = capsys.readouterr()
    assert "nan" not in out and "ms/frame not measured (the first 2 batches are timing warm-up)" in out
    assert "evaluate: batches 2/2 done in" in err  # progress of the pass, on stderr


def test_train_help_lists_every_builtin_config():
    text = builtin_configs_text()
    names = sorted(p.stem for p in BUILTIN_CONFIG_DIR.glob("*.yaml"))
    assert names == ["cpu", "paper", "small"]
    lines = text.splitlines()[1:]
    assert [line.split()[0] for line in lines] == names
    assert "efficientnet_lite0, 120 x 160 input" in lines[0] and "resnet50, 480 x 640 input" in lines[1]
