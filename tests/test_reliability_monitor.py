"""The monitor never turns NaN into "no alarm": non-finite checkpoints refused, on_nonfinite raise|alarm (issue 12 #1).

Tiny in-memory models (the V-JEPA 2 test preset and an MLP head); checkpoints are the dicts Lightning writes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.detectors.mlp import MLPHead
from foresight_pl.errors import CheckpointError, ConfigError, DataError
from foresight_pl.monitor.failure_monitor import FailureMonitor, load_backbone, load_detector


@pytest.fixture(scope="module")
def backbone():
    torch.manual_seed(0)
    return VJEPA2Backbone.tiny_for_tests().eval()


def _inputs(bb, seed=0):
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 255, size=(64, 64, 3), dtype=np.uint8)
    return frame, rng.normal(size=(bb.chunk_len, bb.action_dim)).astype(np.float32), np.zeros(5, np.float32)


def _nan_head(bb):
    head = MLPHead(input_dim=bb.feature_dim, hidden_dim=8)
    with torch.no_grad():
        head.net[-1].bias.fill_(float("nan"))  # a diverged head: every logit is NaN
    return head


def test_nonfinite_score_raises_by_default_and_changes_nothing(backbone):
    mon = FailureMonitor(backbone, _nan_head(backbone), band=[0.5] * 4)
    mon.reset("ep7")
    with pytest.raises(DataError) as err:
        mon.step(*_inputs(backbone))
    assert "t=0 (episode ep7)" in str(err.value) and "non-finite" in str(err.value) and "on_nonfinite" in str(err.value)
    assert mon.t == 0 and mon.first_alarm_call is None  # the call was not accepted


def test_nonfinite_score_alarms_when_asked(backbone):
    mon = FailureMonitor(backbone, _nan_head(backbone), band=[0.99] * 4, on_nonfinite="alarm")
    mon.reset("ep7")
    step = mon.step(*_inputs(backbone))
    assert math.isnan(step.score) and step.crossed and step.alarm and step.first_alarm_call == 0
    assert mon.step(*_inputs(backbone, 1)).alarm  # latched


def test_on_nonfinite_is_checked(backbone):
    with pytest.raises(ConfigError, match="on_nonfinite"):
        FailureMonitor(backbone, MLPHead(input_dim=backbone.feature_dim), on_nonfinite="ignore")


def test_checkpoints_with_nonfinite_weights_are_refused(backbone, tmp_path):
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.predictor.module import ACPredictorModule

    state = {k: v.clone() for k, v in ACPredictorModule(backbone).state_dict().items()}
    name = next(k for k in state if k.startswith("backbone.predictor.") and state[k].is_floating_point())
    state[name].view(-1)[0] = float("inf")
    pred = tmp_path / "pred.ckpt"
    torch.save({"state_dict": state, "pytorch-lightning_version": "2.6.6", "hyper_parameters": {}}, pred)
    with pytest.raises(CheckpointError) as err:
        load_backbone(pred, backbone)
    assert str(pred) in str(err.value) and name in str(err.value) and "non-finite" in str(err.value)

    det = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8}, input_dim=backbone.feature_dim)
    dstate = {k: v.clone() for k, v in det.state_dict().items()}
    dname = next(iter(dstate))
    dstate[dname].view(-1)[0] = float("nan")
    path = tmp_path / "det.ckpt"
    torch.save({"state_dict": dstate, "pytorch-lightning_version": "2.6.6", "hyper_parameters": dict(det.hparams)},
               path)  # fmt: skip
    with pytest.raises(CheckpointError) as err:
        load_detector(path)
    assert str(path) in str(err.value) and dname in str(err.value) and "non-finite" in str(err.value)
