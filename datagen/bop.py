"""BOP datasets in and out: plain functions over the BOP file formats, and import / export to the shard schema.

The BOP format (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md), per scene folder
`<root>/<split>/<scene_id:06d>/`: `rgb/<im_id:06d>.png|jpg`, optional `depth/` (uint16, mm = value * depth_scale) and
`mask_visib/<im_id:06d>_<gt_id:06d>.png`, and three JSON files keyed by str(im_id):
`scene_gt.json` (cam_R_m2c row-major, cam_t_m2c mm, obj_id), `scene_gt_info.json` (bbox_obj, bbox_visib, px_count_*,
visib_fract) and `scene_camera.json` (cam_K row-major, depth_scale). Millimetres exist only in this module: everything
it returns to the rest of the project is in metres (docs/architecture.md). docs/bop.md describes the mapping.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from PIL import Image
from pydantic import BaseModel, ConfigDict, Field, field_validator
from tqdm import tqdm

from datagen.format.atomic import write_text_atomic
from datagen.format.codecs import decode_image, encode_depth
from datagen.format.objects import ObjectSetMeta, read_models_info
from datagen.format.shards import (
    DatasetReader,
    Frame,
    FrameLabels,
    ShardRecord,
    ShardWriter,
    completed_shards,
    init_dataset,
)
from datagen.labels import project_points
from datagen.objects import load_bop_models

# The depth unit this project writes (0.1 mm, as BOP ycbv); import reads whatever scene_camera.json says.
EXPORT_DEPTH_SCALE = 0.1
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
GT_KEYS = ("cam_R_m2c", "cam_t_m2c", "obj_id")
GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")


class BopFormatError(ValueError):
    """A BOP dataset, list file or export target that cannot be used; the message names the file and the problem."""


# ---------------------------------------------------------------------------------------------------------------------
# File IO (the BOP JSON files), in the spirit of bop_toolkit's inout.py.


def load_json(path: Path) -> Any:
    """Read a JSON file; a missing or malformed file is a BopFormatError naming it."""
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BopFormatError(f"{path} is not valid JSON: {err}") from None


def save_json(path: Path, content: dict) -> None:
    """Write a JSON object in bop_toolkit's layout (one top-level entry per line), via a temp file and a rename."""
    lines = [f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in content.items()]
    write_text_atomic(Path(path), "{\n" + ",\n".join(lines) + "\n}\n")


def _image_keyed(raw: Any, path: Path) -> dict[int, Any]:
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path} must be a JSON object keyed by image id")
    try:
        return {int(k): v for k, v in raw.items()}
    except ValueError:
        raise BopFormatError(f"{path} has a key that is not an integer image id") from None


def _array(values: Any, size: int, path: Path, what: str) -> np.ndarray:
    try:
        array = np.asarray(values, np.float64).reshape(-1)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.size != size or not np.all(np.isfinite(array)):
        raise BopFormatError(f"{path}: {what} must be {size} finite numbers, got {values!r}")
    return array


def _scalar(value: Any, kind: type, path: Path, what: str) -> Any:
    try:
        return kind(value)
    except (TypeError, ValueError):
        raise BopFormatError(f"{path}: {what} must be a number, got {value!r}") from None


def load_scene_gt(path: Path) -> dict[int, list[dict]]:
    """scene_gt.json -> {im_id: [{'cam_R_m2c': (3, 3), 'cam_t_m2c': (3,) mm, 'obj_id': int}, ...]}."""
    scene_gt = _image_keyed(load_json(path), path)
    for where, inst in _instances(scene_gt, path, GT_KEYS):
        inst["cam_R_m2c"] = _array(inst["cam_R_m2c"], 9, path, f"{where} cam_R_m2c").reshape(3, 3)
        inst["cam_t_m2c"] = _array(inst["cam_t_m2c"], 3, path, f"{where} cam_t_m2c")
        inst["obj_id"] = _scalar(inst["obj_id"], int, path, f"{where} obj_id")
    return scene_gt


def _instances(content: dict[int, Any], path: Path, required: tuple[str, ...]) -> Iterator[tuple[str, dict]]:
    """Each instance dict of a per-image file (scene_gt, scene_gt_info) with its location, checked for `required`."""
    for im_id, instances in content.items():
        if not isinstance(instances, list):
            raise BopFormatError(f"{path}: image {im_id} must map to a list of instances")
        for k, inst in enumerate(instances):
            where = f"image {im_id} instance {k}"
            if not isinstance(inst, dict) or any(key not in inst for key in required):
                raise BopFormatError(f"{path}: {where} needs the keys {list(required)}")
            yield where, inst


def save_scene_gt(path: Path, scene_gt: dict[int, list[dict]]) -> None:
    """Write scene_gt.json from the load_scene_gt form (rotation row-major, translation mm)."""
    content = {
        str(im_id): [
            {
                "cam_R_m2c": np.asarray(inst["cam_R_m2c"], np.float64).reshape(-1).tolist(),
                "cam_t_m2c": np.asarray(inst["cam_t_m2c"], np.float64).reshape(-1).tolist(),
                "obj_id": int(inst["obj_id"]),
            }
            for inst in instances
        ]
        for im_id, instances in sorted(scene_gt.items())
    }
    save_json(path, content)


def load_scene_gt_info(path: Path) -> dict[int, list[dict]]:
    """scene_gt_info.json -> {im_id: [{'bbox_obj': (4,), 'bbox_visib': (4,), 'px_count_*': int, ...}, ...]}."""
    gt_info = _image_keyed(load_json(path), path)
    for where, inst in _instances(gt_info, path, GT_INFO_KEYS):
        for key in ("bbox_obj", "bbox_visib"):
            inst[key] = _array(inst[key], 4, path, f"{where} {key}")
        for key in ("px_count_all", "px_count_visib", "px_count_valid"):
            if key in inst:
                inst[key] = _scalar(inst[key], int, path, f"{where} {key}")
        inst["visib_fract"] = _scalar(inst["visib_fract"], float, path, f"{where} visib_fract")
    return gt_info


def save_scene_gt_info(path: Path, gt_info: dict[int, list[dict]]) -> None:
    """Write scene_gt_info.json; boxes become integers as BOP stores them."""
    content = {
        str(im_id): [
            {
                "bbox_obj": _int_box(inst["bbox_obj"]),
                "bbox_visib": _int_box(inst["bbox_visib"]),
                "px_count_all": int(inst["px_count_all"]),
                "px_count_valid": int(inst.get("px_count_valid", inst["px_count_all"])),
                "px_count_visib": int(inst["px_count_visib"]),
                "visib_fract": float(inst["visib_fract"]),
            }
            for inst in instances
        ]
        for im_id, instances in sorted(gt_info.items())
    }
    save_json(path, content)


def _int_box(box: Sequence[float]) -> list[int]:
    return [int(round(float(v))) for v in box]


def load_scene_camera(path: Path) -> dict[int, dict]:
    """scene_camera.json -> {im_id: {'cam_K': (3, 3), 'depth_scale': float | None}} (cam_R_w2c etc. are not used)."""
    cameras = _image_keyed(load_json(path), path)
    for im_id, cam in cameras.items():
        if not isinstance(cam, dict) or "cam_K" not in cam:
            raise BopFormatError(f"{path}: image {im_id} needs cam_K")
        cam["cam_K"] = _array(cam["cam_K"], 9, path, f"image {im_id} cam_K").reshape(3, 3)
        if "depth_scale" in cam:
            cam["depth_scale"] = _scalar(cam["depth_scale"], float, path, f"image {im_id} depth_scale")
        else:
            cam["depth_scale"] = None
    return cameras


def save_scene_camera(path: Path, cameras: dict[int, dict]) -> None:
    content = {
        str(im_id): {
            "cam_K": np.asarray(cam["cam_K"], np.float64).reshape(-1).tolist(),
            "depth_scale": float(cam["depth_scale"]),
        }
        for im_id, cam in sorted(cameras.items())
    }
    save_json(path, content)


def load_camera(path: Path) -> dict:
    """camera.json (dataset level): {'cx', 'cy', 'fx', 'fy', 'width', 'height', 'depth_scale'}."""
    camera = load_json(path)
    keys = ("cx", "cy", "fx", "fy", "width", "height")
    if not isinstance(camera, dict) or any(k not in camera for k in keys):
        raise BopFormatError(f"{path} needs the keys {list(keys)}")
    for key in keys:
        camera[key] = _scalar(camera[key], int if key in ("width", "height") else float, path, key)
    return camera


def camera_info(K: np.ndarray, width: int, height: int, depth_scale: float) -> dict:
    """The camera.json content (dataset level) for one intrinsic matrix and image size."""
    K = np.asarray(K, np.float64)
    return {
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "depth_scale": float(depth_scale),
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "height": int(height),
        "width": int(width),
    }


def save_camera(path: Path, camera: dict) -> None:
    """Write camera.json (the camera_info form)."""
    write_text_atomic(Path(path), json.dumps(camera, indent=2, sort_keys=True) + "\n")


def models_info_json(models_info: dict) -> dict:
    """models_info.json content (mm, as BOP), keyed by str(obj_id) in ascending id order."""
    return {str(k): models_info[k] for k in sorted(models_info, key=int)}


# ---------------------------------------------------------------------------------------------------------------------
# Frame selection: scene / image ids, YCB-V keyframe lists, BOP test targets.


def read_keyframes(path: Path) -> list[tuple[int, int]]:
    """A YCB-V keyframe list (lines like '0048/000001': scene folder / image id, relative to the split) as (scene, im).

    A line is a path inside the split folder, so an absolute one or one with '..' points outside the dataset root.
    """
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise BopFormatError(f"{path} cannot be read as text: {err}") from None
    frames = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        parts = Path(line).parts
        if Path(line).is_absolute() or ".." in parts:
            raise BopFormatError(f"{path} line {number}: {line!r} points outside the dataset root")
        names = [p for p in parts if p != "."]
        if len(names) != 2 or not all(n.isdecimal() for n in names):
            raise BopFormatError(f"{path} line {number}: expected SCENE/IMAGE like '0048/000001', got {line!r}")
        frames.append((int(names[0]), int(names[1])))
    return frames


def read_targets(path: Path) -> list[tuple[int, int]]:
    """The (scene, im) frames of a BOP targets file (test_targets_bop19.json: [{'scene_id', 'im_id', ...}, ...]).

    Targets select frames only: every annotated instance of a selected frame is imported (the file's obj_id /
    inst_count say what a method is asked to find, which is an evaluation matter).
    """
    path = Path(path)
    raw = load_json(path)
    if not isinstance(raw, list):
        raise BopFormatError(f"{path} must be a JSON list of targets")
    frames = set()
    for k, entry in enumerate(raw):
        try:
            frames.add((int(entry["scene_id"]), int(entry["im_id"])))
        except (TypeError, KeyError, ValueError):
            raise BopFormatError(f"{path}: target {k} needs integer scene_id and im_id, got {entry!r}") from None
    return sorted(frames)


def _listed_frames(keyframes_file: Path | None, targets_file: Path | None) -> set[tuple[int, int]] | None:
    """The frames the list files name (their intersection when both are given); None when there is no list."""
    lists = []
    if keyframes_file is not None:
        lists.append(set(read_keyframes(keyframes_file)))
    if targets_file is not None:
        lists.append(set(read_targets(targets_file)))
    return set.intersection(*lists) if lists else None


def check_split(split: str) -> str:
    """A split is one folder name under the dataset root (train_real, train_synt, train_pbr, test, ...)."""
    if not split or Path(split).name != split or split in (".", ".."):
        raise BopFormatError(f"a split must be a folder name directly under the dataset root, got {split!r}")
    return split


def _scene_dirs(split_dir: Path) -> dict[int, Path]:
    if not split_dir.is_dir():
        raise BopFormatError(f"{split_dir} is missing: expected a split folder of scene folders")
    scenes = {int(d.name): d for d in split_dir.iterdir() if d.name.isdecimal() and d.is_dir()}
    if not scenes:
        raise BopFormatError(f"{split_dir} holds no scene folders (six-digit names)")
    return scenes


# ---------------------------------------------------------------------------------------------------------------------
# Import: BOP scene folders -> shards.


class ImportConfig(BaseModel):
    """Everything that determines an imported dataset; stored in the manifest, so a resume must match it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dataset_root: str
    split: str = Field(min_length=1)
    models_dir: str
    obj_ids: list[int] | None = None
    scene_ids: list[int] | None = None
    im_ids: list[int] | None = None
    keyframes_file: str | None = None
    targets_file: str | None = None
    frames_per_shard: int = Field(500, gt=0, le=10_000)
    image_encoding: Literal["jpeg", "png"] = "jpeg"
    jpeg_quality: int = Field(90, ge=1, le=100)
    with_depth: bool = False
    with_masks: bool = False

    @field_validator("dataset_root", "models_dir", "keyframes_file", "targets_file")
    @classmethod
    def _absolute(cls, value: str | None) -> str | None:
        # Stored in the manifest: absolute paths make a resume from another working directory match.
        return None if value is None else str(Path(value).expanduser().absolute())

    @field_validator("split")
    @classmethod
    def _plain_split(cls, value: str) -> str:
        return check_split(value)

    @field_validator("obj_ids", "scene_ids", "im_ids")
    @classmethod
    def _sorted_ids(cls, value: list[int] | None) -> list[int] | None:
        if value is None:
            return None
        if not value or min(value) < 0:
            raise ValueError(f"an id list must be non-empty and non-negative (or omitted for all), got {value}")
        return sorted(set(value))


@dataclass(frozen=True)
class ImportSummary:
    """What import_bop did: counts over the whole selection (also the part an earlier run already imported)."""

    out_dir: Path
    source: str
    scenes: int
    frames: int
    instances: int
    invisible_instances: int  # visib_fract == 0: kept (see docs/bop.md)
    dropped_instances: int  # objects outside a restricted obj_ids
    shards: int
    shards_written: int
    shards_skipped: int  # already in the manifest (resume)

    def format(self) -> str:
        return (
            f"{self.out_dir}: {self.frames} frames from {self.scenes} scenes of {self.source}, "
            f"{self.instances} instances ({self.invisible_instances} with visib_fract 0, kept; "
            f"{self.dropped_instances} of objects outside --obj-ids dropped); "
            f"{self.shards} shards ({self.shards_written} written, {self.shards_skipped} already complete)"
        )


@dataclass(frozen=True)
class _FrameSource:
    """One BOP image and its kept instances, validated and in shard units (metres), ready for a worker."""

    scene_id: int
    im_id: int
    rgb: Path
    size: tuple[int, int]  # height, width
    K: np.ndarray
    depth: Path | None
    depth_scale: float | None
    masks: tuple[Path, ...] | None  # mask_visib file of each kept instance
    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray
    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    px_count_all: np.ndarray
    px_count_visib: np.ndarray
    visib_fract: np.ndarray
    dropped: int  # instances of objects outside a restricted obj_ids


def import_bop(
    dataset_root: Path,
    split: str,
    out_dir: Path,
    *,
    models_dir: Path | None = None,
    obj_ids: Iterable[int] | None = None,
    scene_ids: Iterable[int] | None = None,
    im_ids: Iterable[int] | None = None,
    keyframes_file: Path | None = None,
    targets_file: Path | None = None,
    frames_per_shard: int = 500,
    workers: int = 1,
    image_encoding: str = "jpeg",
    jpeg_quality: int = 90,
    with_depth: bool = False,
    with_masks: bool = False,
    progress: bool = True,
) -> ImportSummary:
    """Import (or resume importing) the selected frames of `<dataset_root>/<split>` into a shard dataset.

    Shard s holds frames s*k .. s*k+k-1 of the sorted (scene_id, im_id) selection (k = frames_per_shard), so a rerun
    gives the same shards and skips those already in the manifest. Every selected scene, list file, image header,
    depth and mask file is checked before anything is written: bad input raises BopFormatError and leaves no files.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    dataset_root = Path(dataset_root)
    models_dir = _default_models_dir(dataset_root) if models_dir is None else Path(models_dir)
    config = ImportConfig(
        dataset_root=str(dataset_root),
        split=split,
        models_dir=str(models_dir),
        obj_ids=None if obj_ids is None else list(obj_ids),
        scene_ids=None if scene_ids is None else list(scene_ids),
        im_ids=None if im_ids is None else list(im_ids),
        keyframes_file=None if keyframes_file is None else str(keyframes_file),
        targets_file=None if targets_file is None else str(targets_file),
        frames_per_shard=frames_per_shard,
        image_encoding=image_encoding,
        jpeg_quality=jpeg_quality,
        with_depth=with_depth,
        with_masks=with_masks,
    )
    # Everything cheap is checked before the meshes are loaded, so bad input fails fast.
    all_ids = set(read_models_info(models_dir))
    unknown = sorted(set(config.obj_ids or ()) - all_ids)
    if unknown:
        raise BopFormatError(
            f"obj_ids {unknown} are not in {models_dir / 'models_info.json'} (it has {sorted(all_ids)})"
        )
    frames = _collect_frames(dataset_root, config, all_ids)
    meta = load_bop_models(models_dir, config.obj_ids).meta()
    source = f"bop:{dataset_root.absolute().name}/{split}"
    stored = {**config.model_dump(mode="json"), "selection_sha256": _selection_digest(frames)}
    k = config.frames_per_shard
    chunks = [frames[i : i + k] for i in range(0, len(frames), k)]

    out_dir = Path(out_dir)
    init_dataset(out_dir, stored)
    done = completed_shards(out_dir)
    todo = [s for s in range(len(chunks)) if s not in done]
    tasks = [(out_dir, s, chunks[s], meta, source, stored) for s in todo]
    bar = tqdm(
        total=len(frames),
        initial=len(frames) - sum(len(chunks[s]) for s in todo),
        unit="frame",
        desc=f"import {source}",
        disable=not progress,
    )
    with bar:
        _run_import_tasks(tasks, workers, bar)
    return ImportSummary(
        out_dir=out_dir,
        source=source,
        scenes=len({f.scene_id for f in frames}),
        frames=len(frames),
        instances=sum(len(f.obj_id) for f in frames),
        invisible_instances=sum(int(np.sum(f.visib_fract <= 0.0)) for f in frames),
        dropped_instances=sum(f.dropped for f in frames),
        shards=len(chunks),
        shards_written=len(todo),
        shards_skipped=len(chunks) - len(todo),
    )


def _default_models_dir(dataset_root: Path) -> Path:
    """BOP ships `models/` and `models_eval/`; the first that has models_info.json."""
    for name in ("models", "models_eval"):
        if (dataset_root / name / "models_info.json").is_file():
            return dataset_root / name
    raise BopFormatError(
        f"{dataset_root} has no models/models_info.json or models_eval/models_info.json; pass models_dir"
    )


def _selection_digest(frames: list[_FrameSource]) -> str:
    # The frame list decides the shard boundaries: a resume with another list (e.g. an edited keyframe file) must fail.
    text = ";".join(f"{f.scene_id}/{f.im_id}" for f in frames)
    return hashlib.sha256(text.encode()).hexdigest()


def _collect_frames(dataset_root: Path, config: ImportConfig, all_ids: set[int]) -> list[_FrameSource]:
    """All selected frames in (scene_id, im_id) order, fully validated."""
    split_dir = dataset_root / config.split
    scenes = _scene_dirs(split_dir)
    listed = _listed_frames(
        None if config.keyframes_file is None else Path(config.keyframes_file),
        None if config.targets_file is None else Path(config.targets_file),
    )
    wanted_scenes = config.scene_ids
    if wanted_scenes is None:
        wanted_scenes = sorted({s for s, _ in listed}) if listed is not None else sorted(scenes)
    missing = [s for s in wanted_scenes if s not in scenes]
    if missing:
        lists = [str(p) for p in (config.keyframes_file, config.targets_file) if p]
        origin = "scene_ids" if config.scene_ids is not None else " and ".join(lists)
        raise BopFormatError(f"scenes {missing} (from {origin}) have no folder in {split_dir}")
    camera_size = _camera_size(dataset_root)
    keep = None if config.obj_ids is None else set(config.obj_ids)
    frames: list[_FrameSource] = []
    for scene_id in wanted_scenes:
        wanted = None if listed is None else sorted(im for s, im in listed if s == scene_id)
        if config.im_ids is not None:
            wanted = config.im_ids if wanted is None else sorted(set(wanted) & set(config.im_ids))
        frames.extend(
            _scene_frames(dataset_root, scenes[scene_id], scene_id, wanted, config, all_ids, keep, camera_size)
        )
    if not frames:
        raise BopFormatError(f"the selection names no frames of {split_dir}")
    return frames


def _camera_size(dataset_root: Path) -> tuple[int, int] | None:
    """(height, width) from the dataset's camera.json, if it has one (YCB-V ships camera_uw.json / camera_cmu.json)."""
    path = dataset_root / "camera.json"
    if not path.is_file():
        return None
    camera = load_camera(path)
    return int(camera["height"]), int(camera["width"])


def _scene_frames(
    dataset_root: Path,
    scene_dir: Path,
    scene_id: int,
    wanted: list[int] | None,
    config: ImportConfig,
    all_ids: set[int],
    keep: set[int] | None,
    camera_size: tuple[int, int] | None,
) -> list[_FrameSource]:
    names = ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")
    gt_path, info_path, cam_path = (_check_inside(scene_dir / name, scene_dir) for name in names)
    scene_gt, gt_info, cameras = load_scene_gt(gt_path), load_scene_gt_info(info_path), load_scene_camera(cam_path)
    im_ids = sorted(scene_gt) if wanted is None else wanted
    frames = []
    for im_id in im_ids:
        if im_id not in scene_gt:
            raise BopFormatError(f"{gt_path} has no image {im_id} (selected by the frame list / im_ids)")
        gt = scene_gt[im_id]
        info = gt_info.get(im_id)
        if info is None or len(info) != len(gt):
            count = "no entry" if info is None else f"{len(info)} instances"
            raise BopFormatError(f"{info_path}: image {im_id} has {count} but {gt_path} lists {len(gt)}")
        if im_id not in cameras:
            raise BopFormatError(f"{cam_path} has no camera for image {im_id}")
        for k, inst in enumerate(gt):
            if inst["obj_id"] not in all_ids:
                raise BopFormatError(
                    f"{gt_path}: image {im_id} instance {k} has object id {inst['obj_id']}, "
                    f"which is not in {config.models_dir}/models_info.json"
                )
        kept = [k for k, inst in enumerate(gt) if keep is None or inst["obj_id"] in keep]
        frames.append(
            _frame_source(dataset_root, scene_dir, scene_id, im_id, gt, info, kept, cameras[im_id], config, camera_size)
        )
    return frames


def _frame_source(
    dataset_root: Path,
    scene_dir: Path,
    scene_id: int,
    im_id: int,
    gt: list[dict],
    info: list[dict],
    kept: list[int],
    camera: dict,
    config: ImportConfig,
    camera_size: tuple[int, int] | None,
) -> _FrameSource:
    rgb = _find_rgb(scene_dir, im_id)
    size = _image_size(rgb, scene_dir)
    if camera_size is not None and size != camera_size:
        raise BopFormatError(
            f"{rgb} is {size[1]}x{size[0]} but {dataset_root / 'camera.json'} says {camera_size[1]}x{camera_size[0]}"
        )
    K = camera["cam_K"]
    if not (0.0 < K[0, 2] < size[1] and 0.0 < K[1, 2] < size[0]):
        raise BopFormatError(
            f"{scene_dir / 'scene_camera.json'}: image {im_id} has its principal point "
            f"({K[0, 2]}, {K[1, 2]}) outside the {size[1]}x{size[0]} image {rgb}"
        )
    depth = None
    if config.with_depth:
        if camera["depth_scale"] is None:
            raise BopFormatError(
                f"{scene_dir / 'scene_camera.json'}: image {im_id} has no depth_scale (needed for depth)"
            )
        depth = scene_dir / "depth" / f"{im_id:06d}.png"
        _check_same_size(depth, size, rgb, scene_dir)
    masks = None
    if config.with_masks:
        masks = tuple(scene_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png" for k in kept)
        # Existence only: train_pbr has ~20 masks per image, too many to open twice; sizes are checked on decode.
        for mask in masks:
            if not mask.is_file():
                raise BopFormatError(f"{mask} is missing (instance of image {im_id} in {scene_dir / 'scene_gt.json'})")
            _check_inside(mask, scene_dir)
    return _FrameSource(
        scene_id=scene_id,
        im_id=im_id,
        rgb=rgb,
        size=size,
        K=K,
        depth=depth,
        depth_scale=camera["depth_scale"],
        masks=masks,
        obj_id=np.array([gt[k]["obj_id"] for k in kept], np.int32),
        R=np.array([gt[k]["cam_R_m2c"] for k in kept], np.float32).reshape(-1, 3, 3),
        t=(np.array([gt[k]["cam_t_m2c"] for k in kept], np.float64).reshape(-1, 3) / 1000.0).astype(np.float32),
        bbox_obj=np.array([info[k]["bbox_obj"] for k in kept], np.float32).reshape(-1, 4),
        bbox_visib=np.array([info[k]["bbox_visib"] for k in kept], np.float32).reshape(-1, 4),
        px_count_all=np.array([info[k]["px_count_all"] for k in kept], np.int32),
        px_count_visib=np.array([info[k]["px_count_visib"] for k in kept], np.int32),
        visib_fract=np.array([info[k]["visib_fract"] for k in kept], np.float32),
        dropped=len(gt) - len(kept),
    )


def _find_rgb(scene_dir: Path, im_id: int) -> Path:
    for suffix in RGB_SUFFIXES:
        path = scene_dir / "rgb" / f"{im_id:06d}{suffix}"
        if path.is_file():
            return path
    raise BopFormatError(
        f"{scene_dir / 'rgb' / f'{im_id:06d}.png'} (or .jpg) is missing: image {im_id} of {scene_dir / 'scene_gt.json'}"
    )


def _check_inside(path: Path, scene_dir: Path) -> Path:
    """A scene folder may itself be a symlink (e.g. onto shared storage), but its files must not lead out of it."""
    if path.is_symlink() and not path.resolve().is_relative_to(scene_dir.resolve()):
        raise BopFormatError(f"{path} is a symlink to {path.resolve()}, outside its scene folder {scene_dir}")
    return path


def _image_size(path: Path, scene_dir: Path) -> tuple[int, int]:
    """(height, width) from the file header only."""
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    _check_inside(path, scene_dir)
    try:
        with Image.open(path) as image:
            return image.height, image.width
    except (OSError, ValueError) as err:
        raise BopFormatError(f"{path} is not a readable image: {err}") from None


def _check_same_size(path: Path, size: tuple[int, int], rgb: Path, scene_dir: Path) -> None:
    other = _image_size(path, scene_dir)
    if other != size:
        raise BopFormatError(f"{path} is {other[1]}x{other[0]} but {rgb} is {size[1]}x{size[0]}")


def _run_import_tasks(tasks: list[tuple], workers: int, bar: tqdm) -> None:
    if workers == 1 or len(tasks) <= 1:
        for task in tasks:
            _write_import_shard(*task)
            bar.update(len(task[2]))
        return
    # 'spawn': the parent may hold threads (torch, BLAS) that a forked child would inherit in a locked state.
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(_write_import_shard, *task): len(task[2]) for task in tasks}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_EXCEPTION)
            for future in finished:
                if future.exception() is not None:
                    # Shards already running finish and stay valid (a rerun skips them); queued ones are dropped.
                    pool.shutdown(cancel_futures=True)
                    raise future.exception()
                bar.update(pending.pop(future))


def _write_import_shard(
    out_dir: Path, shard_index: int, frames: list[_FrameSource], meta: ObjectSetMeta, source: str, config: dict
) -> ShardRecord:
    """Read and label the frames of one shard and commit it; the writer removes its temp file on any error."""
    with ShardWriter(
        out_dir,
        shard_index,
        objects=meta,
        source=source,
        seed=-1,
        config=config,
        image_encoding=config["image_encoding"],
        jpeg_quality=config["jpeg_quality"],
    ) as writer:
        for frame in frames:
            writer.add(_read_frame(frame, meta))
        return writer.commit()


def _read_frame(src: _FrameSource, meta: ObjectSetMeta) -> Frame:
    """Decode one validated BOP frame and label it: IBB-32 keypoints are projected from the pose and the 3D box."""
    image = _decode(src.rgb, decode_image)
    if image.shape[:2] != src.size:
        raise BopFormatError(f"{src.rgb} decodes to {image.shape[1]}x{image.shape[0]}, its header says otherwise")
    classes = meta.class_index(src.obj_id)
    keypoints = np.array(
        [project_points(meta.keypoints_ibb[c], R, t, src.K) for c, R, t in zip(classes, src.R, src.t, strict=True)],
        np.float32,
    ).reshape(-1, meta.keypoints_ibb.shape[1], 2)
    labels = FrameLabels(
        obj_id=src.obj_id,
        R=src.R,
        t=src.t,
        bbox_obj=src.bbox_obj,
        bbox_visib=src.bbox_visib,
        px_count_all=src.px_count_all,
        px_count_visib=src.px_count_visib,
        visib_fract=src.visib_fract,
        keypoints_2d=keypoints,
    )
    depth = None
    if src.depth is not None:
        raw = _decode(src.depth, _decode_single_channel)
        depth = (raw.astype(np.float64) * (src.depth_scale / 1000.0)).astype(np.float32)
    mask = None
    if src.masks is not None:
        mask = np.zeros(src.size, np.uint16)
        # BOP's visible masks do not overlap; if a dataset's do, the later instance wins the pixel.
        for k, path in enumerate(src.masks):
            instance = _decode(path, _decode_single_channel)
            if instance.shape != src.size:
                raise BopFormatError(f"{path} is {instance.shape[1]}x{instance.shape[0]}, its image {src.rgb} is not")
            mask[instance > 0] = k + 1
    return Frame(
        image=image, K=src.K, scene_id=src.scene_id, im_id=src.im_id, labels=labels, depth=depth, mask_visib=mask
    )


def _decode_single_channel(data: bytes) -> np.ndarray:
    array = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None or array.ndim != 2:
        raise ValueError("not a single-channel PNG")
    return array


def _decode(path: Path, decoder: Any) -> np.ndarray:
    try:
        return decoder(path.read_bytes())
    except (OSError, ValueError) as err:
        raise BopFormatError(f"{path} cannot be decoded: {err}") from None


# ---------------------------------------------------------------------------------------------------------------------
# Export: shards -> a BOP dataset.


@dataclass(frozen=True)
class ExportSummary:
    out_root: Path
    split: str
    scenes: int
    frames: int
    instances: int
    with_depth: bool
    with_masks: bool

    def format(self) -> str:
        extras = [name for name, on in (("depth", self.with_depth), ("mask_visib", self.with_masks)) if on]
        return (
            f"{self.out_root / self.split}: {self.scenes} scenes, {self.frames} frames, {self.instances} instances "
            f"(rgb{''.join(', ' + e for e in extras)})"
        )


def export_bop(
    shards_dir: Path,
    out_root: Path,
    split: str = "train_synt",
    *,
    with_depth: bool | None = None,
    with_masks: bool | None = None,
    progress: bool = True,
) -> ExportSummary:
    """Write the frames of a shard dataset as the BOP split `<out_root>/<split>`, one scene folder per scene_id.

    with_depth / with_masks: None writes them if the shards hold them; True requires them. Images are written as
    stored (JPEG bytes as .jpg, PNG as .png), so the export is lossless with respect to the shards. Each scene folder
    is written under a temp name and renamed when complete; existing scene folders are an error, not overwritten.
    Also writes `<out_root>/camera.json` (from the first frame) and `<out_root>/models/models_info.json`.
    """
    check_split(split)
    with DatasetReader(Path(shards_dir)) as reader:
        return _export(reader, Path(shards_dir), Path(out_root), split, with_depth, with_masks, progress)


def _export(
    reader: DatasetReader,
    shards_dir: Path,
    out_root: Path,
    split: str,
    with_depth: bool | None,
    with_masks: bool | None,
    progress: bool,
) -> ExportSummary:
    first = reader[0]
    with_depth = _resolve_optional("depth", with_depth, first.depth is not None, shards_dir)
    with_masks = _resolve_optional("mask_visib", with_masks, first.mask_visib is not None, shards_dir)
    split_dir = out_root / split
    scenes = {int(s): np.flatnonzero(reader.scene_ids == s) for s in np.unique(reader.scene_ids)}
    for scene_id, indices in scenes.items():
        if (split_dir / f"{scene_id:06d}").exists():
            raise BopFormatError(f"{split_dir / f'{scene_id:06d}'} already exists; export into an empty split folder")
        im_ids = reader.im_ids[indices]
        if len(np.unique(im_ids)) != len(im_ids):
            raise BopFormatError(f"{shards_dir}: scene {scene_id} has the same im_id in more than one frame")
    height, width = first.image.shape[:2]
    camera = camera_info(first.K, width, height, EXPORT_DEPTH_SCALE)
    models_info = models_info_json(reader.objects.models_info)
    # Several splits may share a root (train_synt and test), but not with another camera or object set.
    for path, content in ((out_root / "camera.json", camera), (out_root / "models" / "models_info.json", models_info)):
        if path.exists() and load_json(path) != json.loads(json.dumps(content)):
            raise BopFormatError(f"{path} exists with other content than this export's; export into another root")
    split_dir.mkdir(parents=True, exist_ok=True)
    (out_root / "models").mkdir(exist_ok=True)
    save_json(out_root / "models" / "models_info.json", models_info)
    save_camera(out_root / "camera.json", camera)
    bar = tqdm(total=len(reader), unit="frame", desc=f"export {split_dir}", disable=not progress)
    with bar:
        for scene_id, indices in scenes.items():
            order = indices[np.argsort(reader.im_ids[indices])]
            _export_scene(reader, order, split_dir, scene_id, with_depth, with_masks, bar)
    return ExportSummary(
        out_root=out_root,
        split=split,
        scenes=len(scenes),
        frames=len(reader),
        instances=sum(r.instances for r in reader.shards),
        with_depth=with_depth,
        with_masks=with_masks,
    )


def _resolve_optional(name: str, wanted: bool | None, present: bool, shards_dir: Path) -> bool:
    if wanted and not present:
        raise BopFormatError(f"{shards_dir} holds no {name}; export without it")
    return present if wanted is None else wanted


def _export_scene(
    reader: DatasetReader,
    indices: np.ndarray,
    split_dir: Path,
    scene_id: int,
    with_depth: bool,
    with_masks: bool,
    bar: tqdm,
) -> None:
    final = split_dir / f"{scene_id:06d}"
    temp = split_dir / f"{scene_id:06d}.tmp-{os.getpid()}"
    shutil.rmtree(temp, ignore_errors=True)
    try:
        for sub, on in (("rgb", True), ("depth", with_depth), ("mask_visib", with_masks)):
            if on:
                (temp / sub).mkdir(parents=True)
        scene_gt, gt_info, cameras = {}, {}, {}
        for i in indices:
            i = int(i)
            _, im_id, K, labels = reader.labels(i)
            data = reader.image_bytes(i)
            (temp / "rgb" / f"{im_id:06d}{_image_suffix(data)}").write_bytes(data)
            if with_depth or with_masks:
                _write_depth_and_masks(reader[i], temp, im_id, with_depth, with_masks)
            scene_gt[im_id] = [
                {"cam_R_m2c": R, "cam_t_m2c": t.astype(np.float64) * 1000.0, "obj_id": int(o)}
                for R, t, o in zip(labels.R, labels.t, labels.obj_id, strict=True)
            ]
            gt_info[im_id] = [
                {
                    "bbox_obj": labels.bbox_obj[k],
                    "bbox_visib": labels.bbox_visib[k],
                    "px_count_all": labels.px_count_all[k],
                    "px_count_visib": labels.px_count_visib[k],
                    "visib_fract": labels.visib_fract[k],
                }
                for k in range(len(labels))
            ]
            cameras[im_id] = {"cam_K": K, "depth_scale": EXPORT_DEPTH_SCALE}
            bar.update(1)
        save_scene_gt(temp / "scene_gt.json", scene_gt)
        save_scene_gt_info(temp / "scene_gt_info.json", gt_info)
        save_scene_camera(temp / "scene_camera.json", cameras)
        os.rename(temp, final)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise


def _image_suffix(data: bytes) -> str:
    if data[:2] == b"\xff\xd8":
        return ".jpg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    raise BopFormatError(f"stored image bytes are neither JPEG nor PNG (starts with {data[:8]!r})")


def _write_depth_and_masks(frame: Frame, scene_dir: Path, im_id: int, with_depth: bool, with_masks: bool) -> None:
    if with_depth:
        if frame.depth is None:
            raise BopFormatError(f"scene {frame.scene_id} image {im_id} has no depth, unlike the first frame")
        (scene_dir / "depth" / f"{im_id:06d}.png").write_bytes(encode_depth(frame.depth))
    if with_masks:
        if frame.mask_visib is None:
            raise BopFormatError(f"scene {frame.scene_id} image {im_id} has no mask_visib, unlike the first frame")
        for k in range(len(frame.labels)):
            mask = np.where(frame.mask_visib == k + 1, 255, 0).astype(np.uint8)
            ok, png = cv2.imencode(".png", mask)
            if not ok:
                raise BopFormatError(f"OpenCV could not encode the mask of scene {frame.scene_id} image {im_id}")
            (scene_dir / "mask_visib" / f"{im_id:06d}_{k:06d}.png").write_bytes(png.tobytes())
