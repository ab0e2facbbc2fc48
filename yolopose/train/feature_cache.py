"""A frozen backbone's features, computed once per training frame (`loader.cache_backbone_features`).

With the backbone frozen (optim.backbone_lr = 0, frozen batch norm) and no augmentation, a frame's features are the
same at every draw. On the CPU recipe the backbone's forward is ~85% of a frozen-backbone step
(docs/experiments/2026-12-24-cpu-step-and-frozen-backbone.md), so computing it once per frame makes every later epoch
several times cheaper. The cache holds every
selected frame's features (float16) and target in memory: frames x C x H/s x W/s x 2 bytes per process (4000
frames of the CPU recipe: 205 MB). It is saved in the run directory with a fingerprint of the backbone's weights and
of the data, so a resumed run (a preempted job, a chunked benchmark) reads it instead of recomputing it; the
fingerprint is also written beside it (backbone_features.json), so a stale cache is recognised without loading it.
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from datagen.format.atomic import write_bytes_atomic, write_text_atomic
from yolopose.data.dataset import MixedDataset, SampleKey, collate
from yolopose.model.backbone import BackboneFeatures
from yolopose.model.detector import YOLOPose

CACHE_NAME = "backbone_features.pt"
FINGERPRINT_NAME = "backbone_features.json"  # {"fingerprint": ...} of the features in CACHE_NAME
BATCH = 16  # frames per backbone forward while filling the cache


class CachedFeatureDataset(Dataset):
    """A MixedDataset's frames as (features (C, h, w) float16, target), indexed by the same SampleKeys."""

    def __init__(self, features: Sequence[Tensor], targets: Sequence[list[dict]], image_hw: tuple[int, int]) -> None:
        self.features, self.targets, self.image_hw = list(features), list(targets), image_hw

    def __len__(self) -> int:
        return sum(len(f) for f in self.features)

    def __getitem__(self, key: SampleKey) -> tuple[Tensor, dict[str, Tensor]]:
        return self.features[key.source][key.frame], self.targets[key.source][key.frame]

    def collate(self, batch: Sequence[tuple[Tensor, dict[str, Tensor]]]) -> tuple[BackboneFeatures, Tensor, list]:
        """The loader's collate (yolopose.data.dataset.collate), the stacked features (float32) standing in for the
        images."""
        features, K, targets = collate(batch)
        return BackboneFeatures(features.float(), self.image_hw), K, targets


def fingerprint(model: YOLOPose, dataset: MixedDataset) -> str:
    """What the cached features depend on: the backbone's weights, the sources' frames and the input size."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.backbone.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    for source in dataset.datasets:
        manifest = Path(source.source.path) / "manifest.json"
        digest.update(manifest.read_bytes() if manifest.is_file() else str(source.source.path).encode())
        digest.update(source.frames.tobytes())
        digest.update(repr((source.input_size, source.keypoints)).encode())
    return digest.hexdigest()


@torch.no_grad()
def compute_features(
    model: YOLOPose, dataset: MixedDataset, device: torch.device, progress: bool
) -> tuple[list[Tensor], list[list[dict]]]:
    """Every selected frame's backbone features (float16, on the CPU) and target, per source, in frame order."""
    was_training = model.training
    model.eval()
    features, targets = [], []
    bar = tqdm(total=len(dataset), desc="backbone features", disable=not progress)
    try:
        for source in dataset.datasets:
            chunks, source_targets = [], []
            for start in range(0, len(source), BATCH):
                items = [source[i] for i in range(start, min(start + BATCH, len(source)))]
                images = torch.stack([image for image, _ in items]).to(device)
                chunks.append(model.backbone_features(images).to("cpu", torch.float16))
                source_targets += [target for _, target in items]
                bar.update(len(items))
            features.append(torch.cat(chunks))
            targets.append(source_targets)
    finally:
        bar.close()
        model.train(was_training)
    return features, targets


def cached_feature_loader(
    loader: DataLoader, model: YOLOPose, device: torch.device, run_dir: Path, *, write: bool, progress: bool
) -> DataLoader:
    """`loader` (same sampler, batch size and order) over its frames' cached backbone features.

    Reads run_dir/backbone_features.pt when its fingerprint matches, else computes the features and (where `write`:
    the main process) saves them there, each file written atomically: the features, then their fingerprint.
    """
    dataset: MixedDataset = loader.dataset
    key = fingerprint(model, dataset)
    path, fingerprint_path = Path(run_dir) / CACHE_NAME, Path(run_dir) / FINGERPRINT_NAME
    image_hw = tuple(dataset.datasets[0].input_size)
    cached = _load_cache(path, fingerprint_path, key)
    if cached is not None:
        features, targets = cached["features"], cached["targets"]
    else:
        features, targets = compute_features(model, dataset, device, progress)
        if write:
            path.parent.mkdir(parents=True, exist_ok=True)
            payload = {"fingerprint": key, "features": features, "targets": targets}
            write_bytes_atomic(path, _serialized(payload))
            write_text_atomic(fingerprint_path, json.dumps({"fingerprint": key}) + "\n")
    megabytes = sum(f.numel() * f.element_size() for f in features) / 2**20
    tqdm.write(f"backbone features of {len(dataset)} frames cached ({megabytes:.0f} MB): {path}", file=sys.stderr)
    cache = CachedFeatureDataset(features, targets, image_hw)
    return DataLoader(
        cache,
        batch_size=loader.batch_size,
        sampler=loader.sampler,
        collate_fn=cache.collate,
        generator=loader.generator,
        drop_last=loader.drop_last,
    )


def _load_cache(path: Path, fingerprint_path: Path, key: str) -> dict | None:
    """The cache at `path` if it holds the features of fingerprint `key`, else None; a stale one is not loaded."""
    try:
        stored = json.loads(fingerprint_path.read_text())["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError):  # absent (a cache of older code) or damaged: recompute
        return None
    if stored != key or not path.is_file():
        return None
    cached = torch.load(path, weights_only=True)
    # The key stored with the features decides: the two files are written one after the other.
    return cached if cached["fingerprint"] == key else None


def _serialized(payload: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()
