"""The main job end to end on a tiny budget, as a real subprocess: every output a user is pointed to exists."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_writes_table_curve_and_overlays(tmp_path: Path):
    out = tmp_path / "demo"
    command = [sys.executable, "-m", "pipelines.demo", "--out", str(out), "--obj-ids", "1", "2",
               "--sequences", "1", "--test-sequences", "1", "--epochs", "1", "--workers", "1"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    last = result.stdout.strip().splitlines()[-1]
    assert "done: table" in last and "learning curve" in last and "overlays" in last
    assert (out / "eval" / "table.md").is_file() and (out / "run" / "learning_curve.png").is_file()
    assert json.loads((out / "eval" / "metrics.json").read_text())
    assert len(list((out / "overlays").glob("*.png"))) >= 1
    # Training progress in a log file (stderr is a pipe here): a line per epoch and per held-out evaluation.
    assert "epoch 1/1 done" in result.stderr and "eval after epoch 1/1: AUC ADD-S" in result.stderr
    # A rerun resumes: the data and the finished run are reused, not redone.
    again = subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "already finished" in again.stderr and "nothing to do" in again.stderr
