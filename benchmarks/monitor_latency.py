"""Per-call latency of the online FailureMonitor against recomputing the offline pipeline over the prefix.

At call t a monitor that is not incremental has to run the offline pipeline on calls 0..t (encode t+1
frames, run the predictor over t+1 windows, run the detector over t+1 steps) to get s_t; the
FailureMonitor encodes one frame, runs the predictor over one window and steps the head once. This
script measures both side by side at t = 10, 100, 400, 850 (BEHAVIOR-1K's longest task averages 849
calls), per backbone preset, with the share of the monitor step spent in encoder, predictor and head,
and the head step alone at each t (constant-cost check for the LSTM state and the Transformer KV cache).

How each number is obtained (printed next to it):
* monitor (b): a real ``FailureMonitor.step`` at call t, repeated from a ``snapshot()`` of the monitor
  taken at t (``restore()`` before each), round-robin over the t's, median. To reach call t, a preset
  whose step is cheap is stepped through every earlier call ("real"); a large one is stepped through the
  first K calls (the ring buffer is then full, so encoder and predictor work no longer depends on t) and
  the detector alone is fed the remaining calls ("ff", fast-forward), so a call at t = 850 of a ViT-B
  backbone does not need 850 encoded frames first. Shares of encoder / predictor / head / other (input
  checks, buffers, Python) are sums over the timed calls.
* offline (a): ``extract_episode_features`` + the head's forward on the prefix, timed directly when the
  expected time is within --offline-budget-s ("direct"); otherwise it is the sum of the measured per-frame
  encoding cost x (t+1), the measured per-window predictor cost x the number of windows, and a directly
  measured head forward on t+1 calls ("model": the offline pipeline is exactly that sum; the table shows
  model / direct where both exist, to check it).

    python benchmarks/monitor_latency.py --quick               # tiny preset, t = 10, 100 (~1 min)
    python benchmarks/monitor_latency.py                       # tiny + vit_base on this CPU
    python benchmarks/monitor_latency.py --device cuda --presets vit_giant --dtype bfloat16   # on a GPU
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.detectors.lstm import LSTMHead
from foresight_pl.detectors.mlp import MLPHead
from foresight_pl.detectors.transformer import TransformerHead
from foresight_pl.features.latents import encode_episode, predicted_latents
from foresight_pl.monitor.failure_monitor import FailureMonitor

# Backbone presets: encoder, predictor, frame size. vit_base keeps ViT-B widths and depths (768 x 12 for both)
# at 64 px (16 tokens per frame) so that a 2-core CPU finishes; --img-size 256 gives the full-size grid.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"preset": "tiny", "predictor_preset": "tiny", "img_size": 64},
    "vit_base": {"preset": "vit_base", "predictor_preset": "vit_base", "img_size": 64},
    "vit_giant": {"preset": "vit_giant", "predictor_preset": "ac_vitg", "img_size": 256},  # the paper's (GPU)
}
# A 7-D action (as the official AC predictor), chunks of 8, a 7-D state token, a window of K = 8 calls.
COMMON = {"action_dim": 7, "chunk_len": 8, "use_state": True, "state_dim": 7, "context_len": 8}
MAX_REPEATS = 50
# The paper's detector heads (appendix "Failure detector architectures"), as in configs/detector/*.yaml.
HEADS = {
    "mlp": lambda d: MLPHead(d, hidden_dim=256, num_layers=2, dropout=0.1),
    "lstm": lambda d: LSTMHead(d, hidden_dim=256, num_layers=2, dropout=0.1),
    "transformer": lambda d: TransformerHead(d, hidden_dim=256, num_layers=2, num_heads=4, ff_dim=1024, dropout=0.1),
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device) -> tuple[Any, float]:
    _sync(device)
    start = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - start


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def make_episode(num_calls: int, img: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random frames (T, img, img, 3) uint8, chunks (T, 8, 7) and states (T, 7): latency does not depend on content."""
    rng = np.random.default_rng(seed)
    return {
        "frames": rng.integers(0, 256, size=(num_calls, img, img, 3), dtype=np.uint8),
        "chunks": rng.normal(size=(num_calls, COMMON["chunk_len"], COMMON["action_dim"])).astype(np.float32),
        "states": rng.normal(size=(num_calls, COMMON["state_dim"])).astype(np.float32),
    }


@torch.no_grad()
def offline_at(backbone, head, ep, t: int, device: torch.device) -> dict[str, float]:
    """Time the offline pipeline on calls 0..t: encoder, predictor (all windows), head forward (seconds)."""
    frames = torch.from_numpy(ep["frames"][: t + 1])
    tokens, enc = _timed(lambda: encode_episode(backbone, frames), device)
    chunks = torch.from_numpy(ep["chunks"][: t + 1]).to(device)
    states = torch.from_numpy(ep["states"][: t + 1]).to(device)
    feats, pred = _timed(lambda: predicted_latents(backbone, tokens, chunks, states), device)
    _, hd = _timed(lambda: torch.sigmoid(head(feats[None].to(head.out.weight.dtype)))[0, -1].item(), device)
    return {"encoder": enc, "predictor": pred, "head": hd, "total": enc + pred + hd}


def num_windows(t: int, k: int) -> int:
    """Predictor windows the offline pipeline runs for calls 0..t: the first window, then one per full window."""
    calls = t + 1
    return 1 + max(0, calls - k + 1) if calls >= k else 1


@torch.no_grad()
def offline_rates(backbone, ep, device: torch.device) -> dict[str, float]:
    """Per-frame encoder cost (one 64-frame batch) and per-window predictor cost (a 32-window batch), seconds."""
    k = backbone.context_len
    frames = torch.from_numpy(ep["frames"][:64])
    tokens, enc = _timed(lambda: encode_episode(backbone, frames), device)
    n = k - 1 + 32  # the first window + one batch of 32 full windows
    toks = tokens[:n] if tokens.shape[0] >= n else tokens.repeat(-(-n // tokens.shape[0]), 1, 1)[:n]
    chunks = torch.from_numpy(ep["chunks"][:n]).to(device)
    states = torch.from_numpy(ep["states"][:n]).to(device)
    _, pred = _timed(lambda: predicted_latents(backbone, toks, chunks, states), device)
    return {"per_frame": enc / len(frames), "per_window": pred / num_windows(n - 1, k)}


@torch.no_grad()
def head_steps(head, dim: int, calls: list[int], repeats: int, device: torch.device, dtype: torch.dtype) -> dict:
    """Median seconds of one head.step from the state after t calls, for every t in `calls`.

    The states are built first (copies, so timing one cannot touch another's cache); the timed steps then go
    round-robin over t, so a change in machine load over the run hits every t alike.
    """
    gen = torch.Generator().manual_seed(0)
    xs = torch.randn(max(calls) + 1, 1, dim, generator=gen).to(device=device, dtype=dtype)
    state = head.init_state(1, device=device, dtype=dtype)
    saved = {}
    for i in range(max(calls) + 1):
        if i in calls:
            saved[i] = copy.deepcopy(state)
        _, state = head.step(xs[i], state)
    times: dict[int, list[float]] = {t: [] for t in calls}
    for _ in range(repeats):
        for t in calls:
            _, dt = _timed(lambda t=t: head.step(xs[t], saved[t]), device)
            times[t].append(dt)
    return {t: _median(v) for t, v in times.items()}


def bench_preset(name: str, args: argparse.Namespace, device: torch.device, dtype: torch.dtype) -> dict[str, Any]:
    """All measurements of one backbone preset."""
    cfg = dict(PRESETS[name])
    if args.img_size:
        cfg["img_size"] = args.img_size
    torch.manual_seed(0)
    backbone = VJEPA2Backbone(**cfg, **COMMON).to(device=device, dtype=dtype).eval()
    dim, k = backbone.feature_dim, backbone.context_len
    calls = sorted(args.calls)
    ep = make_episode(max(calls) + 1, cfg["img_size"])
    head = HEADS["transformer"](dim).to(device=device, dtype=dtype).eval()
    band = np.full(64, 0.5)  # a flat band: the threshold look-up is part of the step
    monitor = FailureMonitor(backbone, head, band, device=device, dtype=dtype, record_timings=True)
    print(
        f"[{name}] encoder {cfg['preset']}, predictor {cfg['predictor_preset']}, {cfg['img_size']} px "
        f"({backbone.tokens_per_frame} tokens/frame), D={dim}, K={k}, {device}, {dtype}",
        flush=True,
    )

    # (b) the monitor: K real calls first (warm-up; they fill the ring buffer), then the chosen calls.
    def real_step() -> dict[str, float]:
        t = monitor.t
        _, total = _timed(lambda: monitor.step(ep["frames"][t], ep["chunks"][t], ep["states"][t]), device)
        return {**monitor.last_timings, "total": total}

    warm = [real_step() for _ in range(k)]
    step_cost = _median([w["total"] for w in warm[k // 2 :]])
    mode = "real" if step_cost * max(calls) <= args.real_budget_s else "ff"
    # Cheap steps are timed over more calls (the machine is shared; medians of few short timings are noisy).
    repeats = args.repeats or int(min(MAX_REPEATS, max(5, 1.0 / max(step_cost, 1e-6))))
    gen = torch.Generator().manual_seed(1)
    snapshots = {}
    for t in calls:
        if t < monitor.t:
            raise SystemExit(f"call {t} < K={k}: choose calls >= K (the ring buffer fills in the first K calls)")
        if mode == "real":
            while monitor.t < t:
                real_step()
        else:
            monitor._advance_head_only(torch.randn(t - monitor.t, dim, generator=gen))
        snapshots[t] = monitor.snapshot()
    # The same call t again and again (restored from its snapshot), round-robin over t, so that a change of
    # machine load during the run hits every t alike.
    timed: dict[int, list[dict[str, float]]] = {t: [] for t in calls}
    for _ in range(repeats):
        for t in calls:
            monitor.restore(snapshots[t])
            timed[t].append(real_step())
    monitor_rows: dict[int, dict[str, Any]] = {}
    for t in calls:
        rows = timed[t]
        monitor_rows[t] = {key: _median([r[key] for r in rows]) for key in ("encoder", "predictor", "head", "total")}
        # Shares from sums over the same calls, so that they add up with the rest (checks, buffers, Python).
        total = sum(r["total"] for r in rows)
        share = {key: sum(r[key] for r in rows) / total for key in ("encoder", "predictor", "head")}
        monitor_rows[t]["share"] = {**share, "other": 1.0 - sum(share.values())}
        print(f"[{name}] monitor t={t}: {1e3 * monitor_rows[t]['total']:.2f} ms ({mode})", flush=True)

    # (a) the offline pipeline on the prefix.
    rates = offline_rates(backbone, ep, device)
    offline_rows: dict[int, dict[str, Any]] = {}
    for t in calls:
        model_enc = rates["per_frame"] * (t + 1)
        model_pred = rates["per_window"] * num_windows(t, k)
        row: dict[str, Any] = {}
        if model_enc + model_pred <= args.offline_budget_s or t == calls[0]:
            row.update(offline_at(backbone, head, ep, t, device))
            row["how"] = "direct"
        else:
            feats = torch.randn(1, t + 1, dim, generator=gen).to(device=device, dtype=dtype)
            with torch.no_grad():
                _, hd = _timed(lambda x=feats: head(x), device)
            row.update(
                {"encoder": model_enc, "predictor": model_pred, "head": hd, "total": model_enc + model_pred + hd}
            )
            row["how"] = "model"
        row["model_total"] = model_enc + model_pred + row["head"]
        offline_rows[t] = row
        print(f"[{name}] offline t={t}: {1e3 * row['total']:.1f} ms ({row['how']})", flush=True)

    heads = {}
    for hname, build in HEADS.items():
        h = build(dim).to(device=device, dtype=dtype).eval()
        heads[hname] = head_steps(h, dim, calls, args.head_repeats, device, dtype)
    return {
        "preset": name,
        "config": {**cfg, **COMMON},
        "tokens_per_frame": backbone.tokens_per_frame,
        "feature_dim": dim,
        "monitor_mode": mode,
        "monitor_repeats": repeats,
        "monitor": monitor_rows,
        "offline": offline_rows,
        "offline_rates": rates,
        "head_step": heads,
    }


def markdown(result: dict[str, Any]) -> str:
    """The tables of one preset as GitHub markdown."""
    name, calls = result["preset"], sorted(result["monitor"])
    cfg = result["config"]
    out = [
        f"**{name}** (encoder `{cfg['preset']}`, predictor `{cfg['predictor_preset']}`, {cfg['img_size']} px = "
        f"{result['tokens_per_frame']} tokens/frame, D = {result['feature_dim']}, K = {cfg['context_len']}; "
        f"monitor head: Transformer 256x2; monitor calls: {result['monitor_mode']}, median of "
        f"{result['monitor_repeats']} repeats of call t)",
        "",
        "| t | offline (a) ms | how | monitor (b) ms | (a)/(b) | encoder | predictor | head | other |",
        "|---:|---:|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for t in calls:
        a, b = result["offline"][t], result["monitor"][t]
        how = a["how"] if a["how"] == "model" else f"direct (model {a['model_total'] / a['total']:.2f}x)"
        share = {key: 100 * v for key, v in b["share"].items()}
        out.append(
            f"| {t} | {1e3 * a['total']:.1f} | {how} | {1e3 * b['total']:.2f} | {a['total'] / b['total']:.1f} | "
            f"{share['encoder']:.0f} % | {share['predictor']:.0f} % | {share['head']:.1f} % | "
            f"{share['other']:.0f} % |"
        )
    first, last = calls[0], calls[-1]
    out += [
        "",
        f"monitor step at t={last} / t={first}: "
        f"{result['monitor'][last]['total'] / result['monitor'][first]['total']:.2f}x",
        "",
        "| head step (ms) | " + " | ".join(f"t={t}" for t in calls) + f" | t={last} / t={first} |",
        "|:---|" + "---:|" * (len(calls) + 1),
    ]
    for hname, row in result["head_step"].items():
        ratio = row[last] / row[first]
        verdict = "" if hname == "mlp" else (" (<= 1.5x: yes)" if ratio <= 1.5 else " (<= 1.5x: NO)")
        out.append(f"| {hname} | " + " | ".join(f"{1e3 * row[t]:.3f}" for t in calls) + f" | {ratio:.2f}x{verdict} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run every preset, print the markdown tables (and write JSON with --out)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny preset only, t = 10 and 100, fewer repeats")
    p.add_argument("--presets", nargs="+", choices=sorted(PRESETS), help="presets (default: tiny vit_base)")
    p.add_argument("--calls", nargs="+", type=int, help="call indices t (default: 10 100 400 850)")
    p.add_argument("--img-size", type=int, help="override the presets' frame size")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the machine is shared)")
    p.add_argument(
        "--repeats",
        type=int,
        default=0,
        help=f"timed repeats of call t (median); 0: about 1 s worth per t, 5 to {MAX_REPEATS}",
    )
    p.add_argument("--head-repeats", type=int, default=500, help="timed head steps per t, round-robin (median)")
    p.add_argument(
        "--real-budget-s",
        type=float,
        default=120.0,
        help="step the monitor through every call when that takes at most this long, else fast-forward",
    )
    p.add_argument(
        "--offline-budget-s",
        type=float,
        default=60.0,
        help="time the offline pipeline directly when expected within this many seconds, else model it",
    )
    p.add_argument("--out", help="write all measurements as JSON here")
    args = p.parse_args(argv)
    if args.quick:
        args.presets = args.presets or ["tiny"]
        args.calls = args.calls or [10, 100]
        args.repeats = args.repeats or 5
        args.head_repeats = min(args.head_repeats, 100)
    args.presets = args.presets or ["tiny", "vit_base"]
    args.calls = args.calls or [10, 100, 400, 850]
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is visible")
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} torch thread(s)"
    print(f"monitor latency on {where}; torch {torch.__version__}", flush=True)
    results = [bench_preset(name, args, device, dtype) for name in args.presets]
    print()
    for r in results:
        print(markdown(r))
        print()
    if args.out:
        Path(args.out).write_text(json.dumps({"device": where, "dtype": args.dtype, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
