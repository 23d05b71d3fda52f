"""No checkpoint runs code, every bad checkpoint is a one-line CheckpointError naming the file (issue 12 #2, #3).

The payload is a torch.save'd dict that looks like a Lightning checkpoint but also holds an object whose
``__reduce__`` creates a marker file when it is unpickled. Every load path must refuse it with a
CheckpointError and the marker must never appear. TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 turns every
torch.load that does *not* pass weights_only=True explicitly into a full unpickle, so a path that relies
on torch's default is caught too.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from foresight_pl.cli import main as cli_main
from foresight_pl.conformal.callback import load_bands
from foresight_pl.data.splits import make_splits
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.errors import CheckpointError

ROOT = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this creates `marker` (harmless stand-in for arbitrary code)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _payload_ckpt(path: Path, marker: Path) -> Path:
    obj = {
        "state_dict": {"w": torch.zeros(2)},
        "pytorch-lightning_version": "2.6.6",
        "hyper_parameters": {"head": "mlp"},
        "foresight_bands": {"format": "foresight-bands", "bands": []},
        "payload": _Payload(marker),
    }
    torch.save(obj, path)
    return path


@pytest.fixture
def payload(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    marker = tmp_path / "PAYLOAD_RAN"
    return SimpleNamespace(ckpt=_payload_ckpt(tmp_path / "evil.ckpt", marker), marker=marker)


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rel_feat")
    index = write_synthetic_features(out, 8, 12, seed=0, min_calls=6, max_calls=8)
    make_splits(SimpleNamespace(episodes=index.episodes, dataset="synthetic"), seed=0).to_path(out)
    return out


def _refused(fn, payload) -> str:
    with pytest.raises(CheckpointError) as err:
        fn()
    assert not payload.marker.exists(), "the checkpoint's payload ran"
    msg = str(err.value)
    assert str(payload.ckpt) in msg and "\n" not in msg
    return msg


def test_payload_refused_by_bands(payload):
    msg = _refused(lambda: load_bands(payload.ckpt), payload)
    assert "never unpickles" in msg


def test_payload_refused_by_init_from(payload):
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
    from foresight_pl.predictor.module import ACPredictorModule

    _refused(lambda: ACPredictorModule(VJEPA2Backbone.tiny_for_tests(), init_from=str(payload.ckpt)), payload)


def test_payload_refused_by_extract_predictor_checkpoint(payload):
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
    from foresight_pl.features.extraction import FeatureExtractor

    _refused(lambda: FeatureExtractor(None, predictor_checkpoint=str(payload.ckpt)), payload)
    _refused(lambda: FeatureExtractor(VJEPA2Backbone.tiny_for_tests(), str(payload.ckpt)), payload)


def test_payload_refused_by_monitor_predictor_and_detector(payload):
    from foresight_pl.monitor.failure_monitor import load_backbone, load_detector

    _refused(lambda: load_backbone(payload.ckpt), payload)
    _refused(lambda: load_detector(payload.ckpt), payload)


@pytest.mark.parametrize("verb", ["fit", "validate"])
def test_payload_refused_by_ckpt_path(verb, payload, features, tmp_path, capsys):
    rc = cli_main([
        verb, "--config", str(ROOT / "configs/detector/mlp.yaml"), f"--data.features_dir={features}",
        "--trainer.max_epochs=1", "--trainer.logger=false", "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={tmp_path / 'run'}", f"--ckpt_path={payload.ckpt}",
    ])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and not payload.marker.exists()
    assert "Traceback" not in err and str(payload.ckpt) in err and "never unpickles" in err
    assert len(err.strip().splitlines()) == 1, err


def test_payload_refused_by_monitor_replay_cli(payload, tiny_rollouts, capsys):
    rc = cli_main(["monitor", "replay", "--predictor", str(payload.ckpt), "--detector", str(payload.ckpt),
                   "--shards", str(tiny_rollouts), "--episode", "ep00000", "--summary"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and not payload.marker.exists() and "never unpickles" in err, err
