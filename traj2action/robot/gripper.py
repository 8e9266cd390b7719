"""Gripper hysteresis (docs/architecture.md): a continuous command becomes a binary open/close state."""

from __future__ import annotations

from traj2action import constants as C

CLOSE = 1.0
OPEN = -1.0


class GripperHysteresis:
    """Close above ``close_above``, open below ``open_below``, otherwise keep the current state.

    A policy's gripper output hovers around 0 between grasps; without the dead band the gripper chatters.
    """

    def __init__(
        self,
        closed: bool = False,
        close_above: float = C.GRIPPER_CLOSE_ABOVE,
        open_below: float = C.GRIPPER_OPEN_BELOW,
    ):
        if not open_below < close_above:
            raise ValueError(
                f"gripper hysteresis needs open_below < close_above, got {open_below}, {close_above}"
            )
        self.closed = closed
        self.close_above = close_above
        self.open_below = open_below

    def __call__(self, command: float) -> float:
        """The executed command, +1 (closed) or -1 (open)."""
        if command > self.close_above:
            self.closed = True
        elif command < self.open_below:
            self.closed = False
        return self.value

    @property
    def value(self) -> float:
        return CLOSE if self.closed else OPEN
