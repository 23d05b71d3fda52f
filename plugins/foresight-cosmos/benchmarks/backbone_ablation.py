"""The paper's backbone ablation at tiny scale: Cosmos-AC vs V-JEPA 2 features x MLP / LSTM / Transformer heads.

Both backbones are the tiny random CPU configurations; each is fitted on the same separately generated
synthetic rollouts, extracted over the same evaluation rollouts, and evaluated with the same 3-fold
protocol (identical splits, detector settings and seed). Run from the repository root:

    python plugins/foresight-cosmos/benchmarks/backbone_ablation.py --out /tmp/ablation

It prints one markdown table (backbone x head on predicted features z_p, and on hidden features z_h) and
the wall time of every stage. At this scale the numbers say that the pipeline runs for both backbones,
not which world model is better.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import yaml

from foresight_pl.cli import main as foresight
from foresight_pl.data.splits import make_splits
from foresight_pl.data.synthetic import write_synthetic

ROOT = Path(__file__).resolve().parents[3]
BACKBONES = {
    "cosmos_ac": (ROOT / "plugins/foresight-cosmos/configs/tiny.yaml",
                  ROOT / "plugins/foresight-cosmos/configs/extract_tiny.yaml"),
    "vjepa2": (ROOT / "configs/predictor/tiny.yaml", ROOT / "configs/extract/tiny.yaml"),
}  # fmt: skip
HEADS = ("mlp", "lstm", "transformer")


def fit_and_extract(name: str, out: Path, pretrain: Path, rollouts: Path, epochs: int) -> tuple[Path, dict]:
    """Fit backbone `name` on `pretrain`, extract features of `rollouts`: -> (feature dir, stage seconds)."""
    fit_cfg, extract_cfg = BACKBONES[name]
    run = out / f"fit_{name}"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.perf_counter()
    foresight(["fit", "--config", str(fit_cfg), "--data.init_args.shards", str(pretrain),
               "--trainer.max_epochs", str(epochs), "--trainer.default_root_dir", str(run),
               "--trainer.logger.init_args.save_dir", str(run),
               "--trainer.callbacks.init_args.dirpath", str(run / "checkpoints")])  # fmt: skip
    t_fit = time.perf_counter() - t0
    features = out / f"features_{name}"
    shutil.rmtree(features, ignore_errors=True)
    t0 = time.perf_counter()
    foresight(["extract", "--config", str(extract_cfg), "--data.init_args.shards", str(rollouts),
               "--model.init_args.predictor_checkpoint", str(run / "checkpoints" / "best.ckpt"),
               "--trainer.callbacks.init_args.out_dir", str(features)])  # fmt: skip
    return features, {"fit_s": t_fit, "extract_s": time.perf_counter() - t0}


def evaluate(name: str, out: Path, features: Path, splits: Path, epochs: int) -> tuple[dict, float]:
    """The 3-fold protocol for the three heads on z_p and z_h of one backbone: -> results.json, seconds."""
    cfg = {
        "features": str(features), "splits": str(splits), "rollouts": None,
        "output_dir": str(out / f"eval_{name}"), "figures": False, "progress": False,
        "methods": [{"head": h, "features": kind} for kind in ("predicted", "hidden") for h in HEADS],
        "detector": {"max_epochs": epochs, "batch_size": 16, "lr": 1e-3, "num_threads": 1, "seed": 0},
    }  # fmt: skip
    path = out / f"eval_{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    t0 = time.perf_counter()
    foresight(["evaluate", "--config", str(path)])
    return json.loads((out / f"eval_{name}" / "results.json").read_text()), time.perf_counter() - t0


def _cell(summary: dict, key: str) -> str:
    s = summary[key]
    return "–" if s["mean"] is None else f"{s['mean']:.2f} ± {s['std']:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="working directory (data, runs, features, reports)")
    parser.add_argument("--episodes", type=int, default=60, help="evaluation rollouts (3 folds)")
    parser.add_argument("--pretrain-episodes", type=int, default=30, help="rollouts the backbones are fitted on")
    parser.add_argument("--predictor-epochs", type=int, default=2, help="backbone (predictor) training epochs")
    parser.add_argument("--detector-epochs", type=int, default=10, help="detector epochs per fold and method")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rollouts, pretrain = out / "rollouts", out / "pretrain"
    index = write_synthetic(rollouts, args.episodes, seed=0, size=64, overwrite=True)
    splits = make_splits(index, n_folds=3, seed=0).to_path(rollouts)
    make_splits(write_synthetic(pretrain, args.pretrain_episodes, seed=1, size=64, overwrite=True), n_folds=3,
                seed=1).to_path(pretrain)  # fmt: skip
    timings = {"data_s": time.perf_counter() - t0}
    results = {}
    for name in BACKBONES:
        features, secs = fit_and_extract(name, out, pretrain, rollouts, args.predictor_epochs)
        results[name], secs["evaluate_s"] = evaluate(name, out, features, splits, args.detector_epochs)
        timings[name] = secs
    lines = ["| backbone | features | head | ROC-AUC | BalAcc | T-det |", "|---|---|---|---|---|---|"]
    for name, res in results.items():
        for m in res["methods"]:
            head, kind = m["method"].split("/")
            s = m["summary"]
            lines.append(f"| {name} | {kind} | {head} | {_cell(s, 'auroc')} | {_cell(s, 'bal_acc')} | "
                         f"{_cell(s, 'det_time')} |")  # fmt: skip
    print("\n".join(lines))
    print(json.dumps({"settings": vars(args), "seconds": timings}, indent=1))


if __name__ == "__main__":
    main()
