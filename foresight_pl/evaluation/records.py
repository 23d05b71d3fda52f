"""The per-episode scores file (`scores.jsonl`): every test score and band, so any table can be recomputed.

One JSON object per line, of two kinds:

- ``{"kind": "band", "method", "fold", "alpha", "delta": [δ_0 … δ_{L-1}]}`` — the band of one method in one
  fold at one α, fitted on that fold's calibration successes; beyond its last step it holds its last value.
- ``{"kind": "episode", "method", "fold", "episode_id", "label", "task", "policy", "num_calls",
  "exec_horizon", "failure_onset", "scores": [s_0 … s_{T-1}]}`` — the per-call failure scores of one test
  episode (each episode is in the test set of exactly one fold).

Floats are written with full double precision (float32 scores widen exactly), so reading the file back
gives the very numbers the report was computed from. A band that is +inf (fewer calibration successes than
the finite-sample rank of that α needs: it never alarms) is written as the string "inf".
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.conformal.functional import Band
from foresight_pl.errors import DataError

SCORES_FILE = "scores.jsonl"
_REQUIRED = {
    "band": ("method", "fold", "alpha", "delta"),
    "episode": ("method", "fold", "episode_id", "label", "num_calls", "scores"),
}


@dataclass
class EpisodeScores:
    """Per-call failure scores of one test episode under one method in one fold: scores (T,)."""

    method: str
    fold: int
    episode_id: str
    label: int
    scores: np.ndarray
    task: str = ""
    policy: str = ""
    exec_horizon: int = 1
    failure_onset: int | None = None

    @property
    def num_calls(self) -> int:
        """Number of policy calls T of the episode."""
        return len(self.scores)


@dataclass
class FoldBand:
    """The conformal band of one method in one fold: the one `Band` (conformal.functional) plus where it belongs.

    ``extra`` holds what the scores file records beside δ on the band's line (e.g. q_hat, n_calib).
    """

    method: str
    fold: int
    band: Band
    extra: dict = field(default_factory=dict)

    @classmethod
    def of(cls, method: str, fold: int, alpha: float, delta: Any, extra: dict | None = None) -> FoldBand:
        """A fold band known only by α and its thresholds δ (L,), as the scores file stores it."""
        return cls(method, int(fold), Band.from_delta(alpha, delta), dict(extra or {}))

    @property
    def alpha(self) -> float:
        """Significance level α of the band."""
        return self.band.alpha

    @property
    def delta(self) -> np.ndarray:
        """Thresholds δ_t over the calibrated horizon: (L,)."""
        return self.band.delta

    def at(self, length: int) -> np.ndarray:
        """The band over the first `length` calls, held at its last value beyond its horizon: -> (length,)."""
        return self.band.threshold(length)


@dataclass
class FoldRun:
    """What one (method, fold) produced: test scores, bands and run facts (head or baseline alike)."""

    episodes: list[EpisodeScores]
    bands: list[FoldBand]
    info: dict[str, Any] = field(default_factory=dict)


def safe_dirname(label: str) -> str:
    """A method label as a folder name: every character but letters, digits, '-' and '_' becomes '_'."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in label)


def _floats(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def _check_finite(values: np.ndarray, what: str, where: str) -> None:
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise DataError(f"{where}: {what} must be finite, found {float(values[bad])} at step {bad}")


def write_scores(path: str | Path, episodes: Iterable[EpisodeScores], bands: Iterable[FoldBand]) -> Path:
    """Write bands then episodes to a JSON-lines file; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Written beside and renamed over: an interrupted or refused write leaves the previous file whole.
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("w") as fh:
            for band in bands:
                where = f"band of method {band.method!r} fold {band.fold} alpha {band.alpha}"
                delta = np.asarray(band.delta, dtype=np.float64)
                if delta.ndim != 1 or len(delta) == 0:
                    raise DataError(f"{where}: expected a non-empty 1-D band, found shape {delta.shape}")
                # +inf is legitimate (too few calibration successes for this α: the band never alarms); NaN is not.
                if np.any(np.isnan(delta)):
                    raise DataError(
                        f"{where}: band values must not be NaN, found NaN at step {int(np.argmax(np.isnan(delta)))}"
                    )
                row = {"kind": "band", "method": band.method, "fold": int(band.fold), "alpha": float(band.alpha)}
                row.update(band.extra)
                row["delta"] = [v if math.isfinite(v) else str(v) for v in _floats(delta)]
                fh.write(json.dumps(row) + "\n")
            for ep in episodes:
                where = f"episode {ep.episode_id!r} (method {ep.method!r}, fold {ep.fold})"
                scores = np.asarray(ep.scores, dtype=np.float64)
                if scores.ndim != 1 or len(scores) == 0:
                    raise DataError(f"{where}: expected non-empty scores of shape (T,), found shape {scores.shape}")
                _check_finite(scores, "scores", where)
                if ep.label not in (0, 1):
                    raise DataError(f"{where}: label must be 0 (success) or 1 (failure), found {ep.label!r}")
                row = {
                    "kind": "episode",
                    "method": ep.method,
                    "fold": int(ep.fold),
                    "episode_id": ep.episode_id,
                    "label": int(ep.label),
                    "task": ep.task,
                    "policy": ep.policy,
                    "num_calls": ep.num_calls,
                    "exec_horizon": int(ep.exec_horizon),
                    "failure_onset": None if ep.failure_onset is None else int(ep.failure_onset),
                    "scores": _floats(scores),
                }
                fh.write(json.dumps(row) + "\n")
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def read_scores(path: str | Path) -> tuple[list[EpisodeScores], list[FoldBand]]:
    """Read a scores file back into (episodes, bands), checking every line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"per-episode scores file not found: {path}")
    episodes: list[EpisodeScores] = []
    bands: list[FoldBand] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise DataError(f"{where}: not a JSON object ({err})") from err
            kind = row.get("kind")
            missing = [k for k in _REQUIRED.get(kind, ()) if k not in row]
            if missing:
                raise DataError(f"{where}: {kind} line is missing keys {missing}")
            try:
                if kind == "band":
                    extra = {k: v for k, v in row.items() if k not in {"kind", "method", "fold", "alpha", "delta"}}
                    delta = np.asarray([float(v) for v in row["delta"]], dtype=np.float64)
                    bands.append(FoldBand.of(row["method"], int(row["fold"]), float(row["alpha"]), delta, extra))
                elif kind == "episode":
                    scores = np.asarray(row["scores"], dtype=np.float64)
                    if len(scores) != int(row["num_calls"]):
                        raise DataError(
                            f"{where}: episode {row['episode_id']!r} has num_calls {row['num_calls']} "
                            f"but {len(scores)} scores"
                        )
                    onset = row.get("failure_onset")
                    episodes.append(
                        EpisodeScores(
                            method=row["method"],
                            fold=int(row["fold"]),
                            episode_id=row["episode_id"],
                            label=int(row["label"]),
                            scores=scores,
                            task=row.get("task", ""),
                            policy=row.get("policy", ""),
                            exec_horizon=int(row.get("exec_horizon", 1)),
                            failure_onset=None if onset is None else int(onset),
                        )
                    )
                else:
                    raise DataError(f"{where}: expected kind 'band' or 'episode', found {kind!r}")
            except (TypeError, ValueError) as err:
                raise DataError(f"{where}: malformed {kind} line ({err})") from err
    return episodes, bands


def band_table(bands: Iterable[FoldBand]) -> dict[tuple[str, int, float], FoldBand]:
    """Index bands by (method, fold, α), refusing duplicates."""
    table: dict[tuple[str, int, float], FoldBand] = {}
    for band in bands:
        key = (band.method, band.fold, float(band.alpha))
        if key in table:
            raise DataError(f"two bands for method {band.method!r}, fold {band.fold}, alpha {band.alpha}")
        table[key] = band
    return table


def is_nan(value: float | None) -> bool:
    """True for None or NaN (the report writes undefined metrics as null)."""
    return value is None or (isinstance(value, float) and math.isnan(value))
