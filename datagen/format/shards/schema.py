"""The shard schema: file and dataset names, field dtypes and shapes, the frame and label records, the object group.

Layout in docs/shard-format.md. Identical frames give byte-identical shard files (no timestamps, fixed object order).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from datagen.format.objects import IBB_EDGE_POINTS, METRIC_POINTS, OBJECT_ARRAYS, ObjectSetMeta

SHARD_FORMAT = "yolopose-shard"
SHARD_FORMAT_VERSION = 1
DATASET_FORMAT = "yolopose-dataset"
DATASET_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
TEMP_MARKER = ".tmp-"  # shard_XXXXXX.h5.tmp-<pid>: a shard being written
LOCK_NAME = "manifest.lock"
WRITERS_LOCK_NAME = "writers.lock"  # one locked byte range per shard being written (shards.writer.lock_shard)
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
# The datasets of a shard's objects/ group: ObjectSetMeta's arrays, its names, and the IBB-32 edge table.
OBJECT_FIELDS: tuple[str, ...] = (*OBJECT_ARRAYS, "names", "ibb_edge_points")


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


def json_normalised(value: object, where: str) -> object:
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


def create_dataset(group: h5py.Group, name: str, data: np.ndarray) -> h5py.Dataset:
    # track_times=False: HDF5 would otherwise stamp object headers, and identical content would differ in bytes.
    return group.create_dataset(name, data=data, track_times=False)


def create_bytes_dataset(group: h5py.Group, name: str) -> h5py.Dataset:
    return group.create_dataset(
        name,
        shape=(0,),
        maxshape=(None,),
        chunks=(BYTES_CHUNK,),
        dtype=h5py.vlen_dtype(np.uint8),
        track_times=False,
    )


def write_object_meta(h5_group: h5py.Group, meta: ObjectSetMeta) -> None:
    """Write an ObjectSetMeta into `h5_group` (a shard's `objects/` group); datasets as in docs/shard-format.md."""
    problems = meta.shape_problems()
    if problems:
        raise DatasetError(f"ObjectSetMeta: {'; '.join(problems)}")
    for name, array in meta.to_arrays().items():
        create_dataset(h5_group, name, array)
    create_dataset(h5_group, "names", np.array(meta.names, dtype=h5py.string_dtype("utf-8")))
    create_dataset(h5_group, "ibb_edge_points", IBB_EDGE_POINTS.astype(np.int32))
    models_info = json_normalised(meta.models_info, "ObjectSetMeta.models_info")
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
    arrays = {name: group[name][()] for name in (*OBJECT_ARRAYS, METRIC_POINTS) if name in group}
    return ObjectSetMeta.from_arrays(arrays, group["names"].asstr()[()].tolist(), models_info, where)
