"""The simulated Panda: differential-IK Cartesian velocity control of the TCP and a hysteresis gripper.

An action ``(dpos (3), drot axis-angle (3), gripper)`` asks the TCP to move the measured pose by that delta
within one control period. At every physics step the servo commands the twist that closes the remaining
error in the remaining time; damped least squares maps it to joint velocities (with a null-space pull
towards the home posture), which the joints' velocity servos track while gravity compensation holds the
arm, the way a Franka's Cartesian velocity interface behaves. The achieved delta is therefore the
commanded one, so a recorded action ``pose_delta(EE_t, EE_t+1)`` replays its demonstration.
"""

from __future__ import annotations

import mujoco
import numpy as np

from traj2action.constants import GRIPPER_CLOSE_ABOVE, GRIPPER_OPEN_BELOW, STATE_QUAT_REFERENCE
from traj2action.geometry import (
    apply_delta,
    matrix_to_axis_angle,
    matrix_to_quat,
    quat_hemisphere,
    quat_to_matrix,
)

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
HOME_QPOS = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])
FINGER_OPEN = 0.04  # m per finger
TCP_SITE = "tcp"
DLS_DAMPING = 1e-3
NULLSPACE_GAIN = 1.0  # 1/s towards HOME_QPOS
MAX_JOINT_SPEED = 2.0  # rad/s
# Franka hand TCP orientation with the fingers closing along world x and pointing down.
DOWN_QUAT = matrix_to_quat(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))


def gripper_hysteresis(command: float, closed: bool) -> bool:
    """docs/architecture.md: close above +0.95, open below -0.95, otherwise keep the current state."""
    if command > GRIPPER_CLOSE_ABOVE:
        return True
    if command < GRIPPER_OPEN_BELOW:
        return False
    return closed


class Panda:
    """Index bookkeeping and control for the Panda inside a scene model."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        self.qpos_idx = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dof_idx = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.finger_qpos = np.array([model.joint(j).qposadr[0] for j in FINGER_JOINTS])
        self.arm_act = np.array([model.actuator(f"act_{j}").id for j in ARM_JOINTS])
        self.finger_act = np.array([model.actuator(f"act_finger{i}").id for i in (1, 2)])
        self.site = model.site(TCP_SITE).id
        self.lower = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 0]
        self.upper = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS], 1]
        self.finger_geoms = frozenset(
            int(g) for b in ("left_finger", "right_finger") for g in _body_geoms(model, model.body(b).id)
        )
        self.closed = False
        self._target: tuple[np.ndarray, np.ndarray] | None = None  # (position, rotation matrix) to reach
        self._remaining = 0.0  # s left of the current control period
        self._map: tuple[np.ndarray, np.ndarray] | None = None  # DLS (pinv, null-space term) of the period
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    # -- state ---------------------------------------------------------------------------------------
    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and xyzw quaternion (4,) in the world frame."""
        pos = self.data.site_xpos[self.site].copy()
        return pos, matrix_to_quat(self.data.site_xmat[self.site].reshape(3, 3))

    def gripper_width(self) -> float:
        return float(self.data.qpos[self.finger_qpos].sum())

    def state(self) -> np.ndarray:
        """(8,) [xyz, quat xyzw, gripper width m]."""
        pos, quat = self.tcp_pose()
        quat = quat_hemisphere(quat, STATE_QUAT_REFERENCE)
        return np.concatenate([pos, quat, [self.gripper_width()]]).astype(np.float32)

    # -- kinematics ----------------------------------------------------------------------------------
    def _jacobian(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
        return np.concatenate([self._jacp[:, self.dof_idx], self._jacr[:, self.dof_idx]])  # (6, 7)

    def _dls_map(self, null_gain: float = NULLSPACE_GAIN) -> tuple[np.ndarray, np.ndarray]:
        """Damped least squares at the current posture: ``qdot = pinv @ twist + null`` maps a TCP twist
        (6,) [v, w] to joint velocities (7,), with a null-space pull to home."""
        jac = self._jacobian()
        pinv = jac.T @ np.linalg.inv(jac @ jac.T + DLS_DAMPING * np.eye(6))  # (7, 6)
        q = self.data.qpos[self.qpos_idx]
        return pinv, (np.eye(7) - pinv @ jac) @ (null_gain * (HOME_QPOS - q))

    def _dls(self, twist: np.ndarray, null_gain: float = NULLSPACE_GAIN) -> np.ndarray:
        pinv, null = self._dls_map(null_gain)
        return pinv @ twist + null

    def solve_ik(self, pos: np.ndarray, quat: np.ndarray, iters: int = 200) -> None:
        """Place the arm kinematically at a TCP pose (used at reset); raises if it cannot be reached."""
        self.data.qpos[self.qpos_idx] = HOME_QPOS
        target_rot = quat_to_matrix(quat)
        for _ in range(iters):
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)
            err = _pose_error(self.data, self.site, pos, target_rot)
            if np.linalg.norm(err) < 1e-4:
                break
            q = self.data.qpos[self.qpos_idx] + self._dls(err, null_gain=0.0)
            self.data.qpos[self.qpos_idx] = np.clip(q, self.lower, self.upper)
        else:
            raise ValueError(f"IK did not reach TCP pose {np.round(pos, 3).tolist()} (error {err.round(4)})")
        self.data.qvel[self.dof_idx] = 0.0

    # -- control -------------------------------------------------------------------------------------
    def set_gripper(self, closed: bool) -> None:
        self.closed = closed
        self.data.ctrl[self.finger_act] = 0.0 if closed else FINGER_OPEN

    def apply(self, action: np.ndarray, dt: float) -> None:
        """Start one control period of length ``dt``: the TCP is to move by the action's delta from the
        pose measured now. :meth:`servo` steers towards that target at every physics step, so the achieved
        delta equals the commanded one (~0.03 mm median error) and replaying recorded deltas replays the
        motion; a servo that only set the twist once per period lagged ~3% behind every command."""
        pos, quat = self.tcp_pose()
        target_pos, target_quat = apply_delta(pos, quat, np.asarray(action[:6], dtype=np.float64))
        self._target = (target_pos, quat_to_matrix(target_quat))
        self._remaining = dt
        self._map = self._dls_map()  # the Jacobian barely changes within one period
        self.set_gripper(gripper_hysteresis(float(action[6]), self.closed))

    def servo(self, h: float) -> None:
        """Joint velocity commands for the next physics step of length ``h``: the twist that closes the
        pose error left in the time left of the period."""
        if self._target is None:
            return
        mujoco.mj_kinematics(self.model, self.data)  # the pose of the current qpos, not the last step's
        err = _pose_error(self.data, self.site, *self._target)
        horizon = max(self._remaining, h)
        pinv, null = self._map
        qdot = pinv @ (err / horizon) + null
        q = self.data.qpos[self.qpos_idx]
        # Do not drive into the joint limits: stop any velocity that would cross them within the horizon.
        qdot = np.where((q + qdot * horizon > self.upper) & (qdot > 0), (self.upper - q) / horizon, qdot)
        qdot = np.where((q + qdot * horizon < self.lower) & (qdot < 0), (self.lower - q) / horizon, qdot)
        self.data.ctrl[self.arm_act] = np.clip(qdot, -MAX_JOINT_SPEED, MAX_JOINT_SPEED)
        self._remaining -= h

    def hold(self) -> None:
        self._target = None
        self.data.ctrl[self.arm_act] = 0.0


def _pose_error(data: mujoco.MjData, site: int, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """6-D error [target - current position, axis-angle of R_target R_current^T]."""
    cur = data.site_xmat[site].reshape(3, 3)
    return np.concatenate([pos - data.site_xpos[site], matrix_to_axis_angle(rot @ cur.T)])


def _body_geoms(model: mujoco.MjModel, body: int) -> np.ndarray:
    return np.flatnonzero(model.geom_bodyid == body)
