"""Synthetic multi-view hand data with known ground truth: calibrated virtual cameras, smooth MANO motion in
the workspace, and a fake detector (projection of the true keypoints + pixel noise + missing detections).
Used by the tests and ``traj2action bench fit``; needs neither MediaPipe nor images."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from traj2action.calib.camera import Camera
from traj2action.geometry import axis_angle_to_matrix, matrix_to_axis_angle

from .mano import ManoLayer

WORKSPACE_CENTRE = (0.5, 0.0, 0.15)  # metres, robot base frame: in front of the robot, above the table


def look_at(
    eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """(4, 4) ``T_world_camera`` of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, z], axis=1)
    out[:3, 3] = eye
    return out


def virtual_cameras(
    num: int = 3,
    image_size: tuple[int, int] = (640, 480),
    distance: float = 0.9,
    focal: float = 600.0,
    target: Sequence[float] = WORKSPACE_CENTRE,
    distortion: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
) -> list[Camera]:
    """``num`` static cameras on an arc in front of and above the workspace, all looking at ``target``."""
    w, h = image_size
    k = np.array([[focal, 0, w / 2 - 0.5], [0, focal, h / 2 - 0.5], [0, 0, 1.0]])
    cams = []
    for i in range(num):
        az = np.deg2rad(-60 + 120 * i / max(num - 1, 1))
        el = np.deg2rad(35 + 10 * (i % 2))
        eye = np.asarray(target) + distance * np.array(
            [np.cos(el) * np.cos(az) + 0.2, np.cos(el) * np.sin(az), np.sin(el)]
        )
        cams.append(
            Camera(
                name=f"cam{i}",
                image_size=(w, h),
                K=k.copy(),
                dist=np.asarray(distortion, float),
                T_world_camera=look_at(eye, target),
            )
        )
    return cams


@dataclass(frozen=True)
class HandMotion:
    """Ground truth per frame (T frames)."""

    global_orient: np.ndarray  # (T, 3)
    hand_pose: np.ndarray  # (T, 45)
    transl: np.ndarray  # (T, 3)
    keypoints_3d: np.ndarray  # (T, 21, 3) world frame, MANO-21 order


def _smooth(rng: np.random.Generator, t: np.ndarray, dims: int, freq: float = 0.3) -> np.ndarray:
    """(T, dims) sums of three random sinusoids per dim, amplitude about 1."""
    f = rng.uniform(0.3, 1.0, size=(3, dims)) * freq * 2 * np.pi
    ph = rng.uniform(0, 2 * np.pi, size=(3, dims))
    return np.sin(t[:, None, None] * f + ph).sum(1) / 1.7


def hand_motion(
    layer: ManoLayer, num_frames: int, fps: float = 30.0, seed: int = 0, reach: float = 0.15
) -> HandMotion:
    """Smooth reaching-and-grasping-like motion: ±``reach`` m around the workspace centre, the palm facing
    the table turning by up to ~30°, the fingers opening and closing along the first pose components."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / fps
    transl_path = np.asarray(WORKSPACE_CENTRE) + reach * _smooth(rng, t, 3) * np.array([1.0, 1.0, 0.5])
    base = axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))  # model +y (back of hand) -> world +z
    wobble = axis_angle_to_matrix(0.5 * _smooth(rng, t, 3))
    orient = matrix_to_axis_angle(wobble @ base)
    comps = layer.hands_components.double().numpy()
    coeff = _smooth(rng, t, 6) * np.array([1.2, 0.8, 0.6, 0.5, 0.4, 0.3])
    pose = coeff @ comps[:6]
    with torch.no_grad():
        kp = (
            layer.keypoints(
                torch.as_tensor(orient, dtype=layer.v_template.dtype),
                torch.as_tensor(pose, dtype=layer.v_template.dtype),
            )
            .double()
            .numpy()
        )
    # Place the wrist on the path (transl moves the whole hand).
    transl = transl_path - kp[:, 0]
    return HandMotion(global_orient=orient, hand_pose=pose, transl=transl, keypoints_3d=kp + transl[:, None])


def fake_detections(
    keypoints_3d: np.ndarray,
    cameras: Sequence[Camera],
    noise_px: float = 2.0,
    missing: float = 0.1,
    seed: int = 0,
) -> np.ndarray:
    """(T, 21, 3) world keypoints -> (T, V, 21, 3) [u, v, confidence] as a detector would report them.

    Gaussian pixel noise; each (frame, view) detection is dropped with probability ``missing`` (confidence
    0, coordinates NaN), and keypoints outside the image or behind the camera get confidence 0."""
    rng = np.random.default_rng(seed)
    num_frames = len(keypoints_3d)
    out = np.zeros((num_frames, len(cameras), keypoints_3d.shape[1], 3))
    for v, cam in enumerate(cameras):
        uv = cam.project(keypoints_3d) + rng.normal(0.0, noise_px, size=(*keypoints_3d.shape[:2], 2))
        depth = (keypoints_3d @ cam.T_camera_world[:3, :3].T + cam.T_camera_world[:3, 3])[..., 2]
        w, h = cam.image_size
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h) & (depth > 0)
        seen = rng.random(num_frames) >= missing
        conf = (inside & seen[:, None]).astype(np.float64) * rng.uniform(0.8, 1.0, size=inside.shape)
        uv[~seen] = np.nan
        out[:, v, :, :2], out[:, v, :, 2] = uv, conf
    return out


def draw_skeleton(image: np.ndarray, uv: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Draw MANO-21 keypoints (21, 2) with confidence > 0 as dots and bones, so synthetic videos show the hand."""
    out = image.copy()
    bones = [(0, c) for c in (1, 4, 7, 10, 13)] + [
        (c + i, c + i + 1) for c in (1, 4, 7, 10, 13) for i in range(2)
    ]
    bones += [(3, 17), (6, 18), (9, 20), (12, 19), (15, 16)]
    for a, b in bones:
        if conf[a] > 0 and conf[b] > 0:
            cv2.line(
                out,
                tuple(np.round(uv[a]).astype(int)),
                tuple(np.round(uv[b]).astype(int)),
                (230, 180, 150),
                2,
            )
    for p, c in zip(uv, conf, strict=True):
        if c > 0:
            cv2.circle(out, tuple(np.round(p).astype(int)), 2, (255, 80, 40), -1)
    return out


def synthetic_session(
    root: str | Path,
    layer: ManoLayer,
    cameras: Sequence[Camera],
    num_frames: int,
    fps: float = 30.0,
    noise_px: float = 2.0,
    missing: float = 0.1,
    seed: int = 0,
    with_keypoints: bool = True,
) -> tuple[Path, HandMotion, np.ndarray]:
    """Write a session (docs/hand.md) of generated MANO motion seen by ``cameras`` (the first is ``left``),
    plus an ego view. Returns the session path, the ground truth and the detections (T, V, 21, 3) in
    MANO-21 order; ``with_keypoints`` also stores them as the session's ``keypoints_2d.npz``."""
    from traj2action.geometry import hand_endpoint as endpoint

    from .mano import MEDIAPIPE_TO_MANO21
    from .session import SessionMeta, SessionWriter

    motion = hand_motion(layer, num_frames, fps, seed)
    det = fake_detections(motion.keypoints_3d, cameras, noise_px, missing, seed + 1)
    names = tuple(c.name for c in cameras)
    meta = SessionMeta(
        fps=fps, task="synthetic hand motion", static_cameras=names, left_camera=names[0], ego_camera="ego"
    )
    writer = SessionWriter(root, meta)
    w, h = cameras[0].image_size
    for t in range(num_frames):
        frames = {}
        for v, cam in enumerate(cameras):
            uv = cam.project(motion.keypoints_3d[t])
            frames[cam.name] = draw_skeleton(
                np.full((cam.image_size[1], cam.image_size[0], 3), 40, np.uint8), uv, det[t, v, :, 2]
            )
        frames["ego"] = np.full((h, w, 3), 20 + (t * 7) % 200, np.uint8)
        writer.add(frames, t / fps)
    kp = (
        {c.name: det[:, v][:, list(MEDIAPIPE_TO_MANO21)] for v, c in enumerate(cameras)}
        if with_keypoints
        else None
    )
    truth = {"endpoint": endpoint(motion.keypoints_3d), "keypoints_3d": motion.keypoints_3d}
    return writer.close(keypoints_2d=kp, ground_truth=truth), motion, det
