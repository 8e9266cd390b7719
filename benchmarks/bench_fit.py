"""Hand reconstruction accuracy and speed on synthetic multi-view data with known ground truth, and
calibration accuracy on synthetic renders of the AprilTag board.

Fit: generated MANO motion of the stand-in hand, projected into calibrated virtual cameras (with lens
distortion), ``--noise-px`` Gaussian keypoint noise and ``--missing`` dropped detections per view and frame.
Reports the median / 95th percentile 3D endpoint error (mm), the reprojection error (px) and frames per
second of the fit, medians over ``--seeds`` sequences. Calibration: per-camera position (mm) and rotation
(degrees) error of ``calib extrinsics`` on rendered board images. Pixels: a rendered session of the
stand-in hand (``--pixel-frames``) through MediaPipe's two interfaces and the fit, the whole chain from
pixels scored against the true endpoint.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from traj2action.calib.board import default_board
from traj2action.calib.camera import Camera
from traj2action.calib.extrinsics import calibrate_extrinsics, detect_tags
from traj2action.calib.render import render_tag_board
from traj2action.config import override
from traj2action.geometry import hand_endpoint as endpoint
from traj2action.geometry import matrix_to_axis_angle
from traj2action.hand.fit import FitConfig, MultiViewFitter
from traj2action.hand.mano import ManoLayer, load_mano
from traj2action.hand.standin import STANDIN_PATH
from traj2action.hand.synthetic import fake_detections, hand_motion, look_at, virtual_cameras


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=300, help="frames per sequence (30 fps)")
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--noise-px", type=float, default=2.0)
    parser.add_argument("--missing", type=float, default=0.1, help="probability a view misses the hand")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="FitConfig overrides")
    parser.add_argument("--sim-dataset", type=Path, help="also score a simulated human dataset (sim collect)")
    parser.add_argument("--sim-episodes", type=int, default=8)
    parser.add_argument(
        "--sim-noise-px", type=float, default=0.5, help="noise on the sim's exact projections"
    )
    parser.add_argument(
        "--pixel-frames", type=int, default=60, help="frames of the rendered session (0: skip pixels)"
    )


def _mm(x: np.ndarray) -> dict[str, float]:
    return {
        "median": round(float(np.median(x)) * 1000, 2),
        "p95": round(float(np.percentile(x, 95)) * 1000, 2),
    }


def _fit(args: argparse.Namespace) -> dict:
    layer = ManoLayer(load_mano(STANDIN_PATH))
    cams = virtual_cameras(args.views, distortion=(0.05, -0.02, 0.0, 0.0, 0.0))
    cfg = override(FitConfig(), args.set)
    ep_err, kp_err, reproj, fps, cpu_fps, valid = [], [], [], [], [], []
    for seed in range(args.seeds):
        gt = hand_motion(layer, args.frames, seed=seed)
        det = fake_detections(gt.keypoints_3d, cams, args.noise_px, args.missing, seed=100 + seed)
        fitter = MultiViewFitter(layer, cams, cfg)
        t0, c0 = time.perf_counter(), time.process_time()
        res = fitter.fit(det)
        fps.append(args.frames / (time.perf_counter() - t0))
        cpu_fps.append(args.frames / (time.process_time() - c0))
        ok = res.valid
        ep_err.append(np.linalg.norm(res.endpoint[ok] - endpoint(gt.keypoints_3d[ok]), axis=-1))
        kp_err.append(np.linalg.norm(res.keypoints_3d[ok] - gt.keypoints_3d[ok], axis=-1).mean(-1))
        reproj.append(res.reprojection_error_px[ok])
        valid.append(ok.mean())
        print(
            f"[fit] seed {seed}: {fps[-1]:.0f} frames/s, endpoint median {np.median(ep_err[-1]) * 1000:.2f} mm",
            file=sys.stderr,
        )
    rp = np.concatenate(reproj)
    return {
        "views": args.views,
        "frames_per_sequence": args.frames,
        "sequences": args.seeds,
        "noise_px": args.noise_px,
        "missing_detections": args.missing,
        "fitted_fraction": round(float(np.mean(valid)), 4),
        "endpoint_error_mm": _mm(np.concatenate(ep_err)),
        "keypoint_error_mm": _mm(np.concatenate(kp_err)),
        "reprojection_error_px": {
            "median": round(float(np.median(rp)), 3),
            "p95": round(float(np.percentile(rp, 95)), 3),
        },
        "frames_per_s": {"median": round(float(np.median(fps)), 1), "all": [round(f, 1) for f in fps]},
        # Frames per second of this process's CPU time: what the fit gets on a core of its own.
        "frames_per_cpu_s": {
            "median": round(float(np.median(cpu_fps)), 1),
            "all": [round(f, 1) for f in cpu_fps],
        },
        "torch_threads": torch.get_num_threads(),
        "config": {
            "iterations_first": cfg.iterations_first,
            "iterations_later": cfg.iterations_later,
            "chunk_length": cfg.chunk_length,
            "stop_rel_improvement": cfg.stop_rel_improvement,
        },
        "targets": {"endpoint_median_mm": 5.0, "frames_per_s": 100},
    }


def _sim(args: argparse.Namespace) -> dict:
    """Reconstruct simulated human episodes (the simulator's own hand, not MANO-shaped) against their truth."""
    from traj2action.data import Dataset
    from traj2action.hand.reconstruct import ReconstructConfig, fit_session
    from traj2action.hand.session import load_session
    from traj2action.hand.sim_sessions import calibration_from_sim, sim_episode_to_session

    layer = ManoLayer(load_mano(STANDIN_PATH))
    cams = calibration_from_sim(args.sim_dataset)
    cfg = replace(ReconstructConfig(), fit=override(FitConfig(), args.set))
    episodes = range(min(args.sim_episodes, Dataset(args.sim_dataset).num_episodes))
    errors, fitted = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in episodes:
            path = sim_episode_to_session(
                args.sim_dataset, k, Path(tmp) / f"e{k}", args.sim_noise_px, args.missing, k
            )
            session = load_session(path)
            fit = fit_session(session, cams, layer, cfg).fit
            truth = session.ground_truth()["endpoint"]
            errors.append(np.linalg.norm(fit.endpoint[fit.valid] - truth[fit.valid], axis=-1))
            fitted.append(fit.valid.mean())
    return {
        "dataset": str(args.sim_dataset),
        "episodes": len(episodes),
        "views": len(cams),
        "image_size": list(next(iter(cams.values())).image_size),
        "noise_px": args.sim_noise_px,
        "missing_detections": args.missing,
        "fitted_fraction": round(float(np.mean(fitted)), 4),
        "endpoint_error_mm": _mm(np.concatenate(errors)),
    }


def _pixels(args: argparse.Namespace) -> dict:
    """From pixels: a rendered session of the stand-in hand (3 rig views, 640x480) through MediaPipe (both
    interfaces) and the fit, against the true endpoint; frames/s of detection (per view) and of the fit."""
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return {"skipped": "mediapipe is not installed (the [hand] extra, docs/hand.md)"}
    from traj2action.hand.detect import DetectorConfig, MediaPipeDetector
    from traj2action.hand.reconstruct import detect_keypoints, synced_keypoints
    from traj2action.hand.render import rendered_session, rig_cameras
    from traj2action.hand.session import load_session

    layer = ManoLayer(load_mano(STANDIN_PATH))
    cams = rig_cameras(args.views)
    cfg = override(FitConfig(), args.set)
    out: dict = {"frames": args.pixel_frames, "views": args.views, "image_size": [640, 480]}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path, motion = rendered_session(Path(tmp) / "s", layer, cams, args.pixel_frames, seed=0)
        out["render_s_per_view_frame"] = round(
            (time.perf_counter() - t0) / (args.pixel_frames * len(cams)), 4
        )
        session = load_session(path)
        truth = endpoint(motion.keypoints_3d)
        for api in ("tasks", "legacy"):
            t0 = time.perf_counter()
            per_camera = detect_keypoints(
                session, lambda _c, api=api: MediaPipeDetector(DetectorConfig(api=api))
            )
            detect_s = time.perf_counter() - t0
            kp = synced_keypoints(session, per_camera)
            t0 = time.perf_counter()
            res = MultiViewFitter(layer, cams, cfg).fit(kp)
            fit_s = time.perf_counter() - t0
            ok = res.valid
            found = (kp[..., 2] > 0).any(-1)  # (T, V) the detector found the hand
            out[api] = {
                "views_with_a_detection": round(float(found.mean()), 3),
                "fitted_fraction": round(float(ok.mean()), 3),
                "endpoint_error_mm": _mm(np.linalg.norm(res.endpoint[ok] - truth[ok], axis=-1))
                if ok.any()
                else None,
                "detect_frames_per_s_per_view": round(args.pixel_frames * len(cams) / detect_s, 1),
                "fit_frames_per_s": round(args.pixel_frames / fit_s, 1),
            }
            print(f"[fit] pixels ({api}): {out[api]}", file=sys.stderr)
    return out


def _calibration() -> dict:
    k = np.array([[900.0, 0, 639.5], [0, 900.0, 359.5], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0.0, 0.0]
    board = replace(default_board(), T_world_board=pose)
    eyes = [(0.1, -0.55, 0.6), (1.1, 0.0, 0.7), (0.15, 0.55, 0.65)]
    dists = [np.zeros(5), np.array([-0.25, 0.08, 0.001, -0.001, 0.0]), np.zeros(5)]  # cam1: a strong lens
    truth = {
        f"cam{i}": Camera(
            name=f"cam{i}",
            image_size=(1280, 720),
            K=k,
            dist=d,
            T_world_camera=look_at(e, (0.5, 0, 0)),
        )
        for i, (e, d) in enumerate(zip(eyes, dists, strict=True))
    }
    dets = [
        detect_tags([render_tag_board(board, cam, seed=i)], board, n)
        for i, (n, cam) in enumerate(truth.items())
    ]
    intr = {n: replace(c, T_world_camera=np.eye(4)) for n, c in truth.items()}
    res = calibrate_extrinsics(dets, intr, board)
    out = {}
    for n, cam in res.cameras.items():
        t = truth[n].T_world_camera
        out[n] = {
            "position_error_mm": round(float(np.linalg.norm(cam.T_world_camera[:3, 3] - t[:3, 3])) * 1000, 3),
            "rotation_error_deg": round(
                float(
                    np.degrees(np.linalg.norm(matrix_to_axis_angle(cam.T_world_camera[:3, :3] @ t[:3, :3].T)))
                ),
                4,
            ),
            "reprojection_rms_px": round(float(cam.reprojection_error_px), 3),
            "tags_seen": sorted(next(d for d in dets if d.camera == n).corners),
        }
    return {"cameras": out, "image_size": [1280, 720], "targets": {"position_mm": 2.0, "rotation_deg": 0.2}}


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    out = {"fit": _fit(args), "calibration": _calibration()}
    if args.pixel_frames:
        out["pixels"] = _pixels(args)
    if args.sim_dataset:
        out["sim"] = _sim(args)
    return {
        **out,
        "machine": "shared 2-core CPU (other jobs running): wall-clock frames/s is noisy, see 'all' and frames_per_cpu_s",
    }
