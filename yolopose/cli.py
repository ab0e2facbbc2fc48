"""`yolopose`: train, evaluate, predict, export. Thin: parse, validate, call; usage in docs/training.md.

Bad input (a config field, a missing file, a checkpoint that is not one) prints one line `yolopose: error: ...` and
exits with status 2 before anything is written. Under torchrun every process runs this same command.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from datagen.format.cli import EXIT_BAD_INPUT, INPUT_ERRORS, OneLineParser, add_no_verify_checksums, one_line
from datagen.format.shards import DatasetReader
from yolopose.config import BUILTIN_CONFIG_DIR, load_config_tree, load_train_config, validate_train_config
from yolopose.evaluate.bop_scores import BopScoring, ObjectMeshes, read_bop_targets
from yolopose.evaluate.evaluator import evaluate_checkpoint, evaluate_results_csv, summary_line
from yolopose.evaluate.intervals import intervals_text
from yolopose.export import export_checkpoint
from yolopose.predict import predict_path
from yolopose.train.trainer import TrainingError, train

EXIT_TRAINING_FAILED = 1


BUILTIN_CONFIGS_EPILOG = "the built-in configs, listed when the help is shown"


class _BuiltinConfigsHelp(argparse.RawDescriptionHelpFormatter):
    """`train --help`: its epilog lists the built-in configs, loaded only when the help is printed, not for every
    command."""

    def add_text(self, text: str | None) -> None:
        super().add_text(builtin_configs_text() if text is BUILTIN_CONFIGS_EPILOG else text)


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="yolopose", description="YOLOPose V2: train, evaluate, predict, export.")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser(
        "train",
        help="train (or resume) a run from a YAML config",
        epilog=BUILTIN_CONFIGS_EPILOG,
        formatter_class=_BuiltinConfigsHelp,
    )
    train.add_argument("config", type=Path, help="YAML file, or a built-in config name (listed below)")
    train.add_argument("overrides", nargs="*", help="dotted.key=value, e.g. optim.lr=2e-4 run.dir=runs/x")
    train.add_argument("--resume", type=Path, help="checkpoint to resume (default: RUN_DIR/last.pt if it exists)")

    evaluate = commands.add_parser("evaluate", help="AUC tables, cardinality error, ms/frame and BOP CSV")
    evaluate.add_argument("checkpoint", type=Path, help="a checkpoint (.pt), or any method's BOP19 results CSV (.csv)")
    evaluate.add_argument("data_dir", type=Path, help="dataset directory of shards")
    evaluate.add_argument("--out", type=Path, required=True, help="output directory")
    evaluate.add_argument("--score-threshold", type=float, default=0.5,
                          help="the detections the cardinality error counts (score >= it; default 0.5); the AUCs "
                               "and the BOP CSV take every detection, so evaluating the CSV gives the same "
                               "table")  # fmt: skip
    evaluate.add_argument("--batch-size", type=int, default=1, help="1 gives the paper's ms/frame")
    evaluate.add_argument("--workers", type=int, default=2)
    evaluate.add_argument("--max-frames", type=int, help="an evenly spaced subset of the frames")
    evaluate.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    add_no_verify_checksums(evaluate)
    evaluate.add_argument("--models", type=Path,
                          help="BOP models directory of the data's objects (or 'builtin'): BOP's VSD from depth "
                               "renders (data with depth) and MSSD / MSPD over the mesh vertices")  # fmt: skip
    evaluate.add_argument("--bop-targets", type=Path,
                          help="BOP targets file (test_targets_bop19.json) for BOP's AR (default: each image's "
                               "instances with visib_fract >= 0.1)")  # fmt: skip
    evaluate.add_argument("--ignore-unknown-rows", action="store_true",
                          help="results CSV: skip (and count) rows of images or objects not in the data instead of "
                               "refusing them")  # fmt: skip

    predict = commands.add_parser("predict", help="per-image JSON detections and overlay PNGs")
    predict.add_argument("checkpoint", type=Path)
    predict.add_argument("input", type=Path, help="dataset directory of shards, an image file or a folder of images")
    predict.add_argument("--out", type=Path, required=True, help="output directory")
    predict.add_argument("--camera", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                         help="intrinsics of plain image files (shards carry their own)")  # fmt: skip
    predict.add_argument("--score-threshold", type=float, default=0.5,
                         help="the detections drawn and written to JSON: score >= it (default 0.5)")  # fmt: skip
    predict.add_argument("--max-frames", type=int, help="shards: an evenly spaced subset of the frames")
    predict.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    add_no_verify_checksums(predict)

    export = commands.add_parser(
        "export",
        help="ONNX export with its metadata (obj ids, names, input size, keypoints), checked against PyTorch with "
        "onnxruntime (docs/training.md, Export)",
    )
    export.add_argument("checkpoint", type=Path)
    export.add_argument("output", type=Path, help="OUT.onnx")
    export.add_argument("--opset", type=int, default=17)
    export.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    return parser


def builtin_configs_text() -> str:
    """`train --help`'s list of the built-in configs, one line each, read from yolopose/configs/ (never stale)."""
    lines = ["built-in configs (yolopose/configs/NAME.yaml):"]
    for path in sorted(BUILTIN_CONFIG_DIR.glob("*.yaml")):
        config = validate_train_config(load_config_tree(path), str(path))
        first = path.read_text(encoding="utf-8").splitlines()[0].lstrip("# ")
        purpose = first.split(" (")[0].split(":")[0]  # the first comment line's opening words
        model, (h, w) = config.model, config.model.input_size
        lines.append(
            f"  {path.stem:6} {purpose}: {model.backbone}, {h} x {w} input, {model.enc_layers} + {model.dec_layers} "
            f"layers, d {model.hidden_dim}, batch {config.loader.batch_size}, {config.schedule.epochs} epochs, "
            f"device {config.run.device}"
        )
    return "\n".join(lines)


def _train(args: argparse.Namespace) -> int:
    config = load_train_config(args.config, args.overrides)
    if args.resume is not None and not args.resume.is_file():
        raise FileNotFoundError(f"--resume {args.resume} does not exist")
    result = train(config, resume=args.resume)
    if os.environ.get("RANK", "0") == "0":  # under torchrun: one summary, not one per process
        state = "preempted" if result.preempted else "finished"
        # Epochs from 1, as the progress bar and lines number them; progress.epoch is the count of finished ones.
        done, epochs = result.progress, config.schedule.end_epoch()
        where = f"in epoch {done.epoch + 1}/{epochs}" if done.batch else f"after epoch {done.epoch}/{epochs}"
        print(f"{state} {where}, step {done.step}; checkpoints in {result.run_dir}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    _check_positive(batch_size=args.batch_size, max_frames=args.max_frames)
    _check_threshold(args.score_threshold)
    paths = (args.checkpoint, args.data_dir, args.out)
    scoring = {
        "score_threshold": args.score_threshold,
        "max_frames": args.max_frames,
        "verify_checksums": args.verify_checksums,
    }
    bop_lines: list[str] = []
    targets = None
    reader = (
        None
        if args.bop_targets is None and args.models is None
        else DatasetReader(args.data_dir, verify_checksums=False)
    )
    if args.bop_targets is not None:  # checked against the data before anything is written
        targets = read_bop_targets(args.bop_targets, reader)
    with _object_meshes(args.models, reader) as meshes:
        scoring["bop"] = BopScoring(meshes, targets, report=bop_lines.append)
        if args.checkpoint.suffix.lower() == ".csv":  # another method's poses: nothing to run, only to score
            unknown = args.ignore_unknown_rows
            result = evaluate_results_csv(*paths, **scoring, ignore_unknown_rows=unknown, report=print)
        elif args.ignore_unknown_rows:
            raise ValueError("--ignore-unknown-rows applies to a results CSV, not to a checkpoint")
        else:
            result = evaluate_checkpoint(
                *paths, **scoring, batch_size=args.batch_size, workers=args.workers, device=args.device
            )
    print(summary_line(result))
    print(intervals_text(result.intervals, result.n_scenes))
    print(*bop_lines, sep="\n")
    print(f"wrote {', '.join(sorted(p.name for p in args.out.iterdir()))} into {args.out}")
    return 0


@contextlib.contextmanager
def _object_meshes(models: Path | None, reader: DatasetReader | None) -> Iterator[ObjectMeshes | None]:
    """--models: the data's meshes for BOP's VSD. The one place the yolopose command reaches the renderer
    (datagen.rendering.pose_render), imported only when the flag is given (docs/architecture.md)."""
    if models is None:
        yield None
        return
    from datagen.rendering.backend import RenderBackendError
    from datagen.rendering.pose_render import ObjectMeshes as Meshes

    try:
        with Meshes.of(models, reader.objects, f"the data {reader.root}") as meshes:
            yield meshes
    except RenderBackendError as err:
        raise OSError(f"--models {models}: {err}") from None


def _predict(args: argparse.Namespace) -> int:
    _check_positive(max_frames=args.max_frames)
    _check_threshold(args.score_threshold)
    written = predict_path(
        args.checkpoint,
        args.input,
        args.out,
        camera=args.camera,
        score_threshold=args.score_threshold,
        max_frames=args.max_frames,
        device=args.device,
        verify_checksums=args.verify_checksums,
    )
    print(f"wrote detections and overlays of {written} images to {args.out}")
    return 0


def _export(args: argparse.Namespace) -> int:
    report = export_checkpoint(args.checkpoint, args.output, opset=args.opset, check=not args.no_check)
    print(report)
    return 0


def _check_positive(**values: int | None) -> None:
    for name, value in values.items():
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {value}")


def _check_threshold(value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"--score-threshold must be within 0..1, got {value}")


COMMANDS = {"train": _train, "evaluate": _evaluate, "predict": _predict, "export": _export}


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except TrainingError as err:
        print(f"yolopose: error: {one_line(err)}", file=sys.stderr)
        return EXIT_TRAINING_FAILED
    except INPUT_ERRORS as err:
        print(f"yolopose: error: {one_line(err)}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
