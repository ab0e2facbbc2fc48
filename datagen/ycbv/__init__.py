"""Native YCB-Video (PoseCNN's layout) in: the per-object frame transform to BOP and the import to shards.

- `datagen.ycbv.native`: the layout (data/, data_syn/, image_sets/, models/<name>/points.xyz) and its file readers.
- `datagen.ycbv.frames`: the rigid transform between each object's native frame and its BOP model frame, derived
  from `points.xyz` and the BOP mesh (ICP), with its residuals.
- `datagen.ycbv.importer`: `YcbvImportConfig` and `import_ycbv` (native frames -> shards, poses in the BOP frames,
  each frame checked against its own label image first).

docs/bop.md describes the mapping.
"""

from datagen.ycbv.frames import NativeFrame, NativeFrameError, derive_native_frame, load_points_xyz, native_frames
from datagen.ycbv.importer import (
    FRAMES_CACHE,
    MIN_LABEL_INSIDE_SILHOUETTE,
    YcbvImportConfig,
    YcbvImportSummary,
    import_ycbv,
)
from datagen.ycbv.native import SYN_SCENE_ID, NativeFormatError, NativePaths, read_image_set, read_meta

__all__ = [
    "FRAMES_CACHE",
    "MIN_LABEL_INSIDE_SILHOUETTE",
    "SYN_SCENE_ID",
    "NativeFormatError",
    "NativeFrame",
    "NativeFrameError",
    "NativePaths",
    "YcbvImportConfig",
    "YcbvImportSummary",
    "derive_native_frame",
    "import_ycbv",
    "load_points_xyz",
    "native_frames",
    "read_image_set",
    "read_meta",
]
