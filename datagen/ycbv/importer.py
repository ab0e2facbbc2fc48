"""Import: native YCB-Video frames (PoseCNN's layout, datagen.ycbv.native) -> shards, poses in the BOP model frames.

The shard contract is the BOP import's (docs/bop.md): same fields and units, same checks before anything is written,
resume by manifest, one worker process per shard (the import pipeline both share, datagen.importing). What
differs is where the labels come from: poses from `-meta.mat`, mapped from each object's native frame into its BOP
frame with the transform derived from `points.xyz` and the BOP mesh (datagen.ycbv.frames); the visible mask from
`-label.png`; px_count_all from the BOP model's silhouette rendered at the pose (datagen.rendering.renderer), united
with the labelled pixels so that visib_fract = px_count_visib / px_count_all stays within [0, 1]; bbox_obj and keypoints
projected from the model; K is the `-meta.mat` intrinsic_matrix, checked as a Camera of the color image.

Each frame's poses are checked against its own label image before anything is written (`_check_frame`, in worker
processes like the shards: the pipeline's map_in_workers): every labelled class must have a pose, and most of each
object's labelled pixels must lie inside its model rendered at its pose (MIN_LABEL_INSIDE_SILHOUETTE); then the
labels pass the shard label rules.
"""

from __future__ import annotations

import atexit
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_serializer
from tqdm import tqdm

from datagen.format.atomic import write_text_atomic
from datagen.format.camera import Camera
from datagen.format.codecs import decode_image, decode_single_channel
from datagen.format.geometry import project_points
from datagen.format.objects import YCBV_NAMES, MetricPointsSource, ObjectSetMeta, read_models_info
from datagen.format.shards import INSTANCE_FIELDS, DatasetReader, Frame, FrameLabels
from datagen.importing import (
    ImportOptions,
    ImportSummary,
    check_instance_labels,
    decode,
    image_size,
    init_import,
    map_in_workers,
    read_bytes,
    selection_digest,
    write_import_shards,
)
from datagen.labels import bbox_from_mask, bbox_from_points
from datagen.objects import ObjectSet, load_bop_models
from datagen.rendering.renderer import RendererPool
from datagen.scenes.record import Scene
from datagen.ycbv.frames import NativeFrame, load_points_xyz, native_frames
from datagen.ycbv.native import (
    NativeFormatError,
    NativeFramePaths,
    NativePaths,
    list_frames,
    read_box_names,
    read_image_set,
    read_meta,
)

# Written into the output dataset: the derived native -> BOP transform of each object, its residuals and the SHA-256
# of both model files, so a resume (or another import into the same directory) does not derive it again.
FRAMES_CACHE = "ycbv_model_frames.json"
# The share of an object's labelled pixels (-label.png) that must lie inside its BOP model rendered at the -meta.mat
# pose. Real YCB-Video frames give 0.9988-0.9998 (the label images were drawn by another renderer from the same
# models: their outlines differ by a pixel); a translation in millimetres, cls_indexes out of order or another
# object's pose give almost 0. 0.9 leaves room for a coarser label image and still refuses those.
MIN_LABEL_INSIDE_SILHOUETTE = 0.9
CHECK_CHUNK_FRAMES = 16  # frames per task of the label check's worker processes


class YcbvImportConfig(ImportOptions):
    """Everything that determines a native YCB-Video import: the shared import options and its own (the `datagen
    import-ycbv` flags); kept in the manifest."""

    dataset_root: Path = Field(description="YCB-Video root: data/, data_syn/, image_sets/, models/<name>/points.xyz")
    models_dir: Path = Field(description="BOP ycbv models dir (models_info.json, obj_XXXXXX.ply in mm)")
    split: Literal["data", "data_syn"] = Field("data", description="data (real videos) or data_syn (synthetic)")
    image_set: str | None = Field(
        None,
        description="image set: a name under ROOT/image_sets (keyframe, train, trainval) or a file "
        "(default: every frame with a -meta.mat)",
    )
    scene_ids: list[int] | None = Field(None, description="comma-separated video ids (default: all, or the set's)")
    with_depth: bool = Field(False, description="import -depth.png")
    with_masks: bool = Field(False, description="import -label.png as the visible-mask label image")
    model_points: MetricPointsSource = Field(
        "points.xyz", description="ADD / ADD-S points stored with the objects: points.xyz (the toolbox's) or sampled"
    )
    render_backend: Literal["egl", "osmesa"] = Field("egl", description="renderer of the model silhouettes")

    @field_serializer("dataset_root", "models_dir")
    def _absolute(self, value: Path) -> str:
        return str(value.expanduser().absolute())

    def image_set_file(self) -> Path | None:
        """The image set file: a bare name (`keyframe`) is ROOT/image_sets/<name>.txt, anything else a path."""
        if self.image_set is None:
            return None
        if "/" in self.image_set or self.image_set.endswith(".txt"):
            return Path(self.image_set)
        return NativePaths(self.dataset_root).image_set(self.image_set)


@dataclass(frozen=True)
class _NativeFrameSource:
    """One native frame, checked, with its kept instances already in the BOP model frames (metres)."""

    scene_id: int
    im_id: int
    paths: NativeFramePaths
    camera: Camera  # the -meta.mat's intrinsic_matrix with the color image's size
    factor_depth: float
    cls_indexes: tuple[int, ...]  # every class of the -meta.mat (kept or not): the label values it accounts for
    obj_id: np.ndarray  # (n,) = the label value of each instance
    R: np.ndarray  # (n, 3, 3) BOP model frame
    t: np.ndarray  # (n, 3) metres
    dropped: int
    with_depth: bool
    with_masks: bool
    models_dir: Path
    set_ids: tuple[int, ...]  # the object set, for the worker's meshes
    backend: str
    px_count_all: np.ndarray | None = None  # (n,) set by the label check (_check_frame), before writing

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the color image."""
        return self.camera.height, self.camera.width


@dataclass(frozen=True)
class YcbvImportSummary(ImportSummary):
    """The summary of every import (datagen.importing), plus the frames the default selection skipped (files, but
    no -meta.mat)."""

    skipped_without_meta: tuple[Path, ...] = ()  # the missing -meta.mat files

    def format(self) -> str:
        skipped = self.skipped_without_meta
        if not skipped:
            return super().format()
        return f"{super().format()}; {len(skipped)} frames without a -meta.mat skipped (first: {skipped[0]})"


def import_ycbv(
    config: YcbvImportConfig, out_dir: Path, *, workers: int = 1, progress: bool = True
) -> YcbvImportSummary:
    """Import (or resume importing) the selected native YCB-Video frames into a shard dataset (docs/bop.md)."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    root = NativePaths(config.dataset_root)
    all_ids = set(read_models_info(config.models_dir))
    set_ids = tuple(sorted(all_ids if config.obj_ids is None else config.obj_ids))
    unknown = sorted(set(set_ids) - all_ids)
    if unknown:
        raise NativeFormatError(f"obj_ids {unknown} are not in {config.models_dir / 'models_info.json'}")
    sources = {i: (root.points_xyz(YCBV_NAMES.get(i, f"obj_{i:06d}")), _ply(config, i)) for i in set_ids}
    for points, _ in sources.values():
        if not points.is_file():
            raise NativeFormatError(f"{points} is missing: the native model frame is derived from it")
    # Everything cheap is checked before the meshes are loaded, so bad input fails fast.
    selection, skipped = _selection(config, root)
    frames = [_frame_source(config, root, scene_id, im_id, set_ids, all_ids) for scene_id, im_id in selection]
    meshes = _worker_objects(str(config.models_dir), set_ids)
    out_dir = Path(out_dir)
    cache = out_dir / FRAMES_CACHE
    model_frames, cache_content = native_frames(sources, {o.obj_id: o.mesh for o in meshes}, cache)
    frames = [_to_bop(frame, model_frames) for frame in frames]
    meta = _object_meta(meshes, model_frames, sources, config.model_points)
    frames = _check_frames(frames, meta, workers, progress)

    source = f"ycbv:{config.dataset_root.absolute().name}/{config.split}"
    stored = {**config.model_dump(mode="json"), "selection_sha256": selection_digest(frames)}
    # With the shard plan: write_import_shards then finds the manifest complete and leaves it as it is.
    init_import(out_dir, stored, len(frames), config.frames_per_shard)
    write_text_atomic(cache, json.dumps(cache_content, indent=1) + "\n")
    shards, written = write_import_shards(
        out_dir,
        frames,
        meta,
        source,
        stored,
        config.frames_per_shard,
        _read_native_frame,
        workers=workers,
        progress=progress,
    )
    # visib_fract is known once the labels are read: count it in the shards' labels (just written, hashed at commit).
    reader = DatasetReader(out_dir, verify_checksums=False)
    invisible = sum(int(np.sum(reader.labels(i)[3].visib_fract <= 0.0)) for i in range(len(reader)))
    return YcbvImportSummary(
        out_dir=out_dir,
        source=source,
        scenes=len({f.scene_id for f in frames}),
        frames=len(frames),
        instances=sum(len(f.obj_id) for f in frames),
        invisible_instances=invisible,
        dropped_instances=sum(f.dropped for f in frames),
        shards=shards,
        shards_written=written,
        shards_skipped=shards - written,
        obj_ids_restricted=config.obj_ids is not None,
        skipped_without_meta=tuple(skipped),
    )


def _ply(config: YcbvImportConfig, obj_id: int) -> Path:
    return config.models_dir / f"obj_{obj_id:06d}.ply"


def _selection(config: YcbvImportConfig, root: NativePaths) -> tuple[list[tuple[int, int]], list[Path]]:
    """The selected (scene_id, im_id), sorted: the image set's (default: every frame of the split with a -meta.mat),
    by video; and the missing -meta.mat files of the frames the default selection skipped."""
    listed = config.image_set_file()
    if listed is not None and not listed.is_file():
        raise NativeFormatError(f"image set {listed} is missing (a name under {root.root / 'image_sets'} or a file)")
    if listed is not None:
        frames, skipped = read_image_set(listed, config.split), []
    else:
        frames, skipped = list_frames(root, config.split)
    if config.scene_ids is not None:
        frames = [f for f in frames if f[0] in set(config.scene_ids)]
        skipped = [f for f in skipped if f[0] in set(config.scene_ids)]
    if not frames:
        raise NativeFormatError(f"the selection names no frames of {root.split_dir(config.split)}")
    return frames, [root.frame(config.split, *f).meta for f in skipped]


def _frame_source(
    config: YcbvImportConfig,
    root: NativePaths,
    scene_id: int,
    im_id: int,
    set_ids: tuple[int, ...],
    all_ids: set[int],
) -> _NativeFrameSource:
    """Check one frame's files (image headers, the whole -meta.mat, -box.txt names) and gather its kept poses."""
    paths = root.frame(config.split, scene_id, im_id)
    split_dir = root.split_dir(config.split)
    if not paths.meta.is_file():
        raise NativeFormatError(f"{paths.meta} is missing (frame {scene_id}/{im_id} of the selection)")
    size = image_size(paths.color, split_dir)
    for other in [paths.label] + ([paths.depth] if config.with_depth else []):
        if image_size(other, split_dir) != size:
            raise NativeFormatError(f"{other} is not {size[1]}x{size[0]} like {paths.color}")
    meta = read_meta(paths.meta)
    unknown = sorted(set(meta.cls_indexes.tolist()) - all_ids)
    if unknown:
        raise NativeFormatError(f"{paths.meta}: classes {unknown} are not in {config.models_dir / 'models_info.json'}")
    camera = Camera.from_K(meta.K, size[1], size[0], f"{paths.meta} intrinsic_matrix")
    if config.split == "data":
        names = sorted(read_box_names(paths.box)) if paths.box.is_file() else None
        expected = sorted(YCBV_NAMES.get(int(c), "?") for c in meta.cls_indexes)
        if names is None or names != expected:
            raise NativeFormatError(f"{paths.box} lists {names}, but {paths.meta} has the objects {expected}")
    kept = [k for k, c in enumerate(meta.cls_indexes) if int(c) in set_ids]
    return _NativeFrameSource(
        scene_id=scene_id,
        im_id=im_id,
        paths=paths,
        camera=camera,
        factor_depth=meta.factor_depth,
        cls_indexes=tuple(int(c) for c in meta.cls_indexes),
        obj_id=meta.cls_indexes[kept].astype(np.int32),
        R=meta.R[kept],
        t=meta.t[kept],
        dropped=len(meta.cls_indexes) - len(kept),
        with_depth=config.with_depth,
        with_masks=config.with_masks,
        models_dir=config.models_dir,
        set_ids=set_ids,
        backend=config.render_backend,
    )


def _to_bop(frame: _NativeFrameSource, model_frames: dict[int, NativeFrame]) -> _NativeFrameSource:
    poses = [model_frames[int(i)].pose_to_bop(R, t) for i, R, t in zip(frame.obj_id, frame.R, frame.t, strict=True)]
    R = np.array([p[0] for p in poses], np.float64).reshape(-1, 3, 3)  # noqa: N806
    t = np.array([p[1] for p in poses], np.float64).reshape(-1, 3)
    return _replace(frame, R=R, t=t)


def _replace(frame: _NativeFrameSource, **changes: np.ndarray | None) -> _NativeFrameSource:
    return _NativeFrameSource(**{**frame.__dict__, **changes})


def _object_meta(
    objects: ObjectSet,
    model_frames: dict[int, NativeFrame],
    sources: dict[int, tuple[Path, Path]],
    points: MetricPointsSource,
) -> ObjectSetMeta:
    """The shards' object set; with points 'points.xyz' its ADD / ADD-S points are the toolbox's, in the BOP frame."""
    meta = objects.meta()
    if points == "sampled":
        return meta
    mapped = [model_frames[i].points_to_bop(load_points_xyz(sources[i][0])) for i in objects.ids]
    counts = {len(p) for p in mapped}
    if len(counts) != 1:
        listing = {i: len(p) for i, p in zip(objects.ids, mapped, strict=True)}
        raise NativeFormatError(f"the points.xyz files differ in point count {listing}; use --model-points sampled")
    return ObjectSetMeta(**{**meta.__dict__, "metric_points": np.stack(mapped).astype(np.float32)})


# -- per process: the meshes and the silhouette renderer (a spawned worker builds its own once) ------------------------


@functools.cache
def _worker_objects(models_dir: str, obj_ids: tuple[int, ...]) -> ObjectSet:
    return load_bop_models(models_dir, obj_ids)


@functools.cache
def _worker_renderers(backend: str) -> RendererPool:
    renderers = RendererPool(backend)
    atexit.register(renderers.close)  # before interpreter shutdown, where PyOpenGL can no longer clean up quietly
    return renderers


def _silhouettes(src: _NativeFrameSource, objects: ObjectSet) -> np.ndarray:
    """(n, H, W) bool: each instance's BOP model rendered alone at its pose (the camera is the world frame)."""
    scene = Scene.of_poses([objects.by_id(int(obj_id)) for obj_id in src.obj_id], src.R, src.t)
    renderer = _worker_renderers(src.backend).for_camera(src.camera)
    renderer.set_scene(scene)
    return renderer.render_silhouettes(np.eye(4))


def _read_label(src: _NativeFrameSource) -> np.ndarray:
    label = decode(src.paths.label, decode_single_channel)
    if label.shape[:2] != src.size:
        raise NativeFormatError(f"{src.paths.label} decodes to another size than its header says")
    return label


def _check_frame(src: _NativeFrameSource, meta: ObjectSetMeta) -> np.ndarray:
    """Check one frame's poses against its own label image (see the module docstring) and its labels against the
    shard label rules; returns px_count_all (n,): each model's rendered silhouette united with its labelled pixels."""
    label = _read_label(src)
    unlisted = sorted(set(np.unique(label).tolist()) - {0, *src.cls_indexes})
    if unlisted and not src.cls_indexes:
        raise NativeFormatError(f"{src.paths.meta} has no poses, but {src.paths.label.name} labels classes {unlisted}")
    if unlisted:
        raise NativeFormatError(
            f"{src.paths.label} labels classes {unlisted} that {src.paths.meta.name} lacks "
            f"(its cls_indexes: {list(src.cls_indexes)})"
        )
    objects = _worker_objects(str(src.models_dir), src.set_ids)
    silhouettes = _silhouettes(src, objects) if len(src.obj_id) else np.zeros((0, *src.size), bool)
    px_count_all = []
    for obj_id, silhouette in zip(src.obj_id, silhouettes, strict=True):
        visible = label == obj_id
        labelled = int(np.sum(visible))
        inside = int(np.sum(visible & silhouette))
        if labelled and inside < MIN_LABEL_INSIDE_SILHOUETTE * labelled:
            raise NativeFormatError(
                f"{src.paths.label}: {inside / labelled:.1%} of the {labelled} pixels labelled {obj_id} lie inside "
                f"object {obj_id} rendered at its {src.paths.meta.name} pose, at least "
                f"{MIN_LABEL_INSIDE_SILHOUETTE:.0%} expected (t not in metres? cls_indexes out of order?)"
            )
        px_count_all.append(labelled + int(np.sum(silhouette)) - inside)
    checked = _replace(src, px_count_all=np.array(px_count_all, np.int64))
    labels = _frame_labels(checked, label, meta, objects)
    classes = meta.class_index(src.obj_id)
    check_instance_labels(
        [f"{src.paths.prefix}: instance {k} (class {int(c)})" for k, c in enumerate(src.obj_id)],
        {name: getattr(labels, name) for name in INSTANCE_FIELDS},
        K=np.broadcast_to(src.camera.K, (len(classes), 3, 3)),
        object_keypoints=meta.keypoints_ibb[classes],
    )
    return checked.px_count_all


def _check_frames(
    frames: list[_NativeFrameSource], meta: ObjectSetMeta, workers: int, progress: bool
) -> list[_NativeFrameSource]:
    """Every frame checked (_check_frame) before anything is written, in `workers` spawned processes; the frames
    with their px_count_all. The first bad frame in selection order raises its NativeFormatError."""
    bar = tqdm(total=len(frames), unit="frame", desc="check labels", disable=not progress)
    counts = []
    with bar:
        check = functools.partial(_check_frame, meta=meta)
        for count in map_in_workers(check, frames, workers, chunksize=CHECK_CHUNK_FRAMES):
            counts.append(count)
            bar.update()
    return [_replace(frame, px_count_all=count) for frame, count in zip(frames, counts, strict=True)]


def _frame_labels(src: _NativeFrameSource, label: np.ndarray, meta: ObjectSetMeta, objects: ObjectSet) -> FrameLabels:
    """The instance labels of a frame whose px_count_all is known (see the module docstring)."""
    rows = []
    classes = meta.class_index(src.obj_id)
    K = src.camera.K  # noqa: N806
    for obj_id, c, R, t, px_all in zip(src.obj_id, classes, src.R, src.t, src.px_count_all, strict=True):  # noqa: N806
        visible = label == obj_id
        px_visib = int(np.sum(visible))
        hull = objects.by_id(int(obj_id)).mesh.convex_hull.vertices
        rows.append(
            (
                bbox_from_points(project_points(hull, R, t, K)),
                bbox_from_mask(visible),
                px_visib,
                px_visib / px_all if px_all else 0.0,
                project_points(meta.keypoints_ibb[c], R, t, K),
            )
        )
    n = len(rows)
    return FrameLabels(
        obj_id=src.obj_id,
        R=src.R.astype(np.float32),
        t=src.t.astype(np.float32),
        bbox_obj=np.array([r[0] for r in rows], np.float32).reshape(n, 4),
        bbox_visib=np.array([r[1] for r in rows], np.float32).reshape(n, 4),
        px_count_all=src.px_count_all.astype(np.int32),
        px_count_visib=np.array([r[2] for r in rows], np.int32),
        visib_fract=np.array([r[3] for r in rows], np.float32),
        keypoints_2d=np.array([r[4] for r in rows], np.float32).reshape(n, meta.keypoints_ibb.shape[1], 2),
    )


def _read_native_frame(src: _NativeFrameSource, meta: ObjectSetMeta) -> tuple[Frame, bytes]:
    """Decode one checked native frame and label it (see the module docstring); the Frame and its color file's
    bytes."""
    color = read_bytes(src.paths.color)
    image = decode(src.paths.color, decode_image, color)
    if image.shape[:2] != src.size:
        raise NativeFormatError(f"{src.paths.color} decodes to another size than its header says")
    label = _read_label(src)
    labels = _frame_labels(src, label, meta, _worker_objects(str(src.models_dir), src.set_ids))
    mask = np.zeros(src.size, np.uint16)
    for k, obj_id in enumerate(src.obj_id):
        mask[label == obj_id] = k + 1
    depth = None
    if src.with_depth:
        raw = decode(src.paths.depth, decode_single_channel)
        depth = (raw.astype(np.float64) / src.factor_depth).astype(np.float32)
    frame = Frame(
        image=image,
        K=src.camera.K,
        scene_id=src.scene_id,
        im_id=src.im_id,
        labels=labels,
        depth=depth,
        mask_visib=mask if src.with_masks else None,
    )
    return frame, color
