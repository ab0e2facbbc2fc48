"""The renderer against independent geometry: re-projecting the real YCB-V meshes must reproduce its masks."""

import ctypes.util
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from datagen.format.camera import Camera
from datagen.format.geometry import project_points
from datagen.format.objects import box_corners
from datagen.labels import compute_labels
from datagen.objects import load_bop_models
from datagen.render import RenderBackendError, Renderer
from datagen.scene import SceneConfig, camera_trajectory, sample_scene

OBJ_IDS = [1, 2, 5, 10, 14, 15]


@pytest.fixture(scope="module")
def objects(ycbv_models_dir):
    return load_bop_models(ycbv_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(640, 480, backend="egl") as r:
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
            output = renderer.render(pose, camera.K)
            labels, mask = compute_labels(scene, objects, pose, camera.K, output, min_visib_fract=0.0)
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


def test_amodal_masks_match_reprojected_meshes(objects, rendered):
    checked = 0
    for scene, _, K, output, labels, _ in rendered:
        for row, obj_id in enumerate(labels.obj_id):
            k = [p.obj_id for p in scene.objects].index(obj_id)
            expected = rasterize(objects.by_id(obj_id).mesh, labels.R[row], labels.t[row], K, output.depth.shape)
            assert iou(expected, output.amodal_masks[k]) > 0.95, f"object {obj_id}"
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
    color, depth = renderer.render_color(pose, K)
    np.testing.assert_array_equal(color, output.color)
    np.testing.assert_array_equal(depth, output.depth)


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(RenderBackendError, match="choose one of"):
        Renderer(64, 48, backend="vulkan")


def test_second_backend_in_one_process_is_a_clear_error(renderer):
    with pytest.raises(RenderBackendError, match="needs a fresh process"):
        Renderer(64, 48, backend="osmesa")


def test_render_before_set_scene_is_an_error():
    with Renderer(64, 48) as fresh, pytest.raises(RuntimeError, match="set_scene"):
        fresh.render(np.eye(4), Camera().K)


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="libosmesa6 is not installed")
def test_osmesa_backend_renders(ycbv_models_dir):
    # PyOpenGL binds its platform once per process, and this process already uses EGL.
    script = textwrap.dedent(
        f"""
        import numpy as np
        from datagen.objects import load_bop_models
        from datagen.render import Renderer, OSMESA_RECREATE_EVERY
        from datagen.format.camera import Camera
        from datagen.scene import SceneConfig, camera_trajectory, sample_scene
        objects = load_bop_models({str(ycbv_models_dir)!r}, [2, 5])
        camera, config = Camera(width=160, height=120, fx=266.7, fy=266.9, cx=78.2, cy=60.3), SceneConfig()
        rng = np.random.default_rng(0)
        scene = sample_scene(objects, config, rng)
        with Renderer(160, 120, backend="osmesa") as renderer:
            renderer.set_scene(scene)
            poses = camera_trajectory(scene, config, OSMESA_RECREATE_EVERY + 2, rng)
            outputs = [renderer.render(p, camera.K) for p in poses]
        assert all(o.color.std() > 5 for o in outputs)
        assert all((o.visible_mask >= 0).any() for o in outputs)
        print("ok")
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=85)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr[-2000:]


def test_objects_outside_the_view_are_skipped_without_losing_pixels(objects, renderer, rendered):
    scene, pose, K, output, _, _ = rendered[0]
    renderer.set_scene(scene)
    culled = renderer.render(pose, K).amodal_masks  # also leaves the camera at `pose` for the direct call below
    np.testing.assert_array_equal(culled, renderer._object_depths(list(range(len(scene.objects)))) > 0)
    # Looking away from the table, no object is drawn at all.
    away = pose.copy()
    away[:3, :3] = away[:3, :3] @ cv2.Rodrigues(np.array([0.0, np.pi, 0.0]))[0]
    assert renderer._objects_in_view(away, K) == []
