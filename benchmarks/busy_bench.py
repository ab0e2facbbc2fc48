"""Training and evaluation beside one CPU-bound neighbour: how much slower than alone (bound: ~2.5x).

    python -m benchmarks.busy_bench --out runs/busy_bench

Generates once a few short sequences of the built-in stand-ins (pipelines/recipe.py), then, per condition, trains the
committed cpu recipe for --steps steps (a fresh run each time: the real trainer, loader and model) and evaluates its
checkpoint on the held-out frames. Conditions: alone; beside one CPU-bound process (a Python busy loop) at the same
priority and at nice 10; beside a nice'd `datagen generate` (one worker: the renderer's llvmpipe threads want every
core), the neighbour of the issue. Prints per condition the median seconds per step after --warmup steps, the
evaluation's mean ms per frame, their ratios to alone and torch's thread count at the end. Run it on an otherwise
idle machine: the neighbour is the only competitor it means to measure.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
from pathlib import Path

import torch

from pipelines.recipe import HELD_OUT_SEED, TRAIN_SEED, RecipeData, generate_recipe_data
from yolopose.config import builtin_config, load_train_config
from yolopose.evaluate.evaluator import evaluate_checkpoint
from yolopose.train.trainer import LAST, train

ROOT = Path(__file__).resolve().parents[1]
BUSY_LOOP = (sys.executable, "-c", "while True: pass")
GENERATOR = (sys.executable, "-m", "datagen.cli", "generate", "--sequences", "10000", "--workers", "1", "--no-progress")
# name -> (the neighbour's command, or None for none; its niceness).
CONDITIONS = {
    "alone": (None, 0),
    "busy loop": (BUSY_LOOP, 0),
    "busy loop, nice 10": (BUSY_LOOP, 10),
    "datagen, nice 10": (GENERATOR, 10),
}


def start_neighbour(command: tuple[str, ...], niceness: int, scratch: Path) -> subprocess.Popen:
    """The neighbour at `niceness`, in its own process group (the generator's workers go with it)."""
    if command == GENERATOR:
        command = (*command, str(scratch / "neighbour_data"))
    return subprocess.Popen(
        command,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=lambda: os.nice(niceness),
    )


def stop_neighbour(neighbour: subprocess.Popen) -> None:
    os.killpg(neighbour.pid, signal.SIGKILL)
    neighbour.wait()


def step_seconds(run_dir: Path, batch_size: int, warmup: int) -> float:
    """The median wall seconds per step (data loading included) after `warmup` steps, from the run's log."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["images_per_s"] for r in records if r["kind"] == "train" and r["step"] > warmup]
    return statistics.median(batch_size / rate for rate in rates)


def measure(train_dir: Path, test_dir: Path, out: Path, args: argparse.Namespace) -> tuple[float, float, int]:
    """(s/step, evaluation ms/frame, torch threads at the end) of one fresh run."""
    run_dir = out / "run"
    overrides = [
        f"data.sources.0.path={train_dir}",
        f"run.dir={run_dir}",
        f"schedule.max_steps={args.steps}",
        "run.log_every=1",
        "run.progress=false",
        "schedule.epochs=1000",
        "schedule.eval_every=0",
    ]
    config = load_train_config(builtin_config("cpu"), overrides)
    train(config)
    seconds = step_seconds(run_dir, config.loader.batch_size, args.warmup)
    evaluation = evaluate_checkpoint(run_dir / LAST, test_dir, out / "eval", device="cpu")
    return seconds, evaluation.time_ms_mean, torch.get_num_threads()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "busy_bench")
    parser.add_argument("--steps", type=int, default=40, help="training steps per condition")
    parser.add_argument("--warmup", type=int, default=10, help="steps left out of the median")
    args = parser.parse_args()
    if args.steps <= args.warmup:
        parser.error("--steps must exceed --warmup")

    recipe = RecipeData()
    train_dir, test_dir = args.out / "data" / "train", args.out / "data" / "test"
    generate_recipe_data(recipe, train_dir, 4, TRAIN_SEED, workers=1, progress=False)
    generate_recipe_data(recipe, test_dir, 1, HELD_OUT_SEED, workers=1, progress=False)
    print(f"torch threads at start: {torch.get_num_threads()}, cores: {len(os.sched_getaffinity(0))}", flush=True)
    print(f"{'condition':<20} {'s/step':>7} {'x alone':>7} {'eval ms/frame':>13} {'x alone':>7} {'threads':>7}")
    alone: tuple[float, float] | None = None
    for index, (name, (command, niceness)) in enumerate(CONDITIONS.items()):
        out = args.out / f"condition{index}"
        shutil.rmtree(out, ignore_errors=True)
        neighbour = start_neighbour(command, niceness, out) if command else None
        try:
            seconds, eval_ms, threads = measure(train_dir, test_dir, out, args)
        finally:
            if neighbour is not None:
                stop_neighbour(neighbour)
        alone = alone or (seconds, eval_ms)
        print(
            f"{name:<20} {seconds:7.2f} {seconds / alone[0]:7.2f} {eval_ms:13.1f} {eval_ms / alone[1]:7.2f} "
            f"{threads:7d}",
            flush=True,
        )


if __name__ == "__main__":
    main()
