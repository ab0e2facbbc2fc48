"""`datagen import-bop` and `datagen export-bop`: parse, validate, call datagen.bop (datagen.cli prints errors).

The import flags are the fields of `ImportConfig` (dest = field name; defaults and help come from the config), so
the options are spelled once: a flag that is not given leaves the config's default.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import get_args

from datagen.bop import ImportConfig, export_bop, import_bop
from datagen.format.cli import add_no_verify_checksums, field_help, int_list


def register(sub: argparse._SubParsersAction) -> None:
    """Add the import-bop and export-bop subcommands to the `datagen` parser."""
    _add_import(sub)
    _add_export(sub)


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-bop", help="import a BOP split (real or synthetic) into shards (resumes)")

    def option(*flags: str, dest: str, **kwargs: object) -> None:
        p.add_argument(*flags, dest=dest, help=field_help(ImportConfig, dest), **kwargs)

    p.add_argument("dataset_root", type=Path, metavar="BOP_ROOT", help=field_help(ImportConfig, "dataset_root"))
    p.add_argument("split", metavar="SPLIT", help=field_help(ImportConfig, "split"))
    p.add_argument("out", type=Path, metavar="OUT", help="dataset directory (created, or resumed)")
    option("--models", type=Path, dest="models_dir")
    option("--obj-ids", type=int_list, dest="obj_ids")
    option("--scene-ids", type=int_list, dest="scene_ids")
    option("--im-ids", type=int_list, dest="im_ids")
    option("--keyframes", type=Path, dest="keyframes_file")
    option("--targets", type=Path, dest="targets_file")
    option("--frames-per-shard", type=int, dest="frames_per_shard")
    option(
        "--encoding", choices=get_args(ImportConfig.model_fields["image_encoding"].annotation), dest="image_encoding"
    )
    option("--jpeg-quality", type=int, dest="jpeg_quality")
    option(
        "--jpeg-subsampling",
        choices=get_args(ImportConfig.model_fields["jpeg_subsampling"].annotation),
        dest="jpeg_subsampling",
    )
    option("--depth", action=argparse.BooleanOptionalAction, dest="with_depth")
    option("--masks", action=argparse.BooleanOptionalAction, dest="with_masks")
    option("--bop-dataset", metavar="NAME", dest="bop_dataset")
    p.add_argument(
        "--workers", type=int, default=1, help="worker processes, one shard each, at most one per core (default: 1)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_import)


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-bop", help="write a shard dataset as a BOP split (scene folders, JSON, rgb)")
    p.add_argument("dataset", type=Path, metavar="DIR", help="shard dataset directory")
    p.add_argument("out", type=Path, metavar="BOP_ROOT", help="BOP dataset root to write into")
    p.add_argument("--split", default="train_synt", help="split folder name (default: train_synt)")
    p.add_argument(
        "--depth",
        action=argparse.BooleanOptionalAction,
        dest="with_depth",
        help="write depth/ (default: if the shards hold depth)",
    )
    p.add_argument(
        "--masks",
        action=argparse.BooleanOptionalAction,
        dest="with_masks",
        help="write mask_visib/ (default: if the shards hold masks)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_no_verify_checksums(p)
    p.set_defaults(func=run_export)


def import_config(args: argparse.Namespace) -> ImportConfig:
    """The ImportConfig of the flags that were given (the others keep the config's defaults)."""
    given = {name: getattr(args, name) for name in ImportConfig.model_fields if getattr(args, name, None) is not None}
    return ImportConfig.model_validate(given)


def run_import(args: argparse.Namespace) -> int:
    summary = import_bop(import_config(args), args.out, workers=args.workers, progress=not args.no_progress)
    print(summary.format())
    return 0


def run_export(args: argparse.Namespace) -> int:
    summary = export_bop(
        args.dataset,
        args.out,
        args.split,
        with_depth=args.with_depth,
        with_masks=args.with_masks,
        progress=not args.no_progress,
        verify_checksums=args.verify_checksums,
    )
    print(summary.format())
    return 0
