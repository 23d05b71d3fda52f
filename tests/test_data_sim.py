"""`foresight data sim`: PyBullet Franka rollouts — expert, perturbations, labels, onsets, determinism, CLI.

Small settings keep it fast: 16 px frames, two objects per task. Outcomes are checked against the final
object poses with geometry written out here (not the tasks' own predicates).
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the `sim` extra (pip install -e '.[sim]') is not installed")

from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.sim.engine import World
from foresight_pl.data.sim.generate import simulate_parts, write_sim
from foresight_pl.data.sim.perturb import Levels
from foresight_pl.data.sim.rollout import SimConfig, simulate_episode
from foresight_pl.data.sim.tasks import BAR_HALF, BIN_INNER, CUBE_H, PAD_HALF
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import ConfigError

SIZE = 16


def _cfg(task: str, prob: float = 0.0, kinds: tuple[str, ...] | None = None) -> SimConfig:
    return SimConfig(task=task, n=2, size=SIZE, levels=Levels(prob=prob), kinds=kinds).check()


def goal_holds(task: str, extra: dict) -> bool:
    """The goal, recomputed from the final poses [x, y, z, tilt] and targets in the episode's meta."""
    objs, targets, order = extra["final_objects"], extra["targets"], extra["order"]
    if task == "stack":  # cube order[i] sits at level i on the pad, each on the one below
        for level, j in enumerate(order):
            x, y, z, tilt = objs[j]
            ref = targets[0] if level == 0 else objs[order[level - 1]][:2]
            tol = PAD_HALF if level == 0 else 0.6 * CUBE_H
            if abs(z - (2 * level + 1) * CUBE_H) > 0.012 or tilt > 0.15 or max(abs(x - ref[0]), abs(y - ref[1])) > tol:
                return False
        return True
    if task == "bins":  # cube j inside bin j
        return all(max(abs(o[0] - t[0]), abs(o[1] - t[1])) < BIN_INNER for o, t in zip(objs, targets))
    # upright: bar j standing on pad j
    return all(
        max(abs(o[0] - t[0]), abs(o[1] - t[1])) < PAD_HALF and o[3] < 0.15 and abs(o[2] - BAR_HALF[2]) < 0.01
        for o, t in zip(objs, targets)
    )


_WORLD: list[World] = []


@functools.cache
def episode(task: str, seed: int, index: int, prob: float = 0.0, kind: str | None = None):
    """One simulated episode (cached: several tests read the same one), in one shared physics client."""
    if not _WORLD:
        _WORLD.append(World(SIZE))
    return simulate_episode(_WORLD[0], _cfg(task, prob, None if kind is None else (kind,)), seed, index).episode


@pytest.mark.parametrize("task", ["stack", "bins", "upright"])
def test_unperturbed_expert_succeeds(task):
    for index in (0, 1):
        ep = episode(task, 3, index)
        ep.validate()
        assert ep.label == 0 and ep.failure_onset is None and ep.extra["failure_kind"] is None
        assert goal_holds(task, ep.extra), ep.extra["final_objects"]
        assert ep.frames.shape[1:] == (SIZE, SIZE, 3) and ep.chunks.shape[1:] == (8, 4) and ep.states.shape[1] == 16
        assert 15 < ep.num_calls < ep.extra["budget"]  # multi-stage: dozens of calls, done before the budget


# (task, kind, episode index): under this perturbation this episode fails (found once; the data are deterministic)
FAILURES = [
    ("stack", "action_noise", 0),
    ("upright", "grasp_offset", 0),
    ("upright", "premature_release", 0),
    ("stack", "slip", 0),
    ("upright", "knock", 0),
    ("bins", "wrong_order", 0),
    ("bins", "timeout", 0),
]


@pytest.mark.parametrize(("task", "kind", "index"), FAILURES)
def test_each_failure_kind_happens_under_its_perturbation(task, kind, index):
    ep = episode(task, 0, index, 1.0, kind)
    ep.validate()
    assert ep.label == 1 and ep.extra["failure_kind"] == kind
    assert not goal_holds(task, ep.extra)  # the final state really misses the goal
    first = ep.extra["perturbation_call"]
    assert first is not None and first <= ep.failure_onset < ep.num_calls  # after the perturbation acts, in the episode
    clean = episode(task, 0, index, 0.0)  # the same scene without the perturbation succeeds
    assert clean.label == 0 and goal_holds(task, clean.extra)
    # before the perturbation acted the rollout is the unperturbed one, frame for frame
    assert np.array_equal(ep.frames[: first + 1], clean.frames[: first + 1])


def _release_calls(ep) -> list[int]:
    """Calls at which the executed gripper commands (+1 closes) first open after holding."""
    grip = ep.chunks[:, : ep.exec_horizon, -1]
    opening = [t for t in range(1, ep.num_calls) if grip[t - 1].max() > 0 and grip[t].min() < 0]
    return [t for t in opening if t - 1 not in opening]


def test_wrong_order_onset_is_when_the_wrong_cube_drops_into_a_bin():
    """Hand-checkable onset: the goal is lost once a cube is released over the wrong bin (it is never taken out)."""
    ep = episode("bins", 0, 0, 1.0, "wrong_order")
    releases = _release_calls(ep)
    k = ep.extra["perturbation"]["subgoal"]  # subgoals k and k+1 swap bins: the (k+1)-th release is the first wrong one
    assert abs(ep.failure_onset - releases[k]) <= 1, (ep.failure_onset, releases)


def test_timeout_onset_is_when_the_remaining_budget_no_longer_suffices():
    ep = episode("bins", 0, 0, 1.0, "timeout")
    clean = episode("bins", 0, 0, 0.0)
    start = ep.extra["perturbation_call"]
    assert ep.num_calls == ep.extra["budget"]  # it ran out of calls
    # Frozen from `start`, the expert still needs the calls the clean run took from `start` to its last release
    # (the goal holds once that cube is in). Resuming after call t it releases at t + 1 + needed, which must be
    # a call of the episode: the goal is lost from t = T - needed - 1 on.
    needed = _release_calls(clean)[-1] - start
    assert abs(ep.failure_onset - (ep.num_calls - needed - 1)) <= 1, (ep.failure_onset, ep.num_calls, needed)


def test_same_seed_same_episode_whatever_came_before():
    a = episode("stack", 0, 0, 1.0, "slip")  # after many other episodes in the shared physics client
    fresh = World(SIZE)
    try:
        b = simulate_episode(fresh, _cfg("stack", 1.0, ("slip",)), seed=0, index=0).episode
    finally:
        fresh.close()
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.chunks, b.chunks)
    assert np.array_equal(a.states, b.states) and a.failure_onset == b.failure_onset and a.extra == b.extra
    other = episode("stack", 3, 0)  # another seed: another scene
    assert not np.array_equal(other.frames[0], a.frames[0])


def test_write_resume_and_validate(tmp_path):
    cfg = _cfg("bins", 0.0)
    out = tmp_path / "sim"
    _, todo = simulate_parts(out, cfg, 1, seed=1, progress=False)  # an interrupted run: one episode cached
    assert todo == [0]
    _, todo = simulate_parts(out, cfg, 2, seed=1, progress=False)
    assert todo == [1]  # the cached episode is not simulated again
    index = write_sim(out, cfg, 2, seed=1, progress=False)
    assert [e.episode_id for e in index.episodes] == ["ep00000", "ep00001"] and index.dataset == "sim-bins"
    assert validate_dataset(out).ok and not (out / ".sim-parts").exists()
    assert read_index(out).action_dim == 4 and json.loads((out / "sim_settings.json").read_text())["seed"] == 1
    stored = list(iter_episodes(out))[1]
    again = episode("bins", 1, 1)  # the same episode simulated here, in another process and client
    assert np.array_equal(stored.frames, again.frames) and np.array_equal(stored.chunks, again.chunks)
    assert stored.extra == again.extra


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="expected one of"):
        SimConfig(task="juggle").check()
    with pytest.raises(ConfigError, match=r"expected 2\.\.5, found 9"):
        SimConfig(task="stack", n=9).check()
    with pytest.raises(ConfigError, match=r"expected 16\.\.512 pixels, found 8"):
        SimConfig(size=8).check()
    with pytest.raises(ConfigError, match="knock"):
        SimConfig(task="bins", kinds=("knock",)).check()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--task", "juggle"], "sim task: expected one of"),
        (["--task", "stack", "--objects", "7"], "number of objects expected 2..5, found 7"),
        (["--size", "4"], "sim image size: expected 16..512 pixels, found 4"),
    ],
)
def test_console_script_reports_bad_settings_in_one_line(tmp_path, args, needle):
    result = subprocess.run(
        [sys.executable, "-m", "foresight_pl", "data", "sim", "--out", str(tmp_path / "o"), *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("foresight: error: ") and needle in lines[0], result.stderr
    assert not (tmp_path / "o").exists()  # nothing written


def test_pose_actions_and_wrist_camera(tmp_path):
    cfg = SimConfig(task="upright", n=1, size=SIZE, action="pose", wrist=True, levels=Levels(prob=0.0)).check()
    index = write_sim(tmp_path / "p", cfg, 1, seed=0, progress=False)
    assert index.action_dim == 7 and validate_dataset(tmp_path / "p").ok and validate_dataset(tmp_path / "p/wrist").ok
    scene, wrist = next(iter_episodes(tmp_path / "p")), next(iter_episodes(tmp_path / "p/wrist"))
    assert scene.label == 0 and goal_holds("upright", scene.extra)
    assert np.abs(scene.chunks[:, :, 5]).max() > 0.01  # the expert turns the gripper to the bar's yaw
    assert np.abs(scene.chunks[:, :, 3:5]).max() == 0.0  # roll and pitch stay put: the gripper points down
    assert wrist.num_calls == scene.num_calls and np.array_equal(wrist.chunks, scene.chunks)
    assert not np.array_equal(wrist.frames, scene.frames)  # another camera


@pytest.mark.parametrize("camera", ["front", "side", "top"])
def test_every_camera_sees_the_table_and_the_robot(camera):
    # A view matrix whose up vector is parallel to the view direction renders blank frames (the "top"
    # camera once did): each camera must show the table's colour and the darker robot hand.
    world = World(32, camera)
    world.reset()
    img = world.render().astype(int)
    table = np.array([0.80, 0.70, 0.55]) * 255
    near_table = (np.abs(img - table).max(-1) < 40).mean()
    assert img.std() > 10 and near_table > 0.1, (camera, img.std(), near_table)


def test_run_to_budget_gives_fixed_length_episodes_with_the_same_outcome(tmp_path):
    world = World(SIZE)
    free = simulate_episode(world, _cfg("upright"), 0, 0).episode
    budget = free.num_calls + 6
    fixed_cfg = SimConfig(task="upright", n=2, size=SIZE, levels=Levels(prob=0.0), max_calls=budget, run_to_budget=True)
    fixed = simulate_episode(world, fixed_cfg.check(), 0, 0).episode
    assert free.num_calls < budget and fixed.num_calls == budget
    assert fixed.label == free.label == 0 and goal_holds("upright", fixed.extra)
    # identical up to the end of the free episode, then the finished expert holds still with the gripper open
    assert np.array_equal(fixed.chunks[: free.num_calls], free.chunks)
    assert np.array_equal(fixed.frames[: free.num_calls], free.frames)
    tail = fixed.chunks[free.num_calls :]
    assert np.all(tail[..., :3] == 0.0) and np.all(tail[..., -1] == -1.0)


def test_without_onsets_a_failure_has_the_same_frames_and_no_onset():
    """onsets=False (the demo's predictor rollouts): no snapshots and no counterfactuals, nothing else changes."""
    import dataclasses

    with_onset = episode("stack", 0, 0, 1.0, "slip")  # a failure with its counterfactual onset
    assert with_onset.label == 1 and with_onset.failure_onset is not None
    cfg = dataclasses.replace(_cfg("stack", 1.0, ("slip",)), onsets=False)
    result = simulate_episode(_WORLD[0], cfg, 0, 0)
    ep = result.episode
    assert result.counterfactuals == 0 and ep.label == 1 and ep.failure_onset is None
    for key in ("frames", "chunks", "states", "policy_features"):
        assert np.array_equal(getattr(ep, key), getattr(with_onset, key)), key
    assert ep.extra == with_onset.extra
    assert cfg.describe()["onsets"] is False and _cfg("stack").describe()["onsets"] is True
