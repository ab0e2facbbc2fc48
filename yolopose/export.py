"""ONNX export of the network's tensor forward, checked against PyTorch with onnxruntime, with what a consumer needs.

The graph takes `images (B, 3, H, W)` float32 in [0, 1] and `K (B, 3, 3)`, the camera of that resized input, and
returns the last decoder layer's `logits, boxes, keypoints, R, t, centroid, depth` (docs/training.md, "Export", has
the table of shapes, units and normalisation). Batch size is dynamic; H, W are fixed to the training input size (the
sine position encoding and the backbone strides would allow others, but the model was trained at one size).

The file explains itself: its metadata (`metadata_props`, METADATA_KEYS) holds the class index -> BOP obj_id
mapping, the object names, the input size, the keypoint representation and its 3D keypoints. `postprocess_outputs`
turns onnxruntime's arrays into detections in the original image's pixels, through the same postprocessing as
PyTorch inference (yolopose.model.detector.postprocess): one implementation for both.
"""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from datagen.format.atomic import write_bytes_atomic
from datagen.format.camera import Camera
from datagen.format.objects import ObjectSetMeta
from yolopose.checkpoint import load_trained_model
from yolopose.detections import ImageDetections
from yolopose.model.detector import postprocess

OUTPUT_NAMES = ("logits", "boxes", "keypoints", "R", "t", "centroid", "depth")
_OUTPUT_KEYS = ("pred_logits", "pred_boxes", "pred_keypoints", "pred_R", "pred_t", "pred_centroid", "pred_depth")
PARITY_TOLERANCE = 1e-4
# metadata_props of the exported file; every value is a JSON text.
METADATA_KEYS = ("obj_ids", "names", "symmetric_obj_ids", "input_size", "keypoints", "keypoints_3d_m")


class ExportedForward(nn.Module):
    """The model as a function of tensors to a tuple of tensors (aux outputs dropped: inference needs none)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: Tensor, K: Tensor) -> tuple[Tensor, ...]:
        outputs = self.model(images, K)
        return tuple(outputs[key] for key in _OUTPUT_KEYS)


def onnx_metadata(meta: ObjectSetMeta, input_hw: tuple[int, int], keypoints: str) -> dict[str, str]:
    """The metadata_props of an exported model of object set `meta` (JSON values, keys METADATA_KEYS)."""
    values: dict[str, Any] = {
        "obj_ids": [int(i) for i in meta.obj_ids],  # index c of logits (c < O) is the object obj_ids[c]
        "names": list(meta.names),
        "symmetric_obj_ids": [int(i) for i, s in zip(meta.obj_ids, meta.symmetric, strict=True) if s],
        "input_size": [int(input_hw[0]), int(input_hw[1])],  # H, W
        "keypoints": keypoints,
        "keypoints_3d_m": np.round(meta.keypoints(keypoints).astype(np.float64), 6).tolist(),  # (O, K, 3) metres
    }
    return {key: json.dumps(value) for key, value in values.items()}


def read_onnx_metadata(source: str | Path | Any) -> dict[str, Any]:
    """The METADATA_KEYS of an exported file, parsed: from its path or a loaded onnxruntime model (get_modelmeta)."""
    if isinstance(source, str | Path):
        import onnx  # optional dependency (the `export` extra)

        props = {p.key: p.value for p in onnx.load(str(source), load_external_data=False).metadata_props}
    else:
        props = source.get_modelmeta().custom_metadata_map
    missing = [key for key in METADATA_KEYS if key not in props]
    if missing:
        raise ValueError(f"{source}: no yolopose metadata {', '.join(missing)} (export it with `yolopose export`)")
    return {key: json.loads(props[key]) for key in METADATA_KEYS}


def postprocess_outputs(
    outputs: Sequence[np.ndarray] | Mapping[str, np.ndarray],
    obj_ids: Sequence[int] | np.ndarray,
    K: np.ndarray,
    image_sizes: np.ndarray,
    score_threshold: float = 0.5,
) -> list[ImageDetections]:
    """onnxruntime's outputs -> ImageDetections per image, sorted by score, in the pixels of the original images.

    `outputs`: the arrays of OUTPUT_NAMES, in that order (`runtime.run(None, ...)`) or by name. `obj_ids`: the
    file's metadata `obj_ids`. `K` (B, 3, 3) and `image_sizes` (B, 2) as (h, w) are the original images' cameras and
    sizes (not the resized input's): boxes and keypoints are scaled to them and t is recomputed from centroid and
    depth with K. The same function as PyTorch inference (yolopose.model.detector.postprocess).
    """
    named = outputs if isinstance(outputs, Mapping) else dict(zip(OUTPUT_NAMES, outputs, strict=True))
    pairs = zip(OUTPUT_NAMES, _OUTPUT_KEYS, strict=True)
    tensors = {key: torch.from_numpy(np.asarray(named[name])) for name, key in pairs}
    K = torch.as_tensor(np.asarray(K, np.float32))  # noqa: N806
    if K.ndim == 2:  # one camera for the whole batch
        K = K.expand(len(tensors["pred_logits"]), 3, 3)  # noqa: N806
    sizes = torch.as_tensor(np.asarray(image_sizes, np.int64).reshape(-1, 2))
    if len(sizes) == 1:
        sizes = sizes.expand(len(K), 2)
    return postprocess(tensors, K, sizes, np.asarray(obj_ids), score_threshold)


def export_onnx(
    model: nn.Module,
    path: str | Path,
    input_hw: tuple[int, int],
    opset: int = 17,
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write the ONNX graph of `model` (eval mode, CPU, float32) with `metadata` as metadata_props, atomically."""
    import onnx  # optional dependency (the `export` extra)

    path = Path(path)
    wrapper = ExportedForward(model.eval().cpu().float())
    images, K = example_inputs(input_hw, batch=2)
    dynamic = {name: {0: "batch"} for name in ("images", "K", *OUTPUT_NAMES)}
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter warns that it is legacy; the dynamo one needs onnxscript, not a dependency here.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (images, K),
            buffer,
            input_names=["images", "K"],
            output_names=list(OUTPUT_NAMES),
            dynamic_axes=dynamic,
            opset_version=opset,
            dynamo=False,
        )
    graph = onnx.load_from_string(buffer.getvalue())
    for key, value in (metadata or {}).items():
        graph.metadata_props.add(key=key, value=value)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, graph.SerializeToString())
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

    runtime = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    images, K = example_inputs(input_hw, batch=batch, seed=1)
    with torch.no_grad():
        expected = ExportedForward(model.eval().cpu().float())(images, K)
    got = runtime.run(list(OUTPUT_NAMES), {"images": images.numpy(), "K": K.numpy()})
    return {name: float(np.max(np.abs(g - e.numpy()))) for name, g, e in zip(OUTPUT_NAMES, got, expected, strict=True)}


def export_checkpoint(checkpoint: str | Path, output: str | Path, opset: int = 17, check: bool = True) -> str:
    """Export a training checkpoint; with `check`, fail (and remove the file) unless parity is within tolerance."""
    model, config, meta = load_trained_model(checkpoint, "cpu")
    input_hw = tuple(config.model.input_size)
    metadata = onnx_metadata(meta, input_hw, config.model.keypoints)
    path = export_onnx(model, output, input_hw, opset, metadata)
    size = f"input {input_hw[0]}x{input_hw[1]}, {meta.num_objects} objects, {config.model.keypoints} keypoints"
    if not check:
        return f"wrote {path} ({size}, parity not checked)"
    diffs = check_parity(model, path, input_hw)
    worst = max(diffs, key=diffs.get)
    if diffs[worst] > PARITY_TOLERANCE:
        path.unlink()
        raise RuntimeError(f"ONNX output {worst} differs from PyTorch by {diffs[worst]:.2e} > {PARITY_TOLERANCE:g}")
    return f"wrote {path} ({size}); onnxruntime vs PyTorch max abs diff {diffs[worst]:.1e}"
