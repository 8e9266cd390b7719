"""``traj2action eval``: evaluate a checkpoint on a task's fixed configurations in the simulation.

Writes ``report.json`` (per trial + summary with 95% CI), a few trial videos and ``trajectories.png``
(predicted trajectory chunks against the executed end-effector path) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from traj2action.constants import PLANS
from traj2action.robot.control_loop import MODES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint in simulation", description=__doc__)
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="run directory (latest checkpoint) or checkpoint"
    )
    p.add_argument("--task", required=True, help="pwb, ptt, srp or spc")
    p.add_argument("--trials", type=int, default=50, help="first N of the 50 fixed configurations")
    p.add_argument("--first-config", type=int, default=0)
    p.add_argument(
        "--split",
        choices=("eval", "val"),
        default="eval",
        help="eval: the 50 reported configurations; val: 50 held-out ones, for choosing scales and settings",
    )
    p.add_argument(
        "--layouts",
        help="a simulated dataset folder: trial k starts as its episode k did (its training layouts, to tell "
        "an under-fitted policy from one short of data) instead of configuration k of --split",
    )
    p.add_argument(
        "--control-hz", type=float, help="execution rate (default: the checkpoint's training rate)"
    )
    p.add_argument("--out", type=Path, help="output folder (default: CHECKPOINT/eval_TASK)")
    p.add_argument("--execute-steps", type=int, default=10, help="actions executed per predicted chunk")
    p.add_argument(
        "--mode",
        choices=MODES,
        default="sync",
        help="sync: hold while the policy thinks; async: keep executing; rtc: async + guided seams; "
        "temporal-ensemble: ACT's averaged chunks",
    )
    p.add_argument(
        "--inference-delay-ms",
        type=float,
        default=0.0,
        help="simulated inference time: the simulation advances while the policy thinks",
    )
    p.add_argument(
        "--plan",
        choices=PLANS,
        default="own",
        help="what the action expert acts on: its own plan, pure-noise trajectory tokens, or the robot "
        "operator's path from the scene as it is (pwb, ptt; tells a wrong plan from an ignored one)",
    )
    p.add_argument(
        "--plan-positions",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="execute the plan's positions: the action chunk's position deltas are the plan's steps, the "
        "action expert gives rotation and gripper (model.plan_positions; default: the checkpoint's)",
    )
    p.add_argument(
        "--plan-noise-scale",
        type=float,
        help="scale of the plan's initial noise: 1 samples the learned distribution, 0 its likeliest path "
        "(model.trajectory_noise_scale; default: the checkpoint's)",
    )
    p.add_argument("--max-steps", type=int, help="actions per trial (default: the task's time limit)")
    p.add_argument("--videos", type=int, default=3, help="trials recorded as mp4")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from traj2action.eval.evaluate import EvalConfig, evaluate_checkpoint

    cfg = EvalConfig(
        trials=args.trials,
        first_config=args.first_config,
        split=args.split,
        control_hz=args.control_hz,
        execute_steps=args.execute_steps,
        mode=args.mode,
        inference_delay_ms=args.inference_delay_ms,
        max_steps=args.max_steps,
        seed=args.seed,
        videos=args.videos,
        plan=args.plan,
        plan_positions=args.plan_positions,
        plan_noise_scale=args.plan_noise_scale,
        layouts=args.layouts,
    )
    out = args.out or Path(args.checkpoint) / f"eval_{args.task}"
    report = evaluate_checkpoint(args.checkpoint, args.task, out, cfg, progress=not args.no_progress)
    print(json.dumps({"report": str(out / "report.json"), **report["summary"]}))
    return 0
