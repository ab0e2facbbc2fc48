"""Offscreen rendering of a `Scene` with pyrender (EGL or OSMesa): color, depth, per-object amodal and visible masks.

One frame = one lit color + depth pass of the whole scene, then one cheap depth-only pass per labeled object alone
(its amodal silhouette), skipped for objects whose bounding sphere lies outside the view frustum. A pixel is visible
for object k when k's own depth is the nearest of all objects there and matches the scene depth (nothing else, e.g. a
distractor, is in front). pyrender's 4x MSAA is switched off (see `_SingleSampleRenderer`): it doubles the CPU cost
under llvmpipe, and anti-aliased edges would blur mask boundaries.

The OpenCV -> OpenGL camera conversion lives only in `_opengl_camera` (pose) and `_set_intrinsics` (intrinsics).
"""

from __future__ import annotations

import functools
import os
import sys
from dataclasses import dataclass
from types import MethodType, ModuleType

import numpy as np

from datagen.objects import ObjectSet
from datagen.scene import Scene, Surface

BACKENDS: dict[str, str] = {"egl": "libegl1 libegl-mesa0", "osmesa": "libosmesa6"}  # backend -> Debian packages
ZNEAR, ZFAR = 0.05, 20.0  # metres; the room is at most a few metres across
VISIBLE_DEPTH_TOLERANCE = 1e-4  # metres; the per-object pass rasterizes the very same depth as the scene pass
OSMESA_RECREATE_EVERY = 8  # frames; OSMesa leaks ~30-50 MB per color frame until its context is destroyed
# OpenCV camera axes (x right, y down, z forward) -> OpenGL camera axes (x right, y up, looking down -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class RenderBackendError(RuntimeError):
    """The requested OpenGL backend cannot be started; the message names the Debian packages it needs."""


@dataclass(frozen=True)
class RenderOutput:
    """One rendered frame. Object index k refers to `scene.objects[k]` of the scene given to `set_scene`."""

    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 where nothing was hit
    visible_mask: np.ndarray  # (H, W) int32: -1 background / table / distractor, else the object index k
    amodal_masks: np.ndarray  # (n_objects, H, W) bool: each object's full silhouette, ignoring occluders


def _import_pyrender(backend: str) -> ModuleType:
    """Import pyrender bound to `backend`; PyOpenGL picks its platform once per process, at its first import."""
    if backend not in BACKENDS:
        raise RenderBackendError(f"unknown render backend {backend!r}; choose one of {sorted(BACKENDS)}")
    if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM") != backend:
        raise RenderBackendError(
            f"PyOpenGL is already bound to platform {os.environ.get('PYOPENGL_PLATFORM')!r} in this process; "
            f"backend {backend!r} needs a fresh process"
        )
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        import pyrender
    except Exception as err:  # PyOpenGL raises ImportError, OSError or its own errors when the library is absent
        raise RenderBackendError(_backend_hint(backend, err)) from None
    return pyrender


def _backend_hint(backend: str, err: BaseException) -> str:
    return f"cannot start the {backend} render backend ({type(err).__name__}: {err}); install {BACKENDS[backend]}"


def _destroy_egl_context(platform: object) -> None:
    from OpenGL.EGL import eglDestroyContext

    if platform._egl_display is not None and platform._egl_context is not None:
        eglDestroyContext(platform._egl_display, platform._egl_context)
        platform._egl_context = None


@functools.cache
def _ordered_scene_class(pyrender: ModuleType) -> type:
    """pyrender's Scene iterating its meshes and lights in node-name order instead of set (memory address) order."""

    class _OrderedScene(pyrender.Scene):
        # The shader sums light contributions in iteration order and equal-distance meshes draw in it, so set order
        # made reruns of the same scene differ in the last bit of some pixels. Node names fix the order.
        @property
        def mesh_nodes(self) -> list:
            return sorted(super().mesh_nodes, key=lambda node: node.name)

        @property
        def light_nodes(self) -> list:
            return sorted(super().light_nodes, key=lambda node: node.name)

    return _OrderedScene


@functools.cache
def _single_sample_renderer_class(pyrender: ModuleType) -> type:
    """pyrender's Renderer with its 4x multisampled framebuffer made single-sampled."""
    from OpenGL.GL import GL_DEPTH_COMPONENT24, GL_RENDERBUFFER, GL_RGBA, glBindRenderbuffer, glRenderbufferStorage

    class _SingleSampleRenderer(pyrender.renderer.Renderer):
        # pyrender draws into `_main_fb_ms` (4x MSAA renderbuffers) and blits it into `_main_fb`. Re-allocating the
        # multisampled renderbuffers as ordinary ones right after pyrender creates them keeps its whole code path
        # (draw, blit, read-back) but makes the draw single-sampled, and the blit a plain copy.
        def _configure_main_framebuffer(self) -> None:
            size = (self.viewport_width, self.viewport_height)
            creating = self._main_fb is None or self._main_fb_dims != size
            super()._configure_main_framebuffer()
            if creating:
                for buffer, storage in ((self._main_cb_ms, GL_RGBA), (self._main_db_ms, GL_DEPTH_COMPONENT24)):
                    glBindRenderbuffer(GL_RENDERBUFFER, buffer)
                    glRenderbufferStorage(GL_RENDERBUFFER, storage, *size)

    return _SingleSampleRenderer


class Renderer:
    """Renders the frames of one sequence at a time: `set_scene(scene)` once, then `render(pose, K)` per frame."""

    def __init__(self, width: int, height: int, backend: str = "egl") -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height, self.backend = int(width), int(height), backend
        self._pyrender = _import_pyrender(backend)
        self._offscreen = None
        self._frames_since_create = 0
        self._pr_scene = None
        self._object_nodes: list = []
        self._object_centres = np.zeros((0, 3))
        self._object_radii = np.zeros(0)
        self._camera_node = None
        # obj_id -> (trimesh mesh, its pyrender.Mesh): converted and uploaded once, reused across sequences.
        self._mesh_cache: dict[int, tuple[object, object]] = {}
        self._create_context()

    # -- context ------------------------------------------------------------------------------------------------------

    def _create_context(self) -> None:
        try:
            self._offscreen = self._pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as err:  # EGL/OSMesa failures surface as many exception types
            raise RenderBackendError(_backend_hint(self.backend, err)) from None
        if self.backend == "egl":
            platform = self._offscreen._platform
            # Swap in the single-sample renderer before anything is drawn (pyrender allocates GL objects lazily).
            platform.make_current()
            self._offscreen._renderer = _single_sample_renderer_class(self._pyrender)(self.width, self.height)
            platform.make_uncurrent()
            # pyrender's EGL delete_context also calls eglTerminate on the display, which is shared by every context
            # of the process: closing one Renderer would break all others. Destroy only this renderer's context.
            platform.delete_context = MethodType(_destroy_egl_context, platform)
        self._frames_since_create = 0

    def _delete_context(self) -> None:
        if self._offscreen is not None:
            self._offscreen.delete()
            self._offscreen = None

    def close(self) -> None:
        """Free the OpenGL context and every buffer; the renderer cannot be used afterwards."""
        self._delete_context()
        self._pr_scene = None
        self._mesh_cache.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- scene --------------------------------------------------------------------------------------------------------

    def set_scene(self, scene: Scene) -> None:
        """Build the pyrender scene for one sequence (meshes come from `scene.object_set`)."""
        pr = self._pyrender
        ambient = np.full(3, scene.ambient)
        pr_scene = _ordered_scene_class(pr)(bg_color=np.zeros(4), ambient_light=ambient)
        hulls = [scene.object_set.by_id(p.obj_id).mesh.convex_hull.vertices for p in scene.objects]
        # Bounding spheres about each object's origin (its box centre), for the per-frame frustum test.
        self._object_centres = np.array([p.world_from_obj[:3, 3] for p in scene.objects]).reshape(-1, 3)
        self._object_radii = np.array([np.linalg.norm(h, axis=1).max() for h in hulls])
        self._object_nodes = [
            pr_scene.add(self._object_mesh(scene.object_set, p.obj_id), name=f"a{k:03d}", pose=p.world_from_obj)
            for k, p in enumerate(scene.objects)
        ]
        for k, distractor in enumerate(scene.distractors):
            material = pr.MetallicRoughnessMaterial(
                baseColorFactor=np.append(distractor.color, 1.0), metallicFactor=0.0, roughnessFactor=0.7
            )
            mesh = pr.Mesh.from_trimesh(distractor.mesh(), material=material, smooth=distractor.shape != "box")
            pr_scene.add(mesh, name=f"b{k:03d}", pose=distractor.world_from_shape)
        textures: dict[int, object] = {}  # surfaces sharing a texture array share one GL texture
        for k, surface in enumerate(scene.surfaces):
            if id(surface.texture) not in textures:
                textures[id(surface.texture)] = pr.Texture(source=surface.texture, source_channels="RGB")
            mesh = self._surface_mesh(surface, textures[id(surface.texture)])
            pr_scene.add(mesh, name=f"c{k:03d}", pose=surface.world_from_surface)
        for k, light in enumerate(scene.lights):
            pose = np.eye(4)
            pose[:3, 3] = light.position
            pr_scene.add(pr.PointLight(color=light.color, intensity=light.intensity), name=f"d{k:03d}", pose=pose)
        self._camera_node = pr_scene.add(pr.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=ZNEAR, zfar=ZFAR))
        pr_scene.main_camera_node = self._camera_node
        self._pr_scene = pr_scene

    def _object_mesh(self, objects: ObjectSet, obj_id: int) -> object:
        mesh = objects.by_id(obj_id).mesh
        cached = self._mesh_cache.get(obj_id)
        if cached is None or cached[0] is not mesh:  # another object set may reuse the id with another mesh
            cached = (mesh, self._pyrender.Mesh.from_trimesh(mesh))
            self._mesh_cache[obj_id] = cached
        return cached[1]

    def _surface_mesh(self, surface: Surface, texture: object) -> object:
        pr = self._pyrender
        sx, sy = surface.size / 2
        positions = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], np.float32)
        uv = (positions[:, :2] + [sx, sy]) / surface.texture_tile  # repeat the texture every texture_tile metres
        material = pr.MetallicRoughnessMaterial(baseColorTexture=texture, metallicFactor=0.0, roughnessFactor=0.9)
        primitive = pr.Primitive(
            positions=positions,
            normals=np.tile(np.array([[0, 0, 1]], np.float32), (4, 1)),
            texcoord_0=uv.astype(np.float32),
            indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),  # counter-clockwise seen from +z
            material=material,
        )
        return pr.Mesh([primitive])

    # -- frames -------------------------------------------------------------------------------------------------------

    def render(self, world_from_cam: np.ndarray, K: np.ndarray) -> RenderOutput:  # noqa: N803
        """Render the current scene from an OpenCV world-from-camera pose (4x4) with intrinsics K (3x3)."""
        color, depth = self.render_color(world_from_cam, K)
        object_depths = self._object_depths(self._objects_in_view(world_from_cam, K))
        amodal = object_depths > 0
        return RenderOutput(color, depth, visible_object_index(depth, object_depths), amodal)

    def render_color(self, world_from_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
        """Only the lit color (H, W, 3) uint8 and depth (H, W) float32 of the whole scene."""
        self._set_camera(world_from_cam, K)
        color, depth = self._offscreen.render(self._pr_scene)
        self._frames_since_create += 1
        return np.ascontiguousarray(color[..., :3]), np.asarray(depth, np.float32)

    def render_silhouettes(self, world_from_cam: np.ndarray, K: np.ndarray) -> np.ndarray:  # noqa: N803
        """Only each labeled object's amodal silhouette (n_objects, H, W) bool: no color pass (e.g. for real images)."""
        self._set_camera(world_from_cam, K)
        return self._object_depths(self._objects_in_view(world_from_cam, K)) > 0

    def _set_camera(self, world_from_cam: np.ndarray, K: np.ndarray) -> None:  # noqa: N803
        if self._pr_scene is None:
            raise RuntimeError("call set_scene(scene) before render")
        if self.backend == "osmesa" and self._frames_since_create >= OSMESA_RECREATE_EVERY:
            self._delete_context()
            self._create_context()
        _set_intrinsics(self._camera_node.camera, K)
        self._pr_scene.set_pose(self._camera_node, _opengl_camera(world_from_cam))

    def _objects_in_view(self, world_from_cam: np.ndarray, K: np.ndarray) -> list[int]:  # noqa: N803
        """Indices of the objects whose bounding sphere meets the view frustum (the others cover no pixel)."""
        cam_from_world = np.linalg.inv(np.asarray(world_from_cam, np.float64))
        centres = self._object_centres @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        signed = centres @ _frustum_normals(K, self.width, self.height).T  # (n, 5) distances to the side planes
        return np.nonzero(np.all(signed >= -self._object_radii[:, None], axis=1))[0].tolist()

    def _object_depths(self, indices: list[int]) -> np.ndarray:
        """Depth (n, H, W) of each labeled object rendered alone (0 where it covers no pixel); only `indices` drawn."""
        depths = np.zeros((len(self._object_nodes), self.height, self.width), np.float32)
        meshes = [node.mesh for node in self._pr_scene.mesh_nodes]
        for mesh in meshes:
            mesh.is_visible = False
        try:
            for k in indices:
                node = self._object_nodes[k]
                node.mesh.is_visible = True
                depths[k] = self._offscreen.render(self._pr_scene, flags=self._pyrender.RenderFlags.DEPTH_ONLY)
                node.mesh.is_visible = False
        finally:
            for mesh in meshes:
                mesh.is_visible = True
        return depths


def visible_object_index(scene_depth: np.ndarray, object_depths: np.ndarray) -> np.ndarray:
    """(H, W) int32: the index of the object seen at each pixel, -1 where no labeled object is the nearest surface."""
    if len(object_depths) == 0:
        return np.full(scene_depth.shape, -1, np.int32)
    masked = np.where(object_depths > 0, object_depths, np.inf)
    nearest = np.argmin(masked, axis=0).astype(np.int32)
    nearest_depth = np.take_along_axis(masked, nearest[None], axis=0)[0]
    seen = np.isfinite(nearest_depth) & (np.abs(nearest_depth - scene_depth) <= VISIBLE_DEPTH_TOLERANCE)
    return np.where(seen, nearest, -1).astype(np.int32)


def _frustum_normals(K: np.ndarray, width: int, height: int) -> np.ndarray:  # noqa: N803
    """Unit inward normals (5, 3), camera frame, of the planes through the camera centre bounding the image's pixels
    (edges at -0.5 and W - 0.5 in OpenCV pixel coordinates) and of the plane z = 0 (a conservative near plane): a point
    p is in view when p @ n >= 0 for all five.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    normals = np.array(
        [
            [fx, 0.0, cx + 0.5],  # left:   (u + 0.5) >= 0
            [-fx, 0.0, width - 0.5 - cx],  # right:  u <= W - 0.5
            [0.0, fy, cy + 0.5],  # top
            [0.0, -fy, height - 0.5 - cy],  # bottom
        ]
    )
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.vstack([normals, [0.0, 0.0, 1.0]])


def _opengl_camera(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenCV world-from-camera -> pyrender's OpenGL camera pose: flip the camera's y and z axes."""
    return np.asarray(world_from_cam, np.float64) @ _CV_TO_GL


def _set_intrinsics(camera: object, K: np.ndarray) -> None:  # noqa: N803
    # pyrender maps cx to the left edge of the image (pixel i spans [i, i + 1]); OpenCV puts pixel i's centre at i.
    # Shifting the principal point by half a pixel makes each rendered pixel centre see the ray OpenCV assigns to it.
    K = np.asarray(K, np.float64)
    camera.fx, camera.fy = float(K[0, 0]), float(K[1, 1])
    camera.cx, camera.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
