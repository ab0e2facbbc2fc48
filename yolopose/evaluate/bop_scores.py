"""BOP's own scores (BOP Challenge 2019-2023): the average recalls of VSD, MSSD and MSPD (yolopose.evaluate.bop_errors)
and AR, per object and pooled.

Reimplemented from the definitions of bop_toolkit (`eval_calc_errors.py`, `eval_calc_scores.py`,
`pose_matching.py`, `score.py`); docs/evaluation.md puts them beside the paper's AUCs.

- Targets: per image and object, `inst_count` instances: the BOP targets file's, or the instances with
  visib_fract >= 0.1; the valid ground truth is that many of the object's instances, the most visible first.
- Estimates: per target, the `inst_count` highest-scoring ones; each gets its error to every instance of its object.
- Matching, per threshold: estimates in descending score each take the still free valid instance with the lowest
  error below the threshold (`pose_matching.match_poses`). Recall = matched / valid instances, pooled over the
  dataset; AR_X = mean recall over X's thresholds (VSD: over its 10 tau x 10 thresholds); AR = mean of the three.

VSD needs the test image's depth and the object's depth rendered at both poses. This module renders nothing: the
caller hands in an `ObjectMeshes` (the `yolopose evaluate --models DIR` command builds one from datagen's renderer,
datagen.rendering.pose_render), so yolopose.evaluate never loads pyrender or trimesh.
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from datagen.format.atomic import write_bytes_atomic
from datagen.format.camera import Camera
from datagen.format.objects import ObjectSetMeta
from datagen.format.shards import DatasetReader
from datagen.format.symmetry import MAX_SYM_DISC_STEP, object_symmetry_transforms
from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_errors import (
    VSD_DELTA_M,
    VSD_TAUS,
    mspd_error,
    mssd_error,
    sphere_projections_overlap,
    vsd_errors,
)

# BOP 2019-2023 correctness thresholds (eval_bop19_pose.py); VSD's delta and taus are in bop_errors.
VSD_THRESHOLDS = np.round(np.arange(1, 11) * 0.05, 2)  # of the VSD error itself
MSSD_THRESHOLDS = np.round(np.arange(1, 11) * 0.05, 2)  # of the object diameter
MSPD_THRESHOLDS_PX = np.arange(1, 11) * 5.0  # pixels at an image width of MSPD_REFERENCE_WIDTH
MSPD_REFERENCE_WIDTH = 640.0
MIN_VISIB_FRACT = 0.1  # targets without a targets file: instances at least this visible
ERRORS = ("vsd", "mssd", "mspd")
FIGURES = ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")  # the metrics.json keys and table columns, in that order


def _fmt(value: float, digits: int = 3, missing: str = "-") -> str:
    return missing if np.isnan(value) else f"{value:.{digits}f}"


class BopScoreError(ValueError):
    """Input the BOP scores cannot use (a targets file, a depth map); the message names the file and the entry."""


class ObjectMeshes(Protocol):
    """The data's object meshes, for VSD's depth renders and the vertices MSSD / MSPD take their maximum over."""

    def vertices(self, obj_id: int) -> np.ndarray:
        """(P, 3) metres: the mesh's vertices in the model frame."""
        ...

    def render_depths(self, camera: Camera, obj_ids: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:  # noqa: N803
        """(n, height, width) float32 metres: each posed object's depth seen by `camera` alone, 0 where it is not."""
        ...


@dataclass(frozen=True)
class BopImage:
    """The ground truth of one test image that the BOP scores read."""

    scene_id: int
    im_id: int
    K: np.ndarray  # (3, 3)
    width: int
    height: int
    obj_id: np.ndarray  # (n,)
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3) metres
    visib_fract: np.ndarray  # (n,)
    depth: np.ndarray | None = field(default=None, repr=False)  # (height, width) metres, 0 = no measurement

    def camera(self) -> Camera:
        """The image's camera (K and size), which the depth renders of its poses are seen through."""
        return Camera.from_K(self.K, self.width, self.height, f"the intrinsics of image {self.scene_id}/{self.im_id}")


# -- matching and recall ---------------------------------------------------------------------------------------------


def greedy_matches(errors: np.ndarray, valid: np.ndarray, threshold: float) -> int:
    """Valid instances matched, pose_matching's way: estimates (rows, in descending score) each take the free valid
    instance (column) of lowest error below `threshold`."""
    free = np.asarray(valid, bool).copy()
    matched = 0
    for row in errors:
        candidates = np.where(free & (row < threshold), row, np.inf)
        if candidates.size and np.isfinite(candidates.min()):
            free[int(np.argmin(candidates))] = False
            matched += 1
    return matched


def read_bop_targets(path: str | Path, reader: DatasetReader | None = None) -> dict[tuple[int, int], dict[int, int]]:
    """A BOP targets file (test_targets_bop19.json: a list of {scene_id, im_id, obj_id, inst_count}) as
    {(scene_id, im_id): {obj_id: inst_count}}. A malformed entry is an error naming the file and the entry; with the
    `reader` of the data, so are targets of objects the data lacks and a file that names none of its images."""
    path = Path(path)
    try:
        entries = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise BopScoreError(f"{path}: not a readable BOP targets JSON file: {err}") from None
    if not isinstance(entries, list):
        raise BopScoreError(f"{path}: a BOP targets file is a JSON list of targets")
    targets: dict[tuple[int, int], dict[int, int]] = {}
    for k, entry in enumerate(entries):
        keys = ("scene_id", "im_id", "obj_id", "inst_count")
        if not isinstance(entry, dict) or any(type(entry.get(key)) is not int for key in keys):
            raise BopScoreError(f"{path}: target {k} must have the integers {', '.join(keys)}, got {entry!r}")
        if entry["inst_count"] < 1:
            raise BopScoreError(f"{path}: target {k} has inst_count {entry['inst_count']} (at least 1)")
        image = targets.setdefault((entry["scene_id"], entry["im_id"]), {})
        if entry["obj_id"] in image:
            raise BopScoreError(f"{path}: target {k} repeats object {entry['obj_id']} of its image")
        image[entry["obj_id"]] = entry["inst_count"]
    if reader is not None:
        objects = set(reader.objects.obj_ids.tolist())
        for k, entry in enumerate(entries):
            if entry["obj_id"] not in objects:
                raise BopScoreError(f"{path}: target {k} is of object {entry['obj_id']}, which {reader.root} lacks")
        if not set(zip(reader.scene_ids.tolist(), reader.im_ids.tolist(), strict=True)) & set(targets):
            raise BopScoreError(f"{path}: no target is of an image of {reader.root}")
    return targets


def _image_targets(image: BopImage, targets: Mapping[int, int] | None) -> dict[int, np.ndarray]:
    """obj_id -> indices of its valid instances: the inst_count most visible (visib_fract >= 0.1 without a file)."""
    obj_id = np.asarray(image.obj_id)
    visib = np.asarray(image.visib_fract, np.float64)
    if targets is None:
        ids, counts = np.unique(obj_id[visib >= MIN_VISIB_FRACT], return_counts=True)
        targets = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    valid = {}
    for target_id, count in targets.items():
        instances = np.flatnonzero(obj_id == target_id)
        valid[int(target_id)] = instances[np.argsort(-visib[instances], kind="stable")[:count]]
    return valid


@dataclass(frozen=True)
class BopScores:
    """Recalls per object and error (fractions 0..1, as bop_toolkit writes them), AR_X and AR.

    `per_object[x]` (O,) is the object's mean recall over X's thresholds, NaN without targets; `ar[x]` the mean of
    the recalls pooled over every target instance; VSD is NaN (and `vsd_note` says why) when it was not computed.
    """

    obj_ids: np.ndarray
    names: tuple[str, ...]
    n_targets: np.ndarray  # (O,) valid ground-truth instances
    per_object: dict[str, np.ndarray]
    ar: dict[str, float]
    n_images: int
    n_estimates: int  # estimates scored (the top inst_count per target)
    points_source: str  # the points MSSD / MSPD maximise over
    vsd_note: str | None
    time_s: dict[str, float]  # seconds spent on each error (VSD: rendering + errors) and their pair counts
    n_pairs: dict[str, int]

    @property
    def ar_total(self) -> float:
        """AR = mean of AR_VSD, AR_MSSD, AR_MSPD (NaN without VSD)."""
        return float(np.mean([self.ar[x] for x in ERRORS]))

    def figures(self, c: int | None = None) -> list[float]:
        """[AR, AR_VSD, AR_MSSD, AR_MSPD] (FIGURES) of object c, or pooled (BOP's) for None."""
        if c is None:
            return [self.ar_total] + [self.ar[x] for x in ERRORS]
        values = [float(self.per_object[x][c]) for x in ERRORS]
        return [float(np.mean(values))] + values

    def metrics(self) -> dict:
        """The metrics.json entries: AR, AR_VSD, AR_MSSD, AR_MSPD (None where not computed) and `bop` (details)."""

        def num(v: float) -> float | None:
            return None if np.isnan(v) else float(v)

        return {
            **{key: num(v) for key, v in zip(FIGURES, self.figures(), strict=True)},
            "bop": {
                "units": "recall as a fraction 0..1 (bop_toolkit's)",
                "thresholds": {
                    "vsd_delta_m": VSD_DELTA_M,
                    "vsd_taus_of_diameter": VSD_TAUS.tolist(),
                    "vsd": VSD_THRESHOLDS.tolist(),
                    "mssd_of_diameter": MSSD_THRESHOLDS.tolist(),
                    "mspd_px_at_width_640": MSPD_THRESHOLDS_PX.tolist(),
                    "min_visib_fract": MIN_VISIB_FRACT,
                    "max_sym_disc_step": MAX_SYM_DISC_STEP,
                },
                "points": self.points_source,
                "vsd_note": self.vsd_note,
                "n_images": self.n_images,
                "n_targets": int(self.n_targets.sum()),
                "n_estimates": self.n_estimates,
                "objects": [
                    {
                        "obj_id": int(self.obj_ids[c]),
                        "name": self.names[c],
                        "targets": int(self.n_targets[c]),
                        **{key: num(v) for key, v in zip(FIGURES, self.figures(c), strict=True)},
                    }
                    for c in range(len(self.obj_ids))
                ],
            },
        }

    def to_markdown(self) -> str:
        """The BOP table: one row per object with targets, then ALL (pooled, BOP's figures); three decimals."""

        lines = ["| Object | " + " | ".join(FIGURES) + " | targets |", "|---|" + "---:|" * (len(FIGURES) + 1)]
        for c in np.flatnonzero(self.n_targets > 0):
            row = " | ".join(map(_fmt, self.figures(c)))
            lines.append(f"| {self.names[c]} | {row} | {int(self.n_targets[c])} |")
        lines.append(f"| ALL (pooled) | {' | '.join(map(_fmt, self.figures()))} | {int(self.n_targets.sum())} |")
        lines += [
            "",
            f"BOP 2019-2023 average recall over {self.n_images} images, {int(self.n_targets.sum())} target instances "
            f"(visib_fract >= {MIN_VISIB_FRACT:g} or the targets file), {self.n_estimates} estimates scored; "
            f"MSSD / MSPD over {self.points_source}.",
        ]
        if self.vsd_note:
            lines.append(self.vsd_note)
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(["obj_id", "name", "targets", *FIGURES])
        for c in range(len(self.obj_ids)):
            values = [_fmt(v, 4, "") for v in self.figures(c)]
            writer.writerow([int(self.obj_ids[c]), self.names[c], int(self.n_targets[c]), *values])
        writer.writerow(["", "ALL", int(self.n_targets.sum()), *(_fmt(v, 4, "") for v in self.figures())])
        return out.getvalue()

    def summary_line(self) -> str:
        figures = "  ".join(f"{key} {_fmt(v)}" for key, v in zip(FIGURES, self.figures(), strict=True))
        line = f"BOP: {figures}  ({int(self.n_targets.sum())} targets)"
        return line + (f"; {self.vsd_note}" if self.vsd_note else "")

    def write(self, out_dir: str | Path) -> list[Path]:
        """bop_table.md and bop_table.csv into out_dir, and these scores' entries into its metrics.json (created if
        absent, other entries kept), each file written atomically."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        paths = [out_dir / "bop_table.md", out_dir / "bop_table.csv", out_dir / "metrics.json"]
        write_bytes_atomic(paths[0], self.to_markdown().encode())
        write_bytes_atomic(paths[1], self.to_csv().encode())
        metrics = json.loads(paths[2].read_text()) if paths[2].is_file() else {}
        metrics.update(self.metrics())
        write_bytes_atomic(paths[2], (json.dumps(metrics, indent=2, allow_nan=False) + "\n").encode())
        return paths


# -- scoring a set of images ------------------------------------------------------------------------------------------


def bop_images(reader: DatasetReader, frames: Iterable[int], *, with_depth: bool) -> Iterator[BopImage]:
    """The BopImage of each frame of a dataset (its depth only `with_depth`: decoding it costs a frame read)."""
    for frame in frames:
        frame = int(frame)
        height, width = (int(v) for v in reader.image_sizes[frame])
        if with_depth:  # one frame read gives the depth and the labels
            read = reader[frame]
            scene_id, im_id, K, labels, depth = read.scene_id, read.im_id, read.K, read.labels, read.depth  # noqa: N806
            if depth is None:
                raise BopScoreError(f"{reader.root}: frame {frame} has no depth, unlike the dataset's first frame")
        else:
            (scene_id, im_id, K, labels), depth = reader.labels(frame), None  # noqa: N806
        yield BopImage(scene_id, im_id, K, width, height, labels.obj_id, labels.R, labels.t, labels.visib_fract, depth)


def has_depth(reader: DatasetReader, frame: int) -> bool:
    """Whether the dataset stores depth (checked on one frame: a dataset's shards all hold the same fields)."""
    return reader[int(frame)].depth is not None


def evaluate_bop(
    images: Iterable[BopImage],
    detections: Iterable[ImageDetections],
    meta: ObjectSetMeta,
    *,
    meshes: ObjectMeshes | None = None,
    targets: Mapping[tuple[int, int], Mapping[int, int]] | None = None,
    vsd: bool = True,
    vsd_note: str | None = None,
) -> BopScores:
    """Score detections against the ground truth of a set of images with BOP's errors and recalls.

    MSSD / MSPD maximise over the meshes' vertices (`meshes`), else over the set's sampled model_points. VSD is
    computed with `vsd` and `meshes` (then every image needs its depth); otherwise it is NaN and `vsd_note` (or a
    default) says what it needs. With `targets` (read_bop_targets), only its images and objects are scored.
    """
    dets_by_image = {(int(d.scene_id), int(d.im_id)): d for d in detections}
    n_obj = len(meta.obj_ids)
    symmetries = [object_symmetry_transforms(meta, c) for c in range(n_obj)]
    diameters = np.asarray(meta.diameters, np.float64)
    points = [
        meshes.vertices(int(i)) if meshes is not None else meta.model_points[c] for c, i in enumerate(meta.obj_ids)
    ]
    n_targets = np.zeros(n_obj, np.int64)
    tps = {x: np.zeros((n_obj, len(VSD_TAUS) * len(VSD_THRESHOLDS) if x == "vsd" else 10)) for x in ERRORS}
    time_s = dict.fromkeys(ERRORS, 0.0)
    n_pairs = dict.fromkeys(ERRORS, 0)
    n_images = n_estimates = 0
    with_vsd = vsd and meshes is not None
    for image in images:
        key = (int(image.scene_id), int(image.im_id))
        if targets is not None and key not in targets:
            continue
        n_images += 1
        if with_vsd and image.depth is None:
            raise BopScoreError(f"scene_id {key[0]}, im_id {key[1]}: VSD needs the image's depth, which it lacks")
        valid_by_obj = _image_targets(image, None if targets is None else targets[key])
        dets = dets_by_image.get(key)
        chosen = []  # (class, estimate indices in descending score, instances of the object)
        for obj_id, valid in valid_by_obj.items():
            c = int(meta.class_index([obj_id])[0])
            n_targets[c] += len(valid)
            instances = np.flatnonzero(np.asarray(image.obj_id) == obj_id)
            ests = np.zeros(0, np.int64)
            if dets is not None:
                ests = np.flatnonzero(dets.obj_id == obj_id)
                ests = ests[np.argsort(-dets.score[ests], kind="stable")[: len(valid)]]
            n_estimates += len(ests)
            chosen.append((c, ests, instances, np.isin(instances, valid)))
        depths = _render_image(image, dets, chosen, meshes, diameters) if with_vsd else None
        for c, ests, instances, valid in chosen:
            if len(ests) == 0:
                continue
            errors = _pair_errors(image, dets, c, ests, instances, points[c], symmetries[c], diameters[c], depths)
            for x, (e, seconds) in errors.items():
                time_s[x] += seconds
                n_pairs[x] += e.shape[0] * e.shape[1]
            mssd, _ = errors["mssd"]
            mspd, _ = errors["mspd"]
            tps["mssd"][c] += [greedy_matches(mssd / diameters[c], valid, th) for th in MSSD_THRESHOLDS]
            scale = MSPD_REFERENCE_WIDTH / image.width
            tps["mspd"][c] += [greedy_matches(mspd * scale, valid, th) for th in MSPD_THRESHOLDS_PX]
            if "vsd" in errors:
                vsd, _ = errors["vsd"]
                tps["vsd"][c] += [
                    greedy_matches(vsd[:, :, k], valid, th) for k in range(len(VSD_TAUS)) for th in VSD_THRESHOLDS
                ]
        if depths is not None:
            time_s["vsd"] += depths.render_s
    if not with_vsd:
        tps["vsd"][:] = np.nan
        if vsd_note is None:
            vsd_note = "VSD needs the test images' depth and the object meshes (--models DIR): not computed."
    has = n_targets > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        per_object = {x: np.where(has, tps[x].mean(axis=1) / np.maximum(n_targets, 1), np.nan) for x in ERRORS}
    total = int(n_targets.sum())
    ar = {x: float(tps[x].sum(axis=0).mean() / total) if total else float("nan") for x in ERRORS}
    return BopScores(
        obj_ids=np.asarray(meta.obj_ids),
        names=tuple(meta.names),
        n_targets=n_targets,
        per_object=per_object,
        ar=ar,
        n_images=n_images,
        n_estimates=n_estimates,
        points_source="the mesh vertices" if meshes is not None else "the sampled model points",
        vsd_note=None if with_vsd else vsd_note,
        time_s=time_s,
        n_pairs=n_pairs,
    )


@dataclass
class _ImageDepths:
    """The depth renders of one image: estimates by index into its detections, instances by index into its labels;
    `pairs` the (estimate, instance) pairs whose bounding spheres' images overlap, the ones VSD renders."""

    pairs: set[tuple[int, int]]
    estimates: dict[int, np.ndarray]
    instances: dict[int, np.ndarray]
    render_s: float


def _render_image(
    image: BopImage, dets: ImageDetections | None, chosen: list, meshes: ObjectMeshes, diameters: np.ndarray
) -> _ImageDepths:
    """All renders VSD needs in one image, in one call (one renderer context): each scored estimate and instance of
    its object whose bounding spheres' images overlap (the other pairs get VSD 1 unrendered, as in bop_toolkit)."""
    pairs = [
        (int(e), int(g))
        for c, ests, instances, _ in chosen
        for e in ests
        for g in instances
        if sphere_projections_overlap(
            diameters[c] / 2, np.asarray(dets.t[e], np.float64), np.asarray(image.t[g], np.float64)
        )
    ]
    est, inst = sorted({e for e, _ in pairs}), sorted({g for _, g in pairs})
    start = time.perf_counter()
    obj_ids = np.concatenate([np.asarray(dets.obj_id)[est] if est else [], np.asarray(image.obj_id)[inst]])
    R = np.concatenate([np.asarray(dets.R)[est] if est else np.zeros((0, 3, 3)), np.asarray(image.R)[inst]])  # noqa: N806
    t = np.concatenate([np.asarray(dets.t)[est] if est else np.zeros((0, 3)), np.asarray(image.t)[inst]])
    depths = (
        meshes.render_depths(image.camera(), obj_ids.astype(np.int64), R, t)
        if len(obj_ids)
        else np.zeros((0, image.height, image.width), np.float32)
    )
    if depths.shape != (len(obj_ids), image.height, image.width):
        raise BopScoreError(f"the depth renderer gave shape {depths.shape} for {len(obj_ids)} poses")
    return _ImageDepths(
        set(pairs),
        dict(zip(est, depths[: len(est)], strict=True)),
        dict(zip(inst, depths[len(est) :], strict=True)),
        time.perf_counter() - start,
    )


def _pair_errors(
    image: BopImage,
    dets: ImageDetections,
    c: int,
    ests: np.ndarray,
    instances: np.ndarray,
    points: np.ndarray,
    symmetry: tuple[np.ndarray, np.ndarray],
    diameter: float,
    depths: _ImageDepths | None,
) -> dict[str, tuple[np.ndarray, float]]:
    """MSSD (m), MSPD (px) and VSD (per tau) of each (estimate, instance) pair of one object, and their seconds."""
    shape = (len(ests), len(instances))
    mssd, mspd = np.full(shape, np.inf), np.zeros(shape)
    vsd = np.ones((*shape, len(VSD_TAUS)))
    seconds = dict.fromkeys(ERRORS, 0.0)
    for a, e in enumerate(ests):
        R_e, t_e = np.asarray(dets.R[e], np.float64), np.asarray(dets.t[e], np.float64)  # noqa: N806
        for b, g in enumerate(instances):
            R_g, t_g = np.asarray(image.R[g], np.float64), np.asarray(image.t[g], np.float64)  # noqa: N806
            start = time.perf_counter()
            # bop_toolkit's shortcut: bounding spheres that do not overlap give an error above every threshold.
            if np.linalg.norm(t_e - t_g) < diameter:
                mssd[a, b] = mssd_error(R_e, t_e, R_g, t_g, points, *symmetry)
            middle = time.perf_counter()
            mspd[a, b] = mspd_error(R_e, t_e, R_g, t_g, image.K, points, *symmetry)
            end = time.perf_counter()
            seconds["mssd"] += middle - start
            seconds["mspd"] += end - middle
            if depths is not None and (int(e), int(g)) in depths.pairs:
                vsd[a, b] = vsd_errors(
                    depths.estimates[int(e)], depths.instances[int(g)], image.depth, image.K, diameter
                )
                seconds["vsd"] += time.perf_counter() - end
    errors = {"mssd": (mssd, seconds["mssd"]), "mspd": (mspd, seconds["mspd"])}
    if depths is not None:
        errors["vsd"] = (vsd, seconds["vsd"])
    return errors


@dataclass(frozen=True)
class BopScoring:
    """BOP's scores beside the AUC tables (`yolopose evaluate`): the meshes (VSD, vertices) and targets, if given."""

    meshes: ObjectMeshes | None = None
    targets: Mapping[tuple[int, int], Mapping[int, int]] | None = None  # read_bop_targets
    report: Callable[[str], None] | None = None  # gets the summary line

    def score(
        self,
        reader: DatasetReader,
        frames: np.ndarray,
        detections: Iterable[ImageDetections],
        out_dir: str | Path | None,
    ) -> BopScores:
        """Score the detections of the frames of `reader` and write bop_table.md / .csv and the metrics.json
        entries into out_dir (None: score only). VSD where the data has depth and the meshes are given."""
        depth = has_depth(reader, int(frames[0]))
        vsd = depth and self.meshes is not None
        if targets := self.targets:
            evaluated = {(int(reader.scene_ids[f]), int(reader.im_ids[f])) for f in frames}
            if not evaluated & set(targets):
                raise BopScoreError(f"the BOP targets name none of the {len(frames)} evaluated images of {reader.root}")
        note = None
        if not depth:
            note = f"VSD needs the test images' depth, which {reader.root} lacks (datagen import-bop --depth)."
        elif self.meshes is None:
            note = "VSD needs the object meshes: --models DIR (a BOP models directory)."
        scores = evaluate_bop(
            bop_images(reader, frames, with_depth=vsd),
            detections,
            reader.objects,
            meshes=self.meshes,
            targets=self.targets,
            vsd=vsd,
            vsd_note=note,
        )
        if out_dir is not None:
            scores.write(out_dir)
        if self.report is not None:
            self.report(scores.summary_line())
        return scores
