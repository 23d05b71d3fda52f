"""Per-call latency through `foresight serve` (monitor mode, 127.0.0.1) against in-process FailureMonitor.step.

The server runs in its own process (as beside a robot: the client is another program), over the same
random-weight models the in-process monitor uses (same seed; the first scores are checked equal). For each
N in --clients, N client threads (MonitorClient) each run an episode of M calls at once; per-call latency
is the round trip seen by the client (encode, websocket, decode, the step, the reply). The in-process
reference is ``FailureMonitor.step`` on the same frames in this process, measured in the same run: for N = 1
in blocks of 25 calls alternating with the server's (both episodes advance together, so load changes on a
shared machine hit both), for N > 1 one in-process episode before and one after the concurrent run.

Printed per N: p50 / p99 per-call latency (server and in-process), their p50 ratio, calls per second (all
clients together; in-process: one stream), the server-side step time (latency_ms in the replies) and the
p50 of the last fifth of calls over the first fifth (growth with t; on a shared machine the load drifts, so
for N = 1, where both episodes advance in alternating blocks, the server's growth over the in-process growth
is the number that isolates serving).

    python benchmarks/serve_latency.py                     # N = 1, 4; M = 200; tiny preset, Transformer head
    python benchmarks/serve_latency.py --clients 1 --calls 100 --threads 1
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import threading
import time

import numpy as np
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.detectors.transformer import TransformerHead
from foresight_pl.monitor.failure_monitor import FailureMonitor

# As benchmarks/monitor_latency.py: tiny encoder + predictor at 64 px, 7-D actions, chunks of 8, a 7-D state,
# window K = 8, the paper's Transformer head (256 wide, 2 layers, 4 heads, FF 1024); random weights.
COMMON = {"action_dim": 7, "chunk_len": 8, "use_state": True, "state_dim": 7, "context_len": 8}
BLOCK = 25  # calls per alternating block (N = 1)


def build_monitor(seed: int = 0) -> FailureMonitor:
    """The benchmark's monitor: random tiny backbone and Transformer head (seeded), a flat band at 0.5."""
    torch.manual_seed(seed)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", img_size=64, **COMMON)
    head = TransformerHead(backbone.pooled_dim, hidden_dim=256, num_layers=2, num_heads=4, ff_dim=1024, dropout=0.1)
    return FailureMonitor(backbone, head, np.full(1000, 0.5))


def make_episode(num_calls: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random frames (T, 64, 64, 3) uint8, chunks (T, 8, 7), states (T, 7): latency does not depend on content."""
    rng = np.random.default_rng(seed)
    return {
        "frames": rng.integers(0, 256, size=(num_calls, 64, 64, 3), dtype=np.uint8),
        "chunks": rng.normal(size=(num_calls, 8, 7)).astype(np.float32),
        "states": rng.normal(size=(num_calls, 7)).astype(np.float32),
    }


def _serve(port_queue, stop, threads: int) -> None:
    """The server process: the same models, serve on 127.0.0.1 until `stop` is set."""
    torch.set_num_threads(threads)
    from foresight_pl.serve.protocol import ServeOptions
    from foresight_pl.serve.server import MonitorServer

    server = MonitorServer(build_monitor(), ServeOptions(port=0)).start_in_thread()
    port_queue.put(server.port)
    stop.wait()
    server.stop()


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


class Stream:
    """One episode through a MonitorClient, call by call: per-call round trips (s) and the replies."""

    def __init__(self, port: int, ep: dict[str, np.ndarray], episode_id: str) -> None:
        from foresight_pl.serve.client import MonitorClient

        self.client = MonitorClient(port=port, timeout=60)
        self.client.reset(episode_id)
        self.ep, self.t, self.times, self.replies = ep, 0, [], []

    def calls(self, n: int) -> None:
        for _ in range(n):
            t = self.t
            start = time.perf_counter()
            reply = self.client.step(self.ep["frames"][t], self.ep["chunks"][t], self.ep["states"][t])
            self.times.append(time.perf_counter() - start)
            self.replies.append(reply)
            self.t += 1


def local_calls(monitor: FailureMonitor, ep: dict[str, np.ndarray], n: int, times: list[float], scores: list) -> None:
    """n more in-process steps of the monitor's episode, timed one by one."""
    for _ in range(n):
        t = monitor.t
        start = time.perf_counter()
        out = monitor.step(ep["frames"][t], ep["chunks"][t], ep["states"][t])
        times.append(time.perf_counter() - start)
        scores.append(out.score)


def growth(times: list[float]) -> float:
    """p50 of the last fifth of an episode's calls over the p50 of its first fifth."""
    k = max(1, len(times) // 5)
    return float(np.median(times[-k:]) / np.median(times[:k]))


def main() -> None:
    """Run the benchmark and print one table row and one JSON line per N."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4], help="concurrent clients N (default 1 4)")
    parser.add_argument("--calls", type=int, default=200, help="calls per client episode M (default 200)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, server and in-process (default 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ctx = mp.get_context("spawn")
    port_queue, stop = ctx.Queue(), ctx.Event()
    proc = ctx.Process(target=_serve, args=(port_queue, stop, args.threads), daemon=True)
    proc.start()
    port = port_queue.get(timeout=300)
    ep = make_episode(args.calls)
    print(f"serve_latency: tiny preset, Transformer head, M = {args.calls} calls per episode, torch threads "
          f"{args.threads}, load average {os.getloadavg()[0]:.1f}, torch {torch.__version__}")  # fmt: skip
    print("| N clients | server p50 ms | server p99 ms | in-process p50 ms | in-process p99 ms | p50 ratio | "
          "calls/s server | calls/s in-process | server step p50 ms | growth server | growth in-process | "
          "growth ratio |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    try:
        for n in args.clients:
            local_times: list[float] = []
            local_scores: list[float] = []
            if n == 1:
                monitor, stream = build_monitor(), Stream(port, ep, "bench0")
                start_local, start_server = 0.0, 0.0
                while stream.t < args.calls:
                    k = min(BLOCK, args.calls - stream.t)
                    t0 = time.perf_counter()
                    local_calls(monitor, ep, k, local_times, local_scores)
                    t1 = time.perf_counter()
                    stream.calls(k)
                    start_local += t1 - t0
                    start_server += time.perf_counter() - t1
                streams, wall, local_wall = [stream], start_server, start_local
                same = np.abs(np.array([r["score"] for r in stream.replies]) - np.array(local_scores)).max()
                assert same < 1e-5, f"server and in-process scores differ by {same}"
            else:
                times_before: list[float] = []
                t0 = time.perf_counter()
                local_calls(build_monitor(), ep, args.calls, times_before, [])
                local_wall = time.perf_counter() - t0
                streams = [Stream(port, ep, f"bench{i}") for i in range(n)]
                threads = [threading.Thread(target=s.calls, args=(args.calls,)) for s in streams]
                t0 = time.perf_counter()
                for th in threads:
                    th.start()
                for th in threads:
                    th.join()
                wall = time.perf_counter() - t0
                t0 = time.perf_counter()
                local_calls(build_monitor(), ep, args.calls, local_times, [])
                local_wall = (local_wall + time.perf_counter() - t0) / 2
                local_times = times_before + local_times
            server_times = [x for s in streams for x in s.times]
            steps = [r["latency_ms"] / 1e3 for s in streams for r in s.replies]
            row = {
                "clients": n,
                "calls": args.calls,
                "server_p50_ms": _pct(server_times, 50),
                "server_p99_ms": _pct(server_times, 99),
                "local_p50_ms": _pct(local_times, 50),
                "local_p99_ms": _pct(local_times, 99),
                "calls_per_s_server": n * args.calls / wall,
                "calls_per_s_local": len(local_times) / (local_wall * (2 if n > 1 else 1)),
                "server_step_p50_ms": _pct(steps, 50),
                "growth_server": float(np.mean([growth(s.times) for s in streams])),
                "growth_local": growth(local_times[: args.calls]),
            }
            row["p50_ratio"] = row["server_p50_ms"] / row["local_p50_ms"]
            row["growth_ratio"] = row["growth_server"] / row["growth_local"]
            for s in streams:
                s.client.close()
            print(
                f"| {n} | {row['server_p50_ms']:.2f} | {row['server_p99_ms']:.2f} | {row['local_p50_ms']:.2f} | "
                f"{row['local_p99_ms']:.2f} | {row['p50_ratio']:.2f} | {row['calls_per_s_server']:.1f} | "
                f"{row['calls_per_s_local']:.1f} | {row['server_step_p50_ms']:.2f} | {row['growth_server']:.2f} | "
                f"{row['growth_local']:.2f} | {row['growth_ratio']:.2f} |",
                flush=True,
            )
            print("json", json.dumps(row), flush=True)
    finally:
        stop.set()
        proc.join(30)


if __name__ == "__main__":
    main()
