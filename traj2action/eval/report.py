"""What an evaluation leaves on disk: ``report.json``, a few trial videos, and the trajectory plot."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from traj2action.files import atomic_write
from traj2action.robot.control_loop import EpisodeRecord

REPORT = "report.json"


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (``traj2action.files``), so a report is never half-written."""
    with atomic_write(Path(path), ".tmp.json") as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def write_videos(out_dir: Path, videos: Mapping[int, Sequence[np.ndarray]], fps: float) -> list[str]:
    """One mp4 per recorded trial; returns the paths relative to ``out_dir``."""
    from traj2action.data.video import encode_frames

    written = []
    for k, frames in sorted(videos.items()):
        if not frames:
            continue
        rel = f"videos/trial_{k:02d}.mp4"
        (out_dir / "videos").mkdir(parents=True, exist_ok=True)
        encode_frames(out_dir / rel, np.stack(frames), fps)
        written.append(rel)
    return written


def plot_trajectories(
    path: Path, records: Sequence[EpisodeRecord], trials: Sequence[int], title: str
) -> None:
    """Top (x-y) and side (x-z) views: the executed end-effector path of each trial and, dashed, every
    trajectory chunk the policy predicted along it (baselines predict none: only the chunk starts show)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(records)
    fig, axes = plt.subplots(n, 2, figsize=(9, 3.6 * n), squeeze=False)
    for row, (record, k) in enumerate(zip(records, trials, strict=True)):
        path_xyz = record.ee_path
        for col, (a, b, names) in enumerate(((0, 1, "xy"), (0, 2, "xz"))):
            ax = axes[row, col]
            ax.plot(path_xyz[:, a], path_xyz[:, b], color="k", lw=1.8, label="executed EE path")
            cmap = plt.get_cmap("viridis")
            for i, chunk in enumerate(record.chunks):
                colour = cmap(i / max(1, len(record.chunks) - 1))
                start = chunk.state[:3]
                ax.plot(start[a], start[b], "o", color=colour, ms=3)
                if chunk.trajectory is not None:
                    plan = np.vstack([start[None], chunk.trajectory[:, :3]])
                    ax.plot(plan[:, a], plan[:, b], "--", color=colour, lw=1.0)
            ax.set_xlabel(f"{names[0]} (m)")
            ax.set_ylabel(f"{names[1]} (m)")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"trial {k} ({'success' if record.success else record.stop_reason}), {names} view")
        if row == 0:
            axes[0, 0].plot([], [], "--", color="grey", label="predicted trajectory chunks")
            axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
