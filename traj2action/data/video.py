"""mp4 video IO through PyAV: encode an episode, append it to a multi-episode file, decode a time range.

Episodes are appended without re-encoding: each episode is encoded on its own (so it starts on a keyframe),
then the packets of the existing file and of the new episode are remuxed into a temporary file that
replaces the old one atomically. The codec is ``libsvtav1`` (LeRobot's default) when this PyAV build can
encode it, else ``libx264``; ``yuv420p``, a keyframe every 2 frames (LeRobot's setting, for cheap seeks).
"""

from __future__ import annotations

import contextlib
import fractions
import functools
import os
from pathlib import Path

import numpy as np

from traj2action.files import temp_path

from .errors import DatasetError

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
# Pixel-format conversion runs single-threaded (``threads=1``): swscale's thread pool does not survive
# fork(), so a loader worker forked from a process that had converted frames would deadlock; at these
# image sizes the pool buys nothing anyway.
PIX_FMT = "yuv420p"
GOP = 2
_OPTIONS = {
    "libsvtav1": {"g": str(GOP), "crf": "30", "preset": "10"},
    "libx264": {"g": str(GOP), "crf": "23", "preset": "veryfast", "tune": "zerolatency"},
    "h264": {"g": str(GOP), "crf": "23", "preset": "veryfast", "tune": "zerolatency"},
}
# name LeRobot writes in info.json "video.codec" for each encoder
_CODEC_NAME = {"libsvtav1": "av1", "libx264": "h264", "h264": "h264"}


@functools.cache
def default_encoder() -> str:
    """The first of libsvtav1, libx264 that this PyAV build can encode."""
    import av

    for name in ("libsvtav1", "libx264"):
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:
            continue
    raise RuntimeError("this PyAV build can encode neither libsvtav1 nor libx264")


def video_info(height: int, width: int, fps: float, encoder: str) -> dict:
    """The ``info`` block LeRobot stores under a video feature."""
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": _CODEC_NAME.get(encoder, encoder),
        "video.pix_fmt": PIX_FMT,
        "video.is_depth_map": False,
        "video.fps": int(fps) if float(fps).is_integer() else float(fps),
        "video.channels": 3,
        "has_audio": False,
    }


@contextlib.contextmanager
def keep_scheduling():
    """Keep the calling thread's CPU scheduling policy through an encoder's lifetime.

    SVT-AV1 (``libsvtav1``), run as root (as in most containers), switches the thread that opens an encoder
    to real-time ``SCHED_FIFO`` priority 99 (measured: ``os.sched_getscheduler(0)`` 0 -> 1). Everything that
    process does afterwards, such as the training run that follows ``sim collect`` in ``demo`` or
    ``experiment``, then pre-empts every other process on the machine. The policy it had is restored.
    """
    if not hasattr(os, "sched_getscheduler"):  # not Linux
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)


@keep_scheduling()
def encode_frames(path: Path, frames: np.ndarray, fps: float, encoder: str | None = None) -> None:
    """Write (N, H, W, 3) uint8 frames to a new mp4 (frame i at pts i / fps)."""
    import av

    encoder = encoder or default_encoder()
    frames = np.ascontiguousarray(frames)
    n, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise DatasetError(path, None, f"{PIX_FMT} video needs even height and width, got {h}x{w}")
    rate = fractions.Fraction(fps).limit_denominator(1001)
    with av.open(str(path), "w", format="mp4") as out:
        st = out.add_stream(encoder, rate=rate, options=dict(_OPTIONS.get(encoder, {})))
        st.width, st.height, st.pix_fmt = w, h, PIX_FMT
        for i in range(n):
            vf = av.VideoFrame.from_ndarray(frames[i], format="rgb24").reformat(format=PIX_FMT, threads=1)
            vf.pts = i
            for p in st.encode(vf):
                out.mux(p)
        for p in st.encode(None):
            out.mux(p)


def probe(path: Path) -> dict | None:
    """Codec family ("av1", "h264", ...), width and height of the first video stream; None if unreadable."""
    import av

    try:
        with av.open(str(path)) as inp:
            cc = inp.streams.video[0].codec_context
            name = cc.codec.name if cc.codec else cc.name
            return {"codec": _FAMILY.get(name, name), "width": cc.width, "height": cc.height}
    except (av.error.FFmpegError, IndexError):
        return None


_FAMILY = {
    "libdav1d": "av1",
    "libaom-av1": "av1",
    "libsvtav1": "av1",
    "av1": "av1",
    "libx264": "h264",
    "h264": "h264",
}


def can_append(path: Path, height: int, width: int) -> bool:
    """Whether episodes encoded here can be appended to the mp4 at ``path`` (same codec family and size)."""
    info = probe(path)
    return bool(
        info
        and info["codec"] == _CODEC_NAME.get(default_encoder(), default_encoder())
        and (info["height"], info["width"]) == (height, width)
    )


@keep_scheduling()
def append_episode(
    path: Path, frames: np.ndarray, fps: float, keep_until_s: float | None
) -> tuple[float, float]:
    """Append frames to the mp4 at ``path`` (created if absent), atomically.

    ``keep_until_s``: the end time of the last episode the metadata knows in this file; packets after it
    (left by an interrupted write) are dropped. Returns the (from_timestamp, to_timestamp) of the episode.
    """
    import av

    segment = temp_path(path, ".tmp.mp4")
    out_path = temp_path(path, ".tmp.mp4")
    try:
        encode_frames(segment, frames, fps)
        keep = path.exists() and bool(keep_until_s)
        sources = [path, segment] if keep else [segment]
        start_s = float(keep_until_s) if keep else 0.0
        with av.open(str(out_path), "w", format="mp4") as out:
            ost = None
            for k, src in enumerate(sources):
                with av.open(str(src)) as inp:
                    ist = inp.streams.video[0]
                    tb = ist.time_base
                    if ost is None:
                        ost = out.add_stream(default_encoder(), rate=ist.average_rate)
                        ost.codec_context.width = ist.codec_context.width
                        ost.codec_context.height = ist.codec_context.height
                        ost.codec_context.pix_fmt = PIX_FMT
                        ost.codec_context.extradata = ist.codec_context.extradata
                        ost.time_base = tb
                    is_old = keep and k == 0
                    limit = round(start_s / tb) if is_old else None
                    offset = 0 if is_old else round(start_s / tb)  # in this source's time base
                    for p in inp.demux(ist):
                        if p.dts is None or (limit is not None and p.pts >= limit):
                            continue
                        p.pts += offset
                        p.dts += offset
                        p.stream = ost
                        p.time_base = tb
                        out.mux(p)
        os.replace(out_path, path)
    finally:
        for p in (segment, out_path):
            if p.exists():
                p.unlink()
    return start_s, start_s + len(frames) / fps


def decode_range(path: Path, from_s: float, to_s: float, fps: float, key: str | None = None) -> np.ndarray:
    """Decode the frames with from_s <= t < to_s: (N, H, W, 3) uint8, N = round((to_s - from_s) * fps).

    Frames are placed by their timestamp; a missing frame (damaged file) is an error naming the file.
    """
    import av

    n = round((to_s - from_s) * fps)
    if not path.exists():
        raise DatasetError(path, key, "video file is missing")
    try:
        with av.open(str(path)) as inp:
            st = inp.streams.video[0]
            h, w = st.codec_context.height, st.codec_context.width
            out = np.empty((n, h, w, 3), np.uint8)
            seen = np.zeros(n, bool)
            tb = st.time_base
            if from_s > 0:
                inp.seek(int(from_s / tb), stream=st, backward=True, any_frame=False)
            for frame in inp.decode(st):
                t = float(frame.pts * tb)
                i = round((t - from_s) * fps)
                if i >= n:
                    break
                if i < 0:
                    continue
                out[i] = frame.reformat(format="rgb24", threads=1).to_ndarray()
                seen[i] = True
    except av.error.FFmpegError as e:
        raise DatasetError(path, key, f"cannot decode video: {e}") from e
    except (IndexError, AttributeError, TypeError, ValueError) as e:
        # A damaged container reaches the decoder's Python side as any of these (no video stream, frames
        # without timestamps or of another size, undecodable metadata): the file is at fault, not the call.
        raise DatasetError(
            path, key, f"cannot decode video, the file is damaged ({type(e).__name__}: {e})"
        ) from e
    if not seen.all():
        missing = np.flatnonzero(~seen)
        raise DatasetError(
            path,
            key,
            f"video holds {int(seen.sum())} of the {n} frames in [{from_s:.3f}, {to_s:.3f}) s "
            f"(first missing: frame {int(missing[0])}); the file is truncated or corrupt",
        )
    return out
