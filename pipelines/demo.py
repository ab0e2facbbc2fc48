"""The end-to-end demo: generate a small dataset -> train the small config for a few minutes -> evaluate -> overlays.

    python -m pipelines.demo --out runs/demo

Writes `data/train`, `data/test` (built-in stand-in objects, generator defaults but few sequences and a 160 x 120
camera), `run/` (checkpoints, metrics.jsonl, tensorboard/), `eval/` (table.md, table.csv, metrics.json,
accuracy_curve.png, results_bop19.csv) and `overlays/` (per-image JSON and PNG: ground truth green, predictions blue).
A CPU-scale model trained for minutes on a few dozen images will not estimate poses well; the demo shows the
pipeline, not the paper's accuracy (docs/training.md for the paper's setting).
"""

import time
from pathlib import Path

from datagen.format.camera import Camera
from datagen.format.cli import OneLineParser
from datagen.generate import GeneratorConfig, generate_dataset
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.evaluator import evaluate_checkpoint, summary_line
from yolopose.predict import predict_path
from yolopose.train.trainer import BEST, LAST, train

SMALL = builtin_config("small")


def generate(out: Path, seed: int, sequences: int, frames: int, obj_ids: list[int]) -> Path:
    config = GeneratorConfig(
        obj_ids=obj_ids,
        num_sequences=sequences,
        frames_per_sequence=frames,
        sequences_per_shard=sequences,
        seed=seed,
        camera=Camera().scaled(160, 120),
    )
    generate_dataset(config, out, progress=False)  # resumes: a rerun skips finished shards
    return out


def main() -> None:
    parser = OneLineParser(
        prog="pipelines.demo", description="generate -> train (small config) -> evaluate -> overlays"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[1, 2, 3, 4, 5], help="built-in stand-in ids")
    parser.add_argument("--sequences", type=int, default=6, help="training sequences")
    parser.add_argument("--frames", type=int, default=8, help="frames per sequence")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--score-threshold", type=float, default=0.5, help="for the evaluation")
    # A model trained for minutes is rarely confident: the overlays show what it predicts at a lower threshold.
    parser.add_argument("--overlay-threshold", type=float, default=0.3, help="for the overlays")
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides of the small config")
    args = parser.parse_args()

    start = time.monotonic()
    train_dir = generate(args.out / "data" / "train", 0, args.sequences, args.frames, args.obj_ids)
    test_dir = generate(args.out / "data" / "test", 1, 2, args.frames, args.obj_ids)
    print(f"data ready after {time.monotonic() - start:.0f} s: {train_dir}, {test_dir}", flush=True)

    overrides = [
        f"data.sources.0.path={train_dir}",
        f"val.data.sources=[{{path: {test_dir}}}]",
        "val.data.input_size=[96,128]",
        f"schedule.epochs={args.epochs}",
        f"schedule.lr_drop_epochs=[{max(1, args.epochs * 3 // 4)}]",
        f"run.dir={args.out / 'run'}",
        *args.overrides,
    ]
    train(load_train_config(SMALL, overrides))
    run_dir = args.out / "run"
    checkpoint = run_dir / BEST if (run_dir / BEST).is_file() else run_dir / LAST
    print(f"trained after {(time.monotonic() - start) / 60:.1f} min; evaluating {checkpoint}", flush=True)

    eval_dir = args.out / "eval"
    result = evaluate_checkpoint(checkpoint, test_dir, eval_dir, workers=0, score_threshold=args.score_threshold)
    predict_path(checkpoint, test_dir, args.out / "overlays", max_frames=6, score_threshold=args.overlay_threshold)
    print(result.to_markdown())
    print(summary_line(result))
    print(f"done in {(time.monotonic() - start) / 60:.1f} min: {args.out / 'eval'}, {args.out / 'overlays'}")


if __name__ == "__main__":
    main()
