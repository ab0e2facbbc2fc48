"""The main job: generate sequences -> train the CPU recipe -> evaluate on held-out sequences -> curve and overlays.

    python -m pipelines.demo --out runs/demo            # 4 to 6 minutes on a 2-core CPU (27-36 img/s)
    python -m pipelines.demo --out runs/demo --scale 3  # 3x the sequences and epochs, for users with more time
    python -m pipelines.demo --out runs/demo_seed1 run.seed=1   # another training seed, the same data

Built-in stand-in objects (no downloads), the recipe of docs/training.md ("A CPU recipe that generalizes"): training
and held-out sequences come from different seeds, so the table measures frames the model has never seen; the held-out
set is 32 short sequences, and the table gives 95 % bootstrap intervals over them (yolopose.evaluate.intervals). Writes
`data/train`, `data/test`, `run/` (checkpoints, metrics.jsonl, learning_curve.png, tensorboard/), `eval/` (table.md,
table.csv, metrics.json, accuracy_curve.png, instances.csv, images.csv, BOP CSV) and `overlays/` (ground truth
green, predictions blue). Rerunning the same command resumes: finished data and epochs are kept.
"""

import time
from pathlib import Path

from datagen.format.cli import OneLineParser
from pipelines.recipe import (
    HELD_OUT_FRAMES,
    HELD_OUT_SEQUENCES,
    TRAIN_SEED,
    RecipeData,
    generate_held_out,
    generate_recipe_data,
)
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.evaluator import evaluate_checkpoint, summary_line
from yolopose.predict import predict_path
from yolopose.train.trainer import LAST, LEARNING_CURVE, train

CPU = builtin_config("cpu")


def _step(start: float, text: str) -> None:
    print(f"[{(time.monotonic() - start) / 60:4.1f} min] {text}", flush=True)


def main() -> None:
    parser = OneLineParser(prog="pipelines.demo", description="generate -> train (CPU recipe) -> evaluate held-out")
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[1, 2, 3, 4, 5], help="built-in stand-in ids")
    parser.add_argument("--sequences", type=int, default=40, help="training sequences (x --scale)")
    parser.add_argument("--test-sequences", type=int, default=HELD_OUT_SEQUENCES,
                        help=f"held-out sequences of {HELD_OUT_FRAMES} frames (another seed)")  # fmt: skip
    parser.add_argument("--epochs", type=int, default=10, help="training epochs (x --scale)")
    parser.add_argument("--scale", type=int, default=1, help="multiply sequences and epochs: longer, better runs")
    parser.add_argument("--workers", type=int, default=2, help="generator processes")
    parser.add_argument("--score-threshold", type=float, default=0.5, help="cardinality error and overlays")
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides of the cpu config")
    args = parser.parse_args()
    if args.scale < 1 or args.sequences < 1 or args.epochs < 1:
        parser.error("--scale, --sequences and --epochs must be >= 1")

    start = time.monotonic()
    recipe = RecipeData(obj_ids=args.obj_ids)
    train_dir, test_dir, run_dir = args.out / "data" / "train", args.out / "data" / "test", args.out / "run"
    sequences, epochs = args.sequences * args.scale, args.epochs * args.scale
    eval_every = max(1, epochs // 4)
    _step(start, f"generating {sequences} training sequences x {recipe.frames_per_sequence} frames -> {train_dir}")
    generate_recipe_data(recipe, train_dir, sequences, TRAIN_SEED, workers=args.workers)
    _step(start, f"generating {args.test_sequences} held-out sequences x {HELD_OUT_FRAMES} frames -> {test_dir}")
    generate_held_out(recipe, test_dir, args.test_sequences, workers=args.workers)

    overrides = [
        f"data.sources.0.path={train_dir}",
        f"val.data.sources.0.path={test_dir}",
        f"val.score_threshold={args.score_threshold}",
        f"schedule.epochs={epochs}",
        f"schedule.lr_drop_epochs=[{max(1, epochs * 5 // 6)}]",
        f"schedule.eval_every={eval_every}",
        f"run.dir={run_dir}",
        "run.progress=true",
        *args.overrides,
    ]
    _step(start, f"training the cpu config for {epochs} epochs, held-out evaluation every {eval_every}")
    result = train(load_train_config(CPU, overrides))
    if result.preempted:
        _step(start, "stopped; run the same command again to continue")
        return

    _step(start, f"evaluating {run_dir / LAST} on the held-out sequences")
    eval_dir = args.out / "eval"
    evaluation = evaluate_checkpoint(run_dir / LAST, test_dir, eval_dir, score_threshold=args.score_threshold)
    overlays = args.out / "overlays"
    predict_path(run_dir / LAST, test_dir, overlays, max_frames=8, score_threshold=args.score_threshold)
    print(evaluation.to_markdown())
    print(f"held-out: {summary_line(evaluation)}")
    _step(
        start,
        f"done: table {eval_dir / 'table.md'}, learning curve {run_dir / LEARNING_CURVE}, overlays {overlays}/",
    )


if __name__ == "__main__":
    main()
