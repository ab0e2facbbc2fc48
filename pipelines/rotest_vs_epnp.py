"""Study: rotation from the same IBB-32 keypoints by RotEst and by OpenCV EPnP, against the keypoint error.

The paper's Fig. "epnp_rotest_comp" (Section "Effectiveness of RotEst"): the mean l2 keypoint error of each
prediction is put into 2 px bins up to 20 px (and one bin beyond), and per bin the AUC of ADD and of ADD-S is
computed for both ways of recovering the rotation; non-symmetric objects only.

    yolopose-study-rotest-vs-epnp run smoke --out runs/rotest_vs_epnp

Two parts, each optional in the config:
- `controlled`: random poses of the real YCB-V meshes seen by the YCB-V camera, ground-truth IBB-32 keypoints plus
  Gaussian noise and outliers whose scale grows with a per-instance noise level; a RotEst (the model's module, fed as
  the model feeds it: keypoints normalised by the image size, here with the class one-hot as variant C adds class
  probabilities) is trained on such keypoints, then both methods see the same held-out keypoints. Both use the
  ground-truth translation, so the comparison isolates rotation.
- `model`: a trained checkpoint's predictions on test shards, matched to the ground truth as evaluation matches them;
  RotEst is the model's own rotation with its translation head, EPnP runs on the same predicted keypoints with its
  own translation (as a user would run it), and "EPnP R + head t" isolates the rotation again.
EPnP is `cv2.solvePnPRansac(..., flags=cv2.SOLVEPNP_EPNP)` with OpenCV's default RANSAC parameters unless configured.

Longer than ~500 lines because the two parts share one config, one binning and one report; pose recovery
itself is yolopose.pose_recovery's.
"""

from __future__ import annotations

import io
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, ValidationInfo, field_validator, model_validator
from scipy.spatial.transform import Rotation

from datagen.format.atomic import write_bytes_atomic, write_text_atomic
from datagen.format.camera import Camera
from datagen.format.config import StrictConfig
from datagen.format.geometry import project_points
from datagen.format.objects import POSECNN_SYMMETRIC_IDS, ObjectSetMeta
from pipelines.study import (
    PartSkipped,
    Study,
    StudyConfig,
    log,
    new_figure,
    part_dir,
    run_step,
    save_figure,
    write_npz,
    write_table,
)
from yolopose.evaluate.evaluator import GroundTruth, model_on_data
from yolopose.evaluate.inference import infer, per_image, target_keypoints_px
from yolopose.evaluate.metrics import add_errors, adds_errors, auc
from yolopose.evaluate.pose_eval import match_image
from yolopose.model.losses import point_matching_loss
from yolopose.model.rotest import RotEst
from yolopose.pose_recovery import RansacConfig, epnp_poses, method_poses
from yolopose.runtime import select_device

NAME = "rotest_vs_epnp"
DESCRIPTION = "RotEst vs OpenCV EPnP on the same IBB-32 keypoints, by keypoint error (the paper's ablation figure)"
PAPER_BINS = ("0-2", "2-4", "4-6", "6-8", "8-10", "10-12", "12-14", "14-16", "16-18", "18-20", ">20")
# The paper's figure (tex, fig:epnp_rotest_comp): AUC per keypoint-error bin, YOLOPose on YCB-V test.
PAPER_AUC = {
    "epnp_add": (92.6, 88.4, 85.2, 82.9, 77.3, 74.2, 72.1, 59.9, 54.9, 67.9, 26.3),
    "epnp_adds": (96.1, 94.3, 92.8, 91.0, 87.4, 86.3, 84.3, 74.9, 71.3, 78.0, 43.4),
    "rotest_add": (92.9, 87.5, 84.7, 85.1, 83.2, 83.1, 82.7, 78.1, 69.1, 82.4, 58.4),
    "rotest_adds": (96.1, 93.8, 92.2, 92.6, 91.8, 91.4, 91.1, 89.4, 84.9, 91.6, 92.0),
}
METHOD_TITLES = {"rotest": "RotEst", "epnp": "EPnP", "epnp_own_t": "EPnP, own t", "epnp_r_head_t": "EPnP R + head t"}


class NoiseConfig(StrictConfig):
    """Keypoint corruption at a noise level s drawn uniformly from [0, 1] per instance."""

    sigma_max_px: float = Field(16.0, ge=0, description="Gaussian noise of every keypoint: sigma = s * this")
    outlier_fraction_max: float = Field(0.3, ge=0, le=1, description="a keypoint is an outlier with p = s * this")
    outlier_radius_max_px: float = Field(80.0, ge=0, description="outliers move uniformly in a disk of s * this")
    # Errors of a network are not independent per keypoint: a wrong box shape moves many of them together.
    affine_max: float = Field(
        0.0, ge=0, description="a random 2D distortion I + s * this * N(0, 1) (2x2) of all keypoints about their mean"
    )


class RotEstTrainConfig(StrictConfig):
    """The RotEst of the controlled part and its training on freshly sampled noisy keypoints (no epochs)."""

    hidden_dim: int = Field(512, gt=0)
    layers: int = Field(4, ge=1)
    dropout: float = Field(0.0, ge=0, lt=1)
    class_one_hot: bool = Field(True, description="append the class one-hot to the keypoints (as variant C)")
    steps: int = Field(3000, gt=0)
    batch_size: int = Field(512, gt=0)
    lr: float = Field(1e-3, gt=0)
    loss_points: int = Field(256, gt=0, description="model points per object in the PLoss")
    # One thread is several times faster than two on a shared 2-core machine (small matrices, busy cores).
    threads: int | None = Field(None, ge=1, description="torch CPU threads; None: torch's default")


class ControlledConfig(StrictConfig):
    obj_ids: list[int] | None = Field(None, description="default: the non-symmetric objects of models_dir")
    camera: Camera = Field(default_factory=Camera)
    depth_m: tuple[float, float] = (0.5, 1.3)
    centre_margin: float = Field(0.1, ge=0, lt=0.5, description="object centres project inside this margin")
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    rotest: RotEstTrainConfig = Field(default_factory=RotEstTrainConfig)
    test_samples: int = Field(6000, gt=0)
    seed: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _depths(self) -> ControlledConfig:
        if not 0 < self.depth_m[0] <= self.depth_m[1]:
            raise ValueError(f"depth_m must be 0 < near <= far, got {self.depth_m}")
        if self.obj_ids is not None and set(self.obj_ids) & set(POSECNN_SYMMETRIC_IDS):
            raise ValueError(f"obj_ids must be non-symmetric (symmetric: {list(POSECNN_SYMMETRIC_IDS)})")
        return self


class ModelSourceConfig(StrictConfig):
    """A trained checkpoint and test shards (e.g. imported YCB-V test sequences)."""

    checkpoint: Path
    data_dir: Path
    score_threshold: float = Field(0.5, ge=0, le=1)
    max_frames: int | None = Field(None, ge=1)
    batch_size: int = Field(8, gt=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"


class RotEstVsEpnpConfig(StudyConfig):
    out: str = "runs/rotest_vs_epnp"
    bin_px: float = Field(2.0, gt=0)
    max_binned_px: float = Field(20.0, gt=0, description="errors beyond go into one last bin")
    ransac: RansacConfig = Field(default_factory=RansacConfig)
    controlled: ControlledConfig | None = None
    model: ModelSourceConfig | None = None
    # After `controlled`, so that its check sees whether the controlled part is configured.
    models_dir: Path | None = Field(
        None, validate_default=True, description="the BOP models folder of the objects (models_info.json, obj_*.ply)"
    )

    @field_validator("models_dir")
    @classmethod
    def _models_for_controlled(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None and info.data.get("controlled") is not None:
            raise ValueError(
                "required by the controlled part: give models_dir=/path/to/ycbv/models (the BOP models folder: "
                "models_info.json and obj_*.ply)"
            )
        return value

    @model_validator(mode="after")
    def _a_source(self) -> RotEstVsEpnpConfig:
        if self.controlled is None and self.model is None:
            raise ValueError("configure at least one of `controlled` and `model`")
        return self


# ---- shared by both parts: pose errors, bins ----


def pose_errors(
    classes: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    model_points: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """ADD and ADD-S (n,) in metres; inf where the pose is missing (NaN), which the AUC counts as a failure."""
    add, adds = np.full(len(classes), np.inf), np.full(len(classes), np.inf)
    valid = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
    for c in np.unique(classes):
        rows = np.flatnonzero((classes == c) & valid)
        if len(rows):
            pose = (R_gt[rows], t_gt[rows], R[rows], t[rows], model_points[c])
            add[rows], adds[rows] = add_errors(*pose), adds_errors(*pose)
    return add, adds


def bin_labels(bin_px: float, max_px: float) -> list[str]:
    edges = np.arange(0.0, max_px + 1e-9, bin_px)
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)] + [f">{max_px:g}"]


def bin_index(kp_error_px: np.ndarray, bin_px: float, max_px: float) -> np.ndarray:
    """The bin of each error: floor(error / bin_px) below max_px, the last bin at and beyond."""
    last = len(bin_labels(bin_px, max_px)) - 1
    return np.minimum(np.floor(kp_error_px / bin_px).astype(np.int64), last)


def binned_auc(
    kp_error_px: np.ndarray, errors: dict[str, np.ndarray], bin_px: float, max_px: float
) -> list[dict[str, float | int | str | None]]:
    """Per bin (and 'all'): instance count and the AUC (percent) of every `errors` entry (key -> (n,) metres)."""
    labels = bin_labels(bin_px, max_px)
    index = bin_index(kp_error_px, bin_px, max_px)
    rows: list[dict[str, float | int | str | None]] = []
    for b, label in [*enumerate(labels), (-1, "all")]:
        mask = index == b if b >= 0 else np.ones(len(index), bool)
        row: dict[str, float | int | str | None] = {"bin": label, "count": int(mask.sum())}
        for key, values in errors.items():
            row[key] = round(auc(values[mask]), 3) if mask.any() else None
        rows.append(row)
    return rows


def method_errors(
    classes: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    model_points: np.ndarray,
) -> dict[str, np.ndarray]:
    """'{method}_add' and '{method}_adds' per instance for every method's (R, t)."""
    out = {}
    for method, (R, t) in poses.items():
        out[f"{method}_add"], out[f"{method}_adds"] = pose_errors(classes, R_gt, t_gt, R, t, model_points)
    return out


# ---- the controlled part ----


def load_objects(config: RotEstVsEpnpConfig) -> ObjectSetMeta:
    """The non-symmetric (or configured) objects of models_dir; PartSkipped when the meshes are absent."""
    if not (config.models_dir / "models_info.json").is_file():
        raise PartSkipped(f"no BOP models at {config.models_dir} (give models_dir=DIR, the BOP models folder)")
    from datagen.objects import load_bop_models  # trimesh: only where meshes are read

    wanted = config.controlled.obj_ids if config.controlled is not None else None
    if wanted is None:
        from datagen.format.objects import read_models_info

        wanted = [i for i in sorted(read_models_info(config.models_dir)) if i not in POSECNN_SYMMETRIC_IDS]
    return load_bop_models(config.models_dir, wanted).meta()


def sample_instances(
    rng: np.random.Generator, n: int, meta: ObjectSetMeta, config: ControlledConfig
) -> dict[str, np.ndarray]:
    """Random classes, rotations (uniform on SO(3)), translations (centre in the image, depth in depth_m), the GT
    IBB-32 projections and their corrupted copies."""

    camera = config.camera
    K = camera.K
    classes = rng.integers(meta.num_objects, size=n)
    R = Rotation.random(n, random_state=rng).as_matrix()
    margin = config.centre_margin
    u = rng.uniform(margin, 1 - margin, n) * camera.width
    v = rng.uniform(margin, 1 - margin, n) * camera.height
    z = rng.uniform(*config.depth_m, n)
    t = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(n)], axis=1) * z[:, None]
    keypoints = project_points(meta.keypoints_ibb[classes].astype(np.float64), R, t, K)
    level = rng.uniform(0.0, 1.0, n)
    noise = config.noise
    gaussian = rng.normal(size=keypoints.shape) * (level * noise.sigma_max_px)[:, None, None]
    outlier = rng.random(keypoints.shape[:2]) < (level * noise.outlier_fraction_max)[:, None]
    radius = np.sqrt(rng.random(keypoints.shape[:2])) * (level * noise.outlier_radius_max_px)[:, None]
    angle = rng.uniform(0, 2 * np.pi, keypoints.shape[:2])
    offset = np.stack([np.cos(angle), np.sin(angle)], axis=-1) * radius[..., None]
    noisy = keypoints + gaussian + np.where(outlier[..., None], offset, 0.0)
    if noise.affine_max > 0:  # drawn last, so the other draws do not depend on it
        centre = keypoints.mean(axis=1, keepdims=True)
        distortion = rng.normal(size=(n, 2, 2)) * (level * noise.affine_max)[:, None, None]
        noisy = noisy + np.einsum("nij,nkj->nki", distortion, keypoints - centre)
    return {"classes": classes, "R": R, "t": t, "keypoints": keypoints, "noisy": noisy, "level": level}


def rotest_features(noisy: np.ndarray, classes: np.ndarray, num_classes: int, config: ControlledConfig) -> torch.Tensor:
    """RotEst's input as the model assembles it: keypoints / (W, H) flattened (+ the class one-hot)."""
    size = np.array([config.camera.width, config.camera.height], np.float64)
    parts = [(noisy / size).reshape(len(noisy), -1)]
    if config.rotest.class_one_hot:
        parts.append(np.eye(num_classes)[classes])
    return torch.from_numpy(np.concatenate(parts, axis=1).astype(np.float32))


def build_rotest(meta: ObjectSetMeta, config: ControlledConfig) -> RotEst:
    train = config.rotest
    input_dim = 2 * meta.keypoints_ibb.shape[1] + (meta.num_objects if train.class_one_hot else 0)
    return RotEst(input_dim, train.hidden_dim, train.layers, train.dropout)


def train_rotest(meta: ObjectSetMeta, config: ControlledConfig, checkpoint: Path) -> dict:
    """Adam with a cosine schedule on PLoss, every batch freshly sampled (no sample is seen twice)."""
    train = config.rotest
    if train.threads is not None:
        torch.set_num_threads(train.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, 1])
    model = build_rotest(meta, config)
    optimizer = torch.optim.Adam(model.parameters(), lr=train.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, train.steps)
    points = torch.as_tensor(meta.model_points[:, : train.loss_points], dtype=torch.float32)
    losses = []
    for step in range(train.steps):
        batch = sample_instances(rng, train.batch_size, meta, config)
        _, R = model(rotest_features(batch["noisy"], batch["classes"], meta.num_objects, config))
        classes = torch.from_numpy(batch["classes"])
        loss = point_matching_loss(R, torch.from_numpy(batch["R"]).float(), points[classes]).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
        if (step + 1) % max(1, train.steps // 10) == 0:
            log(f"RotEst step {step + 1}/{train.steps}: PLoss {np.mean(losses[-100:]) * 1000:.1f} mm")
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(checkpoint, buffer.getvalue())
    return {"checkpoint": str(checkpoint), "final_ploss_m": float(np.mean(losses[-100:]))}


def run_controlled(config: RotEstVsEpnpConfig, out: Path) -> dict:
    controlled = config.controlled
    meta = load_objects(config)
    directory = part_dir(out, "controlled")
    checkpoint = directory / "rotest.pt"
    run_step(directory / "trained.json", lambda: train_rotest(meta, controlled, checkpoint), "RotEst training")
    model = build_rotest(meta, controlled)
    model.load_state_dict(torch.load(checkpoint, weights_only=True))
    model.eval()

    test = sample_instances(np.random.default_rng([controlled.seed, 2]), controlled.test_samples, meta, controlled)
    with torch.no_grad():
        _, R_rotest = model(rotest_features(test["noisy"], test["classes"], meta.num_objects, controlled))
    kp3d = meta.keypoints_ibb[test["classes"]].astype(np.float64)
    log(f"EPnP on {len(kp3d)} held-out instances")
    R_epnp, t_epnp = epnp_poses(kp3d, test["noisy"], controlled.camera.K, config.ransac)
    # RotEst and EPnP with the ground-truth translation: only the rotation differs. "EPnP, own t" is EPnP's whole
    # pose, as a user would take it (a diagnostic: how much of EPnP's error is its translation).
    poses = {
        "rotest": (R_rotest.double().numpy(), test["t"]),
        "epnp": (R_epnp, test["t"]),
        "epnp_own_t": (R_epnp, t_epnp),
    }
    errors = method_errors(test["classes"], test["R"], test["t"], poses, meta.model_points)
    kp_error = np.linalg.norm(test["noisy"] - test["keypoints"], axis=-1).mean(-1)
    write_npz(directory / "instances.npz", {"kp_error_px": kp_error, "classes": test["classes"], **errors})
    return {
        "part": "controlled",
        "objects": meta.obj_ids.tolist(),
        "instances": len(kp_error),
        "epnp_failures": int(np.isnan(R_epnp[:, 0, 0]).sum()),
        "translation": "ground truth for RotEst and EPnP; EPnP's own for 'EPnP, own t'",
        "bins": binned_auc(kp_error, errors, config.bin_px, config.max_binned_px),
    }


# ---- the model part ----


def run_model(config: RotEstVsEpnpConfig, out: Path) -> dict:
    source = config.model
    if not source.checkpoint.is_file():
        raise PartSkipped(f"no checkpoint at {source.checkpoint}")
    device = select_device(source.device, 0)
    setup = model_on_data(
        source.checkpoint, source.data_dir, device, batch_size=source.batch_size, max_frames=source.max_frames
    )
    train_config, meta = setup.config, setup.model.meta
    if train_config.model.keypoints != "ibb32":
        raise PartSkipped(f"{source.checkpoint} predicts {train_config.model.keypoints} keypoints, not ibb32")
    kp3d_table = meta.keypoints_ibb.astype(np.float64)
    rows: dict[str, list] = {k: [] for k in ("classes", "R_gt", "t_gt", "kp_error", "kp", "K", "R", "t")}
    # Detections at or above the threshold, in pixels of the model input (target["K"] is its camera).
    batches = infer(setup.model, setup.loader, device, score_threshold=source.score_threshold)
    for target, det in per_image(batches):
        labels = GroundTruth.of_target(target)
        gt_keypoints = target_keypoints_px(target)
        classes = meta.class_index(labels.obj_id)
        for k, d in enumerate(match_image(labels, det)):
            if d < 0 or meta.symmetric[classes[k]]:
                continue  # missed instances have no keypoints to bin; symmetric objects are excluded
            keypoints = det.keypoints_2d[d].astype(np.float64)
            rows["classes"].append(classes[k])
            rows["R_gt"].append(labels.R[k])
            rows["t_gt"].append(labels.t[k])
            rows["kp_error"].append(np.linalg.norm(keypoints - gt_keypoints[k], axis=-1).mean())
            rows["kp"].append(keypoints)
            rows["K"].append(target["K"].numpy())
            rows["R"].append(det.R[d])
            rows["t"].append(det.t[d])
    if not rows["classes"]:
        raise PartSkipped(f"no non-symmetric instance of {source.data_dir} was detected at the score threshold")
    data = {k: np.asarray(v, np.float64) for k, v in rows.items()}
    classes = data["classes"].astype(np.int64)
    epnp = epnp_poses(kp3d_table[classes], data["kp"], data["K"], config.ransac)
    recovered = method_poses((data["R"], data["t"]), epnp)
    poses = {"rotest": recovered["heads"], "epnp": recovered["epnp"], "epnp_r_head_t": recovered["epnp_r_head_t"]}
    errors = method_errors(classes, data["R_gt"], data["t_gt"], poses, meta.model_points)
    directory = part_dir(out, "model")
    write_npz(directory / "instances.npz", {"kp_error_px": data["kp_error"], "classes": classes, **errors})
    return {
        "part": "model",
        "checkpoint": str(source.checkpoint),
        "data_dir": str(source.data_dir),
        "input_size_hw": list(train_config.model.input_size),
        "instances": len(classes),
        "epnp_failures": int(np.isnan(epnp[0][:, 0, 0]).sum()),
        "translation": "RotEst: the translation head; EPnP: its own t; EPnP R + head t: the head's",
        "bins": binned_auc(data["kp_error"], errors, config.bin_px, config.max_binned_px),
    }


# ---- the study ----


def parts(config: RotEstVsEpnpConfig) -> list[str]:
    return [name for name in ("controlled", "model") if getattr(config, name) is not None]


def prepare(config: RotEstVsEpnpConfig, out: Path) -> None:
    """Nothing shared: each part samples or reads its own data."""


def run_part(config: RotEstVsEpnpConfig, out: Path, name: str) -> dict:
    return run_controlled(config, out) if name == "controlled" else run_model(config, out)


def methods_of(rows: Sequence[dict]) -> list[str]:
    return [m for m in METHOD_TITLES if f"{m}_add" in rows[0]]


def plot_bins(rows: list[dict], title: str, path: Path) -> Path:
    """Ours (left) beside the paper's figure (right): AUC of ADD (circles) and ADD-S (squares) per error bin."""
    figure = new_figure(12, 4.5)
    ours, paper = figure.subplots(1, 2, sharey=True)
    binned = [r for r in rows if r["bin"] != "all"]
    labels = [r["bin"] for r in binned]
    colours = {"rotest": "tab:red", "epnp": "tab:blue", "epnp_own_t": "tab:cyan", "epnp_r_head_t": "tab:cyan"}
    x = np.arange(len(labels))
    for method in methods_of(rows):
        for metric, marker in (("add", "o"), ("adds", "s")):
            values = [np.nan if r[f"{method}_{metric}"] is None else r[f"{method}_{metric}"] for r in binned]
            label = f"{METHOD_TITLES[method]} {'ADD' if metric == 'add' else 'ADD-S'}"
            style = "--" if method == "epnp_own_t" else "-"
            ours.plot(x, values, style, marker=marker, color=colours[method], label=label)
    counts = ", ".join(str(r["count"]) for r in binned)
    ours.set(title=f"{title}\ninstances per bin: {counts}", xticks=x, xticklabels=labels)
    for key, values in PAPER_AUC.items():
        method, metric = key.rsplit("_", 1)
        marker = "o" if metric == "add" else "s"
        label = f"{METHOD_TITLES[method]} {'ADD' if metric == 'add' else 'ADD-S'}"
        paper.plot(np.arange(len(values)), values, marker=marker, color=colours[method], label=label)
    paper.set(title="paper (YOLOPose on YCB-V test)", xticks=np.arange(len(PAPER_BINS)), xticklabels=PAPER_BINS)
    for ax in (ours, paper):
        ax.set_xlabel("mean l2 keypoint error [px]")
        ax.tick_params(axis="x", labelrotation=45)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small", loc="lower left")
    ours.set_ylabel("AUC of ADD & ADD-S [%]")
    figure.tight_layout()
    return save_figure(figure, path)


def table_columns(rows: list[dict], with_paper: bool) -> list[tuple[str, str, str]]:
    columns = [("bin", "keypoint error [px]", ""), ("count", "instances", "d")]
    for method in methods_of(rows):
        for metric in ("add", "adds"):
            columns.append((f"{method}_{metric}", f"{METHOD_TITLES[method]} {metric.upper()}", ".1f"))
    if with_paper:
        columns += [(f"paper_{k}", f"paper {METHOD_TITLES[k.rsplit('_', 1)[0]]} {k.rsplit('_', 1)[1].upper()}", ".1f")
                    for k in PAPER_AUC]  # fmt: skip
    return columns


def with_paper_numbers(rows: list[dict], labels_match: bool) -> list[dict]:
    if not labels_match:
        return rows
    out = []
    for i, row in enumerate(rows):
        extra = {f"paper_{k}": v[i] for k, v in PAPER_AUC.items()} if i < len(PAPER_BINS) else {}
        out.append({**row, **extra})
    return out


def aggregate(config: RotEstVsEpnpConfig, out: Path, metrics: dict[str, dict], missing: list[str]) -> list[Path]:
    written: list[Path] = []
    paper_bins = bin_labels(config.bin_px, config.max_binned_px) == list(PAPER_BINS)
    sections = []
    titles = {"controlled": "controlled: noisy GT keypoints, GT translation", "model": "a trained model's keypoints"}
    for name, record in metrics.items():
        rows = with_paper_numbers(record["bins"], paper_bins)
        written += write_table(out, f"table_{name}", rows, table_columns(rows, paper_bins))
        written.append(plot_bins(record["bins"], titles[name], out / f"figure_{name}.png"))
        sections.append(part_section(name, record, out / f"table_{name}.md"))
    report = out / "report.md"
    write_text_atomic(report, report_text(config, sections, missing))
    return [*written, report]


def comparison(record: dict) -> str:
    """Where RotEst and EPnP differ (AUC ADD, first and last bin with at least 20 instances), beside the paper."""
    rows = [r for r in record["bins"] if r["bin"] != "all" and r["count"] >= 20 and r["epnp_add"] is not None]
    if not rows:
        return "Too few instances per bin to compare."
    low, high = rows[0], rows[-1]
    overall = next(r for r in record["bins"] if r["bin"] == "all")
    text = (
        f"AUC ADD RotEst minus EPnP: {low['rotest_add'] - low['epnp_add']:+.1f} in the lowest populated bin "
        f"({low['bin']} px), {high['rotest_add'] - high['epnp_add']:+.1f} in the highest ({high['bin']} px); the "
        f"paper: +0.3 at 0-2 px, +32.1 beyond 20 px. Over all {overall['count']} instances RotEst "
        f"{overall['rotest_add']:.1f} / EPnP {overall['epnp_add']:.1f} (ADD), {overall['rotest_adds']:.1f} / "
        f"{overall['epnp_adds']:.1f} (ADD-S)."
    )
    if "epnp_own_t_add" in low:
        text += (
            f" EPnP with its own translation falls from AUC ADD {low['epnp_own_t_add']:.1f} ({low['bin']} px) to "
            f"{high['epnp_own_t_add']:.1f} ({high['bin']} px); the paper's EPnP from 92.6 to 26.3."
        )
    return text


def part_section(name: str, record: dict, table: Path) -> str:
    lines = [f"## Part `{name}`", "", f"![{name}](figure_{name}.png)", "", table.read_text(encoding="utf-8")]
    lines += [
        f"{record['instances']} instances; translation: {record['translation']}; EPnP found no pose for "
        f"{record['epnp_failures']} (counted as failures).",
        "",
        comparison(record),
        "",
    ]
    return "\n".join(lines)


def report_text(config: RotEstVsEpnpConfig, sections: list[str], missing: list[str]) -> str:
    header = [
        "# RotEst vs EPnP",
        "",
        "The paper's setting (Fig. epnp_rotest_comp): rotation of YOLOPose's predicted IBB-32 keypoints by RotEst and "
        "by OpenCV's RANSAC EPnP, non-symmetric YCB-V objects, AUC of ADD and ADD-S (0-10 cm, percent) per 2 px bin "
        "of the mean l2 keypoint error. The paper: 'EPnP performs equally well ... when the keypoint estimation "
        "accuracy is high. In the case of large keypoint estimation errors, the RotEst module demonstrates a "
        "significantly higher degree of robustness'; at 0-2 px both reach AUC ADD 92.6 (EPnP) / 92.9 (RotEst), "
        "beyond 20 px 26.3 / 58.4 (ADD) and 43.4 / 92.0 (ADD-S).",
        "",
        f"Here: bins of {config.bin_px:g} px up to {config.max_binned_px:g} px; EPnP = cv2.solvePnPRansac "
        f"(SOLVEPNP_EPNP, {config.ransac.iterations} iterations, {config.ransac.reprojection_error_px:g} px, "
        f"confidence {config.ransac.confidence:g}).",
    ]
    if config.controlled is not None:
        c = config.controlled
        header.append(
            f"Controlled part: {c.test_samples} held-out instances, uniform random rotations, depth "
            f"{c.depth_m[0]:g}-{c.depth_m[1]:g} m, {c.camera.width}x{c.camera.height} camera (fx {c.camera.fx:g}); "
            f"noise level s ~ U(0, 1) per instance: Gaussian sigma s*{c.noise.sigma_max_px:g} px on every keypoint, "
            f"each keypoint an outlier with p = s*{c.noise.outlier_fraction_max:g}, moved uniformly within "
            f"s*{c.noise.outlier_radius_max_px:g} px; all keypoints distorted about their mean by I + "
            f"s*{c.noise.affine_max:g}*N(0, 1) (2x2). RotEst {c.rotest.layers} layers x {c.rotest.hidden_dim}, "
            f"{c.rotest.steps} steps of {c.rotest.batch_size} fresh samples, PLoss."
        )
    if missing:
        header.append(f"Unfinished or skipped parts: {', '.join(missing)}.")
    return "\n".join([*header, "", *sections])


STUDY = Study(NAME, DESCRIPTION, RotEstVsEpnpConfig, parts, prepare, run_part, aggregate)
main = STUDY.main


if __name__ == "__main__":
    sys.exit(main())
