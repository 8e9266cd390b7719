"""Resample a dataset to a lower fps (e.g. 30 Hz recordings -> a 10 fps training set).

Frames ``0, k, 2k, ...`` of every episode are kept (``k = src_fps / fps``, an integer). Every kept frame's
columns and camera frames are copied. For robot datasets the action is recomputed between kept frames:

- the 6-D motion part is ``geometry.pose_delta`` from the kept frame's state pose to the next kept frame's
  (for the last kept frame: to the episode's last frame, a zero delta when that is the frame itself), so
  ``a_t`` again moves the robot from frame t to frame t+1 at the new fps;
- the gripper command is the one of the *last source frame of the interval* ``[i, i + k)``: the latest
  command issued before the robot reaches the next kept frame (a close/open issued anywhere inside the
  interval is kept, as long as it is not reverted within it).

Episode tasks and collection times are carried over.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from traj2action import constants as C
from traj2action.geometry import pose_delta

from . import layout as L
from .errors import DatasetError
from .reader import Dataset
from .writer import DatasetWriter

_AUTO = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def interval_actions(state: np.ndarray, action: np.ndarray, frames: np.ndarray, stride: int) -> np.ndarray:
    """(len(frames), 7) actions moving one episode's robot from each frame to ``frame + stride``.

    state (L, 8), action (L, 7) of the episode at its own fps; frames: indices in ``0..L-1``. The target
    is clamped to the last frame, so from the last frame the motion is zero and the gripper command is
    the last one recorded: the "hold still" of a chunk that runs past the episode end.
    """
    n = len(state)
    target = np.minimum(frames + stride, n - 1)
    out = np.zeros((len(frames), C.ACTION_DIM), np.float64)
    out[:, :6] = pose_delta(state[frames, :3], state[frames, 3:7], state[target, :3], state[target, 3:7])
    out[:, 6] = action[np.minimum(frames + stride - 1, n - 1), 6]
    return out.astype(np.float32)


def resample_actions(state: np.ndarray, action: np.ndarray, stride: int) -> np.ndarray:
    """Actions at the kept frames ``0, stride, ..`` of one episode, from its (L, 8) states and (L, 7) actions."""
    return interval_actions(state, action, np.arange(0, len(state), stride), stride)


def resample_dataset(
    src: str | Path | Dataset, dst: str | Path, fps: float, overwrite: bool = False
) -> Dataset:
    """Write ``src`` resampled to ``fps`` as a new v3.0 dataset at ``dst``; returns it."""
    ds = src if isinstance(src, Dataset) else Dataset(src)
    info = ds.root / L.INFO_PATH
    stride = ds.fps / fps
    if fps <= 0 or fps > ds.fps or abs(stride - round(stride)) > 1e-6:
        raise DatasetError(info, "fps", f"target fps {fps:g} must divide the source fps {ds.fps:g}")
    stride = round(stride)
    robot = C.ACTION in ds.features
    if robot and C.STATE not in ds.features:
        raise DatasetError(info, C.STATE, "recomputing actions needs the state pose")
    feats = {
        k: {kk: vv for kk, vv in ft.items() if kk != "info"}
        for k, ft in ds.features.items()
        if k not in _AUTO
    }
    for k in ds.camera_keys:
        feats[k]["dtype"] = "video"
    user = [k for k in ds.data_keys if k not in _AUTO]
    with DatasetWriter.create(
        dst, fps=fps, embodiment=ds.embodiment, features=feats, robot_type=ds.robot_type, overwrite=overwrite
    ) as w:
        for e, meta in enumerate(ds.episodes):
            cols = ds.episode(e)
            n = meta["length"]
            kept = np.arange(0, n, stride)
            new = {k: cols[k][kept] for k in user}
            if robot:
                new[C.ACTION] = resample_actions(cols[C.STATE], cols[C.ACTION], stride)
            cams = {k: ds.frames(k, e)[kept] for k in ds.camera_keys}
            for j in range(len(kept)):
                frame = {k: v[j] for k, v in new.items()}
                frame.update({k: v[j] for k, v in cams.items()})
                w.add_frame(frame)
            ds.cache.clear()
            w.save_episode(
                task=ds.episode_task(e),
                collect_time_s=meta[L.EP_COLLECT_TIME],
                reset_time_s=meta[L.EP_RESET_TIME],
            )
    return Dataset(dst)
