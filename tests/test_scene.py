"""Scene sampling and camera trajectories on the real YCB-V meshes: resting, non-overlapping, reproducible."""

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from datagen.objects import load_bop_models
from datagen.scenes.appearance import image_texture, random_texture
from datagen.scenes.config import AppearanceConfig, SceneConfig, SceneConfigError
from datagen.scenes.placement import convex_hull_2d, polygon_separation, stable_poses
from datagen.scenes.sampling import sample_scene
from datagen.scenes.trajectory import camera_trajectory

OBJ_IDS = [1, 2, 5, 10, 14, 15]
CONFIG = SceneConfig(physics={"enabled": False})  # kinematic placement: disjoint footprints


@pytest.fixture(scope="module")
def objects(ycbv_models_dir):
    return load_bop_models(ycbv_models_dir, OBJ_IDS)


@pytest.fixture(scope="module")
def scenes(objects):
    return [sample_scene(objects, CONFIG, np.random.default_rng(seed)) for seed in range(6)]


def world_vertices(objects, placed):
    pose = placed.world_from_obj
    return objects.by_id(placed.obj_id).mesh.vertices @ pose[:3, :3].T + pose[:3, 3]


def test_objects_rest_on_the_table_in_stable_poses(objects, scenes):
    for scene in scenes:
        assert CONFIG.objects_per_scene[0] <= len(scene.objects) <= len(OBJ_IDS)
        for placed in scene.objects:
            vertices = world_vertices(objects, placed)
            assert abs(vertices[:, 2].min()) < 2e-3, f"object {placed.obj_id} floats or sinks"
            # Stable: the centre of mass of the hull lies over the support polygon of the contact points.
            contact = vertices[vertices[:, 2] < 3e-3, :2]
            centre = objects.by_id(placed.obj_id).mesh.convex_hull.center_mass
            centre = placed.world_from_obj[:3, :3] @ centre + placed.world_from_obj[:3, 3]
            support = convex_hull_2d(contact)
            if len(support) >= 3:
                assert polygon_separation(support, centre[None, :2]) <= 5e-3, f"object {placed.obj_id} would tip"


def test_nothing_interpenetrates(objects, scenes):
    for scene in scenes:
        footprints = [convex_hull_2d(world_vertices(objects, p)[:, :2]) for p in scene.objects]
        for d in scene.distractors:
            mesh = d.mesh()
            vertices = mesh.vertices @ d.world_from_shape[:3, :3].T + d.world_from_shape[:3, 3]
            assert abs(vertices[:, 2].min()) < 1e-6
            footprints.append(convex_hull_2d(vertices[:, :2]))
        for i in range(len(footprints)):
            for j in range(i):
                assert polygon_separation(footprints[i], footprints[j]) >= CONFIG.object_gap - 1e-6


def test_objects_are_unique_and_from_the_subset(objects):
    config = SceneConfig(obj_ids=(2, 5, 14), objects_per_scene=(3, 9))
    scene = sample_scene(objects, config, np.random.default_rng(3))
    ids = [p.obj_id for p in scene.objects]
    assert len(ids) == len(set(ids)) and set(ids) <= {2, 5, 14}


def test_unknown_subset_id_is_a_clear_error(objects):
    with pytest.raises(SceneConfigError, match=r"\[99\] are not in the object set"):
        sample_scene(objects, SceneConfig(obj_ids=(1, 99)), np.random.default_rng(0))


def test_stable_poses_are_merged_probabilities(objects):
    poses = stable_poses(objects.by_id(2))  # the cracker box: a handful of faces to rest on
    assert 3 <= len(poses.rotations) <= 8
    np.testing.assert_allclose(poses.probabilities.sum(), 1.0)
    assert stable_poses(objects.by_id(2)) is poses  # cached


def test_sampling_is_reproducible(objects):
    a = sample_scene(objects, CONFIG, np.random.default_rng(7))
    b = sample_scene(objects, CONFIG, np.random.default_rng(7))
    c = sample_scene(objects, CONFIG, np.random.default_rng(8))
    assert [p.obj_id for p in a.objects] == [p.obj_id for p in b.objects]
    for p, q in zip(a.objects, b.objects, strict=True):
        np.testing.assert_array_equal(p.world_from_obj, q.world_from_obj)
    assert any(s.texture.tobytes() != t.texture.tobytes() for s, t in zip(a.surfaces, c.surfaces, strict=True))


def test_camera_trajectory_respects_the_config(scenes):
    for seed, scene in enumerate(scenes):
        poses = camera_trajectory(scene, CONFIG, 30, np.random.default_rng(seed))
        assert poses.shape == (30, 4, 4)
        offset = poses[:, :3, 3] - scene.look_at
        distance = np.linalg.norm(offset, axis=1)
        assert np.all((distance >= CONFIG.camera_distance[0] - 1e-9) & (distance <= CONFIG.camera_distance[1] + 1e-9))
        elevation = np.degrees(np.arcsin(offset[:, 2] / distance))
        assert np.all((elevation >= CONFIG.elevation_deg[0] - 1e-6) & (elevation <= CONFIG.elevation_deg[1] + 1e-6))
        for pose in poses:
            rotation = pose[:3, :3]
            np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
            assert np.linalg.det(rotation) > 0
            # OpenCV: z looks at the target, x stays within roll_max of horizontal, y points down-ish.
            np.testing.assert_allclose(
                rotation[:, 2], (scene.look_at - pose[:3, 3]) / np.linalg.norm(scene.look_at - pose[:3, 3]), atol=1e-9
            )
            assert abs(math.degrees(math.asin(rotation[2, 0]))) <= CONFIG.roll_max_deg + 1e-6
            assert rotation[2, 1] < 0
        # Smooth: no step is much larger than the average step along the arc.
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        assert steps.max() < 2.0 * steps.mean() + 1e-9


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"objects_per_scene": (5, 2)}, "0 <= low <= high"),
        ({"camera_distance": (0.0, 1.0)}, "must be positive"),
        ({"elevation_deg": (20.0, 95.0)}, "below 90"),
        ({"placement_area": (0.5, 2.0)}, "must fit on the smallest table"),
        ({"camera_distance": (0.6, 2.5)}, "outside the room"),
        ({"obj_ids": ()}, "at least one object"),
        ({"unknown": 1}, "Extra inputs"),
    ],
)
def test_scene_config_validation(kwargs, message):
    with pytest.raises(ValidationError, match=message):
        SceneConfig(**kwargs)


def test_polygon_separation():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert polygon_separation(square, square + [1.5, 0]) == pytest.approx(0.5)
    assert polygon_separation(square, square + [0.5, 0.5]) < 0
    np.testing.assert_allclose(convex_hull_2d(np.vstack([square, [[0.5, 0.5]]])), square)


def test_procedural_textures_are_muted():
    """Was: two random RGB colours per texture (mean HSV saturation ~0.5, checkers of cyan and magenta)."""
    textures = [random_texture(np.random.default_rng(seed)) for seed in range(40)]
    saturation = [cv2.cvtColor(t, cv2.COLOR_RGB2HSV)[..., 1].mean() / 255 for t in textures]
    assert np.mean(saturation) < 0.25 and max(saturation) < 0.45
    assert np.std([t.mean() for t in textures]) > 15  # still light and dark surfaces


def test_textures_come_from_the_image_folder(objects, tmp_path):
    for k, colour in enumerate([(200, 30, 30), (30, 200, 30), (30, 30, 200)]):
        image = np.zeros((30, 50, 3), np.uint8)
        image[:, :25] = colour  # left half coloured: the mirror tiling must show it on both outer sides
        cv2.imwrite(str(tmp_path / f"tex{k}.png"), image)
    (tmp_path / "readme.txt").write_text("not an image")
    config = SceneConfig(appearance=AppearanceConfig(texture_dir=str(tmp_path)))
    expected = [image_texture(tmp_path / f"tex{k}.png") for k in range(3)]
    assert expected[0].shape == (60, 100, 3) and np.array_equal(expected[0][:, 0], expected[0][:, -1])
    seen = set()
    for seed in range(4):
        for surface in sample_scene(objects, config, np.random.default_rng(seed)).surfaces:
            matches = [k for k, e in enumerate(expected) if np.array_equal(surface.texture, e)]
            assert len(matches) == 1, surface.name
            seen.add(matches[0])
    assert len(seen) >= 2


def test_a_bad_texture_folder_is_named(objects, tmp_path):
    with pytest.raises(ValidationError, match="does not exist"):
        AppearanceConfig(texture_dir=str(tmp_path / "nothing"))
    with pytest.raises(ValidationError, match="holds no"):
        AppearanceConfig(texture_dir=str(tmp_path))
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really")
    config = SceneConfig(appearance=AppearanceConfig(texture_dir=str(tmp_path)))
    with pytest.raises(SceneConfigError, match=r"broken\.jpg cannot be read as an image"):
        sample_scene(objects, config, np.random.default_rng(0))
