"""HDF5 shards and the dataset manifest: the contract every later step reads (layout in docs/shard-format.md).

A dataset directory holds `shard_XXXXXX.h5` files and `manifest.json`. A shard is written to a temp file, closed,
fsynced and renamed, and only then listed in the manifest, so anything the manifest lists is complete and anything
else is an interrupted write. Identical frames give byte-identical shard files (no timestamps, fixed object order).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import h5py
import numpy as np

from datagen.codecs import (
    IMAGE_ENCODINGS,
    CodecError,
    decode_depth,
    decode_image,
    decode_png16,
    encode_depth,
    encode_image,
    encode_png16,
)
from datagen.objects import IBB_EDGE_POINTS, N_FPS_KEYPOINTS, N_MODEL_POINTS, ObjectSetMeta

SHARD_FORMAT = "yolopose-shard"
SHARD_FORMAT_VERSION = 1
DATASET_FORMAT = "yolopose-dataset"
DATASET_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
TEMP_MARKER = ".tmp-"  # shard_XXXXXX.h5.tmp-<pid>: a shard being written
LOCK_NAME = "manifest.lock"
N_KEYPOINTS_2D = 32
# Open shard files a reader keeps per process (the oldest is closed first): each DataLoader worker holds its own.
MAX_OPEN_SHARDS = 64
# Chunk length of the per-frame encoded-byte datasets: they grow one frame at a time while a shard is written.
BYTES_CHUNK = 64

# Per-instance datasets: name -> (dtype, shape after the leading instance axis).
INSTANCE_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "obj_id": (np.int32, ()),
    "R": (np.float32, (3, 3)),
    "t": (np.float32, (3,)),
    "bbox_obj": (np.float32, (4,)),
    "bbox_visib": (np.float32, (4,)),
    "px_count_all": (np.int32, ()),
    "px_count_visib": (np.int32, ()),
    "visib_fract": (np.float32, ()),
    "keypoints_2d": (np.float32, (N_KEYPOINTS_2D, 2)),
}
# Per-frame fixed-size datasets (the encoded `images`, `depth`, `mask_visib` are vlen uint8).
FRAME_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "scene_id": (np.int32, ()),
    "im_id": (np.int32, ()),
    "K": (np.float64, (3, 3)),
    "image_size": (np.int32, (2,)),
    "inst_start": (np.int64, ()),
    "inst_count": (np.int32, ()),
}
ENCODED_FRAME_FIELDS: tuple[str, ...] = ("images", "depth", "mask_visib")
SHARD_ATTRS: tuple[str, ...] = (
    "format",
    "format_version",
    "shard_index",
    "source",
    "seed",
    "config",
    "image_encoding",
    "created_with",
)
OBJECT_FIELDS: tuple[str, ...] = (
    "obj_ids",
    "names",
    "diameters",
    "symmetric",
    "bbox_min",
    "bbox_size",
    "keypoints_ibb",
    "keypoints_fps",
    "model_points",
    "ibb_edge_points",
)

# fcntl locks exclude other processes only; this excludes other threads of the same process.
_MANIFEST_THREAD_LOCK = threading.Lock()


class DatasetError(ValueError):
    """A dataset directory, shard or frame that cannot be used; the message names the file or value."""


@dataclass
class FrameLabels:
    """Labels of the n object instances of one frame (arrays are cast to the shard dtypes on construction)."""

    obj_id: np.ndarray  # (n,) int32
    R: np.ndarray  # (n, 3, 3) float32, object to camera
    t: np.ndarray  # (n, 3) float32, metres
    bbox_obj: np.ndarray  # (n, 4) float32, x, y, w, h pixels (amodal)
    bbox_visib: np.ndarray  # (n, 4) float32, x, y, w, h pixels (visible part)
    px_count_all: np.ndarray  # (n,) int32
    px_count_visib: np.ndarray  # (n,) int32
    visib_fract: np.ndarray  # (n,) float32
    keypoints_2d: np.ndarray  # (n, 32, 2) float32, projected IBB-32, pixels

    def __post_init__(self) -> None:
        n = len(np.asarray(self.obj_id).reshape(-1))
        for name, (dtype, trailing) in INSTANCE_FIELDS.items():
            array = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            if array.shape != (n, *trailing):
                raise DatasetError(
                    f"FrameLabels.{name} must have shape {(n, *trailing)} for {n} instances, got {array.shape}"
                )
            setattr(self, name, array)

    def __len__(self) -> int:
        return len(self.obj_id)

    @classmethod
    def empty(cls) -> FrameLabels:
        return cls(**{name: np.zeros((0, *trailing), dtype) for name, (dtype, trailing) in INSTANCE_FIELDS.items()})

    @classmethod
    def concatenate(cls, parts: list[FrameLabels]) -> FrameLabels:
        if not parts:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in INSTANCE_FIELDS})

    def select(self, mask_or_index: np.ndarray | slice | int | list) -> FrameLabels:
        """The instances picked by a boolean mask, an index array, a slice or a single index (copies)."""
        if isinstance(mask_or_index, slice):
            index = np.arange(len(self))[mask_or_index]
        else:
            index = np.asarray(mask_or_index)
            if index.ndim == 0:
                index = index.reshape(1)
            if index.dtype == bool and index.shape != (len(self),):
                raise DatasetError(f"a selection mask must have shape ({len(self)},), got {index.shape}")
        return FrameLabels(**{name: getattr(self, name)[index] for name in INSTANCE_FIELDS})


@dataclass
class Frame:
    """One image with its camera and instance labels (the unit written to and read from shards)."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray  # (3, 3) float64
    scene_id: int
    im_id: int
    labels: FrameLabels
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no depth
    mask_visib: np.ndarray | None = None  # (H, W) uint16: 0 background, k + 1 = k-th instance of labels


@dataclass(frozen=True)
class ShardRecord:
    """A complete shard as listed in the manifest; `file` is relative to the dataset directory."""

    file: str
    shard_index: int
    frames: int
    instances: int
    sha256: str
    bytes: int


def shard_file_name(shard_index: int) -> str:
    return f"shard_{shard_index:06d}.h5"


# --------------------------------------------------------------------------------------------------------- manifest


def init_dataset(dataset_dir: Path, config: dict) -> None:
    """Create a dataset directory with its manifest, or check that an existing one was made with the same config."""
    dataset_dir = Path(dataset_dir)
    config = _json_normalised(config, f"the config of dataset {dataset_dir}")
    try:
        dataset_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(f"cannot create dataset directory {dataset_dir}: {err.strerror}") from None
    with _manifest_lock(dataset_dir):
        if (dataset_dir / MANIFEST_NAME).exists():
            differences = _config_differences(_read_manifest(dataset_dir).get("config"), config)
            if differences:
                raise DatasetError(
                    f"dataset {dataset_dir} was made with a different config: differs in keys {differences}"
                )
            return
        _write_manifest(
            dataset_dir,
            {"format": DATASET_FORMAT, "version": DATASET_FORMAT_VERSION, "config": config, "shards": []},
        )


def dataset_config(dataset_dir: Path) -> dict:
    """The dataset-level config stored in the manifest by init_dataset."""
    return _read_manifest(Path(dataset_dir))["config"]


def completed_shards(dataset_dir: Path) -> dict[int, ShardRecord]:
    """The shards the manifest lists as complete, by shard index."""
    return {record.shard_index: record for record in _manifest_records(Path(dataset_dir))}


def incomplete_files(dataset_dir: Path) -> list[Path]:
    """Shard and shard temp files that the manifest does not list: interrupted (or still running) writes."""
    dataset_dir = Path(dataset_dir)
    listed = {record.file for record in _manifest_records(dataset_dir)}
    return [path for path in sorted(dataset_dir.glob("shard_*.h5*")) if path.name not in listed]


def _manifest_records(dataset_dir: Path) -> list[ShardRecord]:
    manifest = _read_manifest(dataset_dir)
    path = dataset_dir / MANIFEST_NAME
    try:
        records = [ShardRecord(**entry) for entry in manifest["shards"]]
    except (TypeError, KeyError) as err:
        raise DatasetError(f"{path} has a malformed shard entry: {err}") from None
    return sorted(records, key=lambda r: r.shard_index)


def _read_manifest(dataset_dir: Path) -> dict:
    path = dataset_dir / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{path} is missing: not a dataset directory (create one with init_dataset)")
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
    """Replace the manifest atomically (callers hold the manifest lock)."""
    temp = dataset_dir / f"{MANIFEST_NAME}{TEMP_MARKER}{os.getpid()}"
    try:
        with open(temp, "w") as stream:
            json.dump(manifest, stream, indent=1, sort_keys=True)
            stream.write("\n")
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temp, dataset_dir / MANIFEST_NAME)
        _fsync_directory(dataset_dir)
    except OSError as err:
        temp.unlink(missing_ok=True)
        raise DatasetError(f"cannot write {dataset_dir / MANIFEST_NAME}: {err.strerror}") from None


def _add_to_manifest(dataset_dir: Path, record: ShardRecord) -> None:
    manifest = _read_manifest(dataset_dir)
    others = [entry for entry in manifest["shards"] if entry.get("shard_index") != record.shard_index]
    manifest["shards"] = sorted([*others, asdict(record)], key=lambda entry: entry["shard_index"])
    _write_manifest(dataset_dir, manifest)


@contextmanager
def _manifest_lock(dataset_dir: Path) -> Iterator[None]:
    """Exclusive lock for manifest updates: POSIX (fcntl) locks also work across machines on NFS."""
    path = dataset_dir / LOCK_NAME
    with _MANIFEST_THREAD_LOCK:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise DatasetError(f"cannot write to dataset directory {dataset_dir}: {err.strerror}") from None
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the lock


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


def _json_normalised(value: object, where: str) -> object:
    """A JSON round trip, so that configs compare equal however they were built (tuples, Paths, numpy scalars)."""
    try:
        return json.loads(json.dumps(value, sort_keys=True, default=_json_default))
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{where} is not JSON-serialisable: {err}") from None


def _json_default(value: object) -> object:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} {value!r}")


def _fsync_directory(directory: Path) -> None:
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


# ------------------------------------------------------------------------------------------------------ object meta


def write_object_meta(h5_group: h5py.Group, meta: ObjectSetMeta) -> None:
    """Write an ObjectSetMeta into `h5_group` (a shard's `objects/` group); datasets as in docs/shard-format.md."""
    ids = np.asarray(meta.obj_ids)
    if ids.ndim != 1 or len(ids) == 0 or np.any(np.diff(ids) <= 0):
        raise DatasetError(f"object ids must be a non-empty ascending list, got {ids.tolist()}")
    count = len(ids)
    arrays = {
        "obj_ids": (meta.obj_ids, np.int32, (count,)),
        "diameters": (meta.diameters, np.float32, (count,)),
        "symmetric": (meta.symmetric, bool, (count,)),
        "bbox_min": (meta.bbox_min, np.float32, (count, 3)),
        "bbox_size": (meta.bbox_size, np.float32, (count, 3)),
        "keypoints_ibb": (meta.keypoints_ibb, np.float32, (count, 32, 3)),
        "keypoints_fps": (meta.keypoints_fps, np.float32, (count, N_FPS_KEYPOINTS, 3)),
        "model_points": (meta.model_points, np.float32, (count, N_MODEL_POINTS, 3)),
    }
    for name, (values, dtype, expected) in arrays.items():
        array = np.asarray(values, dtype)
        if array.shape != expected:
            raise DatasetError(f"ObjectSetMeta.{name} must have shape {expected}, got {array.shape}")
        _create_dataset(h5_group, name, array)
    if len(meta.names) != count:
        raise DatasetError(f"ObjectSetMeta.names has {len(meta.names)} entries for {count} objects")
    _create_dataset(h5_group, "names", np.array(meta.names, dtype=h5py.string_dtype("utf-8")))
    _create_dataset(h5_group, "ibb_edge_points", IBB_EDGE_POINTS.astype(np.int32))
    models_info = _json_normalised(meta.models_info, "ObjectSetMeta.models_info")
    h5_group.attrs["models_info"] = json.dumps(models_info, sort_keys=True)


def read_object_meta(h5_group: h5py.Group) -> ObjectSetMeta:
    """Read an ObjectSetMeta from a shard's `objects/` group (a shard file itself is accepted too)."""
    group = h5_group["objects"] if "objects" in h5_group and "obj_ids" not in h5_group else h5_group
    where = f"{group.file.filename}:{group.name}"
    missing = [name for name in OBJECT_FIELDS if name not in group]
    if missing or "models_info" not in group.attrs:
        raise DatasetError(f"{where} is not an object set: lacks {missing or ['attribute models_info']}")
    if not np.array_equal(group["ibb_edge_points"][()], IBB_EDGE_POINTS):
        raise DatasetError(f"{where}/ibb_edge_points differs from this code's IBB-32 edge table (keypoint order)")
    try:
        models_info = json.loads(group.attrs["models_info"])
    except json.JSONDecodeError as err:
        raise DatasetError(f"{where} attribute models_info is not JSON: {err}") from None
    return ObjectSetMeta(
        obj_ids=group["obj_ids"][()].astype(np.int32),
        names=tuple(group["names"].asstr()[()].tolist()),
        diameters=group["diameters"][()].astype(np.float32),
        symmetric=group["symmetric"][()].astype(bool),
        bbox_min=group["bbox_min"][()].astype(np.float32),
        bbox_size=group["bbox_size"][()].astype(np.float32),
        keypoints_ibb=group["keypoints_ibb"][()].astype(np.float32),
        keypoints_fps=group["keypoints_fps"][()].astype(np.float32),
        model_points=group["model_points"][()].astype(np.float32),
        models_info=models_info,
    )


def _create_dataset(group: h5py.Group, name: str, data: np.ndarray) -> h5py.Dataset:
    # track_times=False: HDF5 would otherwise stamp object headers, and identical content would differ in bytes.
    return group.create_dataset(name, data=data, track_times=False)


def _create_bytes_dataset(group: h5py.Group, name: str) -> h5py.Dataset:
    return group.create_dataset(
        name,
        shape=(0,),
        maxshape=(None,),
        chunks=(BYTES_CHUNK,),
        dtype=h5py.vlen_dtype(np.uint8),
        track_times=False,
    )


def _package_version() -> str:
    try:
        return f"yolopose {version('yolopose')}"
    except PackageNotFoundError:
        return "yolopose (not installed)"


# ----------------------------------------------------------------------------------------------------------- writer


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
    ) -> None:
        if image_encoding not in IMAGE_ENCODINGS:
            raise DatasetError(f"unknown image encoding {image_encoding!r}; choose one of {list(IMAGE_ENCODINGS)}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise DatasetError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        if int(shard_index) < 0:
            raise DatasetError(f"shard_index must be >= 0, got {shard_index}")
        self.dataset_dir = Path(dataset_dir)
        _read_manifest(self.dataset_dir)  # fail now, not after rendering a whole shard
        self.shard_index = int(shard_index)
        self.objects = objects
        self.image_encoding = image_encoding
        self.jpeg_quality = int(jpeg_quality)
        self.path = self.dataset_dir / shard_file_name(self.shard_index)
        self.temp_path = self.dataset_dir / f"{self.path.name}{TEMP_MARKER}{os.getpid()}"
        self._frame_rows: dict[str, list] = {name: [] for name in FRAME_FIELDS}
        self._labels: list[FrameLabels] = []
        self._instances = 0
        # Depth and masks are all-or-nothing within a shard: the first frame decides (None = not decided yet).
        self._optional: dict[str, bool | None] = {"depth": None, "mask_visib": None}
        self._done = False
        config_json = json.dumps(_json_normalised(config, f"the config of shard {self.path}"), sort_keys=True)
        try:
            self._file = h5py.File(self.temp_path, "w", track_order=False, libver="latest")
        except OSError as err:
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
            self._images = _create_bytes_dataset(self._file, "images")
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

    def add(self, frame: Frame) -> None:
        """Append one frame; a frame that fails validation raises DatasetError and leaves the shard unchanged."""
        if self._done:
            raise DatasetError(f"{self.path}: add() after commit() or abort()")
        where = f"{self.path} frame {self.frames} (scene {frame.scene_id}, image {frame.im_id})"
        height, width = self._check_frame(frame, where)
        try:
            image_bytes = encode_image(frame.image, self.image_encoding, self.jpeg_quality)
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
                _create_dataset(self._file, name, np.array(rows, dtype).reshape(len(rows), *trailing))
            labels = FrameLabels.concatenate(self._labels)
            for name in INSTANCE_FIELDS:
                _create_dataset(self._file, name, getattr(labels, name))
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
            with _manifest_lock(self.dataset_dir):
                os.replace(self.temp_path, self.path)
                _fsync_directory(self.dataset_dir)
                _add_to_manifest(self.dataset_dir, record)
        except BaseException:
            self.abort()
            raise
        self._done = True
        return record

    def abort(self) -> None:
        """Drop the shard: close and delete the temp file (a no-op after commit)."""
        self._done = True
        if self._file.id.valid:
            self._file.close()
        self.temp_path.unlink(missing_ok=True)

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
                _create_bytes_dataset(self._file, name)
        elif expected != present:
            state = "has" if present else "lacks"
            raise DatasetError(f"{where} {state} {name}, unlike the earlier frames of this shard")


def _append_bytes(dataset: h5py.Dataset, index: int, data: bytes) -> None:
    dataset.resize((index + 1,))
    dataset[index] = np.frombuffer(data, np.uint8)


# ----------------------------------------------------------------------------------------------------------- reader


@dataclass
class _ShardArrays:
    """The small, per-frame and per-instance arrays of one shard, loaded once when the shard is first touched."""

    scene_id: np.ndarray
    im_id: np.ndarray
    K: np.ndarray
    image_size: np.ndarray
    inst_start: np.ndarray
    inst_count: np.ndarray
    labels: FrameLabels


class DatasetReader:
    """Random access to the frames of one dataset directory (every shard the manifest lists).

    Files are opened lazily and per process (handles are keyed by os.getpid()), so a reader built before a fork, as
    torch DataLoader workers do, opens its own handles in each worker. Pickling drops the handles too.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.shards: list[ShardRecord] = _manifest_records(self.root)
        if not self.shards:
            raise DatasetError(f"{self.root / MANIFEST_NAME} lists no shards")
        self._handles: dict[int, dict[int, h5py.File]] = {}
        self._arrays: dict[int, _ShardArrays] = {}
        scene_ids, im_ids, image_sizes = [], [], []
        for position, record in enumerate(self.shards):
            with _missing_datasets_are_errors(self._path(position)):
                shard = self._file(position)
                frames = len(shard["scene_id"])
                if frames != record.frames:
                    raise DatasetError(f"{self._path(position)} has {frames} frames, the manifest says {record.frames}")
                if position == 0:
                    self.objects: ObjectSetMeta = read_object_meta(shard["objects"])
                elif not np.array_equal(shard["objects/obj_ids"][()], self.objects.obj_ids):
                    raise DatasetError(
                        f"{self._path(position)} has objects {shard['objects/obj_ids'][()].tolist()}, "
                        f"{self.shards[0].file} has {self.objects.obj_ids.tolist()}"
                    )
                scene_ids.append(shard["scene_id"][()])
                im_ids.append(shard["im_id"][()])
                image_sizes.append(shard["image_size"][()])
        self.scene_ids: np.ndarray = np.concatenate(scene_ids).astype(np.int32)
        self.im_ids: np.ndarray = np.concatenate(im_ids).astype(np.int32)
        self.image_sizes: np.ndarray = np.concatenate(image_sizes).astype(np.int32)  # (F, 2) height, width
        self._offsets = np.cumsum([0] + [record.frames for record in self.shards])
        self.close()  # a reader is often built and then forked: leave no open handles behind

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int) -> Frame:
        position, local = self._locate(i)
        arrays = self._shard_arrays(position)
        shard = self._file(position)
        try:
            image = decode_image(shard["images"][local])
            depth = decode_depth(shard["depth"][local]) if "depth" in shard else None
            mask = decode_png16(shard["mask_visib"][local]) if "mask_visib" in shard else None
        except CodecError as err:
            raise DatasetError(f"{self._path(position)} frame {local}: {err}") from None
        return Frame(
            image=image,
            K=arrays.K[local].copy(),
            scene_id=int(arrays.scene_id[local]),
            im_id=int(arrays.im_id[local]),
            labels=self._frame_labels(arrays, local),
            depth=depth,
            mask_visib=mask,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, traceback: object) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"] = {}
        state["_arrays"] = {}
        return state

    def labels(self, i: int) -> tuple[int, int, np.ndarray, FrameLabels]:
        """scene_id, im_id, K and the labels of frame i, without decoding its image."""
        position, local = self._locate(i)
        arrays = self._shard_arrays(position)
        return (
            int(arrays.scene_id[local]),
            int(arrays.im_id[local]),
            arrays.K[local].copy(),
            self._frame_labels(arrays, local),
        )

    def image_bytes(self, i: int) -> bytes:
        """The encoded image of frame i as stored (JPEG or PNG, see image_encoding)."""
        position, local = self._locate(i)
        return self._file(position)["images"][local].tobytes()

    def image_encoding(self, i: int) -> str:
        position, _ = self._locate(i)
        return str(self._file(position).attrs["image_encoding"])

    def shard_labels(self, position: int) -> FrameLabels:
        """All instance labels of the shard at `position` in `shards` (frame-major order; a copy)."""
        return self._shard_arrays(position).labels.select(slice(None))

    def shard_attributes(self, position: int) -> dict:
        """Root attributes of the shard at `position` in `shards` (`config` parsed from JSON)."""
        attrs = {key: _attr_value(value) for key, value in self._file(position).attrs.items()}
        attrs["config"] = json.loads(attrs["config"])
        return attrs

    def close(self) -> None:
        """Close this process's file handles (those inherited from a parent process are left alone)."""
        for handle in self._handles.pop(os.getpid(), {}).values():
            handle.close()

    def _locate(self, i: int) -> tuple[int, int]:
        count = len(self)
        if not -count <= i < count:
            raise IndexError(f"frame {i} is out of range for {self.root} ({count} frames)")
        i = int(i) % count
        position = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return position, i - int(self._offsets[position])

    def _path(self, position: int) -> Path:
        return self.root / self.shards[position].file

    def _file(self, position: int) -> h5py.File:
        handles = self._handles.setdefault(os.getpid(), {})
        if position not in handles:
            if len(handles) >= MAX_OPEN_SHARDS:  # stay far below the open-file limit on datasets of many shards
                handles.pop(next(iter(handles))).close()
            path = self._path(position)
            if not path.is_file():
                raise DatasetError(f"{path} is listed in {self.root / MANIFEST_NAME} but missing")
            try:
                # Committed shards never change, so HDF5 file locking (unreliable on shared file systems) is off.
                shard = h5py.File(path, "r", locking=False)
            except OSError as err:
                raise DatasetError(f"{path} cannot be opened as HDF5: {err}") from None
            if shard.attrs.get("format") != SHARD_FORMAT or shard.attrs.get("format_version") != SHARD_FORMAT_VERSION:
                shard.close()
                raise DatasetError(f"{path} is not a {SHARD_FORMAT} version {SHARD_FORMAT_VERSION} file")
            handles[position] = shard
        return handles[position]

    def _shard_arrays(self, position: int) -> _ShardArrays:
        if position not in self._arrays:
            shard = self._file(position)
            with _missing_datasets_are_errors(self._path(position)):
                self._arrays[position] = _ShardArrays(
                    **{name: shard[name][()] for name in FRAME_FIELDS},
                    labels=FrameLabels(**{name: shard[name][()] for name in INSTANCE_FIELDS}),
                )
        return self._arrays[position]

    @staticmethod
    def _frame_labels(arrays: _ShardArrays, local: int) -> FrameLabels:
        start = int(arrays.inst_start[local])
        return arrays.labels.select(slice(start, start + int(arrays.inst_count[local])))


@contextmanager
def _missing_datasets_are_errors(path: Path) -> Iterator[None]:
    try:
        yield
    except KeyError as err:  # h5py's error for a missing dataset or group
        raise DatasetError(f"{path} is not a complete shard ({err.args[0]}); check it with datagen verify") from None


def _attr_value(value: object) -> object:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


__all__ = [
    "DatasetError",
    "DatasetReader",
    "Frame",
    "FrameLabels",
    "ShardRecord",
    "ShardWriter",
    "completed_shards",
    "dataset_config",
    "incomplete_files",
    "init_dataset",
    "read_object_meta",
    "write_object_meta",
]
