"""HDF5 shards on real files: round trips, random access, fork safety, atomic commits, concurrency, determinism."""

import filecmp
import functools
import json
import multiprocessing
import os
import pickle
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from datagen.format.codecs import CodecError, decode_image, decode_png16, encode_image
from datagen.format.geometry import project_points
from datagen.format.objects import ObjectSetMeta
from datagen.format.shards import (
    INSTANCE_FIELDS,
    DatasetError,
    DatasetReader,
    Frame,
    FrameLabels,
    ShardWriter,
    completed_shards,
    init_dataset,
    read_object_meta,
    write_object_meta,
)
from datagen.format.shards import reader as shard_reader
from datagen.objects import ObjectSet, load_bop_models, make_object_model

HEIGHT, WIDTH = 48, 64
CONFIG = {"generator": "test", "render": {"width": WIDTH, "height": HEIGHT}}
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])


def make_object_set_meta():
    """A three-object set from trimesh boxes, so these tests need no external data."""
    boxes = [(1, (0.10, 0.05, 0.03)), (2, (0.06, 0.06, 0.12)), (5, (0.02, 0.08, 0.04))]
    models = [make_object_model(i, f"box_{i}", trimesh.creation.box(size), symmetric=i == 5) for i, size in boxes]
    return ObjectSet(tuple(models)).meta()


@pytest.fixture(scope="session")
def objects():
    return make_object_set_meta()


def make_labels(rng: np.random.Generator, n: int, obj_ids=(1, 2, 5)) -> FrameLabels:
    """Random poses and counts; keypoints_2d and bbox_obj follow from the pose (K, make_object_set_meta's boxes)."""
    px_all = rng.integers(50, 500, n)
    px_visib = (px_all * rng.uniform(0, 1, n)).astype(np.int64)
    obj_id = rng.choice(obj_ids, n)
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix() if n else np.zeros((0, 3, 3))
    t = np.column_stack([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.5, n)])
    keypoints = project_points(_box_objects().keypoints_ibb[_box_objects().class_index(obj_id)], R, t, K)
    low, high = keypoints.min(axis=1, initial=np.inf), keypoints.max(axis=1, initial=-np.inf)
    return FrameLabels(
        obj_id=obj_id,
        R=R,
        t=t,
        bbox_obj=np.column_stack([low + 1, high - low - 2]),  # the silhouette lies inside the projected box
        bbox_visib=np.column_stack([rng.uniform(0, 40, (n, 2)), rng.uniform(0, 20, (n, 2))]),
        px_count_all=px_all,
        px_count_visib=px_visib,
        visib_fract=px_visib / px_all,
        keypoints_2d=keypoints,
    )


@functools.cache
def _box_objects() -> ObjectSetMeta:
    return make_object_set_meta()


def smooth_image(rng: np.random.Generator, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """A photo-like image (smooth shading plus a little noise), so JPEG errors are those of natural images."""
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    base = np.stack([np.sin(3 * x + c) * np.cos(2 * y - c) for c in rng.uniform(0, 3, 3)], axis=-1)
    return np.clip(127 + 100 * base + rng.normal(0, 3, base.shape), 0, 255).astype(np.uint8)


def make_frame(rng: np.random.Generator, scene_id: int, im_id: int, n: int, *, extras: bool = True) -> Frame:
    mask = np.zeros((HEIGHT, WIDTH), np.uint16)
    for k in range(n):
        mask[4 * k : 4 * k + 4, :10] = k + 1
    depth = rng.uniform(0.3, 2.0, (HEIGHT, WIDTH)).astype(np.float32)
    depth[:5] = 0.0  # no depth there
    return Frame(
        image=smooth_image(rng),
        K=K,
        scene_id=scene_id,
        im_id=im_id,
        labels=make_labels(rng, n),
        depth=depth if extras else None,
        mask_visib=mask if extras else None,
    )


def make_frames(seed: int, count: int, scene_id: int = 0, extras: bool = True) -> list[Frame]:
    rng = np.random.default_rng(seed)
    return [make_frame(rng, scene_id, i, i % 4, extras=extras) for i in range(count)]


def write_shard(root: Path, index: int, frames: list[Frame], objects, **kwargs):
    with ShardWriter(root, index, objects=objects, source="generated", seed=7, config=CONFIG, **kwargs) as writer:
        for frame in frames:
            writer.add(frame)
        return writer.commit()


def make_dataset(root: Path, objects, shard_frames=(5, 3)) -> list[list[Frame]]:
    init_dataset(root, CONFIG)
    shards = [make_frames(100 + s, n, scene_id=s) for s, n in enumerate(shard_frames)]
    for s, frames in enumerate(shards):
        write_shard(root, s, frames, objects)
    return shards


def assert_labels_equal(a: FrameLabels, b: FrameLabels) -> None:
    for name, (dtype, _) in INSTANCE_FIELDS.items():
        assert getattr(b, name).dtype == np.dtype(dtype), name
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_round_trip_jpeg_with_depth_and_masks(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    frames = make_frames(0, 6)
    record = write_shard(tmp_path, 0, frames, objects)
    assert (record.file, record.frames, record.instances) == ("shard_000000.h5", 6, sum(i % 4 for i in range(6)))
    reader = DatasetReader(tmp_path)
    assert len(reader) == 6
    for written, read in zip(frames, reader, strict=True):
        assert (read.scene_id, read.im_id) == (written.scene_id, written.im_id)
        assert read.image.shape == (HEIGHT, WIDTH, 3) and read.image.dtype == np.uint8
        assert np.abs(read.image.astype(int) - written.image).mean() < 3.0  # JPEG quality 90
        assert read.K.dtype == np.float64
        np.testing.assert_array_equal(read.K, written.K)
        assert_labels_equal(written.labels, read.labels)
        assert read.depth.dtype == np.float32
        np.testing.assert_allclose(read.depth, written.depth, atol=0.5e-4 + 1e-7)  # 0.1 mm units
        assert np.all(read.depth[:5] == 0)
        np.testing.assert_array_equal(read.mask_visib, written.mask_visib)


def test_png_images_are_lossless_and_optional_arrays_absent(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    frames = make_frames(1, 3, extras=False)
    write_shard(tmp_path, 0, frames, objects, image_encoding="png")
    reader = DatasetReader(tmp_path)
    for written, read in zip(frames, reader, strict=True):
        np.testing.assert_array_equal(read.image, written.image)
        assert read.depth is None and read.mask_visib is None
    assert reader.image_encoding(0) == "png"
    assert reader.image_bytes(0)[:4] == b"\x89PNG"


def test_object_set_and_attributes_are_stored(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, make_frames(2, 1), objects)
    reader = DatasetReader(tmp_path)
    assert reader.objects.names == objects.names
    for name in ("obj_ids", "diameters", "symmetric", "bbox_min", "bbox_size", "keypoints_ibb", "model_points"):
        np.testing.assert_array_equal(getattr(reader.objects, name), getattr(objects, name), err_msg=name)
    assert reader.objects.models_info == json.loads(json.dumps(objects.models_info))
    attrs = reader.shard_attributes(0)
    assert attrs["format"] == "yolopose-shard" and attrs["format_version"] == 1
    assert (attrs["source"], attrs["seed"], attrs["config"], attrs["shard_index"]) == ("generated", 7, CONFIG, 0)


def test_random_access_and_iteration_over_shards(tmp_path: Path, objects):
    shards = make_dataset(tmp_path, objects, shard_frames=(5, 3, 4))
    written = [frame for frames in shards for frame in frames]
    reader = DatasetReader(tmp_path)
    assert [r.shard_index for r in reader.shards] == [0, 1, 2]
    assert len(reader) == 12
    np.testing.assert_array_equal(reader.scene_ids, [f.scene_id for f in written])
    np.testing.assert_array_equal(reader.im_ids, [f.im_id for f in written])
    np.testing.assert_array_equal(reader.image_sizes, np.tile([HEIGHT, WIDTH], (12, 1)))
    for i in np.random.default_rng(0).permutation(12):
        frame = reader[int(i)]
        assert (frame.scene_id, frame.im_id) == (written[i].scene_id, written[i].im_id)
        assert_labels_equal(written[i].labels, frame.labels)
        scene_id, im_id, K_read, labels = reader.labels(int(i))
        assert (scene_id, im_id) == (frame.scene_id, frame.im_id)
        np.testing.assert_array_equal(K_read, frame.K)
        assert_labels_equal(frame.labels, labels)
        np.testing.assert_array_equal(decode_image(reader.image_bytes(int(i))), frame.image)
    assert reader[-1].im_id == written[-1].im_id
    with pytest.raises(IndexError):
        reader[12]
    assert [f.im_id for f in reader] == [f.im_id for f in written]
    assert len(reader.shard_labels(1)) == sum(len(f.labels) for f in shards[1])


def test_reader_keeps_a_bounded_number_of_files_open(tmp_path: Path, objects, monkeypatch):
    monkeypatch.setattr(shard_reader, "MAX_OPEN_SHARDS", 2)
    make_dataset(tmp_path, objects, shard_frames=(1, 1, 1, 1))
    reader = DatasetReader(tmp_path)
    assert [reader[i].im_id for i in (0, 1, 2, 3, 0)] == [0] * 5
    assert len(reader._handles[os.getpid()]) == 2
    reader.close()
    assert os.getpid() not in reader._handles


def test_labels_are_copies_not_views_of_the_cache(tmp_path: Path, objects):
    make_dataset(tmp_path, objects)
    reader = DatasetReader(tmp_path)
    labels = reader[3].labels
    labels.t[:] = -1.0
    assert np.all(reader[3].labels.t[:, 2] > 0)


_FORKED_READER: DatasetReader | None = None


def _read_in_child(i: int) -> tuple[int, int, float, bytes]:
    frame = _FORKED_READER[i]
    return os.getpid(), frame.im_id, float(frame.image.mean()), frame.labels.R.tobytes()


def test_reader_works_in_forked_workers(tmp_path: Path, objects):
    global _FORKED_READER
    make_dataset(tmp_path, objects)
    reader = DatasetReader(tmp_path)
    expected = [(f.im_id, float(f.image.mean()), f.labels.R.tobytes()) for f in reader]  # parent holds open handles
    _FORKED_READER = reader
    try:
        with multiprocessing.get_context("fork").Pool(2) as pool:
            results = pool.map(_read_in_child, range(len(reader)), chunksize=1)
    finally:
        _FORKED_READER = None
    assert [r[1:] for r in results] == expected
    assert os.getpid() not in {r[0] for r in results}
    assert reader[0].im_id == expected[0][0]  # the parent's handles still work after the children exit


def test_reader_pickles_without_handles(tmp_path: Path, objects):
    make_dataset(tmp_path, objects)
    reader = DatasetReader(tmp_path)
    first = reader[0]
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(clone[0].image, first.image)


def test_frame_labels_select_and_validation():
    labels = make_labels(np.random.default_rng(0), 5)
    assert len(labels.select(labels.visib_fract > 2)) == 0
    picked = labels.select(np.array([True, False, True, False, False]))
    np.testing.assert_array_equal(picked.t, labels.t[[0, 2]])
    assert len(labels.select(3)) == 1 and labels.select(3).R.shape == (1, 3, 3)
    np.testing.assert_array_equal(labels.select(slice(1, 3)).obj_id, labels.obj_id[1:3])
    np.testing.assert_array_equal(labels.select([4, 0]).keypoints_2d, labels.keypoints_2d[[4, 0]])
    assert len(FrameLabels.empty()) == 0 and FrameLabels.empty().keypoints_2d.shape == (0, 32, 2)
    with pytest.raises(DatasetError, match="keypoints_2d must have shape"):
        FrameLabels(**{**vars(labels), "keypoints_2d": np.zeros((5, 8, 2))})
    with pytest.raises(DatasetError, match="selection mask"):
        labels.select(np.array([True, False]))


def test_frames_without_instances_round_trip(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    frame = make_frame(np.random.default_rng(3), 0, 0, 0)
    frame.labels = FrameLabels.empty()
    record = write_shard(tmp_path, 0, [frame], objects)
    assert record.instances == 0
    assert len(DatasetReader(tmp_path)[0].labels) == 0


def test_exception_inside_writer_leaves_no_shard(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    with pytest.raises(RuntimeError, match="render failed"):
        with ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG) as writer:
            writer.add(make_frames(0, 1)[0])
            assert writer.temp_path.is_file()
            raise RuntimeError("render failed")
    with ShardWriter(tmp_path, 1, objects=objects, source="generated", seed=0, config=CONFIG) as writer:
        writer.add(make_frames(0, 1)[0])  # leaving without commit() drops the shard too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "manifest.lock", "writers.lock"]
    assert completed_shards(tmp_path) == {}


def test_bad_frame_is_rejected_and_the_shard_stays_usable(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    good = make_frames(4, 2)
    unknown = make_frames(5, 2)[1]
    unknown.labels.obj_id[:] = 99
    no_depth = make_frames(6, 1)[0]
    no_depth.depth = None
    with ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG) as writer:
        writer.add(good[0])
        with pytest.raises(DatasetError, match=r"object ids \[99\] are not in"):
            writer.add(unknown)
        with pytest.raises(DatasetError, match="lacks depth"):
            writer.add(no_depth)
        with pytest.raises(DatasetError, match="image must be"):
            writer.add(Frame(np.zeros((4, 4), np.uint8), K, 0, 9, FrameLabels.empty()))
        writer.add(good[1])
        record = writer.commit()
    assert record.frames == 2
    assert [f.im_id for f in DatasetReader(tmp_path)] == [0, 1]


def test_writer_needs_an_initialised_dataset(tmp_path: Path, objects):
    with pytest.raises(DatasetError, match="manifest.json is missing"):
        ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG)
    assert list(tmp_path.iterdir()) == []


def test_rewriting_a_shard_replaces_its_manifest_entry(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    write_shard(tmp_path, 0, make_frames(0, 2), objects)
    record = write_shard(tmp_path, 0, make_frames(1, 3), objects)
    assert completed_shards(tmp_path) == {0: record}
    assert len(DatasetReader(tmp_path)) == 3


def _commit_shards(root: Path, indices: list[int], objects) -> None:
    for index in indices:
        write_shard(root, index, make_frames(index, 2, scene_id=index), objects)


def test_concurrent_commits_from_several_processes_all_land(tmp_path: Path, objects):
    init_dataset(tmp_path, CONFIG)
    context = multiprocessing.get_context("fork")
    workers = [
        context.Process(target=_commit_shards, args=(tmp_path, list(range(w, 12, 4)), objects)) for w in range(4)
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=60)
        assert worker.exitcode == 0
    records = completed_shards(tmp_path)
    assert sorted(records) == list(range(12))
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert [entry["shard_index"] for entry in manifest["shards"]] == list(range(12))
    np.testing.assert_array_equal(DatasetReader(tmp_path).scene_ids, np.repeat(np.arange(12), 2))


def test_init_dataset_checks_the_config(tmp_path: Path):
    root = tmp_path / "data"
    config = {"seed": 1, "render": {"width": 640, "sizes": (1, 2)}, "out": Path("/x")}
    init_dataset(root, config)
    init_dataset(root, {"seed": 1, "render": {"width": 640, "sizes": [1, 2]}, "out": "/x"})  # same after JSON
    with pytest.raises(DatasetError, match=r"different config: differs in keys \['extra', 'render.width'\]"):
        init_dataset(root, {"seed": 1, "render": {"width": 320, "sizes": [1, 2]}, "out": "/x", "extra": 0})
    assert json.loads((root / "manifest.json").read_text())["config"]["render"]["width"] == 640
    with pytest.raises(DatasetError, match="not JSON-serialisable"):
        init_dataset(tmp_path / "other", {"bad": object()})


def test_init_dataset_in_an_unwritable_place(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(DatasetError, match="cannot create dataset directory"):
        init_dataset(blocker / "data", CONFIG)


def test_reader_rejects_unusable_directories(tmp_path: Path, objects):
    with pytest.raises(DatasetError, match="manifest.json is missing"):
        DatasetReader(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="cannot be read as JSON"):
        DatasetReader(tmp_path)
    (tmp_path / "manifest.json").unlink()
    init_dataset(tmp_path, CONFIG)
    with pytest.raises(DatasetError, match="lists no shards"):
        DatasetReader(tmp_path)
    write_shard(tmp_path, 0, make_frames(0, 1), objects)
    with h5py.File(tmp_path / "shard_000000.h5", "r+") as shard:
        del shard["im_id"]
    with pytest.raises(DatasetError, match="shard_000000.h5: sha256 checksum does not match the manifest"):
        DatasetReader(tmp_path)
    with pytest.raises(DatasetError, match="shard_000000.h5 is not a complete shard"):
        DatasetReader(tmp_path, verify_checksums=False)
    (tmp_path / "shard_000000.h5").unlink()
    with pytest.raises(DatasetError, match="shard_000000.h5: listed in the manifest but the file is missing"):
        DatasetReader(tmp_path)


def test_identical_frames_give_identical_files(tmp_path: Path, objects):
    records = []
    for name in ("a", "b"):
        init_dataset(tmp_path / name, CONFIG)
        records.append(write_shard(tmp_path / name, 0, make_frames(9, 4), objects))
        time.sleep(1.1)  # HDF5 timestamps have one-second resolution
    assert records[0] == records[1]
    assert filecmp.cmp(tmp_path / "a" / "shard_000000.h5", tmp_path / "b" / "shard_000000.h5", shallow=False)


def test_object_meta_of_real_ycbv_models_round_trips(tmp_path: Path, ycbv_models_dir: Path):
    meta = load_bop_models(ycbv_models_dir, [1, 2]).meta()
    with h5py.File(tmp_path / "objects.h5", "w") as f:
        write_object_meta(f.create_group("objects"), meta)
    with h5py.File(tmp_path / "objects.h5", "r") as f:
        read = read_object_meta(f["objects"])
        assert read_object_meta(f).names == read.names  # a shard file itself is accepted too
    assert read.names == ("002_master_chef_can", "003_cracker_box")
    assert read.models_info == json.loads(json.dumps(meta.models_info))
    for name in ("obj_ids", "diameters", "bbox_size", "keypoints_ibb", "keypoints_fps", "model_points"):
        np.testing.assert_array_equal(getattr(read, name), getattr(meta, name), err_msg=name)


def test_bytes_per_frame_of_a_real_image(tmp_path: Path, ycbv_dir: Path, objects):
    image = decode_image((ycbv_dir / "test_sample" / "000048" / "rgb" / "000001.png").read_bytes())
    assert image.shape == (480, 640, 3)
    jpeg = encode_image(image, "jpeg", 90)
    assert len(jpeg) < 150_000  # about 107 KB
    mse = np.mean((decode_image(jpeg).astype(float) - image) ** 2)
    assert 10 * np.log10(255**2 / mse) > 30.0  # PSNR in dB; about 32.5 at quality 90 with 4:2:0 chroma
    init_dataset(tmp_path, CONFIG)
    rng = np.random.default_rng(0)
    frames = [Frame(image, K, 0, i, make_labels(rng, 3)) for i in range(4)]
    record = write_shard(tmp_path, 0, frames, objects)
    # The object set (about 20 KB per object) is stored once per shard; the rest is per frame.
    assert (record.bytes - 3 * 20_000) / record.frames < 150_000


def test_codec_errors_are_clear(tmp_path: Path, objects):
    with pytest.raises(CodecError, match="not a decodable JPEG / PNG image"):
        decode_image(b"not an image")
    with pytest.raises(CodecError, match="16-bit PNG"):
        decode_png16(encode_image(smooth_image(np.random.default_rng(0)), "png"))
    init_dataset(tmp_path, CONFIG)
    far = make_frames(0, 1)[0]
    far.depth[0, 0] = 7.0  # beyond uint16 at 0.1 mm
    with ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG) as writer:
        with pytest.raises(DatasetError, match=r"frame 0 .*depth must be finite and in \[0, 6.5535 m\]"):
            writer.add(far)


def _hold_a_shard_open(root: Path, objects, ready, release) -> None:
    with ShardWriter(root, 0, objects=objects, source="generated", seed=0, config=CONFIG) as writer:
        writer.add(make_frames(1, 1)[0])
        ready.set()
        release.wait(60)
        writer.commit()


def test_a_second_writer_of_the_same_shard_stops_and_leaves_the_first_alone(tmp_path: Path, objects):
    """The same command started twice: the second says who writes the shard instead of deleting its temp file."""
    init_dataset(tmp_path, CONFIG)
    context = multiprocessing.get_context("fork")
    ready, release = context.Event(), context.Event()
    first = context.Process(target=_hold_a_shard_open, args=(tmp_path, objects, ready, release))
    first.start()
    try:
        assert ready.wait(60)
        with pytest.raises(DatasetError, match=rf"another writer is writing .*shard_000000.h5 \(pid {first.pid} on "):
            ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG)
        assert len(list(tmp_path.glob("shard_000000.h5.tmp-*"))) == 1  # the first writer's file is intact
    finally:
        release.set()
        first.join(60)
    assert first.exitcode == 0 and sorted(completed_shards(tmp_path)) == [0]
    ShardWriter(tmp_path, 0, objects=objects, source="generated", seed=0, config=CONFIG).abort()  # free again
