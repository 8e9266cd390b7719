"""Websocket policy server (openpi client protocol) around any ``policy_fn(raw_obs) -> dict``.

One asyncio loop handles every connection; inference runs on one worker thread, so a slow model never
blocks the network side and a bad client (malformed, oversized or wrongly keyed frames, disconnecting
mid-request) gets an error reply or is dropped without touching the others. Requests that arrive while
the model is busy are answered together in one batch when ``policy_fn`` has a ``batch(list)`` method
(no waiting window: a lone client sees no added latency).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hmac
import http
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import websockets
import websockets.asyncio.server as ws_server

from traj2action.config import frozen

from .protocol import ObservationSpec, ProtocolError, pack, unpack

log = logging.getLogger(__name__)

PolicyFn = Callable[[dict[str, Any]], Mapping[str, Any]]


@frozen
class ServerConfig:
    # Loopback unless asked: a policy server moves a robot, so another interface is an explicit choice
    # (``--host 0.0.0.0``), best with ``token``.
    host: str = "127.0.0.1"
    port: int = 8000  # 0 picks a free port
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    hard_limit_factor: int = 2  # frames beyond factor * max_message_bytes close the connection (1009)
    max_batch: int = 8  # concurrent requests answered in one forward pass
    # At most this many clients; more are refused at the handshake (HTTP 503). With one frame buffered per
    # connection, the server holds at most max_connections * hard_limit_factor * max_message_bytes of input.
    max_connections: int = 8
    # A shared secret: clients must send "Authorization: Api-Key <token>" (what openpi's client sends for
    # its api_key) or "Bearer <token>"; None accepts everyone (fine on loopback).
    token: str | None = None


def _non_finite(value: Any) -> bool:
    return isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.all(np.isfinite(value))


def _to_wire(out: Mapping[str, Any]) -> dict[str, Any]:
    """Policy output -> plain dict of numpy arrays (torch tensors are converted; batch of 1 squeezed)."""
    wire: dict[str, Any] = {}
    for key, value in out.items():
        if hasattr(value, "detach"):
            value = value.detach().float().cpu().numpy()
        if isinstance(value, np.ndarray) and value.ndim == 3 and value.shape[0] == 1:
            value = value[0]
        wire[str(key)] = value
    return wire


class PolicyServer:
    """Serve ``policy_fn``; ``metadata`` is sent to every client on connect."""

    def __init__(
        self,
        policy_fn: PolicyFn,
        metadata: Mapping[str, Any] | None = None,
        spec: ObservationSpec | None = None,
        config: ServerConfig | None = None,
    ):
        self.policy_fn = policy_fn
        self.metadata = dict(metadata or {})
        self.spec = spec or ObservationSpec()
        self.cfg = config or ServerConfig()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="infer")
        self.requests = 0
        self.errors = 0
        self.batches = 0
        self._queue: asyncio.Queue | None = None
        self._connections = 0

    def _infer(self, batch: list[dict[str, Any]]) -> tuple[list[dict[str, Any] | Exception], float]:
        """One reply (or the exception it raised) per observation, and the seconds the model took."""
        t0 = time.perf_counter()
        outs: list[dict[str, Any] | Exception] = []
        batch_fn = getattr(self.policy_fn, "batch", None)
        if batch_fn is not None and len(batch) > 1:
            try:
                outs = [_to_wire(o) for o in batch_fn(batch)]
            except Exception:
                log.exception("batched inference failed; retrying the requests one by one")
        if not outs:
            for obs in batch:
                try:
                    outs.append(_to_wire(self.policy_fn(obs)))
                except Exception as e:
                    outs.append(e)
        return outs, time.perf_counter() - t0

    async def _batcher(self, queue: asyncio.Queue) -> None:
        loop = asyncio.get_running_loop()
        while True:
            items = [await queue.get()]
            while len(items) < self.cfg.max_batch and not queue.empty():
                items.append(queue.get_nowait())
            outs, seconds = await loop.run_in_executor(self._pool, self._infer, [obs for obs, _ in items])
            self.batches += 1
            for (_, future), out in zip(items, outs, strict=True):
                if not future.done():
                    future.set_result((out, seconds))

    async def _reply_error(self, ws: ws_server.ServerConnection, message: str) -> None:
        self.errors += 1
        log.warning("request from %s rejected: %s", ws.remote_address, message)
        await ws.send(f"error: {message}")

    async def handler(self, ws: ws_server.ServerConnection) -> None:
        self._connections += 1
        try:
            await self._handle(ws)
        finally:
            self._connections -= 1

    async def _handle(self, ws: ws_server.ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        prev_total_ms: float | None = None
        try:
            await ws.send(pack(self.metadata))
            async for frame in ws:
                start = time.perf_counter()
                if isinstance(frame, str):
                    await self._reply_error(ws, "expected a binary msgpack frame, got text")
                    continue
                if len(frame) > self.cfg.max_message_bytes:
                    await self._reply_error(
                        ws,
                        f"message of {len(frame)} bytes exceeds max_message_bytes={self.cfg.max_message_bytes}",
                    )
                    continue
                try:
                    obs = self.spec.check(unpack(frame))
                except ProtocolError as e:
                    await self._reply_error(ws, str(e))
                    continue
                future = loop.create_future()
                await self._queue.put((obs, future))
                out, infer_s = await future
                if isinstance(out, Exception):
                    log.error("policy failed: %s: %s", type(out).__name__, out)
                    await self._reply_error(ws, f"policy failed: {type(out).__name__}: {out}")
                    continue
                bad = [k for k, v in out.items() if _non_finite(v)]
                if bad:  # a broken model or an extreme input: never a "successful" NaN command
                    await self._reply_error(ws, f"policy output {', '.join(bad)} is not finite")
                    continue
                timing = {"infer_ms": infer_s * 1e3}
                if prev_total_ms is not None:
                    timing["prev_total_ms"] = prev_total_ms
                out["server_timing"] = timing
                try:
                    reply = pack(out)
                except ProtocolError as e:
                    await self._reply_error(ws, f"policy output cannot be sent: {e}")
                    continue
                await ws.send(reply)
                self.requests += 1
                prev_total_ms = (time.perf_counter() - start) * 1e3
        except websockets.ConnectionClosed:
            log.info("client %s disconnected", ws.remote_address)

    def _admit(self, connection: ws_server.ServerConnection, request: ws_server.Request):
        """The handshake: health checks, the shared token, the connection cap."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.cfg.token is not None:
            auth = request.headers.get("Authorization", "")
            scheme, _, given = auth.partition(" ")
            if scheme not in ("Api-Key", "Bearer") or not hmac.compare_digest(given, self.cfg.token):
                log.warning("refused %s: missing or wrong token", connection.remote_address)
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "a valid token is required\n")
        if self._connections >= self.cfg.max_connections:
            log.warning("refused %s: %d connections open", connection.remote_address, self._connections)
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, f"at most {self.cfg.max_connections} connections\n"
            )
        return None

    @contextlib.asynccontextmanager
    async def _serve(self):
        """The listening server with its batching task, inside the running event loop."""
        self._queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batcher(self._queue))
        try:
            async with ws_server.serve(
                self.handler,
                self.cfg.host,
                self.cfg.port,
                compression=None,
                max_size=self.cfg.max_message_bytes * self.cfg.hard_limit_factor,
                max_queue=1,  # one frame buffered per connection (the default 16 let six clients hold 270 MB)
                process_request=self._admit,
            ) as server:
                yield server
        finally:
            batcher.cancel()

    async def serve_forever(self, ready: Callable[[int], None] | None = None) -> None:
        async with self._serve() as server:
            port = server.sockets[0].getsockname()[1]
            log.info("serving on ws://%s:%d", self.cfg.host, port)
            if ready is not None:
                ready(port)
            await server.serve_forever()


class BackgroundServer:
    """A :class:`PolicyServer` on its own thread and event loop (tests, benchmarks, notebooks).

    ``with BackgroundServer(server) as port: ...`` starts it and stops it on exit.
    """

    def __init__(self, server: PolicyServer):
        self.server = server
        self.port: int | None = None
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)
        self._error: BaseException | None = None

    def _main(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as e:
            self._error = e
            self._ready.set()

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with self.server._serve() as ws:
            self.port = ws.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def __enter__(self) -> int:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None or self.port is None:
            raise RuntimeError(f"policy server did not start: {self._error}")
        return self.port

    def __exit__(self, *exc) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
