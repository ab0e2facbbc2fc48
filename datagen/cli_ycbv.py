"""`datagen import-ycbv`: parse, build the YcbvImportConfig, call datagen.ycbv (datagen.cli prints errors).

The flags are the fields of `YcbvImportConfig` (dest = field name; defaults and help come from the config).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import get_args

from datagen.format.cli import field_help, int_list
from datagen.ycbv import YcbvImportConfig, import_ycbv


def register(sub: argparse._SubParsersAction) -> None:
    """Add the import-ycbv subcommand to the `datagen` parser."""
    p = sub.add_parser("import-ycbv", help="import native YCB-Video frames (data/, data_syn/) into shards (resumes)")

    def option(*flags: str, dest: str, **kwargs: object) -> None:
        p.add_argument(*flags, dest=dest, help=field_help(YcbvImportConfig, dest), **kwargs)

    def choices(name: str) -> tuple:
        return get_args(YcbvImportConfig.model_fields[name].annotation)

    p.add_argument("dataset_root", type=Path, metavar="ROOT", help=field_help(YcbvImportConfig, "dataset_root"))
    p.add_argument("out", type=Path, metavar="OUT", help="dataset directory (created, or resumed)")
    option("--models", type=Path, dest="models_dir", required=True)
    option("--split", choices=choices("split"), dest="split")
    option("--image-set", dest="image_set")
    option("--scene-ids", type=int_list, dest="scene_ids")
    option("--obj-ids", type=int_list, dest="obj_ids")
    option("--frames-per-shard", type=int, dest="frames_per_shard")
    option("--encoding", choices=choices("image_encoding"), dest="image_encoding")
    option("--jpeg-quality", type=int, dest="jpeg_quality")
    option("--jpeg-subsampling", choices=choices("jpeg_subsampling"), dest="jpeg_subsampling")
    option("--depth", action="store_true", dest="with_depth")
    option("--masks", action="store_true", dest="with_masks")
    option("--model-points", choices=choices("model_points"), dest="model_points")
    option("--backend", choices=choices("render_backend"), dest="render_backend")
    p.add_argument("--workers", type=int, default=1, help="worker processes, one shard each (default: 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    fields = YcbvImportConfig.model_fields
    given = {name: getattr(args, name) for name in fields if getattr(args, name, None) not in (None, False)}
    summary = import_ycbv(
        YcbvImportConfig.model_validate(given), args.out, workers=args.workers, progress=not args.no_progress
    )
    print(summary.format())
    return 0
