"""`foresight data sim`: simulate episodes in worker processes, cache each one, then write rollout shards.

Resumable: every finished episode is kept in OUT/.sim-parts/ (one .npz each) until the shards and
index.json are written, so a re-run with the same settings simulates only the missing episodes.
Deterministic: episode i depends only on (settings, seed, i), never on the worker or on the others.
"""

from __future__ import annotations

import io
import json
import multiprocessing as mp
import os
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.schema import INDEX_FILE, Episode, ShardIndex
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.data.sim.engine import World, require_pybullet
from foresight_pl.data.sim.rollout import GENERATOR, SimConfig, simulate_episode
from foresight_pl.errors import DataError

PARTS = ".sim-parts"
WRIST_DIR = "wrist"

_WORLD: Any = None  # one physics client per worker process
_CFGS: tuple[SimConfig, ...] = ()


def _as_tuple(cfgs: SimConfig | Sequence[SimConfig]) -> tuple[SimConfig, ...]:
    """One config, or several that episodes cycle through (episode i uses cfgs[i % len(cfgs)])."""
    out = (cfgs,) if isinstance(cfgs, SimConfig) else tuple(cfgs)
    if not out:
        raise DataError("sim: expected at least one task configuration, found none")
    for c in out:
        c.check()
    for key in ("size", "camera", "action", "chunk_len", "exec_horizon", "wrist"):
        if len({getattr(c, key) for c in out}) > 1:
            raise DataError(f"sim: tasks of one data set must share {key}, found {[getattr(c, key) for c in out]}")
    return out


def config_of(cfgs: tuple[SimConfig, ...], index: int) -> SimConfig:
    """The configuration of episode `index` (tasks cycle by index)."""
    return cfgs[index % len(cfgs)]


def _init_worker(cfgs: tuple[SimConfig, ...]) -> None:
    global _WORLD, _CFGS

    _CFGS = cfgs
    _WORLD = World(cfgs[0].size, cfgs[0].camera, orient=cfgs[0].action == "pose")


def _part_path(parts: Path, index: int) -> Path:
    return parts / f"ep{index:05d}.npz"


def _save_part(parts: Path, index: int, result) -> None:
    ep: Episode = result.episode
    arrays = {
        "frames": ep.frames,
        "chunks": ep.chunks,
        "states": ep.states,
        "policy": ep.policy_features,
        "meta": np.frombuffer(
            json.dumps(
                {
                    "label": ep.label,
                    "onset": ep.failure_onset,
                    "extra": ep.extra,
                    "seconds": result.seconds,
                    "counterfactuals": result.counterfactuals,
                }
            ).encode(),
            np.uint8,
        ),
    }
    if result.wrist is not None:
        arrays["wrist"] = result.wrist
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = _part_path(parts, index).with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, _part_path(parts, index))  # atomic: a killed run never leaves half a part


def _work(args: tuple[Path, int, int]) -> tuple[int, int, int, float, str | None]:
    parts, seed, index = args
    result = simulate_episode(_WORLD, config_of(_CFGS, index), seed, index)
    _save_part(parts, index, result)
    ep = result.episode
    return index, ep.label, ep.num_calls, result.seconds, ep.extra["failure_kind"]


def load_part(parts: Path, index: int, cfg: SimConfig, wrist: bool = False) -> tuple[Episode, dict[str, Any]]:
    """Episode `index` from its cached part (wrist frames instead of the scene frames with `wrist`)."""
    with np.load(_part_path(parts, index), allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes())
        ep = Episode(
            episode_id=f"ep{index:05d}",
            label=int(meta["label"]),
            task=cfg.task,
            policy="scripted-ik",
            exec_horizon=cfg.exec_horizon,
            frames=z["wrist" if wrist else "frames"],
            chunks=z["chunks"],
            states=z["states"],
            policy_features=z["policy"],
            failure_onset=meta["onset"],
            extra=meta["extra"],
        )
    return ep, meta


def data_schema(cfg: SimConfig) -> dict[str, Any]:
    """What actions and states mean (stored in index.json; `schema.check_data_schema`)."""
    pose = cfg.action == "pose"
    names = ["dx", "dy", "dz", *(["droll", "dpitch", "dyaw"] if pose else []), "grip"]
    units = ["m", "m", "m", *(["rad"] * 3 if pose else []), "command"]
    joints = [f"joint{i}" for i in range(1, 8)]
    return {
        "action": {
            "names": names,
            "units": units,
            "mode": "delta",  # moves the commanded end-effector target (docs/data.md §8)
            "gripper": "+1 close, -1 open (grip > 0 closes)",
        },
        "state": {
            "names": [*joints, "finger1", "finger2", "eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw"],
            "units": ["rad"] * 7 + ["m"] * 5 + ["quaternion"] * 4,
        },
        "camera": cfg.camera,
        "source": {"generator": GENERATOR, "simulator": "pybullet", "robot": "franka_panda"},
    }


def _settings(cfgs: tuple[SimConfig, ...], seed: int) -> dict[str, Any]:
    if len(cfgs) == 1:
        return {"generator": GENERATOR, "seed": int(seed), **cfgs[0].describe()}
    return {"generator": GENERATOR, "seed": int(seed), "tasks": [c.describe() for c in cfgs]}


def _open_parts(out: Path, cfg: tuple[SimConfig, ...], seed: int, overwrite: bool) -> Path:
    if (out / INDEX_FILE).exists() and not overwrite:
        raise DataError(f"{out}: already holds a data set (index.json); choose an empty directory or --overwrite")
    parts = out / PARTS
    settings = _settings(cfg, seed)
    file = parts / "settings.json"
    if parts.is_dir() and file.is_file():
        old = json.loads(file.read_text())
        if old != settings and not overwrite:
            changed = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
            raise DataError(
                f"{parts}: holds a partial run with other settings ({', '.join(changed)} differ); "
                "re-run with the same settings to resume, or --overwrite to start again"
            )
        if old != settings:
            shutil.rmtree(parts)
    parts.mkdir(parents=True, exist_ok=True)
    file.write_text(json.dumps(settings, indent=1) + "\n")
    return parts


def simulate_parts(
    out: Path, cfg: SimConfig | Sequence[SimConfig], episodes: int, seed: int, workers: int = 1,
    overwrite: bool = False, progress: bool = True,
) -> tuple[Path, list[int]]:  # fmt: skip
    """Simulate the episodes missing from OUT/.sim-parts; returns the parts folder and the indices done now."""
    cfgs = _as_tuple(cfg)
    require_pybullet()  # here, not in a worker process
    parts = _open_parts(Path(out), cfgs, seed, overwrite)
    todo = [i for i in range(episodes) if not _part_path(parts, i).is_file()]
    # deferred: tqdm on first use; importing this module stays light (torch-free)
    from tqdm import tqdm

    name = "+".join(c.task for c in cfgs)
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"sim {name}", unit="ep", disable=not progress)
    missing = set(todo)
    fails = 0
    for i in range(episodes):
        if i not in missing:
            with np.load(_part_path(parts, i)) as z:
                fails += json.loads(z["meta"].tobytes())["label"]
    done = episodes - len(todo)
    jobs = [(parts, seed, i) for i in todo]
    if workers <= 1 or len(todo) <= 1:
        _init_worker(cfgs)
        results: Iterator = map(_work, jobs)
    else:
        # spawn: a forked child would share the parent's state (and any threads torch started)
        pool = mp.get_context("spawn").Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(cfgs,))
        results = pool.imap_unordered(_work, jobs)
    try:
        for _, label, _, _, _ in results:
            done += 1
            fails += label
            bar.update(1)
            bar.set_postfix(failures=f"{fails / done:.0%}")
    finally:
        bar.close()
        if workers > 1 and len(todo) > 1:
            pool.close()
            pool.join()
    return parts, todo


def write_sim(
    out_dir: str | os.PathLike,
    cfg: SimConfig | Sequence[SimConfig],
    episodes: int,
    seed: int = 0,
    workers: int = 1,
    *,
    overwrite: bool = False,
    progress: bool = True,
    keep_parts: bool = False,
    **writer_kwargs: Any,
) -> ShardIndex:
    """Simulate `episodes` episodes of `cfg` (several configs: episode i uses cfg[i % len]) and write them as
    rollout shards (+ OUT/wrist with cfg.wrist); returns the index."""
    cfgs = _as_tuple(cfg)
    if episodes < 1:
        raise DataError(f"--episodes: expected at least 1, found {episodes}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: expected a directory for the shards, found a file")
    parts, _ = simulate_parts(out, cfgs, episodes, seed, workers, overwrite, progress)
    name = "sim-" + "+".join(c.task for c in cfgs)
    index = write_rollout_shards(
        (load_part(parts, i, config_of(cfgs, i))[0] for i in range(episodes)),
        out,
        dataset=name,
        overwrite=True,
        schema=data_schema(cfgs[0]),
        **writer_kwargs,
    )
    if cfgs[0].wrist:
        write_rollout_shards(
            (load_part(parts, i, config_of(cfgs, i), wrist=True)[0] for i in range(episodes)),
            out / WRIST_DIR,
            dataset=f"{name}-wrist",
            overwrite=True,
            schema={**data_schema(cfgs[0]), "camera": "wrist"},
            **writer_kwargs,
        )
    stats = [load_part(parts, i, config_of(cfgs, i))[1] for i in range(episodes)]
    (out / "sim_settings.json").write_text(
        json.dumps(
            {
                **_settings(cfgs, seed),
                "episodes": episodes,
                "seconds_per_episode": [round(m["seconds"], 3) for m in stats],
            },
            indent=1,
        )
        + "\n"
    )
    if not keep_parts:
        shutil.rmtree(parts)
    return index
