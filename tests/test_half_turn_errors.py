"""tools/research/half_turn_errors.py: a wrong half turn told as in-plane or a face flip."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

RESEARCH = Path(__file__).resolve().parents[1] / "tools" / "research"
SPEC = importlib.util.spec_from_file_location("half_turn_errors", RESEARCH / "half_turn_errors.py")
half_turn_errors = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(half_turn_errors)


def test_a_wrong_half_turn_about_the_line_of_sight_is_in_plane_and_others_are_flips():
    along_z = torch.tensor([0.1, -0.2, 0.97])  # the camera looks along the object's z axis
    kind = half_turn_errors.error_kind
    assert kind(2, 2, along_z) == "right"
    assert kind(0, 3, along_z) == kind(3, 0, along_z) == "in_plane"  # the half turn about z itself
    assert kind(1, 2, along_z) == "in_plane"  # about x, then y: about z
    assert kind(0, 1, along_z) == kind(2, 3, along_z) == "flip"  # about x: the back face turns to the camera
    assert kind(0, 1, torch.tensor([-0.9, 0.1, 0.2])) == "in_plane"  # seen along x, about x is in-plane
