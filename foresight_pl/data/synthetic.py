"""Synthetic long-horizon tabletop rollouts: a scripted pick-and-place policy, injected failures, numpy rendering.

World: the table is the unit square seen from above (x right, y down in the image), z is the gripper
height. Objects (coloured discs and squares) must each be carried onto the pad with the same colour;
one grey spare pad is a distractor. The policy plans every call an action chunk of CHUNK_LEN steps of
(dx, dy, dz, gripper) from the current gripper pose (closed loop on its own pose) but follows its task
plan blindly: it never re-checks where the objects are. So an injected failure never changes what the
policy does next; it shows only as a mismatch between what the actions imply and what later frames show.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from foresight_pl.data.schema import Episode, ShardIndex
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.errors import ConfigError

CHUNK_LEN = 8  # steps per action chunk (H)
EXEC_HORIZON = 4  # steps executed before the next call (H')
ACTION_DIM = 4  # dx, dy, dz, gripper (+1 close, -1 open)
STATE_DIM = 4  # x, y, z, finger opening
POLICY_DIM = 16  # the scripted policy's internal state (for baselines that read policy embeddings)
MAX_CALLS = 400
DATASET_NAME = "synthetic-tabletop"
GENERATOR = "foresight-synthetic-v1"

OBJ_R = 0.065  # object radius / half side (world units; 4.2 px at 64 px)
PAD_H = 0.09  # pad half side: an object counts as placed if its centre is inside its pad
OBJ_W = 2 * OBJ_R * 0.95  # finger opening when closed on an object
W_OPEN = 0.17
W_RATE = 0.05  # finger opening change per step
Z_LOW = 0.03  # grasp / place height
GRASP_TOL = 0.045  # xy distance within which closing fingers catch an object
Z_SLOW = 1.6  # vertical moves are this much slower than horizontal ones
DROP_CLEAR = PAD_H + OBJ_R + 0.02  # a dropped object lands at least this far from its pad centre
NOISE_AXES = np.array((1.0, 1.0, 0.3))  # less height noise: height changes the apparent size a lot
NOISE_FADE = 0.2  # action noise fades out within this distance of a waypoint

FAILURE_KINDS = ("missed_grasp", "drop_transport", "slip_after_place", "stall", "wrong_target")
TASKS = ("sort-3-row", "sort-4-row", "sort-3-sides")

PALETTE = np.array(
    [(214, 48, 49), (46, 160, 67), (38, 110, 222), (240, 196, 25), (150, 72, 200), (235, 120, 30)], np.float32
)
SPARE_COLOUR = np.array((112, 112, 118), np.float32)
FINGER_COLOUR = np.array((52, 54, 64), np.float32)
BRIDGE_COLOUR = np.array((92, 94, 106), np.float32)


@dataclass(frozen=True)
class PolicyStyle:
    """Behaviour of one scripted policy: speed (world units per step), action noise, travel height."""

    speed: float
    noise: float  # std of chunk noise relative to the step length
    z_travel: float
    grip_steps: int
    settle_steps: int


POLICIES = {
    "scripted-a": PolicyStyle(speed=0.032, noise=0.20, z_travel=0.22, grip_steps=4, settle_steps=8),
    "scripted-b": PolicyStyle(speed=0.027, noise=0.40, z_travel=0.27, grip_steps=5, settle_steps=6),
}


# Phase types (one-hot in the policy features).
P_ABOVE, P_DESCEND, P_CLOSE, P_LIFT, P_TRANSPORT, P_LOWER, P_OPEN, P_RETREAT, P_HOME, P_SETTLE = range(10)


@dataclass(frozen=True)
class Phase:
    """One step of the task plan: move to a waypoint, or hold still for n steps with a gripper command."""

    ptype: int
    grip: float  # gripper command during this phase
    subgoal: int
    target: tuple[float, float, float] | None = None
    steps: int = 0


@dataclass
class Scene:
    """Static layout of one episode: objects, pads, gripper home, colours."""

    objects: np.ndarray  # (N, 2) initial object centres
    pads: np.ndarray  # (N + 1, 2) pad centres; pad j belongs to object j, the last one is the spare pad
    colours: np.ndarray  # (N, 3) float RGB of objects (and their pads)
    shapes: list[str]  # "disc" | "square" per object
    order: list[int]  # subgoal order (object indices)
    home: tuple[float, float]
    table_tint: float  # brightness offset of the table


@dataclass
class Rollout:
    """A simulated episode without images: what the renderer and the episode need."""

    episode_id: str
    task: str
    policy: str
    label: int
    failure_kind: str | None
    failed_subgoal: int | None
    failure_onset: int | None
    chunks: np.ndarray  # float32 (T, CHUNK_LEN, ACTION_DIM)
    states: np.ndarray  # float32 (T, STATE_DIM)
    policy_features: np.ndarray  # float32 (T, POLICY_DIM)
    objects: np.ndarray  # float32 (T, N, 3) object centres (x, y, z) at each call
    scene: Scene
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def num_calls(self) -> int:
        """Number of policy calls T."""
        return int(self.chunks.shape[0])


# ------------------------------------------------------------------------------------------------ scenes
def _make_scene(task: str, rng: np.random.Generator) -> Scene:
    n = 4 if task == "sort-4-row" else 3
    if task == "sort-3-sides":
        pads = np.array([(0.13, 0.3), (0.13, 0.72), (0.87, 0.3), (0.87, 0.72)])
        region = (0.33, 0.67, 0.14, 0.86)
    else:
        pads = np.stack([np.linspace(0.12, 0.88, n + 1), np.full(n + 1, 0.13)], axis=1)
        region = (0.12, 0.88, 0.42, 0.88)
    pads = pads[rng.permutation(n + 1)]
    objects = []
    while len(objects) < n:  # rejection sampling: objects apart from each other
        p = (rng.uniform(region[0], region[1]), rng.uniform(region[2], region[3]))
        if all(math.dist(p, q) > 3.2 * OBJ_R for q in objects):
            objects.append(p)
    colours = PALETTE[rng.permutation(len(PALETTE))[:n]]
    shapes = ["disc" if rng.random() < 0.5 else "square" for _ in range(n)]
    return Scene(
        objects=np.array(objects),
        pads=pads,
        colours=colours,
        shapes=shapes,
        order=[int(j) for j in rng.permutation(n)],
        home=(float(rng.uniform(0.38, 0.62)), float(rng.uniform(0.38, 0.62))),
        table_tint=float(rng.uniform(-12, 12)),
    )


def _make_plan(scene: Scene, style: PolicyStyle, rng: np.random.Generator, wrong: int | None) -> list[Phase]:
    zt = style.z_travel
    plan: list[Phase] = []
    for k, j in enumerate(scene.order):
        ox, oy = (float(v) for v in scene.objects[j])
        # the pad of subgoal `wrong` is replaced by the spare pad (wrong-target failure)
        px, py = (float(v) for v in scene.pads[-1 if k == wrong else j])
        px += rng.uniform(-0.025, 0.025)
        py += rng.uniform(-0.025, 0.025)
        plan += [
            Phase(P_ABOVE, -1.0, k, (ox, oy, zt)),
            Phase(P_DESCEND, -1.0, k, (ox, oy, Z_LOW)),
            Phase(P_CLOSE, 1.0, k, steps=style.grip_steps),
            Phase(P_LIFT, 1.0, k, (ox, oy, zt)),
            Phase(P_TRANSPORT, 1.0, k, (px, py, zt)),
            Phase(P_LOWER, 1.0, k, (px, py, Z_LOW + 0.01)),
            Phase(P_OPEN, -1.0, k, steps=style.grip_steps),
            Phase(P_RETREAT, -1.0, k, (px, py, zt)),
        ]
    n = len(scene.order)
    plan += [
        Phase(P_HOME, -1.0, n, (scene.home[0], scene.home[1], zt)),
        Phase(P_SETTLE, -1.0, n, steps=style.settle_steps),
    ]
    return plan


def _policy_step(
    plan: list[Phase], idx: int, cnt: int, pos: tuple[float, float, float], speed: float
) -> tuple[tuple[float, float, float, float], int, int, float]:
    """The scripted controller: (plan pointer, phase counter, gripper pose) -> (action, pointer, counter, distance).

    Moves go straight to the waypoint at `speed` per step (vertical moves Z_SLOW times slower); `distance`
    is what was left to the waypoint before the step (0 for gripper and settle phases).
    """
    while idx < len(plan):
        ph = plan[idx]
        if ph.target is not None:
            dx, dy, dz = ph.target[0] - pos[0], ph.target[1] - pos[1], ph.target[2] - pos[2]
            dist = math.sqrt(dx * dx + dy * dy + (Z_SLOW * dz) ** 2)
            if dist <= 1e-9:
                idx, cnt = idx + 1, 0
                continue
            s = min(1.0, speed / dist)
            return (dx * s, dy * s, dz * s, ph.grip), idx, cnt, dist
        if cnt >= ph.steps:
            idx, cnt = idx + 1, 0
            continue
        return (0.0, 0.0, 0.0, ph.grip), idx, cnt + 1, 0.0
    return (0.0, 0.0, 0.0, -1.0), idx, cnt, 0.0


# ------------------------------------------------------------------------------------------------ world
class _World:
    """Gripper and object physics, with the hooks that inject each failure kind."""

    def __init__(self, scene: Scene, home_z: float):
        self.pos = [scene.home[0], scene.home[1], home_z]
        self.width = W_OPEN
        self.obj = [[float(x), float(y), 0.0] for x, y in scene.objects]
        self.vel: dict[int, list[float]] = {}  # sliding objects: (vx, vy)
        self.held: int | None = None
        self.stalled = False
        self.suppress_grasp = False  # missed grasp: the next grasp does not catch the object
        self.events: list[str] = []  # failure events that happened during the last step

    def step(self, a: np.ndarray) -> None:
        self.events = []
        if not self.stalled:
            self.pos[0] = min(max(self.pos[0] + float(a[0]), 0.02), 0.98)
            self.pos[1] = min(max(self.pos[1] + float(a[1]), 0.02), 0.98)
            self.pos[2] = min(max(self.pos[2] + float(a[2]), 0.0), 0.6)
            self._fingers(float(a[3]))
        if self.held is not None:
            o = self.obj[self.held]
            o[0], o[1], o[2] = self.pos[0], self.pos[1], max(self.pos[2] - 0.015, 0.0)
        for j, o in enumerate(self.obj):
            if j != self.held and o[2] > 0.0:
                o[2] = max(o[2] - 0.06, 0.0)  # released objects fall to the table
        for j in list(self.vel):
            v = self.vel[j]
            o = self.obj[j]
            o[0] = min(max(o[0] + v[0], OBJ_R), 1 - OBJ_R)
            o[1] = min(max(o[1] + v[1], OBJ_R), 1 - OBJ_R)
            v[0] *= 0.85
            v[1] *= 0.85
            if math.hypot(v[0], v[1]) < 1e-3:
                del self.vel[j]

    def _fingers(self, g: float) -> None:
        if g > 0:
            new = max(self.width - W_RATE, OBJ_W if self.held is not None else 0.0)
            if self.held is None and self.width > OBJ_W >= new:
                j = self._graspable()
                if j is not None:
                    if self.suppress_grasp:
                        self.suppress_grasp = False
                        self.events.append("missed_grasp")  # fingers close on nothing: the object slips out
                    else:
                        self.held, new = j, OBJ_W
            self.width = new
        else:
            self.width = min(self.width + W_RATE, W_OPEN)
            if self.held is not None and self.width > OBJ_W:
                self.events.append("release")
                self.held = None

    def _graspable(self) -> int | None:
        if self.pos[2] > Z_LOW + 0.02:
            return None
        best, best_d = None, GRASP_TOL
        for j, o in enumerate(self.obj):
            d = math.hypot(o[0] - self.pos[0], o[1] - self.pos[1])
            if o[2] == 0.0 and d <= best_d:
                best, best_d = j, d
        return best

    def drop(self) -> None:
        """The held object falls out of the fingers; the fingers close on nothing."""
        self.held = None  # the fingers keep closing (gripper command +1) on nothing

    def slip(self, j: int, rng: np.random.Generator, pad: np.ndarray) -> None:
        """Object j starts sliding off its pad, pushed by nothing the actions did."""
        o = self.obj[j]
        v0 = rng.uniform(0.026, 0.034)
        travel = v0 / 0.15  # geometric series of the 0.85 per-step decay
        for angle in rng.permutation(16) * (2 * math.pi / 16):
            ex, ey = o[0] + math.cos(angle) * travel, o[1] + math.sin(angle) * travel
            inside_table = OBJ_R < ex < 1 - OBJ_R and OBJ_R < ey < 1 - OBJ_R
            off_pad = max(abs(ex - pad[0]), abs(ey - pad[1])) > PAD_H + 0.03
            if inside_table and off_pad:
                self.vel[j] = [math.cos(angle) * v0, math.sin(angle) * v0]
                return
        self.vel[j] = [(0.5 - o[0]) * 0.15 * 1.5, (0.5 - o[1]) * 0.15 * 1.5]  # towards the table centre


# ------------------------------------------------------------------------------------------------ episodes
@dataclass
class _Injection:
    """Which failure to inject into one episode, where, and its random parameters."""

    kind: str | None
    subgoal: int | None = None
    fraction: float = 0.5  # drop: fraction of the transport; stall: fraction of the nominal duration
    delay: int = 0  # slip: steps after the release
    stall_step: int | None = None


def _run(
    scene: Scene,
    style: PolicyStyle,
    plan: list[Phase],
    inj: _Injection,
    rng: np.random.Generator,
    max_calls: int,
) -> dict[str, Any]:
    """Run the policy in the world for one episode; per-call chunks, states, features, object poses, onset."""
    world = _World(scene, style.z_travel)
    faults = _FaultState(inj)
    idx = cnt = 0
    step = 0
    chunks, states, feats, objs = [], [], [], []
    n_sub = len(scene.order)
    for call in range(max_calls):
        if idx >= len(plan):
            break
        states.append((*world.pos, world.width))
        objs.append([tuple(o) for o in world.obj])
        feats.append(_policy_features(plan[idx], n_sub, call))
        chunk, phases, commit = _plan_chunk(plan, idx, cnt, tuple(world.pos), style, rng)
        chunks.append(chunk)
        for k in range(EXEC_HORIZON):
            ph = phases[k]  # the phase in which this step's action was planned
            faults.before_step(world, ph, step, scene, rng)
            world.step(chunk[k])
            faults.after_step(world, ph, step)
            step += 1
        idx, cnt = commit
    return {
        "chunks": np.stack(chunks),
        "states": np.asarray(states, np.float32),
        "features": np.stack(feats),
        "objects": np.asarray(objs, np.float32),
        "final_objects": np.asarray(world.obj),
        "held": world.held,
        "onset_step": faults.onset_step,
        "last_release": faults.last_release,
        "steps": step,
    }


def _plan_chunk(
    plan: list[Phase], idx: int, cnt: int, pos: tuple[float, float, float], style: PolicyStyle, rng: np.random.Generator
) -> tuple[np.ndarray, list[Phase], tuple[int, int]]:
    """One noisy action chunk (CHUNK_LEN, ACTION_DIM) from pose `pos`, the phase each action was planned in,
    and the plan position (idx, cnt) after the executed EXEC_HORIZON steps."""
    # Plan a chunk from the current pose with the policy's own noise-free model of its motion. Like a
    # chunking policy, it commits to the plan progress of the executed steps (it does not re-check
    # arrival) and corrects the pose error only through the next chunk, which starts from the real pose.
    p_idx, p_cnt, p_pos = idx, cnt, pos
    chunk = np.empty((CHUNK_LEN, ACTION_DIM), np.float64)
    phases, dists, commit = [], [], (idx, cnt)
    for k in range(CHUNK_LEN):
        a, p_idx, p_cnt, dist = _policy_step(plan, p_idx, p_cnt, p_pos, style.speed)
        chunk[k] = a
        phases.append(plan[min(p_idx, len(plan) - 1)])
        dists.append(dist)
        p_pos = (p_pos[0] + a[0], p_pos[1] + a[1], p_pos[2] + a[2])
        if k == EXEC_HORIZON - 1:
            commit = (p_idx, p_cnt)
    # Smooth noise, proportional to the step length and fading within NOISE_FADE of a waypoint, so
    # grasps and placements stay accurate while the trajectories between them vary.
    eps = rng.standard_normal((CHUNK_LEN, 3))
    for k in range(1, CHUNK_LEN):
        eps[k] = 0.7 * eps[k - 1] + 0.71 * eps[k]
    step_len = np.linalg.norm(chunk[:, :3], axis=1)
    fade = np.minimum(1.0, np.asarray(dists) / NOISE_FADE)
    chunk[:, :3] += eps * (style.noise * step_len * fade)[:, None] * NOISE_AXES
    return chunk.astype(np.float32), phases, commit


@dataclass
class _FaultState:
    """The injected failure of one episode as it unfolds: when it began (onset) and what is pending."""

    inj: _Injection
    onset_step: int | None = None
    drop_at: float | None = None
    slip_at: int | None = None
    last_release: int | None = None

    def before_step(self, world: _World, ph: Phase, step: int, scene: Scene, rng: np.random.Generator) -> None:
        """Arm or trigger the injected failure before executing env step `step` (planned in phase `ph`)."""
        inj = self.inj
        if (
            inj.kind == "missed_grasp"
            and ph.subgoal == inj.subgoal
            and ph.ptype == P_DESCEND
            and self.onset_step is None
        ):
            world.suppress_grasp = True
        if inj.kind == "wrong_target" and ph.subgoal == inj.subgoal and ph.ptype == P_TRANSPORT:
            self.onset_step = step if self.onset_step is None else self.onset_step
        if inj.kind == "drop_transport" and ph.subgoal == inj.subgoal and ph.ptype == P_TRANSPORT:
            tx, ty = ph.target[0], ph.target[1]  # type: ignore[index]
            remaining = math.hypot(tx - world.pos[0], ty - world.pos[1])
            if self.drop_at is None:
                # drop somewhere along the way but clearly outside the pad (objects start >= 0.2 away)
                self.drop_at = DROP_CLEAR + (1 - inj.fraction) * max(remaining - DROP_CLEAR - 0.02, 0.0)
            if self.onset_step is None and world.held is not None and remaining <= self.drop_at:
                world.drop()
                self.onset_step = step
        if inj.kind == "stall" and step == inj.stall_step:
            world.stalled = True
            self.onset_step = step
        if self.slip_at is not None and step == self.slip_at:
            world.slip(scene.order[inj.subgoal], rng, scene.pads[scene.order[inj.subgoal]])  # type: ignore[index]
            self.onset_step = step
            self.slip_at = None

    def after_step(self, world: _World, ph: Phase, step: int) -> None:
        """Record what env step `step` caused: a missed grasp (onset), a release (a later slip is scheduled)."""
        if "missed_grasp" in world.events and self.onset_step is None:
            self.onset_step = step
        if "release" in world.events:
            self.last_release = step
            if self.inj.kind == "slip_after_place" and ph.subgoal == self.inj.subgoal and self.onset_step is None:
                self.slip_at = step + 1 + self.inj.delay


def _policy_features(ph: Phase, n_sub: int, call: int) -> np.ndarray:
    f = np.zeros(POLICY_DIM, np.float32)
    f[ph.ptype] = 1.0
    f[10] = ph.subgoal / n_sub
    if ph.target is not None:
        f[11:14] = ph.target
    f[14] = ph.grip
    f[15] = call / 100.0
    return f


def _placed(scene: Scene, final: np.ndarray, held: int | None) -> bool:
    """Success test: every object rests inside its own pad."""
    for j in range(len(scene.order)):
        x, y, z = final[j]
        if j == held or z > 1e-6 or max(abs(x - scene.pads[j][0]), abs(y - scene.pads[j][1])) > PAD_H:
            return False
    return True


def simulate_rollout(index: int, seed: int) -> Rollout:
    """Simulate episode `index` of data set `seed` without images (deterministic in (seed, index))."""
    rng = np.random.default_rng([seed, index])
    task = TASKS[int(rng.integers(len(TASKS)))]
    policy = sorted(POLICIES)[int(rng.integers(len(POLICIES)))]
    style = POLICIES[policy]
    scene = _make_scene(task, rng)
    n_sub = len(scene.order)
    fails = rng.random() < 0.5
    kind = FAILURE_KINDS[int(rng.integers(len(FAILURE_KINDS)))] if fails else None
    inj = _Injection(
        kind=kind,
        subgoal=int(rng.integers(n_sub)) if fails else None,
        fraction=float(rng.uniform(0.3, 0.7)),
        delay=int(rng.integers(0, 5)),
    )
    plan = _make_plan(scene, style, rng, inj.subgoal if kind == "wrong_target" else None)
    budget_factor = float(rng.uniform(1.0, 1.25))
    max_calls = MAX_CALLS
    if kind == "stall":
        # The arm stops responding; the blind policy keeps commanding until a time budget runs out. The budget
        # is drawn around the nominal duration of this task (a dry run with its own noise), so stalled rollouts
        # are not conspicuously long.
        nominal = _run(scene, style, plan, _Injection(None), np.random.default_rng([seed, index, 1]), MAX_CALLS)
        inj.stall_step = int(inj.fraction * (nominal["last_release"] or nominal["steps"]))
        inj.stall_step = max(inj.stall_step, 2 * EXEC_HORIZON)
        max_calls = min(
            MAX_CALLS,
            max(math.ceil(nominal["steps"] / EXEC_HORIZON * budget_factor), inj.stall_step // EXEC_HORIZON + 4),
        )
    out = _run(scene, style, plan, inj, rng, max_calls)
    label = 0 if _placed(scene, out["final_objects"], out["held"]) else 1
    onset = None if out["onset_step"] is None or label == 0 else out["onset_step"] // EXEC_HORIZON
    episode_id = f"ep{index:05d}"
    return Rollout(
        episode_id=episode_id,
        task=task,
        policy=policy,
        label=label,
        failure_kind=kind,
        failed_subgoal=inj.subgoal,
        failure_onset=onset,
        chunks=out["chunks"],
        states=out["states"],
        policy_features=out["features"],
        objects=out["objects"],
        scene=scene,
        extra={
            "generator": GENERATOR,
            "seed": int(seed),
            "failure_kind": kind,
            "failed_subgoal": inj.subgoal,
            "num_subgoals": n_sub,
        },
    )


def simulate_rollouts(num_episodes: int, seed: int) -> Iterator[Rollout]:
    """Rollouts 0..num_episodes-1 of data set `seed`, without images (the fast path for statistics)."""
    for i in range(num_episodes):
        yield simulate_rollout(i, seed)


# ------------------------------------------------------------------------------------------------ rendering
def _clip01(x: np.ndarray) -> np.ndarray:
    """In-place clip to [0, 1] (np.clip's Python overhead dominates on these tiny boxes)."""
    return np.minimum(np.maximum(x, 0.0, out=x), 1.0, out=x)


class _Canvas:
    """Anti-aliased drawing of discs, squares and soft shadows into a float image, box by box."""

    def __init__(self, size: int):
        self.size = size
        self.centres = np.arange(size, dtype=np.float32) + 0.5

    def _box(self, cx: float, cy: float, rx: float, ry: float) -> tuple[slice, slice, np.ndarray, np.ndarray] | None:
        s = self.size
        x0, x1 = max(int(cx - rx - 1), 0), min(int(cx + rx + 2), s)
        y0, y1 = max(int(cy - ry - 1), 0), min(int(cy + ry + 2), s)
        if x0 >= x1 or y0 >= y1:
            return None
        return slice(y0, y1), slice(x0, x1), self.centres[x0:x1][None, :] - cx, self.centres[y0:y1][:, None] - cy

    def disc(self, img: np.ndarray, cx: float, cy: float, r: float, colour: np.ndarray, alpha: float = 1.0) -> None:
        box = self._box(cx, cy, r, r)
        if box is None:
            return
        ys, xs, dx, dy = box
        a = _clip01(r + 0.5 - np.sqrt(dx * dx + dy * dy)) * alpha
        region = img[ys, xs]
        region += a[..., None] * (colour - region)

    def rect(
        self, img: np.ndarray, cx: float, cy: float, hx: float, hy: float, colour: np.ndarray, alpha: float = 1.0
    ) -> None:
        box = self._box(cx, cy, hx, hy)
        if box is None:
            return
        ys, xs, dx, dy = box
        a = _clip01(hy + 0.5 - np.abs(dy)) * (_clip01(hx + 0.5 - np.abs(dx)) * alpha)  # separable: 1-D factors
        region = img[ys, xs]
        region += a[..., None] * (colour - region)

    def shadow(self, img: np.ndarray, cx: float, cy: float, r: float, strength: float) -> None:
        box = self._box(cx, cy, r + 1.5, r + 1.5)
        if box is None:
            return
        ys, xs, dx, dy = box
        a = _clip01((r - np.sqrt(dx * dx + dy * dy)) / 2.0 + 0.5) * strength
        img[ys, xs] *= 1.0 - a[..., None]


def _background(scene: Scene, size: int, canvas: _Canvas) -> np.ndarray:
    c = canvas.centres / size
    table = np.array((206, 196, 176), np.float32) + scene.table_tint
    img = np.empty((size, size, 3), np.float32)
    img[:] = table
    img += (10.0 * (c[:, None] - 0.5))[..., None]  # soft light gradient, top to bottom
    n = len(scene.order)
    for j, (px, py) in enumerate(scene.pads):
        colour = scene.colours[j] if j < n else SPARE_COLOUR
        half = PAD_H * size
        canvas.rect(img, px * size, py * size, half, half, colour, alpha=0.85)
        canvas.rect(img, px * size, py * size, half - max(1.2, size / 48), half - max(1.2, size / 48), table, 0.75)
    return img


def _draw_object(
    canvas: _Canvas, img: np.ndarray, x: float, y: float, r: float, shape: str, colour: np.ndarray
) -> None:
    rim = colour * 0.6
    edge = max(0.8, r * 0.18)
    if shape == "disc":
        canvas.disc(img, x, y, r, rim)
        canvas.disc(img, x, y, r - edge, colour)
    else:
        canvas.rect(img, x, y, r * 0.9, r * 0.9, rim)
        canvas.rect(img, x, y, r * 0.9 - edge, r * 0.9 - edge, colour)


def render_frames(rollout: Rollout, size: int = 64) -> np.ndarray:
    """Top-down RGB frames at each call: Rollout -> uint8 (T, size, size, 3)."""
    canvas = _Canvas(size)
    scene = rollout.scene
    base = _background(scene, size, canvas)
    frames = np.empty((rollout.num_calls, size, size, 3), np.uint8)
    S = float(size)
    layer_key, layer = None, base
    for t in range(rollout.num_calls):
        gx, gy, gz, gw = (float(v) for v in rollout.states[t])
        objects = rollout.objects[t]
        resting = tuple((j, float(o[0]), float(o[1])) for j, o in enumerate(objects) if o[2] <= 1e-6)
        if resting != layer_key:
            # objects on the table rarely move: draw them once into a layer and reuse it while they rest
            layer_key, layer = resting, base.copy()
            for j, ox, oy in resting:
                _draw_object(canvas, layer, ox * S, oy * S, OBJ_R * S, scene.shapes[j], scene.colours[j])
        img = layer.copy()
        lifted = [(float(o[2]), j) for j, o in enumerate(objects) if o[2] > 1e-6]
        # the light comes from the upper left: shadows move right and down with height
        for oz, j in lifted:
            ox, oy = rollout.objects[t][j][:2]
            canvas.shadow(img, (ox + 0.35 * oz) * S, (oy + 0.35 * oz) * S, OBJ_R * S, 0.35)
        canvas.shadow(img, (gx + 0.35 * gz) * S, (gy + 0.35 * gz) * S, 0.05 * S, 0.3)
        for oz, j in sorted(lifted):
            ox, oy = rollout.objects[t][j][:2]
            _draw_object(canvas, img, ox * S, oy * S, OBJ_R * S * (1 + 1.5 * oz), scene.shapes[j], scene.colours[j])
        scale = 1.0 + 1.5 * gz  # nearer the camera looks bigger
        half_gap = gw / 2 * S * scale
        fx, fy = 0.013 * S * scale, 0.04 * S * scale
        for side in (-1.0, 1.0):
            canvas.rect(img, gx * S + side * (half_gap + fx), gy * S, fx, fy, FINGER_COLOUR)
        canvas.rect(img, gx * S, gy * S - fy - 0.008 * S * scale, half_gap + 2 * fx, 0.011 * S * scale, BRIDGE_COLOUR)
        np.clip(img, 0, 255, out=img)
        frames[t] = (img + 0.5).astype(np.uint8)
    return frames


# ------------------------------------------------------------------------------------------------ public API
def rollout_to_episode(rollout: Rollout, size: int = 64) -> Episode:
    """Render a simulated rollout into an Episode."""
    return Episode(
        episode_id=rollout.episode_id,
        label=rollout.label,
        task=rollout.task,
        policy=rollout.policy,
        exec_horizon=EXEC_HORIZON,
        frames=render_frames(rollout, size),
        chunks=rollout.chunks,
        states=rollout.states,
        policy_features=rollout.policy_features,
        failure_onset=rollout.failure_onset,
        extra=dict(rollout.extra),
    )


def generate_episodes(num_episodes: int, seed: int, size: int = 64) -> Iterator[Episode]:
    """Episodes 0..num_episodes-1 of the synthetic data set `seed` at `size` x `size` pixels (deterministic)."""
    if size < 16:
        raise ConfigError(f"size: expected at least 16 pixels so objects stay visible, found {size}")
    for rollout in simulate_rollouts(num_episodes, seed):
        yield rollout_to_episode(rollout, size)


def write_synthetic(
    out_dir: str | os.PathLike,
    num_episodes: int,
    seed: int,
    size: int = 64,
    *,
    progress: bool = False,
    **writer_kwargs: Any,
) -> ShardIndex:
    """Generate the synthetic data set and write it as rollout shards (a tqdm bar if `progress`); returns the index."""
    # deferred: tqdm on first use; importing this module stays light (torch-free)
    from tqdm import tqdm

    writer_kwargs.setdefault("dataset", DATASET_NAME)
    episodes = tqdm(
        generate_episodes(num_episodes, seed, size), total=num_episodes, desc="synth", unit="episode",
        disable=not progress, leave=False,
    )  # fmt: skip
    return write_rollout_shards(episodes, out_dir, **writer_kwargs)
