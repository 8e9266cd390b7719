"""Simulation backends: the MuJoCo Panda as a :class:`Robot`, the scripted sim operator as a teleoperation
device, and the simulated human rig (static cameras + hand camera) for human sessions.

The env is built with ``render=False`` and renders only when ``observe(render=True)`` asks, so the
control loop pays for images once per predicted chunk, not once per step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from traj2action import constants as C

from .config import SimRobotConfig
from .gripper import OPEN
from .interfaces import DISCARD, START, SUCCESS, RobotError, TeleopCommand
from .safety import SafetyConfig, clip_action

HUMAN_STATIC_CAMERAS = ("left", "side_left", "side_right")


class SimRobot:
    """The simulated Franka. ``reset(seed=, config_index=, start_position=)``; ``env`` is the SimEnv."""

    def __init__(self, cfg: SimRobotConfig, safety: SafetyConfig | None = None, env: Any = None):
        self.cfg = cfg
        self.safety = safety or SafetyConfig()
        self.env = env
        self._obs: dict[str, Any] | None = None
        self._info: dict[str, Any] = {}

    def connect(self) -> None:
        if self.env is None:
            from traj2action.sim import make_env

            self.env = make_env(
                self.cfg.task, "robot", self.cfg.image_size, self.cfg.control_hz, render=False
            )

    def reset(self, start_position: np.ndarray | None = None, **options: Any) -> None:
        """New episode (``seed``, ``config_index``, other env options); then, if given, servo the end
        effector to ``start_position`` (unrecorded steps, same safety limits)."""
        seed = options.pop("seed", None)
        obs, info = self.env.reset(seed=seed, options=options or None)
        self._obs, self._info = obs, {**info, "terminated": False, "truncated": False}
        if start_position is None:
            return
        goal = np.asarray(start_position, dtype=np.float64)
        for _ in range(self.cfg.reset_steps):
            err = goal - self._obs[C.STATE][:3]
            if np.linalg.norm(err) < 0.003:
                break
            step = err * min(1.0, self.safety.max_translation_m / max(np.linalg.norm(err), 1e-9))
            self.send_action(np.array([*step, 0, 0, 0, OPEN]))
        self._info = {**self._info, "success": False, "terminated": False, "truncated": False}

    def observe(self, render: bool = True) -> dict[str, Any]:
        if self._obs is None:
            raise RobotError("simulation: observe() before reset()")
        obs = self.env.observe(render=True) if render else dict(self._obs)
        obs[C.TASK] = self._info.get("task", "")
        return obs

    def send_action(self, action: np.ndarray) -> np.ndarray:
        if self._obs is None:
            raise RobotError("simulation: send_action() before reset()")
        sent, _ = clip_action(action, self._obs[C.STATE][:3], self.safety)
        obs, _, terminated, truncated, info = self.env.step(sent)
        self._obs = obs
        self._info = {**info, "terminated": bool(terminated), "truncated": bool(truncated)}
        return sent

    @property
    def info(self) -> dict[str, Any]:
        return dict(self._info)

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()


class SimOperator:
    """The simulation's scripted operator as a teleoperation device (``--device scripted``).

    Per episode: START, then the expert's velocity commands until the task succeeds (SUCCESS) or the
    expert runs out of plan or ``max_steps`` pass (DISCARD). Re-arms itself after each reset.
    """

    def __init__(self, robot: SimRobot, seed: int = 0, max_steps: int = 900):
        self.robot, self.max_steps = robot, max_steps
        self.rng = np.random.default_rng(seed)
        self._expert = None
        self._steps = 0

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def read(self) -> TeleopCommand:
        from traj2action.sim.experts import make_expert

        dt = 1.0 / self.robot.cfg.control_hz
        still = np.zeros(6)
        if self._expert is None or self._expert.env.config is not self.robot.env.config:
            self._expert, self._steps = make_expert(self.robot.env, self.rng), 0
            return TeleopCommand(still, OPEN, frozenset({START}))
        if self.robot.info.get("success"):
            self._expert = None
            return TeleopCommand(still, None, frozenset({SUCCESS}))
        self._steps += 1
        if self._expert.done or self._steps > self.max_steps or self.robot.info.get("failed"):
            self._expert = None
            return TeleopCommand(still, None, frozenset({DISCARD}))
        a = self._expert.act()
        return TeleopCommand(a[:6] / dt, float(a[6]))


class SimHumanRig:
    """The simulated human setup: static cameras + the hand camera, the hand driven by the sim's human
    demonstrator. ``frames()`` gives one synchronised set per control step."""

    def __init__(
        self, task: str, image_size: int = 96, fps: float = 30.0, static_cameras=HUMAN_STATIC_CAMERAS
    ):
        from traj2action.sim import make_env

        self.static_cameras = tuple(static_cameras)
        self.cameras = (*self.static_cameras, "ego")
        self.env = make_env(task, "human", image_size, fps, render=False)
        self.fps = fps

    def reset(self, seed: int) -> None:
        from traj2action.sim.experts import make_expert

        self.env.reset(seed=seed)
        self.expert = make_expert(self.env, np.random.default_rng(seed))

    @property
    def task_text(self) -> str:
        return self.env.task_text

    def step(self) -> tuple[dict[str, np.ndarray], dict[str, Any], bool, bool]:
        """(camera -> image, ground truth of this frame, done, success) after one demonstrator step."""
        _, _, terminated, truncated, info = self.env.step(self.expert.act())
        obs = self.env.observe(render=True, cameras=self.cameras)
        frames = {c: obs[f"{C.IMAGE_PREFIX}{c}"] for c in self.cameras}
        truth = {"endpoint": obs[C.TRAJECTORY_STATE], "keypoints_3d": obs[C.HAND_KEYPOINTS_3D]}
        success = bool(info.get("success"))
        return frames, truth, bool(terminated or truncated or success or self.expert.done), success

    def calibration(self) -> dict[str, Any]:
        """The static cameras as calibration-file cameras (exact intrinsics and poses of the simulation)."""
        from traj2action.calib.camera import Camera

        params = self.env.camera_parameters()
        return {
            name: Camera(
                name=name,
                image_size=(params[name]["width"], params[name]["height"]),
                K=np.asarray(params[name]["K"]),
                dist=np.zeros(5),
                T_world_camera=np.asarray(params[name]["world_from_camera"]),
            )
            for name in self.static_cameras
        }

    def close(self) -> None:
        self.env.close()
