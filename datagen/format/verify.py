"""Check a dataset directory against docs/shard-format.md: manifest, checksums, schema, shapes, value ranges,
geometry (keypoints and bbox_obj against the pose), images.

`verify_dataset` returns a list of problems, each starting with the file it is about; an empty list means the
dataset is complete (every shard of the writer's plan, `planned_shards` in the manifest, is listed) and every shard
can be read by DatasetReader with labels inside their valid ranges. `read_listing` names the planned shards that
are not written yet (a job array's unfinished tasks, an interrupted run).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from datagen.format.camera import Camera, CameraError
from datagen.format.codecs import IMAGE_ENCODINGS, CodecError, decode_image, decode_png16
from datagen.format.label_rules import geometry_rules, value_rules
from datagen.format.objects import ObjectSetMeta, ObjectSetMismatchError, check_object_set
from datagen.format.shards import (
    INSTANCE_FIELDS,
    MANIFEST_NAME,
    DatasetError,
    ShardRecord,
    completed_shards,
    incomplete_files,
    planned_shards,
    read_object_meta,
    shard_file_name,
)
from datagen.format.shards.manifest import read_manifest, shard_damage
from datagen.format.shards.schema import FRAME_FIELDS, SHARD_ATTRS, SHARD_FORMAT, SHARD_FORMAT_VERSION, TEMP_MARKER


@dataclass(frozen=True)
class ManifestListing:
    """One read of a dataset's manifest: the manifest, its shards by index, the planned shard count (None: the
    manifest records no plan) and the planned shard indices it does not list."""

    manifest: dict
    shards: dict[int, ShardRecord]
    planned: int | None
    missing: list[int]


def read_listing(root: Path) -> ManifestListing:
    """The manifest of the dataset at `root`, parsed once; DatasetError when it is missing or malformed."""
    root = Path(root)
    manifest = read_manifest(root)
    shards = completed_shards(root, manifest)
    planned = planned_shards(root, manifest)
    missing = [] if planned is None else [s for s in range(planned) if s not in shards]
    return ManifestListing(manifest, shards, planned, missing)


def verify_dataset(
    root: Path, *, allow_partial: bool = False, progress: bool = True, listing: ManifestListing | None = None
) -> list[str]:
    """All problems found in the dataset at `root` (empty list = OK); `allow_partial` accepts planned shards that are
    not written yet, and their files being written (the written ones are checked all the same). `listing`: the
    dataset's read_listing, for a caller that has it."""
    root = Path(root)
    if listing is None:
        try:
            listing = read_listing(root)
        except DatasetError as err:
            return [str(err)]
    records, planned, missing = list(listing.shards.values()), listing.planned, listing.missing
    problems = []
    if missing and not allow_partial:
        problems.append(
            f"{MANIFEST_NAME}: shards not written yet: {index_ranges(missing)} "
            f"({len(missing)} of the {planned} planned)"
        )
    beyond = [r.shard_index for r in records if planned is not None and r.shard_index >= planned]
    if beyond:
        problems.append(f"{MANIFEST_NAME}: lists shards {index_ranges(beyond)} beyond the {planned} planned shards")
    first: tuple[str, ObjectSetMeta] | None = None  # the first readable shard's object set: all must have it
    for record in tqdm(records, desc=f"verify {root.name}", unit="shard", disable=not progress):
        shard_problems, meta = _verify_shard(root, record)
        problems += [f"{record.file}: {problem}" for problem in shard_problems]
        if meta is None:
            continue
        if first is None:
            first = (record.file, meta)
            continue
        try:
            check_object_set(meta, first[1], record.file, first[0])
        except ObjectSetMismatchError as err:
            problems.append(str(err))
    # A partial set may hold the files of its missing shards being written (a job array's running tasks).
    pending = {shard_file_name(index) for index in missing} if allow_partial else set()
    problems += _unlisted_files(root, pending, listing.manifest)
    return problems


def index_ranges(indices: list[int]) -> str:
    """Sorted shard indices as a short list of runs: [1, 2, 3, 7] -> '1-3, 7'."""
    runs: list[list[int]] = []
    for index in indices:
        if runs and index == runs[-1][1] + 1:
            runs[-1][1] = index
        else:
            runs.append([index, index])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def _verify_shard(root: Path, record: ShardRecord) -> tuple[list[str], ObjectSetMeta | None]:
    """Problems of one listed shard, and its object set when it could be read."""
    path = root / record.file
    if not path.is_file():
        return ["listed in the manifest but the file is missing"], None
    damage = shard_damage(root, record)
    problems = [] if damage is None else [damage]
    try:
        with h5py.File(path, "r", locking=False) as shard:
            meta = _object_meta(shard, problems)
            problems += _check_attributes(shard, record)
            if meta is not None:
                problems += _check_contents(shard, record, meta)
    except (OSError, KeyError, RuntimeError, ValueError) as err:
        # Damaged HDF5 structures surface as any of these from h5py.
        problems.append(f"cannot be read as HDF5 ({type(err).__name__}: {err})")
        return problems, None
    return problems, meta


def _check_attributes(shard: h5py.File, record: ShardRecord) -> list[str]:
    missing = [name for name in SHARD_ATTRS if name not in shard.attrs]
    if missing:
        return [f"root attributes {missing} are missing"]
    attrs = shard.attrs
    problems = []
    if attrs["format"] != SHARD_FORMAT or attrs["format_version"] != SHARD_FORMAT_VERSION:
        problems.append(
            f"format is {attrs['format']!r} version {attrs['format_version']}, "
            f"expected {SHARD_FORMAT!r} version {SHARD_FORMAT_VERSION}"
        )
    if int(attrs["shard_index"]) != record.shard_index:
        problems.append(f"attribute shard_index is {attrs['shard_index']}, the manifest says {record.shard_index}")
    if attrs["image_encoding"] not in IMAGE_ENCODINGS:
        problems.append(f"image_encoding {attrs['image_encoding']!r} is not one of {list(IMAGE_ENCODINGS)}")
    try:
        json.loads(attrs["config"])
    except (TypeError, json.JSONDecodeError):
        problems.append("attribute config is not a JSON string")
    return problems


def _object_meta(shard: h5py.File, problems: list[str]) -> ObjectSetMeta | None:
    """The shard's object set after checking it; None (and a problem) when it is unusable."""
    if "objects" not in shard:
        problems.append("group objects is missing")
        return None
    try:
        meta = read_object_meta(shard["objects"])
    except DatasetError as err:
        problems.append(str(err))
        return None
    bad = meta.shape_problems()
    if bad:
        problems.append(f"object set of {meta.num_objects} objects has wrong shapes: {'; '.join(bad)}")
        return None
    return meta


def _check_contents(shard: h5py.File, record: ShardRecord, meta: ObjectSetMeta) -> list[str]:
    required = ["images", *FRAME_FIELDS, *INSTANCE_FIELDS]
    missing = [name for name in required if name not in shard]
    if missing:
        return [f"datasets {missing} are missing"]
    frames, instances = len(shard["scene_id"]), len(shard["obj_id"])
    problems = _check_shapes(shard, frames, instances)
    if frames != record.frames or instances != record.instances:
        problems.append(
            f"holds {frames} frames / {instances} instances, the manifest says {record.frames} / {record.instances}"
        )
    if problems:
        return problems  # value checks below index with these shapes
    counts, starts = shard["inst_count"][()], shard["inst_start"][()]
    expected_starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    if np.any(counts < 0) or not np.array_equal(starts, expected_starts) or counts.sum() != instances:
        return [f"inst_start / inst_count do not cover the {instances} instances exactly, in frame order"]
    frame_of_instance = np.repeat(np.arange(frames), counts)
    problems += _check_instance_values(shard, meta, frame_of_instance, shard["K"][()])
    problems += _check_frame_values(shard)
    problems += _check_encoded(shard, counts)
    return problems


def _check_shapes(shard: h5py.File, frames: int, instances: int) -> list[str]:
    problems = []
    for fields, length in ((FRAME_FIELDS, frames), (INSTANCE_FIELDS, instances)):
        for name, (dtype, trailing) in fields.items():
            dataset = shard[name]
            if dataset.shape != (length, *trailing) or dataset.dtype != np.dtype(dtype):
                problems.append(
                    f"{name} is {dataset.shape} {dataset.dtype}, expected {(length, *trailing)} {np.dtype(dtype)}"
                )
    for name in ("images", "depth", "mask_visib"):
        if name in shard and shard[name].shape != (frames,):
            problems.append(f"{name} has shape {shard[name].shape}, expected ({frames},) for {frames} frames")
    return problems


def _check_instance_values(
    shard: h5py.File, meta: ObjectSetMeta, frame_of_instance: np.ndarray, K: np.ndarray
) -> list[str]:
    arrays = {name: shard[name][()] for name in INSTANCE_FIELDS}
    known = np.isin(arrays["obj_id"], meta.obj_ids)
    rules = value_rules(arrays)
    rules[f"obj_id is not in the shard's object set {meta.obj_ids.tolist()}"] = known
    # Geometry: the stored keypoints and bbox_obj must follow from R, t, K and the object's 3D box.
    checkable = np.flatnonzero(known & np.all([ok for ok in rules.values()], axis=0))
    if len(checkable):
        classes = meta.class_index(arrays["obj_id"][checkable])
        geometry = geometry_rules(
            meta.keypoints_ibb[classes],
            arrays["R"][checkable],
            arrays["t"][checkable],
            K[frame_of_instance[checkable]],
            arrays["bbox_obj"][checkable],
            arrays["keypoints_2d"][checkable],
        )
        for rule, ok in geometry.items():
            rules[rule] = np.ones(len(known), bool)
            rules[rule][checkable] = ok
    return [_rule_problem(rule, ok, frame_of_instance) for rule, ok in rules.items() if not np.all(ok)]


def _rule_problem(rule: str, ok: np.ndarray, frame_of_instance: np.ndarray) -> str:
    bad = np.flatnonzero(~np.asarray(ok, bool))
    first = int(bad[0])
    return f"{rule}: {len(bad)} instances (first: instance {first}, frame {int(frame_of_instance[first])})"


def _check_frame_values(shard: h5py.File) -> list[str]:
    problems = []
    sizes = shard["image_size"][()]
    if np.any(sizes <= 0):
        problems.append(f"image_size is not positive in {int(np.any(sizes <= 0, axis=1).sum())} frames")
    # Each K must be a camera of its frame's image by the rules every importer applies (datagen.format.camera).
    bad_K = []
    for i, (K, (height, width)) in enumerate(zip(shard["K"][()], sizes.tolist(), strict=True)):
        try:
            Camera.from_K(K, width, height, f"frame {i} K")
        except CameraError as err:
            bad_K.append(str(err))
    if bad_K:
        problems.append(f"K is not a camera of its image in {len(bad_K)} frames (first: {bad_K[0]})")
    return problems


def _check_encoded(shard: h5py.File, counts: np.ndarray) -> list[str]:
    """Every image (and depth / mask) decodes to the stored image size; masks label only the frame's instances."""
    problems = []
    sizes = shard["image_size"][()]
    decoders = {"images": decode_image, "depth": decode_png16, "mask_visib": decode_png16}
    for i, (height, width) in enumerate(sizes.tolist()):
        for name in (name for name in decoders if name in shard):
            try:
                array = decoders[name](shard[name][i])
            except CodecError as err:
                problems.append(f"{name} of frame {i}: {err}")
                continue
            expected = (height, width, 3) if name == "images" else (height, width)
            if array.shape != expected:
                problems.append(f"{name} of frame {i} decodes to {array.shape}, image_size says {expected}")
            elif name == "mask_visib" and int(array.max(initial=0)) > counts[i]:
                problems.append(f"mask_visib of frame {i} has label {array.max()} for {counts[i]} instances")
    return problems


def _unlisted_files(root: Path, pending: set[str], manifest: dict) -> list[str]:
    """Shard and temp files the manifest does not list, except those of the shard files named in `pending`."""
    problems = []
    for path in incomplete_files(root, manifest):
        if path.name.partition(TEMP_MARKER)[0] in pending:
            continue
        if TEMP_MARKER in path.name:
            problems.append(f"{path.name}: incomplete (temp file of an interrupted writer, not in the manifest)")
        else:
            problems.append(f"{path.name}: incomplete (not in the manifest; resume regenerates it)")
    return problems
