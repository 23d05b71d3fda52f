"""AC predictor training throughput: clips/s of the loader alone and of a training step, side by side.

    .venv/bin/python benchmarks/predictor_training.py [--episodes 8] [--calls 64] [--write-docs]

For the tiny and a ViT-B-sized backbone it measures, in one run on this machine:
  * loader: RolloutDataModule's training loader (PNG decode + preprocessing in the workers), and the same
    loader over a token cache (no decoding, no encoder);
  * step: one optimiser step of ACPredictorModule (frozen encoder forward + predictor forward/backward +
    AdamW) on frames, and on cached tokens (predictor only).
The ratio loader / step says which one limits training: below 1, the GPU (here: the CPU) waits for data.
With --write-docs the table replaces the "AC predictor training" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path
from statistics import median
from types import SimpleNamespace

import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.data.splits import make_splits
from foresight_pl.data.synthetic import generate_episodes
from foresight_pl.predictor.datamodule import RolloutDataModule
from foresight_pl.predictor.module import ACPredictorModule, frame_preprocessor
from foresight_pl.predictor.tokens import cache_tokens

SECTION = "## AC predictor training"
PRESETS = {
    # name: (encoder preset, predictor preset, batch size)
    "tiny": ("tiny", "tiny", 16),
    "vit_base": ("vit_base", "vit_base", 4),
}


def make_shards(out: Path, episodes: int, calls: int) -> Path:
    """Synthetic rollouts cut to `calls` calls, in shards of 2 episodes, with a split file."""
    eps = (
        dataclasses.replace(
            e,
            frames=e.frames[:calls],
            chunks=e.chunks[:calls],
            states=None if e.states is None else e.states[:calls],
            policy_features=None if e.policy_features is None else e.policy_features[:calls],
            failure_onset=None if e.failure_onset is None or e.failure_onset >= calls else e.failure_onset,
        )
        for e in generate_episodes(episodes, seed=0, size=64)
    )
    index = write_rollout_shards(eps, out, max_calls_per_shard=2 * calls)
    make_splits(index, ratios=(6, 1, 1)).to_path(out)
    return out


def backbone(preset: str) -> VJEPA2Backbone:
    enc, pred, _ = PRESETS[preset]
    torch.manual_seed(0)
    return VJEPA2Backbone(preset=enc, predictor_preset=pred, action_dim=4, chunk_len=8, img_size=64)


def loader_rate(shards: Path, batch_size: int, num_workers: int, preprocess, batches: int) -> float:
    """Clips/s of the training loader (after a warm-up batch, which includes starting the workers)."""
    dm = RolloutDataModule(str(shards), batch_size=batch_size, num_workers=num_workers, shuffle_buffer=16)
    dm.set_preprocess(preprocess)
    dm.trainer = SimpleNamespace(global_rank=0, world_size=1)
    it = iter(dm.train_dataloader().with_epoch(10**9))
    for _ in range(3):  # start the workers and drain what they prefetched while starting
        next(it)
    start = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch_size / (time.perf_counter() - start)


def step_rate(bb: VJEPA2Backbone, batch: dict, steps: int) -> float:
    """Clips/s of full optimiser steps of ACPredictorModule's loss on one fixed batch."""
    module = ACPredictorModule(bb)
    module.train()
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)

    def one() -> None:
        loss = module.losses(batch)[0]["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    one()
    start = time.perf_counter()
    for _ in range(steps):
        one()
    return steps * batch["chunks"].shape[0] / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--calls", type=int, default=96)
    parser.add_argument("--batches", type=int, default=30, help="loader batches timed per setting")
    parser.add_argument("--steps", type=int, default=5, help="optimiser steps timed per setting")
    parser.add_argument("--repeats", type=int, default=3, help="median of this many measurements per cell")
    parser.add_argument("--write-docs", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    args.load_at_start = os.getloadavg()[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        shards = make_shards(Path(tmp) / "rollouts", args.episodes, args.calls)
        for name, (_, _, bs) in PRESETS.items():
            bb = backbone(name)
            tokens = cache_tokens(bb, shards, Path(tmp) / f"tokens_{name}", batch_frames=32)
            pre = frame_preprocessor(bb)
            frames_loader = {
                w: median(loader_rate(shards, bs, w, pre, args.batches) for _ in range(args.repeats)) for w in (0, 1, 2)
            }
            token_loader = median(loader_rate(tokens, bs, 1, None, args.batches) for _ in range(args.repeats))
            dm = RolloutDataModule(str(shards), batch_size=bs, num_workers=0)
            dm.set_preprocess(pre)
            dm.trainer = SimpleNamespace(global_rank=0, world_size=1)
            frame_batch = next(iter(dm.train_dataloader()))
            dmt = RolloutDataModule(str(tokens), batch_size=bs, num_workers=0)
            dmt.trainer = SimpleNamespace(global_rank=0, world_size=1)
            token_batch = next(iter(dmt.train_dataloader()))
            step_frames = median(step_rate(bb, frame_batch, args.steps) for _ in range(args.repeats))
            step_tokens = median(step_rate(bb, token_batch, args.steps) for _ in range(args.repeats))
            rows.append((name, bs, frames_loader, token_loader, step_frames, step_tokens))
            print(
                f"{name}: loader frames {frames_loader} clips/s, tokens {token_loader:.1f}; "
                f"step frames {step_frames:.1f}, tokens {step_tokens:.1f}",
                flush=True,
            )
    table = render(rows, args)
    print(table)
    if args.write_docs:
        write_section(Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md", table)


def render(rows, args) -> str:
    lines = [
        SECTION,
        "",
        f"`benchmarks/predictor_training.py --episodes {args.episodes} --calls {args.calls} --batches {args.batches} "
        f"--steps {args.steps} --repeats {args.repeats}` (median of the repeats; load average at start "
        f"{args.load_at_start:.1f}) — machine: "
        f"{os.cpu_count()}-core CPU ({platform.processor() or platform.machine()}), no GPU, torch "
        f"{torch.__version__}, shared with other jobs (absolute numbers vary; ratios are measured side by side). "
        "Clips of K = 8 calls at 64×64 px (tiny: 16 tokens × 96 dims per frame; ViT-B: 16 × 768), PNG frames.",
        "",
        "| backbone | batch | loader, frames, 0 / 1 / 2 workers (clips/s) | loader, token cache (clips/s) "
        "| train step on frames (clips/s) | train step on tokens (clips/s) | loader(2 workers) / step(frames) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, bs, fl, tl, sf, st in rows:
        lines.append(
            f"| {name} | {bs} | {fl[0]:.0f} / {fl[1]:.0f} / {fl[2]:.0f} | {tl:.0f} | {sf:.1f} | {st:.1f} "
            f"| {fl[2] / sf:.1f} |"
        )
    lines += [
        "",
        "A ratio below 1 means the step waits for the loader (more workers, or the token cache); above 1 the model "
        "is the bottleneck. On 2 cores the loader's workers and the training step compete for the same cores, "
        "so the rates do not add up; the token cache removes both PNG decoding and the encoder forward.",
        "",
    ]
    return "\n".join(lines)


def write_section(path: Path, table: str) -> None:
    """Replace (or append) this benchmark's `## ` section of docs/benchmarks.md, leaving other sections alone."""
    text = path.read_text() if path.exists() else "# Benchmarks\n\n"
    if SECTION in text:
        head, _, rest = text.partition(SECTION)
        nxt = rest.find("\n## ")
        tail = rest[nxt + 1 :] if nxt >= 0 else ""
        text = head + table + ("\n" + tail if tail else "")
    else:
        text = text.rstrip("\n") + "\n\n" + table
    path.write_text(text)


if __name__ == "__main__":
    main()
