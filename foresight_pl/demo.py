"""`foresight demo`: run the pipeline end to end on generated data (stages arrive issue by issue)."""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Stages that later issues add after the data stages, in pipeline order (DESIGN.md §1).
LATER_STAGES = (
    "train the action-conditioned predictor (foresight fit --config configs/predictor/...)",
    "extract world-model features (foresight extract)",
    "fit failure detectors + conformal band (foresight fit --config configs/detector/...)",
    "evaluate with 3-fold cross-validation (foresight evaluate)",
)


def _step(n: int, total: int, text: str) -> float:
    print(f"[{n}/{total}] {text}", flush=True)
    return time.perf_counter()


def run_demo(out_dir: str | Path, episodes: int = 150, seed: int = 0, size: int = 64) -> dict[str, Any]:
    """Synthesise rollouts into out_dir/rollouts, validate, inspect and split them; returns what was made."""
    from foresight_pl.data.inspection import format_inspection, inspect_dataset
    from foresight_pl.data.splits import make_splits
    from foresight_pl.data.synthetic import write_synthetic
    from foresight_pl.data.validate import validate_dataset

    out = Path(out_dir)
    rollouts = out / "rollouts"
    total = 4
    t0 = _step(1, total, f"synthesising {episodes} rollouts (seed {seed}, {size}x{size} px) -> {rollouts}")
    # the demo owns its output folder, so a re-run replaces the previous shards
    index = write_synthetic(rollouts, episodes, seed, size, overwrite=True)
    print(f"      {index.num_calls} calls in {len(index.shards)} shards ({time.perf_counter() - t0:.1f} s)")

    t0 = _step(2, total, "validating every shard against index.json")
    report = validate_dataset(rollouts)
    report.raise_if_failed()
    print(f"      {report.summary()} ({time.perf_counter() - t0:.1f} s)")

    _step(3, total, "inspecting")
    info = inspect_dataset(rollouts)
    print("      " + format_inspection(info).replace("\n", "\n      "))

    _step(4, total, "splitting: 3 folds stratified by label and task, train:val:calib = 6:1:1")
    splits = make_splits(index, n_folds=3, seed=seed)
    splits_file = splits.to_path(rollouts)
    for r in range(splits.num_rounds):
        sizes = ", ".join(f"{p} {len(splits.episodes(r, p))}" for p in ("train", "val", "calib", "test"))
        print(f"      round {r}: {sizes}")
    print(f"      wrote {splits_file}")

    print("\nnext stages (added by later releases; not run yet):")
    for text in LATER_STAGES:
        print(f"  - {text}")
    return {"rollouts": rollouts, "index": index, "splits": splits, "splits_file": splits_file, "inspection": info}


def main(argv: Sequence[str] = ()) -> int:
    """Entry point of `foresight demo`."""
    parser = argparse.ArgumentParser(prog="foresight demo", description=__doc__)
    parser.add_argument("--out", default="foresight-demo", help="output folder (default ./foresight-demo)")
    parser.add_argument("--episodes", type=int, default=150, help="number of synthetic episodes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and the splits")
    args = parser.parse_args(list(argv))
    start = time.perf_counter()
    run_demo(args.out, args.episodes, args.seed)
    print(f"\ndemo finished in {time.perf_counter() - start:.1f} s; outputs in {args.out}")
    return 0
