"""``traj2action run --server URL --robot {sim,franka,kinematic}``: drive a robot from a remote policy.

Each episode: reset the robot (in simulation to evaluation configuration k), then the control loop
(observe -> remote chunk -> execute) until success, a stop or ``--max-steps``. Ctrl-C ends the episode
in progress cleanly and stops. With ``--out`` every episode's record is written for analysis.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from traj2action.robot.control_loop import MODES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a robot from a remote policy server", description=__doc__)
    p.add_argument("--server", required=True, help="policy server, host:port or ws://host:port")
    p.add_argument(
        "--token",
        default=os.environ.get("TRAJ2ACTION_SERVE_TOKEN"),
        help="the server's shared secret (default: $TRAJ2ACTION_SERVE_TOKEN)",
    )
    p.add_argument("--robot", choices=("sim", "franka", "kinematic"), help="overrides the device config")
    p.add_argument("--config", type=Path, help="device config (.json/.toml); default: the simulation")
    p.add_argument("--task", help="sim task id (pwb, ptt, srp, spc); for real robots the instruction text")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--first-config", type=int, default=0, help="sim: first evaluation configuration index")
    p.add_argument("--execute-steps", type=int, default=10)
    p.add_argument(
        "--mode",
        choices=MODES,
        default="sync",
        help="sync: hold while the policy thinks; async: keep executing; rtc: async + guided seams; "
        "temporal-ensemble: ACT's averaged chunks",
    )
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--policy-timeout", type=float, default=1.0, help="s before the robot holds still")
    p.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="pace at control_hz (default: on for real robots, off in simulation)",
    )
    p.add_argument("--out", type=Path, help="folder for episodes.json and episode_NNN.npz records")
    p.set_defaults(func=_run)


def save_record(path: Path, rec) -> None:
    """One episode as arrays: states, sent and commanded actions, predicted chunks (and plans)."""
    import numpy as np

    arrays = {"states": rec.states, "sent": rec.sent, "commanded": rec.commanded}
    if rec.chunks:
        arrays["chunk_steps"] = np.array([c.step for c in rec.chunks])
        arrays["chunk_actions"] = np.stack([c.action for c in rec.chunks])
        arrays["chunk_latency_s"] = np.array([c.latency_s for c in rec.chunks])
        if all(c.trajectory is not None for c in rec.chunks):
            arrays["chunk_trajectories"] = np.stack([c.trajectory for c in rec.chunks])
    np.savez_compressed(path, **arrays)


def _run(args: argparse.Namespace) -> int:
    from traj2action import constants as C
    from traj2action.robot.config import CONFIG_DIR, load_device_config
    from traj2action.robot.control_loop import LoopConfig, run_episode, stop_on_sigint
    from traj2action.robot.factory import make_robot
    from traj2action.robot.interfaces import HARDWARE_ERRORS
    from traj2action.serve.client import PolicyClient

    cfg = load_device_config(args.config or CONFIG_DIR / "sim.json")
    if args.robot:
        cfg = dataclasses.replace(cfg, robot=args.robot)
    if cfg.robot == "franka" and not cfg.cameras:
        raise ValueError("--robot franka needs a device config (--config) with its host and cameras")
    sim = cfg.robot == "sim"
    if sim and args.task is not None and args.task not in C.TASKS:
        raise ValueError(f"--task for the simulation must be one of {C.TASKS}, got {args.task!r}")
    realtime = (not sim) if args.realtime is None else args.realtime
    try:
        client = PolicyClient(args.server, token=args.token or None)
    except ConnectionError as e:
        print(f"traj2action run: error: {e}", file=sys.stderr)
        return 2
    print(f"[run] server metadata: {json.dumps(client.metadata)}", file=sys.stderr)
    # Chunks execute at the rate the policy was trained at; a server that does not say (a stock openpi
    # server) gets the device config's rate.
    hz = float(client.metadata.get("control_hz") or cfg.control_hz)
    cfg = dataclasses.replace(cfg, control_hz=hz, sim=dataclasses.replace(cfg.sim, control_hz=hz))
    loop = LoopConfig(
        control_hz=hz,
        execute_steps=args.execute_steps,
        mode=args.mode,
        max_steps=args.max_steps,
        realtime=realtime,
        policy_timeout_s=args.policy_timeout,
    )
    robot = make_robot(cfg, task=args.task if sim else None)
    try:
        robot.connect()
    except HARDWARE_ERRORS as e:
        client.close()
        print(f"traj2action run: error: {e}", file=sys.stderr)
        return 2
    summaries = []
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
    keys = None
    try:
        with stop_on_sigint() as stop:
            if realtime and sys.stdin.isatty():
                from traj2action.robot.teleop import TerminalKeys

                keys = TerminalKeys(stop=stop)
                keys.connect()
                print("[run] press q (or Ctrl-C) to stop", file=sys.stderr)
            for k in range(args.episodes):
                if stop.is_set():
                    break
                robot.reset(**({"config_index": args.first_config + k} if sim else {}))
                instruction = None if sim else args.task
                rec = run_episode(robot, client, loop, task=instruction, stop=stop)
                summary = {"episode": k, **rec.summary()}
                summaries.append(summary)
                print(json.dumps(summary), file=sys.stderr)
                if args.out:
                    save_record(args.out / f"episode_{k:03d}.npz", rec)
    finally:
        if keys is not None:
            keys.disconnect()
        robot.disconnect()
        client.close()
    result = {
        "episodes": len(summaries),
        "success_rate": sum(s["success"] for s in summaries) / max(len(summaries), 1),
        "summaries": summaries,
    }
    if args.out:
        (args.out / "episodes.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0
