"""Franka backend through ``franky`` (pip install 'traj2action[franka]').

Each action moves the Cartesian *target* (not the measured pose) by the clipped delta and is sent as an
asynchronous ``CartesianMotion`` that replaces the running one, so 30 Hz commands blend into one smooth
motion. The gripper only gets a command when the hysteresis state flips (grasp to close, move to open).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from traj2action import constants as C
from traj2action.geometry import apply_delta, quat_hemisphere

from .config import FrankaConfig
from .interfaces import Camera, RobotError, require
from .safety import SafetyConfig, clip_action


class FrankaRobot:
    """Implements :class:`~traj2action.robot.interfaces.Robot` for a Franka Panda / FR3."""

    def __init__(self, cfg: FrankaConfig, cameras: dict[str, Camera], safety: SafetyConfig):
        self.cfg, self.cameras, self.safety = cfg, dict(cameras), safety
        self._franky: Any = None
        self._closed: bool | None = None
        self.target_pos = np.zeros(3)
        self.target_quat = np.array([0.0, 0.0, 0.0, 1.0])

    def _call(self, what: str, fn, *args, **kwargs):
        """Run a franky call; its exceptions (reflexes, network, libfranka) become ``RobotError``."""
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            raise RobotError(f"franka {self.cfg.host}: {what} failed: {type(e).__name__}: {e}") from e

    def connect(self) -> None:
        franky = require("franky", "franka", "franky-control")
        self._franky = franky
        self.robot = self._call("connect", franky.Robot, self.cfg.host)
        self._call("recover_from_errors", self.robot.recover_from_errors)
        self.robot.relative_dynamics_factor = self.cfg.relative_dynamics_factor
        self.gripper = self._call("gripper connect", franky.Gripper, self.cfg.host)
        for cam in self.cameras.values():
            cam.connect()
        self._sync_target()

    def _pose(self) -> tuple[np.ndarray, np.ndarray]:
        pose = self._call("read state", lambda: self.robot.current_cartesian_state.pose.end_effector_pose)
        return np.asarray(pose.translation, dtype=np.float64), np.asarray(pose.quaternion, dtype=np.float64)

    def _sync_target(self) -> None:
        self.target_pos, self.target_quat = self._pose()

    def _move(self, pos: np.ndarray, quat: np.ndarray, asynchronous: bool) -> None:
        f = self._franky
        motion = f.CartesianMotion(f.Affine(pos.tolist(), quat.tolist()))
        self._call("move", self.robot.move, motion, asynchronous=asynchronous)

    def _set_gripper(self, close: bool) -> None:
        if self._closed is close:
            return
        c = self.cfg
        if close:
            self._call(
                "grasp",
                self.gripper.grasp_async,
                0.0,
                c.gripper_speed_m_s,
                c.gripper_force_n,
                epsilon_outer=1.0,
            )
        else:
            self._call("open", self.gripper.move_async, c.gripper_open_width_m, c.gripper_speed_m_s)
        self._closed = close

    def reset(self, start_position: np.ndarray | None = None, **options: Any) -> None:
        """Blocking move to ``start_position`` (current position if None) with the reset orientation; open."""
        pos, _ = self._pose()
        target = pos if start_position is None else np.asarray(start_position, dtype=np.float64)
        self._move(target, np.asarray(self.cfg.reset_quat, dtype=np.float64), asynchronous=False)
        self._closed = None
        self._set_gripper(False)
        self._sync_target()

    def observe(self, render: bool = True) -> dict[str, Any]:
        pos, quat = self._pose()
        quat = quat_hemisphere(quat, C.STATE_QUAT_REFERENCE)
        width = float(self._call("read gripper", lambda: self.gripper.width))
        obs: dict[str, Any] = {
            C.STATE: np.concatenate([pos, quat, [width]]).astype(np.float32),
            C.TRAJECTORY_STATE: pos.astype(np.float32),
        }
        if render:
            for name, cam in self.cameras.items():
                obs[f"{C.IMAGE_PREFIX}{name}"] = cam.read()
        return obs

    def send_action(self, action: np.ndarray) -> np.ndarray:
        sent, _ = clip_action(action, self.target_pos, self.safety)
        pos, quat = apply_delta(self.target_pos, self.target_quat, sent[:6])
        self._move(pos, quat, asynchronous=True)
        self.target_pos, self.target_quat = pos, quat
        self._set_gripper(sent[6] > 0)
        return sent

    @property
    def info(self) -> dict[str, Any]:
        return {}

    def disconnect(self) -> None:
        for cam in self.cameras.values():
            cam.disconnect()
        if self._franky is not None:
            self._call("stop", self.robot.move, self._franky.CartesianStopMotion())
