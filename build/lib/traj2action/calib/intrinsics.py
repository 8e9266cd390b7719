"""Camera intrinsics (matrix and distortion) from images of a checkerboard or a ChArUco board (OpenCV)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CalibrationError, Camera

ARUCO_DICTIONARIES = {
    "4x4_50": cv2.aruco.DICT_4X4_50,
    "5x5_100": cv2.aruco.DICT_5X5_100,
    "6x6_250": cv2.aruco.DICT_6X6_250,
    "apriltag_36h11": cv2.aruco.DICT_APRILTAG_36h11,
}
MIN_VIEWS = 3


@dataclass(frozen=True)
class PatternSpec:
    """``checkerboard``: ``rows`` x ``cols`` inner corners; ``charuco``: ``rows`` x ``cols`` squares."""

    kind: str  # "checkerboard" | "charuco"
    rows: int
    cols: int
    square_m: float
    marker_m: float = 0.0  # charuco only
    dictionary: str = "5x5_100"  # charuco only

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        if self.dictionary not in ARUCO_DICTIONARIES:
            raise CalibrationError(
                f"unknown ChArUco dictionary {self.dictionary!r}; known: {sorted(ARUCO_DICTIONARIES)}"
            )
        if not 0 < self.marker_m < self.square_m:
            raise CalibrationError(
                f"ChArUco marker size {self.marker_m} m must be in (0, square size {self.square_m} m)"
            )
        dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, dictionary)


def _checkerboard(grey: np.ndarray, spec: PatternSpec) -> tuple[np.ndarray, np.ndarray] | None:
    ok, corners = cv2.findChessboardCornersSB(grey, (spec.cols, spec.rows), flags=cv2.CALIB_CB_ACCURACY)
    if not ok:
        return None
    grid = np.zeros((spec.rows * spec.cols, 3), np.float32)
    grid[:, :2] = np.mgrid[: spec.cols, : spec.rows].T.reshape(-1, 2) * spec.square_m
    return grid, corners.reshape(-1, 2).astype(np.float32)


def _charuco(grey: np.ndarray, board: cv2.aruco.CharucoBoard) -> tuple[np.ndarray, np.ndarray] | None:
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if ids is None or len(ids) < 6:
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def calibrate_intrinsics(
    images: Sequence[np.ndarray], spec: PatternSpec, camera: str, names: Sequence[str] | None = None
) -> tuple[Camera, dict]:
    """-> the camera (identity pose) and a report: images used/rejected, RMS reprojection error (px)."""
    names = list(names or [f"image {i}" for i in range(len(images))])
    if not images:
        raise CalibrationError(f"camera {camera!r}: no images")
    size = images[0].shape[:2]
    board = spec.charuco_board() if spec.kind == "charuco" else None
    if spec.kind not in ("checkerboard", "charuco"):
        raise CalibrationError(f"unknown pattern {spec.kind!r}; use 'checkerboard' or 'charuco'")
    obj_pts, img_pts, used, rejected = [], [], [], []
    for img, name in zip(images, names, strict=True):
        if img.shape[:2] != size:
            raise CalibrationError(
                f"camera {camera!r}: {name} is {img.shape[1]}x{img.shape[0]}, the first image is {size[1]}x{size[0]}"
            )
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        found = _charuco(grey, board) if board is not None else _checkerboard(grey, spec)
        if found is None:
            rejected.append(name)
            continue
        obj_pts.append(found[0])
        img_pts.append(found[1])
        used.append(name)
    if len(used) < MIN_VIEWS:
        raise CalibrationError(
            f"camera {camera!r}: the {spec.kind} was found in {len(used)} of {len(images)} images; need {MIN_VIEWS}"
        )
    rms, k, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (size[1], size[0]), None, None)
    cam = Camera(
        name=camera,
        image_size=(size[1], size[0]),
        K=np.asarray(k),
        dist=np.asarray(dist).ravel()[:5],
        reprojection_error_px=float(rms),
    )
    return cam, {"camera": camera, "images_used": used, "images_rejected": rejected, "rms_px": float(rms)}
