"""tools/research/grad_scales.py: the per-term gradient norms (auxiliary layers included) name the term
that steers each head."""

import importlib.util
from pathlib import Path

import pytest
import torch

SPEC = importlib.util.spec_from_file_location(
    "grad_scales", Path(__file__).resolve().parents[1] / "tools" / "research" / "grad_scales.py")
grad_scales = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(grad_scales)


class Toy(torch.nn.Module):
    """Two of the detector's head names over a shared layer."""

    def __init__(self) -> None:
        super().__init__()
        self.trunk = torch.nn.Linear(3, 4)
        self.heads = torch.nn.Module()
        self.heads.keypoint_embed = torch.nn.Linear(4, 2)
        self.heads.class_embed = torch.nn.Linear(4, 2)


def test_term_gradients_match_autograd_per_head_and_skip_unweighted_terms():
    torch.manual_seed(0)
    model = Toy()
    feats = model.trunk(torch.randn(5, 3))
    losses = {"loss_kp": model.heads.keypoint_embed(feats).pow(2).sum(),
              "loss_ce": model.heads.class_embed(feats).abs().sum(),
              "loss_kp_0": model.heads.keypoint_embed(feats).sum(),
              "loss_rot": feats.sum(),
              "class_error": torch.tensor(50.0)}
    rows = grad_scales.term_gradients(model, losses, {"loss_kp": 10.0, "loss_ce": 1.0, "loss_rot": 0.0,
                                                      "loss_cr": 1.0})
    assert [r["term"] for r in rows] == ["loss_kp", "loss_ce"]
    kp = rows[0]
    kp_total = 10.0 * (losses["loss_kp"] + losses["loss_kp_0"])
    expected = torch.autograd.grad(kp_total, list(model.heads.keypoint_embed.parameters()), retain_graph=True)
    assert kp["heads"]["heads.keypoint_embed"] == pytest.approx(
        float(torch.sqrt(sum(g.pow(2).sum() for g in expected))), rel=1e-5)
    assert kp["heads"]["heads.class_embed"] == 0.0
    assert kp["model"] > kp["heads"]["heads.keypoint_embed"]  # the trunk's share is counted too
    assert rows[1]["heads"]["heads.keypoint_embed"] == 0.0 and rows[1]["heads"]["heads.class_embed"] > 0
