"""One simulated episode: the expert (plus its perturbation) in the world, a frame per call, label and onset.

The label is the task's goal predicate on the final simulator state (after the last call and 0.25 s of
settling). The true failure onset is found by counterfactuals: from the snapshot after call t, the
unperturbed expert runs on with the episode's remaining budget; onset = the first call t after which
it no longer reaches the goal (bisection over t, assuming that once lost the goal stays lost).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from foresight_pl.data.schema import Episode
from foresight_pl.data.sim.engine import FINGER_FORCE, FRICTION, STATE_DIM, World
from foresight_pl.data.sim.expert import Expert, ExpertState
from foresight_pl.data.sim.perturb import (
    TASK_KINDS,
    Levels,
    Perturbation,
    after_call,
    apply_to_chunk,
    before_step,
    believed_subgoals,
    sample,
)
from foresight_pl.data.sim.tasks import TASKS, Scene
from foresight_pl.errors import ConfigError

GENERATOR = "foresight-sim-v1"
POLICY = "scripted-ik"
SETTLE_STEPS = 60  # physics steps (0.25 s) before the goal predicate is read
START_SETTLE = 24  # physics steps for the objects to come to rest before the first call
CAMERAS = ("front", "side", "top")
ACTIONS = ("eef", "pose")
MIN_SIZE, MAX_SIZE = 16, 512


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulated data set (with the seed)."""

    task: str = "stack"
    n: int | None = None  # cubes / objects / bars (None = the task's default)
    size: int = 64
    camera: str = "front"
    action: str = "eef"  # eef: (dx, dy, dz, grip); pose: (dx, dy, dz, droll, dpitch, dyaw, grip)
    chunk_len: int = 8
    exec_horizon: int = 4
    max_calls: int | None = None  # time budget (None = 30 per subgoal + 15)
    wrist: bool = False
    levels: Levels = field(default_factory=Levels)
    kinds: tuple[str, ...] | None = None  # perturbation kinds to draw from (None = all of the task's)
    # Fixed-length rollouts, as robot evaluations that run every episode for the whole budget: a finished
    # expert holds still (gripper open) until call budget - 1 instead of ending the episode.
    run_to_budget: bool = False
    # The true failure onset by counterfactuals (a snapshot per call, a bisection per failure: about half the
    # simulation time of a failure). False: failures get no onset, the frames and labels stay the same (e.g.
    # rollouts that only pretrain a predictor, which reads neither).
    onsets: bool = True

    @property
    def num_objects(self) -> int:
        return TASKS[self.task].n_default if self.n is None else self.n

    @property
    def budget(self) -> int:
        return self.max_calls if self.max_calls is not None else 25 * self.num_objects + 15

    def check(self) -> SimConfig:
        """Raise ConfigError naming the bad field."""
        if self.task not in TASKS:
            raise ConfigError(f"sim task: expected one of {sorted(TASKS)}, found {self.task!r}")
        t = TASKS[self.task]
        if self.n is not None and not t.n_min <= self.n <= t.n_max:
            raise ConfigError(
                f"sim task {self.task!r}: number of objects expected {t.n_min}..{t.n_max}, found {self.n}"
            )
        if not MIN_SIZE <= self.size <= MAX_SIZE:
            raise ConfigError(f"sim image size: expected {MIN_SIZE}..{MAX_SIZE} pixels, found {self.size}")
        if self.camera not in CAMERAS:
            raise ConfigError(f"sim camera: expected one of {list(CAMERAS)}, found {self.camera!r}")
        if self.action not in ACTIONS:
            raise ConfigError(f"sim action space: expected one of {list(ACTIONS)}, found {self.action!r}")
        if not 1 <= self.exec_horizon <= self.chunk_len:
            raise ConfigError(
                f"sim chunks: expected 1 <= exec_horizon <= chunk_len, found {self.exec_horizon} and {self.chunk_len}"
            )
        if self.max_calls is not None and self.max_calls < 2:
            raise ConfigError(f"sim max_calls: expected at least 2, found {self.max_calls}")
        allowed = TASK_KINDS[self.task]
        if self.kinds is not None and (not self.kinds or any(k not in allowed for k in self.kinds)):
            raise ConfigError(
                f"sim perturbations for task {self.task!r}: expected some of {list(allowed)}, found {list(self.kinds)}"
            )
        if not 0.0 <= self.levels.prob <= 1.0:
            raise ConfigError(f"sim perturbation probability: expected 0..1, found {self.levels.prob}")
        return self

    def describe(self) -> dict[str, Any]:
        """JSON description (stored with the data set to make a resumed run check its settings)."""
        keys = ("task", "size", "camera", "action", "chunk_len", "exec_horizon", "wrist", "run_to_budget", "onsets")
        d = {k: getattr(self, k) for k in keys}
        d["n"] = self.num_objects
        d["max_calls"] = self.budget
        d["levels"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.levels.__dict__.items()}
        d["kinds"] = list(self.kinds or TASK_KINDS[self.task])
        return d


@dataclass
class SimResult:
    """One simulated episode before it becomes an Episode (plus facts for statistics)."""

    episode: Episode
    wrist: np.ndarray | None
    seconds: float
    counterfactuals: int


def _episode_rngs(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    # separate streams: the layout never depends on the perturbation settings
    return np.random.default_rng([seed, index, 0]), np.random.default_rng([seed, index, 1])


def _setup(world: World, cfg: SimConfig, seed: int, index: int) -> tuple[Scene, np.random.Generator]:
    rng_layout, rng_p = _episode_rngs(seed, index)
    task = TASKS[cfg.task]
    scene = task.layout(rng_layout, cfg.num_objects)
    world.reset()
    task.build(world, scene)
    world.settle(START_SETTLE)
    return scene, rng_p


def _run_calls(
    world: World,
    cfg: SimConfig,
    scene: Scene,
    expert: Expert,
    st: ExpertState,
    start: int,
    budget: int,
    p: Perturbation | None = None,
    rng: np.random.Generator | None = None,
    record: dict[str, list] | None = None,
    to_budget: bool = False,
    snapshots: bool = True,
) -> ExpertState:
    """Run calls start..budget-1 (or until the expert is done, unless `to_budget`); with `record`, keep frames,
    chunks and (with `snapshots`) a snapshot after every call."""
    for t in range(start, budget):
        if record is not None:
            record["frames"].append(world.render())
            if cfg.wrist:
                record["wrist"].append(world.render(wrist=True))
            record["states"].append(world.proprio())
        st = expert.observe(world, st)
        if record is not None:
            record["features"].append(expert.features(st, t))
        chunk, commit, states, poses = expert.plan(world, st, cfg.chunk_len, cfg.exec_horizon)
        if p is not None:
            chunk = apply_to_chunk(p, chunk, states, poses, cfg.exec_horizon, t, cfg.levels, rng, budget)
        for k in range(cfg.exec_horizon):
            if p is not None:
                before_step(p, world, scene, k, t)
            world.act(chunk[k])
        st = commit if p is None or not p.stalled else st  # a frozen call makes no progress
        if p is not None:
            p.stalled = False
            st = after_call(p, world, scene, st, expert.subgoals, t, rng)
        if record is not None:
            record["chunks"].append(chunk.astype(np.float32))
            if snapshots:
                record["snaps"].append((world.save(), replace(st)))
        if st.done and not to_budget:
            break
    return st


def _counterfactual(world: World, cfg: SimConfig, scene: Scene, snap, st: ExpertState, start: int, budget: int) -> bool:
    """Does the unperturbed expert reach the goal from a snapshot, within the remaining budget?"""
    world.restore(snap)
    for b in scene.bodies:  # no perturbation from here on (a slip's low friction and force end)
        world.c.changeDynamics(b, -1, lateralFriction=FRICTION)
    world.finger_force = FINGER_FORCE
    expert = Expert(TASKS[cfg.task], scene, scene.subgoals, orient=cfg.action == "pose")
    _run_calls(world, cfg, scene, expert, replace(st, knock=()), start, budget)
    world.settle(SETTLE_STEPS)
    return TASKS[cfg.task].success(world, scene)


def simulate_episode(world: World, cfg: SimConfig, seed: int, index: int) -> SimResult:
    """Episode `index` of data set (`cfg`, `seed`): deterministic in (cfg, seed, index)."""
    t0 = time.perf_counter()
    task = TASKS[cfg.task]
    budget = cfg.budget
    scene, rng_p = _setup(world, cfg, seed, index)
    p = sample(cfg.task, len(scene.subgoals), cfg.levels, rng_p, cfg.kinds)
    believed = believed_subgoals(p, scene.subgoals, cfg.task)
    expert = Expert(task, scene, believed, orient=cfg.action == "pose")
    if p.kind == "grasp_offset":
        expert.grasp_bias[p.sub] = np.array(p.offset)
    rec: dict[str, list] = {k: [] for k in ("frames", "wrist", "states", "features", "chunks", "snaps")}
    # Counterfactuals stop when their expert is done: holding still afterwards cannot change the outcome.
    _run_calls(
        world, cfg, scene, expert, ExpertState(), 0, budget, p, rng_p, rec, to_budget=cfg.run_to_budget,
        snapshots=cfg.onsets,
    )  # fmt: skip
    world.settle(SETTLE_STEPS)
    success = task.success(world, scene)
    label = 0 if success else 1
    final_objects = [
        [*(round(float(v), 4) for v in world.body_pose(b)[0]), round(world.tilt(b), 3)] for b in scene.bodies
    ]
    T = len(rec["chunks"])
    onset, n_cf = None, 0
    if label == 1 and cfg.onsets:
        # bisection on "the unperturbed expert still reaches the goal from after call t"; before the
        # perturbation first changed anything the run equals the unperturbed one
        lo = (p.first_call - 1) if p.first_call is not None else -1
        lo = min(max(lo, -1), T - 2)
        hi = T - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            snap, st = rec["snaps"][mid]
            n_cf += 1
            if _counterfactual(world, cfg, scene, snap, st, mid + 1, budget):
                lo = mid
            else:
                hi = mid
        onset = hi
    world.drop_snapshots([s for s, _ in rec["snaps"]])
    kind = None if label == 0 else (p.kind or "expert_error")
    extra = {
        "generator": GENERATOR,
        "seed": int(seed),
        "index": int(index),
        "num_objects": len(scene.subgoals),
        "order": [int(o) for o, _ in scene.subgoals],
        "perturbation": p.params(),
        "failure_kind": kind,
        "budget": int(budget),
        "perturbation_call": p.first_call,
        # final simulator state (after settling): x, y, z and tilt (rad) of every object, in object order
        "final_objects": final_objects,
        "targets": [[round(float(v), 4) for v in xy] for xy in scene.targets],
        "camera": cfg.camera,
        "action_space": cfg.action,
    }
    ep = Episode(
        episode_id=f"ep{index:05d}",
        label=label,
        task=cfg.task,
        policy=POLICY,
        exec_horizon=cfg.exec_horizon,
        frames=np.stack(rec["frames"]),
        chunks=np.stack(rec["chunks"]),
        states=np.stack(rec["states"]).astype(np.float32),
        policy_features=np.stack(rec["features"]),
        failure_onset=onset,
        extra=extra,
    )
    assert ep.states.shape[1] == STATE_DIM
    wrist = np.stack(rec["wrist"]) if cfg.wrist else None
    return SimResult(ep, wrist, time.perf_counter() - t0, n_cf)
