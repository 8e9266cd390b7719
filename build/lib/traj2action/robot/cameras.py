"""Camera backends: USB cameras through OpenCV, Intel RealSense through ``pyrealsense2``.

Each camera grabs on its own thread and ``read()`` returns the newest frame, so reading several cameras in
a 30 Hz loop costs no waiting and the frames of one tick are at most one frame period apart. A camera
that delivers nothing for ``timeout_s`` raises ``CameraError`` instead of repeating a stale frame.
"""

from __future__ import annotations

import abc
import threading
import time
from typing import Any

import numpy as np

from .config import CameraConfig
from .interfaces import CameraError, require


class ThreadedCamera(abc.ABC):
    """Base: subclasses implement ``_open``, ``_grab`` (-> RGB uint8 (H, W, 3) or None) and ``_close``."""

    def __init__(self, cfg: CameraConfig):
        self.cfg = cfg
        self.name = cfg.name
        self._frame: np.ndarray | None = None
        self._stamp = 0.0
        self._error: str | None = None
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._thread: threading.Thread | None = None

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _grab(self) -> np.ndarray | None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    def connect(self) -> None:
        self._open()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while self._running.is_set():
            try:
                frame = self._grab()
            except Exception as e:
                self._error = f"{type(e).__name__}: {e}"
                return
            if frame is not None:
                with self._lock:
                    self._frame, self._stamp = frame, time.monotonic()

    def read(self) -> np.ndarray:
        """Newest RGB frame; waits up to ``timeout_s`` for the first one."""
        deadline = time.monotonic() + self.cfg.timeout_s
        while True:
            with self._lock:
                frame, stamp = self._frame, self._stamp
            now = time.monotonic()
            if frame is not None and now - stamp <= self.cfg.timeout_s:
                return frame
            if self._error is not None or now >= deadline:
                why = self._error or f"no new frame for {self.cfg.timeout_s} s"
                raise CameraError(f"camera {self.name!r} ({self.cfg.backend}): {why}")
            time.sleep(0.002)

    def disconnect(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
        self._close()


class OpenCVCamera(ThreadedCamera):
    def _open(self) -> None:
        import cv2

        device: Any = int(self.cfg.device) if self.cfg.device.isdigit() else self.cfg.device
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise CameraError(f"camera {self.name!r}: OpenCV cannot open device {self.cfg.device!r}")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
        self._cap.set(cv2.CAP_PROP_FPS, self.cfg.fps)

    def _grab(self) -> np.ndarray | None:
        import cv2

        ok, bgr = self._cap.read()
        if not ok:
            raise CameraError(f"device {self.cfg.device!r} returned no frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _close(self) -> None:
        self._cap.release()


class RealSenseCamera(ThreadedCamera):
    def _open(self) -> None:
        rs = require("pyrealsense2", "realsense", "pyrealsense2")
        self._rs = rs
        self._pipeline = rs.pipeline()
        config = rs.config()
        if self.cfg.serial:
            config.enable_device(self.cfg.serial)
        config.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8, self.cfg.fps)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as e:
            raise CameraError(
                f"camera {self.name!r}: RealSense {self.cfg.serial or '(any)'} did not start: {e}"
            ) from e
        stream = profile.get_stream(rs.stream.color).as_video_stream_profile()
        i = stream.get_intrinsics()
        self.intrinsics = {
            "width": i.width,
            "height": i.height,
            "fx": i.fx,
            "fy": i.fy,
            "cx": i.ppx,
            "cy": i.ppy,
        }

    def _grab(self) -> np.ndarray | None:
        try:
            frames = self._pipeline.wait_for_frames(int(self.cfg.timeout_s * 1000))
        except RuntimeError:  # a timeout; read() reports it once no frame came for timeout_s
            return None
        color = frames.get_color_frame()
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy()

    def _close(self) -> None:
        self._pipeline.stop()


def make_camera(cfg: CameraConfig) -> ThreadedCamera:
    backends = {"opencv": OpenCVCamera, "realsense": RealSenseCamera}
    if cfg.backend not in backends:
        raise ValueError(f"camera {cfg.name!r}: unknown backend {cfg.backend!r}; known: {sorted(backends)}")
    return backends[cfg.backend](cfg)
