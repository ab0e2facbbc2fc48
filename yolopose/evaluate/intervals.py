"""95 % bootstrap intervals over scenes for the evaluation's headline figures, and paired differences of two runs.

The figures are the class-mean AUC ADD-S and AUC ADD(-S) and the cardinality error (yolopose.evaluate.pose_eval).
The frames of one sequence share its arrangement and differ only by a camera move, so they are not independent
draws: the unit resampled is the scene. A resample draws whole scenes with replacement and recomputes each figure
from all the instances and images of the drawn scenes (a scene drawn twice counts twice), with the evaluation's own
functions. `scipy.stats.bootstrap` (percentile method, RESAMPLES resamples) with a fixed seed, so a figure repeats.

Comparing two runs on the same frames (`paired_differences`): every resample draws the same scenes for both, so
what the scenes have in common (an easy arrangement is easy for both) cancels out of the difference.
The per-instance errors and per-image counts travel in an evaluation directory as instances.csv and images.csv
(`SceneErrors.write` / `SceneErrors.read`), so two evaluations can be compared later (benchmarks/compare.py).
"""

from __future__ import annotations

import csv
import io
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.stats import DegenerateDataWarning, bootstrap

from datagen.format.atomic import write_bytes_atomic
from yolopose.evaluate.metrics import AUC_MAX_THRESHOLD, auc

CONFIDENCE = 0.95
RESAMPLES = 2000
SEED = 0
# (key, title): the class-mean AUCs (class_mean keys) and the cardinality error.
FIGURES: tuple[tuple[str, str], ...] = (
    ("auc_adds", "AUC ADD-S"),
    ("auc_add_s", "AUC ADD(-S)"),
    ("cardinality_error", "cardinality error"),
)
# Each figure's digits in tables and text.
FIGURE_DIGITS = {"auc_adds": 1, "auc_add_s": 1, "cardinality_error": 2}
INSTANCES_CSV = "instances.csv"
IMAGES_CSV = "images.csv"
_INSTANCE_COLUMNS = ("scene_id", "im_id", "obj_id", "adds_m", "add_s_m")
_IMAGE_COLUMNS = ("scene_id", "im_id", "cardinality_error")  # |#ground truth - #detections at the threshold|
_ID_COLUMNS = 3  # integer columns at the start of both files


class IntervalError(ValueError):
    """Evaluation files that cannot be read, or two evaluations that are not of the same frames."""


@dataclass(frozen=True)
class Interval:
    """A figure and its 95 % interval; low and high are NaN when there are fewer than two scenes."""

    estimate: float
    low: float
    high: float

    def text(self, digits: int = 1) -> str:
        if np.isnan(self.low):
            return f"{self.estimate:.{digits}f}"
        return f"{self.estimate:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"

    def to_json(self) -> dict[str, float | None]:
        return {k: None if np.isnan(v) else float(v) for k, v in vars(self).items()}


@dataclass(frozen=True)
class SceneErrors:
    """What the FIGURES are computed from: per ground-truth instance its object and ADD-S / ADD(-S) error (metres,
    inf when missed), per image its cardinality error, each with its image's (scene_id, im_id)."""

    inst_scene_id: np.ndarray  # (I,)
    inst_im_id: np.ndarray
    inst_obj_id: np.ndarray
    adds: np.ndarray
    add_s: np.ndarray
    image_scene_id: np.ndarray  # (N,)
    image_im_id: np.ndarray
    image_cardinality: np.ndarray

    @cached_property
    def scenes(self) -> np.ndarray:
        """The scene ids, ascending: the bootstrap's units."""
        return np.unique(self.image_scene_id)

    @cached_property
    def _positions(self) -> tuple[np.ndarray, np.ndarray]:
        # Position in `scenes` of each instance's and each image's scene.
        return np.searchsorted(self.scenes, self.inst_scene_id), np.searchsorted(self.scenes, self.image_scene_id)

    @cached_property
    def _class_masks(self) -> list[np.ndarray]:
        # One mask of instances per object, the same for every bootstrap draw.
        return [self.inst_obj_id == obj_id for obj_id in np.unique(self.inst_obj_id)]

    def figures(self, draws: np.ndarray | None = None) -> np.ndarray:
        """The FIGURES (3,) with scene k counted draws[k] times (None: each once, the evaluation's own figures)."""
        draws = np.ones(len(self.scenes), np.int64) if draws is None else draws
        inst_pos, image_pos = self._positions
        weights = draws[inst_pos]
        means = []
        for errors in (self.adds, self.add_s):
            per_class = [
                auc(np.repeat(errors[mask], weights[mask]), AUC_MAX_THRESHOLD)
                for mask in self._class_masks
                if weights[mask].sum() > 0
            ]
            means.append(float(np.mean(per_class)) if per_class else np.nan)
        image_weights = draws[image_pos]
        cardinality = float(np.average(self.image_cardinality, weights=image_weights)) if len(image_pos) else np.nan
        return np.array([*means, cardinality])

    def instance_columns(self) -> tuple[np.ndarray, ...]:
        """The arrays of instances.csv's columns (the first three identify an instance)."""
        return self.inst_scene_id, self.inst_im_id, self.inst_obj_id, self.adds, self.add_s

    def image_columns(self) -> tuple[np.ndarray, ...]:
        """The arrays of images.csv's columns (the first two identify an image)."""
        return self.image_scene_id, self.image_im_id, self.image_cardinality

    def write(self, out_dir: Path) -> list[Path]:
        """instances.csv and images.csv in out_dir, each atomically (errors in metres; missed instances: inf)."""
        paths = []
        for name, columns, arrays in (
            (INSTANCES_CSV, _INSTANCE_COLUMNS, self.instance_columns()),
            (IMAGES_CSV, _IMAGE_COLUMNS, self.image_columns()),
        ):
            out = io.StringIO()
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(columns)
            for row in zip(*arrays, strict=True):
                # The first _ID_COLUMNS are integers; errors keep every digit (repr), inf for a missed instance.
                writer.writerow([int(v) if k < _ID_COLUMNS else repr(float(v)) for k, v in enumerate(row)])
            paths.append(Path(out_dir) / name)
            write_bytes_atomic(paths[-1], out.getvalue().encode())
        return paths

    @classmethod
    def read(cls, eval_dir: str | Path) -> SceneErrors:
        """The SceneErrors of an evaluation directory (`yolopose evaluate --out DIR`); IntervalError names the file
        and the line of anything malformed."""
        images = _read_columns(Path(eval_dir) / IMAGES_CSV, _IMAGE_COLUMNS)
        instances = _read_columns(Path(eval_dir) / INSTANCES_CSV, _INSTANCE_COLUMNS)
        ids = [np.asarray(instances[k], np.int64) for k in _INSTANCE_COLUMNS[:3]]
        image_ids = [np.asarray(images[k], np.int64) for k in _IMAGE_COLUMNS[:2]]
        known = set(zip(*image_ids, strict=True))
        for line, key in enumerate(zip(ids[0].tolist(), ids[1].tolist(), strict=True), start=2):
            if key not in known:
                raise IntervalError(f"{Path(eval_dir) / INSTANCES_CSV} line {line}: image {key} is not in {IMAGES_CSV}")
        return cls(
            *ids,
            np.asarray(instances["adds_m"]),
            np.asarray(instances["add_s_m"]),
            *image_ids,
            np.asarray(images["cardinality_error"]),
        )


def _read_columns(path: Path, columns: tuple[str, ...]) -> dict[str, list[float]]:
    if not path.is_file():
        raise IntervalError(f"{path} does not exist (an evaluation directory of `yolopose evaluate` holds it)")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != columns:
        raise IntervalError(f"{path} line 1: header {rows[0] if rows else []}, expected {list(columns)}")
    values: dict[str, list[float]] = {c: [] for c in columns}
    for line, row in enumerate(rows[1:], start=2):
        try:
            numbers = [float(v) for v in row]
        except ValueError:
            numbers = []
        ids = numbers[:_ID_COLUMNS]
        if len(numbers) != len(columns) or not all(np.isfinite(v) and v == int(v) for v in ids):
            raise IntervalError(
                f"{path} line {line}: {row} is not {_ID_COLUMNS} integers and {len(columns) - _ID_COLUMNS} numbers"
            )
        for c, v in zip(columns, numbers, strict=True):
            values[c].append(v)
    return values


def _bootstrap(n_scenes: int, statistic: Callable[[np.ndarray], np.ndarray], estimate: np.ndarray) -> list[Interval]:
    """Percentile intervals of statistic(draws) over scene resamples; NaN bounds for fewer than two scenes.

    The percentiles are taken of scipy's bootstrap distribution with NaN left out: a resample of only scenes without
    ground truth has no AUC (scipy's own interval would then be NaN, as it is where all resamples agree).
    """
    if n_scenes < 2:
        return [Interval(float(e), np.nan, np.nan) for e in estimate]

    def of_sample(sample: np.ndarray) -> np.ndarray:
        return statistic(np.bincount(sample.astype(np.int64), minlength=n_scenes))

    with warnings.catch_warnings():  # all resamples equal (an AUC of 0 everywhere) is a valid, zero-width interval
        warnings.simplefilter("ignore", DegenerateDataWarning)
        result = bootstrap(
            (np.arange(n_scenes),),
            of_sample,
            vectorized=False,
            n_resamples=RESAMPLES,
            confidence_level=CONFIDENCE,
            method="percentile",
            rng=np.random.default_rng(SEED),
        )
    tail = 50.0 * (1.0 - CONFIDENCE)
    distribution = result.bootstrap_distribution.reshape(len(estimate), -1)
    intervals = []
    for e, values in zip(estimate, distribution, strict=True):
        finite = values[~np.isnan(values)]
        low, high = np.percentile(finite, [tail, 100.0 - tail]) if len(finite) else (np.nan, np.nan)
        intervals.append(Interval(float(e), float(low), float(high)))
    return intervals


def scene_intervals(errors: SceneErrors) -> dict[str, Interval]:
    """Each of FIGURES with its 95 % interval over the scenes of one evaluation."""
    intervals = _bootstrap(len(errors.scenes), errors.figures, errors.figures())
    return dict(zip((key for key, _ in FIGURES), intervals, strict=True))


def paired_differences(a: SceneErrors, b: SceneErrors, names: tuple[str, str] = ("a", "b")) -> dict[str, Interval]:
    """a - b of each of FIGURES with its 95 % paired interval: both runs must be evaluations of the same frames."""
    for what, columns, width in (
        ("images", SceneErrors.image_columns, 2),
        ("ground-truth instances", SceneErrors.instance_columns, 3),
    ):
        set_a, set_b = (sorted(zip(*columns(e)[:width], strict=True)) for e in (a, b))
        if set_a != set_b:
            only = sorted(set(set_a) ^ set(set_b))[:3]
            raise IntervalError(
                f"{names[0]} and {names[1]} are not evaluations of the same frames: their {what} differ "
                f"({len(set_a)} vs {len(set_b)}; e.g. {only})"
            )

    def difference(draws: np.ndarray) -> np.ndarray:
        return a.figures(draws) - b.figures(draws)

    intervals = _bootstrap(len(a.scenes), difference, difference(np.ones(len(a.scenes), np.int64)))
    return dict(zip((key for key, _ in FIGURES), intervals, strict=True))


def intervals_text(intervals: dict[str, Interval], n_scenes: int) -> str:
    """One line: each figure with its interval, and what the interval is over."""
    figures = ", ".join(f"{title} {intervals[key].text(FIGURE_DIGITS[key])}" for key, title in FIGURES)
    if n_scenes < 2:
        return f"{figures} (one scene: no interval)"
    return f"{figures} ({CONFIDENCE:.0%} bootstrap interval over {n_scenes} scenes)"


def intervals_json(intervals: dict[str, Interval], n_scenes: int) -> dict:
    """The intervals for metrics.json, with what they are over and how they were drawn."""
    return {
        "confidence": CONFIDENCE,
        "unit": "scene",
        "scenes": n_scenes,
        "method": "percentile",
        "resamples": RESAMPLES,
        "seed": SEED,
        **{key: intervals[key].to_json() for key, _ in FIGURES},
    }


def stored_bounds(stored: dict) -> dict[str, list[float | None]]:
    """Each figure's [low, high] from an evaluation's metrics.json `intervals` (intervals_json's form); the bounds
    are None with fewer than two scenes."""
    return {key: [stored[key]["low"], stored[key]["high"]] for key, _ in FIGURES}


def bounds_text(bounds: list[float | None] | None, digits: int) -> str | None:
    """'[low, high]' at `digits`; None without an interval (no bounds, or fewer than two scenes)."""
    if bounds is None or None in bounds:
        return None
    return f"[{bounds[0]:.{digits}f}, {bounds[1]:.{digits}f}]"
