"""``traj2action hand``: reconstruct human sessions into human episodes (MediaPipe + multi-view MANO fit)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import add_engine_arguments, engine_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hand", help="hand capture: reconstruct human sessions into a human dataset")
    cmd = p.add_subparsers(dest="hand_command", metavar="SUBCOMMAND", required=True)
    r = cmd.add_parser("reconstruct", help="session(s) -> human episodes (docs/hand.md)")
    r.add_argument("--session", type=Path, required=True, help="a session directory, or a folder of them")
    r.add_argument("--calib", type=Path, required=True, help="calibration JSON from 'calib extrinsics'")
    r.add_argument(
        "--out", type=Path, required=True, help="human dataset to create (or extend with --append)"
    )
    r.add_argument("--mano", type=Path, help="MANO model (.pkl or .npz); default: the shipped stand-in hand")
    r.add_argument(
        "--landmarker",
        help="a MediaPipe hand_landmarker.task (default: built from the installed mediapipe; 'hand models')",
    )
    r.add_argument("--api", choices=("tasks", "legacy"), help="MediaPipe interface (config detector.api)")
    r.add_argument(
        "--gap", choices=("interpolate", "hold"), help="fill frames that cannot be fitted (flagged)"
    )
    r.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), help="resize the stored videos")
    r.add_argument(
        "--detect", action="store_true", help="run MediaPipe even if sessions carry keypoints_2d.npz"
    )
    r.add_argument("--append", action="store_true", help="add episodes to an existing dataset")
    r.add_argument(
        "--report", type=Path, help="folder for a check picture per episode (trajectory, fit, view)"
    )
    add_engine_arguments(r, "session")
    r.add_argument(
        "--allow-failures", action="store_true", help="commit the dataset without the sessions that failed"
    )
    r.add_argument("--no-progress", action="store_true")
    r.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides, e.g. fit.iterations_later=30",
    )
    r.set_defaults(func=_reconstruct)

    f = cmd.add_parser(
        "from-sim", help="simulated human dataset -> sessions + calibration (to test reconstruct)"
    )
    f.add_argument("--dataset", type=Path, required=True, help="human dataset from 'traj2action sim collect'")
    f.add_argument(
        "--out", type=Path, required=True, help="folder for episode_NNNNNN/ sessions and calibration.json"
    )
    f.add_argument("--episodes", type=int, nargs="*", help="episode indices (default: all)")
    f.add_argument("--noise-px", type=float, default=0.0, help="Gaussian noise on the projected keypoints")
    f.add_argument("--missing", type=float, default=0.0, help="probability a view misses the hand in a frame")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=_from_sim)

    g = cmd.add_parser(
        "render-session",
        help="rendered sessions of the stand-in hand with their calibration and true endpoint (to test reconstruct)",
    )
    g.add_argument("--out", type=Path, required=True, help="folder for session_NNN/ and calibration.json")
    g.add_argument("--sessions", type=int, default=1)
    g.add_argument("--frames", type=int, default=30)
    g.add_argument("--views", type=int, default=3)
    g.add_argument("--fps", type=float, default=30.0)
    g.add_argument("--seed", type=int, default=0)
    g.set_defaults(func=_render_session)

    m = cmd.add_parser("models", help="build (once) and show the MediaPipe model bundle the detector uses")
    m.set_defaults(func=_models)


def _reconstruct(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from traj2action.config import override
    from traj2action.hand.corpus import CorpusError, reconstruct_corpus
    from traj2action.hand.reconstruct import ReconstructConfig
    from traj2action.hand.session import find_sessions, load_session
    from traj2action.hand.standin import STANDIN_PATH

    cfg = override(ReconstructConfig(), args.set)
    if args.landmarker:
        cfg = replace(cfg, detector=replace(cfg.detector, model_path=args.landmarker))
    if args.api:
        cfg = replace(cfg, detector=replace(cfg.detector, api=args.api))
    if args.gap:
        cfg = replace(cfg, gap_fill=args.gap)
    if args.image_size:
        cfg = replace(cfg, image_size=tuple(args.image_size))
    if args.detect:
        cfg = replace(cfg, use_session_keypoints=False)
    cfg.detector.validate()
    roots = find_sessions(args.session)
    hands = {load_session(p).meta.hand for p in roots}
    if len(hands) != 1:
        raise ValueError(f"sessions mix hands {sorted(hands)}; reconstruct each hand into its own dataset")
    hand = hands.pop()
    if hand != "right" and not args.mano:
        raise ValueError(
            f"{hand}-hand sessions need that hand's MANO model (--mano); the stand-in is a right hand"
        )
    engine = engine_config(args)
    try:
        summary = reconstruct_corpus(
            roots,
            args.calib,
            args.mano or STANDIN_PATH,
            args.out,
            cfg,
            engine,
            hand,
            append=args.append,
            allow_failures=args.allow_failures,
            report_dir=args.report,
            progress=not args.no_progress,
        )
    except CorpusError as e:
        if e.summary is not None:
            print(json.dumps(e.summary, indent=2))
        raise
    print(json.dumps({**summary, "engine": engine.engine}, indent=2))
    return 1 if summary["skipped"] or summary["failed"] else 0


def _render_session(args: argparse.Namespace) -> int:
    from traj2action.calib import save_calibration
    from traj2action.hand.mano import ManoLayer, load_mano
    from traj2action.hand.render import rendered_session, rig_cameras
    from traj2action.hand.standin import STANDIN_PATH

    layer = ManoLayer(load_mano(STANDIN_PATH))
    cameras = rig_cameras(args.views)
    paths = [
        str(
            rendered_session(
                args.out / f"session_{k:03d}", layer, cameras, args.frames, args.fps, args.seed + k
            )[0]
        )
        for k in range(args.sessions)
    ]
    calib = save_calibration(args.out / "calibration.json", {c.name: c for c in cameras})
    print(json.dumps({"sessions": paths, "calibration": str(calib)}, indent=2))
    return 0


def _models(args: argparse.Namespace) -> int:
    import mediapipe as mp

    from traj2action.hand.detect import landmarker_bundle

    print(json.dumps({"mediapipe": mp.__version__, "hand_landmarker": str(landmarker_bundle())}, indent=2))
    return 0


def _from_sim(args: argparse.Namespace) -> int:
    from traj2action.calib import save_calibration
    from traj2action.data import Dataset
    from traj2action.hand.sim_sessions import calibration_from_sim, sim_episode_to_session

    episodes = args.episodes if args.episodes is not None else range(Dataset(args.dataset).num_episodes)
    paths = [
        str(
            sim_episode_to_session(
                args.dataset, k, args.out / f"episode_{k:06d}", args.noise_px, args.missing, args.seed + k
            )
        )
        for k in episodes
    ]
    calib = save_calibration(args.out / "calibration.json", calibration_from_sim(args.dataset))
    print(json.dumps({"sessions": paths, "calibration": str(calib)}, indent=2))
    return 0
