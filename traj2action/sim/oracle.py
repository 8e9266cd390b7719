"""The robot operator's plan from the scene as it is now: the ground-truth trajectory chunk of closed loop.

A trajectory expert is trained to predict the endpoint path the scripted robot operator would take from the
current frame (``H`` future positions at the robot trajectory's fps). In closed loop the policy leaves the
demonstrations' states, so no recorded chunk exists; :class:`OraclePlanner` makes one by copying the
scene into a private env (:meth:`SimEnv.copy_state`), resuming a noise-free operator at the phase the
scene shows (:meth:`ScriptedExpert.resume`), and rolling it out at the demonstrations' recording rate.
Feeding it to the action expert in place of its own plan (``traj2action eval --plan oracle``) tells a
plan that is wrong from an action expert that does not follow a right one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from traj2action.constants import STATE
from traj2action.sim.env import SimEnv
from traj2action.sim.experts import ROBOT_PROFILE, ScriptedExpert

ORACLE_PROFILE = replace(ROBOT_PROFILE, noise=0.0)  # the operator's mean path: no teleoperation noise
RECORD_HZ = 30  # the rate simulated demonstrations are recorded at (sim collect --fps)


class OraclePlanner:
    """``plan(env) -> (horizon, 3)`` endpoint positions, world frame, at ``1/fps`` s apart from the next
    one on, as the loader builds a robot row's trajectory chunk (holding the last position once the
    operator is done or the episode ends). One-pick tasks (PWB, PTT) only: :meth:`ScriptedExpert.resume`."""

    def __init__(self, task: str, horizon: int, fps: float, record_hz: int = RECORD_HZ):
        stride = record_hz / fps
        if horizon < 1 or stride < 1 or abs(stride - round(stride)) > 1e-9:
            raise ValueError(
                f"an oracle plan needs horizon >= 1 and a trajectory fps dividing {record_hz}; got "
                f"horizon {horizon}, fps {fps:g}"
            )
        self.horizon, self.stride = int(horizon), round(stride)
        self.env = SimEnv(task, "robot", image_size=8, control_hz=record_hz, render=False)

    def plan(self, env: SimEnv) -> np.ndarray:
        """(horizon, 3) float32: the operator's endpoint path from ``env``'s current state (left as it is)."""
        if env.config is None:
            raise RuntimeError("call reset() on the env before asking for its oracle plan")
        shadow = self.env
        shadow.copy_state(env)
        expert = ScriptedExpert(shadow, ORACLE_PROFILE, np.random.default_rng(0))
        expert.resume(holding=env.holding(env.task.plan(env.config)[0].obj))
        pos = shadow.agent.state()[:3]
        ended = False
        points = []
        for _ in range(self.horizon * self.stride):
            if not (ended or expert.done):
                obs, _, terminated, truncated, _ = shadow.step(expert.act())
                pos, ended = obs[STATE][:3], terminated or truncated
            points.append(pos)
        return np.asarray(points[self.stride - 1 :: self.stride], dtype=np.float32)

    def close(self) -> None:
        self.env.close()
