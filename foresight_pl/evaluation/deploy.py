"""`foresight deploy`: cross-fit one configured detector on every rollout, for the online monitor.

`foresight evaluate` measures a method on 3 folds, so each fold's detector has seen 2/3 of the rollouts.
To run the method beside a robot, the same cross-fitting (`detector.cross_fit: K`, evaluation/ensemble.py)
is done once on *all* rollouts of a feature directory: K members, each trained and selected on K − 1 parts,
and the band fitted on every success scored by the member that never saw it. What it writes is what the
monitor reads: the member checkpoints and ``bands.json`` naming them
(``FailureMonitor.from_checkpoints(pred, members, bands=OUT/bands.json)``). With ``--train_only_tasks``
the episodes of those tasks (rollouts of other tasks on the same robot) join every member's training and
are never selected or calibrated on, as `foresight data split --train-only-tasks` does for an evaluation.
``--method auto`` deploys every cross-fitted method of the config, each under OUT/<method>/, and names the
one with the highest out-of-fold ROC-AUC (every rollout scored by the member that never saw it) in
OUT/deploy.json: the input chosen on the user's own rollouts, without a test fold (selection.py).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from foresight_pl.data.io import write_json_atomic
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.config import EvalConfig, MethodConfig, parse_eval_config
from foresight_pl.io.staging import staged_replace

USAGE = (
    "foresight deploy --config configs/eval/cpu_small.yaml --method binned_linear/pixels|auto --features DIR "
    "--output_dir OUT [--train_only_tasks TASK,...] [--key value ...]"
)
AUTO = "auto"  # --method auto: every cross-fitted method, the best out-of-fold ROC-AUC named
DEPLOY_FORMAT = "foresight-deployment"  # deploy.json's "format": how a re-deploy recognises its own OUT


def find_method(cfg: EvalConfig, label: str) -> MethodConfig:
    """The configured method with this label (e.g. "binned_linear/pixels"); ConfigError listing the labels."""
    for m in cfg.methods:
        if m.label == label:
            return m
    labels = [m.label for m in cfg.methods]
    raise ConfigError(f"foresight deploy: method {label!r} is not in the config, which lists {labels}")


def is_deployment(path: Path) -> bool:
    """Whether `path` is a directory `foresight deploy` wrote (its deploy.json says so)."""
    try:
        summary = json.loads((path / "deploy.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(summary, dict) and summary.get("format") == DEPLOY_FORMAT


def _owned_by(out: Path):
    """The entries of OUT a new deployment may replace: all of them if OUT is a deployment, none otherwise."""
    ours = is_deployment(out)
    names = re.compile(r"(deploy|bands)\.json(\.tmp)?|member\d+")

    def owned(p: Path) -> bool:
        return ours and (bool(names.fullmatch(p.name)) or (p.is_dir() and is_deployment(p)))

    return owned


def _retarget(stage: Path, out: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Rewrite the paths written under the temp directory `stage` to their final place `out` (JSON files and
    the returned summary), so the swapped-in deployment names its own members."""
    old, new = json.dumps(str(stage))[1:-1], json.dumps(str(out))[1:-1]
    for f in stage.rglob("*.json"):
        f.write_text(f.read_text().replace(old, new))
    return json.loads(json.dumps(summary).replace(old, new))


def _staged(cfg: EvalConfig, work) -> dict[str, Any]:
    """Run `work(cfg_into_temp_dir)` and swap its directory in for OUT (io/staging.py): a directory deploy did not
    write (a user's, the features) is refused untouched, and an interrupted deploy leaves the previous one."""
    out, features = Path(cfg.output_dir), Path(cfg.features)
    if out.resolve() == features.resolve() or out.resolve() in features.resolve().parents:
        raise ConfigError(
            f"foresight deploy: --output_dir {out} holds the --features directory {features}; a deployment replaces "
            "its directory whole: choose another --output_dir (nothing was changed)"
        )
    with staged_replace(out, _owned_by(out), "a deployment (deploy.json, bands.json, member*/)") as stage:
        summary = work(replace(cfg, output_dir=str(stage)))
        summary = _retarget(stage, out, summary)
    return summary


def deploy_detector(cfg: EvalConfig, label: str, train_only_tasks: Sequence[str] = ()) -> dict[str, Any]:
    """Cross-fit the method `label` on every episode of cfg.features; -> {"bands", "members", "n_*"} (paths).

    train_only_tasks: tasks whose episodes every member trains on, outside the cross-fitted pool. OUT is
    written beside itself and swapped in when complete."""
    return _staged(cfg, lambda c: _deploy_one(c, label, train_only_tasks))


def _deploy_one(cfg: EvalConfig, label: str, train_only_tasks: Sequence[str]) -> dict[str, Any]:
    """deploy_detector's work, written straight into cfg.output_dir (a fresh directory)."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.evaluation.ensemble import cross_fit_parts
    from foresight_pl.evaluation.protocol import _cross_fit_scores, _trained_member, _write_member_bands
    from foresight_pl.evaluation.runtime import quiet_lightning, torch_threads
    from foresight_pl.features.shards import read_feature_index

    method = find_method(cfg, label)
    det = cfg.method_detector(method)
    if det.cross_fit < 3:
        raise ConfigError(
            f"foresight deploy: method {label!r} has detector.cross_fit {det.cross_fit}; deploy cross-fits, so it "
            "needs K >= 3 (cpu_small's binned_linear rows: 5; or pass --detector.cross_fit 5). One head on a split "
            "is `foresight fit --config configs/detector/<head>.yaml`"
        )
    cfg = replace(cfg, detector=det)
    index = read_feature_index(cfg.features)
    tasks = sorted({e.task for e in index.episodes})
    other = set(train_only_tasks)
    unknown = sorted(other - set(tasks))
    if unknown or other >= set(tasks):
        raise ConfigError(
            f"foresight deploy --train_only_tasks {sorted(train_only_tasks)}: expected some, not all, of the "
            f"features' tasks {tasks}"
        )
    tested = [e for e in index.episodes if e.task not in other]
    extra = [e.episode_id for e in index.episodes if e.task in other]
    ids = [e.episode_id for e in tested]
    labels = [int(e.label) for e in tested]
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)  # empty: the temp directory beside OUT
    start = time.perf_counter()
    parts = [
        {**p, "train": p["train"] + extra, "test": []}
        for p in cross_fit_parts(ids, labels, det.cross_fit, seed=det.seed)
    ]
    features = Path(cfg.features)
    with quiet_lightning(), torch_threads(det.num_threads):
        members = [
            _trained_member(cfg, method, 0, features, None, out / f"member{j}", p, train_only=extra)
            for j, p in enumerate(parts)
        ]
        _, calib_scores, bands, oof_auroc = _cross_fit_scores(cfg, members, [])
    pool = [it for m in members for it in m.fit.dm.episodes("calib")]
    bands_file = _write_member_bands(out, cfg, members, bands, pool, fold=None)
    summary = {
        "format": DEPLOY_FORMAT,
        "method": label,
        "bands": str(bands_file),
        "members": [str(m.checkpoint) for m in members],
        "selected_epochs": [m.selected_epochs for m in members],
        "n_episodes": len(ids),
        "n_train_only": len(extra),  # other tasks' episodes every member trained on
        "n_calib_successes": len(calib_scores),
        "oof_auroc": oof_auroc,  # rollout ROC-AUC over every rollout, each scored by the member that never saw it
        "alphas": [b.alpha for b in bands],
        "seconds": round(time.perf_counter() - start, 2),
    }
    write_json_atomic(out / "deploy.json", summary)
    return summary


def deploy_auto(cfg: EvalConfig, train_only_tasks: Sequence[str] = ()) -> dict[str, Any]:
    """Deploy every method with cross_fit >= 3 under OUT/<method>/ and select the highest out-of-fold ROC-AUC.

    -> the selected method's summary plus "selected" (its label) and "candidates" [{method, oof_auroc, dir}];
    also written to OUT/deploy.json. Ties go to the label that sorts first (selection.pick_per_fold)."""
    return _staged(cfg, lambda c: _deploy_auto_into(c, train_only_tasks))


def _deploy_auto_into(cfg: EvalConfig, train_only_tasks: Sequence[str]) -> dict[str, Any]:
    """deploy_auto's work, written straight into cfg.output_dir (a fresh directory)."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.evaluation.records import safe_dirname
    from foresight_pl.evaluation.selection import pick_per_fold

    labels = [m.label for m in cfg.methods if cfg.method_detector(m).cross_fit >= 3]
    if len(labels) < 2:
        raise ConfigError(
            f"foresight deploy --method auto: expected two or more methods with detector.cross_fit >= 3 to choose "
            f"from, found {labels} among {[m.label for m in cfg.methods]}"
        )
    out = Path(cfg.output_dir)
    summaries = {
        label: _deploy_one(replace(cfg, output_dir=str(out / safe_dirname(label))), label, train_only_tasks)
        for label in labels
    }
    picks = pick_per_fold({label: {0: s["oof_auroc"]} for label, s in summaries.items()})
    if not picks:
        raise ConfigError(
            "foresight deploy --method auto: an out-of-fold ROC-AUC is undefined (the rollouts hold one class); "
            f"found { ({k: s['oof_auroc'] for k, s in summaries.items()}) }"
        )
    selected = picks[0]
    candidates = [
        {"method": k, "oof_auroc": s["oof_auroc"], "dir": str(out / safe_dirname(k))} for k, s in summaries.items()
    ]
    summary = {**summaries[selected], "selected": selected, "candidates": candidates}
    write_json_atomic(out / "deploy.json", summary)
    return summary


def main(argv: Sequence[str] = ()) -> int:
    """Parse `--method LABEL` and the eval config, cross-fit the method on every rollout, print what was written."""
    argv = list(argv)
    if "-h" in argv or "--help" in argv:
        print(f"usage: {USAGE}\n\n{__doc__.splitlines()[0]}\n")
        print("--method LABEL: the method to deploy, by its results label (head/features, e.g. binned_linear/pixels);")
        print("--method auto: every cross-fitted method, the highest out-of-fold ROC-AUC selected (OUT/deploy.json);")
        print("--train_only_tasks TASK,...: tasks whose rollouts every member trains on, never calibrated on;")
        print("every other option is `foresight evaluate`'s:\n")
        parse_eval_config(["--help"])  # the eval config's own help (exits)
        return 0
    if "--method" not in argv or argv.index("--method") + 1 >= len(argv):
        raise ConfigError(f"foresight deploy: expected --method LABEL (a method of the config); usage: {USAGE}")
    i = argv.index("--method")
    label, rest = argv[i + 1], argv[:i] + argv[i + 2 :]
    train_only: list[str] = []
    if "--train_only_tasks" in rest:
        j = rest.index("--train_only_tasks")
        if j + 1 >= len(rest):
            raise ConfigError(f"foresight deploy: expected --train_only_tasks TASK,...; usage: {USAGE}")
        train_only, rest = [t for t in rest[j + 1].split(",") if t], rest[:j] + rest[j + 2 :]
    cfg = parse_eval_config(rest)
    summary = deploy_auto(cfg, train_only) if label == AUTO else deploy_detector(cfg, label, train_only)
    for c in summary.get("candidates", []):
        auc = "–" if c["oof_auroc"] is None else f"{c['oof_auroc']:.3f}"
        print(f"  candidate {c['method']:<28} out-of-fold ROC-AUC {auc}  {c['dir']}")
    auc = "–" if summary["oof_auroc"] is None else f"{summary['oof_auroc']:.3f}"
    print(
        f"deployed {summary['method']}: {len(summary['members'])} cross-fitted members on {summary['n_episodes']} "
        f"rollouts, band on {summary['n_calib_successes']} out-of-fold successes, out-of-fold ROC-AUC {auc}, "
        f"α {summary['alphas']} ({summary['seconds']:.1f} s)"
    )
    print(f"  bands   {summary['bands']}")
    for path in summary["members"]:
        print(f"  member  {path}")
    return 0
