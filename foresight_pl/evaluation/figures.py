"""Report figures (matplotlib, headless Agg): score curve over a frame strip, ROC, BalAcc vs α, T-det vs BalAcc."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: evaluation runs on servers and in CI

import matplotlib.pyplot as plt
import numpy as np

from foresight_pl.conformal.functional import first_alarm
from foresight_pl.data.shards import iter_episodes
from foresight_pl.errors import DataError
from foresight_pl.evaluation.metrics import roc_curve
from foresight_pl.evaluation.records import band_table

SAFE_COLOR = "#228B22"  # ForestGreen, as in the paper's qualitative figures
ALARM_COLOR = "#D62728"


def strip_indices(num_calls: int, num_frames: int = 10) -> np.ndarray:
    """Uniformly spaced call indices for the frame strip: T -> (min(num_frames, T),) sorted, distinct."""
    n = min(num_frames, num_calls)
    return np.unique(np.linspace(0, num_calls - 1, n).round().astype(int))


def frame_border_colors(indices: Sequence[int], alarm: int | None) -> list[str]:
    """Green for frames before the latched alarm t*, red from t* on (all green without an alarm)."""
    return [ALARM_COLOR if alarm is not None and int(t) >= alarm else SAFE_COLOR for t in indices]


def _hex_rgb(color: str) -> np.ndarray:
    return np.array([int(color[i : i + 2], 16) for i in (1, 3, 5)], dtype=np.uint8)


def frame_strip(
    frames: np.ndarray, indices: Sequence[int], colors: Sequence[str], border: int | None = None, gap: int | None = None
) -> np.ndarray:
    """The chosen frames side by side, each in a coloured border: (T, H, W, 3) uint8 -> (H', W', 3) uint8."""
    h, w = frames.shape[1:3]
    border = border if border is not None else max(2, h // 16)
    gap = gap if gap is not None else max(2, w // 8)
    tiles = []
    for k, (idx, color) in enumerate(zip(indices, colors)):
        tile = np.empty((h + 2 * border, w + 2 * border, 3), dtype=np.uint8)
        tile[:] = _hex_rgb(color)
        tile[border : border + h, border : border + w] = frames[int(idx)]
        tiles.append(tile)
        if k < len(indices) - 1:
            tiles.append(np.full((h + 2 * border, gap, 3), 255, dtype=np.uint8))
    return np.concatenate(tiles, axis=1)


def score_axis_limits(scores: np.ndarray, band: np.ndarray) -> tuple[float, float]:
    """y-range of a score-curve plot: scores (T,), band (T,) -> (bottom, top), 5 % margins, +inf band ignored.

    Probabilities start at 0; calibrated rollout scores (z_t, evaluation.md) also go below 0 and must stay in view.
    """
    finite_band = band[np.isfinite(band)]
    top = max(1.0, float(np.max(finite_band, initial=0.0)) * 1.05, float(np.max(scores)) * 1.05)
    low = min(0.0, float(np.min(finite_band, initial=0.0)), float(np.min(scores)))
    return (low * 1.05 if low < 0 else 0.0), top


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
    fig = plt.figure(figsize=(12, 4.8 if with_frames else 3.2))
    # Fixed margins instead of tight_layout: the layout pass costs more than drawing on a busy CPU.
    ax = fig.add_axes((0.06, 0.42, 0.92, 0.5) if with_frames else (0.06, 0.16, 0.92, 0.74))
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
    ax.set_ylim(*score_axis_limits(scores, band))
    ax.set_xlabel("policy call t")
    ax.set_ylabel("score")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    if with_frames:
        strip = frame_strip(np.asarray(frames), indices, frame_border_colors(indices, alarm))
        sax = fig.add_axes((0.02, 0.02, 0.96, 0.27))
        sax.imshow(strip, interpolation="nearest")
        sax.set_axis_off()
        width = strip.shape[1] / len(indices)
        for k, idx in enumerate(indices):
            sax.text((k + 0.5) * width, -2, f"t={int(idx)}", ha="center", va="bottom", fontsize=8)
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


# -- the report's figure set ----------------------------------------------------------------------------


def _pick(candidates: list, key) -> object | None:
    # The median element by `key` (deterministic: ties broken by episode id).
    if not candidates:
        return None
    ranked = sorted(candidates, key=lambda c: (key(c), c[0].episode_id))
    return ranked[(len(ranked) - 1) // 2]


def draw_report_figures(
    results: dict,
    episodes: Sequence,
    bands: Sequence,
    out_dir: str | Path,
    rollouts: str | Path | None = None,
    methods: Sequence[str] | None = None,
) -> dict[str, Path]:
    """Every report figure from results + per-episode scores + bands; frames from `rollouts` if given.

    Score-curve figures are drawn for `methods` (default: the method with the best balanced accuracy):
    one true positive (the detected failure with the median alarm time) and one true negative (the
    un-flagged success with the median max score) at the chosen α.
    """
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    by_method: dict[str, list] = {}
    for ep in episodes:
        by_method.setdefault(ep.method, []).append(ep)
    rows = {m["method"]: m for m in results["methods"]}

    curves = {}
    for name, m in rows.items():
        eps = by_method.get(name, [])
        fpr, tpr = roc_curve([e.label for e in eps], [float(np.max(e.scores)) for e in eps])
        auc = m["summary"]["auroc"]
        suffix = f"AUC {auc['mean']:.2f} ± {auc['std']:.2f}" if auc["mean"] is not None else ""
        curves[name] = (fpr, tpr, suffix)
    paths["roc"] = plot_roc(out / "roc.png", curves)

    def _series(m: dict, key: str) -> list[float]:
        return [np.nan if s[key]["mean"] is None else s[key]["mean"] for s in m["sweep"]]

    paths["balacc_vs_alpha"] = plot_balacc_vs_alpha(
        out / "balacc_vs_alpha.png",
        {
            n: (
                [s["alpha"] for s in m["sweep"]],
                _series(m, "bal_acc"),
                [np.nan if s["bal_acc"]["std"] is None else s["bal_acc"]["std"] for s in m["sweep"]],
                m["chosen_alpha"],
            )
            for n, m in rows.items()
        },
    )
    paths["dettime_vs_balacc"] = plot_dettime_vs_balacc(
        out / "dettime_vs_balacc.png", {n: (_series(m, "det_time"), _series(m, "bal_acc")) for n, m in rows.items()}
    )

    if methods is None:
        scored = [(m["summary"]["bal_acc"]["mean"], n) for n, m in rows.items() if m["summary"]["bal_acc"]["mean"]]
        methods = [max(scored)[1]] if scored else []
    table = band_table(bands)
    wanted: dict[str, tuple[str, object, np.ndarray, int | None]] = {}
    for name in methods:
        alpha = rows[name]["chosen_alpha"]
        tps, tns = [], []
        for ep in by_method.get(name, []):
            band = table[(name, ep.fold, float(alpha))].at(ep.num_calls)
            alarm = first_alarm(ep.scores, band)
            if ep.label == 1 and alarm is not None:
                tps.append((ep, band, alarm))
            elif ep.label == 0 and alarm is None:
                tns.append((ep, band, alarm))
        tp = _pick(tps, key=lambda c: c[2] / c[0].num_calls)
        tn = _pick(tns, key=lambda c: float(np.max(c[0].scores)))
        safe = name.replace("/", "_")
        for tag, pick in (("true_positive", tp), ("true_negative", tn)):
            if pick is not None:
                ep, band, alarm = pick
                wanted[f"curve_{safe}_{tag}"] = (tag, ep, band, alarm)
    frames = _load_frames(rollouts, [w[1].episode_id for w in wanted.values()]) if rollouts else {}
    for key, (tag, ep, band, alarm) in wanted.items():
        outcome = "failure" if ep.label else "success"
        alpha = rows[ep.method]["chosen_alpha"]
        title = (
            f"{ep.method} | {tag.replace('_', ' ')}: episode {ep.episode_id} (task {ep.task}, {outcome}) | "
            f"α = {alpha:.2f}, fold {ep.fold}"
        )
        paths[key] = plot_score_curve(
            out / f"{key}.png", ep.scores, band, alarm, frames.get(ep.episode_id), title, onset=ep.failure_onset
        )
    return paths


def _load_frames(rollouts: str | Path, episode_ids: Sequence[str]) -> dict[str, np.ndarray]:
    ids = sorted(set(episode_ids))
    if not ids:
        return {}
    found = {ep.episode_id: ep.frames for ep in iter_episodes(rollouts, episode_ids=ids)}
    missing = [i for i in ids if i not in found]
    if missing:
        raise DataError(f"rollout shards {rollouts}: no frames for episodes {missing} (wrong `rollouts` directory?)")
    return found
