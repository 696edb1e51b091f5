"""The physics scene: a tote on the ground, object bodies and a physically settled pile.

Runs in its own pybullet DIRECT client holding collision shapes only; the renderer keeps visual
copies in a second client (see `render.py`). Object body frames are the catalogue's model frames:
a centred box of extent `size_mm`, cylinders along z, or the BOP mesh's own frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from motpose_core.catalog import ObjectCatalog, ObjectInfo
from motpose_core.synth.config import LOOKS, PHYSICS_HZ
from motpose_core.synth.face_look import TINT, write_faces_atlas
from motpose_core.synth.mesh_visual import mesh_visual
from motpose_core.synth.proxy_mesh import write_proxy_obj
from motpose_core.synth.textures import write_class_texture, write_proxy_atlas

DENSITY = 400.0  # kg / m^3 of the proxies' box volume (a mix of full and hollow objects)
SETTLE_SPEED = 0.005  # m/s: the pile counts as at rest below this ...
SETTLE_SPIN = 0.05  # ... and below this angular speed (rad/s)
SETTLE_MAX_S = 8.0
MAX_OBJECTS_DRAWN = 20


@dataclass(frozen=True)
class Tote:
    """A storage box: inner extent (x, y, height) in metres; it stands on the ground at z = 0."""

    inner: tuple[float, float, float] = (0.56, 0.36, 0.22)
    wall: float = 0.02

    @property
    def floor_z(self) -> float:
        """Height of the floor's upper surface."""
        return self.wall

    @property
    def rim_z(self) -> float:
        return self.wall + self.inner[2]

    def parts(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(half extents, centre) of the floor and the four walls."""
        lx, ly, h = (v / 2.0 for v in self.inner)
        w = self.wall / 2.0
        zc = self.wall + h
        return [
            (np.array([lx + 2 * w, ly + 2 * w, w]), np.array([0.0, 0.0, w])),
            (np.array([w, ly + 2 * w, h]), np.array([lx + w, 0.0, zc])),
            (np.array([w, ly + 2 * w, h]), np.array([-lx - w, 0.0, zc])),
            (np.array([lx, w, h]), np.array([0.0, ly + w, zc])),
            (np.array([lx, w, h]), np.array([0.0, -ly - w, zc])),
        ]

    def contains(self, position: np.ndarray, above_rim: float = 0.1) -> bool:
        """True when a point lies within the tote's walls, above its floor and at most `above_rim`
        above the rim (a pile may stick out a little; a lifted object is out)."""
        x, y, z = position
        lx, ly, _ = self.inner
        return bool(abs(x) <= lx / 2 and abs(y) <= ly / 2 and self.floor_z <= z <= self.rim_z + above_rim)


@dataclass(frozen=True)
class ShapeSpec:
    """How to build one object's shape in pybullet (collision and visual)."""

    kind: str  # "box", "cylinder" or "mesh"
    extents: np.ndarray  # (3,) metres, the model box (also used to bound its projection)
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    texture: Path | None = None
    mesh_file: Path | None = None  # an OBJ in millimetres for kind "mesh"
    visual_mesh: Path | None = None  # drawn as this OBJ (mm; an atlas proxy or a coloured BOP mesh)

    def collision(self, client: int) -> int:
        return self._create(p.createCollisionShape, client)

    def visual(self, client: int) -> int:
        return self._create(p.createVisualShape, client, rgbaColor=list(self.rgba))

    def _create(self, fn, client: int, **kw) -> int:
        kw["physicsClientId"] = client
        if fn is p.createVisualShape and self.visual_mesh is not None:
            return fn(p.GEOM_MESH, fileName=str(self.visual_mesh), meshScale=[1e-3] * 3, **kw)
        if self.kind == "box":
            return fn(p.GEOM_BOX, halfExtents=(self.extents / 2.0).tolist(), **kw)
        if self.kind == "cylinder":
            radius, length = (self.extents[0] + self.extents[1]) / 4.0, float(self.extents[2])
            if fn is p.createCollisionShape:
                return fn(p.GEOM_CYLINDER, radius=radius, height=length, **kw)
            return fn(p.GEOM_CYLINDER, radius=radius, length=length, **kw)
        return fn(p.GEOM_MESH, fileName=str(self.mesh_file), meshScale=[1e-3] * 3, **kw)


def object_shape(info: ObjectInfo, cache_dir: Path, look: str = "faces") -> ShapeSpec:
    """The shape of a catalogue object: its BOP mesh when given (with its own texture or vertex
    colours when it has them, `mesh_visual`), else its proxy in the `look` of `config.LOOKS`:

    "faces", "tinted" and "marked" draw the proxy as a mesh with one atlas cell per face (`proxy_mesh`):
    every face its own glyph (`face_look`; "tinted" also its own tint), or one corner mark per face
    (`textures.proxy_atlas`), so its pose can be seen; "plain" is pybullet's primitive with the class
    texture on every face.
    """
    if look not in LOOKS:
        raise ValueError(f"look: must be one of {', '.join(LOOKS)}, got {look!r}")
    kind, cache_dir = info.proxy_shape, Path(cache_dir)
    if info.mesh_path is None and look != "plain":
        if look in ("faces", "tinted"):
            atlas = write_faces_atlas(info.obj_id, info.proxy_color, kind, info.size_mm, cache_dir,
                                      tint=TINT if look == "tinted" else 0.0)
        else:
            atlas = write_proxy_atlas(info.obj_id, info.proxy_color, kind, cache_dir)
        visual = write_proxy_obj(kind, info.size_m, cache_dir / f"proxy_{kind}_{info.obj_id:02d}.obj")
        return ShapeSpec(kind, info.size_m, texture=atlas, visual_mesh=visual)
    texture = write_class_texture(info.obj_id, info.proxy_color, cache_dir)
    if info.mesh_path is not None:
        mesh = _mesh_as_obj(info.mesh_path, cache_dir)
        coloured = mesh_visual(info.mesh_path, cache_dir)
        if coloured is None:
            return ShapeSpec("mesh", info.size_m, texture=texture, mesh_file=mesh)
        return ShapeSpec("mesh", info.size_m, texture=coloured.texture, mesh_file=mesh,
                         visual_mesh=coloured.obj)
    return ShapeSpec(kind, info.size_m, texture=texture)


def _mesh_as_obj(mesh_path: Path, cache_dir: Path) -> Path:
    """pybullet reads OBJ, not PLY: convert a BOP model once into the cache folder."""
    import trimesh

    out = Path(cache_dir) / f"{Path(mesh_path).stem}.obj"
    if not out.is_file():
        mesh = trimesh.load(mesh_path, force="mesh")
        mesh.export(out)
    return out


@dataclass
class SceneObject:
    """One object instance in a scene; `key` is unique within the sequence and never reused."""

    key: int
    obj_id: int
    body: int
    shape: ShapeSpec


def random_quaternion(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def choose_objects(catalog: ObjectCatalog, rng: np.random.Generator, count: int | None,
                   fill_litres: float, unique: bool) -> list[int]:
    """Object ids for a scene: `count` of them, or drawn until their box volume reaches `fill_litres`.

    Picking scenes hold unique objects; moving scenes may hold duplicates (as SynPick).
    """
    ids = np.asarray(catalog.ids)
    if count is not None:
        if unique and count > len(ids):
            raise ValueError(f"objects: a picking scene holds unique objects, at most {len(ids)}, "
                             f"got {count}")
        return [int(i) for i in rng.choice(ids, size=count, replace=not unique)]
    chosen: list[int] = []
    litres = 0.0
    while litres < fill_litres and len(chosen) < MAX_OBJECTS_DRAWN:
        pool = [i for i in ids if i not in chosen] if unique else list(ids)
        if not pool:
            break
        obj_id = int(rng.choice(pool))
        chosen.append(obj_id)
        litres += float(np.prod(catalog[obj_id].size_mm)) / 1e6
    return chosen


class PhysicsScene:
    """A pybullet DIRECT client with the tote and the object bodies."""

    def __init__(self, catalog: ObjectCatalog, cache_dir: Path, tote: Tote | None = None,
                 look: str = "faces") -> None:
        self.catalog = catalog
        self.cache_dir = Path(cache_dir)
        self.look = look  # how proxies look (`object_shape`)
        self.tote = tote or Tote()
        self.client = p.connect(p.DIRECT)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / PHYSICS_HZ, numSolverIterations=50,
                                    deterministicOverlappingPairs=1, physicsClientId=self.client)
        self.objects: list[SceneObject] = []
        self._next_key = 0
        self.static_bodies = [self._static_box(half, centre) for half, centre in self.tote.parts()]
        ground = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.client)
        self.static_bodies.append(p.createMultiBody(0, ground, physicsClientId=self.client))

    def _static_box(self, half: np.ndarray, centre: np.ndarray) -> int:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=self.client)
        body = p.createMultiBody(0, col, basePosition=centre.tolist(), physicsClientId=self.client)
        p.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=self.client)
        return body

    def close(self) -> None:
        p.disconnect(self.client)

    def add_object(self, obj_id: int, position, orientation) -> SceneObject:
        shape = object_shape(self.catalog[obj_id], self.cache_dir, self.look)
        mass = max(0.05, DENSITY * float(np.prod(shape.extents)))
        body = p.createMultiBody(mass, shape.collision(self.client), basePosition=list(position),
                                 baseOrientation=list(orientation), physicsClientId=self.client)
        p.changeDynamics(body, -1, lateralFriction=0.6, spinningFriction=0.001, rollingFriction=0.0005,
                         restitution=0.05, physicsClientId=self.client)
        obj = SceneObject(self._next_key, obj_id, body, shape)
        self._next_key += 1
        self.objects.append(obj)
        return obj

    def remove(self, obj: SceneObject) -> None:
        p.removeBody(obj.body, physicsClientId=self.client)
        self.objects.remove(obj)

    def step(self, count: int = 1) -> None:
        for _ in range(count):
            p.stepSimulation(physicsClientId=self.client)

    def pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of a body."""
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        R = np.asarray(p.getMatrixFromQuaternion(quat), dtype=np.float64).reshape(3, 3)
        return np.asarray(pos, dtype=np.float64), R

    def max_speeds(self) -> tuple[float, float]:
        """Largest linear (m/s) and angular (rad/s) speed over the objects."""
        lin, ang = 0.0, 0.0
        for obj in self.objects:
            v, w = p.getBaseVelocity(obj.body, physicsClientId=self.client)
            lin, ang = max(lin, float(np.linalg.norm(v))), max(ang, float(np.linalg.norm(w)))
        return lin, ang

    def build_pile(self, obj_ids: list[int], rng: np.random.Generator) -> tuple[float, float]:
        """Drop the objects into the tote in waves, let the pile settle, drop escaped objects.

        Returns the largest linear and angular speed left in the settled pile.
        """
        lx, ly, _ = self.tote.inner
        for start in range(0, len(obj_ids), 4):
            z = self.tote.rim_z + 0.03
            for obj_id in obj_ids[start:start + 4]:
                radius = self.catalog[obj_id].diameter_m / 2.0  # spawn spheres never overlap
                margin = min(float(np.max(self.catalog[obj_id].size_m)) / 2.0, min(lx, ly) / 2.0)
                x = rng.uniform(-lx / 2 + margin, lx / 2 - margin)
                y = rng.uniform(-ly / 2 + margin, ly / 2 - margin)
                z += radius
                self.add_object(obj_id, (x, y, z), random_quaternion(rng))
                z += radius + 0.01
            self.step(PHYSICS_HZ // 2)
        self.settle()
        for obj in list(self.objects):
            if not self.tote.contains(self.pose(obj.body)[0]):
                self.remove(obj)
        return self.max_speeds()

    def settle(self) -> tuple[float, float]:
        """Step until every object is at rest (or SETTLE_MAX_S passed); returns the final speeds."""
        chunk = PHYSICS_HZ // 10
        for _ in range(int(SETTLE_MAX_S * PHYSICS_HZ) // chunk):
            self.step(chunk)
            lin, ang = self.max_speeds()
            if lin < SETTLE_SPEED and ang < SETTLE_SPIN:
                break
        return self.max_speeds()
