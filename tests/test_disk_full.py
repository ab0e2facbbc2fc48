"""A disk that fills up during training: one line with errno 28 and the file, the previous checkpoint intact.

The run folder is a real small file system (a tmpfs, mounted for the test and shrunk once the first checkpoint is
written), so the next checkpoint runs out of space halfway; it needs root to mount one and skips elsewhere.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_shards import make_dataset, make_object_set_meta

from tests.test_train import SMALL, TINY
from yolopose.checkpoint import load_checkpoint
from yolopose.cli import main
from yolopose.config import load_train_config
from yolopose.train.trainer import LAST, train


def mount(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *args], capture_output=True, text=True)


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A 64 MiB tmpfs at tmp_path/fs (shrink it with remount)."""
    point = tmp_path / "fs"
    point.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small file system (tmpfs) needs root")
    mounted = mount(["-t", "tmpfs", "-o", "size=64m", "tmpfs", str(point)])
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield point
    finally:
        subprocess.run(["umount", str(point)], check=True)


def test_a_full_disk_at_a_checkpoint_is_one_line_and_keeps_the_previous_one(small_fs: Path, tmp_path: Path, capsys):
    data = tmp_path / "data"
    make_dataset(data, make_object_set_meta(), shard_frames=(2, 2))  # 4 frames: 2 steps per epoch at batch 2
    run_dir = small_fs / "run"
    overrides = [*TINY, f"data.sources.0.path={data}", f"run.dir={run_dir}", "run.threads=1"]
    train(load_train_config(SMALL, [*overrides, "schedule.max_steps=1"]))
    checkpoint = run_dir / LAST
    size = checkpoint.stat().st_size
    stat = os.statvfs(small_fs)
    used = (stat.f_blocks - stat.f_bfree) * stat.f_frsize
    # Room for the log records of one more step, not for a second checkpoint beside the first.
    assert mount(["-o", f"remount,size={used + size // 2}", str(small_fs)]).returncode == 0

    code = main(["train", str(SMALL), *overrides, "schedule.max_steps=2"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("yolopose: error: [Errno 28] No space left on device"), err
    assert str(checkpoint) in lines[-1] and "Traceback" not in err
    assert load_checkpoint(checkpoint)["training"]["progress"]["step"] == 1  # the previous checkpoint, intact
    assert sorted(p.name for p in run_dir.iterdir() if ".tmp" in p.name) == []
