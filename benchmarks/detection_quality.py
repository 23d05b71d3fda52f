"""Detection quality side by side: reference probes vs every detector head on every feature kind (issue 15).

    .venv/bin/python benchmarks/detection_quality.py --features F --rollouts R [--splits S] --out OUT \
        [--config configs/eval/tiny.yaml --config configs/demo/eval.yaml] [--kinds predicted,hidden,pixels,edges] \
        [--heads mlp,binned_linear] [-- any `foresight evaluate` override, e.g. --detector.max_epochs 50]

For one feature directory (z_h "hidden", z_p "predicted") and, for the ``pixels`` and ``edges`` kinds, the
pooled frames and colour edges the extraction wrote (cpu_small: 8 x 8 each) or, if it wrote none, the rollout
frames pooled here (--pixel-size, default 16; --edge-grid, default 8; written once as a copy of the features
under OUT/features-with-...), on the same split file and folds; by default for z_p, z_h, pixels and every
other kind the config's methods read (cpu_small: z + pixels, edges, pixels + edges):

* the probes of foresight_pl.baselines.probes (early/mid/last-call logistic regression, per-call max,
  per-call standardised max), trained on the train + val parts of each round (the data a head learns and
  selects on; plus the calib part when a head is cross-fitted, as its members learn from it too), their
  bands fitted on the calib successes exactly as the heads' (ConformalCalibration's fit_bands settings),
  tested on the test fold;
* every head on every kind through the evaluation protocol itself (run_evaluation, so the numbers are
  what `foresight evaluate` gives with the same configs), and the config's baselines (e.g. surprise,
  FAIL-Detect) once, on the same splits;
* one table: ROC-AUC (rollout max score) mean ± std over folds, the same over the first 25 / 50 / 75 % of
  each rollout's calls (early detection), BalAcc at the α selected over folds,
  whether the method could run online, and per kind the ratio best head / mid-call probe; with two or more
  cross-fitted rows in one protocol run, a "selected (out of fold)" row: per fold the row with the best
  out-of-fold ROC-AUC (foresight_pl.evaluation.selection), chosen without the test fold.

Writes OUT/quality.md and OUT/quality.json; each protocol run keeps its own report under OUT/heads-<group>.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIGS = [str(ROOT / "configs/eval/tiny.yaml"), str(ROOT / "configs/demo/eval.yaml")]
MID = "mid-call probe (50 %)"


def _stat(summary: dict[str, Any], key: str) -> tuple[float | None, float | None]:
    s = summary.get(key) or {}
    return s.get("mean"), s.get("std")


def _fmt(mean: float | None, std: float | None) -> str:
    return "–" if mean is None else f"{mean:.3f} ± {std:.3f}"


def extracted_grid(features: str, kind: str) -> int | None:
    """Grid side of a frame kind (pixels, edges) a feature directory already holds (cpu_small: 8), or None."""
    from foresight_pl.features.shards import read_feature_index
    from foresight_pl.monitor.failure_monitor import CELL_WIDTH

    width = read_feature_index(features).feature_dims.get(kind)
    return None if width is None else math.isqrt(int(width) // CELL_WIDTH[kind])


def features_with_frame_kinds(
    out: Path, features: str, rollouts: str, size: int | None, edge_grid: int | None, gray: bool
) -> Path:
    """A feature directory holding z_h, z_p and the frame kinds the kinds need (pixels, edges), written once."""
    from foresight_pl.baselines.pixels import add_pixel_features

    if size is None and edge_grid is None:
        return Path(features)  # the extraction wrote every frame kind needed
    name = "-".join(
        ([f"pixels-{size}-{'gray' if gray else 'rgb'}"] if size else []) + ([f"edges-{edge_grid}"] if edge_grid else [])
    )
    d = out / f"features-with-{name}"
    if not (d / "index.json").is_file():  # written once, reused
        t0 = time.perf_counter()
        add_pixel_features(features, rollouts, d, size=size, gray=gray, edge_grid=edge_grid)
        print(f"features + {name} -> {d} ({time.perf_counter() - t0:.1f} s)", flush=True)
    return d


def run_probes(features: Path, kind: str, splits_file: Path, cfg, probe_parts: list[str], C: float):
    """Every probe of PROBES on one kind, every fold: -> (EpisodeScores list, Band list)."""
    import numpy as np

    from foresight_pl.baselines.probes import PROBES, run_probe
    from foresight_pl.conformal.functional import fit_bands
    from foresight_pl.data.splits import Splits
    from foresight_pl.evaluation.records import EpisodeScores, FoldBand
    from foresight_pl.features.kinds import concat_kinds, kind_parts
    from foresight_pl.features.shards import iter_feature_episodes

    parts = kind_parts(kind, "--kinds")
    eps = {e["episode_id"]: e for e in iter_feature_episodes(features, kinds=parts)}
    for e in eps.values():  # a combined kind ("hidden+pixels") is read as the per-call concatenation
        e["features"][kind] = concat_kinds(e["features"], parts, f"episode {e['episode_id']}")
    splits = Splits.from_path(splits_file)
    out_eps, out_bands = [], []
    for fold in cfg.folds:
        part = {p: [eps[i] for i in splits.episodes(fold, p)] for p in ("train", "val", "calib", "test")}
        train = [e for p in probe_parts for e in part[p]]
        x_tr = [e["features"][kind] for e in train]
        y_tr = np.array([e["label"] for e in train])
        calib_succ = [e["features"][kind] for e in part["calib"] if e["label"] == 0]
        x_te = [e["features"][kind] for e in part["test"]]
        for name in PROBES:
            label = f"{name}/{kind}"
            curves = run_probe(name, x_tr, y_tr, x_te + calib_succ, calib_successes=calib_succ, C=C)
            test_curves, calib_curves = curves[: len(x_te)], curves[len(x_te) :]
            for e, s in zip(part["test"], test_curves):
                out_eps.append(
                    EpisodeScores(label, fold, e["episode_id"], int(e["label"]), np.asarray(s, dtype=np.float64),
                                  task=e["task"], policy=e["policy"], exec_horizon=int(e["exec_horizon"] or 1),
                                  failure_onset=e["failure_onset"])
                )  # fmt: skip
            # The same band settings as the heads' ConformalCalibration (quantile, modulation, split, scheme, seed).
            for b in fit_bands(
                calib_curves, cfg.alphas, quantile=cfg.quantile, modulation=cfg.modulation,
                split_fraction=cfg.split_fraction, seed=cfg.detector.seed, scheme=cfg.band_scheme,
            ):  # fmt: skip
                out_bands.append(FoldBand(label, fold, b, {"n_calib": b.n_calib}))
    return out_eps, out_bands


def head_templates(cfg) -> dict[str, Any]:
    """head name -> the config's first method with that head (its head_args and detector overrides)."""
    found: dict[str, Any] = {}
    for m in cfg.methods:
        found.setdefault(m.head, m)
    return found


def method_template(cfg, head: str, kind: str) -> Any:
    """The config's method for this head on this kind, else its first method with the head, else a plain one.

    So a benchmark of an overlay runs each (head, kind) with the settings the overlay gives it (e.g. 16 bins on
    z_h, 8 on z_h + pixels), and a kind the config does not list with the head's first settings.
    """
    from foresight_pl.evaluation.config import MethodConfig

    for m in cfg.methods:
        if m.head == head and m.features == kind:
            return m
    return head_templates(cfg).get(head, MethodConfig(head=head))


#: Kinds every run compares (the world model's two latents and the pooled frame), before the config's own.
REFERENCE_KINDS = ("predicted", "hidden", "pixels")


def default_kinds(cfg) -> list[str]:
    """The reference kinds, then every other kind the config's methods read, in config order (no repeats)."""
    return list(dict.fromkeys([*REFERENCE_KINDS, *(m.features for m in cfg.methods)]))


def default_probe_parts(cfg, heads: list[str], kinds: list[str]) -> str:
    """The parts the probes learn from: what the heads learn from (train + val, and calib when cross-fitted).

    A cross-fitted head (`detector.cross_fit` > 1) trains its members on the calib rollouts too, so its probes
    get them as well (their bands are then fitted on successes they saw: their BalAcc is optimistic).
    """
    cross_fit = any(cfg.method_detector(method_template(cfg, h, k)).cross_fit > 1 for h in heads for k in kinds)
    return "train,val,calib" if cross_fit else "train,val"


def main(argv: list[str] | None = None) -> int:
    """Run probes and heads, print and write the side-by-side table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--features", required=True, help="feature-shard directory with hidden / predicted")
    parser.add_argument("--rollouts", default=None, help="rollout shards (needed for the pixels kind)")
    parser.add_argument("--splits", default=None, help="split file (default <rollouts>/splits.json)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--config", action="append", default=None, help="eval config(s), in order (repeatable)")
    parser.add_argument(
        "--kinds", default=None,
        help="comma-separated kinds (default: predicted, hidden, pixels and every kind the config's methods read)",
    )  # fmt: skip
    parser.add_argument("--heads", default=None, help="comma-separated heads (default: the config's methods' heads)")
    parser.add_argument(
        "--pixel-size", type=int, default=None,
        help="side of the pooled frames (default: the extraction's, if it wrote pixels; else 16)",
    )  # fmt: skip
    parser.add_argument("--gray", action="store_true", help="grayscale pooled pixels (default RGB)")
    parser.add_argument(
        "--edge-grid", type=int, default=None,
        help="grid of the edges kind (default: the extraction's, if it wrote edges; else 8)",
    )  # fmt: skip
    parser.add_argument("--probe-C", type=float, default=1.0, help="inverse L2 strength of the probes")
    parser.add_argument(
        "--probe-parts", default=None,
        help="parts the probes train on (default: train,val, plus calib when a head is cross-fitted)",
    )  # fmt: skip
    parser.add_argument("--no-heads", action="store_true", help="probes only")
    parser.add_argument("--no-probes", action="store_true", help="heads only")
    parser.add_argument("--name", default="", help="title of this run in the table")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 on a shared CPU)")
    args, overrides = parser.parse_known_args(argv)
    overrides = [o for o in overrides if o != "--"]

    import torch

    torch.set_num_threads(args.threads)
    from foresight_pl.evaluation.config import parse_eval_config
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.evaluation.records import write_scores
    from foresight_pl.evaluation.report import compute_results, write_results

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    heads = [h for h in args.heads.split(",") if h] if args.heads else None
    splits = args.splits or str(Path(args.rollouts) / "splits.json")
    base = ["--features", args.features, "--splits", splits, "--figures", "false", "--progress", "true"]
    configs = args.config or DEFAULT_CONFIGS
    cfg_args = [a for c in configs for a in ("--config", c)] + base + overrides
    cfg = parse_eval_config(cfg_args)
    kinds = [k for k in args.kinds.split(",") if k] if args.kinds else default_kinds(cfg)
    heads = heads or list(head_templates(cfg))
    args.probe_parts = args.probe_parts or default_probe_parts(cfg, heads, kinds)
    with_pixels = [k for k in kinds if "pixels" in k.split("+")]
    with_edges = [k for k in kinds if "edges" in k.split("+")]
    extracted = extracted_grid(args.features, "pixels") if with_pixels else None
    if extracted is not None and args.pixel_size not in (None, extracted):
        parser.error(f"--pixel-size {args.pixel_size}: {args.features} already holds {extracted} x {extracted} pixels")
    extracted_edges = extracted_grid(args.features, "edges") if with_edges else None
    if extracted_edges is not None and args.edge_grid not in (None, extracted_edges):
        parser.error(f"--edge-grid {args.edge_grid}: {args.features} already holds edges on a {extracted_edges} grid")
    size = args.pixel_size or extracted or 16
    grid = args.edge_grid or extracted_edges or 8
    add_size = size if with_pixels and extracted is None else None  # pooled here from the rollouts' frames
    add_grid = grid if with_edges and extracted_edges is None else None
    if (add_size or add_grid) and not args.rollouts:
        parser.error("the pixels and edges kinds need --rollouts when the extraction did not write them")
    features_dir = features_with_frame_kinds(out, args.features, args.rollouts, add_size, add_grid, args.gray)
    dirs = {k: features_dir for k in kinds}

    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    if not args.no_probes:
        t0 = time.perf_counter()
        probe_eps, probe_bands = [], []
        for kind in kinds:
            e, b = run_probes(dirs[kind], kind, Path(splits), cfg, args.probe_parts.split(","), args.probe_C)
            probe_eps += e
            probe_bands += b
        path = write_scores(out / "probes" / "scores.jsonl", probe_eps, probe_bands)
        results = compute_results(probe_eps, probe_bands)
        write_results(results, path.parent)
        from foresight_pl.baselines.probes import PROBES

        for m in results["methods"]:
            name, _, kind = m["method"].rpartition("/")
            rows.append({"method": m["method"], "kind": kind, "type": "probe", "online": not PROBES[name][2],
                         "summary": m["summary"], "alpha": m["chosen_alpha"]})  # fmt: skip
        print(f"probes: {time.perf_counter() - t0:.1f} s", flush=True)
    if not args.no_heads:
        groups: dict[Path, list[str]] = {}
        for kind in kinds:
            groups.setdefault(dirs[kind], []).append(kind)
        for g, (d, group_kinds) in enumerate(groups.items()):
            from foresight_pl.evaluation.config import MethodConfig

            gcfg = parse_eval_config([*cfg_args, "--output_dir", str(out / f"heads-{'-'.join(group_kinds)}")])
            gcfg.features = str(d)
            if g:  # the config's baselines (surprise, FAIL-Detect, ...) run once, in the first protocol run
                gcfg.baselines = []
            templates = {(h, k): method_template(cfg, h, k) for k in group_kinds for h in heads}
            gcfg.methods = [
                MethodConfig(head=h, features=k, head_args=dict(t.head_args), detector=dict(t.detector))
                for (h, k), t in templates.items()
            ]
            gcfg.figure_methods = None
            res = run_evaluation(gcfg.validate())
            baseline_kinds = {b.method_label: b.features for b in gcfg.baselines}  # validated: auto resolved
            online = {r["method"]: r.get("online", True) for r in res.run["runs"]}
            for m in res.results["methods"]:
                is_baseline = m["method"] in baseline_kinds
                kind = baseline_kinds[m["method"]] if is_baseline else m["method"].partition("/")[2]
                rows.append({"method": m["method"], "kind": kind, "type": "baseline" if is_baseline else "head",
                             "online": online.get(m["method"], True), "summary": m["summary"],
                             "alpha": m["chosen_alpha"]})  # fmt: skip
            sel = res.results.get("selected")  # per fold the row with the best out-of-fold ROC-AUC (selection.py)
            if sel is not None:
                picks = ",".join(f["method"].partition("/")[2] for f in sel["folds"])
                rows.append({"method": "selected (out of fold)", "kind": f"per fold: {picks}", "type": "selected",
                             "online": True, "summary": sel["summary"], "alpha": sel["chosen_alpha"]})  # fmt: skip
    seconds = time.perf_counter() - t_start
    report = {"name": args.name, "features": args.features, "rollouts": args.rollouts, "splits": splits,
              "configs": configs, "overrides": overrides, "probe_C": args.probe_C, "probe_parts": args.probe_parts,
              "pixel_size": size if with_pixels else None, "edge_grid": grid if with_edges else None,
              "gray": args.gray, "seconds": round(seconds, 1),
              "rows": rows, "ratios": ratios(rows)}  # fmt: skip
    (out / "quality.json").write_text(json.dumps(report, indent=1) + "\n")
    md = table_markdown(report)
    (out / "quality.md").write_text(md)
    print(md)
    return 0


def ratios(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per kind: best head ROC-AUC, mid-call probe ROC-AUC, their ratio, and the best head's BalAcc."""
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        heads = [r for r in rows if r["kind"] == kind and r["type"] == "head" and r["summary"]["auroc"]["mean"]]
        mid = [r for r in rows if r["kind"] == kind and r["method"] == f"{MID}/{kind}"]
        if not heads:
            continue
        best = max(heads, key=lambda r: r["summary"]["auroc"]["mean"])
        auc = best["summary"]["auroc"]["mean"]
        mid_auc = mid[0]["summary"]["auroc"]["mean"] if mid else None
        out[kind] = {"best_head": best["method"], "best_head_auroc": auc, "mid_probe_auroc": mid_auc,
                     "ratio": None if not mid_auc else auc / mid_auc,
                     "best_head_bal_acc": best["summary"]["bal_acc"]["mean"]}  # fmt: skip
    return out


def table_markdown(report: dict[str, Any]) -> str:
    """The side-by-side table and the ratio lines."""
    title = f"## Detection quality{': ' + report['name'] if report['name'] else ''}"
    from foresight_pl.evaluation.report import EARLY_AUROC

    early = "".join(f" first {round(100 * f)} % |" for f in EARLY_AUROC.values())
    header = f"| method | features | online | ROC-AUC (mean ± std, folds) |{early} BalAcc at α | α |"
    lines = [title, "", header, "|" + "---|" * (6 + len(EARLY_AUROC))]
    for r in report["rows"]:
        # probe "name/kind" -> name, head "head/kind" -> head, the selected row and baselines keep their label
        names = {"probe": r["method"].rsplit("/", 1)[0], "selected": r["method"], "baseline": r["method"]}
        name = names.get(r["type"], r["method"].split("/")[0])
        lines.append(
            f"| {name} | {r['kind']} | {'yes' if r['online'] else 'no (end)'} | "
            f"{_fmt(*_stat(r['summary'], 'auroc'))} |"
            + "".join(f" {_fmt(*_stat(r['summary'], key))} |" for key in EARLY_AUROC)
            + f" {_fmt(*_stat(r['summary'], 'bal_acc'))} | {r['alpha']} |"
        )
    lines += ["", "| features | best head | its ROC-AUC | mid-call probe | ratio | its BalAcc |", "|" + "---|" * 6]
    for kind, q in report["ratios"].items():
        mid = "–" if q["mid_probe_auroc"] is None else f"{q['mid_probe_auroc']:.3f}"
        ratio = "–" if q["ratio"] is None else f"{q['ratio']:.3f}"
        bal = "–" if q["best_head_bal_acc"] is None else f"{q['best_head_bal_acc']:.3f}"
        lines.append(f"| {kind} | {q['best_head']} | {q['best_head_auroc']:.3f} | {mid} | {ratio} | {bal} |")
    lines += ["", "first f %: ROC-AUC of each rollout's max score over its first ⌈f·T⌉ calls (early detection).",
              "", f"{report['seconds']:.0f} s; overrides: {' '.join(report['overrides']) or 'none'}; "
              f"probes: C={report['probe_C']} on {report['probe_parts']}."]  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
