"""BOP19 results CSV (https://bop.felk.cvut.cz/challenges/): the one place where poses leave the project in mm.

One row per estimate: `scene_id,im_id,obj_id,score,R,t,time` with R the 9 values of the 3x3 rotation row-wise and
t the translation in millimetres, each space-separated, and time the image's processing time in seconds (the same
on every row of an image, -1 if unknown). Images without detections have no rows.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from datagen.format.atomic import write_text_atomic
from yolopose.detections import ImageDetections

BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
# bop_toolkit accepts rows of one image whose times differ by less than this (its own rounding of per-image times).
SAME_TIME_TOLERANCE_S = 1e-3


class BopResultsError(ValueError):
    """A results CSV that is not in the BOP19 format; the message names the file and line."""


def _fmt(value: float) -> str:
    # The shortest text that reads back to the same float32 (the dtype of ImageDetections), e.g. "0.1", not
    # float64's "0.10000000149011612".
    return np.format_float_positional(np.float32(value), unique=True, trim="-")


def format_bop_rows(det: ImageDetections) -> list[str]:
    """The CSV lines (without header) of one image's detections."""
    time_s = float(det.time_s)
    time = repr(time_s) if np.isfinite(time_s) and time_s >= 0 else "-1"
    t_mm = np.asarray(det.t, np.float64) * 1000.0
    return [
        ",".join(
            [
                str(int(det.scene_id)),
                str(int(det.im_id)),
                str(int(det.obj_id[k])),
                _fmt(det.score[k]),
                " ".join(_fmt(v) for v in np.asarray(det.R[k]).reshape(9)),  # row-major = row-wise
                " ".join(_fmt(v) for v in t_mm[k]),
                time,
            ]
        )
        for k in range(len(det))
    ]


def write_bop_results_csv(path: str | Path, detections: Iterable[ImageDetections]) -> None:
    """Write all detections (no score filtering: apply ImageDetections.above first if wanted), atomically."""
    path = Path(path)
    lines = [BOP19_HEADER]
    for det in detections:
        lines += format_bop_rows(det)
    write_text_atomic(path, "\n".join(lines) + "\n")


def _floats(text: str, count: int, where: str, field: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split()], np.float64)
    except ValueError:
        raise BopResultsError(f"{where}: {field} is not {count} numbers: {text!r}") from None
    if values.size != count:
        raise BopResultsError(f"{where}: {field} must have {count} values, got {values.size}")
    return values


def read_bop_results_csv(path: str | Path) -> list[ImageDetections]:
    """Read a BOP19 results CSV into one ImageDetections per image, in order of first appearance.

    bbox is (n, 4) zeros and keypoints_2d (n, 0, 2): the format has neither. t is converted to metres; time_s is
    the file's time (-1.0 if unknown), the first row's. Rows of one image whose times differ by 1 ms or more are
    rejected (BOP requires one time per image; bop_toolkit tolerates less than 1 ms).
    """
    path = Path(path)
    lines = path.read_text().splitlines()
    if not lines or lines[0].strip() != BOP19_HEADER:
        raise BopResultsError(f"{path}: the first line must be the BOP19 header {BOP19_HEADER!r}")
    images: dict[tuple[int, int], dict] = {}
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        fields = line.split(",")
        if len(fields) != 7:
            raise BopResultsError(f"{where}: expected 7 comma-separated fields, got {len(fields)}")
        try:
            scene_id, im_id, obj_id = int(fields[0]), int(fields[1]), int(fields[2])
            score, time_s = float(fields[3]), float(fields[6])
        except ValueError:
            msg = "scene_id, im_id, obj_id must be integers, score and time numbers"
            raise BopResultsError(f"{where}: {msg}") from None
        image = images.setdefault((scene_id, im_id), {"time": time_s, "obj_id": [], "score": [], "R": [], "t": []})
        if abs(image["time"] - time_s) > SAME_TIME_TOLERANCE_S:
            raise BopResultsError(f"{where}: time {time_s} differs from {image['time']} on an earlier row of the image")
        image["obj_id"].append(obj_id)
        image["score"].append(score)
        image["R"].append(_floats(fields[4], 9, where, "R").reshape(3, 3))
        image["t"].append(_floats(fields[5], 3, where, "t") / 1000.0)
    return [
        ImageDetections(
            scene_id=scene_id,
            im_id=im_id,
            obj_id=np.array(image["obj_id"], np.int32),
            score=np.array(image["score"], np.float32),
            bbox=np.zeros((len(image["obj_id"]), 4), np.float32),
            R=np.array(image["R"], np.float32).reshape(-1, 3, 3),
            t=np.array(image["t"], np.float32).reshape(-1, 3),
            keypoints_2d=np.zeros((len(image["obj_id"]), 0, 2), np.float32),
            time_s=image["time"],
        )
        for (scene_id, im_id), image in images.items()
    ]
