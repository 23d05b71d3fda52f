"""Perturbations: the only source of failures. Each episode gets at most one, drawn from the task's kinds.

Policy perturbations change what the expert outputs (its chunks): time-correlated action noise, a grasp
offset, a premature release, a knock sweep, a wrong order, a stall that runs the clock out (timeout).
`slip` changes the physics (the held object's friction drops). See docs/data.md for levels and onset definitions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from foresight_pl.data.sim.engine import FINGER_FORCE, FRICTION, World
from foresight_pl.data.sim.expert import CARRY, LOWER, ExpertState, knock_sweep
from foresight_pl.data.sim.tasks import Scene

KINDS = ("action_noise", "grasp_offset", "premature_release", "slip", "knock", "wrong_order", "timeout")
TASK_KINDS = {
    "stack": KINDS,
    "bins": ("action_noise", "grasp_offset", "premature_release", "slip", "wrong_order", "timeout"),
    "upright": ("action_noise", "grasp_offset", "premature_release", "slip", "knock", "timeout"),
}


@dataclass(frozen=True)
class Levels:
    """Perturbation levels (the defaults give 35-65 % failures per task; docs/data.md)."""

    prob: float = 0.6  # share of episodes that get a perturbation
    noise_sigma: tuple[float, float] = (0.008, 0.014)  # m per action, stationary std of the OU noise
    noise_rho: float = 0.9  # per-action correlation of the noise
    grasp_offset: tuple[float, float] = (0.028, 0.042)  # m, horizontal offset of one grasp
    release_at: tuple[float, float] = (0.15, 0.95)  # fraction of the carry after which the fingers open
    slip_friction: float = 0.3  # lateral friction of the slipping object ...
    slip_force: float = 0.5  # ... and the finger force (N) while it slips: 2 x 0.5 x 0.45 N < its weight
    stall_start: tuple[float, float] = (0.05, 0.6)  # the policy freezes at this fraction of the budget ...
    stall_length: tuple[float, float] = (0.3, 0.7)  # ... for this fraction of the budget (then times out or not)


@dataclass
class Perturbation:
    """One episode's perturbation and its runtime state."""

    kind: str | None
    sub: int = 0  # the subgoal it hits
    sigma: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    fraction: float = 0.5
    stall: tuple[float, float] = (0.0, 0.0)  # timeout: start and length as fractions of the budget
    first_call: int | None = None  # the first call whose execution it changed
    fired: bool = False
    carry_start: float | None = None
    noise: np.ndarray = field(default_factory=lambda: np.zeros(3))
    slipped_body: int | None = None
    fire_step: int = -1  # executed step of first_call at which a release / slip fires
    slip_friction: float = 0.3
    slip_force: float = 0.5
    stalled: bool = False  # the current call is frozen (timeout): the expert does not advance

    def params(self) -> dict:
        """JSON description for the episode's meta."""
        d: dict = {"kind": self.kind}
        if self.kind in ("grasp_offset", "premature_release", "slip", "knock", "wrong_order"):
            d["subgoal"] = self.sub
        if self.kind == "action_noise":
            d["sigma"] = round(self.sigma, 5)
        if self.kind == "grasp_offset":
            d["offset"] = [round(float(v), 4) for v in self.offset]
        if self.kind in ("premature_release", "slip"):
            d["fraction"] = round(float(self.fraction), 3)
        if self.kind == "timeout":
            d["stall"] = [round(float(v), 3) for v in self.stall]
        return d


def sample(
    task: str, n_sub: int, levels: Levels, rng: np.random.Generator, kinds: tuple[str, ...] | None = None
) -> Perturbation:
    """Draw the perturbation of one episode (None kind with probability 1 - prob) from `kinds` (default all)."""
    u = rng.random(9)  # a fixed number of draws: levels never shift the random stream
    if u[0] >= levels.prob:
        return Perturbation(None)
    kinds = kinds or TASK_KINDS[task]
    kind = kinds[int(u[1] * len(kinds))]
    sub = int(u[2] * n_sub)
    if kind == "wrong_order":
        sub = min(sub, n_sub - 2)  # swaps subgoals sub and sub + 1
    ang = 2 * math.pi * u[4]
    mag = levels.grasp_offset[0] + u[3] * (levels.grasp_offset[1] - levels.grasp_offset[0])
    lerp = lambda lo_hi, x: lo_hi[0] + x * (lo_hi[1] - lo_hi[0])  # noqa: E731
    return Perturbation(
        kind,
        sub=sub,
        sigma=lerp(levels.noise_sigma, u[5]),
        offset=(mag * math.cos(ang), mag * math.sin(ang)),
        fraction=lerp(levels.release_at, u[6]),
        stall=(lerp(levels.stall_start, u[7]), lerp(levels.stall_length, u[8])),
        slip_friction=levels.slip_friction,
        slip_force=levels.slip_force,
    )


def believed_subgoals(p: Perturbation, subgoals: list[tuple[int, int]], task: str) -> list[tuple[int, int]]:
    """The subgoal list the perturbed expert follows (wrong_order swaps two)."""
    out = list(subgoals)
    if p.kind == "wrong_order":
        k = p.sub
        (o1, t1), (o2, t2) = out[k], out[k + 1]
        # stack: the two cubes swap levels; bins: the two cubes swap bins
        out[k], out[k + 1] = ((o2, t1), (o1, t2)) if task == "stack" else ((o1, t2), (o2, t1))
    return out


def apply_to_chunk(
    p: Perturbation,
    chunk: np.ndarray,
    states: list[ExpertState],
    poses: np.ndarray,
    exec_horizon: int,
    call: int,
    levels: Levels,
    rng: np.random.Generator,
    budget: int,
) -> np.ndarray:
    """The chunk the perturbed policy outputs: (Hc, A) -> (Hc, A). `budget` is the episode's call budget."""
    chunk = chunk.copy()
    if p.kind == "timeout":
        start = int(p.stall[0] * budget)
        if start <= call < start + max(1, int(p.stall[1] * budget)):
            chunk[:, :-1] = 0.0  # the policy freezes: no motion, the gripper keeps its command
            chunk[:, -1] = chunk[0, -1]
            p.first_call = start if p.first_call is None else p.first_call
            p.stalled = True
    if p.kind == "action_noise":
        rho, s = levels.noise_rho, p.sigma * math.sqrt(1 - levels.noise_rho**2)
        eps = rng.standard_normal((chunk.shape[0], 3))
        n = p.noise.copy()
        for k in range(chunk.shape[0]):
            n = rho * n + s * eps[k]
            chunk[k, :3] += n
            if k == exec_horizon - 1:
                p.noise = n  # the executed part carries on into the next chunk
        p.first_call = 0
    if p.kind in ("premature_release", "slip") and not p.fired:
        for k in range(exec_horizon):
            st = states[k]
            if st.sub != p.sub or st.phase not in (CARRY, LOWER):
                continue
            d = float(np.linalg.norm(np.array(st.place[:2]) - poses[k][:2]))
            if p.carry_start is None:
                p.carry_start = d
            if d <= (1 - p.fraction) * p.carry_start or st.phase == LOWER:
                p.fired = True
                p.first_call = call
                p.fire_step = k
                if p.kind == "premature_release":
                    chunk[k:, -1] = -1.0  # the policy opens its fingers for the rest of the chunk
                break
    return chunk


def before_step(p: Perturbation, world: World, scene: Scene, k: int, call: int) -> None:
    """Physics perturbations right before executed step k of a call (slip)."""
    if p.kind == "slip" and p.fired and p.first_call == call and k == p.fire_step:
        body = world.held()
        if body is not None:
            world.c.changeDynamics(body, -1, lateralFriction=p.slip_friction)
            world.finger_force = p.slip_force
            p.slipped_body = body


def after_call(
    p: Perturbation, world: World, scene: Scene, st: ExpertState, believed: list[tuple[int, int]], call: int,
    rng: np.random.Generator,
) -> ExpertState:  # fmt: skip
    """Perturbations that act at a call boundary: the knock sweep, restoring a slipped object's friction."""
    if p.slipped_body is not None and world.held() != p.slipped_body:
        world.c.changeDynamics(p.slipped_body, -1, lateralFriction=FRICTION)
        world.finger_force = FINGER_FORCE
        p.slipped_body = None
    if p.kind == "knock" and not p.fired and st.check == p.sub:
        p.fired = True
        p.first_call = call + 1
        st.knock = knock_sweep(world, scene, believed[p.sub][0], rng)
    if p.kind == "wrong_order" and p.first_call is None and st.sub == p.sub:
        p.first_call = call
    if p.kind == "grasp_offset" and p.first_call is None and st.sub == p.sub:
        p.first_call = call
    return st
