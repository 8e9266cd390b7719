"""Corpus reconstruction throughput: sessions per minute of ``hand reconstruct`` over a folder of rendered
sessions (the stand-in hand, 3 views of 640x480, MediaPipe on the pixels), serial against Ray with 1 and 2
local workers, and what Ray's start costs. The sessions are rendered once, outside the timings; every
engine writes its own dataset, and the datasets are checked to be identical.
"""

from __future__ import annotations

import argparse
import filecmp
import tempfile
import time
from pathlib import Path

from traj2action.calib import save_calibration
from traj2action.hand.corpus import reconstruct_corpus
from traj2action.hand.mano import ManoLayer, load_mano
from traj2action.hand.reconstruct import ReconstructConfig
from traj2action.hand.render import rendered_session, rig_cameras
from traj2action.hand.standin import STANDIN_PATH
from traj2action.parallel import EngineConfig, start_ray


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sessions", type=int, default=4)
    parser.add_argument("--frames", type=int, default=20, help="frames per session (30 fps)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="local Ray workers to time")


def _same(a: Path, b: Path) -> bool:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    return files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file()) and all(
        filecmp.cmp(a / f, b / f, shallow=False) for f in files
    )


def run(args: argparse.Namespace) -> dict:
    import ray

    layer = ManoLayer(load_mano(STANDIN_PATH))
    cams = rig_cameras(3)
    out: dict = {"sessions": args.sessions, "frames_per_session": args.frames, "views": 3, "engines": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        roots = [
            rendered_session(root / "s" / f"{k:03d}", layer, cams, args.frames, seed=k)[0]
            for k in range(args.sessions)
        ]
        calib = save_calibration(root / "calibration.json", {c.name: c for c in cams})
        engines = {"serial": EngineConfig(engine="serial")}
        engines.update({f"ray_{w}": EngineConfig(engine="ray", workers=w) for w in args.workers})
        for name, engine in engines.items():
            t0 = time.perf_counter()
            if engine.engine == "ray":
                start_ray(engine)  # what the command does: a local Ray with its workers at normal priority
            start_s = time.perf_counter() - t0
            summary = reconstruct_corpus(
                roots, calib, STANDIN_PATH, root / name, ReconstructConfig(), engine, progress=False
            )
            wall = time.perf_counter() - t0
            if engine.engine == "ray":
                ray.shutdown()
            out["engines"][name] = {
                "wall_s": round(wall, 1),
                "ray_start_s": round(start_s, 1) if engine.engine == "ray" else None,
                "sessions_per_min": round(60 * args.sessions / wall, 2),
                "episodes": len(summary["episodes"]),
                "identical_to_serial": _same(root / "serial", root / name),
            }
    serial = out["engines"]["serial"]["wall_s"]
    out["speedup_over_serial"] = {n: round(serial / e["wall_s"], 2) for n, e in out["engines"].items()}
    out["machine"] = "shared 2-core CPU; other jobs may run (wall-clock is noisy)"
    return out
