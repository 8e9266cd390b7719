"""The wire format of the openpi client protocol, written from its description.

Frames are binary msgpack. numpy arrays travel as maps ``{b"__ndarray__": True, b"data": raw bytes,
b"dtype": dtype.str, b"shape": shape}`` and numpy scalars as ``{b"__npgeneric__": True, b"data": item,
b"dtype": dtype.str}``. On connect the server sends one metadata map; then each binary observation map
gets one binary action map back. A text frame is an error message (the stock client raises it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from traj2action import constants as C
from traj2action.config import frozen

_BAD_KINDS = ("V", "O", "c")  # void, object, complex: not sent (object arrays would need pickle)


class ProtocolError(ValueError):
    """A message that cannot be decoded or does not have the expected keys and shapes."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _BAD_KINDS:
        raise ProtocolError(f"cannot send numpy dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise ProtocolError(f"cannot send a {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _BAD_KINDS:
            raise ProtocolError(f"refusing numpy dtype {dtype}")
        shape = tuple(int(s) for s in obj[b"shape"])
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=shape)
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _BAD_KINDS:
            raise ProtocolError(f"refusing numpy dtype {dtype}")
        return dtype.type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode)


def unpack(data: bytes) -> Any:
    """Decode one frame; anything malformed (bad msgpack, inconsistent array) is a ``ProtocolError``."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"expected a binary frame, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode)
    except ProtocolError:
        raise
    except Exception as e:
        raise ProtocolError(f"undecodable message: {type(e).__name__}: {e}") from e


@frozen
class ObservationSpec:
    """What a request must hold: the cameras, state and task the policy was trained with."""

    cameras: tuple[str, ...] = C.CAMERAS
    state_dim: int = C.STATE_DIM
    trajectory_dim: int = C.TRAJECTORY_DIM
    environment_state_dim: int | None = None
    require_task: bool = True

    def check(self, obs: Any) -> dict[str, Any]:
        """The observation if it is well formed; otherwise a ``ProtocolError`` naming every bad field."""
        if not isinstance(obs, Mapping):
            raise ProtocolError(f"an observation must be a map, got {type(obs).__name__}")
        obs = dict(obs)
        if C.TASK not in obs and isinstance(obs.get("prompt"), str):
            obs[C.TASK] = obs["prompt"]  # openpi clients name the instruction "prompt"
        problems: list[str] = []
        for cam in self.cameras:
            key = f"{C.IMAGE_PREFIX}{cam}"
            img = obs.get(key)
            if not isinstance(img, np.ndarray):
                problems.append(f"{key}: missing or not an array")
            elif img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or 0 in img.shape:
                problems.append(
                    f"{key}: expected uint8 (H, W, 3) with H, W >= 1, got {img.dtype} {img.shape}"
                )
        vectors = {C.STATE: self.state_dim, C.TRAJECTORY_STATE: self.trajectory_dim}
        if self.environment_state_dim:
            vectors[C.ENVIRONMENT_STATE] = self.environment_state_dim
        for key, dim in vectors.items():
            v = obs.get(key)
            if not isinstance(v, np.ndarray):
                problems.append(f"{key}: missing or not an array")
            elif v.shape != (dim,) or v.dtype.kind not in "fiu":
                problems.append(f"{key}: expected numbers of shape ({dim},), got {v.dtype} {v.shape}")
            elif not np.all(np.isfinite(v)):
                problems.append(f"{key}: contains NaN or inf")
            elif np.abs(v).max(initial=0) > C.MAX_PHYSICAL:
                problems.append(f"{key}: |value| > {C.MAX_PHYSICAL:g}, not metres or radians")
        if self.require_task and not isinstance(obs.get(C.TASK), str):
            problems.append(f"{C.TASK}: missing or not a string")
        if problems:
            raise ProtocolError("bad observation: " + "; ".join(problems))
        return obs
