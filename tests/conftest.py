"""Shared pytest setup: a deterministic, single-threaded torch and the repository paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Forced, not defaulted: node subprocesses inherit it and must compute with the same single thread
# as the test process, so their outputs compare to the last bit (a shell's OMP_NUM_THREADS=2 broke that).
os.environ["OMP_NUM_THREADS"] = "1"

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(autouse=True)
def _torch_threads():
    try:
        import torch
    except ImportError:
        yield
        return
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def fitted_toy(tmp_path_factory):
    """A tiny MOTPose overfitted to a few toy frames (tests/fitting.py), fitted once per session."""
    pytest.importorskip("torch")
    from fitting import fit_tiny_model

    return fit_tiny_model(tmp_path_factory.mktemp("fitted_toy"))


@pytest.fixture(scope="session")
def random_tiny_checkpoint(tmp_path_factory) -> Path:
    """A tiny randomly initialised model (ResNet-18, 64x48 input, window 3) saved as a checkpoint."""
    import torch

    from motpose_core.checkpoint import save_checkpoint
    from motpose_core.model.config import ModelConfig
    from motpose_core.model.motpose import MOTPose

    cfg = ModelConfig(backbone="resnet18", d_model=32, nheads=2, enc_layers=1, dec_layers=1,
                      dim_feedforward=64, num_queries=5, image_size=(64, 48), window=3, f_train=100.0)
    torch.manual_seed(0)
    model = MOTPose(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", model, cfg)
