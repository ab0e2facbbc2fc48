"""Prediction on shards or image files: one JSON of detections and one overlay PNG per image.

Overlays follow the paper's figures: ground truth (shards only) in green, predictions in blue. Each object is drawn
as the contour (convex hull) of its model points projected with the pose, plus its 3D box: for a prediction the box
edges run through the predicted 2D keypoints (IBB-32: the 4 collinear points of every edge; BB-8: the corners; FPS-8:
points only, they lie on no edge), for the ground truth through the projected corners. The representation is the
checkpoint's `model.keypoints`. The model sees the image resized to its input size (as the loader resizes);
detections and drawings are in the pixels of the original image. The model runs in the one inference loop
(yolopose.evaluate.inference), which also gives each image's `time_s`; the first two images warm the model up and
are not timed (`time_s` null in their JSON, with `time_s_note` saying why).
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from datagen.format.atomic import write_bytes_atomic
from datagen.format.camera import Camera
from datagen.format.codecs import write_image
from datagen.format.geometry import all_in_front, project_points
from datagen.format.objects import KEYPOINT_LAYOUTS, KeypointRepresentation, ObjectSetMeta, check_object_set
from datagen.format.shards import MANIFEST_NAME, FrameLabels
from yolopose.checkpoint import load_trained_model
from yolopose.data.augment import to_model_input
from yolopose.data.dataset import PoseDataset, image_tensor
from yolopose.detections import ImageDetections
from yolopose.evaluate.evaluator import evaluation_data_config
from yolopose.evaluate.inference import TIMING_WARMUP_BATCHES, infer, per_image
from yolopose.progress import progress_over
from yolopose.runtime import select_device

GT_COLOUR = (40, 200, 40)  # RGB
PRED_COLOUR = (40, 90, 255)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
# Overlays of small images are drawn on an upscaled copy, so lines and labels stay legible.
MIN_OVERLAY_HEIGHT = 480


@dataclass(frozen=True)
class InputImage:
    """One image to predict: RGB pixels, its camera, ids, a file stem for the outputs and ground truth if known."""

    name: str
    image: np.ndarray
    K: np.ndarray
    scene_id: int
    im_id: int
    labels: FrameLabels | None


def project_drawable(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Object points (P, 3) in pixels (P, 2), or None when any lies behind the camera (no meaningful drawing)."""
    return project_points(points, R, t, K) if all_in_front(points, R, t) else None


def _polyline(canvas: np.ndarray, points: np.ndarray, scale: float, colour: tuple, closed: bool, width: int) -> None:
    pts = np.round((points + 0.5) * scale - 0.5).astype(np.int32)
    cv2.polylines(canvas, [pts], closed, colour, width, cv2.LINE_AA)


def draw_object(
    canvas: np.ndarray,
    scale: float,
    contour_px: np.ndarray | None,
    box_px: np.ndarray,
    keypoints: KeypointRepresentation,
    colour: tuple,
) -> None:
    """Contour of the projected model points and the 3D box through the 2D keypoints of representation `keypoints`."""
    if contour_px is not None:
        hull = cv2.convexHull(contour_px.astype(np.float32)).reshape(-1, 2)
        _polyline(canvas, hull, scale, colour, closed=True, width=2)
    for edge in KEYPOINT_LAYOUTS[keypoints].edge_lines:
        _polyline(canvas, box_px[edge], scale, colour, closed=False, width=1)
    for point in np.round((box_px + 0.5) * scale - 0.5).astype(int):
        cv2.circle(canvas, (int(point[0]), int(point[1])), 2, colour, -1, cv2.LINE_AA)


def draw_overlay(
    image: np.ndarray,
    K: np.ndarray,
    meta: ObjectSetMeta,
    detections: ImageDetections,
    labels: FrameLabels | None,
    keypoints: KeypointRepresentation,
) -> np.ndarray:
    """The image (RGB), upscaled if small, with ground truth in green and detections (`keypoints`) in blue."""
    scale = max(1, int(np.ceil(MIN_OVERLAY_HEIGHT / image.shape[0])))
    canvas = cv2.resize(image, (image.shape[1] * scale, image.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    canvas = np.ascontiguousarray(canvas)
    if labels is not None:
        for c, R, t in zip(meta.class_index(labels.obj_id), labels.R, labels.t, strict=True):
            corners = project_drawable(meta.keypoints_bb[c], R, t, K)
            if corners is not None:
                contour = project_drawable(meta.model_points[c], R, t, K)
                draw_object(canvas, scale, contour, corners, "bb8", GT_COLOUR)
    classes = meta.class_index(detections.obj_id)
    for k, c in enumerate(classes):
        contour = project_drawable(meta.model_points[c], detections.R[k], detections.t[k], K)
        draw_object(canvas, scale, contour, detections.keypoints_2d[k], keypoints, PRED_COLOUR)
        x, y = (np.asarray(detections.bbox[k][:2]) * scale).astype(int)
        label = f"{meta.names[c]} {detections.score[k]:.2f}"
        cv2.putText(canvas, label, (int(x), max(int(y) - 4, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, PRED_COLOUR, 1,
                    cv2.LINE_AA)  # fmt: skip
    return canvas


def detections_json(det: ImageDetections, meta: ObjectSetMeta, name: str, K: np.ndarray) -> dict:
    """Detections in the image's pixels, poses in metres (object to camera, OpenCV frame), BOP obj ids."""
    classes = meta.class_index(det.obj_id)
    return {
        "image": name,
        "scene_id": det.scene_id,
        "im_id": det.im_id,
        "K": np.asarray(K, np.float64).tolist(),
        **_time_fields(det.time_s),
        "detections": [
            {
                "obj_id": int(det.obj_id[k]),
                "name": meta.names[int(c)],
                "score": float(det.score[k]),
                "bbox_xywh": det.bbox[k].astype(float).tolist(),
                "R": det.R[k].astype(float).tolist(),
                "t_m": det.t[k].astype(float).tolist(),
                "keypoints_2d": det.keypoints_2d[k].astype(float).tolist(),
            }
            for k, c in enumerate(classes)
        ],
    }


def _time_fields(time_s: float) -> dict:
    """`time_s`, or null and the reason when the image was not timed (the inference loop's warm-up)."""
    if time_s >= 0:
        return {"time_s": time_s}
    return {"time_s": None, "time_s_note": f"not timed: the first {TIMING_WARMUP_BATCHES} images warm the model up"}


def model_batch(item: InputImage, input_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, list[dict]]:
    """One image as the inference loop takes it: resized as the loader resizes (K follows), with a target of the
    original image's camera and size, so that the detections come out in the original image's pixels."""
    resized, K_resized, _ = to_model_input(item.image, item.K, input_hw)
    target = {
        "K": torch.as_tensor(item.K, dtype=torch.float32),
        "image_size": torch.tensor(item.image.shape[:2]),
        "scene_id": torch.tensor(item.scene_id),
        "im_id": torch.tensor(item.im_id),
    }
    return image_tensor(resized)[None], torch.as_tensor(K_resized, dtype=torch.float32)[None], [target]


def shard_inputs(dataset: PoseDataset) -> Iterator[InputImage]:
    """The selected frames of a shard dataset as they are stored (PoseDataset.read), labels kept for the overlay."""
    for frame in dataset.frames.tolist():
        scene_id, im_id, K, labels, image = dataset.read(frame)
        yield InputImage(f"{scene_id:06d}_{im_id:06d}", image, K, scene_id, im_id, labels)


def file_inputs(paths: list[Path], intrinsics: Sequence[float]) -> Iterator[InputImage]:
    """The image files with the camera of `--camera FX FY CX CY` at each image's own size."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    for im_id, path in enumerate(paths):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{path} cannot be read as an image")
        height, width = image.shape[:2]
        camera = Camera.validated(dict(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height), f"{path} --camera")
        yield InputImage(path.stem, cv2.cvtColor(image, cv2.COLOR_BGR2RGB), camera.K, 0, im_id, None)


def image_files(path: Path) -> list[Path]:
    """The image file itself, or the images of a folder (sorted); checked to be readable before anything is written."""
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files or files[0].suffix.lower() not in IMAGE_SUFFIXES:
        raise ValueError(f"{path} is neither a dataset directory ({MANIFEST_NAME}) nor an image or folder of images")
    unreadable = [str(f) for f in files if not cv2.haveImageReader(str(f))]
    if unreadable:
        raise ValueError(f"{unreadable[0]} cannot be read as an image")
    return files


def predict_path(
    checkpoint: str | Path,
    input_path: str | Path,
    out_dir: str | Path,
    *,
    camera: list[float] | None = None,
    score_threshold: float = 0.5,
    max_frames: int | None = None,
    device: str = "auto",
    verify_checksums: bool = True,
) -> int:
    """Write NAME.json and NAME.png per input image into out_dir; returns the number of images.

    Inputs are checked (checkpoint, input kind, camera, object set) before out_dir is created.
    """
    input_path = Path(input_path)
    if not input_path.exists():
        raise FileNotFoundError(f"input {input_path} does not exist")
    torch_device = select_device(device, 0)
    model, config, meta = load_trained_model(checkpoint, torch_device)
    if (input_path / MANIFEST_NAME).is_file():
        data = evaluation_data_config(input_path, max_frames, verify_checksums=verify_checksums)
        dataset = PoseDataset(data.sources[0], data, config.model.keypoints, input_size=config.model.input_size)
        check_object_set(dataset.objects, meta, str(input_path))
        inputs, total = shard_inputs(dataset), len(dataset.frames)
    else:
        files = image_files(input_path)
        if camera is None:
            raise ValueError("image files carry no intrinsics: pass --camera FX FY CX CY")
        # The first image is read and its camera checked (Camera.validated) before out_dir exists.
        inputs = file_inputs(files, camera)
        inputs, total = itertools.chain([next(inputs)], inputs), len(files)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Two passes over the inputs, one for the model and one for the files: tee holds the item between them.
    to_model, to_files = itertools.tee(inputs)
    batches = (model_batch(item, tuple(config.model.input_size)) for item in to_model)
    detections = per_image(infer(model, batches, torch_device, score_threshold=score_threshold))
    count = 0
    for item, (_, det) in progress_over(zip(to_files, detections, strict=True), total, "predict: images"):
        record = detections_json(det, meta, item.name, item.K)
        write_bytes_atomic(out_dir / f"{item.name}.json", (json.dumps(record, indent=1) + "\n").encode())
        overlay = draw_overlay(item.image, item.K, meta, det, item.labels, config.model.keypoints)
        write_image(out_dir / f"{item.name}.png", overlay)
        count += 1
    return count
