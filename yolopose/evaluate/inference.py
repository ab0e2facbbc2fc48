"""The one inference loop: a model over batches of (images, K, targets), giving per batch its outputs and detections.

Evaluation (and so the trainer's validation), `yolopose predict`, the studies and the benchmarks all run a model
through `infer`, as DETR's `engine.evaluate` is its one loop. Detections are expressed in the camera `K` and the
`image_size` of each target: the evaluation loader's targets hold the model input's (poses do not depend on the
resize; boxes and keypoints are model-input pixels), predict's hold the original image's.

Timing, measured here only: an image's `time_s` is its share of its batch's forward + postprocess time, CUDA
synchronised before and after (kernels run asynchronously: without it the clock would measure their launches).
The first TIMING_WARMUP_BATCHES batches pay for lazy initialisation (cuDNN autotuning, allocator growth) and get
-1, BOP's "unknown".
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from yolopose.detections import ImageDetections
from yolopose.model.detector import YOLOPose, postprocess
from yolopose.runtime import autocast, follow_free_cores

TIMING_WARMUP_BATCHES = 2


@dataclass(frozen=True)
class InferenceBatch:
    """One batch through the model: the images and cameras as the batches gave them, their targets, the model's
    outputs (last decoder layer, on the device) and each image's detections (scores >= the threshold)."""

    images: Tensor
    K: Tensor
    targets: list[dict[str, Tensor]]
    outputs: dict[str, Tensor]
    detections: list[ImageDetections]


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def infer(
    model: YOLOPose,
    batches: Iterable[tuple[Tensor, Tensor, list[dict[str, Tensor]]]],
    device: torch.device,
    *,
    score_threshold: float = 0.0,
    amp_dtype: torch.dtype | None = None,
) -> Iterator[InferenceBatch]:
    """Run `model` (in eval mode, without gradients) over `batches`, lazily: one batch in, one InferenceBatch out.

    A target needs `K` and `image_size` (the frame of its detections), `scene_id` and `im_id`. The model's
    training mode is restored when the loop ends or is left.
    """
    was_training = model.training
    model.eval()
    try:
        for index, (images, K, targets) in enumerate(batches):
            follow_free_cores(device)
            timed = index >= TIMING_WARMUP_BATCHES
            yield _infer_batch(model, images, K, targets, device, score_threshold, amp_dtype, timed)
    finally:
        model.train(was_training)


def _infer_batch(
    model: YOLOPose,
    images: Tensor,
    K: Tensor,
    targets: list[dict[str, Tensor]],
    device: torch.device,
    score_threshold: float,
    amp_dtype: torch.dtype | None,
    timed: bool,
) -> InferenceBatch:
    inputs, cameras = images.to(device, non_blocking=True), K.to(device, non_blocking=True)
    _synchronize(device)
    start = time.perf_counter()
    with autocast(device, amp_dtype):
        outputs = model(inputs, cameras)
    frame_K = torch.stack([t["K"] for t in targets]).to(device)
    frame_sizes = torch.stack([t["image_size"] for t in targets]).to(device)
    scene_ids = [int(t["scene_id"]) for t in targets]
    im_ids = [int(t["im_id"]) for t in targets]
    detections = postprocess(outputs, frame_K, frame_sizes, model.meta.obj_ids, score_threshold, scene_ids, im_ids)
    _synchronize(device)
    time_s = (time.perf_counter() - start) / len(images) if timed else -1.0
    timed = [dataclasses.replace(det, time_s=time_s) for det in detections]
    return InferenceBatch(images, K, targets, outputs, timed)


def per_image(batches: Iterable[InferenceBatch]) -> Iterator[tuple[dict[str, Tensor], ImageDetections]]:
    """The batches of `infer` one image at a time: each target with its detections."""
    for batch in batches:
        yield from zip(batch.targets, batch.detections, strict=True)


def target_keypoints_px(target: dict[str, Tensor]) -> np.ndarray:
    """The ground-truth 2D keypoints (n, K, 2) of a loader target in pixels of its image: its detections' frame."""
    h, w = target["image_size"].tolist()
    return target["keypoints"].numpy().astype(np.float64) * (w, h)
