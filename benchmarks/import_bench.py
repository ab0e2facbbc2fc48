"""BOP import / export throughput: frames/s and bytes per frame of the resulting shards (medians over repeats).

Input: a generated dataset (640x480, real YCB-V models from ../shared, as rendered by datagen.generate) exported as a
BOP split, so the import reads exactly what a BOP train_synt / train_pbr folder holds (JPEG rgb, depth, masks).

    python benchmarks/import_bench.py --frames 200 --repeats 3 [--work /tmp/import_bench] [--workers 1]

The generated and exported data are kept in --work and reused by later runs.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import time
from pathlib import Path

from datagen.bop import ImportConfig, export_bop, import_bop
from datagen.format.shards import completed_shards
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.objects import load_bop_models

MODELS_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "ycbv" / "models_bop_textured"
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--work", type=Path, default=Path("/tmp/import_bench"))
    args = parser.parse_args()
    obj_ids = [1, 2, 4, 5, 6, 14, 19, 20]
    bop_root = prepare(args.work, args.frames, obj_ids)
    start = time.perf_counter()
    load_bop_models(MODELS_DIR, obj_ids)
    print(
        f"model loading (fixed cost per import and worker, {len(obj_ids)} objects): {time.perf_counter() - start:.2f} s"
    )
    variants = {
        "rgb -> jpeg": {},
        "rgb -> png": {"image_encoding": "png"},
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
