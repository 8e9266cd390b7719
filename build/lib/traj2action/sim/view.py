"""Pictures of what the cameras see: one PNG per camera plus a labelled sheet, and episode replays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from traj2action.constants import IMAGE_PREFIX
from traj2action.sim.env import SimEnv
from traj2action.sim.scene import ALL_CAMERAS


def write_views(
    task: str, out: str | Path, embodiment: str = "robot", size: int = 256, config_index: int = 0
) -> list[Path]:
    """Render every camera of ``task`` at evaluation configuration ``config_index``; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = SimEnv(task, embodiment=embodiment, image_size=size, render=False, cameras=ALL_CAMERAS)
    env.reset(options={"config_index": config_index})
    images = {cam: env.render_camera(cam) for cam in ALL_CAMERAS}
    text = env.task_text
    env.close()
    paths = []
    for cam, img in images.items():
        path = out / f"{task}_{embodiment}_{cam}.png"
        plt.imsave(path, img)
        paths.append(path)
    fig, axes = plt.subplots(1, len(images), figsize=(2.2 * len(images), 2.5), dpi=72)
    for ax, (cam, img) in zip(axes, images.items(), strict=True):
        ax.imshow(img)
        ax.set_title(cam, fontsize=9)
        ax.axis("off")
    fig.suptitle(f"{task} ({embodiment}): {text}", fontsize=9)
    fig.tight_layout()
    sheet = out / f"{task}_{embodiment}.png"
    fig.savefig(sheet)
    plt.close(fig)
    return [sheet, *paths]


def replay(dataset: str | Path, episode: int, out: str | Path) -> Path:
    """An mp4 of one episode with every camera of the dataset side by side."""
    from traj2action.data import Dataset
    from traj2action.data.video import encode_frames

    ds = Dataset(dataset)
    if not 0 <= episode < ds.num_episodes:
        raise ValueError(f"{dataset}: episode {episode} out of range 0..{ds.num_episodes - 1}")
    cams = [k for k, ft in ds.features.items() if k.startswith(IMAGE_PREFIX) and ft["dtype"] == "video"]
    if not cams:
        raise ValueError(f"{dataset}: no camera features to replay")
    frames = np.concatenate([ds.episode_frames(k, episode) for k in cams], axis=2)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    encode_frames(out, frames, fps=ds.fps)
    return out
