"""Generated episodes with plausible kinematics, for tests, benchmarks and smoke runs (no simulator).

A robot episode follows a smooth end-effector path; its actions are the exact ``pose_delta`` between
consecutive states (so resampling can be checked), and the gripper closes halfway. A human episode has
the same kind of path as its trajectory state. Images are cheap coloured patterns that move with the
endpoint, so video compression and decoding behave like real footage at small sizes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from traj2action import constants as C
from traj2action.geometry import axis_angle_to_quat, pose_delta, quat_multiply

from .features import human_features, robot_features
from .writer import DatasetWriter

TASK_TEXT = {
    "pwb": "pick up the water bottle",
    "ptt": "put the tomato in the basket",
    "srp": "stack the red block on the platform",
    "spc": "sort the pens into the cup",
}


def synthetic_episode(
    rng: np.random.Generator, length: int, embodiment: str = "robot"
) -> dict[str, np.ndarray]:
    """Per-frame arrays of one episode: state (L, 8), trajectory_state (L, 3), action (L, 7) (robot)."""
    t = np.linspace(0, 1, length)[:, None]
    p0 = rng.uniform([0.3, -0.2, 0.1], [0.6, 0.2, 0.4])
    p1 = rng.uniform([0.3, -0.2, 0.05], [0.6, 0.2, 0.3])
    pos = p0 + (p1 - p0) * (3 * t**2 - 2 * t**3) + 0.02 * np.sin(2 * np.pi * t * rng.uniform(1, 3))
    out = {C.TRAJECTORY_STATE: pos.astype(np.float32)}
    if embodiment == "robot":
        q0 = np.array([1.0, 0.0, 0.0, 0.0])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rot = axis_angle_to_quat(axis * 0.5 * t)  # (L, 4)
        quat = quat_multiply(rot, q0)
        width = np.where(t[:, 0] < 0.5, 0.08, 0.02)
        state = np.concatenate([pos, quat, width[:, None]], axis=1)
        action = np.zeros((length, 7))
        action[:-1, :6] = pose_delta(pos[:-1], quat[:-1], pos[1:], quat[1:])
        action[:, 6] = np.where(t[:, 0] < 0.45, -1.0, 1.0)
        out[C.STATE] = state.astype(np.float32)
        out[C.ACTION] = action.astype(np.float32)
    return out


def synthetic_image(pos: np.ndarray, size: int, hue: int) -> np.ndarray:
    """A size x size uint8 frame: a gradient background and a square where the endpoint is."""
    img = np.empty((size, size, 3), np.uint8)
    ramp = np.linspace(40, 200, size, dtype=np.float32)
    img[..., 0] = ramp[None, :]
    img[..., 1] = ramp[:, None]
    img[..., 2] = hue
    cx = int(np.clip((pos[1] + 0.3) / 0.6, 0, 1) * (size - 1))
    cy = int(np.clip((pos[0] - 0.2) / 0.5, 0, 1) * (size - 1))
    r = max(2, size // 12)
    img[max(0, cy - r) : cy + r, max(0, cx - r) : cx + r] = (250, 40, 40)
    return img


def write_synthetic(
    root: str | Path,
    embodiment: str = "robot",
    episodes: int = 4,
    length: int | tuple[int, int] = 60,
    image_size: int = 96,
    cameras: tuple[str, ...] = C.CAMERAS,
    fps: float = 30,
    tasks: tuple[str, ...] = ("pwb",),
    environment_state_dim: int | None = None,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write a generated dataset of ``episodes`` episodes and return its root."""
    rng = np.random.default_rng(seed)
    if embodiment == "robot":
        feats = robot_features(image_size, cameras, environment_state_dim)
    else:
        feats = human_features(image_size, cameras, environment_state_dim=environment_state_dim)
    with DatasetWriter.create(
        root,
        fps=fps,
        embodiment=embodiment,
        features=feats,
        robot_type="franka" if embodiment == "robot" else None,
        overwrite=overwrite,
    ) as w:
        for e in range(episodes):
            n = length if isinstance(length, int) else int(rng.integers(length[0], length[1] + 1))
            ep = synthetic_episode(rng, n, embodiment)
            env = (
                rng.normal(size=(n, environment_state_dim)).astype(np.float32)
                if environment_state_dim
                else None
            )
            for i in range(n):
                frame = {k: v[i] for k, v in ep.items()}
                for j, cam in enumerate(cameras):
                    frame[f"{C.IMAGE_PREFIX}{cam}"] = synthetic_image(
                        ep[C.TRAJECTORY_STATE][i], image_size, 60 * j
                    )
                if env is not None:
                    frame[C.ENVIRONMENT_STATE] = env[i]
                w.add_frame(frame)
            task = tasks[e % len(tasks)]
            w.save_episode(
                TASK_TEXT.get(task, task), collect_time_s=n / fps + 1.5, reset_time_s=float(rng.uniform(3, 6))
            )
    return Path(root)
