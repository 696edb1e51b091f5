"""`model.roi_map: dense` / `both`: the RoI reader samples the geometry of a DenseFPN head (normalised
object coordinates + foreground; with both beside layer2's channels), which runs at inference too, is
trained only by the dense losses, loads a `motpose pretrain` dense head, survives export, and whose
config errors name the field."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from fitting import tiny_config
from test_model import camera, tiny_cfg

from motpose_core.checkpoint import load_checkpoint, save_checkpoint
from motpose_core.data.dense_targets import dense_grid_size
from motpose_core.export import export_checkpoint
from motpose_core.model.config import ModelConfig
from motpose_core.model.dense_head import DenseFPN, geometry_map
from motpose_core.model.motpose import MOTPose
from motpose_core.train.config import load_train_config

DENSE_KEYS = ("dense_logits", "dense_coords")


def _model(roi_map: str = "dense", **overrides) -> MOTPose:
    torch.manual_seed(0)
    return MOTPose(tiny_cfg(roi_features=True, roi_map=roi_map, backbone_norm="group", **overrides))


def _wake_roi(model: MOTPose) -> None:
    """Give the RoI reader's zero-initialised last layer weights, so its input shows in the outputs."""
    last = model.roi.embed.layers[-1]
    torch.nn.init.normal_(last.weight, std=0.5)


def test_geometry_map_is_coordinates_and_foreground_probability() -> None:
    logits = torch.zeros(1, 2, 3, 4)  # 3 classes + background, uniform
    logits[0, 0, 0, -1] = 50.0  # a sure background cell
    coords = torch.rand(1, 2, 3, 3)
    geometry = geometry_map(logits.bfloat16(), coords)
    assert geometry.shape == (1, 4, 2, 3) and geometry.dtype == torch.float32
    assert torch.equal(geometry[:, :3], coords.permute(0, 3, 1, 2))
    assert geometry[0, 3, 0, 0] == pytest.approx(0.0, abs=1e-6)
    assert geometry[0, 3, 1, 2] == pytest.approx(0.75)


@pytest.mark.parametrize(("roi_map", "channels"), [("dense", 4), ("both", 128 + 4)])  # resnet18 layer2: 128
def test_the_head_runs_at_inference_and_the_roi_reads_it(roi_map: str, channels: int) -> None:
    model = _model(roi_map)
    assert isinstance(model.dense_head, DenseFPN) and model.roi.reduce.in_channels == channels
    images, K = torch.rand(2, 3, 3, 48, 64), camera()
    model.train()
    out = model(images, K)
    w, h = dense_grid_size((64, 48), 8)
    assert out["dense_logits"].shape == (2, 3, h, w, 22) and out["dense_coords"].shape == (2, 3, h, w, 3)
    model.eval()
    _wake_roi(model)
    with torch.no_grad():
        before = model(images, K)
        assert not any(k in before for k in DENSE_KEYS)  # dense outputs in training only
        torch.nn.init.normal_(model.dense_head.head.output.weight)  # another geometry
        after = model(images, K)
    assert not torch.allclose(before["pred_keypoints"], after["pred_keypoints"])


def test_only_the_dense_losses_train_the_head() -> None:
    model = _model()
    _wake_roi(model)
    model.train()
    out = model(torch.rand(1, 2, 3, 48, 64), camera(1, 2))
    (out["pred_keypoints"].square().sum() + out["pred_logits"].square().sum()).backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.dense_head.parameters())
    assert model.roi.reduce.weight.grad.abs().sum() > 0
    model.zero_grad()
    out = model(torch.rand(1, 2, 3, 48, 64), camera(1, 2))
    (out["dense_logits"].square().mean() + out["dense_coords"].square().mean()).backward()
    for name, p in model.dense_head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_a_pretrained_head_loads_and_export_keeps_it(tmp_path: Path) -> None:
    torch.manual_seed(3)
    body = _model().backbone.body
    head = DenseFPN(body.stride8_channels, body.num_channels, 21)
    path = tmp_path / "trunk_dense_head.pt"
    torch.save(head.state_dict(), path)
    model = _model(dense_map_pretrained=str(path))
    assert all(torch.equal(model.dense_head.state_dict()[k], v) for k, v in head.state_dict().items())
    with pytest.raises(FileNotFoundError, match="dense_map_pretrained"):
        _model(dense_map_pretrained=str(tmp_path / "nowhere.pt"))
    torch.save({"other.weight": torch.zeros(1)}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not match the model's dense head"):
        _model(dense_map_pretrained=str(tmp_path / "bad.pt"))

    _wake_roi(model)
    ckpt = save_checkpoint(tmp_path / "last.pt", model, model.cfg)
    shipped, cfg, _ = load_checkpoint(export_checkpoint(ckpt, tmp_path / "shipped.pt", half=False))
    assert cfg.roi_map == "dense" and isinstance(shipped.dense_head, DenseFPN)
    images, K = torch.rand(1, 3, 3, 48, 64), camera(1)
    model.eval()
    with torch.no_grad():
        a, b = model(images, K), shipped(images, K)
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a if k.startswith("pred_"))


@pytest.mark.parametrize(("overrides", "field"), [
    ({"roi_map": "layer4"}, "roi_map"),
    ({"roi_map": "dense"}, "roi_map"),  # needs roi_features
    ({"roi_map": "dense", "roi_features": True, "dense_stride": 8}, "dense_stride"),
    ({"dense_map_pretrained": "head.pt", "roi_features": True}, "dense_map_pretrained"),
    ({"roi_map": "both", "roi_features": True, "dense_stride": 8}, "dense_stride"),
])
def test_model_config_errors_name_the_field(overrides, field) -> None:
    with pytest.raises(ValueError, match=field):
        ModelConfig(**overrides)


def test_train_config_with_a_dense_loss_trains_the_head_on_stride_8_targets(tmp_path: Path) -> None:
    # (the configs refused without the dense losses: test_dense_supervision's config-error cases)
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(tiny_config(tmp_path, model={"roi_features": True, "roi_map": "dense"},
                                               loss={"weights": {"dense_coords": 1.0}})))
    assert load_train_config(good).model.dense_target_stride == 8
