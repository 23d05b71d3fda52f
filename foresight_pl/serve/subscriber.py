"""An openpi `runtime` subscriber that sends every step of a `Runtime` episode to a monitor-mode server.

openpi's ``Runtime`` calls ``on_episode_start()``, then ``on_step(observation, action)`` after each action is
applied, then ``on_episode_end()``. With a plain ``PolicyAgent`` the action holds the policy's whole chunk
(chunk_len, action_dim): every step is one monitor call. Behind an ``ActionChunkBroker`` each step holds one
action (action_dim,): the subscriber collects chunk_len of them, the frame and state of the chunk's first step,
and sends the call when the chunk is complete; a chunk left incomplete at the episode's end is not scored and
is counted in ``unscored_steps`` (never padded).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from foresight_pl.errors import DataError
from foresight_pl.serve.client import MonitorClient
from foresight_pl.serve.protocol import lookup

log = logging.getLogger(__name__)


class MonitorSubscriber:
    """Feeds a Runtime episode to the monitor; ``verdicts`` holds each call's reply, ``alarm`` the latched alarm.

    It has the three methods of ``openpi_client.runtime.subscriber.Subscriber`` (an interface without
    behaviour, which Runtime only calls), so the package does not need openpi-client installed.

    Args:
        client: a connected :class:`MonitorClient`.
        frame_key / actions_key / state_key: where the frame (observation), the chunk (action) and the state
            (observation) are; default: the server's metadata keys.
        on_alarm: called once with the verdict of the first alarmed call (e.g. ``runtime.mark_episode_complete``
            through a lambda, to stop the episode).
        episode_prefix: episode ids sent on reset are ``{prefix}{n}``, n counting episodes from 0.
    """

    def __init__(
        self,
        client: MonitorClient,
        frame_key: str | None = None,
        actions_key: str | None = None,
        state_key: str | None = None,
        on_alarm: Callable[[dict[str, Any]], None] | None = None,
        episode_prefix: str = "episode",
    ) -> None:
        meta = client.metadata
        self.client = client
        self.frame_key = frame_key or meta.get("frame_key", "observation/image")
        self.actions_key = actions_key or meta.get("actions_key", "actions")
        self.state_key = state_key if state_key is not None else meta.get("state_key")
        self.chunk_len = int(meta["chunk_len"])
        self.on_alarm = on_alarm
        self.episode_prefix = episode_prefix
        self.episodes = 0
        self.verdicts: list[dict[str, Any]] = []
        self.unscored_steps = 0
        self._pending: list[np.ndarray] = []
        self._first: tuple[Any, Any] | None = None  # frame and state of the pending chunk's first step

    @property
    def alarm(self) -> bool:
        """True once a call of this episode has alarmed (latched by the server)."""
        return bool(self.verdicts) and bool(self.verdicts[-1]["alarm"])

    def on_episode_start(self) -> None:
        """Reset the server's monitor for a new episode."""
        self.client.reset(f"{self.episode_prefix}{self.episodes}")
        self.episodes += 1
        self.verdicts = []
        self._pending, self._first = [], None

    def on_step(self, observation: dict, action: dict) -> None:
        """Send the call (a whole chunk) or collect one action of it."""
        frame = lookup(observation, self.frame_key, "observation")
        state = None if self.state_key is None else lookup(observation, self.state_key, "observation")
        actions = np.asarray(lookup(action, self.actions_key, "action"))
        if actions.ndim == 2:
            self._send(frame, actions, state)
            return
        if actions.ndim != 1:
            raise DataError(
                f"MonitorSubscriber: expected the action {self.actions_key!r} as a chunk (chunk_len, action_dim) "
                f"or one action (action_dim,), found shape {actions.shape}"
            )
        if self._first is None:
            self._first = (frame, state)
        self._pending.append(actions)
        if len(self._pending) == self.chunk_len:
            (frame, state), chunk = self._first, np.stack(self._pending)
            self._pending, self._first = [], None
            self._send(frame, chunk, state)

    def _send(self, frame: Any, chunk: np.ndarray, state: Any) -> None:
        was = self.alarm
        verdict = self.client.step(frame, chunk, state)
        self.verdicts.append(verdict)
        if verdict["alarm"] and not was and self.on_alarm is not None:
            self.on_alarm(verdict)

    def on_episode_end(self) -> None:
        """Count (and log) the actions of an incomplete last chunk, which the monitor cannot score."""
        if self._pending:
            self.unscored_steps += len(self._pending)
            log.warning(
                "MonitorSubscriber: episode %s ended %d actions into a chunk of %d; that partial chunk is not scored",
                self.episodes - 1,
                len(self._pending),
                self.chunk_len,
            )
        self._pending, self._first = [], None
