"""`motpose bench`: --quick --only streaming flops writes valid JSON with every expected key and
positive numbers (never timed assertions), and bad --only names fail with the list of valid ones."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch

from motpose_core import checkpoint as checkpoint_module
from motpose_core.checkpoint import save_checkpoint
from motpose_core.model.config import ModelConfig
from motpose_core.model.motpose import MOTPose
from motpose_ros.cli import main as cli_main
from motpose_ros.offline import bench


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny randomly initialised model (speed entries only need its shape)."""
    cfg = ModelConfig(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1,
                      dim_feedforward=64, num_queries=5, image_size=(64, 48), window=3, f_train=100.0)
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", MOTPose(cfg), cfg)


def _positive(value) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def test_quick_streaming_and_flops(tmp_path, checkpoint, capsys):
    out = tmp_path / "sub" / "bench.json"
    code = cli_main(["bench", "--quick", "--only", "streaming", "precision", "flops", "--checkpoint",
                     str(checkpoint), "--out", str(out), "--no-progress", "--precision", "fp32"])
    assert code == 0
    text = capsys.readouterr().out
    assert "streaming:" in text and "flops:" in text and "precision:" in text and str(out) in text
    data = json.loads(out.read_text())
    assert {"machine", "model", "streaming", "precision", "flops", "ratios", "command"} <= set(data)
    assert "--precision fp32" in data["command"]
    assert not {"node", "replay", "generation", "training"} & set(data)
    assert [p.name for p in out.parent.iterdir()] == ["bench.json"]  # no temporary file left

    machine = data["machine"]
    assert machine["cpu"] and machine["cores"] >= 1 and machine["torch"] == torch.__version__
    assert machine["torch_threads"] >= 1 and machine["device"] == "cpu"
    assert data["model"]["source"] == str(checkpoint) and data["model"]["random_weights"] is False
    assert data["model"]["config"]["image_size"] == [64, 48]

    streaming = data["streaming"]
    assert streaming["settings"] == bench.SETTINGS["streaming"]["quick"]
    for key in ("single_frame_ms_median", "fused_streaming_ms_median", "fused_over_single"):
        assert _positive(streaming[key]), key
    assert streaming["precision"] == "fp32" and streaming["precision_used"] == "fp32"

    prec = data["precision"]
    assert prec["auto_is"] in ("fp32", "bf16") and isinstance(prec["cpu_bf16_units"], bool)
    assert prec["auto_is"] == ("bf16" if prec["cpu_bf16_units"] else "fp32")
    for part in ("inference", "training"):
        runs = prec[part]["runs"]
        assert [runs[p]["precision_used"] for p in ("fp32", "bf16")] == ["fp32", "bf16"]
        assert runs["auto"]["precision_used"] == prec["auto_is"]
        assert _positive(prec[part]["auto_over_fp32"]) and _positive(prec[part]["bf16_over_fp32"])

    flops = data["flops"]
    assert flops["settings"] == bench.SETTINGS["flops"]["quick"]
    for key in ("gflop_per_frame", "forward_ms_median", "model_gflops_per_s", "model_over_matmul"):
        assert _positive(flops[key]), key
    assert _positive(flops["matmul"]["gflops_per_s"]) and flops["matmul"]["size"] == 512
    assert flops["matmul"]["dtype"] == "float32" and flops["matmul_bf16"]["dtype"] == "bfloat16"
    peak = max(flops["matmul"]["gflops_per_s"], flops["matmul_bf16"]["gflops_per_s"])
    assert flops["peak_gflops_per_s"] == peak and flops["model_over_peak"] <= flops["model_over_matmul"]
    assert flops["image_size"] == [64, 48] and flops["precision_used"] == "fp32"

    ratios = data["ratios"]
    assert ratios["fused_over_single"] == streaming["fused_over_single"]
    assert ratios["model_gflops_over_matmul_gflops"] == flops["model_over_matmul"]
    assert ratios["model_gflops_over_peak"] == flops["model_over_peak"]
    assert ratios["inference_auto_over_fp32"] == prec["inference"]["auto_over_fp32"]
    assert ratios["training_auto_over_fp32"] == prec["training"]["auto_over_fp32"]
    assert ratios["node_overhead_fraction_p50"] is None and ratios["replay_over_model"] is None


def test_flop_count_grows_with_the_image(checkpoint, tmp_path):
    """The counted FLOPs are the model's: a 4x larger input costs more than 3x the FLOPs."""
    small = bench.model_source(checkpoint, tmp_path)
    cfg = ModelConfig.from_dict({**small.cfg.to_dict(), "image_size": [128, 96]})
    big_ckpt = save_checkpoint(tmp_path / "big.pt", MOTPose(cfg), cfg)
    settings = bench.SETTINGS["flops"]["quick"]
    a = bench.bench_flops(small, "cpu", settings)["gflop_per_frame"]
    b = bench.bench_flops(bench.model_source(big_ckpt, tmp_path), "cpu", settings)["gflop_per_frame"]
    assert b > 3 * a > 0


def test_random_lite_model_without_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint_module, "SHIPPED_CHECKPOINT", tmp_path / "models" / "motpose_lite.pt")
    src = bench.model_source(None, tmp_path)
    assert src.random and src.checkpoint.is_file()
    assert "randomly initialised" in src.description and "synpick_lite.yaml" in src.description
    assert src.cfg.image_size == (320, 240) and src.cfg.pretrained is None


def test_unknown_only_name_is_rejected(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "--only", "streaming", "warp", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown benchmark 'warp'" in err
    assert "streaming, node, replay, generation, training, precision, flops" in err
    assert not out.exists()


@pytest.mark.slow
def test_node_entry_runs_the_profile_and_the_compared_transports(checkpoint, monkeypatch):
    """The node entry over real DDS with a tiny model: the large-images profile (live + overload),
    then the compared transports (live only), with the caller's Fast DDS variables restored."""
    from motpose_ros.offline.bench_node import BUILTIN_ENV, PROFILE_ENV

    monkeypatch.setenv(BUILTIN_ENV, "UDPv4")
    monkeypatch.delenv(PROFILE_ENV, raising=False)
    settings = bench.SETTINGS["node"]["quick"]
    src = bench.model_source(checkpoint, checkpoint.parent)
    result = bench.bench_node(src, "cpu", settings)
    assert result["transport"] == "large_images"
    assert list(result["other_transports"]) == settings["compare_transports"] == ["default"]
    for live in (result["live"], result["other_transports"]["default"]["live"]):
        assert live["frames_received"] == live["frames_sent"] == settings["frames"]
        assert _positive(live["latency_ms"]["p50"]) and _positive(live["node_model_ms_p50"])
        assert live["latency_ms"]["p50"] > live["node_model_ms_p50"]
        assert live["latency_ms_p50_python_message"] >= live["latency_ms"]["p50"]
    assert result["overload"]["frames_received"] > 0
    assert bench.ratios({"node": result})["node_overhead_fraction_p50_default_transport"] is not None
    assert "with the default transport" in bench.summary_line("node", result)
    assert os.environ[BUILTIN_ENV] == "UDPv4"
    assert PROFILE_ENV not in os.environ


_SEGMENT_PROBE = """
import pathlib, sys, time
import rclpy
from sensor_msgs.msg import Image
before = {p.name for p in pathlib.Path("/dev/shm").iterdir()}
rclpy.init()
node = rclpy.create_node("segment_probe")
node.create_publisher(Image, "image", 1)
time.sleep(0.3)
sizes = [p.stat().st_size for p in pathlib.Path("/dev/shm").iterdir() if p.name not in before
         and p.name.startswith("fastrtps_") and not p.name.startswith("fastrtps_port")
         and not p.name.endswith("_el")]
print(max(sizes))
"""


@pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="no /dev/shm: Fast DDS has no shared memory here")
@pytest.mark.parametrize(("transport", "low", "high"), [("large_images", 16 << 20, 32 << 20),
                                                         ("default", 1, 1 << 20)])
def test_large_images_profile_gives_each_participant_a_16mb_segment(transport, low, high):
    """config/fastdds_large_images.xml loads and takes effect: the shared-memory segment a participant
    creates (a file in /dev/shm) holds 16 MB, against Fast DDS's 512 KB default."""
    import subprocess
    import sys

    pytest.importorskip("rclpy")
    from motpose_ros.offline.bench_node import TRANSPORTS
    from motpose_ros.offline.environment import LOCAL_DISCOVERY, scoped_environ

    with scoped_environ({**TRANSPORTS[transport], **LOCAL_DISCOVERY,
                         "ROS_DOMAIN_ID": str(150 + os.getpid() % 50)}):
        out = subprocess.run([sys.executable, "-c", _SEGMENT_PROBE], capture_output=True, text=True,
                             timeout=60)
    assert out.returncode == 0, out.stderr
    assert low <= int(out.stdout.split()[-1]) < high
    assert "Error" not in out.stderr, out.stderr
