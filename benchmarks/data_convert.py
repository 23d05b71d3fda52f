"""Conversion speed (policy calls/s) of `convert lerobot` (v2.1, v3.0) and `convert hdf5` (robomimic, LIBERO),
and validation of the same shards from local disk and from a loopback HTTP server, side by side.

The sources are written first by `foresight_pl.testing.robot_formats` (not timed). Each converter then runs
twice, alternating formats, and the faster round counts. Times are CPU seconds of this process
(`time.process_time`; PyAV's decoder threads count too) and wall seconds.

    python benchmarks/data_convert.py                 # 16 episodes x 120 frames
    python benchmarks/data_convert.py --episodes 4    # quicker
    python benchmarks/data_convert.py --update-docs   # also rewrite the converters section of docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import re
import shutil
import tempfile
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from foresight_pl.data.convert.hdf5 import HDF5Options, convert_hdf5
from foresight_pl.data.convert.lerobot import LeRobotOptions, convert_lerobot
from foresight_pl.data.validate import validate_dataset
from foresight_pl.testing.robot_formats import write_hdf5, write_lerobot

SECTION = "## Data: converters (LeRobot, HDF5) and shards by URL"


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):
        pass


def timed(fn):
    """(result, cpu s, wall s) of fn()."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--frames", type=int, default=120, help="frames per episode")
    ap.add_argument("--exec-horizon", type=int, default=4)
    ap.add_argument("--chunk-len", type=int, default=8)
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args()
    n, h, c = args.episodes, args.exec_horizon, args.chunk_len
    lengths = tuple(args.frames + (i % 3) for i in range(n))
    tmp = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    print(f"writing sources to {tmp} ...")
    write_lerobot(tmp / "v2.1", "v2.1", lengths, cameras=("observation.images.top",), size=(96, 128))
    write_lerobot(tmp / "v3.0", "v3.0", lengths, cameras=("observation.images.top",), size=(96, 128))
    write_hdf5(tmp / "robomimic.hdf5", "robomimic", lengths, size=(84, 84), label="rewards")
    write_hdf5(tmp / "libero.hdf5", "libero", lengths, size=(128, 128), label="dones")
    # warm-up: imports (webdataset pulls in torch) are a once-per-process cost, not conversion speed
    convert_hdf5(tmp / "robomimic.hdf5", tmp / "warm", HDF5Options(exec_horizon=h, chunk_len=c, progress=False))

    jobs = {
        "lerobot v2.1 (mp4 h264 128x96, 1 camera)": lambda out: convert_lerobot(
            tmp / "v2.1", out, LeRobotOptions(exec_horizon=h, chunk_len=c, progress=False), overwrite=True
        ),
        "lerobot v3.0 (concatenated mp4, 128x96)": lambda out: convert_lerobot(
            tmp / "v3.0", out, LeRobotOptions(exec_horizon=h, chunk_len=c, progress=False), overwrite=True
        ),
        "hdf5 robomimic (84x84, 1 camera)": lambda out: convert_hdf5(
            tmp / "robomimic.hdf5", out, HDF5Options(exec_horizon=h, chunk_len=c, progress=False), overwrite=True
        ),
        "hdf5 LIBERO (128x128, 2 cameras, flip)": lambda out: convert_hdf5(
            tmp / "libero.hdf5",
            out,
            HDF5Options(
                exec_horizon=h, chunk_len=c, cameras=["agentview_rgb", "eye_in_hand_rgb"], flip=True, progress=False
            ),
            overwrite=True,
        ),
    }
    best: dict[str, tuple[float, float, int, int]] = {}
    for _ in range(2):
        for i, (name, job) in enumerate(jobs.items()):
            index, cpu, wall = timed(lambda job=job, i=i: job(tmp / f"out{i}"))
            frames = sum(lengths)
            if name not in best or wall < best[name][1]:
                best[name] = (cpu, wall, index.num_calls, frames)
    rows = []
    for name, (cpu, wall, calls, frames) in best.items():
        rows.append(
            f"| {name} | {calls} | {frames} | {cpu:.2f} | {wall:.2f} | {calls / cpu:.0f} | {calls / wall:.0f} | "
            f"{frames / wall:.0f} |"
        )

    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(tmp)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/out0"
    local = remote = None
    for _ in range(2):
        r_local, cpu_l, wall_l = timed(lambda: validate_dataset(tmp / "out0"))
        r_remote, cpu_r, wall_r = timed(lambda: validate_dataset(url))
        assert r_local.ok and r_remote.ok
        if local is None or wall_l < local[1]:
            local = (cpu_l, wall_l)
        if remote is None or wall_r < remote[1]:
            remote = (cpu_r, wall_r)
    server.shutdown()
    server.server_close()
    shutil.rmtree(tmp)
    calls = r_local.num_calls

    machine = f"{platform.machine()}, {os.cpu_count()} CPUs (shared), Python {platform.python_version()}, no GPU"
    lines = [
        SECTION,
        "",
        f"`python benchmarks/data_convert.py` ({n} episodes of ~{args.frames} frames, exec_horizon {h}, "
        f"chunk_len {c}, png frames; {machine}). Best of 2 alternating rounds; CPU includes PyAV's decode threads. "
        "On the shared machine wall time is 2-3x the CPU time (other jobs); calls / CPU s is the stable figure.",
        "",
        "| source | calls | frames | CPU s | wall s | calls / CPU s | calls/s (wall) | source frames/s (wall) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        "| validate the LeRobot v2.1 shards | calls | CPU s | wall s | calls/s (wall) |",
        "|---|---:|---:|---:|---:|",
        f"| local directory | {calls} | {local[0]:.2f} | {local[1]:.2f} | {calls / local[1]:.0f} |",
        f"| http://127.0.0.1 (stdlib streaming GET) | {calls} | {remote[0]:.2f} | {remote[1]:.2f} | "
        f"{calls / remote[1]:.0f} |",
        f"| ratio http / local (wall) | | | {remote[1] / local[1]:.2f}x | |",
    ]
    text = "\n".join(lines)
    print(text)
    if args.update_docs:
        doc = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
        body = doc.read_text()
        pattern = re.compile(re.escape(SECTION) + r".*?(?=\n## |\Z)", re.S)
        body = pattern.sub(text + "\n", body) if pattern.search(body) else body.rstrip() + "\n\n" + text + "\n"
        doc.write_text(body)
        print(f"updated {doc}")


if __name__ == "__main__":
    main()
