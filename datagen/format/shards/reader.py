"""Reading a dataset: lazy, fork-safe access to the frames of every shard the manifest lists."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from datagen.format.codecs import (
    CodecError,
    decode_depth,
    decode_image,
    decode_png16,
)
from datagen.format.objects import ObjectSetMeta, check_object_set
from datagen.format.shards.manifest import manifest_records, shard_damage
from datagen.format.shards.schema import (
    FRAME_FIELDS,
    INSTANCE_FIELDS,
    MANIFEST_NAME,
    MAX_OPEN_SHARDS,
    SHARD_FORMAT,
    SHARD_FORMAT_VERSION,
    DatasetError,
    Frame,
    FrameLabels,
    ShardRecord,
    read_object_meta,
)


@dataclass
class _ShardArrays:
    """The small, per-frame and per-instance arrays of one shard, loaded once when the shard is first touched."""

    scene_id: np.ndarray
    im_id: np.ndarray
    K: np.ndarray
    image_size: np.ndarray
    inst_start: np.ndarray
    inst_count: np.ndarray
    labels: FrameLabels


class DatasetReader:
    """Random access to the frames of one dataset directory (every shard the manifest lists).

    Files are opened lazily and per process (handles are keyed by os.getpid()), so a reader built before a fork, as
    torch DataLoader workers do, opens its own handles in each worker. Pickling drops the handles too.
    Every shard is checked against its manifest entry when the reader is built: its size always, and its SHA-256
    (every byte read once per file and process, manifest.shard_damage) unless `verify_checksums` is False, for data
    verified already; a damaged shard is refused in one line naming it.
    """

    def __init__(self, root: Path, *, verify_checksums: bool = True) -> None:
        self.root = Path(root)
        self.shards: list[ShardRecord] = manifest_records(self.root)
        if not self.shards:
            raise DatasetError(f"{self.root / MANIFEST_NAME} lists no shards")
        for record in self.shards:
            damage = shard_damage(self.root, record, checksum=verify_checksums)
            if damage is not None:
                raise DatasetError(
                    f"{self.root / record.file}: {damage}; check the dataset with datagen verify "
                    "(rerunning datagen generate regenerates a generated shard)"
                )
        self._handles: dict[int, dict[int, h5py.File]] = {}
        self._arrays: dict[int, _ShardArrays] = {}
        scene_ids, im_ids, image_sizes = [], [], []
        for position, record in enumerate(self.shards):
            with _missing_datasets_are_errors(self._path(position)):
                shard = self._file(position)
                frames = len(shard["scene_id"])
                if frames != record.frames:
                    raise DatasetError(f"{self._path(position)} has {frames} frames, the manifest says {record.frames}")
                if position == 0:
                    self.objects: ObjectSetMeta = read_object_meta(shard["objects"])
                else:
                    objects = read_object_meta(shard["objects"])
                    check_object_set(objects, self.objects, str(self._path(position)), str(self._path(0)))
                scene_ids.append(shard["scene_id"][()])
                im_ids.append(shard["im_id"][()])
                image_sizes.append(shard["image_size"][()])
        self.scene_ids: np.ndarray = np.concatenate(scene_ids).astype(np.int32)
        self.im_ids: np.ndarray = np.concatenate(im_ids).astype(np.int32)
        self.image_sizes: np.ndarray = np.concatenate(image_sizes).astype(np.int32)  # (F, 2) height, width
        self._offsets = np.cumsum([0] + [record.frames for record in self.shards])
        self.close()  # a reader is often built and then forked: leave no open handles behind

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, i: int) -> Frame:
        position, local = self._locate(i)
        arrays = self._shard_arrays(position)
        shard = self._file(position)
        try:
            image = decode_image(shard["images"][local])
            depth = decode_depth(shard["depth"][local]) if "depth" in shard else None
            mask = decode_png16(shard["mask_visib"][local]) if "mask_visib" in shard else None
        except CodecError as err:
            raise DatasetError(f"{self._path(position)} frame {local}: {err}") from None
        return Frame(
            image=image,
            K=arrays.K[local].copy(),
            scene_id=int(arrays.scene_id[local]),
            im_id=int(arrays.im_id[local]),
            labels=self._frame_labels(arrays, local),
            depth=depth,
            mask_visib=mask,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, traceback: object) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"] = {}
        state["_arrays"] = {}
        return state

    def labels(self, i: int) -> tuple[int, int, np.ndarray, FrameLabels]:
        """scene_id, im_id, K and the labels of frame i, without decoding its image."""
        position, local = self._locate(i)
        arrays = self._shard_arrays(position)
        return (
            int(arrays.scene_id[local]),
            int(arrays.im_id[local]),
            arrays.K[local].copy(),
            self._frame_labels(arrays, local),
        )

    def image_bytes(self, i: int) -> bytes:
        """The encoded image of frame i as stored (JPEG or PNG, see image_encoding)."""
        position, local = self._locate(i)
        return self._file(position)["images"][local].tobytes()

    def image_encoding(self, i: int) -> str:
        position, _ = self._locate(i)
        return str(self._file(position).attrs["image_encoding"])

    def shard_labels(self, position: int) -> FrameLabels:
        """All instance labels of the shard at `position` in `shards` (frame-major order; a copy)."""
        return self._shard_arrays(position).labels.select(slice(None))

    def shard_attributes(self, position: int) -> dict:
        """Root attributes of the shard at `position` in `shards` (`config` parsed from JSON)."""
        attrs = {key: _attr_value(value) for key, value in self._file(position).attrs.items()}
        attrs["config"] = json.loads(attrs["config"])
        return attrs

    def close(self) -> None:
        """Close this process's file handles (those inherited from a parent process are left alone)."""
        for handle in self._handles.pop(os.getpid(), {}).values():
            handle.close()

    def _locate(self, i: int) -> tuple[int, int]:
        count = len(self)
        if not -count <= i < count:
            raise IndexError(f"frame {i} is out of range for {self.root} ({count} frames)")
        i = int(i) % count
        position = int(np.searchsorted(self._offsets, i, side="right")) - 1
        return position, i - int(self._offsets[position])

    def _path(self, position: int) -> Path:
        return self.root / self.shards[position].file

    def _file(self, position: int) -> h5py.File:
        handles = self._handles.setdefault(os.getpid(), {})
        if position not in handles:
            if len(handles) >= MAX_OPEN_SHARDS:  # stay far below the open-file limit on datasets of many shards
                handles.pop(next(iter(handles))).close()
            path = self._path(position)
            if not path.is_file():
                raise DatasetError(f"{path} is listed in {self.root / MANIFEST_NAME} but missing")
            try:
                # Committed shards never change, so HDF5 file locking (unreliable on shared file systems) is off.
                shard = h5py.File(path, "r", locking=False)
            except OSError as err:
                raise DatasetError(f"{path} cannot be opened as HDF5: {err}") from None
            if shard.attrs.get("format") != SHARD_FORMAT or shard.attrs.get("format_version") != SHARD_FORMAT_VERSION:
                shard.close()
                raise DatasetError(f"{path} is not a {SHARD_FORMAT} version {SHARD_FORMAT_VERSION} file")
            handles[position] = shard
        return handles[position]

    def _shard_arrays(self, position: int) -> _ShardArrays:
        if position not in self._arrays:
            shard = self._file(position)
            with _missing_datasets_are_errors(self._path(position)):
                self._arrays[position] = _ShardArrays(
                    **{name: shard[name][()] for name in FRAME_FIELDS},
                    labels=FrameLabels(**{name: shard[name][()] for name in INSTANCE_FIELDS}),
                )
        return self._arrays[position]

    @staticmethod
    def _frame_labels(arrays: _ShardArrays, local: int) -> FrameLabels:
        start = int(arrays.inst_start[local])
        return arrays.labels.select(slice(start, start + int(arrays.inst_count[local])))


@contextmanager
def _missing_datasets_are_errors(path: Path) -> Iterator[None]:
    try:
        yield
    except KeyError as err:  # h5py's error for a missing dataset or group
        raise DatasetError(f"{path} is not a complete shard ({err.args[0]}); check it with datagen verify") from None


def _attr_value(value: object) -> object:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value
