"""The websocket server of `foresight serve`: one FailureMonitor stream per connection, monitor or proxy mode.

Each connection gets its own :class:`FailureMonitor` over the shared models (episodes never share state) and
the metadata message first. Monitor mode answers ``{"type": "reset", "episode_id": ...}`` and
``{"type": "step", "frame", "chunk", "state"}`` messages; proxy mode (proxy.py) forwards openpi observations
to the team's policy server and monitors what comes back. Every bad message gets one text error reply and
changes nothing: the connection and its monitor state stay usable. HTTP ``GET /healthz`` on the same port
answers ``ok``. Model steps run one at a time (monitor mode: on the event loop; proxy mode: on a worker thread,
so that the policy calls of other connections overlap them).
"""

from __future__ import annotations

import asyncio
import hmac
import http
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from foresight_pl.errors import DataError, ForesightError
from foresight_pl.monitor.failure_monitor import FailureMonitor
from foresight_pl.serve import codec
from foresight_pl.serve.protocol import REPLY_KEY, ServeOptions, error_text, metadata, step_reply

if TYPE_CHECKING:
    from websockets.asyncio.server import ServerConnection
    from websockets.http11 import Request, Response

HARD_LIMIT_FACTOR = 4  # frames up to this many times max_message_bytes are read (and refused); beyond, closed


def monitor_like(template: FailureMonitor) -> FailureMonitor:
    """A fresh monitor stream over the template's models, band and settings (the models are shared)."""
    band = template.band if template.band is not None else template.delta
    return FailureMonitor(
        template.backbone,
        template.head,
        band,
        feature_kind=template.feature_kind,
        device=template.device,
        dtype=template.dtype,
        frame_size=template.frame_size,
        on_nonfinite=template.on_nonfinite,
        score_smoothing=template.score_smoothing,
        pixel_size=template.pixel_size,
        edge_grid=template.edge_grid,
    )


@dataclass
class Session:
    """The state of one connection: its monitor stream, and (proxy mode) its policy-server link."""

    monitor: FailureMonitor
    upstream: Any = None  # proxy.PolicyUpstream
    calls: int = 0  # calls answered


class MonitorServer:
    """`foresight serve` over a loaded monitor: ``await server.run(stop)``, or :meth:`start_in_thread`.

    Args:
        template: a FailureMonitor whose models, band and settings every connection's stream copies.
        options: bind address, mode, keys, limits (:class:`ServeOptions`).
        models: what the metadata reports about the model files (paths and digests).
        alpha: the band's significance level, reported in the metadata (None: scores only).
    """

    def __init__(
        self,
        template: FailureMonitor,
        options: ServeOptions,
        models: dict[str, Any] | None = None,
        alpha: float | None = None,
    ) -> None:
        self.template = template
        self.options = options
        self.meta = metadata(template, options, models or {}, alpha)
        self.port: int | None = None
        self.connections = 0  # open now
        self.served = 0  # accepted since start
        # torch's CPU thread count is per thread for OpenMP: the worker takes the count set here (--threads)
        threads = torch.get_num_threads()
        self._executor = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="foresight-step", initializer=torch.set_num_threads, initargs=(threads,)
        )
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None

    # -- HTTP: /healthz and the API key, before the websocket handshake --------------------------------------

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, f"ok {self.options.mode} {self.connections}\n")
        key = self.options.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    # -- one connection --------------------------------------------------------------------------------------

    async def run_step(self, monitor: FailureMonitor, frame: Any, chunk: Any, state: Any) -> dict[str, Any]:
        """monitor.step -> the reply map (latency_ms: the step's own time).

        Monitor mode runs it on the event loop: steps are one at a time either way, and a thread hop costs
        two wake-ups per call (measured: 1.08x in-process inline against 1.20x on a worker, docs/benchmarks.md).
        Proxy mode runs it on the worker thread, so that other connections' policy calls go on meanwhile."""

        def call() -> dict[str, Any]:
            start = time.perf_counter()
            out = monitor.step(frame, chunk, state)
            return step_reply(out, 1e3 * (time.perf_counter() - start))

        if self.options.policy is None:
            return call()
        return await asyncio.get_running_loop().run_in_executor(self._executor, call)

    async def _handler(self, connection: ServerConnection) -> None:
        from websockets.exceptions import ConnectionClosed  # the [serve] extra

        from foresight_pl.serve.proxy import PolicyUpstream, proxy_message

        session = Session(monitor_like(self.template))
        self.connections += 1
        self.served += 1
        try:
            meta: dict[str, Any] = {REPLY_KEY: self.meta}
            if self.options.policy is not None:
                try:
                    session.upstream = await PolicyUpstream.connect(self.options)
                except ForesightError as err:
                    reason = error_text(err).encode()[:120].decode(errors="ignore")  # at most 123 bytes
                    await connection.close(1011, reason)
                    return
                meta = {**session.upstream.metadata, REPLY_KEY: self.meta}
            await connection.send(codec.packb(meta))
            async for raw in connection:
                if self.options.policy is None:
                    reply = await self._monitor_message(session, raw)
                else:
                    reply = await proxy_message(self, session, raw)
                await connection.send(reply)
        except ConnectionClosed:
            pass  # the client went away (mid-episode or not): its stream is dropped with it
        finally:
            self.connections -= 1
            if session.upstream is not None:
                await session.upstream.close()

    def decode(self, raw: Any) -> dict[str, Any]:
        """A client message -> its map; CodecError on text frames, oversize, bad msgpack, or not a map."""
        if isinstance(raw, str):
            raise codec.CodecError("expected a binary msgpack message, found a text frame")
        data = codec.unpackb(raw, self.options.max_message_bytes)
        if not isinstance(data, dict):
            raise codec.CodecError(f"expected a msgpack map, found {type(data).__name__}")
        return data

    async def _monitor_message(self, session: Session, raw: Any) -> bytes | str:
        try:
            msg = self.decode(raw)
            kind = msg.get("type")
            if kind == "reset":
                episode = msg.get("episode_id")
                if episode is not None and not isinstance(episode, str):
                    raise DataError(f"reset: expected episode_id as a string or nil, found {type(episode).__name__}")
                session.monitor.reset(episode)
                return codec.packb({"type": "reset", "episode_id": episode, "t": 0})
            if kind == "step":
                missing = [k for k in ("frame", "chunk") if k not in msg]
                if missing:
                    raise DataError(f"step message: missing key(s) {missing} (its keys: {sorted(map(str, msg))})")
                reply = await self.run_step(session.monitor, msg["frame"], msg["chunk"], msg.get("state"))
                session.calls += 1
                return codec.packb({"type": "step", **reply})
            raise DataError(f"expected a message with type 'reset' or 'step', found type {kind!r}")
        except Exception as err:  # ours name the fault; anything else still gets a reply, the stream unchanged
            return error_text(err)

    # -- running ---------------------------------------------------------------------------------------------

    async def run(self, stop: asyncio.Future, ready: threading.Event | None = None) -> None:
        """Serve until `stop` is done, then close every connection (code 1001, going away)."""
        from websockets.asyncio.server import serve  # the [serve] extra

        limit = HARD_LIMIT_FACTOR * self.options.max_message_bytes
        async with serve(
            self._handler,
            self.options.host,
            self.options.port,
            process_request=self._process_request,
            compression=None,  # openpi's client turns it off: arrays do not compress, and it costs time
            max_size=limit,
        ) as server:
            self.port = int(server.sockets[0].getsockname()[1])
            if ready is not None:
                ready.set()
            await stop
        self._executor.shutdown(wait=True)

    def start_in_thread(self, timeout: float = 10.0) -> MonitorServer:
        """Run the server on an event loop in a daemon thread (tests, benchmarks); returns once listening."""
        ready = threading.Event()
        errors: list[BaseException] = []

        threads = torch.get_num_threads()

        def main() -> None:
            torch.set_num_threads(threads)  # monitor-mode steps run on this thread
            loop = asyncio.new_event_loop()
            self._loop = loop
            self._stop = loop.create_future()
            try:
                loop.run_until_complete(self.run(self._stop, ready))
            except BaseException as err:  # reported to the starting thread
                errors.append(err)
                ready.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="foresight-serve", daemon=True)
        self._thread.start()
        if not ready.wait(timeout) or errors:
            raise errors[0] if errors else TimeoutError(f"foresight serve did not start within {timeout} s")
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop a server started with :meth:`start_in_thread` (connections closed with code 1001)."""
        if self._loop is None or self._thread is None:
            return
        stop = self._stop
        self._loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
        self._thread.join(timeout)
