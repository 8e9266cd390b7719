"""A picture per reconstructed session for a person to check: the endpoint trajectory with the frames that
could not be fitted shaded, the per-frame reprojection error and usable views, and one static view with
the detected keypoints (green) against the fitted hand reprojected (red)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from traj2action.calib.camera import Camera

from .fit import FitResult


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index ranges where ``mask`` is true."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def report_frame(fit: FitResult) -> int:
    """The fitted frame with the median reprojection error (0 if none was fitted)."""
    ok = np.flatnonzero(fit.valid & np.isfinite(fit.reprojection_error_px))
    if not len(ok):
        return 0
    return int(ok[np.argsort(fit.reprojection_error_px[ok])[len(ok) // 2]])


def fit_report(
    path: str | Path,
    fit: FitResult,
    endpoint: np.ndarray,
    fps: float,
    shown: int,
    frame: np.ndarray,
    camera: Camera,
    detections: np.ndarray,
    title: str = "",
) -> Path:
    """Write the report PNG. ``endpoint`` (T, 3) as stored (gaps filled); ``frame`` the RGB image of
    ``camera`` at frame ``shown``, ``detections`` (21, 3) [u, v, confidence] there, MANO-21 order."""
    import matplotlib

    matplotlib.use("Agg")
    import cv2
    import matplotlib.pyplot as plt

    t = np.arange(len(endpoint)) / fps
    fig = plt.figure(figsize=(12, 6.5))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1.0))
    ax_xyz, ax_err, ax_views = (fig.add_subplot(grid[i, 0]) for i in range(3))
    gaps = _spans(~fit.valid)
    for ax in (ax_xyz, ax_err, ax_views):
        for a, b in gaps:
            ax.axvspan(a / fps, b / fps, color="0.85", lw=0)
    for k, name in enumerate("xyz"):
        ax_xyz.plot(t, endpoint[:, k], label=name)
    ax_xyz.set_ylabel("endpoint (m)")
    ax_xyz.legend(loc="upper right", ncol=3, fontsize=8)
    ax_xyz.set_title(f"{title}  (grey: not fitted, interpolated)" if gaps else title, fontsize=10)
    ax_err.plot(t, fit.reprojection_error_px, ".", ms=3)
    ax_err.set_ylabel("reprojection RMS (px)")
    ax_views.step(t, fit.num_views, where="mid")
    ax_views.set_ylabel("usable views")
    ax_views.set_xlabel("time (s)")

    img = frame.copy()
    if fit.valid[shown]:
        for (u, v, c), (p, q) in zip(detections, camera.project(fit.keypoints_3d[shown]), strict=True):
            if c > 0:
                cv2.circle(img, (round(u), round(v)), 4, (0, 200, 0), 1, cv2.LINE_AA)
            cv2.circle(img, (round(p), round(q)), 2, (230, 0, 0), -1, cv2.LINE_AA)
    ax_img = fig.add_subplot(grid[:, 1])
    ax_img.imshow(img)
    ax_img.set_title(f"{camera.name}, frame {shown}: detected (green), fitted (red)", fontsize=9)
    ax_img.axis("off")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
