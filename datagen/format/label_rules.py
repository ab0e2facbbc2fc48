"""The rules every instance label of a shard obeys (docs/shard-format.md, "Checks"): one home for `verify` and the
importers, which check the same rules before writing anything.

Each rule function returns `{rule text: ok (n,) bool}` over n instances; callers report the instances that fail in
their own words (verify: per shard, counted; an importer: the first failing instance, naming its source file).
Units are the shards': metres, pixels in OpenCV's convention (integer coordinates are pixel centres).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from datagen.format.geometry import MIN_DEPTH, project_points, transform_points

ROTATION_TOLERANCE = 1e-3
# The box of an instance without visible pixels (BOP's convention): allowed, not a box of negative size.
NO_BOX = (-1.0, -1.0, -1.0, -1.0)
# Stored keypoints are float32 projections of the float32 pose: a recomputation agrees to ~1e-4 px.
KEYPOINT_ATOL_PX = 0.01
KEYPOINT_RTOL = 1e-5
# bbox_obj bounds the object's silhouette, which lies inside its projected 3D box; rasterised boxes (BOP's, integer
# pixels, 0.5 px convention shift) may stick out of the exact projection by up to about a pixel.
BOX_COVER_TOLERANCE_PX = 2.0
# The visible pixels are part of the silhouette that bbox_obj bounds. Boxes of pixel centres (the generator's, BOP's)
# lie inside exactly; a label image drawn by another renderer (YCB-Video's -label.png) strays by under a pixel.
VISIBLE_INSIDE_TOLERANCE_PX = 1.0

ROTATION_RULE = f"R is not a rotation (orthonormal with det +1 within {ROTATION_TOLERANCE})"
DEPTH_RULE = "t_z is not positive (object not in front of the camera)"
VISIB_FRACT_RULE = "visib_fract is outside [0, 1]"
PX_COUNT_RULE = "px_count_visib exceeds px_count_all or a count is negative"
BOX_SIZE_RULE = "a box has negative width or height (and is not the no-box [-1, -1, -1, -1])"
FINITE_RULE = "values are not finite"
KEYPOINT_RULE = f"keypoints_2d are not the IBB-32 keypoints projected with R, t, K (off by > {KEYPOINT_ATOL_PX} px)"
VISIBLE_INSIDE_RULE = f"bbox_visib is not inside bbox_obj (within {VISIBLE_INSIDE_TOLERANCE_PX:g} px)"
COVER_RULE = f"the projected 3D box does not cover bbox_obj (within {BOX_COVER_TOLERANCE_PX} px, all corners in front)"


def value_rules(fields: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The per-instance value rules over the instance fields given (`FrameLabels` names; any subset of them)."""
    n = len(next(iter(fields.values())))
    rules: dict[str, np.ndarray] = {}
    finite = np.ones(n, bool)
    for name in ("R", "t", "bbox_obj", "bbox_visib", "visib_fract", "keypoints_2d"):
        if name in fields:
            array = np.asarray(fields[name])
            finite &= np.isfinite(array).all(axis=tuple(range(1, array.ndim)))
    rules[FINITE_RULE] = finite
    if "R" in fields:
        R = np.asarray(fields["R"], np.float64).reshape(n, 3, 3)
        with np.errstate(invalid="ignore"):
            orthonormality = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2), initial=0.0)
            determinant = np.linalg.det(R) if n else np.zeros(0)
        tolerance = ROTATION_TOLERANCE
        rules[ROTATION_RULE] = (orthonormality <= tolerance) & (np.abs(determinant - 1.0) <= tolerance)
    if "t" in fields:
        rules[DEPTH_RULE] = np.asarray(fields["t"]).reshape(n, 3)[:, 2] > 0
    if "visib_fract" in fields:
        visib_fract = np.asarray(fields["visib_fract"])
        rules[VISIB_FRACT_RULE] = (visib_fract >= 0) & (visib_fract <= 1)
    if "px_count_all" in fields and "px_count_visib" in fields:
        visib, total = np.asarray(fields["px_count_visib"]), np.asarray(fields["px_count_all"])
        rules[PX_COUNT_RULE] = (visib <= total) & (visib >= 0)
    boxes = [np.asarray(fields[name]).reshape(n, 4) for name in ("bbox_obj", "bbox_visib") if name in fields]
    if boxes:
        sized = [np.all(box[:, 2:] >= 0, axis=1) | np.all(box == NO_BOX, axis=1) for box in boxes]
        rules[BOX_SIZE_RULE] = np.all(sized, axis=0)
    if "bbox_obj" in fields and "bbox_visib" in fields:
        rules[VISIBLE_INSIDE_RULE] = _visible_inside(*boxes)
    return rules


def _visible_inside(bbox_obj: np.ndarray, bbox_visib: np.ndarray) -> np.ndarray:
    """Per instance: bbox_visib (x, y, w, h) lies inside bbox_obj within the tolerance; an instance without visible
    pixels (the no-box) passes, one with visible pixels but no amodal box does not."""
    tol = VISIBLE_INSIDE_TOLERANCE_PX
    with np.errstate(invalid="ignore"):
        inside = np.all(bbox_visib[:, :2] >= bbox_obj[:, :2] - tol, axis=1) & np.all(
            bbox_visib[:, :2] + bbox_visib[:, 2:] <= bbox_obj[:, :2] + bbox_obj[:, 2:] + tol, axis=1
        )
    invisible, no_obj_box = np.all(bbox_visib == NO_BOX, axis=1), np.all(bbox_obj == NO_BOX, axis=1)
    return invisible | (inside & ~no_obj_box)


def geometry_rules(
    object_keypoints: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    bbox_obj: np.ndarray,
    keypoints_2d: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Rules tying the labels to the pose: the projected 3D box covers bbox_obj, and (if given) keypoints_2d are the
    projected IBB-32 keypoints. Per instance: object_keypoints (n, 32, 3) of its object, R (n, 3, 3), t (n, 3) in
    metres, K (n, 3, 3), bbox_obj (n, 4), keypoints_2d (n, 32, 2)."""
    object_keypoints = np.asarray(object_keypoints, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    in_front = np.all(transform_points(object_keypoints, R, t)[..., 2] > MIN_DEPTH, axis=-1)
    with np.errstate(all="ignore"):
        projected = project_points(object_keypoints, R, t, K)  # (n, 32, 2)
        bbox_obj = np.asarray(bbox_obj, np.float64)
        low, high = projected.min(axis=1, initial=np.inf), projected.max(axis=1, initial=-np.inf)
        box_low, box_high = bbox_obj[:, :2], bbox_obj[:, :2] + bbox_obj[:, 2:]
        tol = BOX_COVER_TOLERANCE_PX
        covers = np.all(low <= box_low + tol, axis=1) & np.all(high >= box_high - tol, axis=1)
    rules = {COVER_RULE: (in_front & covers) | np.all(bbox_obj == NO_BOX, axis=1)}
    if keypoints_2d is not None:
        with np.errstate(all="ignore"):
            stored = np.asarray(keypoints_2d, np.float64)
            close = np.isclose(stored, projected, rtol=KEYPOINT_RTOL, atol=KEYPOINT_ATOL_PX)
        rules[KEYPOINT_RULE] = close.all(axis=(1, 2))
    return rules


def first_failure(rules: dict[str, np.ndarray]) -> tuple[int, str] | None:
    """(instance, rule) of the lowest-numbered instance breaking a rule (the first rule it breaks); None if all hold."""
    failures = [(int(np.flatnonzero(~ok)[0]), rule) for rule, ok in rules.items() if not np.all(ok)]
    return min(failures, key=lambda failure: failure[0]) if failures else None
