"""Training data: a torch Dataset over shards, mixing, resize with K, augmentation (shards -> batches)."""

from yolopose.data.dataset import DataConfig, build_loader

__all__ = ["DataConfig", "build_loader"]
