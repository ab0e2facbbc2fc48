"""BOP datasets in and out: the BOP files, frame selection, and import / export to the shard schema.

- `datagen.bop.io`: the BOP layout (every path template once: `ScenePaths`, `DatasetPaths`) and the JSON files
  (scene_gt, scene_gt_info, scene_camera, camera.json, models_info.json), in the spirit of bop_toolkit's inout.py.
- `datagen.bop.selection`: split names, YCB-V keyframe lists, BOP test targets.
- `datagen.bop.importer`: `ImportConfig` (the shared `datagen.importing.ImportOptions` and BOP's own) and
  `import_bop` (BOP -> shards), on the import pipeline that datagen.ycbv uses too (`datagen.importing`).
- `datagen.bop.exporter`: `export_bop` (shards -> a BOP split).

`BopFormatError` is the kind of `datagen.importing.ImportFormatError` that BOP's files raise. Camera intrinsics are
read and written through `datagen.format.camera.Camera` (its BOP forms), which checks them.
Millimetres exist only in this package: everything it returns to the rest of the project is in metres
(docs/architecture.md). docs/bop.md describes the mapping.
"""

from datagen.bop.exporter import EXPORT_DEPTH_SCALE, ExportSummary, export_bop
from datagen.bop.importer import ImportConfig, import_bop
from datagen.bop.io import (
    BopFormatError,
    DatasetPaths,
    ScenePaths,
    load_camera,
    load_json,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    models_info_json,
    save_camera,
    save_json,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
)
from datagen.bop.selection import check_split, read_keyframes, read_targets

__all__ = [
    "EXPORT_DEPTH_SCALE",
    "BopFormatError",
    "DatasetPaths",
    "ExportSummary",
    "ImportConfig",
    "ScenePaths",
    "check_split",
    "export_bop",
    "import_bop",
    "load_camera",
    "load_json",
    "load_scene_camera",
    "load_scene_gt",
    "load_scene_gt_info",
    "models_info_json",
    "read_keyframes",
    "read_targets",
    "save_camera",
    "save_json",
    "save_scene_camera",
    "save_scene_gt",
    "save_scene_gt_info",
]
