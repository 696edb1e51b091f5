"""Tests of the compute-precision switch: CPU bf16 detection, the auto rule, bf16 inference against
fp32, the precision `motpose export` records, bf16 training steps, the train config field, and the
channels-last trunk."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from fitting import tiny_config

from motpose_core import precision
from motpose_core.bench.training import measure_training
from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from motpose_core.export import export_checkpoint
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.model.streaming import StreamingPredictor
from motpose_core.train.config import ConfigError, train_config_from_dict

W, H = 64, 48
K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
CPU = torch.device("cpu")


@pytest.fixture
def bf16_units(monkeypatch):
    """Force the answer of the CPU bf16 check: call with True or False."""
    def force(answer: bool) -> None:
        monkeypatch.setattr(precision, "cpu_has_bf16", lambda: answer)
    return force


def tiny_model(**overrides) -> MOTPose:
    values = dict(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1, dim_feedforward=64,
                  num_queries=5, image_size=(W, H), window=2, f_train=60.0)
    torch.manual_seed(0)
    model = MOTPose(ModelConfig(**{**values, **overrides}))
    with torch.no_grad():  # away from the zero / identity start, so every head's output varies
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return model.eval()


def frames(count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    return [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(count)]


# ---- detection and the auto rule -------------------------------------------------------------------

@pytest.mark.parametrize("flags, expected", [("fpu sse avx512f avx512bw amx_bf16 amx_tile", True),
                                             ("fpu avx512f avx512_bf16", True),
                                             ("fpu sse avx2 avx512f avx512bw avx512vl", False)])
def test_cpu_bf16_units_read_from_cpuinfo(tmp_path, monkeypatch, flags, expected):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: Xeon\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
    monkeypatch.setattr(precision, "CPUINFO", info)
    precision.cpu_has_bf16.cache_clear()
    try:
        assert precision.cpu_flags() == frozenset(flags.split())
        assert precision.cpu_has_bf16() is expected
    finally:
        precision.cpu_has_bf16.cache_clear()


def test_missing_cpuinfo_means_no_bf16_units(tmp_path, monkeypatch):
    monkeypatch.setattr(precision, "CPUINFO", tmp_path / "absent")
    precision.cpu_has_bf16.cache_clear()
    try:
        assert precision.cpu_flags() == frozenset() and not precision.cpu_has_bf16()
    finally:
        precision.cpu_has_bf16.cache_clear()


def test_auto_is_bf16_only_with_bf16_units(bf16_units):
    bf16_units(True)
    assert precision.autocast_dtype("auto", CPU) is torch.bfloat16
    bf16_units(False)
    assert precision.autocast_dtype("auto", CPU) is None
    assert precision.autocast_dtype("fp32", CPU) is None


def test_bf16_without_units_warns_and_still_runs_bf16(bf16_units):
    bf16_units(False)
    with pytest.warns(UserWarning, match="emulated"):
        assert precision.autocast_dtype("bf16", CPU) is torch.bfloat16
    bf16_units(True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert precision.autocast_dtype("bf16", CPU) is torch.bfloat16


def test_bad_precisions_are_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"auto, fp32, bf16, fp16.*'half'"):
        precision.autocast_dtype("half", CPU)
    with pytest.raises(ValueError, match=r"fp16.*CUDA"):
        precision.autocast_dtype("fp16", CPU)


# ---- inference ---------------------------------------------------------------------------------------

def test_predictor_reports_what_auto_resolved_to(bf16_units):
    model, catalog = tiny_model(), load_catalog()
    bf16_units(True)
    assert StreamingPredictor(model, catalog).precision == "bf16"
    bf16_units(False)
    assert StreamingPredictor(model, catalog).precision == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        StreamingPredictor(model, catalog, precision="int8")


def test_bf16_streaming_outputs_are_fp32_and_close_to_fp32(bf16_units):
    bf16_units(True)
    model, catalog = tiny_model(), load_catalog()
    fp32 = StreamingPredictor(model, catalog, precision="fp32")
    bf16 = StreamingPredictor(model, catalog, precision="bf16")
    assert bf16.precision == "bf16"
    for image in frames(3):  # the second and third frame fuse the cached bf16 state
        a, b = fp32.step_raw(image, K), bf16.step_raw(image, K)
        assert set(a) == set(b)
        for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_R", "pred_t"):
            assert b[key].dtype == torch.float32, key
            assert not torch.equal(a[key], b[key]), f"{key}: bf16 computed the same bits as fp32"
            scale = a[key].abs().max().clamp(min=1e-3)
            assert (a[key] - b[key]).abs().max() <= 0.05 * scale, key
    assert bf16.frames_in_window == 2


# ---- export ------------------------------------------------------------------------------------------

RESOLVED_WITH_BF16_UNITS = {"auto": "bf16", "fp32": "fp32", "bf16": "bf16", "fp16": "fp16"}


@pytest.mark.parametrize("exported", precision.PRECISIONS)
def test_exported_precision_is_recorded_and_runs(tmp_path, bf16_units, exported):
    bf16_units(True)
    model = tiny_model()
    src = save_checkpoint(tmp_path / "best.pt", model, model.cfg, {"epoch": 3})
    out = export_checkpoint(src, tmp_path / "ship.pt", precision=exported)
    raw = torch.load(out, weights_only=True)
    assert raw["half"] is True and raw["state_dict"]["query_embed.weight"].dtype == torch.float16
    loaded, _, extra = load_checkpoint(out)
    assert extra == {"epoch": 3, "exported_from": str(src), "precision": exported}
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if exported == "fp16" and device == "cpu":
        with pytest.raises(ValueError, match=r"fp16.*CUDA"):
            StreamingPredictor(loaded, load_catalog(), precision=extra["precision"])
        return
    predictor = StreamingPredictor(loaded, load_catalog(), device=device, precision=extra["precision"])
    if device == "cpu":
        assert predictor.precision == RESOLVED_WITH_BF16_UNITS[exported]
    outputs = predictor.step_raw(frames(1)[0], K)
    for key in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_R", "pred_t"):
        assert outputs[key].dtype == torch.float32 and torch.isfinite(outputs[key]).all(), key


def test_a_runtime_asked_for_auto_runs_the_recorded_precision():
    run = precision.checkpoint_precision
    assert run("auto", None, "cpu") == "auto"  # training checkpoints, older exports
    assert run("auto", "bf16", "cpu") == "bf16" and run("auto", "fp32", "cpu") == "fp32"
    assert run("fp32", "bf16", "cpu") == "fp32" and run("bf16", "fp32", "cpu") == "bf16"  # asked wins
    with pytest.warns(UserWarning, match="exported for fp16, which needs CUDA"):
        assert run("auto", "fp16", "cpu") == "auto"
    assert run("auto", "fp16", "cuda") == "fp16"
    with pytest.raises(ValueError, match="'int8'"):
        run("int8", None, "cpu")


def test_export_refuses_a_bad_precision_by_name(tmp_path, capsys):
    from motpose_ros.cli import main as cli_main

    model = tiny_model()
    src = save_checkpoint(tmp_path / "best.pt", model, model.cfg)
    with pytest.raises(ValueError, match=r"auto, fp32, bf16, fp16.*'int8'"):
        export_checkpoint(src, tmp_path / "ship.pt", precision="int8")
    with pytest.raises(SystemExit):
        cli_main(["export", str(src), str(tmp_path / "ship.pt"), "--precision", "half"])
    assert "'half'" in capsys.readouterr().err and not (tmp_path / "ship.pt").exists()


def test_checkpoints_without_a_recorded_precision_load_and_a_bad_one_is_named(tmp_path):
    model = tiny_model()
    old = save_checkpoint(tmp_path / "old.pt", model, model.cfg, {"exported_from": "best.pt"}, half=True)
    _, _, extra = load_checkpoint(old)
    assert "precision" not in extra  # exports made before --precision: the runtime's own choice
    bad = save_checkpoint(tmp_path / "edited.pt", model, model.cfg, {"precision": "int8"})
    with pytest.raises(CheckpointError, match=r"edited\.pt: recorded precision 'int8' is not one of auto"):
        load_checkpoint(bad)


# ---- training ----------------------------------------------------------------------------------------

def test_train_config_precision_field(tmp_path):
    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"precision": "bf16"}))
    assert cfg.optim.precision == "bf16"
    with pytest.raises(ConfigError, match=r"optim\.precision: must be one of auto, fp32, bf16, fp16"):
        train_config_from_dict(tiny_config(tmp_path, optim={"precision": "fast"}))


@pytest.mark.parametrize("amp, expected", [("off", "fp32"), ("auto", "auto"), ("bf16", "bf16")])
def test_configs_stored_before_the_precision_field_still_load(tmp_path, amp, expected):
    data = tiny_config(tmp_path)
    data["optim"] = {k: v for k, v in data["optim"].items() if k != "precision"} | {"amp": amp}
    assert train_config_from_dict(data).optim.precision == expected


def test_bf16_training_steps_keep_fp32_weights_and_track_fp32(tmp_path, bf16_units):
    bf16_units(True)
    cfg = train_config_from_dict(tiny_config(tmp_path))
    result = measure_training(cfg, steps=1, warmup=0, objects=2, precisions=("fp32", "bf16", "auto"))
    runs = result["runs"]
    assert [runs[p]["precision_used"] for p in ("fp32", "bf16", "auto")] == ["fp32", "bf16", "bf16"]
    assert all(r["frames_per_s"] > 0 for r in runs.values())
    assert result["precision"] == "fp32" and result["frames_per_s"] == runs["fp32"]["frames_per_s"]


def test_bf16_gradients_point_the_way_of_fp32(tmp_path, bf16_units):
    from motpose_core.bench.training import _runner, synthetic_batch
    from motpose_core.train.engine import compute_losses, prepare_batch

    bf16_units(True)
    # Without the cross-ratio term: on a random model the 32 keypoints nearly coincide, and the ratios
    # of their tiny distances change by 40 % with bf16's 0.6 % error in the embeddings (measured).
    cfg = train_config_from_dict(tiny_config(tmp_path, loss={"weights": {"cross_ratio": 0.0}}))
    catalog = load_catalog()
    images, K_t, targets = prepare_batch(synthetic_batch(cfg, catalog, 2, cfg.seed), CPU)
    losses, grads = {}, {}
    for name in ("fp32", "bf16"):
        runner = _runner(cfg, name, catalog, CPU, 1)  # the same initial weights (the config's seed)
        runner.model.train()
        losses_all = compute_losses(runner.model, runner.criterion, images, K_t, targets, False, runner.dtype)
        loss = losses_all["loss"]
        loss.backward()
        assert loss.dtype == torch.float32 and all(p.dtype == torch.float32 for p in runner.params)
        losses[name] = float(loss.detach())
        grads[name] = torch.cat([p.grad.flatten() for p in runner.params if p.grad is not None])
    assert losses["bf16"] == pytest.approx(losses["fp32"], rel=0.05)
    assert torch.nn.functional.cosine_similarity(grads["fp32"], grads["bf16"], dim=0) > 0.9


# ---- channels-last ------------------------------------------------------------------------------------

def test_trunk_runs_channels_last_with_the_numbers_of_nchw_weights(tmp_path):
    model = tiny_model()
    convs = [m for m in model.backbone.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(c.weight.is_contiguous(memory_format=torch.channels_last) for c in convs)
    images = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        features = model.backbone(images)
        assert features.is_contiguous(memory_format=torch.channels_last)
        nchw = tiny_model().to(memory_format=torch.contiguous_format)
        assert not nchw.backbone.body.conv1.weight.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(features, nchw.backbone.input_proj(nchw.backbone.body(
            images.contiguous(memory_format=torch.contiguous_format))), atol=1e-5, rtol=1e-4)
    path = save_checkpoint(tmp_path / "m.pt", model, model.cfg)
    loaded, _, _ = load_checkpoint(path)
    assert loaded.backbone.body.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        torch.testing.assert_close(loaded.backbone(images), features, atol=0, rtol=0)
