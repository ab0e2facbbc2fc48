"""Loader throughput: HDF5 shards (JPEG) vs a BlenderProc / BOP-like folder (one PNG + one JSON per frame).

Both go through the same PoseDataset resize / augmentation / target code, MixedSampler and collate; only the frame
reader differs (shards: h5py + JPEG decode; folder: cv2.imread + json.load + keypoint projection). The inputs are
synthetic 640 x 480 frames written by this script, so it runs without the generator. It also times the readers'
start-up check of every shard against its manifest (SHA-256, datagen.format.shards.manifest.shard_damage) and gives
it as MB/s and as a share of one loader epoch (a training epoch takes at least as long as its loader's).

    python benchmarks/loader_bench.py [--frames 96] [--epochs 3] [--batch-size 8] [--dir /tmp/loader_bench]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader, Dataset

from datagen.format.atomic import file_sha256
from datagen.format.camera import Camera
from datagen.format.geometry import project_points
from datagen.format.objects import DEFAULT_KEYPOINTS, ObjectSetMeta, ibb_keypoints
from datagen.format.shards import Frame, FrameLabels, ShardWriter, init_dataset
from datagen.format.shards.manifest import manifest_records
from yolopose.data.augment import AugmentConfig
from yolopose.data.dataset import (
    DataConfig,
    MixedDataset,
    PoseDataset,
    SourceConfig,
    build_loader,
    collate,
)

HW = (480, 640)
K = Camera().K  # YCB-V's camera


def make_objects(count: int = 5) -> ObjectSetMeta:
    rng = np.random.default_rng(0)
    size = rng.uniform(0.05, 0.2, size=(count, 3))
    low = -size / 2
    kp = np.stack([ibb_keypoints(a, b) for a, b in zip(low, size, strict=True)])
    return ObjectSetMeta(
        obj_ids=np.arange(1, count + 1, dtype=np.int32),
        names=tuple(f"obj_{i:06d}" for i in range(1, count + 1)),
        diameters=np.linalg.norm(size, axis=1).astype(np.float32),
        symmetric=np.zeros(count, bool),
        bbox_min=low.astype(np.float32),
        bbox_size=size.astype(np.float32),
        keypoints_ibb=kp.astype(np.float32),
        keypoints_fps=kp[:, :8].astype(np.float32),
        model_points=rng.uniform(low[:, None], (low + size)[:, None], size=(count, 1500, 3)).astype(np.float32),
    )


def make_image(rng: np.random.Generator) -> np.ndarray:
    """A camera-like picture: smooth shading, a few flat-coloured shapes and mild sensor noise."""
    v, u = np.mgrid[0 : HW[0], 0 : HW[1]].astype(np.float32)
    base = rng.uniform(60, 200, 3) + np.stack([u / 8, v / 6, (u + v) / 10], axis=-1) * rng.uniform(-1, 1, 3)
    image = np.clip(base, 0, 255).astype(np.uint8)
    for _ in range(8):
        centre = tuple(int(c) for c in rng.uniform([0, 0], [HW[1], HW[0]]))
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        cv2.circle(image, centre, int(rng.integers(20, 90)), color, -1)
    noise = rng.normal(0, 3, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def make_labels(rng: np.random.Generator, objects: ObjectSetMeta) -> FrameLabels:
    n = int(rng.integers(3, 7))
    classes = rng.choice(objects.num_objects, size=n)
    centre = rng.uniform([60, 60], [HW[1] - 60, HW[0] - 60], size=(n, 2))
    t = (np.linalg.inv(K) @ np.c_[centre, np.ones(n)].T).T * rng.uniform(0.6, 1.2, size=(n, 1))
    R = Rotation.random(n, random_state=rng).as_matrix().reshape(n, 3, 3)
    keypoints = project_points(objects.keypoints_ibb[classes].astype(np.float64), R, t, K)
    low = np.clip(keypoints.min(axis=1) + 0.5, 0, [HW[1], HW[0]])
    box = np.c_[low, np.clip(keypoints.max(axis=1) + 0.5, 0, [HW[1], HW[0]]) - low]
    return FrameLabels(
        obj_id=objects.obj_ids[classes],
        R=R,
        t=t,
        bbox_obj=box,
        bbox_visib=box,
        px_count_all=np.full(n, 4000),
        px_count_visib=np.full(n, 3000),
        visib_fract=np.full(n, 0.75),
        keypoints_2d=keypoints,
    )


def write_inputs(root: Path, frames: int, frames_per_shard: int) -> tuple[Path, Path]:
    """The same frames as a shard dataset (JPEG q90) and as a folder of PNG + JSON files."""
    shards, folder = root / "shards", root / "folder"
    objects = make_objects()
    rng = np.random.default_rng(1)
    init_dataset(shards, {"benchmark": "loader"})
    (folder / "frames").mkdir(parents=True, exist_ok=True)
    # The folder reader needs the 3D keypoints (BOP folders carry only models): stored once, like models_info.
    (folder / "objects.json").write_text(
        json.dumps({"obj_ids": objects.obj_ids.tolist(), "keypoints_ibb": objects.keypoints_ibb.tolist()})
    )
    writer = None
    for index in range(frames):
        if index % frames_per_shard == 0:
            if writer is not None:
                writer.commit()
            config = {"benchmark": "loader"}
            writer = ShardWriter(
                shards, index // frames_per_shard, objects=objects, source="generated", seed=1, config=config
            )
        frame = Frame(
            image=make_image(rng), K=K, scene_id=index // 24, im_id=index % 24, labels=make_labels(rng, objects)
        )
        writer.add(frame)
        name = folder / "frames" / f"{index:06d}"
        cv2.imwrite(f"{name}.png", cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
        name.with_suffix(".json").write_text(json.dumps(bop_like_labels(frame)))
    writer.commit()
    return shards, folder


def bop_like_labels(frame: Frame) -> dict:
    """BOP's scene_camera / scene_gt / scene_gt_info fields of one frame (millimetres, as BOP stores them)."""
    labels = frame.labels
    return {
        "scene_id": frame.scene_id,
        "im_id": frame.im_id,
        "cam_K": frame.K.reshape(-1).tolist(),
        "gt": [
            {
                "obj_id": int(labels.obj_id[i]),
                "cam_R_m2c": labels.R[i].reshape(-1).tolist(),
                "cam_t_m2c": (labels.t[i] * 1000.0).tolist(),
            }
            for i in range(len(labels))
        ],
        "gt_info": [
            {
                "bbox_obj": labels.bbox_obj[i].tolist(),
                "bbox_visib": labels.bbox_visib[i].tolist(),
                "px_count_all": int(labels.px_count_all[i]),
                "px_count_visib": int(labels.px_count_visib[i]),
                "visib_fract": float(labels.visib_fract[i]),
            }
            for i in range(len(labels))
        ],
    }


class FolderDataset(PoseDataset):
    """PoseDataset over a folder of PNG + JSON frames: the reading a BlenderProc / BOP pipeline does per frame."""

    def __init__(self, folder: Path, config: DataConfig, objects: ObjectSetMeta) -> None:
        self.source = SourceConfig(path=folder)
        self.config = config
        self.objects = objects
        self.files = sorted((folder / "frames").glob("*.png"))
        self.frames = np.arange(len(self.files))
        self.keypoints = DEFAULT_KEYPOINTS  # the loaders' default, as PoseDataset(source, config) has it
        self.input_size = HW
        self._keypoints_3d = objects.keypoints(self.keypoints).astype(np.float64)
        self._ibb = np.asarray(json.loads((folder / "objects.json").read_text())["keypoints_ibb"], np.float64)

    def read(self, frame: int) -> tuple[int, int, np.ndarray, FrameLabels, np.ndarray]:
        path = self.files[frame]
        image = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        with open(path.with_suffix(".json")) as stream:
            raw = json.load(stream)
        K_frame = np.array(raw["cam_K"], np.float64).reshape(3, 3)
        gt, info = raw["gt"], raw["gt_info"]
        obj_id = np.array([g["obj_id"] for g in gt], np.int64)
        R = np.array([g["cam_R_m2c"] for g in gt], np.float64).reshape(-1, 3, 3)
        t = np.array([g["cam_t_m2c"] for g in gt], np.float64).reshape(-1, 3) / 1000.0
        classes = self.objects.class_index(obj_id)
        labels = FrameLabels(
            obj_id=obj_id,
            R=R,
            t=t,
            bbox_obj=np.array([i["bbox_obj"] for i in info]).reshape(-1, 4),
            bbox_visib=np.array([i["bbox_visib"] for i in info]).reshape(-1, 4),
            px_count_all=np.array([i["px_count_all"] for i in info]),
            px_count_visib=np.array([i["px_count_visib"] for i in info]),
            visib_fract=np.array([i["visib_fract"] for i in info]),
            keypoints_2d=project_points(self._ibb[classes], R, t, K_frame).reshape(-1, 32, 2),
        )
        return raw["scene_id"], raw["im_id"], K_frame, labels, image


def checksum_seconds(shards: Path, repeats: int = 20) -> float:
    """Median seconds of hashing every shard of `shards` as the readers' check does (file_sha256; the files were
    just written, so from the page cache: the hash's own cost, not the disk's)."""
    files = [shards / record.file for record in manifest_records(shards)]
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for path in files:
            file_sha256(path)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def epoch_rate(loader, epoch: int) -> float:
    """Images per second of one epoch of `loader`."""
    loader.sampler.set_epoch(epoch)
    start = time.perf_counter()
    images = sum(batch[0].shape[0] for batch in loader)
    return images / (time.perf_counter() - start)


def compare(first, second, epochs: int) -> tuple[float, float, float]:
    """Median images/s of two loaders and the median of their per-epoch ratios.

    Epochs alternate between the loaders so that load from other processes on a shared machine hits both alike;
    one warm-up epoch each (worker start, page cache) is not timed.
    """
    epoch_rate(first, 0), epoch_rate(second, 0)
    pairs = [(epoch_rate(first, e), epoch_rate(second, e)) for e in range(1, epochs + 1)]
    a, b = zip(*pairs, strict=True)
    return statistics.median(a), statistics.median(b), statistics.median(x / y for x, y in pairs)


def frame_times(first: PoseDataset, second: PoseDataset, step: str) -> tuple[float, float]:
    """Median milliseconds per frame in this process, the two datasets alternating frame by frame.

    step: 'read' (labels + decoded image), 'load' (read, resize, targets) or 'augment' (load with augmentation).
    """
    times: tuple[list[float], list[float]] = ([], [])
    for i in range(len(first)):
        for dataset, out in zip((first, second), times, strict=True):
            rng = np.random.default_rng(i) if step == "augment" else None
            start = time.perf_counter()
            if step == "read":
                dataset.read(int(dataset.frames[i]))
            else:
                dataset.load(i, rng)
            out.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(times[0]), statistics.median(times[1])


class CachedSamples(Dataset):
    """Samples loaded beforehand: a loader over them times only collate, the worker queue and the main process."""

    def __init__(self, samples: list) -> None:
        self.samples = samples

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> tuple:
        return self.samples[index]


def transfer_ms(dataset: PoseDataset, batch_size: int, epochs: int) -> float:
    """Median milliseconds per frame of collating batches in one worker and sending them to this process; the
    same for both readers (a worker runs torch single-threaded, as this measures it)."""
    samples = [dataset.load(i, None) for i in range(len(dataset))]
    loader = DataLoader(
        CachedSamples(samples), batch_size=batch_size, num_workers=1, collate_fn=collate, persistent_workers=True
    )
    times = []
    for _ in range(epochs + 1):  # the first epoch starts the worker: not timed
        start = time.perf_counter()
        frames = sum(len(targets) for _, _, targets in loader)
        times.append((time.perf_counter() - start) * 1000.0 / frames)
    return statistics.median(times[1:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=96)
    parser.add_argument("--frames-per-shard", type=int, default=48)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--dir", type=Path, default=None, help="where to write the inputs (default: a temp dir)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temp:
        root = args.dir or Path(temp)
        start = time.perf_counter()
        shards, folder = write_inputs(root, args.frames, args.frames_per_shard)
        shard_mb = sum(p.stat().st_size for p in shards.glob("*.h5")) / 1e6
        png_mb = sum(p.stat().st_size for p in (folder / "frames").iterdir()) / 1e6
        print(
            f"wrote {args.frames} frames in {time.perf_counter() - start:.1f} s: "
            f"shards {shard_mb:.1f} MB (JPEG), folder {png_mb:.1f} MB (PNG + JSON)"
        )
        hash_s = checksum_seconds(shards)
        print(f"checksum: SHA-256 of {shard_mb:.1f} MB of shards in {hash_s:.3f} s = {shard_mb / hash_s:.0f} MB/s")
        config = DataConfig(sources=[SourceConfig(path=shards)])
        shard_data = PoseDataset(config.sources[0], config, input_size=HW)
        folder_data = FolderDataset(folder, config, shard_data.objects)
        print(f"{'step':<16} {'shards ms/frame':>16} {'folder ms/frame':>16} {'ratio':>6}   (one process, medians)")
        totals = {step: frame_times(shard_data, folder_data, step) for step in ("read", "load", "augment")}
        # The split: each step's total minus the previous one; only 'read' differs between the two paths.
        rows = {
            "read": totals["read"],
            "resize+targets": tuple(a - b for a, b in zip(totals["load"], totals["read"], strict=True)),
            "augment": tuple(a - b for a, b in zip(totals["augment"], totals["load"], strict=True)),
            "collate+transfer": (transfer_ms(shard_data, args.batch_size, args.epochs),) * 2,
        }
        for step, (shard_ms, folder_ms) in rows.items():
            print(f"{step:<16} {shard_ms:>16.1f} {folder_ms:>16.1f} {folder_ms / shard_ms:>6.2f}")
        for step in ("load", "augment"):
            shard_ms, folder_ms = totals[step]
            print(f"{'total ' + step:<16} {shard_ms:>16.1f} {folder_ms:>16.1f} {folder_ms / shard_ms:>6.2f}")
        print(f"DataLoader, batch {args.batch_size}: medians over epochs; ratio = median of per-epoch shards / folder")
        print(f"{'augment':<8} {'workers':>7} {'shards img/s':>13} {'folder img/s':>13} {'ratio':>6}")
        shard_rates = {}
        for augment in (True, False):
            config = DataConfig(sources=[SourceConfig(path=shards)], augment=AugmentConfig(enabled=augment))
            for workers in args.workers:
                shard_loader = build_loader(config, input_size=HW, batch_size=args.batch_size, workers=workers)
                objects = shard_loader.dataset.objects
                folder_data = MixedDataset([FolderDataset(folder, config, objects)])
                folder_loader = build_loader(
                    config, input_size=HW, batch_size=args.batch_size, workers=workers, dataset=folder_data
                )
                shard_rate, folder_rate, ratio = compare(shard_loader, folder_loader, args.epochs)
                shard_rates[augment, workers] = shard_rate
                print(
                    f"{str(augment):<8} {workers:>7} {shard_rate:>13.1f} {folder_rate:>13.1f} {ratio:>6.2f}", flush=True
                )
                del shard_loader, folder_loader
        for (augment, workers), rate in shard_rates.items():
            epoch_s = args.frames / rate
            print(
                f"checksum at start-up: {100 * hash_s / epoch_s:.1f}% of one shard-loader epoch "
                f"({epoch_s:.2f} s at {rate:.1f} img/s, augment {augment}, {workers} workers)"
            )


if __name__ == "__main__":
    main()
