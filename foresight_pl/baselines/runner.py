"""Baselines inside `foresight evaluate`: per fold, the same split parts, calibration and records as the heads.

For every round r and every configured baseline:

1. the round's train / val / calib / test episodes are read from the feature shards (the heads' split file,
   so the splits are identical); action chunks or pooled pixels come from the rollout shards when needed;
2. the baseline is fitted on the train part — its successes only for success-only methods (FAIL-Detect
   logpZO, RND, RND-OtAt, Gauge-style); supervised methods (SAFE) also get the val part for selection;
3. the calib part is scored and its successes give, per α of the grid, either the functional band
   (conformal.functional.fit_bands, the heads' calibration, same quantile and seed) or a constant threshold
   on running-max scores (conformal_quantile of the successes' max scores: split CP on the max-so-far score);
4. the test part is scored; scores and bands become the same EpisodeScores / Band records as a head's, so
   the report, α selection and figures treat baselines and heads alike.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.errors import ConfigError, DataError

CALIBRATIONS = ("fcp", "max")
#: Feature kinds a baseline may read: the feature shards' kinds, or pooled pixels from the rollout frames.
PIXELS = "pixels"


AUTO = "auto"


def resolve_auto_features(features_dir: str | Path | None, rollouts: str | Path | None = None) -> str | None:
    """`auto` -> policy where the feature shards carry it, else hidden (the paper's adaptation). Before the
    features exist (per-fold retraining) the rollout index decides: extraction copies a policy embedding
    when the rollouts have one. None when neither index exists yet."""
    import json

    from foresight_pl.features.shards import INDEX_FILE, read_feature_index

    if features_dir and (Path(features_dir) / INDEX_FILE).is_file():
        return "policy" if "policy" in read_feature_index(features_dir).feature_dims else "hidden"
    if rollouts and (Path(rollouts) / "index.json").is_file():
        return "policy" if json.loads((Path(rollouts) / "index.json").read_text()).get("policy_dim") else "hidden"
    return None


def check_baseline_config(b: Any, features_dir: str | Path | None = None, rollouts: str | Path | None = None) -> None:
    """ConfigError for an unknown baseline name or calibration; resolves features `auto` (in place)."""
    from foresight_pl.baselines.methods import BASELINES, check_baseline_name

    check_baseline_name(b.name)
    required = getattr(BASELINES[b.name][0], "features", None)  # a method that reads one kind (surprise)
    if required and b.features not in (AUTO, required):
        raise ConfigError(
            f"baseline {b.name!r} reads features {required!r}: set `features: {required}` (or auto), found "
            f"{b.features!r} (hidden is the default when none is given)"
        )
    if required:
        b.features = required
    if b.features == AUTO:
        b.features = resolve_auto_features(features_dir, rollouts) or AUTO
    if b.calibration is not None and b.calibration not in CALIBRATIONS:
        raise ConfigError(
            f"baseline {b.name!r}: calibration must be one of {list(CALIBRATIONS)} or null, found {b.calibration!r}"
        )
    if not isinstance(b.features, str) or not b.features:
        raise ConfigError(f"baseline {b.name!r}: features must name a feature kind, found {b.features!r}")


def _episodes(cfg: Any, b: Any, fold: int, features_dir: Path, splits_file: Path) -> tuple[dict, int]:
    """The round's parts as episode dicts (copies), with x of the requested kind; -> (parts, feature width)."""
    from foresight_pl.detectors.datamodule import PARTS, FeatureDataModule
    from foresight_pl.features.shards import KINDS, read_feature_index

    index = read_feature_index(features_dir)
    kind = "policy" if b.features == AUTO and "policy" in index.feature_dims else b.features
    kind = "hidden" if kind == AUTO else kind
    from_rollouts = kind == PIXELS and PIXELS not in index.feature_dims
    parts = kind.split("+")  # a combined kind ("predicted+hidden") is read as the per-call concatenation
    if not from_rollouts and not set(parts) <= set(index.feature_dims):
        raise DataError(
            f"baseline {b.method_label!r}: feature kind {kind!r} is not in {features_dir}, which holds "
            f"{index.kinds}{' (pixels can also be pooled from the rollout frames)' if kind != PIXELS else ''}"
        )
    if not from_rollouts and not set(parts) <= set(KINDS):
        raise ConfigError(f"baseline {b.method_label!r}: feature kind {kind!r} is not readable; expected {KINDS}")
    dm = FeatureDataModule(
        str(features_dir), str(splits_file), round=fold, kind=index.kinds[0] if from_rollouts else kind
    )
    parts = {p: [dict(e) for e in dm.episodes(p)] for p in PARTS}
    return parts, (0 if from_rollouts else dm.feature_dim), dm


def _attach_rollout_inputs(cfg: Any, b: Any, parts: dict, needs_actions: bool, pixels_grid: int | None) -> int:
    import torch

    from foresight_pl.baselines.data import load_rollout_inputs

    ids = [e["episode_id"] for p in parts.values() for e in p]
    extra = load_rollout_inputs(cfg.rollouts, ids, actions=needs_actions, pixels_grid=pixels_grid, who=b.method_label)
    width = 0
    for p in parts.values():
        for e in p:
            got = extra[e["episode_id"]]
            if needs_actions:
                if got["actions"].shape[0] != e["x"].shape[0]:
                    raise DataError(
                        f"episode {e['episode_id']!r}: {got['actions'].shape[0]} action chunks in the rollouts but "
                        f"{e['x'].shape[0]} feature calls"
                    )
                e["actions"] = got["actions"]
            if pixels_grid:
                e["x"] = torch.from_numpy(got["pixels"])
                width = got["pixels"].shape[1]
    return width


def _bands(cfg: Any, label: str, fold: int, calibration: str, succ: list[np.ndarray]) -> list:
    from foresight_pl.conformal.functional import conformal_quantile, fit_bands
    from foresight_pl.evaluation.records import FoldBand

    if calibration == "fcp":
        fitted = fit_bands(
            succ, cfg.alphas, quantile=cfg.quantile, modulation=cfg.modulation, split_fraction=cfg.split_fraction,
            seed=cfg.detector.seed, scheme=cfg.band_scheme,
        )  # fmt: skip
        return [FoldBand(label, fold, b, {"q_hat": _enc(b.q_hat), "n_calib": b.n_calib}) for b in fitted]
    maxima = np.array([float(np.max(s)) for s in succ])
    out = []
    for alpha in cfg.alphas:
        # Split CP on the max-so-far score: alarm once the running max reaches the (1-α) quantile of the
        # calibration successes' maxima (same quantile convention as the band: finite_sample or linear).
        q = conformal_quantile(maxima, alpha, cfg.quantile, "inf")
        out.append(FoldBand.of(label, fold, alpha, np.array([q]), {"q_hat": _enc(q), "n_calib": len(succ)}))
    return out


def _enc(x: float) -> float | str:
    return x if np.isfinite(x) else str(x)


def run_baseline_fold(cfg: Any, b: Any, fold: int, features_dir: Path, splits_file: Path, run_dir: Path):
    """Fit, calibrate and test one baseline in one round: -> protocol.FoldRun (scores, bands, run facts)."""
    import torch

    from foresight_pl.baselines.methods import create_baseline
    from foresight_pl.evaluation.protocol import FoldRun, torch_threads
    from foresight_pl.evaluation.records import EpisodeScores

    label = b.method_label
    run_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with torch_threads(cfg.detector.num_threads):
        torch.manual_seed(cfg.detector.seed)
        parts, width, dm = _episodes(cfg, b, fold, features_dir, splits_file)
        args = dict(b.args)
        pixels_grid = int(args.pop("pixels_grid", 8)) if width == 0 else None
        probe = create_baseline(b.name, max(width, 1), seed=cfg.detector.seed, **args)
        if probe.needs_actions or pixels_grid:
            width = _attach_rollout_inputs(cfg, b, parts, probe.needs_actions, pixels_grid) or width
            method = create_baseline(b.name, width, seed=cfg.detector.seed, **args)
        else:
            method = probe
        train = parts["train"]
        if method.success_only:
            train = [e for e in train if int(e["label"]) == 0]
        val = parts["val"] if method.uses_val else None
        loaded = time.perf_counter()
        info = method.fit(train, val)
        fitted = time.perf_counter()
        calib_labels = [int(e["label"]) for e in parts["calib"]]
        if 0 not in calib_labels:
            raise DataError(f"baseline {label!r}, round {fold}: the calib part has no successes to calibrate on")
        method.set_calibration([e for e in parts["calib"] if int(e["label"]) == 0])
        calib_scores = method.score(parts["calib"])
        succ = [s for s, y in zip(calib_scores, calib_labels) if y == 0]
        calibration = b.calibration or method.calibration
        bands = _bands(cfg, label, fold, calibration, succ)
        method.save(run_dir, bands)  # e.g. surprise.json for the online monitor
        t0 = time.perf_counter()
        test_scores = method.score(parts["test"])
        score_s = time.perf_counter() - t0
    seconds = time.perf_counter() - start
    n_calls = sum(len(s) for s in test_scores)
    episodes = []
    for item, s in zip(parts["test"], test_scores):
        if len(s) != item["x"].shape[0] or not np.all(np.isfinite(s)):
            raise DataError(f"baseline {label!r}: episode {item['episode_id']!r} got invalid scores (length/NaN)")
        row = dm.index.episode(item["episode_id"])
        episodes.append(
            EpisodeScores(
                method=label,
                fold=fold,
                episode_id=item["episode_id"],
                label=int(item["label"]),
                scores=np.asarray(s, dtype=np.float64),
                task=str(item.get("task", "")),
                policy=str(item.get("policy", "")),
                exec_horizon=int(row.exec_horizon or 1),
                failure_onset=item.get("failure_onset"),
            )
        )
    trained_labels = {str(e["episode_id"]): int(e["label"]) for e in parts["train"]}
    seen = sorted(method.trained_on)
    run_info = {
        "method": label,
        "head": f"baseline:{b.name}",
        "features": b.features,
        "fold": fold,
        "seconds": round(seconds, 2),
        "seconds_fit": round(fitted - loaded, 2),
        "seconds_score_test": round(score_s, 3),
        "ms_per_call": round(1000.0 * score_s / max(n_calls, 1), 4),
        "online": method.online,
        "success_only": method.success_only,
        "calibration": calibration,
        "epochs": info.get("epochs"),
        "best_val_auroc": info.get("best_val_auroc"),
        "fit": info,
        "n_train": len(train),
        "n_trained_on": len(seen),
        "n_trained_on_failures": sum(trained_labels.get(e, 0) for e in seen),
        "n_val": 0 if val is None else len(val),
        "n_calib": len(parts["calib"]),
        "n_calib_successes": len(succ),
        "n_test": len(parts["test"]),
        "feature_dim": width,
    }
    return FoldRun(episodes, bands, run_info)


def run_baselines(cfg: Any, fold: int, features_dir: Path, splits_file: Path, runs_dir: Path) -> Iterator:
    """Every configured baseline in round `fold`, in config order: yields protocol.FoldRun."""
    from foresight_pl.evaluation.protocol import _safe

    for b in cfg.baselines:
        run_dir = runs_dir / _safe(b.method_label) / f"fold{fold}"
        yield run_baseline_fold(cfg, b, fold, features_dir, splits_file, run_dir)
