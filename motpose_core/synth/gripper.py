"""A suction gripper and SynPick's three actions: move, targeted pick and untargeted pick.

The gripper is a dynamic cylinder held by a force-limited constraint, so it pushes objects
physically. Each action is a generator that advances one physics step per `next()`; it runs until
the sequence has enough frames and reports what it does through `log(text)`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pybullet as p

from motpose_core.synth.config import PHYSICS_HZ
from motpose_core.synth.scene import PhysicsScene, SceneObject, ShapeSpec

GRIPPER_RADIUS = 0.02
GRIPPER_LENGTH = 0.30
GRIPPER_SHAPE = ShapeSpec("cylinder", np.array([2 * GRIPPER_RADIUS, 2 * GRIPPER_RADIUS, GRIPPER_LENGTH]),
                          rgba=(0.55, 0.57, 0.6, 1.0))
HOLD_FORCE = 120.0  # N: the arm's force limit (pushes through the pile, never explodes it)
SUCTION_FORCE = 60.0  # N
MAX_LAG = 0.05  # m: the commanded point waits when the body lags further behind (blocked)
SPEED_TRANSIT = 0.5  # m/s
SPEED_DESCEND = 0.25
SPEED_LIFT = 0.3
SPEED_PUSH = 0.2
UNTARGETED_GRASP_SUCCESS = 0.75  # chance that a blind suction attempt holds the object it touched

Log = Callable[[str], None]


class Gripper:
    """The suction gripper body in the physics scene. Its model frame is the cylinder's centre."""

    def __init__(self, scene: PhysicsScene, tip: np.ndarray) -> None:
        self.scene = scene
        c = scene.client
        self.body = p.createMultiBody(0.5, GRIPPER_SHAPE.collision(c),
                                      basePosition=self._centre(tip).tolist(), physicsClientId=c)
        self.command = self._centre(tip)
        self.arm = p.createConstraint(self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                      self.command.tolist(), physicsClientId=c)
        p.changeConstraint(self.arm, self.command.tolist(), maxForce=HOLD_FORCE, physicsClientId=c)
        self.held: SceneObject | None = None
        self._suction: int | None = None

    @staticmethod
    def _centre(tip: np.ndarray) -> np.ndarray:
        return np.asarray(tip, dtype=np.float64) + np.array([0.0, 0.0, GRIPPER_LENGTH / 2.0])

    @property
    def tip(self) -> np.ndarray:
        return self.scene.pose(self.body)[0] - np.array([0.0, 0.0, GRIPPER_LENGTH / 2.0])

    def command_towards(self, tip_goal: np.ndarray, speed: float) -> bool:
        """Advance the commanded point one physics step towards `tip_goal`; True once it is there."""
        goal = self._centre(tip_goal)
        delta = goal - self.command
        dist = float(np.linalg.norm(delta))
        if dist < 1e-6:
            return True
        lag = float(np.linalg.norm(self.scene.pose(self.body)[0] - self.command))
        if lag < MAX_LAG:
            step = speed / PHYSICS_HZ
            self.command = goal if dist <= step else self.command + delta * (step / dist)
            p.changeConstraint(self.arm, self.command.tolist(), maxForce=HOLD_FORCE,
                               physicsClientId=self.scene.client)
        return False

    def touching(self) -> SceneObject | None:
        """The object the suction cup touches, if any (the lowest contact wins)."""
        contacts = p.getContactPoints(bodyA=self.body, physicsClientId=self.scene.client)
        by_body = {o.body: o for o in self.scene.objects}
        best, best_z = None, np.inf
        for c in contacts:
            obj = by_body.get(c[2])
            if obj is not None and c[5][2] < best_z:
                best, best_z = obj, c[5][2]
        return best

    def attach(self, obj: SceneObject) -> None:
        c = self.scene.client
        gpos, gorn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        opos, oorn = p.getBasePositionAndOrientation(obj.body, physicsClientId=c)
        ipos, iorn = p.invertTransform(gpos, gorn)
        rpos, rorn = p.multiplyTransforms(ipos, iorn, opos, oorn)
        self._suction = p.createConstraint(self.body, -1, obj.body, -1, p.JOINT_FIXED, [0, 0, 0], rpos,
                                           [0, 0, 0], rorn, [0, 0, 0, 1], physicsClientId=c)
        p.changeConstraint(self._suction, maxForce=SUCTION_FORCE, physicsClientId=c)
        self.held = obj

    def release(self) -> SceneObject | None:
        """Drop the suction; returns the object that was held."""
        held = self.held
        if self._suction is not None:
            p.removeConstraint(self._suction, physicsClientId=self.scene.client)
        self._suction, self.held = None, None
        return held


def _go(gripper: Gripper, tip_goal, speed: float) -> Iterator[None]:
    """Move the tip to `tip_goal`, giving up after three times the free-motion time (blocked)."""
    goal = np.asarray(tip_goal, dtype=np.float64)
    budget = int(3 * np.linalg.norm(goal - gripper.tip) / speed * PHYSICS_HZ) + PHYSICS_HZ
    for _ in range(budget):
        if gripper.command_towards(goal, speed):
            return
        yield


def _hover() -> Iterator[None]:
    while True:
        yield


def _descend(gripper: Gripper, xy: np.ndarray, floor_z: float) -> Iterator[SceneObject | None]:
    """Lower the tip at `xy` until it touches an object; returns it (None: nothing to suck on, the
    tip reached the floor or stayed blocked for half a second)."""
    goal = np.array([xy[0], xy[1], floor_z + 0.005])
    blocked = 0
    while blocked < PHYSICS_HZ // 2:
        touched = gripper.touching()
        if touched is not None:
            return touched
        if gripper.command_towards(goal, SPEED_DESCEND):
            if gripper.tip[2] < floor_z + 0.02:
                return None
            blocked += 1
        yield
    return None


def _wait(steps: int) -> Iterator[None]:
    for _ in range(steps):
        yield


def pick_action(scene: PhysicsScene, gripper: Gripper, rng: np.random.Generator, log: Log,
                targeted: bool) -> Iterator[None]:
    """Repeated picks. Targeted: aim at one of the three highest objects and suck what the cup
    touches. Untargeted (SynPick's pick_bad): aim at a random point; the grasp may fail."""
    tote = scene.tote
    transit_z, lift_z = tote.rim_z + 0.10, tote.rim_z + 0.30
    lx, ly, _ = tote.inner
    while scene.objects:
        if targeted:
            order = sorted(scene.objects, key=lambda o: -scene.pose(o.body)[0][2])
            target = order[int(rng.integers(min(3, len(order))))]
            xy = scene.pose(target.body)[0][:2]
            log(f"pick_targeted target obj_id={target.obj_id} instance={target.key}")
        else:
            target = None
            xy = np.array([rng.uniform(-lx / 2 + 0.06, lx / 2 - 0.06),
                           rng.uniform(-ly / 2 + 0.06, ly / 2 - 0.06)])
            log(f"pick_untargeted at x={xy[0]:.3f} y={xy[1]:.3f}")
        yield from _go(gripper, [xy[0], xy[1], transit_z], SPEED_TRANSIT)
        if target is not None:  # the target may have moved meanwhile
            xy = scene.pose(target.body)[0][:2]
        touched = yield from _descend(gripper, xy, tote.floor_z)
        grasped = touched is not None and (targeted or rng.uniform() < UNTARGETED_GRASP_SUCCESS)
        if grasped:
            gripper.attach(touched)
            note = "" if target is None else (" (target)" if touched is target else " (not the target)")
            log(f"grasp obj_id={touched.obj_id} instance={touched.key}{note}")
        else:
            log("grasp failed" + ("" if touched is None else f" on obj_id={touched.obj_id}"))
        yield from _wait(PHYSICS_HZ // 5)
        tip = gripper.tip
        yield from _go(gripper, [tip[0], tip[1], lift_z], SPEED_LIFT)
        held = gripper.release()
        if held is not None:
            scene.remove(held)
            log(f"picked obj_id={held.obj_id} instance={held.key}: removed")
    log("tote empty")
    yield from _hover()


def move_action(scene: PhysicsScene, gripper: Gripper, rng: np.random.Generator, log: Log) -> Iterator[None]:
    """Repeated pushes: descend into the pile and move through random waypoints near the floor."""
    tote = scene.tote
    transit_z = tote.rim_z + 0.10
    lx, ly, _ = tote.inner
    while True:
        count = int(rng.integers(3, 6))
        points = np.stack([rng.uniform(-lx / 2 + 0.06, lx / 2 - 0.06, count),
                           rng.uniform(-ly / 2 + 0.06, ly / 2 - 0.06, count),
                           tote.floor_z + rng.uniform(0.02, 0.08, count)], axis=1)
        log("move through " + " ".join(f"({x:.3f},{y:.3f},{z:.3f})" for x, y, z in points))
        yield from _go(gripper, [points[0, 0], points[0, 1], transit_z], SPEED_TRANSIT)
        for point in points:
            yield from _go(gripper, point, SPEED_PUSH)
        tip = gripper.tip
        yield from _go(gripper, [tip[0], tip[1], transit_z], SPEED_LIFT)


def make_action(action: str, scene: PhysicsScene, gripper: Gripper, rng: np.random.Generator,
                log: Log) -> Iterator[None]:
    if action == "move":
        return move_action(scene, gripper, rng, log)
    if action in ("pick_targeted", "pick_untargeted"):
        return pick_action(scene, gripper, rng, log, targeted=action == "pick_targeted")
    raise ValueError(f"unknown action {action!r}")
