"""The native YCB-Video layout (PoseCNN's): every path template written once, and the readers of its per-frame files.

    ROOT/data/<video:04d>/<frame:06d>-{color.png, depth.png, label.png, meta.mat, box.txt}   the 92 real videos
    ROOT/data_syn/<frame:06d>-{color.png, depth.png, label.png, meta.mat}                    PoseCNN's synthetic images
    ROOT/image_sets/{train, val, trainval, keyframe}.txt    lines `0048/000001` (data/) or `data_syn/000123`
    ROOT/models/<name>/points.xyz                                                            metres, native frame

`-meta.mat` (scipy.io.loadmat): `poses` 3x4xN (object-to-camera [R|t], metres; MATLAB drops the trailing axis when
N = 1), `cls_indexes` N (1-based class of each pose, in YCB-V order = BOP obj_id), `intrinsic_matrix` 3x3,
`factor_depth` (depth png value / factor_depth = metres). `-label.png`: per pixel the visible class (0 = none).
`-box.txt`: one `<name> x1 y1 x2 y2` line per object. Values stay in YCB-Video's units (metres) here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from datagen.format.objects import YCBV_NAMES
from datagen.importing import ImportFormatError

SPLITS = ("data", "data_syn")
# data_syn has no videos: its frames are one scene with this id (real videos are 0000-0091).
SYN_SCENE_ID = 10_000
META_KEYS = ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")


class NativeFormatError(ImportFormatError):
    """A native YCB-Video file or list that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class NativeFramePaths:
    """The files of one frame: `<prefix>-color.png` etc."""

    prefix: Path

    def _file(self, suffix: str) -> Path:
        return self.prefix.with_name(f"{self.prefix.name}-{suffix}")

    @property
    def color(self) -> Path:
        return self._file("color.png")

    @property
    def depth(self) -> Path:
        return self._file("depth.png")

    @property
    def label(self) -> Path:
        return self._file("label.png")

    @property
    def meta(self) -> Path:
        return self._file("meta.mat")

    @property
    def box(self) -> Path:
        return self._file("box.txt")


@dataclass(frozen=True)
class NativePaths:
    """The dataset-level paths of a native YCB-Video root."""

    root: Path

    def split_dir(self, split: str) -> Path:
        return self.root / split

    def image_set(self, name: str) -> Path:
        return self.root / "image_sets" / f"{name}.txt"

    def points_xyz(self, name: str) -> Path:
        return self.root / "models" / name / "points.xyz"

    def frame(self, split: str, scene_id: int, im_id: int) -> NativeFramePaths:
        if split == "data_syn":
            return NativeFramePaths(self.split_dir(split) / f"{im_id:06d}")
        return NativeFramePaths(self.split_dir(split) / f"{scene_id:04d}" / f"{im_id:06d}")


def list_frames(paths: NativePaths, split: str) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Every (scene_id, im_id) of a split that has a `-meta.mat`, sorted; and, sorted, those with other files of a
    frame (`<frame:06d>-*`) but no `-meta.mat`, which cannot be imported (the caller reports them)."""
    split_dir = paths.split_dir(split)
    if not split_dir.is_dir():
        raise NativeFormatError(f"{split_dir} is missing: expected the YCB-Video {split}/ folder")
    if split == "data_syn":
        folders = [(SYN_SCENE_ID, split_dir)]
    else:
        folders = [(int(p.name), p) for p in split_dir.iterdir() if p.is_dir() and p.name.isdecimal()]
    frames, without_meta = [], []
    for scene_id, folder in folders:
        names = {p.name for p in folder.iterdir()}
        numbers = {name[:6] for name in names if name[:6].isdecimal() and name[6:7] == "-"}
        for number in numbers:
            (frames if f"{number}-meta.mat" in names else without_meta).append((scene_id, int(number)))
    return sorted(frames), sorted(without_meta)


def read_image_set(path: Path, split: str) -> list[tuple[int, int]]:
    """An image set file (`0048/000001`, `data/0048/000001` or `data_syn/000123` per line) as sorted (scene, im).

    Lines of the other split are skipped; a line is a path inside the root, so an absolute one or one with `..`
    points outside it.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise NativeFormatError(f"{path} cannot be read as an image set: {err}") from None
    frames = set()
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        parts = [p for p in Path(line).parts if p != "."]
        if Path(line).is_absolute() or ".." in parts:
            raise NativeFormatError(f"{path} line {number}: {line!r} points outside the dataset root")
        line_split = parts.pop(0) if parts and parts[0] in SPLITS else "data"
        expected = 1 if line_split == "data_syn" else 2
        if len(parts) != expected or not all(p.isdecimal() for p in parts):
            raise NativeFormatError(
                f"{path} line {number}: expected VIDEO/FRAME like '0048/000001' or 'data_syn/000123', got {line!r}"
            )
        if line_split == split:
            frames.add((SYN_SCENE_ID, int(parts[0])) if split == "data_syn" else (int(parts[0]), int(parts[1])))
    return sorted(frames)


@dataclass(frozen=True)
class NativeMeta:
    """The fields of one `-meta.mat` import uses, checked: poses in the native model frames, metres."""

    cls_indexes: np.ndarray  # (n,) int, 1-based class = BOP obj_id
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3) metres
    K: np.ndarray  # intrinsic_matrix as stored: a K only with the image's size, where Camera.from_K checks it
    factor_depth: float


def read_meta(path: Path) -> NativeMeta:
    """Read and check a `-meta.mat`: keys present, shapes consistent, rotations orthonormal, objects in front (K is
    checked by the importer, as a Camera of the color image)."""
    try:
        mat = scipy.io.loadmat(str(path), variable_names=list(META_KEYS))
    except (OSError, ValueError, TypeError, NotImplementedError) as err:
        raise NativeFormatError(f"{path} cannot be read as a MATLAB file: {err}") from None
    missing = [key for key in META_KEYS if key not in mat]
    if missing:
        raise NativeFormatError(f"{path} lacks {missing}")
    poses = np.asarray(mat["poses"], np.float64)
    if poses.ndim == 2:
        poses = poses[:, :, None]  # MATLAB stores a 3x4x1 array as 3x4
    cls_indexes = np.asarray(mat["cls_indexes"]).reshape(-1)
    K = np.asarray(mat["intrinsic_matrix"], np.float64)  # noqa: N806
    factor_depth = np.asarray(mat["factor_depth"], np.float64).reshape(-1)
    if poses.shape[:2] != (3, 4) or poses.shape[2] != len(cls_indexes):
        raise NativeFormatError(f"{path}: poses is {poses.shape}, expected 3x4x{len(cls_indexes)} (one per class)")
    if not np.all(np.isfinite(poses)):
        raise NativeFormatError(f"{path}: poses must be finite")
    if factor_depth.size != 1 or not factor_depth[0] > 0:
        raise NativeFormatError(f"{path}: factor_depth must be one positive number, got {factor_depth.tolist()}")
    if not np.all(np.equal(np.mod(cls_indexes, 1), 0)) or len(set(cls_indexes.tolist())) != len(cls_indexes):
        raise NativeFormatError(f"{path}: cls_indexes {cls_indexes.tolist()} must be distinct integers")
    R = np.transpose(poses[:, :3, :], (2, 0, 1))  # noqa: N806
    t = poses[:, 3, :].T
    for k, rotation in enumerate(R):
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0:
            raise NativeFormatError(f"{path}: pose {k} (class {int(cls_indexes[k])}) has no rotation matrix")
        if not t[k, 2] > 0:
            raise NativeFormatError(f"{path}: pose {k} (class {int(cls_indexes[k])}) lies behind the camera")
    return NativeMeta(cls_indexes.astype(np.int64), R, t, K, float(factor_depth[0]))


def read_box_names(path: Path) -> list[str]:
    """The object names of a `-box.txt` (`<name> x1 y1 x2 y2` lines)."""
    try:
        lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as err:
        raise NativeFormatError(f"{path} cannot be read: {err}") from None
    bad = [" ".join(line) for line in lines if len(line) != 5]
    if bad:
        raise NativeFormatError(f"{path}: expected '<name> x1 y1 x2 y2' lines, got {bad[0]!r}")
    return [line[0] for line in lines]


def write_native_frame(
    paths: NativeFramePaths,
    color_png: bytes,
    depth: np.ndarray,
    label: np.ndarray,
    meta: NativeMeta,
    boxes: np.ndarray | None = None,
) -> None:
    """Write one frame in the native layout (fixtures, benchmarks): color (PNG bytes, kept), depth (H, W) metres,
    label (H, W) class per pixel, the meta's poses (native frames) and, for data/, `-box.txt` lines (x1 y1 x2 y2)."""
    paths.prefix.parent.mkdir(parents=True, exist_ok=True)
    paths.color.write_bytes(color_png)
    if not cv2.imwrite(str(paths.depth), np.round(np.asarray(depth) * meta.factor_depth).astype(np.uint16)):
        raise NativeFormatError(f"{paths.depth} cannot be written")
    if not cv2.imwrite(str(paths.label), np.asarray(label, np.uint8)):
        raise NativeFormatError(f"{paths.label} cannot be written")
    poses = np.concatenate([meta.R, meta.t[:, :, None]], axis=2).transpose(1, 2, 0)  # (3, 4, n)
    content = {
        "poses": poses,
        "cls_indexes": meta.cls_indexes.reshape(-1, 1).astype(np.float64),
        "intrinsic_matrix": meta.K,
        "factor_depth": np.array([[meta.factor_depth]]),
    }
    scipy.io.savemat(str(paths.meta), content)
    if boxes is not None:
        lines = [
            f"{YCBV_NAMES.get(int(c), f'obj_{int(c):06d}')} " + " ".join(f"{v:.2f}" for v in box)
            for c, box in zip(meta.cls_indexes, boxes, strict=True)
        ]
        paths.box.write_text("\n".join(lines) + "\n")
