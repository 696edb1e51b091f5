"""tools/research/trunk_probe.py: a frozen trunk's map sampled inside the true boxes, and a fresh
RoI probe fitted to the keypoints those samples hold."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from motpose_core.catalog import load_catalog
from motpose_core.model.dense_trunk import DenseTrunk
from motpose_core.model.heads import NUM_KEYPOINTS
from motpose_core.model.matcher import paired_box_iou
from motpose_core.model.roi import CONTEXT, GRID, displaced_boxes

RESEARCH = Path(__file__).resolve().parents[1] / "tools" / "research"
sys.path.insert(0, str(RESEARCH))  # trunk_probe imports keypoint_probe from its own folder
SPEC = importlib.util.spec_from_file_location("trunk_probe", RESEARCH / "trunk_probe.py")
trunk_probe = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(trunk_probe)


def test_the_boxes_are_sampled_on_the_roi_grid():
    h, w = 9, 12
    xs = ((torch.arange(w) + 0.5) / w).expand(h, w)  # each cell's normalised centre
    ys = ((torch.arange(h) + 0.5) / h)[:, None].expand(h, w)
    ramp = torch.stack([xs, ys])[None]  # (1, 2, h, w)
    boxes = torch.tensor([[0.5, 0.5, 0.4, 0.3], [0.4, 0.6, 0.2, 0.4]])
    patches = trunk_probe.sample_boxes(ramp, boxes)
    assert patches.shape == (2, 2, GRID, GRID)
    middle = GRID // 2
    assert torch.allclose(patches[:, :, middle, middle], boxes[:, :2], atol=1e-5)
    first = 0.5 / GRID - 0.5  # the first sample's offset from the centre, in enlarged-box units
    corner = boxes[:, :2] + first * CONTEXT * boxes[:, 2:]
    assert torch.allclose(patches[:, :, 0, 0], corner, atol=1e-5)


def test_collect_gives_every_visible_object_its_patches_and_truth():
    from fitting import ToyWindows

    frames = ToyWindows(3, window=1, seed=4)
    body = trunk_probe.load_trunk("random", "resnet18", 3)
    objects = trunk_probe.collect(body, frames, load_catalog())
    truth = [targets[-1] for _, targets in frames.items]
    count = sum(len(t["labels"]) for t in truth)
    assert objects["fine"].shape == (count, body.stride8_channels, GRID, GRID)
    assert objects["last"].shape == (count, body.num_channels, GRID, GRID)
    assert torch.equal(objects["keypoints_gt"], torch.cat([t["keypoints"] for t in truth]))
    assert torch.equal(objects["boxes"], torch.cat([t["boxes"] for t in truth]))
    assert objects["size"].shape == (count, 3) and objects["R_gt"].shape == (count, 3, 3)


def test_a_pretrained_trunk_file_loads_as_written(tmp_path):
    torch.manual_seed(3)
    trunk = DenseTrunk("resnet18", "group", 3, num_classes=21)
    path = tmp_path / "trunk.pt"
    torch.save(trunk.body.state_dict(), path)
    body = trunk_probe.load_trunk(str(path), "resnet18", 3)
    assert all(torch.equal(v, trunk.body.state_dict()[k]) for k, v in body.state_dict().items())
    assert not any(p.requires_grad for p in body.parameters())


def test_the_dense_heads_map_is_read_from_a_pretraining_state(tmp_path):
    from fitting import ToyWindows

    torch.manual_seed(5)
    trained = DenseTrunk("resnet18", "group", 3, num_classes=21)
    path = tmp_path / "last.pt"
    model = {"backbone": "resnet18", "backbone_norm": "group", "backbone_stages": 3, "image_size": [64, 48]}
    torch.save({"model": trained.state_dict(), "config": json.dumps({"model": model}), "step": 1}, path)
    dense = trunk_probe.load_dense_trunk(str(path), 21)
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in dense.state_dict().items())
    frames = ToyWindows(2, window=1, seed=4)
    objects = trunk_probe.collect(dense.body, frames, load_catalog(), dense)
    count = sum(len(targets[-1]["labels"]) for _, targets in frames.items)
    assert objects["coords"].shape == (count, 4, GRID, GRID)
    foreground = objects["coords"][:, 3]
    assert foreground.min() >= 0.0 and foreground.max() <= 1.0
    images, targets = frames[0]
    with torch.no_grad():
        logits, coords = trained.eval()(trunk_probe.normalize_images(images[-1:]))
    n = len(targets[-1]["labels"])
    background = logits.softmax(-1)[..., -1:]  # (1, h, w, 1): the no-object class
    expected = torch.cat([coords, 1.0 - background], dim=-1).permute(0, 3, 1, 2).contiguous()
    assert torch.allclose(objects["coords"][:n], trunk_probe.sample_boxes(expected, targets[-1]["boxes"]),
                          atol=1e-5)
    torch.save({"model": trained.body.state_dict()}, path)  # a trunk.pt-like file: no dense head
    with pytest.raises(SystemExit, match=r"not a motpose pretrain last\.pt"):
        trunk_probe.load_dense_trunk(str(path), 21)


def _objects(count: int, informative: bool, seed: int) -> dict[str, torch.Tensor]:
    """Objects whose keypoints' in-box offsets are a fixed linear function of an 8-D pose code, with
    fine and coords patches that hold the code (or only noise)."""
    g = torch.Generator().manual_seed(seed)
    boxes = torch.cat([0.3 + 0.4 * torch.rand(count, 2, generator=g),
                       0.1 + 0.2 * torch.rand(count, 2, generator=g)], dim=1)
    code = torch.randn(count, 8, generator=g)
    mix = torch.randn(8, 2 * NUM_KEYPOINTS, generator=torch.Generator().manual_seed(99)) / 8
    offsets = (code @ mix).unflatten(-1, (NUM_KEYPOINTS, 2))  # (M, 32, 2)
    keypoints = boxes[:, None, :2] + boxes[:, None, 2:] * offsets
    seen = code if informative else torch.randn(count, 8, generator=g)
    fine = seen[:, :, None, None].expand(count, 8, GRID, GRID).clone()
    coords = torch.zeros(count, 4, GRID, GRID)  # the code in two cells of a 4-channel map
    coords[:, :, 0, 0], coords[:, :, 0, 1] = seen[:, :4], seen[:, 4:]
    return {"fine": fine, "last": torch.randn(count, 8, GRID, GRID, generator=g), "coords": coords,
            "boxes": boxes, "keypoints_gt": keypoints}


@pytest.mark.parametrize(("maps", "head"), [*((maps, "mlp") for maps in trunk_probe.MAPS), ("fine", "conv")])
def test_the_probe_reads_keypoints_the_patches_hold_and_only_those(maps, head):
    collapsed = lambda o: o["boxes"][:, None, :2].expand_as(o["keypoints_gt"])  # noqa: E731
    l1 = lambda kp, o: float(trunk_probe.keypoint_probe.keypoint_l1(kp, o["keypoints_gt"]))  # noqa: E731
    held_out = _objects(100, informative=True, seed=2)
    probe = trunk_probe.fit_probe(_objects(200, informative=True, seed=1), maps, steps=150, lr=3e-3,
                                  head=head)
    with torch.no_grad():
        assert l1(probe(held_out), held_out) < 0.3 * l1(collapsed(held_out), held_out)
    noise_held_out = _objects(100, informative=False, seed=2)
    noise_probe = trunk_probe.fit_probe(_objects(200, informative=False, seed=1), maps, steps=150, lr=3e-3,
                                        head=head)
    with torch.no_grad():
        assert l1(noise_probe(noise_held_out), noise_held_out) > 0.8 * l1(collapsed(noise_held_out),
                                                                         noise_held_out)


def test_an_unknown_map_choice_is_refused():
    with pytest.raises(ValueError, match="maps must be one of fine, both, coords"):
        trunk_probe.fit_probe(_objects(4, informative=True, seed=0), "last", steps=1, lr=1e-3)


def test_displaced_boxes_move_as_much_as_asked():
    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.1]]).expand(400, 4)
    assert torch.equal(displaced_boxes(boxes, 0.0, torch.Generator()), boxes)
    assert torch.allclose(paired_box_iou(boxes, boxes), torch.ones(400))
    displaced = [displaced_boxes(boxes, sigma, torch.Generator().manual_seed(0))
                 for sigma in (0.05, 0.15, 0.3)]
    ious = [float(paired_box_iou(b, boxes).mean()) for b in displaced]
    assert 1.0 > ious[0] > ious[1] > ious[2] > 0.2


def _rotation_objects(count: int, informative: bool, seed: int) -> dict[str, torch.Tensor]:
    """Objects whose rotation is a smooth function of a code the fine patches hold (or not)."""
    from motpose_core.model.geometry import rot6d_to_matrix

    objects = _objects(count, informative, seed)
    code = objects["fine"][:, :, 0, 0] if informative else torch.randn(count, 8,
                                                                       generator=torch.Generator().manual_seed(seed))
    mix = torch.randn(8, 6, generator=torch.Generator().manual_seed(98))
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    objects["R_gt"] = rot6d_to_matrix(identity + 0.5 * code @ mix)
    return objects


def test_the_rotation_probe_reads_rotations_the_patches_hold_modulo_half_turns():
    R = _rotation_objects(5, informative=True, seed=0)["R_gt"]
    turned = R @ torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    assert float(trunk_probe.half_turn_loss(turned, R)) < 1e-10  # a half turn of the truth is the truth
    assert float(trunk_probe.half_turn_loss(R.flip(0), R)) > 1e-3
    train, held_out = _rotation_objects(300, True, 1), _rotation_objects(100, True, 2)
    probe = trunk_probe.fit_probe(train, "fine", steps=300, lr=3e-3, batch=64, target="rotation")
    constant = trunk_probe.mean_rotation(train["R_gt"].double().numpy())
    row = trunk_probe.evaluate_rotation(probe, held_out, constant)
    assert row["objects"] == 100
    error = {guess: row[guess]["rotation_deg_modulo_half_turns"] for guess in ("probe", "constant")}
    assert error["probe"] < 0.5 * error["constant"]
    noise, noise_held_out = _rotation_objects(300, False, 1), _rotation_objects(100, False, 2)
    noise_probe = trunk_probe.fit_probe(noise, "fine", steps=300, lr=3e-3, batch=64, target="rotation")
    noise_row = trunk_probe.evaluate_rotation(noise_probe, noise_held_out,
                                              trunk_probe.mean_rotation(noise["R_gt"].double().numpy()))
    assert (noise_row["probe"]["rotation_deg_modulo_half_turns"]
            > 0.8 * noise_row["constant"]["rotation_deg_modulo_half_turns"])  # nothing to read: no better
    with pytest.raises(ValueError, match="target must be one of keypoints, rotation"):
        trunk_probe.fit_probe(train, "fine", steps=1, lr=1e-3, target="pose")


def test_objects_are_sampled_again_at_given_boxes_frame_by_frame():
    from fitting import ToyWindows

    frames = ToyWindows(3, window=1, seed=4)
    maps = trunk_probe.frame_maps(trunk_probe.load_trunk("random", "resnet18", 3), frames)
    catalog = load_catalog()
    objects = trunk_probe.sample_objects(maps, catalog)
    assert torch.equal(objects["labels"], torch.cat([t["labels"] for _, t in maps]).float())
    moved = [target["boxes"] + torch.tensor([0.02, -0.01, 0.0, 0.0]) for _, target in maps]
    again = trunk_probe.sample_objects(maps, catalog, boxes=moved)
    assert torch.equal(again["boxes"], torch.cat(moved)) and torch.equal(again["boxes_gt"], objects["boxes"])
    first = len(maps[0][1]["boxes"])
    assert torch.allclose(again["fine"][:first], trunk_probe.sample_boxes(maps[0][0]["fine"], moved[0]))
    assert bool((again["iou"] < 1.0).all())
    assert torch.allclose(objects["iou"], torch.ones(len(objects["iou"])))


def _box_objects(count: int, informative: bool, seed: int) -> dict[str, torch.Tensor]:
    """Objects sampled at boxes displaced from the true ones by an amount the fine patches hold (or not)."""
    objects = _objects(count, informative, seed)
    g = torch.Generator().manual_seed(seed + 10)
    delta = 0.15 * torch.randn(count, 4, generator=g)  # centre shift in box units, log side scales
    truth = objects["boxes"]
    objects["boxes"] = torch.cat([truth[:, :2] + truth[:, 2:] * delta[:, :2],
                                  truth[:, 2:] * delta[:, 2:].exp()], 1)
    objects["boxes_gt"] = truth
    objects["iou"] = paired_box_iou(objects["boxes"], truth)
    seen = delta if informative else torch.randn(count, 4, generator=g)
    objects["fine"][:, :4] = seen[:, :, None, None]
    return objects


def test_the_box_probe_refines_the_boxes_the_patches_tell_it_how():
    probe = trunk_probe.fit_probe(_box_objects(300, True, 1), "fine", steps=300, lr=3e-3, batch=64,
                                  target="box")
    row = trunk_probe.evaluate_box(probe, _box_objects(100, True, 2))
    assert row["objects"] == 100 and row["probe"]["iou"] > row["sampled"]["iou"] + 0.15
    noise_probe = trunk_probe.fit_probe(_box_objects(300, False, 1), "fine", steps=300, lr=3e-3, batch=64,
                                        target="box")
    noise_row = trunk_probe.evaluate_box(noise_probe, _box_objects(100, False, 2))
    assert noise_row["probe"]["iou"] < noise_row["sampled"]["iou"] + 0.05  # nothing to read: no better
    maps = [({}, {"boxes": torch.zeros(2, 4)}), ({}, {"boxes": torch.zeros(1, 4)})]
    split = trunk_probe.refined_boxes(maps, _box_objects(3, True, 3), probe)
    assert [len(b) for b in split] == [2, 1]


def test_the_detector_rotation_loss_forgives_half_turns_only_for_symmetric_objects():
    catalog = load_catalog()
    loss = trunk_probe.detector_rotation_loss(catalog, num_points=200)
    R = _rotation_objects(2, informative=True, seed=0)["R_gt"]
    turned = R @ torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    box, block = (catalog.ids.index(catalog.resolve(name)) for name in ("003_cracker_box", "036_wood_block"))
    assert catalog[catalog.ids[block]].symmetric and not catalog[catalog.ids[box]].symmetric
    for label in (box, block):
        objects = {"labels": torch.full((2,), float(label)), "R_gt": R}
        assert float(loss(R, objects)) < 1e-6
    at_box = float(loss(turned, {"labels": torch.full((2,), float(box)), "R_gt": R}))
    at_block = float(loss(turned, {"labels": torch.full((2,), float(block)), "R_gt": R}))
    assert at_box > 1e-4 and at_block < 0.1 * at_box


def _turned_objects(count: int, informative: bool, seed: int) -> dict[str, torch.Tensor]:
    """`_rotation_objects` turned by a random half turn that the fine patches show (or not) in one cell."""
    objects = _rotation_objects(count, informative=True, seed=seed)
    g = torch.Generator().manual_seed(seed + 20)
    turn = torch.randint(len(trunk_probe.HALF_TURNS), (count,), generator=g)
    objects["R_gt"] = objects["R_gt"] @ torch.as_tensor(trunk_probe.HALF_TURNS, dtype=torch.float32)[turn]
    shown = turn if informative else torch.randint(len(trunk_probe.HALF_TURNS), (count,), generator=g)
    objects["fine"][:, :, 1, 1] = 0.0
    objects["fine"][torch.arange(count), shown, 1, 1] = 3.0
    return objects


def test_the_half_turn_class_reads_the_turn_the_patches_show():
    R = _turned_objects(4, True, 0)["R_gt"]
    logits = torch.zeros(4, len(trunk_probe.HALF_TURNS))
    logits[:, 2] = 20.0
    at_truth = trunk_probe.half_turn_class_loss(R @ torch.as_tensor(trunk_probe.HALF_TURNS[2]).float(),
                                                logits, R)
    assert float(at_truth) < 1e-6  # the third turn of the truth, and the logits name it
    rows = {}
    for informative in (True, False):
        probe = trunk_probe.fit_probe(_turned_objects(400, informative, 1), "fine", steps=400, lr=3e-3,
                                      batch=64, target="rotation", half_turn_class=True)
        held_out = _turned_objects(100, informative, 2)
        rows[informative] = trunk_probe.evaluate_rotation(
            probe, held_out, trunk_probe.mean_rotation(held_out["R_gt"].double().numpy()))["probe"]
    assert rows[True]["rotation_deg"] < 0.5 * rows[False]["rotation_deg"]  # the turn read where shown
    assert rows[True]["half_turn_right"] > 0.8 and rows[False]["half_turn_right"] < 0.5
    assert rows[False]["rotation_deg_modulo_half_turns"] < 30.0  # and the rest of it either way
    with pytest.raises(ValueError, match="half_turn_class needs"):
        trunk_probe.fit_probe(_turned_objects(4, True, 0), "fine", steps=1, lr=1e-3, target="keypoints",
                              half_turn_class=True)
