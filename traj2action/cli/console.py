"""``traj2action console``: a local web app to record demonstrations, run the fixed evaluation trial by
trial, and look at datasets (docs/console.md). Binds to 127.0.0.1 unless ``--host`` says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("console", help="web console: record, evaluate, view datasets", description=__doc__)
    p.add_argument("--robot", choices=("sim", "franka"), help="overrides the device config's robot")
    p.add_argument("--config", type=Path, help="device config (.json/.toml); default: the simulation")
    p.add_argument("--task", default="pwb", help="sim task id, or the instruction text on a real robot")
    p.add_argument("--out", type=Path, default=Path("data/console"), help="dataset the Record page writes")
    p.add_argument("--episodes", type=int, default=50, help="the Record page's episode target")
    p.add_argument("--checkpoint", type=Path, help="policy for the Evaluate page (a run or checkpoint)")
    p.add_argument("--trials", type=int, default=50, help="evaluation trials (the first N configurations)")
    p.add_argument("--split", choices=("eval", "val"), default="eval")
    p.add_argument("--max-steps", type=int, help="actions per trial (default: the task's time limit)")
    p.add_argument(
        "--eval-out", type=Path, help="folder of the evaluation report (default: CHECKPOINT/console_TASK)"
    )
    p.add_argument("--data-root", type=Path, nargs="*", default=[Path("data")], help="datasets shown")
    p.add_argument("--fast", action="store_true", help="simulation: run evaluation trials unpaced")
    p.add_argument("--host", default="127.0.0.1", help="bind address (a wider one is explicit)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run)


def build_console(args: argparse.Namespace):
    """The :class:`~traj2action.console.server.Console` the arguments describe (nothing started yet)."""
    from traj2action import constants as C
    from traj2action.console.controllers import EvalController, FrameBuffer, RecordController
    from traj2action.console.server import Console
    from traj2action.eval.evaluate import EvalConfig
    from traj2action.robot.config import CONFIG_DIR, load_device_config
    from traj2action.robot.recorder import recording_setup

    device = load_device_config(args.config or CONFIG_DIR / "sim.json")
    if args.robot:
        device = dataclasses.replace(device, robot=args.robot)
    if device.robot == "sim" and args.task not in C.TASKS:
        raise ValueError(f"unknown task {args.task!r} for the simulation; tasks: {', '.join(C.TASKS)}")
    if device.robot == "franka" and device.teleop == "scripted":
        raise ValueError("the scripted operator drives the simulation only: set teleop in the device config")
    record_frames, eval_frames = FrameBuffer(), FrameBuffer()
    record = RecordController(
        lambda prompt: recording_setup(device, args.task, prompt, None, args.seed, keys=False),
        args.out,
        args.task,
        args.episodes,
        record_frames,
        teleop_name="scripted operator (simulation)" if device.teleop == "scripted" else device.teleop,
    )
    evaluate = None
    if args.checkpoint is not None:
        if device.robot != "sim":
            raise ValueError(
                "the Evaluate page runs the simulation's trials; on a Franka use traj2action run"
            )
        cfg = EvalConfig(trials=args.trials, split=args.split, max_steps=args.max_steps, videos=0)
        out = args.eval_out or Path(args.checkpoint) / f"console_{args.task}"
        evaluate = EvalController(args.checkpoint, args.task, out, cfg, eval_frames, realtime=not args.fast)
    roots = [*args.data_root, args.out.parent if args.out.parent != Path("") else Path(".")]
    return Console(record, evaluate, roots, record_frames, eval_frames)


def _run(args: argparse.Namespace) -> int:
    from traj2action.console.server import ConsoleServer

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"[console] listening on {args.host}: anyone who reaches it can move the robot", file=sys.stderr
        )
    console = build_console(args)
    server = ConsoleServer(console, args.host, args.port)
    print(f"[console] http://{args.host}:{server.server_address[1]}/  (Ctrl-C stops)", file=sys.stderr)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.closing.set()
        console.record.close()
        if console.evaluate is not None:
            console.evaluate.close()
        server.server_close()
    return 0
