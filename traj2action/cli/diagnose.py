"""``traj2action diagnose``: does a checkpoint's action expert follow its own trajectory plan?

Offline figures on a fixed, seeded subset of frames of the datasets given (episodes the checkpoint was
NOT trained on): action errors when the trajectory tokens are the policy's own plan, the ground truth or
pure noise (teacher forcing), plan accuracy (ADE/FDE, jitter) on robot and human frames, and how much the
predicted action velocity moves when the plan is swapped against when the observation is. Prints the JSON
and writes diagnose.json and diagnose.png to --out. With --trials N --task T it also runs N closed-loop
trials in the simulation with the policy's own plan and with pure-noise trajectory tokens.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diagnose",
        help="does the action expert follow its trajectory plan (offline figures)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: traj2action diagnose --checkpoint runs/pwb_t2a --data data/pwb_robot_heldout "
        "--data data/pwb_human_heldout --out runs/pwb_t2a/diagnose",
    )
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="run directory (latest checkpoint) or checkpoint"
    )
    p.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="held-out robot or human dataset dir (repeatable; episodes not trained on)",
    )
    p.add_argument("--episodes", type=int, help="use only the first N episodes of each dataset")
    p.add_argument("--samples", type=int, default=256, help="frames per embodiment (seeded draw)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--num-steps", type=int, help="Euler steps (default: the checkpoint's)")
    p.add_argument(
        "--grasp-window-s", type=float, default=0.5, help="by_phase: a chunk closing within this is 'grasp'"
    )
    p.add_argument(
        "--feedback-shift-m",
        type=float,
        default=0.03,
        help="endpoint_feedback: how far the endpoint is moved",
    )
    p.add_argument(
        "--feedback-horizon-s", type=float, default=1.0, help="endpoint_feedback: seconds of actions counted"
    )
    p.add_argument("--trials", type=int, default=0, help="closed-loop trials in simulation (needs --task)")
    p.add_argument("--task", help="pwb, ptt, srp or spc (for --trials)")
    p.add_argument("--out", type=Path, help="output folder (default: CHECKPOINT/diagnose)")
    p.add_argument("--seed", type=int, default=0, help="seed of the frame subset and of the noise")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (fast on CPUs with bf16 units)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import torch

    from traj2action.eval.diagnose import DiagnoseConfig, diagnose_checkpoint

    if (args.trials > 0) != (args.task is not None):
        raise ValueError("--trials N and --task T go together (closed-loop trials need both)")
    if args.trials < 0:
        raise ValueError(f"--trials must be >= 0, got {args.trials}")
    cfg = DiagnoseConfig(
        samples=args.samples,
        batch_size=args.batch_size,
        seed=args.seed,
        episodes=args.episodes,
        num_steps=args.num_steps,
        grasp_window_s=args.grasp_window_s,
        feedback_shift_m=args.feedback_shift_m,
        feedback_horizon_s=args.feedback_horizon_s,
        autocast="bf16" if args.bf16 else "none",
    )
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    out = args.out or Path(args.checkpoint) / "diagnose"
    report = diagnose_checkpoint(
        args.checkpoint,
        args.data,
        out,
        cfg,
        trials=args.trials,
        task=args.task,
        device=args.device,
        progress=not args.no_progress,
    )
    for warning in report["warnings"]:
        print(f"[diagnose] warning: {warning}", file=sys.stderr)
    print(json.dumps({"report": str(out / "diagnose.json"), **report}, indent=2))
    return 0
