"""Teleoperation devices: a SpaceMouse (``pyspacemouse``), a scripted device for simulation and tests, and
terminal keys for the recording events.

Keys (terminal): ``s`` start, ``y`` success (save), ``d`` discard, ``r`` reset (new start pose),
``q`` stop recording. SpaceMouse: 6-D deflection -> EE velocity, a button toggles the gripper.
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import sys
import threading
from collections.abc import Iterable, Iterator

import numpy as np

from .config import SpaceMouseConfig
from .gripper import CLOSE, OPEN
from .interfaces import DISCARD, RESET, START, STOP, SUCCESS, RobotError, TeleopCommand, require

KEYS = {"s": START, "y": SUCCESS, "d": DISCARD, "r": RESET, "q": STOP}
_STILL = np.zeros(6)


def spacemouse_twist(axes: np.ndarray, cfg: SpaceMouseConfig) -> np.ndarray:
    """Device axes (x, y, z, roll, pitch, yaw) in [-1, 1] -> world twist (6,): m/s then rad/s."""
    a = np.asarray(axes, dtype=np.float64)
    a = np.where(np.abs(a) < cfg.deadzone, 0.0, a)[list(cfg.axis_order)] * np.asarray(cfg.axis_sign)
    return np.concatenate([a[:3] * cfg.max_linear_m_s, a[3:] * cfg.max_angular_rad_s])


class SpaceMouse:
    """A 3Dconnexion SpaceMouse; ``events`` (e.g. :class:`TerminalKeys`) supplies the recording keys."""

    def __init__(self, cfg: SpaceMouseConfig, events: TerminalKeys | None = None):
        self.cfg, self.events = cfg, events
        self._pressed = False
        self._closed = False

    def connect(self) -> None:
        self._lib = require("pyspacemouse", "spacemouse", "pyspacemouse")
        if not self._lib.open(device=self.cfg.device):
            raise RobotError(
                f"no SpaceMouse found (device={self.cfg.device!r}); is it plugged in and readable?"
            )
        if self.events is not None:
            self.events.connect()

    def read(self) -> TeleopCommand:
        state = self._lib.read()
        axes = np.array([state.x, state.y, state.z, state.roll, state.pitch, state.yaw], dtype=np.float64)
        buttons = list(getattr(state, "buttons", None) or getattr(state, "button", None) or [])
        pressed = len(buttons) > self.cfg.gripper_button and bool(buttons[self.cfg.gripper_button])
        if pressed and not self._pressed:
            self._closed = not self._closed
        self._pressed = pressed
        events = self.events.poll() if self.events is not None else frozenset()
        return TeleopCommand(spacemouse_twist(axes, self.cfg), CLOSE if self._closed else OPEN, events)

    def disconnect(self) -> None:
        if self.events is not None:
            self.events.disconnect()
        self._lib.close()


class TerminalKeys:
    """Single key presses from the terminal (no Enter), read on a thread; ``poll()`` drains them.

    ``stop``: an event set as soon as the stop key is pressed (ends a control loop mid-episode).
    """

    def __init__(self, stream=None, stop: threading.Event | None = None):
        self.stream = stream or sys.stdin
        self.stop = stop
        self._queue: queue.Queue[str] = queue.Queue()
        self._running = threading.Event()
        self._restore = contextlib.ExitStack()

    def connect(self) -> None:
        if self.stream.isatty():
            import termios
            import tty

            fd = self.stream.fileno()
            old = termios.tcgetattr(fd)
            tty.setcbreak(fd)
            self._restore.callback(termios.tcsetattr, fd, termios.TCSADRAIN, old)
        self._running.set()
        threading.Thread(target=self._loop, name="keys", daemon=True).start()

    def _loop(self) -> None:
        fd = self.stream.fileno()
        while self._running.is_set():
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready:
                chunk = os.read(fd, 64)  # unbuffered: a buffered read would hide keys from select
                if not chunk:
                    return
                for ch in chunk.decode(errors="ignore").lower():
                    if ch in KEYS:
                        self._queue.put(KEYS[ch])
                        if KEYS[ch] == STOP and self.stop is not None:
                            self.stop.set()

    def poll(self) -> frozenset[str]:
        out = set()
        while not self._queue.empty():
            out.add(self._queue.get_nowait())
        return frozenset(out)

    def read(self) -> TeleopCommand:
        """As a teleoperation device that only has keys (human recording)."""
        return TeleopCommand(_STILL, None, self.poll())

    def disconnect(self) -> None:
        self._running.clear()
        self._restore.close()


class ScriptedTeleop:
    """Replays a script of commands, one per ``read()``; after the script it stays still and sends STOP.

    Stands in for an operator in simulation (``--device scripted``) and in tests.
    """

    def __init__(self, script: Iterable[TeleopCommand]):
        self._script: Iterator[TeleopCommand] = iter(script)

    def connect(self) -> None: ...

    def read(self) -> TeleopCommand:
        return next(self._script, TeleopCommand(_STILL, None, frozenset({STOP})))

    def disconnect(self) -> None: ...


def demo_script(
    episodes: int = 2,
    fps: float = 30.0,
    seconds: float = 2.0,
    discard_every: int = 0,
    speed_m_s: float = 0.08,
) -> list[TeleopCommand]:
    """A scripted operator: per episode, start, descend, close the gripper, lift, mark success.

    With ``discard_every = k`` every k-th episode is discarded instead (to exercise that path).
    """
    n = max(4, round(seconds * fps))
    down = TeleopCommand(np.array([0, 0, -speed_m_s, 0, 0, 0.2]), OPEN)
    grasp = TeleopCommand(_STILL, CLOSE)
    up = TeleopCommand(np.array([0, 0, speed_m_s, 0, 0, 0]), CLOSE)
    script: list[TeleopCommand] = []
    saved = 0
    while saved < episodes:
        k = len([c for c in script if START in c.events]) + 1
        discard = discard_every > 0 and k % discard_every == 0
        script.append(TeleopCommand(_STILL, OPEN, frozenset({START})))
        script += [down] * (n // 2) + [grasp] * (n // 6) + [up] * (n - n // 2 - n // 6)
        script.append(TeleopCommand(_STILL, CLOSE, frozenset({DISCARD if discard else SUCCESS})))
        saved += not discard
    return script
