"""Loading a DETR COCO checkpoint and a torchvision ResNet checkpoint, built in tmp_path with their exact key sets;
a backbone built for pretrained weights that gets none is refused."""

import subprocess
import sys

import pytest
import torch
import torchvision
import trimesh

from datagen.format.cli import EXIT_BAD_INPUT
from datagen.objects import ObjectSet, make_object_model
from yolopose.model.detector import ModelConfig, build_model
from yolopose.model.pretrained import DETR_R50_CHECKPOINT, check_pretrained_start, load_pretrained

POSE_PREFIXES = ("keypoint_embed.", "translation_embed.", "rotest.")


@pytest.fixture(scope="module")
def meta():
    objects = tuple(
        make_object_model(i, f"box{i}", trimesh.creation.box(extents=(0.05, 0.06, 0.1)), symmetric=False)
        for i in (1, 2)
    )
    return ObjectSet(objects).meta()


@pytest.fixture(scope="module")
def detr_r50_state(meta):
    """DETR-R50's state dict (detr-r50-e632da11.pth): our trunk's keys, 100 queries, a 92-way COCO classifier."""
    plain = build_model(ModelConfig(with_pose_heads=False), meta)
    state = {k: torch.randn_like(v) for k, v in plain.state_dict().items()}
    state["query_embed.weight"] = torch.randn(100, 256)
    state["class_embed.weight"] = torch.randn(92, 256)
    state["class_embed.bias"] = torch.randn(92)
    return state


def test_detr_checkpoint_maps_one_to_one(meta, detr_r50_state, tmp_path):
    path = tmp_path / "detr-r50-e632da11.pth"
    torch.save({"model": detr_r50_state}, path)
    model = build_model(ModelConfig(num_queries=20), meta)
    report = load_pretrained(model, path)
    assert report.kind == "detr"
    assert set(report.skipped) == {"class_embed.weight", "class_embed.bias"}
    assert set(report.loaded) == set(detr_r50_state) - set(report.skipped)
    assert set(report.missing) == {k for k in model.state_dict() if k.startswith(POSE_PREFIXES + ("class_embed.",))}
    own = model.state_dict()
    torch.testing.assert_close(own["query_embed.weight"], detr_r50_state["query_embed.weight"][:20])
    for key in [
        "backbone.0.body.layer1.0.conv1.weight",
        "backbone.0.body.bn1.running_var",
        "input_proj.weight",
        "transformer.encoder.layers.0.self_attn.in_proj_weight",
        "transformer.decoder.norm.weight",
        "bbox_embed.layers.2.weight",
    ]:
        torch.testing.assert_close(own[key], detr_r50_state[key])
    assert f"loaded {len(report.loaded)} tensors" in report.summary() and "class_embed.bias" in report.summary()


def test_detr_checkpoint_into_a_smaller_backbone_skips_mismatches(meta, detr_r50_state, tmp_path):
    path = tmp_path / "detr.pth"
    torch.save({"model": detr_r50_state}, path)
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta)
    report = load_pretrained(model, path)
    assert "shape (256, 2048, 1, 1)" in report.skipped["input_proj.weight"]
    assert report.skipped["transformer.encoder.layers.3.linear1.weight"] == "no such tensor in the model"
    assert "transformer.decoder.norm.weight" in report.loaded and "backbone.0.body.conv1.weight" in report.loaded


def test_torchvision_resnet_checkpoint_loads_the_backbone(meta, tmp_path):
    resnet = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(resnet.state_dict(), path)
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta)
    report = load_pretrained(model, path)
    assert report.kind == "resnet"
    assert {"fc.weight", "fc.bias", "bn1.num_batches_tracked"} <= set(report.skipped)
    assert all(k.startswith("fc.") or k.endswith("num_batches_tracked") for k in report.skipped)
    assert all(k.startswith("backbone.0.body.") for k in report.loaded)
    body = model.backbone[0].body
    torch.testing.assert_close(body.layer3[1].conv2.weight, resnet.layer3[1].conv2.weight)
    torch.testing.assert_close(body.bn1.running_mean, resnet.bn1.running_mean)


def test_unknown_checkpoint_is_an_error(meta, tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"model": {"encoder.weight": torch.zeros(1)}}, path)
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta)
    with pytest.raises(ValueError, match="neither a DETR checkpoint"):
        load_pretrained(model, path)


def test_the_paper_setting_without_weights_is_a_one_line_error(tmp_path):
    """`yolopose train paper` as the config ships (no `pretrained`): refused before any data is read."""
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "yolopose.cli",
            "train",
            "paper",
            f"data.sources.0.path={tmp_path / 'absent'}",
            f"run.dir={run_dir}",
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == EXIT_BAD_INPUT
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    for part in ("frozen batch norm", "pretrained=PATH", DETR_R50_CHECKPOINT, "model.backbone_from_scratch=true"):
        assert part in lines[0]
    assert not run_dir.exists()


@pytest.mark.parametrize(
    ("settings", "pretrained", "refused"),
    [
        ({}, None, True),  # ResNet50, DETR's frozen batch norm and stem, no weights
        ({"backbone_frozen_stages": 0}, None, True),  # frozen batch norm and stem still
        ({"backbone_from_scratch": True}, None, False),  # from scratch on purpose
        ({}, "detr-r50-e632da11.pth", False),
        ({"backbone_weights": "resnet50.pth"}, None, False),
        ({"backbone": "efficientnet_lite0"}, None, False),  # packaged ImageNet weights by default
        ({"backbone": "efficientnet_lite0", "backbone_weights": "none"}, None, True),
        ({"backbone": "timm:resnet10t"}, None, True),  # a timm model without packaged weights
    ],
)
def test_a_frozen_backbone_needs_weights(settings, pretrained, refused):
    config = ModelConfig(**settings)
    if refused:
        with pytest.raises(ValueError, match=f"set pretrained=PATH to DETR's COCO checkpoint {DETR_R50_CHECKPOINT}"):
            check_pretrained_start(config, pretrained)
    else:
        check_pretrained_start(config, pretrained)
