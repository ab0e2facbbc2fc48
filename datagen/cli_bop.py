"""`datagen import-bop` and `datagen export-bop`: parse, validate, call datagen.bop (datagen.cli prints errors)."""

from __future__ import annotations

import argparse
from pathlib import Path

from datagen.bop import export_bop, import_bop


def register(sub: argparse._SubParsersAction) -> None:
    """Add the import-bop and export-bop subcommands to the `datagen` parser."""
    _add_import(sub)
    _add_export(sub)


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-bop", help="import a BOP split (real or synthetic) into shards (resumes)")
    p.add_argument("root", type=Path, metavar="BOP_ROOT", help="BOP dataset root, e.g. .../ycbv")
    p.add_argument("split", metavar="SPLIT", help="split folder under the root: test, train_real, train_pbr, ...")
    p.add_argument("out", type=Path, metavar="OUT", help="dataset directory (created, or resumed)")
    p.add_argument("--models", type=Path, dest="models_dir", help="BOP models dir (default ROOT/models, models_eval)")
    p.add_argument("--obj-ids", type=_int_list, help="only these objects; other instances are dropped (default: all)")
    p.add_argument("--scene-ids", type=_int_list, help="comma-separated scene ids (default: all, or the lists')")
    p.add_argument("--im-ids", type=_int_list, help="comma-separated image ids, in every selected scene")
    p.add_argument("--keyframes", type=Path, dest="keyframes_file", help="YCB-V keyframe.txt (lines 0048/000001)")
    p.add_argument("--targets", type=Path, dest="targets_file", help="BOP targets JSON, e.g. test_targets_bop19.json")
    p.add_argument("--frames-per-shard", type=int, default=500, help="frames per shard file (default 500)")
    p.add_argument(
        "--encoding",
        choices=["jpeg", "png"],
        default="jpeg",
        dest="image_encoding",
        help="image encoding in the shards (default jpeg)",
    )
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality 1..100 (default 90)")
    p.add_argument("--depth", action="store_true", dest="with_depth", help="import depth/ (needs it in every scene)")
    p.add_argument("--masks", action="store_true", dest="with_masks", help="import mask_visib/ as one label image")
    p.add_argument("--workers", type=int, default=1, help="worker processes, one shard each (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_import)


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-bop", help="write a shard dataset as a BOP split (scene folders, JSON, rgb)")
    p.add_argument("dataset", type=Path, metavar="DIR", help="shard dataset directory")
    p.add_argument("out", type=Path, metavar="BOP_ROOT", help="BOP dataset root to write into")
    p.add_argument("--split", default="train_synt", help="split folder name (default train_synt)")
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
    p.set_defaults(func=run_export)


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def run_import(args: argparse.Namespace) -> int:
    summary = import_bop(
        args.root,
        args.split,
        args.out,
        models_dir=args.models_dir,
        obj_ids=args.obj_ids,
        scene_ids=args.scene_ids,
        im_ids=args.im_ids,
        keyframes_file=args.keyframes_file,
        targets_file=args.targets_file,
        frames_per_shard=args.frames_per_shard,
        workers=args.workers,
        image_encoding=args.image_encoding,
        jpeg_quality=args.jpeg_quality,
        with_depth=args.with_depth,
        with_masks=args.with_masks,
        progress=not args.no_progress,
    )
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
    )
    print(summary.format())
    return 0
