"""ConformalCalibration: at fit end, fit the functional band on calibration successes with the best weights."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch

from foresight_pl.conformal.alphas import PAPER_ALPHAS, check_alphas
from foresight_pl.conformal.functional import SCHEMES, Band, fit_bands, successes_only
from foresight_pl.data.io import write_json_atomic
from foresight_pl.errors import CheckpointError, ConfigError, DataError
from foresight_pl.io.checkpoints import safe_load

BANDS_KEY = "foresight_bands"
BANDS_FILE = "bands.json"
BANDS_FORMAT = "foresight-bands"


class ConformalCalibration(pl.Callback):
    """Scores the calibration split's successes with the best checkpoint and fits one band per α.

    The bands go into the best checkpoint (key ``foresight_bands``) and into ``bands.json`` beside it
    (or in the trainer's root dir when no checkpoint was written). Every rank scores the whole
    calibration split (no sharding: it is small and the band must not depend on the world size),
    the bands of rank 0 are broadcast so all ranks hold identical ones (``pl_module.bands``), and
    rank 0 writes the files.

    Args:
        alphas: significance levels of the band grid (default: the paper's 15 values).
        quantile: ``finite_sample`` (rank ⌈(n+1)(1−α)⌉, guarantee) or ``linear`` (reference code).
        modulation: σ_t as ``tfunc`` (the reference) or ``std``.
        split_fraction: share of the calibration successes used for μ_t and σ_t (the rest give q̂).
        scheme: ``split`` (sets A and B, the paper) or ``jackknife`` (every success gives μ, σ and a
            leave-one-out score; for ~10 calibration successes, docs/conformal.md).
        seed: seed of the A/B split of the calibration successes.
        batch_size: episodes per scoring batch.
    """

    def __init__(
        self,
        alphas: Sequence[float] = PAPER_ALPHAS,
        quantile: str = "finite_sample",
        modulation: str = "tfunc",
        split_fraction: float = 0.3,
        seed: int = 0,
        batch_size: int = 64,
        scheme: str = "split",
    ) -> None:
        super().__init__()
        self.alphas = list(check_alphas(alphas, "ConformalCalibration alphas"))
        if quantile not in ("finite_sample", "linear") or modulation not in ("tfunc", "std"):
            raise ConfigError(
                f"ConformalCalibration: quantile must be finite_sample|linear and modulation tfunc|std, "
                f"found {quantile!r}, {modulation!r}"
            )
        if scheme not in SCHEMES:
            raise ConfigError(f"ConformalCalibration: scheme must be one of {list(SCHEMES)}, found {scheme!r}")
        self.quantile = quantile
        self.modulation = modulation
        self.scheme = scheme
        self.split_fraction = split_fraction
        self.seed = seed
        self.batch_size = batch_size
        #: Path of bands.json after fit (rank 0 writes it; the same path on every rank).
        self.bands_path: Path | None = None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Check the calibration split before the first epoch (the datamodule is set up by now)."""
        if stage == "fit":
            dm = trainer.datamodule
            if dm is None or not hasattr(dm, "episodes"):
                raise ConfigError(
                    "ConformalCalibration needs a FeatureDataModule (with episodes('calib')) as trainer data"
                )
            _check_calib(dm, " (checked before training)")

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Fit the bands with the best weights, store them in the checkpoint and bands.json."""
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "episodes"):
            raise ConfigError("ConformalCalibration needs a FeatureDataModule (with episodes('calib')) as trainer data")
        ckpt_cb = trainer.checkpoint_callback
        best = Path(ckpt_cb.best_model_path) if ckpt_cb is not None and ckpt_cb.best_model_path else None
        payload = self._fit(trainer, pl_module, dm, best)
        # Rank 0's bands everywhere: identical on every rank even if float kernels differed.
        payload = trainer.strategy.broadcast(payload, src=0)
        pl_module.bands = payload
        out_dir = best.parent if best is not None else Path(trainer.default_root_dir)
        self.bands_path = out_dir / BANDS_FILE
        if trainer.is_global_zero:
            out_dir.mkdir(parents=True, exist_ok=True)
            if best is not None:
                _add_to_checkpoint(best, payload)
            write_json_atomic(self.bands_path, payload)
        trainer.strategy.barrier("foresight_bands_written")

    def _fit(self, trainer: pl.Trainer, pl_module: Any, dm: Any, best: Path | None) -> dict[str, Any]:
        episodes, where, ids, labels = _check_calib(dm)
        state = None
        if best is not None:
            # Score with the best weights, then put the last ones back: fit end should not swap weights.
            state = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
            ckpt = safe_load(best, "best checkpoint", map_location=pl_module.device, mmap=False)
            pl_module.load_state_dict(ckpt["state_dict"])
        try:
            scores = pl_module.score_episodes(episodes, self.batch_size)
        finally:
            if state is not None:
                pl_module.load_state_dict(state)
        succ = successes_only(scores, labels, where, ids)
        bands = fit_bands(
            succ,
            self.alphas,
            quantile=self.quantile,
            modulation=self.modulation,
            split_fraction=self.split_fraction,
            seed=self.seed,
            scheme=self.scheme,
        )
        hp = dict(pl_module.hparams)
        return {
            "format": BANDS_FORMAT,
            "version": 1,
            "checkpoint": best.name if best is not None else None,
            "head": hp.get("head"),
            # the band holds only for scores smoothed the same way (the monitor reads this)
            "score_smoothing": hp.get("score_smoothing"),
            "feature_kind": getattr(dm, "kind", None),
            "features_backbone": getattr(getattr(dm, "index", None), "backbone", None),  # what made the features
            "round": getattr(dm, "round", None),
            "quantile": self.quantile,
            "modulation": self.modulation,
            "split_fraction": self.split_fraction,
            "scheme": self.scheme,
            "seed": self.seed,
            "n_calib_episodes": len(episodes),
            "n_calib_successes": len(succ),
            "calib_episode_ids": [e for e, y in zip(ids, labels) if y == 0],
            "bands": [b.to_dict() for b in bands],
        }


def _check_calib(dm: Any, when: str = "") -> tuple[list[dict[str, Any]], str, list[str], list[int]]:
    """The calibration episodes, their ids and labels; DataError if there is no success to calibrate on."""
    episodes = dm.episodes("calib")
    where = f"calibration split (round {getattr(dm, 'round', '?')})"
    ids = [e["episode_id"] for e in episodes]
    labels = [int(e["label"]) for e in episodes]
    if not episodes:
        raise DataError(f"{where}: no episodes to calibrate the band on (the split is empty){when}")
    if 0 not in labels:
        raise DataError(
            f"{where}: the band is calibrated on successful episodes (label 0), found none among "
            f"{len(episodes)} episodes, all failures (episodes {ids[:5]}{'…' if len(ids) > 5 else ''}){when}"
        )
    return episodes, where, ids, labels


def _add_to_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    ckpt = safe_load(path, "best checkpoint", mmap=False)  # rewritten below: no mapped storages
    ckpt[BANDS_KEY] = payload
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)


class BandSet:
    """The bands of one detector (from bands.json or a checkpoint), looked up by α."""

    def __init__(self, payload: dict[str, Any], where: str = "bands") -> None:
        if not isinstance(payload, dict):
            raise DataError(
                f"{where}: expected a JSON object of format {BANDS_FORMAT!r}, found a {type(payload).__name__}"
            )
        if payload.get("format") != BANDS_FORMAT:
            raise DataError(f"{where}: expected format {BANDS_FORMAT!r}, found {payload.get('format')!r}")
        self.payload = payload
        if not isinstance(payload.get("bands"), list) or not all(isinstance(b, dict) for b in payload["bands"]):
            raise DataError(f"{where}: bands: expected a list of band objects, found {payload.get('bands')!r:.80}")
        try:
            self.bands = [Band.from_dict(b) for b in payload["bands"]]
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{where}: a band is malformed ({type(err).__name__}: {err})") from None
        self.where = where

    @property
    def alphas(self) -> list[float]:
        """The α of every band, in stored order."""
        return [b.alpha for b in self.bands]

    def for_alpha(self, alpha: float) -> Band:
        """The band fitted at α (matched to 1e-9); DataError listing the available α otherwise."""
        for b in self.bands:
            if abs(b.alpha - float(alpha)) < 1e-9:
                return b
        raise DataError(f"{self.where}: no band for alpha={alpha}; available: {self.alphas}")


def load_bands(path: str | Path) -> BandSet:
    """Bands from a bands.json file or from a detector checkpoint's ``foresight_bands`` key."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"bands file or checkpoint {path} not found")
    if path.suffix == ".json":
        try:
            payload = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as err:
            raise DataError(f"{path}: not valid JSON ({err})") from None
        return BandSet(payload, str(path))
    ckpt = safe_load(path, "bands checkpoint")  # weights_only=True: a bands file cannot run code
    if not isinstance(ckpt, dict) or BANDS_KEY not in ckpt:
        raise CheckpointError(
            f"{path}: checkpoint has no {BANDS_KEY!r} key (was it trained with the ConformalCalibration callback?)"
        )
    return BandSet(ckpt[BANDS_KEY], str(path))
