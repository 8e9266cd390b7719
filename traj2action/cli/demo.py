"""``traj2action demo``: collect → train baseline and traj2action → evaluate, on PWB in simulation.

Rerunning it reuses whatever already finished (datasets, trainings, evaluations).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the end-to-end simulation demo (12-35 minutes on 2 CPU cores)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    p.add_argument("--scale", default="default", help="default, or tiny (a one-minute smoke test)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from traj2action.experiments.demo import format_table, run_demo

    result = run_demo(args.out, args.scale, args.seed, progress=not args.no_progress)
    print(format_table(result["rows"]))
    print(f"\nplots: {args.out / 'demo.png'}, {args.out}/runs/*/eval_pwb/trajectories.png")
    print(f"results: {args.out / 'results.json'}  ({result['wall_s'] / 60:.1f} min)")
    return 0
