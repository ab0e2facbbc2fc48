"""BOP datasets in and out: the BOP files, frame selection, and import / export to the shard schema.

- `datagen.bop.io`: the BOP layout (every path template once: `ScenePaths`, `DatasetPaths`) and the JSON files
  (scene_gt, scene_gt_info, scene_camera, camera.json, models_info.json), in the spirit of bop_toolkit's inout.py.
- `datagen.bop.selection`: split names, YCB-V keyframe lists, BOP test targets.
- `datagen.bop.import_pipeline`: what every importer (this one and datagen.ycbv) shares: header checks,
  `check_instance_labels` (the label rules of `datagen verify`, applied before writing), `write_import_shards` and
  `map_in_workers` (the one process pool), `ImportSummary`.
- `datagen.bop.importer`: `ImportConfig` (the one spelling of the import options) and `import_bop` (BOP -> shards).
- `datagen.bop.exporter`: `export_bop` (shards -> a BOP split).

Camera intrinsics are read and written through `datagen.format.camera.Camera` (its BOP forms), which checks them.
Millimetres exist only in this package: everything it returns to the rest of the project is in metres
(docs/architecture.md). docs/bop.md describes the mapping.
"""

from datagen.bop.exporter import EXPORT_DEPTH_SCALE, ExportSummary, export_bop
from datagen.bop.import_pipeline import ImportSummary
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
    "ImportSummary",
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
