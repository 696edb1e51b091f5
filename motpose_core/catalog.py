"""The object catalogue: the known objects, their sizes, symmetry and 3-D model points.

Every part of the project (data generator, reader, losses, metrics, node) asks this module what an
object id means. Lengths are stored in millimetres (as BOP's models_info.json) and offered in metres
by the accessors used for geometry.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from motpose_core.yamlfile import read_yaml

DEFAULT_CATALOG = Path(__file__).resolve().parent.parent / "config" / "objects" / "ycbv.yaml"
PROXY_SHAPES = ("box", "cylinder")


class CatalogError(ValueError):
    """A catalogue file or a lookup is invalid; the message names the file and field."""


@dataclass(frozen=True)
class ObjectInfo:
    """One known object. `size_mm` is the extent of its centred, axis-aligned model box."""

    obj_id: int
    name: str
    diameter_mm: float
    size_mm: tuple[float, float, float]
    symmetric: bool
    proxy_shape: str = "box"
    proxy_color: tuple[int, int, int] = (128, 128, 128)
    mesh_path: Path | None = None

    @property
    def diameter_m(self) -> float:
        return self.diameter_mm / 1000.0

    @property
    def size_m(self) -> np.ndarray:
        """Box extent (3,) in metres."""
        return np.asarray(self.size_mm, dtype=np.float64) / 1000.0


@dataclass
class ObjectCatalog:
    """The set of objects a model knows, indexed by BOP object id (1-based, contiguous)."""

    objects: list[ObjectInfo]
    gripper_id: int = 22
    source: str = "<memory>"
    _points: dict[tuple[int, int], np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        ids = [o.obj_id for o in self.objects]
        if ids != list(range(1, len(ids) + 1)):
            raise CatalogError(f"{self.source}: object ids must be 1..{len(ids)} in order, got {ids}")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise CatalogError(f"{self.source}: object names must be unique")

    @property
    def num_classes(self) -> int:
        return len(self.objects)

    @property
    def ids(self) -> list[int]:
        return [o.obj_id for o in self.objects]

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    def __getitem__(self, obj_id: int) -> ObjectInfo:
        if not isinstance(obj_id, int | np.integer) or not 1 <= int(obj_id) <= len(self.objects):
            raise CatalogError(f"unknown object id {obj_id!r} "
                               f"(catalogue {self.source} has ids 1..{len(self.objects)})")
        return self.objects[int(obj_id) - 1]

    def resolve(self, key: int | str) -> int:
        """Object id for an id, a numeric string or a name (exact, or without the 3-digit prefix)."""
        if isinstance(key, int | np.integer):
            return self[int(key)].obj_id
        text = str(key).strip()
        if text.isdigit():
            return self[int(text)].obj_id
        for o in self.objects:
            if text in (o.name, o.name.split("_", 1)[-1]):
                return o.obj_id
        raise CatalogError(f"unknown object {key!r}; known names: {', '.join(self.names)}")

    def symmetric_ids(self) -> set[int]:
        return {o.obj_id for o in self.objects if o.symmetric}

    def box_extents_m(self) -> np.ndarray:
        """(C, 3) box extents in metres, row k for object id k+1."""
        return np.stack([o.size_m for o in self.objects])

    def model_points(self, obj_id: int, count: int = 1000) -> np.ndarray:
        """(count, 3) points in metres on the object's surface (mesh when given, else its proxy shape).

        Sampled once per (id, count) with a fixed seed, so metrics and losses are repeatable.
        """
        key = (int(obj_id), int(count))
        if key not in self._points:
            info = self[obj_id]
            mesh = _object_mesh(info)
            pts = _sample_surface(mesh, count, seed=int(obj_id))
            self._points[key] = pts / 1000.0
        return self._points[key]


def _object_mesh(info: ObjectInfo):
    import trimesh

    if info.mesh_path is not None:
        mesh = trimesh.load(info.mesh_path, force="mesh")
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise CatalogError(f"{info.mesh_path}: not a triangle mesh")
        return mesh
    sx, sy, sz = info.size_mm
    if info.proxy_shape == "cylinder":
        return trimesh.creation.cylinder(radius=(sx + sy) / 4.0, height=sz, sections=48)
    return trimesh.creation.box(extents=(sx, sy, sz))


def _sample_surface(mesh, count: int, seed: int) -> np.ndarray:
    import trimesh

    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def _require(entry: dict, key: str, where: str):
    if key not in entry:
        raise CatalogError(f"{where}: missing field '{key}'")
    return entry[key]


def _parse_object(entry: object, where: str) -> ObjectInfo:
    if not isinstance(entry, dict):
        raise CatalogError(f"{where}: expected a mapping, got {type(entry).__name__}")
    try:
        obj_id = int(_require(entry, "id", where))
        name = str(_require(entry, "name", where))
        diameter = float(_require(entry, "diameter", where))
        size = [float(v) for v in _require(entry, "size", where)]
    except (TypeError, ValueError) as exc:
        raise CatalogError(f"{where}: bad value ({exc})") from exc
    if len(size) != 3 or min(size) <= 0 or diameter <= 0:
        raise CatalogError(f"{where}: 'size' must be 3 positive lengths and 'diameter' positive")
    proxy = entry.get("proxy", {}) or {}
    shape = str(proxy.get("shape", "box"))
    if shape not in PROXY_SHAPES:
        raise CatalogError(f"{where}: proxy.shape must be one of {PROXY_SHAPES}, got {shape!r}")
    color = tuple(int(c) for c in proxy.get("color", (128, 128, 128)))
    if len(color) != 3 or not all(0 <= c <= 255 for c in color):
        raise CatalogError(f"{where}: proxy.color must be 3 integers in 0..255")
    return ObjectInfo(obj_id, name, diameter, (size[0], size[1], size[2]),
                      bool(entry.get("symmetric", False)), shape, color)  # type: ignore[arg-type]


def load_catalog(path: str | Path | None = None, models_dir: str | Path | None = None,
                 bop_symmetries: bool = False) -> ObjectCatalog:
    """Load a catalogue YAML; `models_dir` (a BOP `models/` folder) overrides sizes and adds meshes.

    Symmetry stays the catalogue's (the PoseCNN set the paper's metrics use) unless `bop_symmetries`
    asks for the models_info.json symmetries instead.
    """
    path = Path(path) if path is not None else DEFAULT_CATALOG
    data = read_yaml(path, CatalogError)
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise CatalogError(f"{path}: expected a mapping with an 'objects' list")
    objects = [_parse_object(e, f"{path}: objects[{i}]") for i, e in enumerate(data["objects"])]
    catalog = ObjectCatalog(objects, int(data.get("gripper_id", 22)), str(path))
    if models_dir is not None:
        catalog = apply_bop_models(catalog, models_dir, bop_symmetries)
    return catalog


def apply_bop_models(catalog: ObjectCatalog, models_dir: str | Path,
                     bop_symmetries: bool = False) -> ObjectCatalog:
    """Override sizes/diameters/symmetry from `models_info.json` and attach `obj_XXXXXX.ply` meshes."""
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    if not info_path.is_file():
        raise CatalogError(f"{info_path}: not found (a BOP models folder holds models_info.json)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise CatalogError(f"{info_path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise CatalogError(f"{info_path}: expected an object keyed by object id")
    updated = []
    for o in catalog.objects:
        entry = info.get(str(o.obj_id))
        if entry is None:
            updated.append(o)
            continue
        where = f"{info_path}: entry '{o.obj_id}'"
        try:
            size = (float(entry["size_x"]), float(entry["size_y"]), float(entry["size_z"]))
            diameter = float(entry["diameter"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CatalogError(f"{where}: needs numeric diameter, size_x, size_y, size_z ({exc})") from exc
        symmetric = o.symmetric
        if bop_symmetries:
            symmetric = bool(entry.get("symmetries_continuous")) or bool(entry.get("symmetries_discrete"))
        mesh = models_dir / f"obj_{o.obj_id:06d}.ply"
        updated.append(ObjectInfo(o.obj_id, o.name, diameter, size, symmetric, o.proxy_shape, o.proxy_color,
                                  mesh if mesh.is_file() else None))
    return ObjectCatalog(updated, catalog.gripper_id, f"{catalog.source} + {models_dir}")
