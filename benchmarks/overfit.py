"""Overfit a few dozen rendered images of real YCB-V objects on the CPU until their rotations are memorised.

Shows that matcher, losses, RotEst and translation recovery work together: a model that cannot memorise the poses of
its training images has a broken part. `--config cpu` (the default): the CPU recipe's model (`yolopose/configs/
cpu.yaml`: the packaged ImageNet EfficientNet-Lite0) at 120 x 160, no augmentation, no dropout. `--config paper`:
`yolopose/configs/paper.yaml` with only what a CPU forces changed (PAPER_ON_CPU: the packaged EfficientNet-Lite0 as
its pretrained backbone, 120 x 160, batches of 8), everything else the paper's (d 256, 6 + 6 layers, dropout, RotEst
6 x 1024 with dropout 0.5, lr 1e-4, clip 0.1, the loss weights and units); the learning rate never drops (the
paper's drop is at 3/4 of a fixed schedule, which an overfit run has not). Training continues in chunks of
--eval-every epochs (each chunk resumes last.pt). After each chunk it prints, on the training images, the class-mean
AUC ADD-S,
AUC ADD(-S) and ADD(-S)@0.1d, and the median keypoint error and rotation error of RotEst and of EPnP on the predicted
keypoints (yolopose.evaluate.diagnose). It stops when the goal holds (AUC ADD(-S) >= --goal-auc and both median rotation
errors <= --goal-deg) or after --max-minutes.

    python -m benchmarks.overfit --out runs/overfit
    python -m benchmarks.overfit --config paper
"""

import argparse
import json
import time
from pathlib import Path

from datagen.format.atomic import write_text_atomic
from datagen.format.camera import Camera
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.scenes.config import SceneConfig
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.diagnose import evaluate_and_diagnose
from yolopose.train.logger import plot_learning_curve, read_metrics
from yolopose.train.trainer import LAST, train

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"cpu": builtin_config("cpu"), "paper": builtin_config("paper")}
MODELS = ROOT.parent / "shared" / "ycbv" / "models_bop_textured"
WIDTH, HEIGHT = 160, 120
# The paper setting with what a CPU forces changed: the packaged ImageNet EfficientNet-Lite0 as the pretrained start
# (DETR's COCO ResNet50 needs a download, and a ResNet50 at the paper's scale does not train on a CPU), the input of
# the rendered images, batches of 8 images (the paper's 32 are 4 per GPU on 8 GPUs; a step of 32 takes ~5 s on two
# cores, most of it RotEst on six decoder layers), a CPU and no loader workers beside the training process.
PAPER_ON_CPU = [
    "model.backbone=efficientnet_lite0",
    f"model.input_size=[{HEIGHT},{WIDTH}]",
    "loader.batch_size=8",
    "run.device=cpu",
    "loader.workers=0",
]


def setting_overrides(name: str) -> list[str]:
    """The overrides that make config `name` ('cpu', 'paper') train here: none for the CPU recipe."""
    return PAPER_ON_CPU if name == "paper" else []


def make_data(out: Path, models: Path, obj_ids: list[int], sequences: int, frames: int) -> Path:
    data = out / "data"
    if not (data / "manifest.json").is_file():
        config = GeneratorConfig(
            objects=str(models),
            obj_ids=obj_ids,
            num_sequences=sequences,
            frames_per_sequence=frames,
            sequences_per_shard=sequences,
            camera=Camera().scaled(WIDTH, HEIGHT),
            scene=SceneConfig(
                objects_per_scene=(len(obj_ids), len(obj_ids)),
                distractors_per_scene=(0, 1),
                camera_distance=(0.45, 0.9),
            ),
        )
        generate_dataset(config, data, progress=False)
    return data


def overrides(data: Path, run_dir: Path, args: argparse.Namespace) -> list[str]:
    own = [f"optim.lr={args.lr}"] if args.lr is not None else []
    own += [f"loader.batch_size={args.batch_size}"] if args.batch_size is not None else []
    return [
        *setting_overrides(args.config),
        f"data.sources=[{{path: {data}}}]",  # the one source (the paper's config mixes two)
        f"model.input_size=[{HEIGHT},{WIDTH}]",
        "val=null",  # this script evaluates the training images after each chunk, in the pass that diagnoses them
        *own,
        f"schedule.lr_drop_epochs=[{args.drop_at or 100000}]",
        f"run.dir={run_dir}",
        "run.progress=false",
        "run.log_every=1000",
        *args.overrides,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="cpu", help="the CPU recipe or the paper's")
    parser.add_argument("--out", type=Path, default=None, help="default runs/overfit (paper: runs/overfit_paper)")
    parser.add_argument("--models", type=Path, default=MODELS)
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[2, 3, 5])
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=None, help="default: the config's (8)")
    parser.add_argument("--lr", type=float, default=None, help="default: the config's (cpu 1e-3, paper 1e-4)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--eval-every", type=int, default=25)
    parser.add_argument("--drop-at", type=int, help="epoch at which the learning rate drops x0.1 (default: never)")
    parser.add_argument("--goal-auc", type=float, default=80.0, help="class-mean AUC ADD(-S) on the training images")
    parser.add_argument("--goal-deg", type=float, default=5.0, help="median rotation error, RotEst and EPnP")
    parser.add_argument("--max-minutes", type=float, default=60.0)
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides, e.g. loss.cross_ratio_weight=0")
    args = parser.parse_args()
    args.out = args.out or ROOT / "runs" / ("overfit" if args.config == "cpu" else f"overfit_{args.config}")
    if not args.models.is_dir():
        print(f"skipped: no YCB-V models at {args.models} (the shared directory is absent)")
        return

    data = make_data(args.out, args.models, args.obj_ids, args.sequences, args.frames)
    run_dir = args.out / "run"
    # A rerun continues the run (train() resumes last.pt) and its curve, minutes included.
    curve: list[dict] = json.loads((args.out / "curve.json").read_text()) if (args.out / "curve.json").is_file() else []
    start = time.monotonic() - 60.0 * (curve[-1]["minutes"] if curve else 0.0)
    epochs = curve[-1]["epoch"] if curve else 0
    print("epoch  loss     AUC_ADD-S  AUC_ADD(-S)  ADD(-S)@0.1d  kp_px  rot_RotEst  rot_EPnP  minutes", flush=True)
    while True:
        epochs += args.eval_every
        config = load_train_config(CONFIGS[args.config], [*overrides(data, run_dir, args), f"schedule.epochs={epochs}"])
        result = train(config)
        if result.preempted:
            print(f"preempted at epoch {result.progress.epoch}; rerun the same command to continue", flush=True)
            return
        loss = read_metrics(run_dir / "metrics.jsonl", "epoch")[-1]["loss"]
        batch_size = config.loader.batch_size
        evaluation, poses = evaluate_and_diagnose(
            run_dir / LAST, data, None, max_frames=None, threshold=args.score_threshold, batch_size=batch_size
        )
        scores = {**evaluation.class_mean, "cardinality_error": evaluation.cardinality_error}
        minutes = (time.monotonic() - start) / 60.0
        row = {"epoch": epochs, "loss": loss, **scores, **poses, "minutes": minutes}
        curve.append(row)
        print(
            f"{epochs:5d}  {loss:7.3f}  {row['auc_adds']:9.1f}  {row['auc_add_s']:11.1f}  {row['acc_add_s_01d']:12.1f}"
            f"  {row['kp_px']:5.2f}  {row['rot_deg']:10.1f}  {row['epnp_rot_deg']:8.1f}  {minutes:7.1f}",
            flush=True,
        )
        write_text_atomic(args.out / "curve.json", json.dumps(curve, indent=1) + "\n")
        plot_learning_curve(curve, args.out / "curve.png", evaluated_on="training-image")
        reached = row["auc_add_s"] >= args.goal_auc and max(row["rot_deg"], row["epnp_rot_deg"]) <= args.goal_deg
        if reached or minutes > args.max_minutes:
            break
    verdict = "reached" if reached else "did not reach"
    print(
        f"{verdict} AUC ADD(-S) >= {args.goal_auc:g} with median rotation errors <= {args.goal_deg:g} deg (RotEst "
        f"and EPnP) on the training images after {epochs} epochs, {curve[-1]['minutes']:.1f} minutes",
        flush=True,
    )


if __name__ == "__main__":
    main()
