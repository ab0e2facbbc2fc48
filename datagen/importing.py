"""What every import of another dataset into shards shares: `datagen import-bop` (datagen.bop.importer) and
`datagen import-ycbv` (datagen.ycbv.importer) build on it.

- `ImportFormatError`: source files that cannot be imported (one line naming the file); `ImportFormatError` and
  `NativeFormatError` are its kinds.
- `ImportOptions`: the options every import takes (objects, scenes, shard size and image encoding), one spelling of
  their defaults, bounds and help; `ImportConfig` and `YcbvImportConfig` add their own.
- The pipeline: an import checks every selected frame before it writes anything: file headers here (`image_size`,
  `check_inside`), labels against the shard label rules (`check_instance_labels`). It then writes shards of
  `frames_per_shard` checked frames (`write_import_shards`), each shard read and labelled by the importer's own
  `read_frame`, resuming from the manifest. Work spread over processes goes through `map_in_workers`, the one process
  pool of both importers.
"""

from __future__ import annotations

import hashlib
import multiprocessing
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
from PIL import Image
from pydantic import Field, field_validator
from tqdm import tqdm

from datagen.format.cli import note
from datagen.format.codecs import PNG_END, image_encoding_of
from datagen.format.config import StrictConfig
from datagen.format.label_rules import first_failure, geometry_rules, value_rules
from datagen.format.objects import ObjectSetMeta
from datagen.format.shards import Frame, ShardRecord, ShardWriter, init_dataset
from datagen.format.shards.manifest import listed_intact_shards
from datagen.workers import worker_count

Item = TypeVar("Item")
Result = TypeVar("Result")


class ImportFormatError(ValueError):
    """A dataset or list file that cannot be imported, or an export target that cannot be written; the message names
    the file and the problem."""


def sorted_ids(value: list[int] | None) -> list[int] | None:
    """An id list option, sorted and without repeats; an empty or negative one is refused (None: all)."""
    if value is None:
        return None
    if not value or min(value) < 0:
        raise ValueError(f"an id list must be non-empty and non-negative (or omitted for all), got {value}")
    return sorted(set(value))


class ImportOptions(StrictConfig):
    """The options every import takes (the flags of `datagen import-bop` and `import-ycbv` take their defaults and
    help from here). Stored in the manifest with the importer's own, so a resume must match them."""

    obj_ids: list[int] | None = Field(
        None, description="only these objects; other instances are dropped (default: all)"
    )
    scene_ids: list[int] | None = Field(None, description="comma-separated scene ids (default: all)")
    frames_per_shard: int = Field(500, gt=0, le=10_000, description="frames per shard file")
    image_encoding: Literal["jpeg", "png"] = Field("jpeg", description="image encoding in the shards")
    jpeg_quality: int = Field(95, ge=1, le=100, description="JPEG quality 1..100 (JPEG sources are stored unchanged)")
    jpeg_subsampling: Literal["420", "444"] = Field("444", description="JPEG chroma subsampling (444: full colour)")

    @field_validator("obj_ids", "scene_ids")
    @classmethod
    def _sorted_ids(cls, value: list[int] | None) -> list[int] | None:
        return sorted_ids(value)


# An importer's checked frames are its own type (they need `scene_id` and `im_id` here); its ReadFrame reads one and
# labels it: the Frame and the bytes of its source image file.
ReadFrame = Callable[[Any, ObjectSetMeta], tuple[Frame, bytes]]


@dataclass(frozen=True)
class ImportSummary:
    """What an import did: counts over the whole selection (also the part an earlier run already imported)."""

    out_dir: Path
    source: str
    scenes: int
    frames: int
    instances: int
    invisible_instances: int  # visib_fract == 0: kept (see docs/bop.md)
    dropped_instances: int  # objects outside a restricted obj_ids
    shards: int
    shards_written: int
    shards_skipped: int  # already in the manifest (resume)
    obj_ids_restricted: bool = False  # whether obj_ids selected objects (only then can instances be dropped)
    extras: tuple[str, ...] = ()  # what the shards hold beside the images: "depth", "mask_visib"

    def format(self) -> str:
        dropped = f"; {self.dropped_instances} of objects outside --obj-ids dropped" if self.obj_ids_restricted else ""
        return (
            f"{self.out_dir}: {self.frames} frames from {self.scenes} scenes of {self.source}, "
            f"{self.instances} instances ({self.invisible_instances} with visib_fract 0, kept{dropped}); "
            f"{self.shards} shards ({self.shards_written} written, {self.shards_skipped} already complete)"
            f"{''.join(f', with {e}' for e in self.extras)}"
        )


# -- checks before anything is written -----------------------------------------------------------------------------


def check_inside(path: Path, folder: Path) -> Path:
    """A scene folder may itself be a symlink (e.g. onto shared storage), but its files must not lead out of it."""
    if path.is_symlink() and not path.resolve().is_relative_to(folder.resolve()):
        raise ImportFormatError(f"{path} is a symlink to {path.resolve()}, outside its scene folder")
    return path


def image_size(path: Path, folder: Path) -> tuple[int, int]:
    """(height, width) of an image file of `folder` from its header only; a PNG cut short (no IEND chunk at the end)
    is an error too."""
    if not path.is_file():
        raise ImportFormatError(f"{path} is missing")
    check_inside(path, folder)
    try:
        with Image.open(path) as image:
            size, is_png = (image.height, image.width), image.format == "PNG"
        with path.open("rb") as file:
            file.seek(max(path.stat().st_size - len(PNG_END), 0))
            ending = file.read()
    except (OSError, ValueError) as err:
        raise ImportFormatError(f"{path} is not a readable image: {err}") from None
    if is_png and ending != PNG_END:
        raise ImportFormatError(f"{path} is a truncated PNG (no IEND chunk at the end)")
    return size


def check_instance_labels(
    where: Sequence[str],
    labels: Mapping[str, np.ndarray],
    *,
    K: np.ndarray | None = None,
    object_keypoints: np.ndarray | None = None,
) -> None:
    """Raise ImportFormatError for the first instance that breaks a shard label rule (the rules `datagen verify`
    applies, datagen.format.label_rules): one line, `where[k]` (the instance's name) and the rule.

    `labels`: FrameLabels fields in shard units (t in metres), any subset. With K (n, 3, 3) and object_keypoints
    (n, 32, 3), also the geometry rule: the projected 3D box must cover bbox_obj (it does on every real instance).
    """
    if not len(where):
        return
    rules = value_rules(labels)
    failure = first_failure(rules)
    if failure is None and K is not None and object_keypoints is not None:
        rules = geometry_rules(object_keypoints, labels["R"], labels["t"], K, labels["bbox_obj"])
        failure = first_failure(rules)
        if failure is not None:
            k = failure[0]
            in_mm = geometry_rules(
                object_keypoints[k : k + 1],
                labels["R"][k : k + 1],
                labels["t"][k : k + 1] * 1000.0,
                K[k : k + 1],
                labels["bbox_obj"][k : k + 1],
            )
            if first_failure(in_mm) is None:
                raise ImportFormatError(f"{where[k]}: {failure[1]}; t looks like metres, BOP uses mm")
    if failure is not None:
        raise ImportFormatError(f"{where[failure[0]]}: {failure[1]}")


def selection_digest(frames: Sequence[Any]) -> str:
    """The SHA-256 of the (scene_id, im_id) list, stored in the manifest: the frame list decides the shard
    boundaries, so a resume with another list (e.g. an edited keyframe file) must fail."""
    text = ";".join(f"{f.scene_id}/{f.im_id}" for f in frames)
    return hashlib.sha256(text.encode()).hexdigest()


# -- reading and writing -------------------------------------------------------------------------------------------


def read_bytes(path: Path) -> bytes:
    """The bytes of a source file; one that cannot be read is a ImportFormatError naming it."""
    try:
        return path.read_bytes()
    except OSError as err:
        raise ImportFormatError(f"{path} cannot be read: {err.strerror}") from None


def decode(path: Path, decoder: Callable[[bytes], np.ndarray], data: bytes | None = None) -> np.ndarray:
    """`decoder` (datagen.format.codecs) applied to the file's bytes (or to `data`, its bytes read already)."""
    try:
        return decoder(read_bytes(path) if data is None else data)
    except ValueError as err:  # CodecError
        raise ImportFormatError(f"{path} cannot be decoded: {err}") from None


def init_import(out_dir: Path, stored: dict, frames: int, frames_per_shard: int) -> None:
    """Create the import's dataset directory and manifest (`stored` its config, a shard per `frames_per_shard` of
    the `frames` its plan), or check an existing one made with the same config (a resume)."""
    init_dataset(out_dir, stored, planned_shards=-(-frames // frames_per_shard))


def write_import_shards(
    out_dir: Path,
    frames: Sequence[Any],
    meta: ObjectSetMeta,
    source: str,
    stored: dict,
    frames_per_shard: int,
    read_frame: ReadFrame,
    *,
    workers: int,
    progress: bool,
) -> tuple[int, int]:
    """Write the checked frames as shards of `frames_per_shard` (resuming: shards in the manifest are skipped once
    their files match their entries; a missing or damaged one is written again, with a note), one
    worker process per shard (at most one per core); returns (shards, shards written now). `stored` is the
    manifest's config."""
    k = frames_per_shard
    chunks = [frames[i : i + k] for i in range(0, len(frames), k)]
    init_import(out_dir, stored, len(frames), k)
    done = listed_intact_shards(out_dir, range(len(chunks)), note, "importing it again")  # damaged: written again
    todo = [(s, chunks[s]) for s in range(len(chunks)) if s not in done]
    workers = worker_count(workers, len(todo))
    bar = tqdm(
        total=len(frames),
        initial=len(frames) - sum(len(chunk) for _, chunk in todo),
        unit="frame",
        desc=f"import {source}",
        disable=not progress,
    )
    write = partial(_write_shard, out_dir, meta=meta, source=source, config=stored, read_frame=read_frame)
    with bar:
        for record in map_in_workers(write, todo, workers):
            bar.update(record.frames)
    return len(chunks), len(todo)


def _write_shard(
    out_dir: Path,
    task: tuple[int, Sequence[Any]],
    *,
    meta: ObjectSetMeta,
    source: str,
    config: dict,
    read_frame: ReadFrame,
) -> ShardRecord:
    """Read and label the frames of one shard (task = shard index, frames) and commit it; the writer removes its
    temp file on any error."""
    shard_index, frames = task
    with ShardWriter(
        out_dir,
        shard_index,
        objects=meta,
        source=source,
        seed=-1,
        config=config,
        image_encoding=config["image_encoding"],
        jpeg_quality=config["jpeg_quality"],
        jpeg_subsampling=config["jpeg_subsampling"],
    ) as writer:
        for src in frames:
            frame, image_file = read_frame(src, meta)
            # A JPEG source into JPEG shards is stored byte for byte: re-encoding would only lose quality.
            passthrough = image_file if config["image_encoding"] == "jpeg" == image_encoding_of(image_file) else None
            writer.add(frame, image_bytes=passthrough)
        return writer.commit()


def map_in_workers(
    function: Callable[[Item], Result], items: Sequence[Item], workers: int, chunksize: int = 1
) -> Iterator[Result]:
    """function(item) of each item, in item order: in this process when workers is 1 or there is one item, else in
    up to `workers` spawned processes, `chunksize` items per task. The first failure in item order is raised; items
    still queued are then dropped and running ones finish (a shard they write stays valid; a rerun skips it)."""
    if workers == 1 or len(items) <= 1:
        yield from map(function, items)
        return
    # 'spawn': the parent may hold threads (torch, BLAS) that a forked child would inherit in a locked state.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers, len(items)), mp_context=context) as pool:
        try:
            yield from pool.map(function, items, chunksize=chunksize)
        except BaseException:
            pool.shutdown(cancel_futures=True)
            raise
