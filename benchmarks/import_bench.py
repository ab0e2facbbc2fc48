"""BOP import / export throughput: frames/s and bytes per frame of the resulting shards (medians over repeats).

Input: a generated dataset (640x480, real YCB-V models from ../shared, as rendered by datagen.generate) exported as a
BOP split, so the import reads exactly what a BOP train_synt / train_pbr folder holds (JPEG rgb, depth, masks).

    python benchmarks/import_bench.py --frames 200 --repeats 3 [--work /tmp/import_bench] [--workers 1]
        [--ycbv-frames 50] [--eval-images 2949] [--skip-bop]

`import-ycbv`: the first --ycbv-frames generated frames written in the native YCB-Video layout (PNG color, depth,
label, meta.mat with the poses in the native model frames, box.txt), imported with depth and masks. Evaluation:
a BOP19 results CSV of --eval-images images (the YCB-V keyframe count, 2949) made from perturbed ground truth (each
image holds one generated frame's instances), scored by `yolopose evaluate RESULTS.csv DATA_DIR`'s code path with the
toolbox's points.xyz and with the sampled points (the per-class AUC difference is printed too).
The generated and exported data are kept in --work and reused by later runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from datagen.bop import ImportConfig, export_bop, import_bop
from datagen.format.objects import YCBV_NAMES
from datagen.format.shards import DatasetReader, Frame, ShardWriter, completed_shards, init_dataset
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.objects import load_bop_models
from datagen.ycbv import YcbvImportConfig, import_ycbv, native_frames
from datagen.ycbv.native import NativeMeta, NativePaths, write_native_frame
from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_results import write_bop_results_csv
from yolopose.evaluate.evaluator import evaluate_results_csv

SHARED_YCBV = Path(__file__).resolve().parents[1].parent / "shared" / "ycbv"
MODELS_DIR = SHARED_YCBV / "models_bop_textured"
FACTOR_DEPTH = 10_000.0
FRAMES_PER_SEQUENCE = 25


def prepare(work: Path, frames: int, obj_ids: list[int]) -> Path:
    """Generate and export the input, or reuse an earlier run's export; returns the BOP root."""
    shards, bop_root = work / "generated", work / "bop"
    if (bop_root / "train_synt").is_dir():
        print(f"reusing {bop_root}")
        return bop_root
    sequences = max(1, frames // FRAMES_PER_SEQUENCE)
    config = GeneratorConfig(
        objects=str(MODELS_DIR),
        obj_ids=obj_ids,
        num_sequences=sequences,
        frames_per_sequence=FRAMES_PER_SEQUENCE,
        sequences_per_shard=4,
        with_depth=True,
        with_masks=True,
    )
    shutil.rmtree(shards, ignore_errors=True)
    start = time.perf_counter()
    generate_dataset(config, shards, progress=False)
    print(f"generate: {sequences * FRAMES_PER_SEQUENCE} frames in {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    summary = export_bop(shards, bop_root, "train_synt", progress=False)
    elapsed = time.perf_counter() - start
    print(
        f"export (rgb, depth, masks): {summary.frames} frames, {elapsed:.2f} s, {summary.frames / elapsed:.1f} frames/s"
    )
    return bop_root


def time_import(
    bop_root: Path, out: Path, obj_ids: list[int], workers: int, **kwargs: object
) -> tuple[float, int, int]:
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    config = ImportConfig(
        dataset_root=bop_root,
        split="train_synt",
        models_dir=MODELS_DIR,
        obj_ids=obj_ids,
        frames_per_shard=100,
        **kwargs,
    )
    summary = import_bop(config, out, workers=workers, progress=False)
    elapsed = time.perf_counter() - start
    size = sum(r.bytes for r in completed_shards(out).values())
    return elapsed, summary.frames, size


def prepare_native(work: Path, frames: int, obj_ids: list[int]) -> Path:
    """The first `frames` generated frames in the native YCB-Video layout (video 0), or an earlier run's."""
    root = work / "ycbv_native"
    if (root / "image_sets" / "bench.txt").is_file():
        print(f"reusing {root}")
        return root
    objects = load_bop_models(MODELS_DIR, obj_ids)
    sources = {
        o.obj_id: (SHARED_YCBV / "models_points_xyz" / o.name / "points.xyz", MODELS_DIR / f"obj_{o.obj_id:06d}.ply")
        for o in objects
    }
    model_frames, cache = native_frames(sources, {o.obj_id: o.mesh for o in objects})
    (work / "native_frames.json").write_text(json.dumps(cache))  # the import's own cache: not timed again
    reader = DatasetReader(work / "generated")
    paths = NativePaths(root)
    lines = []
    for index in range(min(frames, len(reader))):
        frame = reader[index]
        labels = frame.labels
        poses = [
            model_frames[int(i)].pose_from_bop(R, t) for i, R, t in zip(labels.obj_id, labels.R, labels.t, strict=True)
        ]
        label = np.zeros(frame.image.shape[:2], np.uint8)
        for k, obj_id in enumerate(labels.obj_id):
            label[frame.mask_visib == k + 1] = obj_id
        meta = NativeMeta(
            labels.obj_id.astype(np.int64),
            np.array([p[0] for p in poses]),
            np.array([p[1] for p in poses]),
            frame.K,
            FACTOR_DEPTH,
        )
        color = cv2.imencode(".png", cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))[1].tobytes()
        boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in labels.bbox_visib]).reshape(-1, 4)
        write_native_frame(paths.frame("data", 0, index + 1), color, frame.depth, label, meta, boxes)
        lines.append(f"0000/{index + 1:06d}")
    for obj_id in obj_ids:
        folder = root / "models" / YCBV_NAMES[obj_id]
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "points.xyz").write_bytes(sources[obj_id][0].read_bytes())
    (root / "image_sets").mkdir(exist_ok=True)
    (root / "image_sets" / "bench.txt").write_text("\n".join(lines) + "\n")
    return root


def time_import_ycbv(root: Path, out: Path, obj_ids: list[int], workers: int, cache: Path) -> tuple[float, int]:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    if cache.is_file():  # the model frames derived by prepare_native: the import's own cache
        shutil.copy(cache, out / "ycbv_model_frames.json")
    start = time.perf_counter()
    config = YcbvImportConfig(
        dataset_root=root, models_dir=MODELS_DIR, image_set="bench", obj_ids=obj_ids, frames_per_shard=100,
        with_depth=True, with_masks=True,
    )  # fmt: skip
    summary = import_ycbv(config, out, workers=workers, progress=False)
    return time.perf_counter() - start, summary.frames


def prepare_eval(work: Path, source: Path, images: int, points: str, seed: int = 0) -> tuple[Path, Path]:
    """Shards of `images` images (tiny pictures: evaluation reads labels only) whose labels cycle through the
    source's frames, with the source's object set (its points.xyz, or without them: `points` 'sampled'), and a BOP19
    CSV of their ground truth perturbed (~5 mm, ~2 degrees, 10 % of the objects missing), the same for a seed."""
    reader = DatasetReader(source)
    objects = reader.objects if points == "points.xyz" else dataclasses.replace(reader.objects, metric_points=None)
    data_dir = work / f"eval_{images}_{points}"
    csv = data_dir / "perturbed_ycbv-test.csv"
    shutil.rmtree(data_dir, ignore_errors=True)
    init_dataset(data_dir, {"benchmark": "evaluation", "images": images, "points": points})
    rng = np.random.default_rng(seed)
    detections = []
    with ShardWriter(data_dir, 0, objects=objects, source="bench", seed=seed, config={}) as writer:
        for im_id in range(images):
            _, _, _, labels = reader.labels(im_id % len(reader))
            writer.add(Frame(np.zeros((48, 64, 3), np.uint8), np.eye(3), 48, im_id, labels))
            kept = rng.random(len(labels.obj_id)) > 0.1
            noise = Rotation.from_rotvec(rng.normal(0.0, np.radians(2.0), (len(labels.obj_id), 3))).as_matrix()
            detections.append(
                ImageDetections(
                    48,
                    im_id,
                    labels.obj_id[kept],
                    rng.random(int(kept.sum())).astype(np.float32),
                    np.zeros((int(kept.sum()), 4), np.float32),
                    (noise @ labels.R)[kept].astype(np.float32),
                    (labels.t + rng.normal(0.0, 0.005, labels.t.shape))[kept].astype(np.float32),
                    np.zeros((int(kept.sum()), 0, 2), np.float32),
                    0.02,
                )
            )
        writer.commit()
    write_bop_results_csv(csv, detections)
    return data_dir, csv


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--work", type=Path, default=Path("/tmp/import_bench"))
    parser.add_argument("--ycbv-frames", type=int, default=50)
    parser.add_argument("--eval-images", type=int, default=2949)
    parser.add_argument("--skip-bop", action="store_true", help="only the import-ycbv and evaluation figures")
    args = parser.parse_args()
    obj_ids = [1, 2, 4, 5, 6, 14, 19, 20]
    bop_root = prepare(args.work, args.frames, obj_ids)
    native_root = prepare_native(args.work, args.ycbv_frames, obj_ids)
    runs = [
        time_import_ycbv(
            native_root, args.work / "imported_ycbv", obj_ids, args.workers, args.work / "native_frames.json"
        )
        for _ in range(args.repeats)
    ]
    seconds = statistics.median(r[0] for r in runs)
    print(
        f"import-ycbv (color+depth+label -> jpeg, silhouettes rendered) workers={args.workers}: {runs[0][1]} frames, "
        f"median {seconds:.2f} s = {runs[0][1] / seconds:.1f} frames/s"
    )
    results = {}
    for points in ("points.xyz", "sampled"):
        data_dir, csv = prepare_eval(args.work, args.work / "imported_ycbv", args.eval_images, points)
        start = time.perf_counter()
        results[points] = evaluate_results_csv(csv, data_dir, args.work / f"eval_out_{points}", score_threshold=0.0)
        print(
            f"evaluate BOP19 CSV ({args.eval_images} images, {len(results[points].add)} instances, "
            f"points {points}): {time.perf_counter() - start:.1f} s"
        )
    a, b = results["points.xyz"], results["sampled"]
    for key in ("auc_adds", "auc_add_s", "auc_adds_01d", "auc_add_s_01d"):
        diff = np.abs(a.per_class[key] - b.per_class[key])
        print(
            f"per-class |AUC(points.xyz) - AUC(sampled)| {key}: max {np.nanmax(diff):.2f}, mean {np.nanmean(diff):.2f}"
        )
    if args.skip_bop:
        return
    start = time.perf_counter()
    load_bop_models(MODELS_DIR, obj_ids)
    print(
        f"model loading (fixed cost per import and worker, {len(obj_ids)} objects): {time.perf_counter() - start:.2f} s"
    )
    variants = {
        "rgb -> jpeg": {"with_depth": False, "with_masks": False},
        "rgb -> png": {"image_encoding": "png", "with_depth": False, "with_masks": False},
        "rgb+depth+masks -> jpeg": {"with_depth": True, "with_masks": True},
    }
    for name, kwargs in variants.items():
        runs = [
            time_import(bop_root, args.work / "imported", obj_ids, args.workers, **kwargs) for _ in range(args.repeats)
        ]
        seconds = statistics.median(r[0] for r in runs)
        frames, size = runs[0][1], runs[0][2]
        print(
            f"import {name:24s} workers={args.workers}: {frames} frames, median {seconds:.2f} s = "
            f"{frames / seconds:.1f} frames/s, {size / frames / 1024:.1f} KiB/frame"
        )


if __name__ == "__main__":
    main()
