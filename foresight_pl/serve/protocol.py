"""The messages of `foresight serve`: options, the metadata message, key lookup, replies and error texts.

Wire convention (openpi's): every message is one websocket frame; a binary frame is msgpack (codec.py), a
text frame from the server is an error (openpi's `WebsocketClientPolicy.infer` raises it as a RuntimeError).
The server's first message on every connection is the metadata map.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from foresight_pl.errors import ConfigError, DataError

PROTOCOL = "foresight-serve/1"
ON_ALARM = ("annotate", "stop")  # proxy mode: add the verdict to the reply, or withhold actions once alarmed
RESET_KEY = "foresight/reset"  # proxy mode: an observation carrying it starts a new monitored episode
EPISODE_KEY = "foresight/episode_id"  # ... optionally named by this key (both are removed before forwarding)
REPLY_KEY = "foresight"  # the entry added to a proxied policy reply, and the metadata's own entry


@dataclass(frozen=True)
class ServeOptions:
    """What a server does beyond its models (the `foresight serve` flags of the same names)."""

    host: str = "127.0.0.1"  # bind address: loopback unless told otherwise
    port: int = 8000  # 0 picks a free port (tests, benchmarks)
    policy: str | None = None  # proxy mode: HOST:PORT (or ws://...) of the team's openpi policy server
    policy_timeout_s: float = 10.0  # a policy server that does not answer within this gets an error reply
    policy_api_key: str | None = None  # sent to the policy server as openpi's `Authorization: Api-Key ...`
    api_key: str | None = None  # clients must send it the same way (None: no key needed)
    frame_key: str = "observation/image"  # observation key of the uint8 (H, W, 3) frame (proxy mode)
    actions_key: str = "actions"  # policy reply key of the (chunk_len, action_dim) chunk (proxy mode)
    state_key: str | None = None  # observation key of the proprioceptive state (proxy mode), None: none
    on_alarm: str = "annotate"  # proxy mode: annotate | stop (docs/serve.md)
    max_message_bytes: int = 16 << 20  # larger messages get an error reply (4x this closes the connection)

    def __post_init__(self) -> None:
        if self.on_alarm not in ON_ALARM:
            raise ConfigError(f"foresight serve --on-alarm: expected one of {list(ON_ALARM)}, found {self.on_alarm!r}")
        if not 0 <= self.port < 65536:
            raise ConfigError(f"foresight serve --port: expected 0..65535, found {self.port}")
        if not self.max_message_bytes > 0:
            raise ConfigError(f"foresight serve: expected max_message_bytes > 0, found {self.max_message_bytes}")
        if not (self.policy_timeout_s > 0 and math.isfinite(self.policy_timeout_s)):
            raise ConfigError(f"foresight serve --policy-timeout: expected seconds > 0, found {self.policy_timeout_s}")

    @property
    def mode(self) -> str:
        """ "proxy" with a policy server, else "monitor"."""
        return "monitor" if self.policy is None else "proxy"


def policy_uri(policy: str) -> str:
    """HOST:PORT or ws[s]://... -> the websocket URI of the policy server."""
    if policy.startswith(("ws://", "wss://")):
        return policy
    host, sep, port = policy.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"foresight serve --policy: expected HOST:PORT or ws://HOST:PORT, found {policy!r}")
    return f"ws://{policy}"


def metadata(monitor: Any, options: ServeOptions, models: dict[str, Any], alpha: float | None) -> dict[str, Any]:
    """The `foresight` entry of the first message: models, band, shapes and the keys the server reads."""
    frame_size = None if monitor.frame_size is None else list(monitor.frame_size)
    return {
        "protocol": PROTOCOL,
        "mode": options.mode,
        "models": models,  # checkpoint files and their sha256 (first 16 hex digits)
        "alpha": alpha,
        "feature_kind": monitor.feature_kind,
        "chunk_len": monitor.chunk_shape[0],
        "action_dim": monitor.chunk_shape[1],
        "state_dim": monitor.state_dim,  # None: the backbone takes no state
        "image_size": frame_size,  # None: the first frame of each episode fixes it
        "frame_key": options.frame_key,
        "actions_key": options.actions_key,
        "state_key": options.state_key,
        "on_alarm": options.on_alarm,
        "max_message_bytes": options.max_message_bytes,
        "calibrated_horizon": None if monitor.band is None else int(monitor.band.horizon),
    }


def lookup(message: dict[str, Any], key: str, what: str) -> Any:
    """message[key], or the nested path key.split('/') (openpi's ALOHA layout); DataError naming the keys found."""
    if key in message:
        return message[key]
    node: Any = message
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            raise DataError(f"the {what} has no key {key!r} (its keys: {sorted(map(str, message))})")
        node = node[part]
    return node


def step_reply(step: Any, latency_ms: float) -> dict[str, Any]:
    """A MonitorStep as the reply map {t, score, delta, crossed, alarm, first_alarm_call, latency_ms}."""
    d = asdict(step)
    return {
        "t": d["t"],
        "score": d["score"],
        "delta": d["threshold"],  # +inf without a band (msgpack carries inf)
        "crossed": d["crossed"],
        "alarm": d["alarm"],
        "first_alarm_call": d["first_alarm_call"],
        "latency_ms": latency_ms,
    }


def error_text(err: BaseException) -> str:
    """The text frame of an error reply: 'foresight serve: <ErrorType>: <message>' (one line)."""
    message = " ".join(str(err).split())
    return f"foresight serve: {type(err).__name__}: {message}"
