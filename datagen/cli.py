"""The `datagen` command line: parse, validate, call. All work lives in datagen.generate / shards / verify / preview.

Every expected failure (bad models dir, unknown object ids, impossible numbers, unwritable output, a resume with a
different config, an unusable render backend) ends as one `datagen: error: ...` line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from pydantic import BaseModel, ValidationError

from datagen import cli_bop, cli_ycbv
from datagen.bop import ImportConfig
from datagen.format.camera import Camera
from datagen.format.cli import (
    EXIT_BAD_INPUT,
    INPUT_ERRORS,
    ConfigError,
    OneLineParser,
    add_no_verify_checksums,
    format_validation_error,
    int_list,
    load_yaml_mapping,
    one_line,
)
from datagen.format.realism import format_realism, realism_summary
from datagen.format.shards import MANIFEST_NAME, dataset_config
from datagen.format.summary import dataset_summary, format_summary
from datagen.format.verify import index_ranges, read_listing, verify_dataset
from datagen.generate import GenerationError, GeneratorConfig, generate_dataset
from datagen.preview import write_contact_sheet
from datagen.rendering.backend import RenderBackendError
from datagen.ycbv import YcbvImportConfig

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
    p = sub.add_parser(
        "generate",
        help="render a dataset of shards (resumes an interrupted run)",
        description="Render a dataset of shards. Flags override the --config file; the defaults shown are those of "
        "a dataset made without either. Rerun on an existing OUT with no config flags to resume or complete it "
        "with the config its manifest holds.",
    )
    p.add_argument("out", type=Path, metavar="OUT", help="dataset directory (created, or resumed)")
    p.add_argument("--config", type=Path, help="YAML file of GeneratorConfig fields (default: none)")
    p.add_argument("--objects", help=_generator_help("'builtin' (stand-ins) or a BOP models directory", "objects"))
    p.add_argument("--obj-ids", type=int_list, help="comma-separated BOP object ids, e.g. 1,2,5 (default: all)")
    p.add_argument(
        "--sequences",
        type=int,
        dest="num_sequences",
        help=_generator_help("number of sequences (scenes)", "num_sequences"),
    )
    p.add_argument(
        "--frames-per-sequence",
        type=int,
        help=_generator_help("frames along each camera trajectory", "frames_per_sequence"),
    )
    p.add_argument(
        "--sequences-per-shard", type=int, help=_generator_help("whole sequences per shard file", "sequences_per_shard")
    )
    camera = Camera()
    p.add_argument("--width", type=int, help=f"image width; intrinsics are scaled with it (default: {camera.width})")
    p.add_argument("--height", type=int, help=f"image height; intrinsics are scaled with it (default: {camera.height})")
    p.add_argument("--seed", type=int, help=_generator_help("dataset seed", "seed"))
    p.add_argument(
        "--min-visib-fract",
        type=float,
        help=_generator_help("instances less visible are not labelled", "min_visib_fract"),
    )
    p.add_argument(
        "--encoding",
        choices=["jpeg", "png"],
        dest="image_encoding",
        help=_generator_help("image encoding in shards", "image_encoding"),
    )
    p.add_argument("--jpeg-quality", type=int, help=_generator_help("JPEG quality 1..100", "jpeg_quality"))
    p.add_argument(
        "--depth", action=argparse.BooleanOptionalAction, dest="with_depth", help="store depth maps (default: no)"
    )
    p.add_argument(
        "--masks", action=argparse.BooleanOptionalAction, dest="with_masks", help="store visible masks (default: no)"
    )
    p.add_argument("--backend", choices=["egl", "osmesa"], help=_generator_help("headless OpenGL backend", "backend"))
    p.add_argument(
        "--workers", type=int, default=1, help="local worker processes, at most one per shard and core (default: 1)"
    )
    p.add_argument(
        "--shard-range",
        type=_shard_range,
        help="START:STOP, only these shards, e.g. one per array task (default: all)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_generate)


def _generator_help(text: str, field: str) -> str:
    """A generate flag's help with the default of the GeneratorConfig field it sets."""
    return f"{text} (default: {GeneratorConfig.model_fields[field].default})"


def _add_verify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check every shard against the manifest, the shard plan and the shard format")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="accept planned shards that are not written yet (e.g. a job array still running)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_verify)


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="summarise a dataset: frames, instances, objects, visibility")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--realism", action="store_true", help="add realism statistics (poses, occlusion, clipped pixels)")
    p.add_argument(
        "--compare", type=Path, metavar="OTHER", help="realism statistics of DIR and OTHER side by side (default: none)"
    )
    add_no_verify_checksums(p)
    p.set_defaults(func=run_info)


def _add_preview(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("preview", help="write a contact sheet of frames with boxes, IBB keypoints and names")
    p.add_argument("dataset", type=Path, metavar="DIR")
    p.add_argument("--out", type=Path, required=True, help="output image: .png, or .jpg for JPEG")
    p.add_argument("--frames", type=int, default=12, help="number of frames, evenly spread (default: 12)")
    p.add_argument("--columns", type=int, default=4, help="grid columns (default: 4)")
    p.add_argument("--indices", type=int_list, help="comma-separated frame indices instead of --frames (default: none)")
    add_no_verify_checksums(p)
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
    """YAML config (if any), then every flag that was given, validated as one GeneratorConfig; with neither, on an
    existing dataset, the config its manifest holds (so `datagen generate OUT` completes or resumes it)."""
    values = load_yaml_mapping(args.config, "GeneratorConfig fields") if args.config else {}
    flags = ("objects", "obj_ids", "num_sequences", "frames_per_sequence", "sequences_per_shard", "seed",
             "min_visib_fract", "image_encoding", "jpeg_quality", "with_depth", "with_masks", "backend")  # fmt: skip
    given = {name: getattr(args, name) for name in flags if getattr(args, name) is not None}
    no_config = args.config is None and not given and args.width is None and args.height is None
    if no_config and (args.out / MANIFEST_NAME).is_file():
        config = stored_generator_config(args.out)
        if config is None:
            raise ConfigError(f"{args.out} is a dataset that datagen generate did not make; choose another OUT")
        return config
    values.update(given)
    if args.width is not None or args.height is not None:
        camera = Camera.model_validate(values.get("camera", {}))
        width = camera.width if args.width is None else args.width  # 0 is an error, not the default
        height = camera.height if args.height is None else args.height
        camera = camera.scaled(width, height)
        values["camera"] = camera.model_dump()
    return GeneratorConfig.model_validate(values)


def stored_generator_config(root: Path, manifest_config: dict | None = None) -> GeneratorConfig | None:
    """The GeneratorConfig a generated dataset's manifest holds; None for a dataset of another writer (an import).
    `manifest_config`: the dataset config of its manifest, for a caller that has read it."""
    manifest_config = dataset_config(root) if manifest_config is None else manifest_config
    stored = {key: value for key, value in manifest_config.items() if key != "model_files"}
    try:
        return GeneratorConfig.model_validate(stored)
    except ValidationError:
        return None


def run_generate(args: argparse.Namespace) -> int:
    config = generator_config(args)
    # A batch scheduler's SIGTERM (time limit, preemption) unwinds like Ctrl-C, so no temp shard is left behind.
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        records = generate_dataset(
            config,
            args.out,
            shard_range=args.shard_range,
            workers=args.workers,
            progress=not args.no_progress,
            report=print,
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
    listing = read_listing(args.dataset)
    shards, planned, missing = listing.shards, listing.planned, listing.missing
    problems = verify_dataset(
        args.dataset, allow_partial=args.allow_partial, progress=not args.no_progress, listing=listing
    )
    for problem in problems:
        print(problem)
    if problems:
        command = writer_command(args.dataset, listing.manifest["config"])
        fix = f"; rerun `{command}` to complete or repair it" if command else ""
        sys.stderr.write(f"datagen: {args.dataset}: {len(problems)} problem(s) found{fix}\n")
        return 1
    if planned is None:
        print(f"{args.dataset}: ok ({len(shards)} shards; the manifest records no shard plan to check completeness)")
    elif missing:
        print(
            f"{args.dataset}: ok as a partial set ({len(shards)} of {planned} planned shards; "
            f"missing {index_ranges(missing)})"
        )
    else:
        print(f"{args.dataset}: ok ({len(shards)} of {planned} planned shards)")
    return 0


def writer_command(root: Path, manifest_config: dict | None = None) -> str | None:
    """The command line that completes (resumes) the dataset at `root`, as its manifest's config gives it: `datagen
    generate ROOT` for a generated dataset, the import-bop / import-ycbv line with its flags for an import; None for
    a dataset of another writer. `manifest_config`: the dataset config of its manifest, for a caller that has read
    it."""
    manifest_config = dataset_config(root) if manifest_config is None else manifest_config
    if stored_generator_config(root, manifest_config) is not None:
        return shlex.join(["datagen", "generate", str(root)])
    stored = {key: value for key, value in manifest_config.items() if key != "selection_sha256"}
    for command, config_type in (("import-bop", ImportConfig), ("import-ycbv", YcbvImportConfig)):
        try:
            config = config_type.model_validate(stored)
        except ValidationError:
            continue
        return shlex.join(["datagen", command, *_config_arguments(command, config, root)])
    return None


def _config_arguments(command: str, config: BaseModel, out: Path) -> list[str]:
    """The arguments of `datagen COMMAND` that give `config` (flags only where a field differs from its default);
    the positional OUT is `out`."""
    fields = type(config).model_fields
    values = config.model_dump(mode="json")
    arguments: list[str] = []
    for action in _subparser(command)._actions:
        if action.dest == "out":
            arguments.append(str(out))
        elif action.dest in fields and not action.option_strings:
            arguments.append(str(values[action.dest]))
        elif action.dest in fields and values[action.dest] != fields[action.dest].default:
            value = values[action.dest]
            if isinstance(value, bool):  # a switch, or --X / --no-X
                flag = action.option_strings[0] if value else f"--no-{action.option_strings[0].removeprefix('--')}"
                arguments.append(flag)
            else:
                text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
                arguments += [action.option_strings[0], text]
    return arguments


def _subparser(command: str) -> argparse.ArgumentParser:
    subcommands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return subcommands.choices[command]


def run_info(args: argparse.Namespace) -> int:
    summary = dataset_summary(args.dataset, verify_checksums=args.verify_checksums)
    realism = []
    if args.realism or args.compare:
        roots = (args.dataset, args.compare)
        realism = [realism_summary(r, verify_checksums=args.verify_checksums) for r in roots if r is not None]
        summary["realism"] = realism
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_summary(summary) + ("\n\n" + format_realism(realism) if realism else ""))
    return 0


def run_preview(args: argparse.Namespace) -> int:
    out = write_contact_sheet(args.dataset, args.out, n_frames=args.frames, columns=args.columns,
                              frame_indices=args.indices, verify_checksums=args.verify_checksums)  # fmt: skip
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
