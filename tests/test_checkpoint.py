"""Tests of checkpoint save / load (weights_only, fp16 option, clear errors)."""

from __future__ import annotations

import json

import pytest
import torch

from motpose_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose


def tiny_cfg(**overrides) -> ModelConfig:
    values = dict(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1, dim_feedforward=64,
                  num_queries=5, image_size=(64, 48), window=3, f_train=60.0)
    values.update(overrides)
    return ModelConfig(**values)


def inputs():
    K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]]).expand(1, 3, 3, 3)
    return torch.rand(1, 3, 3, 48, 64), K


def trained_like(cfg: ModelConfig) -> MOTPose:
    model = MOTPose(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    return model.eval()


def test_round_trip_gives_the_same_outputs(tmp_path):
    cfg = tiny_cfg()
    model = trained_like(cfg)
    path = save_checkpoint(tmp_path / "sub" / "model.pt", model, cfg, {"epoch": 3, "metric": 0.5})
    raw = torch.load(path, weights_only=True)  # a plain, safe payload
    assert json.loads(raw["config"]) == cfg.to_dict()
    loaded, cfg2, extra = load_checkpoint(path)
    assert cfg2 == cfg and extra == {"epoch": 3, "metric": 0.5} and not loaded.training
    images, K = inputs()
    with torch.no_grad():
        a, b = model(images, K), loaded(images, K)
    for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_R", "pred_t", "embeddings"):
        assert torch.equal(a[key], b[key]), key


def test_half_precision_checkpoint_is_smaller_and_loads_as_float32(tmp_path):
    cfg = tiny_cfg()
    model = trained_like(cfg)
    full = save_checkpoint(tmp_path / "full.pt", model, cfg, {})
    half = save_checkpoint(tmp_path / "half.pt", model, cfg, {}, half=True)
    assert half.stat().st_size < 0.6 * full.stat().st_size
    loaded, _, _ = load_checkpoint(half)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    images, K = inputs()
    with torch.no_grad():
        a, b = model(images, K), loaded(images, K)
    assert torch.allclose(a["pred_boxes"], b["pred_boxes"], atol=2e-2)


def test_pretrained_file_is_not_needed_to_load(tmp_path):
    cfg = tiny_cfg(pretrained=str(tmp_path / "gone.pth"))
    model = trained_like(tiny_cfg())
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, {})
    _, cfg2, _ = load_checkpoint(path)
    assert cfg2.pretrained == str(tmp_path / "gone.pth")


def test_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match=r"missing\.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match=r"text\.pt"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"other\.pt.*not a MOTPose checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    cfg = tiny_cfg()
    path = save_checkpoint(tmp_path / "m.pt", MOTPose(cfg), cfg, {})
    payload = torch.load(path, weights_only=True)
    payload["config"] = json.dumps({**cfg.to_dict(), "d_model": 64})
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match=r"mismatch\.pt.*do not match"):
        load_checkpoint(tmp_path / "mismatch.pt")
    payload["config"] = json.dumps({**cfg.to_dict(), "backbone": "vgg"})
    torch.save(payload, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match=r"badcfg\.pt.*'backbone'"):
        load_checkpoint(tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "x.pt", MOTPose(cfg), cfg, {"bad": object()})


def test_export_drops_training_state_and_halves_the_weights(tmp_path, capsys):
    from motpose_ros.cli import main as cli_main

    cfg = tiny_cfg()
    model = trained_like(cfg)
    training = {"epoch": 4, "optimizer": {"state": {0: {"exp_avg": torch.randn(20000)}}}}
    src = save_checkpoint(tmp_path / "last.pt", model, cfg, {"epoch": 4}, training=training)
    out = tmp_path / "models" / "ship.pt"
    assert cli_main(["export", str(src), str(out)]) == 0
    raw = torch.load(out, weights_only=True)
    assert "training" not in raw and raw["half"] is True
    assert out.stat().st_size < 0.5 * src.stat().st_size
    loaded, cfg2, extra = load_checkpoint(out)
    assert cfg2 == cfg and extra == {"epoch": 4, "exported_from": str(src), "precision": "auto"}
    images, K = inputs()
    with torch.no_grad():
        assert torch.allclose(model(images, K)["pred_t"], loaded(images, K)["pred_t"], atol=2e-2)
    assert cli_main(["export", str(tmp_path / "missing.pt"), str(out)]) == 2
    assert "checkpoint not found" in capsys.readouterr().out


def test_export_leaves_the_training_only_dense_head_out(tmp_path):
    from motpose_core.export import export_checkpoint

    cfg = tiny_cfg(backbone_stages=3, dense_stride=16)
    model = trained_like(cfg)
    assert any(k.startswith("dense_head.") for k in model.state_dict())
    src = save_checkpoint(tmp_path / "best.pt", model, cfg)
    out = export_checkpoint(src, tmp_path / "ship.pt", half=False)
    loaded, cfg2, _ = load_checkpoint(out)
    assert cfg2.dense_stride == 0 and loaded.dense_head is None
    assert not any(k.startswith("dense_head.") for k in torch.load(out, weights_only=True)["state_dict"])
    images, K = inputs()
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(images, K)["pred_t"], model(images, K)["pred_t"])
