"""Pose metrics as training validation: the hook runs the deployed streaming path and agrees with
`motpose evaluate` on the same sequences and weights."""

from __future__ import annotations

import json

import pytest
import torch

from motpose_core.catalog import load_catalog
from motpose_core.data.reader import find_sequences, read_sequence
from motpose_core.eval.evaluator import evaluate_predictions
from motpose_core.eval.inference import run_model
from motpose_core.model.streaming import StreamingPredictor
from motpose_core.synth import GeneratorConfig, generate
from motpose_core.train.config import train_config_from_dict
from motpose_core.train.engine import train
from motpose_core.train.validation import POSE_METRICS, pose_validator

W, H = 96, 72


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synpick")
    generate(GeneratorConfig(resolution=(W, H), frames=4, objects=3, seed=5), root, ["train_pick3"],
             sequences=2, progress=False)
    return root


def _config(root, out_dir, **optim):
    model = dict(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1, dim_feedforward=64,
                 num_queries=5, image_size=[W, H], window=2, dropout=0.0, f_train=float(W))
    optim = {"epochs": 1, "batch_size": 1, "steps_per_epoch": 2, "lr": 1e-4, **optim}
    return train_config_from_dict({
        "model": model, "optim": optim, "device": "cpu", "workers": 0, "out_dir": str(out_dir),
        "data": {"root": str(root), "train_splits": ["train_pick3"], "val_holdout": 0.5, "min_visib": 0.0},
    }, "test")


@pytest.mark.slow
def test_training_logs_pose_metrics_and_can_monitor_them(dataset, tmp_path):
    from motpose_core.train.engine import split_sequences

    cfg = _config(dataset, tmp_path / "run", monitor="val_add_or_adds_auc", monitor_mode="max")
    cfg.data.val_score_threshold = 0.0
    result = train(cfg, progress=False)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    epoch = next(r for r in records if r.get("type") == "epoch")
    for key in POSE_METRICS:
        assert key in epoch["val"], key
    assert 0.0 <= epoch["val"]["val_add_or_adds_auc"] <= 100.0
    assert epoch["val"]["val_ce"] >= 0.0
    assert result.best_metric == pytest.approx(epoch["val"]["val_add_or_adds_auc"])
    # the set metrics count the detections above the configured validation threshold
    catalog = load_catalog()
    val_seqs = split_sequences(cfg, catalog)[1]
    at_zero = pose_validator(val_seqs, catalog, 0.0)(result.model, cfg, 0)
    assert epoch["val"]["val_ce"] == pytest.approx(at_zero["val_ce"])
    # Every query detects class 1 or 2 at a score of about 0.35: all count at 0.0, none at 0.5.
    head = result.model.heads.class_embed
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(-20.0)
        head.bias[:2] = 1.0
        head.bias[-1] = 0.9
    forced = [pose_validator(val_seqs, catalog, t)(result.model, cfg, 0) for t in (0.0, 0.5)]
    assert forced[0]["val_ce"] != pytest.approx(forced[1]["val_ce"])


def test_validator_agrees_with_the_evaluation(dataset, tmp_path):
    import torch

    from motpose_core.model.motpose import MOTPose

    cfg = _config(dataset, tmp_path / "run")
    catalog = load_catalog()
    sequences = [read_sequence(p, split="train_pick3", catalog=catalog) for p in find_sequences(dataset)]
    torch.manual_seed(0)
    model = MOTPose(cfg.model)
    metrics = pose_validator(sequences, catalog, score_threshold=0.0)(model, cfg, 0)
    assert model.training  # handed back ready for the next training step
    predictor = StreamingPredictor(model, catalog, score_threshold=0.05)
    expected = evaluate_predictions(sequences, run_model(predictor, sequences, False, False), catalog,
                                    skip_first=1, score_threshold=0.0)
    assert metrics["val_add_or_adds_auc"] == pytest.approx(expected["pose"]["mean"]["add_or_adds"])
    assert metrics["val_ce"] == pytest.approx(expected["cardinality"]["all"]["ce"])
    with pytest.raises(ValueError, match="at least one validation sequence"):
        pose_validator([], catalog, 0.5)


def test_holdout_takes_the_last_sequences_of_every_split(tmp_path):
    from motpose_core.train.engine import split_sequences

    generate(GeneratorConfig(resolution=(W, H), frames=2, objects=2, seed=7), tmp_path,
             ["train_pick3", "train_move3"], sequences=2, progress=False)
    cfg = _config(tmp_path, tmp_path / "run")
    cfg.data.train_splits = ["train_pick3", "train_move3"]
    train_seqs, val_seqs = split_sequences(cfg, load_catalog())
    names = [[(s.split, s.path.name) for s in seqs] for seqs in (train_seqs, val_seqs)]
    assert names[0] == [("train_pick3", "000000"), ("train_move3", "000000")]
    assert names[1] == [("train_pick3", "000001"), ("train_move3", "000001")]
