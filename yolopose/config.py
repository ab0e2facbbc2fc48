"""The training config: one typed tree (model, loss, data, val, optim, schedule, run) from YAML plus overrides.

`yolopose train CONFIG.yaml optim.lr=2e-4 model.input_size=[96,128]` loads the file, applies each `dotted.key=value`
(the value is parsed as YAML, so numbers, booleans, null and lists work), then validates the whole tree once. Every
error is a single line that names the file and the field.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from datagen.format.cli import ConfigError, format_validation_error, load_yaml_mapping, one_line, yaml_problem
from datagen.format.config import StrictConfig
from datagen.format.objects import POSECNN_SYMMETRIC_IDS
from yolopose.data.dataset import DataConfig
from yolopose.model.detector import ModelConfig
from yolopose.model.losses import LossConfig

# Configs shipped inside the package, so a wheel install has them: `yolopose train small`.
BUILTIN_CONFIG_DIR = Path(__file__).resolve().parent / "configs"


class OptimConfig(StrictConfig):
    """AdamW with the backbone in its own parameter group (the paper: lr 1e-4, backbone 1e-5, weight decay 1e-4)."""

    lr: float = Field(1e-4, gt=0)
    backbone_lr: float = Field(1e-5, ge=0, description="0 freezes the backbone")
    weight_decay: float = Field(1e-4, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = Field(0.1, ge=0, description="max global gradient norm; 0 disables clipping")


class ScheduleConfig(StrictConfig):
    """The learning-rate schedule over `epochs` and when a call stops.

    `step`: the rate is multiplied by lr_drop_factor at each of lr_drop_epochs (DETR's, the paper's). `cosine`: the
    rate falls every step along a half cosine from the base rate to lr_min_factor x the base rate at the end of
    `epochs` (max_steps and stop_at_epoch end a call early without reshaping it).
    """

    epochs: int = Field(200, gt=0)
    lr_schedule: Literal["step", "cosine"] = "step"
    lr_drop_epochs: list[int] = Field(default_factory=lambda: [150])
    lr_drop_factor: float = Field(0.1, gt=0, le=1)
    lr_min_factor: float = Field(0.01, ge=0, le=1, description="cosine: the final rate as a fraction of the base")
    max_steps: int | None = Field(None, gt=0, description="stop after this many optimizer steps in total")
    stop_at_epoch: int | None = Field(
        None, gt=0, description="end this call after this epoch; a later call with a larger value resumes last.pt"
    )
    eval_every: int = Field(10, ge=0, description="epochs between evaluations on val; 0 never")
    checkpoint_every_steps: int = Field(0, ge=0, description="also save last.pt every n steps; 0: each epoch end")

    @field_validator("lr_drop_epochs")
    @classmethod
    def _ascending_drops(cls, value: list[int]) -> list[int]:
        # Drops at or after `epochs` are allowed (never reached): shortening a run needs no second override.
        if any(e <= 0 for e in value) or value != sorted(set(value)):
            raise ValueError(f"lr_drop_epochs must be positive, ascending and unique, got {value}")
        return value

    @model_validator(mode="after")
    def _no_drops_with_cosine(self) -> ScheduleConfig:
        # Drops that a cosine schedule would silently ignore.
        if self.lr_schedule == "cosine" and self.lr_drop_epochs:
            raise ValueError("lr_drop_epochs is for lr_schedule step: set it to [] with lr_schedule cosine")
        return self

    def end_epoch(self) -> int:
        """The epoch this call trains up to."""
        return self.epochs if self.stop_at_epoch is None else min(self.epochs, self.stop_at_epoch)

    def lr_factor(self, epoch: int, step: int, steps_per_epoch: int) -> float:
        """The multiple of the base learning rates for the optimizer step after `step` steps, inside `epoch`."""
        if self.lr_schedule == "cosine":
            done = min(step / (self.epochs * steps_per_epoch), 1.0)
            return self.lr_min_factor + (1.0 - self.lr_min_factor) * 0.5 * (1.0 + math.cos(math.pi * done))
        return self.lr_drop_factor ** sum(epoch >= drop for drop in self.lr_drop_epochs)


class ValConfig(StrictConfig):
    """Periodic evaluation during training: a data config (never augmented) and the detection score threshold."""

    data: DataConfig
    score_threshold: float = Field(0.5, ge=0, le=1)


class LoaderConfig(StrictConfig):
    batch_size: int = Field(32, gt=0, description="global batch: split evenly over the processes")
    workers: int = Field(4, ge=0, description="DataLoader worker processes per training process")
    cache_backbone_features: bool = Field(
        False, description="a frozen backbone's features computed once per frame (yolopose.train.feature_cache)"
    )


class RunConfig(StrictConfig):
    dir: str = Field("runs/train", min_length=1, description="checkpoints, metrics.jsonl, tensorboard/")
    seed: int = Field(0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = Field(True, description="mixed precision (autocast) on CUDA; false: float32")
    amp_dtype: Literal["auto", "float16", "bfloat16"] = Field(
        "auto", description="auto: bfloat16 where the GPU supports it, else float16 (which adds a GradScaler)"
    )
    compile: bool = Field(False, description="torch.compile the model")
    deterministic: bool = Field(False, description="deterministic algorithms (bit-identical resume, slower on GPU)")
    threads: int | None = Field(
        None,
        ge=1,
        description="torch CPU threads, fixed (a bit-identical CPU resume needs it); None: follow the free cores",
    )
    log_every: int = Field(10, gt=0, description="steps between train log records")
    progress: bool = Field(True, description="tqdm progress bar on rank 0")


class TrainConfig(StrictConfig):
    """The whole run; `model.keypoints` is the one keypoint representation (model, loaders, loss, predict)."""

    model: ModelConfig = Field(default_factory=ModelConfig)
    pretrained: str | None = Field(None, description="DETR COCO or torchvision ResNet checkpoint for a fresh run")
    loss: LossConfig = Field(default_factory=LossConfig)
    data: DataConfig
    val: ValConfig | None = None
    loader: LoaderConfig = Field(default_factory=LoaderConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    run: RunConfig = Field(default_factory=RunConfig)

    @model_validator(mode="after")
    def _cacheable(self) -> TrainConfig:
        if self.loader.cache_backbone_features:
            reasons = [
                ("optim.backbone_lr is not 0 (the backbone trains)", self.optim.backbone_lr != 0),
                ("data.augment.enabled (every draw is another image)", self.data.augment.enabled),
                ("model.backbone_from_scratch (batch-norm statistics of each batch)", self.model.backbone_from_scratch),
            ]
            failing = [reason for reason, fails in reasons if fails]
            if failing:
                raise ValueError(f"loader.cache_backbone_features needs fixed features, but {'; '.join(failing)}")
        return self


def parse_override(text: str) -> tuple[list[str], Any]:
    """'a.b.c=value' -> (['a', 'b', 'c'], parsed YAML value)."""
    key, sep, raw = text.partition("=")
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} is not of the form dotted.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"override {text!r}: the value is not valid YAML ({yaml_problem(err)})") from None
    return key.split("."), value


def apply_override(tree: dict, keys: list[str], value: Any, text: str) -> None:
    """Set tree[k1][k2]... = value, creating sections that the file left out; list items by index."""
    node: Any = tree
    for depth, key in enumerate(keys[:-1]):
        node = _child(node, key, keys[: depth + 1], text, keys[depth + 1])
    last = keys[-1]
    if isinstance(node, list):
        node[_list_index(node, last, keys, text)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigError(f"override {text!r}: {'.'.join(keys[:-1])} is a value, not a section")


def _child(node: Any, key: str, path: list[str], text: str, next_key: str) -> Any:
    if isinstance(node, list):
        return node[_list_index(node, key, path, text)]
    if not isinstance(node, dict):
        raise ConfigError(f"override {text!r}: {'.'.join(path[:-1])} is a value, not a section")
    if node.get(key) is None:  # a section the file left out (or set to null)
        if next_key.isdigit():  # an item of a list the file does not have: there is nothing to index
            raise ConfigError(_whole_list_hint(path, text))
        node[key] = {}
    return node[key]


def _whole_list_hint(path: list[str], text: str) -> str:
    """The override that sets a list the config lacks: val.data.sources=[{path: X}] for val.data.sources.0.path=X."""
    keys, value = parse_override(text)
    item: Any = value
    for key in reversed(keys[len(path) + 1 :]):
        item = {key: item}
    whole = yaml.safe_dump([item], default_flow_style=True, width=1_000_000).strip()
    return (
        f"override {text!r}: the config has no {'.'.join(path)} list to index; give the whole list: "
        f"{'.'.join(path)}={whole}"
    )


def _list_index(node: list, key: str, path: list[str], text: str) -> int:
    if not key.isdigit() or int(key) >= len(node):
        raise ConfigError(f"override {text!r}: {'.'.join(path)} needs a list index below {len(node)}")
    return int(key)


def builtin_config(name: str) -> Path:
    """The path of a config shipped with the package (`yolopose/configs/NAME.yaml`)."""
    return BUILTIN_CONFIG_DIR / f"{name}.yaml"


def resolve_config_path(path_or_name: str | Path) -> Path:
    """A config file path, or the name of a built-in config ('small', 'paper', ...), as a path that exists."""
    path = Path(path_or_name)
    if path.is_file():
        return path
    if path.suffix == "" and path.parent == Path(".") and builtin_config(path.name).is_file():
        return builtin_config(path.name)
    names = sorted(p.stem for p in BUILTIN_CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"config file {path} does not exist (built-in configs: {', '.join(names)})")


def load_config_tree(path_or_name: str | Path) -> dict:
    """The YAML tree of a config file or built-in config name, not validated yet."""
    return load_yaml_mapping(resolve_config_path(path_or_name), "sections")


def load_train_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """Read a YAML config (a path or a built-in name), apply `dotted.key=value` overrides, validate.

    Raises ConfigError (one line).
    """
    tree = load_config_tree(path)
    for text in overrides:
        keys, value = parse_override(text)
        apply_override(tree, keys, value, text)
    return validate_train_config(tree, source=str(path))


def validate_train_config(tree: dict, source: str = "config") -> TrainConfig:
    try:
        return TrainConfig.model_validate(tree)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source, TrainConfig)) from None


def config_from_json(text: str) -> TrainConfig:
    """The config stored in a checkpoint (a JSON string); checkpoints of earlier versions are upgraded."""
    try:
        tree = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"checkpoint config: not JSON ({one_line(err)})") from None
    try:
        return TrainConfig.model_validate(upgrade_stored_config(tree) if isinstance(tree, dict) else tree)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, "checkpoint config")) from None


def upgrade_stored_config(tree: dict) -> dict:
    """A checkpoint's config without the settings that moved, where dropping them changes nothing.

    `data.keypoints` / `val.data.keypoints` always equalled `model.keypoints` (a validator kept them equal),
    `data.input_size` is `model.input_size` (`val.data.input_size`, which inference never read, is dropped), and a
    `loss.symmetric_obj_ids` of PoseCNN's set is what object sets decide by default. Another symmetric set stays, so
    the one-line error says where symmetry is decided now.
    """
    tree = copy.deepcopy(tree)
    for section in (tree.get("data"), (tree.get("val") or {}).get("data")):
        if isinstance(section, dict):
            section.pop("keypoints", None)
    data, val_data = tree.get("data"), (tree.get("val") or {}).get("data")
    if isinstance(val_data, dict):  # validation's own size, which inference never read
        val_data.pop("input_size", None)
    if isinstance(data, dict) and "input_size" in data:
        model = tree.setdefault("model", {})
        if isinstance(model, dict):
            model.setdefault("input_size", data.pop("input_size"))
    loss = tree.get("loss")
    if isinstance(loss, dict) and tuple(loss.get("symmetric_obj_ids", ())) == POSECNN_SYMMETRIC_IDS:
        del loss["symmetric_obj_ids"]
    return tree
