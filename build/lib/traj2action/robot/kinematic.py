"""A kinematic robot: actions integrate exactly, no physics, no simulator dependency.

Useful to dry-run a policy or a server end to end (``traj2action run --robot kinematic``), and as the
reference robot in tests: what the control loop sends is exactly where the end effector goes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from traj2action import constants as C
from traj2action.config import frozen
from traj2action.geometry import apply_delta

from .safety import SafetyConfig, clip_action


@frozen
class KinematicRobotConfig:
    start_position: tuple[float, float, float] = (0.5, 0.0, 0.3)
    start_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # xyzw: gripper pointing down
    goal_position: tuple[float, float, float] | None = None  # success within goal_radius_m of it
    goal_radius_m: float = 0.02
    image_size: int = 96
    cameras: tuple[str, ...] = C.CAMERAS
    max_open_width_m: float = 0.08
    safety: SafetyConfig = SafetyConfig()


class KinematicRobot:
    """Implements :class:`~traj2action.robot.interfaces.Robot`; images are blank (mid-grey) frames."""

    def __init__(self, cfg: KinematicRobotConfig | None = None):
        self.cfg = cfg or KinematicRobotConfig()
        self.connected = False
        self.reset()

    def connect(self) -> None:
        self.connected = True

    def disconnect(self) -> None:
        self.connected = False

    def reset(self, start_position: np.ndarray | None = None, **options: Any) -> None:
        start = self.cfg.start_position if start_position is None else start_position
        self.position = np.asarray(start, dtype=np.float64).copy()
        self.quat = np.asarray(self.cfg.start_quat, dtype=np.float64).copy()
        self.gripper_width = self.cfg.max_open_width_m
        self._info: dict[str, Any] = {"success": False}

    @property
    def state(self) -> np.ndarray:
        return np.concatenate([self.position, self.quat, [self.gripper_width]]).astype(np.float32)

    def observe(self, render: bool = True) -> dict[str, Any]:
        obs: dict[str, Any] = {C.STATE: self.state, C.TRAJECTORY_STATE: self.position.astype(np.float32)}
        if render:
            s = self.cfg.image_size
            for cam in self.cfg.cameras:
                obs[f"{C.IMAGE_PREFIX}{cam}"] = np.full((s, s, 3), 128, dtype=np.uint8)
        return obs

    def send_action(self, action: np.ndarray) -> np.ndarray:
        sent, _ = clip_action(action, self.position, self.cfg.safety)
        self.position, self.quat = apply_delta(self.position, self.quat, sent[:6])
        self.gripper_width = 0.0 if sent[6] > 0 else self.cfg.max_open_width_m
        goal = self.cfg.goal_position
        if goal is not None:
            self._info = {"success": bool(np.linalg.norm(self.position - goal) <= self.cfg.goal_radius_m)}
        return sent

    @property
    def info(self) -> dict[str, Any]:
        return dict(self._info)
