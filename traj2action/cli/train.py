"""``traj2action train``: train a policy on robot (and human) datasets; rerun the same command to resume.

Multi-GPU: ``accelerate launch -m traj2action.cli.main train ...`` (the batch size stays global).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from traj2action import constants as C


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a policy (resumes a killed run)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: traj2action train --preset sim --robot data/pwb_robot --human data/pwb_human "
        "--variant traj2action --out runs/pwb_t2a optim.lr=3e-4 data.human_batch_size=16",
    )
    p.add_argument("--preset", default="sim", help="training preset (pi0, sim, sim-state, tiny)")
    p.add_argument(
        "--robot", type=Path, action="append", required=True, help="robot dataset dir (repeatable)"
    )
    p.add_argument("--human", type=Path, action="append", default=[], help="human dataset dir (repeatable)")
    p.add_argument("--variant", choices=C.VARIANTS, help="model variant (default: the preset's)")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, logs, run.json)")
    p.add_argument("--steps", type=int, help="optimiser steps (default: the preset's)")
    p.add_argument("--seed", type=int, help="random seed (default: the preset's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "overrides", nargs="*", metavar="FIELD=VALUE", help="config overrides, e.g. model.expert.depth=2"
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json

    from traj2action.train.data import build_training_data, training_config
    from traj2action.train.trainer import train

    cfg = training_config(args.preset, args.robot, args.variant, args.overrides, args.steps, args.seed)
    data = build_training_data(cfg, args.robot, args.human)
    s = data.summary
    print(
        f"[train] {args.out}: {cfg.model.variant}, {s['robot_episodes']} robot + {s['human_episodes']} human "
        f"episodes ({s['samples']} frames), {cfg.steps} steps of batch {cfg.batch_size}",
        file=sys.stderr,
    )
    command = shlex.join(["traj2action", *sys.argv[1:]]) if sys.argv[1:2] == ["train"] else None
    result = train(cfg, args.out, data, command=command, progress=not args.no_progress)
    print(
        json.dumps(
            {
                "run": str(result.run_dir),
                "checkpoint": str(result.checkpoint),
                "step": result.step,
                "resumed_from": result.resumed_from,
                "wall_s": round(result.wall_s, 2),
                "losses": result.last_losses,
            }
        )
    )
    return 0
