"""Training: config validation, schedule, checkpoint / resume, overfitting a few frames, 2-process DDP."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
import yaml
from fitting import ToyWindows, collate_toy, rotation_error_deg, tiny_config

from motpose_core.bench.training import measure_training
from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.train import command
from motpose_core.train.config import (
    ConfigError,
    load_train_config,
    stored_train_config,
    train_config_from_dict,
)
from motpose_core.train.engine import (
    Trainer,
    build_criterion,
    build_optimizer,
    lr_factor,
    read_training_state,
    train,
)

# ---- configuration -------------------------------------------------------------------------------

def test_shipped_configs(repo_root):
    paper = load_train_config(repo_root / "config" / "synpick_paper.yaml")
    assert (paper.model.backbone, paper.model.d_model, paper.model.enc_layers, paper.model.dec_layers) == \
        ("resnet50", 256, 6, 6)
    assert (paper.model.num_queries, paper.window, paper.image_size) == (30, 8, (640, 480))
    assert (paper.optim.batch_size, paper.optim.lr, paper.optim.epochs) == (4, 1e-4, 150)
    w = paper.loss.weights
    weights = (w.cls, w.bbox, w.giou, w.keypoints, w.cross_ratio, w.pose, w.temporal)
    assert weights == (1, 5, 2, 10, 1, 0.05, 0.1)
    assert paper.loss.eos_coef == 0.1
    ycbv = load_train_config(repo_root / "config" / "ycbv_paper.yaml")
    assert ycbv.model.num_queries == 20
    lite = load_train_config(repo_root / "config" / "synpick_lite.yaml")
    assert lite.model.backbone == "resnet18" and lite.image_size == (320, 240)
    assert (paper.data.random_window_length, lite.data.random_window_length) == (False, True)


@pytest.mark.parametrize(("section", "values", "field"), [
    ("optim", {"lr": -1.0}, "optim.lr"),
    ("optim", {"lrate": 1.0}, "optim.lrate"),
    ("optim", {"schedule": "linear"}, "optim.schedule"),
    ("loss", {"weights": {"pose": "heavy"}}, "loss.weights.pose"),
    ("data", {"window": 5}, "data.window"),
    ("data", {"min_visib": 2.0}, "data.min_visib"),
    ("data", {"val_score_threshold": 1.0}, "data.val_score_threshold"),
    ("model", {"d_model": 33}, "d_model"),
    ("loss", {"weights": {"enc_cls": 1.0}}, "loss.weights.enc_cls"),  # needs model.encoder_class_head
    ("loss", {"weights": {"enc_bbox": 5.0}}, "loss.weights.enc_bbox"),  # needs model.query_selection
    ("model", {"encoder_class_head": True, "query_selection": True}, "loss.weights.enc_cls"),  # must be > 0
    ("loss", {"weights": {"reader_kp": 1.0}}, "loss.weights.reader_kp"),  # needs the teacher-forced reader
    ("model", {"roi_features": True, "keypoint_reader": True, "keypoints_in_box": True,
               "keypoint_reader_teacher": True}, "loss.weights.reader_kp"),  # must be > 0
    ("loss", {"rotation_half_turns": "yes"}, "loss.rotation_half_turns"),
    ("model", {"half_turn_class": True}, "model.half_turn_class"),  # needs loss.rotation_half_turns
    ("loss", {"weights": {"roi_rot": 1.0}}, "loss.weights.roi_rot"),  # needs model.roi_head
    ("model", {"roi_features": True, "roi_head": True}, "loss.weights.roi_bbox"),  # its losses must be > 0
    ("loss", {"roi_rotation": "l2"}, "loss.roi_rotation"),
    ("loss", {"roi_rotation": "frobenius"}, "loss.roi_rotation"),  # needs model.roi_head
    ("loss", {"weights": {"roi_trans": 1.0}}, "loss.weights.roi_trans"),  # needs model.roi_translation
    ("loss", {"weights": {"roi_depth": 1.0}}, "loss.weights.roi_depth"),  # needs model.roi_depth
    ("loss", {"weights": {"roi_cls": 1.0}}, "loss.weights.roi_cls"),  # needs model.roi_class
    ("loss", {"rotation_half_turns": True, "weights": {"half_turn": 1.0}}, "loss.weights.half_turn"),
    ("device", "tpu", "device"),
])
def test_config_errors_name_file_and_field(tmp_path, section, values, field):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, **{section: values})))
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and field in str(err.value)


def test_the_depth_reader_needs_its_loss(tmp_path):
    weights = {"roi_bbox": 5.0, "roi_giou": 2.0, "roi_rot": 100.0, "roi_half_turn": 1.0, "roi_trans": 1.0}
    model = {"roi_features": True, "roi_head": True, "roi_translation": True, "roi_depth": True}
    with pytest.raises(ConfigError, match=r"loss\.weights\.roi_depth"):
        train_config_from_dict(tiny_config(tmp_path, model=model, loss={"weights": weights}))
    weights["roi_depth"] = 1.0
    cfg = train_config_from_dict(tiny_config(tmp_path, model=model, loss={"weights": weights}))
    assert cfg.model.roi_depth and cfg.loss.weights.roi_depth == 1.0


def test_the_half_turn_rotation_loss_reaches_the_criterion(tmp_path):
    catalog = load_catalog()
    for flag in (False, True):
        cfg = train_config_from_dict(tiny_config(tmp_path, loss={"rotation_half_turns": flag}))
        assert build_criterion(cfg, catalog).rotation_half_turns is flag
    loss = {"rotation_half_turns": True, "weights": {"half_turn": 0.5}}
    cfg = train_config_from_dict(tiny_config(tmp_path, model={"half_turn_class": True}, loss=loss))
    assert cfg.model.half_turn_class
    assert build_criterion(cfg, catalog).weights.per_term()["loss_half_turn"] == 0.5
    with pytest.raises(ConfigError, match=r"loss\.weights\.half_turn"):  # the class without its loss
        train_config_from_dict(tiny_config(tmp_path, model={"half_turn_class": True},
                                           loss={"rotation_half_turns": True}))


def test_config_base_file(tmp_path):
    base = tiny_config(tmp_path)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "base.yaml").write_text(yaml.safe_dump(base))
    child = tmp_path / "configs" / "child.yaml"
    child.write_text(yaml.safe_dump({"base": "base.yaml", "model": {"num_queries": 9},
                                     "data": {"train_splits": ["train_move3"]}, "seed": 7}))
    cfg = load_train_config(child)
    assert (cfg.model.num_queries, cfg.data.train_splits, cfg.seed) == (9, ["train_move3"], 7)
    assert cfg.model.d_model == base["model"]["d_model"]  # a mapping merges key by key
    assert cfg.optim.epochs == base["optim"]["epochs"]


def test_repo_single_frame_config_is_the_lite_one_without_fusion(repo_root):
    fused = load_train_config(repo_root / "config" / "synpick_lite.yaml")
    single = load_train_config(repo_root / "config" / "synpick_lite_single.yaml")
    assert (single.model.window, single.model.temporal_fusion) == (1, False)
    assert single.out_dir != fused.out_dir
    same = {f: getattr(fused, f) for f in ("data", "optim", "loss", "seed", "device")}
    assert same == {f: getattr(single, f) for f in same}
    assert dataclasses.replace(single.model, window=2, temporal_fusion=True) == fused.model


@pytest.mark.parametrize(("base", "message"), [
    ("missing.yaml", "missing.yaml: file not found"),
    ("child.yaml", "comes back to this file"),
    (3, "base: must be the path of a YAML file"),
])
def test_config_base_errors(tmp_path, base, message):
    child = tmp_path / "child.yaml"
    child.write_text(yaml.safe_dump({"base": base, "seed": 1}))
    with pytest.raises(ConfigError) as err:
        load_train_config(child)
    assert str(child) in str(err.value) and message in str(err.value)


def test_renamed_monitor_metric_is_refused_in_a_config_and_updated_in_a_stored_one(tmp_path, repo_root):
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, optim={"monitor": "val_add_s_auc"})))
    with pytest.raises(ConfigError, match=r"old\.yaml: optim\.monitor: 'val_add_s_auc' is now called "
                                          r"'val_add_or_adds_auc' \(ADD\(-S\) AUC"):
        load_train_config(path)
    stored = train_config_from_dict(tiny_config(tmp_path, optim={"monitor": "val_add_s_auc"}), stored=True)
    assert stored.optim.monitor == "val_add_or_adds_auc"
    assert load_train_config(repo_root / "config" / "synpick_lite.yaml").optim.monitor == \
        "val_add_or_adds_auc"


def test_config_not_yaml(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("model: [unclosed\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml: not valid YAML"):
        load_train_config(path)


def test_command_reports_bad_config(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, optim={"epochs": 0})))
    parser = __import__("argparse").ArgumentParser()
    command.add_arguments(parser)
    assert command.run(parser.parse_args(["--config", str(path)])) == 2
    assert "optim.epochs" in capsys.readouterr().err


def test_command_reports_a_diverged_training_without_a_traceback(tmp_path, capsys, monkeypatch):
    data = (ToyWindows(4, 2, seed=1), ToyWindows(2, 2, seed=2))
    monkeypatch.setattr("motpose_core.train.engine.train",
                        lambda cfg, **kw: train(cfg, datasets=data, collate_fn=collate_toy, **kw))
    path = tmp_path / "diverging.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, optim={"epochs": 2, "lr": 1e30, "lr_backbone": 1e30,
                                                                "lr_pose": 1e30, "clip": 0.0})))
    parser = __import__("argparse").ArgumentParser()
    command.add_arguments(parser)
    assert command.run(parser.parse_args(["--config", str(path), "--no-progress"])) == 2
    assert "diverged" in capsys.readouterr().err


def test_lr_schedules(tmp_path):
    step = train_config_from_dict(tiny_config(tmp_path, optim={"schedule": "step", "lr_drop": 2,
                                                               "epochs": 6}))
    assert [lr_factor(s, 10, step) for s in (0, 19, 20, 39, 40)] == pytest.approx([1, 1, 0.1, 0.1, 0.01])
    cos = train_config_from_dict(tiny_config(tmp_path, optim={"schedule": "cosine", "epochs": 2}))
    assert lr_factor(0, 10, cos) == pytest.approx(1.0)
    assert lr_factor(10, 10, cos) == pytest.approx(0.5)
    assert lr_factor(20, 10, cos) == pytest.approx(0.0, abs=1e-9)
    warm = train_config_from_dict(tiny_config(tmp_path, optim={"warmup_steps": 4}))
    assert [lr_factor(s, 10, warm) for s in range(5)] == pytest.approx([0.25, 0.5, 0.75, 1, 1])


def test_backbone_gets_its_own_lr(tmp_path):
    from motpose_core.model.motpose import MOTPose

    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"lr": 1e-3, "lr_backbone": 1e-5}))
    model = MOTPose(cfg.model)
    opt = build_optimizer(model, cfg)
    lrs = sorted(g["lr"] for g in opt.param_groups)
    assert lrs == [1e-5, 1e-3]
    trunk = {id(p) for n, p in model.named_parameters() if n.startswith("backbone.body.") and p.requires_grad}
    small = next(g for g in opt.param_groups if g["lr"] == 1e-5)
    assert {id(p) for p in small["params"]} == trunk
    assert any(n.startswith("backbone.input_proj") for n, _ in model.named_parameters())
    assert all(g["eps"] == 1e-8 for g in opt.param_groups)
    small_eps = train_config_from_dict(tiny_config(tmp_path, optim={"eps": 1e-12}))
    assert all(g["eps"] == 1e-12 for g in build_optimizer(model, small_eps).param_groups)
    with pytest.raises(ConfigError, match=r"optim\.eps"):
        train_config_from_dict(tiny_config(tmp_path, optim={"eps": 0.0}))


def test_pose_path_gets_lr_pose(tmp_path):
    from motpose_core.model.motpose import MOTPose

    model_cfg = {"roi_features": True, "keypoint_reader": True, "keypoints_in_box": True}
    cfg = train_config_from_dict(tiny_config(tmp_path, model=model_cfg,
                                             optim={"lr": 1e-4, "lr_backbone": 1e-5, "lr_pose": 1e-3}))
    model = MOTPose(cfg.model)
    groups = {g["lr"]: {id(p) for p in g["params"]} for g in build_optimizer(model, cfg).param_groups}
    assert sorted(groups) == [1e-5, 1e-4, 1e-3]
    pose = {id(p) for n, p in model.named_parameters()
            if n.startswith(("roi.", "keypoint_reader.", "heads.keypoint_embed.", "pose_heads."))}
    assert groups[1e-3] == pose and id(model.keypoint_reader.mlp.layers[0].weight) in pose
    assert id(model.heads.class_embed.weight) in groups[1e-4]
    plain = train_config_from_dict(tiny_config(tmp_path, model=model_cfg, optim={"lr_backbone": 1e-5}))
    assert len(build_optimizer(model, plain).param_groups) == 2  # null: the pose path at lr
    with pytest.raises(ConfigError, match=r"optim\.lr_pose: must be a positive number"):
        train_config_from_dict(tiny_config(tmp_path, optim={"lr_pose": 0.0}))


def test_the_teacher_forced_reader_trains_on_its_own_loss(tmp_path):
    model_cfg = {"roi_features": True, "keypoint_reader": True, "keypoints_in_box": True,
                 "keypoint_reader_teacher": True, "reader_box_noise": 0.0}
    cfg = train_config_from_dict(tiny_config(tmp_path, model=model_cfg, log_every=1, optim={"epochs": 5},
                                             loss={"weights": {"reader_kp": 10.0}}))
    trainer = Trainer(cfg, (ToyWindows(4, 2, seed=1), None), progress=False, collate_fn=collate_toy)
    start = _params(trainer.model)
    trainer.fit()
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    reader = [r["loss_reader_kp"] for r in records if r["type"] == "step"]
    assert len(reader) == 10 and all(math.isfinite(v) and v > 0 for v in reader)
    assert sum(reader[-2:]) < sum(reader[:2])  # the same 4 windows in the first and the last epoch
    moved = _params(trainer.model)
    assert any(not torch.equal(start[k], moved[k]) for k in start if k.startswith("keypoint_reader.mlp"))


@pytest.mark.parametrize("translation", [False, True])
def test_the_roi_head_trains_on_its_own_losses(tmp_path, translation):
    weights = {"roi_bbox": 5.0, "roi_giou": 2.0, "roi_rot": 100.0, "roi_half_turn": 1.0}
    model = {"roi_features": True, "roi_head": True, "reader_box_noise": 0.0}
    if translation:  # with the centre, depth and class readers
        weights.update(roi_trans=1.0, roi_depth=1.0, roi_cls=1.0)
        model.update(roi_translation=True, roi_depth=True, roi_class=True)
    cfg = train_config_from_dict(tiny_config(tmp_path, model=model, log_every=1,
                                             optim={"epochs": 8, "lr_pose": 1e-3}, loss={"weights": weights}))
    trainer = Trainer(cfg, (ToyWindows(4, 2, seed=1), ToyWindows(2, 2, seed=2)), progress=False,
                      collate_fn=collate_toy)
    assert {id(p) for p in trainer.model.roi_head.parameters()} <= {
        id(p) for g in trainer.optimizer.param_groups if g["lr"] == 1e-3 for p in g["params"]}
    head = trainer.model.roi_head
    # their zero last layers move: the reads train (the centre's and depth's fall: tests/test_roi_stage.py)
    more = [head.translation_reader, head.depth_reader, head.class_reader] if translation else []
    readers = [head.rotation_reader, *more]
    last_layers = [reader.mlp.layers[-1].weight for reader in readers]
    assert not any(layer.any() for layer in last_layers)
    trainer.fit()
    assert all(layer.abs().sum() > 0 for layer in last_layers)
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if r["type"] == "step"]
    keys = ["loss_roi_bbox", "loss_roi_giou", "loss_roi_rot", "loss_roi_half_turn"]
    more = ["loss_roi_trans", "loss_roi_depth", "loss_roi_cls"]
    for key in keys + (more if translation else []):
        values = [r[key] for r in steps]
        assert len(values) == 16 and all(math.isfinite(v) for v in values), key
    assert translation or not set(more) & set(steps[0])
    rotation = [r["loss_roi_rot"] for r in steps]
    assert sum(rotation[-2:]) < 0.7 * sum(rotation[:2])  # the same 4 windows in the first and the last epoch
    epochs = [r for r in records if r["type"] == "epoch"]  # validated in eval mode: the RoI head's boxes
    assert len(epochs) == 8 and all(math.isfinite(r["val"]["loss_bbox"]) for r in epochs)


# ---- checkpoints and resume ----------------------------------------------------------------------

def _params(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_init_from_starts_a_new_schedule_from_a_checkpoints_weights(tmp_path):
    data = (ToyWindows(4, 2, seed=1), ToyWindows(2, 2, seed=2))
    first = train(train_config_from_dict(tiny_config(tmp_path, out_dir=str(tmp_path / "a"))), datasets=data,
                  collate_fn=collate_toy, progress=False)
    second = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 1}, out_dir=str(tmp_path / "b")))
    trainer = Trainer(second, data, progress=False, collate_fn=collate_toy)
    trainer.init_weights(tmp_path / "a" / "last.pt")
    start = _params(trainer.model)
    for key, value in _params(first.model).items():
        assert torch.equal(start[key], value), key
    assert trainer.start_epoch == 0 and not trainer.optimizer.state_dict()["state"]
    result = trainer.fit()
    assert [r["epoch"] for r in result.history] == [0]
    assert any(not torch.equal(start[k], v) for k, v in _params(result.model).items())  # it trained on
    _, _, extra = load_checkpoint(tmp_path / "b" / "last.pt")
    assert extra["init_from"] == str(tmp_path / "a" / "last.pt")
    other = train_config_from_dict(tiny_config(tmp_path, model={"num_queries": 7},
                                               out_dir=str(tmp_path / "c")))
    with pytest.raises(ConfigError, match="num_queries: 6 vs 7"):
        Trainer(other, data, progress=False, collate_fn=collate_toy).init_weights(tmp_path / "a" / "last.pt")
    with pytest.raises(ConfigError, match="either resume or init_from"):
        train(second, resume=tmp_path / "a" / "last.pt", init_from=tmp_path / "a" / "last.pt", datasets=data,
              collate_fn=collate_toy, progress=False)


def test_checkpoint_resume_continues(tmp_path):
    data = (ToyWindows(4, 2, seed=1), ToyWindows(2, 2, seed=2))
    straight = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 3}, out_dir=str(tmp_path / "a")))
    full = train(straight, datasets=data, collate_fn=collate_toy, progress=False)
    first = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 2}, out_dir=str(tmp_path / "b")))
    part = train(first, datasets=data, collate_fn=collate_toy, progress=False)
    assert [r["epoch"] for r in part.history] == [0, 1]
    last = tmp_path / "b" / "last.pt"
    payload = torch.load(last, map_location="cpu", weights_only=True)  # plain tensors and types only
    assert payload["training"]["epoch"] == 1 and (tmp_path / "b" / "best.pt").is_file()
    model, _, extra = load_checkpoint(tmp_path / "b" / "best.pt")
    assert extra["epoch"] in (0, 1) and not model.training

    more = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 3}, out_dir=str(tmp_path / "b")))
    trainer = Trainer(more, data, progress=False, collate_fn=collate_toy)
    trainer.resume(last)
    assert trainer.start_epoch == 2
    saved = read_training_state(last)[2]["optimizer"]
    now = trainer.optimizer.state_dict()
    assert now["param_groups"] == saved["param_groups"]
    for key, state in saved["state"].items():
        assert torch.equal(now["state"][key]["exp_avg"], state["exp_avg"])
        assert int(now["state"][key]["step"]) == int(state["step"]) == 2 * 2  # 2 epochs x 2 steps
    resumed = trainer.fit()
    assert [r["epoch"] for r in resumed.history] == [2]
    lines = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines if r["type"] == "epoch"] == [0, 1, 2]
    # 2 epochs + resume + 1 epoch gives the same weights as 3 epochs in one go
    a, b = _params(full.model), _params(resumed.model)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5), k


def test_early_stopping_validate_hook_and_step_log(tmp_path):
    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 20, "patience": 2, "monitor": "score",
                                                              "monitor_mode": "max"}, log_every=1))
    calls = []

    def validate(model, cfg, epoch):  # a metric that never improves after the first epoch
        calls.append(epoch)
        return {"score": 1.0}

    result = train(cfg, datasets=(ToyWindows(2, 2), None), collate_fn=collate_toy, progress=False,
                   validate_fn=validate)
    assert result.stopped_early and result.epochs_run == 3 and calls == [0, 1, 2]
    assert result.best_epoch == 0 and result.best_metric == 1.0
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if r["type"] == "step"]
    assert len(steps) == 3 and {"loss", "loss_ce", "lr"} <= set(steps[0])
    assert [r["val"]["score"] for r in records if r["type"] == "epoch"] == [1.0, 1.0, 1.0]


def test_keep_checkpoints_keeps_every_epochs_weights_by_step(tmp_path):
    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 3}, keep_checkpoints=True))
    weights = []

    def validate(model, cfg, epoch):  # the weights at each epoch's end, before its checkpoints
        weights.append(_params(model))
        return {"loss": 1.0}

    train(cfg, datasets=(ToyWindows(2, 2), None), collate_fn=collate_toy, progress=False,
          validate_fn=validate)
    run = tmp_path / "run"
    assert sorted(p.name for p in run.glob("step*.pt")) == ["step1.pt", "step2.pt", "step3.pt"]
    for epoch, step in enumerate((1, 2, 3)):
        model, _, extra = load_checkpoint(run / f"step{step}.pt")
        assert extra["step"] == step and extra["epoch"] == epoch
        assert all(torch.equal(v, weights[epoch][k]) for k, v in _params(model).items())
    assert "training" not in torch.load(run / "step1.pt", weights_only=True)
    plain = train_config_from_dict(tiny_config(tmp_path / "plain", optim={"epochs": 1}))
    train(plain, datasets=(ToyWindows(2, 2), None), collate_fn=collate_toy, progress=False)
    assert not list((tmp_path / "plain" / "run").glob("step*.pt"))  # off by default


@pytest.mark.parametrize("all_frames", [False, True])
def test_training_on_windows_of_random_length(tmp_path, all_frames):
    lengths = []

    def recording_collate(batch):
        lengths.append({len(targets) for _, targets in batch})
        return collate_toy(batch)

    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"epochs": 1, "steps_per_epoch": 8},
                                             data={"random_window_length": True},
                                             loss={"all_frames": all_frames}, log_every=1))
    data = ToyWindows(4, 2, seed=7, repeat=4)
    train(cfg, datasets=(data, None), collate_fn=recording_collate, progress=False)
    assert all(len(batch) == 1 for batch in lengths)  # one length per batch
    assert {n for batch in lengths for n in batch} == {1, 2}
    steps = [json.loads(x) for x in (Path(cfg.out_dir) / "metrics.jsonl").read_text().splitlines()]
    assert len([r for r in steps if r["type"] == "step" and math.isfinite(r["loss"])]) == 8


def test_bench_measures_frames_per_second(tmp_path):
    cfg = train_config_from_dict(tiny_config(tmp_path))
    result = measure_training(cfg, steps=1, warmup=0, objects=2)
    assert result["frames_per_s"] > 0 and result["batch_windows"] * result["window"] == 4


# ---- learning ------------------------------------------------------------------------------------

def _pose_errors(model, data: ToyWindows) -> tuple[float, float, float]:
    """Mean translation error (m), mean rotation error (deg, non-symmetric objects), class accuracy
    over every frame of the windows (frame k fused with the k earlier ones, as streaming does)."""
    symmetric = {i - 1 for i in load_catalog().symmetric_ids()}
    images, targets = collate_toy(data.items)
    K = torch.stack([torch.stack([f["K"] for f in w]) for w in targets])
    model.eval()
    with torch.no_grad():
        out = model(images, K, aux=False, all_frames=True)
    t_err, r_err, correct, total = [], [], 0, 0
    for k, frame_out in enumerate([*out["frame_outputs"], out]):
        truth = [w[k] for w in targets]
        matches = HungarianMatcher()({key: frame_out[key] for key in ("pred_logits", "pred_boxes")}, truth)
        for b, (rows, cols) in enumerate(matches):
            for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
                t_err.append(float((frame_out["pred_t"][b, r] - truth[b]["t"][c]).norm()))
                if int(truth[b]["labels"][c]) not in symmetric:
                    r_err.append(rotation_error_deg(frame_out["pred_R"][b, r], truth[b]["R"][c]))
                correct += int(frame_out["pred_logits"][b, r].argmax()) == int(truth[b]["labels"][c])
                total += 1
    return float(np.mean(t_err)), float(np.mean(r_err)) if r_err else math.nan, correct / total


@pytest.mark.slow
def test_tiny_model_overfits_a_few_frames(fitted_toy):
    steps = [json.loads(x) for x in (fitted_toy.run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in steps if r["type"] == "step"]
    assert len(losses) == 300
    # a drop of more than 10x (the fit's last steps are noisy: 0.04-0.06 x the first loss, by CPU)
    assert np.mean(losses[-10:]) < 0.1 * losses[0]
    t_err, r_err, acc = _pose_errors(fitted_toy.model, fitted_toy.data)
    assert acc == 1.0
    assert t_err < 0.02  # metres, objects at 0.5-0.7 m
    assert math.isnan(r_err) or r_err < 15.0  # degrees (NaN: only symmetric objects)


# ---- data parallel -------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg_dict: dict, out: str) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    from motpose_core.train import distributed

    cfg = train_config_from_dict(cfg_dict)
    result = train(cfg, datasets=(ToyWindows(4, 2, seed=7), None), collate_fn=collate_toy, progress=False)
    torch.save({k: v.detach() for k, v in result.model.state_dict().items()}, Path(out) / f"rank{rank}.pt")
    distributed.cleanup_distributed()


@pytest.mark.slow
def test_two_process_gloo_ddp_step(tmp_path):
    cfg = tiny_config(tmp_path, optim={"epochs": 1, "batch_size": 1, "steps_per_epoch": 2})
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    start = Trainer(train_config_from_dict(cfg), (ToyWindows(4, 2, seed=7), None), collate_fn=collate_toy,
                    progress=False).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # the ranks stay in sync
    assert any(not torch.equal(a[k], start[k]) for k in a)  # and they trained
    records = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(records) == 1  # only rank 0 logs
    assert (tmp_path / "run" / "last.pt").is_file()


def test_command_line_overrides_config_fields(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, optim={"epochs": 3, "patience": 2})))
    parser = __import__("argparse").ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(["--config", str(path), "--epochs", "5", "--patience", "0",
                              "--out-dir", str(tmp_path / "o")])
    cfg = command.apply_overrides(load_train_config(path), args)
    assert (cfg.optim.epochs, cfg.optim.patience, cfg.out_dir) == (5, 0, str(tmp_path / "o"))
    with pytest.raises(ConfigError, match=r"optim\.patience"):
        command.apply_overrides(load_train_config(path), parser.parse_args(["--config", str(path),
                                                                            "--patience", "-1"]))


def test_set_overrides_any_field_and_names_a_bad_one(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path)))
    parser = __import__("argparse").ArgumentParser()
    command.add_arguments(parser)

    def apply(*sets):
        argv = ["--config", str(path)] + [arg for item in sets for arg in ("--set", item)]
        return command.apply_overrides(load_train_config(path), parser.parse_args(argv))

    cfg = apply("data.val_holdout=0.25", "optim.monitor=val_adds_auc", "model.num_queries=4", "seed=3",
                "optim.eps=1e-12")  # YAML 1.1 reads 1e-12 as a string; motpose's loader, a number
    got = (cfg.data.val_holdout, cfg.optim.monitor, cfg.model.num_queries, cfg.seed, cfg.optim.eps)
    assert got == (0.25, "val_adds_auc", 4, 3, 1e-12)
    with pytest.raises(ConfigError, match=r"data\.val_holdout"):
        apply("data.val_holdout=2")  # validated like the file
    with pytest.raises(ConfigError, match=r"data\.holdout: unknown field"):
        apply("data.holdout=0.1")
    with pytest.raises(ConfigError, match=r"--set optim\.lr\.x: optim\.lr is not a config section"):
        apply("optim.lr.x=1")
    with pytest.raises(ConfigError, match="expected FIELD=VALUE"):
        apply("optim.lr")



def test_stored_train_config_reads_a_training_checkpoints_config_and_names_one_without(tmp_path):
    cfg = train_config_from_dict(tiny_config(tmp_path, optim={"lr": 3e-4}))
    stored = stored_train_config("run/best.pt", {"train_config": cfg.to_dict()})
    assert stored.optim.lr == 3e-4 and stored.model == cfg.model
    assert stored.source == "run/best.pt (its training config)"
    with pytest.raises(ConfigError, match=r"ship\.pt: holds no training config \(an exported model\?\)"):
        stored_train_config("ship.pt", {"exported_from": "best.pt"})
