"""Which part of a trained model limits its poses: detection, keypoints, translation, or rotation (RotEst vs EPnP).

Each ground-truth instance is paired with the top-scoring prediction of its object in the image, as the evaluation
does (docs/evaluation.md). Gives, for one data directory: the share of instances whose object is predicted at all
and at score >= a threshold, then over the predicted ones the medians of the keypoint error (pixels of the
model input), the translation error, the rotation error of RotEst and of OpenCV EPnP on the predicted keypoints,
and ADD with either rotation source. Last, how much the predictions depend on the image at all: per query, the
standard deviation over the images of its predicted box centre, in pixels (median over the queries). A collapsed
model, whose decoder ignores the image and predicts the same boxes for every frame, scores 0 there.
`evaluate_and_diagnose` gives the overfit and generalize benchmarks these figures and the evaluation
(yolopose.evaluate) from one inference pass.

`python -m benchmarks.diagnose CHECKPOINT DATA_DIR` prints these figures for one data directory.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from datagen.format.objects import ObjectSetMeta
from yolopose.detections import ImageDetections
from yolopose.evaluate.evaluator import ModelOnData, evaluate_inference, model_on_data
from yolopose.evaluate.inference import InferenceBatch, target_keypoints_px
from yolopose.evaluate.metrics import add_error
from yolopose.evaluate.pose_eval import PoseEvalResult
from yolopose.pose_recovery import epnp_poses

DEVICE = torch.device("cpu")
BATCH_SIZE = 8
# Columns of one instance row; NaN where the image has no prediction of the object.
COLUMNS = ("predicted", "confident", "kp_px", "t_m", "rot_deg", "epnp_rot_deg", "add_m", "epnp_add_m")


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0))))


def instance_row(
    target: dict,
    j: int,
    det: ImageDetections,
    meta: ObjectSetMeta,
    keypoints_3d: np.ndarray,
    threshold: float,
) -> list[float]:
    """The COLUMNS of ground-truth instance j of one image (detections and target in the model input's pixels)."""
    obj_id = int(target["obj_id"][j])
    candidates = np.flatnonzero(det.obj_id == obj_id)
    if len(candidates) == 0:
        return [0.0, 0.0, *[np.nan] * (len(COLUMNS) - 2)]
    d = candidates[np.argmax(det.score[candidates])]
    c = int(meta.class_index(np.array([obj_id]))[0])
    R, t = target["R"][j].numpy().astype(np.float64), target["t"][j].numpy().astype(np.float64)
    keypoints = det.keypoints_2d[d].astype(np.float64)
    kp_error = np.linalg.norm(keypoints - target_keypoints_px(target)[j], axis=1)
    R_epnp, t_epnp = epnp_poses(keypoints_3d[c : c + 1], keypoints[None], target["K"].numpy(), ransac=None)
    points = meta.model_points[c]
    return [
        1.0,
        float(det.score[d] >= threshold),
        float(np.median(kp_error)),
        float(np.linalg.norm(det.t[d] - t)),
        rotation_error_deg(det.R[d].astype(np.float64), R),
        rotation_error_deg(R_epnp[0], R),
        add_error(R, t, det.R[d], det.t[d], points),
        add_error(R, t, R_epnp[0], t_epnp[0], points),
    ]


def diagnose_batches(
    batches: Iterable[InferenceBatch], setup: ModelOnData, threshold: float
) -> tuple[np.ndarray, float]:
    """One row of COLUMNS per ground-truth instance of the batches of `setup.inference()` (at the model input size),
    and the image dependence: the median over queries of the standard deviation over images of the predicted box
    centre, in pixels."""
    meta = setup.model.meta
    keypoints_3d = meta.keypoints(setup.config.model.keypoints).astype(np.float64)
    rows, centres = [], []
    for batch in batches:
        sizes = torch.stack([t["image_size"] for t in batch.targets])
        centres.append(batch.outputs["pred_boxes"][..., :2] * sizes.flip(-1)[:, None].float())
        for target, det in zip(batch.targets, batch.detections, strict=True):
            for j in range(len(target["obj_id"])):
                rows.append(instance_row(target, j, det, meta, keypoints_3d, threshold))
    spread = torch.cat(centres).std(0).norm(dim=-1).median().item()
    return np.array(rows, np.float64).reshape(-1, len(COLUMNS)), spread


def summarize(rows: np.ndarray, spread: float) -> dict[str, float]:
    """Shares (%) of instances predicted at all / confidently, medians over the predicted ones, and the spread."""
    median = dict(zip(COLUMNS[2:], np.nanmedian(rows[:, 2:], axis=0), strict=True)) if len(rows) else {}
    share = dict(zip(COLUMNS[:2], 100.0 * np.mean(rows[:, :2], axis=0), strict=True)) if len(rows) else {}
    return {"instances": float(len(rows)), **share, **median, "spread_px": spread}


def diagnose_summary(
    checkpoint: Path, data_dir: Path, max_frames: int | None = None, threshold: float = 0.5
) -> dict[str, float]:
    """The summary of the checkpoint's pass over data_dir (the command line's)."""
    setup = model_on_data(checkpoint, data_dir, DEVICE, batch_size=BATCH_SIZE, max_frames=max_frames)
    return summarize(*diagnose_batches(setup.inference(), setup, threshold))


def evaluate_and_diagnose(
    checkpoint: Path,
    data_dir: Path,
    out_dir: Path | None,
    *,
    max_frames: int | None,
    threshold: float,
    batch_size: int = BATCH_SIZE,
) -> tuple[PoseEvalResult, dict[str, float]]:
    """One pass of the checkpoint over data_dir for both: its evaluation (yolopose.evaluate: the tables written into
    out_dir, unless None) and the diagnose summary of the same batches."""
    setup = model_on_data(checkpoint, data_dir, DEVICE, batch_size=batch_size, max_frames=max_frames)
    batches = list(setup.inference())
    result = evaluate_inference(batches, setup, out_dir, score_threshold=threshold)
    return result, summarize(*diagnose_batches(batches, setup, threshold))


def summary_text(summary: dict[str, float]) -> str:
    return (
        f"keypoints {summary['kp_px']:.1f} px, translation {100 * summary['t_m']:.1f} cm, rotation RotEst "
        f"{summary['rot_deg']:.1f} deg / EPnP {summary['epnp_rot_deg']:.1f} deg"
    )
