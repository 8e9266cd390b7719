"""``traj2action dataset``: inspect, resample and generate LeRobot datasets."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect, resample or generate datasets", description=__doc__)
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    q = dsub.add_parser("info", help="embodiment, fps, features, episodes, tasks and collection times")
    q.add_argument("root", type=Path, help="dataset folder (LeRobot v3.0 or v2.1)")
    q.add_argument("--json", action="store_true", help="print JSON instead of text")
    q.set_defaults(func=_info)

    r = dsub.add_parser(
        "resample", help="write a copy at a lower fps, actions recomputed between kept frames"
    )
    r.add_argument("src", type=Path)
    r.add_argument("dst", type=Path)
    r.add_argument("--fps", type=float, required=True, help="target fps; must divide the source fps")
    r.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    r.set_defaults(func=_resample)

    g = dsub.add_parser("synth", help="write a generated dataset (smoke runs, benchmarks; no simulator)")
    g.add_argument("root", type=Path)
    g.add_argument("--embodiment", choices=("robot", "human"), default="robot")
    g.add_argument("--episodes", type=int, default=4)
    g.add_argument("--length", type=int, default=60, help="frames per episode")
    g.add_argument("--image-size", type=int, default=96)
    g.add_argument("--fps", type=float, default=30)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--overwrite", action="store_true")
    g.set_defaults(func=_synth)


def _fmt(v, spec: str = ".1f") -> str:
    return "unknown" if v is None else format(v, spec)


def format_info(s: dict) -> str:
    lines = [
        f"{s['root']}  (LeRobot {s['codebase_version']})",
        f"embodiment: {s['embodiment']}   robot_type: {s['robot_type'] or '-'}   fps: {s['fps']:g}",
        f"episodes: {s['episodes']}   frames: {s['frames']}   tasks: {len(s['tasks'])}",
        "features:",
    ]
    width = max((len(k) for k in s["features"]), default=10)
    for k, ft in s["features"].items():
        lines.append(f"  {k:<{width}}  {ft['dtype']:<8} {tuple(ft['shape'])}")
    if s["per_task"]:
        tw = max(len(t["task"]) for t in s["per_task"])
        lines.append("per task:")
        lines.append(f"  {'task':<{tw}}  {'demos':>5}  {'collect min':>11}  {'reset min':>9}  {'s/demo':>7}")
        for t in s["per_task"]:
            lines.append(
                f"  {t['task']:<{tw}}  {t['demos']:>5}  {_fmt(t['collect_min']):>11}  {_fmt(t['reset_min']):>9}  "
                f"{_fmt(t['seconds_per_demo']):>7}"
            )
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from traj2action.data import Dataset

    s = Dataset(args.root).summary()
    print(json.dumps(s, indent=2) if args.json else format_info(s))
    return 0


def _resample(args: argparse.Namespace) -> int:
    from traj2action.data.resample import resample_dataset

    ds = resample_dataset(args.src, args.dst, args.fps, overwrite=args.overwrite)
    print(f"wrote {ds.root}: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps:g} fps")
    return 0


def _synth(args: argparse.Namespace) -> int:
    from traj2action.data import Dataset
    from traj2action.data.synthetic import write_synthetic

    write_synthetic(
        args.root,
        args.embodiment,
        args.episodes,
        args.length,
        args.image_size,
        fps=args.fps,
        seed=args.seed,
        overwrite=args.overwrite,
    )
    ds = Dataset(args.root)
    print(f"wrote {ds.root}: {ds.embodiment}, {ds.num_episodes} episodes, {ds.num_frames} frames")
    return 0
