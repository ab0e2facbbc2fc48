"""Training: the loop (single process or DDP), its schedule and logs (batches -> checkpoints)."""

from yolopose.train.trainer import BEST, LAST, TrainingError, train

__all__ = ["BEST", "LAST", "TrainingError", "train"]
