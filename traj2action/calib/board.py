"""The AprilTag calibration board: its layout file, tag corner geometry, and a rendered texture (for
printing and for synthetic tests). Defaults follow the paper: five tag36h11 tags, 70 mm, 21 mm apart."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj2action.files import read_json_object

from .camera import CalibrationError

FAMILIES = {"tag36h11": cv2.aruco.DICT_APRILTAG_36h11}
TAG_SIZE_M = 0.070
SPACING_M = 0.021


@dataclass(frozen=True)
class TagBoard:
    """Planar board of square tags. Board frame: x right, y up (as printed, seen from the front), z out of
    the face; tag ``center`` is in that plane. ``T_world_board`` (4, 4) places the board in the world."""

    tag_size_m: float = TAG_SIZE_M
    tags: tuple[tuple[int, float, float], ...] = ()  # (id, cx, cy)
    T_world_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    family: str = "tag36h11"

    @property
    def ids(self) -> list[int]:
        return [t[0] for t in self.tags]

    def dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(FAMILIES[self.family])

    def tag_corners(self, offsets: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """id -> (4, 3) corners in the board frame, OpenCV order (top-left, top-right, bottom-right,
        bottom-left as printed). ``offsets`` id -> (dx, dy, dtheta) moves a tag within the board plane."""
        h = self.tag_size_m / 2
        square = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        out = {}
        for tag_id, cx, cy in self.tags:
            dx, dy, th = (offsets or {}).get(tag_id, np.zeros(3))
            c, s = np.cos(th), np.sin(th)
            xy = square @ np.array([[c, s], [-s, c]]) + [cx + dx, cy + dy]
            out[tag_id] = np.column_stack([xy, np.zeros(4)])
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "tag_size_m": self.tag_size_m,
            "tags": [{"id": i, "center": [x, y]} for i, x, y in self.tags],
            "T_world_board": np.asarray(self.T_world_board).tolist(),
        }


def default_board(tag_size_m: float = TAG_SIZE_M, spacing_m: float = SPACING_M) -> TagBoard:
    """Five tags (ids 0-4) on a 3 x 3 grid in a quincunx: four corners and the centre (a 2D spread of tags
    constrains each camera's pose better than a row). Origin at the centre tag's centre."""
    pitch = tag_size_m + spacing_m
    centres = [(-pitch, pitch), (pitch, pitch), (0.0, 0.0), (-pitch, -pitch), (pitch, -pitch)]
    return TagBoard(tag_size_m=tag_size_m, tags=tuple((i, x, y) for i, (x, y) in enumerate(centres)))


def save_board(path: str | Path, board: TagBoard) -> Path:
    path = Path(path)
    path.write_text(json.dumps(board.to_json(), indent=2) + "\n")
    return path


def load_board(path: str | Path) -> TagBoard:
    path = Path(path)
    data = read_json_object(path, "board file", CalibrationError)
    family = data.get("family", "tag36h11")
    if family not in FAMILIES:
        raise CalibrationError(
            f"{path}: field 'family': unknown tag family {family!r}; known: {sorted(FAMILIES)}"
        )
    try:
        size = float(data["tag_size_m"])
        tags = tuple((int(t["id"]), float(t["center"][0]), float(t["center"][1])) for t in data["tags"])
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise CalibrationError(
            f"{path}: needs 'tag_size_m' and 'tags' [{{'id', 'center': [x, y]}}]: {e}"
        ) from e
    if size <= 0:
        raise CalibrationError(f"{path}: field 'tag_size_m' must be positive")
    ids = [t[0] for t in tags]
    if len(set(ids)) != len(ids) or len(ids) < 2:
        raise CalibrationError(f"{path}: field 'tags' needs at least two tags with distinct ids, got {ids}")
    pose = np.asarray(data.get("T_world_board", np.eye(4)), dtype=np.float64)
    if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
        raise CalibrationError(f"{path}: field 'T_world_board' must be a 4x4 rigid transform")
    return TagBoard(tag_size_m=size, tags=tags, T_world_board=pose, family=family)


def render_board(board: TagBoard, px_per_m: float, margin_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Grey uint8 image of the board (white background, tags drawn to scale) and the (3, 3) matrix mapping
    board-plane (x, y, 1) to image pixel (u, v, 1) (pixel centres at integer coordinates)."""
    corners = np.concatenate(list(board.tag_corners().values()))[:, :2]
    lo, hi = corners.min(0) - margin_m, corners.max(0) + margin_m
    w, h = (int(np.ceil((hi - lo)[i] * px_per_m)) for i in (0, 1))
    # u = (x - lo_x) * s - 0.5, v = (hi_y - y) * s - 0.5: y up on the board, rows down in the image.
    board_to_px = np.array(
        [[px_per_m, 0, -lo[0] * px_per_m - 0.5], [0, -px_per_m, hi[1] * px_per_m - 0.5], [0, 0, 1]]
    )
    img = np.full((h, w), 255, np.uint8)
    side = round(board.tag_size_m * px_per_m)
    for tag_id, cx, cy in board.tags:
        marker = cv2.aruco.generateImageMarker(board.dictionary(), tag_id, side)
        u0 = round((cx - board.tag_size_m / 2 - lo[0]) * px_per_m)
        v0 = round((hi[1] - cy - board.tag_size_m / 2) * px_per_m)
        img[v0 : v0 + side, u0 : u0 + side] = marker
    return img, board_to_px
