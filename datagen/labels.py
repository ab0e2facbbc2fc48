"""Per-frame instance labels (BOP definitions) from a scene, the camera (its pose and `Camera`) and the rendered masks.

Definitions (as bop_toolkit's calc_gt_info, with x, y, w, h boxes where w = x_max - x_min):
- R, t: object-to-camera pose, OpenCV frame, metres.
- px_count_all: pixels of the object's own (amodal, unoccluded) silhouette inside the image.
- px_count_visib: pixels where the object is the visible surface; visib_fract = px_count_visib / px_count_all.
- bbox_obj: box of the full projection, not clipped to the image. Computed from the projected convex-hull vertices
  (continuous pixel coordinates), which bounds exactly what BOP's enlarged-canvas silhouette bounds.
- bbox_visib: box of the visible pixels, [-1, -1, -1, -1] when none are visible (BOP's convention).
- keypoints_2d: the projected IBB-32 keypoints (pixels; may lie outside the image).
Instances entirely outside the image (px_count_all = 0), behind the camera, or with visib_fract < min_visib_fract
are dropped: they appear neither in the labels nor in mask_visib.
"""

from __future__ import annotations

import numpy as np

from datagen.format import label_rules
from datagen.format.camera import Camera
from datagen.format.geometry import all_in_front
from datagen.format.shards import FrameLabels
from datagen.rendering.renderer import RenderOutput
from datagen.scenes.record import Scene

NO_BOX = np.array(label_rules.NO_BOX, np.float32)


def pose_in_camera(world_from_obj: np.ndarray, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Object-to-camera (R (3, 3), t (3,)) from the object's and the camera's world poses (4x4 each)."""
    cam_from_obj = np.linalg.inv(np.asarray(world_from_cam, np.float64)) @ np.asarray(world_from_obj, np.float64)
    return cam_from_obj[:3, :3], cam_from_obj[:3, 3]


def bbox_from_mask(mask: np.ndarray) -> np.ndarray:
    """BOP box x, y, w, h (float32) of a boolean mask's pixels (w = x_max - x_min); [-1, -1, -1, -1] if empty."""
    ys, xs = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))  # occupied rows and columns
    if len(xs) == 0:
        return NO_BOX.copy()
    return np.array([xs[0], ys[0], xs[-1] - xs[0], ys[-1] - ys[0]], np.float32)


def bbox_from_points(points_2d: np.ndarray) -> np.ndarray:
    """Box x, y, w, h (float32) of 2D points, not clipped to the image."""
    low, high = points_2d.min(axis=0), points_2d.max(axis=0)
    return np.array([low[0], low[1], high[0] - low[0], high[1] - low[1]], np.float32)


def compute_labels(
    scene: Scene,
    world_from_cam: np.ndarray,
    camera: Camera,
    render_output: RenderOutput,
    min_visib_fract: float = 0.1,
) -> tuple[FrameLabels, np.ndarray]:
    """Labels of the kept instances and the visible-mask label image (H, W) uint16: 0 background, k + 1 instance k."""
    if not 0.0 <= min_visib_fract <= 1.0:
        raise ValueError(f"min_visib_fract must be in [0, 1], got {min_visib_fract}")
    visible = render_output.visible_mask
    # One pass over the label image instead of one comparison per object.
    px_count_visib = np.bincount(visible.reshape(-1) + 1, minlength=len(scene.objects) + 1)[1:]
    px_count_all = render_output.amodal_masks.sum(axis=(1, 2))  # (n,), also for a scene without objects
    rows: list[dict[str, np.ndarray]] = []
    label_of = np.zeros(len(scene.objects) + 1, np.uint16)  # object index + 1 -> its label row + 1, 0 if not kept
    for k, placed in enumerate(scene.objects):
        obj = placed.model
        R, t = pose_in_camera(placed.world_from_obj, world_from_cam)  # noqa: N806
        if px_count_all[k] == 0 or not all_in_front(obj.mesh.convex_hull.vertices, R, t):
            continue
        visib_fract = px_count_visib[k] / px_count_all[k]
        if visib_fract < min_visib_fract:
            continue
        label_of[k + 1] = len(rows) + 1
        rows.append(
            {
                "obj_id": np.int32(placed.obj_id),
                "R": R,
                "t": t,
                "bbox_obj": bbox_from_points(camera.project(obj.mesh.convex_hull.vertices, R, t)),
                "bbox_visib": bbox_from_mask(visible == k),
                "px_count_all": np.int32(px_count_all[k]),
                "px_count_visib": np.int32(px_count_visib[k]),
                "visib_fract": np.float32(visib_fract),
                "keypoints_2d": camera.project(obj.keypoints_ibb, R, t),
            }
        )
    mask_visib = label_of[visible + 1]
    if not rows:
        return FrameLabels.empty(), mask_visib
    return FrameLabels(**{name: np.stack([row[name] for row in rows]) for name in rows[0]}), mask_visib
