"""The baseline registry (name -> class and preset) and the reference-probe wrapper.

Methods live one family per module: safe.py (SAFE-MLP, SAFE-LSTM), logpzo.py (FAIL-Detect logpZO), rnd.py
(RND, RND-OtAt, SAFE RND), gauge.py (Gauge-style), surprise.py (Surprise); the probes' maths is probes.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from foresight_pl.baselines.base import Baseline, Episode, _labels
from foresight_pl.baselines.gauge import GaugeStyleBaseline
from foresight_pl.baselines.logpzo import LogpZOBaseline
from foresight_pl.baselines.rnd import RNDBaseline
from foresight_pl.baselines.safe import SAFE_LR_GRID, SAFE_REG_GRID, SafeLSTMBaseline, SafeMLPBaseline
from foresight_pl.baselines.surprise import SurpriseBaseline
from foresight_pl.errors import ConfigError

__all__ = [
    "BASELINES", "SAFE_LR_GRID", "SAFE_REG_GRID", "Baseline", "GaugeStyleBaseline", "LogpZOBaseline",
    "ProbeBaseline", "RNDBaseline", "SafeLSTMBaseline", "SafeMLPBaseline", "SurpriseBaseline", "create_baseline",
    "display_name",
]  # fmt: skip


# -- probes (foresight_pl.baselines.probes, written on the quality branch) -------------------------------


class ProbeBaseline(Baseline):
    """A reference logistic probe of probes.PROBES, fitted on the train part (both classes).

    Fraction probes (25 / 50 / 100 %) read one call located with the episode length: **not online**.
    The standardised per-call probe takes μ_t, σ_t from the calibration successes (set_calibration).
    """

    key, display = "probe", "probe"
    online = True

    def __init__(self, input_dim: int, *, probe: str = "per-call probe, max", C: float = 1.0, **kwargs: Any) -> None:
        from foresight_pl.baselines.probes import PROBES

        super().__init__(input_dim, **kwargs)
        if probe not in PROBES:
            raise ConfigError(f"baseline probe: unknown probe {probe!r}; expected one of {list(PROBES)}")
        self.probe, self.C = probe, float(C)
        self.success_only = False
        self.online = not PROBES[probe][2]  # instance fact: fraction probes look at the end of the episode
        self._train: tuple[list[np.ndarray], np.ndarray] | None = None
        self._calib: list[np.ndarray] | None = None

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Keep the training episodes (the probe's Newton solve is deterministic; it runs when scoring)."""
        self._record(train)
        self._train = ([np.asarray(e["x"], dtype=np.float64) for e in train], _labels(train).numpy())
        self.info = {"best_val_auroc": None, "epochs": None, "probe": self.probe, "C": self.C}
        return self.info

    def set_calibration(self, successes: Sequence[Episode]) -> None:
        """Calibration successes for the standardised per-call probe (ignored by the others)."""
        self._calib = [np.asarray(e["x"], dtype=np.float64) for e in successes]

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Probe score curves: E episodes -> E arrays (T_i,)."""
        from foresight_pl.baselines.probes import run_probe

        if self._train is None:
            raise ConfigError("baseline probe: score() before fit()")
        test = [np.asarray(e["x"], dtype=np.float64) for e in episodes]
        return run_probe(self.probe, *self._train, test, calib_successes=self._calib, C=self.C)


# -- registry ------------------------------------------------------------------------------------------

#: name -> (class, preset keyword arguments). Config `args` override the preset.
BASELINES: dict[str, tuple[type[Baseline], dict[str, Any], str]] = {
    "safe_mlp": (SafeMLPBaseline, {}, "SAFE-MLP"),
    "safe_lstm": (SafeLSTMBaseline, {}, "SAFE-LSTM"),
    "logpzo": (LogpZOBaseline, {}, "FAIL-Detect logpZO"),
    "safe_logpzo": (LogpZOBaseline, {"predictors": "success_failure", "batch_size": 32}, "SAFE logpZO"),
    "rnd_otat": (
        RNDBaseline,
        {"net": "unet", "reduce": "sum", "epochs": 200, "batch_size": 128},
        "FAIL-Detect RND-OtAt",
    ),
    "rnd": (RNDBaseline, {"net": "mlp", "reduce": "sum"}, "RND"),
    "safe_rnd": (
        RNDBaseline,
        {"net": "unet", "reduce": "mean", "predictors": "success_failure", "epochs": 200, "batch_size": 32},
        "SAFE RND",
    ),
    "gauge": (GaugeStyleBaseline, {}, "Gauge-style"),
    "surprise": (SurpriseBaseline, {}, "Surprise"),
    "probe_25": (ProbeBaseline, {"probe": "early-call probe (25 %)"}, "Probe @25 % (not online)"),
    "probe_50": (ProbeBaseline, {"probe": "mid-call probe (50 %)"}, "Probe @50 % (not online)"),
    "probe_100": (ProbeBaseline, {"probe": "last-call probe (100 %)"}, "Probe @100 % (not online)"),
    "probe_max": (ProbeBaseline, {"probe": "per-call probe, max"}, "Per-call probe, max"),
    "probe_std_max": (ProbeBaseline, {"probe": "per-call probe, standardised, max"}, "Per-call probe, std. max"),
}


def baseline_names() -> list[str]:
    """Every registered baseline name."""
    return sorted(BASELINES)


def check_baseline_name(name: str) -> None:
    """ConfigError naming the known baselines (and close matches) for an unknown name."""
    if name not in BASELINES:
        import difflib

        close = difflib.get_close_matches(name, BASELINES, n=3)
        hint = f"; did you mean {close}?" if close else ""
        raise ConfigError(f"unknown baseline {name!r}: expected one of {baseline_names()}{hint}")


def create_baseline(name: str, input_dim: int, **kwargs: Any) -> Baseline:
    """Build a registered baseline with its preset, overridden by kwargs."""
    check_baseline_name(name)
    cls, preset, _ = BASELINES[name]
    try:
        return cls(input_dim, **{**preset, **kwargs})
    except TypeError as err:
        raise ConfigError(f"baseline {name!r}: bad arguments {sorted(kwargs)}: {err}") from err


def display_name(name: str) -> str:
    """The row name of a registered baseline (e.g. 'SAFE-MLP')."""
    check_baseline_name(name)
    return BASELINES[name][2]
