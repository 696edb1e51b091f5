"""Training curves from metrics.jsonl logs."""

from __future__ import annotations

import json

import cv2

from motpose_core.train.curves import chain_metrics, read_metrics
from motpose_ros.cli import main as cli_main


def _log(path, val_metrics: bool) -> None:
    lines = [{"type": "step", "epoch": 0, "step": s, "loss": 30.0 - s} for s in (10, 20, 30)]
    val = {"loss": 12.0, **({"val_add_or_adds_auc": 40.0, "val_adds_auc": 50.0} if val_metrics else {})}
    lines.append({"type": "epoch", "epoch": 0, "step": 30, "train": {"loss": 5.0}, "val": val})
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")


def test_plot_two_runs(tmp_path, capsys):
    _log(tmp_path / "a.jsonl", True)
    _log(tmp_path / "b.jsonl", False)
    out = tmp_path / "curves.png"
    assert cli_main(["plot-training", f"fused={tmp_path / 'a.jsonl'}", f"single={tmp_path / 'b.jsonl'}",
                     "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 1.5 * image.shape[0]  # loss and AUC panels side by side
    assert len(read_metrics(tmp_path / "a.jsonl")) == 4


def test_bad_logs_name_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "step", "step": 1, "loss": 1}\nnot json\n')
    assert cli_main(["plot-training", f"x={bad}", "--out", str(tmp_path / "o.png")]) == 2
    assert f"{bad}:2: not a JSON record" in capsys.readouterr().out
    out = str(tmp_path / "o.png")
    assert cli_main(["plot-training", "no-equals-sign", "--out", out]) == 2
    assert cli_main(["plot-training", f"x={tmp_path / 'missing.jsonl'}", "--out", out]) == 2


def test_stages_chain_into_one_run(tmp_path):
    _log(tmp_path / "a.jsonl", True)
    _log(tmp_path / "b.jsonl", True)
    chained = chain_metrics([read_metrics(tmp_path / "a.jsonl"), read_metrics(tmp_path / "b.jsonl")])
    assert [r["step"] for r in chained] == [10, 20, 30, 30, 40, 50, 60, 60]
    assert [r["epoch"] for r in chained if r["type"] == "epoch"] == [0, 1]
    assert read_metrics(tmp_path / "b.jsonl")[0]["step"] == 10  # the records read are not changed
    out = tmp_path / "chained.png"
    assert cli_main(["plot-training", f"fused={tmp_path / 'a.jsonl'},{tmp_path / 'b.jsonl'}",
                     "--out", str(out)]) == 0
    assert cv2.imread(str(out)) is not None
