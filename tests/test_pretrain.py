"""`motpose pretrain`: the config's validation, the dense diagnostics (Kabsch and PnP rotation,
accuracy, coordinate L1), a tiny run that learns, resume and the time budget, and the trunk it writes loading
into MOTPose through `model.pretrained` (and refused by a frozen-BatchNorm config)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from motpose_core.catalog import load_catalog
from motpose_core.data.dataset import WindowDataset
from motpose_core.eval.dense import DenseScores, fitted_rotation
from motpose_core.model.backbone import Backbone
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_core.synth import GeneratorConfig, generate_sequence
from motpose_core.train import pretrain as pretrain_module
from motpose_core.train.config import ConfigError
from motpose_core.train.pretrain import pretrain
from motpose_core.train.pretrain_config import DENSE_STRIDE, pretrain_config_from_dict
from motpose_ros.cli import main as cli_main

CATALOG = load_catalog()


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """A dataset folder with two generated 128x96 sequences of 2 frames (4 objects each), as a train
    and a test split."""
    root = tmp_path_factory.mktemp("pretrain_data")
    for seed, split in ((5, "train_pick3"), (6, "test_pick3")):
        cfg = GeneratorConfig(resolution=(128, 96), frames=2, objects=4, seed=seed)
        generate_sequence(cfg, split, 0, root)
    return root


def tiny(root: Path, out: Path, **over) -> dict:
    """A pretraining config mapping for the generated data at its 128x96."""
    data = {"data": {"root": str(root), "train_splits": ["train_pick3"], "test_splits": ["test_pick3"],
                     "test_stride": 1, "augment": False},
            "model": {"image_size": [128, 96]},
            "optim": {"steps": 6, "batch_size": 2, "warmup_steps": 1},
            "out_dir": str(out), "workers": 0, "eval_every": 3, "checkpoint_every": 2}
    for dotted, value in over.items():
        *sections, key = dotted.split("__")
        node = data
        for section in sections:
            node = node.setdefault(section, {})
        node[key] = value
    return data


@pytest.mark.parametrize("dotted, value, match", [
    ("model__backbone_norm", "frozen_bn", "model.backbone_norm: must be group"),
    ("model__backbone", "vgg", "model.backbone: must be one of"),
    ("optim__steps", 0, "optim.steps: must be a positive integer"),
    ("optim__precision", "int8", "optim.precision: must be one of"),
    ("loss__dense_cls", -1.0, "loss.dense_cls: must be >= 0"),
    ("data__train_splits", [], "data.train_splits: must name at least one split"),
    ("model__image_size", [4, 48], "model.image_size: must be at least 8"),
    ("data__bogus", 1, "data.bogus: unknown field"),
    ("optim__train_trunk", False, "optim.train_trunk: false needs model.init_trunk"),
    ("optim__train_trunk", "no", "optim.train_trunk: must be true or false"),
    ("model__init_trunk", "", "model.init_trunk: must be a trunk file path or null"),
])
def test_config_errors_name_the_field(tmp_path, dotted, value, match):
    with pytest.raises(ConfigError, match=match):
        pretrain_config_from_dict(tiny(tmp_path, tmp_path / "out", **{dotted: value}), "pre.yaml")


def test_shipped_config_is_valid_and_matches_the_lite_detector(repo_root):
    from motpose_core.train.config import load_train_config
    from motpose_core.train.pretrain_config import load_pretrain_config

    cfg = load_pretrain_config(repo_root / "config" / "pretrain_lite.yaml")
    lite = load_train_config(repo_root / "config" / "synpick_lite.yaml").model
    assert (cfg.model.backbone, cfg.model.backbone_norm, cfg.model.backbone_stages, cfg.model.image_size) == (
        lite.backbone, lite.backbone_norm, lite.backbone_stages, lite.image_size)


def test_fitted_rotation_recovers_a_known_turn_and_refuses_a_constant():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(40, 3)) * [0.05, 0.03, 0.02]
    turn = Rotation.from_euler("xyz", [30, -20, 75], degrees=True).as_matrix()
    assert np.allclose(fitted_rotation(points, points), np.eye(3), atol=1e-9)
    # true = turn @ predicted (+ an offset): the fit is `turn`
    assert np.allclose(fitted_rotation(points, points @ turn.T + 0.3), turn, atol=1e-9)
    assert fitted_rotation(np.zeros((40, 3)), points) is None
    line = np.outer(np.linspace(-1, 1, 40), [1.0, 2.0, 0.5])
    assert fitted_rotation(line, points) is None


def _frame_and_targets(generated: Path):
    dataset = WindowDataset([generated / "train_pick3"], window=1, image_size=(128, 96), catalog=CATALOG,
                            dense_stride=DENSE_STRIDE)
    _, targets = dataset[0]
    return dataset.frames(0)[0], {k: v.numpy() for k, v in targets[0].items() if k.startswith("dense_")}


def test_dense_scores_of_exact_turned_and_zero_predictions(generated):
    frame, targets = _frame_and_targets(generated)
    labels, coords = targets["dense_labels"].astype(np.int64), targets["dense_coords"].astype(np.float64)
    exact = DenseScores()
    exact.add(frame, labels, coords, targets, CATALOG, min_visib=0.0)
    summary = exact.summary()
    assert summary["objects"] >= 1
    assert summary["fg_accuracy"] == 1.0 and summary["coord_l1"] == 0.0
    assert summary["coord_l1_predict_zero"] > 0.1
    assert summary["rotation_median_deg"] < 0.5 and summary["rotation_half_turns_under_30deg"] == 1.0
    # the true points at their own pixels: PnP without depth recovers the pose as well
    assert summary["pnp_half_turns_median_deg"] < 1.0 and summary["pnp_half_turns_under_30deg"] == 1.0

    # Every object's metric points turned 90 deg about its z axis: the fit sees that turn, which is
    # not one of a box's half turns.
    turned = DenseScores()
    quarter = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    turned_coords = coords.copy()
    for obj in frame.objects:
        half = CATALOG[obj.obj_id].size_m / 2.0
        cells = labels == obj.obj_id - 1
        turned_coords[cells] = (coords[cells] * half) @ quarter.T / half
    turned.add(frame, labels, turned_coords, targets, CATALOG, min_visib=0.0)
    assert turned.summary()["rotation_median_deg"] == pytest.approx(90.0, abs=0.5)
    assert turned.summary()["rotation_half_turns_median_deg"] == pytest.approx(90.0, abs=0.5)
    assert turned.summary()["pnp_half_turns_median_deg"] == pytest.approx(90.0, abs=1.0)

    zero = DenseScores()
    background = np.full_like(labels, CATALOG.num_classes)
    zero.add(frame, background, np.zeros_like(coords), targets, CATALOG, min_visib=0.0)
    summary = zero.summary()
    assert summary["fg_accuracy"] == 0.0 and summary["coord_l1"] == summary["coord_l1_predict_zero"]
    assert summary["rotation_median_deg"] == np.inf and summary["rotation_half_turns_under_30deg"] == 0.0
    assert summary["pnp_half_turns_median_deg"] == np.inf and summary["pnp_half_turns_under_30deg"] == 0.0


def test_tiny_pretraining_learns_and_writes_a_trunk_mot_pose_loads(generated, tmp_path):
    cfg = pretrain_config_from_dict(tiny(generated, tmp_path / "out", optim__steps=40, optim__lr=2e-3,
                                         eval_every=40, checkpoint_every=20), "tiny")
    result = pretrain(cfg, progress=False)
    assert result.step == 40 and result.trunk == tmp_path / "out" / "trunk.pt"
    records = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if r["type"] == "step"]
    assert [r["step"] for r in steps] == list(range(1, 41))
    first, last = np.mean([r["loss"] for r in steps[:4]]), np.mean([r["loss"] for r in steps[-4:]])
    assert last < 0.7 * first  # two training images: the net fits them
    evals = [r for r in records if r["type"] == "eval"]
    assert [r["step"] for r in evals] == [40] and evals[0]["objects"] >= 1
    assert result.diagnostics == {k: v for k, v in evals[0].items() if k not in ("type", "step")}
    info = json.loads((tmp_path / "out" / "trunk.json").read_text())
    assert info["step"] == 40 and info["backbone_norm"] == "group"
    assert info["diagnostics"] == result.diagnostics

    trunk = torch.load(result.trunk, weights_only=True)
    assert "conv1.weight" in trunk and "layer3.1.bn2.weight" in trunk
    assert not any("layer4" in k for k in trunk)
    model_cfg = ModelConfig(backbone="resnet18", backbone_norm="group", backbone_stages=3, d_model=32,
                            nheads=2, enc_layers=1, dec_layers=1, dim_feedforward=64, num_queries=5,
                            image_size=(64, 48), window=2, f_train=100.0, pretrained=str(result.trunk))
    model = MOTPose(model_cfg)
    for key in ("conv1.weight", "layer2.0.bn1.weight", "layer3.1.conv2.weight"):
        assert torch.equal(model.backbone.body.state_dict()[key], trunk[key])
    # the residual branches keep their learned scales (no zero-init over pretrained weights)
    assert torch.equal(model.backbone.body.layer3[1].bn2.weight, trunk["layer3.1.bn2.weight"])
    assert torch.count_nonzero(trunk["layer3.1.bn2.weight"]) > 0
    with pytest.raises(ValueError, match=r"holds a GroupNorm trunk \(motpose pretrain\).*'group'"):
        Backbone("resnet18", 32, pretrained=result.trunk, norm="frozen_bn", stages=3)


def test_resume_continues_the_step_count_and_refuses_another_trunk(generated, tmp_path):
    out = tmp_path / "out"
    first = pretrain(pretrain_config_from_dict(tiny(generated, out, optim__steps=4), "tiny"), progress=False)
    assert first.step == 4
    longer = pretrain_config_from_dict(tiny(generated, out, optim__steps=7), "tiny")
    assert pretrain(longer, resume=True, progress=False).step == 7
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()
             if json.loads(line)["type"] == "step"]
    assert steps == list(range(1, 8))
    other = pretrain_config_from_dict(tiny(generated, out, model__backbone_stages=4), "tiny")
    with pytest.raises(ConfigError, match="holds model"):
        pretrain(other, resume=True, progress=False)
    with pytest.raises(ConfigError, match=r"--resume state .* not found: .*new/last\.pt"):
        pretrain(pretrain_config_from_dict(tiny(generated, tmp_path / "new"), "tiny"), resume=True)


def test_keep_trunks_keeps_every_evaluations_trunk_with_its_step(generated, tmp_path):
    out = tmp_path / "out"
    cfg = pretrain_config_from_dict(tiny(generated, out, keep_trunks=True), "tiny")  # evaluates at 3, 6
    pretrain(cfg, progress=False)
    kept = sorted(p.name for p in out.glob("trunk_step*"))
    assert kept == ["trunk_step3.json", "trunk_step3.pt", "trunk_step3_dense_head.pt",
                    "trunk_step6.json", "trunk_step6.pt", "trunk_step6_dense_head.pt"]
    evals = {r["step"]: r for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
             if r["type"] == "eval"}
    for step in (3, 6):
        info = json.loads((out / f"trunk_step{step}.json").read_text())
        assert info["step"] == step
        assert info["use"].startswith(f"model.pretrained: {out / f'trunk_step{step}.pt'} ")
        assert info["diagnostics"] == {k: v for k, v in evals[step].items() if k not in ("type", "step")}
    final, last_kept, early = (torch.load(out / name, weights_only=True)
                               for name in ("trunk.pt", "trunk_step6.pt", "trunk_step3.pt"))
    assert all(torch.equal(final[k], last_kept[k]) for k in final)
    assert not all(torch.equal(final[k], early[k]) for k in final)  # three more steps changed it
    pretrain(pretrain_config_from_dict(tiny(generated, tmp_path / "plain"), "tiny"), progress=False)
    assert not list((tmp_path / "plain").glob("trunk_step*"))  # off by default


def test_init_trunk_starts_from_a_trunk_and_a_frozen_one_stays_as_loaded(generated, tmp_path):
    first = pretrain(pretrain_config_from_dict(tiny(generated, tmp_path / "first"), "tiny"), progress=False)
    trunk = torch.load(first.trunk, weights_only=True)
    warm = pretrain_config_from_dict(tiny(generated, tmp_path / "warm", model__init_trunk=str(first.trunk)),
                                     "tiny")
    start = pretrain_module._model(warm, CATALOG)
    assert all(torch.equal(start.body.state_dict()[k], v) for k, v in trunk.items())
    assert all(p.requires_grad for p in start.parameters())

    frozen = pretrain_config_from_dict(tiny(generated, tmp_path / "frozen", optim__train_trunk=False,
                                            model__init_trunk=str(first.trunk)), "tiny")
    result = pretrain(frozen, progress=False)
    after = torch.load(result.trunk, weights_only=True)
    assert all(torch.equal(after[k], v) for k, v in trunk.items())  # the trunk never moved
    info = json.loads((tmp_path / "frozen" / "trunk.json").read_text())
    assert info["init_trunk"] == str(first.trunk) and info["train_trunk"] is False
    head_path = tmp_path / "frozen" / f"trunk{pretrain_module.DENSE_HEAD_SUFFIX}"
    assert info["dense_head"] == str(head_path)
    pretrain_module.seed_everything(frozen.seed)  # the head as the run started it
    fresh = pretrain_module._model(frozen, CATALOG).fpn.state_dict()
    fitted = torch.load(head_path, weights_only=True)
    assert fitted.keys() == fresh.keys()
    assert not all(torch.equal(fitted[k], v) for k, v in fresh.items())  # the head learned

    missing = pretrain_config_from_dict(tiny(generated, tmp_path / "x", model__init_trunk="nowhere.pt"),
                                        "t.yaml")
    with pytest.raises(ConfigError, match=r"t\.yaml: model\.init_trunk: .*not found: nowhere\.pt"):
        pretrain(missing, progress=False)


def test_time_budget_stops_early_with_the_files_written(generated, tmp_path, monkeypatch):
    clock = itertools.count(0.0, 25.0)  # every reading 25 s later: the 1-minute budget ends
    monkeypatch.setattr(pretrain_module.time, "monotonic", lambda: float(next(clock)))
    cfg = pretrain_config_from_dict(tiny(generated, tmp_path / "out", optim__steps=50), "tiny")
    result = pretrain(cfg, minutes=1.0, progress=False)
    assert 0 < result.step < 50
    for name in ("trunk.pt", "trunk.json", "last.pt"):
        assert (tmp_path / "out" / name).is_file()
    assert json.loads((tmp_path / "out" / "trunk.json").read_text())["step"] == result.step


def test_command_line_reports_bad_input_without_a_traceback(generated, tmp_path, capsys):
    config = tmp_path / "pre.yaml"
    config.write_text(json.dumps(tiny(generated, tmp_path / "out", optim__batch_size=9)))
    assert cli_main(["pretrain", "--config", str(config), "--no-progress"]) == 2
    assert "optim.batch_size: 9 is more than the 2 training images" in capsys.readouterr().err
    config.write_text(json.dumps(tiny(tmp_path / "nowhere", tmp_path / "out")))
    assert cli_main(["pretrain", "--config", str(config)]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert cli_main(["pretrain", "--config", str(config), "--minutes", "0"]) == 2
    assert "--minutes must be positive" in capsys.readouterr().err
    config.write_text(json.dumps(tiny(generated, tmp_path / "out", optim__lr=1e30)))
    assert cli_main(["pretrain", "--config", str(config), "--no-progress"]) == 2
    assert "pretraining loss is not finite at step" in capsys.readouterr().err


def test_shipped_trunk_fits_the_lite_detector_and_says_how_it_was_made(repo_root):
    from motpose_core.train.config import load_train_config
    from motpose_core.train.pretrain_config import load_pretrain_config

    info = json.loads((repo_root / "models" / "trunk_lite.json").read_text())
    lite = load_train_config(repo_root / "config" / "synpick_lite.yaml").model
    made = load_pretrain_config(repo_root / "config" / "pretrain_lite.yaml").model
    assert (info["backbone"], info["backbone_norm"], info["backbone_stages"]) == \
        (lite.backbone, lite.backbone_norm, lite.backbone_stages)
    assert tuple(info["image_size"]) == tuple(made.image_size) == tuple(lite.image_size)
    assert 0 < info["step"] <= info["steps"] and "command" in info and "diagnostics" in info
    path = repo_root / info["file"]
    trunk = torch.load(path, weights_only=True)
    backbone = Backbone(lite.backbone, 8, pretrained=path, norm=lite.backbone_norm,
                        stages=lite.backbone_stages)
    assert trunk.keys() == backbone.body.state_dict().keys()
    assert all(torch.equal(backbone.body.state_dict()[k], v) for k, v in trunk.items())
