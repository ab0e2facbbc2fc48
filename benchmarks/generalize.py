"""Train on generated sequences of real YCB-V objects and evaluate on held-out sequences along the way (CPU recipe).

The held-out sequences share the objects but not the seed: other arrangements, lights and camera paths. Training
uses `yolopose/configs/cpu.yaml`; the trainer evaluates on the held-out set every --eval-every epochs (metrics.jsonl),
and this script turns those records into the curve (minutes since the start, data generation included; epoch;
loss; held-out class-mean AUC ADD-S and AUC ADD(-S); cardinality error), printed and written as curve.json and
curve.png. The final checkpoint is evaluated into OUT/eval (tables, accuracy curves, BOP CSV).

    python -m benchmarks.generalize --out runs/generalize
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from datagen.format.atomic import write_text_atomic
from pipelines.recipe import HELD_OUT_SEED, TRAIN_SEED, RecipeData, generate_recipe_data
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.evaluator import evaluate_checkpoint, summary_line
from yolopose.train.logger import learning_curve, plot_learning_curve
from yolopose.train.trainer import LAST, train

ROOT = Path(__file__).resolve().parents[1]
CPU = builtin_config("cpu")
SHARED = ROOT.parent / "shared"
MODELS = SHARED / "ycbv" / "models_bop_textured"


def overrides(train_dir: Path, test_dir: Path, run_dir: Path, args: argparse.Namespace) -> list[str]:
    return [
        f"data.sources.0.path={train_dir}",
        f"val.data.sources=[{{path: {test_dir}}}]",
        f"schedule.epochs={args.epochs}",
        f"schedule.eval_every={args.eval_every}",
        f"run.dir={run_dir}",
        *args.overrides,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "generalize")
    parser.add_argument("--models", type=Path, default=MODELS)
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[2, 3, 5, 10, 12])
    parser.add_argument("--sequences", type=int, default=40, help="training sequences")
    parser.add_argument("--test-sequences", type=int, default=4, help="held-out sequences (another seed)")
    recipe = RecipeData()
    parser.add_argument("--frames", type=int, default=recipe.frames_per_sequence, help="frames per sequence")
    parser.add_argument("--width", type=int, default=recipe.width, help="render width (the cpu config's input)")
    parser.add_argument("--height", type=int, default=recipe.height)
    parser.add_argument("--objects-per-scene", type=int, nargs=2, default=list(recipe.objects_per_scene))
    parser.add_argument("--camera-distance", type=float, nargs=2, default=list(recipe.camera_distance), help="m")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--eval-every", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="generator processes")
    # A wall-time benchmark, meant for an idle machine: there two threads train at 17 to 23 img/s (72 x 96, batch 8)
    # against 11 for one. Beside another training or a test suite a second thread stalls whenever the other waits
    # (2 img/s measured): pass --threads 1 on a shared machine.
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (1 on a shared machine)")
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides of the cpu config")
    args = parser.parse_args()

    if not args.models.is_dir():
        print(f"skipped: no YCB-V models at {args.models} (the shared directory is absent)")
        return
    torch.set_num_threads(args.threads)
    recipe = RecipeData(
        objects=str(args.models),
        obj_ids=args.obj_ids,
        frames_per_sequence=args.frames,
        width=args.width,
        height=args.height,
        objects_per_scene=tuple(args.objects_per_scene),
        camera_distance=tuple(args.camera_distance),
    )
    data_seconds = generate_recipe_data(
        recipe, args.out / "data" / "train", args.sequences, TRAIN_SEED, workers=args.workers, progress=False
    )
    data_seconds += generate_recipe_data(
        recipe, args.out / "data" / "test", args.test_sequences, HELD_OUT_SEED, workers=args.workers, progress=False
    )
    print(f"data generated in {data_seconds / 60:.1f} min", flush=True)

    run_dir = args.out / "run"
    if (run_dir / "metrics.jsonl").is_file():
        sys.exit(f"{run_dir} holds a run already: remove it (the data may stay) to measure a fresh one")
    train_dir, test_dir = args.out / "data" / "train", args.out / "data" / "test"
    config = load_train_config(CPU, overrides(train_dir, test_dir, run_dir, args))
    train_start = time.time()  # the clock of the metrics.jsonl records
    result = train(config)
    if result.preempted:
        print(
            f"preempted at epoch {result.progress.epoch}: a resumed run would not measure one run's wall time; "
            f"remove {run_dir} and rerun"
        )
        return

    curve = learning_curve(run_dir / "metrics.jsonl", start_time=train_start, offset_minutes=data_seconds / 60)
    print("minutes  epoch  loss      AUC_ADD-S  AUC_ADD(-S)  card_err")
    for row in curve:
        print(
            f"{row['minutes']:7.1f}  {row['epoch']:5d}  {row['loss']:8.3f}  {row['auc_adds']:9.1f}  "
            f"{row['auc_add_s']:11.1f}  {row['cardinality_error']:8.2f}"
        )
    write_text_atomic(args.out / "curve.json", json.dumps(curve, indent=1) + "\n")
    plot_learning_curve(curve, args.out / "curve.png")
    final = evaluate_checkpoint(
        run_dir / LAST, test_dir, args.out / "eval", score_threshold=config.val.score_threshold, device="cpu"
    )
    print(f"final (last.pt) on the held-out sequences: {summary_line(final)}", file=sys.stderr)


if __name__ == "__main__":
    main()
