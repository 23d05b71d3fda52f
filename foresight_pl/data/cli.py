"""`foresight data ...`: synth, sim, convert, validate, inspect, merge and split rollout shards."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence

from jsonargparse import ArgumentParser, Namespace

from foresight_pl.errors import ConfigError, DataError

# Converters by source format: `foresight data convert <format> SRC OUT`.
CONVERTERS: dict[str, str] = {
    "npz": "one .npz file per episode (see docs/data.md)",
    "lerobot": "a LeRobot v2.1 / v3.0 data set root (parquet + mp4; extra foresight-pl[lerobot])",
    "hdf5": "a robomimic / LIBERO HDF5 file (extra foresight-pl[hdf5])",
}


def _add_writer_options(p: ArgumentParser) -> None:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.shards import DEFAULT_MAX_BYTES_PER_SHARD, DEFAULT_MAX_CALLS_PER_SHARD

    p.add_argument("--image-format", choices=("png", "jpg"), default="png", help="frame codec (png is lossless)")
    p.add_argument("--jpg-quality", type=int, default=95, help="JPEG quality 1-100 (with --image-format jpg)")
    p.add_argument(
        "--max-calls-per-shard", type=int, default=DEFAULT_MAX_CALLS_PER_SHARD, help="start a new shard beyond this"
    )
    p.add_argument(
        "--max-bytes-per-shard", type=int, default=DEFAULT_MAX_BYTES_PER_SHARD, help="start a new shard beyond this"
    )
    p.add_argument("--overwrite", action="store_true", help="replace the shards and index of an existing OUT")


def _writer_kwargs(args: Namespace) -> dict:
    return {
        "image_format": args.image_format,
        "jpg_quality": args.jpg_quality,
        "max_calls_per_shard": args.max_calls_per_shard,
        "max_bytes_per_shard": args.max_bytes_per_shard,
        "overwrite": args.overwrite,
    }


def _synth(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.synthetic import write_synthetic

    if args.episodes < 1:
        raise DataError(f"--episodes: expected at least 1, found {args.episodes}")
    start = time.perf_counter()
    index = write_synthetic(args.out, args.episodes, args.seed, args.size, progress=True, **_writer_kwargs(args))
    took = time.perf_counter() - start
    print(
        f"wrote {len(index.episodes)} episodes, {index.num_calls} calls in {len(index.shards)} shards to {args.out} "
        f"({took:.1f} s)"
    )
    return 0


def _sim(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.sim.cli import run_sim

    return run_sim(args, _writer_kwargs(args))


def _convert(args: Namespace) -> int:
    if args.format == "npz":
        # deferred: loaded when the command runs, so its --help stays fast
        from foresight_pl.data.convert.npz import convert_npz

        index = convert_npz(
            args.src, args.out, dataset=args.dataset, ignore_keys=args.ignore_key, progress=True, **_writer_kwargs(args)
        )
    elif args.format in ("lerobot", "hdf5"):
        # deferred: loaded when the command runs, so its --help stays fast
        from foresight_pl.data.convert.cli import run_converter

        index = run_converter(args, _writer_kwargs(args))
        if index is None:  # --preview only
            return 0
    else:  # the sub-commands make this unreachable; kept so a new CONVERTERS entry fails loudly
        raise DataError(f"convert: no converter for {args.format!r} (known: {', '.join(CONVERTERS)})")
    print(
        f"converted {len(index.episodes)} episodes, {index.num_calls} calls "
        f"into {len(index.shards)} shards at {args.out}"
    )
    return 0


def _validate(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.validate import validate_dataset

    report = validate_dataset(args.dir)
    shown = report.problems if args.max_problems <= 0 else report.problems[: args.max_problems]
    for p in shown:
        print(p)
    if len(shown) < len(report.problems):
        print(f"... {len(report.problems) - len(shown)} more problems not shown (--max-problems 0 shows all)")
    if not report.ok:
        raise DataError(report.summary())
    print(report.summary())
    return 0


def _inspect(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.inspection import format_inspection, inspect_dataset, inspection_json

    info = inspect_dataset(args.dir)
    print(inspection_json(info) if args.json else format_inspection(info))
    return 0


def _split(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.remote import is_url
    from foresight_pl.data.shards import read_index
    from foresight_pl.data.splits import PARTS, make_splits

    if is_url(args.out or args.dir):  # shards may be read from a URL, but splits.json is written locally
        raise DataError(f"split: cannot write splits.json to {args.out or args.dir}; pass --out FILE (a local path)")
    train_only = [t for t in (args.train_only_tasks or "").split(",") if t]
    splits = make_splits(
        read_index(args.dir), n_folds=args.folds, seed=args.seed, by=args.by, ratios=_ratios(args.ratios),
        train_only_tasks=train_only,
    )  # fmt: skip
    file = splits.to_path(args.out or args.dir)
    if train_only:
        print(f"train-only tasks {','.join(train_only)}: {len(splits.train_only())} episodes in every round's train")
    for r in range(splits.num_rounds):
        sizes = ", ".join(f"{p} {len(splits.episodes(r, p))}" for p in PARTS)
        test = f"policy {splits.fold_names[r]}" if splits.by == "policy" else f"fold {r}"
        print(f"round {r} (test = {test}): {sizes}")
    print(f"wrote {file}")
    return 0


def _merge(args: Namespace) -> int:
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.merge import merge_rollout_dirs

    start = time.perf_counter()
    index = merge_rollout_dirs(
        args.sources, args.out, dataset=args.dataset, prefix_ids=args.prefix_ids, overwrite=args.overwrite
    )
    tasks = sorted({e.task for e in index.episodes})
    print(
        f"wrote {len(index.episodes)} episodes of tasks {', '.join(tasks)} from {len(args.sources)} directories "
        f"to {args.out} ({time.perf_counter() - start:.1f} s)"
    )
    return 0


def _ratios(text: str) -> tuple[int, int, int]:
    """'6:1:1' -> (6, 1, 1): train:val:calib inside the non-test folds."""
    parts = text.split(":")
    if len(parts) != 3 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise ConfigError(f"foresight data split --ratios: expected three positive integers like 6:1:1, found {text!r}")
    return int(parts[0]), int(parts[1]), int(parts[2])


def _parser(description: str) -> ArgumentParser:
    return ArgumentParser(description=description)


def build_parser() -> ArgumentParser:
    """The jsonargparse tree of `foresight data` (one sub-command per action)."""
    parser = ArgumentParser(prog="foresight data", description=__doc__)
    sub = parser.add_subcommands(dest="command", required=True)

    p = _parser("Generate synthetic long-horizon tabletop rollouts.")
    p.add_argument("--out", required=True, help="output shard directory")
    p.add_argument("--episodes", type=int, default=150, help="number of episodes")
    p.add_argument("--seed", type=int, default=0, help="data set seed (same seed, same data)")
    p.add_argument("--size", type=int, default=64, help="image side in pixels")
    _add_writer_options(p)
    sub.add_subcommand("synth", p, help="generate synthetic long-horizon tabletop rollouts")

    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.sim.cli import add_sim_options

    p = _parser("Simulate PyBullet Franka Panda rollouts (needs foresight-pl[sim]).")
    add_sim_options(p)
    _add_writer_options(p)
    sub.add_subcommand("sim", p, help="simulate PyBullet Franka Panda rollouts (needs foresight-pl[sim])")

    p = _parser("Import rollouts from another format.")
    sub.add_subcommand("convert", p, help="import rollouts from another format")
    conv = p.add_subcommands(dest="format", required=True)
    for fmt, text in CONVERTERS.items():
        c = _parser(text)
        c.add_argument("src", help="source file (hdf5) or directory")
        c.add_argument("out", help="output shard directory")
        c.add_argument("--dataset", default=None, help="data set name in index.json (default: SRC's name)")
        if fmt == "npz":
            c.add_argument("--ignore-key", action="append", default=[], help="drop this npz key on purpose")
        else:
            # deferred: loaded when the command runs, so its --help stays fast
            from foresight_pl.data.convert.cli import add_robot_options

            add_robot_options(c, fmt)
        _add_writer_options(c)
        conv.add_subcommand(fmt, c, help=text)

    p = _parser("Check every shard against index.json; exit 2 on any problem.")
    p.add_argument("dir", help="shard directory")
    p.add_argument("--max-problems", type=int, default=0, help="print at most this many problems (0 = all)")
    sub.add_subcommand("validate", p, help="check every shard against index.json; exit 2 on any problem")

    p = _parser("Print what a shard directory holds.")
    p.add_argument("dir", help="shard directory")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    sub.add_subcommand("inspect", p, help="print what a shard directory holds")

    p = _parser("Merge rollout shard directories of one robot setup (e.g. one per task) into one.")
    p.add_argument("sources", nargs="+", help="two or more shard directories")
    p.add_argument("--out", required=True, help="output shard directory")
    p.add_argument("--dataset", default="merged", help="data set name in the merged index.json")
    p.add_argument("--prefix-ids", action="store_true", help="rename every episode to <source dir name>-<id>")
    p.add_argument("--overwrite", action="store_true", help="replace the shards and index of an existing OUT")
    sub.add_subcommand("merge", p, help="merge rollout shard directories of one robot setup into one")

    p = _parser("Write deterministic train/val/calib/test splits (splits.json).")
    p.add_argument("dir", help="shard directory")
    p.add_argument("--seed", type=int, default=0, help="split seed")
    p.add_argument("--by", choices=("label_task", "policy"), default="label_task", help="fold assignment")
    p.add_argument("--folds", type=int, default=3, help="number of folds (label_task only)")
    p.add_argument("--out", default=None, help="output file (default DIR/splits.json)")
    p.add_argument(
        "--ratios", default="6:1:1", help="train:val:calib inside the non-test folds (default 6:1:1, the paper's)"
    )
    p.add_argument(
        "--train-only-tasks", default=None,
        help="comma-separated tasks whose episodes join every round's train part and are never tested "
        "(rollouts of other tasks that help the detector learn; docs/evaluation.md)",
    )  # fmt: skip
    sub.add_subcommand("split", p, help="write deterministic train/val/calib/test splits (splits.json)")
    return parser


ACTIONS: dict[str, Callable[[Namespace], int]] = {
    "synth": _synth,
    "sim": _sim,
    "convert": _convert,
    "validate": _validate,
    "inspect": _inspect,
    "merge": _merge,
    "split": _split,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run `foresight data` with `argv`; bad data raises DataError (the top-level CLI prints it, exit 2)."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    action = args[args.command]
    if args.command == "convert":
        action = action[action.format]
        action.format = args.convert.format
    return ACTIONS[args.command](action)
