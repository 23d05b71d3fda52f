"""How visible are failures in simulated rollouts? Per-task statistics and the pooled-pixel probe.

For each shard directory: success rate, median calls per episode, seconds per episode (from
sim_settings.json), the share of each failure kind, the median onset as a fraction of the episode, and
the ROC-AUC of a logistic regression on 16x16 average-pooled pixels (768 features) of the single frame at
25 / 50 / 100 % of each episode (frame index ceil(f * T) - 1), 5-fold stratified cross-validation
(shuffled, seed 0), standardised features, sklearn defaults otherwise (C = 1). The episode length alone
is scored the same way as a reference.

    python benchmarks/sim_probe.py /work/simdata/stack /work/simdata/bins /work/simdata/upright
"""

from __future__ import annotations

import argparse
import collections
import json
import math
from pathlib import Path

import numpy as np

from foresight_pl.data.shards import iter_episodes

FRACTIONS = (0.25, 0.5, 1.0)


def pooled(frame: np.ndarray, cells: int = 16) -> np.ndarray:
    """Average-pool an (H, W, 3) frame into (cells, cells, 3) and flatten: -> (cells * cells * 3,)."""
    h, w, _ = frame.shape
    f = frame[: h - h % cells, : w - w % cells].astype(np.float32)
    return f.reshape(cells, f.shape[0] // cells, cells, f.shape[1] // cells, 3).mean(axis=(1, 3)).ravel()


def probe_auc(x: np.ndarray, y: np.ndarray, seed: int = 0) -> float:
    """Out-of-fold ROC-AUC of a standardised logistic regression, 5-fold stratified CV: (N, D), (N,) -> AUC."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
    folds = StratifiedKFold(5, shuffle=True, random_state=seed)
    p = cross_val_predict(model, x, y, cv=folds, method="predict_proba")[:, 1]
    return float(roc_auc_score(y, p))


def summarise(path: Path) -> dict:
    """Statistics and probe AUCs of one shard directory."""
    feats = {f: [] for f in FRACTIONS}
    labels, lengths, kinds, onsets = [], [], [], []
    for ep in iter_episodes(path):
        T = ep.num_calls
        for f in FRACTIONS:
            feats[f].append(pooled(ep.frames[max(0, math.ceil(f * T) - 1)]))
        labels.append(ep.label)
        lengths.append(T)
        if ep.label:
            kinds.append(ep.extra.get("failure_kind"))
            onsets.append(ep.failure_onset / T)
    y = np.array(labels)
    settings_file = path / "sim_settings.json"
    secs = json.loads(settings_file.read_text())["seconds_per_episode"] if settings_file.is_file() else []
    out = {
        "dir": str(path),
        "episodes": len(y),
        "success_rate": float(1 - y.mean()),
        "median_calls": float(np.median(lengths)),
        "seconds_per_episode": float(np.mean(secs)) if secs else None,
        "failure_kinds": {k: v / len(kinds) for k, v in sorted(collections.Counter(kinds).items())},
        "median_onset_fraction": float(np.median(onsets)) if onsets else None,
        "auc_length": probe_auc(np.array(lengths, np.float32)[:, None], y) if 0 < y.sum() < len(y) else None,
    }
    for f in FRACTIONS:
        out[f"auc_pixels_{int(f * 100)}"] = probe_auc(np.stack(feats[f]), y) if 0 < y.sum() < len(y) else None
    return out


def main() -> None:
    """Print one block per shard directory (and a JSON line for machines)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", help="rollout shard directories")
    args = parser.parse_args()
    for d in args.dirs:
        s = summarise(Path(d))
        kinds = ", ".join(f"{k} {v:.0%}" for k, v in s["failure_kinds"].items())
        secs = "?" if s["seconds_per_episode"] is None else f"{s['seconds_per_episode']:.2f}"
        print(
            f"{d}: {s['episodes']} episodes, success {s['success_rate']:.0%}, median calls {s['median_calls']:.0f}, "
            f"{secs} s/episode, median onset at {s['median_onset_fraction'] or 0:.0%} of the episode\n"
            f"  failure kinds: {kinds}\n"
            f"  probe ROC-AUC: pixels@25% {s['auc_pixels_25']:.3f}  @50% {s['auc_pixels_50']:.3f}  "
            f"@100% {s['auc_pixels_100']:.3f}   episode length {s['auc_length']:.3f}"
        )
        print(json.dumps(s))


if __name__ == "__main__":
    main()
