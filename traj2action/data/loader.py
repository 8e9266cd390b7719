"""Training samples from one or several datasets (human and robot), as a torch Dataset and DataLoader.

One sample (``docs/architecture.md``, "training samples"): images of the configured cameras at
``image_size`` with their masks, ``observation.state`` (zeros for human rows),
``observation.trajectory_state``, optionally ``observation.environment_state`` (human rows too, when their
dataset records it), the trajectory chunk (positions at ``t+s, t+2s, .., t+Hs`` with stride
``s = dataset fps / trajectory fps``), the action chunk (robot rows: ``H`` actions at the robot
*trajectory's* rate, action ``k`` moving the robot from frame ``t+ks`` to ``t+(k+1)s``, so it ends exactly
at trajectory point ``k``; at stride 1 the recorded actions, otherwise recomputed between the kept frames
as ``traj2action dataset resample`` does; zeros and all-padded for human rows), ``action_is_pad`` /
``trajectory_is_pad``, ``has_action``, ``task`` and ``embodiment``. A chunk running past the episode end
holds still: trajectory points repeat the last position, actions are a zero motion with the last gripper
command (docs/data.md, episode ends). Values are raw (not normalised).

``sample_weights(r)`` gives the weights of ``ratio`` mixing (a human sample with probability ``r``, frames
uniform within an embodiment; None: every frame uniformly); the trainer's sampler draws with them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from traj2action import constants as C
from traj2action.config import frozen

from .errors import DatasetError
from .reader import Dataset
from .resample import interval_actions
from .transforms import prepare_observation


@frozen
class LoaderConfig:
    """What one sample holds. How samples are drawn into batches (mixing, batch size, workers) is the
    trainer's (``train.data.make_dataloader``), the one loader that training and ``bench loader`` run."""

    image_size: int = 96
    cameras: tuple[str, ...] = C.CAMERAS
    chunk_size: int = C.CHUNK
    human_trajectory_fps: float = 30.0
    robot_trajectory_fps: float = 10.0
    images: bool = True  # False: state-only samples (no image keys)
    use_environment_state: bool = True  # include observation.environment_state when a dataset has it
    cache_mb: float = 512  # decoded-frame cache per dataset per worker


def _as_dataset(src: str | Path | Dataset, cache_mb: float) -> Dataset:
    return src if isinstance(src, Dataset) else Dataset(src, cache_mb=cache_mb)


class TrajectoryDataset(torch.utils.data.Dataset):
    """Map-style dataset over every frame of several LeRobot datasets; item i -> one sample dict."""

    def __init__(
        self,
        sources: Iterable[str | Path | Dataset],
        cfg: LoaderConfig | None = None,
        trajectory_fps: Sequence[float | None] | None = None,
    ):
        self.cfg = cfg = cfg or LoaderConfig()
        self.datasets = [_as_dataset(s, cfg.cache_mb) for s in sources]
        if not self.datasets:
            raise ValueError("no datasets given")
        tf = list(trajectory_fps) if trajectory_fps is not None else [None] * len(self.datasets)
        if len(tf) != len(self.datasets):
            raise ValueError(f"{len(tf)} trajectory fps for {len(self.datasets)} datasets")
        self.strides: list[int] = []
        env_dim = None
        for ds, fps in zip(self.datasets, tf, strict=True):
            info = ds.root / "meta/info.json"
            if C.TRAJECTORY_STATE not in ds.features:
                raise DatasetError(
                    info, C.TRAJECTORY_STATE, "every training dataset needs the trajectory state"
                )
            if ds.embodiment == "robot":
                for k in (C.STATE, C.ACTION):
                    if k not in ds.features:
                        raise DatasetError(info, k, "a robot dataset needs state and action")
            if cfg.use_environment_state and C.ENVIRONMENT_STATE in ds.features:
                d = int(np.prod(ds.features[C.ENVIRONMENT_STATE]["shape"]))
                if env_dim is not None and d != env_dim:
                    raise DatasetError(
                        info,
                        C.ENVIRONMENT_STATE,
                        f"dimension {d} differs from another dataset's {env_dim}",
                    )
                env_dim = d
            fps = fps or (cfg.robot_trajectory_fps if ds.embodiment == "robot" else cfg.human_trajectory_fps)
            stride = ds.fps / fps
            if fps > ds.fps + 1e-6 or abs(stride - round(stride)) > 1e-6:
                raise DatasetError(
                    info,
                    "fps",
                    f"trajectory fps {fps:g} must divide the dataset fps {ds.fps:g} (stride {stride:g})",
                )
            self.strides.append(round(stride))
        self.env_dim = env_dim
        self._offsets = np.cumsum([0] + [ds.num_frames for ds in self.datasets])
        self._ends = [
            ds.episode_bounds()[:, 1] if ds.num_episodes else np.zeros(0, np.int64) for ds in self.datasets
        ]
        self._tasks = [[ds.episode_task(k) for k in range(ds.num_episodes)] for ds in self.datasets]
        self._cam_keys = [f"{C.IMAGE_PREFIX}{c}" for c in cfg.cameras]

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def is_human(self) -> np.ndarray:
        """(len,) bool: which items come from human datasets."""
        return np.concatenate([np.full(ds.num_frames, ds.embodiment == "human") for ds in self.datasets])

    def sample_weights(self, human_ratio: float | None) -> np.ndarray:
        human = self.is_human
        if human_ratio is None:
            return np.ones(len(self), np.float64)
        if not 0.0 <= human_ratio <= 1.0:
            raise ValueError(f"human_ratio must be in [0, 1], got {human_ratio}")
        nh, nr = int(human.sum()), int((~human).sum())
        if (human_ratio > 0 and nh == 0) or (human_ratio < 1 and nr == 0):
            raise ValueError(
                f"human_ratio={human_ratio} needs both embodiments; have {nh} human and {nr} robot frames"
            )
        w = np.where(human, human_ratio / max(nh, 1), (1 - human_ratio) / max(nr, 1))
        return w

    def trajectory_offsets(self) -> np.ndarray:
        """(N, H, 3) float64: every item's trajectory chunk less its trajectory state, as ``__getitem__``
        builds the chunk (points past the episode end repeat its last), from the trajectory column alone."""
        h, out = self.cfg.chunk_size, []
        for ds, s in zip(self.datasets, self.strides, strict=True):
            col = np.asarray(ds.column(C.TRAJECTORY_STATE), dtype=np.float64)
            for a, b in ds.episode_bounds():
                t = np.arange(int(b - a))
                points = np.minimum(t[:, None] + s * np.arange(1, h + 1), len(t) - 1)  # (n, H)
                out.append(col[a + points] - col[a + t][:, None])
        return np.concatenate(out) if out else np.zeros((0, h, 3))

    def locate(self, i: int) -> tuple[int, int, int]:
        """item -> (dataset, episode, frame in episode)."""
        if not 0 <= i < len(self):
            raise IndexError(i)
        d = int(np.searchsorted(self._offsets, i, side="right") - 1)
        r = i - int(self._offsets[d])
        e = int(np.searchsorted(self._ends[d], r, side="right"))
        start = int(self.datasets[d].episode_bounds()[e, 0])
        return d, e, r - start

    def raw_frame(self, i: int) -> dict[str, Any]:
        """Item ``i``'s observation as a robot (or a human rig) would send it: uint8 (H, W, 3) images of
        the configured cameras the dataset has, the vectors it records, the task."""
        d, e, t = self.locate(int(i))
        return self._raw(d, e, t, int(self.datasets[d].episode_bounds()[e][0]))

    def _raw(self, d: int, e: int, t: int, a: int) -> dict[str, Any]:
        """:meth:`raw_frame` of frame ``t`` of episode ``e`` (starting at row ``a``) of dataset ``d``."""
        cfg = self.cfg
        ds = self.datasets[d]
        raw: dict[str, Any] = {C.TRAJECTORY_STATE: ds.column(C.TRAJECTORY_STATE)[a + t]}
        if cfg.images:
            for key in self._cam_keys:
                if key in ds.camera_keys:
                    raw[key] = ds.frames(key, e, [t])[0]
        if ds.embodiment == "robot":
            raw[C.STATE] = ds.column(C.STATE)[a + t]
        if self.env_dim is not None and C.ENVIRONMENT_STATE in ds.features:
            raw[C.ENVIRONMENT_STATE] = ds.column(C.ENVIRONMENT_STATE)[a + t].reshape(-1)
        raw[C.TASK] = self._tasks[d][e]
        return raw

    def __getitem__(self, i: int) -> dict[str, Any]:
        cfg = self.cfg
        d, e, t = self.locate(int(i))
        ds = self.datasets[d]
        a, b = ds.episode_bounds()[e]
        n = int(b - a)
        h = cfg.chunk_size
        # The observation goes through the server's transform (zero state for human rows, and zero
        # environment state for human sessions without a scene: image models only, see train.data).
        out = prepare_observation(
            self._raw(d, e, t, int(a)), cfg.image_size, cfg.cameras if cfg.images else (), self.env_dim
        )
        traj_col = ds.column(C.TRAJECTORY_STATE)
        s = self.strides[d]
        ti = t + s * np.arange(1, h + 1)
        out[C.TRAJECTORY_IS_PAD] = ti > n - 1
        out[C.TRAJECTORY] = traj_col[a + np.minimum(ti, n - 1)].astype(np.float32)
        if ds.embodiment == "robot":
            frames = t + s * np.arange(h)  # action k starts at frame t + ks and ends at trajectory point k
            out[C.ACTION_IS_PAD] = frames > n - 1
            kept = np.minimum(frames, n - 1)
            actions = ds.column(C.ACTION)[a:b]
            if s == 1:
                out[C.ACTION] = actions[kept].astype(np.float32)
                out[C.ACTION][out[C.ACTION_IS_PAD], :6] = 0.0  # hold still, last gripper command
                out[C.ACTION][out[C.ACTION_IS_PAD], 6] = actions[n - 1, 6]
            else:
                out[C.ACTION] = interval_actions(ds.column(C.STATE)[a:b], actions, kept, s)
            out[C.HAS_ACTION] = True
        else:
            out[C.ACTION_IS_PAD] = np.ones(h, bool)
            out[C.ACTION] = np.zeros((h, C.ACTION_DIM), np.float32)
            out[C.HAS_ACTION] = False
        out["embodiment"] = ds.embodiment
        return out
