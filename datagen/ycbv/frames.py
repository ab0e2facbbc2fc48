"""The rigid transform between an object's native YCB-Video frame (`points.xyz`, PoseCNN's poses) and its BOP frame.

YCB-Video's `models/<name>/points.xyz` (metres) and BOP's `obj_XXXXXX.ply` (mm, origin at the bounding-box centre)
describe the same object in frames that differ per object. The transform is derived here, not looked up: centre both
point sets, try the identity and the four proper PCA alignments as starting rotations, refine each with point-to-point
ICP (nearest neighbours on a dense surface sample of the BOP mesh, `scipy.spatial.cKDTree`; each step the Kabsch
solution) and keep the one with the smallest mean residual. Geometry alone cannot tell rotations about a symmetry axis
apart (a can fits as well turned by 79 degrees), so among starts that fit equally well (`EQUAL_FIT`) the one with the
smallest rotation wins: both datasets model the objects upright in nearly the same axes. A residual above
`MAX_MEAN_RESIDUAL_M` means the two files are not the same object, which is an error. Results can be cached in a
JSON file keyed by the SHA-256 of both inputs.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from datagen.format.geometry import transform_points

SURFACE_SAMPLES = 30_000  # points of the BOP mesh surface (plus its vertices) that ICP matches against
START_ITERATIONS = 8  # ICP steps per starting rotation before the best start is refined to convergence
MAX_ITERATIONS = 200
CONVERGED_M = 1e-9  # stop when the mean residual changes by less than this between two steps
MAX_MEAN_RESIDUAL_M = 0.003  # same object, same scale: the real sets agree to ~0.2-0.6 mm on average
EQUAL_FIT = 1.05  # starts whose mean residual is within this factor of the best fit equally well
CACHE_VERSION = 1


class NativeFrameError(ValueError):
    """Two model files whose frames cannot be related (not the same object, unreadable); names both files."""


@dataclass(frozen=True)
class NativeFrame:
    """`p_bop = R @ p_native + t` (metres) for one object, and how well the native points fit the BOP surface."""

    obj_id: int
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    mean_residual_m: float  # mean distance of the mapped native points to the BOP surface sample
    max_residual_m: float

    def points_to_bop(self, points: np.ndarray) -> np.ndarray:
        """Native-frame points (P, 3) in metres -> the BOP model frame (metres)."""
        return transform_points(points, self.R, self.t)

    def pose_to_bop(self, R_native: np.ndarray, t_native: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
        """A native object-to-camera pose (R, t metres) -> the pose of the BOP model: x_cam = R p_bop + t."""
        R_bop = np.asarray(R_native, np.float64) @ self.R.T  # noqa: N806
        return R_bop, np.asarray(t_native, np.float64) - R_bop @ self.t

    def pose_from_bop(self, R_bop: np.ndarray, t_bop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
        """The inverse of pose_to_bop: a BOP model pose -> the native pose (as a `-meta.mat` stores it)."""
        R_bop = np.asarray(R_bop, np.float64)  # noqa: N806
        return R_bop @ self.R, np.asarray(t_bop, np.float64) + R_bop @ self.t

    def to_json(self) -> dict:
        return {
            "R": self.R.tolist(),
            "t_m": self.t.tolist(),
            "mean_residual_mm": self.mean_residual_m * 1000.0,
            "max_residual_mm": self.max_residual_m * 1000.0,
        }

    @classmethod
    def from_json(cls, obj_id: int, entry: dict) -> NativeFrame:
        return cls(
            obj_id=obj_id,
            R=np.asarray(entry["R"], np.float64).reshape(3, 3),
            t=np.asarray(entry["t_m"], np.float64).reshape(3),
            mean_residual_m=float(entry["mean_residual_mm"]) / 1000.0,
            max_residual_m=float(entry["max_residual_mm"]) / 1000.0,
        )


def load_points_xyz(path: Path) -> np.ndarray:
    """A YCB-Video `points.xyz` (one `x y z` per line, metres) as (P, 3) float64."""
    try:
        points = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as err:
        raise NativeFrameError(f"{path} cannot be read as 'x y z' lines: {err}") from None
    if points.shape[1] != 3 or len(points) < 4 or not np.all(np.isfinite(points)):
        raise NativeFrameError(f"{path} must hold at least 4 finite 'x y z' lines, got shape {points.shape}")
    return points


def _kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation and translation minimising |R source + t - target| over paired points."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - cs).T @ (target - ct))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    R = vt.T @ flip @ u.T  # noqa: N806
    return R, ct - R @ cs


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centre = points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((points - centre).T))
    return centre, axes


def rotation_angle(R: np.ndarray) -> float:  # noqa: N803
    """The angle (radians) of a rotation matrix."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _icp(
    points: np.ndarray,
    tree: cKDTree,
    surface: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    steps: int,  # noqa: N803
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to `steps` point-to-point ICP steps from (R, t); returns R, t and the final nearest distances."""
    previous = np.inf
    for _ in range(steps):
        dist, nearest = tree.query(transform_points(points, R, t))
        if previous - dist.mean() < CONVERGED_M:
            break
        previous = dist.mean()
        R, t = _kabsch(points, surface[nearest])  # noqa: N806
    dist, _ = tree.query(transform_points(points, R, t))
    return R, t, dist


def derive_native_frame(obj_id: int, native_points: np.ndarray, bop_mesh: trimesh.Trimesh) -> NativeFrame:
    """Fit the native points (metres) onto the BOP mesh (metres, BOP frame): see the module docstring."""
    surface, _ = trimesh.sample.sample_surface(bop_mesh, SURFACE_SAMPLES, seed=obj_id)
    surface = np.vstack([np.asarray(surface, np.float64), np.asarray(bop_mesh.vertices, np.float64)])
    tree = cKDTree(surface)
    native_centre, native_axes = _principal_axes(native_points)
    surface_centre, surface_axes = _principal_axes(surface)
    starts = [np.eye(3)] + [
        surface_axes @ np.diag([sx, sy, sx * sy]) @ native_axes.T * np.linalg.det(surface_axes @ native_axes.T)
        for sx in (1.0, -1.0)
        for sy in (1.0, -1.0)
    ]
    fits = [_icp(native_points, tree, surface, R, surface_centre - R @ native_centre, START_ITERATIONS) for R in starts]
    best = min(fit[2].mean() for fit in fits)
    equal = [fit for fit in fits if fit[2].mean() <= EQUAL_FIT * best]
    R, t, _ = min(equal, key=lambda fit: rotation_angle(fit[0]))  # noqa: N806
    R, t, dist = _icp(native_points, tree, surface, R, t, MAX_ITERATIONS)  # noqa: N806
    return NativeFrame(obj_id, R, t, float(dist.mean()), float(dist.max()))


def _digest(*paths: Path) -> str:
    sha = hashlib.sha256()
    for path in paths:
        sha.update(Path(path).read_bytes())
    return sha.hexdigest()


def native_frames(
    sources: dict[int, tuple[Path, Path]], meshes: dict[int, trimesh.Trimesh], cache: Path | None = None
) -> tuple[dict[int, NativeFrame], dict]:
    """The native frame of every object: sources[obj_id] = (points.xyz, BOP ply); meshes[obj_id] the BOP mesh (m).

    Returns the frames and the cache content to save (the caller writes it, e.g. once its output exists): each frame
    with the SHA-256 of its two input files, so that an entry of `cache` whose files are unchanged is reused. A fit
    worse than MAX_MEAN_RESIDUAL_M raises NativeFrameError naming both files.
    """
    cached: dict[str, dict] = {}
    if cache is not None and cache.is_file():
        try:
            content = json.loads(cache.read_text())
            cached = content["objects"] if content.get("version") == CACHE_VERSION else {}
        except (OSError, ValueError, KeyError, TypeError):
            cached = {}  # an unreadable cache is only a lost speed-up
    frames: dict[int, NativeFrame] = {}
    entries = dict(cached)
    for obj_id, (points_path, ply_path) in sorted(sources.items()):
        digest = _digest(points_path, ply_path)
        entry = cached.get(str(obj_id))
        if entry is not None and entry.get("sha256") == digest:
            frame = NativeFrame.from_json(obj_id, entry)
        else:
            frame = derive_native_frame(obj_id, load_points_xyz(points_path), meshes[obj_id])
        if frame.mean_residual_m > MAX_MEAN_RESIDUAL_M:
            raise NativeFrameError(
                f"{points_path} does not fit {ply_path}: mean residual {frame.mean_residual_m * 1000:.1f} mm after "
                f"ICP (at most {MAX_MEAN_RESIDUAL_M * 1000:g} mm): not the same object (check the class order)"
            )
        frames[obj_id] = frame
        entries[str(obj_id)] = {"sha256": digest, "points_xyz": str(points_path), "ply": str(ply_path)}
        entries[str(obj_id)].update(frame.to_json())
    return frames, {"version": CACHE_VERSION, "objects": dict(sorted(entries.items(), key=lambda e: int(e[0])))}
