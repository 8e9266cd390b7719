"""``traj2action sim``: collect scripted demonstrations, picture a task's cameras, replay an episode."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from traj2action.constants import EMBODIMENTS, TASKS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="simulation: collect demos, view cameras, replay episodes", description=__doc__
    )
    s = p.add_subparsers(dest="sim_command", required=True)

    c = s.add_parser("collect", help="record scripted demonstrations as a dataset")
    c.add_argument("--task", required=True, choices=TASKS)
    c.add_argument("--embodiment", default="robot", choices=EMBODIMENTS)
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument(
        "--out", type=Path, required=True, help="dataset folder (must not exist, or --overwrite / --resume)"
    )
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--image-size", type=int, default=96)
    c.add_argument("--fps", type=int, default=30)
    c.add_argument("--tray", choices=("yellow", "blue"), help="PTT only: always this target tray (zero-shot)")
    c.add_argument(
        "--push",
        type=float,
        default=0.0,
        help="robot only: record recovery demonstrations, each from the end of a nudge of up to PUSH metres "
        "in a random motion phase (docs/simulation.md)",
    )
    c.add_argument(
        "--reach",
        default="hover",
        choices=("hover", "direct"),
        help="human only: reach for each object from above it as a gripper must (hover), or in one arc as "
        "people do (direct; docs/simulation.md)",
    )
    c.add_argument(
        "--after-success",
        type=float,
        default=0.0,
        help="seconds each demonstration goes on being recorded past its first successful frame, the "
        "operator finishing its plan (default 0: it stops there; docs/simulation.md)",
    )
    c.add_argument("--overwrite", action="store_true", help="delete what --out holds and start again")
    c.add_argument(
        "--resume",
        action="store_true",
        help="continue a killed or shorter collection of the same settings in --out (keeps its episodes)",
    )
    c.set_defaults(func=_collect)

    v = s.add_parser("view", help="write a picture of every camera of a task")
    v.add_argument("--task", required=True, choices=TASKS)
    v.add_argument("--embodiment", default="robot", choices=EMBODIMENTS)
    v.add_argument("--out", type=Path, default=Path("sim_view"))
    v.add_argument("--size", type=int, default=256, help="pixels per camera")
    v.add_argument("--config-index", type=int, default=0, help="evaluation configuration to show")
    v.set_defaults(func=_view)

    r = s.add_parser("replay", help="write an mp4 of one episode of a dataset, all cameras side by side")
    r.add_argument("dataset", type=Path)
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--out", type=Path, required=True)
    r.set_defaults(func=_replay)


def _collect(args: argparse.Namespace) -> int:
    from traj2action.sim.collection import collect

    summary = collect(
        args.task,
        embodiment=args.embodiment,
        episodes=args.episodes,
        out_dir=args.out,
        seed=args.seed,
        image_size=args.image_size,
        fps=args.fps,
        tray=args.tray,
        overwrite=args.overwrite,
        resume=args.resume,
        push=args.push,
        reach=args.reach,
        after_success=args.after_success,
    )
    print(json.dumps(summary))
    return 0


def _view(args: argparse.Namespace) -> int:
    from traj2action.sim.view import write_views

    paths = write_views(
        args.task, args.out, embodiment=args.embodiment, size=args.size, config_index=args.config_index
    )
    print(json.dumps({"task": args.task, "files": [str(p) for p in paths]}))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from traj2action.sim.view import replay

    print(json.dumps({"out": str(replay(args.dataset, args.episode, args.out))}))
    return 0
