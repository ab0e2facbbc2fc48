"""Object metadata and keypoint layout: the numpy-only part of an object set (no meshes).

`ObjectSetMeta` is what every shard stores and what the model, losses and metrics read; the keypoint order and edge
table are defined here exactly once. Meshes and their loading live in `datagen.objects`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

# PoseCNN's symmetric set for ADD-S (024_bowl, 036_wood_block, 051_large_clamp, 052_extra_large_clamp, 061_foam_brick).
POSECNN_SYMMETRIC_IDS: tuple[int, ...] = (13, 16, 19, 20, 21)
N_MODEL_POINTS = 1500
N_FPS_KEYPOINTS = 8

YCBV_NAMES: dict[int, str] = {
    1: "002_master_chef_can",
    2: "003_cracker_box",
    3: "004_sugar_box",
    4: "005_tomato_soup_can",
    5: "006_mustard_bottle",
    6: "007_tuna_fish_can",
    7: "008_pudding_box",
    8: "009_gelatin_box",
    9: "010_potted_meat_can",
    10: "011_banana",
    11: "019_pitcher_base",
    12: "021_bleach_cleanser",
    13: "024_bowl",
    14: "025_mug",
    15: "035_power_drill",
    16: "036_wood_block",
    17: "037_scissors",
    18: "040_large_marker",
    19: "051_large_clamp",
    20: "052_extra_large_clamp",
    21: "061_foam_brick",
}

# Corner i of the 3D box is min + size * CORNER_BITS[i] (bits of i for x, y, z).
CORNER_BITS = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64)
# The 12 box edges as (first corner, second corner): pairs of corners differing in one bit.
BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1], dtype=np.int32)
# Per edge, the indices into IBB-32 of its four collinear points A, B, C, D = corner, 1/3, 2/3, corner.
IBB_EDGE_POINTS = np.array([(a, 8 + 2 * e, 9 + 2 * e, b) for e, (a, b) in enumerate(BOX_EDGES)], dtype=np.int32)
IBB_CROSS_RATIO = 4.0 / 3.0
N_IBB_KEYPOINTS = 8 + 2 * len(BOX_EDGES)  # 32

# The 2D keypoint representations a model can predict; model.keypoints of the training config picks one for the
# model, the loader, the loss and predict alike (it is stored with the checkpoint).
KeypointRepresentation = Literal["ibb32", "bb8", "fps8"]
# The points ADD / ADD-S use: the 1500 sampled model_points, or YCB-Video's points.xyz (ObjectSetMeta.metric_points).
MetricPointsSource = Literal["sampled", "points.xyz"]
METRIC_POINTS = "metric_points"  # the optional array of a stored object set
DEFAULT_KEYPOINTS: KeypointRepresentation = "ibb32"  # the paper's
SHARD_KEYPOINTS: KeypointRepresentation = "ibb32"  # what FrameLabels.keypoints_2d holds


@dataclass(frozen=True)
class KeypointLayout:
    """What a keypoint representation is: its point count and which of its points lie on one box edge."""

    count: int
    # Polylines (rows of keypoint indices) along the 3D box edges, for drawing; none for FPS points.
    edge_lines: np.ndarray
    # IBB-32: every box edge holds 4 collinear points A, B, C, D (IBB_EDGE_POINTS), so the cross-ratio loss applies.
    has_ibb_edges: bool


KEYPOINT_LAYOUTS: dict[str, KeypointLayout] = {
    "ibb32": KeypointLayout(N_IBB_KEYPOINTS, IBB_EDGE_POINTS, has_ibb_edges=True),
    "bb8": KeypointLayout(8, BOX_EDGES, has_ibb_edges=False),
    "fps8": KeypointLayout(N_FPS_KEYPOINTS, np.zeros((0, 2), np.int32), has_ibb_edges=False),
}


def keypoint_layout(representation: str) -> KeypointLayout:
    """The layout of 'ibb32', 'bb8' or 'fps8'; raises ObjectSetError naming the choices for anything else."""
    if representation not in KEYPOINT_LAYOUTS:
        raise ObjectSetError(
            f"unknown keypoint representation {representation!r}; choose one of {sorted(KEYPOINT_LAYOUTS)}"
        )
    return KEYPOINT_LAYOUTS[representation]


class ObjectSetError(ValueError):
    """A models directory or object selection that cannot be used; the message names the file or id."""


class ObjectSetMismatchError(ObjectSetError):
    """Two object sets that are not the same objects (check_object_set); the one-line message names both."""


def box_corners(bbox_min: np.ndarray, bbox_size: np.ndarray) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned box, in the CORNER_BITS order."""
    return np.asarray(bbox_min, np.float64) + np.asarray(bbox_size, np.float64) * CORNER_BITS


def ibb_keypoints(bbox_min: np.ndarray, bbox_size: np.ndarray) -> np.ndarray:
    """IBB-32 keypoints (32, 3): the 8 corners, then per edge the points at 1/3 and 2/3 from its first corner."""
    corners = box_corners(bbox_min, bbox_size)
    a, b = corners[BOX_EDGES[:, 0]], corners[BOX_EDGES[:, 1]]
    interior = np.stack([a + (b - a) / 3.0, a + 2.0 * (b - a) / 3.0], axis=1).reshape(-1, 3)
    return np.concatenate([corners, interior], axis=0)


def farthest_point_sampling(points: np.ndarray, k: int, start: np.ndarray | None = None) -> np.ndarray:
    """k points of `points` chosen greedily, each farthest from those already chosen (PVNet's FPS).

    Starts from the point farthest from `start` (default: the centroid), so the result is deterministic.
    """
    points = np.asarray(points, np.float64)
    origin = points.mean(axis=0) if start is None else np.asarray(start, np.float64)
    chosen = [int(np.argmax(np.linalg.norm(points - origin, axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


# The array fields of ObjectSetMeta, each (dtype, shape per object) (the leading axis is the object), in their stored
# order; `names` (one string per object) and `models_info` (a JSON dict) are its other fields. Shards (schema.py),
# verify and checkpoints store and check exactly these, through to_arrays / from_arrays / shape_problems.
OBJECT_ARRAYS: dict[str, tuple[type, tuple[int, ...]]] = {
    "obj_ids": (np.int32, ()),
    "diameters": (np.float32, ()),  # metres
    "symmetric": (np.bool_, ()),  # ADD-S and SLoss; decided when the set is loaded (symmetric_ids)
    "bbox_min": (np.float32, (3,)),
    "bbox_size": (np.float32, (3,)),
    "keypoints_ibb": (np.float32, (N_IBB_KEYPOINTS, 3)),
    "keypoints_fps": (np.float32, (N_FPS_KEYPOINTS, 3)),
    "model_points": (np.float32, (N_MODEL_POINTS, 3)),
}


@dataclass(frozen=True)
class ObjectSetMeta:
    """The array form of an object set: what shards store and what the model, losses and metrics read.

    Objects are in ascending obj_id; the model's class index of an object is its position here.
    """

    obj_ids: np.ndarray  # (O,) int32
    names: tuple[str, ...]
    diameters: np.ndarray  # (O,) float32, metres
    symmetric: np.ndarray  # (O,) bool
    bbox_min: np.ndarray  # (O, 3) float32
    bbox_size: np.ndarray  # (O, 3) float32
    keypoints_ibb: np.ndarray  # (O, 32, 3) float32
    keypoints_fps: np.ndarray  # (O, 8, 3) float32
    model_points: np.ndarray  # (O, N_MODEL_POINTS, 3) float32
    models_info: dict = field(default_factory=dict, repr=False)  # BOP models_info (mm), keys are str(obj_id)
    # ADD / ADD-S points when they are not model_points: YCB-Video's points.xyz (the PoseCNN toolbox's) mapped into
    # the model frame, (O, P, 3) float32 metres, any P. None: ADD / ADD-S use the sampled model_points.
    metric_points: np.ndarray | None = field(default=None, repr=False)

    @property
    def metric_points_source(self) -> MetricPointsSource:
        """Which points ADD / ADD-S use: 'sampled' (model_points) or 'points.xyz' (metric_points)."""
        return "sampled" if self.metric_points is None else "points.xyz"

    def points_for_metrics(self, class_index: int) -> np.ndarray:
        """The (P, 3) points ADD / ADD-S use for one class (metric_points if the set has them, else model_points)."""
        points = self.model_points if self.metric_points is None else self.metric_points
        return points[class_index]

    @property
    def num_objects(self) -> int:
        return len(self.obj_ids)

    def shape_problems(self) -> list[str]:
        """Why this set cannot be stored (empty or unsorted ids, array shapes off OBJECT_ARRAYS, a name count)."""
        ids = np.asarray(self.obj_ids)
        problems = []
        if ids.ndim != 1 or len(ids) == 0 or np.any(np.diff(ids) <= 0):
            problems.append(f"obj_ids {ids.tolist()} must be a non-empty ascending list")
        count = ids.size
        for name, (_, per_object) in OBJECT_ARRAYS.items():
            shape, expected = np.shape(getattr(self, name)), (count, *per_object)
            if shape != expected:
                problems.append(f"{name} must have shape {expected}, got {shape}")
        if len(self.names) != count:
            problems.append(f"names has {len(self.names)} entries for {count} objects")
        if self.metric_points is not None:
            shape = np.shape(self.metric_points)
            if len(shape) != 3 or shape[0] != count or shape[1] < 1 or shape[2] != 3:
                problems.append(f"metric_points must have shape ({count}, P, 3), got {shape}")
        return problems

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The array fields in their stored dtypes (OBJECT_ARRAYS); raises ObjectSetError if shape_problems."""
        problems = self.shape_problems()
        if problems:
            raise ObjectSetError(f"ObjectSetMeta: {'; '.join(problems)}")
        arrays = {name: np.ascontiguousarray(getattr(self, name), dtype) for name, (dtype, _) in OBJECT_ARRAYS.items()}
        if self.metric_points is not None:
            arrays[METRIC_POINTS] = np.ascontiguousarray(self.metric_points, np.float32)
        return arrays

    @classmethod
    def from_arrays(
        cls, arrays: Mapping[str, np.ndarray], names: Sequence[str], models_info: dict, where: str = "object set"
    ) -> ObjectSetMeta:
        """The inverse of to_arrays (arrays cast to the OBJECT_ARRAYS dtypes, metric_points optional); shapes are
        checked by the caller."""
        missing = [name for name in OBJECT_ARRAYS if name not in arrays]
        if missing:
            raise ObjectSetError(f"{where} lacks the arrays {missing}")
        values = {name: np.asarray(arrays[name]).astype(dtype) for name, (dtype, _) in OBJECT_ARRAYS.items()}
        if METRIC_POINTS in arrays:
            values[METRIC_POINTS] = np.asarray(arrays[METRIC_POINTS]).astype(np.float32)
        return cls(names=tuple(str(n) for n in names), models_info=dict(models_info), **values)

    @property
    def keypoints_bb(self) -> np.ndarray:
        return self.keypoints_ibb[:, :8]

    def class_index(self, obj_ids: np.ndarray | Sequence[int]) -> np.ndarray:
        """Map BOP obj_ids to class indices; raises ObjectSetError for ids not in the set."""
        obj_ids = np.asarray(obj_ids, dtype=np.int64)
        index = np.searchsorted(self.obj_ids, obj_ids)
        valid = (index < len(self.obj_ids)) & (self.obj_ids[np.minimum(index, len(self.obj_ids) - 1)] == obj_ids)
        if not np.all(valid):
            raise ObjectSetError(
                f"object ids {sorted(set(obj_ids[~valid].tolist()))} are not in the object set {self.obj_ids.tolist()}"
            )
        return index

    def keypoints(self, representation: str) -> np.ndarray:
        """3D keypoints (O, K, 3) of a representation: 'ibb32', 'bb8' or 'fps8' (KEYPOINT_LAYOUTS)."""
        keypoint_layout(representation)
        table = {"ibb32": self.keypoints_ibb, "bb8": self.keypoints_bb, "fps8": self.keypoints_fps}
        return table[representation]


def transform_to_bop(transform: np.ndarray) -> list[float]:
    bop = np.array(transform, np.float64)
    bop[:3, 3] *= 1000.0
    return bop.reshape(-1).tolist()


def _transform_from_bop(values: Sequence[float], where: str) -> np.ndarray:
    transform = np.asarray(values, np.float64)
    if transform.size != 16:
        raise ObjectSetError(f"{where}: a discrete symmetry must have 16 values, got {transform.size}")
    transform = transform.reshape(4, 4)
    transform[:3, 3] /= 1000.0
    return transform


def symmetries_from_models_info(entry: dict, where: str) -> tuple[list[np.ndarray], list[dict]]:
    """A BOP models_info entry's symmetries in metres: discrete 4x4 transforms and continuous axis/offset dicts."""
    discrete = [_transform_from_bop(s, where) for s in entry.get("symmetries_discrete", [])]
    continuous = [
        {"axis": np.asarray(s["axis"], np.float64), "offset": np.asarray(s.get("offset", [0, 0, 0])) / 1000.0}
        for s in entry.get("symmetries_continuous", [])
    ]
    return discrete, continuous


def geometry_from_models_info(entry: dict, where: str) -> tuple[float, np.ndarray, np.ndarray]:
    """A BOP models_info entry's diameter, box min and box size in metres; `where` names the file and the object.

    All seven values (diameter, min_x..z, size_x..z) must be JSON numbers: a missing one or a string is an error,
    not a value guessed from the mesh.
    """
    keys = ["diameter"] + [f"{k}_{a}" for k in ("min", "size") for a in "xyz"]
    missing = [k for k in keys if k not in entry]
    if missing:
        raise ObjectSetError(f"{where}: {', '.join(missing)} missing (BOP needs the diameter and the 3D box)")
    bad = [k for k in keys if isinstance(entry[k], bool) or not isinstance(entry[k], int | float)]
    if bad:
        raise ObjectSetError(f"{where}: {bad[0]} must be a number (millimetres), got {entry[bad[0]]!r}")
    values = np.array([float(entry[k]) for k in keys]) / 1000.0
    if values[0] <= 0 or np.any(values[4:] <= 0):
        raise ObjectSetError(f"{where}: the diameter and box sizes must be positive (millimetres)")
    return float(values[0]), values[1:4], values[4:]


def read_models_info(models_dir: Path) -> dict[int, dict]:
    path = Path(models_dir) / "models_info.json"
    if not Path(models_dir).is_dir():
        raise ObjectSetError(f"models directory {models_dir} does not exist")
    if not path.is_file():
        raise ObjectSetError(f"{path} is missing: a BOP models directory needs models_info.json")
    try:
        raw = json.loads(path.read_text())
        return {int(k): dict(v) for k, v in raw.items()}
    except (json.JSONDecodeError, ValueError, TypeError, AttributeError) as err:
        raise ObjectSetError(f"{path} is not a valid BOP models_info.json: {err}") from None


# Object sets with the same ids whose geometry differs by more than this (metres) hold different objects: exports of
# one mesh differ by less (the textured YCB-V meshes and BOP's: 0.33 mm at most), the built-in stand-ins by
# centimetres, and 1 mm moves the ADD(-S) threshold (a tenth of the diameter) by 0.1 mm at most.
OBJECT_SET_TOLERANCE_M = 1e-3
# What makes two object sets the same objects, besides their ids in order.
OBJECT_SET_GEOMETRY = ("diameters", "bbox_min", "bbox_size", "keypoints_ibb")


def check_object_set(
    objects: ObjectSetMeta, reference: ObjectSetMeta, where: str, reference_name: str = "the model"
) -> None:
    """The one object-set rule: `objects` (of `where`) must be `reference`'s objects, or ObjectSetMismatchError.

    The same objects: the same obj_ids in the same order (the model's class index is a position in the set) and
    OBJECT_SET_GEOMETRY within OBJECT_SET_TOLERANCE_M. Geometry counts too: the built-in stand-ins share ids with
    the real YCB-V models but not their sizes, and a model scored on the other set would be measured against the
    wrong diameters and keypoints. The message is one line starting with `where`.
    """
    if not np.array_equal(objects.obj_ids, reference.obj_ids):
        raise ObjectSetMismatchError(
            f"{where}: obj_ids {objects.obj_ids.tolist()}, but {reference_name} has {reference.obj_ids.tolist()}: "
            "generate / import the data with the same obj_ids"
        )
    for name in OBJECT_SET_GEOMETRY:
        gaps = np.abs(np.asarray(getattr(objects, name), np.float64) - getattr(reference, name))
        gaps = gaps.reshape(len(gaps), -1).max(axis=1)
        if gaps.max() > OBJECT_SET_TOLERANCE_M:
            k = int(np.argmax(gaps > OBJECT_SET_TOLERANCE_M))  # the first object off, in id order
            raise ObjectSetMismatchError(
                f"{where}: object {int(objects.obj_ids[k])} ({objects.names[k]}) has other {name} than "
                f"{reference_name} (up to {gaps[k] * 1000:.1f} mm apart, more than {OBJECT_SET_TOLERANCE_M * 1000:g} "
                f"mm; diameter {float(objects.diameters[k]):.4f} m vs {float(reference.diameters[k]):.4f} m): not "
                "the same objects (another models directory?)"
            )
