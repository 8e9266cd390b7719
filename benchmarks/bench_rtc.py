"""Execution modes against inference delay, in simulation: sync, async and rtc at simulated delays.

For a trained checkpoint and a task, every (mode, delay) cell runs the fixed evaluation trials with
``eval``'s machinery (``EvalConfig.mode`` / ``inference_delay_ms``: the simulation advances while the
policy thinks and the policy sees the observation from when it started) and reports the score with its 95%
interval, the robot's idle steps per chunk boundary (after the first chunk, whose inference always waits),
and the largest jump in commanded translation at a
seam against the largest within a chunk (medians over trials). It also times what an RTC request costs
the server's model over a plain one (same observation, median of ``--repeats``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from traj2action.robot.control_loop import MODES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="run folder or checkpoint")
    parser.add_argument("--task", default="pwb")
    parser.add_argument("--trials", type=int, default=10, help="trials per cell (docs quote 50)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=["sync", "async", "rtc"])
    parser.add_argument("--delays-ms", nargs="+", type=float, default=[0.0, 100.0, 300.0])
    parser.add_argument("--split", default="eval")
    parser.add_argument("--repeats", type=int, default=10, help="timed server requests per kind")


def _median(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(statistics.median(vals)) if vals else None


def _cell(checkpoint: Path, task: str, mode: str, delay: float, trials: int, split: str) -> dict:
    from traj2action.eval.evaluate import EvalConfig, evaluate_checkpoint

    cfg = EvalConfig(trials=trials, split=split, mode=mode, inference_delay_ms=delay, videos=0)
    with tempfile.TemporaryDirectory() as out:
        report = evaluate_checkpoint(checkpoint, task, Path(out), cfg, progress=False)
    rows, s = report["trials"], report["summary"]
    idle = [r["hold_steps_after_start"] / max(r["chunks"] - 1, 1) for r in rows]  # per chunk boundary
    return {
        "mode": mode,
        "delay_ms": delay,
        "metric": s["metric"],
        "score": s["score"],
        "ci95": s["score_ci95"],
        "trials": s["trials"],
        "idle_steps_per_chunk": float(np.mean(idle)),
        "seam_jump_m": _median([r.get("seam_jump_m") for r in rows]),
        "within_chunk_jump_m": _median([r.get("within_chunk_jump_m") for r in rows]),
        "wall_s": round(report["wall_s"], 1),
    }


def _server_cost(checkpoint: Path, task: str, repeats: int) -> dict:
    """Median ms of the served model's reply to a plain and to an RTC request (the previous chunk from
    step 10 on, 3 committed steps)."""
    import torch

    from traj2action import constants as C
    from traj2action.eval.evaluate import load_policy, make_sim_robot
    from traj2action.serve.policy import InferenceConfig, ModelPolicy
    from traj2action.train import checkpoint as ck

    policy = load_policy(ck.resolve_checkpoint(checkpoint))
    fn = ModelPolicy(policy, InferenceConfig(seed=0))
    robot = make_sim_robot(task, policy.cfg.vision.image_size, policy.cfg.control_hz)
    robot.connect()
    try:
        robot.reset(config_index=0)
        obs = robot.observe(render=policy.cfg.use_images)
    finally:
        robot.disconnect()
    first = fn(obs)
    rtc = {**obs, C.RTC_ACTION_PREFIX: first["action"][10:], C.RTC_DELAY: 3}
    if "trajectory" in first:
        rtc[C.RTC_TRAJECTORY_PREFIX] = first["trajectory"][10:]
    times: dict[str, list[float]] = {"plain": [], "rtc": []}
    with torch.no_grad():
        for _ in range(repeats):
            for kind, request in (("plain", obs), ("rtc", rtc)):
                t0 = time.perf_counter()
                fn(request)
                times[kind].append(time.perf_counter() - t0)
    plain, guided = (statistics.median(times[k]) * 1e3 for k in ("plain", "rtc"))
    return {"plain_ms": round(plain, 2), "rtc_ms": round(guided, 2), "rtc_extra_ms": round(guided - plain, 2)}


def run(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(1)
    cells = []
    for delay in args.delays_ms:
        for mode in args.modes:
            print(f"[bench rtc] {args.task} {mode} at {delay:g} ms", file=sys.stderr)
            cells.append(_cell(args.checkpoint, args.task, mode, delay, args.trials, args.split))
    return {
        "checkpoint": str(args.checkpoint),
        "task": args.task,
        "split": args.split,
        "cells": cells,
        "server": _server_cost(args.checkpoint, args.task, args.repeats),
    }
