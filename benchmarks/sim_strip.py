"""A PNG strip of frames: one success and one failure per simulated task (docs/images/sim_episodes.png).

    python benchmarks/sim_strip.py /work/simdata/stack /work/simdata/bins /work/simdata/upright \
        --out docs/images/sim_episodes.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from foresight_pl.data.shards import iter_episodes, read_index

COLS = 8  # frames per row, evenly spaced from the first call to the last
SCALE = 2  # nearest-neighbour upscaling of the 64 px frames
LABEL_W = 170


def pick(path: Path, label: int, kind: str | None = None):
    """The first episode with this label (and failure kind, if given) whose onset lies inside it."""
    index = read_index(path)
    for rec in index.episodes:
        if rec.label == label and (kind is None or rec.extra.get("failure_kind") == kind):
            return next(iter_episodes(path, [rec.episode_id]))
    raise SystemExit(f"{path}: no episode with label {label} and kind {kind}")


def row(ep) -> tuple[np.ndarray, str]:
    """(H, COLS * W, 3) frames of one episode, and its caption."""
    T = ep.num_calls
    ts = np.linspace(0, T - 1, COLS).round().astype(int)
    frames = [ep.frames[t] for t in ts]
    if ep.label:
        # mark the frames at and after the true onset with a red bar at the bottom
        frames = [f.copy() for f in frames]
        for f, t in zip(frames, ts):
            if t >= ep.failure_onset:
                f[-3:] = (220, 30, 30)
    caption = f"{ep.task}: {'failure' if ep.label else 'success'}\n{ep.episode_id}, {T} calls"
    if ep.label:
        caption += f"\n{ep.extra['failure_kind']}, onset {ep.failure_onset}"
    gap = np.full((frames[0].shape[0], 2, 3), 255, np.uint8)  # white lines between frames
    return np.concatenate([x for f in frames for x in (f, gap)][:-1], axis=1), caption


def main() -> None:
    """Write the strip."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", help="one shard directory per task")
    parser.add_argument("--kinds", default="", help="comma-separated failure kind per directory (default: any)")
    parser.add_argument("--out", default="docs/images/sim_episodes.png")
    args = parser.parse_args()
    kinds = [k or None for k in args.kinds.split(",")] if args.kinds else [None] * len(args.dirs)
    rows = []
    for d, kind in zip(args.dirs, kinds):
        rows.append(row(pick(Path(d), 0)))
        rows.append(row(pick(Path(d), 1, kind)))
    h, w = rows[0][0].shape[0] * SCALE, rows[0][0].shape[1] * SCALE
    canvas = Image.new("RGB", (LABEL_W + w, len(rows) * (h + 4)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for i, (img, caption) in enumerate(rows):
        y = i * (h + 4)
        canvas.paste(Image.fromarray(img).resize((w, h), Image.NEAREST), (LABEL_W, y))
        draw.multiline_text((6, y + 6), caption, fill=(0, 0, 0))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.out)
    print(f"wrote {args.out} ({canvas.size[0]}x{canvas.size[1]})")


if __name__ == "__main__":
    main()
