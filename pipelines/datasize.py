"""Study: the dataset size-accuracy trade-off (the paper's Fig. "video_subset", Section "Dataset Size-Accuracy ...").

    yolopose-study-datasize run smoke --out runs/datasize

Nested training subsets of sequences (the paper: 16, 32, 48, 64, 80 of YCB-V's 80 training videos, each subset the
previous one plus 16 more), every subset supplemented with the same synthetic set; one model per subset, all tested
on the same held-out sequences: AUC of ADD-S and ADD(-S) (class means) and the cardinality error per subset, each
with its 95 % bootstrap interval over the test scenes (the evaluation's metrics.json `intervals`).

Data: `real_train` / `real_test` name imported BOP shards (`datagen import-bop`, scene_id = BOP scene = video);
without them the generator films each arrangement as a sequence (scene_id = sequence) with `generated.seed` for
training and another seed for the test sequences (`generated.test_frames_per_sequence` frames each: many short
sequences, so the intervals over them resolve differences). `synthetic` names shards of the synthetic supplement;
without it the generator renders single-frame arrangements (like PoseCNN's synthetic images) with a third seed. The
order in which sequences join the subsets is a seeded permutation, fixed in data/sequences.json, so the subsets are
nested.

Generated scenes are the CPU recipe's (pipelines.recipe.RecipeData: size, objects per scene, camera distance).
Parts: one per subset (`seqNNN`): train `base_config` (a built-in name or a path; the smoke config trains the CPU
recipe `cpu`) with `train_overrides`, then evaluate last.pt on the test shards.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from datagen.format.atomic import write_text_atomic
from datagen.format.shards import DatasetReader
from pipelines.recipe import StudyRecipeData, generate_recipe_data
from pipelines.study import (
    Study,
    StudyConfig,
    StudyError,
    dataset_dirs,
    new_figure,
    part_dir,
    prepare_datasets,
    read_json,
    run_step,
    save_figure,
    set_torch_threads,
    train_model,
    write_table,
)
from yolopose.evaluate.intervals import FIGURE_DIGITS, bounds_text, stored_bounds

NAME = "datasize"
UNDERFIT_GAP = 5.0  # AUC points: a model whose training-frame AUC is less than this above its held-out AUC underfits
DESCRIPTION = "one model per nested subset of training sequences (+ the same synthetic set): AUC and CE"
# The paper's figure (tex, fig:video_subset): YOLOPose A trained on 16 .. 80 YCB-V videos + all synthetic images.
PAPER = {
    "sequences": (16, 32, 48, 64, 80),
    "auc_adds": (83.5, 87.31, 87.32, 89.32, 91.2),
    "auc_add_s": (75.4, 79.4, 79.1, 80.4, 83.3),
    "cardinality_error": (0.23, 0.18, 0.12, 0.07, 0.04),
}


class GeneratedData(StudyRecipeData):
    """How the generator makes the data that is not given as shards: the CPU recipe's scenes (pipelines.recipe),
    with the study's counts and seeds."""

    train_sequences: int | None = Field(None, gt=0, description="the sequence pool; default: the largest subset")
    test_sequences: int = Field(12, gt=0)
    synthetic_images: int = Field(80, gt=0, description="single-frame arrangements")
    seed: int = Field(0, ge=0, description="training sequences; the test uses seed + 1, the synthetic set seed + 2")
    workers: int = Field(1, gt=0)


class DatasizeConfig(StudyConfig):
    out: str = "runs/datasize"
    base_config: str = Field("small", description="training config: a built-in name or a YAML path")
    train_overrides: list[str] = Field(default_factory=list, description="dotted.key=value for every training")
    subsets: list[int] = Field(default_factory=lambda: [16, 32, 48, 64, 80], min_length=1)
    sequence_order_seed: int = Field(0, ge=0, description="the permutation in which sequences join the subsets")
    real_train: Path | None = Field(None, description="imported BOP shards of the training sequences")
    real_test: Path | None = Field(None, description="imported BOP shards of the test sequences")
    synthetic: Path | None = Field(None, description="shards of the synthetic supplement")
    generated: GeneratedData = Field(default_factory=GeneratedData)
    synthetic_weight: float | None = Field(
        None, gt=0, lt=1, description="share of training draws from the synthetic set; None: uniform over all frames"
    )
    score_threshold: float = Field(0.5, ge=0, le=1)
    eval_max_frames: int | None = Field(None, ge=1)
    eval_device: Literal["auto", "cpu", "cuda"] = "auto"
    # On a shared 2-core machine one thread is several times faster than two (measured: 8x for small matrices).
    torch_threads: int | None = Field(None, ge=1, description="torch CPU threads for training and evaluation")

    @field_validator("subsets")
    @classmethod
    def _nested(cls, value: list[int]) -> list[int]:
        if min(value) < 1 or value != sorted(set(value)):
            raise ValueError(f"subsets must be positive and strictly ascending (nested), got {value}")
        return value

    @model_validator(mode="after")
    def _test_with_real_train(self) -> DatasizeConfig:
        if self.real_train is not None and self.real_test is None:
            raise ValueError("real_train needs real_test (the held-out sequences of the same dataset)")
        return self


def part_name(sequences: int) -> str:
    return f"seq{sequences:03d}"


def parts(config: DatasizeConfig) -> list[str]:
    return [part_name(n) for n in config.subsets]


def given_data(config: DatasizeConfig) -> dict[str, Path | None]:
    return {"train": config.real_train, "test": config.real_test, "synthetic": config.synthetic}


def data_dirs(config: DatasizeConfig, out: Path) -> dict[str, Path]:
    """Where each dataset is: the given shards, or the generated ones under out/data."""
    return dataset_dirs(out, given_data(config))


def _generate(config: DatasizeConfig, out_dir: Path, name: str) -> dict:
    gen = config.generated
    sequences, frames, seed = {
        "train": (gen.train_sequences or max(config.subsets), gen.frames_per_sequence, gen.seed),
        "test": (gen.test_sequences, gen.test_frames, gen.seed + 1),
        "synthetic": (gen.synthetic_images, 1, gen.seed + 2),
    }[name]
    recipe = gen.recipe(frames)
    # Resumes unfinished shards.
    generate_recipe_data(recipe, out_dir, sequences, seed, workers=gen.workers, progress=False)
    return {"path": str(out_dir), "sequences": sequences, "frames": sequences * frames, "seed": seed}


def prepare(config: DatasizeConfig, out: Path) -> None:
    """Generate what is not given, then fix the order in which the training sequences join the subsets."""
    dirs = prepare_datasets(out, given_data(config), lambda name, path: _generate(config, path, name))
    run_step(out / "data" / "sequences.json", lambda: _sequence_order(config, dirs["train"]), "sequence order")


def _sequence_order(config: DatasizeConfig, train_dir: Path) -> dict:
    pool = np.unique(DatasetReader(train_dir).scene_ids)
    if len(pool) < max(config.subsets):
        raise StudyError(f"{train_dir} has {len(pool)} sequences, the largest subset needs {max(config.subsets)}")
    order = np.random.default_rng(config.sequence_order_seed).permutation(pool)
    return {"train_dir": str(train_dir), "order": [int(s) for s in order]}


def training_overrides(config: DatasizeConfig, out: Path, sequences: int) -> list[str]:
    """The base config's overrides for one subset: its sequences plus the synthetic set, the run dir, no val."""
    dirs = data_dirs(config, out)
    scene_ids = read_json(out / "data" / "sequences.json")["order"][:sequences]
    train_scenes = DatasetReader(dirs["train"]).scene_ids
    real_frames = int(np.isin(train_scenes, scene_ids).sum())
    synthetic_frames = len(DatasetReader(dirs["synthetic"]))
    if config.synthetic_weight is None:  # every frame of the union equally likely, as training on the union
        weights = (real_frames, synthetic_frames)
    else:
        weights = (1.0 - config.synthetic_weight, config.synthetic_weight)
    sources = [
        {"path": str(dirs["train"]), "scene_ids": scene_ids, "weight": float(weights[0])},
        {"path": str(dirs["synthetic"]), "weight": float(weights[1])},
    ]
    run_dir = part_dir(out, part_name(sequences)) / "run"
    # JSON is YAML: the list of sources goes in as one override value.
    return [*config.train_overrides, f"data.sources={json.dumps(sources)}", "val=null", f"run.dir={run_dir}"]


def _train(config: DatasizeConfig, out: Path, sequences: int) -> dict:
    set_torch_threads(config.torch_threads)
    return train_model(config.base_config, training_overrides(config, out, sequences), part_name(sequences))


def _evaluate(
    config: DatasizeConfig, checkpoint: Path, data_dir: Path, out_dir: Path, scene_ids: list[int] | None = None
) -> dict:
    from yolopose.evaluate import evaluate_checkpoint

    set_torch_threads(config.torch_threads)
    result = evaluate_checkpoint(
        checkpoint,
        data_dir,
        out_dir,
        score_threshold=config.score_threshold,
        max_frames=config.eval_max_frames,
        scene_ids=scene_ids,
        device=config.eval_device,
    )
    return result.to_json()


def run_part(config: DatasizeConfig, out: Path, name: str) -> dict:
    sequences = next(n for n in config.subsets if part_name(n) == name)
    directory = part_dir(out, name)
    trained = run_step(directory / "trained.json", lambda: _train(config, out, sequences), f"training {name}")
    checkpoint, dirs = Path(trained["checkpoint"]), data_dirs(config, out)
    evaluation = run_step(
        directory / "evaluated.json",
        lambda: _evaluate(config, checkpoint, dirs["test"], directory / "eval"),
        f"eval {name}",
    )
    order = read_json(out / "data" / "sequences.json")["order"]
    # The smallest subset's sequences are in every subset's training set: scored on them, each model shows how well
    # it fits frames it trained on, beside how it generalizes (an underfit model scores both alike).
    seen = run_step(
        directory / "evaluated_seen.json",
        lambda: _evaluate(config, checkpoint, dirs["train"], directory / "eval_seen", order[: config.subsets[0]]),
        f"eval {name} on the first subset's training frames",
    )
    scene_ids = order[:sequences]
    return {
        "sequences": sequences,
        "scene_ids": scene_ids,
        "real_frames": int(np.isin(DatasetReader(dirs["train"]).scene_ids, scene_ids).sum()),
        "synthetic_frames": len(DatasetReader(dirs["synthetic"])),
        "auc_adds": evaluation["class_mean"]["auc_adds"],
        "auc_add_s": evaluation["class_mean"]["auc_add_s"],
        "cardinality_error": evaluation["cardinality_error"],
        "pooled_auc_adds": evaluation["pooled"]["auc_adds"],
        "pooled_auc_add_s": evaluation["pooled"]["auc_add_s"],
        "test_images": evaluation["n_images"],
        "test_instances": evaluation["n_instances"],
        "missed": evaluation["n_missed"],
        **interval_record(evaluation),
        "seen_auc_adds": seen["class_mean"]["auc_adds"],
        "seen_auc_add_s": seen["class_mean"]["auc_add_s"],
        "seen_cardinality_error": seen["cardinality_error"],
        "seen_images": seen["n_images"],
        "checkpoint": trained["checkpoint"],
    }


# The figures with a 95 % interval over the test scenes (yolopose.evaluate.intervals.FIGURES), by the table's titles.
FIGURES = {"auc_adds": "AUC ADD-S", "auc_add_s": "AUC ADD(-S)", "cardinality_error": "CE"}


def interval_record(evaluation: dict) -> dict:
    """The [low, high] of each of FIGURES from an evaluation's metrics.json `intervals` (None where it has none), the
    confidence and the number of test scenes they are over."""
    intervals = evaluation.get("intervals")
    if intervals is None:
        return {"test_scenes": None, "confidence": None, "intervals": None}
    bounds = stored_bounds(intervals)
    return {"test_scenes": intervals["scenes"], "confidence": intervals["confidence"], "intervals": bounds}


COLUMNS = (
    ("sequences", "training sequences", "d"),
    ("real_frames", "sequence frames", "d"),
    ("synthetic_frames", "synthetic frames", "d"),
    ("auc_adds", "AUC ADD-S", ".1f"),
    ("auc_adds_ci", "AUC ADD-S 95% CI", ""),
    ("auc_add_s", "AUC ADD(-S)", ".1f"),
    ("auc_add_s_ci", "AUC ADD(-S) 95% CI", ""),
    ("cardinality_error", "CE", ".2f"),
    ("cardinality_error_ci", "CE 95% CI", ""),
    ("seen_auc_adds", "seen AUC ADD-S", ".1f"),
    ("seen_auc_add_s", "seen AUC ADD(-S)", ".1f"),
    ("seen_cardinality_error", "seen CE", ".2f"),
    ("paper_sequences", "paper sequences", "d"),
    ("paper_auc_adds", "paper AUC ADD-S", ".1f"),
    ("paper_auc_add_s", "paper AUC ADD(-S)", ".1f"),
    ("paper_cardinality_error", "paper CE", ".2f"),
)


def table_rows(config: DatasizeConfig, metrics: dict[str, dict]) -> list[dict]:
    """One row per finished subset; the paper's row of the same rank beside it (the smoke scale keeps the ranks)."""
    rows = []
    for rank, n in enumerate(config.subsets):
        row = dict(metrics.get(part_name(n), {"sequences": n}))
        intervals = row.get("intervals") or {}
        row.update({f"{key}_ci": bounds_text(intervals.get(key), FIGURE_DIGITS[key]) for key in FIGURES})
        if len(config.subsets) == len(PAPER["sequences"]):
            row.update({f"paper_{key}": values[rank] for key, values in PAPER.items()})
        rows.append(row)
    return rows


def interval_errors(rows: list[dict], key: str, values: np.ndarray, scale: float) -> np.ndarray:
    """Matplotlib's yerr (2, n) of the 95 % intervals of `key` around `values` (zero where a row has none)."""
    bounds = [(r.get("intervals") or {}).get(key) or [None, None] for r in rows]
    low = np.array([np.nan if b[0] is None else b[0] * scale for b in bounds])
    high = np.array([np.nan if b[1] is None else b[1] * scale for b in bounds])
    return np.nan_to_num(np.stack([values - low, high - values]), nan=0.0)


def plot(rows: list[dict], path: Path) -> Path:
    """The paper's chart: per subset, bars of AUC ADD-S and AUC ADD(-S) in [0, 1] and the cardinality error, with
    this run's 95 % intervals over the test scenes as error bars."""
    figure = new_figure(12, 4.5)
    axes = figure.subplots(1, 2, sharey=True)
    # The paper's axis ends at 1.1; a cardinality error above 1 (an untrained detector) widens it.
    highest = [r["cardinality_error"] for r in rows if r.get("cardinality_error") is not None]
    highest += [b[1] for r in rows if (b := (r.get("intervals") or {}).get("cardinality_error")) and b[1] is not None]
    top = max([1.1] + [1.15 * value for value in highest])
    series = (("auc_adds", "AUC of ADD-S", 0.01), ("auc_add_s", "AUC of ADD-(S)", 0.01), ("cardinality_error", "CE", 1))
    panels = [("this run", "")]
    if "paper_sequences" in rows[0]:
        panels.append(("paper (YOLOPose A, YCB-V)", "paper_"))
    for ax, (title, prefix) in zip(axes, panels, strict=False):
        x = np.arange(len(rows))
        for k, (key, label, scale) in enumerate(series):
            values = np.array([np.nan if r.get(prefix + key) is None else r[prefix + key] * scale for r in rows])
            errors = None if prefix else interval_errors(rows, key, values, scale)
            bars = ax.bar(x + (k - 1) * 0.27, values, width=0.27, label=label, yerr=errors, capsize=2)
            ax.bar_label(bars, fmt="%.2f", fontsize=7, padding=1)
        ax.set_xticks(x, [str(r[prefix + "sequences"]) for r in rows])
        ax.set(title=title, xlabel="# training video sequences", ylim=(0, top))
        ax.legend(fontsize="small", loc="upper left", ncols=3)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("AUC & cardinality error")
    if len(panels) == 1:
        axes[1].set_visible(False)
    figure.tight_layout()
    return save_figure(figure, path)


def aggregate(config: DatasizeConfig, out: Path, metrics: dict[str, dict], missing: list[str]) -> list[Path]:
    rows = table_rows(config, metrics)
    columns = COLUMNS if "paper_sequences" in rows[0] else COLUMNS[:9]
    written = write_table(out, "table", rows, columns)
    written.append(plot(rows, out / "figure.png"))
    report = out / "report.md"
    write_text_atomic(report, report_text(config, rows, missing, (out / "table.md").read_text(encoding="utf-8")))
    return [*written, report]


def report_text(config: DatasizeConfig, rows: list[dict], missing: list[str], table: str) -> str:
    gen = config.generated
    source = (
        f"imported sequences {config.real_train}, tested on {config.real_test}"
        if config.real_train is not None
        else f"generated sequences ({gen.frames_per_sequence} frames each, {gen.width}x{gen.height}, objects "
        f"{gen.objects} {gen.obj_ids or 'all'}), tested on {gen.test_sequences} held-out generated sequences of "
        f"{gen.test_frames} frames"
    )
    synthetic = str(config.synthetic) if config.synthetic is not None else f"{gen.synthetic_images} generated images"
    mix = "uniform over all frames" if config.synthetic_weight is None else f"{config.synthetic_weight:g} synthetic"
    lines = [
        "# Dataset size-accuracy trade-off",
        "",
        f"Setting: nested subsets of {config.subsets} training sequences ({source}), each supplemented with the same "
        f"synthetic set ({synthetic}; draws {mix}); one model per subset from `{config.base_config}` with "
        f"{config.train_overrides}; evaluated on last.pt at score threshold {config.score_threshold:g}. AUC: class "
        "means over the test objects (percent in the table, [0, 1] in the figure); CE: mean |#GT - #detections| per "
        "image. 95% CI: the 95 % bootstrap interval of the held-out figure over the test scenes (whole sequences "
        "resampled, yolopose.evaluate.intervals; '-' with fewer than two scenes).",
        "",
        "The paper (YOLOPose A, YCB-V, 16..80 of the 80 training videos + 80k synthetic images): AUC ADD-S / ADD(-S) "
        "83.5 / 75.4 with 16 videos and 91.2 / 83.3 with all 80; cardinality error 0.23 against 0.04 ('the need "
        "for large datasets with a wide range of scene configurations').",
        "",
        "![figure](figure.png)",
        "",
        table,
        comparison(rows),
    ]
    if missing:
        lines.append(f"\nUnfinished parts (not in the figure): {', '.join(missing)}.")
    return "\n".join(lines) + "\n"


def comparison(rows: list[dict]) -> str:
    done = [r for r in rows if r.get("auc_adds") is not None]
    if len(done) < 2:
        return "Fewer than two subsets have finished: no trend yet."
    first, last = done[0], done[-1]
    change = {k: last[k] - first[k] for k in ("auc_adds", "auc_add_s", "cardinality_error")}
    steps = [b["auc_add_s"] - a["auc_add_s"] for a, b in zip(done[:-1], done[1:], strict=True)]
    trend = (
        "is the same for every subset"
        if not any(steps)
        else "rises with every added subset"
        if all(d > 0 for d in steps)
        else "does not rise with every added subset"
    )
    text = (
        f"From {first['sequences']} to {last['sequences']} sequences: AUC ADD-S {change['auc_adds']:+.1f}, "
        f"AUC ADD(-S) {change['auc_add_s']:+.1f}, CE {change['cardinality_error']:+.2f} (the paper from 16 to 80: "
        f"+7.7, +7.9, -0.19); AUC ADD(-S) {trend}."
    )
    text += interval_comparison(first, last)
    text += fit_diagnosis(done)
    undetected = [str(r["sequences"]) for r in done if r["missed"] == r["test_instances"]]
    if undetected:
        text += (
            f" The models of {', '.join(undetected)} sequences detected no test instance at the score threshold: "
            "their recipe has not learnt to detect yet (train longer, or switch base_config to a recipe that "
            "generalizes), so these rows measure the pipeline, not the trade-off."
        )
    return text


def interval_comparison(first: dict, last: dict) -> str:
    """Whether the last subset's interval lies above (or below) the first's, per figure: a change beyond the
    scene-to-scene spread of the held-out set, or one within it."""
    if first.get("intervals") is None or last.get("intervals") is None:
        return ""
    verdicts = []
    for key, title in FIGURES.items():
        before, after = first["intervals"][key], last["intervals"][key]
        if None in (*before, *after):
            verdicts.append(f"{title} has no interval (one test scene)")
            continue
        if after[0] > before[1]:
            verdict = "rises beyond its intervals"
        elif after[1] < before[0]:
            verdict = "falls beyond its intervals"
        else:
            verdict = "stays within its intervals (they overlap)"
        cells = (bounds_text(bounds, FIGURE_DIGITS[key]) for bounds in (before, after))
        verdicts.append(f"{title} {' to '.join(cells)}: the curve {verdict}")
    return (
        f" {first['confidence']:.0%} intervals over the {last['test_scenes']} test scenes, from {first['sequences']} "
        f"to {last['sequences']} sequences: {'; '.join(verdicts)}."
    )


def fit_diagnosis(rows: list[dict]) -> str:
    """Why the curve looks as it does: each model on frames it trained on (the first subset's) against held-out."""
    rows = [r for r in rows if r.get("seen_auc_adds") is not None]
    if not rows:
        return ""
    gaps = [r["seen_auc_adds"] - r["auc_adds"] for r in rows]
    seen = ", ".join(f"{r['seen_auc_adds']:.1f}" for r in rows)
    text = (
        f" On the first subset's {rows[0]['seen_images']} training frames, which every model trained on, AUC ADD-S "
        f"is {seen} (held-out minus that: {', '.join(f'{-g:+.1f}' for g in gaps)})."
    )
    if max(gaps) < UNDERFIT_GAP:
        return text + (
            " No model scores its own training frames clearly better than unseen ones: the models underfit, so at "
            "this training length more data cannot show; train longer per subset."
        )
    return text + (
        " The smaller subsets fit their frames better than they generalize; the gap shows how much the models "
        "memorise instead of generalize at each data size."
    )


STUDY = Study(NAME, DESCRIPTION, DatasizeConfig, parts, prepare, run_part, aggregate)
main = STUDY.main


if __name__ == "__main__":
    sys.exit(main())
