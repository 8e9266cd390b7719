"""Device configuration: which robot, cameras and teleoperation device, with their settings.

Serials, hosts, intrinsics, the calibration file and the workspace live in a JSON or TOML file (never in
code); ``load_device_config(path)`` reads it into these frozen dataclasses, naming the file and the
field on any error. Example files: ``traj2action/robot/configs/``.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Literal

from traj2action import constants as C
from traj2action.config import ConfigError, from_dict, frozen

from .safety import SafetyConfig

CONFIG_DIR = Path(__file__).parent / "configs"


@frozen
class CameraConfig:
    name: str  # dataset camera name: "left", "ego", or a static view of a human session
    backend: Literal["opencv", "realsense"] = "opencv"
    device: str = "0"  # OpenCV: index or path (/dev/video2); RealSense: unused
    serial: str | None = None  # RealSense serial number (None: the first device found)
    width: int = 640
    height: int = 480
    fps: int = 30
    timeout_s: float = 0.5  # no new frame for this long -> CameraError


@frozen
class FrankaConfig:
    host: str = "172.16.0.2"  # FCI address of the control box
    relative_dynamics_factor: float = 0.1  # fraction of the maximum velocity / acceleration / jerk
    gripper_speed_m_s: float = 0.08
    gripper_force_n: float = 20.0
    gripper_open_width_m: float = 0.08
    reset_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # xyzw, gripper pointing down


@frozen
class SimRobotConfig:
    task: str = "pwb"
    image_size: int = 96
    control_hz: float = 30.0
    reset_steps: int = 90  # at most this many actions to reach a randomised start pose


@frozen
class SpaceMouseConfig:
    device: str | None = None  # pyspacemouse device name (None: the first found)
    max_linear_m_s: float = 0.15  # full deflection
    max_angular_rad_s: float = 0.6
    deadzone: float = 0.05  # |axis| below this reads as 0
    axis_order: tuple[int, int, int, int, int, int] = (
        0,
        1,
        2,
        3,
        4,
        5,
    )  # device x y z roll pitch yaw -> robot
    axis_sign: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    gripper_button: int = 0  # press toggles open / closed


@frozen
class DeviceConfig:
    robot: Literal["sim", "franka", "kinematic"] = "sim"
    sim: SimRobotConfig = SimRobotConfig()
    franka: FrankaConfig = FrankaConfig()
    cameras: tuple[CameraConfig, ...] = ()  # real robots: one per dataset camera (left, ego)
    teleop: Literal["spacemouse", "scripted"] = "scripted"
    spacemouse: SpaceMouseConfig = SpaceMouseConfig()
    safety: SafetyConfig = SafetyConfig()
    control_hz: float = 30.0
    image_size: int = 96  # images stored in datasets / sent to the policy (resized with padding)
    # Start poses are drawn uniformly from this box (EE position, robot base frame).
    start_low: tuple[float, float, float] = (0.45, -0.1, 0.25)
    start_high: tuple[float, float, float] = (0.55, 0.1, 0.35)
    calibration: str | None = None  # camera calibration file (docs/hand.md), for human sessions


def load_device_config(path: str | Path) -> DeviceConfig:
    """Read a device config (``.json`` or ``.toml``); errors name the file and the bad field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"device config {path} not found (examples: {CONFIG_DIR})")
    text = path.read_text()
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {e}") from e
    try:
        cfg = from_dict(DeviceConfig, data)
    except (ConfigError, TypeError) as e:
        raise ConfigError(f"{path}: {e}") from e
    names = [c.name for c in cfg.cameras]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: cameras: duplicate names {names}")
    if cfg.robot == "franka" and not set(C.CAMERAS) <= set(names):
        raise ConfigError(
            f"{path}: cameras: a franka setup needs cameras named {list(C.CAMERAS)}, got {names}"
        )
    return cfg
