"""Normalisation statistics: per-feature mean/std/min/max/count, pooling, and the training ``Stats``.

Pooling rules (docs/architecture.md): ``observation.trajectory_state`` and ``trajectory`` are pooled over
human and robot datasets; ``action``, ``observation.state`` and ``observation.environment_state`` come from
robot datasets only. ``trajectory`` (the future chunk) is a sequence of trajectory-state values, so its
stats are those of the per-frame trajectory state (every chunk element is one such value; time padding
repeats real values). Stats are plain JSON (lists of floats), so a model stores them in its checkpoint.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from traj2action import constants as C

STAT_KEYS = ("mean", "std", "min", "max", "count")


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over axis 0 of an (N, ...) array (float64)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] == 0:
        raise ValueError("no values to compute stats from")
    return {
        "mean": v.mean(0),
        "std": v.std(0),
        "min": v.min(0),
        "max": v.max(0),
        "count": np.array([v.shape[0]], dtype=np.int64),
    }


def image_stats(frames: np.ndarray, max_frames: int = 64) -> dict[str, np.ndarray]:
    """LeRobot-style image stats: (3, 1, 1) per channel in [0, 1], from a frame subsample."""
    n = frames.shape[0]
    idx = np.linspace(0, n - 1, min(n, max_frames)).round().astype(int)
    step = max(1, min(frames.shape[1], frames.shape[2]) // 64)
    sub = frames[idx, ::step, ::step].astype(np.float64) / 255.0  # (n, h, w, 3)
    flat = sub.reshape(-1, 3)

    def shape(x):
        return x.reshape(3, 1, 1)

    return {
        "mean": shape(flat.mean(0)),
        "std": shape(flat.std(0)),
        "min": shape(flat.min(0)),
        "max": shape(flat.max(0)),
        "count": np.array([len(idx)], dtype=np.int64),
    }


def aggregate(stats: Iterable[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Pool several stats of one feature: count-weighted mean and the pooled (parallel) variance."""
    items = [{k: np.asarray(s[k], dtype=np.float64) for k in STAT_KEYS} for s in stats]
    if not items:
        raise ValueError("nothing to aggregate")
    counts = np.array([float(s["count"].reshape(-1)[0]) for s in items])
    total = counts.sum()
    w = counts / total
    means = np.stack([s["mean"] for s in items])
    wb = w.reshape((-1,) + (1,) * (means.ndim - 1))
    mean = (wb * means).sum(0)
    var = (wb * (np.stack([s["std"] for s in items]) ** 2 + (means - mean) ** 2)).sum(0)
    return {
        "mean": mean,
        "std": np.sqrt(np.maximum(var, 0.0)),
        "min": np.min(np.stack([s["min"] for s in items]), 0),
        "max": np.max(np.stack([s["max"] for s in items]), 0),
        "count": np.array([int(total)], dtype=np.int64),
    }


def to_json(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


@dataclass
class Stats:
    """key -> {"mean", "std", "min", "max", "count"} as lists; JSON-serialisable (``to_dict``/``from_dict``)."""

    features: dict[str, dict[str, list]] = field(default_factory=dict)

    def __getitem__(self, key: str) -> dict[str, list]:
        return self.features[key]

    def __contains__(self, key: object) -> bool:
        return key in self.features

    def keys(self):
        return self.features.keys()

    def items(self):
        return self.features.items()

    def array(self, key: str, stat: str) -> np.ndarray:
        return np.asarray(self.features[key][stat], dtype=np.float32)

    def to_dict(self) -> dict[str, dict[str, list]]:
        return json.loads(json.dumps(self.features))

    @classmethod
    def from_dict(cls, data: Mapping[str, Mapping[str, Any]]) -> Stats:
        return cls({k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in data.items()})

    def to_json(self) -> str:
        return json.dumps(self.features)

    @classmethod
    def from_json(cls, text: str) -> Stats:
        return cls.from_dict(json.loads(text))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.features, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> Stats:
        return cls.from_json(Path(path).read_text())


ROBOT_ONLY = (C.STATE, C.ACTION, C.ENVIRONMENT_STATE)
POOLED = (C.TRAJECTORY_STATE,)


def dataset_feature_stats(ds, key: str) -> dict[str, np.ndarray]:
    """Exact stats of one non-video feature over every frame of a dataset."""
    return feature_stats(ds.column(key))


def trajectory_offset_stats(samples: Any) -> dict[str, list]:
    """Stats of ``C.TRAJECTORY_OFFSET``: each chunk step's point less the current endpoint over every item
    of ``samples`` (a :class:`~traj2action.data.loader.TrajectoryDataset`, human and robot frames pooled
    like the trajectory's), (H, 3) flattened to H * 3 values a field."""
    offsets = samples.trajectory_offsets()  # (N, H, 3)
    key = C.TRAJECTORY_OFFSET
    return to_json({key: feature_stats(offsets.reshape(len(offsets), -1))})[key]


def compute_stats(datasets: Iterable[Any]) -> Stats:
    """Training stats over one or several :class:`~traj2action.data.Dataset` (pooling rules above)."""
    datasets = list(datasets)
    parts: dict[str, list[dict[str, np.ndarray]]] = {}
    for ds in datasets:
        if ds.num_frames == 0:
            continue
        for key in POOLED:
            if key in ds.features:
                parts.setdefault(key, []).append(dataset_feature_stats(ds, key))
        if ds.embodiment == "robot":
            for key in ROBOT_ONLY:
                if key in ds.features:
                    parts.setdefault(key, []).append(dataset_feature_stats(ds, key))
    out = {k: aggregate(v) for k, v in parts.items()}
    if C.TRAJECTORY_STATE in out:
        out[C.TRAJECTORY] = dict(out[C.TRAJECTORY_STATE])
    return Stats.from_dict(to_json(out))
