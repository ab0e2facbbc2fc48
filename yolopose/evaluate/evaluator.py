"""Run a trained model over shards: AUC ADD-S / ADD(-S) tables, cardinality error, ms/frame and a BOP19 results CSV.

`evaluate_model` scores a model on an evaluation loader (every process its share under torch.distributed, through
the one inference loop, yolopose.evaluate.inference): the training loop's periodic validation calls it;
`evaluate_checkpoint` is the `yolopose evaluate CKPT DATA_DIR --out DIR` command. Both score the batches of that loop
(`evaluate_batches`; `evaluate_inference` for a checkpoint, with its files), which a caller that reads more of the
same pass hands in itself (yolopose.evaluate.diagnose). Evaluation is the lower layer: it never imports yolopose.train.
Outputs (docs/training.md): table.md, table.csv, metrics.json, accuracy_curve.png (yolopose.evaluate.pose_eval) and
the BOP19 CSV `yolopose_DATASET-SPLIT.csv`, the name bop_toolkit's parser reads (yolopose.evaluate.bop_results).
`evaluate_results_csv` scores any method's BOP19 CSV against shards the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from datagen.format.objects import ObjectSetMeta, check_object_set
from datagen.format.shards import DatasetReader
from yolopose.checkpoint import load_trained_model
from yolopose.config import TrainConfig
from yolopose.data.dataset import DataConfig, SourceConfig, build_loader, select_frames
from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_results import (
    BopResultsError,
    detections_by_image,
    read_bop_results_rows,
    rows_of_data,
    write_bop_results_csv,
)
from yolopose.evaluate.bop_scores import BopScoring
from yolopose.evaluate.inference import TIMING_WARMUP_BATCHES, InferenceBatch, infer, per_image
from yolopose.evaluate.pose_eval import PoseEvalResult, evaluate_poses
from yolopose.model.detector import YOLOPose
from yolopose.progress import progress_over
from yolopose.runtime import amp_dtype, select_device

# bop_toolkit reads METHOD_DATASET-SPLIT.csv (no "_" in METHOD); shards of other origin are named as a test split.
BOP_METHOD = "yolopose"


@dataclass(frozen=True)
class GroundTruth:
    """The labels evaluation reads (yolopose.evaluate.pose_eval.PoseLabels) of one image, as served by the loader."""

    obj_id: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def of_target(cls, target: dict[str, torch.Tensor]) -> GroundTruth:
        return cls(target["obj_id"].numpy(), target["R"].numpy(), target["t"].numpy())


def collect_predictions(
    batches: Iterable[InferenceBatch],
) -> tuple[list[tuple[int, int, GroundTruth]], list[ImageDetections]]:
    """Ground truth and detections (every score) of every image of the batches of `infer` over an evaluation loader."""
    ground_truth, detections = [], []
    for target, det in per_image(batches):
        ground_truth.append((det.scene_id, det.im_id, GroundTruth.of_target(target)))
        detections.append(det)
    return ground_truth, detections


@dataclass(frozen=True)
class Evaluation:
    """The scores of an evaluation and the detections they were computed from (all thresholds kept)."""

    result: PoseEvalResult
    detections: list[ImageDetections]


def evaluate_model(
    model: YOLOPose,
    loader: Iterable,
    meta: ObjectSetMeta,
    device: torch.device,
    *,
    score_threshold: float,
    amp_dtype: torch.dtype | None = None,
) -> Evaluation | None:
    """Score `model` on an evaluation loader: evaluate_batches of its pass through `infer`."""
    batches = infer(model, loader, device, amp_dtype=amp_dtype)
    return evaluate_batches(batches, meta, score_threshold=score_threshold)


def evaluate_batches(
    batches: Iterable[InferenceBatch], meta: ObjectSetMeta, *, score_threshold: float
) -> Evaluation | None:
    """Score the batches of `infer` over an evaluation loader: every process its share, rank 0 all of them.

    Returns the evaluation on rank 0 (or without torch.distributed) and None on the other ranks.
    """
    part = collect_predictions(batches)
    parts = [part]
    if dist.is_initialized() and dist.get_world_size() > 1:
        parts = [None] * dist.get_world_size()
        dist.all_gather_object(parts, part)
        if dist.get_rank() != 0:
            return None
    ground_truth = [gt for gts, _ in parts for gt in gts]
    detections = [det for _, dets in parts for det in dets]
    return Evaluation(evaluate_poses(ground_truth, detections, meta, score_threshold), detections)


def evaluation_data_config(
    data_dir: str | Path,
    max_frames: int | None = None,
    scene_ids: list[int] | None = None,
    verify_checksums: bool = True,
) -> DataConfig:
    """One dataset directory (its `scene_ids` only, when given), every instance kept, no augmentation; its shards'
    checksums verified unless `verify_checksums` is False (not the training's setting)."""
    return DataConfig(
        sources=[SourceConfig(path=Path(data_dir), max_frames=max_frames, scene_ids=scene_ids)],
        keep_all_instances=True,
        augment={"enabled": False},
        verify_checksums=verify_checksums,
    )


@dataclass(frozen=True)
class ModelOnData:
    """A checkpoint's model (eval mode, on `device`) and training config, and an evaluation loader over data of its
    objects."""

    model: YOLOPose
    config: TrainConfig
    loader: DataLoader
    device: torch.device

    def inference(self) -> Iterator[InferenceBatch]:
        """The model's pass over the loader through `infer`, in the run's precision (AMP on CUDA if it trained so)."""
        run = self.config.run
        dtype = amp_dtype(self.device, run.amp, run.amp_dtype)
        return infer(self.model, self.loader, self.device, amp_dtype=dtype)


def model_on_data(
    checkpoint: str | Path,
    data_dir: str | Path,
    device: torch.device,
    *,
    batch_size: int = 1,
    workers: int = 0,
    max_frames: int | None = None,
    scene_ids: list[int] | None = None,
    verify_checksums: bool = True,
) -> ModelOnData:
    """The checkpoint's model on `device` and an evaluation loader over data_dir; data of other objects is refused."""
    model, config, meta = load_trained_model(checkpoint, device)
    data = evaluation_data_config(data_dir, max_frames, scene_ids, verify_checksums)
    loader = evaluation_loader(config, data, batch_size=batch_size, workers=workers)
    check_object_set(loader.dataset.objects, meta, str(data_dir))
    return ModelOnData(model, config, loader, device)


def evaluate_checkpoint(
    checkpoint: str | Path,
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    batch_size: int = 1,
    workers: int = 0,
    score_threshold: float = 0.5,
    max_frames: int | None = None,
    scene_ids: list[int] | None = None,
    device: str = "auto",
    verify_checksums: bool = True,
    bop: BopScoring | None = None,
) -> PoseEvalResult:
    """Evaluate a checkpoint on a dataset directory and write the tables, curves and BOP CSV into out_dir (with
    `bop`, BOP's AR too: yolopose.evaluate.bop_scores).

    Everything is checked (checkpoint, data, object set) before out_dir is created, so bad input writes nothing.
    """
    setup = model_on_data(
        checkpoint,
        data_dir,
        select_device(device, 0),
        batch_size=batch_size,
        workers=workers,
        max_frames=max_frames,
        scene_ids=scene_ids,
        verify_checksums=verify_checksums,
    )
    batches = progress_over(setup.inference(), len(setup.loader), "evaluate: batches")
    return evaluate_inference(batches, setup, out_dir, score_threshold=score_threshold, bop=bop)


def evaluate_inference(
    batches: Iterable[InferenceBatch],
    setup: ModelOnData,
    out_dir: str | Path | None,
    *,
    score_threshold: float,
    bop: BopScoring | None = None,
) -> PoseEvalResult:
    """Score the batches of `setup.inference()` and write evaluate_checkpoint's tables, curves and BOP CSV into
    out_dir (None: score only). A caller that needs more of the same pass (yolopose.evaluate.diagnose) hands its
    batches."""
    objects = setup.loader.dataset.objects
    # ADD / ADD-S use the data's points (the toolbox's points.xyz where the data carries them), same ids and order.
    scoring = dataclasses.replace(setup.model.meta, metric_points=objects.metric_points)
    evaluation = evaluate_batches(batches, scoring, score_threshold=score_threshold)
    assert evaluation is not None  # one process: rank 0
    if out_dir is not None:
        out_dir = Path(out_dir)
        evaluation.result.write(out_dir)
        csv_path = out_dir / bop_results_name(setup.loader.dataset.datasets[0].reader)
        # Every detection the AUCs scored (all scores): `yolopose evaluate CSV` gives this evaluation's table.
        write_bop_results_csv(csv_path, evaluation.detections)
    if bop is not None:  # BOP's AR from the same detections (every score: each target keeps its top estimates)
        source = setup.loader.dataset.datasets[0]
        bop.score(source.reader, source.frames, evaluation.detections, out_dir)
    return evaluation.result


def bop_results_name(reader: DatasetReader) -> str:
    """`yolopose_ycbv-test.csv` for shards imported from BOP's ycbv/test, `yolopose_synth-test.csv` otherwise.

    The dataset name is the one the import recorded in the shards' source (`bop:NAME/SPLIT`, import-bop's
    `--bop-dataset`, by default the root folder's name), not the folder the shards are in."""
    source = str(reader.shard_attributes(0)["source"])
    dataset, _, split = source.removeprefix("bop:").partition("/")
    if not source.startswith("bop:") or not dataset or not split:
        dataset, split = "synth", "test"
    return f"{BOP_METHOD}_{dataset.replace('_', '-')}-{split.replace('_', '')}.csv"


def evaluate_results_csv(
    results_csv: str | Path,
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    score_threshold: float = 0.5,
    max_frames: int | None = None,
    ignore_unknown_rows: bool = False,
    report: Callable[[str], None] | None = None,
    verify_checksums: bool = True,
    bop: BopScoring | None = None,
) -> PoseEvalResult:
    """Score any method's BOP19 results CSV (poses in mm) against a dataset of shards: the same tables and curve
    (with `bop`, BOP's AR too).

    The ground truth is every instance of the selected frames (invisible ones included), the object set the data's.
    Rows of images or objects that are not in the data are an error naming the line; with `ignore_unknown_rows` they
    are dropped and `report` gets one line counting them. A CSV without a row for any selected frame is an error.
    """
    rows = read_bop_results_rows(results_csv)
    reader = DatasetReader(Path(data_dir), verify_checksums=verify_checksums)
    images = set(zip(reader.scene_ids.tolist(), reader.im_ids.tolist(), strict=True))
    rows, ignored = rows_of_data(
        rows, images, set(reader.objects.obj_ids.tolist()), data_dir, ignore_unknown=ignore_unknown_rows
    )
    if ignored is not None and report is not None:
        report(f"{results_csv}: {ignored}")
    frames = select_frames(np.asarray(reader.scene_ids), SourceConfig(path=Path(data_dir), max_frames=max_frames))
    ground_truth = []
    for frame in frames:
        scene_id, im_id, _, labels = reader.labels(int(frame))
        ground_truth.append((scene_id, im_id, GroundTruth(labels.obj_id, labels.R, labels.t)))
    if not {row.image for row in rows} & {(scene_id, im_id) for scene_id, im_id, _ in ground_truth}:
        raise BopResultsError(f"{results_csv}: no row is of one of the {len(frames)} evaluated frames of {data_dir}")
    detections = detections_by_image(rows)
    result = evaluate_poses(ground_truth, detections, reader.objects, score_threshold)
    result.write(Path(out_dir))
    if bop is not None:
        bop.score(reader, frames, detections, out_dir)
    return result


def evaluation_loader(
    config: TrainConfig,
    data: DataConfig,
    *,
    batch_size: int,
    workers: int,
    rank: int = 0,
    world_size: int = 1,
) -> DataLoader:
    """The evaluation data of a run (the trainer's val.data, evaluate's evaluation_data_config): every selected frame
    once, unaugmented, at the model's input size and keypoints, with every instance in the ground truth, invisible
    ones included (docs/evaluation.md)."""
    return build_loader(
        data.model_copy(update={"keep_all_instances": True}),
        input_size=config.model.input_size,
        keypoints=config.model.keypoints,
        batch_size=batch_size,
        workers=workers,
        rank=rank,
        world_size=world_size,
        train=False,
    )


def summary_line(result: PoseEvalResult) -> str:
    """One line for logs and the CLI: the paper's MEAN row plus cardinality and timing."""
    mean = result.class_mean
    timing = (
        f"{result.time_ms_mean:.1f} ms/frame"
        if np.isfinite(result.time_ms_mean)
        else f"ms/frame not measured (the first {TIMING_WARMUP_BATCHES} batches are timing warm-up)"
    )
    return (
        f"AUC ADD-S {mean['auc_adds']:.1f}  AUC ADD(-S) {mean['auc_add_s']:.1f}  "
        f"(class mean over {int(np.sum(result.n_instances > 0))} objects, {result.n_images} images)  "
        f"cardinality error {result.cardinality_error:.2f}  {timing}"
    )
