"""Overfit a few dozen rendered images of real YCB-V objects on the CPU until AUC ADD-S on them exceeds a goal.

Shows that matcher, losses, RotEst and translation recovery work together: a model that cannot even memorise its
training images has a broken part. The small config (ResNet18 from scratch, no pretrained weights exist offline),
no augmentation, no dropout; training continues in chunks of --eval-every epochs (each chunk resumes last.pt) and
stops when the class-mean AUC ADD-S on the training images passes --goal or after --max-minutes.

    python -m benchmarks.overfit --out runs/overfit            # prints epoch, loss, AUC ADD-S, AUC ADD(-S), minutes
"""

import argparse
import json
import time
from pathlib import Path

from datagen.format.atomic import write_text_atomic
from datagen.format.camera import Camera
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.scene import SceneConfig
from yolopose.config import builtin_config, load_train_config
from yolopose.train.logger import plot_learning_curve, read_metrics
from yolopose.train.trainer import train

ROOT = Path(__file__).resolve().parents[1]
SMALL = builtin_config("small")
MODELS = ROOT.parent / "shared" / "ycbv" / "models_bop_textured"


def make_data(out: Path, models: Path, obj_ids: list[int], sequences: int, frames: int) -> Path:
    data = out / "data"
    if not (data / "manifest.json").is_file():
        config = GeneratorConfig(
            objects=str(models),
            obj_ids=obj_ids,
            num_sequences=sequences,
            frames_per_sequence=frames,
            sequences_per_shard=sequences,
            camera=Camera().scaled(160, 120),
            scene=SceneConfig(objects_per_scene=(len(obj_ids), len(obj_ids)), distractors_per_scene=(0, 1)),
        )
        generate_dataset(config, data, progress=False)
    return data


def overrides(data: Path, run_dir: Path, args: argparse.Namespace) -> list[str]:
    return [
        f"data.sources.0.path={data}",
        "data.input_size=[120,160]",
        f"val.data.sources=[{{path: {data}}}]",
        "val.data.input_size=[120,160]",
        f"val.score_threshold={args.score_threshold}",
        f"optim.lr={args.lr}",
        f"optim.backbone_lr={args.lr}",  # from scratch: the backbone must learn as fast as the rest
        f"schedule.lr_drop_epochs=[{args.drop_at or 100000}]",
        f"schedule.eval_every={args.eval_every}",
        f"loader.batch_size={args.batch_size}",
        f"run.dir={run_dir}",
        "run.progress=false",
        "run.log_every=1000",
        *args.overrides,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "overfit")
    parser.add_argument("--models", type=Path, default=MODELS)
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[2, 3, 5])
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--eval-every", type=int, default=10)
    parser.add_argument("--drop-at", type=int, help="epoch at which the learning rate drops x0.1 (default: never)")
    parser.add_argument("--goal", type=float, default=70.0)
    parser.add_argument("--max-minutes", type=float, default=60.0)
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides, e.g. loss.cross_ratio_weight=0")
    args = parser.parse_args()

    data = make_data(args.out, args.models, args.obj_ids, args.sequences, args.frames)
    run_dir = args.out / "run"
    # A rerun continues the run (train() resumes last.pt) and its curve, minutes included.
    curve: list[dict] = json.loads((args.out / "curve.json").read_text()) if (args.out / "curve.json").is_file() else []
    start = time.monotonic() - 60.0 * (curve[-1]["minutes"] if curve else 0.0)
    epochs = curve[-1]["epoch"] if curve else 0
    print("epoch  loss      AUC_ADD-S  AUC_ADD(-S)  minutes", flush=True)
    while True:
        epochs += args.eval_every
        result = train(load_train_config(SMALL, [*overrides(data, run_dir, args), f"schedule.epochs={epochs}"]))
        if result.preempted:
            print(f"preempted at epoch {result.progress.epoch}; rerun the same command to continue", flush=True)
            return
        loss = read_metrics(run_dir / "metrics.jsonl", "epoch")[-1]["loss"]
        minutes = (time.monotonic() - start) / 60.0
        row = {"epoch": epochs, "loss": loss, **result.last_eval, "minutes": minutes}
        curve.append(row)
        print(f"{epochs:5d}  {loss:8.3f}  {row['auc_adds']:9.1f}  {row['auc_add_s']:11.1f}  {minutes:7.1f}", flush=True)
        write_text_atomic(args.out / "curve.json", json.dumps(curve, indent=1) + "\n")
        plot_learning_curve(curve, args.out / "curve.png", evaluated_on="training-image")
        if row["auc_adds"] > args.goal or minutes > args.max_minutes:
            break
    reached = curve[-1]["auc_adds"] > args.goal
    verdict = "reached" if reached else "did not reach"
    print(f"{verdict} AUC ADD-S > {args.goal:g} after {epochs} epochs, {curve[-1]['minutes']:.1f} minutes", flush=True)


if __name__ == "__main__":
    main()
