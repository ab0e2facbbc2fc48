"""Training and evaluation data: shard datasets, source mixing, resize with K, augmentation, batching.

Targets follow docs/architecture.md ("Model inputs and training targets"). Normalised coordinates are pixel
coordinates divided by the model input width / height: keypoints and centroids are point coordinates (pixel
centres, the frame K projects into), so `keypoints * (W, H)` projects consistently with the returned K; boxes are
BOP pixel extents, so `(cx - w / 2) * W` is the BOP x again. See docs/data.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from pydantic import Field, model_validator
from torch.utils.data import DataLoader, Dataset, Sampler, default_collate

from datagen.format.codecs import decode_image
from datagen.format.config import StrictConfig
from datagen.format.geometry import project_points
from datagen.format.objects import (
    DEFAULT_KEYPOINTS,
    SHARD_KEYPOINTS,
    KeypointRepresentation,
    ObjectSetMeta,
    check_object_set,
)
from datagen.format.shards import DatasetReader, FrameLabels
from yolopose.data.augment import (
    AugmentConfig,
    ImageAffine,
    clip_boxes,
    nearer_camera,
    photometric,
    sample_geometric,
    to_model_input,
)


class DataError(ValueError):
    """A data configuration that cannot be served; the message names the source and the reason."""


class SourceConfig(StrictConfig):
    """One dataset directory of shards, its mixing weight and the frames taken from it."""

    path: Path
    weight: float = Field(1.0, gt=0.0)
    scene_ids: list[int] | None = Field(None, description="sequences to use; None for all")
    exclude_scene_ids: list[int] = Field(
        default_factory=list,
        description="sequences left out, e.g. held out for validation (a val source with these scene_ids)",
    )
    max_frames: int | None = Field(None, ge=1, description="evenly spaced subset of the selected frames")

    @model_validator(mode="after")
    def _disjoint_scenes(self) -> SourceConfig:
        both = sorted(set(self.scene_ids or ()) & set(self.exclude_scene_ids))
        if both:
            raise ValueError(f"scene ids {both} are both selected (scene_ids) and left out (exclude_scene_ids)")
        return self


class DataConfig(StrictConfig):
    """What the loader serves, except execution (batch size, workers, rank, seed) and the input size and keypoint
    representation, which are the model's (`model.input_size`, `model.keypoints` of the TrainConfig, passed to
    build_loader)."""

    sources: list[SourceConfig] = Field(min_length=1)
    min_visib_fract: float = Field(0.0, ge=0.0, le=1.0)
    min_box_size: float = Field(0.0, ge=0.0, description="minimum visible box width and height, model input px")
    keep_all_instances: bool = Field(
        False, description="evaluation ground truth: ignore the filters and keep invisible instances (zero box)"
    )
    epoch_length: int | None = Field(None, ge=1, description="draws per training epoch; None: all selected frames")
    augment: AugmentConfig = AugmentConfig()
    verify_checksums: bool = Field(
        True, description="check every shard's SHA-256 against its manifest when opened; false for verified data"
    )

    @model_validator(mode="before")
    @classmethod
    def _model_settings(cls, values: object) -> object:
        if isinstance(values, dict) and "keypoints" in values:
            raise ValueError("keypoints is no longer a data setting: set model.keypoints (the loader uses the model's)")
        if isinstance(values, dict) and "input_size" in values:
            raise ValueError(
                "input_size is no longer a data setting: set model.input_size (the loader uses the model's)"
            )
        return values


class SampleKey(NamedTuple):
    """What a sampler yields: which frame of which source, and the (epoch, draw) that seed its augmentation.

    Carrying the epoch in the key (instead of a dataset attribute) keeps persistent workers, which hold their own
    copy of the dataset, in step with the sampler.
    """

    source: int
    frame: int
    epoch: int
    draw: int


def sample_rng(seed: int, key: SampleKey) -> np.random.Generator:
    """The augmentation RNG of one draw: a pure function of (seed, epoch, draw, source, frame)."""
    return np.random.default_rng(np.random.SeedSequence([seed, key.epoch, key.draw, key.source, key.frame]))


def select_frames(scene_ids: np.ndarray, source: SourceConfig) -> np.ndarray:
    """Indices of the frames of `source` to use: its sequences less the excluded ones, then an evenly spaced subset
    of max_frames."""
    frames = np.arange(len(scene_ids))
    present = set(np.unique(scene_ids).tolist())
    for what, ids in (("scene ids", source.scene_ids or ()), ("excluded scene ids", source.exclude_scene_ids)):
        missing = sorted(set(ids) - present)
        if missing:
            raise DataError(f"{source.path}: {what} {missing} are not in the dataset")
    if source.scene_ids is not None:
        frames = frames[np.isin(scene_ids, source.scene_ids)]
    frames = frames[~np.isin(scene_ids[frames], source.exclude_scene_ids)]
    if source.max_frames is not None and source.max_frames < len(frames):
        frames = frames[np.linspace(0, len(frames) - 1, source.max_frames).round().astype(np.int64)]
    if len(frames) == 0:
        raise DataError(f"{source.path}: no frames selected")
    return frames


class PoseDataset(Dataset):
    """The selected frames of one shard directory as (image (3, H, W) uint8 RGB at the model input size, target dict)
    (docs/architecture.md, "Model inputs and training targets"; the model converts and normalises uint8 itself).

    `dataset[i]` serves frame i without augmentation; `load(i, rng)` augments with `rng` when augmentation is on.
    The shards are checked against their manifest when opened (`config.verify_checksums`, DatasetReader).
    """

    def __init__(
        self,
        source: SourceConfig,
        config: DataConfig,
        keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS,
        *,
        input_size: tuple[int, int],
    ) -> None:
        self.source = source
        self.config = config
        self.keypoints = keypoints
        self.input_size = tuple(input_size)  # the model's input (H, W)
        self.reader = DatasetReader(source.path, verify_checksums=config.verify_checksums)
        self.objects: ObjectSetMeta = self.reader.objects
        self.frames = select_frames(np.asarray(self.reader.scene_ids), source)
        self._keypoints_3d = self.objects.keypoints(keypoints).astype(np.float64)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.load(index, None)

    def load(self, index: int, rng: np.random.Generator | None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Frame `index` of the selection, augmented with `rng` if given and augmentation is enabled."""
        scene_id, im_id, K, labels, image = self.read(int(self.frames[index]))
        out_hw = self.input_size
        augment = self.config.augment if rng is not None and self.config.augment.enabled else None
        geometric = sample_geometric(rng, augment.geometric, out_hw) if augment is not None else None
        image, K, affine = to_model_input(image, K, out_hw, geometric)
        if augment is not None:
            image = photometric(image, rng, augment.photometric)
        target = self._target(labels, affine, K, 1.0 if geometric is None else geometric.sx)
        target["scene_id"] = torch.tensor(scene_id, dtype=torch.int64)
        target["im_id"] = torch.tensor(im_id, dtype=torch.int64)
        return image_tensor(image), target

    def read(self, frame: int) -> tuple[int, int, np.ndarray, FrameLabels, np.ndarray]:
        """scene_id, im_id, K, labels and the decoded RGB image of frame `frame` of the reader."""
        # Labels and image bytes only: depth and masks, which a shard may hold, are not needed for training.
        scene_id, im_id, K, labels = self.reader.labels(frame)
        return scene_id, im_id, K, labels, decode_image(self.reader.image_bytes(frame))

    def _target(self, labels: FrameLabels, affine: ImageAffine, K: np.ndarray, zoom: float) -> dict[str, torch.Tensor]:
        """The labels of the model-input image (camera K) that `affine` made, of which `zoom` is augmentation's."""
        h, w = self.input_size
        boxes, kept_area = clip_boxes(affine.boxes(np.asarray(labels.bbox_visib, np.float64)), (h, w))
        # Cropping removes visible pixels; the kept share of the visible box approximates the kept share of them.
        visib = np.asarray(labels.visib_fract, np.float64) * kept_area
        keep = self.config.keep_all_instances | (
            (boxes[:, 2] > 0)
            & (boxes[:, 3] > 0)
            & (visib >= self.config.min_visib_fract)
            & (boxes[:, 2] >= self.config.min_box_size)
            & (boxes[:, 3] >= self.config.min_box_size)
        )
        obj_id = np.asarray(labels.obj_id, np.int64)[keep]
        R = np.asarray(labels.R, np.float64)[keep]
        t = np.asarray(labels.t, np.float64)[keep]
        classes = self.objects.class_index(obj_id)
        if self.keypoints == SHARD_KEYPOINTS:  # stored projected: only the affine to apply
            keypoints = affine.points(np.asarray(labels.keypoints_2d, np.float64)[keep])
        else:
            keypoints = project_points(self._keypoints_3d[classes], R, t, K)
        centroid = project_points(np.zeros((len(t), 1, 3)), R, t, K)[:, 0]
        scale = np.array([w, h], np.float64)
        boxes = boxes[keep]
        if zoom != 1.0:  # the image's keypoints and centroid, but depth and K of a camera `zoom` times nearer
            K, t = nearer_camera(K, t, zoom)
        cxcywh = np.concatenate([boxes[:, :2] + boxes[:, 2:] / 2.0, boxes[:, 2:]], axis=1) / np.tile(scale, 2)
        return {
            "labels": torch.from_numpy(classes.astype(np.int64)),
            "boxes": _f32(cxcywh.reshape(-1, 4)),
            "keypoints": _f32((keypoints / scale).reshape(len(obj_id), self._keypoints_3d.shape[1], 2)),
            "R": _f32(R.reshape(-1, 3, 3)),
            "t": _f32(t.reshape(-1, 3)),
            "centroid": _f32((centroid / scale).reshape(-1, 2)),
            "obj_id": torch.from_numpy(obj_id),
            "K": _f32(K),
            "image_size": torch.tensor([h, w], dtype=torch.int64),
        }


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """An RGB image (H, W, 3) uint8 as the model takes it: (3, H, W) uint8."""
    # uint8, not float: a quarter of the bytes from worker processes and to the GPU; the model converts.
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))


def _f32(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def check_same_objects(datasets: Sequence[PoseDataset]) -> ObjectSetMeta:
    """The common object set of all sources (check_object_set against the first); ObjectSetMismatchError otherwise."""
    first = datasets[0]
    for other in datasets[1:]:
        check_object_set(other.objects, first.objects, str(other.source.path), f"the first source {first.source.path}")
    return first.objects


class MixedDataset(Dataset):
    """Several sources behind one index space of SampleKeys; augments with the key's seeded RNG if `augment`."""

    def __init__(self, datasets: Sequence[PoseDataset], *, seed: int = 0, augment: bool = True) -> None:
        if not datasets:
            raise DataError("a MixedDataset needs at least one source")
        self.datasets = list(datasets)
        self.objects = check_same_objects(self.datasets)
        self.seed = seed
        self.augment = augment

    @property
    def sizes(self) -> list[int]:
        return [len(d) for d in self.datasets]

    def __len__(self) -> int:
        return sum(self.sizes)

    def __getitem__(self, key: SampleKey) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        rng = sample_rng(self.seed, key) if self.augment else None
        return self.datasets[key.source].load(key.frame, rng)


def _split_counts(total: int, weights: Sequence[float]) -> np.ndarray:
    """Integer draws per source summing to `total`, proportional to `weights` (largest remainder)."""
    share = np.asarray(weights, np.float64) / float(np.sum(weights)) * total
    counts = np.floor(share).astype(np.int64)
    counts[np.argsort(-(share - counts), kind="stable")[: total - int(counts.sum())]] += 1
    return counts


class MixedSampler(Sampler[SampleKey]):
    """Seeded weighted mixing of sources with a fixed epoch length, sharded over ranks like DistributedSampler.

    Each epoch draws exactly round(epoch_length * weight share) frames from each source (so the mix holds per epoch,
    not only on average), each source's frames from fresh random permutations (no repeats before a source is
    exhausted), in one random order across sources. All ranks compute the same global list from (seed, epoch) and
    take every world_size-th key, the list padded by wrapping so every rank gets the same count.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        weights: Sequence[float],
        epoch_length: int,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if len(sizes) != len(weights) or not sizes or min(sizes) < 1:
            raise DataError(f"one positive size per weight is needed, got sizes {list(sizes)}, weights {weights}")
        if not 0 <= rank < world_size:
            raise DataError(f"rank {rank} is not in 0..{world_size - 1}")
        self.sizes, self.weights = list(sizes), list(weights)
        self.epoch_length, self.seed, self.rank, self.world_size = epoch_length, seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return math.ceil(self.epoch_length / self.world_size)

    def global_keys(self) -> list[SampleKey]:
        """The whole epoch's draws, before sharding over ranks."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch]))
        counts = _split_counts(self.epoch_length, self.weights)
        frames = []
        for size, count in zip(self.sizes, counts, strict=True):
            rounds = max(1, -(-int(count) // size))
            frames.append(np.concatenate([rng.permutation(size) for _ in range(rounds)])[:count])
        sources = rng.permutation(np.repeat(np.arange(len(self.sizes)), counts))
        cursor = np.zeros(len(self.sizes), np.int64)
        keys = []
        for draw, source in enumerate(sources.tolist()):
            keys.append(SampleKey(source, int(frames[source][cursor[source]]), self.epoch, draw))
            cursor[source] += 1
        return keys

    def __iter__(self) -> Iterator[SampleKey]:
        keys = self.global_keys()
        padded = len(self) * self.world_size
        keys = (keys * (padded // len(keys) + 1))[:padded]
        return iter(keys[self.rank :: self.world_size])


class SequentialSampler(Sampler[SampleKey]):
    """Every selected frame of every source once, in order; rank r takes every world_size-th (no padding)."""

    def __init__(self, sizes: Sequence[int], *, rank: int = 0, world_size: int = 1) -> None:
        if not 0 <= rank < world_size:
            raise DataError(f"rank {rank} is not in 0..{world_size - 1}")
        self.keys = [SampleKey(s, f, 0, 0) for s, size in enumerate(sizes) for f in range(size)][rank::world_size]

    def set_epoch(self, epoch: int) -> None:
        """Evaluation order does not depend on the epoch; present so loops can treat every sampler alike."""

    def __len__(self) -> int:
        return len(self.keys)

    def __iter__(self) -> Iterator[SampleKey]:
        return iter(self.keys)


class BatchTargets(list):
    """The per-frame target dicts of a batch; a loader worker sends them to the main process as numpy arrays.

    A pickled tensor goes through shared memory with one file descriptor passed per tensor, which for a batch of 8
    frames with 11 small tensors each took longer than decoding the frames (docs/data.md, "Throughput"); small
    arrays pickled by value cost microseconds. Unpickling gives a plain list of dicts of tensors again.
    """

    def __reduce__(self) -> tuple:
        return _targets_from_numpy, ([{key: value.numpy() for key, value in t.items()} for t in self],)


def _targets_from_numpy(targets: list[dict[str, np.ndarray]]) -> list[dict[str, torch.Tensor]]:
    return [{key: torch.from_numpy(value) for key, value in t.items()} for t in targets]


def collate(
    batch: Sequence[tuple[torch.Tensor, dict[str, torch.Tensor]]],
) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
    """Stack images (B, 3, H, W) and cameras (B, 3, 3); targets stay a list (their instance counts differ)."""
    targets = BatchTargets(target for _, target in batch)
    # default_collate stacks into shared memory inside a worker, so batches reach the main process without a copy.
    return default_collate([image for image, _ in batch]), default_collate([t["K"] for t in targets]), targets


def build_dataset(
    config: DataConfig,
    *,
    input_size: tuple[int, int],
    keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS,
    seed: int = 0,
    train: bool = True,
) -> MixedDataset:
    """All sources of `config` as one MixedDataset at the model's `input_size` with `keypoints` targets (augmenting
    only for training)."""
    sources = [PoseDataset(s, config, keypoints, input_size=input_size) for s in config.sources]
    return MixedDataset(sources, seed=seed, augment=train)


def build_loader(
    config: DataConfig,
    *,
    input_size: tuple[int, int],
    batch_size: int,
    keypoints: KeypointRepresentation = DEFAULT_KEYPOINTS,
    workers: int = 0,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    train: bool = True,
    dataset: MixedDataset | None = None,
) -> DataLoader:
    """A DataLoader of (images, K, targets) batches; call `loader.sampler.set_epoch(epoch)` before each epoch.

    Training: weighted mixing with augmentation, `config.epoch_length` draws per epoch over all ranks, last partial
    batch dropped. Evaluation (`train=False`): every selected frame once, in order, unaugmented.
    `input_size` and `keypoints` are the model's (TrainConfig.model.input_size and .keypoints). `dataset` replaces
    `build_dataset(config, input_size=input_size, keypoints=keypoints, seed=seed, train=train)` (e.g. sources read
    by another reader).
    """
    if dataset is None:
        dataset = build_dataset(config, input_size=input_size, keypoints=keypoints, seed=seed, train=train)
    if train:
        length = config.epoch_length or len(dataset)
        weights = [s.weight for s in config.sources]
        sampler = MixedSampler(dataset.sizes, weights, length, seed=seed, rank=rank, world_size=world_size)
    else:
        sampler = SequentialSampler(dataset.sizes, rank=rank, world_size=world_size)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        # Workers need no init: torch seeds random / numpy / torch per worker, augmentation draws from per-sample
        # RNGs, and each worker opens its own HDF5 handles. (cv2.setNumThreads in a forked worker deadlocks.)
        persistent_workers=workers > 0,
        # Page-locked batches let the training loop's non_blocking copies to the GPU overlap with compute.
        pin_memory=torch.cuda.is_available(),
        generator=torch.Generator().manual_seed(seed),
        drop_last=train,
    )
