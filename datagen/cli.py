"""The `datagen` command line: parse, validate, call. All work lives in datagen.generate / shards / verify / preview.

Every expected failure (bad models dir, unknown object ids, impossible numbers, unwritable output, a resume with a
different config, an unusable render backend) ends as one `datagen: error: ...` line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from pydantic import ValidationError

from datagen import cli_bop, cli_ycbv
from datagen.format.camera import Camera
from datagen.format.cli import (
    EXIT_BAD_INPUT,
    INPUT_ERRORS,
    OneLineParser,
    format_validation_error,
    int_list,
    load_yaml_mapping,
    one_line,
)
from datagen.format.realism import format_realism, realism_summary
from datagen.format.shards import completed_shards
from datagen.format.summary import dataset_summary, format_summary
from datagen.format.verify import verify_dataset
from datagen.generate import GenerationError, GeneratorConfig, generate_dataset
from datagen.preview import write_contact_sheet
from datagen.render_backend import RenderBackendError

# Bad input (`INPUT_ERRORS`) and the generator's own failures end as one line; anything else keeps its traceback.
ONE_LINE_ERRORS = (*INPUT_ERRORS, RenderBackendError, GenerationError)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="datagen", description="Headless synthetic data generator for YOLOPose (HDF5 shards).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_generate(sub)
    _add_verify(sub)
    _add_info(sub)
    _add_preview(sub)
    cli_bop.register(sub)
    cli_ycbv.register(sub)
    return parser


def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="render a dataset of shards (resumes an interrupted run)")
    p.add_argument("out", type=Path, metavar="OUT", help="dataset directory (created, or resumed)")
    p.add_argument("--config", type=Path, help="YAML file of GeneratorConfig fields; the flags below override it")
    p.add_argument("--objects", help="'builtin' (stand-ins) or a BOP models directory (models_info.json + plys)")
    p.add_argument("--obj-ids", type=int_list, help="comma-separated BOP object ids, e.g. 1,2,5 (default: all)")
    p.add_argument("--sequences", type=int, dest="num_sequences", help="number of sequences (scenes)")
    p.add_argument("--frames-per-sequence", type=int, help="frames rendered along each camera trajectory")
    p.add_argument("--sequences-per-shard", type=int, help="whole sequences per shard file")
    p.add_argument("--width", type=int, help="image width; intrinsics are scaled with it")
    p.add_argument("--height", type=int, help="image height; intrinsics are scaled with it")
    p.add_argument("--seed", type=int, help="dataset seed")
    p.add_argument("--min-visib-fract", type=float, help="instances less visible than this are not labelled")
    p.add_argument("--encoding", choices=["jpeg", "png"], dest="image_encoding", help="image encoding in shards")
    p.add_argument("--jpeg-quality", type=int, help="JPEG quality 1..100")
    p.add_argument("--depth", action=argparse.BooleanOptionalAction, dest="with_depth", help="store depth maps")
    p.add_argument("--masks", action=argparse.BooleanOptionalAction, dest="with_masks", help="store visible masks")
    p.add_argument("--backend", choices=["egl", "osmesa"], help="headless OpenGL backend")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    p.add_argument("--shard-range", type=_shard_range, help="START:STOP, only these shards (e.g. one per array task)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_generate)


def _add_verify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check every shard against the manifest and the shard format")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_verify)


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a dataset: frames, instances, objects, visibility")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--realism", action="store_true", help="add realism statistics (poses, occlusion, clipped pixels)")
    p.add_argument("--compare", type=Path, metavar="OTHER", help="realism statistics of DIR and OTHER side by side")
    p.set_defaults(func=run_info)


def _add_preview(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("preview", help="write a contact sheet of frames with boxes, IBB keypoints and names")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument("--out", type=Path, required=True, help="output image: .png, or .jpg for JPEG")
    p.add_argument("--frames", type=int, default=12, help="number of frames, evenly spread (default 12)")
    p.add_argument("--columns", type=int, default=4, help="grid columns (default 4)")
    p.add_argument("--indices", type=int_list, help="comma-separated frame indices instead of --frames")
    p.set_defaults(func=run_preview)


def _shard_range(text: str) -> range:
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return range(int(start), int(stop))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP (e.g. 0:4), got {text!r}") from None


def generator_config(args: argparse.Namespace) -> GeneratorConfig:
    """YAML config (if any), then every flag that was given, validated as one GeneratorConfig."""
    values = load_yaml_mapping(args.config, "GeneratorConfig fields") if args.config else {}
    flags = ("objects", "obj_ids", "num_sequences", "frames_per_sequence", "sequences_per_shard", "seed",
             "min_visib_fract", "image_encoding", "jpeg_quality", "with_depth", "with_masks", "backend")  # fmt: skip
    values.update({name: getattr(args, name) for name in flags if getattr(args, name) is not None})
    if args.width is not None or args.height is not None:
        camera = Camera.model_validate(values.get("camera", {}))
        width = camera.width if args.width is None else args.width  # 0 is an error, not the default
        height = camera.height if args.height is None else args.height
        camera = camera.scaled(width, height)
        values["camera"] = camera.model_dump()
    return GeneratorConfig.model_validate(values)


def run_generate(args: argparse.Namespace) -> int:
    config = generator_config(args)
    # A batch scheduler's SIGTERM (time limit, preemption) unwinds like Ctrl-C, so no temp shard is left behind.
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        records = generate_dataset(
            config, args.out, shard_range=args.shard_range, workers=args.workers, progress=not args.no_progress
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    frames = sum(r.frames for r in records)
    print(f"{args.out}: {len(records)} shard(s), {frames} frames (of {config.num_shards} shard(s) in the dataset)")
    return 0


class Terminated(BaseException):
    """SIGTERM arrived; a BaseException like KeyboardInterrupt, so no `except Exception` on the way swallows it."""


def _raise_terminated(signum: int, _frame: object) -> NoReturn:
    raise Terminated(signum)


def run_verify(args: argparse.Namespace) -> int:
    # Not a dataset at all is bad input (exit 2); a dataset with bad shards is a verification result (exit 1).
    shards = completed_shards(args.dataset)
    problems = verify_dataset(args.dataset, progress=not args.no_progress)
    for problem in problems:
        print(problem)
    if problems:
        sys.stderr.write(f"datagen: {args.dataset}: {len(problems)} problem(s) found\n")
        return 1
    print(f"{args.dataset}: ok ({len(shards)} shards)")
    return 0


def run_info(args: argparse.Namespace) -> int:
    summary = dataset_summary(args.dataset)
    realism = []
    if args.realism or args.compare:
        realism = [realism_summary(root) for root in (args.dataset, args.compare) if root is not None]
        summary["realism"] = realism
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_summary(summary) + ("\n\n" + format_realism(realism) if realism else ""))
    return 0


def run_preview(args: argparse.Namespace) -> int:
    out = write_contact_sheet(args.dataset, args.out, n_frames=args.frames, columns=args.columns,
                              frame_indices=args.indices)  # fmt: skip
    print(out)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValidationError as err:
        message = format_validation_error(err, "invalid config")
    except ONE_LINE_ERRORS as err:
        message = one_line(err)
    except KeyboardInterrupt:
        sys.stderr.write("datagen: interrupted; run the same command again to resume\n")
        return 128 + signal.SIGINT
    except Terminated:
        sys.stderr.write("datagen: terminated; run the same command again to resume\n")
        return 128 + signal.SIGTERM
    sys.stderr.write(f"datagen: error: {message}\n")
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
