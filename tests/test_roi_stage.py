"""`motpose fit-roi-head`: the RoI pose head fitted on a frozen detector's maps (a detector without
the head gains one, every other weight kept), its losses falling, the summary it writes, and clear
errors for bad options and data."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import pytest
import torch

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from motpose_core.memory import release_free_memory
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.synth import GeneratorConfig, generate_sequence
from motpose_core.train.config import ConfigError
from motpose_core.train.roi_stage import StageConfig, collect_maps, split_dataset, with_roi_head
from motpose_ros.cli import main as cli_main


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """Two generated 128x96 sequences of 3 frames (4 objects each) as a training split, one as a
    held-out split."""
    root = tmp_path_factory.mktemp("roi_stage_data")
    for index, (seed, split) in enumerate(((7, "train_pick3"), (8, "train_pick3"), (9, "test_pick3"))):
        generate_sequence(GeneratorConfig(resolution=(128, 96), frames=3, objects=4, seed=seed), split,
                          index, root)
    return root


@pytest.fixture(scope="module")
def detector(tmp_path_factory) -> Path:
    """A tiny randomly initialised detector at 128x96, without the RoI head or RoI features."""
    cfg = ModelConfig(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1,
                      dim_feedforward=64, num_queries=5, image_size=(128, 96), window=2)
    torch.manual_seed(0)
    model = MOTPose(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return save_checkpoint(tmp_path_factory.mktemp("roi_stage_ckpt") / "detector.pt", model, cfg,
                           extra={"step": 7})


def test_a_detector_fitted_with_the_head_keeps_its_weights_and_reads_its_training_frames_better(
        generated, detector, tmp_path, capsys):
    out = tmp_path / "with_roi.pt"
    train = str(generated / "train_pick3")
    rc = cli_main(["fit-roi-head", "--checkpoint", str(detector), "--data", train, "--val", train,
                   "--out", str(out), "--steps", "200", "--frames-per-step", "2", "--box-noise", "0.05",
                   "--no-translation", "--no-classes", "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and f"wrote {out}" in printed
    assert "class right" not in printed
    model, cfg, extra = load_checkpoint(out)
    assert cfg.roi_head and not cfg.roi_features and extra["step"] == 7  # the input's extra kept
    before, _, _ = read_checkpoint(detector)
    after = model.state_dict()
    assert set(after) - set(before) and all(k.startswith("roi_head.") for k in set(after) - set(before))
    assert all(torch.equal(before[k], after[k]) for k in before)  # the detector itself is unchanged
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary == extra["roi_stage"] and summary["frames"] == 6
    assert summary["settings"]["steps"] == 200 and summary["settings"]["rotation_loss"] == "frobenius"
    first, last = summary["losses"][0], summary["losses"][-1]
    assert [first["step"], last["step"]] == [100, 200]
    assert last["loss_roi_rot"] < first["loss_roi_rot"] and last["loss_roi_bbox"] < first["loss_roi_bbox"]
    scored = {name: summary["val"][name][train] for name in ("before", "after")}
    assert scored["before"]["objects"] == scored["after"]["objects"] > 0
    key = "rotation_deg_modulo_half_turns"
    assert scored["after"][key] < scored["before"][key]
    start = scored["before"]
    assert start["box_iou_refined"] == pytest.approx(start["box_iou_displaced"])  # zero init: no refinement
    # A detector that has the head continues from it: the same head, fitted further.
    again = tmp_path / "again.pt"
    assert cli_main(["fit-roi-head", "--checkpoint", str(out), "--data", train, "--out", str(again),
                     "--steps", "1", "--lr", "1e-12", "--rotation-loss", "ploss", "--no-progress"]) == 0
    capsys.readouterr()
    continued = load_checkpoint(again)[0].state_dict()
    assert all(torch.allclose(after[k], continued[k], atol=1e-6) for k in after)
    # By default (--translation, --depth) fresh translation and depth readers beside the fitted head,
    # which it keeps, and (--classes) the class reader.
    placed = tmp_path / "placed.pt"
    assert cli_main(["fit-roi-head", "--checkpoint", str(out), "--data", train, "--val", train,
                     "--out", str(placed), "--steps", "200", "--frames-per-step", "2", "--box-noise", "0.05",
                     "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "px off" in printed and "cm off" in printed and "class right" in printed
    model, cfg, _ = load_checkpoint(placed)
    grown = model.state_dict()
    assert cfg.roi_translation and cfg.roi_depth and cfg.roi_class and set(grown) - set(after)
    readers = {k.split(".")[1] for k in set(grown) - set(after)}
    assert readers == {"translation_reader", "depth_reader", "class_reader"}
    summary = json.loads(placed.with_suffix(".json").read_text())
    assert all(summary["settings"][name] for name in ("translation", "depth", "classes"))
    first, last = summary["losses"][0], summary["losses"][-1]
    assert last["loss_roi_trans"] < 0.7 * first["loss_roi_trans"]
    assert last["loss_roi_depth"] < 0.7 * first["loss_roi_depth"]
    assert last["loss_roi_cls"] < 0.7 * first["loss_roi_cls"]
    scored = {name: summary["val"][name][train] for name in ("before", "after")}
    assert scored["after"]["centre_px"] < scored["before"]["centre_px"]
    assert scored["after"]["depth_cm"] < 0.7 * scored["before"]["depth_cm"]
    assert scored["after"]["class_right"] > scored["before"]["class_right"]
    assert scored["after"]["box_centre_px"] == scored["before"]["box_centre_px"]  # the same displaced boxes


def test_collect_maps_keeps_each_frame_with_objects_in_order(generated, detector, monkeypatch):
    """Each frame's map (float16, as the model gives it) and targets, frames without an object left
    out; the heap's free memory is handed back every TRIM_EVERY frames and at the end."""
    import motpose_core.train.roi_stage as stage

    model = with_roi_head(load_checkpoint(detector)[0])
    dataset = split_dataset([str(generated / "train_pick3")], model, load_catalog(), 1, 0.3)
    empty = 2  # a frame whose objects are all hidden, as min_visib leaves one
    real_getitem = type(dataset).__getitem__

    def getitem(self, i):
        images, targets = real_getitem(self, i)
        if i == empty:
            targets = [{**targets[0], "labels": targets[0]["labels"][:0]}]
        return images, targets

    monkeypatch.setattr(type(dataset), "__getitem__", getitem)
    trims = []
    monkeypatch.setattr(stage, "TRIM_EVERY", 2)
    monkeypatch.setattr(stage, "release_free_memory", lambda: trims.append(1))
    frames = collect_maps(model, dataset, torch.device("cpu"), progress=False)
    kept = [i for i in range(len(dataset)) if i != empty]
    assert frames.maps.dtype == torch.float16 and len(frames.maps) == len(frames.targets) == len(kept)
    with torch.no_grad():
        for row, i in enumerate(kept):
            images, targets = dataset[i]
            torch.testing.assert_close(frames.maps[row], model.roi_map(images)[0].half())
            torch.testing.assert_close(frames.targets[row]["boxes"], targets[0]["boxes"])
    assert len(trims) == len(kept) // 2 + 1
    assert release_free_memory() is (platform.libc_ver()[0] == "glibc")  # a no-op without glibc


def test_with_roi_head_adds_a_fresh_head_only_where_there_is_none(detector):
    model = load_checkpoint(detector)[0]
    grown = with_roi_head(model)
    assert grown is not model and grown.roi_head is not None and grown.cfg.roi_head
    assert with_roi_head(grown) is grown
    images = torch.rand(1, 2, 3, 96, 128)
    K = torch.tensor([[[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]]]).expand(1, 2, 3, 3)
    with torch.no_grad():
        plain, headed = model(images, K), grown(images, K)
    # Its zero last layers: the queries' own boxes, the identity rotation.
    assert torch.allclose(plain["pred_boxes"], headed["pred_boxes"], atol=1e-6)
    assert torch.allclose(headed["pred_R"], torch.eye(3).expand_as(headed["pred_R"]), atol=1e-6)


@pytest.mark.parametrize("args, message", [
    (["--steps", "0"], "--steps must be a whole number >= 1"),
    (["--box-noise", "1.5"], "--box-noise must be in [0, 1)"),
    (["--weights", "5", "2", "0", "1"], "--weights must be 4 positive numbers"),
    (["--lr", "-1"], "--lr must be positive"),
    (["--translation-weight", "0"], "--translation-weight must be positive"),
    (["--depth-weight", "0"], "--depth-weight must be positive"),
    (["--depth", "--no-translation"], "--depth needs --translation"),
    (["--classes-weight", "0"], "--classes-weight must be positive"),
])
def test_bad_options_are_named(generated, detector, tmp_path, capsys, args, message):
    rc = cli_main(["fit-roi-head", "--checkpoint", str(detector), "--data", str(generated / "train_pick3"),
                   "--out", str(tmp_path / "x.pt"), *args])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_missing_data_and_checkpoints_fail_with_their_names(generated, detector, tmp_path, capsys):
    missing = tmp_path / "nowhere"
    for args, name in ((["--checkpoint", str(detector), "--data", str(missing)], str(missing)),
                       (["--checkpoint", str(tmp_path / "none.pt"), "--data", str(generated)], "none.pt")):
        assert cli_main(["fit-roi-head", *args, "--out", str(tmp_path / "x.pt"), "--no-progress"]) == 2
        assert name in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--frames-per-step"):
        StageConfig(frames_per_step=0).validate()
    with pytest.raises(ConfigError, match="--rotation-loss must be one of"):
        StageConfig(rotation_loss="l1").validate()


def test_a_diverging_fit_is_reported_without_a_traceback(generated, detector, tmp_path, capsys):
    out = tmp_path / "diverged.pt"
    rc = cli_main(["fit-roi-head", "--checkpoint", str(detector), "--data", str(generated / "train_pick3"),
                   "--out", str(out), "--steps", "20", "--frames-per-step", "2", "--lr", "1e30",
                   "--no-progress"])
    assert rc == 2 and "the loss is not finite at step" in capsys.readouterr().err
    assert not out.exists()


def test_the_fit_is_seeded_and_the_translation_and_depth_readers_leave_the_other_reads_as_they_were(
        generated, detector, tmp_path):
    train = str(generated / "train_pick3")
    heads = {}
    for name, extra in (("plain", ["--no-translation"]), ("placed", []), ("again", ["--no-translation"])):
        out = tmp_path / f"{name}.pt"
        torch.rand(7 if name == "again" else 1)  # the global generator elsewhere: no matter
        assert cli_main(["fit-roi-head", "--checkpoint", str(detector), "--data", train, "--out", str(out),
                         "--steps", "30", "--frames-per-step", "2", "--no-progress", *extra]) == 0
        heads[name] = load_checkpoint(out)[0].roi_head.state_dict()
    shared = [k for k in heads["plain"] if not k.startswith(("translation_reader.", "depth_reader."))]
    assert set(heads["placed"]) - set(shared) and len(shared) == len(heads["plain"])
    for name in ("placed", "again"):
        assert all(torch.equal(heads[name][k], heads["plain"][k]) for k in shared), name
