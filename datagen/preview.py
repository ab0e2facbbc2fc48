"""Contact sheet: a grid of dataset frames with their labels drawn, to check a dataset by eye."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from datagen.format.codecs import write_image
from datagen.format.objects import IBB_EDGE_POINTS, ObjectSetMeta
from datagen.format.shards import DatasetReader, Frame

# One BGR colour per class index, cycled; distinct enough to tell neighbouring objects apart.
_PALETTE = [(75, 25, 230), (75, 180, 60), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145),
            (240, 240, 70), (230, 50, 240), (60, 245, 210), (212, 190, 250), (128, 128, 0)]  # fmt: skip


def evenly_spaced(n_available: int, n_frames: int) -> list[int]:
    """n_frames indices spread over the whole dataset (all of them when it is smaller)."""
    if n_available <= n_frames:
        return list(range(n_available))
    return np.linspace(0, n_available - 1, n_frames).round().astype(int).tolist()


def draw_labels(frame: Frame, objects: ObjectSetMeta) -> np.ndarray:
    """The frame as BGR with, per instance, its visible box, its 12 IBB edges through the 32 keypoints, its name."""
    canvas = cv2.cvtColor(np.ascontiguousarray(frame.image), cv2.COLOR_RGB2BGR)
    labels = frame.labels
    classes = objects.class_index(labels.obj_id) if len(labels.obj_id) else np.zeros(0, int)
    for i, cls in enumerate(classes):
        colour = _PALETTE[int(cls) % len(_PALETTE)]
        keypoints = np.asarray(labels.keypoints_2d[i], np.float64)
        for edge in IBB_EDGE_POINTS:
            # The 4 points of an edge are collinear: drawing A-B-C-D shows both the edge and its interior points.
            cv2.polylines(canvas, [np.round(keypoints[edge]).astype(np.int32)], False, colour, 1, cv2.LINE_AA)
        for point in np.round(keypoints).astype(int):
            cv2.circle(canvas, tuple(int(v) for v in point), 2, colour, -1, cv2.LINE_AA)
        x, y, w, h = (int(round(float(v))) for v in labels.bbox_visib[i])
        cv2.rectangle(canvas, (x, y), (x + w, y + h), colour, 1)
        _put_text(canvas, objects.names[int(cls)], (x, max(y - 3, 10)), colour)
    _put_text(canvas, f"scene {frame.scene_id} im {frame.im_id}", (3, canvas.shape[0] - 4), (255, 255, 255))
    return canvas


def _put_text(canvas: np.ndarray, text: str, origin: tuple[int, int], colour: tuple[int, int, int]) -> None:
    scale = max(canvas.shape[1] / 1600.0, 0.3)
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)  # outline
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def tile(images: Sequence[np.ndarray], columns: int) -> np.ndarray:
    """Images of possibly different sizes in a grid of `columns`, each cell as large as the largest image."""
    cell_h = max(im.shape[0] for im in images)
    cell_w = max(im.shape[1] for im in images)
    rows = -(-len(images) // columns)
    sheet = np.zeros((rows * cell_h, min(columns, len(images)) * cell_w, 3), np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, columns)
        sheet[r * cell_h : r * cell_h + im.shape[0], c * cell_w : c * cell_w + im.shape[1]] = im
    return sheet


def write_contact_sheet(
    dataset_dir: str | Path,
    out_png: str | Path,
    n_frames: int = 12,
    columns: int = 4,
    frame_indices: Sequence[int] | None = None,
    verify_checksums: bool = True,
) -> Path:
    """Write a grid of frames with their labels drawn (PNG; JPEG for .jpg); returns its path. Written atomically.
    `verify_checksums` False reads the shards without hashing them (DatasetReader)."""
    if n_frames < 1 or columns < 1:
        raise ValueError(f"n_frames and columns must be positive, got {n_frames} and {columns}")
    reader = DatasetReader(dataset_dir, verify_checksums=verify_checksums)
    indices = evenly_spaced(len(reader), n_frames) if frame_indices is None else list(frame_indices)
    if not indices:
        raise ValueError(f"{dataset_dir} holds no frames to preview")
    bad = [i for i in indices if not 0 <= i < len(reader)]
    if bad:
        raise ValueError(f"frame indices {bad} are outside the dataset's {len(reader)} frames")
    sheet = tile([draw_labels(reader[i], reader.objects) for i in indices], columns)
    out_png = Path(out_png)
    try:
        write_image(out_png, cv2.cvtColor(sheet, cv2.COLOR_BGR2RGB))
    except OSError as err:
        raise OSError(f"cannot write contact sheet {out_png}: {err.strerror}") from None
    return out_png
