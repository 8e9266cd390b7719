"""Human recording sessions on disk: synchronised frames of the static cameras (+ an optional ego camera).

The format is documented in ``docs/hand.md``; the recorder (``traj2action record human``) and the simulated
human write it through :class:`SessionWriter`, and ``traj2action hand reconstruct`` reads it through
:func:`load_session`. One session directory holds one demonstration (one episode).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from traj2action import constants as C
from traj2action.files import FileFormatError, read_json_object

SESSION_FILE = "session.json"
SESSION_FORMAT = "traj2action-session"
SESSION_VERSION = 1
VIDEO_FILE = "video.mp4"
FRAMES_DIR = "frames"
TIMESTAMPS_FILE = "timestamps.npy"
KEYPOINTS_FILE = "keypoints_2d.npz"
GROUND_TRUTH_FILE = "ground_truth.npz"
SCENE_FILE = "scene.npz"  # simulated sessions: the objects' world poses, (N, bodies, 7) ``body_poses``
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")
NUM_KEYPOINTS = C.NUM_HAND_KEYPOINTS


class SessionError(ValueError):
    """A session directory does not follow the format; the message names the file and the field."""

    def __init__(self, path: str | Path, message: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


@dataclass(frozen=True)
class SessionMeta:
    """The contents of ``session.json``."""

    fps: float
    task: str
    static_cameras: tuple[str, ...]
    left_camera: str
    ego_camera: str | None = None
    hand: str = "right"
    collect_time_s: float = 0.0
    reset_time_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "fps": self.fps,
            "task": self.task,
            "static_cameras": list(self.static_cameras),
            "left_camera": self.left_camera,
            "ego_camera": self.ego_camera,
            "hand": self.hand,
            "collect_time_s": self.collect_time_s,
            "reset_time_s": self.reset_time_s,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], path: Path) -> SessionMeta:
        if data.get("format") != SESSION_FORMAT:
            raise SessionError(path, f"field 'format' must be {SESSION_FORMAT!r}, got {data.get('format')!r}")
        if int(data.get("version", -1)) != SESSION_VERSION:
            raise SessionError(path, f"field 'version': unsupported version {data.get('version')!r}")
        for key in ("fps", "task", "static_cameras", "left_camera"):
            if key not in data:
                raise SessionError(path, f"missing field {key!r}")
        static = tuple(str(c) for c in data["static_cameras"])
        if len(static) < 2:
            raise SessionError(
                path, f"field 'static_cameras': need at least two static cameras, got {static}"
            )
        if data["left_camera"] not in static:
            raise SessionError(path, f"field 'left_camera' {data['left_camera']!r} is not one of {static}")
        if data.get("hand", "right") not in ("left", "right"):
            raise SessionError(path, f"field 'hand' must be 'left' or 'right', got {data['hand']!r}")
        fps = float(data["fps"])
        if not fps > 0:
            raise SessionError(path, f"field 'fps' must be positive, got {fps}")
        return cls(
            fps=fps,
            task=str(data["task"]),
            static_cameras=static,
            left_camera=str(data["left_camera"]),
            ego_camera=data.get("ego_camera"),
            hand=str(data.get("hand", "right")),
            collect_time_s=float(data.get("collect_time_s", 0.0)),
            reset_time_s=float(data.get("reset_time_s", 0.0)),
        )


@dataclass(frozen=True)
class CameraStream:
    """One camera's frames: an mp4 or a folder of numbered images, with per-frame timestamps (s)."""

    name: str
    source: Path  # video file or frame folder
    timestamps: np.ndarray  # (N,) float64 seconds, strictly increasing

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)

    def frames(self) -> Iterator[np.ndarray]:
        """Yield RGB uint8 (H, W, 3) frames in order."""
        if self.source.is_dir():
            for f in _frame_files(self.source):
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise SessionError(f, "cannot decode image")
                yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            return
        try:
            with av.open(str(self.source)) as container:
                for frame in container.decode(video=0):
                    yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            raise SessionError(self.source, f"cannot decode video: {e}") from e


def _frame_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)


def _count_video_frames(path: Path) -> int:
    """Frames in an mp4: the container's count when it has one, else the non-empty packets."""
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if stream.frames:
                return int(stream.frames)
            return sum(1 for packet in container.demux(stream) if packet.size)
    except (av.error.FFmpegError, IndexError) as e:
        raise SessionError(path, f"cannot read video: {e}") from e


def _open_camera(root: Path, name: str, fps: float) -> CameraStream:
    cam_dir = root / name
    video, frames = cam_dir / VIDEO_FILE, cam_dir / FRAMES_DIR
    if video.exists():
        source, n = video, _count_video_frames(video)
    elif frames.is_dir():
        source, n = frames, len(_frame_files(frames))
    else:
        raise SessionError(cam_dir, f"camera {name!r} has neither {VIDEO_FILE} nor a {FRAMES_DIR}/ folder")
    if n == 0:
        raise SessionError(source, f"camera {name!r} has no frames")
    ts_path = cam_dir / TIMESTAMPS_FILE
    if ts_path.exists():
        try:
            ts = np.load(ts_path).astype(np.float64).reshape(-1)
        except (ValueError, OSError) as e:
            raise SessionError(ts_path, f"cannot read timestamps: {e}") from e
        if len(ts) != n:
            raise SessionError(ts_path, f"{len(ts)} timestamps for {n} frames of camera {name!r}")
        if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
            raise SessionError(ts_path, "timestamps must be finite and strictly increasing")
    else:
        ts = np.arange(n, dtype=np.float64) / fps
    return CameraStream(name=name, source=source, timestamps=ts)


@dataclass(frozen=True)
class Session:
    root: Path
    meta: SessionMeta
    cameras: dict[str, CameraStream]  # static cameras + the ego camera

    @property
    def num_frames(self) -> int:
        """Frames on the reference timeline (the left camera's)."""
        return self.cameras[self.meta.left_camera].num_frames

    @property
    def timestamps(self) -> np.ndarray:
        return self.cameras[self.meta.left_camera].timestamps

    def sync(self) -> dict[str, np.ndarray]:
        """Camera -> (N,) int index of its frame nearest each reference timestamp, -1 if none within half a
        frame period (that camera is then missing for that frame)."""
        ref = self.timestamps
        out = {}
        for name, cam in self.cameras.items():
            idx = np.clip(np.searchsorted(cam.timestamps, ref), 0, cam.num_frames - 1)
            prev = np.clip(idx - 1, 0, cam.num_frames - 1)
            use_prev = np.abs(cam.timestamps[prev] - ref) < np.abs(cam.timestamps[idx] - ref)
            idx = np.where(use_prev, prev, idx)
            ok = np.abs(cam.timestamps[idx] - ref) <= 0.5 / self.meta.fps + 1e-9
            out[name] = np.where(ok, idx, -1)
        return out

    def synced_frames(self, names: Sequence[str]) -> Iterator[dict[str, np.ndarray | None]]:
        """Yield, per reference frame, camera -> RGB frame (None where the camera has no frame in sync)."""
        index = self.sync()
        iters = {n: self.cameras[n].frames() for n in names}
        current = {n: (-1, None) for n in names}
        for t in range(self.num_frames):
            out: dict[str, np.ndarray | None] = {}
            for n in names:
                want = int(index[n][t])
                pos, img = current[n]
                while want >= 0 and pos < want:
                    img = next(iters[n], None)
                    if img is None:
                        raise SessionError(self.cameras[n].source, f"ended before frame {want}")
                    pos += 1
                current[n] = (pos, img)
                out[n] = img if want >= 0 else None
            yield out

    def keypoints_2d(self) -> dict[str, np.ndarray] | None:
        """Precomputed detections, camera -> (N_cam, 21, 3) [u, v, confidence] in MediaPipe order, or None."""
        path = self.root / KEYPOINTS_FILE
        if not path.exists():
            return None
        try:
            with np.load(path) as data:
                out = {k: np.asarray(data[k], dtype=np.float64) for k in data.files}
        except (ValueError, OSError) as e:
            raise SessionError(path, f"cannot read keypoints: {e}") from e
        for cam in self.meta.static_cameras:
            if cam not in out:
                raise SessionError(path, f"no keypoints for static camera {cam!r}")
            kp = out[cam]
            if kp.shape != (self.cameras[cam].num_frames, NUM_KEYPOINTS, 3):
                raise SessionError(
                    path, f"field {cam!r}: expected ({self.cameras[cam].num_frames}, 21, 3), got {kp.shape}"
                )
        return out

    def ground_truth(self) -> dict[str, np.ndarray] | None:
        """Simulated sessions only: world-frame ``endpoint`` (N, 3) and ``keypoints_3d`` (N, 21, 3)."""
        path = self.root / GROUND_TRUTH_FILE
        if not path.exists():
            return None
        with np.load(path) as data:
            return {k: np.asarray(data[k]) for k in data.files}

    def scene(self) -> np.ndarray | None:
        """Simulated sessions only: (N, bodies, 7) world-frame pose of every task body per reference frame
        [position (3), quaternion xyzw (4)], in the task's body order; None for a real session."""
        path = self.root / SCENE_FILE
        if not path.exists():
            return None
        try:
            with np.load(path) as data:
                poses = np.asarray(data["body_poses"], dtype=np.float64)
        except (ValueError, OSError, KeyError) as e:
            raise SessionError(path, f"cannot read the scene's body_poses: {e}") from e
        if poses.ndim != 3 or poses.shape[0] != self.num_frames or poses.shape[2] != C.BODY_POSE_DIM:
            raise SessionError(
                path,
                f"body_poses: expected ({self.num_frames}, bodies, {C.BODY_POSE_DIM}), got {poses.shape}",
            )
        if not np.isfinite(poses).all():
            raise SessionError(path, "body_poses holds NaN or infinite values")
        return poses


def load_session(root: str | Path) -> Session:
    root = Path(root)
    meta_path = root / SESSION_FILE
    if not meta_path.exists():
        raise SessionError(root, f"not a session directory (no {SESSION_FILE})")
    try:
        data = read_json_object(meta_path, "session metadata")
    except FileFormatError as e:
        raise SessionError(meta_path, str(e).removeprefix(f"{meta_path}: ")) from None
    meta = SessionMeta.from_json(data, meta_path)
    names = [*meta.static_cameras, *([meta.ego_camera] if meta.ego_camera else [])]
    cameras = {n: _open_camera(root, n, meta.fps) for n in names}
    return Session(root=root, meta=meta, cameras=cameras)


def find_sessions(root: str | Path) -> list[Path]:
    """``root`` itself if it is a session, else its sub-directories that are (sorted)."""
    root = Path(root)
    if (root / SESSION_FILE).exists():
        return [root]
    found = sorted(p for p in root.iterdir() if (p / SESSION_FILE).exists()) if root.is_dir() else []
    if not found:
        raise SessionError(root, f"no {SESSION_FILE} here or in any sub-directory")
    return found


class SessionWriter:
    """Streams synchronised frames into a session directory (one libx264 mp4 per camera).

    ``add(frames, timestamp)`` takes camera -> RGB uint8 (H, W, 3) for every camera of the session.
    """

    def __init__(self, root: str | Path, meta: SessionMeta, crf: int = 18):
        self.root = Path(root)
        if (self.root / SESSION_FILE).exists():
            raise SessionError(self.root, "a session already exists here; refusing to overwrite it")
        self.meta = meta
        self.crf = crf
        self.names = [*meta.static_cameras, *([meta.ego_camera] if meta.ego_camera else [])]
        self._containers: dict[str, Any] = {}
        self._streams: dict[str, Any] = {}
        self._timestamps: dict[str, list[float]] = {n: [] for n in self.names}

    def _open(self, name: str, shape: tuple[int, ...]) -> None:
        if shape[0] % 2 or shape[1] % 2:
            raise ValueError(f"camera {name!r}: H.264 needs even frame sizes, got {shape[1]}x{shape[0]}")
        (self.root / name).mkdir(parents=True, exist_ok=True)
        container = av.open(str(self.root / name / VIDEO_FILE), "w")
        stream = container.add_stream("libx264", rate=round(self.meta.fps))
        stream.height, stream.width = shape[0], shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(self.crf)}
        self._containers[name], self._streams[name] = container, stream

    def add(self, frames: Mapping[str, np.ndarray], timestamp: float) -> None:
        missing = set(self.names) - set(frames)
        if missing:
            raise ValueError(f"frame at t={timestamp}: missing cameras {sorted(missing)}")
        for name in self.names:
            img = np.asarray(frames[name])
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"camera {name!r}: expected uint8 (H, W, 3), got {img.dtype} {img.shape}")
            if name not in self._streams:
                self._open(name, img.shape)
            stream = self._streams[name]
            if img.shape[:2] != (stream.height, stream.width):
                raise ValueError(f"camera {name!r}: frame size {img.shape[:2]} changed mid-session")
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            for packet in stream.encode(frame):
                self._containers[name].mux(packet)
            self._timestamps[name].append(float(timestamp))

    def close(
        self,
        keypoints_2d: Mapping[str, np.ndarray] | None = None,
        ground_truth: Mapping[str, np.ndarray] | None = None,
        scene: np.ndarray | None = None,
    ) -> Path:
        """Flush the videos, then write timestamps, optional detections / ground truth / scene (``Session.scene``) and ``session.json``
        last (so a crashed recording is never mistaken for a complete session)."""
        for name, stream in self._streams.items():
            for packet in stream.encode():
                self._containers[name].mux(packet)
            self._containers[name].close()
            np.save(self.root / name / TIMESTAMPS_FILE, np.asarray(self._timestamps[name], dtype=np.float64))
        if keypoints_2d is not None:
            np.savez_compressed(
                self.root / KEYPOINTS_FILE, **{k: np.asarray(v) for k, v in keypoints_2d.items()}
            )
        if ground_truth is not None:
            np.savez_compressed(
                self.root / GROUND_TRUTH_FILE, **{k: np.asarray(v) for k, v in ground_truth.items()}
            )
        if scene is not None:
            np.savez_compressed(self.root / SCENE_FILE, body_poses=np.asarray(scene, np.float64))
        (self.root / SESSION_FILE).write_text(json.dumps(self.meta.to_json(), indent=2) + "\n")
        return self.root
