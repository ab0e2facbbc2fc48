"""Study: what the object queries learn (the paper's Section "Understanding Object Queries" and Fig. multiheadattn).

    yolopose-study-query-analysis run smoke --out runs/query_analysis
    yolopose-study-query-analysis run CONFIG checkpoint=runs/x/last.pt data_dir=data/test   # any checkpoint

From a checkpoint and test shards, over every test image's detections (score >= score_threshold):
- the correlation between object queries and the detected classes, and between queries and the cell of a
  `grid` x `grid` partition of the image (the paper: 4 x 4) that holds the detection's box centre, each as the
  paper's heatmap: column q is the distribution of query q's detections over the classes (the cells), so a column
  sums to 1 and a query without detections is a column of zeros;
- per query, its predicted box centres (red) over all ground-truth box centres of the test set (black);
- the last decoder layer's cross-attention (averaged over heads) of the top-scoring query of `attention_examples`
  images spread evenly over the test set, over the image, beside the image with that query's box
  (yolopose.model.transformer.recorded_cross_attention).

The model comes from `checkpoint` + `data_dir`, or from `keypoint_ablation`: that study's training of one
representation (run, or reused when it has finished: the study machinery skips finished steps) and its test set.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from datagen.format.atomic import write_text_atomic
from datagen.format.config import StrictConfig
from datagen.format.objects import KeypointRepresentation
from pipelines import keypoint_ablation
from pipelines.study import (
    Study,
    StudyConfig,
    StudyError,
    new_figure,
    part_dir,
    part_record,
    read_json,
    save_figure,
    set_torch_threads,
    write_json,
    write_npz,
)

NAME = "query_analysis"
DESCRIPTION = "object queries vs detected classes and image patches, their box centres, decoder cross-attention"
PART = "queries"
SOURCE_RECORD = "source.json"


class AblationSource(StrictConfig):
    """The model of another study: the keypoint ablation's training of `representation` and its test shards."""

    config: str = Field("smoke", description="a keypoint_ablation config: a built-in name or a YAML path")
    out: Path | None = Field(None, description="its out folder; default: that config's `out`")
    representation: KeypointRepresentation = "ibb32"


class QueryAnalysisConfig(StudyConfig):
    out: str = "runs/query_analysis"
    checkpoint: Path | None = None
    data_dir: Path | None = None
    keypoint_ablation: AblationSource | None = None
    score_threshold: float = Field(0.5, ge=0, le=1)
    grid: int = Field(4, ge=1, description="the image is divided into grid x grid cells (the paper: 4)")
    attention_examples: int = Field(4, ge=0, description="images whose top query's cross-attention is drawn")
    max_frames: int | None = Field(None, ge=1)
    batch_size: int = Field(8, gt=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    torch_threads: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _one_source(self) -> QueryAnalysisConfig:
        direct = self.checkpoint is not None or self.data_dir is not None
        if direct == (self.keypoint_ablation is not None) or (direct and None in (self.checkpoint, self.data_dir)):
            raise ValueError("give either checkpoint and data_dir, or keypoint_ablation (a study to take them from)")
        return self


def parts(config: QueryAnalysisConfig) -> list[str]:
    return [PART]


def prepare(config: QueryAnalysisConfig, out: Path) -> None:
    """Resolve the checkpoint and test shards; with `keypoint_ablation`, run (or reuse) that study's part."""

    def resolve() -> dict:
        if config.keypoint_ablation is None:
            return {"checkpoint": str(config.checkpoint), "data_dir": str(config.data_dir)}
        source = config.keypoint_ablation
        part = part_record(keypoint_ablation.STUDY, source.config, source.out, source.representation)
        return {"checkpoint": part["checkpoint"], "data_dir": part["test_data"]}

    record = out / SOURCE_RECORD
    if not record.is_file():
        write_json(record, resolve())


def collect(config: QueryAnalysisConfig, checkpoint: Path, data_dir: Path) -> dict[str, np.ndarray]:
    """Every detection (query, class, box centre, score, image), all ground-truth box centres, and the
    cross-attention of the top query of `attention_examples` images spread over the test set."""
    from yolopose.evaluate.evaluator import model_on_data
    from yolopose.evaluate.inference import infer
    from yolopose.model.transformer import recorded_cross_attention
    from yolopose.runtime import select_device

    if not checkpoint.is_file():
        raise StudyError(f"no checkpoint at {checkpoint}")
    set_torch_threads(config.torch_threads)
    device = select_device(config.device, 0)
    setup = model_on_data(checkpoint, data_dir, device, batch_size=config.batch_size, max_frames=config.max_frames)
    model = setup.model
    rows: list[tuple[int, int, float, float, float, int]] = []  # query, class, cx, cy, score, image
    gt_centres, examples = [], {"image": [], "attention": [], "box": [], "query": [], "class": [], "score": []}
    # Examples spread over the test set: consecutive frames of one sequence look alike.
    frames = len(setup.loader.dataset)
    example_frames = set(np.linspace(0, frames - 1, min(config.attention_examples, frames)).round().astype(int))
    image_index = 0
    with recorded_cross_attention(model.transformer) as attention:
        for batch in infer(model, setup.loader, device):
            maps = attention.pop()  # (B, N, h, w)
            # Per query, not per detection: the queries are what is analysed.
            scores, labels = batch.outputs["pred_logits"].softmax(-1)[..., :-1].max(-1)
            boxes = batch.outputs["pred_boxes"]  # normalised cx, cy, w, h
            for b, target in enumerate(batch.targets):
                gt_centres.append(target["boxes"][:, :2].numpy())
                for q in torch.nonzero(scores[b] >= config.score_threshold).flatten().tolist():
                    cx, cy = boxes[b, q, :2].tolist()
                    rows.append((q, int(labels[b, q]), cx, cy, float(scores[b, q]), image_index))
                if image_index in example_frames:
                    q = int(scores[b].argmax())
                    examples["image"].append(batch.images[b].permute(1, 2, 0).numpy())
                    examples["attention"].append(maps[b, q].float().cpu().numpy())
                    examples["box"].append(boxes[b, q].float().cpu().numpy())
                    examples["query"].append(q)
                    examples["class"].append(int(labels[b, q]))
                    examples["score"].append(float(scores[b, q]))
                image_index += 1
    table = np.array(rows, np.float64).reshape(-1, 6)
    return {
        "det_query": table[:, 0].astype(np.int64),
        "det_class": table[:, 1].astype(np.int64),
        "det_centre": table[:, 2:4],
        "det_score": table[:, 4],
        "det_image": table[:, 5].astype(np.int64),
        "gt_centre": np.concatenate(gt_centres).reshape(-1, 2),
        "num_queries": np.array(model.config.num_queries),
        "obj_ids": np.asarray(model.meta.obj_ids),
        "images": image_index,
        **{f"example_{k}": np.asarray(v) for k, v in examples.items()},
    }


def cell_index(centres: np.ndarray, grid: int) -> np.ndarray:
    """The row-major index (0 .. grid^2 - 1) of the grid cell that holds each normalised (cx, cy)."""
    cells = np.clip(np.floor(np.asarray(centres, np.float64) * grid), 0, grid - 1).astype(np.int64)
    return cells[:, 1] * grid + cells[:, 0]


def query_distribution(rows: np.ndarray, queries: np.ndarray, num_rows: int, num_queries: int) -> np.ndarray:
    """(num_rows, num_queries): column q = the share of query q's detections in each row; zeros without any."""
    counts = np.zeros((num_rows, num_queries))
    np.add.at(counts, (rows, queries), 1.0)
    totals = counts.sum(axis=0, keepdims=True)
    return np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)


def run_part(config: QueryAnalysisConfig, out: Path, name: str) -> dict:
    source = read_json(out / SOURCE_RECORD)
    data = collect(config, Path(source["checkpoint"]), Path(source["data_dir"]))
    write_npz(part_dir(out, name) / "detections.npz", data)
    n = int(data["num_queries"])
    classes = query_distribution(data["det_class"], data["det_query"], len(data["obj_ids"]), n)
    cells = query_distribution(cell_index(data["det_centre"], config.grid), data["det_query"], config.grid**2, n)
    per_query = np.bincount(data["det_query"], minlength=n)
    return {
        **source,
        "images": int(data["images"]),
        "detections": len(data["det_query"]),
        "ground_truth_instances": len(data["gt_centre"]),
        "score_threshold": config.score_threshold,
        "obj_ids": data["obj_ids"].tolist(),
        "detections_per_query": per_query.tolist(),
        "class_vs_query": np.round(classes, 4).tolist(),
        "cell_vs_query": np.round(cells, 4).tolist(),
        # How concentrated each query is (the largest share of a column): 1 = one class / cell only.
        "class_concentration": _concentration(classes, per_query),
        "cell_concentration": _concentration(cells, per_query),
    }


def _concentration(distribution: np.ndarray, per_query: np.ndarray) -> float | None:
    """The mean over queries with detections of their largest share."""
    used = per_query > 0
    return round(float(distribution.max(axis=0)[used].mean()), 4) if used.any() else None


def plot_heatmap(matrix: np.ndarray, row_labels: list[str], row_title: str, title: str, path: Path) -> Path:
    """The paper's table-heatmap: rows (classes / cells) x queries Q1.., jet colour in [0, 1], values written."""
    rows, cols = matrix.shape
    figure = new_figure(max(6.0, 0.45 * cols + 1.5), max(3.0, 0.32 * rows + 1.2))
    ax = figure.subplots()
    image = ax.imshow(matrix, cmap="jet", vmin=0.0, vmax=1.0, aspect="auto")
    for r in range(rows):
        for c in range(cols):
            if matrix[r, c] > 0:
                colour = "white" if matrix[r, c] < 0.25 or matrix[r, c] > 0.8 else "black"
                ax.text(c, r, f"{matrix[r, c]:.2f}", ha="center", va="center", fontsize=5.5, color=colour)
    ax.set_xticks(range(cols), [f"Q{q + 1}" for q in range(cols)], fontsize=7)
    ax.set_yticks(range(rows), row_labels, fontsize=7)
    ax.set(ylabel=row_title, title=title)
    figure.colorbar(image, ax=ax, orientation="horizontal", fraction=0.05, pad=0.12)
    figure.tight_layout()
    return save_figure(figure, path)


def plot_centres(data: dict[str, np.ndarray], path: Path) -> Path:
    """One panel per query: all ground-truth box centres (black) and the query's predicted centres (red)."""
    n = int(data["num_queries"])
    cols = min(n, 5)
    rows = -(-n // cols)
    figure = new_figure(2.2 * cols, 1.8 * rows)
    axes = np.atleast_1d(figure.subplots(rows, cols, sharex=True, sharey=True)).ravel()
    for q, ax in enumerate(axes):
        if q >= n:
            ax.set_visible(False)
            continue
        gt, mine = data["gt_centre"], data["det_centre"][data["det_query"] == q]
        ax.scatter(gt[:, 0], gt[:, 1], s=2, c="black", linewidths=0)
        ax.scatter(mine[:, 0], mine[:, 1], s=4, c="red", linewidths=0)
        ax.set(xlim=(0, 1), ylim=(1, 0), title=f"Q{q + 1} ({len(mine)})", xticks=[], yticks=[])
        ax.title.set_fontsize(8)
    figure.suptitle("box centres (image-normalised): ground truth black, the query's detections red", fontsize=9)
    figure.tight_layout()
    return save_figure(figure, path)


def plot_attention(data: dict[str, np.ndarray], obj_ids: list[int], path: Path) -> Path:
    """Top: the image with the query's box; bottom: its cross-attention over the image (normalised to [0, 1])."""
    images = data["example_image"]
    count = len(images)
    figure = new_figure(2.6 * max(count, 1), 4.4)
    axes = np.asarray(figure.subplots(2, max(count, 1), squeeze=False))
    for k in range(count):
        image = images[k]
        h, w = image.shape[:2]
        attention = torch.from_numpy(data["example_attention"][k].astype(np.float32))[None, None]
        attention = torch.nn.functional.interpolate(attention, size=(h, w), mode="bilinear", align_corners=False)[0, 0]
        attention = (attention / attention.max().clamp_min(1e-12)).numpy()
        cx, cy, bw, bh = data["example_box"][k] * np.array([w, h, w, h])
        for ax in axes[:, k]:
            ax.imshow(image)
            ax.set(xticks=[], yticks=[])
        axes[0, k].add_patch(_rectangle(cx - bw / 2, cy - bh / 2, bw, bh))
        obj = obj_ids[int(data["example_class"][k])]
        axes[0, k].set_title(
            f"({chr(97 + k)}) Q{int(data['example_query'][k]) + 1}: obj {obj}, {data['example_score'][k]:.2f}",
            fontsize=8,
        )
        axes[1, k].imshow(attention, cmap="hot", vmin=0, vmax=1, alpha=0.7)
    for ax in axes[:, count:].ravel():
        ax.set_visible(False)
    figure.tight_layout()
    return save_figure(figure, path)


def _rectangle(x: float, y: float, w: float, h: float):  # noqa: ANN202 (a matplotlib artist)
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, edgecolor="lime", linewidth=1.5)


def aggregate(config: QueryAnalysisConfig, out: Path, metrics: dict[str, dict], missing: list[str]) -> list[Path]:
    record = metrics[PART]
    with np.load(part_dir(out, PART) / "detections.npz") as npz:
        data = {key: npz[key] for key in npz.files}
    grid = config.grid
    cells = [f"{i + 1}" for i in range(grid * grid)]
    written = [
        plot_heatmap(
            np.array(record["class_vs_query"]),
            [str(i) for i in record["obj_ids"]],
            "object id",
            "object queries vs detected classes",
            out / "class_vs_query.png",
        ),
        plot_heatmap(
            np.array(record["cell_vs_query"]),
            cells,
            f"image patch ({grid} x {grid}, row-major)",
            "object queries vs the image patch of the box centre",
            out / "patch_vs_query.png",
        ),
        plot_centres(data, out / "query_centres.png"),
    ]
    if len(data["example_image"]):
        written.append(plot_attention(data, record["obj_ids"], out / "attention.png"))
    report = out / "report.md"
    write_text_atomic(report, report_text(config, record, written))
    return [*written, report]


def report_text(config: QueryAnalysisConfig, record: dict, figures: list[Path]) -> str:
    unused = [f"Q{q + 1}" for q, n in enumerate(record["detections_per_query"]) if n == 0]
    lines = [
        "# Understanding object queries",
        "",
        f"Model {record['checkpoint']} on {record['images']} test images of {record['data_dir']}: "
        f"{record['detections']} detections at score >= {config.score_threshold:g} "
        f"({record['ground_truth_instances']} ground-truth instances). Heatmaps: column q is the distribution of "
        f"query q's detections over the detected classes / the {config.grid} x {config.grid} image patches of the "
        "box centre (the paper's Figs. clsid_q and patch_q).",
        "",
        *[f"![{p.stem}]({p.name})" for p in figures],
        "",
        f"Detections per query: {record['detections_per_query']}; queries without a detection: "
        f"{', '.join(unused) or 'none'}.",
        "",
        f"Mean largest share per query (1 = every detection of the query in one row): classes "
        f"{_fmt(record['class_concentration'])}, patches {_fmt(record['cell_concentration'])}. The paper: 'Except "
        "for queries 7 and 20, the correlation [with the classes] is weak. In contrast, the correlation between the "
        "object queries and the image patch of the detected object is stronger' (its queries 4, 9 and 10 detect "
        "nothing on the test set); its Fig. q_boxes: 'object queries specialize in detecting objects in specific "
        "regions of the image'.",
    ]
    if record["detections"] == 0:
        lines += ["", "No detection reached the score threshold: the heatmaps are empty (lower score_threshold)."]
    return "\n".join(lines) + "\n"


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


STUDY = Study(
    NAME, DESCRIPTION, QueryAnalysisConfig, parts, prepare, run_part, aggregate, consumes=(keypoint_ablation.STUDY,)
)
main = STUDY.main


if __name__ == "__main__":
    sys.exit(main())
