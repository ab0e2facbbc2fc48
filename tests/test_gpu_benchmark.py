"""benchmarks/gpu.py's CPU smoke mode in a real subprocess: it runs end to end and writes the JSON report."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu.py"


@pytest.mark.slow
def test_smoke_run_writes_the_report(tmp_path):
    out = tmp_path / "tmp.json"
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--device", "cpu", "--smoke", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=240,  # < 60 s on an idle CPU; the margin is for a shared machine
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    assert {"device", "torch", "config", "smoke", "input_size", "amp_dtype", "train", "inference", "render"} <= set(
        report
    )
    assert report["device"] == "cpu" and report["config"] == "small" and report["smoke"] is True
    (train,) = report["train"]
    assert train["batch_size"] == 2 and train["steps_per_s"] > 0 and train["images_per_s"] > 0
    measured = [row for row in report["inference"] if "ms_per_frame" in row]
    assert {(row["variant"], row["compiled"]) for row in measured} == {("base", False), ("A", False)}
    assert all(row["ms_per_frame"] > 0 and row["precision"] == "fp32" for row in measured)
    assert "skipped" in report["render"]
