"""The renderer against independent geometry: re-projecting the real YCB-V meshes must reproduce its masks."""

import ctypes.util
import dataclasses
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
from conftest import SHARED_YCBV

from datagen.format.camera import Camera
from datagen.format.codecs import clipped_fraction
from datagen.format.geometry import project_points
from datagen.format.objects import box_corners
from datagen.labels import compute_labels
from datagen.objects import load_bop_models
from datagen.rendering.backend import RenderBackendError
from datagen.rendering.renderer import RenderConfig, Renderer, RendererPool
from datagen.scenes.config import AppearanceConfig, SceneConfig
from datagen.scenes.record import PlacedObject, Scene
from datagen.scenes.sampling import sample_scene
from datagen.scenes.trajectory import camera_trajectory

OBJ_IDS = [1, 2, 5, 10, 14, 15]
SHARED_FRAME = SHARED_YCBV / "test_sample" / "000048" / "rgb" / "000001.png"


@pytest.fixture(scope="module")
def objects(ycbv_models_dir):
    return load_bop_models(ycbv_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(Camera(), backend="egl") as r:
        yield r


@pytest.fixture(scope="module")
def rendered(objects, renderer):
    """Three frames of two scenes: (scene, world_from_cam, K, RenderOutput, labels)."""
    config, camera = SceneConfig(objects_per_scene=(5, 6), distractors_per_scene=(2, 3)), Camera()
    frames = []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        scene = sample_scene(objects, config, rng)
        renderer.set_scene(scene)
        for pose in camera_trajectory(scene, config, 3, rng)[::2]:
            output = renderer.render(pose)
            labels, mask = compute_labels(scene, pose, camera, output, min_visib_fract=0.0)
            frames.append((scene, pose, camera.K, output, labels, mask))
    return frames


def rasterize(mesh, R, t, K, shape):
    """Silhouette of a mesh under (R, t, K) by filling every projected triangle (OpenCV pixel centres)."""
    uv = project_points(mesh.vertices, R, t, K)
    triangles = np.round(uv[mesh.faces] * 16).astype(np.int32)  # 4 fractional bits
    canvas = np.zeros(shape, np.uint8)
    for triangle in triangles:  # one call per triangle: fillPoly on many polygons cancels their overlaps
        cv2.fillConvexPoly(canvas, triangle, 1, lineType=cv2.LINE_8, shift=4)
    return canvas.astype(bool)


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def off_edge_disagreements(expected, actual):
    """Pixels where two silhouettes disagree farther than one pixel from `expected`'s edge (rasterisation rules
    may differ on edge pixels only; a shift or a wrong pose shows up off the edge). Where the image frame cuts a
    silhouette, the frame is its edge too (eroded with 0 outside the image)."""
    kernel = np.ones((3, 3), np.uint8)
    eroded = cv2.erode(expected.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    edge = expected ^ eroded.astype(bool)
    band = cv2.dilate(edge.astype(np.uint8), kernel).astype(bool)
    return int(((expected ^ actual) & ~band).sum())


def test_amodal_masks_match_reprojected_meshes(objects, rendered):
    checked = 0
    for scene, _, K, output, labels, _ in rendered:
        for row, obj_id in enumerate(labels.obj_id):
            k = [p.obj_id for p in scene.objects].index(obj_id)
            expected = rasterize(objects.by_id(obj_id).mesh, labels.R[row], labels.t[row], K, output.depth.shape)
            # Small objects (a 400 px mug) have IoU ~0.93 from edge pixels alone: every disagreement is on the edge.
            assert off_edge_disagreements(expected, output.amodal_masks[k]) == 0, f"object {obj_id}"
            assert iou(expected, output.amodal_masks[k]) > 0.9, f"object {obj_id}"
            assert labels.px_count_all[row] == output.amodal_masks[k].sum()
            checked += 1
    assert checked >= 8


def test_visible_mask_is_the_unoccluded_part(rendered):
    for scene, _, _, output, labels, mask in rendered:
        for row, obj_id in enumerate(labels.obj_id):
            k = [p.obj_id for p in scene.objects].index(obj_id)
            visible = output.visible_mask == k
            assert not (visible & ~output.amodal_masks[k]).any()
            assert np.array_equal(mask == row + 1, visible)
            assert labels.px_count_visib[row] == visible.sum()
            # Where the object is visible, the scene depth is the object's own depth.
            assert np.all(output.depth[visible] > 0)


def test_depth_matches_object_geometry(objects, rendered):
    scene, _, K, output, labels, _ = rendered[0]
    for row, obj_id in enumerate(labels.obj_id):
        cam_points = objects.by_id(obj_id).mesh.vertices @ labels.R[row].T + labels.t[row]
        k = [p.obj_id for p in scene.objects].index(obj_id)
        depths = output.depth[output.visible_mask == k]
        if len(depths):
            assert cam_points[:, 2].min() - 2e-3 <= depths.min() and depths.max() <= cam_points[:, 2].max() + 2e-3


def test_keypoints_are_projected_box_and_enclose_the_silhouette(objects, rendered):
    for scene, _, K, output, labels, _ in rendered:
        for row, obj_id in enumerate(labels.obj_id):
            obj = objects.by_id(obj_id)
            corners = project_points(box_corners(obj.bbox_min, obj.bbox_size), labels.R[row], labels.t[row], K)
            np.testing.assert_allclose(labels.keypoints_2d[row, :8], corners, atol=1e-3)
            hull = cv2.convexHull(np.round(labels.keypoints_2d[row] * 16).astype(np.int32))
            inside = np.zeros(output.depth.shape, np.uint8)
            cv2.fillConvexPoly(inside, hull, 1, shift=4)
            inside = cv2.dilate(inside, np.ones((3, 3), np.uint8)).astype(bool)
            k = [p.obj_id for p in scene.objects].index(obj_id)
            assert not (output.amodal_masks[k] & ~inside).any(), f"object {obj_id} leaves its IBB hull"


def test_bbox_obj_bounds_the_silhouette(rendered):
    for scene, _, _, output, labels, _ in rendered:
        for row, obj_id in enumerate(labels.obj_id):
            k = [p.obj_id for p in scene.objects].index(obj_id)
            ys, xs = np.nonzero(output.amodal_masks[k])
            x, y, w, h = labels.bbox_obj[row]
            assert x - 1 <= xs.min() and xs.max() <= x + w + 1
            assert y - 1 <= ys.min() and ys.max() <= y + h + 1


def test_color_image_shows_the_scene(rendered):
    output = rendered[0][3]
    assert output.color.shape == (480, 640, 3) and output.color.dtype == np.uint8
    assert output.color.std() > 10
    assert (output.depth > 0).all()  # the closed room is hit everywhere


def test_bare_color_render_equals_labeled_render(objects, renderer, rendered):
    scene, pose, K, output, _, _ = rendered[-1]
    color, depth = renderer.render_color(pose)
    np.testing.assert_array_equal(color, output.color)
    np.testing.assert_array_equal(depth, output.depth)


def test_a_camera_set_between_frames_renders_as_a_renderer_built_with_it(renderer, rendered):
    """One renderer serves the frames of several cameras of its size (YCB-Video's two): after `camera = other` it
    draws what a renderer built with `other` draws; a camera of another size is refused."""
    scene, pose, _, output, _, _ = rendered[0]
    other = Camera(fx=900.0, fy=905.0, cx=330.0, cy=230.0)
    renderer.set_scene(scene)
    renderer.camera = other
    try:
        switched = renderer.render(pose)
    finally:
        renderer.camera = Camera()
    with Renderer(other) as built:
        built.set_scene(scene)
        expected = built.render(pose)
    for name in ("color", "depth", "visible_mask", "amodal_masks"):
        np.testing.assert_array_equal(getattr(switched, name), getattr(expected, name))
    assert not np.array_equal(switched.amodal_masks, output.amodal_masks)
    np.testing.assert_array_equal(renderer.render(pose).amodal_masks, output.amodal_masks)  # the first camera again
    with pytest.raises(ValueError, match="draws 640x480 images, the camera is 320x240"):
        renderer.camera = Camera().scaled(320, 240)
    assert renderer.camera == Camera()


def test_the_pool_keeps_one_renderer_per_image_size():
    first_camera, other = Camera().scaled(64, 48), Camera(width=64, height=48, fx=70.0, fy=71.0, cx=30.0, cy=25.0)
    pool = RendererPool()
    try:
        first = pool.for_camera(first_camera)
        assert pool.for_camera(other) is first and first.camera == other
        larger = pool.for_camera(Camera().scaled(96, 72))
        assert larger is not first and larger.camera == Camera().scaled(96, 72)
    finally:
        pool.close()


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(RenderBackendError, match="choose one of"):
        Renderer(Camera().scaled(64, 48), backend="vulkan")


def test_second_backend_in_one_process_is_a_clear_error(renderer):
    with pytest.raises(RenderBackendError, match="needs a fresh process"):
        Renderer(Camera().scaled(64, 48), backend="osmesa")


def test_render_before_set_scene_is_an_error():
    with Renderer(Camera().scaled(64, 48)) as fresh, pytest.raises(RuntimeError, match="set_scene"):
        fresh.render(np.eye(4))


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="libosmesa6 is not installed")
def test_osmesa_backend_renders(ycbv_models_dir):
    # PyOpenGL binds its platform once per process, and this process already uses EGL.
    script = textwrap.dedent(
        f"""
        import numpy as np
        from datagen.objects import load_bop_models
        from datagen.rendering.renderer import Renderer, OSMESA_RECREATE_EVERY
        from datagen.format.camera import Camera
        from datagen.scenes.config import SceneConfig
        from datagen.scenes.trajectory import camera_trajectory
        from datagen.scenes.sampling import sample_scene
        objects = load_bop_models({str(ycbv_models_dir)!r}, [2, 5])
        camera, config = Camera(width=160, height=120, fx=266.7, fy=266.9, cx=78.2, cy=60.3), SceneConfig()
        rng = np.random.default_rng(0)
        scene = sample_scene(objects, config, rng)
        with Renderer(camera, backend="osmesa") as renderer:
            renderer.set_scene(scene)
            poses = camera_trajectory(scene, config, OSMESA_RECREATE_EVERY + 2, rng)
            outputs = [renderer.render(p) for p in poses]
        assert all(o.color.std() > 5 for o in outputs)
        assert all((o.visible_mask >= 0).any() for o in outputs)
        print("ok")
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=85)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-2000:]


def depths_one_by_one(renderer):
    """Each labeled object's depth (n, H, W) rendered alone at the current camera, one pass each (the reference)."""
    pr_scene, nodes = renderer._pr_scene, renderer._object_nodes
    depths = []
    for node in nodes:
        for other in pr_scene.mesh_nodes:
            other.mesh.is_visible = other is node
        depths.append(renderer._offscreen.render(pr_scene, flags=renderer._pyrender.RenderFlags.DEPTH_ONLY))
    for other in pr_scene.mesh_nodes:
        other.mesh.is_visible = True
    return np.array(depths)


def test_code_passes_equal_objects_rendered_one_by_one(renderer, rendered):
    most_visible = 0
    for scene, pose, _, _, _, _ in rendered:
        renderer.set_scene(scene)
        output = renderer.render(pose)
        depths = depths_one_by_one(renderer)
        np.testing.assert_array_equal(output.amodal_masks, depths > 0)
        # Visible: the object whose own depth is the nearest and is the scene's depth (no distractor in front).
        masked = np.where(depths > 0, depths, np.inf)
        nearest = masked.argmin(axis=0)
        seen = np.abs(masked.min(axis=0) - output.depth) <= 1e-4
        np.testing.assert_array_equal(output.visible_mask, np.where(seen, nearest, -1))
        most_visible = max(most_visible, len(np.unique(output.visible_mask)) - 1)
    assert most_visible >= 4  # the frames hold objects hiding one another


def test_read_back_is_pyrenders(renderer, rendered):
    """Reading the single-sampled buffers directly gives what pyrender's blit-then-read gives."""
    import pyrender

    scene, pose, K, _, _, _ = rendered[0]
    renderer.set_scene(scene)
    renderer.render_color(pose)  # sets the camera; the buffers then hold the raw lit pass below
    offscreen, flags = renderer._offscreen, renderer._color_flags | pyrender.RenderFlags.OFFSCREEN
    color, depth = offscreen.render(renderer._pr_scene, flags=renderer._color_flags)
    offscreen._platform.make_current()
    theirs = pyrender.renderer.Renderer._read_main_framebuffer(offscreen._renderer, renderer._pr_scene, flags)
    np.testing.assert_array_equal(color, theirs[0])
    np.testing.assert_array_equal(depth, theirs[1])
    assert depth.dtype == theirs[1].dtype == np.float32


def test_more_objects_than_one_code_pass_holds(objects):
    """26 instances in a grid (more than a pass's 24 bits): each silhouette is its own, unhidden, visible part."""
    camera = Camera().scaled(320, 240)
    placed = []
    for k in range(26):
        pose = np.eye(4)
        pose[:3, 3] = [0.25 * (k % 6 - 2.5), 0.25 * (k // 6 - 2), 0.0]
        placed.append(PlacedObject(objects.by_id(OBJ_IDS[k % len(OBJ_IDS)]), pose))
    scene = Scene(tuple(placed), (), (), (), 0.5, np.ones(2), np.zeros(3))
    look_down = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera 2.5 m above the origin, looking down
    look_down[2, 3] = 2.5
    with Renderer(camera) as renderer:
        renderer.set_scene(scene)
        output = renderer.render(look_down)
    for k in range(26):
        assert output.amodal_masks[k].sum() > 20, f"instance {k}"
        np.testing.assert_array_equal(output.amodal_masks[k], output.visible_mask == k)


# -- image formation: every feature changes the color image only, never a label ------------------------------------

SMALL = Camera().scaled(160, 120)


@pytest.fixture(scope="module")
def lit_scene(objects):
    """Four objects lit by one shadow-casting spot light, and a camera pose from its trajectory."""
    config = SceneConfig(objects_per_scene=(4, 4), distractors_per_scene=(0, 0), lights_per_scene=(1, 1),
                         appearance=AppearanceConfig(spot_lights=(1, 1)))  # fmt: skip
    rng = np.random.default_rng(3)
    scene = sample_scene(objects, config, rng)
    assert scene.lights[0].cone_deg > 0
    return scene, camera_trajectory(scene, config, 3, rng)[1]


def render_small(scene, pose, **config):
    with Renderer(SMALL, config=RenderConfig(**config)) as renderer:
        renderer.set_scene(scene)
        return renderer.render(pose)


@pytest.fixture(scope="module")
def plain(lit_scene):
    """No shadows, plain clipping, no anti-aliasing: the image of every feature switched off."""
    return render_small(*lit_scene, shadows=False, tone_mapping="clip", antialias="none")


def assert_same_labels(a, b):
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.visible_mask, b.visible_mask)
    np.testing.assert_array_equal(a.amodal_masks, b.amodal_masks)


def test_spot_lights_cast_shadows(lit_scene, plain):
    shadowed = render_small(*lit_scene, tone_mapping="clip", antialias="none")
    assert_same_labels(shadowed, plain)
    darker = plain.color.astype(int) - shadowed.color.astype(int)
    assert darker.min() >= -1  # a shadow only takes light away
    shadow = darker.max(axis=-1) > 20
    assert 0.01 < shadow.mean() < 0.6
    assert (plain.visible_mask[shadow] == -1).mean() > 0.5  # mostly on the table, behind the objects


def test_shadow_maps_are_rendered_once_per_scene(lit_scene, monkeypatch):
    scene, pose = lit_scene
    with Renderer(SMALL) as renderer:
        passes = []
        original = type(renderer._offscreen._renderer)._shadow_mapping_pass
        monkeypatch.setattr(type(renderer._offscreen._renderer), "_shadow_mapping_pass",
                            lambda self, *args: (passes.append(1), original(self, *args)))  # fmt: skip
        renderer.set_scene(scene)
        first = renderer.render_color(pose)[0]
        renderer.render(pose)
        assert len(passes) == 1
        renderer.set_scene(scene)
        np.testing.assert_array_equal(renderer.render_color(pose)[0], first)
        assert len(passes) == 2


def test_front_to_back_drawing_gives_pyrenders_image(objects):
    """Opaque meshes are drawn nearest first (cheaper under llvmpipe); the image must be pyrender's own order's."""
    import pyrender

    config = SceneConfig(objects_per_scene=(5, 6), distractors_per_scene=(2, 2))
    rng = np.random.default_rng(4)
    scene = sample_scene(objects, config, rng)
    pose = camera_trajectory(scene, config, 2, rng)[1]
    with Renderer(SMALL) as ours, Renderer(SMALL) as theirs:
        inner = theirs._offscreen._renderer
        inner._sorted_mesh_nodes = pyrender.renderer.Renderer._sorted_mesh_nodes.__get__(inner)
        for renderer in (ours, theirs):
            renderer.set_scene(scene)
        order = [n.name for n in ours._offscreen._renderer._sorted_mesh_nodes(ours._pr_scene)]
        assert order != [n.name for n in inner._sorted_mesh_nodes(theirs._pr_scene)]
        np.testing.assert_array_equal(ours.render(pose).color, theirs.render(pose).color)


def test_compiled_light_counts_give_pyrenders_image(objects):
    """The lit shader with each scene's light counts compiled in draws what pyrender's uniform-count loops draw,
    also when the next scene on the same renderer has other counts."""
    config = SceneConfig(
        objects_per_scene=(4, 4), lights_per_scene=(1, 4), appearance=AppearanceConfig(spot_lights=(0, 2))
    )
    rng = np.random.default_rng(5)
    scenes = [sample_scene(objects, config, rng) for _ in range(6)]
    counts = {
        (sum(light.cone_deg > 0 for light in s.lights), sum(light.cone_deg == 0 for light in s.lights)) for s in scenes
    }
    assert len(counts) >= 3
    poses = [camera_trajectory(s, config, 1, rng)[0] for s in scenes]
    with Renderer(SMALL) as ours, Renderer(SMALL) as theirs:
        shader = theirs._shader_dir / "mesh.frag"  # compiled at the first draw: pyrender's loops put back before it
        text = shader.read_text()
        for kind in ("directional", "spot", "point"):
            text = text.replace(f"i < N_{kind.upper()}_LIGHTS", f"i < n_{kind}_lights")
        assert "i < n_spot_lights" in text
        shader.write_text(text)
        for scene, pose in zip(scenes, poses, strict=True):
            images = []
            for renderer in (ours, theirs):
                renderer.set_scene(scene)
                images.append(renderer.render_color(pose)[0])
            np.testing.assert_array_equal(images[0], images[1])


def test_filmic_tone_mapping_rolls_off_instead_of_clipping(lit_scene, plain):
    scene, pose = lit_scene
    bright = dataclasses.replace(scene, exposure=4.0)
    clipped = render_small(bright, pose, shadows=False, tone_mapping="clip", antialias="none")
    filmic = render_small(bright, pose, shadows=False, antialias="none")
    assert_same_labels(filmic, plain)
    assert clipped_fraction(filmic.color) < 0.5 * clipped_fraction(clipped.color)
    assert clipped_fraction(clipped.color) > 0.2


def test_edge_antialiasing_touches_only_silhouette_edges(lit_scene, plain):
    smoothed = render_small(*lit_scene, shadows=False, tone_mapping="clip", antialias="edge")
    assert_same_labels(smoothed, plain)
    changed = (smoothed.color != plain.color).any(axis=-1)
    near_edge = cv2.dilate((cv2.Laplacian(plain.depth, cv2.CV_32F) != 0).astype(np.uint8), np.ones((5, 5)))
    assert changed.any() and not (changed & ~near_edge.astype(bool)).any()
    for k in range(len(lit_scene[0].objects)):  # every visible silhouette gets a blended border
        visible = (plain.visible_mask == k).astype(np.uint8)
        border = cv2.morphologyEx(visible, cv2.MORPH_GRADIENT, np.ones((3, 3)))
        if border.any():
            assert changed[border.astype(bool)].mean() > 0.5


def test_supersampling_keeps_the_labels_of_the_1x_pass(lit_scene, plain):
    supersampled = render_small(*lit_scene, shadows=False, tone_mapping="clip", antialias="ssaa2")
    assert_same_labels(supersampled, plain)
    difference = np.abs(supersampled.color.astype(int) - plain.color.astype(int))
    assert 0 < difference.mean() < 8  # the same picture, smoother


def test_textures_from_an_image_folder(objects, tmp_path):
    cv2.imwrite(str(tmp_path / "green.png"), np.full((40, 60, 3), (40, 190, 40), np.uint8))  # BGR
    config = SceneConfig(objects_per_scene=(1, 1), distractors_per_scene=(0, 0),
                         appearance=AppearanceConfig(texture_dir=str(tmp_path)))  # fmt: skip
    rng = np.random.default_rng(0)
    scene = sample_scene(objects, config, rng)
    output = render_small(scene, camera_trajectory(scene, config, 1, rng)[0])
    background = output.color[output.visible_mask == -1].astype(int)
    assert (background[:, 1] > background[:, [0, 2]].max(axis=1)).mean() > 0.95


def test_clipped_fraction_of_the_real_frame():
    image = cv2.imread(str(SHARED_FRAME))
    if image is None:
        pytest.skip(f"{SHARED_FRAME} not found")
    assert clipped_fraction(image[..., ::-1]) == pytest.approx(0.2436, abs=1e-3)  # the window is blown out
    assert clipped_fraction(np.full((4, 4, 3), 254, np.uint8)) == 0.0


def test_backend_hint_names_only_missing_libraries(monkeypatch):
    """Was: 'install libegl1 libegl-mesa0' whatever was installed."""
    import datagen.rendering.backend as render_backend

    installed = {"EGL": "libEGL.so.1", "EGL_mesa": "libEGL_mesa.so.0", "OSMesa": "libOSMesa.so.8"}
    monkeypatch.setattr(render_backend.ctypes.util, "find_library", lambda name: installed.get(name))
    hint = render_backend.backend_hint("egl", RuntimeError("eglInitialize failed"))
    assert "; install" not in hint and "are installed" in hint and "eglInitialize failed" in hint
    del installed["EGL_mesa"]
    hint = render_backend.backend_hint("egl", RuntimeError("no display"))
    assert hint.endswith("install libegl-mesa0")


def test_a_crashing_backend_probe_is_one_clear_error(monkeypatch):
    """A broken OSMesa driver segfaulted the generator (exit 139, no message); the probe's child takes the crash."""
    import datagen.rendering.backend as render_backend

    monkeypatch.setattr(render_backend, "_PROBE_SCRIPT", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    render_backend.probe_backend.cache_clear()
    try:
        with pytest.raises(RenderBackendError, match="crashed with signal 11, SIGSEGV") as info:
            render_backend.probe_backend("osmesa")
        assert "\n" not in str(info.value)
    finally:
        render_backend.probe_backend.cache_clear()


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="libosmesa6 is not installed")
def test_the_real_osmesa_probe_passes():
    import datagen.rendering.backend as render_backend

    render_backend.probe_backend.cache_clear()
    render_backend.probe_backend("osmesa")  # raises if the installed driver cannot draw a frame
