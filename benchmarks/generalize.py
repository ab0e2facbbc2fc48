"""Train the CPU recipe on generated sequences of real YCB-V objects; track training- and held-out-frame poses.

The held-out sequences share the objects but not the seed: other arrangements, lights and camera paths; they are
many short sequences (pipelines.recipe.generate_held_out), and every held-out figure comes with its 95 % bootstrap
interval over them (yolopose.evaluate.intervals). Training
uses `yolopose/configs/cpu.yaml` in stages of --eval-every epochs (`schedule.stop_at_epoch`: each resumes last.pt
under one schedule over all the epochs, so the run is one run).
After each stage it evaluates, on held-out frames and on as many evenly spaced training frames, the class-mean
AUC ADD-S, AUC ADD(-S), ADD(-S)@0.1d and cardinality error (yolopose.evaluate) and the median keypoint, translation
and rotation errors, RotEst and EPnP (yolopose.evaluate.diagnose), and prints them with the wall minutes since the start
(data generation and these evaluations included), the steps so far and the training rate (median img/s of the
run's log windows). A budget "in 30 minutes" is at the reference rate of REFERENCE_IMAGES_PER_S (3500 steps of 8
with generation and evaluations); the last line says the rate this run saw. curve.json and curve.png hold the
curves against minutes; the last checkpoint's evaluations go to OUT/eval (held-out) and OUT/eval_real: the 15 real
YCB-Video frames of ../shared/ycbv/real_native (three videos; imported with the recipe's objects only, so the other
objects in them are unlabelled clutter, and a frame without the recipe's objects counts for the cardinality error).

    python -m benchmarks.generalize --out runs/generalize           # the committed defaults, <= 30 minutes here
    python -m benchmarks.generalize --out runs/generalize_long --long
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from datagen.format.atomic import write_bytes_atomic, write_text_atomic
from datagen.ycbv import YcbvImportConfig, import_ycbv
from pipelines.recipe import (
    HELD_OUT_FRAMES,
    HELD_OUT_SEQUENCES,
    TRAIN_SEED,
    RecipeData,
    generate_held_out,
    generate_recipe_data,
)
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.diagnose import evaluate_and_diagnose
from yolopose.evaluate.evaluator import summary_line
from yolopose.evaluate.intervals import intervals_text
from yolopose.evaluate.pose_eval import PoseEvalResult
from yolopose.train.logger import read_metrics
from yolopose.train.trainer import LAST, train

ROOT = Path(__file__).resolve().parents[1]
CPU = builtin_config("cpu")
SHARED = ROOT.parent / "shared"
MODELS = SHARED / "ycbv" / "models_bop_textured"
REAL_FRAMES = SHARED / "ycbv" / "real_native"
# The rate a budget in minutes refers to: 3500 steps of 8 in 30 minutes, generation and evaluations included.
REFERENCE_IMAGES_PER_S = 19.0
# (training sequences, epochs, lr drop epoch): the 30-minute default and --long (<= 90 minutes at 17-19 img/s;
# 91.7 minutes measured at 9.5 img/s, docs/training.md "A CPU recipe that generalizes").
SETTINGS = {"default": (200, 7, 6), "long": (500, 5, 4)}
SPLITS = ("train", "held_out")
COLUMNS = (
    ("auc_adds", "ADD-S", "{:5.1f}"),
    ("auc_add_s", "ADD(-S)", "{:7.1f}"),
    ("acc_add_s_01d", "@0.1d", "{:5.1f}"),
    ("cardinality_error", "CE", "{:4.2f}"),
    ("kp_px", "kp_px", "{:5.1f}"),
    ("t_m", "t_cm", "{:4.1f}"),
    ("rot_deg", "RotEst", "{:6.1f}"),
    ("epnp_rot_deg", "EPnP", "{:5.1f}"),
)


def overrides(train_dir: Path, run_dir: Path, args: argparse.Namespace) -> list[str]:
    return [
        f"data.sources.0.path={train_dir}",
        f"schedule.lr_drop_epochs=[{args.drop_at}]",
        "schedule.eval_every=0",  # this script evaluates both splits after each chunk
        f"run.dir={run_dir}",
        "run.progress=false",
        *args.overrides,
    ]


def evaluate_split(
    checkpoint: Path, data_dir: Path, out: Path, frames: int | None, threshold: float
) -> tuple[dict, PoseEvalResult]:
    """The class-mean AUCs and cardinality error (yolopose.evaluate, with their intervals) and the diagnose medians
    of one split, and its evaluation."""
    # Batch 1, as `yolopose evaluate`: the tables' ms/frame is a frame's latency.
    result, poses = evaluate_and_diagnose(
        checkpoint, data_dir, out, max_frames=frames, threshold=threshold, batch_size=1
    )
    intervals = {key: [iv.low, iv.high] for key, iv in result.intervals.items()}
    figures = {**result.class_mean, "cardinality_error": result.cardinality_error, "intervals": intervals}
    return {**figures, **poses, "t_m": 100 * poses["t_m"]}, result


def training_rate(records: list[dict]) -> tuple[int, float]:
    """Steps so far and the median img/s of the log windows of a run's metrics records (the machine's rate)."""
    rates = [r["images_per_s"] for r in records if r["kind"] == "train"]
    return records[-1]["step"], float(np.median(rates)) if rates else float("nan")


def diagnose_text(figures: dict) -> str:
    """The median keypoint, translation and rotation errors of an evaluate_split row."""
    return (
        f"median keypoint error {figures['kp_px']:.1f} px, translation {figures['t_m']:.1f} cm, rotation RotEst "
        f"{figures['rot_deg']:.1f} / EPnP {figures['epnp_rot_deg']:.1f} deg"
    )


def row_text(row: dict) -> str:
    cells = [
        f"{row['minutes']:7.1f}  {row['steps']:5d}  {row['images_per_s']:5.1f}  {row['epoch']:5d}  {row['loss']:7.3f}"
    ]
    for split in SPLITS:
        cells += [fmt.format(row[split][key]) for key, _, fmt in COLUMNS]
    return "  ".join(cells)


def header() -> str:
    names = "  ".join(f"{name:>{len(fmt.format(0.0))}}" for _, name, fmt in COLUMNS)
    run = f"{'minutes':>7}  {'steps':>5}  {'img/s':>5}  {'epoch':>5}  {'loss':>7}"
    return f"{run}  training frames: {names}  held-out frames: {names}"


def import_real_frames(models: Path, obj_ids: list[int], out: Path) -> Path | None:
    """The real frames with the recipe's objects only (others dropped from the labels: clutter), or None if absent.

    REAL_FRAMES/models is a link to ../models_points_xyz; where a copy turned it into a file holding that path, the
    import reads a root of links beside `out` (data/ and image_sets/ of REAL_FRAMES, models/ the link's target).
    """
    if not REAL_FRAMES.is_dir():
        return None
    root = REAL_FRAMES
    if not (REAL_FRAMES / "models").is_dir():
        root = out.with_name(f"{out.name}_root")
        root.mkdir(parents=True, exist_ok=True)
        target = (REAL_FRAMES / (REAL_FRAMES / "models").read_text().strip()).resolve()
        for name, source in (
            ("data", REAL_FRAMES / "data"),
            ("image_sets", REAL_FRAMES / "image_sets"),
            ("models", target),
        ):
            if not (root / name).is_symlink():
                (root / name).symlink_to(source, target_is_directory=True)
    config = YcbvImportConfig(dataset_root=root, models_dir=models, image_set="keyframe", obj_ids=obj_ids)
    import_ycbv(config, out, progress=False)
    return out


def plot(curve: list[dict], out_png: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(16, 3.6))
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 4)
    minutes = [row["minutes"] for row in curve]
    panels = [
        (("auc_adds", "AUC ADD-S"), ("auc_add_s", "AUC ADD(-S)")),
        (("rot_deg", "RotEst"), ("epnp_rot_deg", "EPnP")),
        (("kp_px", "keypoints"),),
        (("t_m", "translation"),),
    ]
    labels = ("class-mean AUC [%]", "median rotation error [deg]", "median keypoint error [px]", "median t error [cm]")
    for axis, panel, ylabel in zip(axes, panels, labels, strict=True):
        for split, style in zip(SPLITS, ("--", "-"), strict=True):
            for key, name in panel:
                axis.plot(minutes, [row[split][key] for row in curve], style, marker="o", label=f"{name}, {split}")
        axis.set(xlabel="minutes (generation included)", ylabel=ylabel, ylim=(0, None))
        axis.legend(fontsize="small")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    write_bytes_atomic(out_png, buffer.getvalue())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "generalize")
    parser.add_argument("--models", type=Path, default=MODELS)
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[2, 3, 5, 10, 12])
    parser.add_argument("--long", action="store_true", help=f"{SETTINGS['long'][0]} sequences, up to 90 minutes")
    parser.add_argument("--sequences", type=int, help="training sequences (default: the setting's)")
    parser.add_argument("--test-sequences", type=int, default=HELD_OUT_SEQUENCES,
                        help=f"held-out sequences of {HELD_OUT_FRAMES} frames (another seed)")  # fmt: skip
    parser.add_argument("--epochs", type=int, help="default: the setting's")
    parser.add_argument("--drop-at", type=int, help="epoch of the x0.1 learning-rate drop (default: the setting's)")
    parser.add_argument("--eval-every", type=int, default=2)
    parser.add_argument("--eval-frames", type=int, default=80, help="training frames per evaluation (held-out: all)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--workers", type=int, default=2, help="generator processes")
    # A wall-time benchmark, meant for an idle machine: a second thread stalls whenever another process holds the
    # other core; pass --threads 1 on a shared machine.
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (1 on a shared machine)")
    parser.add_argument("overrides", nargs="*", help="extra dotted.key=value overrides of the cpu config")
    args = parser.parse_args()
    sequences, epochs, drop_at = SETTINGS["long" if args.long else "default"]
    args.sequences, args.epochs = args.sequences or sequences, args.epochs or epochs
    args.drop_at = args.drop_at or drop_at

    if not args.models.is_dir():
        print(f"skipped: no YCB-V models at {args.models} (the shared directory is absent)")
        return
    torch.set_num_threads(args.threads)
    run_dir, train_dir, test_dir = args.out / "run", args.out / "data" / "train", args.out / "data" / "test"
    if (run_dir / "metrics.jsonl").is_file():
        sys.exit(f"{run_dir} holds a run already: remove it (the data may stay) to measure a fresh one")
    start = time.monotonic()
    recipe = RecipeData(objects=str(args.models), obj_ids=args.obj_ids)
    data_seconds = generate_recipe_data(
        recipe, train_dir, args.sequences, TRAIN_SEED, workers=args.workers, progress=False
    )
    data_seconds += generate_held_out(recipe, test_dir, args.test_sequences, workers=args.workers, progress=False)
    # Data kept from an earlier run counts with the minutes its generation took.
    start -= data_seconds - (time.monotonic() - start)
    print(
        f"data: {args.sequences} training sequences x {recipe.frames_per_sequence} frames + {args.test_sequences} "
        f"held-out x {HELD_OUT_FRAMES} generated in {data_seconds / 60:.1f} min",
        flush=True,
    )
    print(header(), flush=True)
    curve: list[dict] = []
    epoch = 0
    while epoch < args.epochs:
        epoch = min(epoch + args.eval_every, args.epochs)
        # One schedule over all epochs (a cosine spans them), trained in stages that each resume last.pt.
        stage = [f"schedule.epochs={args.epochs}", f"schedule.stop_at_epoch={epoch}"]
        config = load_train_config(CPU, [*overrides(train_dir, run_dir, args), *stage])
        if train(config).preempted:
            print("preempted: a resumed run would not measure one run's wall time; remove the run and rerun")
            return
        checkpoint = run_dir / LAST
        records = read_metrics(run_dir / "metrics.jsonl")
        loss = [r for r in records if r["kind"] == "epoch"][-1]["loss"]
        steps, rate = training_rate(records)
        row = {"epoch": epoch, "loss": loss, "steps": steps, "images_per_s": rate}
        for split, data_dir, frames in zip(SPLITS, (train_dir, test_dir), (args.eval_frames, None), strict=True):
            # The last stage's held-out evaluation is last.pt's on all held-out frames: OUT/eval.
            last_held_out = split == "held_out" and epoch == args.epochs
            out = args.out / "eval" if last_held_out else args.out / "evals" / f"epoch{epoch}_{split}"
            row[split], result = evaluate_split(checkpoint, data_dir, out, frames, args.score_threshold)
        row["minutes"] = (time.monotonic() - start) / 60.0
        curve.append(row)
        print(row_text(row), flush=True)
        print(f"    held-out: {intervals_text(result.intervals, result.n_scenes)}", flush=True)
        write_text_atomic(args.out / "curve.json", json.dumps(curve, indent=1) + "\n")
        plot(curve, args.out / "curve.png")
    finals = [("all held-out frames", row["held_out"], result)]
    real_dir = import_real_frames(args.models, args.obj_ids, args.out / "data" / "real")
    if real_dir is None:
        print(f"real frames: skipped, {REAL_FRAMES} is absent")
    else:
        real = evaluate_split(checkpoint, real_dir, args.out / "eval_real", None, args.score_threshold)
        finals.append(("the real YCB-Video frames", *real))
    for name, figures, final in finals:
        print(f"final (last.pt) on {name}: {summary_line(final)}", flush=True)
        print(f"    {intervals_text(final.intervals, final.n_scenes)}", flush=True)
        print(f"    {diagnose_text(figures)}", flush=True)
    steps, rate = curve[-1]["steps"], curve[-1]["images_per_s"]
    images = steps * config.loader.batch_size
    print(
        f"budget: {steps} steps of {config.loader.batch_size} ({images} images) at {rate:.1f} img/s, "
        f"{curve[-1]['minutes']:.1f} min with generation and evaluations; at the reference "
        f"{REFERENCE_IMAGES_PER_S:g} img/s the training alone takes {images / REFERENCE_IMAGES_PER_S / 60:.1f} min",
        flush=True,
    )


if __name__ == "__main__":
    main()
