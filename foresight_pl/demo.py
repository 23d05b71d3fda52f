"""`foresight demo`: the whole pipeline on generated data, on a CPU, in minutes.

Stages (each reads what the previous one wrote under --out, so any of them can be re-run alone with
``--stages``):

1-4. data      simulate rollouts (PyBullet Franka Panda: stack, bins, upright, top camera, 70 calls each;
               `--data synthetic` draws the fast 2-D generator instead), validate, inspect, split into 3
               folds (4:2:2 inside the non-test folds)
5.   predictor fit the small AC predictor (configs/predictor/cpu_small.yaml + configs/demo/predictor.yaml) on
               separately generated rollouts (another seed), so it has never seen a frame of the
               evaluation episodes
6.   extract   z_h and z_p of every evaluation episode, and its frames' 8 x 8 pooled colour and colour edges
               (configs/extract/cpu_small.yaml + configs/demo/extract.yaml)
7.   evaluate  mlp / lstm / transformer / binned_linear on predicted and on hidden latents, binned_linear on
               pixels+edges, 3-fold protocol, α sweep (configs/eval/cpu_small.yaml + configs/demo/eval.yaml);
               prints the results table
+.   lewm      (only by name: `--stages all,lewm` or `--stages lewm` after the others) LeWM trained end to end on
               the predictor's rollouts (configs/predictor/lewm_cpu.yaml + configs/demo/predictor.yaml), its
               features, binned_linear on its z_p and z_h and its surprise (configs/demo/lewm_eval.yaml)
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from foresight_pl.errors import ConfigError

# Shown by the data-only run (`run_demo`), in pipeline order (docs/architecture.md).
LATER_STAGES = (
    "train the action-conditioned predictor (foresight fit --config configs/predictor/...)",
    "extract world-model features (foresight extract)",
    "fit failure detectors + conformal band (foresight fit --config configs/detector/...)",
    "evaluate with 3-fold cross-validation (foresight evaluate)",
)
STAGES = ("data", "predictor", "extract", "evaluate")
# Asked for by name only (not in 'all'): LeWM trains its encoder too, minutes beyond the demo's budget on 2 cores.
OPTIONAL_STAGES = ("lewm",)
DATA_KINDS = ("sim", "synthetic")
SIM_TASKS = ("stack", "bins", "upright")  # the sim demo cycles through the three tasks, episode by episode
# Sim demo rollouts are fixed-length (every episode runs the whole budget, as robot evaluations do) and seen
# from above, where a dropped or toppled object stays in view (docs/results.md#lessons-that-still-hold).
SIM_CAMERA, SIM_CALLS = "top", 70
TOTAL = 7  # numbered steps of the full demo
# The rows of configs/demo/eval.yaml that `foresight demo` evaluates (its other rows: --full), chosen for time
# (2 cores): the paper's head on z_p, binned_linear on z_p, and binned_linear on the frame's pixels + edges.
DEMO_ROWS = ("transformer/predicted", "binned_linear/predicted", "binned_linear/pixels+edges")
MIN_EPISODES = 30


def _step(n: int, total: int, text: str) -> float:
    print(f"[{n}/{total}] {text}", flush=True)
    return time.perf_counter()


def write_data(out: Path, data: str, episodes: int, seed: int, size: int, workers: int = 2, onsets: bool = True):
    """Demo rollouts into `out` (replacing what is there): PyBullet sim (three tasks) or the 2-D synthetic set.

    onsets=False: sim failures without their counterfactual onset (the same frames, about half the time)."""
    if data not in DATA_KINDS:
        raise ConfigError(f"foresight demo --data: expected one of {list(DATA_KINDS)}, found {data!r}")
    if data == "synthetic":
        # deferred: loaded when the command runs, so its --help stays fast
        from foresight_pl.data.synthetic import write_synthetic

        return write_synthetic(out, episodes, seed, size, overwrite=True)
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.sim.generate import write_sim
    from foresight_pl.data.sim.rollout import SimConfig

    cfgs = [
        SimConfig(task=t, size=size, camera=SIM_CAMERA, max_calls=SIM_CALLS, run_to_budget=True, onsets=onsets)
        for t in SIM_TASKS
    ]
    return write_sim(out, cfgs, episodes, seed, workers, overwrite=True)


def run_demo(
    out_dir: str | Path,
    episodes: int = 150,
    seed: int = 0,
    size: int = 64,
    *,
    total: int = 4,
    show_next: bool = True,
    data: str = "sim",
    workers: int = 2,
) -> dict[str, Any]:
    """Make rollouts in out_dir/rollouts, validate, inspect and split them; returns what was made."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.inspection import format_inspection, inspect_dataset
    from foresight_pl.data.splits import make_splits
    from foresight_pl.data.validate import validate_dataset

    out = Path(out_dir)
    rollouts = out / "rollouts"
    what = "simulating" if data == "sim" else "synthesising"
    t0 = _step(1, total, f"{what} {episodes} rollouts ({data}, seed {seed}, {size}x{size} px) -> {rollouts}")
    # the demo owns its output folder, so a re-run replaces the previous shards
    index = write_data(rollouts, data, episodes, seed, size, workers)
    print(f"      {index.num_calls} calls in {len(index.shards)} shards ({time.perf_counter() - t0:.1f} s)")

    t0 = _step(2, total, "validating every shard against index.json")
    report = validate_dataset(rollouts)
    report.raise_if_failed()
    print(f"      {report.summary()} ({time.perf_counter() - t0:.1f} s)")

    _step(3, total, "inspecting")
    info = inspect_dataset(rollouts)
    print("      " + format_inspection(info).replace("\n", "\n      "))

    # 4:2:2, not the paper's 6:1:1: with ~100 non-test rollouts 6:1:1 leaves ~13 to select an epoch on and
    # ~13 to calibrate the band on (configs/eval/cpu_small.yaml).
    _step(4, total, "splitting: 3 folds stratified by label and task, train:val:calib = 4:2:2")
    splits = make_splits(index, n_folds=3, seed=seed, ratios=(4, 2, 2))
    splits_file = splits.to_path(rollouts)
    for r in range(splits.num_rounds):
        sizes = ", ".join(f"{p} {len(splits.episodes(r, p))}" for p in ("train", "val", "calib", "test"))
        print(f"      round {r}: {sizes}")
    print(f"      wrote {splits_file}")

    if show_next:
        print("\nnext stages (foresight demo --stages all runs them):")
        for text in LATER_STAGES:
            print(f"  - {text}")
    return {"rollouts": rollouts, "index": index, "splits": splits, "splits_file": splits_file, "inspection": info}


def configs_root(explicit: str | Path | None = None) -> Path:
    """The `configs/` folder: --configs, else the package's (the shipped configs: package data of a wheel; in a
    source checkout foresight_pl/configs links to the top-level configs/)."""
    root = Path(explicit) if explicit else Path(__file__).resolve().parent / "configs"
    # The small-CPU configs (docs/results.md#what-each-setting-is-for); configs/*/tiny.yaml stay for the tests.
    needed = ["predictor/cpu_small.yaml", "extract/cpu_small.yaml", "eval/cpu_small.yaml", "demo/predictor.yaml",
              "demo/extract.yaml", "demo/eval.yaml"]  # fmt: skip
    missing = [n for n in needed if not (root / n).is_file()]
    if missing:
        raise ConfigError(
            f"foresight demo: config files {missing} not found under {root}; pass --configs with a copy of "
            "foresight-pl's configs/ folder"
        )
    return root


def _show(cmd: list[str]) -> None:
    print("      $ foresight " + " ".join(cmd), flush=True)


def fit_predictor(
    out: Path, cfg: Path, pretrain_episodes: int, seed: int, size: int, epochs: int | None, data: str = "sim",
    workers: int = 2,
) -> Path:  # fmt: skip
    """Stage 5: generate the predictor's own rollouts, split them, fit the tiny AC predictor: -> best.ckpt."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.splits import make_splits
    from foresight_pl.trainer.cli import run_lightning_cli

    if pretrain_episodes < 6:
        raise ConfigError(
            f"foresight demo: --pretrain-episodes must be at least 6 (train + val), found {pretrain_episodes}"
        )
    pretrain = out / "pretrain"
    t0 = time.perf_counter()
    # The predictor reads frames and chunks only: no failure onsets to find (counterfactuals) for its rollouts.
    index = write_data(pretrain, data, pretrain_episodes, seed, size, workers, onsets=False)
    # The predictor never reads a test fold: with 10 folds round 0 leaves only 10 % of these rollouts unused.
    make_splits(index, n_folds=10 if pretrain_episodes >= 30 else 3, seed=seed).to_path(pretrain)
    print(f"      {pretrain_episodes} rollouts (seed {seed}) -> {pretrain} ({time.perf_counter() - t0:.1f} s)")
    run_dir = out / "predictor"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # best.ckpt of an earlier demo must not survive a failed fit
    args = [
        "fit", "--config", str(cfg / "predictor/cpu_small.yaml"), "--config", str(cfg / "demo/predictor.yaml"),
        "--data.init_args.shards", str(pretrain),
        "--trainer.default_root_dir", str(run_dir),
        "--trainer.logger.init_args.save_dir", str(run_dir),
        "--trainer.callbacks.init_args.dirpath", str(run_dir / "checkpoints"),
    ]  # fmt: skip
    if epochs is not None:
        args += ["--trainer.max_epochs", str(epochs)]
    _show(args)
    cli = run_lightning_cli(args)
    ckpt = cli.trainer.checkpoint_callback
    best = Path(ckpt.best_model_path or ckpt.last_model_path) if ckpt is not None else None
    if best is None or not best.is_file():
        raise ConfigError(f"foresight demo: the predictor fit wrote no checkpoint under {run_dir}")
    return best


def extract_features(out: Path, cfg: Path, checkpoint: Path) -> Path:
    """Stage 6: z_h, z_p of every evaluation episode with the fitted predictor: -> the feature directory."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.features.cli import extract_main

    features = out / "features"
    if features.exists():
        shutil.rmtree(features)  # extraction skips finished episodes: features of an older predictor must go
    args = [
        "--config", str(cfg / "extract/cpu_small.yaml"), "--config", str(cfg / "demo/extract.yaml"),
        "--data.init_args.shards", str(out / "rollouts"),
        "--model.init_args.predictor_checkpoint", str(checkpoint),
        "--trainer.callbacks.init_args.out_dir", str(features),
    ]  # fmt: skip
    _show(["extract", *args])
    extract_main(args)
    return features


def demo_rows(config, where: Path, full: bool = False):
    """The demo's rows of a parsed EvalConfig: its DEMO_ROWS (every row with `full`); -> the same EvalConfig."""
    if full:
        return config
    labels = [m.label for m in config.methods]
    missing = [r for r in DEMO_ROWS if r not in labels]
    if missing:
        raise ConfigError(
            f"foresight demo: the demo's rows {missing} are not methods of {where}, which has {labels}; "
            "pass --full to run its rows as they are"
        )
    config.methods = [m for m in config.methods if m.label in DEMO_ROWS]
    return config.validate()


def evaluate(out: Path, cfg: Path, epochs: int | None, extra: Sequence[str] = (), full: bool = False):
    """Stage 7: the 3-fold protocol over the demo's rows (every row of configs/demo/eval.yaml with `full`);
    prints and returns the report."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.evaluation.cli import print_summary
    from foresight_pl.evaluation.config import parse_eval_config
    from foresight_pl.evaluation.protocol import run_evaluation

    args = [
        "--config", str(cfg / "eval/cpu_small.yaml"), "--config", str(cfg / "demo/eval.yaml"),
        "--features", str(out / "features"),
        "--splits", str(out / "rollouts" / "splits.json"),
        "--rollouts", str(out / "rollouts"),
        "--output_dir", str(out / "eval"),
    ]  # fmt: skip
    if epochs is not None:
        args += ["--detector.max_epochs", str(epochs)]
    args += list(extra)
    _show(["evaluate", *args])
    config = parse_eval_config(args)
    n_rows = len(config.methods)
    config = demo_rows(config, cfg / "demo/eval.yaml", full)
    if not full:
        print(f"      its rows {', '.join(DEMO_ROWS)} (--full: all {n_rows})", flush=True)
    outputs = run_evaluation(config)
    print_summary(outputs)
    return outputs


def run_full_demo(
    out_dir: str | Path,
    episodes: int = 150,
    seed: int = 0,
    size: int = 64,
    *,
    stages: Sequence[str] = STAGES,
    pretrain_episodes: int = 100,
    configs: str | Path | None = None,
    predictor_epochs: int | None = None,
    detector_epochs: int | None = None,
    eval_args: Sequence[str] = (),
    data: str = "sim",
    workers: int = 2,
    full: bool = False,
) -> dict[str, Any]:
    """Run the chosen stages in order (`full`: every evaluation row); returns what each produced and its wall
    time in seconds."""
    bad = [s for s in stages if s not in STAGES + OPTIONAL_STAGES]
    if bad:
        raise ConfigError(
            f"foresight demo --stages: expected some of {list(STAGES)} (or 'all'; by name only: "
            f"{list(OPTIONAL_STAGES)}), found {bad}"
        )
    if "data" in stages and "evaluate" in stages and episodes < MIN_EPISODES:
        # Fail before minutes of predictor training: 3 folds need failures and successes in every val part
        # and successes in every calibration part.
        raise ConfigError(
            f"foresight demo: the evaluate stage needs at least {MIN_EPISODES} episodes (3 folds, each with "
            f"train/val/calib parts holding both outcomes), found --episodes {episodes}; leave out evaluate "
            "(e.g. --stages data) for fewer"
        )
    out = Path(out_dir)
    cfg = configs_root(configs) if set(stages) - {"data"} else None
    result: dict[str, Any] = {"seconds": {}}
    if "data" in stages:
        t0 = time.perf_counter()
        result["data"] = run_demo(out, episodes, seed, size, total=TOTAL, show_next=False, data=data, workers=workers)
        result["seconds"]["data"] = time.perf_counter() - t0
    checkpoint = out / "predictor" / "checkpoints" / "best.ckpt"
    if "predictor" in stages:
        t0 = _step(5, TOTAL, f"fitting the small AC predictor on {pretrain_episodes} separately generated rollouts")
        checkpoint = fit_predictor(out, cfg, pretrain_episodes, seed + 1, size, predictor_epochs, data, workers)
        result["seconds"]["predictor"] = time.perf_counter() - t0
        print(f"      predictor checkpoint {checkpoint} ({result['seconds']['predictor']:.1f} s)")
    if "extract" in stages:
        if not checkpoint.is_file():
            raise ConfigError(f"foresight demo: no predictor checkpoint at {checkpoint}; run --stages predictor first")
        t0 = _step(6, TOTAL, "extracting z_h (encoder) and z_p (AC predictor) for every call of every episode")
        result["features"] = extract_features(out, cfg, checkpoint)
        result["seconds"]["extract"] = time.perf_counter() - t0
        print(f"      features -> {result['features']} ({result['seconds']['extract']:.1f} s)")
    if "evaluate" in stages:
        what = (
            "mlp / lstm / transformer / binned_linear on z_p and z_h, binned_linear on pixels+edges"
            if full
            else "transformer / binned_linear on z_p, binned_linear on pixels+edges"
        )
        t0 = _step(7, TOTAL, f"evaluating {what}: 3 folds, α sweep")
        result["eval"] = evaluate(out, cfg, detector_epochs, eval_args, full)
        result["seconds"]["evaluate"] = time.perf_counter() - t0
    if "lewm" in stages:
        t0 = time.perf_counter()
        print("[lewm] LeWM trained end to end on the predictor's rollouts; its z_p / z_h rows and surprise", flush=True)
        result["lewm"] = lewm_rows(out, cfg, predictor_epochs, detector_epochs)
        result["seconds"]["lewm"] = time.perf_counter() - t0
    return result


def lewm_rows(out: Path, cfg: Path, epochs: int | None, detector_epochs: int | None):
    """Optional stage: LeWM (configs/predictor/lewm_cpu.yaml) fitted on out/pretrain, its features of the
    evaluation rollouts, binned_linear on its z_p and z_h and its surprise (configs/demo/lewm_eval.yaml)."""
    from foresight_pl.evaluation.cli import print_summary
    from foresight_pl.evaluation.config import parse_eval_config
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.features.cli import extract_main
    from foresight_pl.trainer.cli import run_lightning_cli

    pretrain, root = out / "pretrain", out / "lewm"
    if not (pretrain / "index.json").is_file():
        raise ConfigError(
            f"foresight demo --stages lewm: no predictor rollouts at {pretrain}; run --stages predictor first"
        )
    if root.exists():
        shutil.rmtree(root)  # a checkpoint or features of an earlier run must not survive
    fit = [
        "fit", "--config", str(cfg / "predictor/lewm_cpu.yaml"), "--config", str(cfg / "demo/predictor.yaml"),
        "--data.init_args.shards", str(pretrain), "--trainer.default_root_dir", str(root / "predictor"),
        "--trainer.logger.init_args.save_dir", str(root / "predictor"),
        "--trainer.callbacks.init_args.dirpath", str(root / "predictor" / "checkpoints"),
    ]  # fmt: skip
    if epochs is not None:
        fit += ["--trainer.max_epochs", str(epochs)]
    _show(fit)
    run_lightning_cli(fit)
    extract = [
        "--config", str(cfg / "extract/lewm_cpu.yaml"), "--config", str(cfg / "demo/extract.yaml"),
        "--data.init_args.shards", str(out / "rollouts"),
        "--model.init_args.predictor_checkpoint", str(root / "predictor" / "checkpoints" / "best.ckpt"),
        "--trainer.callbacks.init_args.out_dir", str(root / "features"),
    ]  # fmt: skip
    _show(["extract", *extract])
    extract_main(extract)
    args = [
        "--config", str(cfg / "eval/lewm_cpu.yaml"), "--config", str(cfg / "demo/lewm_eval.yaml"),
        "--features", str(root / "features"), "--splits", str(out / "rollouts" / "splits.json"),
        "--rollouts", str(out / "rollouts"), "--output_dir", str(root / "eval"),
    ]  # fmt: skip
    if detector_epochs is not None:
        args += ["--detector.max_epochs", str(detector_epochs)]
    _show(["evaluate", *args])
    outputs = run_evaluation(parse_eval_config(args))
    print_summary(outputs)
    return outputs


def main(argv: Sequence[str] = ()) -> int:
    """Entry point of `foresight demo`."""
    # deferred: jsonargparse only when the verb runs, so its --help stays fast
    from jsonargparse import ArgumentParser, DefaultHelpFormatter

    class KeepLayout(DefaultHelpFormatter):
        """Print the module docstring as written: it is a numbered list of the stages."""

        def _fill_text(self, text: str, width: int, indent: str) -> str:
            return "".join(indent + line for line in text.splitlines(keepends=True))

    parser = ArgumentParser(prog="foresight demo", description=__doc__, formatter_class=KeepLayout)
    parser.add_argument("--out", default="foresight-demo", help="output folder (default ./foresight-demo)")
    parser.add_argument(
        "--data", choices=DATA_KINDS, default="sim",
        help="sim: PyBullet Franka rollouts of stack / bins / upright (default; needs foresight-pl[sim]); "
        "synthetic: the 2-D numpy generator (fastest)",
    )  # fmt: skip
    parser.add_argument("--episodes", type=int, default=150, help="number of evaluation episodes")
    parser.add_argument("--workers", type=int, default=2, help="simulator processes for --data sim")
    parser.add_argument("--seed", type=int, default=0, help="seed of the data and the splits")
    parser.add_argument(
        "--stages",
        default="all",
        help=f"comma-separated subset of {','.join(STAGES)}, or 'all' (default); 'lewm' (not in all) adds LeWM's rows",
    )
    parser.add_argument(
        "--pretrain-episodes",
        type=int | None,
        default=None,
        help="rollouts generated for the AC predictor (seed + 1; default 60 with --data sim, 100 with synthetic)",
    )
    parser.add_argument("--configs", default=None, help="configs/ folder (default: the ones shipped with the package)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads for every stage (default 1: tiny models on a CPU shared with anything "
        "else run several times faster with one thread than with one per core; 0 keeps torch's default)",
    )
    parser.add_argument(
        "--full", action="store_true",
        help=f"evaluate every row of configs/demo/eval.yaml (default: {', '.join(DEMO_ROWS)}; --full adds mlp and "
        "lstm on z_p and the four heads on z_h, minutes more)",
    )  # fmt: skip
    parser.add_argument("--predictor-epochs", type=int, default=None, help="override configs/demo/predictor.yaml")
    parser.add_argument("--detector-epochs", type=int, default=None, help="override configs/demo/eval.yaml")
    args = parser.parse_args(list(argv))
    if args.threads < 0:
        raise ConfigError(
            f"foresight demo --threads: expected 0 (torch default) or a positive count, found {args.threads}"
        )
    names = [s.strip() for s in args.stages.split(",") if s.strip()]
    stages = [s for name in names for s in (STAGES if name == "all" else (name,))]  # "all,lewm" = all + LeWM
    start = time.perf_counter()
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.evaluation.runtime import torch_threads

    # Measured on 2 shared cores: extraction 112 calls/s with 1 thread, 22 calls/s with 2 (OpenMP workers
    # spin-wait for a core that another process holds). Restored afterwards for callers in the same process.
    with torch_threads(args.threads or None):
        result = run_full_demo(
            args.out,
            args.episodes,
            args.seed,
            stages=stages,
            # sim episodes cost seconds each: 60 keeps the demo within minutes on 2 cores
            pretrain_episodes=args.pretrain_episodes or (60 if args.data == "sim" else 100),
            configs=args.configs,
            predictor_epochs=args.predictor_epochs,
            detector_epochs=args.detector_epochs,
            data=args.data,
            workers=args.workers,
            full=args.full,
        )
    times = ", ".join(f"{k} {v:.0f} s" for k, v in result["seconds"].items())
    print(f"\ndemo finished in {time.perf_counter() - start:.1f} s ({times}); outputs in {args.out}")
    if "eval" in result:
        print(f"report: {result['eval'].files['md']} (figures in {result['eval'].output_dir / 'figures'})")
    return 0
