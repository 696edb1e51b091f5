"""The object catalogue: the 21 YCB-V objects, lookups, BOP overrides and model points."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from motpose_core.catalog import CatalogError, load_catalog
from motpose_core.yamlfile import read_yaml


@pytest.fixture(scope="module")
def catalog():
    return load_catalog()


def test_21_objects_with_the_posecnn_symmetric_set(catalog):
    assert catalog.num_classes == 21
    assert catalog.symmetric_ids() == {13, 16, 19, 20, 21}
    assert catalog[1].name == "002_master_chef_can"
    assert catalog[21].diameter_mm == pytest.approx(102.903)
    np.testing.assert_allclose(catalog[2].size_m, [0.07173, 0.163977, 0.213486])


def test_resolve_names_ids_and_short_names(catalog):
    assert catalog.resolve("024_bowl") == 13
    assert catalog.resolve("bowl") == 13
    assert catalog.resolve("5") == 5
    assert catalog.resolve(7) == 7
    with pytest.raises(CatalogError, match="unknown object 'spoon'"):
        catalog.resolve("spoon")
    with pytest.raises(CatalogError, match="unknown object id 22"):
        catalog[22]


def test_model_points_lie_on_the_box_surface_and_repeat(catalog):
    pts = catalog.model_points(3, 500)
    half = catalog[3].size_m / 2
    assert pts.shape == (500, 3)
    assert np.all(np.abs(pts) <= half + 1e-9)
    on_face = np.isclose(np.abs(pts), half, atol=1e-9).any(axis=1)
    assert on_face.all()
    np.testing.assert_array_equal(pts, load_catalog().model_points(3, 500))


def test_cylinder_proxy_points_lie_on_the_cylinder(catalog):
    pts = catalog.model_points(1, 400)
    info = catalog[1]
    radius = (info.size_m[0] + info.size_m[1]) / 4
    r = np.hypot(pts[:, 0], pts[:, 1])
    on_side = np.isclose(r, radius, atol=1e-3)
    on_cap = np.isclose(np.abs(pts[:, 2]), info.size_m[2] / 2, atol=1e-9)
    assert (on_side | on_cap).all()


def test_bop_models_info_overrides_sizes(tmp_path):
    info = {"3": {"diameter": 100.0, "size_x": 10.0, "size_y": 20.0, "size_z": 30.0,
                  "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    cat = load_catalog(models_dir=tmp_path)
    assert cat[3].size_mm == (10.0, 20.0, 30.0)
    assert cat[3].diameter_mm == 100.0
    assert cat[3].symmetric is False
    assert load_catalog(models_dir=tmp_path, bop_symmetries=True)[3].symmetric is True
    assert cat[4].size_mm == load_catalog()[4].size_mm


def test_bop_mesh_is_used_for_model_points(tmp_path):
    import trimesh

    trimesh.creation.icosphere(radius=25.0).export(tmp_path / "obj_000004.ply")
    (tmp_path / "models_info.json").write_text(json.dumps(
        {"4": {"diameter": 50.0, "size_x": 50.0, "size_y": 50.0, "size_z": 50.0}}))
    pts = load_catalog(models_dir=tmp_path).model_points(4, 300)
    norms = np.linalg.norm(pts, axis=1)
    assert np.all((norms > 0.0245) & (norms <= 0.025 + 1e-9))  # on the faceted sphere, not a box


@pytest.mark.parametrize("content, message", [
    ("objects: [{id: 1, name: a, diameter: 1, size: [1, 1]}]", "'size' must be 3 positive"),
    ("objects: [{id: 1, name: a, size: [1, 1, 1]}]", "missing field 'diameter'"),
    ("objects: [{id: 2, name: a, diameter: 1, size: [1, 1, 1]}]", "ids must be 1..1"),
    ("objects: [{id: 1, name: a, diameter: 1, size: [1, 1, 1], proxy: {shape: cone}}]", "proxy.shape"),
    ("objects: {}", "'objects' list"),
    ("objects: [", "not valid YAML"),
])
def test_bad_catalogue_files_name_the_problem(tmp_path, content, message):
    path = tmp_path / "cat.yaml"
    path.write_text(content)
    with pytest.raises(CatalogError, match=message) as err:
        load_catalog(path)
    assert str(path) in str(err.value)


def test_read_yaml_names_the_file_and_raises_the_callers_error(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("a: [1, 2]\n")
    assert read_yaml(good) == {"a": [1, 2]}
    for path, content, message in ((tmp_path / "bad.yaml", "a: [", "not valid YAML"),
                                   (tmp_path / "binary.yaml", b"\xff\xfe\x00", "cannot read"),
                                   (tmp_path / "missing.yaml", None, "file not found")):
        if isinstance(content, str):
            path.write_text(content)
        elif content is not None:
            path.write_bytes(content)
        with pytest.raises(CatalogError, match=message) as err:
            read_yaml(path, CatalogError)
        assert str(err.value).startswith(str(path))
    with pytest.raises(CatalogError, match="file not found"):
        load_catalog(tmp_path / "missing.yaml")


def test_yaml_reads_exponent_numbers_without_a_dot_as_floats(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("lr: 1e-4\nbig: -2.5E+3\neps: 1.0e-12\nn: 12\nname: 1e-4x\nquoted: '1e-4'\n"
                    "version: 1.2.3\n")
    assert read_yaml(path) == {"lr": 1e-4, "big": -2500.0, "eps": 1e-12, "n": 12, "name": "1e-4x",
                               "quoted": "1e-4", "version": "1.2.3"}
    assert yaml.safe_load("lr: 1e-4") == {"lr": "1e-4"}  # what plain PyYAML (YAML 1.1) does
