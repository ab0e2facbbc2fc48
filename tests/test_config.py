"""TrainConfig: the shipped YAML files, dotted overrides, and one-line errors that name the field."""

import json
import subprocess
import sys

import pytest

from yolopose.config import ConfigError, TrainConfig, builtin_config, config_from_json, load_train_config

PAPER = builtin_config("paper")
SMALL = builtin_config("small")


def test_paper_config_is_the_papers_setting():
    config = load_train_config(PAPER)
    assert config.model.backbone == "resnet50" and config.model.num_queries == 20
    assert (config.optim.lr, config.optim.backbone_lr, config.optim.weight_decay) == (1e-4, 1e-5, 1e-4)
    assert config.optim.grad_clip == 0.1 and config.loader.batch_size == 32
    assert config.schedule.epochs == 200 and config.schedule.lr_drop_epochs == [150]
    assert config.schedule.lr_drop_factor == 0.1
    assert config.model.input_size == (480, 640) and config.run.amp
    assert config.loss.pose_weight == 0.05 and config.loss.cross_ratio_weight == 10.0
    assert config.loss.pose_units == "mm" and config.loss.cross_ratio_clamp == 2.0  # docs/model.md, "Loss units"
    assert not config.data.augment.enabled and config.val is None and config.run.amp_dtype == "auto"
    # YCB-V's real training frames and PoseCNN's synthetic ones, drawn in proportion to their frames.
    assert [s.weight for s in config.data.sources] == [113198, 80000]


def test_small_config_loads_and_is_cpu_scale():
    config = load_train_config(SMALL)
    assert config.model.backbone == "resnet18" and config.run.device == "cpu"
    assert max(config.model.input_size) <= 160


def test_overrides_parse_yaml_values_and_reach_nested_fields():
    config = load_train_config(
        SMALL,
        [
            "optim.lr=2e-4",
            "schedule.lr_drop_epochs=[3, 5]",
            "schedule.epochs=8",
            "data.sources.0.path=/somewhere/else",
            "model.input_size=[48,64]",
            "run.amp=false",
            "val.data.sources=[{path: /val}]",
        ],
    )
    assert config.optim.lr == 2e-4 and config.schedule.lr_drop_epochs == [3, 5]
    assert str(config.data.sources[0].path) == "/somewhere/else" and config.model.input_size == (48, 64)
    assert config.run.amp is False and str(config.val.data.sources[0].path) == "/val"


def test_model_keypoints_is_the_only_keypoint_setting():
    config = load_train_config(SMALL, ["model.keypoints=bb8", "val.data.sources=[{path: /val}]"])
    assert config.model.keypoints == "bb8" and config.model.num_keypoints == 8
    assert "keypoints" not in config.data.model_dump() and "keypoints" not in config.val.data.model_dump()


def test_config_round_trips_through_json():
    config = load_train_config(SMALL, ["optim.lr=3e-4"])
    assert TrainConfig.model_validate_json(config.model_dump_json()) == config


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["optim.lr=-1"], "optim.lr: Input should be greater than 0 (got -1)"),
        (["optim.learning_rate=1"], "optim.learning_rate: unknown key (the keys of optim: lr, backbone_lr,"),
        (["optim.lrr=1"], "optim.lrr: unknown key (did you mean optim.lr?)"),
        (["data.sources.0.pth=x"], "data.sources.0.pth: unknown key (did you mean data.sources.0.path?)"),
        (["modle.hidden_dim=8"], "modle: unknown key (did you mean model?)"),
        (
            ["val.data.sources.0.path=/data/val"],
            "no val.data.sources list to index; give the whole list: val.data.sources=[{path: /data/val}]",
        ),
        (["model.backbone=vgg"], "model.backbone: unknown backbone 'vgg'; choose one of"),
        (["schedule.lr_drop_epochs=[5, 3]"], "schedule.lr_drop_epochs: lr_drop_epochs must be positive, ascending"),
        (
            ["schedule.lr_schedule=cosine", "schedule.lr_drop_epochs=[5]"],
            "schedule: lr_drop_epochs is for lr_schedule step: set it to [] with lr_schedule cosine",
        ),
        (["model.keypoints=bb32"], "model.keypoints: Input should be 'ibb32', 'bb8' or 'fps8'"),
        (["data.keypoints=bb8"], "data: keypoints is no longer a data setting: set model.keypoints"),
        (["val.data.keypoints=ibb32"], "val.data: keypoints is no longer a data setting: set model.keypoints"),
        (
            ["loss.symmetric_obj_ids=[13]"],
            "loss: symmetric_obj_ids is no longer a loss setting: the object set decides",
        ),
        (["loader.batch_size=many"], "loader.batch_size: Input should be a valid integer"),
        (["optim.lr"], "override 'optim.lr' is not of the form dotted.key=value"),
        (["optim.lr.x=1"], "optim.lr is a value, not a section"),
        (["data.sources.3.path=x"], "data.sources.3 needs a list index below 1"),
    ],
)
def test_errors_are_one_line_and_name_the_field(overrides, expected):
    with pytest.raises(ConfigError) as info:
        load_train_config(SMALL, overrides)
    message = str(info.value)
    assert "\n" not in message
    assert expected in message
    if "override" not in expected and "is a value" not in expected and "list" not in expected:
        assert message.startswith(str(SMALL))


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_train_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML") as info:
        load_train_config(bad)
    assert "\n" not in str(info.value)
    listing = tmp_path / "list.yaml"
    listing.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_train_config(listing)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="data: Field required"):
        load_train_config(empty)


def test_cli_bad_config_is_one_line_exit_2_and_writes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "yolopose.cli", "train", str(SMALL), "optim.lr=0", f"run.dir={run_dir}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert result.stderr.startswith("yolopose: error: ") and "optim.lr" in result.stderr
    assert "Traceback" not in result.stderr
    assert not run_dir.exists()


def test_checkpoint_configs_of_the_former_layout_still_load():
    config = load_train_config(SMALL, ["val.data.sources=[{path: /val}]"])
    old = json.loads(config.model_dump_json())
    old["data"]["keypoints"] = old["val"]["data"]["keypoints"] = "ibb32"
    old["loss"]["symmetric_obj_ids"] = [13, 16, 19, 20, 21]
    assert config_from_json(json.dumps(old)) == config
    old["loss"]["symmetric_obj_ids"] = [13]
    with pytest.raises(ConfigError, match="checkpoint config: loss: symmetric_obj_ids is no longer a loss setting"):
        config_from_json(json.dumps(old))


def test_the_input_size_is_the_models():
    """model.input_size is the one input size: a data section that sets one is refused with where it lives, and a
    checkpoint config of the layout where data.input_size held it (and val.data.input_size a copy) loads into it."""
    for key in ("data.input_size=[48,64]", "val.data.input_size=[48,64]"):
        with pytest.raises(ConfigError, match=r"input_size is no longer a data setting: set model.input_size"):
            load_train_config(SMALL, ["val.data.sources=[{path: /val}]", key])
    config = load_train_config(SMALL, ["model.input_size=[48,64]", "val.data.sources=[{path: /val}]"])
    stored = json.loads(config.model_dump_json())
    del stored["model"]["input_size"]
    stored["data"]["input_size"] = [48, 64]
    stored["val"]["data"]["input_size"] = [96, 128]  # validation's own size, which inference never read
    assert config_from_json(json.dumps(stored)) == config and config.model.input_size == (48, 64)
