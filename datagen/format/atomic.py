"""Atomic file writes: a reader (or a crash) sees the old file or the complete new one, never a half-written one.

Every writer of results in the project (JSON, CSV, PNG, checkpoints, the manifest) goes through `open_atomic`; shards
have their own commit protocol (datagen.format.shards.writer) because h5py writes to a path and the rename must happen
under the manifest lock.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def open_atomic(path: str | Path, *, fsync: bool = False) -> Iterator[BinaryIO]:
    """A binary file handle on a temp file beside `path`, renamed over `path` when the block ends without error.

    On error the temp file is removed and `path` is untouched. `fsync` makes the content durable before the rename
    (for checkpoints, which must survive a power loss or a preempted node).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            yield handle
            if fsync:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(tmp, path)
        if fsync:
            fsync_directory(path.parent)  # the rename itself must survive a crash too
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes, *, fsync: bool = False) -> None:
    with open_atomic(path, fsync=fsync) as handle:
        handle.write(data)


def write_text_atomic(path: str | Path, text: str, *, fsync: bool = False) -> None:
    write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync)


def fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
