"""Multi-view MANO fitting to 2D keypoints (docs/hand.md).

Per frame: the keypoints of every usable view are triangulated (DLT) to initialise the global rotation and
translation (Kabsch on the palm); then Adam minimises the mean squared reprojection error over views and
keypoints, with confidence masks, ``beta = 0``, a cosine-annealed learning rate 0.14 -> 0.08 per frame.
Batched over frames: the sequence is cut into contiguous chunks fitted side by side, so every frame but a
chunk's first is warm-started from the previous frame (parameters and Adam moments) and needs far fewer
iterations. Frames with fewer than ``min_views`` usable views are not fitted (``valid`` false).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from traj2action.calib.camera import Camera
from traj2action.config import frozen
from traj2action.geometry import hand_endpoint, matrix_to_axis_angle

from .mano import NUM_KEYPOINTS, ManoLayer

PALM = (0, 1, 4, 7, 10, 13)  # wrist, the four MCPs and the thumb CMC: rigid with the global rotation


@frozen
class FitConfig:
    """Fitting settings; the learning rates are those of the paper (paper_reference.json ``hand_fit``)."""

    lr_start: float = 0.14
    lr_end: float = 0.08
    iterations_first: int = 60  # a chunk's first frame (or one after a gap), from the neutral pose
    iterations_later: int = 20  # later frames, warm-started from the previous frame
    chunk_length: int = 10  # frames per chunk; the chunks of a sequence are fitted side by side
    min_confidence: float = 0.3  # keypoints below this are masked
    min_keypoints: int = 8  # confident keypoints a view needs to count as usable
    min_views: int = 2  # usable views a frame needs to be fitted
    translation_lr_scale: float = 0.05  # translation lr (m/step) = this x the pose lr (rad/step)
    # L2 on the finger pose (px^2 per rad^2): keeps joints no view constrains near the mean pose.
    pose_prior_weight: float = 1e-3
    # None: the paper's plain mean squared error. A scale c (px) switches to the Geman-McClure penalty
    # e c^2 / (e + c^2) of each squared error e, which caps the pull of gross detector errors (a wrong hand,
    # swapped fingers) at c^2 while staying close to the squared error for e << c^2.
    robust_px: float | None = None
    # The paper's dynamic iterations: a frame stops once its best loss has not fallen by this fraction for
    # ``patience`` iterations (Adam's loss is not monotone); the step ends when every frame has stopped.
    # None: the fixed iteration counts above.
    stop_rel_improvement: float | None = None
    patience: int = 10


@dataclass(frozen=True)
class FitResult:
    """Per frame (T frames): fitted parameters, keypoints and fit quality (NaN where not fitted)."""

    global_orient: np.ndarray  # (T, 3) axis-angle
    hand_pose: np.ndarray  # (T, 45) axis-angle, relative to the model's mean pose
    transl: np.ndarray  # (T, 3)
    keypoints_3d: np.ndarray  # (T, 21, 3) world frame, MANO-21 order
    reprojection_error_px: np.ndarray  # (T,) RMS over the used detections
    num_views: np.ndarray  # (T,) int, usable views
    valid: np.ndarray  # (T,) bool, fitted from at least min_views views

    @property
    def endpoint(self) -> np.ndarray:
        """(T, 3) thumb-tip / index-tip midpoint."""
        return hand_endpoint(self.keypoints_3d)


def cosine_lr(step: int, total: int, start: float, end: float) -> float:
    """Cosine annealing from ``start`` (step 0) to ``end`` (last step)."""
    if total <= 1:
        return end
    return end + 0.5 * (start - end) * (1.0 + math.cos(math.pi * step / (total - 1)))


def triangulate(projections: np.ndarray, uv: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted linear (DLT) triangulation, batched.

    projections (V, 3, 4), uv (..., V, 2) undistorted pixels, weight (..., V) -> points (..., 3) and a
    (...,) bool that is true where at least two views had weight.
    """
    rows_u = uv[..., 0:1] * projections[:, 2] - projections[:, 0]  # (..., V, 4)
    rows_v = uv[..., 1:2] * projections[:, 2] - projections[:, 1]
    w = weight[..., None]
    a = np.concatenate([rows_u * w, rows_v * w], axis=-2)  # (..., 2V, 4)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    _, _, vt = np.linalg.svd(a)
    x = vt[..., -1, :]
    ok = ((weight > 0).sum(-1) >= 2) & (np.abs(x[..., 3]) > 1e-12)
    pts = x[..., :3] / np.where(ok, x[..., 3], 1.0)[..., None]
    return np.where(ok[..., None], pts, 0.0), ok


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimising |R src + t - dst| over (N, 3) point pairs."""
    cs, cd = src.mean(0), dst.mean(0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


class MultiViewFitter:
    """Fits a :class:`ManoLayer` to 2D keypoints seen by calibrated cameras."""

    def __init__(self, layer: ManoLayer, cameras: Sequence[Camera], config: FitConfig | None = None):
        self.layer = layer
        self.cameras = list(cameras)
        self.config = config or FitConfig()
        self.projections = np.stack([c.projection for c in self.cameras])  # (V, 3, 4)
        proj = torch.as_tensor(self.projections, dtype=torch.float32)
        self._proj_r = proj[:, :, :3].transpose(1, 2).contiguous()  # (V, 3, 3) acting on row vectors
        self._proj_t = proj[:, None, :, 3]  # (V, 1, 3)
        self._j0 = layer.J_template[0].double().numpy()

    def _masks(self, keypoints_2d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T, V, 21, 3) -> per-keypoint weight (T, V, 21), usable views (T, V) bool, fitted frames (T,)."""
        conf = np.nan_to_num(keypoints_2d[..., 2], nan=0.0)
        finite = np.all(np.isfinite(keypoints_2d[..., :2]), axis=-1)
        w = np.where(finite & (conf >= self.config.min_confidence), conf, 0.0)
        usable = (w > 0).sum(-1) >= self.config.min_keypoints
        w = w * usable[..., None]
        return w, usable, usable.sum(-1) >= self.config.min_views

    def _init_pose(
        self, uv: np.ndarray, w: np.ndarray, hand_pose: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Global rotation and translation from triangulated palm points, for the given finger pose.

        uv (B, V, 21, 2), w (B, V, 21), hand_pose (B, 45) -> global_orient (B, 3), transl (B, 3)."""
        pts, ok = triangulate(self.projections, np.moveaxis(uv, 1, 2), np.moveaxis(w, 1, 2))  # (B, 21, 3)
        with torch.no_grad():
            zero = torch.zeros(len(uv), 3)
            model = (
                self.layer.keypoints(zero, torch.as_tensor(hand_pose, dtype=torch.float32)).double().numpy()
            )
        orient, transl = np.zeros((len(uv), 3)), np.zeros((len(uv), 3))
        for b in range(len(uv)):
            sel = [j for j in PALM if ok[b, j]]
            if len(sel) >= 3:
                r, t = kabsch(model[b, sel], pts[b, sel])
            else:
                sel = np.flatnonzero(ok[b])
                r, t = np.eye(3), (pts[b, sel] - model[b, sel]).mean(0) if len(sel) else np.zeros(3)
            orient[b] = matrix_to_axis_angle(r)
            # MANO rotates about the rest wrist J0: world = R (p - J0) + J0 + transl.
            transl[b] = t + r @ self._j0 - self._j0
        return orient, transl

    def _project(self, points: torch.Tensor) -> torch.Tensor:
        """(B, 21, 3) world -> (B, V, 21, 2) undistorted pixels."""
        x = points[:, None] @ self._proj_r + self._proj_t  # (B, V, 21, 3)
        return x[..., :2] / x[..., 2:].clamp(min=1e-4)

    def _loss(self, params: torch.Tensor, uv: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """params (C, 51) = [global_orient 3, hand_pose 45, transl 3], uv (C, V, 21, 2), w (C, V, 21) -> (C,)
        per-row loss: weighted mean squared reprojection error (px^2) + the pose prior."""
        kp = self.layer.keypoints_full(params[:, :48], params[:, 48:])
        err = ((self._project(kp) - uv) ** 2).sum(-1)  # (C, V, 21)
        if self.config.robust_px is not None:
            c2 = self.config.robust_px**2
            err = err * c2 / (err + c2)
        data = (err * w).sum((1, 2)) / w.sum((1, 2)).clamp(min=1e-6)
        return data + self.config.pose_prior_weight * (params[:, 3:48] ** 2).sum(-1)

    def fit(self, keypoints_2d: np.ndarray, progress: bool = False) -> FitResult:
        """keypoints_2d (T, V, 21, 3): [u, v, confidence] per camera in the fitter's camera order, MANO-21
        keypoint order, observed (distorted) pixels; NaN or confidence 0 where missing.

        The sequence is cut into contiguous chunks of ``chunk_length`` frames that are fitted side by side,
        one batch row each: step s fits frame s of every chunk, warm-started from frame s - 1 of the same
        chunk (the Adam moments carry over too). A chunk's first frame, or a frame after a gap, starts from
        the neutral pose and triangulated palm, and its step runs ``iterations_first`` iterations."""
        kp2d = np.asarray(keypoints_2d, dtype=np.float64)
        if kp2d.ndim != 4 or kp2d.shape[1:] != (len(self.cameras), NUM_KEYPOINTS, 3):
            raise ValueError(
                f"keypoints_2d must be (T, {len(self.cameras)}, {NUM_KEYPOINTS}, 3) for cameras "
                f"{[c.name for c in self.cameras]}, got {kp2d.shape}"
            )
        num_frames, num_views = kp2d.shape[:2]
        cfg = self.config
        w, usable, fitted = self._masks(kp2d)
        uv = np.zeros((num_frames, num_views, NUM_KEYPOINTS, 2))
        for v, cam in enumerate(self.cameras):
            uv[:, v] = cam.undistort_pixels(np.nan_to_num(kp2d[:, v, :, :2]))
        params_out = np.full((num_frames, 51), np.nan)
        rows = max(1, math.ceil(num_frames / cfg.chunk_length))
        length = math.ceil(num_frames / rows)
        starts = np.arange(rows) * length
        params = torch.zeros(rows, 51)
        m, v2 = torch.zeros_like(params), torch.zeros_like(params)
        count = torch.zeros(rows, 1)
        lr_scale = torch.ones(51)
        lr_scale[48:] = cfg.translation_lr_scale
        started = np.zeros(rows, dtype=bool)  # row has fitted a frame
        live = np.zeros(rows, dtype=bool)  # row fitted its previous frame
        steps = range(length)
        if progress:
            from tqdm import tqdm

            steps = tqdm(steps, desc="fit", unit="step")
        for s in steps:
            frame = starts + s
            idx = np.minimum(frame, num_frames - 1)
            active = (frame < num_frames) & fitted[idx]
            if not active.any():
                live[:] = False
                continue
            fresh, resume = active & ~started, active & started & ~live
            if fresh.any() or resume.any():
                # A row's first frame starts from the neutral pose; after a gap, from the last fitted pose.
                # Either way the rotation and translation come from the triangulated palm.
                reinit = fresh | resume
                pose0 = params[reinit, 3:48].numpy() * resume[reinit, None]
                orient0, transl0 = self._init_pose(uv[idx[reinit]], w[idx[reinit]], pose0)
                init = np.concatenate([orient0, pose0, transl0], 1)
                params[reinit] = torch.as_tensor(init, dtype=torch.float32)
                m[fresh], v2[fresh], count[fresh] = 0.0, 0.0, 0.0
            iters = cfg.iterations_first if fresh.any() else cfg.iterations_later
            uv_t = torch.as_tensor(uv[idx], dtype=torch.float32)
            w_t = torch.as_tensor(w[idx] * active[:, None, None], dtype=torch.float32)
            act = torch.as_tensor(active, dtype=torch.float32)[:, None]
            running = act.clone()  # rows still optimising this step (dynamic iterations)
            best = torch.full((rows,), math.inf)
            stale = torch.zeros(rows)
            for it in range(iters):
                lr = cosine_lr(it, iters, cfg.lr_start, cfg.lr_end)
                p = params.detach().requires_grad_(True)
                loss = self._loss(p, uv_t, w_t)  # (rows,)
                (grad,) = torch.autograd.grad(loss.sum(), p)
                if cfg.stop_rel_improvement is not None:
                    value = loss.detach()
                    better = value < best * (1 - cfg.stop_rel_improvement)
                    best = torch.where(better, value, torch.minimum(best, value))
                    stale = torch.where(better, torch.zeros_like(stale), stale + 1)
                    running = running * (stale < cfg.patience).float()[:, None]
                    if not running.any():
                        break
                act = running
                count += act
                m = torch.where(act > 0, 0.9 * m + 0.1 * grad, m)
                v2 = torch.where(act > 0, 0.999 * v2 + 0.001 * grad**2, v2)
                c = count.clamp(min=1.0)
                step = lr * lr_scale * (m / (1 - 0.9**c)) / ((v2 / (1 - 0.999**c)).sqrt() + 1e-8)
                params = params - step * act
            params_out[idx[active]] = params[torch.as_tensor(active)].numpy()
            live = active
            started |= active
        keypoints = np.full((num_frames, NUM_KEYPOINTS, 3), np.nan)
        error = np.full(num_frames, np.nan)
        frames = np.flatnonzero(fitted)
        out_orient, out_pose, out_transl = params_out[:, :3], params_out[:, 3:48], params_out[:, 48:]
        if len(frames):
            with torch.no_grad():
                kp = self.layer.keypoints(
                    torch.as_tensor(out_orient[frames], dtype=torch.float32),
                    torch.as_tensor(out_pose[frames], dtype=torch.float32),
                    torch.as_tensor(out_transl[frames], dtype=torch.float32),
                )
                sq = (
                    ((self._project(kp) - torch.as_tensor(uv[frames], dtype=torch.float32)) ** 2)
                    .sum(-1)
                    .numpy()
                )
            keypoints[frames] = kp.double().numpy()
            mask = w[frames] > 0
            error[frames] = np.sqrt((sq * mask).sum((1, 2)) / np.maximum(mask.sum((1, 2)), 1))
        return FitResult(
            global_orient=out_orient,
            hand_pose=out_pose,
            transl=out_transl,
            keypoints_3d=keypoints,
            reprojection_error_px=error,
            num_views=usable.sum(-1).astype(np.int64),
            valid=fitted,
        )
