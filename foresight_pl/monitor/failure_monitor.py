"""FailureMonitor: the online, incremental form of the Foresight pipeline, one step per action-chunk boundary.

At call t the monitor receives the new frame I_t, the chunk A_t the policy is about to execute and
(optionally) the proprioceptive state. It encodes only I_t (the tokens of the last K calls stay in a
ring buffer), runs the AC predictor over the window [max(0, t-K+1), t] (the same window the offline
extraction in :mod:`foresight_pl.features` uses), pools the last step into z_p(t) (or z_h(t) for a
detector trained on hidden latents), advances the detector head by one step with its incremental
state (LSTM (h, c), Transformer key/value cache, nothing for the MLP), and compares the score with
the conformal band δ_t, held at its last value beyond the calibrated horizon. The first crossing
raises the alarm, which then stays on (latched) until :meth:`FailureMonitor.reset`.

Every input is checked before any state changes, so a rejected call leaves the monitor exactly as it
was and the next valid call continues the episode (docs/monitor.md).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from foresight_pl.backbones.base import Backbone
from foresight_pl.backbones.checkpoints import check_state_dict
from foresight_pl.baselines.edges import pool_edges
from foresight_pl.baselines.probes import pool_frames
from foresight_pl.conformal.functional import Band
from foresight_pl.detectors.base import DetectorHead
from foresight_pl.detectors.smoothing import check_smoothing, smooth_step
from foresight_pl.errors import CheckpointError, ConfigError, DataError, ForesightError

FEATURE_KINDS = ("predicted", "hidden", "pixels", "edges")  # each alone or joined by "+" (e.g. "hidden+pixels")
ON_NONFINITE = ("raise", "alarm")  # what a NaN / infinite score does (docs/monitor.md#non-finite-scores)
COMPONENTS = ("encoder", "predictor", "head")


@dataclass(frozen=True)
class MonitorStep:
    """What one call of :meth:`FailureMonitor.step` reports.

    Attributes:
        t: index of this call in the episode (0-based).
        score: failure score s_t = sigmoid(logit) in [0, 1]; a head with ``emits_scores`` (SurpriseHead) gives
            s_t itself.
        threshold: δ_t of the band (its last value beyond the calibrated horizon; +inf without a band).
        crossed: s_t ≥ δ_t at this call (not latched).
        alarm: the latched alarm: True from the first crossing on.
        first_alarm_call: the call t* of the first crossing, or None while there has been none.
    """

    t: int
    score: float
    threshold: float
    crossed: bool
    alarm: bool
    first_alarm_call: int | None

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (an infinite threshold becomes the string 'inf')."""
        d = asdict(self)
        if not math.isfinite(d["threshold"]):
            d["threshold"] = str(d["threshold"])
        return d


class _Ring:
    """The last `capacity` items of a stream in one preallocated buffer (capacity, *shape)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.buf: torch.Tensor | None = None
        self.next = 0  # slot the next push writes
        self.count = 0  # items held (≤ capacity)

    def clear(self) -> None:
        """Forget every item (the buffer is kept for reuse)."""
        self.next = 0
        self.count = 0

    def window_with(self, item: torch.Tensor) -> torch.Tensor:
        """The last capacity-1 items in call order, then `item`, without changing the ring: -> (n, *shape)."""
        old = min(self.count, self.capacity - 1)
        if old == 0 or self.buf is None:
            return item[None]
        idx = (torch.arange(old, device=self.buf.device) + (self.next - old)) % self.capacity
        return torch.cat([self.buf[idx], item[None].to(self.buf.dtype)])

    def push(self, item: torch.Tensor) -> None:
        """Store `item` as the newest one, overwriting the oldest when full."""
        if self.buf is None or self.buf.shape[1:] != item.shape or self.buf.dtype != item.dtype:
            self.buf = item.new_empty((self.capacity, *item.shape))
        self.buf[self.next] = item
        self.next = (self.next + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)


#: Values per grid cell of each frame kind: pooled RGB (pixels), the colour structure tensor's entries (edges).
CELL_WIDTH = {"pixels": 3, "edges": 6}
GRID_OPTION = {"pixels": "pixel_size", "edges": "edge_grid"}


def _grid_of(input_dim: int | None, parts: Sequence[str], latent_dim: int, kind: str, known: dict[str, int]) -> int:
    """Grid side of frame kind `kind` a head was trained with, from its input width less every other part's."""
    others = sum(latent_dim if k not in CELL_WIDTH else known.get(k, 0) for k in parts if k != kind)
    rest = (input_dim or 0) - others
    per = CELL_WIDTH[kind]
    size = math.isqrt(max(rest, 0) // per)
    if rest <= 0 or per * size * size != rest:
        raise ConfigError(
            f"the detector head takes features of width {input_dim}: after {'+'.join(parts)}'s other parts "
            f"({others} values; latents {latent_dim} each) {rest} values are left, not {per} · grid² for {kind}; "
            f"pass the extraction's {GRID_OPTION[kind]}"
        )
    return size


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class FailureMonitor:
    """Streaming failure monitor over one episode at a time: ``reset()``, then ``step(frame, chunk, state)``.

    Args:
        backbone: the world model (its encoder, AC predictor and pooling), e.g. a VJEPA2Backbone.
        head: the detector head (a :class:`DetectorHead` with ``init_state`` / ``step``).
        band: the conformal band δ_t (a :class:`Band` or a 1-D array of thresholds); None never alarms.
        feature_kind: detector input, "predicted" (z_p, the paper's), "hidden" (z_h; no predictor call),
            "pixels" (the frame average-pooled to pixel_size², as the extraction's ``pixel_size``), "edges" (its
            colour structure tensor per cell, as the extraction's ``edge_grid``), or several joined by "+" in the
            order the detector was trained on (e.g. "hidden+pixels", "predicted+edges").
        device: where the models and the buffers live ("cpu", "cuda", ...).
        dtype: floating dtype of the models and buffers (float32 reproduces the offline pipeline to 1e-5).
        frame_size: expected (H, W) of every frame; None takes it from the first frame after each reset.
        record_timings: measure encoder / predictor / head time per step into ``last_timings`` (seconds),
            synchronising CUDA around each part (costs a little on a GPU; free on a CPU).
        on_nonfinite: a NaN or infinite score is never "no alarm": ``raise`` (default) rejects the call with a
            DataError and leaves the state unchanged (the caller decides, e.g. stops the robot); ``alarm``
            accepts the call as a crossing (score nan, alarm latched), for a loop that only reads alarms.
        score_smoothing: the detector's causal score smoothing factor (``model.score_smoothing``; the band was
            fitted on scores smoothed so), None for none. ``from_checkpoints`` reads it from the bands.
        pixel_size: side of the pooled-pixel grid of the ``pixels`` kind (the extraction's ``pixel_size``);
            None: read from the head's input width (what is left after z_p / z_h is 3 · size²).
        edge_grid: grid of the ``edges`` kind (the extraction's ``edge_grid``; foresight_pl.baselines.edges);
            None: read from the head's input width (6 · grid²). With both pixels and edges, give at least one.
    """

    def __init__(
        self,
        backbone: Backbone,
        head: DetectorHead,
        band: Band | Sequence[float] | np.ndarray | None = None,
        *,
        feature_kind: str = "predicted",
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        frame_size: tuple[int, int] | None = None,
        record_timings: bool = False,
        on_nonfinite: str = "raise",
        score_smoothing: float | None = None,
        pixel_size: int | None = None,
        edge_grid: int | None = None,
    ) -> None:
        self.score_smoothing = check_smoothing(score_smoothing, "FailureMonitor score_smoothing")
        if on_nonfinite not in ON_NONFINITE:
            raise ConfigError(
                f"FailureMonitor on_nonfinite: expected one of {list(ON_NONFINITE)}, found {on_nonfinite!r}"
            )
        self.on_nonfinite = on_nonfinite
        from foresight_pl.features.kinds import kind_parts

        # The monitor computes world-model latents and pooled frames; policy embeddings come from the policy.
        self.kind_parts = kind_parts(feature_kind, "FailureMonitor feature_kind", FEATURE_KINDS)
        grids = {"pixels": pixel_size, "edges": edge_grid}
        for kind, value in grids.items():
            bad = not isinstance(value, int) or isinstance(value, bool) or value < 1
            if value is not None and bad:
                raise ConfigError(f"FailureMonitor {GRID_OPTION[kind]}: expected a positive integer, found {value!r}")
        unknown = [k for k in CELL_WIDTH if k in self.kind_parts and grids[k] is None]
        if len(unknown) > 1:
            raise ConfigError(
                f"FailureMonitor feature_kind {feature_kind!r}: the head's width cannot tell the pixels grid from "
                "the edges grid; pass pixel_size or edge_grid (the extraction's)"
            )
        known = {k: CELL_WIDTH[k] * int(v) ** 2 for k, v in grids.items() if v is not None}
        for kind in unknown:
            grids[kind] = _grid_of(getattr(head, "input_dim", None), self.kind_parts, backbone.pooled_dim, kind, known)
            known[kind] = CELL_WIDTH[kind] * grids[kind] ** 2
        self.pixel_size = None if grids["pixels"] is None else int(grids["pixels"])
        self.edge_grid = None if grids["edges"] is None else int(grids["edges"])
        # z_h / z_p are as wide as the backbone's pooling makes them (2 x 2 cells: 4 · feature_dim, cpu_small)
        latent = backbone.pooled_dim
        widths = {"predicted": latent, "hidden": latent, "pixels": 0, "edges": 0, **known}
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ConfigError(f"FailureMonitor dtype: expected a floating torch dtype, found {dtype!r}")
        width = sum(widths[k] for k in self.kind_parts)
        if getattr(head, "input_dim", None) != width:
            raise ConfigError(
                f"the detector head takes features of width {getattr(head, 'input_dim', None)}, but "
                f"{feature_kind!r} has width {width} (backbone latents {latent} wide: "
                f"feature_dim {backbone.feature_dim}"
                + (f", pool_grid {backbone.pool_grid}" if getattr(backbone, "pool_grid", 1) != 1 else "")
                + (f", pixels {self.pixel_size}² x 3" if "pixels" in self.kind_parts else "")
                + (f", edges {self.edge_grid}² x 6" if "edges" in self.kind_parts else "")
                + "): the detector was trained on other features"
            )
        if frame_size is not None and (len(frame_size) != 2 or min(frame_size) < 1):
            raise ConfigError(f"FailureMonitor frame_size: expected (H, W) of positive ints, found {frame_size!r}")
        self.device = torch.device(device)
        self.dtype = dtype
        self.backbone = backbone.to(device=self.device, dtype=dtype).eval()
        self.head = head.to(device=self.device, dtype=dtype).eval()
        self.feature_kind = feature_kind
        self.delta = self._as_delta(band)
        self.band = band if isinstance(band, Band) else None
        self.frame_size = None if frame_size is None else (int(frame_size[0]), int(frame_size[1]))
        self.record_timings = record_timings
        self.context_len = int(backbone.context_len)
        self.chunk_shape = (int(backbone.chunk_len), int(backbone.action_dim))
        self.state_dim = None if backbone.state_dim is None else int(backbone.state_dim)
        #: Seconds spent in each part by the last step (filled when record_timings is on).
        self.last_timings: dict[str, float] = {}
        self._tokens = _Ring(self.context_len)
        self._chunks = _Ring(self.context_len)
        self._states = _Ring(self.context_len)
        self.reset()

    @staticmethod
    def _as_delta(band: Band | Sequence[float] | np.ndarray | None) -> np.ndarray | None:
        if band is None:
            return None
        delta = np.asarray(band.delta if isinstance(band, Band) else band, dtype=np.float64)
        if delta.ndim != 1 or delta.size == 0 or np.isnan(delta).any():
            raise ConfigError(f"FailureMonitor band: expected a non-empty 1-D array of thresholds, found {delta.shape}")
        return delta

    # -- construction from files -------------------------------------------------------------------------

    @classmethod
    def from_checkpoints(
        cls,
        predictor_ckpt: str | Path | None,
        detector_ckpt: str | Path | Sequence[str | Path],
        alpha: float | None = 0.1,
        *,
        backbone: Backbone | Mapping[str, Any] | str | Path | None = None,
        bands: str | Path | None = None,
        feature_kind: str | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        frame_size: tuple[int, int] | None = None,
        record_timings: bool = False,
        on_nonfinite: str = "raise",
        pixel_size: int | None = None,
        edge_grid: int | None = None,
    ) -> FailureMonitor:
        """Build a monitor from an ACPredictorModule checkpoint, a FailureDetectorModule checkpoint and an α.

        Args:
            predictor_ckpt: Lightning checkpoint of ``foresight fit`` on a predictor config; None uses
                ``backbone`` as given (e.g. a backbone already pointing at official weight files).
            detector_ckpt: Lightning checkpoint of ``foresight fit`` on a detector config (bands inside), or
                several (the member checkpoints of a cross-fitted or ensembled evaluation fold, listed in its
                run.json): their per-call probabilities are averaged (MeanOfHeads), and ``bands`` must name
                the band fitted for that mean (the fold's ``bands.json``).
            alpha: significance level of the band to use (one of the calibrated grid); None: no band.
            backbone: how to build the backbone when the checkpoint does not say (it does when it was
                trained through ``foresight fit``): a Backbone, a {class_path, init_args} dict, or a
                predictor YAML config whose model.init_args.backbone is used. Its weights are replaced by
                the checkpoint's.
            bands: a bands.json (or another checkpoint) to take the band from instead of detector_ckpt.
            feature_kind: override the detector input recorded with the bands ("predicted", "hidden", or
                kinds joined by "+", e.g. "hidden+pixels").
            device, dtype, frame_size, record_timings, on_nonfinite, pixel_size, edge_grid: see
                :class:`FailureMonitor`.
        """
        bb = load_backbone(predictor_ckpt, backbone)
        if isinstance(detector_ckpt, (str, Path)):
            module = load_detector_module(detector_ckpt)
            head, payload = module.head.eval(), module.bands
            trained_smoothing = module.hparams.get("score_smoothing")
        else:
            head, trained_smoothing = _mean_of_members(detector_ckpt, bands, alpha)
            payload, detector_ckpt = None, ", ".join(str(p) for p in detector_ckpt)
        from foresight_pl.conformal.callback import BandSet, load_bands

        band: Band | None = None
        if bands is not None:
            band_set = load_bands(bands)
            payload = band_set.payload
        elif payload is not None:
            band_set = BandSet(payload, str(detector_ckpt))
        else:
            band_set = None
        if alpha is not None:
            if band_set is None:
                raise CheckpointError(
                    f"{detector_ckpt}: the detector checkpoint holds no conformal bands (was it trained with the "
                    "ConformalCalibration callback?); pass bands=<bands.json> or alpha=None for scores only"
                )
            band = band_set.for_alpha(alpha)
        kind = feature_kind or (payload or {}).get("feature_kind") or "predicted"
        smoothing = trained_smoothing
        if payload is not None and "score_smoothing" in payload:
            smoothing = payload["score_smoothing"]
            if band is not None and smoothing != trained_smoothing:
                raise ConfigError(
                    f"the bands ({band_set.where}) were fitted on scores smoothed with factor {smoothing}, but the "
                    f"detector {detector_ckpt} smooths with {trained_smoothing} (model.score_smoothing): its scores "
                    "cannot be compared with that band; use the bands fitted with this detector"
                )
        return cls(
            bb,
            head,
            band,
            feature_kind=kind,
            device=device,
            dtype=dtype,
            frame_size=frame_size,
            record_timings=record_timings,
            on_nonfinite=on_nonfinite,
            score_smoothing=smoothing,
            pixel_size=pixel_size,
            edge_grid=edge_grid,
        )

    # -- the stream ------------------------------------------------------------------------------------

    def reset(self, episode_id: str | None = None) -> None:
        """Start a new episode: empty ring buffers and detector state, alarm off, t = 0."""
        self.episode_id = episode_id
        self._tokens.clear()
        self._chunks.clear()
        self._states.clear()
        self._head_state = self.head.init_state(1, device=self.device, dtype=self.dtype)
        self._t = 0
        self._smoothed: float | None = None  # s̃_{t−1} of the score smoothing
        self._first_alarm: int | None = None
        self._frame_size = self.frame_size
        self.last_timings = {}

    @property
    def t(self) -> int:
        """Number of calls seen since the last reset (= index of the next call)."""
        return self._t

    @property
    def first_alarm_call(self) -> int | None:
        """The call of the first crossing of the band in this episode, or None."""
        return self._first_alarm

    def threshold_at(self, t: int) -> float:
        """δ_t of the band, held at its last value beyond the calibrated horizon (+inf without a band)."""
        if self.delta is None:
            return math.inf
        return float(self.delta[min(t, self.delta.size - 1)])

    def _where(self) -> str:
        ep = f" (episode {self.episode_id})" if self.episode_id is not None else ""
        return f"FailureMonitor.step at call t={self._t}{ep}"

    def _check_frame(self, frame: Any) -> torch.Tensor:
        if not isinstance(frame, (np.ndarray, torch.Tensor)):
            raise DataError(
                f"{self._where()}: expected the frame as a uint8 array (H, W, 3), found {type(frame).__name__}"
            )
        dtype = frame.dtype
        if not (dtype == torch.uint8 if isinstance(frame, torch.Tensor) else dtype == np.uint8):
            raise DataError(
                f"{self._where()}: expected a uint8 frame (H, W, 3) with values 0..255, found dtype {dtype}"
            )
        shape = tuple(frame.shape)
        if len(shape) != 3 or shape[-1] != 3:
            raise DataError(
                f"{self._where()}: expected one RGB frame of shape (H, W, 3) (channels last), found shape {shape}"
            )
        if self._frame_size is not None and shape[:2] != self._frame_size:
            origin = "frame_size" if self.frame_size is not None else "the first frame of this episode"
            raise DataError(
                f"{self._where()}: expected a frame of size (H, W) = {self._frame_size} ({origin}), found {shape[:2]}"
            )
        t = torch.from_numpy(np.array(frame, copy=True)) if isinstance(frame, np.ndarray) else frame.detach().clone()
        return t.to(self.device)

    def _check_vector(self, x: Any, shape: tuple[int, ...], what: str, names: str) -> torch.Tensor:
        if not isinstance(x, (np.ndarray, torch.Tensor)):
            try:
                x = np.asarray(x, dtype=np.float32)
            except (TypeError, ValueError) as err:
                raise DataError(
                    f"{self._where()}: expected the {what} as a float array {names}, found {type(x).__name__}"
                ) from err
        arr = x.detach().cpu() if isinstance(x, torch.Tensor) else torch.from_numpy(np.array(x, copy=True))
        if (
            arr.dtype == torch.bool
            or arr.is_complex()
            or not (
                arr.is_floating_point() or arr.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
            )
        ):
            raise DataError(f"{self._where()}: expected a real-valued {what} {names}, found dtype {arr.dtype}")
        if tuple(arr.shape) != shape:
            raise DataError(
                f"{self._where()}: expected the {what} of shape {names} = {shape}, found {tuple(arr.shape)}"
            )
        arr = arr.to(torch.float32)
        if not bool(torch.isfinite(arr).all()):
            bad = torch.nonzero(~torch.isfinite(arr))[0].tolist()
            raise DataError(
                f"{self._where()}: the {what} has a non-finite value {arr[tuple(bad)].item()} at index {tuple(bad)}"
            )
        return arr.to(self.device)

    @torch.no_grad()
    def step(self, frame: Any, chunk: Any, state: Any = None) -> MonitorStep:
        """One policy call: frame uint8 (H, W, 3), chunk (Hc, A), state (S,) | None -> MonitorStep.

        Raises a DataError (and changes nothing) on a frame of the wrong dtype or size, a chunk or state of
        the wrong shape, or a non-finite chunk or state. ``state`` is required iff the backbone conditions on
        states (backbone.state_dim is not None); a backbone without a state token ignores it, as offline.
        """
        # 1. Check every input before anything is computed or stored.
        frame_t = self._check_frame(frame)
        chunk_t = self._check_vector(chunk, self.chunk_shape, "action chunk", "(chunk_len, action_dim)")
        state_t = None
        if self.state_dim is not None:
            if state is None:
                raise DataError(
                    f"{self._where()}: the backbone conditions on a proprioceptive state of width "
                    f"{self.state_dim}, but no state was given"
                )
            state_t = self._check_vector(state, (self.state_dim,), "state", "(state_dim,)")
        timings: dict[str, float] = {}
        clock = self.record_timings

        # 2. Compute without touching the stored state.
        if clock:
            _sync(self.device)
            t0 = time.perf_counter()
        tokens = self.backbone.encode_frame(frame_t[None])[0]  # (N, D)
        if clock:
            _sync(self.device)
            t1 = time.perf_counter()
            timings["encoder"] = t1 - t0
        parts = []  # the detector input, kind by kind in the trained order
        for kind in self.kind_parts:
            if kind == "hidden":
                parts.append(self.backbone.pool(tokens[None]))  # (1, D)
            elif kind == "pixels":  # the offline pixels kind, pooled on the device from the uint8 frame
                parts.append(pool_frames(frame_t[None], self.pixel_size).to(tokens.dtype))  # (1, 3·size²)
            elif kind == "edges":  # the offline edges kind, from the same uint8 frame
                parts.append(pool_edges(frame_t[None], self.edge_grid).to(tokens.dtype))  # (1, 6·grid²)
            else:
                window = self._tokens.window_with(tokens)[None]  # (1, n, N, D), n = min(t + 1, K)
                chunks = self._chunks.window_with(chunk_t)[None]  # (1, n, Hc, A)
                states = None if state_t is None else self._states.window_with(state_t)[None]  # (1, n, S)
                predicted = self.backbone.predict(window, chunks, states)  # (1, n, N, D)
                parts.append(self.backbone.pool(predicted[:, -1]))  # (1, D)
        x = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
        if clock:
            _sync(self.device)
            t2 = time.perf_counter()
            timings["predictor"] = t2 - t1
        logit, head_state = self.head.step(x.to(self.dtype), self._head_state)
        score = smooth_step(self._score_of(logit), self._smoothed, self.score_smoothing)
        nonfinite = not math.isfinite(score)
        if nonfinite and self.on_nonfinite == "raise":
            raise DataError(
                f"{self._where()}: the failure score is non-finite ({score}; latents finite: "
                f"{bool(torch.isfinite(x).all())}): the models produced NaN/inf for valid inputs, so no alarm "
                "decision can be made; the call was not accepted (on_nonfinite: alarm treats it as an alarm)"
            )
        if clock:
            _sync(self.device)
            timings["head"] = time.perf_counter() - t2

        # 3. Commit: the call is accepted.
        t = self._t
        self._tokens.push(tokens)
        if "predicted" in self.kind_parts:
            self._chunks.push(chunk_t)
            if state_t is not None:
                self._states.push(state_t)
        self._head_state = head_state
        self._smoothed = score
        if self._frame_size is None:
            self._frame_size = (int(frame_t.shape[0]), int(frame_t.shape[1]))
        self._t = t + 1
        threshold = self.threshold_at(t)
        crossed = nonfinite or score >= threshold  # on_nonfinite: alarm (a NaN never compares as "safe")
        if crossed and self._first_alarm is None:
            self._first_alarm = t
        self.last_timings = timings
        return MonitorStep(
            t=t,
            score=score,
            threshold=threshold,
            crossed=crossed,
            alarm=self._first_alarm is not None,
            first_alarm_call=self._first_alarm,
        )

    def _score_of(self, logit: torch.Tensor) -> float:
        # A head that emits scores (surprise: unbounded departures, banded as they are) skips the sigmoid.
        return float(logit[0]) if getattr(self.head, "emits_scores", False) else float(torch.sigmoid(logit.float())[0])

    def run_episode(
        self, frames: Any, chunks: Any, states: Any = None, episode_id: str | None = None
    ) -> list[MonitorStep]:
        """Reset, then step through a whole episode: frames (T, H, W, 3), chunks (T, Hc, A), states (T, S)."""
        if len(frames) != len(chunks) or (states is not None and len(states) != len(frames)):
            raise DataError(
                f"FailureMonitor.run_episode: expected one chunk{' and state' if states is not None else ''} per "
                f"frame, found {len(frames)} frames, {len(chunks)} chunks"
                + ("" if states is None else f", {len(states)} states")
            )
        self.reset(episode_id)
        return [self.step(frames[i], chunks[i], None if states is None else states[i]) for i in range(len(frames))]

    def snapshot(self) -> dict[str, Any]:
        """A copy of the stream state (t, ring buffers, detector state, alarm), for :meth:`restore`."""
        rings = {
            name: (None if r.buf is None else r.buf.clone(), r.next, r.count)
            for name, r in (("tokens", self._tokens), ("chunks", self._chunks), ("states", self._states))
        }
        return {
            "t": self._t,
            "smoothed": self._smoothed,
            "first_alarm": self._first_alarm,
            "frame_size": self._frame_size,
            "episode_id": self.episode_id,
            "rings": rings,
            "head_state": copy.deepcopy(self._head_state),
        }

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Go back to a :meth:`snapshot` of this monitor (the snapshot stays valid for another restore)."""
        for name, ring in (("tokens", self._tokens), ("chunks", self._chunks), ("states", self._states)):
            buf, ring.next, ring.count = snapshot["rings"][name]
            ring.buf = None if buf is None else buf.clone()
        self._t = snapshot["t"]
        self._smoothed = snapshot.get("smoothed")
        self._first_alarm = snapshot["first_alarm"]
        self._frame_size = snapshot["frame_size"]
        self.episode_id = snapshot["episode_id"]
        self._head_state = copy.deepcopy(snapshot["head_state"])

    def _advance_head_only(self, features: torch.Tensor) -> None:
        """Benchmark aid, not for deployment: feed T calls of given features (T, D) to the detector only.

        Advances the call counter and the detector state (KV cache, LSTM state) as T real calls would,
        without the encoder and predictor; the ring buffers keep the last real calls. Lets a benchmark
        time a real step at call 850 of a large backbone without encoding 850 frames first.
        """
        with torch.no_grad():
            for x in features.to(device=self.device, dtype=self.dtype):
                logit, self._head_state = self.head.step(x[None], self._head_state)
                score = self._score_of(logit)
                self._smoothed = smooth_step(score, self._smoothed, self.score_smoothing)
                self._t += 1


# -- loading ---------------------------------------------------------------------------------------------


def _backbone_from_spec(spec: Backbone | Mapping[str, Any] | str | Path, where: str) -> Backbone:
    from foresight_pl.predictor.tokens import build_backbone_from_config

    if isinstance(spec, Backbone):
        return spec
    if isinstance(spec, (str, Path)):
        import yaml

        try:
            config = yaml.safe_load(Path(spec).read_text())
        except (OSError, yaml.YAMLError) as err:
            raise ConfigError(f"cannot read backbone config {spec}: {err}") from err
        return build_backbone_from_config(config)
    if isinstance(spec, Mapping) and "class_path" in spec:
        return build_backbone_from_config({"model": {"init_args": {"backbone": dict(spec)}}})
    raise ConfigError(
        f"{where}: expected a Backbone, a {{class_path, init_args}} dict or a YAML config path, "
        f"found {type(spec).__name__}"
    )


def load_backbone(
    predictor_ckpt: str | Path | None, backbone: Backbone | Mapping[str, Any] | str | Path | None = None
) -> Backbone:
    """The backbone of an ACPredictorModule checkpoint, with its trained predictor (and saved encoder) weights.

    The backbone is built from ``backbone`` if given, else from the checkpoint's hyper-parameters (present
    when it was trained through ``foresight fit``). Every ``backbone.*`` weight of the checkpoint is loaded
    strictly; a checkpoint saved without the encoder gets the configured encoder's weights after the digest
    check of :meth:`ACPredictorModule.on_load_checkpoint`.
    """
    if predictor_ckpt is None:
        if backbone is None:
            raise ConfigError("FailureMonitor: give a predictor checkpoint, or a backbone to use as it is")
        return _backbone_from_spec(backbone, "backbone")
    from foresight_pl.backbones.checkpoints import read_checkpoint
    from foresight_pl.predictor.module import ACPredictorModule

    path = Path(predictor_ckpt)
    ckpt = read_checkpoint(path)
    state = ckpt.get("state_dict")
    if not isinstance(state, Mapping):
        raise CheckpointError(
            f"{path}: not a Lightning checkpoint of ACPredictorModule (no 'state_dict'; found keys "
            f"{sorted(ckpt)[:8]}); for an official V-JEPA 2 file pass predictor_ckpt=None and a backbone whose "
            "config points at it"
        )
    if backbone is None:
        spec = (ckpt.get("hyper_parameters") or {}).get("backbone")
        if not isinstance(spec, Mapping) or "class_path" not in spec:
            raise CheckpointError(
                f"{path}: the checkpoint does not record how its backbone was built (it was trained from Python, "
                "not `foresight fit`); pass backbone=<Backbone | {class_path, init_args} | predictor config.yaml> "
                "(CLI: --backbone-config)"
            )
        backbone = spec
    try:
        bb = _backbone_from_spec(backbone, str(path))
    except ForesightError:
        raise
    except Exception as err:  # jsonargparse / the backbone rejected the recorded (or given) spec
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        what = backbone.get("class_path") if isinstance(backbone, Mapping) else type(backbone).__name__
        raise CheckpointError(
            f"{path}: cannot build the backbone {what} for this checkpoint: {type(err).__name__}: "
            f"{lines[-1] if lines else ''} (not a Backbone, or an option it does not accept)"
        ) from None
    module = ACPredictorModule(bb)
    checkpoint = {"state_dict": dict(state), "encoder_digest": ckpt.get("encoder_digest")}
    module.on_load_checkpoint(checkpoint)  # re-inserts a dropped encoder after checking its digest
    found = checkpoint["state_dict"]
    check_state_dict(module, found, path, f"predictor module of backbone {type(bb).__name__}")
    _refuse_nonfinite(found, path, "predictor checkpoint")
    module.load_state_dict(found, strict=True)
    return module.backbone.eval()


def _refuse_nonfinite(state: Mapping[str, Any], path: Path, what: str) -> None:
    from foresight_pl.io.checkpoints import nonfinite_tensors

    bad = nonfinite_tensors(state)
    if bad:
        raise CheckpointError(
            f"{what} {str(path)!r}: {len(bad)} weight tensor(s) hold non-finite values ({', '.join(bad[:5])}); "
            "a monitor built from it would score NaN and never alarm (retrain: the run diverged)"
        )


def _mean_of_members(
    paths: Sequence[str | Path], bands: str | Path | None, alpha: float | None
) -> tuple[DetectorHead, float | None]:
    """The member heads of several detector checkpoints as one MeanOfHeads, and their shared score smoothing."""
    from foresight_pl.detectors.mean_head import MeanOfHeads

    paths = list(paths)
    if not paths:
        raise ConfigError("FailureMonitor: expected one or more detector checkpoints, found an empty list")
    if bands is None and alpha is not None:
        raise ConfigError(
            f"FailureMonitor: {len(paths)} detector checkpoints are averaged, and each holds only its own band; "
            "pass bands=<the fold's bands.json> (fitted on the averaged scores by `foresight evaluate`) or "
            "alpha=None for scores only"
        )
    modules = [load_detector_module(p) for p in paths]
    smoothing = {m.hparams.get("score_smoothing") for m in modules}
    if len(smoothing) != 1:
        raise ConfigError(
            f"FailureMonitor: the detector checkpoints {[str(p) for p in paths]} smooth their scores differently "
            f"({sorted(smoothing, key=str)}); the members of one evaluation share one setting"
        )
    return MeanOfHeads([m.head.eval() for m in modules]), smoothing.pop()


def load_detector(detector_ckpt: str | Path) -> tuple[DetectorHead, dict[str, Any] | None]:
    """The trained head of a FailureDetectorModule checkpoint and its stored bands payload (or None)."""
    module = load_detector_module(detector_ckpt)
    return module.head.eval(), module.bands


def load_detector_module(detector_ckpt: str | Path) -> Any:
    """A FailureDetectorModule from its checkpoint (head built, bands read); CheckpointError if unusable."""
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.io.checkpoints import read_lightning_checkpoint

    path = Path(detector_ckpt)
    ckpt = read_lightning_checkpoint(path, "detector checkpoint")  # weights_only=True; names the file and fault
    _refuse_nonfinite(ckpt["state_dict"], path, "detector checkpoint")
    try:
        module = FailureDetectorModule.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    except ForesightError:
        raise
    except Exception as err:  # any unreadable or foreign file is reported as a checkpoint problem
        raise CheckpointError(
            f"{path}: cannot load a FailureDetectorModule checkpoint: {type(err).__name__}: {err}"
        ) from err
    if module.head is None:
        raise CheckpointError(f"{path}: the checkpoint records no input_dim, so its detector head cannot be built")
    return module
