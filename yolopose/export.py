"""ONNX export of the network's tensor forward, checked against PyTorch with onnxruntime.

The graph takes `images (B, 3, H, W)` float32 in [0, 1] and `K (B, 3, 3)` and returns the last decoder layer's
`logits, boxes, keypoints, R, t` (plus `centroid, depth`, which postprocessing needs to redo t at another image size).
Batch size is dynamic; H, W are fixed to the training input size (the sine position encoding and the backbone
strides would allow others, but the model was trained at one size). Postprocessing (score threshold, obj ids) stays
in Python / the consumer: it is cheap and has data-dependent shapes.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from datagen.format.atomic import open_atomic
from datagen.format.camera import Camera
from yolopose.checkpoint import load_trained_model

OUTPUT_NAMES = ("logits", "boxes", "keypoints", "R", "t", "centroid", "depth")
_OUTPUT_KEYS = ("pred_logits", "pred_boxes", "pred_keypoints", "pred_R", "pred_t", "pred_centroid", "pred_depth")
PARITY_TOLERANCE = 1e-4


class ExportedForward(nn.Module):
    """The model as a function of tensors to a tuple of tensors (aux outputs dropped: inference needs none)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: Tensor, K: Tensor) -> tuple[Tensor, ...]:
        outputs = self.model(images, K)
        return tuple(outputs[key] for key in _OUTPUT_KEYS)


def export_onnx(model: nn.Module, path: str | Path, input_hw: tuple[int, int], opset: int = 17) -> Path:
    """Write the ONNX graph of `model` (eval mode, CPU, float32) to path, atomically."""
    path = Path(path)
    wrapper = ExportedForward(model.eval().cpu().float())
    images, K = example_inputs(input_hw, batch=2)
    dynamic = {name: {0: "batch"} for name in ("images", "K", *OUTPUT_NAMES)}
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), open_atomic(path) as handle:
        # The TorchScript exporter warns that it is legacy; the dynamo one needs onnxscript, not a dependency here.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (images, K),
            handle,
            input_names=["images", "K"],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=dynamic,
            opset_version=opset,
            dynamo=False,
        )
    return path


def example_inputs(input_hw: tuple[int, int], batch: int = 1, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Random images and a plausible camera (YCB-V's, scaled to the input size) for tracing and checks."""
    generator = torch.Generator().manual_seed(seed)
    h, w = input_hw
    images = torch.rand(batch, 3, h, w, generator=generator)
    camera = torch.as_tensor(Camera().scaled(w, h).K, dtype=torch.float32)
    K = camera.expand(batch, 3, 3).contiguous()
    return images, K


def check_parity(model: nn.Module, path: str | Path, input_hw: tuple[int, int], batch: int = 3) -> dict[str, float]:
    """Max abs difference per output between onnxruntime and PyTorch on random inputs of another batch size."""
    import onnxruntime  # optional dependency (the `export` extra)

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    images, K = example_inputs(input_hw, batch=batch, seed=1)
    with torch.no_grad():
        expected = ExportedForward(model.eval().cpu().float())(images, K)
    got = session.run(list(OUTPUT_NAMES), {"images": images.numpy(), "K": K.numpy()})
    return {name: float(np.max(np.abs(g - e.numpy()))) for name, g, e in zip(OUTPUT_NAMES, got, expected, strict=True)}


def export_checkpoint(checkpoint: str | Path, output: str | Path, opset: int = 17, check: bool = True) -> str:
    """Export a training checkpoint; with `check`, fail (and remove the file) unless parity is within tolerance."""
    model, config, _ = load_trained_model(checkpoint, "cpu")
    input_hw = tuple(config.data.input_size)
    path = export_onnx(model, output, input_hw, opset)
    if not check:
        return f"wrote {path} (input {input_hw[0]}x{input_hw[1]}, parity not checked)"
    diffs = check_parity(model, path, input_hw)
    worst = max(diffs, key=diffs.get)
    if diffs[worst] > PARITY_TOLERANCE:
        path.unlink()
        raise RuntimeError(f"ONNX output {worst} differs from PyTorch by {diffs[worst]:.2e} > {PARITY_TOLERANCE:g}")
    return f"wrote {path} (input {input_hw[0]}x{input_hw[1]}); onnxruntime vs PyTorch max abs diff {diffs[worst]:.1e}"
