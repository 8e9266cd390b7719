"""Protocols every robot, camera and teleoperation backend implements, and the errors they raise.

The control loop and the recorder only see these interfaces, so the simulation and a real Franka are
driven by the same code.
"""

from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

import numpy as np

# Teleoperation events (keys or device buttons).
START = "start"
SUCCESS = "success"
DISCARD = "discard"
RESET = "reset"
STOP = "stop"
EVENTS = (START, SUCCESS, DISCARD, RESET, STOP)


class RobotError(RuntimeError):
    """The robot refused a command or lost its connection; the current episode ends."""


class CameraError(RuntimeError):
    """A camera stopped delivering frames; the current episode ends."""


class MissingExtraError(ImportError):
    """A hardware backend was requested but its optional package is not installed."""


# What a hardware setup can raise while connecting or running; commands report these without a traceback.
HARDWARE_ERRORS = (RobotError, CameraError, MissingExtraError)


def require(module: str, extra: str, package: str) -> ModuleType:
    """Import a hardware package, or fail naming the ``pip install traj2action[extra]`` that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtraError(
            f"the {extra} backend needs the '{package}' package (module {module!r}); "
            f"install it with: pip install 'traj2action[{extra}]'"
        ) from e


@runtime_checkable
class Robot(Protocol):
    """An end-effector-controlled arm with a gripper (actions as in docs/architecture.md)."""

    def connect(self) -> None: ...

    def reset(self, start_position: np.ndarray | None = None, **options: Any) -> None:
        """Bring the robot (and, in simulation, the scene) to the start of an episode."""

    def observe(self, render: bool = True) -> dict[str, Any]:
        """Raw observation: ``observation.state`` (8,), ``observation.trajectory_state`` (3,), and with
        ``render`` the camera images ``observation.images.<cam>`` uint8 (H, W, 3)."""

    def send_action(self, action: np.ndarray) -> np.ndarray:
        """Execute one (7,) action asynchronously; returns the action actually sent after safety clipping.
        Raises ``SafetyStop`` for NaN or out-of-range actions, ``RobotError`` when refused."""

    @property
    def info(self) -> dict[str, Any]:
        """Latest episode info: ``success``, ``waypoints``, ``terminated``, ``truncated`` where known."""

    def disconnect(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    name: str

    def connect(self) -> None: ...

    def read(self) -> np.ndarray:
        """Latest RGB frame, uint8 (H, W, 3); raises ``CameraError`` when no frame arrives in time."""

    def disconnect(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class TeleopCommand:
    """One reading of a teleoperation device.

    ``twist`` is the commanded end-effector velocity in the world frame: linear m/s (3), angular rad/s (3).
    ``gripper`` is +1 (close) / -1 (open), or None to keep the current state.
    """

    twist: np.ndarray  # (6,)
    gripper: float | None = None
    events: frozenset[str] = frozenset()


@runtime_checkable
class TeleopDevice(Protocol):
    def connect(self) -> None: ...

    def read(self) -> TeleopCommand: ...

    def disconnect(self) -> None: ...
