"""The simulated human: a kinematic right hand with the 21 MANO-order keypoints, pinching with thumb and index.

Keypoint order (MANO joints, then the five tips appended thumb, index, middle, ring, pinky):
0 wrist, 1-3 index MCP/PIP/DIP, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb CMC/MCP/IP,
16 thumb tip, 17 index tip, 18 middle tip, 19 ring tip, 20 pinky tip. The endpoint (docs/hand.md) is the
midpoint of 16 and 17, and it is the origin of the hand's control frame, open or pinched.

Each finger is a quadratic Bezier curve from its base to its tip, with the joints at fixed fractions of
the curve; the aperture blends the index and thumb tips between an open and a pinched placement. Bones
are rendered as capsules on mocap bodies (no collisions); a pinched object follows the hand kinematically.
"""

from __future__ import annotations

import mujoco
import numpy as np

from traj2action.constants import INDEX_TIP, THUMB_TIP
from traj2action.constants import NUM_HAND_KEYPOINTS as NUM_KEYPOINTS
from traj2action.geometry import (
    axis_angle_to_matrix,
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
)
from traj2action.sim.panda import gripper_hysteresis
from traj2action.sim.scene import CAMERA_FOVY, _fmt, lookat_xyaxes

# Finger chains as keypoint indices base -> tip (wrist excluded).
CHAINS = {
    "index": (1, 2, 3, 17),
    "middle": (4, 5, 6, 18),
    "pinky": (7, 8, 9, 20),
    "ring": (10, 11, 12, 19),
    "thumb": (13, 14, 15, 16),
}
BONES = tuple((0, c[0]) for c in CHAINS.values()) + tuple(
    (c[i], c[i + 1]) for c in CHAINS.values() for i in range(3)
)
# Hand control frame: x forward (towards the fingers), y towards the thumb, z out of the back of the hand.
WRIST = np.array([-0.15, 0.012, 0.065])
BASES = {
    "index": np.array([-0.06, 0.0, 0.052]),
    "middle": np.array([-0.062, -0.02, 0.055]),
    "ring": np.array([-0.068, -0.038, 0.052]),
    "pinky": np.array([-0.078, -0.054, 0.047]),
    "thumb": np.array([-0.125, 0.032, 0.032]),
}
CURLED_TIPS = {
    "middle": np.array([-0.035, -0.022, 0.0]),
    "ring": np.array([-0.045, -0.04, 0.004]),
    "pinky": np.array([-0.058, -0.056, 0.01]),
}
BULGE = {
    "index": np.array([0.02, 0.0, 0.02]),
    "middle": np.array([0.03, 0.0, 0.02]),
    "ring": np.array([0.03, 0.0, 0.02]),
    "pinky": np.array([0.025, 0.0, 0.02]),
    "thumb": np.array([0.02, 0.03, -0.01]),
}
OPEN_TIPS = {"index": np.array([0.002, -0.006, 0.04]), "thumb": np.array([-0.002, 0.006, -0.04])}
PINCH_TIPS = {"index": np.array([0.0, -0.003, 0.007]), "thumb": np.array([0.0, 0.003, -0.007])}
BONE_A, BONE_B = (np.array(ends) for ends in zip(*BONES, strict=True))
JOINT_FRACTIONS = (0.0, 0.45, 0.75, 1.0)
BONE_RADIUS = 0.0085
EGO_POS = np.array([-0.08, 0.0, 0.115])  # back of the hand, behind the knuckles
EGO_TARGET = np.array([0.12, 0.0, -0.1])
PINCH_SPEED = 6.0  # aperture units per second (a pinch takes ~0.17 s)


def keypoints_local(aperture: float) -> np.ndarray:
    """(21, 3) keypoints in the hand control frame; aperture 1 = open, 0 = pinched."""
    a = float(np.clip(aperture, 0.0, 1.0))
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[0] = WRIST
    for name, chain in CHAINS.items():
        base = BASES[name]
        tip = a * OPEN_TIPS[name] + (1 - a) * PINCH_TIPS[name] if name in OPEN_TIPS else CURLED_TIPS[name]
        ctrl = 0.5 * (base + tip) + BULGE[name]
        for idx, s in zip(chain, JOINT_FRACTIONS, strict=True):
            kp[idx] = (1 - s) ** 2 * base + 2 * (1 - s) * s * ctrl + s**2 * tip
    return kp


def keypoints_world(pos: np.ndarray, quat: np.ndarray, aperture: float) -> np.ndarray:
    """(21, 3) world keypoints for a hand whose endpoint is at ``pos`` with orientation ``quat`` (xyzw)."""
    return keypoints_local(aperture) @ quat_to_matrix(quat).T + pos


def hand_xml() -> str:
    """Mocap bodies: one capsule per bone, a palm, and the ego camera on the back of the hand."""
    skin = "0.87 0.69 0.58 1"
    bones = "\n".join(
        f'<body name="bone{i}" mocap="true"><geom type="capsule" size="{BONE_RADIUS} 0.02" rgba="{skin}"'
        ' contype="0" conaffinity="0"/></body>'
        for i in range(len(BONES))
    )
    xyaxes = lookat_xyaxes(EGO_POS, EGO_TARGET, up=(1.0, 0.0, 0.0))
    return f"""
<mujoco>
  <worldbody>
    {bones}
    <body name="hand_frame" mocap="true">
      <geom type="ellipsoid" size="0.05 0.04 0.014" pos="-0.1 -0.02 0.052" quat="0.996 0 -0.087 0"
            rgba="{skin}" contype="0" conaffinity="0"/>
      <camera name="ego" pos="{_fmt(EGO_POS)}" xyaxes="{_fmt(xyaxes)}" fovy="{CAMERA_FOVY}"/>
    </body>
  </worldbody>
</mujoco>
"""


def _bone_poses(kp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsule centres (B, 3), wxyz quaternions turning z onto each bone (B, 4), half lengths (B,)."""
    a, b = kp[BONE_A], kp[BONE_B]
    d = b - a
    length = np.linalg.norm(d, axis=-1)
    z = d / np.maximum(length, 1e-9)[:, None]
    # Shortest arc from (0, 0, 1) to z: axis z_hat x z, w = 1 + z_z; antiparallel bones turn about x.
    quat = np.stack([1.0 + z[:, 2], -z[:, 1], z[:, 0], np.zeros(len(z))], axis=-1)
    flipped = quat[:, 0] < 1e-9
    quat[flipped] = (0.0, 1.0, 0.0, 0.0)
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return 0.5 * (a + b), quat, 0.5 * length


class Hand:
    """The kinematic hand agent: endpoint pose, aperture, pinch hysteresis and a kinematic attachment."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData):
        self.model, self.data = model, data
        self.bone_mocap = np.array([model.body(f"bone{i}").mocapid[0] for i in range(len(BONES))])
        self.bone_geom = np.array(
            [np.flatnonzero(model.geom_bodyid == model.body(f"bone{i}").id)[0] for i in range(len(BONES))]
        )
        self.frame_mocap = model.body("hand_frame").mocapid[0]
        self.pos = np.zeros(3)
        self.quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.aperture = 1.0
        self.closed = False
        self.attached: tuple[int, np.ndarray, np.ndarray] | None = None  # (qpos address, rel pos, rel quat)
        self.attached_dof = 0

    def set_pose(self, pos: np.ndarray, quat: np.ndarray, bones: bool = True) -> None:
        """Move the hand; ``bones=False`` skips the (collision-free) bone capsules between renders."""
        self.pos, self.quat = np.asarray(pos, dtype=np.float64).copy(), np.asarray(quat, dtype=np.float64)
        self.quat = self.quat / np.linalg.norm(self.quat)
        self.sync(bones)

    def keypoints(self) -> np.ndarray:
        return keypoints_world(self.pos, self.quat, self.aperture)

    def state(self) -> np.ndarray:
        """(8,) [endpoint xyz, hand quat xyzw, thumb-index tip distance m]."""
        kp = self.keypoints()
        width = np.linalg.norm(kp[THUMB_TIP] - kp[INDEX_TIP])
        return np.concatenate([self.pos, self.quat, [width]]).astype(np.float32)

    def sync(self, bones: bool = True) -> None:
        """Move the mocap bodies (and an attached object) to the current hand pose."""
        if bones:
            centre, quat_wxyz, half = _bone_poses(self.keypoints())
            self.data.mocap_pos[self.bone_mocap] = centre
            self.data.mocap_quat[self.bone_mocap] = quat_wxyz
            self.model.geom_size[self.bone_geom, 1] = np.maximum(half - BONE_RADIUS * 0.5, 1e-4)
        x, y, z, w = self.quat
        self.data.mocap_pos[self.frame_mocap] = self.pos
        self.data.mocap_quat[self.frame_mocap] = (w, x, y, z)
        if self.attached is not None:
            adr, rel_pos, rel_quat = self.attached
            self.data.qpos[adr : adr + 3] = self.pos + quat_to_matrix(self.quat) @ rel_pos
            q = quat_multiply(self.quat, rel_quat)
            self.data.qpos[adr + 3 : adr + 7] = (q[3], q[0], q[1], q[2])

    def attach(self, qpos_adr: int, dof_adr: int) -> None:
        """Hold a free body kinematically at its current offset from the endpoint."""
        obj_pos = self.data.qpos[qpos_adr : qpos_adr + 3].copy()
        w, x, y, z = self.data.qpos[qpos_adr + 3 : qpos_adr + 7]
        rot = quat_to_matrix(self.quat)
        rel_pos = rot.T @ (obj_pos - self.pos)
        inv = np.array([-self.quat[0], -self.quat[1], -self.quat[2], self.quat[3]])
        self.attached = (qpos_adr, rel_pos, quat_multiply(inv, np.array([x, y, z, w])))
        self.attached_dof = dof_adr

    def release(self) -> None:
        self.attached = None

    def zero_attached_velocity(self) -> None:
        if self.attached is not None:
            self.data.qvel[self.attached_dof : self.attached_dof + 6] = 0.0

    def command(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target pose (pos, quat) after a (7,) action; updates the pinch state by hysteresis."""
        self.closed = gripper_hysteresis(float(action[6]), self.closed)
        target_pos = self.pos + np.asarray(action[:3], dtype=np.float64)
        target_quat = matrix_to_quat(
            axis_angle_to_matrix(np.asarray(action[3:6])) @ quat_to_matrix(self.quat)
        )
        return target_pos, target_quat

    def advance_aperture(self, dt: float) -> None:
        goal = 0.0 if self.closed else 1.0
        step = PINCH_SPEED * dt
        self.aperture = float(np.clip(goal, self.aperture - step, self.aperture + step))
