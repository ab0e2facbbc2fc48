"""Detections of one image: what prediction produces and what evaluation, overlays and BOP results consume."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImageDetections:
    """Detections of one image, all arrays over n detections; poses object-to-camera in metres (OpenCV frame)."""

    scene_id: int
    im_id: int
    obj_id: np.ndarray  # (n,) int32 BOP ids
    score: np.ndarray  # (n,) float32
    bbox: np.ndarray  # (n, 4) float32 x, y, w, h pixels of the image the labels refer to
    R: np.ndarray  # (n, 3, 3) float32
    t: np.ndarray  # (n, 3) float32
    keypoints_2d: np.ndarray  # (n, K, 2) float32 pixels
    time_s: float = 0.0  # inference time of the whole image

    def __len__(self) -> int:
        return len(self.obj_id)

    def above(self, score_threshold: float) -> ImageDetections:
        keep = self.score >= score_threshold
        return ImageDetections(
            self.scene_id,
            self.im_id,
            self.obj_id[keep],
            self.score[keep],
            self.bbox[keep],
            self.R[keep],
            self.t[keep],
            self.keypoints_2d[keep],
            self.time_s,
        )
