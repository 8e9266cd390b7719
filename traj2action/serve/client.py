"""Blocking client for a policy server speaking the openpi protocol (ours or any openpi server)."""

from __future__ import annotations

import contextlib
import threading
from typing import Any

import websockets
import websockets.sync.client as ws_client

from .protocol import pack, unpack


class ServerError(RuntimeError):
    """The server replied with an error message instead of actions."""


def _uri(url: str) -> str:
    return url if url.startswith(("ws://", "wss://")) else f"ws://{url}"


class PolicyClient:
    """``PolicyClient("host:port").infer(obs) -> {"action": (H, 7), ...}``; usable as a ``policy_fn``.

    Calls are serialised by a lock, so a reply always answers the request it follows even when a
    control loop abandoned an earlier, slow call.
    """

    def __init__(
        self,
        url: str,
        timeout_s: float | None = 30.0,
        open_timeout_s: float = 10.0,
        token: str | None = None,
    ):
        self.url = _uri(url)
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._stack = contextlib.ExitStack()
        headers = {"Authorization": f"Api-Key {token}"} if token else None  # as openpi's client sends it
        try:
            self._ws = self._stack.enter_context(
                ws_client.connect(
                    self.url,
                    compression=None,
                    max_size=None,
                    open_timeout=open_timeout_s,
                    additional_headers=headers,
                )
            )
        except (OSError, websockets.InvalidHandshake, TimeoutError) as e:
            raise ConnectionError(f"cannot reach a policy server at {self.url}: {e}") from e
        self.metadata: dict[str, Any] = unpack(self._ws.recv(timeout=open_timeout_s))

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        frame = pack(obs)
        with self._lock:
            self._ws.send(frame)
            reply = self._ws.recv(timeout=self.timeout_s)
        if isinstance(reply, str):
            raise ServerError(f"policy server at {self.url}: {reply}")
        return unpack(reply)

    __call__ = infer

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
