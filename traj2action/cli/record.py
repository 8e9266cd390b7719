"""``traj2action record robot|human``: teleoperated robot episodes into a dataset, human sessions.

Keys while recording: s start, y success (save), d discard, r reset (new start pose), q quit; Ctrl-C
also quits cleanly (the episode in progress is dropped, saved ones are kept).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def _device_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="device config (.json/.toml); default: the simulation")
    p.add_argument(
        "--device", choices=("spacemouse", "scripted"), help="teleop device (overrides the config)"
    )
    p.add_argument("--episodes", type=int, default=None, help="stop after this many saved episodes")
    p.add_argument("--seed", type=int, default=0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record robot episodes or human sessions", description=__doc__)
    groups = p.add_subparsers(dest="what", metavar="{robot,human}", required=True)
    r = groups.add_parser("robot", help="SpaceMouse teleoperation into a LeRobot dataset (appends)")
    r.add_argument("--task", required=True, help="sim task id (pwb, ptt, srp, spc) or the instruction text")
    r.add_argument("--out", required=True, type=Path, help="dataset folder (created, or appended to)")
    r.add_argument(
        "--instruction", help="language instruction stored with each episode (default: the task's)"
    )
    _device_args(r)
    r.set_defaults(func=_reporting(_robot))
    h = groups.add_parser("human", help="four synchronised cameras into session folders")
    h.add_argument("--out", required=True, type=Path, help="folder of sessions (session_NNNN/)")
    h.add_argument("--task", default="pwb", help="sim task id (scripted) or the instruction text")
    _device_args(h)
    h.set_defaults(func=_reporting(_human))


def _reporting(handler):
    """Hardware faults (missing extra, robot refused, camera silent) as one error line, exit status 2."""

    def run(args) -> int:
        from traj2action.robot.interfaces import HARDWARE_ERRORS

        try:
            return handler(args)
        except HARDWARE_ERRORS as e:
            print(f"traj2action record {args.what}: error: {e}", file=sys.stderr)
            return 2

    return run


def _config(args):
    from traj2action.robot.config import CONFIG_DIR, load_device_config

    cfg = load_device_config(args.config or CONFIG_DIR / "sim.json")
    if args.device:
        cfg = dataclasses.replace(cfg, teleop=args.device)
    return cfg


def _print_event(name: str, info: dict) -> None:
    print(f"[record] {name} {json.dumps(info)}", file=sys.stderr)


def _robot(args) -> int:
    from traj2action.robot.control_loop import stop_on_sigint
    from traj2action.robot.recorder import record_robot, recording_setup

    cfg = _config(args)
    robot, teleop, rec = recording_setup(cfg, args.task, args.instruction, args.episodes, args.seed)
    if cfg.teleop == "spacemouse":
        print("keys: s start, y success, d discard, r reset, q quit", file=sys.stderr)
    try:
        with stop_on_sigint() as stop:
            summary = record_robot(robot, teleop, args.out, rec, stop=stop, on_event=_print_event)
    finally:
        teleop.disconnect()
        robot.disconnect()
    print(json.dumps(summary.to_json(), indent=2))
    return 0 if summary.error is None else 1


def _human(args) -> int:
    from traj2action.robot.control_loop import stop_on_sigint
    from traj2action.robot.recorder import HumanRecordConfig, record_human, record_human_sim

    cfg = _config(args)
    if cfg.teleop == "scripted":
        from traj2action.robot.sim import SimHumanRig

        rig = SimHumanRig(args.task, image_size=cfg.image_size, fps=cfg.control_hz)
        rec = HumanRecordConfig(task=args.task, fps=cfg.control_hz, static_cameras=rig.static_cameras)
        try:
            summary = record_human_sim(rig, args.out, rec, args.episodes or 1, args.seed, _print_event)
        finally:
            rig.close()
    else:
        from traj2action.robot.cameras import make_camera
        from traj2action.robot.teleop import TerminalKeys

        static = tuple(c.name for c in cfg.cameras if c.name != "ego")
        rec = HumanRecordConfig(
            task=args.task, fps=cfg.control_hz, static_cameras=static, max_episodes=args.episodes
        )
        cameras = {c.name: make_camera(c) for c in cfg.cameras}
        keys = TerminalKeys()
        for cam in cameras.values():
            cam.connect()
        keys.connect()
        print("keys: s start, y success, d discard, q quit", file=sys.stderr)
        try:
            with stop_on_sigint() as stop:
                summary = record_human(cameras, keys, args.out, rec, stop=stop, on_event=_print_event)
        finally:
            keys.disconnect()
            for cam in cameras.values():
                cam.disconnect()
    print(json.dumps(summary.to_json(), indent=2))
    return 0 if summary.error is None else 1
