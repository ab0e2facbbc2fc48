"""One optimisation step and one epoch of them, as functions of explicit inputs (DETR's engine.train_one_epoch).

Nothing here knows about runs, checkpoints or logs: yolopose.train.trainer builds the inputs, and its `after_step`
hook sees every step (logging, preemption, step limits, mid-epoch checkpoints) and may end the epoch early.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import torch
from torch import nn

from yolopose.model.losses import PoseCriterion
from yolopose.runtime import autocast


@dataclass(frozen=True)
class StepRecord:
    """One step on this process: the loss terms and total (detached), its images, wall time incl. data loading."""

    terms: dict[str, torch.Tensor]
    images: int
    seconds: float


# Called after every step; returns True to end the epoch there.
StepHook = Callable[[StepRecord], bool]


@dataclass
class StepTotals:
    """Loss-term sums, steps, images and seconds over a run of steps (an epoch, a log window) on this process."""

    steps: int = 0
    images: int = 0
    seconds: float = 0.0
    sums: dict[str, torch.Tensor] = field(default_factory=dict)

    def add(self, record: StepRecord) -> None:
        for name, value in record.terms.items():
            self.sums[name] = self.sums[name] + value.float() if name in self.sums else value.float()
        self.steps += 1
        self.images += record.images
        self.seconds += record.seconds

    def means(self) -> dict[str, float]:
        """Mean of every loss term over the steps on this process (one device sync)."""
        if not self.steps:
            return {}
        names = sorted(self.sums)
        values = (torch.stack([self.sums[n] for n in names]) / self.steps).tolist()
        return dict(zip(names, values, strict=True))


@dataclass
class EpochStats(StepTotals):
    """The totals of an epoch (or of the part of it that ran) and whether the hook ended it early."""

    stopped: bool = False  # the loader may still have had batches


def train_step(
    model: nn.Module,
    criterion: PoseCriterion,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    batch: tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]],
    device: torch.device,
    *,
    amp_dtype: torch.dtype | None = None,
    grad_clip: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Forward (under autocast with `amp_dtype`), losses, backward through `scaler`, clipping, optimizer step.

    Returns the criterion's terms, detached. `grad_clip` > 0 clips the global gradient norm.
    """
    images, K, targets = batch
    images = images.to(device, non_blocking=True)
    K = K.to(device, non_blocking=True)
    targets = [{k: v.to(device, non_blocking=True) for k, v in t.items()} for t in targets]
    with autocast(device, amp_dtype):
        outputs = model(images, K, targets=targets)  # targets feed the denoising queries, if any
    # Outside autocast: the criterion casts to float32 itself, so matching and SLoss never run in half precision.
    losses = criterion(outputs, targets)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(losses["loss"]).backward()
    if grad_clip > 0:
        scaler.unscale_(optimizer)
        nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    scaler.step(optimizer)
    scaler.update()
    return {name: value.detach() for name, value in losses.items()}


def train_one_epoch(
    model: nn.Module,
    criterion: PoseCriterion,
    batches: Iterable,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    device: torch.device,
    *,
    amp_dtype: torch.dtype | None = None,
    grad_clip: float = 0.0,
    after_step: StepHook | None = None,
) -> EpochStats:
    """Train `model` (in train mode) on every batch of `batches` (images, K, targets) or until `after_step` says stop.

    `batches` is ready to iterate: setting the sampler's epoch, skipping the batches a resumed epoch already did and
    restoring RNG streams are the caller's (yolopose.train.trainer).
    """
    model.train()
    stats = EpochStats()
    tick = time.perf_counter()
    for batch in batches:
        terms = train_step(model, criterion, optimizer, scaler, batch, device, amp_dtype=amp_dtype, grad_clip=grad_clip)
        # Wall time per step including data loading: the throughput a run really gets.
        now = time.perf_counter()
        record = StepRecord(terms, len(batch[0]), now - tick)
        tick = now
        stats.add(record)
        if after_step is not None and after_step(record):
            stats.stopped = True
            break
    return stats
