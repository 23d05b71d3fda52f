"""The scripted expert: a waypoint state machine over the task's subgoals, planned in chunks through IK control.

Every call it reads the simulator state (closed loop at call rate): where the current object is, whether
the fingers hold it, whether the last placement holds. Between calls it follows its own noise-free model
of its motion (the commanded EEF target moves exactly by each delta), like a chunking policy. It retries a
failed grasp or placement (at most MAX_RETRIES times per episode) but never repairs a subgoal it has
completed, never takes a cube out of a bin and never stands a toppled bar up again: those states are
where the goal becomes unreachable. A subgoal it cannot do is skipped and it goes on with the next one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from foresight_pl.data.sim.engine import HOME, World
from foresight_pl.data.sim.tasks import Scene, Task

# phases of one pick-and-place
ABOVE, DOWN, WAIT_G, CLOSE, LIFT, CARRY, LOWER, WAIT_R, OPEN, RETREAT, HOME_P, IDLE, DONE = range(13)
PHASE_NAMES = ("above", "down", "wait_grasp", "close", "lift", "carry", "lower", "wait_release", "open",
               "retreat", "home", "idle", "done")  # fmt: skip
GRIP = {ABOVE: -1, DOWN: -1, WAIT_G: -1, CLOSE: 1, LIFT: 1, CARRY: 1, LOWER: 1, WAIT_R: 1, OPEN: -1, RETREAT: -1}
HOLD_STEPS = {WAIT_G: 2, CLOSE: 6, WAIT_R: 2, OPEN: 4, IDLE: 3}
FAST, SLOW = 0.03, 0.015  # m per action: travel, and the final approach to a grasp or release
YAW_RATE = 0.12  # rad per action (7-D actions)
MAX_RETRIES = 3
POLICY_DIM = 16
KNOCK = 50  # phase id of the knock sweep a perturbation inserts (see perturb.py)


@dataclass
class ExpertState:
    """Everything the expert remembers between calls (copied into counterfactual runs)."""

    sub: int = 0  # current subgoal
    phase: int = ABOVE
    count: int = 0  # steps spent in a hold phase
    retries: int = 0
    check: int | None = None  # subgoal whose placement is checked at the next call
    grasp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    place: tuple[float, float, float] = (0.0, 0.0, 0.0)
    knock: tuple[tuple[float, float, float], ...] = ()  # remaining knock waypoints (perturbation)

    @property
    def done(self) -> bool:
        return self.phase == DONE


class Expert:
    """Plans action chunks of `chunk_len` steps; `subgoals` is what it believes the order is."""

    def __init__(self, task: Task, scene: Scene, subgoals: list[tuple[int, int]], orient: bool = False):
        self.task, self.scene, self.subgoals, self.orient = task, scene, list(subgoals), orient
        self.grasp_bias: dict[int, np.ndarray] = {}  # subgoal -> xy offset of the grasp (perturbation)

    def action_dim(self) -> int:
        return 7 if self.orient else 4

    # ------------------------------------------------------------------ feedback at a call
    def observe(self, world: World, st: ExpertState) -> ExpertState:
        """Update the plan from the simulator state at a call (retry, skip, refresh targets)."""
        st = replace(st)
        if st.check is not None:  # the placement finished during the last call: does it hold?
            k, st.check = st.check, None
            if not self.task.satisfied(world, self.scene, self.subgoals, k):
                st = self._retry(st, k)
        for _ in range(len(self.subgoals) + 2):  # a retry or a skip re-runs the checks for the new subgoal
            if st.phase in (HOME_P, IDLE, DONE) or st.knock:
                return st
            obj = self.subgoals[st.sub][0]
            body = self.scene.bodies[obj]
            if st.phase in (LIFT, CARRY, LOWER, WAIT_R) and world.held() != body:
                st = self._retry(st, st.sub)  # missed or lost the object
                continue
            if st.phase in (ABOVE, DOWN):
                if not self.task.pickable(world, self.scene, obj):
                    st = self._skip(st)  # out of reach, tipped over, in a bin, on another object
                    continue
                g, yaw = self.task.grasp_point(world, self.scene, obj)
                if st.sub in self.grasp_bias:
                    g[:2] += self.grasp_bias[st.sub]
                if st.phase == DOWN and math.dist(g[:2], st.grasp[:2]) > 0.01:
                    st.phase = ABOVE  # the object is not where the descent aims: approach it again from above
                st.grasp, st.yaw = tuple(float(v) for v in g), yaw
            if st.phase in (CARRY, LOWER):
                st.place = self._place(world, st.sub, body)
            return st
        return st

    def _place(self, world: World, k: int, body: int | None) -> tuple[float, float, float]:
        """EEF target of the release: the object's goal centre plus where the object sits in the hand."""
        goal = self.task.place_point(world, self.scene, self.subgoals, k)
        if body is not None and world.held() == body:
            hand = np.array(world.eef_pose()[0]) - world.body_pose(body)[0]
        else:  # not yet carrying: where a centred grasp would put it
            obj = self.subgoals[k][0]
            hand = np.array((0.0, 0.0, self.task.grasp_z - self.task.half_z(self.scene, obj)))
        return tuple(float(v) for v in goal + hand)

    def _retry(self, st: ExpertState, k: int) -> ExpertState:
        """Redo subgoal k from the approach; with no retries left, leave it and go on."""
        if st.retries >= MAX_RETRIES:
            return self._skip(st) if k == st.sub else st
        return replace(st, sub=k, phase=ABOVE, count=0, retries=st.retries + 1, knock=())

    def _skip(self, st: ExpertState) -> ExpertState:
        """Leave the current subgoal undone and go on with the next (or home after the last), as a policy
        that does not notice would: failed episodes are then about as long as successful ones."""
        if st.sub + 1 < len(self.subgoals):
            return replace(st, sub=st.sub + 1, phase=ABOVE, count=0, knock=())
        return replace(st, phase=HOME_P, count=0, knock=())

    # ------------------------------------------------------------------ planning
    def _waypoint(self, st: ExpertState) -> tuple[float, float, float] | None:
        gx, gy, gz = st.grasp
        px, py, pz = st.place
        tz = max(self.task.travel_z, pz + 0.1)
        return {
            ABOVE: (gx, gy, gz + 0.1),
            DOWN: (gx, gy, gz),
            LIFT: (gx, gy, tz),
            CARRY: (px, py, tz),
            LOWER: (px, py, pz),
            RETREAT: (px, py, tz),
            HOME_P: tuple(HOME),
        }.get(st.phase)

    def step(self, st: ExpertState, pos: np.ndarray, yaw: float, world: World | None) -> tuple[np.ndarray, ExpertState]:
        """One action from the model pose (pos, yaw): -> (action (A,), state after it). May read `world` for targets."""
        a = np.zeros(self.action_dim(), np.float64)
        for _ in range(16):  # phase transitions that take no action
            if st.knock:
                target = np.array(st.knock[0])
                d = target - pos
                dist = float(np.linalg.norm(d))
                if dist < 1e-6:
                    st = replace(st, knock=st.knock[1:])
                    continue
                a[:3] = d * min(1.0, FAST / dist)
                a[-1] = 1.0
                return a, st
            if st.phase == DONE:
                a[-1] = -1.0
                return a, st
            if st.phase in HOLD_STEPS:
                if st.count >= HOLD_STEPS[st.phase]:
                    st = self._advance(st, world)
                    continue
                a[-1] = GRIP.get(st.phase, -1)
                return a, replace(st, count=st.count + 1)
            wp = self._waypoint(st)
            d = np.array(wp) - pos
            dist = float(np.linalg.norm(d))
            if dist < 1e-6:
                st = self._advance(st, world)
                continue
            speed = SLOW if st.phase in (DOWN, LOWER) else FAST
            a[:3] = d * min(1.0, speed / dist)
            if self.orient and st.phase in (ABOVE, DOWN):
                a[5] = float(np.clip(st.yaw - yaw, -YAW_RATE, YAW_RATE))
            a[-1] = GRIP.get(st.phase, -1)
            return a, st
        raise RuntimeError("expert: phase loop did not settle")  # pragma: no cover - a bug in the state machine

    def _advance(self, st: ExpertState, world: World | None) -> ExpertState:
        n = len(self.subgoals)
        if st.phase == RETREAT:
            if st.sub + 1 < n:
                nxt = replace(st, sub=st.sub + 1, phase=ABOVE, count=0, check=st.sub)
                if world is not None:  # plan the next approach from the object's pose now
                    obj = self.subgoals[nxt.sub][0]
                    g, yaw = self.task.grasp_point(world, self.scene, obj)
                    if nxt.sub in self.grasp_bias:
                        g[:2] += self.grasp_bias[nxt.sub]
                    nxt.grasp, nxt.yaw = tuple(float(v) for v in g), yaw
                return nxt
            return replace(st, phase=HOME_P, count=0, check=st.sub)
        if st.phase == LIFT and world is not None:
            st = replace(st, place=self._place(world, st.sub, None))
        if st.phase == HOME_P:
            return replace(st, phase=IDLE, count=0)
        if st.phase == IDLE:
            return replace(st, phase=DONE, count=0)
        return replace(st, phase=st.phase + 1, count=0)

    def plan(
        self, world: World, st: ExpertState, chunk_len: int, exec_horizon: int
    ) -> tuple[np.ndarray, ExpertState, list[ExpertState], np.ndarray]:
        """Chunk (Hc, A) from the commanded pose; state after exec_horizon steps; per-step states; poses (Hc, 3)."""
        pos = world.target.copy()
        yaw = world.target_yaw
        chunk = np.zeros((chunk_len, self.action_dim()), np.float64)
        states = []
        poses = np.zeros((chunk_len, 3))
        commit = st
        for k in range(chunk_len):
            states.append(st)
            poses[k] = pos
            a, st = self.step(st, pos, yaw, world)
            chunk[k] = a
            pos = pos + a[:3]
            if self.orient:
                yaw += a[5]
            if k == exec_horizon - 1:
                commit = st
        return chunk, commit, states, poses

    def features(self, st: ExpertState, call: int) -> np.ndarray:
        """The expert's internal state as a policy embedding: phase one-hot (13), subgoal, retries, call -> (16,)."""
        f = np.zeros(POLICY_DIM, np.float32)
        f[min(st.phase, DONE)] = 1.0
        f[13] = st.sub / max(len(self.subgoals), 1)
        f[14] = st.retries / MAX_RETRIES
        f[15] = call / 100.0
        return f


def knock_sweep(
    world: World, scene: Scene, obj: int, rng: np.random.Generator
) -> tuple[tuple[float, float, float], ...]:
    """Waypoints of a sideways sweep through a placed object at its mid height (the knock perturbation)."""
    pos, _ = world.body_pose(scene.bodies[obj])
    ang = float(rng.uniform(0, 2 * math.pi))
    d = np.array((math.cos(ang), math.sin(ang), 0.0))
    z = max(float(pos[2]), 0.03)
    start = pos + 0.12 * d
    end = pos - 0.12 * d
    start[2] = end[2] = z
    above = start.copy()
    above[2] = z + 0.12
    return tuple(tuple(float(v) for v in p) for p in (above, start, end, end + np.array((0, 0, 0.12))))
