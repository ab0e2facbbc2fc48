"""yolopose.data.dataset over real HDF5 shards written here from synthetic frames with exactly projected labels."""

import zlib
from dataclasses import replace
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from datagen.format.geometry import project_points
from datagen.format.objects import (
    OBJECT_SET_TOLERANCE_M,
    ObjectSetMeta,
    ObjectSetMismatchError,
    check_object_set,
    ibb_keypoints,
)
from datagen.format.shards import Frame, FrameLabels, ShardWriter, init_dataset
from yolopose.data.augment import AugmentConfig, GeometricConfig, PhotometricConfig, sample_geometric
from yolopose.data.dataset import (
    DataConfig,
    DataError,
    MixedDataset,
    MixedSampler,
    PoseDataset,
    SampleKey,
    SequentialSampler,
    SourceConfig,
    build_loader,
    collate,
)

SRC_HW = (250, 400)  # resized to HW: x scales by 1.6, y by 1.92
HW = (480, 640)  # the model input size the loaders resize to
K_SRC = np.array([[420.0, 0.0, 201.3], [0.0, 430.0, 122.8], [0.0, 0.0, 1.0]])
NO_AUGMENT = AugmentConfig(enabled=False)
GEOMETRIC_ONLY = AugmentConfig(
    photometric=PhotometricConfig(p_color=0, p_blur=0, p_noise=0, p_jpeg=0),
    geometric=GeometricConfig(p=1.0, scale=(0.6, 1.8), translate=0.3),
)
PHOTOMETRIC_ONLY = AugmentConfig(
    photometric=PhotometricConfig(p_color=1, p_blur=1, p_noise=1, p_jpeg=1), geometric=GeometricConfig(p=0.0)
)


def make_objects(obj_ids=(1, 2, 5)) -> ObjectSetMeta:
    rng = np.random.default_rng(len(obj_ids))
    size = rng.uniform(0.05, 0.2, size=(len(obj_ids), 3))
    low = -size / 2
    return ObjectSetMeta(
        obj_ids=np.array(obj_ids, np.int32),
        names=tuple(f"obj_{i:06d}" for i in obj_ids),
        diameters=np.linalg.norm(size, axis=1).astype(np.float32),
        symmetric=np.zeros(len(obj_ids), bool),
        bbox_min=low.astype(np.float32),
        bbox_size=size.astype(np.float32),
        keypoints_ibb=np.stack([ibb_keypoints(a, b) for a, b in zip(low, size, strict=True)]).astype(np.float32),
        keypoints_fps=rng.uniform(low[:, None], (low + size)[:, None], size=(len(obj_ids), 8, 3)).astype(np.float32),
        model_points=rng.uniform(low[:, None], (low + size)[:, None], size=(len(obj_ids), 1500, 3)).astype(np.float32),
    )


def make_labels(rng: np.random.Generator, objects: ObjectSetMeta, n: int) -> FrameLabels:
    h, w = SRC_HW
    classes = rng.integers(0, objects.num_objects, size=n)
    centre = rng.uniform([0, 0], [w, h], size=(n, 2))
    depth = rng.uniform(0.5, 1.2, size=n)
    t = (np.linalg.inv(K_SRC) @ np.c_[centre, np.ones(n)].T).T * depth[:, None]
    R = Rotation.random(n, random_state=rng).as_matrix().reshape(n, 3, 3)
    R, t = R.astype(np.float32).astype(np.float64), t.astype(np.float32).astype(np.float64)
    keypoints = project_points(objects.keypoints_ibb[classes].astype(np.float64), R, t, K_SRC)
    # The visible box: the keypoints' extent in edge coordinates (point + 0.5), clipped to the image.
    low = np.clip(keypoints.min(axis=1) + 0.5, 0, [w, h])
    high = np.clip(keypoints.max(axis=1) + 0.5, 0, [w, h])
    box = np.c_[low, high - low]
    return FrameLabels(
        obj_id=objects.obj_ids[classes],
        R=R,
        t=t,
        bbox_obj=box,
        bbox_visib=box,
        px_count_all=np.full(n, 1000),
        px_count_visib=np.full(n, 500),
        visib_fract=rng.uniform(0.05, 1.0, size=n),
        keypoints_2d=keypoints,
    )


def write_dataset(root: Path, objects: ObjectSetMeta, scenes_per_shard: list[list[int]], frames_per_scene: int) -> Path:
    init_dataset(root, {"test": True})
    # crc32, not hash(): str hashes are salted per process, which made the fixture data (and tests) vary by run.
    rng = np.random.default_rng(zlib.crc32(root.name.encode()))
    for shard_index, scene_ids in enumerate(scenes_per_shard):
        with ShardWriter(root, shard_index, objects=objects, source="generated", seed=0, config={}) as writer:
            for scene_id in scene_ids:
                for im_id in range(frames_per_scene):
                    image = rng.integers(0, 256, size=(*SRC_HW, 3), dtype=np.uint8)
                    labels = make_labels(rng, objects, n=int(rng.integers(0, 5)) if im_id else 0)
                    writer.add(Frame(image=image, K=K_SRC, scene_id=scene_id, im_id=im_id, labels=labels))
            writer.commit()
    return root


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("data")
    objects = make_objects()
    return {
        "a": write_dataset(base / "a", objects, [[0, 1], [2]], frames_per_scene=4),
        "b": write_dataset(base / "b", objects, [[10, 11]], frames_per_scene=3),
        "other_objects": write_dataset(base / "c", make_objects((1, 2)), [[0]], frames_per_scene=2),
    }


def config_for(*paths: Path, **kwargs) -> DataConfig:
    kwargs.setdefault("augment", NO_AUGMENT)
    return DataConfig(sources=[SourceConfig(path=p) for p in paths], **kwargs)


def all_instances(dataset: PoseDataset, rng_seed: int | None = None):
    for i in range(len(dataset)):
        rng = None if rng_seed is None else np.random.default_rng([rng_seed, i])
        yield dataset.load(i, rng)


def test_targets_follow_the_contract(datasets):
    dataset = PoseDataset(SourceConfig(path=datasets["a"]), config_for(datasets["a"]), input_size=HW)
    assert len(dataset) == 12
    image, target = dataset[1]
    assert image.shape == (3, 480, 640) and image.dtype == torch.uint8
    n = len(target["labels"])
    shapes = {
        "labels": (n,),
        "boxes": (n, 4),
        "keypoints": (n, 32, 2),
        "R": (n, 3, 3),
        "t": (n, 3),
        "centroid": (n, 2),
        "obj_id": (n,),
        "K": (3, 3),
        "image_size": (2,),
        "scene_id": (),
        "im_id": (),
    }
    assert {k: tuple(v.shape) for k, v in target.items()} == shapes
    for key in ("labels", "obj_id", "image_size", "scene_id", "im_id"):
        assert target[key].dtype == torch.int64, key
    for key in ("boxes", "keypoints", "R", "t", "centroid", "K"):
        assert target[key].dtype == torch.float32, key
    assert target["image_size"].tolist() == [480, 640]
    np.testing.assert_array_equal(dataset.objects.obj_ids[target["labels"].numpy()], target["obj_id"].numpy())
    empty = dataset[0][1]  # im_id 0 frames are written without instances
    assert len(empty["labels"]) == 0 and empty["keypoints"].shape == (0, 32, 2) and empty["boxes"].shape == (0, 4)


def drawn_zoom(config: DataConfig, rng_seed: int, index: int, hw: tuple[int, int] = HW) -> float:
    """The zoom that `all_instances(dataset, rng_seed)` draws for frame `index` (load's first draw)."""
    rng = np.random.default_rng([rng_seed, index])
    return sample_geometric(rng, config.augment.geometric, hw).sx


def image_camera(target, zoom: float) -> tuple[np.ndarray, np.ndarray]:
    """The zoomed image's own camera and translations, from labels that read the zoom as a nearer camera."""
    K, t = target["K"].double().numpy().copy(), target["t"].double().numpy().copy()
    K[0, :2] *= zoom
    K[1, 1] *= zoom
    t[:, 2] *= zoom
    return K, t


def _check_projection(target, objects, representation="ibb32", atol_px=1e-3, zoom=1.0):
    h, w = target["image_size"].tolist()
    K, t = image_camera(target, zoom)
    R = target["R"].double().numpy()
    points = objects.keypoints(representation)[target["labels"].numpy()].astype(np.float64)
    keypoints = target["keypoints"].double().numpy() * [w, h]
    np.testing.assert_allclose(project_points(points, R, t, K), keypoints, atol=atol_px)
    centroid = target["centroid"].double().numpy() * [w, h]
    np.testing.assert_allclose(project_points(np.zeros((len(t), 1, 3)), R, t, K)[:, 0], centroid, atol=atol_px)
    # The labels' own camera and depth put the centroid there too: translation recovery sees a consistent pair.
    label_K, label_t = target["K"].double().numpy(), target["t"].double().numpy()
    np.testing.assert_allclose(
        project_points(np.zeros((len(t), 1, 3)), R, label_t, label_K)[:, 0], centroid, atol=atol_px
    )


def test_resize_updates_K_consistently(datasets):
    dataset = PoseDataset(SourceConfig(path=datasets["a"]), config_for(datasets["a"]), input_size=HW)
    reader = dataset.reader
    count = 0
    for i, (_, target) in enumerate(all_instances(dataset)):
        _check_projection(target, dataset.objects)
        # The returned keypoints are the shard's keypoints under the resize (half-pixel convention).
        labels = reader.labels(int(dataset.frames[i]))[3]
        resized = (labels.keypoints_2d.astype(np.float64) + 0.5) * [1.6, 1.92] - 0.5
        np.testing.assert_allclose(target["keypoints"].double().numpy() * [640, 480], resized, atol=1e-3)
        count += len(labels)
    assert count > 5
    K = dataset[1][1]["K"].double().numpy()
    np.testing.assert_allclose(K[[0, 1], [0, 1]], [420.0 * 1.6, 430.0 * 1.92])
    np.testing.assert_allclose(K[[0, 1], [2, 2]], [(201.3 + 0.5) * 1.6 - 0.5, (122.8 + 0.5) * 1.92 - 0.5])


@pytest.mark.parametrize("representation", ["bb8", "fps8"])
def test_other_keypoint_representations_are_projected(datasets, representation):
    config = config_for(datasets["a"], augment=GEOMETRIC_ONLY)
    dataset = PoseDataset(config.sources[0], config, representation, input_size=HW)
    for i, (_, target) in enumerate(all_instances(dataset, rng_seed=3)):
        assert target["keypoints"].shape[1] == 8
        _check_projection(target, dataset.objects, representation, zoom=drawn_zoom(config, 3, i))
    if representation == "bb8":
        ibb = PoseDataset(SourceConfig(path=datasets["a"]), config_for(datasets["a"]), input_size=HW)
        np.testing.assert_allclose(dataset[2][1]["keypoints"], ibb[2][1]["keypoints"][:, :8], atol=1e-5)


def test_geometric_augmentation_keeps_labels_consistent(datasets):
    config = config_for(datasets["a"], augment=GEOMETRIC_ONLY)
    dataset = PoseDataset(config.sources[0], config, input_size=HW)
    plain = PoseDataset(config.sources[0], config_for(datasets["a"]), input_size=HW)
    dropped = kept = 0
    for i, (_, target) in enumerate(all_instances(dataset, rng_seed=5)):
        zoom = drawn_zoom(config, 5, i)
        _check_projection(target, dataset.objects, zoom=zoom)
        n = len(target["labels"])
        kept += n
        dropped += len(plain[i][1]["labels"]) - n
        boxes = target["boxes"].double().numpy() * [640, 480, 640, 480]
        low, high = boxes[:, :2] - boxes[:, 2:] / 2, boxes[:, :2] + boxes[:, 2:] / 2
        assert np.all(low >= -1e-4) and np.all(high <= np.array([640, 480]) + 1e-4) and np.all(boxes[:, 2:] > 0)
        # Visible keypoints lie inside their instance's visible box: those inside the output image and inside the
        # source image as the affine K_new @ inv(K_src) maps it (in edge coordinates, point + 0.5).
        M = image_camera(target, zoom)[0] @ np.linalg.inv(K_SRC)
        scale = M[[0, 1], [0, 1]]
        shift = M[[0, 1], [2, 2]] - 0.5 * scale + 0.5
        src_low, src_high = np.maximum(shift, 0), np.minimum(scale * SRC_HW[::-1] + shift, [640, 480])
        edges = target["keypoints"].double().numpy() * [640, 480] + 0.5
        inside = np.all((edges >= src_low + 1e-6) & (edges <= src_high - 1e-6), axis=2)
        within = np.all((edges >= low[:, None] - 1e-3) & (edges <= high[:, None] + 1e-3), axis=2)
        assert np.all(within[inside])
    assert kept > 5 and dropped > 0  # strong zoom and shifts push some instances out


def test_a_zoom_labels_the_depth_of_a_nearer_camera(datasets):
    """Zoomed by s, an object looks s times nearer to the model (which never sees K): t_z / s, t_x and t_y as they
    were, and the focal lengths of the unzoomed image, the principal point where the zoom moved it."""
    config = config_for(datasets["a"], augment=GEOMETRIC_ONLY)
    dataset = PoseDataset(config.sources[0], config, input_size=HW)
    plain = PoseDataset(config.sources[0], config_for(datasets["a"]), input_size=HW)
    compared = 0
    for i, (_, target) in enumerate(all_instances(dataset, rng_seed=5)):
        zoom, before = drawn_zoom(config, 5, i), plain[i][1]
        K, plain_K = target["K"].double().numpy(), before["K"].double().numpy()
        np.testing.assert_allclose(K[[0, 1], [0, 1]], plain_K[[0, 1], [0, 1]])
        assert zoom != 1.0 and not np.allclose(K[:2, 2], plain_K[:2, 2])
        if torch.equal(target["obj_id"], before["obj_id"]):  # the same instances (the crop dropped none)
            t, plain_t = target["t"].double().numpy(), before["t"].double().numpy()
            np.testing.assert_allclose(t, plain_t * [1.0, 1.0, 1.0 / zoom], rtol=1e-6)
            compared += len(t)
    assert compared > 5


def test_augmented_image_follows_the_labels(tmp_path):
    # A blob drawn at an object's projected origin must land where the augmented centroid label says.
    objects = make_objects()
    rng = np.random.default_rng(0)
    labels = make_labels(rng, objects, n=1)
    centre = project_points(np.zeros((1, 1, 3)), labels.R.astype(np.float64), labels.t.astype(np.float64), K_SRC)
    centre = centre[0, 0]
    centre = np.clip(centre, 60, np.array(SRC_HW[::-1]) - 60)
    labels.t[:] = (np.linalg.inv(K_SRC) @ [*centre, 1.0]) * labels.t[0, 2]
    v, u = np.mgrid[0 : SRC_HW[0], 0 : SRC_HW[1]]
    blob = np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * 4.0**2))
    image = np.repeat((blob * 255).round().astype(np.uint8)[..., None], 3, axis=2)
    init_dataset(tmp_path, {})
    with ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config={}, image_encoding="png") as w:
        w.add(Frame(image=image, K=K_SRC, scene_id=0, im_id=0, labels=labels))
        w.commit()
    config = config_for(tmp_path, augment=GEOMETRIC_ONLY.model_copy(update={"geometric": GeometricConfig(p=1.0)}))
    dataset = PoseDataset(config.sources[0], config, input_size=HW)
    for seed in range(3):
        out, target = dataset.load(0, np.random.default_rng(seed))
        weight = out[0].double().numpy()
        yy, xx = np.mgrid[0:480, 0:640]
        found = np.array([(xx * weight).sum(), (yy * weight).sum()]) / weight.sum()
        np.testing.assert_allclose(found, target["centroid"][0].double().numpy() * [640, 480], atol=0.1)


def test_photometric_augmentation_leaves_labels_identical(datasets):
    config = config_for(datasets["a"], augment=PHOTOMETRIC_ONLY)
    dataset = PoseDataset(config.sources[0], config, input_size=HW)
    for i in range(1, 4):
        image, target = dataset.load(i, np.random.default_rng(i))
        plain_image, plain_target = dataset[i]
        assert not torch.equal(image, plain_image)
        assert target.keys() == plain_target.keys()
        for key in target:
            assert torch.equal(target[key], plain_target[key]), key


def test_visibility_and_box_size_filters(datasets):
    everything = PoseDataset(SourceConfig(path=datasets["a"]), config_for(datasets["a"]), input_size=HW)
    visible = PoseDataset(
        SourceConfig(path=datasets["a"]), config_for(datasets["a"], min_visib_fract=0.5), input_size=HW
    )
    large = PoseDataset(SourceConfig(path=datasets["a"]), config_for(datasets["a"], min_box_size=120.0), input_size=HW)
    reader = everything.reader
    totals = {"all": 0, "visible": 0, "large": 0}
    for i in range(len(everything)):
        labels = reader.labels(int(everything.frames[i]))[3]
        boxes = everything[i][1]["boxes"].numpy() * [640, 480, 640, 480]
        assert len(visible[i][1]["labels"]) == int(np.sum(labels.visib_fract >= 0.5))
        assert len(large[i][1]["labels"]) == int(np.sum(np.all(boxes[:, 2:] >= 120.0, axis=1)))
        large_boxes = large[i][1]["boxes"].numpy() * [640, 480, 640, 480]
        assert np.all(large_boxes[:, 2:] >= 120.0 - 1e-3)
        totals["all"] += len(labels)
        totals["visible"] += len(visible[i][1]["labels"])
        totals["large"] += len(large_boxes)
    assert totals["all"] > totals["visible"] > 0 and totals["all"] > totals["large"] > 0


def test_scene_selection_and_max_frames(datasets):
    config = config_for(datasets["a"])
    selected = PoseDataset(SourceConfig(path=datasets["a"], scene_ids=[2, 0]), config, input_size=HW)
    assert len(selected) == 8
    assert sorted({int(selected[i][1]["scene_id"]) for i in range(len(selected))}) == [0, 2]
    subset = PoseDataset(SourceConfig(path=datasets["a"], scene_ids=[1, 2], max_frames=3), config, input_size=HW)
    assert [(int(t["scene_id"]), int(t["im_id"])) for _, t in all_instances(subset)] == [(1, 0), (2, 0), (2, 3)]
    with pytest.raises(DataError, match=r"scene ids \[7\]"):
        PoseDataset(SourceConfig(path=datasets["a"], scene_ids=[0, 7]), config, input_size=HW)


def test_held_out_scenes_are_whole_sequences_apart(datasets):
    """exclude_scene_ids leaves whole sequences out of a source; a val source with those scene_ids serves them."""
    config = config_for(datasets["a"])
    train = PoseDataset(SourceConfig(path=datasets["a"], exclude_scene_ids=[1]), config, input_size=HW)
    val = PoseDataset(SourceConfig(path=datasets["a"], scene_ids=[1]), config, input_size=HW)
    everything = PoseDataset(SourceConfig(path=datasets["a"]), config, input_size=HW)
    train_frames = {(int(t["scene_id"]), int(t["im_id"])) for _, t in all_instances(train)}
    val_frames = {(int(t["scene_id"]), int(t["im_id"])) for _, t in all_instances(val)}
    assert {scene for scene, _ in train_frames} == {0, 2} and {scene for scene, _ in val_frames} == {1}
    assert train_frames | val_frames == {(int(t["scene_id"]), int(t["im_id"])) for _, t in all_instances(everything)}
    with pytest.raises(DataError, match=r"excluded scene ids \[7\]"):
        PoseDataset(SourceConfig(path=datasets["a"], exclude_scene_ids=[7]), config, input_size=HW)
    with pytest.raises(ValidationError, match=r"scene ids \[1\] are both selected"):
        SourceConfig(path=datasets["a"], scene_ids=[0, 1], exclude_scene_ids=[1])


def test_sources_must_share_the_object_set(datasets):
    config = config_for(datasets["a"], datasets["other_objects"])
    with pytest.raises(ObjectSetMismatchError, match="obj_ids"):
        MixedDataset([PoseDataset(s, config, input_size=HW) for s in config.sources])


def grown(objects: ObjectSetMeta, by_m: float) -> ObjectSetMeta:
    """The same ids with every box `by_m` larger along each axis about its centre: other meshes of the objects."""
    low, size = objects.bbox_min - by_m / 2, objects.bbox_size + by_m
    return replace(
        objects,
        diameters=np.linalg.norm(size, axis=1).astype(np.float32),
        bbox_min=low,
        bbox_size=size,
        keypoints_ibb=np.stack([ibb_keypoints(a, b) for a, b in zip(low, size, strict=True)]).astype(np.float32),
    )


def test_one_object_set_rule_for_mixing_training_and_evaluation(datasets, tmp_path):
    """Sources that may train together are the sets that may be evaluated together: one rule, one tolerance."""
    objects = make_objects()
    near, far = grown(objects, 0.5e-3), grown(objects, 1.5e-3)
    check_object_set(near, objects, "near")
    with pytest.raises(
        ObjectSetMismatchError, match=r"^far: object 1 \(obj_000001\) has other diameters than the model \("
    ) as info:
        check_object_set(far, objects, "far")
    assert "\n" not in str(info.value) and f"more than {OBJECT_SET_TOLERANCE_M * 1000:g} mm" in str(info.value)
    near_dir = write_dataset(tmp_path / "near", near, [[0]], frames_per_scene=2)
    far_dir = write_dataset(tmp_path / "far", far, [[0]], frames_per_scene=2)
    config = config_for(datasets["a"], near_dir, far_dir)
    a, near_data, far_data = (PoseDataset(s, config, input_size=HW) for s in config.sources)
    assert MixedDataset([a, near_data]).objects is a.objects
    with pytest.raises(ObjectSetMismatchError, match=f"^{far_dir}: object 1 .* than the first source {datasets['a']} "):
        MixedDataset([a, far_data])


def test_object_sets_with_the_same_ids_but_other_geometry_are_refused(ycbv_models_dir):
    from datagen.objects import load_bop_models, load_object_set

    real = load_bop_models(ycbv_models_dir, [2, 3]).meta()
    standins = load_object_set("builtin", [2, 3]).meta()
    check_object_set(real, real, "data")  # the same set passes
    with pytest.raises(ObjectSetMismatchError, match=r"data: object 2 \(003_cracker_box\) has other diameters .* vs"):
        check_object_set(standins, real, "data")


def test_mixing_follows_the_weights_and_shards_over_ranks():
    sampler = MixedSampler([50, 70], [1.0, 3.0], epoch_length=4001, seed=3)
    keys = list(sampler)
    sources = np.array([k.source for k in keys])
    assert len(keys) == 4001 and abs(np.mean(sources == 1) - 0.75) < 0.01
    # Sources interleave (no long runs) and each source's frames repeat only after it is exhausted.
    assert np.mean(sources[1:] != sources[:-1]) > 0.3
    first_50 = [k.frame for k in keys if k.source == 0][:50]
    assert sorted(first_50) == list(range(50))
    assert [k.draw for k in keys] == list(range(4001))
    assert keys == list(MixedSampler([50, 70], [1.0, 3.0], epoch_length=4001, seed=3))
    sampler.set_epoch(1)
    assert [k.frame for k in sampler][:20] != [k.frame for k in keys][:20]
    ranks = [MixedSampler([50, 70], [1.0, 3.0], 4001, seed=3, rank=r, world_size=3) for r in range(3)]
    shards = [list(r) for r in ranks]
    assert [len(s) for s in shards] == [len(r) for r in ranks] == [1334] * 3
    merged = [k for group in zip(*shards, strict=True) for k in group]
    assert merged[:4001] == keys and merged[4001:] == keys[:1]


def test_sequential_sampler_covers_each_frame_once():
    keys = [list(SequentialSampler([3, 2], rank=r, world_size=2)) for r in range(2)]
    assert sorted((k.source, k.frame) for k in keys[0] + keys[1]) == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1)]


def test_collate_stacks_images_and_cameras(datasets):
    config = config_for(datasets["a"], datasets["b"])
    mixed = MixedDataset([PoseDataset(s, config, input_size=HW) for s in config.sources], augment=False)
    batch = [mixed[SampleKey(0, 0, 0, 0)], mixed[SampleKey(1, 2, 0, 1)]]
    images, K, targets = collate(batch)
    assert images.shape == (2, 3, 480, 640) and K.shape == (2, 3, 3) and K.dtype == torch.float32
    assert len(targets) == 2 and torch.equal(K[1], targets[1]["K"])


def test_batch_targets_cross_processes_by_value(datasets):
    config = config_for(datasets["a"])
    dataset = PoseDataset(config.sources[0], config, input_size=HW)
    _, _, targets = collate([dataset[i] for i in range(3)])
    # ForkingPickler is what a loader worker's queue uses: tensors would go through shared memory, one fd each.
    received = ForkingPickler.loads(ForkingPickler.dumps(targets))
    assert type(received) is list and len(received) == 3
    for sent, got in zip(targets, received, strict=True):
        assert sent.keys() == got.keys()
        assert all(torch.equal(sent[k], got[k]) and sent[k].dtype == got[k].dtype for k in sent)
        assert not any(value.is_shared() for value in sent.values())  # pickled by value, not moved to shm


def _epoch(loader, epoch):
    loader.sampler.set_epoch(epoch)
    return [(images, targets) for images, _, targets in loader]


def _same_batches(first, second):
    assert len(first) == len(second)
    for (images_a, targets_a), (images_b, targets_b) in zip(first, second, strict=True):
        if not torch.equal(images_a, images_b):
            return False
        for a, b in zip(targets_a, targets_b, strict=True):
            if any(not torch.equal(a[k], b[k]) for k in a):
                return False
    return True


def test_loader_is_deterministic_and_worker_count_independent(datasets):
    config = DataConfig(
        sources=[SourceConfig(path=datasets["a"], weight=1.0), SourceConfig(path=datasets["b"], weight=3.0)],
        epoch_length=8,
        augment=AugmentConfig(geometric=GeometricConfig(p=1.0)),
    )
    serial = build_loader(config, input_size=(120, 160), batch_size=4, workers=0, seed=9)
    first = _epoch(serial, 0)
    assert len(first) == 2 and first[0][0].shape == (4, 3, 120, 160)
    assert _same_batches(first, _epoch(build_loader(config, input_size=(120, 160), batch_size=4, workers=0, seed=9), 0))
    assert not _same_batches(first, _epoch(serial, 1))
    assert not _same_batches(
        first, _epoch(build_loader(config, input_size=(120, 160), batch_size=4, workers=0, seed=10), 0)
    )
    # Two workers (each opening its own HDF5 handles) give exactly the same batches, epoch after epoch.
    parallel = build_loader(config, input_size=(120, 160), batch_size=4, workers=2, seed=9)
    assert parallel.persistent_workers
    assert _same_batches(first, _epoch(parallel, 0))
    assert _same_batches(_epoch(serial, 1), _epoch(parallel, 1))


def test_evaluation_loader_serves_every_frame_unaugmented(datasets):
    config = config_for(datasets["a"], datasets["b"], augment=AugmentConfig())
    loader = build_loader(config, input_size=HW, batch_size=5, train=False)
    ids = [(int(t["scene_id"]), int(t["im_id"])) for _, _, targets in loader for t in targets]
    assert len(ids) == 18 and len(set(ids)) == 18
    plain = PoseDataset(config.sources[0], config, input_size=HW)
    first_images = next(iter(loader))[0]
    assert torch.equal(first_images[1], plain[1][0])


def test_config_validation():
    with pytest.raises(ValidationError):
        DataConfig(sources=[])
    with pytest.raises(ValidationError):
        DataConfig(sources=[SourceConfig(path="x", weight=0.0)])
    with pytest.raises(ValidationError):
        DataConfig(sources=[SourceConfig(path="x")], keypoints="bb32")
    with pytest.raises(ValidationError, match="set model.keypoints"):
        DataConfig(sources=[SourceConfig(path="x")], keypoints="ibb32")
    with pytest.raises(ValidationError, match="set model.input_size"):
        DataConfig(sources=[SourceConfig(path="x")], input_size=(480, 640))


def test_generated_shards_project_consistently(tmp_path):
    # The generator's stored keypoints, R, t and K agree with each other through resize and augmentation.
    from datagen.format.camera import Camera
    from datagen.generate import GeneratorConfig, generate_dataset

    camera = Camera().scaled(160, 120)
    generator = GeneratorConfig(obj_ids=[1, 2, 5], num_sequences=1, frames_per_sequence=2, seed=3, camera=camera)
    generate_dataset(generator, tmp_path / "gen", progress=False)
    config = config_for(tmp_path / "gen", augment=GEOMETRIC_ONLY)
    dataset = PoseDataset(config.sources[0], config, input_size=(240, 320))
    instances = 0
    for _, target in all_instances(dataset):
        _check_projection(target, dataset.objects)
        instances += len(target["labels"])
    for i, (_, target) in enumerate(all_instances(dataset, rng_seed=1)):
        _check_projection(target, dataset.objects, zoom=drawn_zoom(config, 1, i, (240, 320)))
    assert instances > 0
