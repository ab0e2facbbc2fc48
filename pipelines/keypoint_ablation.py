"""Study: the keypoint representation and the pose recovery (the paper's Table "Ablation study on YCB-V").

    yolopose-study-keypoint-ablation run smoke --out runs/keypoint_ablation

One training per keypoint representation (parts `fps8`, `bb8`, `ibb32`: `model.keypoints`), each with the
paper's keypoint loss for it: l1 only for the box corners (BB-8) and the FPS points, l1 plus the cross-ratio loss
at the base config's weight for IBB-32 (PoseCriterion applies it to representations with IBB edges only; the CPU
recipe's weight is 0). Every checkpoint is evaluated on the same test frames three ways, from the same
predictions (yolopose.pose_recovery):
- `epnp`: OpenCV's RANSAC EPnP on the predicted 2D keypoints and the class's 3D keypoints gives R and t;
- `epnp_r_head_t`: EPnP's R with the translation head's t;
- `heads`: the model's own pose (RotEst for R, the translation head for t).
The paper's rows are FPS-8 + EPnP, BB-8 + EPnP, IBB-32 + EPnP, IBB-32 + EPnP for R with the head for t and IBB-32
+ heads for R and t; the metrics are the class means of ADD(-S) accuracy (< 0.1 d) and the AUC of ADD(-S) (0-10 cm)
under PoseCNN's protocol (yolopose.evaluate.pose_eval). A detection for which EPnP finds no pose has no pose: its
ground-truth instance is scored with the next detection of its object, or missed. Each method's evaluation is written
to `parts/REP/eval_METHOD/` (yolopose evaluate's files); its AUCs come with their 95 % bootstrap interval over the
test scenes (metrics.json `intervals`).

Data: `train_data` / `test_data` name shards (e.g. imported YCB-V); without them the CPU recipe's generator
(pipelines.recipe.RecipeData) renders training sequences and held-out sequences with another seed (of
`generated.test_frames_per_sequence` frames: many short sequences, so the intervals over them resolve differences).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from datagen.format.atomic import write_text_atomic
from datagen.format.objects import KeypointRepresentation
from pipelines.recipe import StudyRecipeData, generate_recipe_data
from pipelines.study import (
    Study,
    StudyConfig,
    dataset_dirs,
    new_figure,
    part_dir,
    prepare_datasets,
    run_step,
    save_figure,
    set_torch_threads,
    train_model,
    write_table,
)
from yolopose.config import load_train_config
from yolopose.evaluate.intervals import bounds_text, stored_bounds
from yolopose.pose_recovery import RansacConfig, detection_poses, with_poses

NAME = "keypoint_ablation"
DESCRIPTION = "one model per keypoint representation; EPnP / EPnP R + head t / heads: ADD(-S) and its AUC"
REPRESENTATION_TITLES = {"fps8": "FPS-8", "bb8": "BB-8", "ibb32": "IBB-32"}
METHOD_TITLES = {"epnp": "EPnP", "epnp_r_head_t": "EPnP for R; head for t", "heads": "heads for R and t"}
# The paper's Table tab:ablation (YCB-V): (representation, method, ADD(-S) accuracy, AUC of ADD(-S)). Its second
# row is named "handpicked + EPnP" in the table and "3D bounding box keypoints (BB)" in the text.
PAPER_ROWS = (
    ("fps8", "epnp", 31.4, 56.9),
    ("bb8", "epnp", 31.5, 55.7),
    ("ibb32", "epnp", 56.0, 74.7),
    ("ibb32", "epnp_r_head_t", 63.9, 82.3),
    ("ibb32", "heads", 65.0, 82.6),
)
METRICS = ("acc_add_s_01d", "auc_add_s", "auc_adds")


class GeneratedSets(StudyRecipeData):
    """The CPU recipe's generated scenes (pipelines.recipe) with the study's counts; the test uses seed + 1."""

    train_sequences: int = Field(40, gt=0)
    test_sequences: int = Field(4, gt=0)
    seed: int = Field(0, ge=0)
    workers: int = Field(1, gt=0)


class KeypointAblationConfig(StudyConfig):
    out: str = "runs/keypoint_ablation"
    base_config: str = Field("cpu", description="training config: a built-in name or a YAML path")
    train_overrides: list[str] = Field(default_factory=list, description="dotted.key=value for every training")
    representations: list[KeypointRepresentation] = Field(default_factory=lambda: ["fps8", "bb8", "ibb32"])
    train_data: Path | None = Field(None, description="training shards; None: generated")
    test_data: Path | None = Field(None, description="test shards; None: generated")
    generated: GeneratedSets = Field(default_factory=GeneratedSets)
    ransac: RansacConfig = Field(default_factory=RansacConfig)
    score_threshold: float = Field(0.5, ge=0, le=1, description="for the cardinality error only")
    eval_max_frames: int | None = Field(None, ge=1)
    eval_batch_size: int = Field(8, gt=0)
    eval_device: Literal["auto", "cpu", "cuda"] = "auto"
    torch_threads: int | None = Field(None, ge=1, description="torch CPU threads for training and evaluation")

    @field_validator("representations")
    @classmethod
    def _distinct(cls, value: list[str]) -> list[str]:
        if not value or len(set(value)) != len(value):
            raise ValueError(f"representations must be distinct and not empty, got {value}")
        return value


def parts(config: KeypointAblationConfig) -> list[str]:
    return list(config.representations)


def given_data(config: KeypointAblationConfig) -> dict[str, Path | None]:
    return {"train": config.train_data, "test": config.test_data}


def data_dirs(config: KeypointAblationConfig, out: Path) -> dict[str, Path]:
    return dataset_dirs(out, given_data(config))


def prepare(config: KeypointAblationConfig, out: Path) -> None:
    """Generate the data that is not given (resumable); every training sees the same frames."""
    gen = config.generated
    counts = {
        "train": (gen.train_sequences, gen.frames_per_sequence, gen.seed),
        "test": (gen.test_sequences, gen.test_frames, gen.seed + 1),
    }

    def generate(name: str, path: Path) -> dict:
        sequences, frames, seed = counts[name]
        recipe = gen.recipe(frames)
        generate_recipe_data(recipe, path, sequences, seed, workers=gen.workers, progress=False)
        return {"path": str(path), "sequences": sequences, "frames": sequences * frames}

    prepare_datasets(out, given_data(config), generate)


def training_overrides(config: KeypointAblationConfig, out: Path, representation: str) -> list[str]:
    train_dir = data_dirs(config, out)["train"]
    run_dir = part_dir(out, representation) / "run"
    # JSON is YAML: the list of sources goes in as one override value.
    return [
        *config.train_overrides,
        f"model.keypoints={representation}",
        f"data.sources={json.dumps([{'path': str(train_dir)}])}",
        "val=null",
        f"run.dir={run_dir}",
    ]


def evaluate_methods(
    config: KeypointAblationConfig, checkpoint: Path, test_dir: Path, out_dir: Path | None = None
) -> dict:
    """The three pose recoveries of one checkpoint on the test frames: class-mean metrics per method, with the 95 %
    intervals over the test scenes; each method's evaluation files in out_dir/eval_METHOD (None: none written)."""
    from yolopose.evaluate.evaluator import GroundTruth, model_on_data
    from yolopose.evaluate.inference import infer, per_image, target_keypoints_px
    from yolopose.evaluate.pose_eval import evaluate_poses, match_image
    from yolopose.runtime import select_device

    set_torch_threads(config.torch_threads)
    device = select_device(config.eval_device, 0)
    setup = model_on_data(
        checkpoint, test_dir, device, batch_size=config.eval_batch_size, max_frames=config.eval_max_frames
    )
    meta, representation = setup.model.meta, setup.config.model.keypoints
    ground_truth, detections = [], {method: [] for method in METHOD_TITLES}
    kp_errors, failures, candidates = [], 0, 0
    # Every query's prediction (threshold 0): PoseCNN's protocol scores the top detection of each object.
    for target, det in per_image(infer(setup.model, setup.loader, device)):
        labels = GroundTruth.of_target(target)
        ground_truth.append((det.scene_id, det.im_id, labels))
        poses = detection_poses(det, meta, representation, target["K"].numpy(), config.ransac)
        failures += int(np.isnan(poses["epnp"][0][:, 0, 0]).sum())
        candidates += len(det)
        for method, (R, t) in poses.items():
            detections[method].append(with_poses(det, R, t))
        gt_keypoints = target_keypoints_px(target)
        for k, d in enumerate(match_image(labels, det)):
            if d >= 0:
                kp_errors.append(float(np.linalg.norm(det.keypoints_2d[d] - gt_keypoints[k], axis=-1).mean()))
    methods = {}
    for method, dets in detections.items():
        evaluation = evaluate_poses(ground_truth, dets, meta, config.score_threshold)
        if out_dir is not None:
            evaluation.write(out_dir / f"eval_{method}")
        result = evaluation.to_json()
        methods[method] = {
            **{key: result["class_mean"][key] for key in METRICS},
            "pooled": {key: result["pooled"][key] for key in METRICS},
            "cardinality_error": result["cardinality_error"],
            "missed": result["n_missed"],
            "intervals": stored_bounds(result["intervals"]),
        }
    return {
        "representation": representation,
        "keypoints": int(meta.keypoints(representation).shape[1]),
        "test_images": len(ground_truth),
        "test_instances": sum(len(gt.obj_id) for _, _, gt in ground_truth),
        "test_scenes": len({scene_id for scene_id, _, _ in ground_truth}),
        "input_size_hw": list(setup.config.model.input_size),
        "median_keypoint_error_px": float(np.median(kp_errors)) if kp_errors else None,
        "epnp_failures": failures,
        "epnp_candidates": candidates,
        "methods": methods,
    }


def run_part(config: KeypointAblationConfig, out: Path, name: str) -> dict:
    directory = part_dir(out, name)

    def trained() -> dict:
        set_torch_threads(config.torch_threads)
        return train_model(config.base_config, training_overrides(config, out, name), name)

    record = run_step(directory / "trained.json", trained, f"training {name}")
    test_dir = data_dirs(config, out)["test"]
    evaluation = run_step(
        directory / "evaluated.json",
        lambda: evaluate_methods(config, Path(record["checkpoint"]), test_dir, directory),
        f"eval {name}",
    )
    return {**evaluation, "checkpoint": record["checkpoint"], "test_data": str(test_dir)}


COLUMNS = (
    ("method", "Method", ""),
    ("acc_add_s_01d", "ADD(-S)", ".1f"),
    ("auc_add_s", "AUC of ADD(-S)", ".1f"),
    ("auc_add_s_ci", "AUC of ADD(-S) 95% CI", ""),
    ("auc_adds", "AUC of ADD-S", ".1f"),
    ("auc_adds_ci", "AUC of ADD-S 95% CI", ""),
    ("median_keypoint_error_px", "median keypoint error [px]", ".1f"),
    ("paper_acc_add_s_01d", "paper ADD(-S)", ".1f"),
    ("paper_auc_add_s", "paper AUC of ADD(-S)", ".1f"),
)


def row_title(representation: str, method: str) -> str:
    return f"{REPRESENTATION_TITLES[representation]} + {METHOD_TITLES[method]}"


def table_rows(metrics: dict[str, dict]) -> list[dict]:
    """The paper's rows in its order, ours where the representation's part has finished (else '-')."""
    rows = []
    for representation, method, paper_acc, paper_auc in PAPER_ROWS:
        row = {"method": row_title(representation, method), "paper_acc_add_s_01d": paper_acc}
        row["paper_auc_add_s"] = paper_auc
        part = metrics.get(representation)
        if part is not None:
            result = part["methods"][method]
            row.update({key: result[key] for key in METRICS})
            intervals = result.get("intervals") or {}
            row.update({f"{key}_ci": bounds_text(intervals.get(key), 1) for key in ("auc_add_s", "auc_adds")})
            row["median_keypoint_error_px"] = part["median_keypoint_error_px"]
        rows.append(row)
    return rows


def plot(rows: list[dict], path: Path) -> Path:
    """Per paper row: ours and the paper's ADD(-S) accuracy and AUC of ADD(-S), side by side."""
    figure = new_figure(12, 4.5)
    axes = figure.subplots(1, 2, sharey=True)
    x = np.arange(len(rows))
    for ax, (key, title) in zip(axes, (("acc_add_s_01d", "ADD(-S) [%]"), ("auc_add_s", "AUC of ADD(-S)")), strict=True):
        ours = [np.nan if r.get(key) is None else r[key] for r in rows]
        paper = [r[f"paper_{key}"] for r in rows]
        for offset, values, label in ((-0.2, ours, "this run"), (0.2, paper, "paper (YCB-V)")):
            bars = ax.bar(x + offset, values, width=0.4, label=label)
            ax.bar_label(bars, fmt="%.1f", fontsize=7, padding=1)
        ax.set_xticks(x, [r["method"].replace(" + ", "\n+ ").replace("; ", ";\n") for r in rows], fontsize=7)
        ax.set(title=title, ylim=(0, 100))
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize="small", loc="upper left")
    figure.tight_layout()
    return save_figure(figure, path)


def aggregate(config: KeypointAblationConfig, out: Path, metrics: dict[str, dict], missing: list[str]) -> list[Path]:
    rows = table_rows(metrics)
    written = write_table(out, "table", rows, COLUMNS)
    written.append(plot(rows, out / "figure.png"))
    report = out / "report.md"
    write_text_atomic(report, report_text(config, metrics, missing, (out / "table.md").read_text(encoding="utf-8")))
    return [*written, report]


def comparison(metrics: dict[str, dict]) -> str:
    """The paper's two findings, checked on our numbers where the parts they need have finished."""
    lines = []
    epnp = {r: m["methods"]["epnp"]["auc_add_s"] for r, m in metrics.items()}
    if "ibb32" in epnp and len(epnp) > 1:
        best = max(epnp, key=epnp.get)
        values = ", ".join(f"{REPRESENTATION_TITLES[r]} {v:.1f}" for r, v in epnp.items())
        verdict = (
            "every representation gives the same"
            if len(set(epnp.values())) == 1
            else f"{REPRESENTATION_TITLES[best]} gives the best"
        )
        lines.append(f"With EPnP, {verdict} AUC of ADD(-S) ({values}); the paper: IBB best (74.7), FPS 56.9, BB 55.7.")
    if "ibb32" in metrics:
        ibb = metrics["ibb32"]["methods"]
        lines.append(
            f"IBB-32, AUC of ADD(-S): EPnP {ibb['epnp']['auc_add_s']:.1f}, EPnP R + head t "
            f"{ibb['epnp_r_head_t']['auc_add_s']:.1f}, heads {ibb['heads']['auc_add_s']:.1f} (the paper: 74.7, 82.3, "
            "82.6)."
        )
    errors = {r: m["median_keypoint_error_px"] for r, m in metrics.items() if m["median_keypoint_error_px"] is not None}
    if errors:
        lines.append(
            "Median keypoint error of the matched detections: "
            + ", ".join(f"{REPRESENTATION_TITLES[r]} {v:.1f} px" for r, v in errors.items())
            + f" (input {next(iter(metrics.values()))['input_size_hw']} h x w)."
        )
        if min(errors.values()) > 10:
            lines.append(
                "At keypoint errors this large no solver recovers a rotation, so the AUC comes from the translation "
                "and these rows measure the pipeline rather than the representations: the model underfits "
                "(docs/training.md, 'A CPU recipe that generalizes'); run the `paper` config on GPUs for the ablation."
            )
    return " ".join(lines) if lines else "No part has finished."


def cross_ratio_weight(config: KeypointAblationConfig) -> float:
    """The IBB-32 runs' cross-ratio weight (the CPU recipe sets 0: docs/training.md, "Overfit benchmark")."""
    return load_train_config(config.base_config, config.train_overrides).loss.cross_ratio_weight


def report_text(config: KeypointAblationConfig, metrics: dict[str, dict], missing: list[str], table: str) -> str:
    gen = config.generated
    data = (
        f"shards {config.train_data} (training) and {config.test_data} (test)"
        if config.train_data is not None and config.test_data is not None
        else f"generated sequences of the CPU recipe ({gen.train_sequences} training sequences of "
        f"{gen.frames_per_sequence} frames / {gen.test_sequences} held-out sequences of {gen.test_frames} frames, "
        f"{gen.width}x{gen.height}, objects {gen.objects} {gen.obj_ids or 'all'})"
    )
    first = next(iter(metrics.values()))
    scenes = f"{first['test_scenes']} " if "test_scenes" in first else ""  # parts evaluated before it was recorded
    lines = [
        "# Keypoint representation and pose recovery",
        "",
        f"Setting: one model per keypoint representation ({', '.join(config.representations)}) from "
        f"`{config.base_config}` with {config.train_overrides}, trained on {data}; l1 keypoint loss for BB-8 and "
        f"FPS-8, l1 + cross-ratio (weight {cross_ratio_weight(config):g}) for IBB-32. Each last.pt is evaluated on "
        f"the same {first['test_images']} test images ({first['test_instances']} instances) under PoseCNN's protocol: "
        f"EPnP = cv2.solvePnPRansac (SOLVEPNP_EPNP, {config.ransac.iterations} iterations, "
        f"{config.ransac.reprojection_error_px:g} px) on the predicted keypoints; ADD(-S) = class-mean accuracy at "
        "0.1 d, AUC of ADD(-S) over 0-10 cm (percent). 95% CI: the 95 % bootstrap interval of the AUC over the "
        f"{scenes}test scenes (whole sequences resampled, yolopose.evaluate.intervals; "
        "'-' with fewer than two scenes); each method's evaluation files are in parts/REP/eval_METHOD/.",
        "",
        "The paper (YOLOPose on YCB-V): FPS + EPnP 31.4 / 56.9, handpicked (BB) + EPnP 31.5 / 55.7, IBB + EPnP "
        "56.0 / 74.7, IBB + EPnP for R and head for t 63.9 / 82.3, IBB + heads 65.0 / 82.6 ('the IBB keypoints "
        "representation yields the best performance').",
        "",
        "![figure](figure.png)",
        "",
        table,
        comparison(metrics),
    ]
    failures = ", ".join(
        f"{REPRESENTATION_TITLES[r]} {m['epnp_failures']} of {m['epnp_candidates']}" for r, m in metrics.items()
    )
    lines.append(f"\nEPnP found no pose for {failures} predictions (all queries of every image).")
    if missing:
        lines.append(f"\nUnfinished parts (rows '-'): {', '.join(missing)}.")
    return "\n".join(lines) + "\n"


STUDY = Study(NAME, DESCRIPTION, KeypointAblationConfig, parts, prepare, run_part, aggregate)
main = STUDY.main


if __name__ == "__main__":
    sys.exit(main())
