"""Websocket policy server (openpi client protocol) around any ``policy_fn(raw_obs) -> dict``.

One asyncio loop handles every connection; inference runs on one worker thread, so a slow model never
blocks the network side and a bad client (malformed, oversized or wrongly keyed frames, disconnecting
mid-request) gets an error reply or is dropped without touching the others.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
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
    host: str = "0.0.0.0"
    port: int = 8000  # 0 picks a free port
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    hard_limit_factor: int = 4  # frames beyond factor * max_message_bytes close the connection (1009)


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

    def _infer(self, obs: dict[str, Any]) -> tuple[dict[str, Any], float]:
        t0 = time.perf_counter()
        out = self.policy_fn(obs)
        return _to_wire(out), time.perf_counter() - t0

    async def _reply_error(self, ws: ws_server.ServerConnection, message: str) -> None:
        self.errors += 1
        log.warning("request from %s rejected: %s", ws.remote_address, message)
        await ws.send(f"error: {message}")

    async def handler(self, ws: ws_server.ServerConnection) -> None:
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
                try:
                    out, infer_s = await loop.run_in_executor(self._pool, self._infer, obs)
                except Exception as e:
                    log.exception("policy failed")
                    await self._reply_error(ws, f"policy failed: {type(e).__name__}: {e}")
                    continue
                timing = {"infer_ms": infer_s * 1e3}
                if prev_total_ms is not None:
                    timing["prev_total_ms"] = prev_total_ms
                out["server_timing"] = timing
                await ws.send(pack(out))
                self.requests += 1
                prev_total_ms = (time.perf_counter() - start) * 1e3
        except websockets.ConnectionClosed:
            log.info("client %s disconnected", ws.remote_address)

    @staticmethod
    def _health(connection: ws_server.ServerConnection, request: ws_server.Request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def _serve(self):
        return ws_server.serve(
            self.handler,
            self.cfg.host,
            self.cfg.port,
            compression=None,
            max_size=self.cfg.max_message_bytes * self.cfg.hard_limit_factor,
            process_request=self._health,
        )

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
