"""Options and runner of `foresight data sim` (kept here so the data CLI only wires it in)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from foresight_pl.data.sim.perturb import Levels
from foresight_pl.data.sim.rollout import ACTIONS, CAMERAS, SimConfig
from foresight_pl.data.sim.tasks import TASKS


def add_sim_options(p: Any) -> None:
    """The options of `foresight data sim` on an (argparse-compatible) parser; no PyBullet import here."""
    p.add_argument(
        "--task", default="stack", help=f"task: {', '.join(TASKS)}, or several comma-separated (episodes cycle)"
    )
    p.add_argument("--out", required=True, help="output shard directory")
    p.add_argument("--episodes", type=int, default=150, help="number of episodes")
    p.add_argument("--seed", type=int, default=0, help="data set seed (episode i depends only on seed and i)")
    p.add_argument("--workers", type=int, default=1, help="simulator processes (one CPU core each)")
    p.add_argument("--size", type=int, default=64, help="image side in pixels (16..512)")
    p.add_argument("--objects", type=int | None, default=None, help="N cubes (stack), K cubes (bins), K bars (upright)")
    p.add_argument("--camera", default="front", help=f"scene camera: {', '.join(CAMERAS)}")
    p.add_argument("--action", default="eef", help=f"action space: {' or '.join(ACTIONS)} (eef = dxyz + grip)")
    p.add_argument("--chunk-len", type=int, default=8, help="Hc: actions per chunk")
    p.add_argument("--exec-horizon", type=int, default=4, help="H': actions executed per call")
    p.add_argument(
        "--max-calls", type=int | None, default=None, help="time budget in calls (default 25 per object + 15)"
    )
    p.add_argument(
        "--run-to-budget",
        action="store_true",
        help="every episode lasts exactly --max-calls calls: a finished expert holds still (fixed-length rollouts)",
    )
    p.add_argument("--wrist", action="store_true", help="also render a wrist camera into OUT/wrist (same episodes)")
    p.add_argument(
        "--perturb-prob", type=float, default=Levels().prob, help="share of episodes with a perturbation (0.6)"
    )
    p.add_argument(
        "--perturbations",
        type=str | None,
        default=None,
        help="comma-separated kinds to draw from (default: all of the task's)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_sim(args: argparse.Namespace, writer_kwargs: dict[str, Any]) -> int:
    """Run `foresight data sim` with parsed options."""
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.sim.generate import write_sim

    tasks = [t.strip() for t in args.task.split(",") if t.strip()] or [args.task]
    cfgs = [_config(args, task) for task in tasks]
    start = time.perf_counter()
    overwrite = writer_kwargs.pop("overwrite")
    index = write_sim(
        args.out, cfgs, args.episodes, args.seed, args.workers, overwrite=overwrite, progress=not args.quiet,
        **writer_kwargs,
    )  # fmt: skip
    fails = sum(e.label for e in index.episodes)
    print(
        f"wrote {len(index.episodes)} {args.task} episodes ({fails} failures), {index.num_calls} calls in "
        f"{len(index.shards)} shards to {args.out} ({time.perf_counter() - start:.1f} s)"
    )
    return 0


def _config(args: argparse.Namespace, task: str) -> SimConfig:
    return SimConfig(
        task=task,
        n=args.objects,
        size=args.size,
        camera=args.camera,
        action=args.action,
        chunk_len=args.chunk_len,
        exec_horizon=args.exec_horizon,
        max_calls=args.max_calls,
        wrist=args.wrist,
        run_to_budget=args.run_to_budget,
        levels=Levels(prob=args.perturb_prob),
        kinds=None if args.perturbations is None else tuple(k.strip() for k in args.perturbations.split(",")),
    ).check()
