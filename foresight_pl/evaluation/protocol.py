"""The paper's evaluation protocol: per fold, train → select on val → calibrate → score the test fold.

For every round r of the split file and every configured method (head × feature kind):

1. a FailureDetectorModule is fitted by a real Lightning Trainer on the round's train part, keeping the
   checkpoint with the best ``val/auroc`` (ROC-AUC of the per-episode max score on the val part);
2. at fit end the ConformalCalibration callback scores the calibration part with those best weights
   and fits one functional band per α of the grid on its successes;
3. the best weights score every test episode (fold r); scores and bands go to ``scores.jsonl``.

The report (results.json/csv/md, figures) is then computed from ``scores.jsonl`` alone
(report.recompute_results), so every table can be recomputed from the saved scores. Run facts that are
not results (timings, best val/auroc, checkpoint paths, the resolved config) go to ``run.json``.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from tqdm import tqdm

from foresight_pl.conformal.calibration import calibrate_curves
from foresight_pl.conformal.callback import BANDS_FORMAT, ConformalCalibration, load_bands
from foresight_pl.conformal.functional import fit_bands, successes_only
from foresight_pl.data.io import write_json_atomic
from foresight_pl.data.splits import Splits
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.evaluation import metrics
from foresight_pl.evaluation.baseline_runner import run_baselines
from foresight_pl.evaluation.config import EvalConfig, MethodConfig
from foresight_pl.evaluation.ensemble import cross_fit_parts, mean_curves, member_splits
from foresight_pl.evaluation.paper_table import write_paper_table
from foresight_pl.evaluation.records import (
    SCORES_FILE,
    EpisodeScores,
    FoldBand,
    FoldRun,
    read_scores,
    safe_dirname,
    write_scores,
)
from foresight_pl.evaluation.report import recompute_results, write_results
from foresight_pl.evaluation.retrain import retrain_and_extract
from foresight_pl.evaluation.runtime import quiet_lightning, torch_threads
from foresight_pl.io.checkpoints import safe_load

RUN_FILE = "run.json"


@dataclass
class EvalOutputs:
    """Paths and results of one `foresight evaluate` run."""

    output_dir: Path
    results: dict[str, Any]
    files: dict[str, Path]
    figures: dict[str, Path]
    run: dict[str, Any]


def run_fold(
    cfg: EvalConfig, method: MethodConfig, fold: int, features_dir: Path, splits_file: Path, run_dir: Path
) -> FoldRun:
    """Train, select, calibrate and test one method in one round; returns its test scores and bands."""
    cfg = replace(cfg, detector=cfg.method_detector(method))  # the method's own overrides, from here on

    if run_dir.exists():
        shutil.rmtree(run_dir)  # a re-run must not pick up "best-v1.ckpt" beside an old best.ckpt
    run_dir.mkdir(parents=True)
    start = time.perf_counter()
    cross_fit = cfg.detector.cross_fit > 1
    k = cfg.detector.cross_fit if cross_fit else cfg.detector.ensemble
    extra = train_only_ids(splits_file)
    with quiet_lightning(), torch_threads(cfg.detector.num_threads):
        if k == 1:
            members = [_trained_member(cfg, method, fold, features_dir, splits_file, run_dir, train_only=extra)]
        else:
            members = [
                _trained_member(
                    cfg, method, fold, features_dir, splits_file, run_dir / f"member{j}", parts, train_only=extra
                )
                for j, parts in enumerate(_member_parts(cfg, method, fold, features_dir, splits_file, extra))
            ]
        fit = members[0].fit
        test = fit.dm.episodes("test")
        calib = fit.dm.episodes("calib")
        oof_auroc = None
        if cross_fit:
            scores, calib_scores, band_list, oof_auroc = _cross_fit_scores(cfg, members, test)
            n_successes = len(calib_scores)
            calib = [it for m in members for it in m.fit.dm.episodes("calib")]  # the whole pool, out of fold
        elif k == 1:
            scores = fit.module.score_episodes(test)
            bandset = load_bands(fit.calib.bands_path)
            band_list, n_successes = bandset.bands, bandset.payload.get("n_calib_successes")
            calib_scores = None  # only scored if the calibrated rollout score needs them
        else:
            scores, calib_scores, band_list = _ensemble_scores(cfg, members, test, calib)
            n_successes = len(calib_scores)
        deltas = None
        if cfg.detector.rollout_score == "calibrated":
            if calib_scores is None:
                calib_scores = fit.module.score_episodes([it for it in calib if int(it["label"]) == 0])
            scores, deltas = calibrate_curves(calib_scores, scores, [b.delta for b in band_list])
    seconds = time.perf_counter() - start
    episodes = _episode_scores(method, fold, fit.dm, test, scores)
    # The out-of-fold ROC-AUC rides on the band lines, so the report can select a method per fold without the
    # test fold from scores.jsonl alone (selection.py).
    band_extra = {} if oof_auroc is None else {"oof_auroc": oof_auroc}
    bands = [
        FoldBand(method.label, fold, b, {"q_hat": _finite_or_str(b.q_hat), "n_calib": b.n_calib, **band_extra})
        for b in band_list
    ]
    if deltas is not None:  # calibrated rollout scores: the bands in the same z units (alarms unchanged)
        bands = [FoldBand.of(method.label, fold, fb.alpha, d, fb.extra) for fb, d in zip(bands, deltas)]
    val_scores = [m.best_val_auroc for m in members if m.best_val_auroc is not None]
    # a multi-member detector's bands go beside its members (what the monitor reads with their checkpoints)
    bands_path = fit.calib.bands_path if k == 1 else _write_member_bands(run_dir, cfg, members, band_list, calib, fold)
    info = {
        "method": method.label,
        "head": method.head,
        "features": method.features,
        "fold": fold,
        "seconds": round(seconds, 2),
        "epochs": int(fit.trainer.current_epoch),
        # the members' mean for an ensemble
        "best_val_auroc": float(sum(val_scores) / len(val_scores)) if val_scores else None,
        "selected_epochs": members[0].selected_epochs,
        "refit_on_val": bool(cfg.detector.refit_on_val),
        "ensemble": 1 if cross_fit else k,
        "cross_fit": k if cross_fit else 1,
        "checkpoint": str(members[0].checkpoint),
        "bands": str(bands_path),
        "n_train": len(fit.dm.episodes("train")),
        "n_train_only": len(extra),  # other tasks' episodes in every train part (`data split --train-only-tasks`)
        "n_val": len(fit.dm.episodes("val")),
        "n_calib": len(calib),
        "n_calib_successes": n_successes,
        "n_test": len(test),
        "feature_dim": fit.dm.feature_dim,
        "oof_auroc": oof_auroc,  # cross-fitted: rollout ROC-AUC of the pool, each rollout scored out of fold
    }
    if k > 1:
        info["members"] = [
            {"checkpoint": str(m.checkpoint), "selected_epochs": m.selected_epochs, "best_val_auroc": m.best_val_auroc,
             "val_ids": m.val_ids, **({"calib_ids": m.fit.dm.split_ids()["calib"]} if cross_fit else {})}
            for m in members
        ]  # fmt: skip
    return FoldRun(episodes, bands, info)


def _ensemble_scores(cfg: EvalConfig, members: list[_Member], test: list, calib: list) -> tuple[list, list, list]:
    """An ensemble's test curves, calibration-success curves and bands: the members' per-call means.

    The ensemble is the detector: its bands are fitted on its own calibration-success curves, with the
    run's band settings (_fold_bands). -> (M × (T,), S × (T,), one Band per α)
    """
    scores = mean_curves([m.fit.module.score_episodes(test) for m in members])
    labels = [int(it["label"]) for it in calib]
    calib_mean = mean_curves([m.fit.module.score_episodes(calib) for m in members])
    calib_scores = successes_only(calib_mean, labels, "ensemble calibration part")
    return scores, calib_scores, _fold_bands(cfg, calib_scores)


def _cross_fit_scores(cfg: EvalConfig, members: list[_Member], test: list) -> tuple[list, list, list, float | None]:
    """Cross-fitted test curves, out-of-fold calibration-success curves, bands and the out-of-fold ROC-AUC.

    The test curve is the members' per-call mean; each pool rollout is scored by the one member whose calib
    part it is (the member that never trained or selected on it), and the bands are fitted on the successes
    among them with the eval config's band settings (members fit no bands). The pool's rollout ROC-AUC, with
    the run's rollout score, is a measure of the method that never touched the test fold.
    -> (M × (T,), S × (T,), one Band per α, ROC-AUC)
    """
    scores = mean_curves([m.fit.module.score_episodes(test) for m in members])
    oof, labels = [], []
    for m in members:
        part = m.fit.dm.episodes("calib")
        oof.extend(m.fit.module.score_episodes(part))
        labels.extend(int(it["label"]) for it in part)
    calib_scores = successes_only(oof, labels, "cross-fitted calibration pool")
    return scores, calib_scores, _fold_bands(cfg, calib_scores), _pool_auroc(cfg, oof, labels, calib_scores)


def _pool_auroc(cfg: EvalConfig, curves: list, labels: list[int], success_curves: list) -> float | None:
    """Rollout ROC-AUC of out-of-fold curves with the run's rollout score: N × (T,) -> float (None: one class)."""
    if cfg.detector.rollout_score == "calibrated":
        curves, _ = calibrate_curves(success_curves, curves, [])
    auc = float(metrics.rollout_roc_auc(curves, labels))
    return None if math.isnan(auc) else auc  # JSON has no NaN; a pool of one class has no ROC-AUC


def _fold_bands(cfg: EvalConfig, calib_scores: list) -> list:
    """One band per α on calibration-success curves, with the settings every ConformalCalibration of the run
    gets (quantile, modulation, split fraction, scheme, seed): S × (T,) -> bands."""
    return fit_bands(
        calib_scores, cfg.alphas, quantile=cfg.quantile, modulation=cfg.modulation,
        split_fraction=cfg.split_fraction, seed=cfg.detector.seed, scheme=cfg.band_scheme,
    )  # fmt: skip


def _write_member_bands(
    run_dir: Path, cfg: EvalConfig, members: list[_Member], bands: list, calib: list, fold: int | None
) -> Path:
    """run_dir/bands.json of a cross-fitted or ensembled fold (fold None: every rollout, `foresight deploy`): its
    bands, in the callback's format, with the member checkpoints they belong to (FailureMonitor.from_checkpoints)."""
    hp = dict(members[0].fit.module.hparams)
    payload = {
        "format": BANDS_FORMAT,
        "version": 1,
        "checkpoint": None,
        "members": [str(m.checkpoint) for m in members],
        "combination": "cross_fit" if cfg.detector.cross_fit > 1 else "ensemble",
        "head": hp.get("head"),
        "score_smoothing": hp.get("score_smoothing"),
        "feature_kind": members[0].fit.dm.kind,
        "features_backbone": dict(members[0].fit.dm.index.backbone),  # what made the features
        "round": fold,
        "quantile": cfg.quantile,
        "modulation": cfg.modulation,
        "split_fraction": cfg.split_fraction,
        "scheme": cfg.band_scheme,
        "seed": cfg.detector.seed,
        "n_calib_episodes": len(calib),
        "n_calib_successes": sum(int(it["label"]) == 0 for it in calib),
        "calib_episode_ids": [it["episode_id"] for it in calib if int(it["label"]) == 0],
        "bands": [b.to_dict() for b in bands],
    }
    return write_json_atomic(run_dir / "bands.json", payload)


@dataclass
class _Member:
    """One trained head of a fold, its chosen weights loaded: the fit, its checkpoint, and how it was selected."""

    fit: Any
    checkpoint: Path
    selected_epochs: int
    best_val_auroc: float | None
    val_ids: list[str]


def _trained_member(
    cfg: EvalConfig,
    method: MethodConfig,
    fold: int,
    features_dir: Path,
    splits_file: Path | None,
    run_dir: Path,
    parts: dict[str, list[str]] | None = None,
    train_only: Sequence[str] = (),
) -> _Member:
    """Fit one head (train/val from `parts` if given), select its epoch on val/auroc, refit if configured.

    train_only: ids of the train-only episodes among the train part (weighted by detector.train_only_weight)."""
    # A cross-fit member's calib part alone is not calibrated on (the fold's bands pool every member's part),
    # and it may hold too few successes for a band: no ConformalCalibration for it.
    calibrate = cfg.detector.cross_fit == 1
    fit = _fit_detector(
        cfg, method, fold, features_dir, splits_file, run_dir, parts=parts, calibrate=calibrate, train_only=train_only
    )
    best = Path(fit.ckpt.best_model_path)
    if not best.is_file():
        raise DataError(f"method {method.label!r}, fold {fold}: training wrote no checkpoint in {run_dir}")
    state = safe_load(best, "best checkpoint")
    score = fit.ckpt.best_model_score
    ids = fit.dm.split_ids()
    member = _Member(fit, best, int(state["epoch"]) + 1, None if score is None else float(score), ids["val"])
    if cfg.detector.refit_on_val:
        # The selected epoch count, now on train + val; its last epoch is the head (bands fitted on it).
        refit_parts = {**ids, "train": ids["train"] + ids["val"]}
        member.fit = _fit_detector(
            cfg, method, fold, features_dir, splits_file, run_dir / "refit", refit_parts, member.selected_epochs,
            calibrate=calibrate, train_only=train_only,
        )  # fmt: skip
        member.checkpoint = Path(member.fit.ckpt.best_model_path)
        state = safe_load(member.checkpoint, "refit checkpoint")
    # Test with the epoch that val/auroc selected (or the refit head), not the last one.
    member.fit.module.load_state_dict(state["state_dict"])
    return member


def _member_parts(
    cfg: EvalConfig, method: MethodConfig, fold: int, features_dir: Path, splits_file: Path, train_only: Sequence[str]
) -> list[dict[str, list[str]]]:
    """The members' split parts (ensemble.py): an ensemble deals the round's train + val pool into K train/val
    pairs; cross-fitting deals train + val + calib into K train/val/calib triples. The test part is the round's.
    train_only: the split file's train-only episodes (train_only_ids), added to every member's train part."""
    det = cfg.detector
    dm = FeatureDataModule(str(features_dir), str(splits_file), round=fold, kind=method.features)
    ids = dm.split_ids()
    # Train-only episodes (other tasks' rollouts) join every member's train part, never a val or calib part:
    # selection and the band rest on the tested tasks alone.
    extra = set(train_only)
    pool = [e for e in ids["train"] if e not in extra] + ids["val"] + (ids["calib"] if det.cross_fit > 1 else [])
    labels = [int(dm.index.episode(e).label) for e in pool]  # from index.json: no features loaded here
    if det.cross_fit > 1:
        parts = cross_fit_parts(pool, labels, det.cross_fit, seed=det.seed)
    else:
        parts = member_splits(pool, labels, det.ensemble, seed=det.seed)
    return [{**ids, **p, "train": p["train"] + list(train_only)} for p in parts]


@dataclass
class _DetectorFit:
    """What one detector fit leaves behind: the trainer, its checkpoint and calibration callbacks, data, model."""

    trainer: Any
    ckpt: Any
    calib: Any  # the ConformalCalibration callback, None for an uncalibrated fit (a cross-fit member)
    dm: Any
    module: Any


def _fit_detector(
    cfg: EvalConfig,
    method: MethodConfig,
    fold: int,
    features_dir: Path,
    splits_file: Path | None,
    run_dir: Path,
    parts: dict[str, list[str]] | None = None,
    refit_epochs: int | None = None,
    calibrate: bool = True,
    train_only: Sequence[str] = (),
) -> _DetectorFit:
    """Seed, build the data, head and Trainer of one (method, fold), and fit (the bands are written at fit end).

    parts: the episode ids of every split part (an ensemble member's, a refit's); None: the split file's round.
    refit_epochs: train for exactly this many epochs, no validation, keep the last epoch (a refit).
    calibrate: fit bands on the calib part at fit end (ConformalCalibration); False: no bands (a cross-fit member).
    train_only: other tasks' episodes in the train part; their loss weight is detector.train_only_weight.
    """
    det = cfg.detector
    pl.seed_everything(det.seed, workers=True, verbose=False)
    dm = FeatureDataModule(
        str(features_dir),
        None if splits_file is None else str(splits_file),  # None: `parts` names every episode (deploy)
        round=fold,
        kind=method.features,
        batch_size=det.batch_size,
        num_workers=det.num_workers,
        split_episodes=parts,
        episode_weights={e: det.train_only_weight for e in train_only} if det.train_only_weight != 1.0 else None,
    )
    module = FailureDetectorModule(
        head=method.head,
        head_kwargs=dict(method.head_kwargs),
        lr=det.lr,
        weight_decay=det.weight_decay,
        **det.module_args,
    )
    monitor = "val/auroc" if refit_epochs is None else None  # None: the checkpoint is the last epoch
    ckpt = ModelCheckpoint(dirpath=run_dir, filename="best", monitor=monitor, mode="max", save_top_k=1)
    calib = None
    callbacks: list[Any] = [ckpt]
    if calibrate:
        calib = ConformalCalibration(
            alphas=cfg.alphas, quantile=cfg.quantile, modulation=cfg.modulation, split_fraction=cfg.split_fraction,
            seed=det.seed, scheme=cfg.band_scheme,
        )  # fmt: skip
        callbacks.append(calib)
    if det.patience is not None and refit_epochs is None:
        # Its place in the list does not matter: calibration runs at fit end, after stopping.
        callbacks.insert(1, EarlyStopping(monitor="val/auroc", mode="max", patience=det.patience))
    trainer = pl.Trainer(
        max_epochs=det.max_epochs if refit_epochs is None else refit_epochs,
        limit_val_batches=None if refit_epochs is None else 0,  # val is training data now
        accelerator=det.accelerator,
        devices=1,
        callbacks=callbacks,
        logger=CSVLogger(run_dir, name="", version=""),
        default_root_dir=run_dir,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=1,
    )
    trainer.fit(module, datamodule=dm)
    return _DetectorFit(trainer, ckpt, calib, dm, module)


def train_only_ids(splits_file: Path | None) -> list[str]:
    """The split file's train-only episodes (`foresight data split --train-only-tasks`); none without a file."""
    return [] if splits_file is None else Splits.from_path(splits_file).train_only()


def _episode_scores(method: MethodConfig, fold: int, dm: Any, test: list, scores: list) -> list[EpisodeScores]:
    """The per-call test scores of one (method, fold) as scores-file records, with each episode's metadata."""
    episodes = []
    for item, s in zip(test, scores):
        row = dm.index.episode(item["episode_id"])
        episodes.append(
            EpisodeScores(
                method=method.label,
                fold=fold,
                episode_id=item["episode_id"],
                label=int(item["label"]),
                scores=s,
                task=str(item.get("task", "")),
                policy=str(item.get("policy", "")),
                exec_horizon=int(row.exec_horizon or 1),
                failure_onset=item.get("failure_onset"),
            )
        )
    return episodes


def _finite_or_str(x: float) -> float | str:
    # q̂ is +inf when the calibration successes are too few for α; JSON gets the string "inf".
    return x if math.isfinite(x) else str(x)


def fold_features(cfg: EvalConfig, fold: int, splits_file: Path, say: Callable[[str], None]) -> Path:
    """The feature directory of round r: the given one, or (per_fold) a predictor fitted and extracted anew."""
    if cfg.predictor.mode == "checkpoint":
        return Path(cfg.features)

    return retrain_and_extract(cfg, fold, splits_file, say)


def run_evaluation(cfg: EvalConfig, say: Callable[[str], None] | None = None) -> EvalOutputs:
    """Run every (fold, method), write scores.jsonl, then the report and figures computed from it."""
    cfg.validate()

    # tqdm.write keeps the per-fit lines above the bar instead of breaking it.
    say = say or (tqdm.write if cfg.progress else (lambda _msg: None))
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    splits_file = cfg.splits_path()
    _check_folds(cfg, splits_file)
    started = time.perf_counter()
    runs: list[FoldRun] = []
    n_total = len(cfg.folds) * (len(cfg.methods) + len(cfg.baselines))
    bar = tqdm(total=n_total, desc="evaluate", unit="fit", disable=not cfg.progress, leave=False)

    finished = [0]  # fits done so far, in the order they finish

    def done(run: FoldRun) -> None:
        finished[0] += 1
        bar.update(1)
        say(_progress_line(finished[0], n_total, run))

    if cfg.jobs > 1:
        runs = _parallel_runs(cfg, splits_file, out, say, done)
    else:
        for fold in cfg.folds:
            features_dir = fold_features(cfg, fold, splits_file, say)
            for method in cfg.methods:
                run = run_fold(
                    cfg,
                    method,
                    fold,
                    features_dir,
                    splits_file,
                    out / "runs" / safe_dirname(method.label) / f"fold{fold}",
                )
                runs.append(run)
                done(run)
            runs += _fold_baselines(cfg, fold, features_dir, splits_file, out, done)
    bar.close()
    fits_done = time.perf_counter()
    scores_path = write_scores(
        out / SCORES_FILE, [e for r in runs for e in r.episodes], [b for r in runs for b in r.bands]
    )
    results = recompute_results(scores_path)
    files = write_results(results, out)
    if cfg.baselines:
        files["paper"] = write_paper_table({"data": results}, {"data": [r.info for r in runs]}, out)
    files["scores"] = scores_path
    report_done = time.perf_counter()
    figures: dict[str, Path] = {}
    if cfg.figures:
        # deferred: matplotlib only when figures are drawn
        from foresight_pl.evaluation.figures import draw_report_figures

        episodes, bands = read_scores(scores_path)
        figures = draw_report_figures(
            results, episodes, bands, out / "figures", rollouts=cfg.rollouts, methods=cfg.figure_methods
        )
    run_info = {
        "config": _config_dict(cfg),
        "splits": str(splits_file),
        "seconds": round(time.perf_counter() - started, 2),
        "seconds_fits": round(fits_done - started, 2),
        "seconds_report": round(report_done - fits_done, 2),
        "seconds_figures": round(time.perf_counter() - report_done, 2),
        "runs": [r.info for r in runs],
    }
    files["run"] = out / RUN_FILE
    write_json_atomic(files["run"], run_info)
    return EvalOutputs(out, results, files, figures, run_info)


def _fold_baselines(
    cfg: EvalConfig, fold: int, features_dir: Path, splits_file: Path, out: Path, done: Callable[[FoldRun], None]
) -> list[FoldRun]:
    """The configured baselines of one round, in this process (they fit no Lightning heads)."""
    if not cfg.baselines:
        return []
    runs = []
    for run in run_baselines(cfg, fold, features_dir, splits_file, out / "runs"):
        runs.append(run)
        done(run)
    return runs


def _parallel_runs(
    cfg: EvalConfig, splits_file: Path, out: Path, say: Callable[[str], None], done: Callable[[FoldRun], None]
) -> list[FoldRun]:
    """Every (fold, method) fit in `cfg.jobs` worker processes; -> the runs in the serial loop's order.

    Each fit seeds itself (pl.seed_everything in _fit_detector) and reads only files, so it gives the same
    result in any process and order; the runs are put back in fold-then-method order, so scores.jsonl and the
    report are the ones the serial loop writes."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    folders = {fold: fold_features(cfg, fold, splits_file, say) for fold in cfg.folds}
    # The costliest first (more Lightning fits, then wider features), so that no long fit starts last.
    jobs = sorted(
        ((fold, i) for fold in cfg.folds for i in range(len(cfg.methods))),
        key=lambda job: -_fits_of(cfg, cfg.methods[job[1]]) * (1 + cfg.methods[job[1]].features.count("+")),
    )
    results: dict[tuple[int, int], FoldRun] = {}
    # spawn: a forked child would inherit torch's thread pools mid-state
    with ProcessPoolExecutor(max(1, min(cfg.jobs, len(jobs))), mp_context=mp.get_context("spawn")) as pool:
        futures = {
            pool.submit(
                run_fold, cfg, cfg.methods[i], fold, folders[fold], splits_file,
                out / "runs" / safe_dirname(cfg.methods[i].label) / f"fold{fold}",
            ): (fold, i)
            for fold, i in jobs
        }  # fmt: skip
        for future in as_completed(futures):
            results[futures[future]] = run = future.result()
            done(run)
    runs: list[FoldRun] = []
    for fold in cfg.folds:
        runs += [results[(fold, i)] for i in range(len(cfg.methods))]
        runs += _fold_baselines(cfg, fold, folders[fold], splits_file, out, done)
    return runs


def _fits_of(cfg: EvalConfig, method: MethodConfig) -> int:
    """Lightning fits one (method, fold) runs: its members, twice each with refit_on_val."""
    det = cfg.method_detector(method)
    return max(det.cross_fit, det.ensemble) * (2 if det.refit_on_val else 1)


def _check_folds(cfg: EvalConfig, splits_file: Path) -> None:
    n_rounds = Splits.from_path(splits_file).num_rounds
    bad = [f for f in cfg.folds if f >= n_rounds]
    if bad:
        raise ConfigError(f"evaluate config: folds {bad} do not exist in {splits_file}, which has {n_rounds} rounds")


def _progress_line(k: int, n: int, run: FoldRun) -> str:
    i = run.info
    auc = metrics.rollout_roc_auc([e.scores for e in run.episodes], [e.label for e in run.episodes])
    val = "–" if i["best_val_auroc"] is None else f"{i['best_val_auroc']:.3f}"
    return (
        f"[{k}/{n}] fold {i['fold']} {i['method']:<24} train {i['n_train']:>4} val {i['n_val']:>3} "
        f"calib {i['n_calib']:>3} test {i['n_test']:>3} | best val/auroc {val} | test ROC-AUC {auc:.3f} "
        f"| {i['seconds']:.1f} s"
    )


def _config_dict(cfg: EvalConfig) -> dict[str, Any]:
    return asdict(cfg)
