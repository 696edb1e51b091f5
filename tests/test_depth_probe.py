"""tools/research/depth_probe.py: a reader of each object's depth from the RoI patch, on frozen maps."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from test_model import tiny_cfg

from motpose_core.model.motpose import MOTPose
from motpose_core.model.roi_head import DEPTH, PatchReader, read_depth
from motpose_core.train.roi_stage import FrameMaps

RESEARCH = Path(__file__).resolve().parents[1] / "tools" / "research"
SPEC = importlib.util.spec_from_file_location("depth_probe", RESEARCH / "depth_probe.py")
depth_probe = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(depth_probe)


def test_the_probe_starts_at_the_prior_and_fits_depths_that_the_box_size_tells():
    torch.manual_seed(0)
    model = MOTPose(tiny_cfg(roi_head=True)).eval().requires_grad_(False)
    K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
    prior = read_depth(torch.tensor(0.0), K, model.cfg.depth_prior, model.cfg.f_train)
    assert prior.item() == pytest.approx(model.cfg.depth_prior * 61.0 / model.cfg.f_train)
    # four frames of one object each: the nearer the object, the larger its box (z = 0.05 / width)
    widths = [0.1, 0.15, 0.2, 0.3]
    channels = model.roi_head.box_reader.reduce.in_channels
    maps = torch.randn(1, channels, 6, 8).expand(4, -1, -1, -1).half()  # the same map: only the box tells
    targets = [{"labels": torch.tensor([0]), "boxes": torch.tensor([[0.5, 0.5, w, w]]),
                "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 0.05 / w]]), "K": K} for w in widths]
    frames = FrameMaps(maps, targets)
    reader = PatchReader(channels, DEPTH, box_size=True)
    start = depth_probe.score(model, reader, frames, 0.0, 0.3)
    z, _ = depth_probe.frame_read(model, reader, frames, 0, 0.0, None)
    assert z.item() == pytest.approx(prior.item())  # zero last layer: the pose head's prior
    losses = depth_probe.fit(model, reader, frames, 200, 4, 0.0, 3e-3, 0)
    assert len(losses) == 2 and losses[-1] < losses[0]
    end = depth_probe.score(model, reader, frames, 0.0, 0.3)
    assert end["depth_cm"] < 0.5 * start["depth_cm"] and end["objects"] == 4
