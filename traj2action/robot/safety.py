"""Safety limits applied to every action before it reaches a robot.

Small excursions are clipped (workspace box, per-step translation and rotation); actions that can only
come from a broken policy or broken normalisation (NaN, inf, steps far beyond the limits, gripper
commands outside [-1, 1]) stop the robot instead, because clipping them would hide the fault.
"""

from __future__ import annotations

import numpy as np

from traj2action import constants as C
from traj2action.config import frozen


class SafetyStop(RuntimeError):
    """An action was rejected as unsafe; the control loop holds the robot and ends the episode."""


@frozen
class SafetyConfig:
    workspace_low: tuple[float, float, float] = (0.2, -0.5, 0.0)  # m, robot base frame
    workspace_high: tuple[float, float, float] = (0.85, 0.5, 0.7)
    max_translation_m: float = 0.02  # per step: clipped to this norm
    max_rotation_rad: float = 0.1  # per step: axis-angle clipped to this angle
    stop_translation_m: float = 0.1  # per step: beyond this the action is rejected
    stop_rotation_rad: float = 0.5
    gripper_tolerance: float = 0.05  # a sent |gripper| above 1 + tolerance is rejected
    # The policy's own gripper command, before the hysteresis maps it to +-1: flow-matching samples of a +-1
    # target overshoot (measured on trained sim policies: |g| > 1.05 in 3-26% of steps, up to 2.4), so only
    # a command beyond this is unsafe (a 50 or a -1e6 means the policy is broken, not that it wants "close").
    max_gripper_command: float = 3.0


def check_action(action: np.ndarray, cfg: SafetyConfig, policy_command: bool = False) -> np.ndarray:
    """(7,) float64 copy of ``action``; raises ``SafetyStop`` naming the problem. ``policy_command``: the
    policy's raw output, whose gripper may overshoot +-1 up to ``max_gripper_command``."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (C.ACTION_DIM,):
        raise SafetyStop(f"action must have shape ({C.ACTION_DIM},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SafetyStop(f"action contains NaN or inf: {a.tolist()}")
    if np.linalg.norm(a[:3]) > cfg.stop_translation_m:
        raise SafetyStop(
            f"translation step {np.linalg.norm(a[:3]):.4f} m exceeds stop_translation_m={cfg.stop_translation_m}"
        )
    if np.linalg.norm(a[3:6]) > cfg.stop_rotation_rad:
        raise SafetyStop(
            f"rotation step {np.linalg.norm(a[3:6]):.4f} rad exceeds stop_rotation_rad={cfg.stop_rotation_rad}"
        )
    limit = cfg.max_gripper_command if policy_command else 1.0 + cfg.gripper_tolerance
    if abs(a[6]) > limit:
        raise SafetyStop(f"gripper command {a[6]:.3f} is outside [-{limit:g}, {limit:g}]")
    return a.copy()


def _clip_norm(v: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    """``v`` scaled down to norm ``limit`` if longer, and whether it was."""
    n = float(np.linalg.norm(v))
    return (v * (limit / n), True) if n > limit else (v, False)


def clip_action(
    action: np.ndarray, position: np.ndarray, cfg: SafetyConfig
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Clip a checked (7,) action taken from EE ``position`` (3,); returns it and the limits that acted.

    The workspace box acts first, then the per-step norms, so a robot that starts outside the box is
    brought back in at most ``max_translation_m`` per step.
    """
    a = check_action(action, cfg)
    hit: list[str] = []
    pos = np.asarray(position, dtype=np.float64)
    target = np.clip(pos + a[:3], cfg.workspace_low, cfg.workspace_high)
    dpos = target - pos
    if not np.allclose(dpos, a[:3]):
        hit.append("workspace")
    a[:3], hit_translation = _clip_norm(dpos, cfg.max_translation_m)
    a[3:6], hit_rotation = _clip_norm(a[3:6], cfg.max_rotation_rad)
    hit += ["translation"] * hit_translation + ["rotation"] * hit_rotation
    if abs(a[6]) > 1.0:
        hit.append("gripper")
        a[6] = np.clip(a[6], -1.0, 1.0)
    return a, tuple(hit)
