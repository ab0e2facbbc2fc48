"""Object sets: keypoint order and geometry, BOP models loading, built-in stand-ins, clear errors."""

import dataclasses
import json
from typing import get_args

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from datagen.format.objects import (
    BOX_EDGES,
    IBB_CROSS_RATIO,
    IBB_EDGE_POINTS,
    KEYPOINT_LAYOUTS,
    METRIC_POINTS,
    N_MODEL_POINTS,
    OBJECT_ARRAYS,
    KeypointRepresentation,
    ObjectSetError,
    ObjectSetMeta,
    box_corners,
    farthest_point_sampling,
    ibb_keypoints,
    keypoint_layout,
)
from datagen.objects import load_bop_models, load_object_set
from datagen.standins import STANDINS_JSON


def _cross_ratio(a, b, c, d):
    return np.linalg.norm(c - a) * np.linalg.norm(d - b) / (np.linalg.norm(c - b) * np.linalg.norm(d - a))


def test_box_edges_are_the_twelve_unit_edges():
    corners = box_corners(np.zeros(3), np.ones(3))
    lengths = np.linalg.norm(corners[BOX_EDGES[:, 0]] - corners[BOX_EDGES[:, 1]], axis=1)
    assert len(BOX_EDGES) == 12 and len({tuple(e) for e in BOX_EDGES.tolist()}) == 12
    np.testing.assert_allclose(lengths, 1.0)
    assert np.bincount(BOX_EDGES.ravel(), minlength=8).tolist() == [3] * 8


def test_ibb_keypoints_order_and_cross_ratio():
    bbox_min, bbox_size = np.array([-0.1, -0.2, -0.05]), np.array([0.2, 0.4, 0.1])
    points = ibb_keypoints(bbox_min, bbox_size)
    assert points.shape == (32, 3)
    np.testing.assert_allclose(points[:8], box_corners(bbox_min, bbox_size))
    np.testing.assert_allclose(points[0], bbox_min)
    np.testing.assert_allclose(points[7], bbox_min + bbox_size)
    assert len(np.unique(points.round(9), axis=0)) == 32
    for a, b, c, d in IBB_EDGE_POINTS:
        pa, pb, pc, pd = points[[a, b, c, d]]
        np.testing.assert_allclose(pb, pa + (pd - pa) / 3)
        np.testing.assert_allclose(pc, pa + 2 * (pd - pa) / 3)
        assert _cross_ratio(pa, pb, pc, pd) == pytest.approx(IBB_CROSS_RATIO)


def test_farthest_point_sampling_is_spread_and_deterministic():
    points = np.random.default_rng(0).normal(size=(500, 3))
    first = farthest_point_sampling(points, 8)
    np.testing.assert_array_equal(first, farthest_point_sampling(points, 8))
    spacing = np.linalg.norm(first[:, None] - first[None], axis=-1)[np.triu_indices(8, 1)]
    random_spacing = np.linalg.norm(points[:8, None] - points[None, :8], axis=-1)[np.triu_indices(8, 1)]
    assert spacing.min() > random_spacing.min()


def test_bop_models_load_in_metres_with_real_metadata(ycbv_models_dir):
    info = json.loads((ycbv_models_dir / "models_info.json").read_text())
    objects = load_bop_models(ycbv_models_dir, [1, 13, 16])
    meta = objects.meta()
    assert meta.obj_ids.tolist() == [1, 13, 16]
    assert meta.names == ("002_master_chef_can", "024_bowl", "036_wood_block")
    assert meta.symmetric.tolist() == [False, True, True]
    for obj in objects:
        entry = info[str(obj.obj_id)]
        size_mm = [entry[f"size_{a}"] for a in "xyz"]
        np.testing.assert_allclose(obj.mesh.extents * 1000, size_mm, atol=0.5)
        np.testing.assert_allclose(obj.bbox_size * 1000, size_mm, atol=1e-6)
        assert obj.diameter == pytest.approx(entry["diameter"] / 1000)
        assert obj.mesh.visual.kind == "texture"
        assert obj.model_points.shape == (N_MODEL_POINTS, 3)
        # FPS keypoints lie on the surface: next to a dense surface sample.
        dense, _ = trimesh.sample.sample_surface(obj.mesh, 200_000, seed=1)
        distance, _ = cKDTree(dense).query(obj.keypoints_fps)
        assert distance.max() < 2e-3
    assert len(objects.by_id(16).symmetries_discrete) == 7
    np.testing.assert_allclose(objects.by_id(13).symmetries_continuous[0]["axis"], [0, 0, 1])
    # The discrete symmetry of the can maps its model points onto the can's own surface (same box).
    sym = objects.by_id(1).symmetries_discrete[0]
    moved = objects.by_id(1).model_points @ sym[:3, :3].T + sym[:3, 3]
    np.testing.assert_allclose(moved.min(axis=0), objects.by_id(1).model_points.min(axis=0), atol=2e-3)
    # Metadata round trips through the BOP models_info form (mm).
    assert meta.models_info["16"]["size_z"] == pytest.approx(info["16"]["size_z"])


def test_model_points_are_reproducible(ycbv_models_dir):
    first = load_bop_models(ycbv_models_dir, [2]).meta()
    second = load_bop_models(ycbv_models_dir, [2]).meta()
    np.testing.assert_array_equal(first.model_points, second.model_points)
    np.testing.assert_array_equal(first.keypoints_fps, second.keypoints_fps)


def test_class_index_maps_ids_and_rejects_unknown(ycbv_models_dir):
    meta = load_bop_models(ycbv_models_dir, [3, 5, 9]).meta()
    assert meta.class_index([9, 3]).tolist() == [2, 0]
    with pytest.raises(ObjectSetError, match=r"\[4\]"):
        meta.class_index([4])
    assert meta.keypoints("bb8").shape == (3, 8, 3)
    with pytest.raises(ObjectSetError, match="representation"):
        meta.keypoints("ibb64")


def test_builtin_standins_have_real_ids_names_and_extents():
    entries = json.loads(STANDINS_JSON.read_text())["objects"]
    objects = load_object_set("builtin")
    assert objects.ids == list(range(1, 22))
    for obj, entry in zip(objects, entries, strict=True):
        assert obj.name == entry["name"]
        np.testing.assert_allclose(obj.mesh.extents * 1000, entry["size_mm"], rtol=1e-6)
        np.testing.assert_allclose(obj.mesh.bounds.mean(axis=0), 0, atol=1e-9)
        assert obj.mesh.visual.kind == "texture"
        assert obj.mesh.is_watertight
    assert [o.obj_id for o in objects if o.symmetric] == [13, 16, 19, 20, 21]


def test_symmetric_set_is_configurable():
    objects = load_object_set("builtin", [1, 13, 18], symmetric_ids=[1, 13, 18])
    assert all(o.symmetric for o in objects)


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: None, "does not exist"),
        (lambda d: d.mkdir(), "models_info.json is missing"),
        (lambda d: (d.mkdir(), (d / "models_info.json").write_text("{not json")), "not a valid"),
        (lambda d: (d.mkdir(), (d / "models_info.json").write_text('{"1": {"diameter": 10}}')), "obj_000001.ply"),
    ],
)
def test_bad_models_directory_gives_clear_error(tmp_path, setup, message):
    models = tmp_path / "models"
    setup(models)
    with pytest.raises(ObjectSetError, match=message):
        load_bop_models(models)


def test_unknown_object_ids_are_named(ycbv_models_dir):
    with pytest.raises(ObjectSetError, match=r"\[22, 40\]"):
        load_bop_models(ycbv_models_dir, [1, 22, 40])
    with pytest.raises(ObjectSetError, match=r"\[30\]"):
        load_object_set("builtin", [30])


def test_one_table_of_keypoint_representations(ycbv_models_dir):
    assert set(KEYPOINT_LAYOUTS) == set(get_args(KeypointRepresentation))
    meta = load_bop_models(ycbv_models_dir, [3, 5]).meta()
    for name, layout in KEYPOINT_LAYOUTS.items():
        assert meta.keypoints(name).shape == (2, layout.count, 3)
        assert layout.edge_lines.size == 0 or layout.edge_lines.max() < layout.count
    assert [n for n, layout in KEYPOINT_LAYOUTS.items() if layout.has_ibb_edges] == ["ibb32"]
    np.testing.assert_array_equal(KEYPOINT_LAYOUTS["ibb32"].edge_lines, IBB_EDGE_POINTS)
    np.testing.assert_array_equal(KEYPOINT_LAYOUTS["bb8"].edge_lines, BOX_EDGES)
    with pytest.raises(ObjectSetError, match=r"unknown keypoint representation 'bb32'; choose one of \['bb8'"):
        keypoint_layout("bb32")


def test_object_meta_array_form_round_trips_and_checks_shapes(ycbv_models_dir):
    meta = load_bop_models(ycbv_models_dir, [3, 5]).meta()
    arrays = meta.to_arrays()
    assert list(arrays) == list(OBJECT_ARRAYS)
    # Every field is stored: the arrays, names, models_info, and the optional metric_points (None: not stored).
    stored = {*OBJECT_ARRAYS, METRIC_POINTS, "names", "models_info"}
    assert {f.name for f in dataclasses.fields(ObjectSetMeta)} == stored
    assert meta.metric_points is None and METRIC_POINTS not in arrays
    for name, (dtype, per_object) in OBJECT_ARRAYS.items():
        assert arrays[name].dtype == dtype and arrays[name].shape == (2, *per_object)
    back = ObjectSetMeta.from_arrays(arrays, list(meta.names), meta.models_info)
    assert back.names == meta.names and back.models_info == meta.models_info and back.shape_problems() == []
    for name in OBJECT_ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(meta, name), err_msg=name)
    broken = dataclasses.replace(meta, keypoints_fps=meta.keypoints_fps[:, :5], names=meta.names[:1])
    assert broken.shape_problems() == [
        "keypoints_fps must have shape (2, 8, 3), got (2, 5, 3)",
        "names has 1 entries for 2 objects",
    ]
    with pytest.raises(ObjectSetError, match="keypoints_fps must have shape"):
        broken.to_arrays()
    unsorted = dataclasses.replace(meta, obj_ids=meta.obj_ids[::-1].copy())
    assert unsorted.shape_problems() == ["obj_ids [5, 3] must be a non-empty ascending list"]
    with pytest.raises(ObjectSetError, match=r"lacks the arrays \['model_points'\]"):
        ObjectSetMeta.from_arrays({k: v for k, v in arrays.items() if k != "model_points"}, meta.names, {})


def _one_object_models_dir(ycbv_models_dir, tmp_path, entry_update=None, drop=()):
    """A models directory holding YCB-V object 2 (its PLY and texture copied) with an editable models_info entry."""
    import shutil

    models = tmp_path / "models"
    models.mkdir()
    entry = json.loads((ycbv_models_dir / "models_info.json").read_text())["2"]
    entry.update(entry_update or {})
    for key in drop:
        del entry[key]
    (models / "models_info.json").write_text(json.dumps({"2": entry}))
    for name in ("obj_000002.ply", "obj_000002.png"):
        shutil.copyfile(ycbv_models_dir / name, models / name)
    return models


@pytest.mark.parametrize("damage", ["missing", "corrupt", "truncated"])
def test_a_bad_texture_is_one_error_naming_the_file(ycbv_models_dir, tmp_path, damage, capfd):
    """Was: trimesh logged a traceback, the object rendered untextured (near black), the run went on."""
    models = _one_object_models_dir(ycbv_models_dir, tmp_path)
    texture = models / "obj_000002.png"
    if damage == "missing":
        texture.unlink()
    elif damage == "corrupt":
        texture.write_bytes(b"not a png at all")
    else:
        texture.write_bytes(texture.read_bytes()[:5000])
    with pytest.raises(ObjectSetError, match=r"obj_000002\.png (is missing|cannot be read as an image)") as info:
        load_bop_models(models)
    assert "\n" not in str(info.value) and str(texture) in str(info.value)
    assert "Traceback" not in capfd.readouterr().err


def test_model_files_are_the_plys_and_their_textures(ycbv_models_dir):
    from datagen.objects import model_files

    names = [p.name for p in model_files(ycbv_models_dir, [5, 2])]
    assert names == ["obj_000002.ply", "obj_000002.png", "obj_000005.ply", "obj_000005.png"]


@pytest.mark.parametrize(
    ("update", "drop", "message"),
    [
        ({}, ("diameter",), "diameter missing"),
        ({}, ("size_x", "min_z"), "min_z, size_x missing"),
        ({"diameter": "172.06"}, (), "diameter must be a number"),
        ({"size_y": None}, (), "size_y must be a number"),
        ({"diameter": -1.0}, (), "must be positive"),
    ],
)
def test_models_info_geometry_is_required_and_numeric(ycbv_models_dir, tmp_path, update, drop, message):
    """Was: a missing diameter or box was derived from the mesh; a string diameter named neither file nor object."""
    models = _one_object_models_dir(ycbv_models_dir, tmp_path, update, drop)
    with pytest.raises(ObjectSetError, match=message) as info:
        load_bop_models(models)
    assert f"{models / 'models_info.json'} object 2" in str(info.value)
