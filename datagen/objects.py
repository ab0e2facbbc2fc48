"""Object sets with meshes: the first step of the data flow (meshes -> ObjectSet -> scenes, renders, labels).

`ObjectSet.meta()` gives the mesh-free `datagen.format.objects.ObjectSetMeta` that shards store and that everything
after the shards reads.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import PIL.Image
import trimesh

from datagen.format.objects import (
    N_FPS_KEYPOINTS,
    N_MODEL_POINTS,
    POSECNN_SYMMETRIC_IDS,
    YCBV_NAMES,
    ObjectSetError,
    ObjectSetMeta,
    farthest_point_sampling,
    geometry_from_models_info,
    ibb_keypoints,
    read_models_info,
    symmetries_from_models_info,
    transform_to_bop,
)
from datagen.standins import STANDINS_JSON, standin_entries, standin_mesh

_MAX_PLY_HEADER_LINES = 200  # a PLY header is a few dozen lines; a file without end_header is not read to its end
_MAX_PLY_HEADER_LINE = 1024


def sample_surface_points(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """A fixed, seeded, area-uniform sample of `count` surface points (count, 3)."""
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(points, np.float64)


@dataclass(frozen=True)
class ObjectModel:
    """One object: geometry in metres, object origin at the 3D bounding-box centre."""

    obj_id: int
    name: str
    mesh: trimesh.Trimesh = field(repr=False)
    diameter: float
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    symmetric: bool
    symmetries_discrete: tuple[np.ndarray, ...] = ()  # 4x4 transforms, translation in metres
    symmetries_continuous: tuple[dict, ...] = ()  # BOP form: {"axis": [x, y, z], "offset": [...] (metres)}
    keypoints_fps: np.ndarray = field(default_factory=lambda: np.zeros((N_FPS_KEYPOINTS, 3)), repr=False)
    model_points: np.ndarray = field(default_factory=lambda: np.zeros((N_MODEL_POINTS, 3)), repr=False)

    @property
    def keypoints_ibb(self) -> np.ndarray:
        return ibb_keypoints(self.bbox_min, self.bbox_size)

    @property
    def keypoints_bb(self) -> np.ndarray:
        return self.keypoints_ibb[:8]

    def models_info_entry(self) -> dict:
        """This object's BOP models_info entry (millimetres, as BOP writes it)."""
        entry = {
            "diameter": self.diameter * 1000.0,
            **{f"min_{a}": float(v) * 1000.0 for a, v in zip("xyz", self.bbox_min, strict=True)},
            **{f"size_{a}": float(v) * 1000.0 for a, v in zip("xyz", self.bbox_size, strict=True)},
        }
        if self.symmetries_discrete:
            entry["symmetries_discrete"] = [transform_to_bop(s) for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            entry["symmetries_continuous"] = [
                {"axis": list(map(float, s["axis"])), "offset": [float(v) * 1000.0 for v in s["offset"]]}
                for s in self.symmetries_continuous
            ]
        return entry


@dataclass(frozen=True)
class ObjectSet:
    """Objects with meshes, in ascending obj_id."""

    objects: tuple[ObjectModel, ...]

    def __post_init__(self) -> None:
        ids = [o.obj_id for o in self.objects]
        if not ids:
            raise ObjectSetError("the object set is empty")
        if ids != sorted(set(ids)):
            raise ObjectSetError(f"object ids must be unique and ascending, got {ids}")

    def __len__(self) -> int:
        return len(self.objects)

    def __iter__(self):  # noqa: ANN204
        return iter(self.objects)

    @property
    def ids(self) -> list[int]:
        return [o.obj_id for o in self.objects]

    def by_id(self, obj_id: int) -> ObjectModel:
        for obj in self.objects:
            if obj.obj_id == obj_id:
                return obj
        raise ObjectSetError(f"object id {obj_id} is not in the object set {self.ids}")

    def subset(self, obj_ids: Iterable[int]) -> ObjectSet:
        wanted = sorted(set(int(i) for i in obj_ids))
        return ObjectSet(tuple(self.by_id(i) for i in wanted))

    def meta(self) -> ObjectSetMeta:
        objs = self.objects
        return ObjectSetMeta(
            obj_ids=np.array([o.obj_id for o in objs], np.int32),
            names=tuple(o.name for o in objs),
            diameters=np.array([o.diameter for o in objs], np.float32),
            symmetric=np.array([o.symmetric for o in objs], bool),
            bbox_min=np.stack([o.bbox_min for o in objs]).astype(np.float32),
            bbox_size=np.stack([o.bbox_size for o in objs]).astype(np.float32),
            keypoints_ibb=np.stack([o.keypoints_ibb for o in objs]).astype(np.float32),
            keypoints_fps=np.stack([o.keypoints_fps for o in objs]).astype(np.float32),
            model_points=np.stack([o.model_points for o in objs]).astype(np.float32),
            models_info={str(o.obj_id): o.models_info_entry() for o in objs},
        )


def make_object_model(
    obj_id: int,
    name: str,
    mesh: trimesh.Trimesh,
    *,
    symmetric: bool,
    diameter: float | None = None,
    bbox: tuple[np.ndarray, np.ndarray] | None = None,
    symmetries_discrete: Sequence[np.ndarray] = (),
    symmetries_continuous: Sequence[dict] = (),
) -> ObjectModel:
    """Build an ObjectModel from a mesh in metres whose origin is its bounding-box centre.

    `bbox` (min, size) overrides the mesh bounds (BOP's models_info values are the reference for BOP data).
    Model points and FPS keypoints are seeded by obj_id, so every process derives the same ones.
    """
    bounds = np.asarray(mesh.bounds, np.float64)
    if bbox is not None:
        bounds = np.stack([np.asarray(bbox[0], np.float64), np.asarray(bbox[0], np.float64) + bbox[1]])
    points = sample_surface_points(mesh, N_MODEL_POINTS, seed=obj_id)
    dense = sample_surface_points(mesh, 10 * N_MODEL_POINTS, seed=10_000 + obj_id)
    if diameter is None:
        hull = mesh.convex_hull.vertices
        diameter = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))
    return ObjectModel(
        obj_id=obj_id,
        name=name,
        mesh=mesh,
        diameter=float(diameter),
        bbox_min=bounds[0],
        bbox_size=bounds[1] - bounds[0],
        symmetric=symmetric,
        symmetries_discrete=tuple(symmetries_discrete),
        symmetries_continuous=tuple(symmetries_continuous),
        keypoints_fps=farthest_point_sampling(dense, N_FPS_KEYPOINTS, start=np.zeros(3)),
        model_points=points,
    )


def load_bop_models(
    models_dir: str | Path,
    obj_ids: Iterable[int] | None = None,
    symmetric_ids: Iterable[int] = POSECNN_SYMMETRIC_IDS,
    names: dict[int, str] | None = None,
) -> ObjectSet:
    """Load a BOP models directory (models_info.json + obj_XXXXXX.ply in mm, optional textures) in metres."""
    models_dir = Path(models_dir)
    info = read_models_info(models_dir)
    wanted = sorted(info) if obj_ids is None else sorted(set(int(i) for i in obj_ids))
    unknown = [i for i in wanted if i not in info]
    if unknown:
        raise ObjectSetError(
            f"object ids {unknown} are not in {models_dir / 'models_info.json'} (it has {sorted(info)})"
        )
    names = YCBV_NAMES if names is None else names
    symmetric_ids = set(int(i) for i in symmetric_ids)
    objects = []
    for obj_id in wanted:
        ply = models_dir / f"obj_{obj_id:06d}.ply"
        if not ply.is_file():
            raise ObjectSetError(f"{ply} is missing (listed in models_info.json)")
        where = f"{models_dir / 'models_info.json'} object {obj_id}"
        diameter, bbox_min, bbox_size = geometry_from_models_info(info[obj_id], where)
        mesh = _read_mesh(ply)
        mesh.apply_scale(0.001)
        discrete, continuous = symmetries_from_models_info(info[obj_id], where)
        objects.append(
            make_object_model(
                obj_id,
                names.get(obj_id, f"obj_{obj_id:06d}"),
                mesh,
                symmetric=obj_id in symmetric_ids,
                diameter=diameter,
                bbox=(bbox_min, bbox_size),
                symmetries_discrete=discrete,
                symmetries_continuous=continuous,
            )
        )
    return ObjectSet(tuple(objects))


def texture_file(ply: Path) -> Path | None:
    """The texture image a PLY names in its header (`comment TextureFile NAME`, as BOP writes it), or None."""
    with Path(ply).open("rb") as stream:
        for _ in range(_MAX_PLY_HEADER_LINES):
            line = stream.readline(_MAX_PLY_HEADER_LINE).decode("ascii", "replace").strip()
            if line == "end_header" or not line:
                break
            words = line.split(maxsplit=2)
            if words[:2] == ["comment", "TextureFile"] and len(words) == 3:
                return Path(ply).parent / words[2]
    return None


def model_files(models_dir: str | Path, obj_ids: Iterable[int]) -> list[Path]:
    """The files the meshes of `obj_ids` are read from: each PLY and the texture it names."""
    files = []
    for obj_id in sorted(set(int(i) for i in obj_ids)):
        ply = Path(models_dir) / f"obj_{obj_id:06d}.ply"
        texture = texture_file(ply)
        files += [ply] if texture is None else [ply, texture]
    return files


def _read_mesh(ply: Path) -> trimesh.Trimesh:
    """A PLY as one mesh, with its texture decoded: a missing or unreadable texture is an error naming the file."""
    texture = texture_file(ply)
    texture_size = None if texture is None else _image_size(texture, ply)
    try:
        with _quiet_trimesh():  # trimesh logs a traceback for a bad texture and goes on without it: checked here
            mesh = trimesh.load(ply, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files, a truncated texture among them
        if texture is not None and not _decodes(texture):
            raise ObjectSetError(f"{texture} cannot be read as an image (the texture named by {ply.name})") from None
        raise ObjectSetError(f"{ply} cannot be read as a mesh: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ObjectSetError(f"{ply} holds no triangles")
    if texture is not None:
        image = getattr(getattr(mesh.visual, "material", None), "image", None)
        try:
            # trimesh puts a 2 x 2 placeholder where it could not decode the file; PIL decodes lazily, so a
            # truncated file would otherwise fail only inside the renderer.
            if image is None or image.size != texture_size:
                raise ValueError("not decoded")
            image.load()
        except Exception:
            raise ObjectSetError(f"{texture} cannot be read as an image (the texture named by {ply.name})") from None
    return mesh


def _decodes(image_file: Path) -> bool:
    try:
        with PIL.Image.open(image_file) as image:
            image.load()
        return True
    except Exception:  # PIL raises several types for broken files
        return False


def _image_size(texture: Path, ply: Path) -> tuple[int, int]:
    """The (width, height) in an image file's header (nothing is decoded); a missing or foreign file is an error."""
    if not texture.is_file():
        raise ObjectSetError(f"{texture} is missing (the texture named by {ply.name})")
    try:
        with PIL.Image.open(texture) as image:
            return image.size
    except Exception:  # PIL raises several types for files that are not images
        raise ObjectSetError(f"{texture} cannot be read as an image (the texture named by {ply.name})") from None


@contextmanager
def _quiet_trimesh() -> Iterator[None]:
    logger = logging.getLogger("trimesh")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def load_object_set(
    source: str | Path | None = None,
    obj_ids: Iterable[int] | None = None,
    symmetric_ids: Iterable[int] = POSECNN_SYMMETRIC_IDS,
) -> ObjectSet:
    """The one entry point for object sets: None or 'builtin' for the built-in stand-ins, else a BOP models dir."""
    if source is None or str(source) == "builtin":
        return builtin_object_set(obj_ids, symmetric_ids=symmetric_ids)
    return load_bop_models(source, obj_ids, symmetric_ids=symmetric_ids)


def builtin_object_set(
    obj_ids: Iterable[int] | None = None, symmetric_ids: Iterable[int] = POSECNN_SYMMETRIC_IDS
) -> ObjectSet:
    """The built-in stand-in object set (all 21 YCB-V ids by default; meshes from datagen.standins)."""
    entries = standin_entries()
    wanted = sorted(entries) if obj_ids is None else sorted(set(int(i) for i in obj_ids))
    unknown = [i for i in wanted if i not in entries]
    if unknown:
        raise ObjectSetError(f"object ids {unknown} are not in the built-in set (ids {min(entries)}-{max(entries)})")
    symmetric_ids = frozenset(int(i) for i in symmetric_ids)
    return ObjectSet(tuple(_standin_model(i, i in symmetric_ids) for i in wanted))


@lru_cache(maxsize=32)
def _standin_model(obj_id: int, symmetric: bool) -> ObjectModel:
    entry = standin_entries()[obj_id]
    discrete, continuous = symmetries_from_models_info(entry, f"{STANDINS_JSON} object {obj_id}")
    mesh = standin_mesh(entry["shape"], np.asarray(entry["size_mm"]) / 1000.0, entry["colour"], seed=obj_id)
    return make_object_model(
        obj_id,
        entry["name"],
        mesh,
        symmetric=symmetric,
        symmetries_discrete=discrete,
        symmetries_continuous=continuous,
    )
