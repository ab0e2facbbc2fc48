"""Import: BOP scene folders -> shards. Every selected file is checked before anything is written (docs/bop.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pydantic import Field, field_serializer, field_validator

from datagen.bop.io import (
    MODELS_DIRS,
    BopFormatError,
    DatasetPaths,
    ScenePaths,
    boxes_from_bop,
    load_camera,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    models_info_path,
    scene_folders,
)
from datagen.bop.selection import check_split, listed_frames
from datagen.format.camera import Camera
from datagen.format.cli import note
from datagen.format.codecs import decode_image, decode_single_channel
from datagen.format.geometry import project_points
from datagen.format.objects import ObjectSetMeta, read_models_info
from datagen.format.shards import Frame, FrameLabels
from datagen.importing import (
    ImportOptions,
    ImportSummary,
    check_inside,
    check_instance_labels,
    decode,
    image_size,
    read_bytes,
    selection_digest,
    sorted_ids,
    write_import_shards,
)
from datagen.objects import load_bop_models

# BOP's dataset names (bop_toolkit's dataset_params): a results file is METHOD_DATASET-SPLIT.csv with one of them.
BOP_DATASET_NAMES = ("lm", "lmo", "tless", "tudl", "tyol", "ruapc", "icmi", "icbin", "itodd", "hb", "hbs", "ycbv",
                     "hope", "hopev2", "hot3d", "handal", "ipd", "xyzibd", "itoddmv")  # fmt: skip
# Letters and digits only: '_' and '-' separate the parts of a results file name.
BOP_NAME_PATTERN = r"^[a-z0-9]+$"


class ImportConfig(ImportOptions):
    """Everything that determines an imported BOP dataset: the shared import options and BOP's own (the `datagen
    import-bop` flags take their defaults and help from here). Stored in the manifest, so a resume must match it."""

    dataset_root: Path = Field(description="BOP dataset root, e.g. .../ycbv")
    split: str = Field(min_length=1, description="split folder under the root: test, train_real, train_pbr, ...")
    models_dir: Path | None = Field(None, description="BOP models dir (default: ROOT/models, models_eval)")
    scene_ids: list[int] | None = Field(None, description="comma-separated scene ids (default: all, or the lists')")
    im_ids: list[int] | None = Field(
        None, description="comma-separated image ids, in every selected scene (default: all)"
    )
    keyframes_file: Path | None = Field(None, description="YCB-V keyframe.txt (lines 0048/000001) (default: none)")
    targets_file: Path | None = Field(
        None, description="BOP targets JSON, e.g. test_targets_bop19.json (default: none)"
    )
    with_depth: bool | None = Field(
        None, description="import depth/ (default: if every selected scene has it, as export-bop writes it)"
    )
    with_masks: bool | None = Field(
        None, description="import mask_visib/ as one label image (default: if every selected scene has it)"
    )
    bop_dataset: str | None = Field(
        None,
        pattern=BOP_NAME_PATTERN,
        description="BOP dataset name (e.g. ycbv) recorded in the shards and naming results files "
        "yolopose_NAME-SPLIT.csv (default: the root folder's name, lower case, letters and digits only)",
    )

    @field_serializer("dataset_root", "models_dir", "keyframes_file", "targets_file")
    def _absolute(self, value: Path | None) -> str | None:
        # Stored in the manifest: absolute paths make a resume from another working directory match.
        return None if value is None else str(value.expanduser().absolute())

    @field_validator("split")
    @classmethod
    def _plain_split(cls, value: str) -> str:
        return check_split(value)

    @field_validator("im_ids")
    @classmethod
    def _sorted_im_ids(cls, value: list[int] | None) -> list[int] | None:
        return sorted_ids(value)

    def with_bop_dataset(self) -> ImportConfig:
        """This config with bop_dataset filled in: the root folder's name, lower case, letters and digits only
        (`/data/bop/ycbv` -> ycbv); a note on stderr when that is not a BOP dataset name."""
        if self.bop_dataset is not None:
            return self
        folder = self.dataset_root.expanduser().absolute().name
        name = re.sub(r"[^a-z0-9]", "", folder.lower()) or "bop"
        if name not in BOP_DATASET_NAMES:
            note(
                f"the root folder {folder!r} is not a BOP dataset name ({', '.join(BOP_DATASET_NAMES)}); "
                f"the shards record {name!r} (give --bop-dataset NAME for another)"
            )
        return self.model_copy(update={"bop_dataset": name})

    def with_models_dir(self) -> ImportConfig:
        """This config with models_dir filled in: BOP ships `models/` and `models_eval/`, the first with models_info."""
        if not self.dataset_root.is_dir():
            raise BopFormatError(f"{self.dataset_root} is not a directory (expected a BOP dataset root)")
        if self.models_dir is not None:
            return self
        for name in MODELS_DIRS:
            models_dir = DatasetPaths(self.dataset_root).models_dir(name)
            if models_info_path(models_dir).is_file():
                return self.model_copy(update={"models_dir": models_dir})
        raise BopFormatError(
            f"{self.dataset_root} has no models/models_info.json or models_eval/models_info.json; "
            "give the models directory (--models DIR)"
        )


@dataclass(frozen=True)
class _FrameSource:
    """One BOP image and its kept instances, validated and in shard units (metres), ready for a worker."""

    scene_id: int
    im_id: int
    rgb: Path
    camera: Camera  # cam_K with the rgb file's size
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
    where: tuple[str, ...]  # each kept instance named for errors: "<scene dir>: image 1 instance 2"

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the rgb file."""
        return self.camera.height, self.camera.width

    def label_fields(self) -> dict[str, np.ndarray]:
        """The instance labels known before decoding (shard units), by FrameLabels name."""
        names = ("R", "t", "bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "visib_fract")
        return {name: getattr(self, name) for name in names}


@dataclass(frozen=True)
class _Checks:
    """What every selected frame is checked against."""

    config: ImportConfig  # with models_dir filled in
    all_ids: set[int]  # every object id of models_info.json
    camera: Camera | None  # the root's camera.json, if it has one

    @property
    def camera_json(self) -> Path:
        return DatasetPaths(self.config.dataset_root).camera


def import_bop(config: ImportConfig, out_dir: Path, *, workers: int = 1, progress: bool = True) -> ImportSummary:
    """Import (or resume importing) the frames `config` selects of `<dataset_root>/<split>` into a shard dataset.

    Shard s holds frames s*k .. s*k+k-1 of the sorted (scene_id, im_id) selection (k = frames_per_shard), so a rerun
    gives the same shards and skips those already in the manifest. Every selected scene, list file, image header,
    depth and mask file is checked before anything is written: bad input raises BopFormatError (CameraError for
    intrinsics, from datagen.format.camera's one check of them) and leaves no files.
    `workers` and `progress` do not change the dataset, so they are not part of the config.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    config = config.with_models_dir()
    # Everything cheap is checked before the meshes are loaded, so bad input fails fast.
    all_ids = set(read_models_info(config.models_dir))
    unknown = sorted(set(config.obj_ids or ()) - all_ids)
    if unknown:
        raise BopFormatError(
            f"obj_ids {unknown} are not in {models_info_path(config.models_dir)} (it has {sorted(all_ids)})"
        )
    if not any(config.models_dir.glob("*.ply")):
        raise BopFormatError(
            f"{config.models_dir} has {models_info_path(config.models_dir).name} but no meshes (obj_*.ply), as "
            "export-bop leaves it: give the models directory the shards were made from (--models DIR)"
        )
    config, frames = _collect_frames(_Checks(config, all_ids, _dataset_camera(config.dataset_root)))
    meta = load_bop_models(config.models_dir, config.obj_ids).meta()
    for frame in frames:
        classes = meta.class_index(frame.obj_id)
        K = np.broadcast_to(frame.camera.K, (len(classes), 3, 3))
        check_instance_labels(frame.where, frame.label_fields(), K=K, object_keypoints=meta.keypoints_ibb[classes])
    config = config.with_bop_dataset()  # last: its note is for an import that goes ahead
    source = f"bop:{config.bop_dataset}/{config.split}"
    stored = {**config.model_dump(mode="json"), "selection_sha256": selection_digest(frames)}
    shards, written = write_import_shards(
        Path(out_dir),
        frames,
        meta,
        source,
        stored,
        config.frames_per_shard,
        _read_frame,
        workers=workers,
        progress=progress,
    )
    return ImportSummary(
        out_dir=Path(out_dir),
        source=source,
        scenes=len({f.scene_id for f in frames}),
        frames=len(frames),
        instances=sum(len(f.obj_id) for f in frames),
        invisible_instances=sum(int(np.sum(f.visib_fract <= 0.0)) for f in frames),
        dropped_instances=sum(f.dropped for f in frames),
        shards=shards,
        shards_written=written,
        shards_skipped=shards - written,
        obj_ids_restricted=config.obj_ids is not None,
        extras=tuple(name for name, on in (("depth", config.with_depth), ("mask_visib", config.with_masks)) if on),
    )


def _collect_frames(checks: _Checks) -> tuple[ImportConfig, list[_FrameSource]]:
    """The config with with_depth / with_masks decided, and all selected frames in (scene_id, im_id) order, fully
    validated."""
    config = checks.config
    split_dir = DatasetPaths(config.dataset_root).split_dir(config.split)
    scenes = scene_folders(split_dir)
    listed = listed_frames(config.keyframes_file, config.targets_file)
    wanted_scenes = config.scene_ids
    if wanted_scenes is None:
        wanted_scenes = sorted({s for s, _ in listed}) if listed is not None else sorted(scenes)
    missing = [s for s in wanted_scenes if s not in scenes]
    if missing:
        lists = [str(p) for p in (config.keyframes_file, config.targets_file) if p]
        origin = "scene_ids" if config.scene_ids is not None else " and ".join(lists)
        raise BopFormatError(f"scenes {missing} (from {origin}) have no folder in {split_dir}")
    config = _with_present_extras(config, [scenes[s] for s in wanted_scenes])
    checks = replace(checks, config=config)
    frames: list[_FrameSource] = []
    for scene_id in wanted_scenes:
        wanted = None if listed is None else sorted(im for s, im in listed if s == scene_id)
        if config.im_ids is not None:
            wanted = config.im_ids if wanted is None else sorted(set(wanted) & set(config.im_ids))
        frames.extend(_scene_frames(checks, scenes[scene_id], scene_id, wanted))
    if not frames:
        raise BopFormatError(f"the selection names no frames of {split_dir}")
    return config, frames


def _with_present_extras(config: ImportConfig, scenes: list[ScenePaths]) -> ImportConfig:
    """with_depth / with_masks left open (None) decided: on when every selected scene has depth/ (mask_visib/), as
    export-bop writes them when the shards hold them."""
    present = {
        "with_depth": all(scene.depth_dir.is_dir() for scene in scenes),
        "with_masks": all(scene.mask_visib_dir.is_dir() for scene in scenes),
    }
    return config.model_copy(update={k: v for k, v in present.items() if getattr(config, k) is None})


def _dataset_camera(dataset_root: Path) -> Camera | None:
    """The dataset's camera.json, if it has one (YCB-V ships camera_uw.json / camera_cmu.json instead)."""
    path = DatasetPaths(dataset_root).camera
    return load_camera(path) if path.is_file() else None


def _scene_frames(checks: _Checks, scene: ScenePaths, scene_id: int, wanted: list[int] | None) -> list[_FrameSource]:
    gt_path, info_path, cam_path = (
        check_inside(path, scene.dir) for path in (scene.scene_gt, scene.scene_gt_info, scene.scene_camera)
    )
    scene_gt, gt_info, cameras = load_scene_gt(gt_path), load_scene_gt_info(info_path), load_scene_camera(cam_path)
    if not scene_gt:
        raise BopFormatError(f"{gt_path} lists no images: an empty scene (leave it out with --scene-ids)")
    im_ids = sorted(scene_gt) if wanted is None else wanted
    keep = None if checks.config.obj_ids is None else set(checks.config.obj_ids)
    frames = []
    for im_id in im_ids:
        if im_id not in scene_gt:
            raise BopFormatError(f"{gt_path} has no image {im_id} (selected by the frame list / im_ids)")
        gt = scene_gt[im_id]
        info = gt_info.get(im_id)
        if info is None or len(info) != len(gt):
            count = "no entry" if info is None else f"{len(info)} instances"
            raise BopFormatError(f"{info_path}: image {im_id} has {count} but {gt_path.name} lists {len(gt)}")
        if im_id not in cameras:
            raise BopFormatError(f"{cam_path} has no camera for image {im_id}")
        for k, inst in enumerate(gt):
            if inst["obj_id"] not in checks.all_ids:
                raise BopFormatError(
                    f"{gt_path}: image {im_id} instance {k} has object id {inst['obj_id']}, "
                    f"which is not in {models_info_path(checks.config.models_dir)}"
                )
        kept = [k for k, inst in enumerate(gt) if keep is None or inst["obj_id"] in keep]
        frames.append(_frame_source(checks, scene, scene_id, im_id, (gt, info, cameras[im_id]), kept))
    return frames


def _frame_source(
    checks: _Checks,
    scene: ScenePaths,
    scene_id: int,
    im_id: int,
    annotations: tuple[list[dict], list[dict], dict],
    kept: list[int],
) -> _FrameSource:
    """Check the files of one image (headers only) and gather its kept instances; annotations = (gt, info, camera)."""
    gt, info, camera_entry = annotations
    scene_dir = scene.dir
    rgb = scene.find_rgb(im_id)
    if rgb is None:
        raise BopFormatError(f"{scene.rgb(im_id)} (or .jpg) is missing (image {im_id} of {scene.scene_gt.name})")
    size = image_size(rgb, scene_dir)
    dataset_camera = checks.camera
    if dataset_camera is not None and size != (dataset_camera.height, dataset_camera.width):
        raise BopFormatError(
            f"{rgb} is {size[1]}x{size[0]} but {checks.camera_json} says {dataset_camera.width}x{dataset_camera.height}"
        )
    camera = Camera.from_bop(camera_entry, size[1], size[0], f"{scene.scene_camera}: image {im_id}")
    depth = None
    if checks.config.with_depth:
        if camera_entry["depth_scale"] is None:
            raise BopFormatError(f"{scene.scene_camera}: image {im_id} has no depth_scale (needed for depth)")
        depth = scene.depth(im_id)
        _check_same_size(depth, size, rgb, scene_dir)
    masks = None
    if checks.config.with_masks:
        masks = tuple(scene.mask_visib(im_id, k) for k in kept)
        # Existence only: train_pbr has ~20 masks per image, too many to open twice; sizes are checked on decode.
        for mask in masks:
            if not mask.is_file():
                raise BopFormatError(f"{mask} is missing (instance of image {im_id} in {scene.scene_gt.name})")
            check_inside(mask, scene_dir)
    source = _FrameSource(
        scene_id=scene_id,
        im_id=im_id,
        rgb=rgb,
        camera=camera,
        depth=depth,
        depth_scale=camera_entry["depth_scale"],
        masks=masks,
        obj_id=np.array([gt[k]["obj_id"] for k in kept], np.int32),
        R=np.array([gt[k]["cam_R_m2c"] for k in kept], np.float32).reshape(-1, 3, 3),
        t=(np.array([gt[k]["cam_t_m2c"] for k in kept], np.float64).reshape(-1, 3) / 1000.0).astype(np.float32),
        bbox_obj=boxes_from_bop(np.array([info[k]["bbox_obj"] for k in kept])),
        bbox_visib=boxes_from_bop(np.array([info[k]["bbox_visib"] for k in kept])),
        px_count_all=np.array([info[k]["px_count_all"] for k in kept], np.int32),
        px_count_visib=np.array([info[k]["px_count_visib"] for k in kept], np.int32),
        visib_fract=np.array([info[k]["visib_fract"] for k in kept], np.float32),
        dropped=len(gt) - len(kept),
        where=tuple(f"{scene_dir}: image {im_id} instance {k}" for k in kept),
    )
    check_instance_labels(source.where, source.label_fields())
    return source


def _in_scene(path: Path, scene_dir: Path) -> str:
    """A file of a scene named within it (rgb/000001.png), for messages that already name the scene's folder."""
    return str(path.relative_to(scene_dir)) if path.is_relative_to(scene_dir) else str(path)


def _check_same_size(path: Path, size: tuple[int, int], rgb: Path, scene_dir: Path) -> None:
    other = image_size(path, scene_dir)
    if other != size:
        raise BopFormatError(f"{path} is {other[1]}x{other[0]} but {_in_scene(rgb, scene_dir)} is {size[1]}x{size[0]}")


def _read_frame(src: _FrameSource, meta: ObjectSetMeta) -> tuple[Frame, bytes]:
    """Decode one validated BOP frame and label it (IBB-32 keypoints projected from the pose and the 3D box); the
    Frame and its rgb file's bytes."""
    rgb_bytes = read_bytes(src.rgb)
    image = decode(src.rgb, decode_image, rgb_bytes)
    if image.shape[:2] != src.size:
        raise BopFormatError(f"{src.rgb} decodes to {image.shape[1]}x{image.shape[0]}, its header says otherwise")
    K = src.camera.K  # noqa: N806
    classes = meta.class_index(src.obj_id)
    keypoints = np.array(
        [project_points(meta.keypoints_ibb[c], R, t, K) for c, R, t in zip(classes, src.R, src.t, strict=True)],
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
        raw = decode(src.depth, decode_single_channel)
        depth = (raw.astype(np.float64) * (src.depth_scale / 1000.0)).astype(np.float32)
    mask = None
    if src.masks is not None:
        mask = np.zeros(src.size, np.uint16)
        # BOP's visible masks do not overlap; if a dataset's do, the later instance wins the pixel.
        for k, path in enumerate(src.masks):
            instance = decode(path, decode_single_channel)
            if instance.shape != src.size:
                raise BopFormatError(
                    f"{path} is {instance.shape[1]}x{instance.shape[0]}, its image {src.rgb.name} is not"
                )
            mask[instance > 0] = k + 1
    frame = Frame(image=image, K=K, scene_id=src.scene_id, im_id=src.im_id, labels=labels, depth=depth, mask_visib=mask)
    return frame, rgb_bytes
