"""Run logs: one JSON object per line in `metrics.jsonl` (for scripts), TensorBoard scalars and progress on stderr
(for people).

Only rank 0 writes; other ranks get a logger that does nothing, so the loop can log unconditionally. Each record is
flushed at once, so a preempted or killed run keeps everything logged before it died. `TrainingProgress` is what a
person watching the run sees: a tqdm bar on an interactive terminal, plain lines in a log file (a bar's carriage
returns would fill it with fragments).
"""

from __future__ import annotations

import io
import json
import math
import sys
import time
from pathlib import Path
from typing import TextIO

from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from datagen.format.atomic import write_bytes_atomic, write_text_atomic
from yolopose import progress

METRICS_NAME = "metrics.jsonl"


class RunLogger:
    """Writes `{"kind": ..., "step": ..., "epoch": ..., "time": ..., **values}` lines and `kind/name` scalars."""

    def __init__(self, run_dir: str | Path, enabled: bool = True, resume_step: int | None = None) -> None:
        """`resume_step`: drop records logged after that step by the run that died, so the log reads as one run."""
        self.enabled = enabled
        self._file = None
        self._writer = None
        if enabled:
            run_dir = Path(run_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
            path = run_dir / METRICS_NAME
            if resume_step is not None and path.is_file():
                _truncate_after(path, resume_step)
            self._file = open(path, "a", encoding="utf-8")  # closed in close()
            self._writer = SummaryWriter(
                log_dir=str(run_dir / "tensorboard"), purge_step=None if resume_step is None else resume_step + 1
            )

    def log(self, kind: str, step: int, epoch: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        clean = {k: float(v) for k, v in values.items()}
        record = {"kind": kind, "step": int(step), "epoch": int(epoch), "time": time.time(), **clean}
        # NaN / inf are not JSON: write null so every line stays parseable by strict readers.
        line = json.dumps(
            {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()}
        )
        self._file.write(line + "\n")
        self._file.flush()
        for name, value in clean.items():
            self._writer.add_scalar(f"{kind}/{name}", value, global_step=step)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._writer.close()
            self._file = None
            self._writer = None


class TrainingProgress:
    """Progress of a training run on `stream` (default stderr): epochs are numbered from 1 of `epochs`.

    Interactive (a terminal): a tqdm bar per epoch with the loss and images/s. Otherwise lines: one per epoch end and
    one at a log record when yolopose.progress.LINE_INTERVAL_S passed since the last line (long epochs of the paper's
    setting would otherwise be silent for hours). Disabled (other ranks,
    `run.progress: false`): nothing, messages included.
    """

    def __init__(
        self, epochs: int, *, enabled: bool = True, stream: TextIO | None = None, interactive: bool | None = None
    ) -> None:
        self.epochs, self.enabled = epochs, enabled
        self.stream = sys.stderr if stream is None else stream
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self._bar: tqdm | None = None
        self._start = self._last_line = time.monotonic()
        self._batches = 0

    def message(self, text: str) -> None:
        """One line (above the bar, when there is one)."""
        if not self.enabled:
            return
        if self._bar is not None:
            tqdm.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def start_epoch(self, epoch: int, batches: int, done: int = 0) -> None:
        """Epoch `epoch` (0-based, as the run counts it) of `batches` batches, `done` of them already."""
        self._epoch, self._batches = epoch, batches
        if self.enabled and self.interactive:
            self._bar = tqdm(
                total=batches, initial=done, desc=f"epoch {epoch + 1}/{self.epochs}", file=self.stream, leave=True
            )

    def step(self, step: int, batch: int, means: dict[str, float] | None) -> None:
        """After a step; `means` is the train log record when the step wrote one."""
        if not self.enabled:
            return
        if self._bar is not None:
            if means:
                self._bar.set_postfix(loss=f"{means['loss']:.4f}", img_s=f"{means['images_per_s']:.1f}")
            self._bar.update(1)
        elif means and time.monotonic() - self._last_line >= progress.LINE_INTERVAL_S:
            self._line(
                f"epoch {self._epoch + 1}/{self.epochs}, batch {batch}/{self._batches}, step {step}: "
                f"loss {means['loss']:.4f}, {means['images_per_s']:.1f} img/s"
            )

    def end_epoch(self, step: int, loss: float | None) -> None:
        """The epoch's end (or the point it stopped): the bar closes, a line says where the run is."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and loss is not None:
            self._line(f"epoch {self._epoch + 1}/{self.epochs} done, step {step}: mean loss {loss:.4f}")

    def _line(self, text: str) -> None:
        minutes = (time.monotonic() - self._start) / 60.0
        print(f"[{minutes:5.1f} min] {text}", file=self.stream, flush=True)
        self._last_line = time.monotonic()


def _truncate_after(path: Path, step: int) -> None:
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line + "\n")
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut short by the kill
    write_text_atomic(path, "".join(kept))


def read_metrics(path: str | Path, kind: str | None = None) -> list[dict]:
    """The records of a metrics.jsonl, optionally only those of one kind ('train', 'epoch', 'eval')."""
    records = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    return [r for r in records if kind is None or r["kind"] == kind]


def learning_curve(
    metrics_path: str | Path, start_time: float | None = None, offset_minutes: float = 0.0
) -> list[dict]:
    """One row per held-out evaluation of a run: minutes, epoch (1-based), the epoch's mean loss and the metrics.

    Minutes count from `start_time` (a `time.time()` value; default: the first record) plus `offset_minutes` (e.g. the
    data generation before training).
    """
    records = read_metrics(metrics_path)
    if not records:
        raise ValueError(f"{metrics_path} holds no records")
    start = records[0]["time"] if start_time is None else start_time
    losses = {r["epoch"]: r.get("loss") for r in records if r["kind"] == "epoch"}
    return [
        {
            "minutes": offset_minutes + (r["time"] - start) / 60.0,
            "epoch": r["epoch"] + 1,
            "loss": losses.get(r["epoch"]),
            "auc_adds": r.get("auc_adds"),
            "auc_add_s": r.get("auc_add_s"),
            "cardinality_error": r.get("cardinality_error"),
        }
        for r in records
        if r["kind"] == "eval"
    ]


def plot_learning_curve(curve: list[dict], out_png: str | Path, evaluated_on: str = "held-out") -> Path:
    """Rows like `learning_curve`'s as a PNG: training loss, AUC and cardinality error (on `evaluated_on`) by minute."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(13, 3.5))
    FigureCanvasAgg(figure)
    loss_axis, auc_axis, ce_axis = figure.subplots(1, 3)
    minutes = [row["minutes"] for row in curve]
    loss_axis.plot(minutes, [row["loss"] for row in curve], "o-")
    loss_axis.set(xlabel="minutes", ylabel="training loss (epoch mean)", yscale="log", title="loss")
    auc_axis.plot(minutes, [row["auc_adds"] for row in curve], "o-", label="AUC ADD-S")
    auc_axis.plot(minutes, [row["auc_add_s"] for row in curve], "s-", label="AUC ADD(-S)")
    auc_axis.set(
        xlabel="minutes", ylabel=f"{evaluated_on} class-mean AUC [%]", ylim=(0, 100), title=f"{evaluated_on} AUC"
    )
    auc_axis.legend()
    ce_axis.plot(minutes, [row["cardinality_error"] for row in curve], "o-")
    ce_axis.set(xlabel="minutes", ylabel="cardinality error", ylim=(0, None), title=f"{evaluated_on} cardinality error")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    write_bytes_atomic(out_png, buffer.getvalue())
    return Path(out_png)
