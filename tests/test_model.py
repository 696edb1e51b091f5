"""Tests of the MOTPose network: config, backbone, encodings, transformer, heads, fusion, geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from motpose_core import geometry as npg
from motpose_core.model import geometry as tg
from motpose_core.model.backbone import Backbone, FrozenBatchNorm2d, ResNet
from motpose_core.model.config import ModelConfig
from motpose_core.model.heads import DetectionHeads, PoseHeads, decode_pose
from motpose_core.model.motpose import MOTPose
from motpose_core.model.position_encoding import (
    PositionEmbeddingSine,
    box_sine_encoding,
    relative_frame_encoding,
)
from motpose_core.model.preprocess import normalize_images
from motpose_core.model.query_selection import BOX_PRIOR, QuerySelection, cell_anchors
from motpose_core.model.roi import CONTEXT, GRID, REDUCED_CHANNELS, RoIFeatures
from motpose_core.model.temporal import TEFM, TOFM, cross_attention
from motpose_core.model.transformer import Transformer

W, H, T, N, D = 64, 48, 3, 5, 32


def tiny_cfg(**overrides) -> ModelConfig:
    values = dict(backbone="resnet18", d_model=D, nheads=2, enc_layers=1, dec_layers=2, dim_feedforward=64,
                  num_queries=N, image_size=(W, H), window=T, dropout=0.0, f_train=60.0)
    values.update(overrides)
    return ModelConfig(**values)


def camera(batch: int = 2, frames: int = T) -> torch.Tensor:
    K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
    return K.expand(batch, frames, 3, 3).clone()


def weighted_sum(tensors) -> torch.Tensor:
    """A loss with random weights (plain sums vanish through LayerNorm and softmax)."""
    gen = torch.Generator().manual_seed(1)
    return sum((x * torch.randn(x.shape, generator=gen)).sum() for x in tensors)


def output_tensors(out: dict):
    for key, value in out.items():
        if key == "aux_outputs":
            for layer in value:
                yield from output_tensors(layer)
        else:
            yield value


def assert_all_grads(module: torch.nn.Module) -> None:
    missing = [n for n, p in module.named_parameters()
               if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all()
                                       or p.grad.abs().sum() == 0)]
    assert not missing, f"no gradient for {missing}"


def perturb_zero_init(model: torch.nn.Module) -> None:
    """Move all-zero parameters off zero: they block some gradients on the very first step only.

    Zero-initialised last layers (pose heads) block the layers before them, and the first decoder
    layer's self-attention acts on DETR's all-zero target, so its weights see a gradient only
    once the (zero-initialised) biases have moved.
    """
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad and p.abs().sum() == 0:
                p.normal_(0, 0.01)


def reloaded(model: MOTPose, dropped: str, **changes) -> MOTPose:
    """The model's config with `changes`, in eval mode, holding the model's weights but those whose names
    start with `dropped` (a reader or head the changed config leaves out)."""
    other = MOTPose(dataclasses.replace(model.cfg, **changes))
    other.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith(dropped)})
    return other.eval()


# ---- config --------------------------------------------------------------------------------------
def test_config_defaults_are_the_papers():
    cfg = ModelConfig()
    assert (cfg.backbone, cfg.d_model, cfg.nheads) == ("resnet50", 256, 8)
    assert (cfg.enc_layers, cfg.dec_layers) == (6, 6)
    assert (cfg.dim_feedforward, cfg.num_queries, cfg.window, cfg.image_size) == (2048, 30, 8, (640, 480))
    assert cfg.num_classes == 21 and cfg.temporal_fusion and cfg.pretrained is None


def test_config_from_dict_round_trip_and_errors():
    cfg = tiny_cfg()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="'bogus'"):
        ModelConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="'backbone'"):
        ModelConfig.from_dict({"backbone": "vgg16"}, source="cfg.yaml")
    with pytest.raises(ValueError, match=r"cfg\.yaml.*'image_size'"):
        ModelConfig.from_dict({"image_size": [64]}, source="cfg.yaml")
    with pytest.raises(ValueError, match="'nheads'"):
        ModelConfig.from_dict({"d_model": 30, "nheads": 8})
    with pytest.raises(ValueError, match="'dropout'"):
        ModelConfig.from_dict({"dropout": 1.5})
    with pytest.raises(ValueError, match="'window'"):
        ModelConfig.from_dict({"window": 1})
    assert ModelConfig.from_dict({"window": 1, "temporal_fusion": False}).window == 1
    with pytest.raises(ValueError, match="'tefm_norm_init'"):
        ModelConfig.from_dict({"tefm_norm_init": 0})
    assert ModelConfig.from_dict({"tefm_norm_init": 1}).tefm_norm_init == 1.0


# ---- backbone ------------------------------------------------------------------------------------
def torchvision_resnet_keys(blocks: tuple[int, ...], bottleneck: bool) -> set[str]:
    """The state-dict keys torchvision's resnet18/34/50 have, written out from its naming scheme."""
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    keys = {"conv1.weight", "fc.weight", "fc.bias"} | {f"bn1.{s}" for s in bn}
    convs = 3 if bottleneck else 2
    for stage, count in enumerate(blocks, start=1):
        for b in range(count):
            prefix = f"layer{stage}.{b}"
            for c in range(1, convs + 1):
                keys.add(f"{prefix}.conv{c}.weight")
                keys |= {f"{prefix}.bn{c}.{s}" for s in bn}
            if b == 0 and (stage > 1 or bottleneck):
                keys.add(f"{prefix}.downsample.0.weight")
                keys |= {f"{prefix}.downsample.1.{s}" for s in bn}
    return keys


@pytest.mark.parametrize(("name", "blocks", "bottleneck"), [
    ("resnet18", (2, 2, 2, 2), False), ("resnet34", (3, 4, 6, 3), False), ("resnet50", (3, 4, 6, 3), True)])
def test_resnet_has_torchvision_keys(name, blocks, bottleneck):
    ours = set(ResNet(name).state_dict())
    expected = {k for k in torchvision_resnet_keys(blocks, bottleneck)
                if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
    assert ours == expected


def test_torchvision_state_dict_file_loads(tmp_path):
    source = ResNet("resnet18")
    state = dict(source.state_dict())
    for key in torchvision_resnet_keys((2, 2, 2, 2), bottleneck=False):
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(7)
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    state["layer3.1.bn2.running_mean"] = torch.randn(256)
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(state, path)
    backbone = Backbone("resnet18", D, pretrained=path)
    assert torch.equal(backbone.body.layer3[1].bn2.running_mean, state["layer3.1.bn2.running_mean"])
    assert torch.equal(backbone.body.conv1.weight, state["conv1.weight"])
    with pytest.raises(FileNotFoundError, match=r"missing\.pth"):
        Backbone("resnet18", D, pretrained=tmp_path / "missing.pth")
    torch.save({k: v for k, v in state.items() if k != "conv1.weight"}, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match=r"partial\.pth"):
        Backbone("resnet18", D, pretrained=tmp_path / "partial.pth")


def test_backbone_shapes_gradients_and_frozen_parts():
    backbone = Backbone("resnet18", D)
    frozen = [n for n, p in backbone.named_parameters() if not p.requires_grad]
    assert frozen and all(n.startswith(("body.conv1.", "body.layer1.")) for n in frozen)
    assert all(p.requires_grad for n, p in backbone.named_parameters() if n.startswith("body.layer2."))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in backbone.modules())
    assert not list(FrozenBatchNorm2d(4).parameters())
    stats = {k: v.clone() for k, v in backbone.state_dict().items()}
    backbone.train()
    out = backbone(torch.randn(2, 3, H, W))
    assert out.shape == (2, D, H // 32 + (H % 32 > 0), W // 32)
    weighted_sum([out]).backward()
    assert_all_grads(backbone)
    assert all(p.grad is None for p in backbone.parameters() if not p.requires_grad)
    assert all(torch.equal(v, backbone.state_dict()[k]) for k, v in stats.items())


def test_resnet_forward_equals_the_plain_nchw_computation():
    """The trunk runs in channels-last memory (faster on CPU); its values are those of the plain
    NCHW sequence of the same modules, and its output is channels-last."""
    body = ResNet("resnet18", "group", stages=3).eval()
    x = torch.randn(2, 3, H, W)
    plain = body.relu(body.bn1(body.conv1(x)))
    plain = body.layer3(body.layer2(body.layer1(body.maxpool(plain))))
    assert plain.is_contiguous()
    out = body(x)
    # to fp32 rounding: the two layouts' kernels sum in different orders (up to 2e-6 relative, measured
    # on an AMD EPYC); a layout mistake would differ by the values' own size
    assert out.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(out, plain, rtol=1e-4, atol=1e-4)


def test_group_norm_backbone_trains_everything_from_scratch(tmp_path):
    backbone = Backbone("resnet18", D, norm="group", freeze_stem=False)
    norms = [m for m in backbone.body.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert len(norms) == 20 and not any(isinstance(m, FrozenBatchNorm2d) for m in backbone.modules())
    assert torch.count_nonzero(backbone.body.layer2[1].bn2.weight) == 0  # zero-init residual branch
    assert torch.count_nonzero(backbone.body.layer2[1].bn1.weight) == 128
    assert all(p.requires_grad for p in backbone.parameters())
    images = torch.randn(2, 3, H, W)
    # At initialisation every residual block is the identity on its shortcut, so activations stay
    # normalised through the depth (frozen BatchNorm at its initial values normalises nothing).
    assert 0.05 < backbone.body(images).std().item() < 5.0
    perturb_zero_init(backbone)
    weighted_sum([backbone(images)]).backward()
    assert_all_grads(backbone)
    imagenet = {k: v for k, v in Backbone("resnet18", D).body.state_dict().items()}
    torch.save(imagenet, tmp_path / "imagenet.pth")
    with pytest.raises(ValueError, match=r"imagenet\.pth: holds ImageNet BatchNorm weights.*'frozen_bn'"):
        Backbone("resnet18", D, pretrained=tmp_path / "imagenet.pth", norm="group")
    with pytest.raises(ValueError, match="'backbone_norm'"):
        ModelConfig.from_dict({"backbone_norm": "batch"})
    with pytest.raises(ValueError, match="'freeze_stem'"):
        ModelConfig.from_dict({"freeze_stem": "no"})
    model = MOTPose(tiny_cfg(backbone_norm="group", freeze_stem=False))
    assert all(p.requires_grad for p in model.backbone.parameters())
    # A frozen random stem keeps its layer1 branches (zero-initialised they would stay zero).
    frozen_stem = Backbone("resnet18", D, norm="group")
    assert torch.count_nonzero(frozen_stem.body.layer1[0].bn2.weight) == 64
    assert torch.count_nonzero(frozen_stem.body.layer2[0].bn2.weight) == 0
    assert not frozen_stem.body.layer1[0].bn2.weight.requires_grad


def test_three_stage_backbone_has_stride_16_and_loads_imagenet_files(tmp_path):
    """stages=3 stops after layer3: stride 16, 256 channels, no layer4 parameters; a full
    torchvision-named state dict loads (its layer4 and fc are dropped)."""
    full = Backbone("resnet18", D)
    short = Backbone("resnet18", D, norm="group", stages=3)
    assert not any(k.startswith("body.layer4.") for k in short.state_dict())
    assert short.body.num_channels == 256
    out = short(torch.randn(2, 3, H, W))
    assert out.shape == (2, D, -(-H // 16), W // 16)
    perturb_zero_init(short)
    weighted_sum([short(torch.randn(2, 3, H, W))]).backward()
    assert_all_grads(short)
    state = {k.removeprefix("body."): v for k, v in full.state_dict().items() if k.startswith("body.")}
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)
    torch.save(state, tmp_path / "resnet18.pth")
    loaded = Backbone("resnet18", D, pretrained=tmp_path / "resnet18.pth", stages=3)
    assert torch.equal(loaded.body.layer3[1].conv2.weight, full.body.layer3[1].conv2.weight)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(loaded.body) < 0.3 * count(full.body)
    for bad in (2, 5, True, "3"):
        with pytest.raises(ValueError, match="'backbone_stages'"):
            ModelConfig.from_dict({"backbone_stages": bad})
    with pytest.raises(ValueError, match="'encoder_class_head'"):
        ModelConfig.from_dict({"encoder_class_head": 1})


def test_encoder_class_head_gives_a_class_per_cell_of_every_frame():
    cfg = tiny_cfg(encoder_class_head=True, backbone_stages=3)
    model = MOTPose(cfg)
    images, K = torch.rand(2, T, 3, H, W), torch.eye(3).expand(2, T, 3, 3).clone()
    out = model(images, K)
    assert out["enc_logits"].shape == (2, T, -(-H // 16), W // 16, cfg.num_classes + 1)
    assert "enc_logits" not in MOTPose(tiny_cfg())(images, K)
    weighted_sum([out["enc_logits"]]).backward()
    assert model.encoder_class_head.weight.grad.abs().sum() > 0
    assert model.backbone.input_proj.weight.grad.abs().sum() > 0


QS = dict(encoder_class_head=True, query_selection=True, backbone_stages=3)  # 4 x 3 cells at 64 x 48


def test_query_selection_config_is_validated():
    with pytest.raises(ValueError, match=r"'query_selection'.*encoder_class_head"):
        ModelConfig.from_dict({"query_selection": True})
    with pytest.raises(ValueError, match="'query_selection'"):
        ModelConfig.from_dict({"query_selection": "yes", "encoder_class_head": True})
    with pytest.raises(ValueError, match=r"'d_model'.*divisible by 8"):
        ModelConfig.from_dict({"query_selection": True, "encoder_class_head": True, "d_model": 36,
                               "nheads": 2})
    cfg = tiny_cfg(**QS)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_query_selection_takes_the_most_confident_cells_and_their_proposals():
    torch.manual_seed(0)
    select = QuerySelection(D, 3)
    memory = torch.randn(2, 3, 4, D, requires_grad=True)  # (M, h, w, d)
    proposals = select.proposals(memory)
    # the zero-initialised box MLP starts every proposal as its cell's anchor
    assert torch.allclose(proposals, cell_anchors(3, 4).expand(2, -1, -1, -1), atol=1e-5)
    assert torch.allclose(cell_anchors(3, 4)[1, 2], torch.tensor([2.5 / 4, 1.5 / 3, BOX_PRIOR, BOX_PRIOR]))
    logits = torch.zeros(2, 3, 4, 22)
    logits[..., -1] = 5.0  # mostly no-object ...
    best = [(2, 1), (0, 3), (1, 0)]  # ... but these cells are objects, most confident first
    for rank, (i, j) in enumerate(best):
        logits[0, i, j, rank + 4] = 12.0 - rank  # any object class counts
    logits[1, 0, 0, 0] = 20.0
    content, position, reference = select(memory, logits, proposals)
    assert content.shape == position.shape == (2, 3, D) and reference.shape == (2, 3, 4)
    for rank, (i, j) in enumerate(best):
        assert torch.equal(content[0, rank], memory[0, i, j])
        assert torch.equal(reference[0, rank], proposals[0, i, j])
    assert torch.equal(content[1, 0], memory[1, 0, 0])
    assert not reference.requires_grad and position.requires_grad
    weighted_sum([content]).backward()
    assert memory.grad[0, 2, 1].abs().sum() > 0 and memory.grad[0, 2, 2].abs().sum() == 0
    with pytest.raises(ValueError, match="num_queries=3"):
        select(memory[:, :1, :2], logits[:, :1, :2], proposals[:, :1, :2])


def test_heads_refine_reference_boxes_and_centre_keypoints_on_them():
    heads = DetectionHeads(D, 21)
    heads.bbox_embed.zero_last()
    heads.keypoint_embed.zero_last()
    reference = torch.rand(2, N, 4) * 0.8 + 0.1
    out = heads(torch.randn(2, N, D), reference)
    assert torch.allclose(out["pred_boxes"], reference, atol=1e-5)
    assert torch.allclose(out["pred_keypoints"], reference[..., None, :2].expand(2, N, 32, 2), atol=1e-6)
    assert torch.allclose(heads(torch.randn(2, N, D))["pred_keypoints"], torch.full((2, N, 32, 2), 0.5))


def test_keypoints_in_box_follow_the_predicted_box():
    heads = DetectionHeads(D, 21, keypoints_in_box=True)
    emb = torch.randn(2, N, D)
    out = heads(emb)
    offsets = heads.keypoint_embed(emb).unflatten(-1, (32, 2))
    box = out["pred_boxes"][..., None, :]  # (2, N, 1, 4)
    assert torch.allclose(out["pred_keypoints"], box[..., :2] + box[..., 2:] * offsets, atol=1e-6)
    assert torch.allclose(heads.keypoints(emb), out["pred_keypoints"])  # the frame-state path agrees
    heads.keypoint_embed.zero_last()
    assert torch.allclose(heads(emb)["pred_keypoints"], box[..., :2].expand(2, N, 32, 2))
    with pytest.raises(ValueError, match="'keypoints_in_box'"):
        ModelConfig.from_dict({"keypoints_in_box": "yes"})
    model = MOTPose(tiny_cfg(keypoints_in_box=True)).train()
    perturb_zero_init(model)
    weighted_sum(output_tensors(model(torch.rand(1, T, 3, H, W), camera(1)))).backward()
    assert_all_grads(model)


def test_rotation_from_embedding_reads_the_embedding_and_everything_trains():
    pose_heads = PoseHeads(D, depth_prior=1.0, rotation_from_embedding=True)
    perturb_zero_init(pose_heads)
    keypoints, emb = torch.rand(2, N, 32, 2), torch.randn(2, N, D)
    pose, other = pose_heads(keypoints, emb), pose_heads(keypoints, emb + 1.0)
    assert not torch.allclose(pose[..., :6], other[..., :6])  # the rotation sees the embedding
    assert torch.allclose(pose[..., 6:], other[..., 6:])  # the translation does not
    with pytest.raises(ValueError, match="embeddings"):
        pose_heads(keypoints)
    with pytest.raises(ValueError, match="'rotation_from_embedding'"):
        ModelConfig.from_dict({"rotation_from_embedding": 1})
    model = MOTPose(tiny_cfg(rotation_from_embedding=True)).train()
    perturb_zero_init(model)
    out = model(torch.rand(1, T, 3, H, W), camera(1))
    weighted_sum(output_tensors(out)).backward()
    assert_all_grads(model)


def test_rotation_init_norm_starts_at_identity_and_turns_further():
    keypoints = torch.rand(2, N, 32, 2)
    angles = []
    for norm in (1.0, 0.1):
        pose_heads = PoseHeads(D, depth_prior=1.0, rotation_init_norm=norm)
        K = camera()[:, 0]
        start = decode_pose(pose_heads(keypoints), K, (W, H), f_train=60.0)["pred_R"]
        assert torch.allclose(start, torch.eye(3).expand(2, N, 3, 3), atol=1e-6)
        with torch.no_grad():  # the same small change of the head's output for both
            pose_heads.rotation_embed.layers[-1].bias.copy_(torch.tensor([0.0, 0.05, 0.0, 0.0, 0.0, 0.0]))
            R = decode_pose(pose_heads(keypoints), K, (W, H), f_train=60.0)["pred_R"][0, 0]
        angles.append(math.degrees(math.acos((float(torch.trace(R)) - 1.0) / 2.0)))
    assert angles[0] == pytest.approx(math.degrees(math.atan(0.05)), abs=1e-3)
    assert angles[1] == pytest.approx(math.degrees(math.atan(0.5)), abs=1e-3)
    with pytest.raises(ValueError, match="rotation_init_norm"):
        ModelConfig.from_dict({"rotation_init_norm": 0.0})


def test_query_selection_model_outputs_and_every_parameter_trains():
    cfg = tiny_cfg(**QS)
    model = MOTPose(cfg).train()
    assert not hasattr(model, "query_embed")
    perturb_zero_init(model)
    out = model(torch.rand(2, T, 3, H, W), camera(), all_frames=True)
    assert out["enc_boxes"].shape == (2, T, 3, 4, 4) and out["pred_boxes"].shape == (2, N, 4)
    assert out["frame_references"].shape == (2, T, N, 4) and not out["frame_references"].requires_grad
    assert ((out["enc_boxes"] > 0) & (out["enc_boxes"] < 1)).all()
    hs, reference, read, roi = model.encode_frames(torch.rand(3, 3, H, W))
    assert hs.shape == (cfg.dec_layers, 3, N, D) and reference.shape == (3, N, 4) and read is roi is None
    tensors = list(output_tensors({k: v for k, v in out.items() if k != "frame_outputs"}))
    for frame in out["frame_outputs"]:
        tensors += list(output_tensors(frame))
    weighted_sum(tensors).backward()
    assert_all_grads(model)
    assert MOTPose(tiny_cfg()).encode_frames(torch.rand(1, 3, H, W))[1] is None


def test_box_sine_encoding():
    boxes = torch.tensor([[0.25, 0.5, 0.1, 0.2], [0.25, 0.5, 0.1, 0.3]])
    enc = box_sine_encoding(boxes, D)
    assert enc.shape == (2, D)
    per = D // 4  # features per box value, cx first: sin(cx * 2 pi) is feature 0, cos feature 1
    assert enc[0, 0].item() == pytest.approx(math.sin(0.25 * 2 * math.pi), abs=1e-6)
    assert enc[0, 1].item() == pytest.approx(math.cos(0.25 * 2 * math.pi), abs=1e-6)
    assert enc[0, per].item() == pytest.approx(math.sin(0.5 * 2 * math.pi), abs=1e-6)
    assert torch.equal(enc[0, :3 * per], enc[1, :3 * per]) and not torch.equal(enc[0], enc[1])
    assert box_sine_encoding(boxes[None], D).shape == (1, 2, D)
    with pytest.raises(ValueError, match="divisible by 8"):
        box_sine_encoding(boxes, 36)


# ---- position encodings ------------------------------------------------------------------------
def test_sine_position_encoding():
    pos = PositionEmbeddingSine(D)(torch.zeros(2, D, 3, 4))
    assert pos.shape == (2, D, 3, 4)
    # feature 0 is sin of the y position normalised to 2*pi; feature d/2 the same for x.
    assert torch.allclose(pos[0, 0, :, 0], torch.sin(torch.arange(1, 4) / 3 * 2 * math.pi), atol=1e-5)
    assert torch.allclose(pos[0, D // 2, 0, :], torch.sin(torch.arange(1, 5) / 4 * 2 * math.pi), atol=1e-5)
    flat = pos[0].flatten(1).T  # (12, d)
    assert torch.cdist(flat, flat).add(torch.eye(12)).min() > 1e-3


def test_relative_frame_encoding():
    rfe = relative_frame_encoding(torch.arange(T + 2), D)
    assert rfe.shape == (T + 2, D)
    assert torch.allclose(rfe[0], torch.tensor([0.0, 1.0] * (D // 2)))
    assert torch.cdist(rfe, rfe).add(torch.eye(T + 2)).min() > 1e-2


# ---- transformer and heads ----------------------------------------------------------------------
def test_transformer_returns_every_decoder_layer():
    tr = Transformer(D, 2, 1, 3, 64, 0.0)
    perturb_zero_init(tr)
    feats, pos = torch.randn(2, D, 2, 2, requires_grad=True), torch.randn(2, D, 2, 2)
    queries = torch.randn(N, D, requires_grad=True)
    hs, memory = tr(feats, pos, queries)
    assert hs.shape == (3, 2, N, D) and memory.shape == (2, 4, D)
    weighted_sum([hs]).backward()
    assert_all_grads(tr)
    assert feats.grad.abs().sum() > 0 and queries.grad.abs().sum() > 0


def test_heads_shapes_priors_and_initial_pose():
    heads, pose_heads = DetectionHeads(D, 21), PoseHeads(D, depth_prior=0.8)
    out = heads(torch.randn(2, N, D))
    assert out["pred_logits"].shape == (2, N, 22) and out["pred_boxes"].shape == (2, N, 4)
    assert out["pred_keypoints"].shape == (2, N, 32, 2)
    assert ((out["pred_boxes"] > 0) & (out["pred_boxes"] < 1)).all()
    prior = heads.class_embed.bias.softmax(-1)
    assert torch.allclose(prior[:-1], torch.full((21,), 0.01)) and abs(prior[-1] - 0.79) < 1e-5
    pose = pose_heads(out["pred_keypoints"])
    assert pose.shape == (2, N, 9)
    K = camera()[:, 0]
    dec = decode_pose(pose, K, (W, H), f_train=60.0)
    assert torch.allclose(dec["pred_R"], torch.eye(3).expand(2, N, 3, 3), atol=1e-6)
    centroid = out["pred_keypoints"].mean(-2) * torch.tensor([W, H]) - 0.5  # pixel centres
    assert torch.allclose(dec["pred_uvz"][..., :2], centroid, atol=1e-5)
    assert torch.allclose(dec["pred_uvz"][..., 2], torch.full((2, N), 0.8 * 61.0 / 60.0))
    perturb_zero_init(pose_heads)
    weighted_sum([*out.values(), pose_heads(out["pred_keypoints"])]).backward()
    assert_all_grads(heads)
    assert_all_grads(pose_heads)


def test_decode_pose_backprojects_with_the_frames_camera():
    pose = torch.randn(1, 4, 9)
    K = torch.tensor([[[100.0, 0, 30], [0, 120.0, 20], [0, 0, 1]]])
    out = decode_pose(pose, K, (W, H), f_train=55.0)
    uv = tg.project(out["pred_t"][:, :, None], K[:, None])[:, :, 0]
    assert torch.allclose(uv, pose[..., 6:8] * torch.tensor([W, H]) - 0.5, atol=1e-4)  # n = (u + 0.5) / W
    assert torch.allclose(out["pred_t"][..., 2], pose[..., 8].exp() * 110.0 / 55.0)
    # A camera with twice the focal length sees the same image at twice the depth.
    K2 = K.clone()
    K2[:, 0, 0] *= 2
    K2[:, 1, 1] *= 2
    assert torch.allclose(decode_pose(pose, K2, (W, H), 55.0)["pred_t"][..., 2], 2 * out["pred_t"][..., 2])


# ---- temporal fusion ----------------------------------------------------------------------------
def test_tefm_and_tofm_shapes_gradients_and_empty_past():
    tefm, tofm = TEFM(D, 2, 0.0), TOFM(9, D, 2, 0.0)
    cur, past = torch.randn(2, N, D), torch.randn(2, T - 1, N, D)
    offsets = torch.arange(T - 1, 0, -1)
    rfe = relative_frame_encoding(offsets, D)
    fused = tefm(cur, past, rfe)
    cur_p, past_p = torch.randn(2, N, 9), torch.randn(2, T - 1, N, 9)
    fused_p = tofm(cur_p, past_p, rfe)
    assert fused.shape == (2, N, D) and fused_p.shape == (2, N, 9)
    assert not torch.allclose(fused, cur) and not torch.allclose(fused_p, cur_p)
    weighted_sum([fused, fused_p]).backward()
    assert_all_grads(tefm)
    assert_all_grads(tofm)
    assert torch.equal(tefm(cur, past[:, :0], rfe[:0]), cur)
    assert torch.equal(tofm(cur_p, past_p[:, :0], rfe[:0]), cur_p)
    # Offsets matter: the same past at other distances fuses differently.
    assert not torch.allclose(tefm(cur, past, relative_frame_encoding(offsets + 1, D)), fused)


def test_tefm_norm_init_scales_the_initial_fusion_offset():
    cur, past = torch.randn(2, N, D), torch.randn(2, T - 1, N, D)
    rfe = relative_frame_encoding(torch.arange(T - 1, 0, -1), D)
    offsets = []
    for norm_init in (1.0, 0.1):
        torch.manual_seed(0)
        tefm = TEFM(D, 2, 0.0, norm_init)
        offsets.append(tefm(cur, past, rfe) - cur)
    torch.testing.assert_close(offsets[1], 0.1 * offsets[0])
    # LayerNorm output per token has norm sqrt(D) at weight 1
    torch.testing.assert_close(offsets[0].norm(dim=-1), torch.full((2, N), D ** 0.5), rtol=1e-3, atol=1e-3)
    cfg = dataclasses.replace(tiny_cfg(), tefm_norm_init=0.25)
    assert torch.allclose(MOTPose(cfg).tefm.norm.weight, torch.tensor(0.25))


def test_cross_attention_equals_multihead_attention():
    attn = torch.nn.MultiheadAttention(D, 4, batch_first=True).eval()
    query, kv = torch.randn(2, N, D), torch.randn(2, 3 * N, D)
    expected = attn(query, kv, kv, need_weights=False)[0]
    assert torch.allclose(cross_attention(attn, query, kv), expected, atol=1e-6)


# ---- full model ---------------------------------------------------------------------------------
def test_model_outputs_and_every_parameter_trains():
    model = MOTPose(tiny_cfg()).train()
    perturb_zero_init(model)
    images = torch.rand(2, T, 3, H, W)
    out = model(images, camera())
    shapes = {"pred_logits": (2, N, 22), "pred_boxes": (2, N, 4), "pred_keypoints": (2, N, 32, 2),
              "pred_rot6d": (2, N, 6), "pred_R": (2, N, 3, 3), "pred_t": (2, N, 3), "pred_uvz": (2, N, 3),
              "embeddings": (2, N, D), "frame_embeddings": (2, T, N, D)}
    for key, shape in shapes.items():
        assert out[key].shape == shape, key
    assert len(out["aux_outputs"]) == 1
    assert {k: v.shape for k, v in out["aux_outputs"][0].items()} == {
        k: v.shape for k, v in out.items() if k not in ("aux_outputs", "frame_embeddings")}
    R = out["pred_R"]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)
    weighted_sum(output_tensors(out)).backward()
    assert_all_grads(model)


def test_fused_keypoints_feed_the_pose_heads():
    model = MOTPose(tiny_cfg(tofm_pose=False)).eval()
    perturb_zero_init(model)
    out = model(torch.rand(1, T, 3, H, W), camera(1))
    pose = model.pose_heads(out["pred_keypoints"])
    assert torch.allclose(out["pred_rot6d"], pose[..., :6], atol=1e-6)
    # frame_embeddings are single-frame; TEFM changed the current frame's embeddings.
    assert not torch.allclose(out["embeddings"], out["frame_embeddings"][:, -1])


def test_fusion_switches_change_the_parameter_set():
    def names(**kw):
        return {n.split(".")[0] for n, _ in MOTPose(tiny_cfg(**kw)).named_parameters()}

    full = names()
    assert {"tefm", "tofm_keypoints", "tofm_pose"} <= full
    assert full - names(tefm=False) == {"tefm"}
    assert full - names(tofm_keypoints=False) == {"tofm_keypoints"}
    assert full - names(tofm_pose=False) == {"tofm_pose"}
    assert full - names(temporal_fusion=False) == {"tefm", "tofm_keypoints", "tofm_pose"}


def test_single_frame_model_and_short_windows():
    torch.manual_seed(0)
    model = MOTPose(tiny_cfg(temporal_fusion=False)).eval()
    images = torch.rand(1, T, 3, H, W)
    with torch.no_grad():
        windowed = model(images, camera(1))
        single = model(images[:, -1:], camera(1, 1))
    assert torch.allclose(windowed["pred_t"], single["pred_t"], atol=1e-5)
    fused = MOTPose(tiny_cfg()).eval()
    with torch.no_grad():
        assert fused(images[:, :2], camera(1, 2))["pred_logits"].shape == (1, N, 22)
        with pytest.raises(ValueError, match="window"):
            fused(torch.rand(1, T + 1, 3, H, W), camera(1, T + 1))
        with pytest.raises(ValueError, match="image_size"):
            fused(torch.rand(1, T, 3, 32, 32), camera(1))


# ---- geometry -----------------------------------------------------------------------------------
def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=gen, dtype=torch.float64), dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1).reshape(n, 3, 3)


def test_rot6d_round_trip_and_orthonormality():
    gen = torch.Generator().manual_seed(0)
    R = random_rotations(50, gen)
    assert torch.allclose(tg.rot6d_to_matrix(tg.matrix_to_rot6d(R)), R, atol=1e-10)
    M = tg.rot6d_to_matrix(torch.randn(50, 6, generator=gen, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    assert torch.allclose(M @ M.transpose(-1, -2), eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(M), torch.ones(50, dtype=torch.float64))
    assert torch.equal(tg.rot6d_to_matrix(torch.tensor(tg.IDENTITY_6D)), torch.eye(3))


def test_ibb_projection_matches_numpy_and_cross_ratio_is_four_thirds():
    gen = torch.Generator().manual_seed(3)
    size = np.array([0.08, 0.12, 0.2])
    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    Rs = random_rotations(20, gen)
    ts = torch.cat([torch.rand(20, 2, generator=gen, dtype=torch.float64) * 0.2 - 0.1,
                    0.3 + torch.rand(20, 1, generator=gen, dtype=torch.float64)], dim=-1)
    pts = tg.ibb_keypoints(torch.tensor(size))
    assert np.allclose(pts.numpy(), npg.ibb_keypoints(size))
    proj = tg.project_model(pts, Rs, ts, torch.tensor(K))  # (20, 32, 2)
    for i in range(20):
        ref = npg.project_model(npg.ibb_keypoints(size), Rs[i].numpy(), ts[i].numpy(), K)
        assert np.allclose(proj[i].numpy(), ref, atol=1e-9)
    expected = torch.full((20, 12), tg.CROSS_RATIO_SQ, dtype=torch.float64)
    assert torch.allclose(tg.cross_ratio_sq(proj), expected, rtol=1e-6)
    assert abs(tg.CROSS_RATIO_SQ ** 0.5 - 4 / 3) < 1e-12
    uvz = tg.backproject(torch.tensor([[100.0, 50.0]]), torch.tensor([2.0]), torch.tensor(K))
    assert np.allclose(uvz[0].numpy(), npg.backproject(100.0, 50.0, 2.0, K))


def test_all_frames_outputs_equal_the_causal_windows():
    torch.manual_seed(3)
    model = MOTPose(tiny_cfg()).eval()
    images, K = torch.rand(2, T, 3, H, W), camera()
    with torch.no_grad():
        out = model(images, K, all_frames=True)
        assert len(out["frame_outputs"]) == T - 1
        for k, frame_out in enumerate(out["frame_outputs"]):
            causal = model(images[:, :k + 1], K[:, :k + 1])
            for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_t"):
                assert torch.allclose(frame_out[key], causal[key], atol=1e-5), (k, key)
            assert len(frame_out["aux_outputs"]) == len(causal["aux_outputs"])
        last = model(images, K)
    assert torch.allclose(out["pred_t"], last["pred_t"], atol=1e-6)


def test_roi_features_sample_the_enlarged_box_on_the_stride_8_map():
    roi = RoIFeatures(in_channels=2, d_model=D)
    with torch.no_grad():  # reduced channels 0, 1 = the input's x and y ramps
        roi.reduce.weight.zero_()
        roi.reduce.bias.zero_()
        roi.reduce.weight[0, 0] = 1.0
        roi.reduce.weight[1, 1] = 1.0
    h8, w8 = 6, 8
    xs = ((torch.arange(w8) + 0.5) / w8).expand(h8, w8)
    ys = ((torch.arange(h8) + 0.5) / h8)[:, None].expand(h8, w8)
    fine = torch.stack([xs, ys])[None]  # (1, 2, h8, w8): normalised pixel-centre coordinates
    box = torch.tensor([0.5, 0.45, 0.4, 0.3])  # inside the ramps' linear range after enlargement
    patches = roi.sample(fine, box.expand(2, 1, 3, 4))  # (L=2, M=1, N=3, R, S, S)
    assert patches.shape == (2, 1, 3, REDUCED_CHANNELS, GRID, GRID)
    steps = (torch.arange(GRID) + 0.5) / GRID - 0.5
    x_expected = 0.5 + steps * 0.4 * CONTEXT
    y_expected = 0.45 + steps * 0.3 * CONTEXT
    assert torch.allclose(patches[0, 0, 0, 0], x_expected.expand(GRID, GRID), atol=1e-5)  # x along columns
    assert torch.allclose(patches[1, 0, 2, 1], y_expected[:, None].expand(GRID, GRID), atol=1e-5)
    assert torch.all(patches[:, :, :, 2:] == 0)


def test_roi_features_start_as_the_model_without_and_every_parameter_trains():
    model = MOTPose(tiny_cfg(roi_features=True)).eval()
    images, K = torch.rand(1, T, 3, H, W), camera(1)
    with torch.no_grad():
        with_roi = model(images, K)["pred_R"]
        roi, model.roi = model.roi, None
        without = model(images, K)["pred_R"]
        model.roi = roi
    assert torch.equal(with_roi, without)  # the RoI MLP's last layer starts at zero
    model.train()
    perturb_zero_init(model)
    with torch.no_grad():
        hs = model.encode_frames(images[0])[0]
        roi, model.roi = model.roi, None
        assert not torch.allclose(hs, model.encode_frames(images[0])[0])  # trained, the RoI path counts
        model.roi = roi
    weighted_sum(output_tensors(model(images, K))).backward()
    assert_all_grads(model)
    with pytest.raises(ValueError, match="'roi_features'"):
        ModelConfig.from_dict({"roi_features": "yes"})


READER = {"roi_features": True, "keypoint_reader": True, "keypoints_in_box": True}


def test_keypoint_reader_adds_box_unit_offsets_that_only_the_keypoints_train():
    model = MOTPose(tiny_cfg(**READER)).eval()
    images, K = torch.rand(1, 1, 3, H, W), camera(1, 1)

    def without_reader(fn):
        reader, model.keypoint_reader = model.keypoint_reader, None
        try:
            return fn()
        finally:
            model.keypoint_reader = reader

    with torch.no_grad():
        assert torch.equal(model(images, K)["pred_keypoints"],
                           without_reader(lambda: model(images, K)["pred_keypoints"]))  # zero last layer
    perturb_zero_init(model)
    with torch.no_grad():
        out, plain = model(images, K, aux=False), without_reader(lambda: model(images, K, aux=False))
        read = model.encode_frames(images[0])[2]  # (L, 1, N, 32, 2)
    assert read.shape == (2, 1, N, 32, 2) and torch.equal(out["pred_boxes"], plain["pred_boxes"])
    size = out["pred_boxes"][..., None, 2:]  # (1, N, 1, 2)
    assert torch.allclose(out["pred_keypoints"] - plain["pred_keypoints"], size * read[-1], atol=1e-6)
    model.train()
    out = model(torch.rand(2, T, 3, H, W), camera())
    weighted_sum([out["pred_logits"], out["pred_boxes"]]).backward(retain_graph=True)
    assert all(p.grad is None for p in model.keypoint_reader.parameters())  # not the class / box losses
    weighted_sum(output_tensors(out)).backward()
    assert_all_grads(model)
    for bad, field in (({"keypoint_reader": True, "keypoints_in_box": True}, "keypoint_reader"),
                       ({"keypoint_reader": True, "roi_features": True}, "keypoint_reader"),
                       ({"keypoint_reader": 1}, "keypoint_reader")):
        with pytest.raises(ValueError, match=f"'{field}'"):
            ModelConfig.from_dict(bad)


TEACHER = {**READER, "keypoint_reader_teacher": True}


def test_teacher_forced_reader_reads_at_the_true_boxes_and_only_its_loss_trains_it():
    model = MOTPose(tiny_cfg(**TEACHER, reader_box_noise=0.0))
    perturb_zero_init(model)
    images, K = torch.rand(2, T, 3, H, W), camera()
    boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2], [0.7, 0.3, 0.2, 0.4]]), torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    with pytest.raises(ValueError, match="needs the true boxes"):
        model(images, K)
    with pytest.raises(ValueError, match="read_keypoints needs"):
        MOTPose(tiny_cfg()).read_keypoints(images[:, -1], boxes)
    out = model(images, K, boxes=boxes)
    kp = out["teacher_keypoints"]  # (3, 32, 2): the first window's two objects, then the second's
    assert kp.shape == (3, 32, 2)
    # With no displacement, box centre + size x the reader's offsets on the last frame's map.
    fine = model.backbone.forward_with_stride8(normalize_images(images[:, -1]))[1]  # (2, C2, h8, w8)
    for window, rows in ((0, slice(0, 2)), (1, slice(2, 3))):
        box = boxes[window]
        read = model.keypoint_reader(fine[window:window + 1], box[None, None])[0, 0]  # (G, 32, 2)
        assert torch.allclose(kp[rows], box[:, None, :2] + box[:, None, 2:] * read, atol=1e-5)
    assert torch.allclose(model.read_keypoints(images[:, -1], boxes), kp, atol=1e-5)  # the diagnostic's read
    # The query path's keypoint loss does not reach the reader; the teacher's does.
    weighted_sum([out["pred_keypoints"]] + [a["pred_keypoints"] for a in out["aux_outputs"]]).backward(
        retain_graph=True)
    assert all(p.grad is None for p in model.keypoint_reader.parameters())
    weighted_sum([kp]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.keypoint_reader.parameters())
    # Displaced boxes move the read; evaluation ignores the boxes and outputs no teacher keypoints.
    noisy = MOTPose(tiny_cfg(**TEACHER, reader_box_noise=0.2))
    noisy.load_state_dict(model.state_dict())
    assert not torch.allclose(noisy(images, K, boxes=boxes)["teacher_keypoints"], kp)
    assert "teacher_keypoints" not in model.eval()(images, K, boxes=boxes)
    for bad, field in (({"keypoint_reader_teacher": True}, "keypoint_reader_teacher"),
                       ({**TEACHER, "reader_box_noise": 2.0}, "reader_box_noise"),
                       ({**TEACHER, "reader_box_noise": "x"}, "reader_box_noise")):
        with pytest.raises(ValueError, match=f"'{field}'"):
            ModelConfig.from_dict(bad)


def test_half_turn_head_classifies_the_turn_of_the_regressed_rotation():
    from motpose_core.model.postprocess import postprocess, turned_rotations

    model = MOTPose(tiny_cfg(half_turn_class=True)).eval()
    images, K = torch.rand(1, T, 3, H, W), camera(1)
    with torch.no_grad():
        out = model(images, K)
    assert out["pred_half_turn"].shape == out["aux_outputs"][0]["pred_half_turn"].shape == (1, N, 4)
    assert torch.equal(out["pred_half_turn"], torch.zeros(1, N, 4))  # ties: the identity first
    assert np.array_equal(turned_rotations(out), out["pred_R"].double().numpy())
    logits = torch.zeros(1, N, 4)
    logits[0, :, 2] = 1.0
    logits[0, 1, 3] = 2.0
    R = turned_rotations({**out, "pred_half_turn": logits})
    expected = out["pred_R"].double().numpy() @ npg.HALF_TURNS[2]
    expected[0, 1] = out["pred_R"][0, 1].double().numpy() @ npg.HALF_TURNS[3]
    assert np.allclose(R, expected)
    out["pred_logits"] = torch.full((1, N, 22), -5.0)
    out["pred_logits"][..., 0] = 5.0
    detections = postprocess({**out, "pred_half_turn": logits}, (W, H), score_threshold=0.5,
                             duplicate_iou=None)
    assert np.allclose(np.stack([d.R for d in detections[0]]), R[0, [d.query for d in detections[0]]])
    model.train()
    perturb_zero_init(model)
    weighted_sum(output_tensors(model(torch.rand(2, T, 3, H, W), camera()))).backward()
    assert_all_grads(model)
    assert MOTPose(tiny_cfg()).state_dict().keys() == {
        key for key in model.state_dict() if not key.startswith("half_turn_head.")}
    with pytest.raises(ValueError, match="'half_turn_class'"):
        ModelConfig.from_dict({"half_turn_class": "yes"})


def test_roi_head_refines_boxes_and_reads_rotations_that_only_its_losses_train():
    from motpose_core.model.roi_head import PACKED, refine_boxes, unpack

    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.1]])
    deltas = torch.tensor([[0.5, -0.5, math.log(2.0), 9.0]])
    assert torch.allclose(refine_boxes(boxes, deltas), torch.tensor([[0.6, 0.45, 0.4, 0.1 * math.exp(2.0)]]))
    cfg = tiny_cfg(roi_features=True, roi_head=True, reader_box_noise=0.0)
    model = MOTPose(cfg).eval()
    images, K = torch.rand(2, T, 3, H, W), camera()
    with torch.no_grad():
        out, roi_map = model(images, K), model.encode_frames(images[:, -1])[3]
    fine = model.backbone.forward_with_stride8(normalize_images(images[:, -1]))[1]  # (2, C2, h8, w8)
    assert torch.equal(roi_map, fine) and model.roi_head(fine, out["pred_boxes"]).shape == (2, N, PACKED)
    plain = MOTPose(tiny_cfg(roi_features=True)).eval()

    def without_head() -> dict:
        plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("roi_head.")})
        with torch.no_grad():
            return plain(images, K)

    without = without_head()
    # Zero last layers: the query's own box, the identity rotation, no turn preferred.
    assert torch.allclose(out["pred_boxes"], without["pred_boxes"], atol=1e-6)
    assert torch.allclose(out["pred_R"], torch.eye(3).expand(2, N, 3, 3), atol=1e-6)
    assert torch.equal(out["pred_half_turn"], torch.zeros(2, N, 4))
    assert "pred_half_turn" not in out["aux_outputs"][0]  # the aux layers keep their own heads' outputs
    perturb_zero_init(model)
    without = without_head()
    with torch.no_grad():
        out = model(images, K)
        fine = model.backbone.forward_with_stride8(normalize_images(images[:, -1]))[1]
        hs, _, _, first_map = model.encode_frames(images[:, 0])
        streamed = model.predict(hs[-1], None, K[:, 0], roi_map=first_map)  # as the streaming predictor
        single = model(images[:, :1], K[:, :1])
        read = unpack(model.roi_head(fine, without["pred_boxes"]))
    for key, name in (("boxes", "pred_boxes"), ("R", "pred_R"), ("half_turn", "pred_half_turn")):
        assert torch.allclose(out[name], read[key], atol=1e-5), key
    assert not torch.allclose(out["pred_boxes"], without["pred_boxes"])
    for name in ("pred_boxes", "pred_R", "pred_half_turn"):
        assert torch.allclose(streamed[name], single[name], atol=1e-5), name
    # Training: the query path is the model's without the head; the head reads at the true boxes.
    model.train()
    true_boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2], [0.7, 0.3, 0.2, 0.4]]),
                  torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    with pytest.raises(ValueError, match="needs the true boxes"):
        model(images, K)
    out = model(images, K, boxes=true_boxes)
    teacher = out["teacher_roi"]
    assert teacher["boxes"].shape == teacher["shown"].shape == teacher["half_turn"].shape == (3, 4)
    assert teacher["R"].shape == (3, 3, 3)
    assert torch.allclose(teacher["shown"], torch.cat(true_boxes))  # no displacement asked
    first = unpack(model.roi_head(fine[:1], true_boxes[0][None]))["R"][0]
    assert torch.allclose(teacher["R"][:2], first, atol=1e-5)
    query = [out["pred_logits"], out["pred_boxes"], out["pred_keypoints"], out["pred_R"], out["pred_t"]]
    weighted_sum(query).backward(retain_graph=True)
    assert all(p.grad is None for p in model.roi_head.parameters())  # not the query path's losses
    weighted_sum([teacher["boxes"], teacher["rot6d"], teacher["half_turn"]]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.roi_head.parameters())
    copied = MOTPose(dataclasses.replace(cfg, roi_head_copies=3)).train()
    copied.load_state_dict(model.state_dict())
    read = copied(images, K, boxes=true_boxes)["teacher_roi"]
    assert read["copies"] == 3 and read["boxes"].shape == (9, 4)
    expected = torch.cat([true_boxes[0].repeat(3, 1), true_boxes[1].repeat(3, 1)])
    assert torch.allclose(read["shown"], expected)  # each image's boxes three times over
    assert torch.allclose(read["R"][:2], read["R"][2:4], atol=1e-6)
    bare = MOTPose(tiny_cfg(roi_head=True)).eval()  # without roi_features it reads layer2 all the same
    assert torch.equal(bare.roi_map(images[:, -1]),
                       bare.backbone.forward_with_stride8(normalize_images(images[:, -1]))[1])
    with pytest.raises(ValueError, match="roi_map needs"):
        MOTPose(tiny_cfg()).roi_map(images[:, -1])
    for bad, field in (({"roi_features": True, "roi_head": True, "roi_head_copies": 0}, "roi_head_copies"),
                       ({"roi_features": True, "roi_head": True, "half_turn_class": True}, "half_turn_class"),
                       ({"roi_features": True, "roi_head": 1}, "roi_head"),
                       ({"roi_features": True, "roi_head_detach": True}, "roi_head_detach")):
        with pytest.raises(ValueError, match=f"'{field}'"):
            ModelConfig.from_dict(bad)


def test_the_centre_read_places_the_projected_centre_in_box_units_and_inverts_its_targets():
    from motpose_core.model.roi_head import centre_pixels, centre_targets, centre_translation

    K = torch.tensor([[600.0, 0.0, 159.5], [0.0, 580.0, 119.5], [0.0, 0.0, 1.0]])
    boxes = torch.tensor([[0.25, 0.5, 0.1, 0.2], [0.7, 0.3, 0.3, 0.15]])  # 32 x 48 and 96 x 36 px at 320x240
    assert torch.allclose(centre_pixels(boxes, torch.zeros(2, 2), (320, 240)),
                          torch.tensor([[79.5, 119.5], [223.5, 71.5]]))  # a zero read: the box centre
    assert torch.allclose(centre_pixels(boxes, torch.tensor([[0.5, -0.25], [0.0, 1.0]]), (320, 240)),
                          torch.tensor([[95.5, 107.5], [223.5, 107.5]]))  # half a width right, a height down
    t = torch.tensor([[-0.1, 0.02, 0.8], [0.2, -0.1, 1.5]])
    read = centre_targets(boxes, t, K, (320, 240))
    assert torch.allclose(centre_translation(boxes, read, t[:, 2], K, (320, 240)), t, atol=1e-5)
    assert torch.allclose(centre_targets(boxes, t * 2.0, K, (320, 240)), read, atol=1e-5)  # the same ray


def test_the_roi_head_translation_reader_gives_the_queries_translation_and_trains_on_its_read():
    from motpose_core.model.roi_head import CENTRE, PACKED, centre_translation, unpack

    cfg = tiny_cfg(roi_head=True, roi_translation=True, reader_box_noise=0.0)
    model = MOTPose(cfg).eval()
    perturb_zero_init(model)
    images, K = torch.rand(2, T, 3, H, W), camera()
    with torch.no_grad():
        out = model(images, K)
        fine = model.roi_map(images[:, -1])
        others = {head: reloaded(model, prefix, roi_head=head, roi_translation=False)(images, K)
                  for head, prefix in ((False, "roi_head."), (True, "roi_head.translation_reader."))}
        read = unpack(model.roi_head(fine, others[False]["pred_boxes"]))  # at the queries' own boxes
    assert model.roi_head(fine, out["pred_boxes"]).shape == (2, N, PACKED + CENTRE)
    depth = others[True]["pred_uvz"][..., 2]  # the pose head's depth (as fused)
    decoded = centre_translation(read["boxes"], read["centre"], depth, K[:, -1, None], (W, H))
    assert torch.allclose(out["pred_t"], decoded, atol=1e-5)
    assert torch.allclose(out["pred_t"][..., 2], others[True]["pred_t"][..., 2])  # the same depth ...
    assert not torch.allclose(out["pred_t"], others[True]["pred_t"])  # ... along the centre read's ray
    for name in ("pred_boxes", "pred_R", "pred_half_turn"):
        assert torch.allclose(out[name], others[True][name], atol=1e-5), name  # the other reads unchanged
    model.train()
    true_boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2]]), torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    teacher = model(images, K, boxes=true_boxes)["teacher_roi"]
    assert teacher["centre"].shape == (2, CENTRE)
    weighted_sum([teacher["centre"]]).backward()
    reader = model.roi_head.translation_reader
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in reader.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.roi_head.rotation_reader.parameters())
    with pytest.raises(ValueError, match="'roi_translation'"):
        ModelConfig.from_dict({"roi_translation": True})


def test_the_roi_head_depth_reader_sets_the_queries_depth_on_the_centre_ray_and_reads_the_box_size():
    from motpose_core.model.roi_head import (
        CENTRE,
        DEPTH,
        PACKED,
        PatchReader,
        RoIHead,
        centre_translation,
        read_depth,
        unpack,
    )

    K0 = torch.tensor([[600.0, 0.0, 159.5], [0.0, 580.0, 119.5], [0.0, 0.0, 1.0]])
    assert read_depth(torch.tensor([0.0, math.log(2.0)]), K0, 0.9, 1180.0).tolist() == pytest.approx(
        [0.9 * 590.0 / 1180.0, 0.9 * 590.0 / 1180.0 * 2.0])  # the prior x f / f_train at a zero read
    reader = PatchReader(8, DEPTH, box_size=True)
    perturb_zero_init(reader)
    fine = torch.randn(1, 8, 6, 8)
    small, large = torch.tensor([[[0.5, 0.5, 0.1, 0.1]]]), torch.tensor([[[0.5, 0.5, 0.4, 0.4]]])
    assert not torch.allclose(reader(fine, small), reader(fine, large))  # the same map, sides apart
    cfg = tiny_cfg(roi_head=True, roi_translation=True, roi_depth=True, reader_box_noise=0.0)
    model = MOTPose(cfg).eval()
    perturb_zero_init(model)
    images, K = torch.rand(2, T, 3, H, W), camera()
    with torch.no_grad():
        out = model(images, K)
        fine = model.roi_map(images[:, -1])
        plain = reloaded(model, "roi_head.depth_reader.", roi_depth=False)(images, K)
        headless = reloaded(model, "roi_head.", roi_head=False, roi_translation=False, roi_depth=False)
        packed = model.roi_head(fine, headless(images, K)["pred_boxes"])  # at the queries' own boxes
    assert packed.shape == (2, N, PACKED + CENTRE + DEPTH)
    read = unpack(packed)
    depth = read_depth(read["log_depth"], K[:, -1, None], cfg.depth_prior, cfg.f_train)  # (B, N)
    assert torch.allclose(out["pred_t"], centre_translation(read["boxes"], read["centre"], depth,
                                                            K[:, -1, None], (W, H)), atol=1e-5)
    assert not torch.allclose(out["pred_t"][..., 2], plain["pred_t"][..., 2])  # not the pose head's depth
    ray = out["pred_t"] / out["pred_t"][..., 2:]
    assert torch.allclose(ray, plain["pred_t"] / plain["pred_t"][..., 2:], atol=1e-5)  # on the same ray
    for name in ("pred_boxes", "pred_R", "pred_half_turn"):
        assert torch.allclose(out[name], plain[name], atol=1e-5), name  # the other reads unchanged
    model.train()
    true_boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2]]), torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    teacher = model(images, K, boxes=true_boxes)["teacher_roi"]
    expected = read_depth(teacher["log_depth"], K[:, -1], cfg.depth_prior, cfg.f_train)
    assert torch.allclose(teacher["depth"], expected)  # each box at its own frame's camera
    weighted_sum([teacher["depth"][:, None]]).backward()
    head = model.roi_head
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.depth_reader.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in head.translation_reader.parameters())
    with pytest.raises(ValueError, match="'roi_depth'"):
        ModelConfig.from_dict({"roi_head": True, "roi_depth": True})
    with pytest.raises(ValueError, match="needs the translation reader"):
        RoIHead(8, translation=False, depth=True)


def test_the_roi_head_class_reader_shares_out_the_detectors_object_probability():
    from motpose_core.model.roi_head import class_logits, unpack

    logits = torch.tensor([[2.0, 0.5, -1.0, 1.0], [0.0, 0.0, 0.0, 3.0]])  # 3 classes + no object
    read = torch.tensor([[-1.0, 3.0, 0.0], [0.0, 0.0, 0.0]])
    p = class_logits(logits, read).softmax(-1)
    p_no = logits.softmax(-1)[:, -1]
    assert torch.allclose(p[:, -1], p_no)  # the detector's no-object probability, kept
    assert torch.allclose(p[:, :-1], (1 - p_no)[:, None] * read.softmax(-1))  # the rest, as the reader reads
    assert p[0, :-1].argmax() == 1 and logits[0, :-1].argmax() == 0
    cfg = tiny_cfg(roi_head=True, roi_class=True, reader_box_noise=0.0)
    model = MOTPose(cfg).eval()
    perturb_zero_init(model)
    images, K = torch.rand(2, T, 3, H, W), camera()
    with torch.no_grad():
        out = model(images, K)
        fine = model.roi_map(images[:, -1])
        without = reloaded(model, "roi_head.class_reader.", roi_class=False)(images, K)
        headless = reloaded(model, "roi_head.", roi_head=False, roi_class=False)
        read = unpack(model.roi_head(fine, headless(images, K)["pred_boxes"]), cfg.num_classes)
    assert read["class_logits"].shape == (2, N, cfg.num_classes)
    assert torch.allclose(out["pred_logits"], class_logits(without["pred_logits"], read["class_logits"]),
                          atol=1e-5)
    for name in ("pred_boxes", "pred_R", "pred_half_turn"):
        assert torch.allclose(out[name], without[name], atol=1e-5), name  # the other reads unchanged
    model.train()
    true_boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2]]), torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    teacher = model(images, K, boxes=true_boxes)["teacher_roi"]
    assert teacher["class_logits"].shape == (2, cfg.num_classes)
    weighted_sum([teacher["class_logits"]]).backward()
    head = model.roi_head
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.class_reader.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in head.rotation_reader.parameters())
    with pytest.raises(ValueError, match="'roi_class'"):
        ModelConfig.from_dict({"roi_class": True})


@pytest.mark.parametrize("detach", [False, True])
def test_the_roi_head_losses_train_the_trunk_unless_it_reads_a_detached_map(detach):
    cfg = tiny_cfg(roi_features=True, roi_head=True, roi_head_detach=detach)
    model = MOTPose(cfg).train()
    perturb_zero_init(model)
    true_boxes = [torch.tensor([[0.4, 0.5, 0.3, 0.2]]), torch.tensor([[0.5, 0.5, 0.5, 0.5]])]
    teacher = model(torch.rand(2, T, 3, H, W), camera(), boxes=true_boxes)["teacher_roi"]
    weighted_sum([teacher["boxes"], teacher["rot6d"], teacher["half_turn"]]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.roi_head.parameters())
    trunk = [p.grad for p in model.backbone.body.parameters() if p.requires_grad]
    assert trunk and all(g is None for g in trunk) == detach
    assert detach or any(g is not None and g.abs().sum() > 0 for g in trunk)
