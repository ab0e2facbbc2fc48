"""Exclusive locks on folders and files: the dataset manifest, each shard being written, a run folder, a study part.

One implementation for every writer that must be alone: a POSIX (fcntl) record lock on a byte range of a lock file,
with the holder (pid, host, start time) written into that range. The kernel drops the lock when its process ends,
however it ends (SIGKILL included), so a lock left by a killed process is simply taken by the next one, and the stale
holder record is overwritten; fcntl locks also work across machines on NFS. A second process is refused at once
(`LockHeldError`, one line naming the holder), or waits with `wait=True` (the manifest's short updates, which write
no holder record).

POSIX locks belong to a process, not to a file descriptor: a process that locked a range twice would hold one lock,
and closing either descriptor would drop it. So the ranges this process holds are tracked here, and a second attempt
on one of them waits (`wait=True`, another thread) or is refused like another process. Closing any descriptor of a
lock file drops all of the process's ranges in it: a process holds one range per lock file at a time (the shard
writer writes one shard at a time).
"""

from __future__ import annotations

import fcntl
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

# Bytes of one holder record: "PID HOST START" padded with spaces.
RECORD_BYTES = 128
# The lock file of a run folder (`yolopose train`); study parts lock ranges of their own file.
RUN_LOCK_NAME = "run.lock"

_held: set[tuple[str, int]] = set()  # (lock file, range index) that this process holds
_held_changed = threading.Condition()


class LockHeldError(ValueError):
    """Another process (or this one, elsewhere) holds the lock; the message names the holder and the lock file."""


def holder_record() -> bytes:
    """This process as a lock holder: pid, host and start time (UTC)."""
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return f"{os.getpid()} {socket.gethostname()} {started}".encode()[:RECORD_BYTES].ljust(RECORD_BYTES)


def describe_holder(record: bytes) -> str:
    fields = record.decode(errors="replace").split()
    if len(fields) != 3:
        return "pid unknown"  # the holder is between taking the lock and writing its record
    pid, host, started = fields
    return f"pid {pid} on {host} since {started}"


@contextmanager
def held_lock(path: str | Path, what: str, *, index: int = 0, wait: bool = False) -> Iterator[None]:
    """Hold range `index` of lock file `path` (created if absent) for the block.

    Refused: `LockHeldError("{what} (pid P on HOST since T; lock file PATH)")`; with `wait` the call blocks instead.
    An unwritable folder raises OSError naming the file.
    """
    fd = acquire(path, what, index=index, wait=wait)
    try:
        yield
    finally:
        release(path, fd, index=index)


def acquire(path: str | Path, what: str, *, index: int = 0, wait: bool = False) -> int:
    """held_lock without the block: returns the fd that holds the lock; `release(path, fd, index=index)` gives it up."""
    path = Path(path)
    key = (os.path.realpath(path), index)
    offset = RECORD_BYTES * index
    with _held_changed:
        while key in _held:
            if not wait:
                raise LockHeldError(f"{what} (held by this process; lock file {path})")
            _held_changed.wait()
        _held.add(key)
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            _forget(key)
            raise OSError(err.errno, f"cannot create lock file: {err.strerror}", str(path)) from None
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB), RECORD_BYTES, offset)
        except OSError:
            holder = describe_holder(os.pread(fd, RECORD_BYTES, offset))
            os.close(fd)
            _forget(key)
            raise LockHeldError(f"{what} ({holder}; lock file {path})") from None
        if _is_file_at(fd, path):
            break
        os.close(fd)  # locked a file its holder removed meanwhile (run_folder_lock's clean-up): lock the new one
    if not wait:  # a waiting lock is never refused, so nobody reads its holder: its file stays as it was
        os.pwrite(fd, holder_record(), offset)
    return fd


def _is_file_at(fd: int, path: Path) -> bool:
    try:
        here = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (held.st_dev, held.st_ino) == (here.st_dev, here.st_ino)


def release(path: str | Path, fd: int, *, index: int = 0) -> None:
    os.close(fd)  # closing releases the lock; the holder record stays until the next holder overwrites it
    _forget((os.path.realpath(Path(path)), index))


def _forget(key: tuple[str, int]) -> None:
    with _held_changed:
        _held.discard(key)
        _held_changed.notify_all()


@contextmanager
def run_folder_lock(folder: str | Path, what: str) -> Iterator[None]:
    """A folder that one process at a time may write (a training's run folder): created if absent, locked through
    its `run.lock`; a second process is refused naming the first. If the block fails in a folder this call created
    and left empty but for the lock, the folders it created are removed again: bad input leaves nothing behind."""
    folder = Path(folder)
    created = [parent for parent in (folder, *folder.parents) if not parent.exists()]
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(err.errno, f"cannot create {what}: {err.strerror}", str(folder)) from None
    lock_file = folder / RUN_LOCK_NAME
    with held_lock(lock_file, f"{folder} is in use by another {what}"):
        try:
            yield
        except BaseException:
            if created and [p.name for p in folder.iterdir()] == [RUN_LOCK_NAME]:
                lock_file.unlink()
                for parent in created:  # innermost first; stops at the first that is not empty
                    try:
                        parent.rmdir()
                    except OSError:
                        break
            raise
