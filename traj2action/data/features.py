"""Feature schemas (LeRobot v3.0 ``features`` dicts) for the two embodiments, and frame validation."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from traj2action import constants as C

from .errors import DatasetError
from .layout import DEFAULT_FEATURES

STATE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper_width"]
ACTION_NAMES = ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]
TRAJECTORY_NAMES = ["x", "y", "z"]


def video_feature(image_size: int | tuple[int, int]) -> dict[str, Any]:
    """A camera stored as mp4 (``info`` is filled in by the writer once the codec is known)."""
    h, w = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    return {"dtype": "video", "shape": [int(h), int(w), 3], "names": ["height", "width", "channels"]}


def _cams(cameras: Iterable[str], image_size) -> dict[str, Any]:
    return {f"{C.IMAGE_PREFIX}{c}": video_feature(image_size) for c in cameras}


def robot_features(
    image_size: int | tuple[int, int] = 96,
    cameras: Iterable[str] = C.CAMERAS,
    environment_state_dim: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Features of a robot dataset: cameras, state (8), trajectory state (3), action (7), optional env state."""
    feats = _cams(cameras, image_size)
    feats[C.STATE] = {"dtype": "float32", "shape": [C.STATE_DIM], "names": list(STATE_NAMES)}
    feats[C.TRAJECTORY_STATE] = {
        "dtype": "float32",
        "shape": [C.TRAJECTORY_DIM],
        "names": list(TRAJECTORY_NAMES),
    }
    if environment_state_dim:
        feats[C.ENVIRONMENT_STATE] = _environment_state(environment_state_dim)
    feats[C.ACTION] = {"dtype": "float32", "shape": [C.ACTION_DIM], "names": list(ACTION_NAMES)}
    feats.update(copy.deepcopy(dict(extra or {})))
    return feats


def human_features(
    image_size: int | tuple[int, int] = 96,
    cameras: Iterable[str] = C.CAMERAS,
    extra_cameras: Iterable[str] = (),
    extra: Mapping[str, Any] | None = None,
    environment_state_dim: int | None = None,
) -> dict[str, Any]:
    """Features of a human dataset: cameras (+ extra static views), trajectory state (3), optionally the
    scene's state in the robot's layout (simulated sessions); no action.

    ``extra`` adds features, e.g. ``{"observation.hand.keypoints_3d": {"dtype": "float32", "shape": [21, 3],
    "names": None}}``.
    """
    feats = _cams([*cameras, *extra_cameras], image_size)
    feats[C.TRAJECTORY_STATE] = {
        "dtype": "float32",
        "shape": [C.TRAJECTORY_DIM],
        "names": list(TRAJECTORY_NAMES),
    }
    if environment_state_dim:
        feats[C.ENVIRONMENT_STATE] = _environment_state(environment_state_dim)
    feats.update(copy.deepcopy(dict(extra or {})))
    return feats


def _environment_state(dim: int) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [int(dim)], "names": None}


def normalise_features(features: Mapping[str, Any], where: Any = None) -> dict[str, Any]:
    """Copy of a features dict with list shapes, checked dtypes, and the default index columns added."""
    if not isinstance(features, Mapping) or not features:
        raise DatasetError(
            where, "features", f"must be a non-empty mapping of feature names, got {features!r:.60}"
        )
    out: dict[str, Any] = {}
    for key, ft in features.items():
        if not isinstance(ft, Mapping) or "dtype" not in ft or "shape" not in ft:
            raise DatasetError(where, key, "a feature needs 'dtype' and 'shape'")
        ft = copy.deepcopy(dict(ft))
        try:
            ft["shape"] = [int(s) for s in ft["shape"]]
        except (TypeError, ValueError):
            raise DatasetError(where, key, f"shape must be a list of integers, got {ft['shape']!r}") from None
        if any(s < 1 for s in ft["shape"]):
            raise DatasetError(where, key, f"shape must be positive, got {ft['shape']}")
        ft.setdefault("names", None)
        if ft["dtype"] in ("video", "image"):
            if len(ft["shape"]) != 3 or ft["shape"][2] != 3:
                raise DatasetError(where, key, f"camera shape must be (H, W, 3), got {ft['shape']}")
        elif ft["dtype"] != "string":  # LeRobot allows string features (e.g. per-frame language)
            try:
                np.dtype(ft["dtype"])
            except TypeError as e:
                raise DatasetError(where, key, f"unknown dtype {ft['dtype']!r}") from e
        out[key] = ft
    for key, ft in DEFAULT_FEATURES.items():
        out.setdefault(key, copy.deepcopy(ft))
    return out


def camera_keys(features: Mapping[str, Any]) -> list[str]:
    return [k for k, ft in features.items() if ft["dtype"] in ("video", "image")]


def data_keys(features: Mapping[str, Any]) -> list[str]:
    """Numeric non-camera features stored in the parquet frame table (string features are skipped)."""
    return [k for k, ft in features.items() if ft["dtype"] not in ("video", "image", "string")]


def infer_embodiment(features: Mapping[str, Any]) -> str:
    """No ``action`` feature means a human dataset."""
    return "robot" if C.ACTION in features else "human"


def check_value(key: str, ft: Mapping[str, Any], value: Any, where: Any = None) -> np.ndarray:
    """Validate one frame's value against its feature: shape, dtype kind, finiteness. Returns the array."""
    arr = np.asarray(value)
    shape = tuple(ft["shape"])
    if ft["dtype"] in ("video", "image"):
        if arr.dtype != np.uint8:
            raise DatasetError(where, key, f"images must be uint8 (H, W, 3), got {arr.dtype}")
        if arr.shape != shape:
            raise DatasetError(where, key, f"expected shape {shape}, got {arr.shape}")
        return arr
    if shape == (1,) and arr.shape == ():
        arr = arr.reshape(1)
    if arr.shape != shape:
        raise DatasetError(where, key, f"expected shape {shape}, got {arr.shape}")
    dt = np.dtype(ft["dtype"])
    if dt.kind == "f":
        if arr.dtype.kind not in "fiub":
            raise DatasetError(where, key, f"expected numbers, got dtype {arr.dtype}")
        arr = arr.astype(dt)
        if not np.all(np.isfinite(arr)):
            raise DatasetError(where, key, "contains NaN or inf")
    else:
        arr = arr.astype(dt)
    return arr
