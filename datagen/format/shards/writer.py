"""Writing one shard: frames into a temp file, then commit() renames it into place and lists it in the manifest."""

from __future__ import annotations

import json
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import h5py
import numpy as np

from datagen.format.atomic import file_sha256, fsync_directory
from datagen.format.codecs import (
    IMAGE_ENCODINGS,
    JPEG_SUBSAMPLINGS,
    CodecError,
    encode_depth,
    encode_image,
    encode_png16,
    image_encoding_of,
)
from datagen.format.locks import LockHeldError, acquire, release
from datagen.format.objects import ObjectSetMeta
from datagen.format.shards.manifest import add_to_manifest, manifest_lock, read_manifest, remember_verified
from datagen.format.shards.schema import (
    FRAME_FIELDS,
    INSTANCE_FIELDS,
    SHARD_FORMAT,
    SHARD_FORMAT_VERSION,
    TEMP_MARKER,
    WRITERS_LOCK_NAME,
    DatasetError,
    Frame,
    FrameLabels,
    ShardRecord,
    create_bytes_dataset,
    create_dataset,
    json_normalised,
    shard_file_name,
    write_object_meta,
)


def _package_version() -> str:
    try:
        return f"yolopose {version('yolopose')}"
    except PackageNotFoundError:
        return "yolopose (not installed)"


def lock_shard(dataset_dir: Path, shard_index: int) -> int:
    """An exclusive lock on writing one shard; returns the fd that holds it (ShardWriter releases it).

    One range per shard index in `writers.lock` (datagen.format.locks), so a second writer of the same shard, e.g. the
    same command started twice, fails at once naming the first one (pid, host, start time) instead of deleting its
    temp file, and no lock file per shard is left behind. A process writes one shard at a time.
    """
    dataset_dir = Path(dataset_dir)
    what = f"another writer is writing {dataset_dir / shard_file_name(shard_index)}"
    try:
        return acquire(dataset_dir / WRITERS_LOCK_NAME, what, index=shard_index)
    except LockHeldError as err:
        raise DatasetError(str(err)) from None
    except OSError as err:
        raise DatasetError(f"cannot write to dataset directory {dataset_dir}: {err.strerror}") from None


def remove_orphaned_temp_files(dataset_dir: Path, shard_index: int) -> list[Path]:
    """Delete the temp files a killed writer of this shard left behind (SIGKILL gives it no chance to clean up).

    Every producer (generator, BOP import) writes through ShardWriter, which calls this first. Safe because a shard
    not yet in the manifest belongs to exactly one running job: jobs get disjoint shard ranges.
    """
    orphans = sorted(Path(dataset_dir).glob(f"{shard_file_name(shard_index)}{TEMP_MARKER}*"))
    for path in orphans:
        path.unlink(missing_ok=True)
    return orphans


class ShardWriter:
    """Writes one shard: frames go into `<dir>/shard_XXXXXX.h5.tmp-<pid>`; commit() renames it and lists it.

    Use as a context manager: leaving the block without commit() (an exception, or simply not calling it) deletes the
    temp file, so a shard is either complete and in the manifest or absent.
    """

    def __init__(
        self,
        dataset_dir: Path,
        shard_index: int,
        *,
        objects: ObjectSetMeta,
        source: str,
        seed: int,
        config: dict,
        image_encoding: str = "jpeg",
        jpeg_quality: int = 90,
        jpeg_subsampling: str = "420",
    ) -> None:
        if image_encoding not in IMAGE_ENCODINGS:
            raise DatasetError(f"unknown image encoding {image_encoding!r}; choose one of {list(IMAGE_ENCODINGS)}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise DatasetError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        if jpeg_subsampling not in JPEG_SUBSAMPLINGS:
            raise DatasetError(f"jpeg_subsampling must be one of {list(JPEG_SUBSAMPLINGS)}, got {jpeg_subsampling!r}")
        if int(shard_index) < 0:
            raise DatasetError(f"shard_index must be >= 0, got {shard_index}")
        self.dataset_dir = Path(dataset_dir)
        read_manifest(self.dataset_dir)  # fail now, not after rendering a whole shard
        self.shard_index = int(shard_index)
        self.objects = objects
        self.image_encoding = image_encoding
        self.jpeg_quality = int(jpeg_quality)
        self.jpeg_subsampling = jpeg_subsampling
        self.path = self.dataset_dir / shard_file_name(self.shard_index)
        # Held until commit or abort: orphan clean-up below can then never delete a live writer's temp file.
        self._lock_fd: int | None = lock_shard(self.dataset_dir, self.shard_index)
        remove_orphaned_temp_files(self.dataset_dir, self.shard_index)
        self.temp_path = self.dataset_dir / f"{self.path.name}{TEMP_MARKER}{os.getpid()}"
        self._frame_rows: dict[str, list] = {name: [] for name in FRAME_FIELDS}
        self._labels: list[FrameLabels] = []
        self._instances = 0
        # Depth and masks are all-or-nothing within a shard: the first frame decides (None = not decided yet).
        self._optional: dict[str, bool | None] = {"depth": None, "mask_visib": None}
        self._done = False
        config_json = json.dumps(json_normalised(config, f"the config of shard {self.path}"), sort_keys=True)
        try:
            self._file = h5py.File(self.temp_path, "w", track_order=False, libver="latest")
        except OSError as err:
            self._release_lock()
            raise DatasetError(f"cannot create {self.temp_path}: {err}") from None
        try:
            attrs = self._file.attrs
            attrs["format"] = SHARD_FORMAT
            attrs["format_version"] = SHARD_FORMAT_VERSION
            attrs["shard_index"] = self.shard_index
            attrs["source"] = str(source)
            attrs["seed"] = int(seed)
            attrs["config"] = config_json
            attrs["image_encoding"] = image_encoding
            attrs["created_with"] = _package_version()
            write_object_meta(self._file.create_group("objects", track_order=False), objects)
            self._images = create_bytes_dataset(self._file, "images")
        except BaseException:
            self.abort()
            raise

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, traceback: object) -> None:
        if not self._done:
            self.abort()

    @property
    def frames(self) -> int:
        return len(self._frame_rows["scene_id"])

    def add(self, frame: Frame, *, image_bytes: bytes | None = None) -> None:
        """Append one frame; a frame that fails validation raises DatasetError and leaves the shard unchanged.

        `image_bytes`: frame.image already encoded in the shard's encoding (e.g. a source JPEG), stored unchanged
        instead of encoding frame.image again (which the caller decoded from these bytes).
        """
        if self._done:
            raise DatasetError(f"{self.path}: add() after commit() or abort()")
        where = f"{self.path} frame {self.frames} (scene {frame.scene_id}, image {frame.im_id})"
        height, width = self._check_frame(frame, where)
        if image_bytes is not None and image_encoding_of(image_bytes) != self.image_encoding:
            found = image_encoding_of(image_bytes) or "neither JPEG nor PNG"
            raise DatasetError(f"{where}: image_bytes are {found}, the shard stores {self.image_encoding}")
        try:
            if image_bytes is None:
                image_bytes = encode_image(frame.image, self.image_encoding, self.jpeg_quality, self.jpeg_subsampling)
            depth_bytes = None if frame.depth is None else encode_depth(frame.depth)
            mask_bytes = None if frame.mask_visib is None else encode_png16(np.asarray(frame.mask_visib))
        except CodecError as err:
            raise DatasetError(f"{where}: {err}") from None
        self._check_optional("depth", depth_bytes is not None, where)
        self._check_optional("mask_visib", mask_bytes is not None, where)
        index = self.frames
        _append_bytes(self._images, index, image_bytes)
        if depth_bytes is not None:
            _append_bytes(self._file["depth"], index, depth_bytes)
        if mask_bytes is not None:
            _append_bytes(self._file["mask_visib"], index, mask_bytes)
        rows = self._frame_rows
        rows["scene_id"].append(int(frame.scene_id))
        rows["im_id"].append(int(frame.im_id))
        rows["K"].append(np.asarray(frame.K, np.float64))
        rows["image_size"].append((height, width))
        rows["inst_start"].append(self._instances)
        rows["inst_count"].append(len(frame.labels))
        self._labels.append(frame.labels.select(slice(None)))  # a copy: callers may reuse their arrays
        self._instances += len(frame.labels)

    def commit(self) -> ShardRecord:
        """Finish the shard: write the label arrays, close, fsync, rename into place and list it in the manifest."""
        if self._done:
            raise DatasetError(f"{self.path}: commit() after commit() or abort()")
        try:
            for name, (dtype, trailing) in FRAME_FIELDS.items():
                rows = self._frame_rows[name]
                create_dataset(self._file, name, np.array(rows, dtype).reshape(len(rows), *trailing))
            labels = FrameLabels.concatenate(self._labels)
            for name in INSTANCE_FIELDS:
                create_dataset(self._file, name, getattr(labels, name))
            self._file.close()
            with open(self.temp_path, "rb") as stream:
                os.fsync(stream.fileno())
            record = ShardRecord(
                file=self.path.name,
                shard_index=self.shard_index,
                frames=self.frames,
                instances=self._instances,
                sha256=file_sha256(self.temp_path),
                bytes=self.temp_path.stat().st_size,
            )
            # Rename and list under one lock, so two writers of the same index cannot leave file and entry mismatched.
            with manifest_lock(self.dataset_dir):
                os.replace(self.temp_path, self.path)
                fsync_directory(self.dataset_dir)
                add_to_manifest(self.dataset_dir, record)
            remember_verified(self.dataset_dir, record)
        except BaseException:
            self.abort()
            raise
        self._done = True
        self._release_lock()
        return record

    def abort(self) -> None:
        """Drop the shard: close and delete the temp file (a no-op after commit)."""
        self._done = True
        if self._file.id.valid:
            self._file.close()
        self.temp_path.unlink(missing_ok=True)
        self._release_lock()

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            release(self.dataset_dir / WRITERS_LOCK_NAME, self._lock_fd, index=self.shard_index)
            self._lock_fd = None

    def _check_frame(self, frame: Frame, where: str) -> tuple[int, int]:
        image = np.asarray(frame.image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DatasetError(f"{where}: image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        height, width = image.shape[:2]
        K = np.asarray(frame.K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise DatasetError(f"{where}: K must be a finite 3x3 matrix, got shape {K.shape}")
        if not isinstance(frame.labels, FrameLabels):
            raise DatasetError(f"{where}: labels must be FrameLabels, got {type(frame.labels).__name__}")
        unknown = sorted(set(frame.labels.obj_id.tolist()) - set(np.asarray(self.objects.obj_ids).tolist()))
        if unknown:
            raise DatasetError(f"{where}: object ids {unknown} are not in the shard's object set")
        if frame.depth is not None and np.shape(frame.depth) != (height, width):
            raise DatasetError(f"{where}: depth must be ({height}, {width}), got {np.shape(frame.depth)}")
        if frame.mask_visib is not None:
            mask = np.asarray(frame.mask_visib)
            if mask.shape != (height, width) or mask.dtype != np.uint16:
                raise DatasetError(
                    f"{where}: mask_visib must be ({height}, {width}) uint16, got {mask.shape} {mask.dtype}"
                )
            if int(mask.max(initial=0)) > len(frame.labels):
                raise DatasetError(
                    f"{where}: mask_visib has label {mask.max()} but the frame has {len(frame.labels)} instances"
                )
        return height, width

    def _check_optional(self, name: str, present: bool, where: str) -> None:
        expected = self._optional[name]
        if expected is None:
            self._optional[name] = present
            if present:
                create_bytes_dataset(self._file, name)
        elif expected != present:
            state = "has" if present else "lacks"
            raise DatasetError(f"{where} {state} {name}, unlike the earlier frames of this shard")


def _append_bytes(dataset: h5py.Dataset, index: int, data: bytes) -> None:
    dataset.resize((index + 1,))
    dataset[index] = np.frombuffer(data, np.uint8)
