"""Atomic writes: the target holds the old content or the complete new one, and no temp file is left."""

import pytest

from datagen.format.atomic import open_atomic, write_bytes_atomic, write_text_atomic


def test_write_replaces_content_and_leaves_no_temp(tmp_path):
    target = tmp_path / "table.md"
    write_text_atomic(target, "old\n")
    write_bytes_atomic(target, b"new\n", fsync=True)
    assert target.read_bytes() == b"new\n"
    assert [p.name for p in tmp_path.iterdir()] == ["table.md"]


def test_error_mid_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "last.pt"
    write_text_atomic(target, "complete checkpoint")
    with pytest.raises(RuntimeError), open_atomic(target) as handle:
        handle.write(b"half a checkp")
        raise RuntimeError("preempted")
    assert target.read_text() == "complete checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_unwritable_target_raises_and_creates_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        write_text_atomic(blocker / "out.json", "{}")
    assert [p.name for p in tmp_path.iterdir()] == ["file"]
