"""Speed and size of the data stages: synthetic generation, frame codecs, shard reading and validation.

Every ratio is measured side by side in this one run (alternating rounds, so background load hits both
alike). Times are CPU seconds of this process (`time.process_time`) unless marked wall, so the figures mean
something on a shared machine; wall times are printed too.

    python benchmarks/data_synth.py                  # the demo set: 150 episodes at 64 px
    python benchmarks/data_synth.py --episodes 30    # quicker
    python benchmarks/data_synth.py --update-docs    # also rewrite the "## Data" section of docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import re
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from sklearn.metrics import roc_auc_score

from foresight_pl.data import synthetic as S
from foresight_pl.data.images import encode_jpg, encode_png
from foresight_pl.data.inspection import inspect_dataset
from foresight_pl.data.shards import iter_episodes, iter_raw_samples, load_npy, write_rollout_shards
from foresight_pl.data.validate import validate_dataset

SECTION = "## Data: synthetic rollouts and rollout shards"


class Clock:
    """CPU and wall time of a block."""

    def __enter__(self) -> Clock:
        self.cpu, self.wall = time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.cpu = time.process_time() - self.cpu
        self.wall = time.perf_counter() - self.wall


def pil_png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def side_by_side(a, b, items, rounds: int = 3) -> tuple[float, float]:
    """Best-of-rounds CPU seconds of a(items) and b(items), alternating."""
    ta, tb = [], []
    for _ in range(rounds):
        for f, out in ((a, ta), (b, tb)):
            with Clock() as c:
                for x in items:
                    f(x)
            out.append(c.cpu)
    return min(ta), min(tb)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=150)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--update-docs", action="store_true")
    args = ap.parse_args()
    n, size = args.episodes, args.size
    rows: list[tuple[str, str]] = []
    with Clock() as c_import:
        import webdataset  # noqa: F401  (the writer imports it, and with it torch: timed apart)

    with Clock() as c_sim:
        sims = list(S.simulate_rollouts(n, args.seed))
    calls = sum(r.num_calls for r in sims)
    with Clock() as c_render:
        frames = [S.render_frames(r, size) for r in sims]
    flat = [f for fr in frames for f in fr]
    with Clock() as c_png:
        pngs = [encode_png(f) for f in flat]
    jpgs = [encode_jpg(f, 95) for f in flat[:2000]]
    sample = flat[:: max(1, len(flat) // 1500)]
    t_ours, t_pil = side_by_side(encode_png, pil_png, sample)

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rollouts"
        with Clock() as c_write_all:
            index = S.write_synthetic(out, n, args.seed, size)
        info = inspect_dataset(out)
        with Clock() as c_read:
            read_calls = sum(e.num_calls for e in iter_episodes(out))
        assert read_calls == calls
        with Clock() as c_val:
            report = validate_dataset(out)
        assert report.ok, report.problems[:3]
        shard = out / index.shards[0].name

        def ours(path: Path) -> int:
            return sum(1 for _ in iter_raw_samples(path))

        def stdlib(path: Path) -> int:
            with tarfile.open(path, "r|") as tf:
                return sum(len(tf.extractfile(m).read()) > 0 for m in tf if m.isfile())

        t_tar_ours, t_tar_std = side_by_side(ours, stdlib, [shard])
        chunks = [s["chunk.npy"] for s in iter_raw_samples(shard)]
        t_npy_ours, t_npy_np = side_by_side(lambda b: load_npy(b, "", ""), lambda b: np.load(io.BytesIO(b)), chunks)
        with Clock() as c_jpg_write:
            write_rollout_shards(iter_episodes(out, index.episode_ids[:10]), Path(tmp) / "jpg", image_format="jpg")

    # the label statistics on a bigger set (no images needed)
    stats = sims if n >= 200 else list(S.simulate_rollouts(200, args.seed))
    labels = np.array([r.label for r in stats])
    lengths = np.array([r.num_calls for r in stats])
    auc = roc_auc_score(labels, lengths)

    per = 1e3 / calls
    rows += [
        ("data set", f"{n} episodes, {calls} calls, {size}x{size} px, seed {args.seed}"),
        ("synth total (write_synthetic)", f"{c_write_all.cpu:.1f} s CPU, {c_write_all.wall:.1f} s wall"),
        ("  (once per process: import webdataset + torch)", f"{c_import.cpu:.1f} s CPU, not included"),
        ("  simulate (no images)", f"{c_sim.cpu:.2f} s CPU ({c_sim.cpu / n * 1e3:.1f} ms/episode)"),
        ("  render frames", f"{c_render.cpu:.2f} s CPU ({c_render.cpu * per:.3f} ms/frame)"),
        ("  encode png (ours)", f"{c_png.cpu:.2f} s CPU ({c_png.cpu * per:.3f} ms/frame)"),
        (
            "  rest (npy, json, tar via webdataset.TarWriter)",
            f"{c_write_all.cpu - c_sim.cpu - c_render.cpu - c_png.cpu:.2f} s CPU",
        ),
        (
            "png encode ours vs Pillow (same frames)",
            f"{t_pil / t_ours:.1f}x faster; "
            f"{np.mean([len(p) for p in pngs]):.0f} vs {np.mean([len(pil_png(f)) for f in sample]):.0f} bytes/frame",
        ),
        ("bytes/call on disk (tar)", f"{info['bytes_per_call']:.0f}"),
        ("bytes/call by member", ", ".join(f"{k} {v:.0f}" for k, v in info["member_bytes_per_call"].items())),
        ("frame bytes png / jpg q95", f"{np.mean([len(p) for p in pngs]):.0f} / {np.mean([len(j) for j in jpgs]):.0f}"),
        ("iter_episodes (decode all)", f"{c_read.cpu:.1f} s CPU, {calls / c_read.cpu:.0f} calls/s"),
        ("validate", f"{c_val.cpu:.1f} s CPU, {calls / c_val.cpu:.0f} calls/s"),
        ("tar reader ours vs tarfile (one shard)", f"{t_tar_std / t_tar_ours:.1f}x faster"),
        (".npy reader ours vs np.load (chunks)", f"{t_npy_np / t_npy_ours:.1f}x faster"),
        ("re-encode 10 episodes as jpg", f"{c_jpg_write.cpu:.1f} s CPU"),
        ("success rate (200 episodes)", f"{1 - labels.mean():.1%}"),
        (
            "calls/episode (200 episodes)",
            f"min {lengths.min()}, median {np.median(lengths):.0f}, mean {lengths.mean():.1f}, max {lengths.max()}",
        ),
        ("ROC-AUC of length vs label", f"{max(auc, 1 - auc):.3f} (0.5 = length says nothing)"),
    ]
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, no GPU, load avg " + ", ".join(
        f"{x:.1f}" for x in os.getloadavg()
    )
    lines = [SECTION, "", f"`python benchmarks/data_synth.py --episodes {n}` on {machine}.", ""]
    lines += ["| measure | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.update_docs:
        update_docs(Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md", text)


def update_docs(path: Path, section: str) -> None:
    """Replace (or append) this script's section of docs/benchmarks.md, leaving the others alone."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^{re.escape(SECTION)}\n.*?(?=^## |\Z)", re.S | re.M)
    new = pattern.sub(section + "\n", old) if pattern.search(old) else old.rstrip("\n") + "\n\n" + section
    path.write_text(new)
    print(f"updated {path}")


if __name__ == "__main__":
    main()
