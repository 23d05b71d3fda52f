"""How far a short tiny AC-predictor run gets against the copy-last-frame baseline, per initialisation.

    .venv/bin/python benchmarks/predictor_learning.py [--episodes 100] [--steps 1200] [--init random copy_last]

Writes `--episodes` synthetic rollouts (seed 0, 10-fold split as in `foresight demo`), then for each
initialisation builds the tiny config's backbone (configs/predictor/tiny.yaml; `copy_last` also widens the
predictor to the encoder's 96 dims, which that init needs), validates it untrained, trains `--steps` optimiser
steps with the config's optimiser and schedule (warm-up = 10 % of the steps), and validates again. It prints
val/loss (teacher forcing + 2-step rollout L1) untrained / trained / copy-last and the trained-to-copy ratio,
all on the same held-out clips in one run. The numbers are in docs/predictor.md ("How good is the tiny predictor?").
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "predictor" / "tiny.yaml"


def run_one(shards: Path, init: str, steps: int, seed: int) -> dict[str, float]:
    """Validate, train `steps` steps, validate: the val losses of one initialisation."""
    from lightning.pytorch import Trainer, seed_everything

    from foresight_pl.predictor.datamodule import RolloutDataModule
    from foresight_pl.predictor.module import ACPredictorModule
    from foresight_pl.predictor.tokens import build_backbone_from_config

    config = yaml.safe_load(TINY.read_text())
    backbone_args = config["model"]["init_args"]["backbone"]["init_args"]
    backbone_args["predictor_init"] = init
    if init == "copy_last":
        backbone_args.update(predictor_width=96, predictor_heads=3)
    seed_everything(seed, verbose=False)
    module_args = dict(config["model"]["init_args"])
    module_args.pop("backbone")
    module_args["warmup_steps"] = steps // 10
    module = ACPredictorModule(build_backbone_from_config(config), **module_args)
    data = RolloutDataModule(**dict(config["data"]["init_args"], shards=str(shards), num_workers=1))
    quiet = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
        num_sanity_val_steps=0,
        gradient_clip_val=1.0,
    )
    before = Trainer(**quiet).validate(module, data, verbose=False)[0]
    t0 = time.perf_counter()
    Trainer(**quiet, max_steps=steps, max_epochs=-1, limit_val_batches=0).fit(module, data)
    seconds = time.perf_counter() - t0
    after = Trainer(**quiet).validate(module, data, verbose=False)[0]
    return {
        "untrained": before["val/loss"],
        "trained": after["val/loss"],
        "copy_last": after["val/copy_loss"],
        "seconds": seconds,
    }


def main() -> None:
    """Parse the arguments, write the data, print one row per initialisation."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100, help="synthetic rollouts to write")
    parser.add_argument("--steps", type=int, default=1200, help="optimiser steps per run")
    parser.add_argument(
        "--init",
        nargs="+",
        default=["random", "copy_last"],
        choices=["random", "copy_last"],
        help="predictor initialisations to compare",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed_everything before each run")
    args = parser.parse_args()

    from foresight_pl.data.splits import make_splits
    from foresight_pl.data.synthetic import write_synthetic

    with tempfile.TemporaryDirectory() as tmp:
        shards = Path(tmp) / "rollouts"
        index = write_synthetic(shards, args.episodes, 0, 64)
        make_splits(index, n_folds=10 if args.episodes >= 30 else 3, seed=0).to_path(shards)
        print(f"{args.episodes} episodes, {args.steps} steps, batch 16, {os.cpu_count()} CPU(s)")
        print("| init | untrained | trained | copy-last | trained / copy-last | train s |")
        print("|---|---|---|---|---|---|")
        for init in args.init:
            r = run_one(shards, init, args.steps, args.seed)
            print(
                f"| {init} | {r['untrained']:.4f} | {r['trained']:.4f} | {r['copy_last']:.4f} | "
                f"{r['trained'] / r['copy_last']:.3f} | {r['seconds']:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
