"""Surprise (baselines/surprise.py): the maths by hand and against a loop reference, the profile from calibration
successes only, the sign chosen off the test fold, `foresight evaluate` beside FAIL-Detect, and the online monitor
scoring exactly the offline curves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from foresight_pl.baselines.methods import create_baseline
from foresight_pl.baselines.surprise import (
    PROFILE_FILE,
    SurpriseBaseline,
    SurpriseHead,
    choose_direction,
    departure,
    error_profile,
    load_surprise,
    prediction_errors,
    split_latents,
    surprise_scores,
)
from foresight_pl.errors import ConfigError, DataError

pytestmark = pytest.mark.usefixtures("one_thread")


def _ep(eid: str, label: int, zp: np.ndarray, zh: np.ndarray) -> dict:
    return {"episode_id": eid, "label": label, "x": torch.from_numpy(np.concatenate([zp, zh], 1).astype(np.float32))}


def test_the_formula_by_hand():
    # D = 2. z_p(0) = (1, 0), z_h(1) = (0, 0): e_1 = (1 + 0)/2 = 0.5; z_p(1) = (2, 2), z_h(2) = (0, 1): e_2 = (4 + 1)/2.
    zp = np.array([[1.0, 0.0], [2.0, 2.0], [9.0, 9.0]])
    zh = np.array([[5.0, 5.0], [0.0, 0.0], [0.0, 1.0]])
    e = prediction_errors(zp, zh)
    np.testing.assert_allclose(e, [0.5, 2.5])
    # Two calibration successes' errors: [0.5, 2.5] and [1.5] -> μ = (1.0, 2.5), σ = (0.5, 1e-8 floor).
    mu, sigma = error_profile([e, np.array([1.5])])
    np.testing.assert_allclose(mu, [1.0, 2.5])
    np.testing.assert_allclose(sigma, [0.5, 1e-8])
    # A test rollout with errors (0.0, 2.5, 3.5): z = (−2, 0, (3.5 − 2.5)/1e-8) (call 3 holds call 2's μ, σ).
    err = np.array([0.0, 2.5, 3.5])
    np.testing.assert_allclose(departure(err, mu, sigma, "both"), [0.0, 2.0, 0.0, 1e8])
    np.testing.assert_allclose(departure(err, mu, sigma, "above"), [0.0, 0.0, 0.0, 1e8])
    np.testing.assert_allclose(departure(err, mu, sigma, "below"), [0.0, 2.0, 0.0, 0.0])
    # Call 0 has no prediction: s_0 = 0; a one-call rollout is [0].
    np.testing.assert_array_equal(surprise_scores(np.ones((1, 4)), mu, sigma, "both"), [0.0])


def _loop_reference(x: np.ndarray, calib: list[np.ndarray], direction: str) -> np.ndarray:
    """Explicit loops, sharing no code with the package."""
    d = x.shape[1] // 2

    def errs(a):
        return [sum((a[t - 1, k] - a[t, d + k]) ** 2 for k in range(d)) / d for t in range(1, len(a))]

    ce = [errs(c) for c in calib]
    longest = max(len(c) for c in ce)
    out = [0.0]
    for t in range(1, len(x)):
        e = errs(x[: t + 1])[-1]
        tt = min(t, longest)  # beyond the longest success: hold the last call's moments
        at = [c[tt - 1] for c in ce if len(c) >= tt]
        m = sum(at) / len(at)
        s = max((sum((v - m) ** 2 for v in at) / len(at)) ** 0.5, 1e-8)
        z = (e - m) / s
        out.append(abs(z) if direction == "both" else max(z, 0.0) if direction == "above" else max(-z, 0.0))
    return np.array(out)


def test_equals_a_loop_reference_and_the_streaming_head():
    rng = np.random.default_rng(0)
    calib = [rng.normal(size=(int(rng.integers(2, 9)), 6)) for _ in range(5)]
    tests = [rng.normal(size=(int(rng.integers(1, 12)), 6)) for _ in range(4)]
    mu, sigma = error_profile([prediction_errors(*split_latents(c)) for c in calib])
    for direction in ("both", "above", "below"):
        head = SurpriseHead(3, mu, sigma, direction).eval()
        for x in tests:
            ref = _loop_reference(x, calib, direction)
            np.testing.assert_allclose(surprise_scores(x, mu, sigma, direction), ref, rtol=1e-9, atol=1e-12)
            xt = torch.from_numpy(x)[None]
            np.testing.assert_allclose(head(xt)[0].numpy(), ref, rtol=1e-9, atol=1e-12)
            state, steps = head.init_state(1), []
            for t in range(len(x)):
                s, state = head.step(xt[:, t], state)
                steps.append(float(s[0]))
            np.testing.assert_allclose(steps, ref, rtol=1e-9, atol=1e-12)


def test_the_profile_comes_from_the_calibration_successes_only():
    rng = np.random.default_rng(1)
    succ = [_ep(f"s{i}", 0, rng.normal(size=(6, 2)), rng.normal(size=(6, 2))) for i in range(4)]
    m = create_baseline("surprise", 4, seed=0)
    assert m.success_only and not m.uses_val
    m.fit([])
    assert m.trained_on == set()  # nothing trained, nothing read from the train part
    m.set_calibration(succ)
    errs = np.stack([prediction_errors(*split_latents(e["x"].numpy())) for e in succ])
    np.testing.assert_allclose(m.mu, errs.mean(0))
    np.testing.assert_allclose(m.sigma, errs.std(0))
    with pytest.raises(DataError, match="successes only"):
        m.set_calibration([*succ, _ep("f0", 1, rng.normal(size=(6, 2)), rng.normal(size=(6, 2)))])
    with pytest.raises(DataError, match="no prediction error"):
        m.set_calibration([_ep("s9", 0, np.zeros((1, 2)), np.zeros((1, 2)))])
    with pytest.raises(ConfigError, match="direction must be one of"):
        create_baseline("surprise", 4, direction="up")
    with pytest.raises(ConfigError, match="odd width"):
        create_baseline("surprise", 5)
    with pytest.raises(ConfigError, match="before set_calibration"):
        create_baseline("surprise", 4).score(succ)


def _stalling(eid: str, label: int, rng: np.random.Generator, t: int = 10) -> dict:
    # Successes move (z_h changes call to call, the predictor lags): large error; failures stall: small error.
    zh = np.cumsum(rng.normal(scale=1.0 if label == 0 else 0.1, size=(t, 3)), axis=0)
    zp = zh + rng.normal(scale=0.05, size=(t, 3))  # z_p(t) ≈ z_h(t): e_{t+1} ≈ the move z_h(t+1) − z_h(t)
    return _ep(eid, label, zp, zh)


def test_auto_chooses_the_sign_on_train_and_val_never_on_test():
    rng = np.random.default_rng(2)
    train = [_stalling(f"tr{i}", i % 2, rng) for i in range(10)]
    val = [_stalling(f"va{i}", i % 2, rng) for i in range(4)]
    calib = [_stalling(f"ca{i}", 0, rng) for i in range(5)]
    m = create_baseline("surprise", 6, direction="auto")
    assert not m.success_only and m.uses_val
    m.fit(train, val)
    assert m.trained_on == {e["episode_id"] for e in train + val}
    m.set_calibration(calib)
    assert m.direction == "below"  # failures stall: their error is below the successes'
    assert m.info["direction_auroc"]["below"] > m.info["direction_auroc"]["above"]
    errs = [prediction_errors(*split_latents(e["x"].numpy())) for e in train + val]
    assert choose_direction(errs, [e["label"] for e in train + val], m.mu, m.sigma)[0] == "below"
    # the test fold never enters: scoring a test set changes nothing that was chosen
    test = [_stalling(f"te{i}", 1 - i % 2, rng) for i in range(6)]
    before = (m.direction, m.mu.copy())
    m.score(test)
    assert (m.direction, m.mu.tolist()) == (before[0], before[1].tolist())
    m2 = create_baseline("surprise", 6, direction="auto")
    m2.fit([e for e in train if e["label"] == 0])
    with pytest.raises(DataError, match="both classes"):
        m2.set_calibration(calib)


def test_evaluate_runs_surprise_beside_fail_detect_on_the_same_splits(feature_set, tmp_path, capsys):
    from foresight_pl.cli import main as foresight
    from foresight_pl.data.splits import Splits
    from foresight_pl.evaluation.records import read_scores
    from foresight_pl.features.shards import iter_feature_episodes

    features, splits_file = feature_set("surprise_eval", 30, 4, 5)
    small_unet = {"in_dim": 2, "down_dims": [8, 16], "step_embed_dim": 8, "epochs": 1, "batch_size": 64}
    cfg = {
        "features": str(features), "splits": str(splits_file), "rollouts": None, "output_dir": str(tmp_path / "eval"),
        "alphas": [0.1, 0.3], "methods": [], "folds": [0, 1], "figures": False, "progress": False,
        "detector": {"num_threads": 1},
        "baselines": [{"name": "logpzo", "features": "hidden", "args": small_unet},
                      {"name": "surprise", "features": "auto"},
                      {"name": "surprise", "features": "predicted+hidden", "args": {"direction": "auto"},
                       "label": "Surprise auto"}],
    }  # fmt: skip
    path = tmp_path / "eval.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert foresight(["evaluate", "--config", str(path)]) == 0
    out = tmp_path / "eval"
    results = json.loads((out / "results.json").read_text())
    names = [m["method"] for m in results["methods"]]
    assert {"FAIL-Detect logpZO (hidden)", "Surprise (predicted+hidden)", "Surprise auto"} <= set(names)
    episodes, bands = read_scores(out / "scores.jsonl")
    split = Splits.from_path(splits_file)
    x = {e["episode_id"]: e for e in iter_feature_episodes(features, kinds=["predicted", "hidden"])}

    def feats(eid):
        f = x[eid]["features"]
        return np.concatenate([f["predicted"], f["hidden"]], 1).astype(np.float64)

    for fold in (0, 1):
        test_ids = set(split.episodes(fold, "test"))
        by_method = {m: {e.episode_id for e in episodes if e.method == m and e.fold == fold} for m in names}
        assert by_method["Surprise (predicted+hidden)"] == by_method["FAIL-Detect logpZO (hidden)"] == test_ids
        # independent reference: the profile of this fold's calib successes, nothing else
        calib = [feats(i) for i in split.episodes(fold, "calib") if x[i]["label"] == 0]
        for e in episodes:
            if e.method == "Surprise (predicted+hidden)" and e.fold == fold:
                np.testing.assert_allclose(e.scores, _loop_reference(feats(e.episode_id), calib, "both"), rtol=1e-5)
        # the fold's surprise.json holds the same band as the scores file, for the monitor
        label_dir = out / "runs" / "Surprise__predicted_hidden_" / f"fold{fold}"
        head, delta = load_surprise(label_dir / PROFILE_FILE, 0.1)
        band = next(b for b in bands if b.method == "Surprise (predicted+hidden)" and b.fold == fold and b.alpha == 0.1)
        np.testing.assert_allclose(delta, band.delta)
        assert head.direction == "both" and head.input_dim == 8
    runs = {(r["method"], r["fold"]): r for r in json.loads((out / "run.json").read_text())["runs"]}
    assert runs[("Surprise (predicted+hidden)", 0)]["success_only"] is True
    assert runs[("Surprise (predicted+hidden)", 0)]["n_trained_on"] == 0
    auto = runs[("Surprise auto", 0)]
    assert auto["fit"]["direction"] in ("above", "below") and auto["n_val"] > 0  # chosen on train + val
    # the synthetic failures drift away from z_p: surprise on them is high, as the chosen sign says
    assert auto["fit"]["direction"] == "above"
    # surprise only reads predicted+hidden
    bad = {**cfg, "baselines": [{"name": "surprise", "features": "hidden"}]}
    path.write_text(yaml.safe_dump(bad))
    assert foresight(["evaluate", "--config", str(path)]) == 2
    assert "set `features: predicted+hidden`" in capsys.readouterr().err


def test_the_online_monitor_scores_exactly_the_offline_curves(tiny_rollouts):
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
    from foresight_pl.conformal.functional import first_alarm
    from foresight_pl.data.shards import iter_episodes
    from foresight_pl.features.latents import extract_episode_features
    from foresight_pl.monitor.failure_monitor import FailureMonitor

    torch.manual_seed(0)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8).eval()
    eps = [e for e in iter_episodes(tiny_rollouts)][:4]
    offline = {}
    with torch.no_grad():
        for e in eps:
            f = extract_episode_features(backbone, e.frames, e.chunks)
            offline[e.episode_id] = torch.cat([f["predicted"], f["hidden"]], 1).numpy()
    calib = [{"episode_id": e.episode_id, "label": 0, "x": torch.from_numpy(offline[e.episode_id])} for e in eps[:2]]
    m = SurpriseBaseline(offline[eps[0].episode_id].shape[1], direction="both")
    m.fit([])
    m.set_calibration(calib)
    head = SurpriseHead.from_profile(m.profile())
    test = eps[2:]
    ref = m.score([{"episode_id": e.episode_id, "x": offline[e.episode_id]} for e in test])
    delta = np.full(5, float(np.median(np.concatenate(ref))))  # a band the curves cross somewhere
    monitor = FailureMonitor(backbone, head, delta, feature_kind="predicted+hidden")
    for e, curve in zip(test, ref):
        steps = monitor.run_episode(e.frames[:24], e.chunks[:24], None, episode_id=e.episode_id)
        online = np.array([s.score for s in steps])
        np.testing.assert_allclose(online, curve[:24], rtol=1e-4, atol=1e-4)
        assert steps[-1].first_alarm_call == first_alarm(curve[:24], delta)
    with pytest.raises(ConfigError, match="width"):
        FailureMonitor(backbone, head, delta, feature_kind="hidden")


def test_load_surprise_refuses_bad_files(tmp_path):
    p = tmp_path / PROFILE_FILE
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ConfigError, match="format"):
        load_surprise(p)
    good = {"format": "foresight-surprise/1", "latent_dim": 2, "direction": "both", "mu": [1.0], "sigma": [1.0],
            "bands": {"0.1": [1.0, "inf"]}}  # fmt: skip
    p.write_text(json.dumps(good))
    head, delta = load_surprise(p, 0.1)
    assert np.isinf(delta[1]) and head.input_dim == 4
    with pytest.raises(DataError, match="no band"):
        load_surprise(p, 0.2)
    with pytest.raises(ConfigError, match="σ > 0"):
        SurpriseHead(2, [1.0], [0.0], "both")
    assert Path(p).is_file()


def test_monitor_replay_cli_scores_a_surprise_json(tiny_rollouts, tmp_path, capsys):
    from foresight_pl.cli import main as foresight
    from foresight_pl.data.shards import iter_episodes
    from foresight_pl.features.latents import extract_episode_features
    from foresight_pl.monitor.failure_monitor import load_backbone
    from foresight_pl.predictor.module import ACPredictorModule
    from foresight_pl.predictor.tokens import build_backbone_from_config

    # A real predictor checkpoint of the tiny config (random weights: surprise needs no trained predictor here)
    config = Path(__file__).resolve().parents[1] / "configs/predictor/tiny.yaml"
    torch.manual_seed(0)
    ckpt = tmp_path / "predictor.ckpt"
    module = ACPredictorModule(build_backbone_from_config(yaml.safe_load(config.read_text())))
    torch.save({"state_dict": module.state_dict()}, ckpt)
    backbone = load_backbone(ckpt, str(config))
    eps = sorted(iter_episodes(tiny_rollouts), key=lambda e: e.num_calls)[:3]  # the shortest one is replayed
    with torch.no_grad():  # the calibration profile from the first 16 calls of two episodes (held beyond)
        feats = {e.episode_id: extract_episode_features(backbone, e.frames[:n], e.chunks[:n])
                 for e, n in zip(eps, (None, 16, 16))}  # fmt: skip
    x = {k: torch.cat([f["predicted"], f["hidden"]], 1) for k, f in feats.items()}
    m = SurpriseBaseline(x[eps[0].episode_id].shape[1], direction="above")
    m.fit([])
    m.set_calibration([{"episode_id": e.episode_id, "label": 0, "x": x[e.episode_id]} for e in eps[1:]])
    ref = m.score([{"episode_id": eps[0].episode_id, "x": x[eps[0].episode_id]}])[0]
    profile = {**m.profile(), "bands": {"0.1": [float(np.quantile(ref, 0.7))] * 3}}
    path = tmp_path / PROFILE_FILE
    path.write_text(json.dumps(profile))
    argv = ["monitor", "replay", "--predictor", str(ckpt), "--backbone-config", str(config), "--detector", str(path),
            "--shards", str(tiny_rollouts), "--episode", eps[0].episode_id, "--alpha", "0.1"]  # fmt: skip
    assert foresight(argv) == 0
    out = capsys.readouterr().out
    assert "SurpriseHead on predicted+hidden features" in out
    rows = [line.split() for line in out.splitlines() if line.split() and line.split()[0].isdigit()]
    online = np.array([float(r[1]) for r in rows])
    np.testing.assert_allclose(online, ref, atol=2e-4)  # printed to 4 decimals
    first = next(int(r[0]) for r in rows if "ALARM" in " ".join(r))
    assert first == int(np.flatnonzero(ref >= profile["bands"]["0.1"][0])[0])


def test_the_head_keeps_its_profile_in_float64_under_a_float32_monitor():
    # σ at its 1e-8 floor: a μ rounded to float32 would move z by ~10; the head keeps μ, σ in float64.
    mu, sigma = np.array([2.5000001]), np.array([1e-8])
    head = SurpriseHead(1, mu, sigma, "both").to(dtype=torch.float32)
    x = torch.tensor([[[0.0, 0.0], [0.0, 1.5811388]]], dtype=torch.float64)  # e_1 = 1.5811388² ≈ 2.5
    ref = surprise_scores(x[0].numpy(), mu, sigma, "both")
    np.testing.assert_allclose(head(x)[0].numpy(), ref, rtol=1e-12)
