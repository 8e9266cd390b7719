"""The console's web server: a small JSON API over the controllers, camera streams, dataset files and the
single-page app in ``static/``. Standard library only (``http.server``, one thread per request).

Frames reach the page as MJPEG (``multipart/x-mixed-replace``): the robot's worker thread encodes each
rendered view once into the :class:`FrameBuffer`; every open stream waits on it and sends the newest frame,
so a slow browser skips frames instead of slowing the control loop.
"""

from __future__ import annotations

import io
import json
import mimetypes
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np

from traj2action import constants as C

from .controllers import EvalController, FrameBuffer, RecordController

STATIC = Path(__file__).resolve().parent / "static"
HAND_KEYPOINTS_2D = "observation.hand.keypoints_2d."


class ConsoleError(ValueError):
    """A request the console refuses (400), with the reason shown on the page."""


class Console:
    """Everything the pages reach: the controllers, the frame buffers and the dataset roots."""

    def __init__(
        self,
        record: RecordController | None,
        evaluate: EvalController | None,
        data_roots: list[Path],
        record_frames: FrameBuffer,
        eval_frames: FrameBuffer,
    ):
        self.record, self.evaluate = record, evaluate
        self.data_roots = [Path(r).resolve() for r in data_roots]
        self.frames = {"record": record_frames, "eval": eval_frames}

    # -- datasets
    def datasets(self) -> list[str]:
        out = set()
        for root in self.data_roots:
            if (root / "meta" / "info.json").is_file():
                out.add(str(root))
            elif root.is_dir():
                out.update(str(p.parent.parent) for p in root.glob("*/meta/info.json"))
        return sorted(out)

    def _dataset(self, path: str):
        from traj2action.data import Dataset

        p = Path(path).resolve()
        if not any(p == r or p.is_relative_to(r) for r in self.data_roots):
            raise ConsoleError(
                f"{path} is not under the console's data roots {[str(r) for r in self.data_roots]}"
            )
        return Dataset(p)

    def dataset(self, path: str) -> dict[str, Any]:
        ds = self._dataset(path)
        cams = list(ds.camera_keys)
        episodes = []
        for e in ds.episodes:
            k = e["episode_index"]
            videos = {}
            for cam in cams:
                file, start, end = ds.video_span(cam, k)
                videos[cam] = {"file": str(file), "from": start, "to": end}
            episodes.append({**e, "videos": videos})
        return {
            "root": str(ds.root),
            "fps": ds.fps,
            "embodiment": ds.embodiment,
            "features": {k: v.get("shape") for k, v in ds.features.items()},
            "episodes": episodes,
        }

    def episode(self, path: str, index: int) -> dict[str, Any]:
        ds = self._dataset(path)
        keys = [k for k in ds.features if k == C.TRAJECTORY_STATE or k.startswith(HAND_KEYPOINTS_2D)]
        data = ds.episode(index, keys)
        out = {
            "fps": ds.fps,
            "trajectory": np.round(data[C.TRAJECTORY_STATE], 5).tolist(),
            "keypoints_2d": {},
        }
        for k in keys:
            if k.startswith(HAND_KEYPOINTS_2D):
                out["keypoints_2d"][C.IMAGE_PREFIX + k.removeprefix(HAND_KEYPOINTS_2D)] = np.round(
                    data[k], 1
                ).tolist()
        shape = {cam: ds.features[cam]["shape"] for cam in ds.camera_keys}
        out["image_shape"] = shape
        return out

    def trajectory_png(self, path: str, index: int) -> bytes:
        """The episode's endpoint trajectory: top view and height over time."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ds = self._dataset(path)
        traj = ds.episode(index, [C.TRAJECTORY_STATE])[C.TRAJECTORY_STATE]
        t = np.arange(len(traj)) / ds.fps
        fig, (a, b) = plt.subplots(1, 2, figsize=(8, 3.2))
        a.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue")
        a.plot(traj[0, 0], traj[0, 1], "o", color="tab:green", label="start")
        a.plot(traj[-1, 0], traj[-1, 1], "s", color="tab:red", label="end")
        a.set(xlabel="x (m)", ylabel="y (m)", title="endpoint, top view", aspect="equal")
        a.legend(fontsize=7)
        b.plot(t, traj[:, 2], color="tab:blue")
        b.set(xlabel="time (s)", ylabel="z (m)", title="endpoint height")
        fig.suptitle(f"{ds.root.name} episode {index} ({ds.embodiment})", fontsize=9)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        return buf.getvalue()

    def file_path(self, path: str) -> Path:
        p = Path(path).resolve()
        if not any(p.is_relative_to(r) for r in self.data_roots) or not p.is_file():
            raise ConsoleError(f"{path}: not a file under the console's data roots")
        return p

    def state(self) -> dict[str, Any]:
        return {
            "record": self.record.state() if self.record else None,
            "evaluate": self.evaluate.state() if self.evaluate else None,
            "cameras": {name: fb.cameras() for name, fb in self.frames.items()},
            "frame_rates": {name: fb.rates() for name, fb in self.frames.items()},
        }


def _handler(console: Console):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args) -> None:  # quiet: the console prints its own lines
            return

        def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _json(self, data: Any, code: int = 200) -> None:
            self._send(code, json.dumps(data, default=str).encode(), "application/json")

        def _error(self, e: Exception, code: int = 400) -> None:
            self._json({"error": str(e)}, code)

        def do_GET(self) -> None:
            url = urlparse(self.path)
            q = {k: v[-1] for k, v in parse_qs(url.query).items()}
            try:
                if url.path in ("/", "/index.html"):
                    return self._static("index.html")
                if url.path.startswith("/static/"):
                    return self._static(url.path.removeprefix("/static/"))
                if url.path == "/api/state":
                    return self._json(console.state())
                if url.path == "/api/datasets":
                    return self._json(console.datasets())
                if url.path == "/api/dataset":
                    return self._json(console.dataset(q["path"]))
                if url.path == "/api/episode":
                    return self._json(console.episode(q["path"], int(q["index"])))
                if url.path == "/api/trajectory.png":
                    return self._send(200, console.trajectory_png(q["path"], int(q["index"])), "image/png")
                if url.path == "/files":
                    return self._file(console.file_path(q["path"]))
                if url.path.startswith("/stream/"):
                    _, _, source, camera = url.path.split("/", 3)
                    return self._stream(console.frames[source], camera)
                return self._json({"error": f"no such page {url.path}"}, 404)
            except (ConsoleError, KeyError, ValueError, IndexError, FileNotFoundError) as e:
                return self._error(e)

        def do_POST(self) -> None:
            url = urlparse(self.path)
            try:
                n = int(self.headers.get("Content-Length") or 0)
                if n > 1 << 16:
                    raise ConsoleError("request body too large")
                body = json.loads(self.rfile.read(n) or b"{}")
                if not isinstance(body, dict):
                    raise ConsoleError("the request body must be a JSON object")
                self._json(self._action(url.path, body))
            except (ConsoleError, KeyError, ValueError, RuntimeError, TypeError) as e:
                self._error(e)

        def _action(self, path: str, body: dict[str, Any]) -> Any:
            if path.startswith("/api/record/"):
                if console.record is None:
                    raise ConsoleError("recording is off in this console")
                what = path.removeprefix("/api/record/")
                if what == "prompt":
                    console.record.set_prompt(str(body.get("prompt", "")))
                else:
                    console.record.press(what)
                return console.record.state()
            if path.startswith("/api/eval/"):
                ev = console.evaluate
                if ev is None:
                    raise ConsoleError("no checkpoint to evaluate: start the console with --checkpoint")
                what = path.removeprefix("/api/eval/")
                if what == "setup":
                    ev.setup(int(body["config_index"]))
                elif what == "start":
                    ev.start()
                elif what == "enter":
                    ev.enter(int(body["config_index"]), bool(body["success"]), body.get("waypoints"))
                elif what == "redo":
                    ev.redo(int(body["config_index"]), str(body.get("reason", "")))
                elif what == "finish":
                    return {"report": str(ev.finish()), **ev.state()}
                else:
                    raise ConsoleError(f"unknown evaluation action {what!r}")
                return ev.state()
            raise ConsoleError(f"no such action {path}")

        def _static(self, name: str) -> None:
            p = (STATIC / name).resolve()
            if not p.is_relative_to(STATIC) or not p.is_file():
                return self._json({"error": f"no such file {name}"}, 404)
            self._send(200, p.read_bytes(), mimetypes.guess_type(p.name)[0] or "application/octet-stream")

        def _file(self, p: Path) -> None:
            """A dataset file, with byte ranges (the browser's video element seeks with them)."""
            size = p.stat().st_size
            ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
            rng = self.headers.get("Range")
            start, end = 0, size - 1
            if rng and rng.startswith("bytes="):
                a, _, b = rng.removeprefix("bytes=").partition("-")
                start = int(a) if a else max(size - int(b), 0)
                end = min(int(b), size - 1) if a and b else size - 1
            with open(p, "rb") as f:
                f.seek(start)
                body = f.read(end - start + 1)
            extra = {"Accept-Ranges": "bytes"}
            if rng:
                extra["Content-Range"] = f"bytes {start}-{end}/{size}"
            self._send(206 if rng else 200, body, ctype, extra)

        def _stream(self, frames: FrameBuffer, camera: str) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            seq = 0
            try:
                while not self.server.closing.is_set():
                    seq, jpeg = frames.wait(camera, seq, timeout=1.0)
                    if jpeg is None:
                        continue
                    self.wfile.write(
                        b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                        + str(len(jpeg)).encode()
                        + b"\r\n\r\n"
                        + jpeg
                        + b"\r\n"
                    )
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return
            self.close_connection = True

    return Handler


class ConsoleServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, console: Console, host: str = "127.0.0.1", port: int = 8080):
        self.closing = threading.Event()
        self.console = console
        super().__init__((host, port), _handler(console))

    def shutdown(self) -> None:
        self.closing.set()
        super().shutdown()
