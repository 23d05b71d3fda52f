"""Task definitions: scene layout, what the expert picks and where it places it, subgoal and goal predicates.

A task is a list of subgoals (object index, target index) plus geometry. The expert works through the
subgoals in order; `satisfied` says whether subgoal k holds in the simulator state, `success` is the goal
predicate that labels an episode (all subgoals hold at the end, with the true assignment).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from foresight_pl.data.sim.engine import Box, World

COLOURS = (
    (0.85, 0.15, 0.15, 1.0),  # red
    (0.15, 0.70, 0.25, 1.0),  # green
    (0.15, 0.35, 0.90, 1.0),  # blue
    (0.95, 0.80, 0.10, 1.0),  # yellow
    (0.65, 0.25, 0.80, 1.0),  # purple
)
COLOUR_NAMES = ("red", "green", "blue", "yellow", "purple")
CUBE_H = 0.022  # cube half side (4.4 cm cubes)
BAR_HALF = (0.017, 0.017, 0.05)  # upright bars: 3.4 x 3.4 x 10 cm
BIN_INNER = 0.042  # bin inner half side
BIN_WALL = 0.04  # bin wall height
PAD_HALF = 0.04


@dataclass
class Scene:
    """One episode's layout: the bodies, targets and the true subgoal list."""

    task: str
    boxes: list[Box]
    targets: list[tuple[float, float]]  # target xy per target index (pad / bin centre)
    subgoals: list[tuple[int, int]]  # (object index, target index) in the given order
    bodies: list[int] = field(default_factory=list)  # filled by `build`


def _spread(rng: np.random.Generator, n: int, lo, hi, min_dist: float) -> list[tuple[float, float]]:
    """n points in the box lo..hi at least min_dist apart (rejection sampling, deterministic in rng)."""
    pts: list[tuple[float, float]] = []
    while len(pts) < n:
        p = (float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1])))
        if all(math.dist(p, q) >= min_dist for q in pts):
            pts.append(p)
    return pts


class Task:
    """Base class: geometry and predicates shared by the tasks; subclasses lay out their scenes."""

    name = ""
    n_min, n_max, n_default = 1, 5, 3
    grasp_z = CUBE_H  # EEF height above an object's base at the grasp
    travel_z = 0.2

    def layout(self, rng: np.random.Generator, n: int) -> Scene:  # pragma: no cover - abstract
        raise NotImplementedError

    def build(self, world: World, scene: Scene) -> None:
        """Create the scene's bodies in a freshly reset world."""
        scene.bodies = [world.add_box(b) for b in scene.boxes]

    def half_z(self, scene: Scene, obj: int) -> float:
        return scene.boxes[obj].half[2]

    def pickable(self, world: World, scene: Scene, obj: int) -> bool:
        """Whether the expert can grasp the object where it is: on the table top, inside reach, not tipped."""
        pos, _ = world.body_pose(scene.bodies[obj])
        on_table = abs(pos[2] - self.half_z(scene, obj)) < 0.01  # resting on the table top, not on another body
        inside = 0.25 < pos[0] < 0.8 and abs(pos[1]) < 0.42
        return bool(on_table and inside and world.tilt(scene.bodies[obj]) < 0.35)

    def grasp_point(self, world: World, scene: Scene, obj: int) -> tuple[np.ndarray, float]:
        """EEF position and yaw at which to close the fingers on the object."""
        pos, orn = world.body_pose(scene.bodies[obj])
        yaw = world.c.getEulerFromQuaternion(orn)[2]
        yaw = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4  # a box looks the same every 90 degrees
        return np.array((pos[0], pos[1], pos[2] - self.half_z(scene, obj) + self.grasp_z)), yaw

    def place_point(self, world: World, scene: Scene, subgoals: list[tuple[int, int]], k: int) -> np.ndarray:
        """Where subgoal k wants its object's centre when the fingers open."""
        raise NotImplementedError

    def satisfied(self, world: World, scene: Scene, subgoals: list[tuple[int, int]], k: int) -> bool:
        """Whether subgoal k of `subgoals` holds now."""
        raise NotImplementedError

    def success(self, world: World, scene: Scene) -> bool:
        """The goal predicate: every true subgoal holds, nothing is held, everything is at rest."""
        if world.held() is not None:
            return False
        if any(world.speed(b) > 0.05 for b in scene.bodies):
            return False
        return all(self.satisfied(world, scene, scene.subgoals, k) for k in range(len(scene.subgoals)))


class StackTask(Task):
    """Stack N cubes on the grey pad in colour order, red at the bottom (N = 2..5)."""

    name = "stack"
    n_min, n_max, n_default = 2, 5, 3

    def layout(self, rng: np.random.Generator, n: int) -> Scene:
        pad = (float(rng.uniform(0.5, 0.6)), float(rng.uniform(-0.12, 0.12)))
        pts = []
        while len(pts) < n:  # cubes spread over the table, clear of the pad
            p = _spread(rng, 1, (0.32, -0.3), (0.66, 0.3), 0)[0]
            if math.dist(p, pad) > 0.12 and all(math.dist(p, q) > 0.09 for q in pts):
                pts.append(p)
        boxes = [
            Box((CUBE_H,) * 3, COLOURS[i], (x, y, CUBE_H), float(rng.uniform(-0.25, 0.25)))
            for i, (x, y) in enumerate(pts)
        ]
        return Scene(self.name, boxes, [pad], [(i, 0) for i in range(n)])

    def build(self, world: World, scene: Scene) -> None:
        world.add_pad(scene.targets[0], PAD_HALF, (0.45, 0.45, 0.48, 1.0))
        super().build(world, scene)

    def _level_ok(self, world: World, scene: Scene, below: int | None, obj: int, level: int) -> bool:
        b = scene.bodies[obj]
        pos, _ = world.body_pose(b)
        if world.tilt(b) > 0.15 or abs(pos[2] - (2 * level + 1) * CUBE_H) > 0.012:
            return False
        ref = np.array(scene.targets[0]) if below is None else world.body_pose(scene.bodies[below])[0][:2]
        tol = PAD_HALF if below is None else 0.6 * CUBE_H
        return bool(np.max(np.abs(pos[:2] - ref)) < tol)

    def satisfied(self, world, scene, subgoals, k):
        below = None if k == 0 else subgoals[k - 1][0]
        return self._level_ok(world, scene, below, subgoals[k][0], k)

    def place_point(self, world, scene, subgoals, k):
        # on top of whatever stands on the pad now (the tower as it is, right or wrong), else on the pad
        pad = np.array(scene.targets[0])
        held = world.held()
        top = None
        for b in scene.bodies:
            pos, _ = world.body_pose(b)
            if b != held and np.max(np.abs(pos[:2] - pad)) < PAD_HALF + CUBE_H and pos[2] > 0.5 * CUBE_H:
                top = pos if top is None or pos[2] > top[2] else top
        if top is None:
            return np.array((pad[0], pad[1], CUBE_H + 0.006))
        return np.array((top[0], top[1], top[2] + 2 * CUBE_H + 0.006))


class BinsTask(Task):
    """Put K cubes into the bins of their colours, one at a time in a given order (K = 2..5)."""

    name = "bins"
    n_min, n_max, n_default = 2, 5, 3

    def layout(self, rng: np.random.Generator, n: int) -> Scene:
        ys = (np.arange(n) - (n - 1) / 2) * 0.11
        x_bins = float(rng.uniform(0.64, 0.68))
        bins = [(x_bins, float(y)) for y in ys[rng.permutation(n)]]  # which colour's bin sits where
        pts = _spread(rng, n, (0.32, -0.3), (0.5, 0.3), 0.09)
        boxes = [
            Box((CUBE_H,) * 3, COLOURS[i], (x, y, CUBE_H), float(rng.uniform(-0.25, 0.25)))
            for i, (x, y) in enumerate(pts)
        ]
        order = [int(i) for i in rng.permutation(n)]
        return Scene(self.name, boxes, bins, [(i, i) for i in order])

    def build(self, world: World, scene: Scene) -> None:
        for i, xy in enumerate(scene.targets):
            r, g, b, _ = COLOURS[i]
            world.add_bin(xy, BIN_INNER, BIN_WALL, (0.6 * r + 0.2, 0.6 * g + 0.2, 0.6 * b + 0.2, 1.0))
        super().build(world, scene)

    def _in_bin(self, world: World, scene: Scene, obj: int, target: int) -> bool:
        pos, _ = world.body_pose(scene.bodies[obj])
        d = np.abs(pos[:2] - np.array(scene.targets[target]))
        return bool(np.max(d) < BIN_INNER and pos[2] < BIN_WALL + 0.01)

    def pickable(self, world, scene, obj):
        in_any = any(self._in_bin(world, scene, obj, t) for t in range(len(scene.targets)))
        return (not in_any) and super().pickable(world, scene, obj)

    def satisfied(self, world, scene, subgoals, k):
        obj, target = subgoals[k]
        return self._in_bin(world, scene, obj, target)

    def place_point(self, world, scene, subgoals, k):
        x, y = scene.targets[subgoals[k][1]]
        return np.array((x, y, BIN_WALL + CUBE_H + 0.03))  # above the rim: the cube drops in


class UprightTask(Task):
    """Carry K tall bars to their pads and leave them standing (K = 1..4): failures topple."""

    name = "upright"
    n_min, n_max, n_default = 1, 4, 3
    grasp_z = 2 * BAR_HALF[2] - 0.025  # close the fingers 2.5 cm below the top
    travel_z = 0.24

    def layout(self, rng: np.random.Generator, n: int) -> Scene:
        ys = (np.arange(n) - (n - 1) / 2) * 0.12
        x_pads = float(rng.uniform(0.6, 0.66))
        pads = [(x_pads, float(y)) for y in ys[rng.permutation(n)]]
        pts = _spread(rng, n, (0.32, -0.3), (0.46, 0.3), 0.1)
        boxes = [
            Box(BAR_HALF, COLOURS[i], (x, y, BAR_HALF[2]), float(rng.uniform(-0.25, 0.25)))
            for i, (x, y) in enumerate(pts)
        ]
        order = [int(i) for i in rng.permutation(n)]
        return Scene(self.name, boxes, pads, [(i, i) for i in order])

    def build(self, world: World, scene: Scene) -> None:
        for i, xy in enumerate(scene.targets):
            r, g, b, _ = COLOURS[i]
            world.add_pad(xy, PAD_HALF, (0.5 * r + 0.35, 0.5 * g + 0.35, 0.5 * b + 0.35, 1.0))
        super().build(world, scene)

    def satisfied(self, world, scene, subgoals, k):
        obj, target = subgoals[k]
        b = scene.bodies[obj]
        pos, _ = world.body_pose(b)
        d = np.max(np.abs(pos[:2] - np.array(scene.targets[target])))
        return bool(d < PAD_HALF and world.tilt(b) < 0.15 and abs(pos[2] - BAR_HALF[2]) < 0.01)

    def place_point(self, world, scene, subgoals, k):
        x, y = scene.targets[subgoals[k][1]]
        return np.array((x, y, BAR_HALF[2] + 0.004))


TASKS: dict[str, Task] = {t.name: t for t in (StackTask(), BinsTask(), UprightTask())}
