"""Atomic file writes: a reader (or a crash) sees the old file or the complete new one, never a half-written one.

Every writer of results in the project (JSON, CSV, PNG, checkpoints) goes through `open_atomic`; shards have their own
commit protocol in datagen.shards because they also update the manifest.
"""

from __future__ import annotations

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
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes, *, fsync: bool = False) -> None:
    with open_atomic(path, fsync=fsync) as handle:
        handle.write(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))
