"""Each weighted loss term's gradient on the shared layers and on each head, and what clipping and AdamW leave of it.

With a global gradient clip, one term with a large gradient scales every other term down by the same factor, and
AdamW's step of a parameter whose gradient is near its eps (1e-8) is a fraction of its nominal size (the step is
lr * m / (sqrt(v) + eps)). For one fixed training batch this prints, at initialisation and after --steps optimizer
steps on the same images: the norm of each weighted term's gradient (summed over the decoder layers) on the shared
parameters (backbone, input projection, transformer, queries) and on each head, the clip factor of the total, and
each head's per-parameter gradient RMS after clipping as a multiple of AdamW's eps. The data are the overfit
benchmark's rendered images of real YCB-V objects (benchmarks.overfit). `--config paper` is yolopose/configs/
paper.yaml with what a CPU forces changed (benchmarks.overfit.PAPER_ON_CPU: the packaged EfficientNet-Lite0 as its
pretrained backbone, a 120 x 160 input); `--config cpu` the CPU recipe. docs/model.md ("Loss units") has the figures.

    python -m benchmarks.loss_balance --config paper
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from torch import nn

from benchmarks.overfit import CONFIGS, MODELS, ROOT, make_data, setting_overrides
from datagen.format.atomic import write_text_atomic
from yolopose.checkpoint import unwrap_model
from yolopose.config import load_train_config
from yolopose.model.losses import PoseCriterion
from yolopose.runtime import init_distributed
from yolopose.train.trainer import Trainer

HEADS = ("class_embed", "bbox_embed", "keypoint_embed", "translation_embed", "rotest", "dense_class_embed")
SHARED = "shared"
ADAMW_EPS = torch.optim.AdamW([torch.zeros(1)]).defaults["eps"]


def group_of(name: str) -> str:
    """A parameter's group: the head it belongs to, or 'shared' (everything all terms reach)."""
    first = name.split(".", 1)[0]
    return first if first in HEADS else SHARED


def term_of(name: str) -> str:
    """The term of a criterion output: 'loss_kp_3' (decoder layer 3) and 'loss_kp' are both 'loss_kp'."""
    stem, _, layer = name.rpartition("_")
    return stem if layer.isdigit() else name


def gradient_balance(model: nn.Module, criterion: PoseCriterion, batch: tuple, clip: float) -> dict:
    """The figures of one batch: per weighted term and group the gradient norm, the clip factor, the post-clip RMS."""
    model.train()
    images, K, targets = batch
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = [group_of(n) for n, _ in named]
    sizes: dict[str, int] = {}
    for group, (_, param) in zip(groups, named, strict=True):
        sizes[group] = sizes.get(group, 0) + param.numel()
    torch.manual_seed(0)  # the same dropout masks at both points
    losses = criterion(model(images, K), targets)
    weighted: dict[str, torch.Tensor] = {}
    for name, value in losses.items():
        if name != "loss":
            term = term_of(name)
            weighted[term] = weighted.get(term, 0.0) + criterion.terms[term].weight * value
    params = [p for _, p in named]
    total = [torch.zeros_like(p) for p in params]
    norms: dict[str, dict[str, float]] = {}
    for term, value in weighted.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        squares: dict[str, float] = dict.fromkeys(sizes, 0.0)
        for group, grad, acc in zip(groups, grads, total, strict=True):
            if grad is not None:
                squares[group] += float(grad.double().square().sum())
                acc += grad
        norms[term] = {group: math.sqrt(s) for group, s in squares.items()}
    squares = dict.fromkeys(sizes, 0.0)
    for group, grad in zip(groups, total, strict=True):
        squares[group] += float(grad.double().square().sum())
    norms["total"] = {group: math.sqrt(s) for group, s in squares.items()}
    total_norm = math.sqrt(sum(squares.values()))
    # clip_grad_norm_'s factor
    factor = min(1.0, clip / (total_norm + 1e-6)) if clip > 0 else 1.0
    rms = {group: factor * norms["total"][group] / math.sqrt(sizes[group]) for group in sizes}
    return {
        "loss": float(losses["loss"].detach()),
        "terms": {term: float(value.detach()) for term, value in weighted.items()},
        "grad_norm": norms,
        "total_norm": total_norm,
        "clip_factor": factor,
        "post_clip_rms_over_eps": {group: value / ADAMW_EPS for group, value in rms.items()},
        "parameters": sizes,
    }


def print_balance(title: str, figures: dict) -> None:
    groups = [SHARED, *[h for h in HEADS if h in figures["parameters"]]]
    print(f"\n{title}: loss {figures['loss']:.4g}, total gradient norm {figures['total_norm']:.4g}, "
          f"clip factor {figures['clip_factor']:.3g}")  # fmt: skip
    print(f"  {'gradient norm':<14}" + "".join(f"{g.removesuffix('_embed'):>12}" for g in groups))
    for term, row in figures["grad_norm"].items():
        weighted = f" ({figures['terms'][term]:.3g})" if term in figures["terms"] else ""
        print(f"  {term + weighted:<14}" + "".join(f"{row[g]:12.3g}" for g in groups))
    print(f"  {'RMS / eps':<14}" + "".join(f"{figures['post_clip_rms_over_eps'][g]:12.3g}" for g in groups))
    print(f"  {'parameters':<14}" + "".join(f"{figures['parameters'][g]:12,d}" for g in groups))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="paper")
    parser.add_argument("--out", type=Path, default=None, help="default runs/loss_balance_CONFIG")
    parser.add_argument("--models", type=Path, default=MODELS)
    parser.add_argument("--data", type=Path, default=None, help="shards to use (default: rendered into --out)")
    parser.add_argument("--steps", type=int, default=200, help="0: the figures at initialisation only")
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides, e.g. loss.pose_units=m")
    args = parser.parse_args()
    if args.data is None and not args.models.is_dir():
        print(f"skipped: no YCB-V models at {args.models} (the shared directory is absent)")
        return
    out = args.out or ROOT / "runs" / f"loss_balance_{args.config}"
    data = args.data or make_data(out, args.models, [2, 3, 5], 4, 8)
    run_dir = out / "run"
    if (run_dir / "last.pt").exists():
        raise SystemExit(f"{run_dir} holds a run already: remove it or choose another --out")
    config = load_train_config(
        CONFIGS[args.config],
        [*setting_overrides(args.config), f"data.sources=[{{path: {data}}}]", "val=null", f"run.dir={run_dir}",
         "run.progress=false", "run.log_every=50", f"schedule.max_steps={max(args.steps, 1)}", "schedule.epochs=100000",
         "schedule.lr_drop_epochs=[]", *args.overrides],
    )  # fmt: skip
    trainer = Trainer(config, init_distributed("cpu"))
    batch = next(iter(trainer.loader))
    model, clip = unwrap_model(trainer.model), config.optim.grad_clip
    print(f"{args.config}: {sum(len(t['labels']) for t in batch[2])} objects in a batch of {len(batch[0])}, "
          f"clip {clip}, pose units {config.loss.pose_units}, AdamW eps {ADAMW_EPS:g}")  # fmt: skip
    report = {"config": args.config, "overrides": args.overrides, "init": gradient_balance(model, trainer.criterion,
              batch, clip)}  # fmt: skip
    print_balance("at initialisation", report["init"])
    if args.steps == 0:
        write_text_atomic(out / "balance.json", json.dumps(report, indent=1) + "\n")
        return
    start = time.perf_counter()
    result = trainer.fit()
    seconds = time.perf_counter() - start
    report["after"] = gradient_balance(model, trainer.criterion, batch, clip)
    report["steps"], report["train_seconds"] = result.progress.step, seconds
    report["images_per_s"] = result.progress.step * config.loader.batch_size / seconds
    print_balance(f"after {result.progress.step} steps ({seconds / 60:.1f} min, {report['images_per_s']:.1f} img/s)",
                  report["after"])  # fmt: skip
    worst = min(min(report[p]["post_clip_rms_over_eps"].values()) for p in ("init", "after"))
    print(f"\nsmallest post-clip RMS of any group at either point: {worst:.3g} x AdamW's eps")
    write_text_atomic(out / "balance.json", json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
