"""A small software renderer for the MANO mesh, and rendered recording sessions with known ground truth.

The hand pipeline's real input is pixels; this makes pixels of the shipped stand-in hand (or any MANO model)
seen by calibrated cameras, so the whole chain pixels -> MediaPipe keypoints -> multi-view MANO fit ->
endpoint can be scored in millimetres without a GPU, a display or a download. Deterministic: a z-buffered
triangle rasteriser in numpy, Gouraud-shaded skin over a textured table.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from traj2action.calib.camera import Camera

from .mano import ManoLayer
from .synthetic import WORKSPACE_CENTRE, HandMotion, hand_motion, virtual_cameras

SKIN_RGB = (222, 170, 138)
LIGHT = np.array([0.3, -0.5, -0.8])  # camera frame: from the upper left, towards the scene


def table_image(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 light grey table with a faint deterministic grain (``size`` is (W, H)); grey, not wood:
    a skin-coloured table hides the hand from the palm detector."""
    w, h = size
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    grain = sum(
        a * np.sin(2 * np.pi * (fx * x / w + fy * y / h) + p)
        for a, fx, fy, p in zip(
            (6, 3, 2), rng.uniform(1, 4, 3), rng.uniform(8, 30, 3), rng.uniform(0, 6.3, 3), strict=True
        )
    )
    base = np.array([178.0, 180.0, 184.0])
    img = base + grain[..., None] + 0.04 * (y[..., None] - h / 2)
    return np.clip(img, 0, 255).astype(np.uint8)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: area-weighted mean of the adjacent faces' normals."""
    a, b, c = (verts[faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    out = np.zeros_like(verts)
    for i in range(3):
        np.add.at(out, faces[:, i], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def render_mesh(
    verts_world: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    background: np.ndarray,
    colour: Sequence[int] = SKIN_RGB,
) -> np.ndarray:
    """Draw the mesh (V, 3) world metres / (F, 3) vertex ids over ``background`` (H, W, 3) uint8 as
    ``camera`` sees it (pinhole with the camera's distortion applied to vertices). Returns (H, W, 3) uint8."""
    w, h = camera.image_size
    if background.shape != (h, w, 3):
        raise ValueError(f"background must be ({h}, {w}, 3) for camera {camera.name}, got {background.shape}")
    tcw = camera.T_camera_world
    cam_pts = verts_world @ tcw[:3, :3].T + tcw[:3, 3]  # (V, 3)
    uv = camera.project(verts_world)  # (V, 2)
    normals = vertex_normals(cam_pts, faces)
    light = LIGHT / np.linalg.norm(LIGHT)
    shade = 0.35 + 0.65 * np.abs(normals @ light)  # two-sided: the mesh's winding is not relied on
    zbuf = np.full((h, w), np.inf)
    ibuf = np.zeros((h, w))
    covered = np.zeros((h, w), bool)
    for f in faces:
        z = cam_pts[f, 2]
        if (z <= 1e-3).any():
            continue
        p = uv[f]
        x0, y0 = np.floor(p.min(0)).astype(int)
        x1, y1 = np.ceil(p.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
        if x0 > x1 or y0 > y1:
            continue
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        (ax, ay), (bx, by), (cx, cy) = p
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) < 1e-9:
            continue
        # barycentric weights of pixel centres
        w0 = ((bx - xs) * (cy - ys) - (by - ys) * (cx - xs)) / area
        w1 = ((cx - xs) * (ay - ys) - (cy - ys) * (ax - xs)) / area
        w2 = 1.0 - w0 - w1
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        if not inside.any():
            continue
        depth = w0 * z[0] + w1 * z[1] + w2 * z[2]
        region = zbuf[y0 : y1 + 1, x0 : x1 + 1]
        closer = inside & (depth < region)
        region[closer] = depth[closer]
        ibuf[y0 : y1 + 1, x0 : x1 + 1][closer] = (w0 * shade[f[0]] + w1 * shade[f[1]] + w2 * shade[f[2]])[
            closer
        ]
        covered[y0 : y1 + 1, x0 : x1 + 1] |= closer
    out = background.astype(np.float64).copy()
    out[covered] = ibuf[covered, None] * np.asarray(colour, np.float64)
    return np.clip(out, 0, 255).astype(np.uint8)


def motion_vertices(layer: ManoLayer, motion: HandMotion) -> np.ndarray:
    """(T, V, 3) world-frame mesh vertices of the motion's frames."""
    dtype = layer.v_template.dtype
    with torch.no_grad():
        verts, _ = layer(
            torch.as_tensor(motion.global_orient, dtype=dtype),
            torch.as_tensor(motion.hand_pose, dtype=dtype),
            torch.as_tensor(motion.transl, dtype=dtype),
        )
    return verts.double().numpy()


def rig_cameras(num: int = 3, distance: float = 0.5) -> list[Camera]:
    """The human rig's static cameras for rendered sessions: ``num`` 640x480 views about ``distance`` m from
    the workspace centre (MediaPipe needs the hand well inside the picture: 45-55 cm works)."""
    return virtual_cameras(num=num, image_size=(640, 480), distance=distance, target=WORKSPACE_CENTRE)


def rendered_session(
    root: str | Path,
    layer: ManoLayer,
    cameras: Sequence[Camera],
    num_frames: int,
    fps: float = 30.0,
    seed: int = 0,
    reach: float = 0.06,
) -> tuple[Path, HandMotion]:
    """Write a session (docs/hand.md) of generated MANO motion rendered by ``cameras`` (the first is
    ``left``), with ``ground_truth.npz`` and no ``keypoints_2d.npz``: reconstructing it runs the detector
    on the pixels. ``reach``: the hand moves ±reach m around the workspace centre (it stays in view of
    :func:`rig_cameras`). Returns the session path and the true motion."""
    from traj2action.geometry import hand_endpoint

    from .session import SessionMeta, SessionWriter

    motion = hand_motion(layer, num_frames, fps, seed, reach)
    verts, faces = motion_vertices(layer, motion), layer.faces
    names = tuple(c.name for c in cameras)
    meta = SessionMeta(fps=fps, task="rendered hand motion", static_cameras=names, left_camera=names[0])
    backgrounds = {c.name: table_image(c.image_size, seed + i) for i, c in enumerate(cameras)}
    writer = SessionWriter(root, meta)
    for t in range(num_frames):
        writer.add({c.name: render_mesh(verts[t], faces, c, backgrounds[c.name]) for c in cameras}, t / fps)
    truth = {"endpoint": hand_endpoint(motion.keypoints_3d), "keypoints_3d": motion.keypoints_3d}
    return writer.close(ground_truth=truth), motion
