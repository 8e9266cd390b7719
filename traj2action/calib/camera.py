"""Calibrated pinhole cameras (OpenCV model) and the calibration file (format in docs/hand.md)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj2action.files import read_json_object

CALIBRATION_FORMAT = "traj2action-calibration"
CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """A calibration file or calibration input is unusable; the message names the file, camera or field."""


@dataclass(frozen=True)
class Camera:
    """OpenCV camera: ``K`` (3, 3), ``dist`` (k1, k2, p1, p2[, k3, ...]), pose ``T_world_camera`` (4, 4)."""

    name: str
    image_size: tuple[int, int]  # (width, height)
    K: np.ndarray
    dist: np.ndarray
    T_world_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    reprojection_error_px: float | None = None

    @property
    def T_camera_world(self) -> np.ndarray:
        r, t = self.T_world_camera[:3, :3], self.T_world_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = r.T, -r.T @ t
        return out

    @property
    def projection(self) -> np.ndarray:
        """(3, 4) ``K [R | t]`` mapping world points to undistorted pixels."""
        return self.K @ self.T_camera_world[:3]

    def project(self, points_world: np.ndarray, distort: bool = True) -> np.ndarray:
        """(..., 3) world points -> (..., 2) pixels (with lens distortion unless ``distort=False``)."""
        pts = np.asarray(points_world, dtype=np.float64)
        t = self.T_camera_world
        rvec, _ = cv2.Rodrigues(t[:3, :3])
        dist = self.dist if distort else np.zeros(5)
        uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, t[:3, 3], self.K, dist)
        return uv.reshape(*pts.shape[:-1], 2)

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) observed pixels -> (..., 2) pixels of the ideal pinhole camera with the same ``K``."""
        uv = np.asarray(uv, dtype=np.float64)
        if not np.any(self.dist):
            return uv.copy()
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, P=self.K)
        return out.reshape(uv.shape)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": np.asarray(self.K).tolist(),
            "dist": np.asarray(self.dist).reshape(-1).tolist(),
            "T_world_camera": np.asarray(self.T_world_camera).tolist(),
        }
        if self.reprojection_error_px is not None:
            out["reprojection_error_px"] = float(self.reprojection_error_px)
        return out

    @classmethod
    def from_json(cls, name: str, data: Mapping[str, Any], where: str = "") -> Camera:
        def arr(key: str, shape: tuple[int, ...] | None, default: Any = None) -> np.ndarray:
            if key not in data:
                if default is not None:
                    return np.asarray(default, dtype=np.float64)
                raise CalibrationError(f"{where}: camera {name!r}: missing field {key!r}")
            try:
                a = np.asarray(data[key], dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise CalibrationError(f"{where}: camera {name!r}: field {key!r} is not numeric") from e
            if shape is not None and a.shape != shape:
                raise CalibrationError(
                    f"{where}: camera {name!r}: field {key!r} has shape {a.shape}, expected {shape}"
                )
            if not np.all(np.isfinite(a)):
                raise CalibrationError(f"{where}: camera {name!r}: field {key!r} contains NaN or inf")
            return a

        size = arr("image_size", (2,))
        dist = arr("dist", None).reshape(-1)
        if len(dist) not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{where}: camera {name!r}: field 'dist' has {len(dist)} coefficients")
        pose = arr("T_world_camera", (4, 4), np.eye(4))
        if not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
            raise CalibrationError(
                f"{where}: camera {name!r}: field 'T_world_camera' is not a rigid transform"
            )
        err = data.get("reprojection_error_px")
        return cls(
            name=name,
            image_size=(int(size[0]), int(size[1])),
            K=arr("K", (3, 3)),
            dist=dist,
            T_world_camera=pose,
            reprojection_error_px=None if err is None else float(err),
        )


def save_calibration(
    path: str | Path, cameras: Mapping[str, Camera], extra: Mapping[str, Any] | None = None
) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "cameras": {n: c.to_json() for n, c in cameras.items()},
        **dict(extra or {}),
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n")
    tmp.replace(path)
    return path


def load_calibration(path: str | Path) -> dict[str, Camera]:
    """Calibration file -> camera name -> :class:`Camera`."""
    path = Path(path)
    data = read_json_object(path, "calibration file", CalibrationError)
    if data.get("format") != CALIBRATION_FORMAT:
        raise CalibrationError(
            f"{path}: field 'format' must be {CALIBRATION_FORMAT!r}, got {data.get('format')!r}"
        )
    cams = data.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise CalibrationError(f"{path}: field 'cameras' must be a non-empty mapping")
    return {name: Camera.from_json(name, c, str(path)) for name, c in cams.items()}


def select_cameras(
    cameras: Mapping[str, Camera], names: list[str] | tuple[str, ...], where: str = ""
) -> list[Camera]:
    """The cameras ``names`` in order; a name missing from the calibration is an error listing what is there."""
    missing = [n for n in names if n not in cameras]
    if missing:
        raise CalibrationError(
            f"{where}: cameras {missing} are not in the calibration (it has {sorted(cameras)})"
        )
    return [cameras[n] for n in names]
