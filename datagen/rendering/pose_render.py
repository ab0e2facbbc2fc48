"""Object meshes for scoring poses: their vertices and their depth rendered at given poses (BOP's VSD).

`ObjectMeshes` is what `yolopose.evaluate.bop_scores` takes as its `ObjectMeshes` protocol; `yolopose evaluate
--models DIR` builds it (the one place the yolopose command line reaches the renderer, imported there only when the
flag is given). Each image's poses render in one call: one scene of all of them, one depth pass per pose
(datagen.rendering.renderer.Renderer.render_depths), one renderer per image size kept for the whole test set
(RendererPool).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from datagen.format.camera import Camera
from datagen.format.objects import ObjectSetMeta, check_object_set
from datagen.objects import load_object_set
from datagen.rendering.renderer import RendererPool
from datagen.scenes.record import Scene


class ObjectMeshes:
    """The meshes of a BOP models directory (or 'builtin'), in metres, and their depth renders."""

    def __init__(self, source: str | Path, obj_ids: Iterable[int], backend: str = "egl") -> None:
        self.objects = load_object_set(source, obj_ids)
        self._renderers = RendererPool(backend)

    @classmethod
    def of(cls, source: str | Path, objects: ObjectSetMeta, where: str, backend: str = "egl") -> ObjectMeshes:
        """The meshes of `objects` (a dataset's) from `source`, refused by the one object-set rule if they are other
        objects (`where` names the data in the message)."""
        meshes = cls(source, objects.obj_ids.tolist(), backend)
        check_object_set(meshes.meta(), objects, str(source), where)
        return meshes

    def meta(self) -> ObjectSetMeta:
        return self.objects.meta()

    def vertices(self, obj_id: int) -> np.ndarray:
        """(P, 3) metres: the mesh's vertices (what bop_toolkit's MSSD / MSPD maximise over)."""
        return np.asarray(self.objects.by_id(int(obj_id)).mesh.vertices, np.float64)

    def render_depths(self, camera: Camera, obj_ids: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:  # noqa: N803
        """(n, height, width) float32 metres: each posed object's depth alone (camera = world frame), 0 elsewhere."""
        renderer = self._renderers.for_camera(camera)
        renderer.set_scene(Scene.of_poses([self.objects.by_id(int(obj_id)) for obj_id in obj_ids], R, t))
        return renderer.render_depths(np.eye(4))

    def close(self) -> None:
        self._renderers.close()

    def __enter__(self) -> ObjectMeshes:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
