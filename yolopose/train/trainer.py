"""The training loop: AdamW with a separate backbone rate, step or cosine schedule, clipping, AMP, DDP, checkpoints.

One `Trainer` per process. Launch with `yolopose train CONFIG` (one process) or under torchrun (one process per GPU;
docs/training.md). The steps themselves are yolopose.train.engine's; the Trainer builds the run and owns resume,
schedule, checkpoints, logs and validation (yolopose.evaluate.evaluator.evaluate_model). Resume is exact: a checkpoint
holds model, optimizer, scaler, the position inside the epoch and every rank's RNG states, every step's learning
rates are a function of the config and the position, and the data order and augmentation are pure functions of
(seed, epoch, draw), so a run that was killed and resumed logs the same per-step losses as one that never stopped
(bit-identical on CPU; on GPU with run.deterministic). SIGTERM / SIGUSR1 (cluster preemption) finish the current
step, save last.pt and return normally (exit status 0); rerunning the same command resumes from last.pt.

Longer than ~500 lines because resume, schedule, checkpoints and validation share one run's state; the per-step
work lives in yolopose.train.engine.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from datagen.format.atomic import write_text_atomic
from datagen.format.locks import run_folder_lock
from datagen.format.objects import ObjectSetMeta, check_object_set
from datagen.format.shards import MANIFEST_NAME
from yolopose.checkpoint import (
    atomic_save,
    build_checkpoint,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    unwrap_model,
)
from yolopose.config import OptimConfig, ScheduleConfig, TrainConfig
from yolopose.data.dataset import DataConfig, build_loader
from yolopose.evaluate.evaluator import evaluate_model, evaluation_loader, summary_line
from yolopose.model.detector import build_model
from yolopose.model.losses import build_criterion
from yolopose.model.pretrained import check_pretrained_start, load_backbone_weights, load_pretrained
from yolopose.runtime import (
    DistEnv,
    all_reduce_sum,
    amp_dtype,
    barrier,
    cleanup_distributed,
    fix_threads,
    follow_free_cores,
    init_distributed,
)
from yolopose.train.engine import StepRecord, StepTotals, train_one_epoch
from yolopose.train.feature_cache import cached_feature_loader
from yolopose.train.logger import METRICS_NAME, RunLogger, TrainingProgress, learning_curve, plot_learning_curve

LAST = "last.pt"
LEARNING_CURVE = "learning_curve.png"
BEST = "best.pt"
CONFIG_NAME = "config.json"
PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)
# The metric that picks best.pt when a val set is configured (the paper's headline number, class mean).
BEST_METRIC = "auc_add_s"


class TrainingError(RuntimeError):
    """The run cannot go on (e.g. the loss became non-finite); the message says where."""


@dataclass
class Progress:
    """Where the run is: `epoch` in progress, `batch` batches of it done, and that epoch's loss so far."""

    epoch: int = 0
    batch: int = 0
    step: int = 0
    best: float = -math.inf  # larger is better: val AUC ADD(-S), or minus the epoch's mean loss without val
    epoch_loss_sum: float = 0.0
    epoch_loss_steps: int = 0


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    progress: Progress
    preempted: bool
    last_eval: dict[str, float] | None


class SkipSampler(Sampler):
    """The keys of a sampler after its first `skip`: resuming mid-epoch without loading the skipped images."""

    def __init__(self, sampler: Sampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __len__(self) -> int:
        return max(len(self.sampler) - self.skip, 0)

    def __iter__(self) -> Iterator:
        keys = iter(self.sampler)
        for _ in range(self.skip):
            next(keys, None)
        return keys


def loader_skipping(loader: DataLoader, batches: int) -> DataLoader:
    """A loader like `loader` (dataset, sampler and its epoch, workers) that starts `batches` batches into the epoch."""
    return DataLoader(
        loader.dataset,
        batch_size=loader.batch_size,
        sampler=SkipSampler(loader.sampler, batches * loader.batch_size),
        num_workers=loader.num_workers,
        collate_fn=loader.collate_fn,
        worker_init_fn=loader.worker_init_fn,
        generator=loader.generator,
        drop_last=loader.drop_last,
    )


class _WorkerIgnoresPreemption:
    """Loader worker init: a cluster signals the whole process group, and a worker that died of it would crash the
    main process at its next batch instead of letting it finish the step and save. The main process stops workers."""

    def __init__(self, inner: Callable[[int], None] | None) -> None:
        self.inner = inner

    def __call__(self, worker_id: int) -> None:
        for sig in PREEMPT_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        if self.inner is not None:
            self.inner(worker_id)


def param_groups(model: nn.Module, lr: float, backbone_lr: float) -> list[dict]:
    """DETR's two groups: the backbone at its own (lower) rate, everything else at lr; frozen parameters left out."""
    backbone, rest = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (backbone if name.startswith("backbone.") else rest).append(param)
    groups = [{"params": rest, "lr": lr, "name": "main"}]
    if backbone:
        groups.append({"params": backbone, "lr": backbone_lr, "name": "backbone"})
    return groups


def learning_rates(
    optim: OptimConfig, schedule: ScheduleConfig, epoch: int, step: int, steps_per_epoch: int
) -> dict[str, float]:
    """Each parameter group's rate for the step after `step` steps, inside `epoch`: its base rate times the
    schedule's factor.

    A pure function of the config and the position, so a resumed run follows the schedule of the config it resumes
    with (extended or reshaped: more epochs, other drops, another base lr), and with the checkpoint's own config its
    rates equal those of an uninterrupted run (a loaded optimizer state's rates are overwritten)."""
    factor = schedule.lr_factor(epoch, step, steps_per_epoch)
    return {"main": optim.lr * factor, "backbone": optim.backbone_lr * factor}


def check_sources(data: DataConfig, key: str) -> None:
    """Each source of the config section `key` is a dataset directory; else the override and command that fix it."""
    for index, source in enumerate(data.sources):
        if not (Path(source.path) / MANIFEST_NAME).is_file():
            what = "does not exist" if not Path(source.path).exists() else f"is not a dataset (no {MANIFEST_NAME})"
            raise ValueError(
                f"{key}.sources.{index}.path: {source.path} {what}: give {key}.sources.{index}.path=DIR, a dataset "
                "made by `datagen generate DIR --sequences 8` (or `datagen import-bop`, docs/bop.md)"
            )


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class Trainer:
    """Builds every component of a run from its TrainConfig and runs (or resumes) the loop."""

    def __init__(self, config: TrainConfig, env: DistEnv, resume: str | Path | None = None) -> None:
        self.config, self.env, self.device = config, env, env.device
        self.run_dir = Path(config.run.dir)
        if config.loader.batch_size % env.world_size:
            raise ValueError(
                f"loader.batch_size={config.loader.batch_size} is not divisible by the {env.world_size} processes"
            )
        if config.run.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True, warn_only=True)
        elif self.device.type == "cuda":
            # One fixed input size: let cuDNN pick its fastest kernels once; TF32 matmuls outside autocast.
            torch.backends.cudnn.benchmark = True
            torch.set_float32_matmul_precision("high")
        checkpoint = Path(resume) if resume is not None else self._last_checkpoint()
        if checkpoint is None:  # a fresh run: checked before the slow part, the loaders
            check_pretrained_start(config.model, config.pretrained)
        seed_everything(config.run.seed)  # the same initial weights on every rank
        self.loader = self._build_train_loader()
        self.meta: ObjectSetMeta = self.loader.dataset.objects
        self.val_loader = self._build_val_loader()
        self.model = self._build_model()
        self.criterion = build_criterion(config.loss, self.meta, config.model.keypoints).to(self.device)
        optim = config.optim
        self.optimizer = torch.optim.AdamW(
            param_groups(unwrap_model(self.model), optim.lr, optim.backbone_lr),
            lr=optim.lr,
            betas=optim.betas,
            weight_decay=optim.weight_decay,
        )
        self.amp_dtype = amp_dtype(self.device, config.run.amp, config.run.amp_dtype)
        # bfloat16 has float32's range: only float16 needs loss scaling.
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self.progress = Progress()
        self._resume_rng: dict | None = None
        if checkpoint is not None:
            # Loaded on the CPU (RNG states must be CPU tensors); load_state_dict copies the rest to the device.
            self._load_training_state(load_checkpoint(checkpoint), checkpoint)
        else:
            self._init_fresh()
        if config.loader.cache_backbone_features:  # after the weights are in: the cache is keyed by them
            self.loader = cached_feature_loader(
                self.loader,
                unwrap_model(self.model),
                self.device,
                self.run_dir,
                write=env.is_main,
                progress=env.is_main and config.run.progress,
            )
        self._set_learning_rates()
        self.logger = RunLogger(self.run_dir, env.is_main, resume_step=self.progress.step if checkpoint else None)
        self.report = TrainingProgress(config.schedule.end_epoch(), enabled=env.is_main and config.run.progress)
        if checkpoint is not None and env.is_main:
            tqdm.write(f"resuming {checkpoint} from step {self.progress.step} ({self._position()})", file=sys.stderr)
        self._window = StepTotals()  # the steps since the last train log record
        self._stop = threading.Event()  # set by the preemption signal handler
        self._stopping = False  # every rank agreed to stop (preemption seen by any rank)
        self.last_eval: dict[str, float] | None = None

    # --- construction -------------------------------------------------------------------------------------------

    def _build_train_loader(self) -> DataLoader:
        config = self.config
        check_sources(config.data, "data")
        loader = build_loader(
            config.data,
            input_size=config.model.input_size,
            keypoints=config.model.keypoints,
            batch_size=config.loader.batch_size // self.env.world_size,
            workers=config.loader.workers,
            seed=config.run.seed,
            rank=self.env.rank,
            world_size=self.env.world_size,
            train=True,
        )
        if len(loader) == 0:
            raise ValueError(
                f"an epoch has fewer draws than one batch of {config.loader.batch_size}: "
                "lower loader.batch_size or raise data.epoch_length"
            )
        loader.worker_init_fn = _WorkerIgnoresPreemption(loader.worker_init_fn)
        return loader

    def _build_val_loader(self) -> DataLoader | None:
        if self.config.val is None or self.config.schedule.eval_every == 0:
            return None
        check_sources(self.config.val.data, "val.data")
        loader = evaluation_loader(
            self.config,
            self.config.val.data,
            batch_size=self.config.loader.batch_size // self.env.world_size,
            workers=self.config.loader.workers,
            rank=self.env.rank,
            world_size=self.env.world_size,
        )
        check_object_set(loader.dataset.objects, self.meta, "val.data")
        return loader

    def _build_model(self) -> nn.Module:
        model = build_model(self.config.model, self.meta)
        if self.config.optim.backbone_lr == 0:
            model.backbone.requires_grad_(False)
        model.to(self.device)
        if self.env.is_distributed:
            # A batch without objects leaves the denoising and dense pose heads out of the graph on that process.
            model_config = self.config.model
            model = DistributedDataParallel(
                model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=model_config.dn_groups > 0 or model_config.dense_pose_head,
            )
        if self.config.run.compile:
            model = torch.compile(model)
        return model

    def _last_checkpoint(self) -> Path | None:
        """The run directory's last.pt when it exists: rerunning a preempted command resumes it."""
        last = self.run_dir / LAST
        return last if last.is_file() else None

    def _init_fresh(self) -> None:
        model, model_config = unwrap_model(self.model), self.config.model
        reports = [load_backbone_weights(model, model_config.backbone, model_config.backbone_weights)]
        if self.config.pretrained is not None:  # after the backbone's own: a DETR checkpoint overrides it
            reports.append(load_pretrained(model, self.config.pretrained))
        if self.env.is_main:
            for report in reports:
                if report is None:  # a ResNet without backbone_weights: random unless `pretrained` follows
                    report_text = (
                        "model.backbone_weights: none loaded (the backbone starts random or from `pretrained`)"
                    )
                else:
                    report_text = report.summary()
                tqdm.write(report_text, file=sys.stderr)
        # Different dropout masks per rank; rank 0's stream is that of a single-process run.
        torch.manual_seed(self.config.run.seed + self.env.rank)

    def _position(self) -> str:
        """Where the run stands, epochs numbered from 1 as the progress bar and the final line number them."""
        epochs = self.config.schedule.end_epoch()
        if not self._to_train():
            return f"{self.progress.epoch} of {epochs} epochs done"
        return f"epoch {self.progress.epoch + 1}/{epochs}, batch {self.progress.batch}/{len(self.loader)}"

    def _load_training_state(self, state: dict, path: Path) -> None:
        if "training" not in state:
            raise ValueError(f"{path} holds weights only (no optimizer state): it cannot be resumed")
        try:
            unwrap_model(self.model).load_state_dict(state["model"])
        except RuntimeError:
            raise ValueError(f"{path} does not fit the model of this config (was model.* changed?)") from None
        saved = state["training"]
        self.optimizer.load_state_dict(saved["optimizer"])  # its learning rates are reset by _set_learning_rates
        self.progress = Progress(**saved["progress"])
        self.scaler.load_state_dict(saved["scaler"])
        rng = saved["rng"]
        # Restored once the resumed epoch's loader iterator exists, so that building it cannot shift the streams.
        if len(rng) == self.env.world_size:
            self._resume_rng = rng[self.env.rank]
        else:  # another world size: the streams cannot continue, start fresh ones that differ from the old
            torch.manual_seed(self.config.run.seed + self.env.rank + 1_000_003 * self.progress.step)

    # --- the loop -----------------------------------------------------------------------------------------------

    def fit(self) -> TrainResult:
        previous_handlers = self._install_signal_handlers()
        if self.env.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.run_dir / CONFIG_NAME, self.config.model_dump_json(indent=2) + "\n")
        if self.env.is_main and not self._to_train():
            limit = "schedule.max_steps" if self._reached_max_steps() else "schedule.epochs (or stop_at_epoch)"
            tqdm.write(
                f"{self.run_dir} already finished ({self._position()}, step {self.progress.step}): nothing to do; "
                f"raise {limit} to train further",
                file=sys.stderr,
            )
        try:
            while self._to_train():
                finished = self._train_epoch()
                if not finished:  # stopped inside the epoch: preemption or max_steps
                    self._save(LAST)
                    break
                self._end_epoch()
        finally:
            self.logger.close()
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
        preempted = self._stop.is_set()
        if preempted and self.env.is_main:
            tqdm.write(
                f"preempted: saved {self.run_dir / LAST} at step {self.progress.step}; rerun to resume", file=sys.stderr
            )
        return TrainResult(self.run_dir, self.progress, preempted, self.last_eval)

    def _to_train(self) -> bool:
        return self.progress.epoch < self.config.schedule.end_epoch() and not self._reached_max_steps()

    def _learning_rates(self, step: int) -> dict[str, float]:
        config = self.config
        return learning_rates(config.optim, config.schedule, self.progress.epoch, step, len(self.loader))

    def _set_learning_rates(self) -> None:
        """The rates of the next step."""
        rates = self._learning_rates(self.progress.step)
        for group in self.optimizer.param_groups:
            group["lr"] = rates[group["name"]]

    def _reached_max_steps(self) -> bool:
        limit = self.config.schedule.max_steps
        return limit is not None and self.progress.step >= limit

    def _train_epoch(self) -> bool:
        """Run the rest of the current epoch; False if it stopped early (preemption, max_steps)."""
        self.loader.sampler.set_epoch(self.progress.epoch)
        loader = loader_skipping(self.loader, self.progress.batch) if self.progress.batch else self.loader
        batches = iter(loader)
        if self._resume_rng is not None:
            restore_rng_state(self._resume_rng)
            self._resume_rng = None
        self.report.start_epoch(self.progress.epoch, len(self.loader), self.progress.batch)
        train_one_epoch(
            self.model,
            self.criterion,
            batches,
            self.optimizer,
            self.scaler,
            self.device,
            amp_dtype=self.amp_dtype,
            grad_clip=self.config.optim.grad_clip,
            after_step=self._after_step,
        )
        self._flush_window()
        finished = not self._stopping and self.progress.batch >= len(self.loader)
        if not finished:
            self.report.end_epoch(self.progress.step, None)
        return finished

    def _after_step(self, record: StepRecord) -> bool:
        """Count, log and checkpoint the step; True ends the epoch (preemption on any rank, max_steps)."""
        self.progress.batch += 1
        self.progress.step += 1
        self._set_learning_rates()
        follow_free_cores(self.device)
        self._window.add(record)
        self._stopping = self._sync_flags(record.terms["loss"])
        means = self._flush_window() if self.progress.step % self.config.run.log_every == 0 else None
        self.report.step(self.progress.step, self.progress.batch, means)
        if self._stopping or self._reached_max_steps():
            return True
        if self._checkpoint_due():
            self._flush_window()
            self._save(LAST)
        return False

    def _sync_flags(self, loss: torch.Tensor) -> bool:
        """One small all-reduce per step, so every rank stops together (preemption) or fails together (NaN)."""
        flags = torch.stack([torch.tensor(float(self._stop.is_set()), device=self.device), (~loss.isfinite()).float()])
        stop, nonfinite = all_reduce_sum(flags).tolist()
        if nonfinite:
            raise TrainingError(
                f"the loss became non-finite at step {self.progress.step} (epoch {self.progress.epoch + 1}); "
                "lower optim.lr or check the data"
            )
        if stop > 0:  # another rank was signalled: stop here too
            self._stop.set()
        return stop > 0

    def _checkpoint_due(self) -> bool:
        every = self.config.schedule.checkpoint_every_steps
        return every > 0 and self.progress.step % every == 0 and self.progress.batch < len(self.loader)

    def _flush_window(self) -> dict[str, float]:
        """Log the window's loss terms (mean over its steps and all ranks), learning rates and global images/s."""
        window, self._window = self._window, StepTotals()
        if not window.steps:
            return {}
        names = sorted(window.sums)
        values = all_reduce_sum(torch.stack([window.sums[n] for n in names])) / (window.steps * self.env.world_size)
        means = dict(zip(names, values.tolist(), strict=True))
        self.progress.epoch_loss_sum += means["loss"] * window.steps
        self.progress.epoch_loss_steps += window.steps
        # Global: every rank ran as many images in the same wall time.
        means["images_per_s"] = window.images * self.env.world_size / max(window.seconds, 1e-9)
        # The rates of the window's last step (the optimizer holds the next step's already).
        for name, rate in self._learning_rates(self.progress.step - 1).items():
            means[f"lr_{name}"] = rate
        if self.scaler.is_enabled():
            means["amp_scale"] = self.scaler.get_scale()
        self.logger.log("train", self.progress.step, self.progress.epoch, means)
        return means

    def _end_epoch(self) -> None:
        progress, schedule = self.progress, self.config.schedule
        epoch = progress.epoch
        epoch_loss = progress.epoch_loss_sum / max(progress.epoch_loss_steps, 1)
        self.logger.log(
            "epoch", progress.step, epoch, {"loss": epoch_loss, "lr": self._learning_rates(progress.step - 1)["main"]}
        )
        self.report.end_epoch(progress.step, epoch_loss)
        score = -epoch_loss
        last_epoch = epoch + 1 == schedule.end_epoch() or self._reached_max_steps()
        if self.val_loader is not None and ((epoch + 1) % schedule.eval_every == 0 or last_epoch):
            score = self.evaluate(epoch)[BEST_METRIC]
        self.progress = Progress(epoch + 1, 0, progress.step, progress.best)
        self._set_learning_rates()
        improved = math.isfinite(score) and score > progress.best
        if improved:
            self.progress.best = score
        self._save(LAST)
        if improved:
            self._save(BEST)

    # --- evaluation and checkpoints -----------------------------------------------------------------------------

    def evaluate(self, epoch: int) -> dict[str, float]:
        """Every rank predicts its share of val; rank 0 scores all of it; the class-mean metrics reach every rank."""
        evaluation = evaluate_model(
            unwrap_model(self.model),
            self.val_loader,
            self.meta,
            self.device,
            score_threshold=self.config.val.score_threshold,
            amp_dtype=self.amp_dtype,
        )
        shared: list[dict[str, float] | None] = [None]
        if evaluation is not None:  # rank 0
            result = evaluation.result
            shared[0] = {**result.class_mean, "cardinality_error": result.cardinality_error}
            self.logger.log("eval", self.progress.step, epoch, shared[0])
            # Kept current after every evaluation, so a run (or a killed one) always has its curve to look at.
            plot_learning_curve(learning_curve(self.run_dir / METRICS_NAME), self.run_dir / LEARNING_CURVE)
            self.report.message(f"eval after epoch {epoch + 1}/{self.report.epochs}: {summary_line(result)}")
        if self.env.is_distributed:
            dist.broadcast_object_list(shared, src=0)
        self.last_eval = shared[0]
        return shared[0]

    def _save(self, name: str) -> None:
        """Rank 0 writes; the RNG states of all ranks are gathered first so each rank resumes its own streams."""
        rng = [capture_rng_state()]
        if self.env.is_distributed:
            rng = [None] * self.env.world_size
            dist.all_gather_object(rng, capture_rng_state())
        if not self.env.is_main:
            return
        progress = self.progress
        training = {
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "progress": {k: getattr(progress, k) for k in Progress.__dataclass_fields__},
            "rng": rng,
        }
        state = build_checkpoint(
            model=self.model, config_json=self.config.model_dump_json(), meta=self.meta, training=training
        )
        atomic_save(state, self.run_dir / name)

    def _install_signal_handlers(self) -> dict:
        """Preemption signals set a flag checked after every step; returns the handlers they replace."""
        stop = self._stop

        def request_stop(signum: int, frame: object) -> None:
            stop.set()

        return {sig: signal.signal(sig, request_stop) for sig in PREEMPT_SIGNALS}


def train(config: TrainConfig, resume: str | Path | None = None) -> TrainResult:
    """Train (or resume) a run in this process, joining the torchrun job if there is one."""
    env = init_distributed(config.run.device)
    fix_threads(config.run.threads)
    # One job per run folder: rank 0 holds its lock for the job's ranks, which write into it together.
    lock = run_folder_lock(config.run.dir, "training") if env.is_main else contextlib.nullcontext()
    try:
        with lock:
            result = Trainer(config, env, resume).fit()
            barrier()  # no rank destroys the group while another is still in a collective
        return result
    finally:
        cleanup_distributed()
