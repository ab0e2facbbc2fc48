"""A content-addressed on-disk cache for per-object analyses that take seconds (stable poses, convex decompositions).

An entry's name is the SHA-256 of its key: the mesh content (vertex and face bytes), the analysis parameters and the
versions of the libraries that compute it, so a changed mesh, parameter or library never reuses a stale entry.
Entries are written atomically (datagen.format.atomic), so processes computing the same entry at once are safe: each
writes the same bytes and the last rename wins. The directory is `$DATAGEN_CACHE_DIR`, else
`$XDG_CACHE_HOME/yolopose/datagen`, else `~/.cache/yolopose/datagen`. Deleting it only costs recomputation.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from datagen.format.atomic import write_bytes_atomic

CACHE_DIR_ENV = "DATAGEN_CACHE_DIR"


def cache_dir() -> Path:
    """The cache root (created on first write)."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "yolopose" / "datagen"


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of the mesh geometry (float64 vertices in metres, int64 faces): the content address of an object."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    return digest.hexdigest()


def entry_path(kind: str, key: dict, suffix: str) -> Path:
    """Where the entry of `kind` for `key` (a JSON-serialisable dict) lives."""
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    return cache_dir() / kind / f"{name}{suffix}"


def cached_arrays(kind: str, key: dict, compute: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The arrays stored under (kind, key), computed by `compute` and stored (.npz) when absent or unreadable."""
    path = entry_path(kind, key, ".npz")
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as stored:
                return {name: stored[name] for name in stored.files}
        except (OSError, ValueError, EOFError):  # a truncated or foreign file: recompute and replace it
            pass
    arrays = compute()
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buffer.getvalue())
    return arrays


def cached_file(kind: str, key: dict, suffix: str, compute: Callable[[], bytes]) -> Path:
    """A file stored under (kind, key), written from `compute()`'s bytes when absent or empty; returns its path."""
    path = entry_path(kind, key, suffix)
    if not (path.is_file() and path.stat().st_size > 0):
        data = compute()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, data)
    return path
