"""Observation transforms shared by the training loader and the policy server.

``prepare_observation`` turns a raw observation (uint8 HWC images keyed ``observation.images.<cam>``, numpy
state vectors) into the model's sample form: each configured camera as float32 (3, S, S) in [-1, 1],
resized keeping the aspect ratio and padded (centred, with black = -1) to a square; an absent camera is
an all -1 image with its ``observation.image_masks.<cam>`` False. Vectors become float32.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from traj2action import constants as C


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    """uint8 (H, W, 3) -> uint8 (size, size, 3): longest side scaled to ``size``, the rest padded with 0."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    import cv2

    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(np.ascontiguousarray(img), (nw, nh), interpolation=interp)
    if (nh, nw) == (size, size):
        return resized
    out = np.zeros((size, size, 3), np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def image_to_model(img: np.ndarray | None, size: int) -> tuple[np.ndarray, bool]:
    """One raw image (uint8 HWC, or None) -> (float32 (3, size, size) in [-1, 1], present)."""
    if img is None:
        return np.full((3, size, size), -1.0, np.float32), False
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = (
            (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
            if img.dtype.kind == "f"
            else img.astype(np.uint8)
        )
    img = resize_with_pad(img, size)
    out = img.transpose(2, 0, 1).astype(np.float32)
    out *= 2.0 / 255.0
    out -= 1.0
    return out, True


def prepare_observation(
    raw: Mapping[str, Any],
    image_size: int | Any = 96,
    cameras: Iterable[str] | None = None,
    environment_state_dim: int | None = None,
) -> dict[str, Any]:
    """Raw observation -> sample form (see module doc). ``image_size`` may also be a config object with
    ``image_size`` and ``cameras`` attributes (e.g. a :class:`~traj2action.data.loader.LoaderConfig`).

    The one transform of training (the loader passes each frame through it) and serving. Non-image entries
    are passed through; numeric arrays become float32 numpy arrays. A missing ``observation.state`` is
    filled with zeros (human rows), and so is a missing ``observation.environment_state`` when
    ``environment_state_dim`` is given (a human session without a recorded scene, for an image model).
    """
    if not isinstance(image_size, int | np.integer):
        cfg = image_size
        image_size = int(cfg.image_size)
        cameras = cameras if cameras is not None else cfg.cameras
    cameras = tuple(C.CAMERAS if cameras is None else cameras)
    out: dict[str, Any] = {}
    for cam in cameras:
        key = f"{C.IMAGE_PREFIX}{cam}"
        img = raw.get(key, raw.get(cam))
        out[key], present = image_to_model(img, image_size)
        out[f"{C.IMAGE_MASK_PREFIX}{cam}"] = np.bool_(present)
    for key, value in raw.items():
        if key.startswith(C.IMAGE_PREFIX) or key in cameras or key in out:
            continue
        if isinstance(value, str):
            out[key] = value
        else:
            arr = np.asarray(value)
            out[key] = arr.astype(np.float32) if arr.dtype.kind in "fiu" else arr
    if C.STATE not in out:
        out[C.STATE] = np.zeros(C.STATE_DIM, np.float32)
    if environment_state_dim and C.ENVIRONMENT_STATE not in out:
        out[C.ENVIRONMENT_STATE] = np.zeros(environment_state_dim, np.float32)
    return out
