"""Backbones: the packaged ImageNet EfficientNet-Lite0 (a real classifier), timm models by name with local weights,
stride 16 / 32, and DETR's frozen batch norm / frozen stem for pretrained weights."""

import json

import numpy as np
import pytest
import timm
import torch
from conftest import box_object_meta
from PIL import Image
from pydantic import ValidationError
from timm.layers.norm_act import BatchNormAct2d, FrozenBatchNormAct2d

from yolopose.model.backbone import Backbone
from yolopose.model.detector import IMAGENET_MEAN, IMAGENET_STD, ModelConfig, build_model
from yolopose.model.pretrained import BACKBONE_PREFIX, load_backbone_weights, packaged_state_dict

COFFEE_MUG = 504  # ImageNet class index
MUG_OBJ_ID = 14


@pytest.fixture(scope="module")
def meta():
    return box_object_meta((1, 2))


def mug_crop(frame_dir):
    """Object 14 of the real frame 48/1: its bbox_visib padded by 10 px, 224 x 224, ImageNet mean / std."""
    gt = json.loads((frame_dir / "scene_gt.json").read_text())["1"]
    info = json.loads((frame_dir / "scene_gt_info.json").read_text())["1"]
    x, y, w, h = info[[g["obj_id"] for g in gt].index(MUG_OBJ_ID)]["bbox_visib"]
    image = Image.open(frame_dir / "rgb" / "000001.png").convert("RGB")
    crop = image.crop((x - 10, y - 10, x + w + 10, y + h + 10)).resize((224, 224), Image.BILINEAR)
    pixels = (np.asarray(crop, np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return torch.tensor(pixels, dtype=torch.float32).permute(2, 0, 1)[None]


def test_packaged_imagenet_weights_classify_the_real_mug(ycbv_dir):
    """Through the project's own loader: a real ImageNet classifier calls the YCB-V mug a coffee mug (random weights
    do not), so the packaged weights are the trained ones, mapped onto timm's keys in the right order."""
    crop = mug_crop(ycbv_dir / "test_sample" / "000048")
    classifier = timm.create_model("efficientnet_lite0", pretrained=False).eval()
    with torch.no_grad():
        random_top = classifier(crop).argmax(-1).item()
        classifier.load_state_dict(packaged_state_dict("efficientnet_lite0"))
        top = classifier(crop).argmax(-1).item()
    assert top == COFFEE_MUG
    assert random_top != COFFEE_MUG


def test_a_fresh_model_gets_the_packaged_weights_in_its_backbone(meta):
    config = ModelConfig(backbone="efficientnet_lite0", hidden_dim=64, nheads=4, enc_layers=1, dec_layers=1)
    model = build_model(config, meta)
    report = load_backbone_weights(model, config.backbone, config.backbone_weights)
    reference = packaged_state_dict("efficientnet_lite0")
    own = model.state_dict()
    for key in ("conv_stem.weight", "blocks.3.1.conv_pw.weight", "blocks.6.0.bn3.running_var"):
        torch.testing.assert_close(own[BACKBONE_PREFIX + key], reference[key])
    assert not [key for key in report.missing if key.startswith(BACKBONE_PREFIX)]
    assert "classifier" in report.summary() and "loaded 240 tensors" in report.summary()
    assert load_backbone_weights(model, config.backbone, "none") is None


@pytest.mark.parametrize(("stride", "grid"), [(8, (15, 20)), (16, (8, 10)), (32, (4, 5))])
def test_efficientnet_stride_and_detr_freezing(stride, grid):
    """Stride 16 or 8 by dilation keeps the parameters (pretrained weights load into each); pretrained: frozen batch
    norm, stem and first stage frozen; from scratch: ordinary batch norm, every parameter trains."""
    pretrained = Backbone("efficientnet_lite0", stride=stride)
    scratch = Backbone("efficientnet_lite0", stride=stride, from_scratch=True)
    assert tuple(pretrained(torch.rand(1, 3, 120, 160)).shape) == (1, 320, *grid)
    assert set(pretrained.state_dict()) <= set(scratch.state_dict())
    frozen = {name for name, p in pretrained.body.named_parameters() if not p.requires_grad}
    assert frozen and all(name.startswith(("conv_stem.", "bn1.", "blocks.0.")) for name in frozen)
    assert isinstance(pretrained.body.blocks[3][0].bn1, FrozenBatchNormAct2d)
    assert all(p.requires_grad for p in scratch.parameters())
    assert isinstance(scratch.body.blocks[3][0].bn1, BatchNormAct2d)
    assert all(p.requires_grad for p in Backbone("efficientnet_lite0", frozen_stages=0).body.blocks.parameters())


def test_any_timm_backbone_by_name_with_a_local_weights_file(meta, tmp_path):
    classifier = timm.create_model("resnet10t", pretrained=False)
    path = tmp_path / "resnet10t.pth"
    torch.save(classifier.state_dict(), path)
    config = ModelConfig(
        backbone="timm:resnet10t", backbone_weights=str(path), hidden_dim=64, nheads=4, enc_layers=1, dec_layers=1
    )
    model = build_model(config, meta)
    report = load_backbone_weights(model, config.backbone, config.backbone_weights)
    loaded = model.state_dict()[BACKBONE_PREFIX + "layer4.0.conv1.weight"]
    torch.testing.assert_close(loaded, classifier.layer4[0].conv1.weight)
    assert "fc.weight" in report.skipped
    # A file of another architecture is refused in one line, naming the file; so is a missing file.
    torch.save(timm.create_model("efficientnet_lite0").state_dict(), tmp_path / "other.pth")
    with pytest.raises(ValueError, match="backbone tensors not in the weights") as err:
        load_backbone_weights(model, config.backbone, str(tmp_path / "other.pth"))
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="does not exist"):
        load_backbone_weights(model, config.backbone, str(tmp_path / "missing.pth"))
    with pytest.raises(ValueError, match="no packaged weights"):
        load_backbone_weights(model, config.backbone, "packaged")


def test_unknown_backbones_are_refused_with_the_choices():
    for name in ("vgg16", "timm:no_such_model"):
        with pytest.raises(ValidationError, match="efficientnet_lite0"):
            ModelConfig(backbone=name)
