"""Camera extrinsics from images of the AprilTag board: detection, per-camera PnP, then one robust
least-squares refinement over all tags and cameras, a reprojection report and an overlay per camera."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

from .board import TagBoard
from .camera import CalibrationError, Camera

MIN_TAGS = 2


@dataclass(frozen=True)
class TagDetections:
    """Tags found in one camera's image(s): id -> list of (4, 2) corner pixel arrays (one per image)."""

    camera: str
    image_size: tuple[int, int]  # (width, height)
    corners: dict[int, list[np.ndarray]]


def refine_quad(grey: np.ndarray, corners: np.ndarray, samples: int = 24, reach: float = 3.0) -> np.ndarray:
    """Sub-pixel tag corners: fit a line to each outer edge of the black square, at the 50 % intensity
    crossing of profiles sampled across the edge, and intersect neighbouring lines. (4, 2) -> (4, 2).

    Edge fitting averages over the whole side, so it is far less noisy than refining each corner alone."""
    img = grey.astype(np.float32)
    centre = corners.mean(0)
    steps = np.arange(-reach, reach + 1e-9, 0.25, dtype=np.float64)  # along the outward normal
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if n @ (a - centre) < 0:
            n = -n
        t = np.linspace(0.15, 0.85, samples)
        base = a + t[:, None] * (b - a)  # (S, 2)
        pts = base[:, None, :] + steps[None, :, None] * n  # (S, P, 2)
        prof = cv2.remap(
            img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR
        )
        dark, bright = prof[:, :4].mean(1, keepdims=True), prof[:, -4:].mean(1, keepdims=True)
        level = (prof - dark) / np.maximum(bright - dark, 1e-6) - 0.5  # rises through 0 at the edge
        edge = []
        for s_i in range(samples):
            cross = np.flatnonzero((level[s_i, :-1] < 0) & (level[s_i, 1:] >= 0))
            if len(cross) != 1 or (bright[s_i, 0] - dark[s_i, 0]) < 20:
                continue
            i = cross[0]
            f = level[s_i, i] / (level[s_i, i] - level[s_i, i + 1])
            edge.append(base[s_i] + (steps[i] + f * 0.25) * n)
        if len(edge) < samples // 3:
            return corners
        e = np.asarray(edge)
        mean = e.mean(0)
        direction = np.linalg.svd(e - mean)[2][0]
        lines.append((mean, direction))
    out = np.empty((4, 2))
    for k in range(4):
        (p0, d0), (p1, d1) = lines[k - 1], lines[k]  # corner k joins edge k-1 and edge k
        m = np.column_stack([d0, -d1])
        if abs(np.linalg.det(m)) < 1e-6:
            return corners
        s0, _ = np.linalg.solve(m, p1 - p0)
        out[k] = p0 + s0 * d0
    return out if np.all(np.linalg.norm(out - corners, axis=1) < reach) else corners


def detect_tags(
    images: Sequence[np.ndarray], board: TagBoard, camera: str, names: Sequence[str] | None = None
) -> TagDetections:
    """Detect the board's tags in one camera's still image(s) (grey or RGB uint8, all the same size)."""
    if not images:
        raise CalibrationError(f"camera {camera!r}: no images")
    names = list(names or [f"image {i}" for i in range(len(images))])
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 50
    detector = cv2.aruco.ArucoDetector(board.dictionary(), params)
    size = images[0].shape[:2]
    found: dict[int, list[np.ndarray]] = {}
    for img, name in zip(images, names, strict=True):
        if img.shape[:2] != size:
            raise CalibrationError(
                f"camera {camera!r}: {name} is {img.shape[1]}x{img.shape[0]}, the first image is {size[1]}x{size[0]}"
            )
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = detector.detectMarkers(grey)
        for c, i in zip(corners, [] if ids is None else ids.ravel(), strict=True):
            if int(i) in board.ids:
                found.setdefault(int(i), []).append(refine_quad(grey, c.reshape(4, 2).astype(np.float64)))
    return TagDetections(camera=camera, image_size=(size[1], size[0]), corners=found)


def _correspondences(
    det: TagDetections, corners3d: Mapping[int, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> board points (N, 3), pixels (N, 2), tag id per point (N,)."""
    obj, img, ids = [], [], []
    for tag_id, views in sorted(det.corners.items()):
        for c in views:
            obj.append(corners3d[tag_id])
            img.append(c)
            ids += [tag_id] * 4
    return np.concatenate(obj), np.concatenate(img), np.asarray(ids)


def _pose_matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    out[:3, 3] = np.ravel(tvec)
    return out


@dataclass(frozen=True)
class ExtrinsicsResult:
    cameras: dict[str, Camera]  # with T_world_camera and reprojection_error_px filled in
    tag_offsets: dict[int, np.ndarray]  # id -> refined in-plane (dx, dy, dtheta) of the tag
    report: dict


def calibrate_extrinsics(
    detections: Sequence[TagDetections],
    intrinsics: Mapping[str, Camera],
    board: TagBoard,
    refine_tags: bool = False,
) -> ExtrinsicsResult:
    """PnP per camera, then a joint robust refinement of every camera pose (and, with ``refine_tags``, the
    in-plane placement of every tag but the lowest id, which fixes the board frame) over all tag corners."""
    for det in detections:
        if det.camera not in intrinsics:
            raise CalibrationError(f"camera {det.camera!r} has no intrinsics (have {sorted(intrinsics)})")
        cam = intrinsics[det.camera]
        if tuple(cam.image_size) != tuple(det.image_size):
            raise CalibrationError(
                f"camera {det.camera!r}: images are {det.image_size[0]}x{det.image_size[1]} but the intrinsics "
                f"were calibrated at {cam.image_size[0]}x{cam.image_size[1]}"
            )
        if len(det.corners) < MIN_TAGS:
            raise CalibrationError(
                f"camera {det.camera!r} sees {len(det.corners)} board tag(s) {sorted(det.corners)}; "
                f"need at least {MIN_TAGS} of {board.ids}"
            )
    corners3d = board.tag_corners()
    poses = []  # camera-from-board (rvec, tvec)
    for det in detections:
        cam = intrinsics[det.camera]
        obj, img, _ = _correspondences(det, corners3d)
        ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            raise CalibrationError(f"camera {det.camera!r}: PnP failed")
        poses.append(np.concatenate([rvec.ravel(), tvec.ravel()]))

    seen = sorted({i for d in detections for i in d.corners})
    free_tags = seen[1:] if refine_tags else []
    n_cam = len(detections)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        cams = x[: 6 * n_cam].reshape(n_cam, 6)
        offs = {t: x[6 * n_cam + 3 * k : 6 * n_cam + 3 * k + 3] for k, t in enumerate(free_tags)}
        return cams, offs

    def residuals(x: np.ndarray) -> np.ndarray:
        cams, offs = unpack(x)
        c3d = board.tag_corners(offs)
        out = []
        for det, p in zip(detections, cams, strict=True):
            cam = intrinsics[det.camera]
            obj, img, _ = _correspondences(det, c3d)
            proj, _ = cv2.projectPoints(obj, p[:3], p[3:], cam.K, cam.dist)
            out.append((proj.reshape(-1, 2) - img).ravel())
        # A weak prior (1 px per 10 mm / 0.1 rad) keeps tag offsets seen by one camera only well posed.
        out += [offs[t] * np.array([100.0, 100.0, 10.0]) for t in free_tags]
        return np.concatenate(out)

    x0 = np.concatenate([*poses, np.zeros(3 * len(free_tags))])
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=1.0, x_scale="jac", method="trf")
    cams_x, offsets = unpack(sol.x)
    c3d = board.tag_corners(offsets)
    out_cams: dict[str, Camera] = {}
    report: dict = {"cameras": {}, "tags": {}, "refine_tags": refine_tags}
    per_tag: dict[int, list[float]] = {}
    for det, p in zip(detections, cams_x, strict=True):
        cam = intrinsics[det.camera]
        obj, img, ids = _correspondences(det, c3d)
        proj, _ = cv2.projectPoints(obj, p[:3], p[3:], cam.K, cam.dist)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        for t in np.unique(ids):
            per_tag.setdefault(int(t), []).extend(err[ids == t].tolist())
        t_cam_board = _pose_matrix(p[:3], p[3:])
        t_world_cam = board.T_world_board @ np.linalg.inv(t_cam_board)
        rms = float(np.sqrt(np.mean(err**2)))
        out_cams[det.camera] = replace(cam, T_world_camera=t_world_cam, reprojection_error_px=rms)
        report["cameras"][det.camera] = {
            "tags_seen": sorted(det.corners),
            "corners": len(err),
            "rms_px": rms,
            "max_px": float(err.max()),
            "position_m": t_world_cam[:3, 3].tolist(),
        }
    for t, errs in sorted(per_tag.items()):
        report["tags"][str(t)] = {
            "rms_px": float(np.sqrt(np.mean(np.square(errs)))),
            "offset_m_rad": np.asarray(offsets.get(t, np.zeros(3))).tolist(),
        }
    return ExtrinsicsResult(cameras=out_cams, tag_offsets=offsets, report=report)


def draw_overlay(
    image: np.ndarray, det: TagDetections, camera: Camera, board: TagBoard, offsets=None
) -> np.ndarray:
    """RGB image with the detected corners (green) and the board reprojected by the calibration (red)."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image.copy()
    t_cam_world = camera.T_camera_world @ board.T_world_board
    rvec = cv2.Rodrigues(t_cam_world[:3, :3])[0]
    for tag_id, c3 in board.tag_corners(offsets).items():
        proj, _ = cv2.projectPoints(c3, rvec, t_cam_world[:3, 3], camera.K, camera.dist)
        cv2.polylines(
            out, [np.round(proj.reshape(-1, 2)).astype(np.int32)], True, (255, 0, 0), 1, cv2.LINE_AA
        )
        for c in det.corners.get(tag_id, []):
            for pt in c:
                cv2.circle(out, tuple(round(v) for v in pt), 4, (0, 255, 0), 1, cv2.LINE_AA)
            cv2.putText(
                out,
                str(tag_id),
                tuple(int(v) for v in c.mean(0)),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.6,
                (0, 255, 0),
                2,
            )
    return out
