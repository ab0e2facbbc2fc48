"""Run logs: one JSON object per line in `metrics.jsonl` (for scripts) and TensorBoard scalars (for people).

Only rank 0 writes; other ranks get a logger that does nothing, so the loop can log unconditionally. Each record is
flushed at once, so a preempted or killed run keeps everything logged before it died.
"""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from datagen.format.atomic import write_bytes_atomic, write_text_atomic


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
            path = run_dir / "metrics.jsonl"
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


def plot_learning_curve(metrics_path: str | Path, out_png: str | Path) -> Path:
    """Training loss and held-out AUC (ADD-S, ADD(-S)) against wall minutes, from a run's metrics.jsonl, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    if not records:
        raise ValueError(f"{metrics_path} holds no records")
    start = records[0]["time"]
    epochs = [r for r in records if r["kind"] == "epoch" and r.get("loss") is not None]
    evals = [r for r in records if r["kind"] == "eval"]
    figure, loss_axis = plt.subplots(figsize=(7, 4))
    loss_axis.plot(_minutes(epochs, start), [r["loss"] for r in epochs], color="tab:gray", label="training loss")
    loss_axis.set_xlabel("wall time (minutes)")
    loss_axis.set_ylabel("training loss (epoch mean)")
    auc_axis = loss_axis.twinx()
    for key, label, colour in (("auc_adds", "AUC ADD-S", "tab:blue"), ("auc_add_s", "AUC ADD(-S)", "tab:orange")):
        rows = [r for r in evals if r.get(key) is not None]
        auc_axis.plot(_minutes(rows, start), [r[key] for r in rows], "o-", color=colour, label=f"held-out {label}")
    auc_axis.set_ylabel("held-out AUC (class mean)")
    auc_axis.set_ylim(0, 100)
    handles = loss_axis.get_legend_handles_labels()[0] + auc_axis.get_legend_handles_labels()[0]
    loss_axis.legend(handles=handles, loc="center right", fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    plt.close(figure)
    write_bytes_atomic(out_png, buffer.getvalue())
    return Path(out_png)


def _minutes(records: list[dict], start: float) -> list[float]:
    return [(r["time"] - start) / 60.0 for r in records]
