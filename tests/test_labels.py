"""Label geometry and whole sequences: BOP definitions, dropping rules and seed determinism with the real renderer."""

import hashlib
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from datagen.format.camera import Camera
from datagen.format.geometry import project_points
from datagen.labels import bbox_from_mask, bbox_from_points, pose_in_camera
from datagen.objects import load_bop_models
from datagen.rendering.renderer import Renderer
from datagen.scenes.config import SceneConfig
from datagen.sequence import render_sequence

OBJ_IDS = [1, 2, 5, 10, 14, 15]
CONFIG = SceneConfig(objects_per_scene=(4, 6))


@pytest.fixture(scope="module")
def objects(ycbv_models_dir):
    return load_bop_models(ycbv_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(Camera()) as r:
        yield r


def sequence(objects, renderer, seed, scene_id=0, n_frames=2, **kwargs):
    return list(render_sequence(objects, CONFIG, renderer, seed, scene_id, n_frames, **kwargs))


def test_project_points_matches_opencv():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, (20, 3))
    rvec, t = np.array([0.3, -0.2, 0.1]), np.array([0.05, -0.02, 0.9])
    R = cv2.Rodrigues(rvec)[0]
    K = Camera().K
    expected = cv2.projectPoints(points, rvec, t, K, None)[0][:, 0]
    np.testing.assert_allclose(project_points(points, R, t, K), expected, atol=1e-9)


def test_pose_in_camera_composes_world_poses():
    rng = np.random.default_rng(1)
    world_from_obj, world_from_cam = np.eye(4), np.eye(4)
    world_from_obj[:3, :3] = cv2.Rodrigues(rng.normal(size=3))[0]
    world_from_obj[:3, 3] = rng.normal(size=3)
    world_from_cam[:3, :3] = cv2.Rodrigues(rng.normal(size=3))[0]
    world_from_cam[:3, 3] = rng.normal(size=3)
    R, t = pose_in_camera(world_from_obj, world_from_cam)
    x_obj = rng.normal(size=3)
    x_world = world_from_obj[:3, :3] @ x_obj + world_from_obj[:3, 3]
    x_cam = world_from_cam[:3, :3].T @ (x_world - world_from_cam[:3, 3])
    np.testing.assert_allclose(R @ x_obj + t, x_cam, atol=1e-12)


def test_boxes_follow_bop():
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    np.testing.assert_array_equal(bbox_from_mask(mask), [3, 2, 5, 2])  # w = x_max - x_min, as bop_toolkit
    np.testing.assert_array_equal(bbox_from_mask(np.zeros((4, 4), bool)), [-1, -1, -1, -1])
    np.testing.assert_allclose(bbox_from_points(np.array([[-5.5, 2.0], [700.0, 9.0]])), [-5.5, 2.0, 705.5, 7.0])


def test_sequence_labels_are_consistent(objects, renderer):
    frames = sequence(objects, renderer, seed=11, n_frames=3, with_depth=True, with_masks=True)
    assert [f.im_id for f in frames] == [0, 1, 2] and all(f.scene_id == 0 for f in frames)
    for frame in frames:
        labels = frame.labels
        assert len(labels) >= 1
        assert frame.image.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
        assert set(np.unique(frame.mask_visib)) <= set(range(len(labels) + 1))
        for row in range(len(labels)):
            visible = frame.mask_visib == row + 1
            assert visible.sum() == labels.px_count_visib[row]
            np.testing.assert_array_equal(bbox_from_mask(visible), labels.bbox_visib[row])
            assert labels.px_count_visib[row] <= labels.px_count_all[row]
            assert labels.visib_fract[row] == pytest.approx(labels.px_count_visib[row] / labels.px_count_all[row])
            assert labels.visib_fract[row] >= 0.1
            np.testing.assert_allclose(labels.R[row] @ labels.R[row].T, np.eye(3), atol=1e-5)
            x, y, w, h = labels.bbox_obj[row]
            vx, vy, vw, vh = labels.bbox_visib[row]
            assert x - 1 <= vx and y - 1 <= vy and vx + vw <= x + w + 1 and vy + vh <= y + h + 1
            assert 0.3 < labels.t[row, 2] < 1.6


def test_min_visib_fract_drops_occluded_instances(objects, renderer):
    everything = sequence(objects, renderer, seed=5, n_frames=1, min_visib_fract=0.0)[0].labels
    unoccluded = sequence(objects, renderer, seed=5, n_frames=1, min_visib_fract=0.999)[0].labels
    assert set(unoccluded.obj_id) <= set(everything.obj_id)
    assert np.all(unoccluded.visib_fract >= 0.999)
    kept = np.isin(everything.obj_id, unoccluded.obj_id)
    assert np.all(everything.visib_fract[~kept] < 0.999)


def test_same_seed_same_sequence_other_seed_differs(objects, renderer):
    a = sequence(objects, renderer, seed=3, scene_id=4)
    b = sequence(objects, renderer, seed=3, scene_id=4)
    c = sequence(objects, renderer, seed=3, scene_id=5)
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.image, fb.image)
        for name in ("obj_id", "R", "t", "bbox_obj", "bbox_visib", "px_count_all", "keypoints_2d"):
            np.testing.assert_array_equal(getattr(fa.labels, name), getattr(fb.labels, name))
    assert not np.array_equal(a[0].image, c[0].image)


def frame_digest(frame):
    parts = [frame.image.tobytes()] + [np.ascontiguousarray(getattr(frame.labels, n)).tobytes() for n in ("R", "t")]
    return hashlib.sha256(b"".join(parts)).hexdigest()


def test_sequence_is_identical_in_another_process(objects, renderer, ycbv_models_dir):
    script = textwrap.dedent(
        f"""
        import hashlib, numpy as np
        from datagen.objects import load_bop_models
        from datagen.rendering.renderer import Renderer
        from datagen.format.camera import Camera
        from datagen.scenes.config import SceneConfig
        from datagen.sequence import render_sequence
        objects = load_bop_models({str(ycbv_models_dir)!r}, {OBJ_IDS})
        with Renderer(Camera()) as renderer:
            config = SceneConfig(objects_per_scene=(4, 6))
            frame = next(render_sequence(objects, config, renderer, 3, 4, 2))
        parts = [frame.image.tobytes()] + [np.ascontiguousarray(getattr(frame.labels, n)).tobytes() for n in ("R", "t")]
        print(hashlib.sha256(b"".join(parts)).hexdigest())
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=85)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == frame_digest(sequence(objects, renderer, seed=3, scene_id=4)[0])
