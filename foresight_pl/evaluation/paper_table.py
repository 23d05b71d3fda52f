"""The paper's comparison table: methods as rows; ROC-AUC and BalAcc per data set; runtime per method.

`foresight evaluate` with a `baselines:` list writes it for its one data set as ``paper_table.md``. Several
evaluation outputs (one per data set) are combined with::

    python -m foresight_pl.evaluation.paper_table --out table.md synthetic=runs/eval_synth sim_push=runs/eval_sim

``NAME=DIR1,DIR2`` pools several evaluation folders of one data set (distinct (method, fold) pairs, same splits).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.errors import DataError
from foresight_pl.evaluation.records import read_scores
from foresight_pl.evaluation.report import compute_results

PAPER_TABLE = "paper_table.md"


def _cell(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{100 * stat['mean']:.1f} ± {100 * stat['std']:.1f}"


def _runtime(runs: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for r in runs:
        row = out.setdefault(r["method"], {"seconds": [], "ms": [], "online": r.get("online", True)})
        row["seconds"].append(float(r["seconds"]))
        if r.get("ms_per_call") is not None:
            row["ms"].append(float(r["ms_per_call"]))
    return out


def paper_table(results: Mapping[str, Mapping[str, Any]], runs: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """Markdown table: a row per method (in the order first seen), per data set ROC-AUC and BalAcc (×100,
    mean ± std over folds, BalAcc at the chosen α), then fit+score seconds per fold and ms per call."""
    datasets = list(results)
    methods: list[str] = []
    for res in results.values():
        methods += [m["method"] for m in res["methods"] if m["method"] not in methods]
    times: dict[str, dict[str, Any]] = {}
    for rs in runs.values():
        for name, t in _runtime(rs).items():
            row = times.setdefault(name, {"seconds": [], "ms": [], "online": t["online"]})
            row["seconds"] += t["seconds"]
            row["ms"] += t["ms"]
    header = ["Method", *(f"{d} {k}" for d in datasets for k in ("ROC-AUC", "BalAcc")), "s / fold", "ms / call",
              "online"]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name in methods:
        cells = [name]
        for d in datasets:
            m = next((m for m in results[d]["methods"] if m["method"] == name), None)
            cells += [_cell(m["summary"]["auroc"]), _cell(m["summary"]["bal_acc"])] if m else ["–", "–"]
        t = times.get(name)
        cells.append(f"{np.mean(t['seconds']):.1f}" if t and t["seconds"] else "–")
        cells.append(f"{np.mean(t['ms']):.3f}" if t and t["ms"] else "–")
        cells.append(("yes" if t["online"] else "**no**") if t else "–")
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "ROC-AUC of the per-rollout max score and BalAcc at the α chosen by mean balanced accuracy over folds, "
        "both ×100, mean ± std (ddof 0) over test folds. s / fold: wall time of one fold (fit, calibration, "
        "test scoring). ms / call: test scoring time per policy call (baselines only). online: the score at "
        "call t uses calls ≤ t only.",
    ]
    return "\n".join(lines) + "\n"


def write_paper_table(
    results: Mapping[str, Mapping[str, Any]], runs: Mapping[str, Sequence[Mapping[str, Any]]], out_dir: str | Path
) -> Path:
    """Write paper_table.md into out_dir: -> its path."""
    path = Path(out_dir) / PAPER_TABLE
    path.write_text(paper_table(results, runs))
    return path


def load_eval_dirs(paths: Sequence[str | Path]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Results and per-run facts of one data set from one or more `foresight evaluate` output folders (e.g. a
    baseline run later, or one fold per folder): their scores.jsonl are pooled and the results recomputed."""
    episodes, bands, runs, owner = [], [], [], {}
    for path in paths:
        p = Path(path)
        files = [p / "scores.jsonl", p / "run.json"]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise DataError(f"evaluation folder {p}: expected scores.jsonl and run.json, missing {missing}")
        eps, bds = read_scores(files[0])
        for key in {(e.method, e.fold) for e in eps}:
            if key in owner:
                raise DataError(
                    f"method {key[0]!r}, fold {key[1]} is in both {owner[key]} and {p}; pool distinct "
                    "(method, fold) pairs only"
                )
            owner[key] = p
        episodes += eps
        bands += bds
        runs += json.loads(files[1].read_text())["runs"]
    return compute_results(episodes, bands), runs


def main(argv: Sequence[str] | None = None) -> int:
    """Combine evaluation folders (NAME=DIR ...) into one paper-layout table."""
    parser = argparse.ArgumentParser(prog="python -m foresight_pl.evaluation.paper_table", description=__doc__)
    parser.add_argument("datasets", nargs="+", help="NAME=DIR[,DIR...]: a data-set column and its evaluate output(s)")
    parser.add_argument("--out", default=None, help="write the table here (default: print only)")
    args = parser.parse_args(argv)
    results, runs = {}, {}
    for item in args.datasets:
        name, sep, folder = item.partition("=")
        if not sep or not name or not folder:
            raise DataError(f"expected NAME=DIR, found {item!r}")
        results[name], runs[name] = load_eval_dirs(folder.split(","))
    text = paper_table(results, runs)
    if args.out:
        Path(args.out).write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
