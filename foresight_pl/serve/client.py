"""MonitorClient: the robot loop's side of `foresight serve` in monitor mode (synchronous, one connection)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from foresight_pl.errors import ServeError
from foresight_pl.serve import codec
from foresight_pl.serve.protocol import REPLY_KEY

if TYPE_CHECKING:
    from websockets.sync.client import ClientConnection


class MonitorClient:
    """A connection to a monitor-mode server: ``reset(episode_id)``, then ``step(frame, chunk, state)`` per call.

    Args:
        host: the server's address (127.0.0.1 by default), or a full ``ws://host:port`` URI.
        port: the server's port.
        api_key: sent as openpi's ``Authorization: Api-Key <key>`` header when the server requires one.
        timeout: seconds to wait for the connection and for each reply (ServeError beyond).
    """

    def __init__(
        self, host: str = "127.0.0.1", port: int | None = 8000, api_key: str | None = None, timeout: float = 10.0
    ) -> None:
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}:{port}"
        self.timeout = timeout
        from websockets.sync.client import connect  # the [serve] extra

        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        try:
            self._ws: ClientConnection = connect(
                self.uri, compression=None, max_size=None, additional_headers=headers, open_timeout=timeout, proxy=None
            )
        except Exception as err:  # refused, unreachable, HTTP 401 ...
            raise ServeError(f"cannot connect to the monitor server at {self.uri}: {err}") from None
        meta = self._receive()
        #: The server's metadata message (its `foresight` entry: models, alpha, shapes, keys).
        self.metadata: dict[str, Any] = meta.get(REPLY_KEY, meta)

    def _receive(self) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        try:
            data = self._ws.recv(timeout=self.timeout)
        except TimeoutError:
            raise ServeError(f"the monitor server at {self.uri} did not answer within {self.timeout} s") from None
        except ConnectionClosed as err:
            raise ServeError(f"the monitor server at {self.uri} closed the connection ({err})") from None
        if isinstance(data, str):  # an error reply: the server changed nothing
            raise ServeError(data)
        out = codec.unpackb(data)
        if not isinstance(out, dict):
            raise ServeError(f"the monitor server at {self.uri} replied with {type(out).__name__}, not a map")
        return out

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one message map and return the reply map; ServeError on an error reply."""
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(codec.packb(message))
        except ConnectionClosed as err:
            raise ServeError(f"the monitor server at {self.uri} closed the connection ({err})") from None
        return self._receive()

    def reset(self, episode_id: str | None = None) -> dict[str, Any]:
        """Start a new episode on this connection's monitor."""
        return self.request({"type": "reset", "episode_id": episode_id})

    def step(self, frame: Any, chunk: Any, state: Any = None) -> dict[str, Any]:
        """One policy call: uint8 (H, W, 3), (chunk_len, action_dim), (state_dim,) | None -> the verdict map.

        The map holds t, score, delta (δ_t), crossed, alarm (latched), first_alarm_call and latency_ms."""
        message = {"type": "step", "frame": frame, "chunk": chunk}
        if state is not None:
            message["state"] = state
        return self.request(message)

    def close(self) -> None:
        """Close the connection (the server drops this connection's stream)."""
        self._ws.close()

    def __enter__(self) -> MonitorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
