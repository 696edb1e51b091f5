"""The dense head (model.dense_stride) and its losses: absent when off, inference unchanged when on,
loss values, symmetric objects, a tiny overfit, checkpoints, init-from and config validation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from fitting import tiny_config
from test_model import camera, tiny_cfg

from motpose_core.catalog import load_catalog
from motpose_core.checkpoint import load_checkpoint, save_checkpoint
from motpose_core.data.dataset import WindowDataset, collate_windows
from motpose_core.data.dense_targets import dense_grid_size
from motpose_core.model.config import ModelConfig
from motpose_core.model.criterion import LossWeights, SetCriterion
from motpose_core.model.matcher import HungarianMatcher
from motpose_core.model.motpose import MOTPose
from motpose_core.synth import GeneratorConfig, generate_sequence
from motpose_core.train.config import ConfigError, load_train_config, train_config_from_dict
from motpose_core.train.engine import Trainer, compute_losses, prepare_batch, train

CATALOG = load_catalog()
DENSE_KEYS = ("dense_logits", "dense_coords")


def _pair(**overrides) -> tuple[MOTPose, MOTPose]:
    """The same tiny model without and with a dense head, built from the same seed."""
    torch.manual_seed(0)
    plain = MOTPose(tiny_cfg(**{k: v for k, v in overrides.items() if k != "dense_stride"}))
    torch.manual_seed(0)
    dense = MOTPose(tiny_cfg(**overrides))
    return plain, dense


@pytest.mark.parametrize("overrides", [{"dense_stride": 8}, {"dense_stride": 32},
                                       {"dense_stride": 16, "backbone_stages": 3}])
def test_head_only_in_training_and_the_rest_unchanged(overrides) -> None:
    plain, dense = _pair(**overrides)
    assert plain.dense_head is None and not any(k.startswith("dense_head.") for k in plain.state_dict())
    own = {k: v for k, v in dense.state_dict().items() if not k.startswith("dense_head.")}
    assert own.keys() == plain.state_dict().keys()
    assert all(torch.equal(v, plain.state_dict()[k]) for k, v in own.items())  # same init for the rest
    images, K = torch.rand(2, 3, 3, 48, 64), camera()
    for mode in (True, False):
        plain.train(mode)
        dense.train(mode)
        a, b = plain(images, K), dense(images, K)
        assert not any(k in a for k in DENSE_KEYS)
        assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("pred_"))
        assert all(k in b for k in DENSE_KEYS) == mode  # dense outputs in training only
    w, h = dense_grid_size((64, 48), overrides["dense_stride"])
    dense.train()
    out = dense(images, K)
    assert out["dense_logits"].shape == (2, 3, h, w, 22) and out["dense_coords"].shape == (2, 3, h, w, 3)
    objects = out["dense_logits"].softmax(-1)[..., :21].sum(-1).mean()  # 21 classes at the 1 % prior
    assert 0.1 < objects < 0.4
    dense.eval()
    with torch.no_grad():
        assert torch.equal(plain.encode_frames(images[0])[0], dense.encode_frames(images[0])[0])


def test_head_trains_in_fp32_outputs_under_bf16_autocast() -> None:
    _, model = _pair(dense_stride=8)
    model.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(1, 2, 3, 48, 64), camera(1, 2))
    assert out["dense_logits"].dtype == torch.float32 and out["dense_coords"].dtype == torch.float32
    assert model.dense_head.hidden.weight.is_contiguous(memory_format=torch.channels_last)
    (out["dense_logits"].square().mean() + out["dense_coords"].square().mean()).backward()
    for name, p in model.dense_head.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def _criterion(symmetric: list[bool], weights: LossWeights | None = None) -> SetCriterion:
    n = len(symmetric)
    return SetCriterion(n, HungarianMatcher(), torch.zeros(n, 10, 3), torch.tensor(symmetric), weights)


def _dense_target(labels: torch.Tensor, coords: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"dense_labels": labels.to(torch.uint8), "dense_coords": coords.half(), "dense_coord_mask": mask}


def test_dense_loss_values_background_and_symmetric_objects() -> None:
    criterion = _criterion([False, True])  # classes 0, 1 (symmetric), background 2
    labels = torch.tensor([[0, 0, 1], [2, 2, 1]])  # (h, w) = (2, 3)
    goal = torch.rand(2, 3, 3) * 2 - 1
    mask = torch.tensor([[True, False, True], [False, False, True]])  # (0, 1): no depth
    target = _dense_target(labels, goal, mask)
    logits = torch.nn.functional.one_hot(labels, 3).float()[None, None] * 30.0  # (1, 1, 2, 3, 3)
    coords = goal.half().float()[None, None].clone()
    perfect = criterion.dense_loss(logits, coords, [[target]])
    assert perfect["loss_dense_cls"] < 1e-6 and perfect["loss_dense_coords"] == 0.0
    coords[0, 0, 0, 0] += 0.6  # the one valid cell of a non-symmetric object, off by 0.6 on every axis
    coords[0, 0, 0, 1] += 5.0  # no depth there
    coords[0, 0, :, 2] += 5.0  # a symmetric object: no coordinate loss
    coords[0, 0, 1, :2] += 5.0  # background
    assert criterion.dense_loss(logits, coords, [[target]])["loss_dense_coords"].item() == pytest.approx(0.6)
    flat = criterion.dense_loss(torch.zeros(1, 1, 2, 3, 3), coords, [[target]])["loss_dense_cls"]
    assert flat.item() == pytest.approx(torch.log(torch.tensor(3.0)).item())  # uniform over 3 classes
    # two frames of outputs: one target list supervises the last frame, two supervise both
    two = torch.cat([torch.zeros_like(logits), logits], dim=1)
    both = coords.expand(1, 2, 2, 3, 3)
    assert criterion.dense_loss(two, both, [[target]])["loss_dense_cls"] < 1e-6
    assert criterion.dense_loss(two, both, [[target], [target]])["loss_dense_cls"] > 0.5
    with pytest.raises(ValueError, match="dense_target_stride"):
        criterion.dense_loss(torch.zeros(1, 1, 4, 6, 3), torch.zeros(1, 1, 4, 6, 3), [[target]])
    with pytest.raises(ValueError, match="dense_target_stride"):
        criterion.dense_loss(logits, coords, [[{"labels": torch.zeros(0)}]])


def test_dense_terms_are_weighted_into_the_total() -> None:
    criterion = _criterion([False], LossWeights(dense_cls=0.5, dense_coords=2.0))
    terms = {"loss_dense_cls": torch.tensor(2.0), "loss_dense_coords": torch.tensor(3.0)}
    assert criterion.weighted_total(terms).item() == pytest.approx(7.0)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """A dataset folder with one generated 128x96 train_pick3 sequence of 2 frames, 4 objects."""
    root = tmp_path_factory.mktemp("dense")
    cfg = GeneratorConfig(resolution=(128, 96), frames=2, objects=4, seed=5)
    generate_sequence(cfg, "train_pick3", 0, root)
    return root


def test_dense_losses_fall_on_a_tiny_overfit(generated: Path) -> None:
    cfg = tiny_cfg(window=1, temporal_fusion=False, dense_stride=8, backbone_norm="group")
    torch.manual_seed(0)
    model = MOTPose(cfg).train()
    data = WindowDataset([generated / "train_pick3" / "000000"], window=1, image_size=(64, 48),
                         catalog=CATALOG, dense_stride=8)
    images, K, targets = prepare_batch(collate_windows([data[0]]), torch.device("cpu"))
    weights = LossWeights(dense_cls=1.0, dense_coords=1.0)
    criterion = SetCriterion.from_catalog(CATALOG, HungarianMatcher(), weights, num_points=50)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    history = []
    for _ in range(20):
        losses = compute_losses(model, criterion, images, K, targets, all_frames=False, dtype=None)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        history.append((losses["loss_dense_cls"].item(), losses["loss_dense_coords"].item()))
    (cls0, coords0), (cls1, coords1) = history[0], history[-1]
    assert cls1 < 0.3 * cls0 and coords1 < 0.5 * coords0, history[::10]


def test_training_logs_dense_terms_and_init_from_adds_the_head(tmp_path: Path, generated: Path) -> None:
    def config(out: str, **model) -> dict:
        weights = {"dense_cls": 1.0, "dense_coords": 1.0} if model.get("dense_stride") else {}
        return tiny_config(tmp_path, model={"image_size": [128, 96], **model}, loss={"weights": weights},
                           data={"root": str(generated), "train_splits": ["train_pick3"], "val_holdout": 0.0,
                                 "val_pose_metrics": False, "random_window_length": True},
                           optim={"epochs": 1, "batch_size": 1}, out_dir=str(tmp_path / out))

    plain = train(train_config_from_dict(config("plain")), progress=False)
    assert "loss_dense_cls" not in plain.history[0]["train"]
    trainer = Trainer(train_config_from_dict(config("dense", dense_stride=8)), progress=False)
    trainer.init_weights(tmp_path / "plain" / "last.pt")
    start = trainer.model.state_dict()
    assert all(torch.equal(start[k], v) for k, v in plain.model.state_dict().items())
    result = trainer.fit()
    terms = result.history[0]["train"]
    assert terms["loss_dense_cls"] > 0 and terms["loss_dense_coords"] > 0
    log = [json.loads(line) for line in (tmp_path / "dense" / "metrics.jsonl").read_text().splitlines()]
    assert "loss_dense_coords" in log[-1]["train"]
    back = Trainer(train_config_from_dict(config("back")), progress=False)
    back.init_weights(tmp_path / "dense" / "last.pt")  # the dense head is left out
    assert back.model.dense_head is None


def test_checkpoints_without_the_head_load_and_with_it_infer_the_same(tmp_path: Path) -> None:
    plain, dense = _pair(dense_stride=8)
    path = save_checkpoint(tmp_path / "old.pt", plain, plain.cfg)
    payload = torch.load(path, weights_only=True)
    config = json.loads(payload["config"])
    del config["dense_stride"]  # a checkpoint written before the field existed
    payload["config"] = json.dumps(config)
    torch.save(payload, path)
    loaded, cfg, _ = load_checkpoint(path)
    assert cfg.dense_stride == 0 and loaded.dense_head is None
    with_head, cfg, _ = load_checkpoint(save_checkpoint(tmp_path / "dense.pt", dense, dense.cfg))
    assert cfg.dense_stride == 8 and with_head.dense_head is not None
    images = torch.rand(1, 3, 3, 48, 64)
    with torch.no_grad():
        a, b = loaded(images, camera(1)), with_head(images, camera(1))
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a if k.startswith("pred_"))


@pytest.mark.parametrize(("model", "weights", "field"), [
    ({}, {"dense_cls": 1.0}, "loss.weights.dense_cls"),  # needs model.dense_stride
    ({"dense_stride": 8}, {}, "model.dense_stride"),  # needs a dense loss weight
    ({"dense_stride": 16}, {"dense_coords": 1.0}, "dense_stride"),  # 16 needs backbone_stages 3
    ({"dense_stride": 4}, {"dense_coords": 1.0}, "dense_stride"),
    ({"roi_features": True, "roi_map": "dense"}, {}, "model.roi_map"),  # its head needs a dense loss weight
    ({"roi_features": True}, {"dense_cls": 1.0}, "loss.weights.dense_cls"),  # layer2: no dense head
])
def test_config_errors_name_the_field(tmp_path: Path, model, weights, field) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path, model=model, loss={"weights": weights})))
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert str(path) in str(err.value) and field in str(err.value)
    with pytest.raises(ValueError, match="dense_stride"):
        ModelConfig(dense_stride=True)


def test_shipped_configs_leave_it_off(repo_root: Path) -> None:
    for name in ("synpick_paper.yaml", "synpick_lite.yaml"):
        cfg = load_train_config(repo_root / "config" / name)
        weights = cfg.loss.weights
        assert cfg.model.dense_stride == 0 and weights.dense_cls == weights.dense_coords == 0
    lite = (repo_root / "config" / "synpick_lite.yaml").read_text()
    assert "dense_stride" in lite and "dense_cls" in lite  # named there as an option
