"""FailureMonitor: online scores equal the offline pipeline, bad input leaves the state alone, replay CLI.

One module fixture trains the real chain on the session's synthetic rollouts: an AC predictor through
`foresight fit` (LightningCLI, so the checkpoint records its backbone), offline features through the
extraction LightningModule, and one FailureDetectorModule per head fitted by a Trainer with the
ConformalCalibration callback (bands in best.ckpt).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.cli import main as cli_main
from foresight_pl.conformal.callback import ConformalCalibration, load_bands
from foresight_pl.conformal.functional import Band, band_at, exceedances, first_alarm
from foresight_pl.data.shards import iter_episodes
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.lstm import LSTMHead
from foresight_pl.detectors.mlp import MLPHead
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.detectors.transformer import TransformerHead
from foresight_pl.errors import CheckpointError, ConfigError, DataError
from foresight_pl.features.extraction import FeatureExtractor
from foresight_pl.features.latents import extract_episode_features
from foresight_pl.features.shards import iter_feature_episodes, write_feature_shards
from foresight_pl.io.digest import state_dict_digest
from foresight_pl.monitor.failure_monitor import FailureMonitor, MonitorStep
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.trainer.cli import run_lightning_cli

ROOT = Path(__file__).resolve().parents[1]
HEADS = {
    "mlp": {"hidden_dim": 32},
    "lstm": {"hidden_dim": 32},
    "transformer": {"hidden_dim": 32, "num_heads": 4, "ff_dim": 64},
}
ALPHAS = [0.1, 0.5]
# Labels of the 6 session episodes: ep00001 and ep00002 fail, the others succeed.
SPLIT = {
    "train": ["ep00000", "ep00001", "ep00003"],
    "val": ["ep00002", "ep00004"],
    "calib": ["ep00005", "ep00000"],  # successes only
    "test": ["ep00002", "ep00005"],
}
EPISODES = ["ep00002", "ep00005"]  # replayed online: 65 and 63 calls


def _fit_predictor(shards: Path, out: Path) -> Path:
    run_lightning_cli([
        "fit", "--config", str(ROOT / "configs/predictor/tiny.yaml"), f"--data.shards={shards}",
        "--data.num_workers=0", "--data.init_args.use_state=true",
        "--model.init_args.backbone.init_args.use_state=true", "--model.init_args.backbone.init_args.state_dim=4",
        "--model.init_args.warmup_steps=0", "--trainer.max_steps=2", "--trainer.max_epochs=1",
        "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1", "--trainer.logger=false",
        f"--trainer.default_root_dir={out}", f"--trainer.callbacks.init_args.dirpath={out / 'checkpoints'}",
    ])  # fmt: skip
    return out / "checkpoints" / "last.ckpt"


def _fit_detector(features: Path, head: str, out: Path, calibrate: bool = True, **module_args) -> Path:
    module = FailureDetectorModule(head=head, head_kwargs=HEADS[head], lr=1e-3, **module_args)
    dm = FeatureDataModule(str(features), split_episodes=SPLIT, kind="predicted", batch_size=8)
    callbacks = [ModelCheckpoint(dirpath=out, filename="best", monitor="val/auroc", mode="max", save_top_k=1)]
    if calibrate:
        callbacks.append(ConformalCalibration(alphas=ALPHAS, quantile="linear"))
    trainer = Trainer(
        max_epochs=3, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, callbacks=callbacks, default_root_dir=out,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    return out / "best.ckpt"


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: one torch thread per module


@pytest.fixture(scope="module")
def pipeline(tiny_rollouts, tmp_path_factory, one_thread):
    """Predictor checkpoint, fp32 offline features, feature shards and one calibrated detector per head."""
    root = tmp_path_factory.mktemp("monitor")
    pred_ckpt = _fit_predictor(tiny_rollouts, root / "predictor")
    # The offline reference: Lightning's own loading of the predictor + the extraction LightningModule.
    backbone = ACPredictorModule.load_from_checkpoint(pred_ckpt, map_location="cpu").backbone.eval()
    extractor = FeatureExtractor(backbone, predictor_checkpoint=str(pred_ckpt))
    episodes = {ep.episode_id: ep for ep in iter_episodes(tiny_rollouts)}
    records = {}
    for ep in episodes.values():
        batch = {"episode_id": ep.episode_id, "label": ep.label, "task": ep.task, "policy": ep.policy,
                 "exec_horizon": ep.exec_horizon, "failure_onset": ep.failure_onset, "frames": ep.frames,
                 "chunks": ep.chunks, "states": ep.states, "policy_features": None}  # fmt: skip
        records[ep.episode_id] = extractor.predict_step(batch, 0)
    features = root / "features"
    write_feature_shards(list(records.values()), features, backbone_info=extractor.backbone_info())
    detectors = {head: _fit_detector(features, head, root / f"det_{head}") for head in HEADS}
    return {
        "root": root,
        "rollouts": tiny_rollouts,
        "predictor": pred_ckpt,
        "backbone": backbone,
        "episodes": episodes,
        "records": records,
        "features": features,
        "detectors": detectors,
    }


def _offline_scores(detector_ckpt: Path, xs: list[np.ndarray]) -> list[np.ndarray]:
    module = FailureDetectorModule.load_from_checkpoint(detector_ckpt, map_location="cpu")
    return module.score_episodes([{"x": torch.from_numpy(np.asarray(x, np.float32)), "label": 0,
                                   "episode_id": str(i), "task": "", "failure_onset": None}
                                  for i, x in enumerate(xs)])  # fmt: skip


def _replay(monitor: FailureMonitor, ep, upto: int | None = None) -> list[MonitorStep]:
    n = ep.num_calls if upto is None else upto
    return monitor.run_episode(
        ep.frames[:n], ep.chunks[:n], None if ep.states is None else ep.states[:n], episode_id=ep.episode_id
    )


# -- equivalence with the offline pipeline ------------------------------------------------------------------


@pytest.mark.parametrize("head", list(HEADS))
def test_monitor_scores_and_alarms_equal_offline_pipeline(pipeline, head):
    det = pipeline["detectors"][head]
    band = load_bands(det).for_alpha(0.5)
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], det, alpha=0.5)
    head_class = {"mlp": MLPHead, "lstm": LSTMHead, "transformer": TransformerHead}[head]
    assert monitor.feature_kind == "predicted" and type(monitor.head) is head_class
    offline32 = _offline_scores(det, [pipeline["records"][e]["predicted"] for e in EPISODES])
    shards = iter_feature_episodes(pipeline["features"], EPISODES)
    stored = {r["episode_id"]: r["features"]["predicted"] for r in shards}
    offline16 = _offline_scores(det, [stored[e] for e in EPISODES])
    for ep_id, ref32, ref16 in zip(EPISODES, offline32, offline16):
        ep = pipeline["episodes"][ep_id]
        steps = _replay(monitor, ep)
        scores = np.array([s.score for s in steps])
        assert [s.t for s in steps] == list(range(ep.num_calls))
        # fp32 features in memory (the offline definition): equal to 1e-5 at every call.
        np.testing.assert_allclose(scores, ref32, atol=1e-5, rtol=0)
        # The float16 feature shards on disk: only storage rounding apart.
        np.testing.assert_allclose(scores, ref16, atol=5e-3, rtol=0)
        thresholds = np.array([s.threshold for s in steps])
        np.testing.assert_array_equal(thresholds, band_at(band.delta, ep.num_calls))
        expected_alarm = first_alarm(ref32, band)
        assert monitor.first_alarm_call == expected_alarm
        print(
            f"{head} {ep_id}: max |online - offline| = {np.abs(scores - ref32).max():.2e} (fp32), "
            f"{np.abs(scores - ref16).max():.2e} (float16 shards); first alarm {expected_alarm}"
        )
        assert [s.alarm for s in steps] == [expected_alarm is not None and t >= expected_alarm
                                            for t in range(ep.num_calls)]  # fmt: skip
        assert [s.crossed for s in steps] == exceedances(scores, band).tolist()
    # The calibrated band may not fire on these two episodes: also a band the offline scores cross first at
    # mid-episode (1e-3 margins, far above the numerical differences), with the same trained models.
    ep = pipeline["episodes"][EPISODES[0]]
    t0 = ep.num_calls // 2
    delta = offline32[0] + 1e-3
    delta[t0] = offline32[0][t0] - 1e-3
    assert first_alarm(offline32[0], delta) == t0
    steps = _replay(FailureMonitor(monitor.backbone, monitor.head, delta), ep)
    assert [s.first_alarm_call for s in steps] == [None] * t0 + [t0] * (ep.num_calls - t0)


def test_monitor_applies_the_detectors_score_smoothing(pipeline):
    """A detector with score_smoothing: its bands record the factor, the monitor smooths online as offline."""
    det = _fit_detector(pipeline["features"], "lstm", pipeline["root"] / "det_lstm_smoothed", score_smoothing=0.3)
    bands = load_bands(det)
    assert bands.payload["score_smoothing"] == 0.3
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], det, alpha=0.5)
    assert monitor.score_smoothing == 0.3
    xs = [pipeline["records"][e]["predicted"] for e in EPISODES]
    offline = _offline_scores(det, xs)
    # The same weights without smoothing, smoothed by hand: s~_t = 0.3 s_t + 0.7 s~_{t-1}.
    raw_module = FailureDetectorModule.load_from_checkpoint(det, map_location="cpu", score_smoothing=None)
    raw = raw_module.score_episodes([{"x": torch.from_numpy(np.asarray(x, np.float32))} for x in xs])
    for ep_id, ref, r in zip(EPISODES, offline, raw):
        by_hand = [r[0]]
        for v in r[1:]:
            by_hand.append(0.3 * v + 0.7 * by_hand[-1])
        np.testing.assert_allclose(ref, by_hand, atol=1e-6, rtol=0)  # float32 arithmetic
        assert not np.allclose(ref, r, atol=1e-4)  # the smoothing did change the scores
        steps = _replay(monitor, pipeline["episodes"][ep_id])
        np.testing.assert_allclose([s.score for s in steps], ref, atol=1e-5, rtol=0)
        assert monitor.first_alarm_call == first_alarm(ref, bands.for_alpha(0.5))
    # A snapshot carries the smoothing state: restoring and replaying the last call gives the same score.
    ep = pipeline["episodes"][EPISODES[0]]
    monitor.reset()
    _replay(monitor, ep, upto=10)
    snap = monitor.snapshot()
    s10 = monitor.step(ep.frames[10], ep.chunks[10], None if ep.states is None else ep.states[10]).score
    monitor.restore(snap)
    assert monitor.step(ep.frames[10], ep.chunks[10], None if ep.states is None else ep.states[10]).score == s10
    # Bands fitted on unsmoothed scores cannot be used with a smoothing detector.
    with pytest.raises(ConfigError, match="smoothed with factor None"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], det, alpha=0.5, bands=pipeline["detectors"]["lstm"])


def test_loaded_weights_are_the_checkpoints(pipeline):
    ckpt = torch.load(pipeline["predictor"], map_location="cpu", weights_only=True)
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], pipeline["detectors"]["lstm"], alpha=0.1)
    own = monitor.backbone.state_dict()
    saved = {k[len("backbone.") :]: v for k, v in ckpt["state_dict"].items() if k.startswith("backbone.")}
    assert set(own) == set(saved)
    assert all(torch.equal(own[k], saved[k]) for k in own)
    assert state_dict_digest(monitor.backbone.encoder) == ckpt["encoder_digest"]
    det = torch.load(pipeline["detectors"]["lstm"], map_location="cpu", weights_only=False)
    head_saved = {k[len("head.") :]: v for k, v in det["state_dict"].items() if k.startswith("head.")}
    assert all(torch.equal(monitor.head.state_dict()[k], v) for k, v in head_saved.items())
    longest = max(pipeline["episodes"][e].num_calls for e in SPLIT["calib"])
    assert monitor.band.alpha == 0.1 and monitor.band.horizon == longest  # padded to the longest success


def test_alarm_latches_and_band_holds_beyond_horizon(pipeline):
    ep = pipeline["episodes"]["ep00002"]
    backbone = pipeline["backbone"]
    torch.manual_seed(0)
    head = MLPHead(backbone.feature_dim, hidden_dim=16).eval()
    n = 25
    feats = extract_episode_features(backbone, ep.frames[:n], ep.chunks[:n], ep.states[:n])["predicted"]
    with torch.no_grad():
        ref = torch.sigmoid(head(feats[None]))[0].double().numpy()
    # A band 15 calls long, just above the scores except at calls 7 and 11, where the score crosses it
    # (two crossings: the alarm and its first call must stay those of the first one).
    delta = ref[:15] + 0.01
    delta[7] = ref[7] - 0.01
    delta[11] = ref[11] - 0.01
    monitor = FailureMonitor(backbone, head, Band(alpha=0.1, mu=delta, sigma=np.ones(15), q_hat=0.0, delta=delta))
    steps = _replay(monitor, ep, n)
    np.testing.assert_allclose([s.score for s in steps], ref, atol=1e-5, rtol=0)
    assert [s.threshold for s in steps] == band_at(delta, n).tolist()
    assert all(s.threshold == delta[-1] for s in steps[15:])  # held at its last value
    assert [s.alarm for s in steps] == [t >= 7 for t in range(n)]
    assert all(s.first_alarm_call == (7 if s.t >= 7 else None) for s in steps)
    assert steps[7].crossed and not steps[8].crossed and steps[8].alarm  # latched after the crossing
    assert [s.t for s in steps if s.crossed] == [7, 11] and steps[11].first_alarm_call == 7
    monitor.reset()
    assert monitor.t == 0 and monitor.first_alarm_call is None


def test_hidden_latents_need_no_predictor_and_match_offline(pipeline):
    ep = pipeline["episodes"]["ep00005"]
    backbone = pipeline["backbone"]
    torch.manual_seed(1)
    head = MLPHead(backbone.feature_dim, hidden_dim=16).eval()
    with torch.no_grad():
        ref = torch.sigmoid(head(torch.from_numpy(pipeline["records"]["ep00005"]["hidden"][None])))[0].numpy()
    monitor = FailureMonitor(backbone, head, None, feature_kind="hidden")
    steps = _replay(monitor, ep, 20)
    np.testing.assert_allclose([s.score for s in steps], ref[:20], atol=1e-5, rtol=0)
    assert all(s.threshold == float("inf") and not s.alarm for s in steps)


def _fit_mlp_detector(features: Path, kind: str, out: Path) -> Path:
    """A 2-epoch MLP detector on `kind` with its conformal bands: -> the folder holding best.ckpt."""
    module = FailureDetectorModule(head="mlp", head_kwargs=HEADS["mlp"], lr=1e-3, standardize=True)
    dm = FeatureDataModule(str(features), split_episodes=SPLIT, kind=kind, batch_size=8)
    trainer = Trainer(
        max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=out,
        callbacks=[ModelCheckpoint(dirpath=out, filename="best", monitor="val/auroc", mode="max", save_top_k=1),
                   ConformalCalibration(alphas=ALPHAS, quantile="linear")],
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    return out


def test_hidden_plus_pixels_detector_matches_offline(pipeline):
    """A detector trained on extracted "hidden+pixels" features scores the same online, from frames alone."""
    from foresight_pl.features.frame_shards import add_pixel_features

    root = pipeline["root"]
    add_pixel_features(pipeline["features"], pipeline["rollouts"], root / "features_px", size=8)
    out = _fit_mlp_detector(root / "features_px", "hidden+pixels", root / "det_hpx")
    assert load_bands(out / "best.ckpt").payload["feature_kind"] == "hidden+pixels"
    # the pooled frame's side is read from the head's input width (8 here), or given as the extraction's
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], out / "best.ckpt", alpha=0.5)
    assert monitor.kind_parts == ["hidden", "pixels"] and monitor.pixel_size == 8
    given = FailureMonitor.from_checkpoints(pipeline["predictor"], out / "best.ckpt", alpha=0.5, pixel_size=8)
    assert given.pixel_size == 8
    ep = pipeline["episodes"]["ep00005"]
    blocks = ep.frames.astype(np.float64).reshape(ep.num_calls, 8, 8, 8, 8, 3).mean(axis=(2, 4)) / 255.0
    x = np.concatenate([pipeline["records"]["ep00005"]["hidden"], blocks.reshape(ep.num_calls, -1)], axis=1)
    ref = _offline_scores(out / "best.ckpt", [x])[0]
    steps = _replay(monitor, ep)
    np.testing.assert_allclose([s.score for s in steps], ref, atol=1e-5, rtol=0)
    with pytest.raises(ConfigError, match=r"'hidden\+pixels' has width .*pixels 16² x 3"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], out / "best.ckpt", alpha=0.5, pixel_size=16)
    z_only = FailureMonitor.from_checkpoints(pipeline["predictor"], pipeline["detectors"]["lstm"])
    with pytest.raises(ConfigError, match=r"values are left, not 3 · grid² for pixels"):
        FailureMonitor(z_only.backbone, z_only.head, None, feature_kind="hidden+pixels")  # nothing left for pixels
    kinds = r"\['hidden', 'predicted', 'pixels', 'edges'\]"
    with pytest.raises(ConfigError, match=rf"feature_kind: expected kinds from {kinds}"):
        FailureMonitor(monitor.backbone, monitor.head, None, feature_kind="hidden+policy")
    with pytest.raises(ConfigError, match=r"FailureMonitor pixel_size: expected a positive integer, found 0"):
        FailureMonitor(monitor.backbone, monitor.head, None, feature_kind="hidden+pixels", pixel_size=0)


def test_predicted_plus_edges_detector_matches_offline(pipeline, capsys):
    """A detector on "predicted+edges" scores the same online; with pixels too, one grid must be given."""
    from foresight_pl.features.edges import pooled_edges
    from foresight_pl.features.frame_shards import add_pixel_features

    root = pipeline["root"]
    add_pixel_features(pipeline["features"], pipeline["rollouts"], root / "features_edges", size=8, edge_grid=4)
    out = _fit_mlp_detector(root / "features_edges", "predicted+edges", root / "det_pe")
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], out / "best.ckpt", alpha=0.5)
    assert monitor.kind_parts == ["predicted", "edges"] and monitor.edge_grid == 4  # read from the width
    ep = pipeline["episodes"]["ep00005"]
    x = np.concatenate([pipeline["records"]["ep00005"]["predicted"], pooled_edges(ep.frames, 4)], axis=1)
    ref = _offline_scores(out / "best.ckpt", [x])[0]
    np.testing.assert_allclose([s.score for s in _replay(monitor, ep)], ref, atol=1e-5, rtol=0)
    with pytest.raises(ConfigError, match=r"'predicted\+edges' has width .*edges 8² x 6"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], out / "best.ckpt", alpha=0.5, edge_grid=8)
    head, bb = monitor.head, monitor.backbone
    with pytest.raises(ConfigError, match="cannot tell the pixels grid from the edges grid"):
        FailureMonitor(bb, head, None, feature_kind="pixels+edges")
    with pytest.raises(ConfigError, match="FailureMonitor edge_grid: expected a positive integer, found 0"):
        FailureMonitor(bb, head, None, feature_kind="predicted+edges", edge_grid=0)
    # the replay CLI passes --edge-grid through: the trained grid replays, another is refused with the message
    replay = ["monitor", "replay", "--predictor", str(pipeline["predictor"]), "--detector", str(out / "best.ckpt"),
              "--shards", str(pipeline["rollouts"]), "--episode", ep.episode_id, "--summary"]  # fmt: skip
    capsys.readouterr()
    assert cli_main([*replay, "--edge-grid", "4"]) == 0
    assert f"summary: episode {ep.episode_id}" in capsys.readouterr().out
    assert cli_main([*replay, "--edge-grid", "8"]) == 2
    assert "edges 8² x 6" in capsys.readouterr().err


def test_dtype_option(pipeline):
    ep = pipeline["episodes"]["ep00002"]
    ref = _offline_scores(pipeline["detectors"]["lstm"], [pipeline["records"]["ep00002"]["predicted"][:10]])[0]
    for dtype, tol in ((torch.float64, 1e-5), (torch.bfloat16, 0.05)):
        monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], pipeline["detectors"]["lstm"], dtype=dtype)
        assert next(monitor.backbone.parameters()).dtype == dtype and monitor.head.out.weight.dtype == dtype
        scores = [s.score for s in _replay(monitor, ep, 10)]
        np.testing.assert_allclose(scores, ref, atol=tol, rtol=0)


# -- bad input -------------------------------------------------------------------------------------------


def test_bad_inputs_raise_and_leave_the_state_unchanged(pipeline):
    ep = pipeline["episodes"]["ep00002"]
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], pipeline["detectors"]["transformer"], alpha=0.5)
    n, bad_at = 14, 9  # past the K=8 window, so the ring buffer has wrapped
    clean = [s.score for s in _replay(monitor, ep, n)]
    frame, chunk, state = ep.frames[bad_at], ep.chunks[bad_at], ep.states[bad_at]
    nan_chunk = chunk.copy()
    nan_chunk[3, 1] = np.nan
    inf_state = state.copy()
    inf_state[2] = np.inf
    bad_calls = [
        ((ep.frames[bad_at][:32, :32], chunk, state), r"frame of size \(H, W\) = \(64, 64\).*found \(32, 32\)"),
        ((frame.transpose(2, 0, 1), chunk, state), r"shape \(H, W, 3\).*found shape \(3, 64, 64\)"),
        ((frame.astype(np.float32), chunk, state), r"uint8 frame.*found dtype float32"),
        ((frame, chunk.T, state), r"action chunk of shape \(chunk_len, action_dim\) = \(8, 4\), found \(4, 8\)"),
        ((frame, chunk[:5], state), r"= \(8, 4\), found \(5, 4\)"),
        ((frame, nan_chunk, state), r"action chunk has a non-finite value nan at index \(3, 1\)"),
        ((frame, chunk, None), r"state of width 4, but no state was given"),
        ((frame, chunk, state[:3]), r"state of shape \(state_dim,\) = \(4,\), found \(3,\)"),
        ((frame, chunk, inf_state), r"state has a non-finite value inf at index \(2,\)"),
    ]
    monitor.reset(ep.episode_id)
    online = []
    for t in range(n):
        if t == bad_at:
            before = monitor.snapshot()
            for args, message in bad_calls:
                with pytest.raises(DataError, match=message) as info:
                    monitor.step(*args)
                assert f"call t={bad_at} (episode {ep.episode_id})" in str(info.value)
                assert monitor.t == bad_at and monitor.first_alarm_call is None
                _assert_same(monitor.snapshot(), before)  # ring buffers, KV cache, t, alarm: untouched
        online.append(monitor.step(ep.frames[t], ep.chunks[t], ep.states[t]).score)
    np.testing.assert_allclose(online, clean, atol=1e-7, rtol=0)


def _assert_same(a, b) -> None:
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif hasattr(a, "__dataclass_fields__"):  # the Transformer's KVCache
        _assert_same(vars(a), vars(b))
    else:
        assert a == b


def test_snapshot_restore_replays_the_same_calls(pipeline):
    ep = pipeline["episodes"]["ep00005"]
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], pipeline["detectors"]["transformer"], alpha=0.5)
    first = _replay(monitor, ep, 16)
    monitor.reset(ep.episode_id)
    for t in range(6):
        monitor.step(ep.frames[t], ep.chunks[t], ep.states[t])
    snap = monitor.snapshot()
    for _ in range(2):  # a snapshot can be restored more than once
        monitor.restore(snap)
        again = [monitor.step(ep.frames[t], ep.chunks[t], ep.states[t]) for t in range(6, 16)]
        assert [s.t for s in again] == list(range(6, 16))
        np.testing.assert_allclose([s.score for s in again], [s.score for s in first[6:]], atol=1e-7, rtol=0)


def test_frame_size_and_configuration_errors(pipeline):
    backbone = pipeline["backbone"]
    ep = pipeline["episodes"]["ep00005"]
    monitor = FailureMonitor(backbone, MLPHead(backbone.feature_dim, hidden_dim=8), frame_size=(48, 48))
    with pytest.raises(DataError, match=r"\(48, 48\) \(frame_size\), found \(64, 64\)"):
        monitor.step(ep.frames[0], ep.chunks[0], ep.states[0])
    assert monitor.t == 0
    wrong_width = r"width 32, but 'predicted' has width 96 \(backbone latents 96 wide: feature_dim 96\)"
    with pytest.raises(ConfigError, match=wrong_width):
        FailureMonitor(backbone, MLPHead(32))
    with pytest.raises(ConfigError, match=r"feature_kind.*found 'policy'"):
        FailureMonitor(backbone, MLPHead(96), feature_kind="policy")


# -- checkpoints -------------------------------------------------------------------------------------------


def test_checkpoint_errors_are_clear(pipeline, tmp_path):
    det = pipeline["detectors"]["mlp"]
    with pytest.raises(DataError, match=r"no band for alpha=0.3; available: \[0.1, 0.5\]"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], det, alpha=0.3)
    with pytest.raises(CheckpointError, match="does not exist"):
        FailureMonitor.from_checkpoints(tmp_path / "missing.ckpt", det)
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"detector checkpoint .*garbage\.ckpt.: not a torch checkpoint"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], garbage)
    with pytest.raises(CheckpointError, match=r"cannot read checkpoint .*garbage\.ckpt"):
        FailureMonitor.from_checkpoints(garbage, det)
    uncalibrated = _fit_detector(pipeline["features"], "mlp", tmp_path / "plain", calibrate=False)
    with pytest.raises(CheckpointError, match="holds no conformal bands"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], uncalibrated, alpha=0.1)
    # Scores only, or the band of another file.
    assert FailureMonitor.from_checkpoints(pipeline["predictor"], uncalibrated, alpha=None).delta is None
    other = FailureMonitor.from_checkpoints(
        pipeline["predictor"], uncalibrated, alpha=0.1, bands=det.parent / "bands.json"
    )
    assert other.band.alpha == 0.1


def test_predictor_checkpoint_from_python_needs_the_backbone(pipeline, tmp_path):
    torch.manual_seed(0)
    spec = {"class_path": "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone",
            "init_args": {"preset": "tiny", "predictor_preset": "tiny", "action_dim": 4, "chunk_len": 8,
                          "use_state": True, "state_dim": 4, "context_len": 8}}  # fmt: skip
    module = ACPredictorModule(VJEPA2Backbone(**spec["init_args"]), warmup_steps=0)
    ep = pipeline["episodes"]["ep00005"]
    batch = {"frames": torch.from_numpy(ep.frames[:8][None]), "chunks": torch.from_numpy(ep.chunks[:8][None]),
             "states": torch.from_numpy(ep.states[:8][None])}  # fmt: skip
    trainer = Trainer(
        max_steps=1,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
        default_root_dir=tmp_path,
    )
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader([batch], batch_size=None))
    path = tmp_path / "python.ckpt"
    trainer.save_checkpoint(path)
    det = pipeline["detectors"]["mlp"]
    with pytest.raises(CheckpointError, match=r"does not record how its backbone was built.*pass backbone="):
        FailureMonitor.from_checkpoints(path, det)
    # another predictor than the one that made the detector's features: refused unless asked for on purpose
    with pytest.raises(ConfigError, match=r"trained on features of the predictor checkpoint sha256"):
        FailureMonitor.from_checkpoints(path, det, backbone=spec)
    monitor = FailureMonitor.from_checkpoints(path, det, backbone=spec, check_features=False)
    assert torch.equal(
        monitor.backbone.predictor.state_dict()["predictor_embed.weight"],
        module.backbone.predictor.state_dict()["predictor_embed.weight"],
    )
    assert state_dict_digest(monitor.backbone.encoder) == state_dict_digest(module.backbone.encoder)


# -- the replay CLI -----------------------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "foresight_pl", "monitor", "replay", "--threads", "1", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_replay_cli_prints_one_line_per_call_summary_and_figure(pipeline, tmp_path):
    ep = pipeline["episodes"]["ep00002"]
    det = pipeline["detectors"]["transformer"]
    figure = tmp_path / "scores.png"
    result = _cli(
        "--predictor",
        str(pipeline["predictor"]),
        "--detector",
        str(det),
        "--shards",
        str(pipeline["rollouts"]),
        "--episode",
        ep.episode_id,
        "--alpha",
        "0.5",
        "--figure",
        str(figure),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    lines = result.stdout.splitlines()
    rows = [ln.split() for ln in lines if ln[:5].strip().isdigit()]
    assert [int(r[0]) for r in rows] == list(range(ep.num_calls))
    ref = _offline_scores(det, [pipeline["records"][ep.episode_id]["predicted"]])[0]
    np.testing.assert_allclose([float(r[1]) for r in rows], ref, atol=1e-4)  # printed to 4 decimals
    band = load_bands(det).for_alpha(0.5)
    np.testing.assert_allclose([float(r[2]) for r in rows], band_at(band.delta, ep.num_calls), atol=1e-4)
    alarm = first_alarm(ref, band)
    summary = [ln for ln in lines if ln.startswith("summary:")]
    assert len(summary) == 2
    assert (f"first alarm at call {alarm}" if alarm is not None else "no alarm") in summary[0]
    assert "true positive" in summary[0] if alarm is not None else "false negative" in summary[0]
    assert "ms per call on cpu" in summary[1]
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000


def test_replay_summary_only_in_process(pipeline, capsys):
    ep = pipeline["episodes"]["ep00005"]
    code = cli_main(["monitor", "replay", "--predictor", str(pipeline["predictor"]), "--detector",
                     str(pipeline["detectors"]["lstm"]), "--shards", str(pipeline["rollouts"]), "--episode",
                     ep.episode_id, "--summary"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    assert not any(ln[:5].strip().isdigit() for ln in out.splitlines())
    assert f"summary: episode {ep.episode_id} ({ep.num_calls} calls, label 0)" in out


def test_replay_cli_missing_episode_exits_2(pipeline):
    result = _cli(
        "--predictor",
        str(pipeline["predictor"]),
        "--detector",
        str(pipeline["detectors"]["mlp"]),
        "--shards",
        str(pipeline["rollouts"]),
        "--episode",
        "ep99999",
    )
    assert result.returncode == 2
    assert "foresight: error: episode 'ep99999' is not in" in result.stderr
    assert "lists 6 episodes: ep00000" in result.stderr and "Traceback" not in result.stderr


def test_several_detectors_are_averaged_per_call_with_the_given_band(pipeline, tmp_path):
    import json

    from foresight_pl.detectors.mean_head import MeanOfHeads

    dets = [pipeline["detectors"][h] for h in HEADS]
    payload = dict(load_bands(dets[0]).payload)
    bands_file = tmp_path / "bands.json"
    bands_file.write_text(json.dumps(payload))
    monitor = FailureMonitor.from_checkpoints(pipeline["predictor"], dets, alpha=0.5, bands=bands_file)
    assert isinstance(monitor.head, MeanOfHeads) and len(monitor.head.heads) == 3
    xs = [pipeline["records"][e]["predicted"] for e in EPISODES]
    per_member = [_offline_scores(d, xs) for d in dets]
    band = load_bands(bands_file).for_alpha(0.5)
    for j, ep_id in enumerate(EPISODES):
        expected = np.mean([m[j] for m in per_member], axis=0)  # the evaluation's mean_curves
        steps = _replay(monitor, pipeline["episodes"][ep_id])
        scores = np.array([s.score for s in steps])
        np.testing.assert_allclose(scores, expected, atol=1e-5, rtol=0)
        assert not np.allclose(scores, per_member[0][j], atol=1e-3)  # not one member's curve
        assert monitor.first_alarm_call == first_alarm(expected, band)
    # the whole-sequence forward of the mean head equals its incremental steps
    x = torch.from_numpy(np.asarray(xs[0], np.float32))[None]
    state, stepped = monitor.head.init_state(1), []
    for t in range(x.shape[1]):
        logit, state = monitor.head.step(x[:, t], state)
        stepped.append(logit)
    np.testing.assert_allclose(torch.stack(stepped, 1).detach().numpy(), monitor.head(x).detach().numpy(), atol=1e-5)

    with pytest.raises(ConfigError, match="pass bands="):
        FailureMonitor.from_checkpoints(pipeline["predictor"], dets, alpha=0.5)
    smoothed = _fit_detector(pipeline["features"], "mlp", tmp_path / "smoothed", score_smoothing=0.3)
    with pytest.raises(ConfigError, match="smooth their scores differently"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], [dets[0], smoothed], alpha=0.5, bands=bands_file)
    with pytest.raises(ConfigError, match="empty list"):
        FailureMonitor.from_checkpoints(pipeline["predictor"], [], alpha=None)


def test_replay_with_several_detectors_prints_their_mean_and_needs_bands(pipeline, tmp_path, capsys):
    import json

    ep = pipeline["episodes"]["ep00002"]
    dets = [pipeline["detectors"][h] for h in ("mlp", "lstm")]
    bands_file = tmp_path / "bands.json"
    bands_file.write_text(json.dumps(load_bands(dets[0]).payload))
    base = ["monitor", "replay", "--predictor", str(pipeline["predictor"]), "--detector", *map(str, dets),
            "--shards", str(pipeline["rollouts"]), "--episode", ep.episode_id, "--alpha", "0.5"]  # fmt: skip
    assert cli_main([*base, "--bands", str(bands_file)]) == 0
    out = capsys.readouterr().out
    assert "detector MeanOfHeads on predicted features" in out
    rows = [ln.split() for ln in out.splitlines() if ln[:5].strip().isdigit()]
    xs = [pipeline["records"][ep.episode_id]["predicted"]]
    expected = np.mean([_offline_scores(d, xs)[0] for d in dets], axis=0)
    np.testing.assert_allclose([float(r[1]) for r in rows], expected, atol=1e-4)  # printed to 4 decimals
    assert cli_main(base) == 2  # without --bands: a clear error, not one member's band
    assert "pass bands=" in capsys.readouterr().err


def test_two_by_two_pooled_latents_stream_like_the_extraction(pipeline):
    """cpu_small pools z over 2 x 2 patch cells (pool_grid 2: 4·D wide): the monitor scores them as offline."""
    import copy

    from foresight_pl.features.latents import extract_episode_features

    backbone = copy.deepcopy(pipeline["backbone"])
    backbone.pool_grid = 2
    assert backbone.pooled_dim == 4 * backbone.feature_dim
    ep = pipeline["episodes"]["ep00002"]
    with torch.no_grad():
        offline = extract_episode_features(backbone, ep.frames, ep.chunks, ep.states)
    assert offline["predicted"].shape == (ep.num_calls, backbone.pooled_dim)
    torch.manual_seed(2)
    head = LSTMHead(backbone.pooled_dim, hidden_dim=16).eval()
    for kind in ("predicted", "hidden"):
        with torch.no_grad():
            ref = torch.sigmoid(head(offline[kind][None].float()))[0].numpy()
        steps = _replay(FailureMonitor(backbone, head, None, feature_kind=kind), ep)
        np.testing.assert_allclose([s.score for s in steps], ref, atol=1e-5, rtol=0)
    narrow = LSTMHead(backbone.feature_dim, hidden_dim=16)
    with pytest.raises(ConfigError, match=r"backbone latents 384 wide: feature_dim 96, pool_grid 2"):
        FailureMonitor(backbone, narrow, None)


def test_mean_of_heads_refuses_no_heads_and_heads_of_different_widths():
    from foresight_pl.detectors.mean_head import MeanOfHeads

    with pytest.raises(ConfigError, match="expected at least one detector head, found none"):
        MeanOfHeads([])
    with pytest.raises(ConfigError, match=r"features of one width, found widths \[8, 16\]"):
        MeanOfHeads([MLPHead(8, hidden_dim=4), MLPHead(16, hidden_dim=4)])
    with pytest.raises(DataError, match=r"step expects features of shape \(B, 8\)"):
        head = MeanOfHeads([MLPHead(8, hidden_dim=4), LSTMHead(8, hidden_dim=4)])
        head.step(torch.zeros(1, 9), head.init_state(1))
