"""BOP19 results CSV (https://bop.felk.cvut.cz/challenges/): the one place where poses leave the project in mm.

One row per estimate: `scene_id,im_id,obj_id,score,R,t,time` with R the 9 values of the 3x3 rotation row-wise and
t the translation in millimetres, each space-separated, and time the image's processing time in seconds (the same
on every row of an image, -1 if unknown). Images without detections have no rows.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.format.atomic import write_text_atomic
from datagen.format.label_rules import ROTATION_RULE, value_rules
from yolopose.detections import ImageDetections

BOP19_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
# bop_toolkit accepts rows of one image whose times differ by less than this (its own rounding of per-image times).
SAME_TIME_TOLERANCE_S = 1e-3
UNKNOWN_TIME_S = -1.0  # BOP's time of an image whose processing time is not known; other negative times are errors


class BopResultsError(ValueError):
    """A results CSV that is not in the BOP19 format; the message names the file and line."""


def _fmt(value: float) -> str:
    # The shortest text that reads back to the same float32 (the dtype of ImageDetections), e.g. "0.1", not
    # float64's "0.10000000149011612".
    return np.format_float_positional(np.float32(value), unique=True, trim="-")


def format_bop_rows(det: ImageDetections) -> list[str]:
    """The CSV lines (without header) of one image's detections."""
    time_s = float(det.time_s)
    time = repr(time_s) if np.isfinite(time_s) and time_s >= 0 else f"{UNKNOWN_TIME_S:g}"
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
    if not np.all(np.isfinite(values)):
        raise BopResultsError(f"{where}: {field} must be finite, got {text!r}")
    return values


@dataclass(frozen=True, eq=False)  # rows are compared by identity, not by their arrays
class BopResultRow:
    """One checked row of a results CSV, t in metres; `where` is `path:line` for messages."""

    where: str
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,) metres
    time_s: float

    @property
    def image(self) -> tuple[int, int]:
        return self.scene_id, self.im_id


def _row(fields: list[str], where: str) -> BopResultRow:
    try:
        scene_id, im_id, obj_id = int(fields[0]), int(fields[1]), int(fields[2])
        score, time_s = float(fields[3]), float(fields[6])
    except ValueError:
        raise BopResultsError(f"{where}: scene_id, im_id, obj_id must be integers, score and time numbers") from None
    if not np.isfinite(score):
        raise BopResultsError(f"{where}: score must be a finite number, got {fields[3]!r}")
    if not (time_s >= 0 or time_s == UNKNOWN_TIME_S) or not np.isfinite(time_s):
        raise BopResultsError(f"{where}: time must be seconds >= 0 or {UNKNOWN_TIME_S:g} (unknown), got {fields[6]!r}")
    R = _floats(fields[4], 9, where, "R").reshape(3, 3)  # noqa: N806
    if not value_rules({"R": R[None]})[ROTATION_RULE][0]:
        raise BopResultsError(f"{where}: {ROTATION_RULE}: {fields[4]!r}")
    t = _floats(fields[5], 3, where, "t") / 1000.0
    return BopResultRow(where, scene_id, im_id, obj_id, score, R, t, time_s)


def read_bop_results_rows(path: str | Path) -> list[BopResultRow]:
    """Read and check every row of a BOP19 results CSV, in file order.

    Refused, naming the line: a wrong field count, non-numbers, NaN or infinite R, t or score, an R that is not a
    rotation (label_rules' tolerance), a negative time other than -1 (BOP's "unknown"), and rows of one image whose
    times differ by 1 ms or more (BOP requires one time per image; bop_toolkit tolerates less than 1 ms).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as err:
        byte = f"byte {err.object[err.start]:#04x} at offset {err.start}"
        raise BopResultsError(f"{path}: not a BOP19 results CSV: not UTF-8 text ({byte})") from None
    if not lines or lines[0].strip() != BOP19_HEADER:
        raise BopResultsError(f"{path}: the first line must be the BOP19 header {BOP19_HEADER!r}")
    rows: list[BopResultRow] = []
    first_of_image: dict[tuple[int, int], BopResultRow] = {}
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        fields = line.split(",")
        if len(fields) != 7:
            raise BopResultsError(f"{where}: expected 7 comma-separated fields, got {len(fields)}")
        row = _row(fields, where)
        first = first_of_image.setdefault(row.image, row)
        if abs(first.time_s - row.time_s) > SAME_TIME_TOLERANCE_S:
            raise BopResultsError(
                f"{where}: time {row.time_s} differs from {first.time_s} on an earlier row of the image"
            )
        rows.append(row)
    return rows


def detections_by_image(rows: Iterable[BopResultRow]) -> list[ImageDetections]:
    """One ImageDetections per image, in order of first appearance; bbox is (n, 4) zeros and keypoints_2d (n, 0, 2)
    (the format has neither), time_s the image's first row's."""
    images: dict[tuple[int, int], list[BopResultRow]] = {}
    for row in rows:
        images.setdefault(row.image, []).append(row)
    return [
        ImageDetections(
            scene_id=scene_id,
            im_id=im_id,
            obj_id=np.array([r.obj_id for r in image], np.int32),
            score=np.array([r.score for r in image], np.float32),
            bbox=np.zeros((len(image), 4), np.float32),
            R=np.array([r.R for r in image], np.float32).reshape(-1, 3, 3),
            t=np.array([r.t for r in image], np.float32).reshape(-1, 3),
            keypoints_2d=np.zeros((len(image), 0, 2), np.float32),
            time_s=image[0].time_s,
        )
        for (scene_id, im_id), image in images.items()
    ]


def read_bop_results_csv(path: str | Path) -> list[ImageDetections]:
    """Read a BOP19 results CSV (checked as read_bop_results_rows) into one ImageDetections per image."""
    return detections_by_image(read_bop_results_rows(path))


def rows_of_data(
    rows: list[BopResultRow],
    images: set[tuple[int, int]],
    obj_ids: set[int],
    data: str | Path,
    *,
    ignore_unknown: bool = False,
) -> tuple[list[BopResultRow], str | None]:
    """The rows whose image is one of `images` and whose object one of `obj_ids` (the data's), and a report of the
    others (None if there are none). A row of another image or object is an error naming its line, unless
    `ignore_unknown`: then such rows are dropped and the report counts them."""
    unknown = [row for row in rows if row.image not in images or row.obj_id not in obj_ids]  # in file order
    if not unknown:
        return rows, None
    other_image = [row for row in unknown if row.image not in images]
    unknown_objects = sorted({row.obj_id for row in unknown if row.image in images})
    counts = []
    if other_image:
        counts.append(f"{len(other_image)} rows of {len({row.image for row in other_image})} images not in {data}")
    if unknown_objects:
        counts.append(f"{len(unknown) - len(other_image)} rows of object ids {unknown_objects} not in its object set")
    if ignore_unknown:
        kept = [row for row in rows if row.image in images and row.obj_id in obj_ids]
        return kept, f"ignored {len(unknown)} rows: {'; '.join(counts)}"
    first = unknown[0]
    what = (
        f"scene_id {first.scene_id}, im_id {first.im_id} is not an image of {data}"
        if first.image not in images
        else f"object ids {unknown_objects} are not in the object set of {data}"
    )
    raise BopResultsError(f"{first.where}: {what} ({'; '.join(counts)}; --ignore-unknown-rows skips them)")
