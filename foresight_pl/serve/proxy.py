"""Proxy mode: between an unchanged openpi client and the team's openpi policy server, monitoring each call.

Per observation: decode it strictly (never forwarded if it is not valid msgpack of the allowed types),
forward the client's bytes unchanged, wait for the policy's reply (at most ``policy_timeout_s``), score
(frame, the returned chunk, state) with the connection's monitor, and return the policy's reply with a
``foresight`` entry added. ``on_alarm: stop`` withholds the actions (an error reply, which openpi's client
raises) from the alarm on, and whenever the monitor cannot judge a call (fail-closed); ``annotate`` always
returns the policy's reply and says in ``foresight`` what the monitor found (fail-open). docs/serve.md.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

from foresight_pl.errors import DataError, ForesightError, ServeError
from foresight_pl.serve import codec
from foresight_pl.serve.protocol import (
    EPISODE_KEY,
    REPLY_KEY,
    RESET_KEY,
    ServeOptions,
    error_text,
    lookup,
    policy_uri,
)

if TYPE_CHECKING:
    from websockets.asyncio.client import ClientConnection

    from foresight_pl.serve.server import MonitorServer, Session


class PolicyUpstream:
    """One websocket link to the policy server (openpi protocol), with a timeout on every wait."""

    def __init__(self, options: ServeOptions) -> None:
        self.uri = policy_uri(options.policy or "")
        self.timeout = options.policy_timeout_s
        self.api_key = options.policy_api_key
        self.limit = 4 * options.max_message_bytes
        self.ws: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}

    @classmethod
    async def connect(cls, options: ServeOptions) -> PolicyUpstream:
        """Open the link and read the policy server's metadata; ServeError if it cannot within the timeout."""
        link = cls(options)
        await link._open()
        return link

    async def _open(self) -> None:
        from websockets.asyncio.client import connect  # the [serve] extra
        from websockets.exceptions import ConnectionClosed

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            ws = await asyncio.wait_for(
                connect(self.uri, compression=None, max_size=self.limit, additional_headers=headers, proxy=None),
                self.timeout,
            )
            first = await asyncio.wait_for(ws.recv(), self.timeout)
        except (TimeoutError, asyncio.TimeoutError):
            raise ServeError(f"the policy server at {self.uri} did not accept and send its metadata within "
                             f"{self.timeout} s") from None  # fmt: skip
        except (OSError, ConnectionClosed) as err:
            raise ServeError(f"cannot reach the policy server at {self.uri}: {type(err).__name__}: {err}") from None
        except Exception as err:  # the handshake was refused (e.g. HTTP 401 on a wrong --policy-api-key)
            raise ServeError(f"the policy server at {self.uri} refused the connection: {err}") from None
        meta = codec.unpackb(first) if isinstance(first, bytes) else None
        if not isinstance(meta, dict):
            await ws.close()
            raise ServeError(f"the policy server at {self.uri} did not send an openpi metadata map first")
        self.ws, self.metadata = ws, meta

    async def infer(self, raw: bytes) -> dict[str, Any]:
        """Send one observation, return the policy's reply map; ServeError on timeout, close or error reply."""
        from websockets.exceptions import ConnectionClosed

        if self.ws is None:
            await self._open()  # the link was dropped by an earlier timeout or close
        ws = self.ws
        try:
            await ws.send(raw)
            reply = await asyncio.wait_for(ws.recv(), self.timeout)
        except (TimeoutError, asyncio.TimeoutError):
            await self.close()  # a late reply must never be taken for the next call's
            raise ServeError(
                f"the policy server at {self.uri} did not answer within {self.timeout} s (--policy-timeout); "
                "no actions for this observation; the proxy reconnects on the next one"
            ) from None
        except ConnectionClosed as err:
            self.ws = None
            raise ServeError(f"the policy server at {self.uri} closed the connection ({err})") from None
        if isinstance(reply, str):
            raise ServeError(f"the policy server at {self.uri} replied with an error: {' '.join(reply.split())[-400:]}")
        out = codec.unpackb(reply)
        if not isinstance(out, dict):
            raise ServeError(f"the policy server at {self.uri} replied with {type(out).__name__}, not a map")
        return out

    async def close(self) -> None:
        """Close the link (if open)."""
        ws, self.ws = self.ws, None
        if ws is not None:
            await ws.close()


def _verdict_error(session: Session, err: BaseException) -> dict[str, Any]:
    monitor = session.monitor
    return {"error": error_text(err), "t": monitor.t, "alarm": monitor.first_alarm_call is not None,
            "first_alarm_call": monitor.first_alarm_call}  # fmt: skip


async def proxy_message(server: MonitorServer, session: Session, raw: Any) -> bytes | str:
    """One proxied call -> the policy's reply with a `foresight` entry (bytes), or an error text."""
    options, monitor = server.options, session.monitor
    stop = options.on_alarm == "stop"
    try:
        obs = server.decode(raw)
        forward = raw
        if RESET_KEY in obs or EPISODE_KEY in obs:
            episode = obs.get(EPISODE_KEY)
            if episode is not None and not isinstance(episode, str):
                raise DataError(f"{EPISODE_KEY}: expected a string, found {type(episode).__name__}")
            if obs.get(RESET_KEY):
                monitor.reset(episode)
            obs = {k: v for k, v in obs.items() if k not in (RESET_KEY, EPISODE_KEY)}
            if not obs:  # a reset on its own: answered here, nothing to forward
                return codec.packb({REPLY_KEY: {"reset": True, "episode_id": monitor.episode_id, "t": 0}})
            forward = codec.packb(obs)
        if stop and monitor.first_alarm_call is not None:
            raise ServeError(
                f"the alarm was raised at call {monitor.first_alarm_call} of episode {monitor.episode_id} "
                f"(on_alarm: stop): observations are not forwarded until a new episode ({RESET_KEY!r})"
            )
        problem: BaseException | None = None
        try:
            frame = lookup(obs, options.frame_key, "observation")
            state = None if options.state_key is None else lookup(obs, options.state_key, "observation")
        except DataError as err:
            if stop:
                raise
            problem = err
        reply = await session.upstream.infer(forward)
    except Exception as err:  # bad message, alarm latched (stop), policy server timeout / close / error
        return error_text(err)
    if problem is None:
        try:
            chunk = lookup(reply, options.actions_key, "policy reply")
            verdict = await server.run_step(monitor, frame, chunk, state)
        except Exception as err:  # the monitor cannot judge this call; its stream is unchanged
            if stop:
                return error_text(err)
            verdict = _verdict_error(session, err)
    else:
        verdict = _verdict_error(session, problem)
    if stop and verdict.get("alarm"):
        return error_text(
            ServeError(
                f"alarm at call {verdict['t']} of episode {monitor.episode_id} (score {verdict['score']:.4f} >= "
                f"delta {verdict['delta']:.4f}; on_alarm: stop): the policy's actions are withheld"
            )
        )
    session.calls += 1
    reply[REPLY_KEY] = verdict
    try:
        return codec.packb(reply)
    except ForesightError as err:  # the policy's reply holds something the codec does not send
        return error_text(err)
