"""YOLOPose model: output contract, every variant trains end to end at 640x480, parameter counts, prediction."""

import numpy as np
import pytest
import torch
import trimesh
from conftest import box_object_meta
from pydantic import ValidationError
from torch import nn

from datagen.objects import ObjectSet, make_object_model
from yolopose.detections import ImageDetections
from yolopose.evaluate.inference import TIMING_WARMUP_BATCHES, infer
from yolopose.model.detector import ModelConfig, build_model, denoising_attention_mask, peaks_first, postprocess
from yolopose.model.geometry import project_points, rot6d_to_matrix
from yolopose.model.losses import LossConfig, PoseCriterion
from yolopose.model.position_encoding import PositionEmbeddingSine
from yolopose.model.transformer import recorded_cross_attention

K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
POSE_KEYS = {"pred_keypoints", "pred_centroid", "pred_depth", "pred_rot6d", "pred_R", "pred_t"}


@pytest.fixture(scope="module")
def meta():
    return box_object_meta((1, 5, 13))


def targets_for(n_per_image, num_keypoints=32):
    gen = torch.Generator().manual_seed(0)
    return [
        dict(
            labels=torch.randint(0, 3, (n,), generator=gen),
            boxes=torch.rand(n, 4, generator=gen) * 0.3 + 0.2,
            keypoints=torch.rand(n, num_keypoints, 2, generator=gen),
            R=rot6d_to_matrix(torch.randn(n, 6, generator=gen)),
            t=torch.rand(n, 3, generator=gen) + torch.tensor([-0.5, -0.5, 0.5]),
        )
        for n in n_per_image
    ]


def grad_norm(module: nn.Module) -> float:
    return sum(p.grad.abs().sum().item() for p in module.parameters() if p.grad is not None)


def forward_backward(model, meta):
    """Forward at the paper's 640x480, batch 2; loss against 4 objects; backward. Returns the output shapes."""
    outputs = model(torch.rand(2, 3, 480, 640), K)
    shapes = {k: tuple(v.shape) for k, v in outputs.items() if k != "aux_outputs"}
    assert len(outputs["aux_outputs"]) == model.config.dec_layers - 1
    assert all({k: tuple(v.shape) for k, v in aux.items()} == shapes for aux in outputs["aux_outputs"])
    losses = PoseCriterion(LossConfig(), meta)(outputs, targets_for([3, 1]))
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    for name in [
        "class_embed",
        "bbox_embed",
        "keypoint_embed",
        "translation_embed",
        "rotest",
        "query_embed",
        "input_proj",
        "transformer",
    ]:
        assert grad_norm(model.get_submodule(name)) > 0, name
    assert model.rotest.layers[0].weight.grad.abs().sum() > 0  # through the whole RotEst MLP
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    return shapes


@pytest.mark.slow
def test_full_model_trains_end_to_end_at_640x480(meta):
    """Variant A (the paper's best) with all 6 + 6 layers; the backbone trains from layer2 on, as in DETR."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone="resnet18", variant="A"), meta)
    assert forward_backward(model, meta) == {
        "pred_logits": (2, 20, 4),
        "pred_boxes": (2, 20, 4),
        "pred_keypoints": (2, 20, 32, 2),
        "pred_centroid": (2, 20, 2),
        "pred_depth": (2, 20, 1),
        "pred_rot6d": (2, 20, 6),
        "pred_R": (2, 20, 3, 3),
        "pred_t": (2, 20, 3),
    }
    body = model.backbone[0].body
    assert grad_norm(body.layer2) > 0 and grad_norm(body.layer4) > 0
    assert not any(p.requires_grad for m in (body.conv1, body.layer1) for p in m.parameters())


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["base", "B", "C"])
def test_every_variant_trains_at_640x480(meta, variant):
    """The other variants with a frozen backbone and a shallow transformer: the heads are what differs (CPU time)."""
    torch.manual_seed(0)
    config = ModelConfig(backbone="resnet18", variant=variant, train_backbone=False, enc_layers=1, dec_layers=2)
    model = build_model(config, meta)
    assert forward_backward(model, meta)["pred_R"] == (2, 20, 3, 3)
    assert all(p.grad is None for p in model.backbone.parameters())


def test_translation_is_recovered_with_the_camera(meta):
    model = build_model(ModelConfig(backbone="resnet18", dec_layers=2, enc_layers=1), meta).eval()
    K_small = K.clone()
    K_small[:, :2] *= 0.25
    with torch.no_grad():
        out = model(torch.rand(2, 3, 120, 160), K_small)
    uv = project_points(out["pred_t"][:, :, None], None, None, K_small[:, None])[:, :, 0]
    torch.testing.assert_close(uv / torch.tensor([160.0, 120.0]), out["pred_centroid"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["pred_t"][..., 2:], out["pred_depth"])
    R = out["pred_R"]
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5, rtol=0)


def test_empty_targets_and_too_many_objects(meta):
    model = build_model(ModelConfig(backbone="resnet18", num_queries=3, enc_layers=1, dec_layers=2), meta)
    images = torch.rand(2, 3, 96, 128)
    losses = PoseCriterion(LossConfig(), meta)(model(images, K), targets_for([0, 0]))
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert grad_norm(model.class_embed) > 0
    with pytest.raises(ValueError, match="4 target objects but the model predicts only 3"):
        PoseCriterion(LossConfig(), meta)(model(images, K), targets_for([1, 4]))


def frame_targets(image_size: tuple[int, int], im_ids: list[int]) -> list[dict]:
    """What the inference loop reads of a target: the frame of its detections (K, size) and the image's ids."""
    return [
        {"K": K[0], "image_size": torch.tensor(image_size), "scene_id": torch.tensor(4), "im_id": torch.tensor(i)}
        for i in im_ids
    ]


def test_inference_loop_gives_image_detections_in_pixels_and_times_after_warm_up(meta):
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta)
    images = torch.rand(2, 3, 96, 128)
    batches = [(images, K, frame_targets((96, 128), [7, 8]))] * (TIMING_WARMUP_BATCHES + 1)
    results = list(infer(model, batches, torch.device("cpu")))
    assert model.training  # the mode is restored
    times = [batch.detections[0].time_s for batch in results]
    assert times[:TIMING_WARMUP_BATCHES] == [-1.0] * TIMING_WARMUP_BATCHES and times[-1] > 0
    detections, out = results[-1].detections, results[-1].outputs
    assert [type(d) for d in detections] == [ImageDetections] * 2 and [d.im_id for d in detections] == [7, 8]
    first = detections[0]
    assert len(first) == 20 and first.keypoints_2d.shape == (20, 32, 2) and first.R.shape == (20, 3, 3)
    assert np.all(np.diff(first.score) <= 0) and set(first.obj_id) <= set(meta.obj_ids)
    best = out["pred_logits"][0].softmax(-1)[:, :-1].max(-1).values.argmax()
    cx, cy, w, h = (out["pred_boxes"][0, best] * torch.tensor([128.0, 96.0, 128.0, 96.0])).tolist()
    np.testing.assert_allclose(first.bbox[0], [cx - w / 2, cy - h / 2, w, h], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(first.t[0], out["pred_t"][0, best].numpy(), rtol=1e-5, atol=1e-6)
    strict = next(infer(model, batches, torch.device("cpu"), score_threshold=1.01))
    assert all(len(d) == 0 for d in strict.detections)


def test_plain_detr_has_class_and_box_heads_only(meta):
    model = build_model(ModelConfig(backbone="resnet18", with_pose_heads=False, enc_layers=1, dec_layers=2), meta)
    out = model(torch.rand(1, 3, 64, 64))
    assert set(out) == {"pred_logits", "pred_boxes", "aux_outputs"}
    with pytest.raises(ValueError, match="pose heads"):
        postprocess(out, K[:1], torch.tensor([[64, 64]]), meta.obj_ids)


def test_resnet50_parameter_counts(meta):
    """Counts without a forward pass. The variants' pose FFNs: RotEst and a translation network of its shape, both
    on the variant's inputs (keypoints + embedding / canonical points / class probabilities)."""
    counts = {}
    for variant in ["base", "A", "B", "C"]:
        model = build_model(ModelConfig(variant=variant), meta)
        counts[variant] = sum(p.numel() for p in model.parameters())
    plain = build_model(ModelConfig(with_pose_heads=False), meta)
    counts["detr"] = sum(p.numel() for p in plain.parameters())

    def ffn(inputs: int, outputs: int) -> int:  # six linear layers, hidden 1024
        return (inputs * 1024 + 1024) + 4 * (1024 * 1024 + 1024) + 1024 * outputs + outputs

    keypoint_head = (256 * 256 + 256) * 2 + 256 * 64 + 64
    translation_head = (256 * 256 + 256) * 2 + 256 * 3 + 3
    assert counts["base"] - counts["detr"] == keypoint_head + translation_head + ffn(64, 6)
    extra = {"A": 256, "B": 256 + 32 * 3, "C": meta.num_objects + 1}
    for variant, inputs in extra.items():
        pose = ffn(64 + inputs, 6) + ffn(64 + inputs, 3)
        assert counts[variant] - counts["detr"] == keypoint_head + pose, variant
    assert not any(isinstance(m, nn.BatchNorm2d) for m in plain.modules())  # frozen batch norm everywhere


def test_variants_have_the_papers_parameter_counts():
    """Table 4 of the paper (x 10^6) for YCB-V's 21 objects: the variants within 5 %, the differences between the
    models within 0.1 M (the table's rounding); docs/model.md ("Variants") has the arithmetic and the base's gap."""
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    ycbv = ObjectSet(tuple(make_object_model(i, f"o{i}", box, symmetric=False) for i in range(1, 22))).meta()
    paper = {"base": 48.6, "A": 53.2, "B": 53.4, "C": 52.8}
    counts = {v: sum(p.numel() for p in build_model(ModelConfig(variant=v), ycbv).parameters()) / 1e6 for v in paper}
    for variant in ("A", "B", "C"):
        assert abs(counts[variant] / paper[variant] - 1) < 0.05, (variant, counts[variant])
        assert abs((counts[variant] - counts["base"]) - (paper[variant] - paper["base"])) < 0.1, variant
    assert abs((counts["B"] - counts["A"]) - 0.2) < 0.1 and abs((counts["A"] - counts["C"]) - 0.4) < 0.1


def test_plain_detr_r50_has_detrs_parameter_count():
    """DETR-R50 on COCO (91 classes + no-object, 100 queries): DETR's training log reports 41,302,368 trainable."""
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    coco = ObjectSet(tuple(make_object_model(i, f"c{i}", box, symmetric=False) for i in range(1, 92))).meta()
    detr = build_model(ModelConfig(with_pose_heads=False, num_queries=100), coco)
    assert sum(p.numel() for p in detr.parameters() if p.requires_grad) == 41_302_368


def test_position_encoding_works_for_any_size():
    features = torch.zeros(2, 8, 7, 11)
    pos = PositionEmbeddingSine(128)(features)
    assert pos.shape == (2, 256, 7, 11) and pos.abs().max() <= 1.0
    # channel 0 is sin of the normalised y coordinate, channel 128 of x; the last row / column reaches 2 pi
    torch.testing.assert_close(pos[0, 0, :, 0], torch.sin(torch.arange(1, 8) / (7 + 1e-6) * 2 * torch.pi))
    torch.testing.assert_close(pos[0, 129, 0, :], torch.cos(torch.arange(1, 12) / (11 + 1e-6) * 2 * torch.pi))


def test_config_validation():
    with pytest.raises(ValidationError, match="divisible by nheads"):
        ModelConfig(hidden_dim=250)
    with pytest.raises(ValidationError, match="resnet50"):
        ModelConfig(backbone="vgg16")
    with pytest.raises(ValidationError, match="variant"):
        ModelConfig(variant="D")


def test_pose_geometry_stays_float32_under_autocast(meta):
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta).eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(2, 3, 96, 128), K)
    assert out["pred_logits"].dtype == torch.bfloat16
    assert out["pred_R"].dtype == out["pred_t"].dtype == torch.float32
    R = out["pred_R"]
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5, rtol=0)


def test_inference_skips_auxiliary_layers_with_the_same_final_outputs(meta):
    model = build_model(ModelConfig(backbone="resnet18", variant="A", enc_layers=1, dec_layers=3), meta).eval()
    images = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        full = model(images, K[:1], with_aux=True)
        final_only = model(images, K[:1])
    assert "aux_outputs" not in final_only and len(full["aux_outputs"]) == 2
    for name, value in final_only.items():
        torch.testing.assert_close(value, full[name])


def test_backbone_from_scratch_trains_every_layer_with_batch_norm(meta):
    pretrained_style = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1), meta)
    scratch = build_model(
        ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1, backbone_from_scratch=True), meta
    )
    body = dict(scratch.backbone[0].body.named_parameters())
    assert all(p.requires_grad for p in body.values())
    assert isinstance(scratch.backbone[0].body.bn1, nn.BatchNorm2d)
    assert not pretrained_style.backbone[0].body.conv1.weight.requires_grad
    # Same state names (but batch norm's counter): a checkpoint of either kind loads into the other's weights.
    scratch_keys = {k for k in scratch.state_dict() if not k.endswith("num_batches_tracked")}
    assert set(pretrained_style.state_dict()) == scratch_keys


@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_stride_16_and_8_backbones_double_the_feature_resolution_with_the_same_parameters(backbone, meta):
    small = dict(backbone=backbone, hidden_dim=64, nheads=4, enc_layers=1, dec_layers=1, dim_feedforward=64)
    models = {s: build_model(ModelConfig(backbone_stride=s, **small), meta) for s in (32, 16, 8)}
    images = torch.rand(1, 3, 72, 96)
    shapes = {s: tuple(m.backbone[0](images).shape[-2:]) for s, m in models.items()}
    assert shapes == {32: (3, 3), 16: (5, 6), 8: (9, 12)}
    # Same parameter names and shapes: a pretrained (stride-32) checkpoint loads into each.
    models[16].load_state_dict(models[32].state_dict())
    models[8].load_state_dict(models[32].state_dict())
    with pytest.raises(ValidationError):
        ModelConfig(backbone_stride=4)


def test_dense_class_head_and_input_norm(meta):
    config = ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=2, dense_class_head=True, input_norm=True)
    model = build_model(config, meta)
    assert isinstance(model.input_norm, nn.GroupNorm)
    outputs = model(torch.rand(2, 3, 96, 128), K)
    assert outputs["dense_logits"].shape == (2, 3, 4, 3)  # (B, h, w, objects) of the stride-32 features
    model.eval()
    assert "dense_logits" not in model(torch.rand(1, 3, 96, 128), K[:1])  # a training signal only
    with pytest.raises(ValidationError, match="divisible by 32"):
        ModelConfig(hidden_dim=48, nheads=4, input_norm=True)


def test_query_selection_starts_the_decoder_from_the_top_scoring_encoder_tokens(meta):
    config = ModelConfig(
        backbone="resnet18", enc_layers=1, dec_layers=2, num_queries=5, dense_class_head=True, query_selection=True
    )
    model = build_model(config, meta)
    seen = {}
    model.dense_class_embed.register_forward_hook(lambda m, args, out: seen.update(scores=out.amax(-1)))
    model.transformer.decoder.register_forward_pre_hook(lambda m, args: seen.update(decoder_inputs=args))
    model(torch.rand(2, 3, 96, 128), K)
    tgt, memory, pos, query_pos, _ = seen["decoder_inputs"]  # no self-attention mask: no denoising queries
    top = seen["scores"].topk(5, dim=1).indices  # 3 x 4 = 12 tokens per image
    for b in range(2):
        torch.testing.assert_close(tgt[b], memory[b, top[b]])
        torch.testing.assert_close(query_pos[b], pos[b, top[b]] + model.query_embed.weight)
    assert not torch.equal(tgt[0], tgt[1])  # the queries depend on the image from the start
    with pytest.raises(ValueError, match="picks 20 queries from 12 feature tokens"):
        build_model(config.model_copy(update={"num_queries": 20}), meta)(torch.rand(1, 3, 96, 128), K[:1])
    with pytest.raises(ValidationError, match="query_selection needs dense_class_head"):
        ModelConfig(query_selection=True)


def test_recorded_cross_attention_is_opt_in_and_changes_nothing(meta):
    model = build_model(ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=2, hidden_dim=32, nheads=2), meta)
    model.eval()
    images = torch.rand(2, 3, 64, 96)  # a 2 x 3 feature map at stride 32
    with torch.no_grad():
        plain = model(images, K)
        with recorded_cross_attention(model.transformer) as attention:
            recorded = model(images, K)
        after = model(images, K)
    assert len(attention) == 1, "one record per forward inside the block, none after it"
    weights = attention[0]
    assert weights.shape == (2, model.config.num_queries, 2, 3)
    torch.testing.assert_close(weights.sum((-2, -1)), torch.ones(2, model.config.num_queries))
    for name, value in plain.items():
        torch.testing.assert_close(recorded[name], value)
        torch.testing.assert_close(after[name], value)
    # The layers themselves ask for no weights: outside the block nothing computes them.
    assert (
        not model.transformer._forward_pre_hooks
        and not model.transformer.decoder.layers[-1].multihead_attn._forward_hooks
    )


def test_reference_points_box_keypoints_and_peak_selection(meta):
    """With reference points every selected query starts its box centre and centroid on its token's cell; box-frame
    keypoints are the box centre plus box-size-scaled offsets, and RotEst reads those offsets and the box."""
    config = ModelConfig(
        backbone="resnet18", enc_layers=1, dec_layers=2, num_queries=5, dense_class_head=True, query_selection=True,
        reference_points=True, query_peaks=True, keypoint_frame="box",
    )  # fmt: skip
    model = build_model(config, meta)
    assert model.rotest.layers[0].in_features == 2 * 32 + 4
    last_box, last_translation = model.bbox_embed.layers[-1], model.translation_embed.layers[-1]
    with torch.no_grad():  # zero offsets: the predictions are the reference points themselves
        for layer in (last_box, last_translation):
            layer.weight.zero_()
            layer.bias.zero_()
    seen = {}
    model.dense_class_embed.register_forward_hook(lambda m, args, out: seen.update(scores=out.amax(-1)))
    model.keypoint_embed.register_forward_hook(lambda m, args, out: seen.update(offsets=out))
    outputs = model(torch.rand(2, 3, 96, 128), K)  # a 3 x 4 token grid
    centres = torch.tensor([[(x + 0.5) / 4, (y + 0.5) / 3] for y in range(3) for x in range(4)])
    for b in range(2):
        top = peaks_first(seen["scores"][b : b + 1], torch.Size([3, 4])).topk(5, dim=1).indices[0]
        torch.testing.assert_close(outputs["pred_boxes"][b, :, :2], centres[top])
        torch.testing.assert_close(outputs["pred_centroid"][b], centres[top])
    boxes, offsets = outputs["pred_boxes"], seen["offsets"][-1].unflatten(-1, (32, 2))  # the last decoder layer
    torch.testing.assert_close(outputs["pred_keypoints"], boxes[..., None, :2] + boxes[..., None, 2:] * offsets)
    outputs["pred_R"].sum().backward()  # the rotation path reaches the keypoint head through the offsets
    assert model.keypoint_embed.layers[0].weight.grad is not None
    with pytest.raises(ValidationError, match="reference_points needs query_selection"):
        ModelConfig(reference_points=True)


def test_peaks_come_first_in_their_own_order():
    scores = torch.tensor([[0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.9, 0.0, 0.95]])  # a 3 x 3 grid
    assert peaks_first(scores, torch.Size([3, 3])).topk(4).indices.tolist() == [[1, 8, 6, 2]]


def test_denoising_queries_leave_the_matching_queries_outputs_unchanged(meta):
    """dn_groups adds, in training only, one query per target and group matched to it by construction; the attention
    mask keeps the matching queries' outputs exactly what they are without them."""
    config = ModelConfig(
        backbone="resnet18", enc_layers=1, dec_layers=2, num_queries=5, dropout=0.0, rotest_dropout=0.0,
        dense_class_head=True,
        query_selection=True, reference_points=True, keypoint_frame="box", dn_groups=2,
    )  # fmt: skip
    model = build_model(config, meta)
    images, targets = torch.rand(2, 3, 96, 128), targets_for([3, 1])
    with_dn = model(images, K, targets=targets)
    without = model(images, K)
    assert "dn_outputs" not in without
    torch.testing.assert_close(with_dn["pred_boxes"], without["pred_boxes"])
    torch.testing.assert_close(with_dn["pred_R"], without["pred_R"])
    assert len(with_dn["dn_outputs"]) == config.dec_layers
    assert len(model(images, K, with_aux=False, targets=targets)["dn_outputs"]) == 1  # the last layer's
    assert with_dn["dn_outputs"][-1]["pred_boxes"].shape == (2, 2 * 3, 4)  # 2 groups of the batch's most objects
    assert with_dn["dn_outputs"][-1]["query_valid"].tolist() == [[True] * 6, [True, False, False] * 2]
    queries, target_ids = with_dn["dn_indices"][1]
    assert queries.tolist() == [0, 3] and target_ids.tolist() == [0, 0]
    losses = PoseCriterion(LossConfig(), meta)(with_dn, targets)
    losses["loss"].backward()
    assert model.dn_label_embed.weight.grad.abs().sum() > 0
    model.eval()
    assert "dn_outputs" not in model(images, K, targets=targets)  # inference never sees the ground truth
    with pytest.raises(ValidationError, match="dn_groups needs reference_points"):
        ModelConfig(dn_groups=2)


def test_denoising_attention_mask_separates_groups_and_hides_padding():
    padding = torch.tensor([[False, True, False, True]])  # 2 groups of 2, the second of each padding
    blocked = denoising_attention_mask(2, padding, groups=2, nheads=3)
    assert blocked.shape == (3, 6, 6)
    assert torch.equal(blocked[0], blocked[2])
    expected = torch.tensor(
        [  # queries: matching 0, 1; group 0: 2, 3 (padding); group 1: 4, 5 (padding)
            [0, 0, 1, 1, 1, 1],
            [0, 0, 1, 1, 1, 1],
            [0, 0, 0, 1, 1, 1],
            [0, 0, 0, 0, 1, 1],
            [0, 0, 1, 1, 0, 1],
            [0, 0, 1, 1, 0, 0],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(blocked[0], expected)


def test_dense_pose_head_predicts_every_tokens_pose_from_its_cell(meta):
    config = ModelConfig(backbone="resnet18", enc_layers=1, dec_layers=1, dense_class_head=True, dense_pose_head=True)
    model = build_model(config, meta)
    with torch.no_grad():  # zero offsets: every token's keypoints and centroid are its cell's centre
        model.dense_pose_embed.layers[-1].weight.zero_()
        model.dense_pose_embed.layers[-1].bias.zero_()
    dense = model(torch.rand(2, 3, 96, 128), K)["dense_pose"]  # a 3 x 4 grid
    assert dense["keypoints"].shape == (2, 3, 4, 32, 2) and dense["depth"].shape == (2, 3, 4, 1)
    torch.testing.assert_close(dense["centroid"][0, 2, 1], torch.tensor([1.5 / 4, 2.5 / 3]))
    torch.testing.assert_close(dense["keypoints"][1, 0, 3, 7], torch.tensor([3.5 / 4, 0.5 / 3]))
    model.eval()
    assert "dense_pose" not in model(torch.rand(1, 3, 96, 128), K[:1])
    with pytest.raises(ValidationError, match="dense_pose_head needs dense_class_head"):
        ModelConfig(dense_pose_head=True)
