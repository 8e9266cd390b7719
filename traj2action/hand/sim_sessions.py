"""Simulated human episodes (``traj2action sim collect --embodiment human``) as recording sessions, so the
reconstruction pipeline can be run on them and scored against the simulator's true endpoint.

The simulation stores every static camera's video, the 21 keypoints projected into each of them (MANO-21
order, exact) and the cameras in ``meta/cameras.json``; this turns one episode into a session directory
(docs/hand.md) with those projections as its ``keypoints_2d.npz`` (optionally with detector-like noise and
dropped views), the truth in ``ground_truth.npz`` and the objects' world poses in ``scene.npz`` (what a
state-based policy's prefix is made of, so reconstructed episodes can carry it too), and the cameras into
a calibration file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from traj2action import constants as C
from traj2action.calib.camera import CalibrationError, Camera
from traj2action.files import read_json_object

from .mano import MEDIAPIPE_TO_MANO21
from .session import SessionMeta, SessionWriter

CAMERAS_META = "meta/cameras.json"
KEYPOINTS_2D_PREFIX = "observation.hand.keypoints_2d."


def calibration_from_sim(dataset_root: str | Path) -> dict[str, Camera]:
    """The static cameras of a simulated dataset's ``meta/cameras.json`` as calibrated cameras."""
    path = Path(dataset_root) / CAMERAS_META
    if not path.exists():
        raise CalibrationError(f"{path}: not found (is this a simulated human dataset?)")
    data = read_json_object(path, "simulated camera file", CalibrationError)
    out = {}
    for name, c in data["cameras"].items():
        try:
            out[name] = Camera(
                name=name,
                image_size=(int(c["width"]), int(c["height"])),
                K=np.asarray(c["K"], dtype=np.float64),
                dist=np.zeros(5),
                T_world_camera=np.asarray(c["world_from_camera"], dtype=np.float64),
            )
        except KeyError as e:
            raise CalibrationError(f"{path}: camera {name!r} lacks field {e}") from e
    return out


def sim_episode_to_session(
    dataset_root: str | Path,
    episode: int,
    out: str | Path,
    noise_px: float = 0.0,
    missing: float = 0.0,
    seed: int = 0,
) -> Path:
    """Write episode ``episode`` of a simulated human dataset as a session at ``out``."""
    from traj2action.data import Dataset

    ds = Dataset(dataset_root)
    cameras = calibration_from_sim(dataset_root)
    static = tuple(cameras)
    if "left" not in static:
        raise CalibrationError(f"{dataset_root}: meta/cameras.json has no 'left' camera ({list(static)})")
    data = ds.episode(episode)
    for cam in static:
        if f"{KEYPOINTS_2D_PREFIX}{cam}" not in data:
            raise ValueError(f"{dataset_root}: episode {episode} has no {KEYPOINTS_2D_PREFIX}{cam}")
    rng = np.random.default_rng(seed)
    n = len(data[C.TRAJECTORY_STATE])
    keypoints = {}
    for cam in static:
        uv = data[f"{KEYPOINTS_2D_PREFIX}{cam}"].astype(np.float64) + rng.normal(0.0, noise_px, (n, 21, 2))
        w, h = cameras[cam].image_size
        inside = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
        seen = rng.random(n) >= missing
        conf = (inside & seen[:, None]).astype(np.float64)
        keypoints[cam] = np.concatenate([uv, conf[..., None]], -1)[:, list(MEDIAPIPE_TO_MANO21)]
    info = ds.episodes[episode]
    meta = SessionMeta(
        fps=float(ds.fps),
        task=ds.episode_task(episode),
        static_cameras=static,
        left_camera="left",
        ego_camera="ego" if f"{C.IMAGE_PREFIX}ego" in ds.features else None,
        collect_time_s=float(info.get("collect_time_s") or 0.0),
        reset_time_s=float(info.get("reset_time_s") or 0.0),
    )
    names = [*static, *([meta.ego_camera] if meta.ego_camera else [])]
    videos = {c: ds.frames(f"{C.IMAGE_PREFIX}{c}", episode) for c in names}
    writer = SessionWriter(out, meta)
    for t in range(n):
        writer.add({c: videos[c][t] for c in names}, t / meta.fps)
    truth = {"endpoint": data[C.TRAJECTORY_STATE], "keypoints_3d": data[C.HAND_KEYPOINTS_3D]}
    scene = None
    if C.ENVIRONMENT_STATE in data:  # endpoint-relative positions -> world poses
        scene = data[C.ENVIRONMENT_STATE].astype(np.float64).reshape(n, -1, C.BODY_POSE_DIM)
        scene[..., :3] += data[C.TRAJECTORY_STATE][:, None].astype(np.float64)
    return writer.close(keypoints_2d=keypoints, ground_truth=truth, scene=scene)
