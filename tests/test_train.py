"""The training loop on real generated shards: the loss falls, resume is exact after SIGKILL, SIGTERM saves and exits.

Runs go through the real CLI in real subprocesses; the model is the small config shrunk further (48 x 64 input,
d = 32, 1 + 1 layers) so a step takes well under a second on a CPU.
"""

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from datagen.format.camera import Camera
from datagen.generate import GeneratorConfig, generate_dataset
from datagen.scenes.config import SceneConfig
from yolopose.config import OptimConfig, ScheduleConfig, builtin_config, load_train_config
from yolopose.data.dataset import build_loader
from yolopose.model.detector import build_model
from yolopose.model.losses import build_criterion
from yolopose.train.engine import StepRecord, train_one_epoch
from yolopose.train.logger import read_metrics
from yolopose.train.trainer import LAST, learning_rates, train

SMALL = builtin_config("small")
TINY = [
    "model.input_size=[48,64]",
    "model.hidden_dim=32",
    "model.nheads=2",
    "model.enc_layers=1",
    "model.dec_layers=1",
    "model.dim_feedforward=64",
    "model.rotest_hidden_dim=64",
    "model.rotest_layers=2",
    "loader.batch_size=2",
    # The packaged ImageNet EfficientNet-Lite0 with DETR's frozen batch norm (a pretrained start), frozen as a whole:
    # most of a CPU step would be its backward and AdamW update, and the frozen backbone's features stay fixed.
    "model.backbone=efficientnet_lite0",
    "model.backbone_from_scratch=false",
    "optim.backbone_lr=0",
    "run.log_every=1",
    "run.progress=false",
]
# Dropout and augmentation on: resume must restore the torch RNG and the per-draw augmentation seeds.
RANDOM = ["model.dropout=0.1", "model.rotest_dropout=0.5", "data.augment.enabled=true"]


def make_dataset(out_dir: Path, sequences: int = 2, frames: int = 4) -> Path:
    """A few real rendered frames of three built-in objects at 128 x 96."""
    config = GeneratorConfig(
        num_sequences=sequences,
        frames_per_sequence=frames,
        sequences_per_shard=1,
        obj_ids=[1, 2, 3],
        camera=Camera().scaled(128, 96),
        # Kinematic placement: these tests are about training; the physics settling has its own tests.
        scene=SceneConfig(physics={"enabled": False}),
    )
    generate_dataset(config, out_dir, progress=False)
    return out_dir


def train_tiny(root: Path, sequences: int, frames: int, steps: int) -> tuple[Path, Path]:
    """A real checkpoint of the tiny model after `steps` steps on freshly rendered shards: (last.pt, the shards)."""
    data = make_dataset(root / "shards", sequences=sequences, frames=frames)
    config = load_train_config(SMALL, [*TINY, f"data.sources.0.path={data}", f"run.dir={root / 'run'}",
                                       f"schedule.max_steps={steps}"])  # fmt: skip
    train(config)
    return root / "run" / LAST, data


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "shards")


def cli_args(dataset: Path, run_dir: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "yolopose.cli", "train", str(SMALL), *TINY, f"data.sources.0.path={dataset}",
            f"run.dir={run_dir}", *extra]  # fmt: skip


def train_losses(run_dir: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in read_metrics(run_dir / "metrics.jsonl", "train")}


def wait_for_step(proc: subprocess.Popen, run_dir: Path, step: int, timeout: float = 150.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the run ended early: {proc.stderr.read()}"
        metrics = run_dir / "metrics.jsonl"
        if metrics.is_file() and max(train_losses(run_dir), default=0) >= step:
            return
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"step {step} was not reached in {timeout} s")


def test_short_training_run_decreases_the_loss(dataset, tmp_path):
    config = load_train_config(
        SMALL, [*TINY, f"data.sources.0.path={dataset}", f"run.dir={tmp_path / 'run'}", "optim.lr=1e-3",
                "schedule.epochs=8", "schedule.lr_drop_epochs=[7]", f"val.data.sources=[{{path: {dataset}}}]",
                "val.score_threshold=0.0", "schedule.eval_every=8"],
    )  # fmt: skip
    result = train(config)
    losses = train_losses(tmp_path / "run")
    assert sorted(losses) == list(range(1, 33))  # 8 frames / batch 2 = 4 steps per epoch, 8 epochs
    first, last = sum(losses[s] for s in (1, 2, 3, 4)) / 4, sum(losses[s] for s in (29, 30, 31, 32)) / 4
    assert last < 0.7 * first, (first, last)
    assert result.last_eval is not None and 0.0 <= result.last_eval["auc_adds"] <= 100.0
    assert (tmp_path / "run" / LAST).is_file() and (tmp_path / "run" / "best.pt").is_file()
    assert any((tmp_path / "run" / "tensorboard").iterdir())
    lr = [r["lr_main"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl", "train")]
    assert lr[27] == pytest.approx(1e-3) and lr[28] == pytest.approx(1e-4)  # dropped at epoch 7 (step 29)


def test_resume_after_sigkill_continues_identically(dataset, tmp_path):
    # 4 steps per epoch, 3 epochs; checkpoints every 5 steps and at epoch ends, so the kill after step 6 resumes
    # from step 5, in the middle of epoch 1, and the learning-rate drop after epoch 1 happens after the resume.
    # A fixed thread count (run.threads): threads that follow the free cores split the sums differently from run to run.
    extra = [
        *RANDOM,
        "schedule.epochs=3",
        "schedule.lr_drop_epochs=[2]",
        "schedule.checkpoint_every_steps=5",
        "run.threads=1",
    ]
    # Uninterrupted, in a fresh process like the killed and resumed runs: the test process may hold libraries (e.g.
    # pybullet from earlier tests) that change floating-point state, and with it the last bits of the losses.
    uninterrupted = subprocess.run(cli_args(dataset, tmp_path / "a", *extra), capture_output=True, text=True)
    assert uninterrupted.returncode == 0, uninterrupted.stderr
    expected = train_losses(tmp_path / "a")
    assert sorted(expected) == list(range(1, 13))

    killed = subprocess.Popen(cli_args(dataset, tmp_path / "b", *extra), stderr=subprocess.PIPE, text=True)
    wait_for_step(killed, tmp_path / "b", 6)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    saved = torch.load(tmp_path / "b" / LAST, weights_only=True)["training"]["progress"]
    assert saved["step"] in (5, 6, 7) and 0 < saved["batch"] < 4

    resumed = subprocess.run(cli_args(dataset, tmp_path / "b", *extra), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    # The records the killed run logged after its checkpoint were dropped: one record per step, in order.
    assert [r["step"] for r in read_metrics(tmp_path / "b" / "metrics.jsonl", "train")] == list(range(1, 13))
    got = train_losses(tmp_path / "b")
    assert got == expected  # bit for bit


def test_sigterm_finishes_the_step_saves_and_exits_cleanly(dataset, tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        cli_args(dataset, run_dir, "schedule.epochs=50", "loader.workers=1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_step(proc, run_dir, 3)
    os.kill(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "preempted" in stderr and "Traceback" not in stderr
    assert stdout.startswith("preempted in epoch ")  # epochs from 1, as the progress lines number them
    progress = torch.load(run_dir / LAST, weights_only=True)["training"]["progress"]
    assert progress["step"] == max(train_losses(run_dir))
    assert not [p for p in run_dir.iterdir() if ".tmp" in p.name]


def test_resume_with_an_extended_schedule_applies_its_new_drop(dataset, tmp_path):
    base = [*TINY, f"data.sources.0.path={dataset}", f"run.dir={tmp_path / 'run'}", "optim.lr=1e-4"]
    train(load_train_config(SMALL, [*base, "schedule.epochs=1", "schedule.lr_drop_epochs=[5]"]))
    train(load_train_config(SMALL, [*base, "schedule.epochs=2", "schedule.lr_drop_epochs=[1]"]))  # resumes last.pt
    lr = {r["step"]: r["lr_main"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl", "train")}
    assert lr[4] == pytest.approx(1e-4) and lr[5] == pytest.approx(1e-5) and sorted(lr) == list(range(1, 9))


def test_the_rates_of_a_step_are_those_of_the_config_at_its_epoch_and_step():
    optim = OptimConfig(lr=1e-3, backbone_lr=1e-4)
    step = ScheduleConfig(epochs=6, lr_drop_epochs=[2, 4], lr_drop_factor=0.5)
    assert learning_rates(optim, step, 1, 19, 10) == pytest.approx({"main": 1e-3, "backbone": 1e-4})
    assert learning_rates(optim, step, 3, 35, 10) == pytest.approx({"main": 5e-4, "backbone": 5e-5})
    assert learning_rates(optim, step, 5, 59, 10) == pytest.approx({"main": 2.5e-4, "backbone": 2.5e-5})
    # Reshaped on resume: another base rate, a frozen backbone, another drop.
    reshaped = learning_rates(OptimConfig(lr=2e-3, backbone_lr=0), ScheduleConfig(lr_drop_epochs=[3]), 3, 30, 10)
    assert reshaped == pytest.approx({"main": 2e-4, "backbone": 0.0})

    cosine = ScheduleConfig(epochs=4, lr_schedule="cosine", lr_drop_epochs=[], lr_min_factor=0.1)
    factors = [cosine.lr_factor(s // 10, s, 10) for s in (0, 10, 20, 30, 40)]
    assert factors == pytest.approx([1.0, 0.1 + 0.9 * (1 + 2**-0.5) / 2, 0.55, 0.1 + 0.9 * (1 - 2**-0.5) / 2, 0.1])
    assert cosine.lr_factor(5, 55, 10) == pytest.approx(0.1)  # past the horizon: resumed with fewer epochs


def test_a_cosine_run_trained_in_stages_logs_the_rates_of_one_uninterrupted_run(dataset, tmp_path):
    cosine = [*TINY, f"data.sources.0.path={dataset}", "optim.lr=1e-4", "schedule.epochs=3"]
    cosine += ["schedule.lr_schedule=cosine", "schedule.lr_drop_epochs=[]", "schedule.lr_min_factor=0"]
    train(load_train_config(SMALL, [*cosine, f"run.dir={tmp_path / 'staged'}", "schedule.stop_at_epoch=1"]))
    assert torch.load(tmp_path / "staged" / LAST, weights_only=True)["training"]["progress"]["epoch"] == 1
    train(load_train_config(SMALL, [*cosine, f"run.dir={tmp_path / 'staged'}"]))  # resumes last.pt to the end
    train(load_train_config(SMALL, [*cosine, f"run.dir={tmp_path / 'whole'}"]))
    staged, whole = (read_metrics(tmp_path / name / "metrics.jsonl", "train") for name in ("staged", "whole"))
    rates = [r["lr_main"] for r in staged]
    assert [r["step"] for r in staged] == list(range(1, 13)) and rates == [r["lr_main"] for r in whole]
    # Step s (1-based) of 12 runs at the rate of position s - 1 on the half cosine, from the base rate down.
    assert rates == pytest.approx([1e-4 * 0.5 * (1 + math.cos(math.pi * s / 12)) for s in range(12)])


def test_train_one_epoch_runs_every_batch_or_stops_when_the_hook_says(dataset):
    config = load_train_config(SMALL, [*TINY, f"data.sources.0.path={dataset}"])
    loader = build_loader(config.data, input_size=config.model.input_size, batch_size=2, seed=0, train=True)
    meta = loader.dataset.objects
    torch.manual_seed(0)
    model = build_model(config.model, meta)
    criterion = build_criterion(config.loss, meta, config.model.keypoints)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    device = torch.device("cpu")
    before = [p.detach().clone() for p in model.parameters()]
    stats = train_one_epoch(model, criterion, loader, optimizer, scaler, device, grad_clip=0.1)
    assert (stats.steps, stats.images, stats.stopped) == (len(loader), 2 * len(loader), False)
    means = stats.means()
    assert {"loss", "loss_ce", "loss_rot"} <= set(means) and all(math.isfinite(v) for v in means.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    seen = []

    def stop_after_two(record: StepRecord) -> bool:
        seen.append(record.images)
        return len(seen) == 2

    stats = train_one_epoch(model, criterion, loader, optimizer, scaler, device, after_step=stop_after_two)
    assert (stats.steps, stats.stopped, seen) == (2, True, [2, 2])
