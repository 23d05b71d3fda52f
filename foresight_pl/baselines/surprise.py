"""Surprise: the world model's own prediction error, read as a departure from the successes' per-call profile.

For any backbone, at call t ≥ 1 the AC predictor's latent after call t − 1, z_p(t−1) (its prediction of the
next latent), is compared with the encoder latent that arrived, z_h(t):

    e_t = (1/D) Σ_d (z_p(t−1)_d − z_h(t)_d)²                  (mean squared error over the D latent values)
    z_t = (e_t − μ_t) / σ_t                                    (μ_t, σ_t: the calibration successes' e at call t)
    s_t = |z_t| (both) | max(z_t, 0) (above) | max(−z_t, 0) (below),      s_0 = 0

Raw surprise need not rise on failures (issue 31: successes move objects, failures often stall, so their error is
*lower*); the score is how far a rollout's error departs from what successes show at that call. Call 0 has no
prediction (there is no z_p(−1)): s_0 = 0, "no departure measured", the floor of every direction's score, so it
never decides a rollout's max or an alarm unless the whole rollout stays on the successes' side. μ_t, σ_t (ddof 0,
σ ≥ 1e-8) are over the calibration successes that reach call t, held at their last value beyond the longest. The
same calibration successes then fit the functional band on s (as the standardised per-call probe does).

``direction: auto`` picks above or below (ties: above) by the rollout ROC-AUC of max_t s_t on the train + val
rollouts (both classes, scored with the calibration profile): never on the test fold.

Input: the feature kind ``predicted+hidden``, i.e. x_t = [z_p(t), z_h(t)] per call, offline (feature shards)
and online (:class:`FailureMonitor` with ``feature_kind="predicted+hidden"`` and :class:`SurpriseHead`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from foresight_pl.baselines.base import Baseline, Episode
from foresight_pl.detectors.base import DetectorHead
from foresight_pl.errors import ConfigError, DataError

DIRECTIONS = ("both", "above", "below", "auto")
#: The feature kind surprise reads: z_p(t) then z_h(t), concatenated per call.
FEATURES = "predicted+hidden"
PROFILE_FILE = "surprise.json"
PROFILE_FORMAT = "foresight-surprise/1"


# -- the maths (pure numpy) ----------------------------------------------------------------------------


def split_latents(x: Any, where: str = "surprise") -> tuple[np.ndarray, np.ndarray]:
    """[z_p | z_h] per call -> z_p, z_h: (T, 2D) -> (T, D), (T, D)."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[1] % 2:
        raise DataError(
            f"{where}: expected features {FEATURES!r} of shape (T, 2·D) (z_p then z_h per call), found {a.shape}"
        )
    d = a.shape[1] // 2
    return a[:, :d], a[:, d:]


def prediction_errors(zp: np.ndarray, zh: np.ndarray) -> np.ndarray:
    """e_t = mean_d (z_p(t−1) − z_h(t))² for t = 1..T−1: (T, D), (T, D) -> (T − 1,) (entry k is call k + 1)."""
    return np.mean((zp[:-1] - zh[1:]) ** 2, axis=1)


def error_profile(errors: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """μ_t, σ_t (ddof 0, σ ≥ 1e-8) over the error curves reaching call t: K × (T_k − 1,) -> (L,), (L,), call 1..L."""
    from foresight_pl.baselines.probes import per_call_moments

    curves = [np.asarray(e, dtype=np.float64) for e in errors if len(e) > 0]
    if not curves:
        raise DataError(
            f"surprise: the calibration successes give no prediction error (found {len(errors)} successes, none "
            "with 2 or more calls; call 0 has no prediction)"
        )
    return per_call_moments(curves)


def departure(errors: np.ndarray, mu: np.ndarray, sigma: np.ndarray, direction: str) -> np.ndarray:
    """Scores s_0 = 0, s_t = f((e_t − μ_t)/σ_t) for t ≥ 1 (f by direction): (T − 1,) -> (T,)."""
    if direction not in DIRECTIONS[:3]:
        raise ConfigError(f"surprise direction: expected one of {list(DIRECTIONS[:3])} here, found {direction!r}")
    idx = np.minimum(np.arange(len(errors)), len(mu) - 1)  # beyond the longest success: μ, σ held
    z = (np.asarray(errors, dtype=np.float64) - mu[idx]) / sigma[idx]
    dep = {"both": np.abs(z), "above": np.maximum(z, 0.0), "below": np.maximum(-z, 0.0)}[direction]
    return np.concatenate([[0.0], dep])


def surprise_scores(x: Any, mu: np.ndarray, sigma: np.ndarray, direction: str) -> np.ndarray:
    """One rollout's surprise curve from its [z_p | z_h] features: (T, 2D) -> (T,)."""
    return departure(prediction_errors(*split_latents(x)), mu, sigma, direction)


def choose_direction(
    errors: Sequence[np.ndarray], labels: Sequence[int], mu: np.ndarray, sigma: np.ndarray
) -> tuple[str, dict[str, float]]:
    """above or below (ties: above) by the rollout ROC-AUC of max_t s_t on labelled rollouts: -> (direction, AUCs)."""
    from foresight_pl.evaluation.metrics import max_scores, roc_auc

    y = np.asarray(labels, dtype=np.int64)
    aucs = {d: roc_auc(y, max_scores([departure(e, mu, sigma, d) for e in errors])) for d in ("above", "below")}
    if any(np.isnan(v) for v in aucs.values()):
        raise DataError(
            f"surprise direction auto: the train + val rollouts need both classes to choose a sign, found "
            f"{int((y == 1).sum())} failures and {int((y == 0).sum())} successes; set direction: both | above | below"
        )
    return ("above" if aucs["above"] >= aucs["below"] else "below"), aucs


# -- the baseline ----------------------------------------------------------------------------------------


class SurpriseBaseline(Baseline):
    """Surprise as a success-only method of ``foresight evaluate`` (features ``predicted+hidden``).

    Nothing is trained: ``set_calibration`` takes μ_t, σ_t from the calibration successes; with ``direction:
    auto`` it also picks the sign on the train + val rollouts (then the method reads failures' labels and is
    not success-only).
    """

    key, display = "surprise", "Surprise"
    online = True
    calibration = "fcp"
    features = FEATURES  # the runner resolves `features: auto` to this and refuses any other kind

    def __init__(self, input_dim: int, *, direction: str = "both", **kwargs: Any) -> None:
        super().__init__(input_dim, **kwargs)
        if direction not in DIRECTIONS:
            raise ConfigError(f"baseline surprise: direction must be one of {list(DIRECTIONS)}, found {direction!r}")
        if input_dim % 2:
            raise ConfigError(
                f"baseline surprise: reads {FEATURES!r} (z_p then z_h, equal widths), found an odd width {input_dim}"
            )
        self.direction_requested = direction
        self.direction = None if direction == "auto" else direction
        self.success_only = direction != "auto"
        self.uses_val = direction == "auto"  # the sign is chosen on train + val, never on the test fold
        self._labelled: list[Episode] = []
        self.mu: np.ndarray | None = None
        self.sigma: np.ndarray | None = None

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Nothing to train; with direction auto, keep the train + val rollouts to choose the sign on."""
        if self.direction_requested == "auto":
            self._labelled = [*train, *(val or [])]
            self._record(self._labelled)
        self.info = {"best_val_auroc": None, "epochs": None, "direction_requested": self.direction_requested}
        return self.info

    def set_calibration(self, successes: Sequence[Episode]) -> None:
        """μ_t, σ_t of the calibration successes' prediction errors (and the sign, for auto)."""
        bad = [e["episode_id"] for e in successes if int(e["label"]) != 0]
        if bad:
            raise DataError(
                f"baseline surprise: the calibration profile takes successes only, found failures {bad[:5]}"
            )
        self.mu, self.sigma = error_profile([self._errors(e) for e in successes])
        if self.direction_requested == "auto":
            errs = [self._errors(e) for e in self._labelled]
            self.direction, aucs = choose_direction(
                errs, [int(e["label"]) for e in self._labelled], self.mu, self.sigma
            )
            self.info["direction_auroc"] = aucs  # train + val rollouts only
        self.info.update({"direction": self.direction, "n_profile": len(successes), "profile_calls": len(self.mu)})

    def _errors(self, episode: Episode) -> np.ndarray:
        return prediction_errors(*split_latents(episode["x"], f"surprise, episode {episode.get('episode_id')!r}"))

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Surprise curves: E episodes -> E arrays (T_i,)."""
        if self.mu is None or self.sigma is None or self.direction is None:
            raise ConfigError("baseline surprise: score() before set_calibration() (no success profile yet)")
        return [departure(self._errors(e), self.mu, self.sigma, self.direction) for e in episodes]

    def profile(self) -> dict[str, Any]:
        """The fitted profile as a JSON-ready dict (what :meth:`SurpriseHead.from_profile` reads)."""
        if self.mu is None or self.sigma is None:
            raise ConfigError("baseline surprise: no profile before set_calibration()")
        return {"format": PROFILE_FORMAT, "feature_kind": FEATURES, "latent_dim": self.input_dim // 2,
                "direction": self.direction, "direction_requested": self.direction_requested,
                "first_call": 1, "mu": self.mu.tolist(), "sigma": self.sigma.tolist()}  # fmt: skip

    def save(self, run_dir: Path, bands: Sequence[Any]) -> None:
        """Write ``surprise.json`` (profile + the fold's bands per α) for the online monitor."""
        payload = self.profile()
        payload["bands"] = {
            str(b.alpha): [float(v) if np.isfinite(v) else str(v) for v in np.asarray(b.delta)] for b in bands
        }  # fmt: skip  (an infinite threshold, rank > n, as the string "inf")
        (Path(run_dir) / PROFILE_FILE).write_text(json.dumps(payload, allow_nan=False) + "\n")


# -- online: a streaming head for FailureMonitor --------------------------------------------------------


class SurpriseHead(DetectorHead):
    """Surprise as a streaming head: x_t = [z_p(t), z_h(t)] -> s_t; state = (t, z_p(t−1)).

    ``emits_scores``: its outputs are the scores themselves (no sigmoid), so FailureMonitor compares them with
    the band as they are. Arithmetic in float64 whatever the module's dtype (μ, σ are kept in float64), as the
    offline scores.
    """

    name = "surprise"
    emits_scores = True

    def __init__(self, latent_dim: int, mu: Any, sigma: Any, direction: str) -> None:
        super().__init__()
        if direction not in DIRECTIONS[:3]:
            raise ConfigError(f"SurpriseHead direction: expected one of {list(DIRECTIONS[:3])}, found {direction!r}")
        mu_t, sigma_t = torch.as_tensor(mu, dtype=torch.float64), torch.as_tensor(sigma, dtype=torch.float64)
        if mu_t.ndim != 1 or mu_t.numel() == 0 or mu_t.shape != sigma_t.shape or bool((sigma_t <= 0).any()):
            raise ConfigError(
                f"SurpriseHead: expected μ, σ of one length L ≥ 1 with σ > 0, found {tuple(mu_t.shape)}, "
                f"{tuple(sigma_t.shape)}"
            )
        self.latent_dim = int(latent_dim)
        self.input_dim = 2 * self.latent_dim
        self.direction = direction
        # Plain float64 attributes, not buffers: FailureMonitor's .to(dtype=float32) must not round μ, σ (with σ
        # at its 1e-8 floor a rounded μ would move z by ~10); moved to the input's device when used.
        self.mu, self.sigma = mu_t, sigma_t

    @classmethod
    def from_profile(cls, profile: Mapping[str, Any]) -> SurpriseHead:
        """From :meth:`SurpriseBaseline.profile` (or a ``surprise.json``)."""
        if profile.get("format") != PROFILE_FORMAT:
            raise ConfigError(f"surprise profile: expected format {PROFILE_FORMAT!r}, found {profile.get('format')!r}")
        return cls(int(profile["latent_dim"]), profile["mu"], profile["sigma"], str(profile["direction"]))

    def _dep(self, e: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        if self.mu.device != e.device:
            self.mu, self.sigma = self.mu.to(e.device), self.sigma.to(e.device)
        idx = torch.clamp(torch.as_tensor(t, device=e.device) - 1, max=self.mu.numel() - 1)
        z = (e - self.mu[idx]) / self.sigma[idx]
        if self.direction == "both":
            return z.abs()
        return torch.clamp(z if self.direction == "above" else -z, min=0.0)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-call surprise scores (float64): (B, T, 2D), mask (B, T) -> (B, T)."""
        self.check_input(x, mask)
        zp, zh = x[..., : self.latent_dim].double(), x[..., self.latent_dim :].double()
        e = ((zp[:, :-1] - zh[:, 1:]) ** 2).mean(-1)  # (B, T − 1): calls 1..T−1
        calls = torch.arange(1, x.shape[1], device=x.device)
        return torch.cat([e.new_zeros(x.shape[0], 1), self._dep(e, calls)], dim=1)

    def scores(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The scores are the outputs (no sigmoid): (B, T, 2D) -> (B, T)."""
        return self.forward(x, mask)

    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> tuple[int, torch.Tensor | None]:
        """(calls seen, z_p of the last call): (0, None)."""
        return 0, None

    def step(self, x_t: torch.Tensor, state: tuple[int, torch.Tensor | None]) -> tuple[torch.Tensor, Any]:
        """One call: (B, 2D), (t, z_p(t−1)) -> scores (B,) float64, (t + 1, z_p(t))."""
        self.check_step_input(x_t)
        t, prev = state
        zp, zh = x_t[:, : self.latent_dim].double(), x_t[:, self.latent_dim :].double()
        if prev is None:  # call 0: no prediction yet
            s = zp.new_zeros(x_t.shape[0])
        else:
            s = self._dep(((prev - zh) ** 2).mean(-1), t)
        return s, (t + 1, zp.clone())


def load_surprise(path: str | Path, alpha: float | None = None) -> tuple[SurpriseHead, np.ndarray | None]:
    """A fold's ``surprise.json`` -> (SurpriseHead, the band δ at α, or None for alpha None)."""
    p = Path(path)
    try:
        payload = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read surprise profile {p}: {err}") from err
    head = SurpriseHead.from_profile(payload)
    if alpha is None:
        return head, None
    bands = payload.get("bands") or {}
    match = [k for k in bands if abs(float(k) - alpha) < 1e-9]
    if not match:
        raise DataError(f"{p}: no band at α = {alpha}; calibrated α: {sorted(float(k) for k in bands)}")
    return head, np.array([float(v) for v in bands[match[0]]], dtype=np.float64)


def surprise_monitor(
    predictor_ckpt: str | Path | None,
    profile: str | Path,
    alpha: float | None = 0.1,
    *,
    backbone: Any = None,
    **monitor_kwargs: Any,
) -> Any:
    """A FailureMonitor scoring surprise: the AC predictor checkpoint (or ``backbone``) + a fold's ``surprise.json``.

    ``monitor_kwargs`` go to :class:`FailureMonitor` (device, dtype, frame_size, record_timings, on_nonfinite).
    """
    from foresight_pl.monitor.failure_monitor import FailureMonitor, load_backbone

    head, delta = load_surprise(profile, alpha)
    bb = load_backbone(predictor_ckpt, backbone)
    return FailureMonitor(bb, head, delta, feature_kind=FEATURES, **monitor_kwargs)
