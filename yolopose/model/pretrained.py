"""Initialise a YOLOPose from a local DETR COCO checkpoint (the paper's start) or a torchvision ResNet checkpoint.

Module names mirror DETR's, so a DETR key is a YOLOPose key; the exceptions are the object queries (DETR has 100,
the first N are loaded) and the COCO classifier (92 classes, never loaded). A torchvision ResNet's keys map to
`backbone.0.body.<key>`. Nothing is downloaded: pass the file.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

BACKBONE_PREFIX = "backbone.0.body."


@dataclass
class LoadReport:
    """What a checkpoint gave the model: loaded keys, skipped checkpoint keys with the reason, model keys not given."""

    kind: str  # "detr" or "resnet"
    loaded: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    def summary(self) -> str:
        lines = [
            f"{self.kind} checkpoint: loaded {len(self.loaded)} tensors, skipped {len(self.skipped)}, "
            f"{len(self.missing)} model tensors left at their initialisation"
        ]
        lines += [f"  skipped {key}: {reason}" for key, reason in sorted(self.skipped.items())]
        return "\n".join(lines)


def load_pretrained(model: nn.Module, path: str | Path) -> LoadReport:
    """Load a DETR checkpoint ({'model': state_dict}) or a torchvision ResNet state_dict into `model` in place."""
    try:
        # weights_only: a checkpoint is data, never code to run.
        checkpoint = torch.load(Path(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise ValueError(
            f"{path} holds more than tensors and plain containers, refused by weights_only: {err}"
        ) from None
    state = checkpoint.get("model", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds no state dict (got {type(checkpoint).__name__})")
    if any(key.startswith("transformer.") for key in state):
        return load_detr_state(model, state)
    if "conv1.weight" in state:
        return load_resnet_state(model, state)
    raise ValueError(
        f"{path} is neither a DETR checkpoint (keys 'transformer.*') nor a torchvision ResNet (key 'conv1.weight'); "
        f"its first keys are {list(state)[:5]}"
    )


def load_detr_state(model: nn.Module, state: dict[str, Tensor]) -> LoadReport:
    report = LoadReport("detr")
    num_queries = model.query_embed.num_embeddings
    mapped = {}
    for key, value in state.items():
        if key.startswith("class_embed."):
            report.skipped[key] = "COCO classifier: the object classes differ"
            continue
        if key == "query_embed.weight" and len(value) >= num_queries:
            value = value[:num_queries]  # the first N of DETR's 100 learned queries
        mapped[key] = value
    return _load(model, mapped, report)


def load_resnet_state(model: nn.Module, state: dict[str, Tensor]) -> LoadReport:
    report = LoadReport("resnet")
    mapped = {}
    for key, value in state.items():
        if key.startswith("fc."):
            report.skipped[key] = "ImageNet classifier: not part of the backbone"
        elif key.endswith("num_batches_tracked"):
            report.skipped[key] = "batch-norm step counter: frozen batch norm has none"
        else:
            mapped[BACKBONE_PREFIX + key] = value
    return _load(model, mapped, report)


def _load(model: nn.Module, mapped: dict[str, Tensor], report: LoadReport) -> LoadReport:
    """Load the tensors whose key and shape the model has; record the rest as skipped with the reason."""
    own = model.state_dict()
    accepted = {}
    for key, value in mapped.items():
        if key not in own:
            report.skipped[key] = "no such tensor in the model"
        elif own[key].shape != value.shape:
            report.skipped[key] = f"shape {tuple(value.shape)} in the checkpoint, {tuple(own[key].shape)} in the model"
        else:
            accepted[key] = value
    model.load_state_dict(accepted, strict=False)
    report.loaded = sorted(accepted)
    report.missing = sorted(set(own) - set(accepted))
    return report
