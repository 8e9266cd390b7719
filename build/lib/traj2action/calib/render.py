"""Synthetic images of planar calibration targets seen by a known camera (for tests and benchmarks): the
target texture is warped by the exact plane homography, supersampled and area-averaged like a real sensor."""

from __future__ import annotations

import cv2
import numpy as np

from .board import TagBoard, render_board
from .camera import Camera


def render_plane(
    texture: np.ndarray,
    plane_to_px: np.ndarray,
    camera: Camera,
    T_world_plane: np.ndarray,
    supersample: int = 3,
) -> np.ndarray:
    """Grey image (H, W) of ``texture`` lying on the plane z = 0 of ``T_world_plane``; ``plane_to_px`` (3, 3)
    maps plane (x, y, 1) to texture pixels. Background mid-grey. The ideal pinhole image is rendered
    supersampled and area-averaged; lens distortion, if the camera has any, is then applied by resampling."""
    t = camera.T_camera_world @ T_world_plane
    plane_to_image = camera.K @ t[:3][:, [0, 1, 3]]
    s = float(supersample)
    up = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]])  # pixel -> sub-pixel grid
    w, h = camera.image_size
    big = cv2.warpPerspective(
        texture,
        up @ plane_to_image @ np.linalg.inv(plane_to_px),
        (w * supersample, h * supersample),
        flags=cv2.INTER_LINEAR,
        borderValue=128,
    )
    ideal = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    if not np.any(camera.dist):
        return ideal
    # Each observed (distorted) pixel shows what the ideal camera sees at its undistorted position.
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u, v], -1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-8)
    src = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, camera.K, criteria).reshape(h, w, 2)
    return cv2.remap(
        ideal,
        src[..., 0].astype(np.float32),
        src[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderValue=128,
    )


def render_tag_board(
    board: TagBoard, camera: Camera, px_per_m: float = 4000.0, noise: float = 2.0, seed: int = 0
) -> np.ndarray:
    """The board as ``camera`` sees it (uint8 grey), with Gaussian sensor noise of ``noise`` grey levels."""
    texture, to_px = render_board(board, px_per_m)
    img = render_plane(texture, to_px, camera, board.T_world_board).astype(np.float64)
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def checkerboard_texture(
    rows: int, cols: int, square_m: float, px_per_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Texture of a checkerboard with ``rows`` x ``cols`` inner corners (one white square of margin) and its
    plane -> pixel matrix; inner corner (i, j) is at plane (j * square, i * square)."""
    sq = round(square_m * px_per_m)
    img = np.full(((rows + 3) * sq, (cols + 3) * sq), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                img[(r + 1) * sq : (r + 2) * sq, (c + 1) * sq : (c + 2) * sq] = 0
    to_px = np.array([[px_per_m, 0, 2 * sq - 0.5], [0, px_per_m, 2 * sq - 0.5], [0, 0, 1]])
    return img, to_px
