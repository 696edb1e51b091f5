"""Shared pytest setup: a deterministic, single-threaded torch and the repository paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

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
