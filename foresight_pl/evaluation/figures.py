"""Report figures (matplotlib, headless Agg): score curve over a frame strip, ROC, BalAcc vs α, T-det vs BalAcc."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: evaluation runs on servers and in CI

import matplotlib.pyplot as plt
import numpy as np

SAFE_COLOR = "#228B22"  # ForestGreen, as in the paper's qualitative figures
ALARM_COLOR = "#D62728"


def strip_indices(num_calls: int, num_frames: int = 10) -> np.ndarray:
    """Uniformly spaced call indices for the frame strip: T -> (min(num_frames, T),) sorted, distinct."""
    n = min(num_frames, num_calls)
    return np.unique(np.linspace(0, num_calls - 1, n).round().astype(int))


def frame_border_colors(indices: Sequence[int], alarm: int | None) -> list[str]:
    """Green for frames before the latched alarm t*, red from t* on (all green without an alarm)."""
    return [ALARM_COLOR if alarm is not None and int(t) >= alarm else SAFE_COLOR for t in indices]


def plot_score_curve(
    path: str | Path,
    scores: np.ndarray,
    band: np.ndarray,
    alarm: int | None,
    frames: np.ndarray | None = None,
    title: str = "",
    num_frames: int = 10,
    onset: int | None = None,
) -> Path:
    """Score s_t and band δ_t over calls, above a strip of frames: scores (T,), band (T,), frames (T, H, W, 3).

    `onset` (the true failure onset, where the data carry one) is drawn as a dotted line.
    """
    scores = np.asarray(scores, dtype=float)
    band = np.asarray(band, dtype=float)
    t = np.arange(len(scores))
    indices = strip_indices(len(scores), num_frames)
    with_frames = frames is not None and len(frames) > 0
    fig = plt.figure(figsize=(12, 4.6 if with_frames else 3.2))
    grid = fig.add_gridspec(2 if with_frames else 1, len(indices), height_ratios=[2.2, 1] if with_frames else [1])
    ax = fig.add_subplot(grid[0, :])
    ax.plot(t, scores, color="#1F77B4", lw=1.8, label="failure score $s_t$")
    ax.plot(t, band, color=ALARM_COLOR, lw=1.5, ls="--", label=r"threshold $\delta_t$")
    if onset is not None:
        ax.axvline(onset, color="black", lw=1, ls=":", label=f"true failure onset t={onset}")
    if alarm is not None:
        ax.axvline(alarm, color=ALARM_COLOR, lw=1, alpha=0.6)
        ax.axvspan(alarm, len(scores) - 1, color=ALARM_COLOR, alpha=0.07)
        ax.annotate(f"alarm t*={alarm}", (alarm, 1.0), xytext=(4, -12), textcoords="offset points",
                    color=ALARM_COLOR, fontsize=9)  # fmt: skip
    ax.set_xlim(0, max(len(scores) - 1, 1))
    top = max(1.0, float(np.max(band)) * 1.05, float(np.max(scores)) * 1.05)
    ax.set_ylim(0, top)
    ax.set_xlabel("policy call t")
    ax.set_ylabel("score")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    if with_frames:
        colors = frame_border_colors(indices, alarm)
        for k, (idx, color) in enumerate(zip(indices, colors)):
            fax = fig.add_subplot(grid[1, k])
            fax.imshow(frames[int(idx)])
            fax.set_xticks([])
            fax.set_yticks([])
            for spine in fax.spines.values():
                spine.set_edgecolor(color)
                spine.set_linewidth(4)
            fax.set_title(f"t={int(idx)}", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_roc(path: str | Path, curves: Mapping[str, tuple[np.ndarray, np.ndarray, str]]) -> Path:
    """ROC curve per method: {method: (fpr (K,), tpr (K,), legend suffix such as 'AUC 0.91 ± 0.02')}."""
    fig, ax = plt.subplots(figsize=(4.8, 4.4))
    for method, (fpr, tpr, suffix) in curves.items():
        ax.plot(fpr, tpr, lw=1.6, label=f"{method} ({suffix})" if suffix else method)
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("false positive rate (successes flagged)")
    ax.set_ylabel("true positive rate (failures flagged)")
    ax.set_title("ROC of the per-rollout max score (test folds pooled)", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_balacc_vs_alpha(
    path: str | Path, series: Mapping[str, tuple[Sequence[float], Sequence[float], Sequence[float], float]]
) -> Path:
    """Balanced accuracy against α per method: {method: (alphas, mean, std, chosen α)}, chosen α marked."""
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for method, (alphas, mean, std, chosen) in series.items():
        alphas, mean, std = (np.asarray(v, dtype=float) for v in (alphas, mean, std))
        (line,) = ax.plot(alphas, mean, marker="o", ms=3, lw=1.4, label=method)
        ax.fill_between(alphas, mean - std, mean + std, color=line.get_color(), alpha=0.12)
        k = int(np.argmin(np.abs(alphas - chosen)))
        ax.plot([alphas[k]], [mean[k]], marker="*", ms=11, color=line.get_color(), mec="black", mew=0.6)
    ax.axhline(0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlabel(r"significance level $\alpha$")
    ax.set_ylabel("balanced accuracy (mean ± std over folds)")
    ax.set_title(r"balanced accuracy vs $\alpha$ (★ = chosen $\alpha$)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_dettime_vs_balacc(path: str | Path, series: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> Path:
    """Detection time against balanced accuracy across the α sweep: {method: (det_time, bal_acc)}."""
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for method, (det_time, bal_acc) in series.items():
        x, y = np.asarray(det_time, dtype=float), np.asarray(bal_acc, dtype=float)
        order = np.argsort(x)
        ax.plot(x[order], y[order], marker="o", ms=3, lw=1.4, label=method)
    ax.axhline(0.5, color="grey", lw=0.8, ls=":")
    ax.set_xlim(0, 1)
    ax.set_xlabel("detection time (share of the rollout; undetected = 1)")
    ax.set_ylabel("balanced accuracy")
    ax.set_title("earlier alarms vs accuracy over the α sweep", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
