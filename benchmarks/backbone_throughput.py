"""Throughput of our V-JEPA 2 encoder and AC predictor beside the official modules (cc-vjepa2), same process.

For each preset and dtype the script builds the official module (cc-vjepa2, the reference implementation),
copies its weights into ours (strict load), checks the outputs agree, and times both in interleaved rounds
(so background load hits both alike). It reports frames/s, achieved GFLOP/s (analytic FLOP counts, below),
the share of a matmul peak timed in the same interleaved rounds, and the headline ratio ours/official
(> 1 means we are faster).

    python benchmarks/backbone_throughput.py              # tiny + vit_base, fp32 + bf16, on CPU
    python benchmarks/backbone_throughput.py --quick      # fewer rounds, smaller batches (a smoke run)
    python benchmarks/backbone_throughput.py --device cuda --presets vit_giant   # ViT-g + AC predictor, 8 frames

FLOPs (multiply-add = 2 FLOPs), per block with L tokens, width D, MLP hidden M:
    qkv 6·L·D², proj 2·L·D², MLP 4·L·D·M, attention scores and values 4·L²·D (dense; the predictor's step-causal
    mask is applied inside a dense SDPA by both implementations); patch embedding 2·N·D·(3·t·p²) per tubelet
    (the image path of ours sums the two time slices first and does half of it, still counted in full);
    predictor: embedding 2·T·N·D·P + projection 2·T·N·P·D on top of its blocks.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from functools import partial

import torch
import torch.nn.functional as F
from torch import nn

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.backbones.vjepa2.presets import ENCODER_PRESETS, PREDICTOR_PRESETS

warnings.filterwarnings("ignore")

# preset -> (encoder preset, predictor preset, frames per encoder batch, predictor steps, quick variants)
CONFIGS = {
    "tiny": ("tiny", "tiny", 16, 8, (16, 8)),
    "vit_base": ("vit_base", "vit_base", 4, 8, (2, 4)),
    "vit_giant": ("vit_giant", "ac_vitg", 8, 8, (8, 8)),
}


def block_flops(tokens: int, width: int, mlp_hidden: int) -> float:
    """FLOPs of one transformer block over `tokens` tokens (dense attention)."""
    return 8 * tokens * width**2 + 4 * tokens * width * mlp_hidden + 4 * tokens**2 * width


def encoder_flops(preset: str, frames: int) -> float:
    """FLOPs to encode `frames` images, each a duplicated 2-frame tubelet."""
    cfg = ENCODER_PRESETS[preset]
    n = (cfg.img_size // cfg.patch_size) ** 2
    embed = 2 * n * cfg.embed_dim * 3 * cfg.tubelet_size * cfg.patch_size**2
    return frames * (embed + cfg.depth * block_flops(n, cfg.embed_dim, cfg.mlp_hidden))


def predictor_flops(enc: str, pred: str, steps: int, cond: int) -> float:
    """FLOPs of one predictor call over `steps` frames with `cond` conditioning tokens per step."""
    e, p = ENCODER_PRESETS[enc], PREDICTOR_PRESETS[pred]
    n = (e.img_size // e.patch_size) ** 2
    tokens = steps * (n + cond)
    io = 2 * steps * n * e.embed_dim * p.embed_dim * 2
    return io + p.depth * block_flops(tokens, p.embed_dim, p.mlp_hidden) + 2 * steps * cond * 7 * p.embed_dim


def sync(device: torch.device) -> None:
    """Wait for queued GPU work so wall-clock timings are real."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def autocast(device: torch.device, dtype: str):
    """bf16 autocast context (the way training and the monitor run mixed precision), or nothing for fp32."""
    if dtype == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


def time_interleaved(
    fns: dict[str, Callable[[], object]], rounds: int, inner: int, device: torch.device, dtype: str
) -> dict[str, dict[str, float]]:
    """Best and median seconds per call of each function, timed alternately in `rounds` rounds."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    with torch.no_grad(), autocast(device, dtype):
        for fn in fns.values():  # warm-up (allocator, kernels, autocast caches)
            fn()
            fn()
        sync(device)
        for _ in range(rounds):
            for name, fn in fns.items():
                sync(device)
                t0 = time.perf_counter()
                for _ in range(inner):
                    fn()
                sync(device)
                times[name].append((time.perf_counter() - t0) / inner)
    return {k: {"best": min(v), "median": statistics.median(v)} for k, v in times.items()}


def matmul_fn(device: torch.device, dtype: str, size: int) -> Callable[[], object]:
    """A square matmul in the row's dtype (bf16 as a direct bf16 matmul); 2*size**3 FLOPs per call."""
    dt = torch.bfloat16 if dtype == "bf16" else torch.float32
    a = torch.randn(size, size, device=device, dtype=dt)
    b = torch.randn(size, size, device=device, dtype=dt)
    return lambda: a @ b


def timed_row(fns: dict, args, device: torch.device, dtype: str, inner: int) -> tuple[dict, float]:
    """Time ours and official with the matmul peak interleaved in the same rounds (same background load)."""
    size = args.peak_size
    fns = {**fns, "peak": matmul_fn(device, dtype, size)}
    t = time_interleaved(fns, args.rounds, inner, device, dtype)
    peak = 2 * size**3 / t.pop("peak")["best"] / 1e9
    return t, peak


def official_encoder(preset: str):
    """The cc-vjepa2 VisionTransformer with the preset's shape (LayerNorm eps 1e-6, RoPE, SDPA)."""
    from vjepa2.models.vision_transformer import VisionTransformer

    cfg = ENCODER_PRESETS[preset]
    return VisionTransformer(
        img_size=(cfg.img_size, cfg.img_size),
        patch_size=cfg.patch_size,
        num_frames=2,
        tubelet_size=2,
        embed_dim=cfg.embed_dim,
        depth=cfg.depth,
        num_heads=cfg.num_heads,
        mlp_ratio=cfg.mlp_hidden / cfg.embed_dim,
        qkv_bias=True,
        norm_layer=partial(nn.LayerNorm, eps=1e-6),
        use_sdpa=True,
        use_rope=True,
    )


def official_predictor(enc: str, pred: str, steps: int):
    """The cc-vjepa2 VisionTransformerPredictorAC (7-D actions and states, no extrinsics)."""
    from vjepa2.models.ac_predictor import VisionTransformerPredictorAC

    e, p = ENCODER_PRESETS[enc], PREDICTOR_PRESETS[pred]
    return VisionTransformerPredictorAC(
        img_size=(e.img_size, e.img_size),
        patch_size=e.patch_size,
        num_frames=2 * steps,
        tubelet_size=2,
        embed_dim=e.embed_dim,
        predictor_embed_dim=p.embed_dim,
        depth=p.depth,
        num_heads=p.num_heads,
        mlp_ratio=p.mlp_ratio,
        qkv_bias=True,
        norm_layer=partial(nn.LayerNorm, eps=1e-6),
        is_frame_causal=True,
        use_rope=True,
        action_embed_dim=7,
        use_extrinsics=False,
    )


def progress(row: dict) -> None:
    """One line per measurement as it finishes (the table comes at the end)."""
    t = row["times"]
    print(
        f"  {row['preset']} {row['part']} {row['dtype']}: ours {1e3 * t['ours']['best']:.1f} ms, "
        f"official {1e3 * t['official']['best']:.1f} ms, matmul peak {row['peak']:.0f} GFLOP/s",
        flush=True,
    )


def run_preset(name: str, args, device: torch.device) -> list[dict]:
    """Time encoder and predictor of one preset, ours vs official, for every requested dtype."""
    enc_name, pred_name, frames, steps, quick = CONFIGS[name]
    if args.quick:
        frames, steps = quick
    rows = []
    torch.manual_seed(0)
    theirs_enc = official_encoder(enc_name).to(device).eval()
    ours_enc = VJEPA2Encoder.from_config(enc_name).to(device).eval()
    ours_enc.load_state_dict(theirs_enc.state_dict(), strict=True)
    cfg = ENCODER_PRESETS[enc_name]
    images = torch.randn(frames, 3, cfg.img_size, cfg.img_size, device=device)
    with torch.no_grad():
        ours_tok = ours_enc.forward_frames(images)
        diff = (ours_tok - theirs_enc(images[:, :, None].expand(-1, -1, 2, -1, -1))).abs().max().item()
    fns = {
        "ours": lambda: ours_enc.forward_frames(images),
        # The official AC pipeline feeds each frame as a duplicated tubelet (spec §1.8).
        "official": lambda: theirs_enc(images[:, :, None].expand(-1, -1, 2, -1, -1)),
    }
    flops = encoder_flops(enc_name, frames)
    for dtype in args.dtypes:
        t, peak = timed_row(fns, args, device, dtype, args.inner)
        rows.append(
            dict(
                preset=name,
                part=f"encoder ({enc_name}, {frames} frames)",
                dtype=dtype,
                flops=flops,
                frames=frames,
                times=t,
                diff=diff,
                peak=peak,
            )
        )
        progress(rows[-1])
    del fns

    theirs_pred = official_predictor(enc_name, pred_name, steps).to(device).eval()
    n = (cfg.img_size // cfg.patch_size) ** 2
    ours_pred = (
        ACPredictor.from_config(
            pred_name,
            embed_dim=cfg.embed_dim,
            action_dim=7,
            state_dim=7,
            extrinsics_dim=6,
            grid_size=(cfg.img_size // 16,) * 2,
        )
        .to(device)
        .eval()
    )
    ours_pred.load_state_dict(theirs_pred.state_dict(), strict=True)
    with torch.no_grad():
        tokens = F.layer_norm(ours_enc.forward_frames(images[:1].expand(steps, -1, -1, -1)), (cfg.embed_dim,))
    x = tokens.reshape(1, steps * n, cfg.embed_dim)
    actions = 0.05 * torch.randn(1, steps, 7, device=device)
    states = 0.5 * torch.randn(1, steps, 7, device=device)
    with torch.no_grad():
        diff = (ours_pred(x, actions, states) - theirs_pred(x, actions, states)).abs().max().item()
    fns = {"ours": lambda: ours_pred(x, actions, states), "official": lambda: theirs_pred(x, actions, states)}
    flops = predictor_flops(enc_name, pred_name, steps, cond=2)
    for dtype in args.dtypes:
        t, peak = timed_row(fns, args, device, dtype, max(1, args.inner // 2))
        rows.append(
            dict(
                preset=name,
                part=f"predictor ({pred_name}, {steps} steps)",
                dtype=dtype,
                flops=flops,
                frames=steps,
                times=t,
                diff=diff,
                peak=peak,
            )
        )
        progress(rows[-1])
    return rows


def describe_machine(device: torch.device) -> str:
    """CPU model, cores, threads and load (or the GPU name) for the results table."""
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}"
    model = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{model}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, "
        f"load average {load:.1f} at start, torch {torch.__version__}"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a markdown table (ratio = official time / our time)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--presets",
        nargs="+",
        default=None,
        choices=sorted(CONFIGS),
        help="default: tiny vit_base on CPU, vit_giant on CUDA",
    )
    parser.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--quick", action="store_true", help="smaller batches and fewer rounds (smoke run)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved timing rounds (default 7, quick 3)")
    parser.add_argument("--inner", type=int, default=None, help="calls per timed round (default 4, quick 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument(
        "--peak-size",
        type=int,
        default=None,
        help="matmul size for the peak, timed inside every row's rounds (default 2048, cuda 8192)",
    )
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.rounds = args.rounds or (3 if args.quick else 7)
    args.inner = args.inner or (2 if args.quick else 4)
    presets = args.presets or (["vit_giant"] if device.type == "cuda" else ["tiny", "vit_base"])
    print(f"machine: {describe_machine(device)}", flush=True)
    args.peak_size = args.peak_size or (8192 if device.type == "cuda" else 1024 if args.quick else 2048)
    rows = []
    for name in presets:
        rows += run_preset(name, args, device)
    print()
    print(
        "| preset | part | dtype | ours frames/s | official frames/s | ours GFLOP/s (% peak) | "
        "official GFLOP/s (% peak) | matmul peak GFLOP/s | ours ms/call | **ours/official** | max abs diff |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ours, off = r["times"]["ours"]["best"], r["times"]["official"]["best"]
        g_ours, g_off = r["flops"] / ours / 1e9, r["flops"] / off / 1e9
        print(
            f"| {r['preset']} | {r['part']} | {r['dtype']} | {r['frames'] / ours:.1f} | {r['frames'] / off:.1f} | "
            f"{g_ours:.1f} ({100 * g_ours / r['peak']:.0f}%) | {g_off:.1f} ({100 * g_off / r['peak']:.0f}%) | "
            f"{r['peak']:.0f} | {1e3 * ours:.1f} | **{off / ours:.2f}** | {r['diff']:.1e} |"
        )
    print(
        "\nratio = official best time / our best time over interleaved rounds (medians: "
        + "; ".join(
            f"{r['preset']} {r['part'].split()[0]} {r['dtype']} "
            f"{r['times']['official']['median'] / r['times']['ours']['median']:.2f}"
            for r in rows
        )
        + ")"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
