"""The dataset manifest: `manifest.json` lists the complete shards and holds the dataset config.

A shard is listed only after it was written, fsynced and renamed into place, so anything the manifest lists is
complete and anything else is an interrupted write. Updates hold the manifest lock (datagen.format.locks), and
`shard_damage` checks a listed file against its entry (size, SHA-256).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

from datagen.format.atomic import file_sha256, write_text_atomic
from datagen.format.locks import acquire, release
from datagen.format.shards.schema import (
    DATASET_FORMAT,
    DATASET_FORMAT_VERSION,
    LOCK_NAME,
    MANIFEST_NAME,
    DatasetError,
    ShardRecord,
    json_normalised,
)

# Shard files whose SHA-256 matched in this process (shard_damage): (device, inode, size, mtime_ns, sha256).
_VERIFIED: set[tuple[int, int, int, int, str]] = set()
# The manifest key of the writer's shard plan (see init_dataset).
PLANNED_SHARDS_KEY = "planned_shards"


def init_dataset(dataset_dir: Path, config: dict, planned_shards: int | None = None) -> None:
    """Create a dataset directory with its manifest, or check that an existing one was made with the same config.

    `planned_shards`: how many shards the complete dataset has (the generator's or importer's plan), recorded so that
    `datagen verify` can name the shards still missing; a manifest made without it gets it on resume.
    """
    dataset_dir = Path(dataset_dir)
    config = json_normalised(config, f"the config of dataset {dataset_dir}")
    try:
        dataset_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(f"cannot create dataset directory {dataset_dir}: {err.strerror}") from None
    with manifest_lock(dataset_dir):
        if (dataset_dir / MANIFEST_NAME).exists():
            manifest = read_manifest(dataset_dir)
            differences = _config_differences(manifest.get("config"), config)
            if differences:
                raise DatasetError(
                    f"dataset {dataset_dir} was made with a different config: differs in keys {differences}; "
                    "give the options it was made with, or write into another directory"
                )
            if planned_shards is not None and PLANNED_SHARDS_KEY not in manifest:
                _write_manifest(dataset_dir, {**manifest, PLANNED_SHARDS_KEY: planned_shards})
            return
        manifest = {"format": DATASET_FORMAT, "version": DATASET_FORMAT_VERSION, "config": config, "shards": []}
        if planned_shards is not None:
            manifest[PLANNED_SHARDS_KEY] = planned_shards
        _write_manifest(dataset_dir, manifest)


def check_output_dir(dataset_dir: Path) -> None:
    """A dataset may be written only into a new or empty directory, or into an existing dataset (a resume)."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir() or (dataset_dir / MANIFEST_NAME).exists():
        return  # absent (created by init_dataset), a file (init_dataset names it), or a dataset
    try:
        entries = [p.name for p in dataset_dir.iterdir() if p.name != LOCK_NAME]
    except OSError as err:
        raise DatasetError(f"cannot list output directory {dataset_dir}: {err.strerror}") from None
    if entries:
        raise DatasetError(
            f"{dataset_dir} is not empty and not a dataset (no {MANIFEST_NAME}; holds e.g. {sorted(entries)[0]!r}): "
            "choose a new or empty directory"
        )


def dataset_config(dataset_dir: Path) -> dict:
    """The dataset-level config stored in the manifest by init_dataset."""
    return read_manifest(Path(dataset_dir))["config"]


def planned_shards(dataset_dir: Path, manifest: dict | None = None) -> int | None:
    """How many shards the complete dataset has, as its writer planned them; None if the manifest does not say.
    `manifest`: the manifest read_manifest returned, for a caller that has read it."""
    if manifest is None:
        manifest = read_manifest(Path(dataset_dir))
    value = manifest.get(PLANNED_SHARDS_KEY)
    if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
        raise DatasetError(f"{Path(dataset_dir) / MANIFEST_NAME}: {PLANNED_SHARDS_KEY} must be a positive integer")
    return value


def completed_shards(dataset_dir: Path, manifest: dict | None = None) -> dict[int, ShardRecord]:
    """The shards the manifest lists as complete, by shard index."""
    return {record.shard_index: record for record in manifest_records(Path(dataset_dir), manifest)}


def incomplete_files(dataset_dir: Path, manifest: dict | None = None) -> list[Path]:
    """Shard and shard temp files that the manifest does not list: interrupted (or still running) writes."""
    dataset_dir = Path(dataset_dir)
    listed = {record.file for record in manifest_records(dataset_dir, manifest)}
    return [path for path in sorted(dataset_dir.glob("shard_*.h5*")) if path.name not in listed]


def manifest_records(dataset_dir: Path, manifest: dict | None = None) -> list[ShardRecord]:
    if manifest is None:
        manifest = read_manifest(dataset_dir)
    path = dataset_dir / MANIFEST_NAME
    try:
        records = [ShardRecord(**entry) for entry in manifest["shards"]]
    except (TypeError, KeyError) as err:
        raise DatasetError(f"{path} has a malformed shard entry: {err}") from None
    return sorted(records, key=lambda r: r.shard_index)


def read_manifest(dataset_dir: Path) -> dict:
    path = dataset_dir / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(
            f"{path} is missing: not a dataset directory (make one with datagen generate or datagen import-bop)"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} cannot be read as JSON: {err}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{path} is not a {DATASET_FORMAT} manifest")
    if manifest.get("version") != DATASET_FORMAT_VERSION:
        raise DatasetError(f"{path} has version {manifest.get('version')}, this code reads {DATASET_FORMAT_VERSION}")
    if not isinstance(manifest.get("shards"), list) or "config" not in manifest:
        raise DatasetError(f"{path} needs a 'shards' list and a 'config'")
    return manifest


def _write_manifest(dataset_dir: Path, manifest: dict) -> None:
    """Replace the manifest atomically and durably (callers hold the manifest lock)."""
    text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    try:
        write_text_atomic(dataset_dir / MANIFEST_NAME, text, fsync=True)
    except OSError as err:
        raise DatasetError(f"cannot write {dataset_dir / MANIFEST_NAME}: {err.strerror}") from None


def add_to_manifest(dataset_dir: Path, record: ShardRecord) -> None:
    manifest = read_manifest(dataset_dir)
    others = [entry for entry in manifest["shards"] if entry.get("shard_index") != record.shard_index]
    manifest["shards"] = sorted([*others, asdict(record)], key=lambda entry: entry["shard_index"])
    _write_manifest(dataset_dir, manifest)


@contextmanager
def manifest_lock(dataset_dir: Path) -> Iterator[None]:
    """Exclusive lock for manifest updates (datagen.format.locks: also across machines on NFS); waits its turn."""
    path = dataset_dir / LOCK_NAME
    try:
        fd = acquire(path, f"manifest of {dataset_dir}", wait=True)
    except OSError as err:
        raise DatasetError(f"cannot write to dataset directory {dataset_dir}: {err.strerror}") from None
    try:
        yield
    finally:
        release(path, fd)


def shard_damage(dataset_dir: Path, record: ShardRecord, *, checksum: bool = True) -> str | None:
    """What is wrong with a listed shard's file against its manifest entry, or None: missing, another size, or
    (with `checksum`) another SHA-256.

    The hash reads every byte, so it is computed once per file and process: a file that passed is remembered by its
    identity (device, inode), size and modification time, and any write to it makes it checked again.
    """
    path = Path(dataset_dir) / record.file
    try:
        stat = path.stat()
    except FileNotFoundError:
        return "listed in the manifest but the file is missing"
    except OSError as err:
        return f"cannot be read ({err.strerror})"
    if stat.st_size != record.bytes:
        return f"size is {stat.st_size} bytes, the manifest says {record.bytes}"
    if not checksum:
        return None
    if _identity(stat, record.sha256) in _VERIFIED:
        return None
    try:
        digest = file_sha256(path)
    except OSError as err:
        return f"cannot be read ({err.strerror})"
    if digest != record.sha256:
        return "sha256 checksum does not match the manifest (corrupted or replaced file)"
    _VERIFIED.add(_identity(stat, record.sha256))
    return None


def remember_verified(dataset_dir: Path, record: ShardRecord) -> None:
    """A shard this process has just written and hashed (ShardWriter.commit): shard_damage need not hash it again."""
    _VERIFIED.add(_identity((Path(dataset_dir) / record.file).stat(), record.sha256))


def _identity(stat: os.stat_result, sha256: str) -> tuple[int, int, int, int, str]:
    return stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns, sha256


def listed_intact_shards(
    dataset_dir: Path,
    shards: Iterable[int],
    report: Callable[[str], None] | None = None,
    redo: str = "generating it again",
) -> dict[int, ShardRecord]:
    """The manifest's shards whose files match their entries; each listed one of `shards` that does not is dropped
    (to be written again) and reported as 'FILE: damage; {redo}'."""
    done = completed_shards(dataset_dir)
    for shard_index in shards:
        record = done.get(shard_index)
        damage = None if record is None else shard_damage(dataset_dir, record)
        if damage is not None:
            del done[shard_index]
            if report is not None:
                report(f"{Path(dataset_dir) / record.file}: {damage}; {redo}")
    return done


def _config_differences(old: object, new: object, path: str = "") -> list[str]:
    """Dotted keys where two JSON configs differ (the whole config, '<root>', if they are not both dicts)."""
    if isinstance(old, dict) and isinstance(new, dict):
        differences = []
        for key in sorted(set(old) | set(new)):
            key_path = f"{path}.{key}" if path else str(key)
            if key not in old or key not in new:
                differences.append(key_path)
            else:
                differences += _config_differences(old[key], new[key], key_path)
        return differences
    return [] if old == new else [path or "<root>"]
