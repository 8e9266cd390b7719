"""Build the robot and teleoperation device a :class:`~traj2action.robot.config.DeviceConfig` names."""

from __future__ import annotations

import dataclasses

from .config import DeviceConfig
from .interfaces import Robot, TeleopDevice


def make_robot(cfg: DeviceConfig, task: str | None = None) -> Robot:
    """``task`` overrides the simulated task of ``cfg.sim``."""
    if cfg.robot == "sim":
        from .sim import SimRobot

        sim = cfg.sim if task is None else dataclasses.replace(cfg.sim, task=task)
        return SimRobot(sim, cfg.safety)
    if cfg.robot == "kinematic":
        from .kinematic import KinematicRobot, KinematicRobotConfig

        return KinematicRobot(KinematicRobotConfig(image_size=cfg.image_size, safety=cfg.safety))
    if cfg.robot == "franka":
        from .cameras import make_camera
        from .franka import FrankaRobot

        return FrankaRobot(cfg.franka, {c.name: make_camera(c) for c in cfg.cameras}, cfg.safety)
    raise ValueError(f"unknown robot {cfg.robot!r}; known: sim, kinematic, franka")


def make_teleop(cfg: DeviceConfig, robot: Robot, seed: int = 0) -> TeleopDevice:
    """The SpaceMouse (with terminal keys), or the simulation's scripted operator."""
    if cfg.teleop == "spacemouse":
        from .teleop import SpaceMouse, TerminalKeys

        return SpaceMouse(cfg.spacemouse, TerminalKeys())
    if cfg.teleop == "scripted":
        from .sim import SimOperator, SimRobot

        if not isinstance(robot, SimRobot):
            raise ValueError("the scripted device drives the simulation only; use teleop 'spacemouse'")
        return SimOperator(robot, seed=seed)
    raise ValueError(f"unknown teleop device {cfg.teleop!r}; known: spacemouse, scripted")
