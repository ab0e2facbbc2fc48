"""How a dataset looks, for comparing synthetic with real data (`datagen info SYNTH --compare REAL`).

Everything is computed from what every shard holds, generated or imported: the labels (visib_fract, R, t), the
object set's model points (1500 surface points per object, in the shard's object metadata) and the images; no mesh
and no world frame is needed:
- the table plane of a frame is estimated from the poses: among the instances' model axes (+-x, +-y, +-z in the
  camera frame), the direction under which most instances share the lowest support height (their lowest model point
  within `TABLE_TOLERANCE` of the lowest of all), ties broken toward the camera's up (-y); the camera must be above
  the plane. Instances whose lowest point is higher rest on something else: **stacked**;
- **upright**: the object's model z axis within `UPRIGHT_DEG` of the table normal, either way up (BOP YCB-V models
  are z-up: the natural base is the -z face, as the generator's pose prior uses; a box on its top, or a clamp on its
  other flat side, stands too);
- **touching**: two instances whose model points come within `TOUCH_DISTANCE` (about half the point spacing of the
  1500-point samples plus 2 mm, so surfaces closer than ~5 mm count);
- **camera**: distance from the camera to the mean of the instances' centres, elevation of the camera above the table
  plane seen from there;
- **clipped pixels**: pixels with a channel at 255 (`codecs.clipped_fraction`), over a sample of decoded images;
- **brightness**: each sampled image's mean luma (Rec. 601 weights, 0-255), p10/p50/p90 over the images.
Frames are subsampled evenly (`max_frames`, `max_images`), so the cost stays bounded on large datasets.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from datagen.format.codecs import clipped_fraction, mean_luma
from datagen.format.geometry import transform_points
from datagen.format.objects import ObjectSetMeta
from datagen.format.shards import DatasetReader, FrameLabels

TABLE_TOLERANCE = 0.01  # metres
UPRIGHT_DEG = 20.0
TOUCH_DISTANCE = 0.006  # metres between sampled surface points
OCCLUDED_BELOW = 0.9  # visib_fract below this: occluded by more than 10 %
_SUPPORT_POINTS = 300  # model points used for support heights (of the 1500 stored)


def _evenly(count: int, limit: int) -> np.ndarray:
    return (
        np.unique(np.linspace(0, count - 1, num=min(count, limit)).round().astype(int)) if count else np.zeros(0, int)
    )


def table_normal(labels: FrameLabels, points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """(unit table normal in the camera frame, per-instance height of the lowest point above the table) or None
    when no candidate puts the camera above the table. `points[k]` are instance k's model points (object frame)."""
    if len(labels) == 0:
        return None
    world = [transform_points(p, r, t) for p, r, t in zip(points, labels.R, labels.t, strict=True)]
    candidates = np.concatenate([np.concatenate([r.T, -r.T]) for r in labels.R.astype(np.float64)])  # rows: axes
    best, best_key = None, None
    for n in candidates:
        support = np.array([float((w @ n).min()) for w in world])
        height = support.min()
        if height >= 0:  # the camera (the origin) must be above the table plane n . x = height
            continue
        resting = support - height < TABLE_TOLERANCE
        key = (int(resting.sum()), float(-n[1]))
        if best_key is None or key > best_key:
            best, best_key = (n, support - height), key
    return best


def _frame_geometry(labels: FrameLabels, meta: ObjectSetMeta, index: dict[int, int]) -> dict | None:
    support_points = [
        meta.model_points[index[int(i)]][:: len(meta.model_points[0]) // _SUPPORT_POINTS] for i in labels.obj_id
    ]
    found = table_normal(labels, [p.astype(np.float64) for p in support_points])
    if found is None:
        return None
    normal, heights = found
    up_axes = labels.R[:, :, 2].astype(np.float64)  # model +z in the camera frame
    upright = np.abs(up_axes @ normal) >= math.cos(math.radians(UPRIGHT_DEG))
    full = [
        transform_points(meta.model_points[index[int(i)]], r, t)
        for i, r, t in zip(labels.obj_id, labels.R, labels.t, strict=True)
    ]
    trees = [cKDTree(p) for p in full]
    touching = np.zeros(len(labels), bool)
    for a in range(len(labels)):
        for b in range(a):
            if trees[a].sparse_distance_matrix(trees[b], TOUCH_DISTANCE, output_type="ndarray").size:
                touching[a] = touching[b] = True
    centre = labels.t.astype(np.float64).mean(axis=0)
    distance = float(np.linalg.norm(centre))
    elevation = math.degrees(math.asin(float(np.clip(normal @ (-centre) / distance, -1.0, 1.0))))
    return {
        "upright": upright,
        "stacked": heights >= TABLE_TOLERANCE,
        "touching": touching,
        "distance": distance,
        "elevation": elevation,
    }


def _fraction(values: list[bool] | np.ndarray) -> float | None:
    values = np.asarray(values, bool)
    return float(values.mean()) if values.size else None


def _stats(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values)
    return {"mean": float(a.mean()), "p10": float(np.percentile(a, 10)), "p50": float(np.median(a)),
            "p90": float(np.percentile(a, 90)), "min": float(a.min()), "max": float(a.max())}  # fmt: skip


def realism_summary(
    root: Path, *, max_frames: int = 1000, max_images: int = 100, verify_checksums: bool = True
) -> dict:
    """The realism statistics of the dataset at `root` (JSON-serialisable)."""
    with DatasetReader(Path(root), verify_checksums=verify_checksums) as reader:
        meta = reader.objects
        index = {int(i): k for k, i in enumerate(meta.obj_ids.tolist())}
        names = dict(zip(meta.obj_ids.tolist(), meta.names, strict=True))
        visib, per_frame, upright, stacked, touching, distance, elevation = [], [], {}, [], [], [], []
        frames = _evenly(len(reader), max_frames)
        for i in frames:
            labels = reader.labels(int(i))[3]
            visib.extend(labels.visib_fract.tolist())
            per_frame.append(len(labels))
            geometry = _frame_geometry(labels, meta, index) if len(labels) else None
            if geometry is None:
                continue
            for obj_id, up in zip(labels.obj_id.tolist(), geometry["upright"].tolist(), strict=True):
                upright.setdefault(names[obj_id], []).append(up)
            stacked.extend(geometry["stacked"].tolist())
            touching.extend(geometry["touching"].tolist())
            distance.append(geometry["distance"])
            elevation.append(geometry["elevation"])
        clipped, brightness = [], []
        for i in _evenly(len(reader), max_images):
            image = reader[int(i)].image
            clipped.append(clipped_fraction(image))
            brightness.append(mean_luma(image))
    counts, edges = np.histogram(visib, bins=10, range=(0.0, 1.0))
    objects_hist = np.bincount(np.asarray(per_frame, int)) if per_frame else np.zeros(0, int)
    return {
        "root": str(root),
        "frames_sampled": int(len(frames)),
        "images_sampled": len(clipped),
        "visib_fract_histogram": {"bin_edges": edges.tolist(), "counts": counts.tolist()},
        "visib_fract_mean": float(np.mean(visib)) if visib else None,
        "occluded_over_10pct": _fraction(np.asarray(visib) < OCCLUDED_BELOW),
        "objects_per_frame": {
            "mean": float(np.mean(per_frame)) if per_frame else None,
            "histogram": objects_hist.tolist(),
        },  # fmt: skip
        "upright_fraction": float(np.mean([u for v in upright.values() for u in v])) if upright else None,
        "upright_per_object": {name: float(np.mean(v)) for name, v in sorted(upright.items())},
        "stacked_fraction": _fraction(stacked),
        "touching_fraction": _fraction(touching),
        "clipped_pixel_fraction": float(np.mean(clipped)) if clipped else None,
        "brightness": _stats(brightness),
        "camera_distance_m": _stats(distance),
        "camera_elevation_deg": _stats(elevation),
    }


def format_realism(summaries: list[dict]) -> str:
    """One column per dataset (e.g. synthetic, real), one row per statistic."""
    width = 18

    def cell(value: object) -> str:
        if value is None:
            return "-".rjust(width)
        if isinstance(value, dict):
            digits = 1 if value["p90"] >= 10 else 2
            return f"{value['p10']:.{digits}f}/{value['p50']:.{digits}f}/{value['p90']:.{digits}f}".rjust(width)
        return (f"{value:.3f}" if isinstance(value, float) else str(value)).rjust(width)

    # Units in the labels: "share" is a fraction of the instances (of the pixels, for clipped pixels), 0-1.
    rows = [
        ("frames sampled", "frames_sampled"),
        ("visib_fract mean (0-1)", "visib_fract_mean"),
        ("occluded > 10 % (share)", "occluded_over_10pct"),
        ("upright (share)", "upright_fraction"),
        ("stacked (share)", "stacked_fraction"),
        ("touching (share)", "touching_fraction"),
        ("clipped pixels (share)", "clipped_pixel_fraction"),
        ("brightness luma 0-255 p10/50/90", "brightness"),
        ("cam distance m p10/50/90", "camera_distance_m"),
        ("elevation deg p10/50/90", "camera_elevation_deg"),
    ]
    label = 32
    lines = ["realism".ljust(label) + "".join(Path(s["root"]).name[:width].rjust(width) for s in summaries)]
    lines += [name.ljust(label) + "".join(cell(s[key]) for s in summaries) for name, key in rows]
    lines.append(
        "objects per frame (mean)".ljust(label) + "".join(cell(s["objects_per_frame"]["mean"]) for s in summaries)
    )
    lines.append("visib_fract histogram (share of instances per bin):")
    edges = summaries[0]["visib_fract_histogram"]["bin_edges"]
    totals = [max(sum(s["visib_fract_histogram"]["counts"]), 1) for s in summaries]
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        values = [s["visib_fract_histogram"]["counts"][k] / total for s, total in zip(summaries, totals, strict=True)]
        lines.append(f"  {lo:.1f}-{hi:.1f}".ljust(label) + "".join(f"{v:.3f}".rjust(width) for v in values))
    lines.append("upright per object (share):")
    names = sorted({name for s in summaries for name in s["upright_per_object"]})
    for name in names:
        lines.append(f"  {name}".ljust(label) + "".join(cell(s["upright_per_object"].get(name)) for s in summaries))
    return "\n".join(lines)
