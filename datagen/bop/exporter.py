"""Export: shards -> a BOP split, one scene folder per scene_id, each published by one folder rename (docs/bop.md)."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datagen.bop.io import (
    BopFormatError,
    DatasetPaths,
    ScenePaths,
    boxes_to_bop,
    load_json,
    models_info_json,
    models_info_path,
    save_camera,
    save_json,
    save_scene_camera,
    save_scene_gt,
    save_scene_gt_info,
)
from datagen.bop.selection import check_split
from datagen.format.camera import Camera
from datagen.format.codecs import DEPTH_UNITS_PER_METRE, encode_depth, image_encoding_of, write_image
from datagen.format.shards import DatasetReader, Frame

# BOP's depth_scale (millimetres per stored unit) of the depth this project writes (`encode_depth`: 0.1 mm, as BOP
# ycbv); import reads whatever scene_camera.json says.
EXPORT_DEPTH_SCALE = 1000.0 / DEPTH_UNITS_PER_METRE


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
    verify_checksums: bool = True,
) -> ExportSummary:
    """Write the frames of a shard dataset as the BOP split `<out_root>/<split>`, one scene folder per scene_id.

    with_depth / with_masks: None writes them if the shards hold them; True requires them. Images are written as
    stored (JPEG bytes as .jpg, PNG as .png), so the export is lossless with respect to the shards. Each scene folder
    is written under a temp name and renamed when complete; existing scene folders are an error, not overwritten.
    Also writes `<out_root>/camera.json` (from the first frame) and `<out_root>/models/models_info.json`.
    """
    check_split(split)
    shards_dir, paths = Path(shards_dir), DatasetPaths(Path(out_root))
    with DatasetReader(shards_dir, verify_checksums=verify_checksums) as reader:
        first = reader[0]
        with_depth = _resolve_optional("depth", with_depth, first.depth is not None, shards_dir)
        with_masks = _resolve_optional("mask_visib", with_masks, first.mask_visib is not None, shards_dir)
        scenes = {int(s): np.flatnonzero(reader.scene_ids == s) for s in np.unique(reader.scene_ids)}
        for scene_id, indices in scenes.items():
            if paths.scene(split, scene_id).dir.exists():
                raise BopFormatError(
                    f"{paths.scene(split, scene_id).dir} already exists; export into an empty split folder"
                )
            im_ids = reader.im_ids[indices]
            if len(np.unique(im_ids)) != len(im_ids):
                raise BopFormatError(f"{shards_dir}: scene {scene_id} has the same im_id in more than one frame")
        _write_dataset_files(reader, first, paths)
        paths.split_dir(split).mkdir(parents=True, exist_ok=True)
        bar = tqdm(total=len(reader), unit="frame", desc=f"export {paths.split_dir(split)}", disable=not progress)
        with bar:
            for scene_id, indices in scenes.items():
                order = indices[np.argsort(reader.im_ids[indices])]
                with _scene_folder(paths.scene(split, scene_id).dir) as scene:
                    _export_scene(reader, order, scene, with_depth, with_masks, bar)
        return ExportSummary(
            out_root=paths.root,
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


def _write_dataset_files(reader: DatasetReader, first: Frame, paths: DatasetPaths) -> None:
    """`<root>/camera.json` and `<root>/models/models_info.json`, after checking any existing ones match."""
    camera = _frame_camera(reader, 0, first.K).to_bop_camera_json(EXPORT_DEPTH_SCALE)
    models_info = models_info_json(reader.objects.models_info)
    models_info_file = models_info_path(paths.models_dir())
    # Several splits may share a root (train_synt and test), but not with another camera or object set.
    for path, content in ((paths.camera, camera), (models_info_file, models_info)):
        if path.exists() and load_json(path) != json.loads(json.dumps(content)):
            raise BopFormatError(f"{path} exists with other content than this export's; export into another root")
    paths.root.mkdir(parents=True, exist_ok=True)
    paths.models_dir().mkdir(exist_ok=True)
    save_json(models_info_file, models_info)
    save_camera(paths.camera, camera)


@contextmanager
def _scene_folder(final: Path) -> Iterator[ScenePaths]:
    """A temp scene folder `<scene>.tmp-<pid>` beside `final`, renamed to it when the block ends, removed on error.

    A folder rename, not datagen.format.atomic's file rename: a scene is many files (rgb, depth, masks, three JSON
    files) that must appear together, and renaming their folder is the one atomic step that publishes them all.
    """
    temp = final.with_name(f"{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(temp, ignore_errors=True)
    try:
        yield ScenePaths(temp)
        os.rename(temp, final)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        raise


def _export_scene(
    reader: DatasetReader, indices: np.ndarray, scene: ScenePaths, with_depth: bool, with_masks: bool, bar: tqdm
) -> None:
    for folder, on in ((scene.rgb_dir, True), (scene.depth_dir, with_depth), (scene.mask_visib_dir, with_masks)):
        if on:
            folder.mkdir(parents=True)
    scene_gt, gt_info, cameras = {}, {}, {}
    for i in indices:
        i = int(i)
        _, im_id, K, labels = reader.labels(i)
        data = reader.image_bytes(i)
        scene.rgb(im_id, _image_suffix(data)).write_bytes(data)
        if with_depth or with_masks:
            _write_depth_and_masks(reader[i], scene, im_id, with_depth, with_masks)
        scene_gt[im_id] = [
            {"cam_R_m2c": R, "cam_t_m2c": t.astype(np.float64) * 1000.0, "obj_id": int(o)}
            for R, t, o in zip(labels.R, labels.t, labels.obj_id, strict=True)
        ]
        bbox_obj, bbox_visib = boxes_to_bop(labels.bbox_obj), boxes_to_bop(labels.bbox_visib)
        gt_info[im_id] = [
            {
                "bbox_obj": bbox_obj[k],
                "bbox_visib": bbox_visib[k],
                "px_count_all": labels.px_count_all[k],
                "px_count_visib": labels.px_count_visib[k],
                "visib_fract": labels.visib_fract[k],
            }
            for k in range(len(labels))
        ]
        cameras[im_id] = _frame_camera(reader, i, K)
        bar.update(1)
    save_scene_gt(scene.scene_gt, scene_gt)
    save_scene_gt_info(scene.scene_gt_info, gt_info)
    save_scene_camera(scene.scene_camera, cameras, EXPORT_DEPTH_SCALE)


def _frame_camera(reader: DatasetReader, i: int, K: np.ndarray) -> Camera:  # noqa: N803
    """The camera of frame i (its K, stored or read already, with its image size)."""
    height, width = (int(v) for v in reader.image_sizes[i])
    return Camera.from_K(K, width, height, f"{reader.root}: frame {i} K")


def _image_suffix(data: bytes) -> str:
    encoding = image_encoding_of(data)
    if encoding is None:
        raise BopFormatError(f"stored image bytes are neither JPEG nor PNG (starts with {data[:8]!r})")
    return {"jpeg": ".jpg", "png": ".png"}[encoding]


def _write_depth_and_masks(frame: Frame, scene: ScenePaths, im_id: int, with_depth: bool, with_masks: bool) -> None:
    if with_depth:
        if frame.depth is None:
            raise BopFormatError(f"scene {frame.scene_id} image {im_id} has no depth, unlike the first frame")
        scene.depth(im_id).write_bytes(encode_depth(frame.depth))
    if with_masks:
        if frame.mask_visib is None:
            raise BopFormatError(f"scene {frame.scene_id} image {im_id} has no mask_visib, unlike the first frame")
        for k in range(len(frame.labels)):
            write_image(scene.mask_visib(im_id, k), np.where(frame.mask_visib == k + 1, 255, 0).astype(np.uint8))
