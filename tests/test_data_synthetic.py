"""Synthetic rollouts: label balance, length does not give the label away, onsets, determinism, physics, pixels."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from foresight_pl.cli import main as foresight_main
from foresight_pl.data import synthetic as S
from foresight_pl.data.shards import read_index


@pytest.fixture(scope="module")
def rollouts() -> list[S.Rollout]:
    return list(S.simulate_rollouts(200, seed=0))


def test_label_balance_lengths_and_onsets(rollouts):
    labels = np.array([r.label for r in rollouts])
    lengths = np.array([r.num_calls for r in rollouts])
    assert 0.35 <= 1 - labels.mean() <= 0.65, labels.mean()
    assert lengths.min() >= 40 and lengths.max() <= 400
    assert 60 <= lengths.mean() <= 120, lengths.mean()
    auc = roc_auc_score(labels, lengths)
    assert max(auc, 1 - auc) < 0.7, auc
    for r in rollouts:
        # the label is measured from the final object positions; it must agree with what was injected
        assert r.label == (r.failure_kind is not None), (r.episode_id, r.failure_kind)
        if r.label:
            assert r.failure_onset is not None and 0 < r.failure_onset < r.num_calls - 1, (
                r.episode_id,
                r.failure_onset,
            )
        else:
            assert r.failure_onset is None
    assert {r.failure_kind for r in rollouts if r.label} == set(S.FAILURE_KINDS)
    assert {r.task for r in rollouts} == set(S.TASKS)
    assert {r.policy for r in rollouts} == set(S.POLICIES)


def test_rendered_episodes_agree_with_the_fast_path():
    sims = list(S.simulate_rollouts(8, seed=0))
    eps = list(S.generate_episodes(8, seed=0, size=32))
    assert [e.label for e in eps] == [r.label for r in sims]
    assert 0 < sum(e.label for e in eps) < 8
    for e, r in zip(eps, sims):
        e.validate()
        assert e.frames.shape == (r.num_calls, 32, 32, 3) and e.frames.dtype == np.uint8
        assert (e.failure_onset, e.task, e.policy, e.extra["failure_kind"]) == (
            r.failure_onset,
            r.task,
            r.policy,
            r.failure_kind,
        )
        np.testing.assert_array_equal(e.chunks, r.chunks)
        np.testing.assert_array_equal(e.states, r.states)
        assert e.chunks.shape[1:] == (S.CHUNK_LEN, S.ACTION_DIM) and e.exec_horizon == S.EXEC_HORIZON


def test_deterministic_per_seed(tmp_path):
    a = list(S.generate_episodes(3, seed=5, size=32))
    b = list(S.generate_episodes(3, seed=5, size=32))
    c = list(S.generate_episodes(3, seed=6, size=32))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.frames, y.frames)
        np.testing.assert_array_equal(x.chunks, y.chunks)
    assert any(x.num_calls != z.num_calls or not np.array_equal(x.chunks[:5], z.chunks[:5]) for x, z in zip(a, c))
    # episode i does not depend on how many episodes are generated
    np.testing.assert_array_equal(S.simulate_rollout(2, 5).chunks, a[2].chunks)
    S.write_synthetic(tmp_path / "one", 3, seed=5, size=32)
    S.write_synthetic(tmp_path / "two", 3, seed=5, size=32)
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "one", tmp_path / "two", names, shallow=False)
    assert mismatch == [] and errors == [] and "index.json" in match  # byte-identical shards


def test_executed_actions_explain_the_gripper_motion(rollouts):
    """Between calls the gripper moves exactly by the executed part of the chunk, except while stalled."""
    E = S.EXEC_HORIZON
    checked = {"stall": 0, "ok": 0}
    for r in rollouts[:60]:
        implied = r.states[:-1, :3] + r.chunks[:-1, :E, :3].sum(axis=1)
        err = np.abs(r.states[1:, :3] - implied).max(axis=1)
        if r.failure_kind == "stall":
            after = r.failure_onset + 1
            assert err[: r.failure_onset].max() < 1e-5
            moving = np.abs(r.chunks[after:-1, :E, :3]).sum(axis=(1, 2)) > 1e-3
            assert (err[after:][moving] > 1e-4).all()  # commanded motion, no motion: the mismatch
            np.testing.assert_array_equal(
                r.states[after + 1 :, :3], r.states[after : after + 1, :3].repeat(len(r.states) - after - 1, 0)
            )
            checked["stall"] += 1
        else:
            assert err.max() < 1e-5, r.episode_id
            checked["ok"] += 1
    assert checked["stall"] > 0 and checked["ok"] > 30


def _colour_at(frame: np.ndarray, x: float, y: float) -> np.ndarray:
    size = frame.shape[0]
    return frame[min(int(y * size), size - 1), min(int(x * size), size - 1)].astype(float)


def test_frames_show_where_the_objects_are():
    """Each resting object's colour is at its simulated position; a success has every object on its pad."""
    for r in S.simulate_rollouts(12, seed=1):
        frames = S.render_frames(r, 64)
        for t in (0, r.num_calls // 2, r.num_calls - 1):
            gx, gy = r.states[t, :2]
            for j, (ox, oy, oz) in enumerate(r.objects[t]):
                if oz > 0 or np.hypot(ox - gx, oy - gy) < 0.25:
                    continue  # lifted or near the gripper (it may cover the object)
                dist = np.linalg.norm(_colour_at(frames[t], ox, oy) - r.scene.colours[j])
                assert dist < 30, (r.episode_id, t, j, dist)
        final = r.objects[-1]
        on_pad = [
            max(abs(final[j, 0] - r.scene.pads[j][0]), abs(final[j, 1] - r.scene.pads[j][1])) <= S.PAD_H
            for j in range(len(final))
        ]
        assert all(on_pad) == (r.label == 0), r.episode_id


def test_outcome_is_visible_in_the_last_frame():
    """From pixels alone: success iff every pad's centre shows its object's colour in the last frame."""
    for r in S.simulate_rollouts(20, seed=7):
        last = S.render_frames(r, 64)[-1]
        placed = [
            np.linalg.norm(_colour_at(last, *pad) - r.scene.colours[j]) < 40 for j, pad in enumerate(r.scene.pads[:-1])
        ]
        assert all(placed) == (r.label == 0), (r.episode_id, r.failure_kind, placed)


def test_missed_grasp_leaves_the_object_in_the_frames():
    found = 0
    for r in S.simulate_rollouts(60, seed=2):
        if r.failure_kind != "missed_grasp":
            continue
        j = r.scene.order[r.failed_subgoal]
        frames = S.render_frames(r, 64)
        ox, oy = r.scene.objects[j]
        # the first call after the onset at which the arm is far away, as if carrying the object
        far = [t for t in range(r.failure_onset, r.num_calls) if np.hypot(*(r.states[t, :2] - (ox, oy))) > 0.25]
        assert far, r.episode_id
        t = far[0]
        assert np.linalg.norm(_colour_at(frames[t], ox, oy) - r.scene.colours[j]) < 30  # the object stayed
        assert r.states[t, 3] < 0.01  # the fingers closed on nothing
        found += 1
    assert found >= 2


def test_synth_cli(tmp_path, capsys):
    out = tmp_path / "d"
    assert foresight_main(["data", "synth", "--out", str(out), "--episodes", "3", "--seed", "1", "--size", "32"]) == 0
    index = read_index(out)
    assert len(index.episodes) == 3 and index.image_size == (32, 32) and index.dataset == S.DATASET_NAME
    assert "wrote 3 episodes" in capsys.readouterr().out
    assert foresight_main(["data", "synth", "--out", str(tmp_path / "e"), "--episodes", "1", "--size", "8"]) == 2
    assert "size: expected at least 16 pixels" in capsys.readouterr().err
