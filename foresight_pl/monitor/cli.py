"""`foresight monitor replay`: feed a recorded episode to the online FailureMonitor, call by call."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
from jsonargparse import ArgumentParser, Namespace

from foresight_pl.errors import ConfigError, DataError

DTYPES = ("float32", "float64", "bfloat16", "float16")


def _parser() -> ArgumentParser:
    parser = ArgumentParser(prog="foresight monitor", description="Run the online FailureMonitor.")
    sub = parser.add_subcommands(dest="action", required=True)
    rp = ArgumentParser(
        description="Replay one episode of a rollout-shard directory through the FailureMonitor, one policy call "
        "at a time, exactly as it would run beside the policy: prints t, the failure score s_t, the band "
        "threshold delta_t and the latched alarm per call (or only a summary), and can draw the score figure.",
    )
    rp.add_argument("--predictor", required=True, help="AC predictor checkpoint (ACPredictorModule, `foresight fit`)")
    rp.add_argument(
        "--detector", required=True, nargs="+",
        help="detector checkpoint with bands (FailureDetectorModule); several: the member checkpoints of a "
        "cross-fitted / ensembled evaluation fold, scores averaged (needs --bands: that fold's bands.json); "
        "or a fold's surprise.json (the surprise baseline: its profile and bands)",
    )  # fmt: skip
    rp.add_argument("--shards", required=True, help="rollout-shard directory or URL (index.json + *.tar)")
    rp.add_argument("--episode", required=True, help="episode id to replay (see `foresight data inspect`)")
    rp.add_argument("--alpha", type=float, default=0.1, help="significance level of the band (default 0.1)")
    rp.add_argument("--bands", help="bands.json to use instead of the bands stored in the detector checkpoint")
    rp.add_argument(
        "--backbone-config",
        help="predictor YAML config to build the backbone from, for a checkpoint "
        "that does not record it (trained from Python rather than `foresight fit`)",
    )
    rp.add_argument(
        "--on-nonfinite",
        default="raise",
        choices=("raise", "alarm"),
        help="a NaN/inf score: raise (default: stop with an error) or alarm (count it as a crossing); docs/monitor.md",
    )
    rp.add_argument(
        "--pixel-size",
        type=int,
        default=None,
        help="pooled-pixel grid of a detector on a 'pixels' kind (e.g. hidden+pixels): the extraction's "
        "pixel_size (default: read from the detector's input width)",
    )
    rp.add_argument(
        "--edge-grid",
        type=int,
        default=None,
        help="grid of a detector on an 'edges' kind (e.g. predicted+edges): the extraction's edge_grid "
        "(default: read from the detector's input width)",
    )
    rp.add_argument("--summary", action="store_true", help="print only the summary, not one line per call")
    rp.add_argument("--figure", help="write the score curve with delta_t over a frame strip to this PNG")
    rp.add_argument("--device", default="cpu", help="torch device (default cpu)")
    rp.add_argument("--dtype", default="float32", choices=DTYPES, help="model dtype (default float32)")
    rp.add_argument(
        "--threads",
        type=int,
        help="torch CPU threads (default: torch's choice); beside a policy on "
        "the same CPU, give the monitor its own cores",
    )
    sub.add_subcommand("replay", rp, help="replay an episode of rollout shards through the monitor")
    return parser


def _outcome(label: int, alarm: int | None) -> str:
    if label == 1:
        return "true positive (failure flagged)" if alarm is not None else "false negative (failure missed)"
    return "false positive (success flagged)" if alarm is not None else "true negative (success not flagged)"


def replay_main(args: Namespace) -> int:
    """Replay one episode and print per-call lines and/or the summary."""
    from foresight_pl.data.remote import join
    from foresight_pl.data.shards import iter_episodes, read_index

    # Cheap checks first: a typo in the episode id should not wait for torch and the checkpoints.
    index = read_index(args.shards)
    ids = index.episode_ids
    if args.episode not in ids:
        shown = ", ".join(ids[:5]) + (" ..." if len(ids) > 5 else "")
        raise DataError(
            f"episode {args.episode!r} is not in {join(args.shards, 'index.json')} "
            f"(it lists {len(ids)} episodes: {shown})"
        )
    import torch

    from foresight_pl.monitor.failure_monitor import FailureMonitor

    if args.threads is not None:
        if args.threads < 1:
            raise ConfigError(f"--threads: expected a positive number of threads, found {args.threads}")
        torch.set_num_threads(args.threads)
    if not 0.0 < args.alpha < 1.0 or math.isnan(args.alpha):
        raise ConfigError(f"--alpha: expected a significance level strictly between 0 and 1, found {args.alpha}")
    if len(args.detector) == 1 and str(args.detector[0]).endswith(".json"):  # a surprise.json (baselines/surprise.py)
        from foresight_pl.baselines.surprise import surprise_monitor

        monitor = surprise_monitor(
            args.predictor, args.detector[0], args.alpha, backbone=args.backbone_config, device=args.device,
            dtype=getattr(torch, args.dtype), frame_size=tuple(index.image_size), record_timings=True,
            on_nonfinite=args.on_nonfinite,
        )  # fmt: skip
    else:
        monitor = FailureMonitor.from_checkpoints(
            args.predictor,
            args.detector[0] if len(args.detector) == 1 else args.detector,
            alpha=args.alpha,
            backbone=args.backbone_config,
            bands=args.bands,
            device=args.device,
            dtype=getattr(torch, args.dtype),
            frame_size=tuple(index.image_size),
            record_timings=True,
            on_nonfinite=args.on_nonfinite,
            pixel_size=args.pixel_size,
            edge_grid=args.edge_grid,
        )
    episode = next(iter_episodes(args.shards, [args.episode]))
    band = monitor.band
    horizon = band.horizon if band is not None else (0 if monitor.delta is None else monitor.delta.size)
    print(
        f"episode {episode.episode_id}: task {episode.task}, policy {episode.policy}, label {episode.label} "
        f"({'failure' if episode.label else 'success'}), {episode.num_calls} calls; detector "
        f"{type(monitor.head).__name__} on {monitor.feature_kind} features; alpha={args.alpha} "
        f"(band calibrated over {horizon} calls, held beyond)",
        flush=True,
    )
    if not args.summary:
        print(f"{'t':>5} {'score':>8} {'delta_t':>8}  alarm")
    monitor.reset(episode.episode_id)
    steps, parts = [], {"encoder": 0.0, "predictor": 0.0, "head": 0.0}
    start = time.perf_counter()
    for t in range(episode.num_calls):
        state = None if episode.states is None else episode.states[t]
        s = monitor.step(episode.frames[t], episode.chunks[t], state)
        steps.append(s)
        for k, v in monitor.last_timings.items():
            parts[k] += v
        if not args.summary:
            flag = "ALARM (first)" if s.first_alarm_call == t else ("alarm" if s.alarm else "-")
            print(f"{s.t:>5} {s.score:>8.4f} {s.threshold:>8.4f}  {flag}")
    elapsed = time.perf_counter() - start
    scores = np.array([s.score for s in steps])
    alarm = monitor.first_alarm_call
    peak = int(np.argmax(scores))
    per = {k: 1e3 * v / len(steps) for k, v in parts.items()}
    print(
        f"summary: episode {episode.episode_id} ({episode.num_calls} calls, label {episode.label}): "
        + (f"first alarm at call {alarm}" if alarm is not None else "no alarm")
        + f" -> {_outcome(episode.label, alarm)}; max score {scores[peak]:.4f} at call {peak}"
        + (f"; true failure onset at call {episode.failure_onset}" if episode.failure_onset is not None else "")
    )
    print(
        f"summary: {1e3 * elapsed / len(steps):.2f} ms per call on {args.device} ({args.dtype}): encoder "
        f"{per['encoder']:.2f}, predictor {per['predictor']:.2f}, head {per['head']:.2f} ms"
    )
    if args.figure:
        from foresight_pl.evaluation.figures import plot_score_curve

        thresholds = np.array([s.threshold for s in steps])
        outcome = "failure" if episode.label else "success"
        path = plot_score_curve(
            args.figure,
            scores,
            thresholds,
            alarm,
            frames=episode.frames,
            onset=episode.failure_onset,
            title=f"{episode.episode_id} ({outcome}), alpha={args.alpha}: online FailureMonitor",
        )
        print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] = ()) -> int:
    """`foresight monitor ACTION ...` (ACTION: replay)."""
    args = _parser().parse_args(list(argv))
    if args.action == "replay":
        return replay_main(args.replay)
    raise ConfigError(f"unknown monitor action {args.action!r}")  # pragma: no cover (the parser rejects it first)
