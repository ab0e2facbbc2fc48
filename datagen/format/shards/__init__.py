"""HDF5 shards and the dataset manifest: the contract every later step reads (layout in docs/shard-format.md).

`schema` (names, dtypes, records, the object group), `manifest` (the list of complete shards), `writer` (one shard,
atomically), `reader` (lazy, fork-safe frames). The public API is re-exported here.
"""

from datagen.format.shards.manifest import (
    check_output_dir,
    completed_shards,
    dataset_config,
    incomplete_files,
    init_dataset,
    planned_shards,
)
from datagen.format.shards.reader import DatasetReader
from datagen.format.shards.schema import (
    INSTANCE_FIELDS,
    MANIFEST_NAME,
    DatasetError,
    Frame,
    FrameLabels,
    ShardRecord,
    read_object_meta,
    shard_file_name,
    write_object_meta,
)
from datagen.format.shards.writer import ShardWriter, remove_orphaned_temp_files

__all__ = [
    "INSTANCE_FIELDS",
    "MANIFEST_NAME",
    "DatasetError",
    "DatasetReader",
    "Frame",
    "FrameLabels",
    "ShardRecord",
    "ShardWriter",
    "check_output_dir",
    "completed_shards",
    "dataset_config",
    "incomplete_files",
    "init_dataset",
    "planned_shards",
    "read_object_meta",
    "remove_orphaned_temp_files",
    "shard_file_name",
    "write_object_meta",
]
