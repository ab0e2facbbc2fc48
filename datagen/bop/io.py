"""BOP files: the dataset layout (every path template written once, like bop_toolkit's dataset_params `*_tpath`) and
reading / writing the JSON files, in the spirit of bop_toolkit's inout.py. Values are in BOP's units (mm).

The layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md): `<root>/camera.json`,
`<root>/models/models_info.json`, and per scene folder `<root>/<split>/<scene_id:06d>/`: `rgb/<im_id:06d>.png|jpg`,
`depth/<im_id:06d>.png`, `mask_visib/<im_id:06d>_<gt_id:06d>.png`, `scene_gt.json`, `scene_gt_info.json`,
`scene_camera.json`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datagen.format.atomic import write_text_atomic
from datagen.format.camera import Camera
from datagen.format.label_rules import NO_BOX
from datagen.importing import ImportFormatError

RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
GT_KEYS = ("cam_R_m2c", "cam_t_m2c", "obj_id")
GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")
MODELS_INFO = "models_info.json"
# The models folders BOP ships, in the order an import looks for models_info.json.
MODELS_DIRS = ("models", "models_eval")


# BOP's renderer (OpenGL) puts pixel i on [i, i + 1) of the coordinates K projects to, so the centre of BOP's pixel i
# is at i + 0.5; the shards use OpenCV's convention (pixel i centred at i, docs/shard-format.md). BOP boxes are pixel
# indices of BOP's masks: at the boundary their x, y move by this offset (widths and heights are the same).
BOP_PIXEL_OFFSET = 0.5


class BopFormatError(ImportFormatError):
    """A BOP dataset, list file or export target that cannot be used; the message names the file and the problem."""


# ---------------------------------------------------------------------------------------------------------------------
# The layout: every BOP path of this project is spelled here.


@dataclass(frozen=True)
class ScenePaths:
    """The files of one scene folder `<root>/<split>/<scene_id:06d>/` (or of its temp folder during an export)."""

    dir: Path

    @property
    def scene_gt(self) -> Path:
        return self.dir / "scene_gt.json"

    @property
    def scene_gt_info(self) -> Path:
        return self.dir / "scene_gt_info.json"

    @property
    def scene_camera(self) -> Path:
        return self.dir / "scene_camera.json"

    @property
    def rgb_dir(self) -> Path:
        return self.dir / "rgb"

    @property
    def depth_dir(self) -> Path:
        return self.dir / "depth"

    @property
    def mask_visib_dir(self) -> Path:
        return self.dir / "mask_visib"

    def rgb(self, im_id: int, suffix: str = ".png") -> Path:
        return self.rgb_dir / f"{im_id:06d}{suffix}"

    def depth(self, im_id: int) -> Path:
        return self.depth_dir / f"{im_id:06d}.png"

    def mask_visib(self, im_id: int, gt_id: int) -> Path:
        return self.mask_visib_dir / f"{im_id:06d}_{gt_id:06d}.png"

    def find_rgb(self, im_id: int) -> Path | None:
        """The rgb file of an image, whichever of RGB_SUFFIXES it has; None when there is none."""
        for suffix in RGB_SUFFIXES:
            path = self.rgb(im_id, suffix)
            if path.is_file():
                return path
        return None


def scene_dir_name(scene_id: int) -> str:
    return f"{scene_id:06d}"


@dataclass(frozen=True)
class DatasetPaths:
    """The dataset-level files of a BOP root and its scene folders."""

    root: Path

    @property
    def camera(self) -> Path:
        return self.root / "camera.json"

    def models_dir(self, name: str = MODELS_DIRS[0]) -> Path:
        return self.root / name

    def split_dir(self, split: str) -> Path:
        return self.root / split

    def scene(self, split: str, scene_id: int) -> ScenePaths:
        return ScenePaths(self.split_dir(split) / scene_dir_name(scene_id))


def models_info_path(models_dir: Path) -> Path:
    return Path(models_dir) / MODELS_INFO


def _holds_scenes(folder: Path) -> bool:
    return folder.is_dir() and any(d.name.isdecimal() and d.is_dir() for d in folder.iterdir())


def scene_folders(split_dir: Path) -> dict[int, ScenePaths]:
    """The scene folders of a split (six-digit names), by scene id."""
    if not split_dir.is_dir():
        root = split_dir.parent
        splits = [d.name for d in sorted(root.iterdir()) if _holds_scenes(d)] if root.is_dir() else []
        raise BopFormatError(f"{split_dir} is missing: {root} has the splits {splits} (folders of scene folders)")
    scenes = {int(d.name): ScenePaths(d) for d in split_dir.iterdir() if d.name.isdecimal() and d.is_dir()}
    if not scenes:
        raise BopFormatError(f"{split_dir} holds no scene folders (six-digit names)")
    return scenes


# ---------------------------------------------------------------------------------------------------------------------
# JSON files.


def load_json(path: Path) -> Any:
    """Read a JSON file; a missing or malformed file is a BopFormatError naming it."""
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path} is missing")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise BopFormatError(f"{path} cannot be read as text: {err}") from None

    def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        # json.loads would keep the last of repeated keys silently (a merged or damaged file).
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise BopFormatError(f"{path} has the key {key!r} more than once in one object")
            seen.add(key)
        return dict(pairs)

    try:
        return json.loads(text, object_pairs_hook=unique_keys)
    except json.JSONDecodeError as err:
        raise BopFormatError(f"{path} is not valid JSON: {err}") from None


def save_json(path: Path, content: dict) -> None:
    """Write a JSON object in bop_toolkit's layout (one top-level entry per line), via a temp file and a rename."""
    lines = [f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in content.items()]
    write_text_atomic(Path(path), "{\n" + ",\n".join(lines) + "\n}\n")


def _image_keyed(raw: Any, path: Path) -> dict[int, Any]:
    if not isinstance(raw, dict):
        raise BopFormatError(f"{path} must be a JSON object keyed by image id")
    keyed: dict[int, Any] = {}
    spelled: dict[int, str] = {}
    for key, value in raw.items():
        try:
            im_id = int(key)
        except ValueError:
            raise BopFormatError(f"{path} has the key {key!r}, which is not an integer image id") from None
        if im_id in keyed:
            raise BopFormatError(f"{path} has image {im_id} twice (keys {spelled[im_id]!r} and {key!r})")
        keyed[im_id], spelled[im_id] = value, key
    return keyed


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


def load_scene_gt(path: Path) -> dict[int, list[dict]]:
    """scene_gt.json -> {im_id: [{'cam_R_m2c': (3, 3), 'cam_t_m2c': (3,) mm, 'obj_id': int}, ...]}."""
    scene_gt = _image_keyed(load_json(path), path)
    for where, inst in _instances(scene_gt, path, GT_KEYS):
        inst["cam_R_m2c"] = _array(inst["cam_R_m2c"], 9, path, f"{where} cam_R_m2c").reshape(3, 3)
        inst["cam_t_m2c"] = _array(inst["cam_t_m2c"], 3, path, f"{where} cam_t_m2c")
        inst["obj_id"] = _scalar(inst["obj_id"], int, path, f"{where} obj_id")
    return scene_gt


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


def boxes_from_bop(boxes: np.ndarray) -> np.ndarray:
    """BOP boxes (n, 4) x, y, w, h -> the shards' pixel convention (float32): x, y + 0.5; NO_BOX is kept."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    out = boxes + [BOP_PIXEL_OFFSET, BOP_PIXEL_OFFSET, 0.0, 0.0]
    out[np.all(boxes == NO_BOX, axis=1)] = NO_BOX
    return out.astype(np.float32)


def boxes_to_bop(boxes: np.ndarray) -> np.ndarray:
    """Shard boxes (n, 4) -> BOP's integer boxes (int64): x, y - 0.5, all rounded half up; NO_BOX is kept.

    The inverse of boxes_from_bop on BOP's integer boxes (an import then an export gives BOP's numbers back).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    out = np.floor(boxes - [BOP_PIXEL_OFFSET, BOP_PIXEL_OFFSET, 0.0, 0.0] + 0.5).astype(np.int64)
    out[np.all(boxes == NO_BOX, axis=1)] = NO_BOX
    return out


def load_scene_camera(path: Path) -> dict[int, dict]:
    """scene_camera.json -> {im_id: {'cam_K': as stored, 'depth_scale': float | None}} (cam_R_w2c etc. are not used).

    cam_K stays as stored: it describes a camera only with its image's size, where Camera.from_bop checks it.
    """
    cameras = _image_keyed(load_json(path), path)
    for im_id, cam in cameras.items():
        if not isinstance(cam, dict):
            raise BopFormatError(f"{path}: image {im_id} must map to a camera entry (cam_K, depth_scale)")
        if "depth_scale" in cam:
            cam["depth_scale"] = _scalar(cam["depth_scale"], float, path, f"image {im_id} depth_scale")
        else:
            cam["depth_scale"] = None
    return cameras


def save_scene_camera(path: Path, cameras: dict[int, Camera], depth_scale: float) -> None:
    """Write scene_camera.json: each image's Camera.to_bop entry (cam_K row-major) and the depth_scale of all."""
    content = {
        str(im_id): {**camera.to_bop(), "depth_scale": float(depth_scale)} for im_id, camera in sorted(cameras.items())
    }
    save_json(path, content)


def load_camera(path: Path) -> Camera:
    """The camera of a dataset-level camera.json (cx, cy, fx, fy, width, height; its depth_scale is not used)."""
    return Camera.from_bop_camera_json(load_json(path), str(path))


def save_camera(path: Path, content: dict) -> None:
    """Write camera.json (Camera.to_bop_camera_json's content)."""
    write_text_atomic(Path(path), json.dumps(content, indent=2, sort_keys=True) + "\n")


def models_info_json(models_info: dict) -> dict:
    """models_info.json content (mm, as BOP), keyed by str(obj_id) in ascending id order."""
    return {str(k): models_info[k] for k in sorted(models_info, key=int)}
