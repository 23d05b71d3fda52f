"""Cost of the frame kinds per monitor call: pooled pixels and colour edges beside the tiny encoder's frame.

The online monitor computes ``pixels`` (pool_frames) and ``edges`` (pool_edges) from each call's uint8 frame
next to encoding it. This script times the three side by side, per frame size, one frame at a time (as
``FailureMonitor.step`` does), median over repeats after a warm-up, and prints each kind's cost as a ratio of
the encoder's. It also times the offline writer on a whole episode (T frames at once).

    python benchmarks/frame_kinds.py                 # 64 and 128 px, grid 8, tiny encoder, CPU
    python benchmarks/frame_kinds.py --sizes 256 --device cuda
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.features.edges import pool_edges
from foresight_pl.features.pixels import pool_frames


def _median_ms(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median wall time of fn() in ms, after 5 warm-up calls; CUDA synchronised around each call."""
    for _ in range(5):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _row(size: int, args: argparse.Namespace, device: torch.device) -> str:
    """One table row: the three per-call costs at this frame size and their ratios."""
    torch.manual_seed(0)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", img_size=size, action_dim=4, chunk_len=8)
    backbone = backbone.to(device).eval()
    frame = torch.randint(0, 256, (1, size, size, 3), dtype=torch.uint8, device=device)
    episode = torch.randint(0, 256, (args.calls, size, size, 3), dtype=torch.uint8, device=device)
    with torch.no_grad():
        enc = _median_ms(lambda: backbone.encode_frame(frame), args.repeats, device)
        pix = _median_ms(lambda: pool_frames(frame, args.grid), args.repeats, device)
        edg = _median_ms(lambda: pool_edges(frame, args.grid), args.repeats, device)
        whole = _median_ms(lambda: pool_edges(episode, args.grid), max(args.repeats // 20, 5), device)
    return f"| {size} px | {enc:.3f} | {pix:.3f} | {edg:.3f} | {edg / enc:.2f} | {edg / pix:.1f} | {whole:.1f} |"


def main(argv: list[str] | None = None) -> int:
    """Print per-call ms of encoder / pixels / edges and their ratios, per frame size."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="64,128", help="frame sizes (px), comma-separated")
    parser.add_argument("--grid", type=int, default=8, help="cells per side of both kinds (cpu_small: 8)")
    parser.add_argument("--calls", type=int, default=70, help="frames of the episode the offline writer pools")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: beside a policy)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device {device}, {args.threads} thread(s), grid {args.grid}, median of {args.repeats} calls")
    print("| frame | encoder (tiny) ms | pixels ms | edges ms | edges / encoder | edges / pixels | episode edges ms |")
    print("|---|---|---|---|---|---|---|")
    for size in (int(s) for s in args.sizes.split(",") if s):
        print(_row(size, args, device))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
