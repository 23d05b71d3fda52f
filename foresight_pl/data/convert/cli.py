"""Flags and dispatch of `foresight data convert lerobot|hdf5` (kept apart from data/cli.py's verb table)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from foresight_pl.data.convert.common import parse_label
from foresight_pl.data.schema import ACTION_MODES, ShardIndex
from foresight_pl.errors import DataError


def add_robot_options(p: argparse.ArgumentParser, fmt: str) -> None:
    """The flags shared by the robot-data converters plus the format's own."""
    p.add_argument("--exec-horizon", type=int, required=True, help="frames (executed actions) per policy call, H'")
    p.add_argument("--chunk-len", type=int, default=None, help="actions per chunk Hc >= H' (default H')")
    p.add_argument(
        "--camera", action="append", default=[], help="camera key (repeatable; the first is frame.*, others views)"
    )
    p.add_argument("--labels", default=None, help="label map: JSON {episode: label} or CSV with header episode,label")
    p.add_argument("--default-label", default=None, help="label of episodes nothing else labels: success|failure")
    p.add_argument("--success-reward", type=float, default=1.0, help="reward at or above which an episode succeeded")
    p.add_argument("--policy", default="recorded", help="policy name stored with every episode")
    p.add_argument("--task", default=None, help="task of episodes whose metadata has none")
    p.add_argument("--action-mode", choices=ACTION_MODES, default=None, help="actions are delta or absolute")
    p.add_argument("--action-units", default=None, help="units of the actions, e.g. 'm, rad, gripper -1..1'")
    p.add_argument("--gripper", default=None, help="gripper convention, e.g. '-1 open, +1 close'")
    p.add_argument("--schema", default=None, help="JSON file with the action/state schema (see docs/data.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    if fmt == "lerobot":
        p.add_argument("--action-key", default="action", help="parquet column of the actions")
        p.add_argument("--state-key", default="observation.state", help="parquet column of the states ('' for none)")
    else:
        p.add_argument("--state-key", action="append", default=[], help="obs key concatenated into the state")
        p.add_argument("--flip", action="store_true", help="rotate images 180 degrees (LIBERO / robosuite)")
        p.add_argument("--no-dones", action="store_true", help="do not read success from dones")
        p.add_argument("--preview", default=None, help="write the first converted frame to this PNG and stop")


def _schema(args: argparse.Namespace) -> dict[str, Any]:
    schema: dict[str, Any] = {}
    if args.schema:
        try:
            schema = json.loads(Path(args.schema).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DataError(f"--schema {args.schema}: not a readable JSON file: {err}") from None
        if not isinstance(schema, dict):
            raise DataError(f"--schema {args.schema}: expected a JSON object")
    action = dict(schema.get("action", {}))
    for key, value in (("mode", args.action_mode), ("units", args.action_units), ("gripper", args.gripper)):
        if value is not None:
            action[key] = value
    if action:
        schema["action"] = action
    return schema


def _default_label(text: str | None) -> int | None:
    return None if text is None else parse_label(text, "--default-label")


def run_converter(args: argparse.Namespace, writer_kwargs: dict[str, Any]) -> ShardIndex | None:
    """Run `convert lerobot` or `convert hdf5` from parsed flags; None when only a preview was written."""
    common = {
        "exec_horizon": args.exec_horizon,
        "chunk_len": args.chunk_len,
        "cameras": args.camera,
        "labels": args.labels,
        "default_label": _default_label(args.default_label),
        "success_reward": args.success_reward,
        "policy": args.policy,
        "task": args.task,
        "schema": _schema(args),
        "progress": not args.no_progress,
    }
    if args.format == "lerobot":
        # deferred: loaded when the command runs, so its --help stays fast
        from foresight_pl.data.convert.lerobot import LeRobotOptions, convert_lerobot

        opts = LeRobotOptions(**common, action_key=args.action_key, state_key=args.state_key or None)
        return convert_lerobot(args.src, args.out, opts, dataset=args.dataset, **writer_kwargs)
    # deferred: loaded when the command runs, so its --help stays fast
    from foresight_pl.data.convert.hdf5 import HDF5Options, convert_hdf5, write_preview

    hopts = HDF5Options(**common, state_keys=args.state_key, flip=args.flip, use_dones=not args.no_dones)
    if args.preview:
        print(f"wrote {write_preview(args.src, args.preview, hopts)} (first frame of the first demo, flip={args.flip})")
        return None
    return convert_hdf5(args.src, args.out, hopts, dataset=args.dataset, **writer_kwargs)
