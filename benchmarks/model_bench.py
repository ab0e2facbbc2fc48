"""Model benchmark: per-frame inference time of YOLOPose (base, A) and the same DETR without pose heads, and the
matcher + loss share of a training step.

    python benchmarks/model_bench.py --backbone resnet50 --repeats 5 --batch-sizes 1 8

Inference: medians over `--repeats` timed forward passes (after one warm-up) at 640x480 under inference_mode.
Training step at `--train-batch`: forward, criterion (matcher inside), backward, gradient clipping (0.1, the paper's)
and an AdamW step; the criterion's and the matcher's medians are printed as a share of the step's median.
Objects are 21 box stand-ins with YCB-V's ids (PoseCNN symmetric set), `--objects-per-image` random targets each.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch
import trimesh
from torch.utils.flop_counter import FlopCounterMode

from datagen.format.camera import Camera
from datagen.format.objects import POSECNN_SYMMETRIC_IDS, ObjectSetMeta
from datagen.objects import ObjectSet, make_object_model
from yolopose.model.detector import ModelConfig, YOLOPose, build_model
from yolopose.model.geometry import rot6d_to_matrix
from yolopose.model.losses import LossConfig, PoseCriterion


def box_meta(num_objects: int = 21) -> ObjectSetMeta:
    objects = []
    for obj_id in range(1, num_objects + 1):
        extents = (0.03 + 0.005 * (obj_id % 7), 0.05 + 0.004 * (obj_id % 5), 0.08 + 0.01 * (obj_id % 3))
        mesh = trimesh.creation.box(extents=extents)
        objects.append(make_object_model(obj_id, f"box{obj_id}", mesh, symmetric=obj_id in POSECNN_SYMMETRIC_IDS))
    return ObjectSet(tuple(objects)).meta()


def timed(fn: Callable[[], object], device: torch.device) -> tuple[object, float]:
    """(fn's result, seconds), synchronising the GPU around it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    result = fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return result, time.perf_counter() - start


def camera(batch: int, device: torch.device) -> torch.Tensor:
    K = torch.as_tensor(Camera().K, dtype=torch.float32, device=device)  # YCB-V's
    return K.expand(batch, 3, 3)


def random_targets(batch: int, per_image: int, num_classes: int, device: torch.device) -> list[dict]:
    def one() -> dict:
        return dict(
            labels=torch.randint(0, num_classes, (per_image,), device=device),
            boxes=torch.rand(per_image, 4, device=device) * 0.3 + 0.2,
            keypoints=torch.rand(per_image, 32, 2, device=device),
            R=rot6d_to_matrix(torch.randn(per_image, 6, device=device)),
            t=torch.rand(per_image, 3, device=device) + torch.tensor([-0.5, -0.5, 0.5], device=device),
        )

    return [one() for _ in range(batch)]


def inference_times(models: dict[str, YOLOPose], batch_sizes: list[int], args: argparse.Namespace) -> None:
    """Models interleaved within every repeat, so load changes on a shared machine hit all of them alike."""
    device = torch.device(args.device)
    per_frame: dict[str, list[float]] = {name: [] for name in models}
    for batch in batch_sizes:
        images = torch.rand(batch, 3, args.height, args.width, device=device)
        K = camera(batch, device)
        runs: dict[str, list[float]] = {name: [] for name in models}
        with torch.inference_mode():
            for model in models.values():
                timed(partial(model, images, K), device)  # warm-up: allocator, cuDNN / oneDNN algorithms
            for _ in range(args.repeats):
                for name, model in models.items():
                    runs[name].append(timed(partial(model, images, K), device)[1])
        for name in models:
            per_frame[name].append(statistics.median(runs[name]) / batch * 1e3)
    print(f"\ninference, ms per frame (median of {args.repeats}), {args.width}x{args.height}, {device}:")
    print(f"{'model':<28}" + "".join(f"{'batch ' + str(b):>12}" for b in batch_sizes))
    for name, row in per_frame.items():
        print(f"{name:<28}" + "".join(f"{ms:>12.1f}" for ms in row))
    reference = per_frame["DETR (no pose heads)"]
    for name in [n for n in per_frame if n.startswith("YOLOPose")]:
        overhead = [100.0 * (ms / ref - 1.0) for ms, ref in zip(per_frame[name], reference, strict=True)]
        print(f"{'overhead ' + name:<28}" + "".join(f"{o:>11.1f}%" for o in overhead))


def flops_per_frame(models: dict[str, YOLOPose], args: argparse.Namespace) -> None:
    """Forward FLOPs at batch 1 (torch's FlopCounterMode: matmuls and convolutions): a load-independent overhead."""
    device = torch.device(args.device)
    images, K = torch.rand(1, 3, args.height, args.width, device=device), camera(1, device)
    counts = {}
    for name, model in models.items():
        with FlopCounterMode(display=False) as counter:  # autograd on: its module tracker needs grad_fns
            model(images, K)
        counts[name] = counter.get_total_flops()
    print(f"\nforward GFLOPs per frame ({args.width}x{args.height}):")
    for name, flops in counts.items():
        overhead = 100.0 * (flops / counts["DETR (no pose heads)"] - 1.0)
        print(f"  {name:<28}{flops / 1e9:>8.2f}  ({overhead:+.2f}% vs DETR)")


def train_step(model: YOLOPose, criterion: PoseCriterion, optimizer: torch.optim.Optimizer, batch: tuple) -> dict:
    """Seconds of one training step's parts; the matcher is also timed alone on every decoder layer's outputs."""
    images, K, targets = batch
    device = images.device
    outputs, forward_s = timed(lambda: model(images, K), device)
    layers = [outputs, *outputs["aux_outputs"]]
    _, matcher_s = timed(lambda: [criterion.matcher(o, targets) for o in layers], device)
    losses, loss_s = timed(lambda: criterion(outputs, targets), device)

    def backward_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        optimizer.step()

    _, backward_s = timed(backward_step, device)
    return {"step": forward_s + loss_s + backward_s, "loss": loss_s, "matcher": matcher_s, "layers": len(layers)}


def training_step_share(model: YOLOPose, meta: ObjectSetMeta, args: argparse.Namespace) -> None:
    device = torch.device(args.device)
    model.train()
    criterion = PoseCriterion(LossConfig(), meta).to(device)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4, weight_decay=1e-4)
    images = torch.rand(args.train_batch, 3, args.height, args.width, device=device)
    batch = (
        images,
        camera(args.train_batch, device),
        random_targets(args.train_batch, args.objects_per_image, meta.num_objects, device),
    )
    train_step(model, criterion, optimizer, batch)  # warm-up
    runs = [train_step(model, criterion, optimizer, batch) for _ in range(args.train_repeats)]
    step, loss_s, match_s = (statistics.median(r[key] for r in runs) for key in ("step", "loss", "matcher"))
    print(f"\ntraining step, batch {args.train_batch}, {args.objects_per_image} objects per image, {device}:")
    print(f"  step (forward + loss + backward + AdamW) {step * 1e3:.0f} ms (median of {args.train_repeats})")
    layers = runs[0]["layers"]
    print(f"  matcher, {layers} layers   {match_s * 1e3:8.1f} ms = {100 * match_s / step:.2f}% of a step")
    print(f"  loss incl. matcher {loss_s * 1e3:8.1f} ms = {100 * loss_s / step:.2f}% of a step")


def parameter_counts(models: dict[str, YOLOPose]) -> None:
    print("\nparameters (all / trainable):")
    for name, model in models.items():
        total = sum(p.numel() for p in model.parameters())
        trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
        print(f"  {name:<28}{total / 1e6:>8.2f}M {trainable / 1e6:>8.2f}M")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="resnet50", choices=["resnet18", "resnet34", "resnet50", "resnet101"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--train-batch", type=int, default=8)
    parser.add_argument("--train-repeats", type=int, default=3)
    parser.add_argument("--objects-per-image", type=int, default=5)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    torch.manual_seed(0)
    meta = box_meta()
    models = {
        "YOLOPose (base)": build_model(ModelConfig(backbone=args.backbone, variant="base"), meta),
        "YOLOPose-A": build_model(ModelConfig(backbone=args.backbone, variant="A"), meta),
        "DETR (no pose heads)": build_model(ModelConfig(backbone=args.backbone, with_pose_heads=False), meta),
    }
    print(f"backbone {args.backbone}, {torch.get_num_threads()} CPU threads, torch {torch.__version__}")
    parameter_counts(models)
    models = {name: model.to(args.device).eval() for name, model in models.items()}
    flops_per_frame(models, args)
    inference_times(models, args.batch_sizes, args)
    training_step_share(models["YOLOPose-A"], meta, args)


if __name__ == "__main__":
    main()
