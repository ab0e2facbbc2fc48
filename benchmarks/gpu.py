"""GPU benchmark of the paper config: training steps/s with AMP, inference ms/frame, peak memory, EGL render rate.

    python benchmarks/gpu.py --out gpu.json                       # one CUDA GPU, about 5-8 minutes
    python benchmarks/gpu.py --device cpu --smoke --out tmp.json  # the small config on the CPU in < 60 s (a test)

- Training: `Trainer._step`'s sequence (forward under the trainer's autocast, criterion in float32, GradScaler for
  float16, gradient clipping, AdamW) on one synthetic batch, repeated, at each `--batch-sizes`, model input size
  from the config. The batch comes from PoseDataset's own resize / target code on synthetic 640 x 480 frames with
  exactly projected labels, so images are uint8 and targets are what the loader yields.
- Inference: batch 1, forward + postprocess timed by the one inference loop (yolopose.evaluate.inference.infer, as
  evaluation times it; the median of 50 batches after its warm-up), for the config's model as variant base and A
  (the paper reports 17 and 22 ms per frame), full precision and with AMP, eager and under torch.compile (when it
  compiles; the error is recorded otherwise).
- Peak GPU memory (torch.cuda.max_memory_allocated) of every measurement.
- Rendering: frames/s of `datagen generate` (generate_dataset with the built-in objects, 640 x 480, EGL);
  skipped with the reason when EGL (or pyrender) is unavailable.

Prints a table and writes every figure to `--out` as JSON. Without a CUDA device, `--device cuda` (the default)
exits with a one-line message.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

# Synthetic frames and labels shared with the loader benchmark (run as `python benchmarks/gpu.py`).
from loader_bench import K as FRAME_K
from loader_bench import make_image, make_labels, make_objects

from datagen.format.objects import KeypointRepresentation, ObjectSetMeta
from datagen.format.shards import FrameLabels
from yolopose import runtime
from yolopose.config import TrainConfig, load_train_config
from yolopose.data.dataset import DataConfig, PoseDataset, SourceConfig, collate
from yolopose.evaluate.inference import TIMING_WARMUP_BATCHES, infer
from yolopose.model.detector import YOLOPose, build_model
from yolopose.model.losses import build_criterion
from yolopose.train.engine import train_step
from yolopose.train.trainer import param_groups

YCBV_OBJECTS = 21
PAPER_MS_PER_FRAME = {"base": 17.0, "A": 22.0}


class SyntheticDataset(PoseDataset):
    """PoseDataset over in-memory synthetic frames: the loader's resize and target code without any files."""

    def __init__(
        self,
        config: DataConfig,
        objects: ObjectSetMeta,
        keypoints: KeypointRepresentation,
        input_size: tuple[int, int],
        frames: int,
        seed: int = 0,
    ) -> None:
        self.source = SourceConfig(path=Path("synthetic"))
        self.config = config
        self.keypoints = keypoints
        self.input_size = tuple(input_size)
        self.objects = objects
        self.frames = np.arange(frames)
        self._keypoints_3d = objects.keypoints(keypoints).astype(np.float64)
        rng = np.random.default_rng(seed)
        self._samples = [(make_image(rng), make_labels(rng, objects)) for _ in range(frames)]

    def read(self, frame: int) -> tuple[int, int, np.ndarray, FrameLabels, np.ndarray]:
        image, labels = self._samples[frame]
        return 0, frame, FRAME_K, labels, image


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_mb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def synthetic_batch(config: TrainConfig, objects: ObjectSetMeta, batch_size: int, device: torch.device) -> tuple:
    """(images uint8 (B, 3, H, W), K (B, 3, 3), targets) on `device`, as the training loader yields them."""
    dataset = SyntheticDataset(config.data, objects, config.model.keypoints, config.model.input_size, frames=4)
    images, K, targets = collate([dataset.load(i % len(dataset), None) for i in range(batch_size)])
    targets = [{key: value.to(device) for key, value in t.items()} for t in targets]
    return images.to(device), K.to(device), targets


def train_rate(
    config: TrainConfig, objects: ObjectSetMeta, batch_size: int, device: torch.device, steps: tuple[int, int]
) -> dict:
    """Steps/s of the trainer's step (yolopose.train.engine.train_step) on one synthetic batch (warm-up, timed)."""
    reset_peak(device)
    torch.manual_seed(config.run.seed)
    model = build_model(config.model, objects).to(device).train()
    criterion = build_criterion(config.loss, objects, config.model.keypoints).to(device)
    optim = config.optim
    optimizer = torch.optim.AdamW(
        param_groups(model, optim.lr, optim.backbone_lr),
        lr=optim.lr,
        betas=optim.betas,
        weight_decay=optim.weight_decay,
    )
    amp_dtype = runtime.amp_dtype(device, config.run.amp, config.run.amp_dtype)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    images, K, targets = synthetic_batch(config, objects, batch_size, device)

    def step() -> None:
        train_step(
            model, criterion, optimizer, scaler, (images, K, targets), device,
            amp_dtype=amp_dtype, grad_clip=optim.grad_clip,
        )  # fmt: skip

    warmup, timed = steps
    for _ in range(warmup):
        step()
    synchronize(device)
    start = time.perf_counter()
    for _ in range(timed):
        step()
    synchronize(device)
    seconds = time.perf_counter() - start
    result = {
        "batch_size": batch_size,
        "steps": timed,
        "steps_per_s": timed / seconds,
        "images_per_s": timed * batch_size / seconds,
        "peak_memory_mb": peak_mb(device),
    }
    return result


def inference_times(
    model: YOLOPose, batch: tuple, device: torch.device, amp_dtype: torch.dtype | None, timed: int
) -> tuple[float, float]:
    """Seconds of the first call (torch.compile compiles there) and the median ms per frame of `timed` more batches,
    forward + postprocess at batch 1 as the one inference loop times them (`infer`, its warm-up batches excluded)."""
    batches = infer(model, itertools.repeat(batch, TIMING_WARMUP_BATCHES + timed), device, amp_dtype=amp_dtype)
    start = time.perf_counter()
    next(batches)
    first_call_s = time.perf_counter() - start
    times = [det.time_s for inferred in batches for det in inferred.detections]
    return first_call_s, statistics.median(t for t in times if t >= 0) * 1000.0


def inference_rows(
    config: TrainConfig, objects: ObjectSetMeta, device: torch.device, timed: int, compile_models: bool
) -> list[dict]:
    amp_dtype = runtime.amp_dtype(device, config.run.amp, config.run.amp_dtype)
    # On the host, as the evaluation loader yields it: infer copies images and cameras before its clock starts.
    batch = synthetic_batch(config, objects, 1, torch.device("cpu"))
    rows = []
    for variant in ("base", "A"):
        torch.manual_seed(config.run.seed)
        eager = build_model(config.model.model_copy(update={"variant": variant}), objects).to(device).eval()
        precisions = {"fp32": None} | ({str(amp_dtype).removeprefix("torch."): amp_dtype} if amp_dtype else {})
        for precision, dtype in precisions.items():
            for compiled in (False, True):
                row = {"variant": variant, "precision": precision, "compiled": compiled, "batch_size": 1}
                row["paper_ms_per_frame"] = PAPER_MS_PER_FRAME[variant]
                if compiled and not compile_models:
                    rows.append(row | {"skipped": "torch.compile not requested (--no-compile or --smoke)"})
                    continue
                reset_peak(device)
                try:
                    model = torch.compile(eager) if compiled else eager
                    row["first_call_s"], row["ms_per_frame"] = inference_times(model, batch, device, dtype, timed)
                    row["peak_memory_mb"] = peak_mb(device)
                except Exception as err:  # a failed compile is a result, not a crash
                    row["error"] = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
                rows.append(row)
        del eager
        torch.compiler.reset()
    return rows


def render_rate(frames: int, backend: str = "egl") -> dict:
    """Frames/s of `datagen generate` at 640 x 480 (built-in objects), after a 2-frame warm-up run."""
    result: dict = {"width": 640, "height": 480, "backend": backend, "frames": frames}
    try:
        from datagen.format.camera import Camera
        from datagen.generate import GeneratorConfig, generate_dataset

        camera = Camera().scaled(640, 480)
        with tempfile.TemporaryDirectory() as tmp:
            for name, count in (("warmup", 2), ("timed", frames)):
                config = GeneratorConfig(
                    num_sequences=1, frames_per_sequence=count, sequences_per_shard=1, camera=camera, backend=backend
                )
                start = time.perf_counter()
                generate_dataset(config, Path(tmp) / name, progress=False)
                seconds = time.perf_counter() - start
        result |= {"seconds": seconds, "frames_per_s": frames / seconds}
    except Exception as err:  # no EGL / pyrender: reported, the rest stands
        result["skipped"] = f"rendering failed ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
    return result


def print_table(report: dict) -> None:
    print(
        f"\n{report['device_name']}, torch {report['torch']}, config {report['config']}, input {report['input_size']}"
    )
    print(f"training (AMP {report['amp_dtype']}):")
    print(f"  {'batch':>5} {'steps/s':>8} {'images/s':>9} {'peak MB':>9}")
    for row in report["train"]:
        print(f"  {row['batch_size']:>5} {row['steps_per_s']:>8.2f} {row['images_per_s']:>9.1f} {_mb(row):>9}")
    print("inference, batch 1, forward + postprocess:")
    print(f"  {'variant':<7} {'precision':<9} {'compiled':<8} {'ms/frame':>9} {'paper':>6} {'peak MB':>9}")
    for row in report["inference"]:
        ms = f"{row['ms_per_frame']:.1f}" if "ms_per_frame" in row else row.get("error", row.get("skipped", ""))[:60]
        head = f"  {row['variant']:<7} {row['precision']:<9} {str(row['compiled']):<8}"
        print(f"{head} {ms:>9} {row['paper_ms_per_frame']:>6.0f} {_mb(row):>9}")
    render = report["render"]
    if "skipped" in render:
        print(f"rendering: skipped: {render['skipped']}")
    else:
        rate, frames, backend = render["frames_per_s"], render["frames"], render["backend"]
        print(f"rendering: {rate:.1f} frames/s ({frames} frames, 640x480, {backend})")
    print(f"total {report['seconds']:.0f} s")


def _mb(row: dict) -> str:
    return "-" if row.get("peak_memory_mb") is None else f"{row['peak_memory_mb']:.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    parser.add_argument("--smoke", action="store_true", help="the small config, few steps, no compile or render")
    parser.add_argument("--config", default=None, help="config path or built-in name (default: paper, smoke: small)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=None, help="default 8 16 (smoke: 2)")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile measurements")
    parser.add_argument("--render-frames", type=int, default=20)
    parser.add_argument("--render-backend", default="egl", choices=["egl", "osmesa"])
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit(
            "benchmarks/gpu.py: no CUDA device (torch.cuda.is_available() is False); run it on a GPU machine, "
            "or check the CPU part with --device cpu --smoke"
        )
    begin = time.perf_counter()
    device = torch.device(args.device)
    name = args.config or ("small" if args.smoke else "paper")
    config = load_train_config(name)
    if device.type == "cuda":  # as the trainer sets them: cuDNN autotuning for the fixed input size, TF32 matmuls
        torch.backends.cudnn.benchmark = True
        torch.set_float32_matmul_precision("high")
    objects = make_objects(YCBV_OBJECTS)
    # Training steps (warm-up, timed) and timed inference batches (after the inference loop's own warm-up).
    train_steps, infer_batches = ((1, 1), 2) if args.smoke else ((5, 20), 50)
    amp_dtype = runtime.amp_dtype(device, config.run.amp, config.run.amp_dtype)
    report = {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "config": name,
        "smoke": args.smoke,
        "input_size": list(config.model.input_size),
        "amp_dtype": None if amp_dtype is None else str(amp_dtype).removeprefix("torch."),
        "train": [
            train_rate(config, objects, batch, device, train_steps)
            for batch in args.batch_sizes or ([2] if args.smoke else [8, 16])
        ],
        "inference": inference_rows(config, objects, device, infer_batches, not (args.smoke or args.no_compile)),
        "render": {"skipped": "smoke mode"} if args.smoke else render_rate(args.render_frames, args.render_backend),
    }
    report["seconds"] = time.perf_counter() - begin
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
