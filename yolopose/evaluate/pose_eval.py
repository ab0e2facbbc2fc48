"""Evaluation of a set of images: match detections to ground truth, ADD / ADD-S / ADD(-S), per-class AUC tables.

Definitions, the matching rule and which numbers are pooled or class means: docs/evaluation.md.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Protocol

import numpy as np

from datagen.format.atomic import write_bytes_atomic
from datagen.format.objects import ObjectSetMeta
from yolopose.detections import ImageDetections
from yolopose.evaluate.intervals import Interval, SceneErrors, intervals_json, intervals_text, scene_intervals
from yolopose.evaluate.metrics import AUC_MAX_THRESHOLD, accuracy_at, accuracy_curve, add_error, adds_error, auc

# The @0.1d metrics: the threshold is this fraction of the object's diameter.
RELATIVE_THRESHOLD = 0.1

# (key, column title) of the per-class table, in the order of the paper's per-class table (then Table 2's ADD(-S)).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("auc_adds", "AUC ADD-S"),
    ("auc_add_s", "AUC ADD(-S)"),
    ("auc_adds_01d", "AUC ADD-S @0.1d"),
    ("auc_add_s_01d", "AUC ADD(-S) @0.1d"),
    ("acc_add_s_01d", "ADD(-S) @0.1d"),
)


class PoseLabels(Protocol):
    """The ground truth of one image that evaluation reads (a shard's FrameLabels has these fields)."""

    obj_id: np.ndarray  # (n,) BOP ids
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3) metres


def _class_metrics(adds: np.ndarray, add_s: np.ndarray, diameter: float) -> dict[str, float]:
    """The COLUMNS metrics of one set of errors sharing one diameter (metres)."""
    rel = RELATIVE_THRESHOLD * diameter
    return {
        "auc_adds": auc(adds, AUC_MAX_THRESHOLD),
        "auc_add_s": auc(add_s, AUC_MAX_THRESHOLD),
        "auc_adds_01d": auc(adds, rel),
        "auc_add_s_01d": auc(add_s, rel),
        "acc_add_s_01d": accuracy_at(add_s, rel),
    }


@dataclass(frozen=True)
class PoseEvalResult:
    """Per-instance errors and the tables computed from them; errors in metres, AUC and accuracy in percent.

    `per_class[key]` (O,) is NaN for a class without ground-truth instances; `class_mean` is the mean over the
    classes with instances (the paper's MEAN row); `pooled` treats all instances as one set (the toolbox's "ALL").
    """

    obj_ids: np.ndarray  # (O,) the object set, ascending
    names: tuple[str, ...]
    symmetric: np.ndarray  # (O,) bool
    diameters: np.ndarray  # (O,) metres
    # One entry per ground-truth instance, image-major in the order evaluated; missed instances have inf errors.
    inst_scene_id: np.ndarray  # (I,) int64
    inst_im_id: np.ndarray  # (I,) int64
    inst_class: np.ndarray  # (I,) class index into obj_ids
    inst_score: np.ndarray  # (I,) score of the matched detection (any score), NaN if the image has none of its object
    add: np.ndarray  # (I,)
    adds: np.ndarray  # (I,)
    add_s: np.ndarray  # (I,) ADD-S for symmetric objects, ADD otherwise
    n_instances: np.ndarray  # (O,) ground-truth instances per class
    per_class: dict[str, np.ndarray]
    class_mean: dict[str, float]
    pooled: dict[str, float]
    n_images: int
    # One entry per ground-truth image, in the order evaluated: its ids and |#GT - #detections >= threshold|.
    image_scene_id: np.ndarray  # (N,) int64
    image_im_id: np.ndarray  # (N,) int64
    image_cardinality: np.ndarray  # (N,) int64
    score_threshold: float
    cardinality_error: float  # mean over ground-truth images of |#GT - #detections with score >= threshold|
    time_ms_mean: float  # over all given ImageDetections with a known time; NaN if none
    time_ms_median: float
    n_timed_images: int
    # The points ADD / ADD-S were computed with (ObjectSetMeta.metric_points_source) and their count per object.
    metric_points_source: str = "sampled"
    metric_points_count: int = 0

    @property
    def n_missed(self) -> int:
        return int(np.sum(np.isnan(self.inst_score)))

    @cached_property
    def scene_errors(self) -> SceneErrors:
        """The per-instance errors and per-image counts by scene, what the intervals resample."""
        return SceneErrors(
            self.inst_scene_id,
            self.inst_im_id,
            self.obj_ids[self.inst_class],
            self.adds,
            self.add_s,
            self.image_scene_id,
            self.image_im_id,
            self.image_cardinality,
        )

    @cached_property
    def intervals(self) -> dict[str, Interval]:
        """The class-mean AUC ADD-S / ADD(-S) and the cardinality error, each with its 95 % bootstrap interval over
        the scenes (yolopose.evaluate.intervals); computed once, when first asked for."""
        return scene_intervals(self.scene_errors)

    @property
    def n_scenes(self) -> int:
        return len(self.scene_errors.scenes)

    def _row_label(self, c: int) -> str:
        # The paper's tables name objects without the YCB number prefix: "bowl*", not "024_bowl*".
        return re.sub(r"^\d+_", "", self.names[c]) + ("*" if self.symmetric[c] else "")

    def to_markdown(self) -> str:
        """The per-class table (rows: objects, * = symmetric; MEAN = mean over classes; ALL = pooled), one decimal."""

        def fmt(v: float) -> str:
            return "-" if np.isnan(v) else f"{v:.1f}"

        lines = [
            "| Object | " + " | ".join(title for _, title in COLUMNS) + " |",
            "|---|" + "---:|" * len(COLUMNS),
        ]
        for c in range(len(self.obj_ids)):
            lines.append(
                f"| {self._row_label(c)} | " + " | ".join(fmt(self.per_class[k][c]) for k, _ in COLUMNS) + " |"
            )
        lines.append("| MEAN | " + " | ".join(fmt(self.class_mean[k]) for k, _ in COLUMNS) + " |")
        lines.append("| ALL (pooled) | " + " | ".join(fmt(self.pooled[k]) for k, _ in COLUMNS) + " |")
        n_classes = int(np.sum(self.n_instances > 0))
        lines += [
            "",
            f"MEAN: mean over the {n_classes} classes with ground truth; ALL: pooled over all {len(self.add)} "
            f"instances ({self.n_missed} missed, counted as infinite error). * = symmetric (ADD(-S) uses ADD-S). "
            f"ADD / ADD-S points: {self.metric_points_source} ({self.metric_points_count} per object).",
            f"Cardinality error: {self.cardinality_error:.3f} over {self.n_images} images "
            f"(score >= {self.score_threshold:g}). "
            f"Inference time: {fmt(self.time_ms_mean)} ms/frame mean, {fmt(self.time_ms_median)} median "
            f"over {self.n_timed_images} images.",
            f"MEAN and cardinality error: {intervals_text(self.intervals, self.n_scenes)}.",
        ]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """The per-class table with full precision: one row per object, then MEAN (class mean) and ALL (pooled)."""

        def fmt(v: float) -> str:
            return "" if np.isnan(v) else f"{v:.4f}"

        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["obj_id", "name", "symmetric", "instances", *(k for k, _ in COLUMNS)])
        for c in range(len(self.obj_ids)):
            writer.writerow(
                [
                    int(self.obj_ids[c]),
                    self.names[c],
                    int(self.symmetric[c]),
                    int(self.n_instances[c]),
                    *(fmt(self.per_class[k][c]) for k, _ in COLUMNS),
                ]
            )
        total = int(self.n_instances.sum())
        writer.writerow(["", "MEAN", "", total, *(fmt(self.class_mean[k]) for k, _ in COLUMNS)])
        writer.writerow(["", "ALL", "", total, *(fmt(self.pooled[k]) for k, _ in COLUMNS)])
        return out.getvalue()

    def to_json(self) -> dict:
        """Everything but the per-instance errors, JSON-ready (NaN as None)."""

        def num(v: float) -> float | None:
            return None if np.isnan(v) else float(v)

        return {
            "units": {"errors": "m", "auc": "percent", "time": "ms"},
            "thresholds": {"auc_max_m": AUC_MAX_THRESHOLD, "relative_to_diameter": RELATIVE_THRESHOLD},
            "model_points": {"source": self.metric_points_source, "per_object": self.metric_points_count},
            "columns": dict(COLUMNS),
            "classes": [
                {
                    "obj_id": int(self.obj_ids[c]),
                    "name": self.names[c],
                    "symmetric": bool(self.symmetric[c]),
                    "diameter_m": float(self.diameters[c]),
                    "instances": int(self.n_instances[c]),
                    **{k: num(self.per_class[k][c]) for k, _ in COLUMNS},
                }
                for c in range(len(self.obj_ids))
            ],
            "class_mean": {k: num(v) for k, v in self.class_mean.items()},
            "pooled": {k: num(v) for k, v in self.pooled.items()},
            "n_images": self.n_images,
            "n_instances": len(self.add),
            "n_missed": self.n_missed,
            "score_threshold": self.score_threshold,
            "cardinality_error": num(self.cardinality_error),
            "intervals": intervals_json(self.intervals, self.n_scenes),
            "inference_time_ms": {
                "mean": num(self.time_ms_mean),
                "median": num(self.time_ms_median),
                "images": self.n_timed_images,
            },
        }

    def write(self, out_dir: str | Path) -> list[Path]:
        """Write table.md, table.csv, metrics.json, accuracy_curve.png and the per-instance and per-image errors
        (instances.csv, images.csv: what two evaluations are compared by) into out_dir, each atomically."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        paths = [out_dir / name for name in ("table.md", "table.csv", "metrics.json", "accuracy_curve.png")]
        write_bytes_atomic(paths[0], self.to_markdown().encode())
        write_bytes_atomic(paths[1], self.to_csv().encode())
        write_bytes_atomic(paths[2], (json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n").encode())
        self._plot_curves(paths[3])
        return paths + self.scene_errors.write(out_dir)

    def _plot_curves(self, path: Path) -> None:
        # Imported here so that evaluating (and importing this module) does not pay for matplotlib; the
        # Figure + Agg canvas pair leaves pyplot's global backend state alone.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        thresholds = np.linspace(0.0, AUC_MAX_THRESHOLD, 201)
        fig = Figure(figsize=(10, 4))
        FigureCanvasAgg(fig)
        panels = ((self.adds, "ADD-S", "auc_adds"), (self.add_s, "ADD(-S)", "auc_add_s"))
        for ax, (errors, title, key) in zip(fig.subplots(1, 2), panels, strict=True):
            present = [c for c in range(len(self.obj_ids)) if self.n_instances[c] > 0]
            per_class = [accuracy_curve(errors[self.inst_class == c], thresholds) for c in present]
            if present:
                pooled_label = f"all instances (pooled), AUC {self.pooled[key]:.1f}"
                mean_label = f"mean over classes, AUC {self.class_mean[key]:.1f}"
                ax.plot(thresholds * 100, accuracy_curve(errors, thresholds), label=pooled_label)
                ax.plot(thresholds * 100, np.mean(per_class, axis=0), "--", label=mean_label)
                ax.legend(loc="lower right")
            ax.set(
                title=f"{title} accuracy", xlabel="threshold [cm]", ylabel="accuracy [%]", xlim=(0, 10), ylim=(0, 100)
            )
            ax.grid(True, alpha=0.3)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        write_bytes_atomic(path, buf.getvalue())


def match_image(labels: PoseLabels, dets: ImageDetections | None) -> np.ndarray:
    """For each ground-truth instance the index of its detection in `dets`, -1 if none.

    Per obj_id, detections are taken in descending score; each takes the still unmatched ground-truth instance of
    its obj_id with the nearest translation. With one instance per object (YCB-V) this is "the highest-scoring
    detection of the object", and a detection is used at most once.
    """
    gt_obj = np.asarray(labels.obj_id)
    match = np.full(len(gt_obj), -1, np.int64)
    if dets is None or len(dets) == 0:
        return match
    gt_t = np.asarray(labels.t, np.float64)
    for obj_id in np.unique(gt_obj):
        free = list(np.flatnonzero(gt_obj == obj_id))
        candidates = np.flatnonzero(dets.obj_id == obj_id)
        for d in candidates[np.argsort(-dets.score[candidates], kind="stable")]:
            if not free:
                break
            dist = np.linalg.norm(gt_t[free] - np.asarray(dets.t[d], np.float64), axis=1)
            match[free.pop(int(np.argmin(dist)))] = d
    return match


def evaluate_poses(
    ground_truth: Iterable[tuple[int, int, PoseLabels]],
    detections: Iterable[ImageDetections],
    meta: ObjectSetMeta,
    score_threshold: float = 0.0,
) -> PoseEvalResult:
    """Evaluate detections against the ground truth of a set of images.

    `ground_truth` yields (scene_id, im_id, labels) per image, including images without objects (they count for
    the cardinality error). As in PoseCNN's protocol, each ground-truth instance is scored with the top-scoring
    detection of its object whatever its score; `score_threshold` only selects the detections that the
    cardinality error counts.
    Detections of images not in the ground truth are ignored, except for the inference time, which is taken over
    all given ImageDetections whose time_s is finite and >= 0 (BOP's -1 means unknown).
    """
    dets_by_image: dict[tuple[int, int], ImageDetections] = {}
    times = []
    for det in detections:
        key = (int(det.scene_id), int(det.im_id))
        if key in dets_by_image:
            raise ValueError(f"detections given twice for scene_id {key[0]}, im_id {key[1]}")
        dets_by_image[key] = det
        if np.isfinite(det.time_s) and det.time_s >= 0:
            times.append(det.time_s * 1000.0)

    seen: set[tuple[int, int]] = set()
    rows: list[tuple[int, int, int, float, float, float]] = []  # scene, im, class, score, add, adds
    cardinality: list[tuple[int, int, int]] = []  # scene, im, |#GT - #detections >= threshold|
    for scene_id, im_id, labels in ground_truth:
        key = (int(scene_id), int(im_id))
        if key in seen:
            raise ValueError(f"ground truth given twice for scene_id {key[0]}, im_id {key[1]}")
        seen.add(key)
        classes = meta.class_index(labels.obj_id)
        dets = dets_by_image.get(key)
        # PoseCNN's protocol: poses are scored whatever the detection score; only counting uses the threshold.
        cardinality.append((*key, abs(len(classes) - (0 if dets is None else len(dets.above(score_threshold))))))
        for k, d in enumerate(match_image(labels, dets)):
            c = int(classes[k])
            if d < 0:
                rows.append((*key, c, np.nan, np.inf, np.inf))
                continue
            pose = (labels.R[k], labels.t[k], dets.R[d], dets.t[d], meta.points_for_metrics(c))
            rows.append((*key, c, float(dets.score[d]), add_error(*pose), adds_error(*pose)))

    table = np.array(rows, np.float64).reshape(-1, 6)
    images = np.array(cardinality, np.int64).reshape(-1, 3)
    inst_class = table[:, 2].astype(np.int64)
    add, adds = table[:, 4], table[:, 5]
    symmetric = np.asarray(meta.symmetric, bool)
    diameters = np.asarray(meta.diameters, np.float64)
    add_s = np.where(symmetric[inst_class], adds, add)

    n_classes = len(meta.obj_ids)
    per_class = {k: np.full(n_classes, np.nan) for k, _ in COLUMNS}
    for c in range(n_classes):
        mask = inst_class == c
        if np.any(mask):
            for k, v in _class_metrics(adds[mask], add_s[mask], float(diameters[c])).items():
                per_class[k][c] = v
    n_instances = np.bincount(inst_class, minlength=n_classes)
    class_mean = {
        k: float(np.mean(v[n_instances > 0])) if np.any(n_instances > 0) else float("nan") for k, v in per_class.items()
    }
    # Pooled @0.1d: each instance has its own threshold, so errors are divided by their object's diameter and
    # thresholded at 0.1; for a single class this equals the AUC over 0..0.1 d (the AUC is scale invariant).
    inst_diam = diameters[inst_class]
    pooled = {
        "auc_adds": auc(adds, AUC_MAX_THRESHOLD),
        "auc_add_s": auc(add_s, AUC_MAX_THRESHOLD),
        "auc_adds_01d": auc(adds / inst_diam, RELATIVE_THRESHOLD),
        "auc_add_s_01d": auc(add_s / inst_diam, RELATIVE_THRESHOLD),
        "acc_add_s_01d": accuracy_at(add_s / inst_diam, RELATIVE_THRESHOLD),
    }

    return PoseEvalResult(
        obj_ids=np.asarray(meta.obj_ids),
        names=tuple(meta.names),
        symmetric=symmetric,
        diameters=diameters,
        inst_scene_id=table[:, 0].astype(np.int64),
        inst_im_id=table[:, 1].astype(np.int64),
        inst_class=inst_class,
        inst_score=table[:, 3],
        add=add,
        adds=adds,
        add_s=add_s,
        n_instances=n_instances,
        per_class=per_class,
        class_mean=class_mean,
        pooled=pooled,
        n_images=len(seen),
        image_scene_id=images[:, 0],
        image_im_id=images[:, 1],
        image_cardinality=images[:, 2],
        score_threshold=float(score_threshold),
        cardinality_error=float(np.mean(images[:, 2])) if len(images) else float("nan"),
        time_ms_mean=float(np.mean(times)) if times else float("nan"),
        time_ms_median=float(np.median(times)) if times else float("nan"),
        n_timed_images=len(times),
        metric_points_source=meta.metric_points_source,
        metric_points_count=int(meta.points_for_metrics(0).shape[0]),
    )
