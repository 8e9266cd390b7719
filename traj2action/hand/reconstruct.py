"""Sessions -> human episodes: 2D keypoints per static view (MediaPipe, or the session's own), a multi-view
MANO fit, and one dataset episode per session with the endpoint trajectory, keypoints, MANO parameters and
per-frame fit quality (docs/hand.md)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from traj2action import constants as C
from traj2action.calib.camera import CalibrationError, Camera, select_cameras
from traj2action.config import frozen
from traj2action.geometry import hand_endpoint

from .detect import DetectorConfig, HandDetector
from .fit import FitConfig, FitResult, MultiViewFitter
from .mano import MANO21_TO_MEDIAPIPE, NUM_KEYPOINTS, ManoLayer
from .session import Session

HAND_PREFIX = "observation.hand."
MANO_POSE = HAND_PREFIX + "mano_pose"
MANO_TRANSL = HAND_PREFIX + "mano_transl"
REPROJECTION_ERROR = HAND_PREFIX + "reprojection_error_px"
NUM_VIEWS = HAND_PREFIX + "num_views"
VALID = HAND_PREFIX + "valid"
INTERPOLATED = HAND_PREFIX + "interpolated"


@frozen
class ReconstructConfig:
    fit: FitConfig = FitConfig()
    detector: DetectorConfig = DetectorConfig()
    gap_fill: Literal["interpolate", "hold"] = "interpolate"  # frames not fitted (always flagged)
    image_size: tuple[int, int] | None = None  # (height, width) of the stored videos; None: as recorded
    use_session_keypoints: bool = True  # keypoints_2d.npz in a session replaces the detector


@dataclass(frozen=True)
class DatasetLayout:
    """What the sessions of one dataset must share: the frame rate, the stored image size (H, W), whether
    there is an ego view, and the environment state's size (simulated sessions' scene; 0 for real ones)."""

    fps: float
    image_size: tuple[int, int]
    with_ego: bool
    environment_state_dim: int = 0


def hand_features(
    image_size: tuple[int, int], with_ego: bool, environment_state_dim: int = 0
) -> dict[str, Any]:
    """The human dataset schema written by reconstruction."""
    from traj2action.data import human_features

    def feature(dtype: str, *shape: int) -> dict[str, Any]:
        return {"dtype": dtype, "shape": list(shape), "names": None}

    extra = {
        C.HAND_KEYPOINTS_3D: feature("float32", NUM_KEYPOINTS, 3),
        MANO_POSE: feature("float32", 48),
        MANO_TRANSL: feature("float32", 3),
        REPROJECTION_ERROR: feature("float32", 1),
        NUM_VIEWS: feature("int64", 1),
        VALID: feature("bool", 1),
        INTERPOLATED: feature("bool", 1),
    }
    cams = C.CAMERAS if with_ego else ("left",)
    return human_features(image_size, cams, extra=extra, environment_state_dim=environment_state_dim)


def scene_dim(session: Session) -> int:
    """The environment state's size a session gives its episode: 7 per body of its scene, else 0."""
    scene = session.scene()
    return 0 if scene is None else scene.shape[1] * C.BODY_POSE_DIM


def environment_state(scene: np.ndarray, endpoint: np.ndarray) -> np.ndarray:
    """(T, bodies * 7) the scene's world poses (T, bodies, 7) relative to the *reconstructed* endpoint (T, 3),
    as the simulation records them: a policy sees the objects from where the trajectory says the hand is."""
    rel = scene.copy()
    rel[..., :3] -= endpoint[:, None]
    return rel.reshape(len(rel), -1)


def check_calibration(session: Session, cameras: Mapping[str, Camera]) -> list[Camera]:
    """The calibrated static cameras of the session, in its order; names and image sizes must match."""
    cams = select_cameras(cameras, session.meta.static_cameras, str(session.root))
    for cam in cams:
        first = next(session.cameras[cam.name].frames())
        h, w = first.shape[:2]
        if (w, h) != tuple(cam.image_size):
            raise CalibrationError(
                f"{session.root}: camera {cam.name!r} records {w}x{h} frames but was calibrated at "
                f"{cam.image_size[0]}x{cam.image_size[1]}"
            )
    return cams


def detect_keypoints(
    session: Session, detector_factory: Callable[[str], HandDetector], progress: bool = False
) -> dict[str, np.ndarray]:
    """Camera -> (N_camera, 21, 3) [u, v, confidence] in MediaPipe order; confidence 0 where not found."""
    out = {}
    for name in session.meta.static_cameras:
        cam = session.cameras[name]
        detector = detector_factory(name)
        kp = np.zeros((cam.num_frames, NUM_KEYPOINTS, 3))
        frames = cam.frames()
        if progress:
            from tqdm import tqdm

            frames = tqdm(frames, total=cam.num_frames, desc=f"detect {name}", unit="frame")
        for i, (img, ts) in enumerate(zip(frames, cam.timestamps, strict=False)):
            found = detector.detect(img, round(1000 * ts))
            if found is not None:
                kp[i] = found
        if hasattr(detector, "close"):
            detector.close()
        out[name] = kp
    return out


def synced_keypoints(session: Session, per_camera: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per-camera detections (MediaPipe order) -> (N, V, 21, 3) on the reference timeline, MANO-21 order;
    frames where a camera has no synchronised frame get confidence 0."""
    index = session.sync()
    names = session.meta.static_cameras
    out = np.zeros((session.num_frames, len(names), NUM_KEYPOINTS, 3))
    for v, name in enumerate(names):
        idx = index[name]
        ok = idx >= 0
        out[ok, v] = per_camera[name][idx[ok]][:, list(MANO21_TO_MEDIAPIPE)]
    return out


def fill_gaps(values: np.ndarray, valid: np.ndarray, mode: str) -> np.ndarray:
    """(T, ...) values with unusable rows where ``~valid`` -> rows filled by linear interpolation between
    the neighbouring valid rows (``interpolate``) or the last valid row (``hold``); ends take the nearest."""
    if not valid.any():
        raise ValueError("no valid frame to fill from")
    t = np.arange(len(values))
    good = np.flatnonzero(valid)
    flat = values.reshape(len(values), -1)
    if mode == "interpolate":
        filled = np.stack([np.interp(t, good, flat[good, k]) for k in range(flat.shape[1])], axis=1)
    elif mode == "hold":
        last = np.maximum.accumulate(np.where(valid, t, -1))
        filled = flat[np.where(last >= 0, last, good[0])]
    else:
        raise ValueError(f"unknown gap fill {mode!r}; use 'interpolate' or 'hold'")
    return filled.reshape(values.shape)


@dataclass(frozen=True)
class EpisodeArrays:
    """What one session contributes, per frame (T frames), gaps filled and flagged."""

    endpoint: np.ndarray  # (T, 3)
    keypoints_3d: np.ndarray  # (T, 21, 3)
    mano_pose: np.ndarray  # (T, 48)
    mano_transl: np.ndarray  # (T, 3)
    reprojection_error_px: np.ndarray  # (T,), -1 where not fitted
    num_views: np.ndarray  # (T,)
    valid: np.ndarray  # (T,) bool
    interpolated: np.ndarray  # (T,) bool


def episode_arrays(fit: FitResult, gap_fill: str) -> EpisodeArrays:
    valid = fit.valid
    kp = fill_gaps(np.nan_to_num(fit.keypoints_3d), valid, gap_fill)
    pose = fill_gaps(np.nan_to_num(np.concatenate([fit.global_orient, fit.hand_pose], 1)), valid, "hold")
    transl = fill_gaps(np.nan_to_num(fit.transl), valid, "hold")
    return EpisodeArrays(
        endpoint=hand_endpoint(kp),
        keypoints_3d=kp,
        mano_pose=pose,
        mano_transl=transl,
        reprojection_error_px=np.where(valid, np.nan_to_num(fit.reprojection_error_px), -1.0),
        num_views=fit.num_views,
        valid=valid,
        interpolated=~valid,
    )


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if img.shape[:2] == tuple(size):
        return img
    return cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def write_episode(writer, session: Session, arrays: EpisodeArrays, image_size: tuple[int, int]) -> int:
    """Add the session's frames (left + ego videos at ``image_size`` (H, W), hand features) and save them
    as one episode."""
    meta = session.meta
    names = [meta.left_camera, *([meta.ego_camera] if meta.ego_camera else [])]
    last_ego = None
    scene = session.scene()
    env = None if scene is None else environment_state(scene, arrays.endpoint).astype(np.float32)
    for t, frames in enumerate(session.synced_frames(names)):
        row = {
            f"{C.IMAGE_PREFIX}left": _resize(frames[meta.left_camera], image_size),
            C.TRAJECTORY_STATE: arrays.endpoint[t].astype(np.float32),
            C.HAND_KEYPOINTS_3D: arrays.keypoints_3d[t].astype(np.float32),
            MANO_POSE: arrays.mano_pose[t].astype(np.float32),
            MANO_TRANSL: arrays.mano_transl[t].astype(np.float32),
            REPROJECTION_ERROR: np.array([arrays.reprojection_error_px[t]], np.float32),
            NUM_VIEWS: np.array([arrays.num_views[t]], np.int64),
            VALID: np.array([arrays.valid[t]]),
            INTERPOLATED: np.array([arrays.interpolated[t]]),
        }
        if env is not None:
            row[C.ENVIRONMENT_STATE] = env[t]
        if meta.ego_camera:
            ego = frames[meta.ego_camera]
            # An ego frame missing from the sync repeats the previous one (black before the first).
            if ego is None:
                ego = last_ego if last_ego is not None else np.zeros_like(frames[meta.left_camera])
            last_ego = ego
            row[f"{C.IMAGE_PREFIX}ego"] = _resize(ego, image_size)
        writer.add_frame(row)
    return writer.save_episode(meta.task, collect_time_s=meta.collect_time_s, reset_time_s=meta.reset_time_s)


def session_keypoints(
    session: Session,
    config: ReconstructConfig,
    detector_factory: Callable[[str], HandDetector] | None = None,
    progress: bool = False,
) -> np.ndarray:
    """(N, V, 21, 3) keypoints of the static views on the reference timeline, MANO-21 order: the session's
    own ``keypoints_2d.npz`` (unless ``config.use_session_keypoints`` is off), else the detector's."""
    per_camera = session.keypoints_2d() if config.use_session_keypoints else None
    if per_camera is None:
        if detector_factory is None:
            raise ValueError(f"{session.root}: no keypoints_2d.npz and no detector")
        per_camera = detect_keypoints(session, detector_factory, progress)
    return synced_keypoints(session, per_camera)


def _write_report(path: Path, session: Session, cams: Sequence[Camera], fit: FitResult, arrays, kp) -> Path:
    """The check picture of one session: the left view at its median-error frame."""
    from .report import fit_report, report_frame

    shown = report_frame(fit)
    left = session.meta.left_camera
    view = session.meta.static_cameras.index(left)
    frame = next(f[left] for t, f in enumerate(session.synced_frames([left])) if t == shown)
    return fit_report(
        path,
        fit,
        arrays.endpoint,
        session.meta.fps,
        shown,
        frame,
        cams[view],
        kp[shown, view],
        session.root.name,
    )


@dataclass(frozen=True)
class SessionFit:
    """One session's reconstruction before it is written: the fit, its keypoints (N, V, 21, 3), the
    episode arrays (None if no frame could be fitted) and the summary entry (or the skip reason)."""

    fit: FitResult
    keypoints: np.ndarray
    arrays: EpisodeArrays | None
    summary: dict[str, Any]


def fit_session(
    session: Session,
    cameras: Mapping[str, Camera],
    layer: ManoLayer,
    config: ReconstructConfig,
    detector_factory: Callable[[str], HandDetector] | None = None,
    progress: bool = False,
) -> SessionFit:
    """Keypoints, fit and episode arrays of one session: the work of one job of a corpus."""
    cams = check_calibration(session, cameras)
    kp = session_keypoints(session, config, detector_factory, progress)
    fit = MultiViewFitter(layer, cams, config.fit).fit(kp, progress=progress)
    if not fit.valid.any():
        reason = {"session": str(session.root), "reason": "no frame has two usable views of the hand"}
        return SessionFit(fit, kp, None, reason)
    ok = fit.valid
    summary = {
        "session": str(session.root),
        "frames": len(ok),
        "fitted_frames": int(ok.sum()),
        "gap_frames": int((~ok).sum()),
        "median_reprojection_error_px": float(np.median(fit.reprojection_error_px[ok])),
    }
    return SessionFit(fit, kp, episode_arrays(fit, config.gap_fill), summary)


def dataset_layout(sessions: Sequence[Session], config: ReconstructConfig) -> DatasetLayout:
    """The layout of the dataset the sessions make; sessions of different frame rates, or with scenes of
    different sizes (or some with a scene and some without), cannot share one."""
    if not sessions:
        raise ValueError("no sessions to reconstruct")
    fps = {s.meta.fps for s in sessions}
    if len(fps) != 1:
        raise ValueError(f"sessions have different frame rates {sorted(fps)}; one dataset has one fps")
    dims = {scene_dim(s) for s in sessions}
    if len(dims) != 1:
        raise ValueError(
            f"sessions have scenes of different sizes {sorted(dims)} (0: no scene.npz); one dataset has one "
            "environment state"
        )
    first = sessions[0]
    size = config.image_size or next(first.cameras[first.meta.left_camera].frames()).shape[:2]
    return DatasetLayout(fps.pop(), tuple(size), first.meta.ego_camera is not None, dims.pop())


def open_writer(out: Path, layout: DatasetLayout, append: bool):
    """The human dataset to write into: ``out`` extended (``append``) or created."""
    from traj2action.data import DatasetWriter

    if append and out.exists():
        return DatasetWriter.open(out)
    features = hand_features(layout.image_size, layout.with_ego, layout.environment_state_dim)
    return DatasetWriter.create(out, fps=layout.fps, embodiment="human", features=features)


def write_session(
    writer,
    session: Session,
    cameras: Mapping[str, Camera],
    result: SessionFit,
    size: tuple[int, int],
    report_dir: str | Path | None,
) -> dict[str, Any]:
    """Write one fitted session as the next episode (and its check picture); returns its summary entry."""
    index = write_episode(writer, session, result.arrays, size)
    if report_dir is not None:
        cams = check_calibration(session, cameras)
        path = Path(report_dir) / f"episode_{index:06d}.png"
        _write_report(path, session, cams, result.fit, result.arrays, result.keypoints)
    return {**result.summary, "episode_index": int(index)}


def reconstruct(
    sessions: Sequence[Session],
    cameras: Mapping[str, Camera],
    layer: ManoLayer,
    out: str | Path,
    config: ReconstructConfig,
    detector_factory: Callable[[str], HandDetector] | None = None,
    append: bool = False,
    progress: bool = True,
    report_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Write one episode per session into the human dataset ``out``, in this process; returns a summary
    per session. With ``report_dir``, also a check picture per episode (``traj2action.hand.report``).
    ``traj2action.hand.corpus`` runs the same per session as parallel, resumable jobs.

    A session where no frame could be fitted is skipped (listed with the reason); the others are kept."""
    layout = dataset_layout(sessions, config)
    out = Path(out)
    writer = open_writer(out, layout, append)
    summary: dict[str, Any] = {"dataset": str(out), "episodes": [], "skipped": []}
    try:
        for session in sessions:
            if (session.meta.ego_camera is not None) != layout.with_ego:
                summary["skipped"].append(
                    {"session": str(session.root), "reason": "ego camera presence differs"}
                )
                continue
            result = fit_session(session, cameras, layer, config, detector_factory, progress)
            if result.arrays is None:
                summary["skipped"].append(result.summary)
                continue
            entry = write_session(writer, session, cameras, result, layout.image_size, report_dir)
            summary["episodes"].append(entry)
    finally:
        writer.close()
    return summary
