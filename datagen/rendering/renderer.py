"""Offscreen rendering of a `Scene` with pyrender (EGL or OSMesa): color, depth, per-object amodal and visible masks.

One frame = one lit color + depth pass of the whole scene, which also writes each pixel's object code (labeled
object k: k + 1, anything else 0) into a second color attachment: the nearest surface's code is the visible mask.
Then one flat-colored code pass (pyrender's `RenderFlags.SEG`, a 24-bit code per pixel in RGB8) of the labeled
objects alone, one bit each, ORed together with no depth test (a color logic op): every object's amodal silhouette
at once. Under OSMesa (no framebuffer objects) and with 2x supersampling the visible mask takes its own code pass.
This replaced one depth pass per object (6 objects at 640 x 480: 110 ms of a 480 ms frame). pyrender's 4x MSAA is
switched off (see `_LabelRenderer`): it doubles the CPU cost under llvmpipe, and its resolved depth would not be the
pixel-centre depth the labels need.

Image formation (`RenderConfig`) touches only the color image, never a label: spot lights cast shadows from shadow
maps that are rendered once per scene (lights and objects are static in a sequence), the shader tone-maps linear
radiance with a filmic curve instead of clipping it at 1, and silhouette edges are smoothed by a depth-edge filter
(or by 2x supersampling).

Longer than ~500 lines because the passes share one GL context and its framebuffers; pyrender's shader text is
patched in datagen.rendering.shaders, the backend chosen in datagen.rendering.backend.

The OpenCV -> OpenGL camera conversion lives only in `_opengl_camera` (pose) and `_set_intrinsics` (intrinsics).
The headless OpenGL platform (EGL | OSMesa) is chosen and probed in `datagen.rendering.backend`; pyrender's shader text
is patched in `datagen.rendering.shaders`.
"""

from __future__ import annotations

import functools
import shutil
import weakref
from dataclasses import dataclass
from types import MethodType, ModuleType
from typing import Literal

import cv2
import numpy as np
from pydantic import Field

from datagen.format.camera import Camera
from datagen.format.config import StrictConfig
from datagen.objects import ObjectModel
from datagen.rendering.backend import (
    RenderBackendError,
    backend_hint,
    destroy_egl_context,
    import_pyrender,
    probe_backend,
)
from datagen.rendering.shaders import patched_shader_dir, program_cache_class
from datagen.scenes.record import Light, Scene, Surface

ZNEAR, ZFAR = 0.05, 20.0  # metres; the room is at most a few metres across
CODE_BITS = 24  # an RGB8 pixel holds a 24-bit code
_NO_CODE = np.zeros(3, np.float32)  # the code of everything but the labeled objects
OSMESA_RECREATE_EVERY = 8  # frames; OSMesa leaks ~30-50 MB per color frame until its context is destroyed
# OpenCV camera axes (x right, y down, z forward) -> OpenGL camera axes (x right, y up, looking down -z).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
SHADOW_MAP_SIZE = 1024  # texels per side (pyrender's 2048 costs 4x the pass for ~2 mm texels on the table instead of 4)
EDGE_DEPTH_STEP = 0.02  # relative depth jump between neighbouring pixels that marks a silhouette edge


class RenderConfig(StrictConfig):
    """How the color image is formed (labels never depend on it)."""

    shadows: bool = Field(True, description="spot lights cast shadows (shadow maps, rendered once per scene)")
    tone_mapping: Literal["filmic", "clip"] = Field(
        "filmic", description="filmic: ACES curve on linear radiance; clip: pyrender's plain clipping at 1"
    )
    antialias: Literal["edge", "ssaa2", "none"] = Field(
        "edge", description="edge: blur across depth edges; ssaa2: render 2x and area-downsample; none"
    )


@dataclass(frozen=True)
class RenderOutput:
    """One rendered frame. Object index k refers to `scene.objects[k]` of the scene given to `set_scene`."""

    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 where nothing was hit
    visible_mask: np.ndarray  # (H, W) int32: -1 background / table / distractor, else the object index k
    amodal_masks: np.ndarray  # (n_objects, H, W) bool: each object's full silhouette, ignoring occluders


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
def _label_renderer_class(pyrender: ModuleType) -> type:
    """pyrender's Renderer: single-sampled, object codes beside the color, shadow maps once per scene."""
    from OpenGL.GL import (
        GL_COLOR_ATTACHMENT0,
        GL_COLOR_ATTACHMENT1,
        GL_COLOR_LOGIC_OP,
        GL_DEPTH_COMPONENT,
        GL_DEPTH_COMPONENT24,
        GL_DEPTH_TEST,
        GL_DRAW_FRAMEBUFFER,
        GL_FLOAT,
        GL_OR,
        GL_PACK_ALIGNMENT,
        GL_READ_FRAMEBUFFER,
        GL_RENDERBUFFER,
        GL_RGB,
        GL_RGBA,
        GL_UNSIGNED_BYTE,
        glBindFramebuffer,
        glBindRenderbuffer,
        glDisable,
        glDrawBuffers,
        glEnable,
        glFramebufferRenderbuffer,
        glLogicOp,
        glPixelStorei,
        glReadBuffer,
        glRenderbufferStorage,
    )

    flags_enum = pyrender.RenderFlags

    class _LabelRenderer(pyrender.renderer.Renderer):
        _shadowed_scene = None  # the pyrender scene whose shadow maps the lights' textures hold
        # A code pass (SEG) that ORs the colors of every node covering a pixel, with no depth test, instead of
        # keeping the nearest one's: with one bit per object, one pass gives every object's whole silhouette.
        or_colors = False
        object_codes: dict = {}  # pyrender node -> RGB (0-1) code the lit pass writes into its code attachment
        latest_codes = None  # (H, W, 3) uint8: the code attachment after the latest pass if it was lit (EGL), else None

        # pyrender draws into `_main_fb_ms` (4x MSAA renderbuffers) and blits it into `_main_fb`. Re-allocating the
        # multisampled renderbuffers as ordinary ones right after pyrender creates them keeps its draw code but makes
        # it single-sampled; `_read_main_framebuffer` then reads them directly.
        def _configure_main_framebuffer(self) -> None:
            size = (self.viewport_width, self.viewport_height)
            creating = self._main_fb is None or self._main_fb_dims != size
            super()._configure_main_framebuffer()
            if creating:
                for buffer, storage in ((self._main_cb_ms, GL_RGBA), (self._main_db_ms, GL_DEPTH_COMPONENT24)):
                    glBindRenderbuffer(GL_RENDERBUFFER, buffer)
                    glRenderbufferStorage(GL_RENDERBUFFER, storage, *size)
                # pyrender's blit target `_main_cb` (nothing blits any more, see below) becomes the code attachment.
                glBindFramebuffer(GL_DRAW_FRAMEBUFFER, self._main_fb_ms)
                glFramebufferRenderbuffer(GL_DRAW_FRAMEBUFFER, GL_COLOR_ATTACHMENT1, GL_RENDERBUFFER, self._main_cb)
                glDrawBuffers(2, [GL_COLOR_ATTACHMENT0, GL_COLOR_ATTACHMENT1])

        def _configure_forward_pass_viewport(self, flags: int) -> None:
            super()._configure_forward_pass_viewport(flags)
            if self.or_colors:
                glDisable(GL_DEPTH_TEST)
                glEnable(GL_COLOR_LOGIC_OP)  # on an 8-bit buffer the logic op replaces blending
                glLogicOp(GL_OR)

        # With single-sampled buffers pyrender's two blits into `_main_fb` are plain copies: read `_main_fb_ms`
        # itself. A code pass (SEG) reads only the color; depth is linearised as pyrender does (the same float32
        # operations, so the same values) without its boolean-indexed copies.
        def _read_main_framebuffer(self, scene: object, flags: int) -> object:
            width, height = self._main_fb_dims
            glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb_ms)
            glPixelStorei(GL_PACK_ALIGNMENT, 1)
            if flags & flags_enum.SEG:
                return _read_pixels(GL_RGB, GL_UNSIGNED_BYTE, width, height, np.uint8)
            window = _read_pixels(GL_DEPTH_COMPONENT, GL_FLOAT, width, height, np.float32)[..., 0]
            camera = scene.main_camera_node.camera
            depth = _linear_depth(window, camera.znear, camera.zfar)
            if flags & flags_enum.DEPTH_ONLY:
                return depth
            channels = GL_RGBA if flags & flags_enum.RGBA else GL_RGB
            color = _read_pixels(channels, GL_UNSIGNED_BYTE, width, height, np.uint8)
            glReadBuffer(GL_COLOR_ATTACHMENT1)
            self.latest_codes = _read_pixels(GL_RGB, GL_UNSIGNED_BYTE, width, height, np.uint8)
            glReadBuffer(GL_COLOR_ATTACHMENT0)
            return color, depth

        def _bind_lighting(self, scene: object, program: object, node: object, flags: int) -> None:
            super()._bind_lighting(scene, program, node, flags)  # once per drawn primitive of the lit pass
            program.set_uniform("object_code", self.object_codes.get(node, _NO_CODE))

        # pyrender draws opaque meshes back to front, so under llvmpipe every hidden fragment of the room and table
        # is shaded (with every light) before a nearer one overwrites it. Front to back, the depth test rejects them
        # before shading; the image is the same (opaque meshes, depth test), the color pass 1.3x cheaper (measured).
        # Transparent meshes stay back to front, after the opaque ones, as pyrender blends them.
        def _sorted_mesh_nodes(self, scene: object) -> list:
            camera = scene.get_pose(scene.main_camera_node)[:3, 3]
            nodes = scene.mesh_nodes  # in name order (_OrderedScene): ties keep it, so the order is deterministic
            distance = {node: float(np.linalg.norm(scene.get_pose(node)[:3, 3] - camera)) for node in nodes}
            solid = sorted((n for n in nodes if not n.mesh.is_transparent), key=distance.get)
            transparent = sorted((n for n in nodes if n.mesh.is_transparent), key=distance.get, reverse=True)
            return solid + transparent

        # pyrender renders every light's shadow map on every call. The lights and meshes of a sequence never move
        # (`Renderer.set_scene` builds a new pyrender scene for the next one), so one pass per light and scene does.
        def render(self, scene: object, flags: int, seg_node_map: dict | None = None) -> object:
            self._update_context(scene, flags)
            self.latest_codes = None
            lit = not flags & (flags_enum.DEPTH_ONLY | flags_enum.SEG)
            if lit:  # the light counts pyrender's `_bind_lighting` binds, compiled into the lit program
                most = self._compute_max_n_lights(flags)
                lights = (scene.directional_light_nodes, scene.spot_light_nodes, scene.point_light_nodes)
                self._program_cache.light_counts = tuple(min(len(n), m) for n, m in zip(lights, most, strict=True))
            if lit and flags & flags_enum.SHADOWS_SPOT and self._shadowed_scene is not scene:
                for node in scene.light_nodes:
                    if isinstance(node.light, pyrender.SpotLight):
                        self._shadow_mapping_pass(scene, node, flags)
                self._shadowed_scene = scene
            result = self._forward_pass(scene, flags, seg_node_map=seg_node_map)
            glDisable(GL_COLOR_LOGIC_OP)
            self._latest_znear = scene.main_camera_node.camera.znear
            self._latest_zfar = scene.main_camera_node.camera.zfar
            return result

    return _LabelRenderer


def _read_pixels(channels: int, kind: int, width: int, height: int, dtype: type) -> np.ndarray:
    """The bound read framebuffer as a (height, width, c) array, top row first (OpenGL stores the bottom row first)."""
    from OpenGL.GL import glReadPixels

    flat = np.frombuffer(glReadPixels(0, 0, width, height, channels, kind), dtype=dtype)
    return flat.reshape(height, width, -1)[::-1]


def _linear_depth(window: np.ndarray, znear: float, zfar: float) -> np.ndarray:
    """Metric depth from window depth in [0, 1] (1 = nothing drawn -> 0), as pyrender computes it, in float32."""
    ndc = 2.0 * window - 1.0
    return np.where(window == 1.0, np.float32(0.0), (2.0 * znear * zfar) / (zfar + znear - ndc * (zfar - znear)))


def edge_antialias(color: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Blend a 3 x 3 blur into the pixels next to a depth edge (a silhouette), leaving every other pixel as it was."""
    step = EDGE_DEPTH_STEP * np.maximum(depth, 1e-6)
    edge = np.zeros(depth.shape, bool)
    jump_x = np.abs(np.diff(depth, axis=1)) > step[:, 1:]
    jump_y = np.abs(np.diff(depth, axis=0)) > step[1:, :]
    edge[:, 1:] |= jump_x
    edge[:, :-1] |= jump_x
    edge[1:, :] |= jump_y
    edge[:-1, :] |= jump_y
    blurred = cv2.GaussianBlur(color, (3, 3), 0.8)
    return np.where(edge[..., None], blurred, color)


class Renderer:
    """Renders through one pinhole camera (its intrinsics and image size) the frames of one sequence at a time:
    `set_scene(scene)` once, then `render(world_from_cam)` per frame.

    `camera` may be replaced between frames by a camera of the same image size (the GL buffers are that size), for
    images whose intrinsics differ (YCB-Video's two cameras, a BOP test set).
    """

    def __init__(self, camera: Camera, backend: str = "egl", config: RenderConfig | None = None) -> None:
        self._camera, self.backend = camera, backend
        self.config = RenderConfig() if config is None else config
        if self.config.antialias == "ssaa2" and backend != "egl":
            raise RenderBackendError(
                "antialias 'ssaa2' needs the egl backend (OSMesa renders into a fixed-size window)"
            )
        self._pyrender = import_pyrender(backend)
        if backend == "osmesa":
            probe_backend(backend)  # a broken OSMesa driver segfaults (exit 139, no message) in the first render
        self._shader_dir = patched_shader_dir(self._pyrender, self.config.tone_mapping)
        self._remove_shader_dir = weakref.finalize(self, shutil.rmtree, self._shader_dir, True)
        flags = self._pyrender.RenderFlags
        self._color_flags = flags.SHADOWS_SPOT if self.config.shadows else flags.NONE
        self._offscreen = None
        self._frames_since_create = 0
        self._pr_scene = None
        self._object_nodes: list = []
        self._code_uniforms: dict = {}  # object node -> its visible-mask code as the lit shader's RGB uniform
        self._camera_node = None
        # obj_id -> (trimesh mesh, its pyrender.Mesh): converted and uploaded once, reused across sequences.
        self._mesh_cache: dict[int, tuple[object, object]] = {}
        self._create_context()

    @property
    def camera(self) -> Camera:
        """The camera every frame is rendered through."""
        return self._camera

    @camera.setter
    def camera(self, camera: Camera) -> None:
        size, other = (self._camera.width, self._camera.height), (camera.width, camera.height)
        if other != size:
            raise ValueError(
                f"the renderer draws {size[0]}x{size[1]} images, the camera is {other[0]}x{other[1]}: "
                "a camera of another size needs a renderer of its own"
            )
        self._camera = camera

    # -- context ------------------------------------------------------------------------------------------------------

    def _create_context(self) -> None:
        try:
            self._offscreen = self._pyrender.OffscreenRenderer(self._camera.width, self._camera.height)
        except Exception as err:  # EGL/OSMesa failures surface as many exception types
            raise RenderBackendError(backend_hint(self.backend, err)) from None
        platform = self._offscreen._platform
        # Swap in our renderer before anything is drawn (pyrender allocates GL objects lazily).
        platform.make_current()
        renderer = _label_renderer_class(self._pyrender)(self._camera.width, self._camera.height)
        renderer._program_cache = program_cache_class(self._pyrender)(shader_dir=str(self._shader_dir))
        self._offscreen._renderer = renderer
        platform.make_uncurrent()
        if self.backend == "egl":
            # pyrender's EGL delete_context also calls eglTerminate on the display, which is shared by every context
            # of the process: closing one Renderer would break all others. Destroy only this renderer's context.
            platform.delete_context = MethodType(destroy_egl_context, platform)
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
        self._remove_shader_dir()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- scene --------------------------------------------------------------------------------------------------------

    def set_scene(self, scene: Scene) -> None:
        """Build the pyrender scene for one sequence."""
        pr = self._pyrender
        ambient = np.full(3, scene.ambient * scene.exposure)
        pr_scene = _ordered_scene_class(pr)(bg_color=np.zeros(4), ambient_light=ambient)
        self._object_nodes = [
            pr_scene.add(self._object_mesh(p.model), name=f"a{k:03d}", pose=p.world_from_obj)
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
            pr_scene.add(self._light(light, scene.exposure), name=f"d{k:03d}", pose=_light_pose(light))
        self._camera_node = pr_scene.add(pr.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=ZNEAR, zfar=ZFAR))
        pr_scene.main_camera_node = self._camera_node
        self._pr_scene = pr_scene
        self._code_uniforms = {n: np.float32(_code_color(c)) / 255.0 for n, c in self._visible_codes().items()}

    def _light(self, light: Light, exposure: float) -> object:
        pr, intensity = self._pyrender, light.intensity * exposure
        if light.cone_deg <= 0:
            return pr.PointLight(color=light.color, intensity=intensity)
        outer = np.radians(light.cone_deg)
        spot = pr.SpotLight(color=light.color, intensity=intensity, innerConeAngle=0.6 * outer, outerConeAngle=outer)
        if self.config.shadows:
            spot._generate_shadow_texture(size=SHADOW_MAP_SIZE)  # pyrender would allocate its default size
        return spot

    def _object_mesh(self, model: ObjectModel) -> object:
        obj_id, mesh = model.obj_id, model.mesh
        cached = self._mesh_cache.get(obj_id)
        if cached is None or cached[0] is not mesh:  # another object set may reuse the id with another mesh
            cached = (mesh, self._pyrender.Mesh.from_trimesh(mesh))
            for primitive in cached[1].primitives:
                # trimesh's visuals come as alphaMode BLEND: at alpha 1 blending changes no pixel, but costs a
                # read-modify-write per fragment and color attachment under llvmpipe.
                if not primitive.material.is_transparent:
                    primitive.material.alphaMode = "OPAQUE"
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

    def render(self, world_from_cam: np.ndarray) -> RenderOutput:
        """Render the current scene through `camera` from an OpenCV world-from-camera pose (4x4)."""
        color, depth = self.render_color(world_from_cam)
        codes = self._offscreen._renderer.latest_codes  # None under OSMesa and after ssaa2's depth pass: draw them
        if codes is None:
            codes = self._render_codes({node: 0 for node in self._pr_scene.mesh_nodes} | self._visible_codes())
        return RenderOutput(color, depth, _decode_codes(codes) - 1, self._silhouettes())

    def render_color(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Only the lit color (H, W, 3) uint8 and depth (H, W) float32 of the whole scene."""
        self._set_camera(world_from_cam)
        self._offscreen._renderer.object_codes = self._code_uniforms
        if self.config.antialias == "ssaa2":
            color, depth = self._supersampled()
        else:
            color, depth = self._offscreen.render(self._pr_scene, flags=self._color_flags)
            color, depth = np.ascontiguousarray(color[..., :3]), np.asarray(depth, np.float32)
            if self.config.antialias == "edge":
                color = edge_antialias(color, depth)
        self._frames_since_create += 1
        return color, depth

    def render_silhouettes(self, world_from_cam: np.ndarray) -> np.ndarray:
        """Only each labeled object's amodal silhouette (n_objects, H, W) bool: no color pass (e.g. for real images)."""
        self._set_camera(world_from_cam)
        return self._silhouettes()

    def render_depths(self, world_from_cam: np.ndarray) -> np.ndarray:
        """Each labeled object's depth rendered alone (n_objects, H, W) float32 metres, 0 where it is not: one depth
        pass per object while the others wait behind the camera (the VSD renders of one image in one context)."""
        self._set_camera(world_from_cam)
        scene, nodes = self._pr_scene, self._object_nodes
        poses = [scene.get_pose(node) for node in nodes]
        behind = np.asarray(world_from_cam, np.float64).copy()
        behind[:3, 3] -= 2.0 * ZFAR * behind[:3, 2]  # far behind the camera: clipped, never drawn
        depths = np.zeros((len(nodes), self._camera.height, self._camera.width), np.float32)
        try:
            for node in nodes:
                scene.set_pose(node, behind)
            for k, node in enumerate(nodes):
                scene.set_pose(node, poses[k])
                depths[k] = self._offscreen.render(scene, flags=self._pyrender.RenderFlags.DEPTH_ONLY)
                scene.set_pose(node, behind)
        finally:
            for node, pose in zip(nodes, poses, strict=True):
                scene.set_pose(node, pose)
        return depths

    def _set_camera(self, world_from_cam: np.ndarray) -> None:
        if self._pr_scene is None:
            raise RuntimeError("call set_scene(scene) before render")
        if self.backend == "osmesa" and self._frames_since_create >= OSMESA_RECREATE_EVERY:
            self._delete_context()
            self._create_context()
        _set_intrinsics(self._camera_node.camera, self._camera.K)
        self._pr_scene.set_pose(self._camera_node, _opengl_camera(world_from_cam))

    def _supersampled(self) -> tuple[np.ndarray, np.ndarray]:
        """Color rendered at 2x and area-averaged; depth from a 1x depth pass (the pixel-centre depth labels need)."""
        offscreen, camera = self._offscreen, self._camera
        # Pixel i (centre i, OpenCV) covers [i - 0.5, i + 0.5]: the 2x pixels 2i and 2i + 1, centred on 2i + 0.5.
        K2 = camera.K * [[2.0], [2.0], [1.0]]  # noqa: N806
        K2[:2, 2] += 0.5
        _set_intrinsics(self._camera_node.camera, K2)
        offscreen.viewport_width, offscreen.viewport_height = 2 * camera.width, 2 * camera.height
        try:
            color, _ = offscreen.render(self._pr_scene, flags=self._color_flags)
        finally:
            offscreen.viewport_width, offscreen.viewport_height = camera.width, camera.height
        color = cv2.resize(color[..., :3], (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        _set_intrinsics(self._camera_node.camera, camera.K)
        depth = offscreen.render(self._pr_scene, flags=self._pyrender.RenderFlags.DEPTH_ONLY)
        return np.ascontiguousarray(color), np.asarray(depth, np.float32)

    def _visible_codes(self) -> dict:
        """Each labeled object's pyrender node -> its code in the visible mask: its index k + 1 (0 is anything else)."""
        return {node: k + 1 for k, node in enumerate(self._object_nodes)}

    def _render_codes(self, codes: dict, or_codes: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 code image (`_code_color`): the code (< 2**24) of the nearest of the given pyrender nodes at
        each pixel, 0 where none is; other nodes are not drawn (pyrender's SEG pass skips nodes without a color).
        With `or_codes`, the bitwise OR of the codes of every given node covering the pixel, whatever is in front."""
        renderer = self._offscreen._renderer
        colors = {node: _code_color(code) for node, code in codes.items()}
        renderer.or_colors = or_codes
        try:
            result = self._offscreen.render(self._pr_scene, flags=self._pyrender.RenderFlags.SEG, seg_node_map=colors)
        finally:
            renderer.or_colors = False
        # OSMesa has no framebuffer objects: pyrender then reads its window as (RGB, depth) instead.
        return result[0] if isinstance(result, tuple) else result

    def _silhouettes(self) -> np.ndarray:
        """(n_objects, H, W) bool: each labeled object's whole silhouette, one bit per object, 24 objects per pass."""
        n = len(self._object_nodes)
        masks = np.zeros((n, self._camera.height, self._camera.width), bool)
        for first in range(0, n, CODE_BITS):
            chunk = range(first, min(first + CODE_BITS, n))
            image = self._render_codes({self._object_nodes[k]: 1 << (k - first) for k in chunk}, or_codes=True)
            bits = np.unpackbits(image, axis=-1, bitorder="little")  # (H, W, 24): code bit b is bits[..., b]
            masks[chunk.start : chunk.stop] = np.moveaxis(bits[..., : len(chunk)], -1, 0)
        return masks


class RendererPool:
    """One renderer per image size, each pointed at the camera of the frame it renders next: for frames whose
    cameras differ (YCB-Video's two, a BOP test set's), without a GL context per camera."""

    def __init__(self, backend: str = "egl") -> None:
        self.backend = backend
        self._renderers: dict[tuple[int, int], Renderer] = {}

    def for_camera(self, camera: Camera) -> Renderer:
        """The renderer of the camera's image size, rendering through `camera` from now on."""
        renderer = self._renderers.get((camera.width, camera.height))
        if renderer is None:
            renderer = self._renderers[(camera.width, camera.height)] = Renderer(camera, backend=self.backend)
        renderer.camera = camera
        return renderer

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def _code_color(code: int) -> tuple[int, int, int]:
    """The RGB8 color holding a 24-bit code (red the low byte)."""
    return code & 255, code >> 8 & 255, code >> 16


def _decode_codes(rgb: np.ndarray) -> np.ndarray:
    """(H, W) int32 codes of an (H, W, 3) uint8 code image."""
    rgb = rgb.astype(np.int32)
    return rgb[..., 0] | rgb[..., 1] << 8 | rgb[..., 2] << 16


def _light_pose(light: Light) -> np.ndarray:
    """A light's world pose; a spot light shines along its local -z, so -z points at its target."""
    pose = np.eye(4)
    pose[:3, 3] = light.position
    if light.target is not None:
        z = np.asarray(light.position, np.float64) - light.target
        z /= np.linalg.norm(z)
        helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


def _opengl_camera(world_from_cam: np.ndarray) -> np.ndarray:
    """OpenCV world-from-camera -> pyrender's OpenGL camera pose: flip the camera's y and z axes."""
    return np.asarray(world_from_cam, np.float64) @ _CV_TO_GL


def _set_intrinsics(camera: object, K: np.ndarray) -> None:  # noqa: N803
    # pyrender maps cx to the left edge of the image (pixel i spans [i, i + 1]); OpenCV puts pixel i's centre at i.
    # Shifting the principal point by half a pixel makes each rendered pixel centre see the ray OpenCV assigns to it.
    K = np.asarray(K, np.float64)
    camera.fx, camera.fy = float(K[0, 0]), float(K[1, 1])
    camera.cx, camera.cy = float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
