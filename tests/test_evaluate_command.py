"""`motpose evaluate` and `motpose ablation` end to end on a tiny BOP-format sequence on disk."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from motpose_core.catalog import load_catalog
from motpose_core.eval import command as eval_command
from motpose_core.eval.inference import run_model
from motpose_core.eval.prediction import Prediction
from motpose_core.eval.results_csv import read_results_csv, write_results_csv
from motpose_core.geometry import project_model
from motpose_ros.cli import main

CATALOG = load_catalog()
W, H = 128, 96
K = np.array([[120.0, 0.0, 63.5], [0.0, 120.0, 47.5], [0.0, 0.0, 1.0]])
# (obj_id, t metres, visib_fract); the gripper (22) comes last as in SynPick
OBJECTS = [(2, [-0.12, 0.0, 1.0], 0.9), (13, [0.12, 0.03, 1.0], 0.8), (5, [0.0, -0.12, 1.1], 0.1)]
FRAMES = 4


def _box(obj_id: int, t: np.ndarray) -> list[float]:
    uv = project_model(CATALOG.model_points(obj_id, 1000), np.eye(3), t, K)
    x0, y0 = uv.min(axis=0)
    x1, y1 = uv.max(axis=0)
    return [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]


def _write_sequence(seq_dir: Path) -> None:
    (seq_dir / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(0)
    scene_gt, scene_camera, scene_info = {}, {}, {}
    for i in range(FRAMES):
        cv2.imwrite(str(seq_dir / "rgb" / f"{i:06d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        gts, infos = [], []
        for obj_id, t, visib in [*OBJECTS, (22, [0.0, 0.0, 0.5], 1.0)]:
            t = np.asarray(t) + np.array([0.002 * i, 0.0, 0.0])
            gts.append({"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": (t * 1000).tolist(),
                        "obj_id": obj_id})
            box = _box(obj_id if obj_id != 22 else 1, t)
            infos.append({"bbox_obj": box, "bbox_visib": box, "px_count_all": 100, "px_count_valid": 100,
                          "px_count_visib": int(100 * visib), "visib_fract": visib})
        scene_gt[str(i)] = gts
        scene_info[str(i)] = infos
        scene_camera[str(i)] = {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}
    for name, data in (("scene_gt", scene_gt), ("scene_camera", scene_camera), ("scene_gt_info", scene_info)):
        (seq_dir / f"{name}.json").write_text(json.dumps(data))


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "test_pick3"
    _write_sequence(root / "000003")
    return root


def _perfect_csv(path: Path, drop_frame: int | None = None) -> None:
    preds = {}
    for i in range(FRAMES):
        if i == drop_frame:
            continue
        preds[(3, i)] = [Prediction(obj_id, 0.9, np.eye(3), np.asarray(t) + np.array([0.002 * i, 0.0, 0.0]),
                                    time=0.01) for obj_id, t, _ in OBJECTS]
    write_results_csv(path, preds)


def test_evaluate_results_csv(split_dir, tmp_path, capsys):
    csv_path = tmp_path / "results.csv"
    _perfect_csv(csv_path, drop_frame=3)
    out = tmp_path / "eval" / "result.json"
    rc = main(["evaluate", "--results", str(csv_path), "--data", str(split_dir), "--out", str(out),
               "--skip-first", "1", "--informed", "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    for text in ("Table I", "Table II", "Table III", "Table IV", "Mean", "13*", "Targeted pick"):
        assert text in printed
    result = json.loads(out.read_text())
    assert (out.parent / "result_curves.png").stat().st_size > 0
    assert result["frames"]["evaluated"] == 3
    rows = {r["obj_id"]: r for r in result["pose"]["per_object"]}
    assert set(rows) == {2, 13}  # object 5 is under 30 % visible
    assert rows[2]["instances"] == 3 and rows[2]["detected"] == 2
    assert rows[2]["adds"] == pytest.approx(200 / 3)
    assert result["cardinality"]["test_pick3"]["fn"] == pytest.approx(2 / 6)
    assert result["cardinality"]["all"]["ce"] == pytest.approx(1 / 3)
    assert set(result["coco"]) == {"AP", "AP50", "AP75", "AR"}
    assert result["informed"]["cardinality"]["all"]["fn"] == pytest.approx(2 / 6)
    assert result["source"] == {"results_csv": str(csv_path)}


def test_evaluate_errors_are_reported(split_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(eval_command, "SHIPPED_CHECKPOINT", tmp_path / "models" / "motpose_lite.pt")
    assert main(["evaluate", "--data", str(split_dir), "--out", str(tmp_path / "x.json")]) == 2
    assert "shipped checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n3,0,2,0.9,1 0 0,0 0 1,0\n")
    assert main(["evaluate", "--results", str(bad), "--data", str(split_dir)]) == 2
    assert f"{bad}:2:" in capsys.readouterr().err
    other = tmp_path / "other.csv"
    write_results_csv(other, {(77, 0): [Prediction(2, 0.9, np.eye(3), np.array([0, 0, 1.0]))]})
    assert main(["evaluate", "--results", str(other), "--data", str(split_dir)]) == 2
    assert "no scene id" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory) -> dict[str, Path]:
    import torch

    from motpose_core.checkpoint import save_checkpoint
    from motpose_core.model.config import ModelConfig
    from motpose_core.model.motpose import MOTPose

    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for name, fusion in (("fused", True), ("single", False)):
        torch.manual_seed(0)
        cfg = ModelConfig(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1,
                          dim_feedforward=32, num_queries=6, image_size=(64, 48), window=2,
                          temporal_fusion=fusion, f_train=60.0)
        out[name] = save_checkpoint(root / f"{name}.pt", MOTPose(cfg), cfg)
    return out


def test_evaluate_checkpoint_smoke(split_dir, tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "model.json"
    csv_path = tmp_path / "written.csv"
    rc = main(["evaluate", "--checkpoint", str(tiny_checkpoints["fused"]), "--data", str(split_dir),
               "--out", str(out), "--write-csv", str(csv_path), "--informed", "--detect-threshold", "0.0",
               "--no-progress"])
    assert rc == 0
    assert "Table I" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["settings"]["skip_first"] == 1  # T - 1 of the checkpoint
    assert result["frames"]["evaluated"] == FRAMES - 1
    assert result["source"]["window"] == 2
    assert {"pose", "cardinality", "coco", "informed", "frames", "settings"} <= set(result)
    assert set(result["pose"]["mean"]) == {"adds", "add_or_adds", "adds_01d", "add_or_adds_01d"}
    assert set(result["cardinality"]) == {"test_pick3", "all"}
    rows = read_results_csv(csv_path)
    assert set(rows) <= {(3, i) for i in range(FRAMES)}
    assert all(p.time > 0 for plist in rows.values() for p in plist)
    assert result["informed"]["cardinality"]["all"]["gt_instances"] == 2 * (FRAMES - 1)


def test_evaluate_suppresses_duplicates_as_asked(split_dir, tiny_checkpoints, tmp_path, capsys):
    from motpose_core.model.postprocess import DUPLICATE_IOU

    counts = {}
    for name, extra in (("default", []), ("strict", ["--duplicate-iou", "0.05"]),
                        ("all", ["--duplicate-iou", "1"])):
        out, csv_path = tmp_path / f"{name}.json", tmp_path / f"{name}.csv"
        assert main(["evaluate", "--checkpoint", str(tiny_checkpoints["fused"]), "--data", str(split_dir),
                     "--out", str(out), "--write-csv", str(csv_path), "--detect-threshold", "0.0",
                     "--no-progress", *extra]) == 0
        counts[name] = sum(len(p) for p in read_results_csv(csv_path).values())
        source = json.loads(out.read_text())["source"]
        assert source["duplicate_iou"] == {"default": DUPLICATE_IOU, "strict": 0.05, "all": 1.0}[name]
    capsys.readouterr()
    # An untrained model's queries pile onto one box: suppressed down to one per class and frame, unless
    # 1 keeps every query.
    assert counts["strict"] <= counts["default"] < counts["all"] == 6 * FRAMES, counts
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoints["fused"]), "--data", str(split_dir),
                 "--duplicate-iou", "0"]) == 2
    assert "--duplicate-iou must be in (0, 1]" in capsys.readouterr().err


class _RecordingPredictor:
    """Stands in for StreamingPredictor: records resets and known-object lists, detects nothing."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, object]] = []

    def reset(self) -> None:
        self.calls.append(("reset", None))

    def set_known_objects(self, ids) -> None:
        self.calls.append(("known", ids))

    def step(self, image, K):
        assert image.shape == (H, W, 3)
        self.calls.append(("step", None))
        return []


def test_run_model_resets_per_sequence_and_passes_the_true_object_list(split_dir):
    sequences = eval_command.load_sequences([split_dir], CATALOG)
    predictor = _RecordingPredictor()
    preds = run_model(predictor, sequences, informed=True, progress=False)
    assert predictor.calls[:2] == [("reset", None), ("known", [2, 5, 13])]  # gripper excluded
    assert [c for c, _ in predictor.calls].count("step") == FRAMES
    assert len(preds) == FRAMES
    run_model(predictor, sequences, informed=False, progress=False)
    assert ("known", None) in predictor.calls


def test_ablation_table(split_dir, tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "ablation.json"
    rc = main(["ablation", "--checkpoint", f"MOTPose={tiny_checkpoints['fused']}",
               "--checkpoint", f"T=1 (no fusion)={tiny_checkpoints['single']}", "--data", str(split_dir),
               "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Table VI" in printed and "T=1 (no fusion)" in printed
    result = json.loads(out.read_text())
    assert list(result) == ["MOTPose", "T=1 (no fusion)"]
    assert result["T=1 (no fusion)"]["settings"]["skip_first"] == 1
    assert (tmp_path / "ablation_curves.png").is_file()
