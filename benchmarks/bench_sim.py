"""Simulation speed: control steps/s with both cameras rendering, physics-only steps/s, demos per minute.

Each figure is the median over ``--repeats`` runs; demos per minute come from real collection into a
temporary dataset (scripted expert, video encoding included).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np

from traj2action.constants import EMBODIMENTS, TASKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--steps", type=int, default=300, help="control steps per timing run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=2, help="demos per task and embodiment")
    parser.add_argument("--tasks", default=",".join(TASKS))


def _steps_per_s(task: str, embodiment: str, image_size: int, steps: int, render: bool) -> float:
    from traj2action.sim import make_env
    from traj2action.sim.experts import make_expert

    env = make_env(task, embodiment=embodiment, image_size=image_size, render=render)
    env.reset(seed=0)
    expert = make_expert(env, np.random.default_rng(0))
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(expert.act())
        if terminated or truncated:
            env.reset(seed=1)
            expert = make_expert(env, np.random.default_rng(1))
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def run(args: argparse.Namespace) -> dict:
    from traj2action.sim import collect

    tasks = [t for t in args.tasks.split(",") if t]
    out: dict = {
        "image_size": args.image_size,
        "repeats": args.repeats,
        "steps_per_s": {},
        "demos_per_min": {},
    }
    for task in tasks:
        for emb in EMBODIMENTS:
            key = f"{task}/{emb}"
            rendered = [
                _steps_per_s(task, emb, args.image_size, args.steps, True) for _ in range(args.repeats)
            ]
            physics = [
                _steps_per_s(task, emb, args.image_size, args.steps, False) for _ in range(args.repeats)
            ]
            out["steps_per_s"][key] = {
                "render_left_ego": round(statistics.median(rendered), 1),
                "physics_only": round(statistics.median(physics), 1),
            }
            with tempfile.TemporaryDirectory() as tmp:
                summary = collect(
                    task, emb, args.episodes, f"{tmp}/ds", seed=0, image_size=args.image_size, progress=False
                )
            out["demos_per_min"][key] = {
                "demos_per_min": summary["demos_per_min"],
                "failures": summary["failures"],
                "sim_seconds_per_demo": round(summary["frames"] / 30 / summary["episodes"], 2),
            }
    out["target_steps_per_s"] = 30
    out["meets_target"] = all(v["render_left_ego"] >= 30 for v in out["steps_per_s"].values())
    return out
