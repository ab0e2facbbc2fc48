"""Pose recovery: a detection's R, t from the model's outputs, three ways (`method_poses`).

- `heads`: the model's own pose, RotEst's R and the translation head's t;
- `epnp`: OpenCV's EPnP on the predicted 2D keypoints and the class's 3D keypoints gives R and t;
- `epnp_r_head_t`: EPnP's R with the translation head's t (isolates the rotation).

EPnP runs inside RANSAC (`RansacConfig`, OpenCV's default parameters: the studies) or, without a RansacConfig, on
all keypoints at once (yolopose.evaluate.diagnose). The studies and the benchmarks take their poses from here.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from pydantic import Field

from datagen.format.config import StrictConfig
from datagen.format.objects import KeypointRepresentation, ObjectSetMeta
from yolopose.detections import ImageDetections

Poses = tuple[np.ndarray, np.ndarray]  # R (n, 3, 3), t (n, 3) metres, NaN where a method found no pose


class RansacConfig(StrictConfig):
    """cv2.solvePnPRansac parameters; the defaults are OpenCV's."""

    iterations: int = Field(100, gt=0)
    reprojection_error_px: float = Field(8.0, gt=0)
    confidence: float = Field(0.99, gt=0, lt=1)


def epnp_poses(
    object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, ransac: RansacConfig | None
) -> Poses:
    """EPnP per instance (inside RANSAC when `ransac` is given): R (n, 3, 3), t (n, 3), NaN where OpenCV finds none.

    object_points (n, k, 3) metres, image_points (n, k, 2) pixels, K (3, 3) or (n, 3, 3).
    """
    n = len(image_points)
    cameras = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    R, t = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    for i in range(n):
        ok, rvec, tvec = _epnp(object_points[i], image_points[i], cameras[i], ransac)
        if ok:
            R[i], t[i] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return R, t


def _epnp(
    object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, ransac: RansacConfig | None
) -> tuple[bool, np.ndarray, np.ndarray]:
    points = (
        np.ascontiguousarray(object_points, np.float64),
        np.ascontiguousarray(image_points, np.float64),
        np.ascontiguousarray(K),
        None,
    )
    if ransac is None:
        return cv2.solvePnP(*points, flags=cv2.SOLVEPNP_EPNP)
    ok, rvec, tvec, _ = cv2.solvePnPRansac(
        *points,
        iterationsCount=ransac.iterations,
        reprojectionError=ransac.reprojection_error_px,
        confidence=ransac.confidence,
        flags=cv2.SOLVEPNP_EPNP,
    )
    return ok, rvec, tvec


def method_poses(heads: Poses, epnp: Poses) -> dict[str, Poses]:
    """The poses of every method (`heads`, `epnp`, `epnp_r_head_t`) from the heads' and EPnP's of the same instances."""
    return {"heads": heads, "epnp": epnp, "epnp_r_head_t": (epnp[0], heads[1])}


def detection_poses(
    det: ImageDetections,
    meta: ObjectSetMeta,
    keypoints: KeypointRepresentation,
    K: np.ndarray,
    ransac: RansacConfig | None,
) -> dict[str, Poses]:
    """Every method's poses (float64) of one image's detections; `keypoints` is the model's representation and K
    the camera of the detections' pixels."""
    object_points = meta.keypoints(keypoints)[meta.class_index(det.obj_id)]
    heads = (det.R.astype(np.float64), det.t.astype(np.float64))
    return method_poses(heads, epnp_poses(object_points, det.keypoints_2d, K, ransac))


def with_poses(det: ImageDetections, R: np.ndarray, t: np.ndarray) -> ImageDetections:
    """The detections with other poses; those without a pose (NaN: EPnP failed) are dropped."""
    keep = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    return replace(
        det,
        obj_id=det.obj_id[keep],
        score=det.score[keep],
        bbox=det.bbox[keep],
        R=R[keep].astype(np.float32),
        t=t[keep].astype(np.float32),
        keypoints_2d=det.keypoints_2d[keep],
    )
