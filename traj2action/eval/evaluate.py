"""Evaluation over a task's fixed trial set, through THE control loop (``traj2action.robot.control_loop``).

A trial = reset the robot to fixed configuration ``k`` (0..49), run one episode of the policy, record
success / waypoints. Trials are seeded by their index, so re-running an evaluation reproduces it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from traj2action import constants as C
from traj2action.config import frozen
from traj2action.robot.control_loop import EpisodeRecord, LoopConfig, PolicyFn, run_episode
from traj2action.robot.interfaces import Robot

from .metrics import summarise

NUM_CONFIGS = 50


@frozen
class EvalConfig:
    trials: int = NUM_CONFIGS  # the first ``trials`` of the task's fixed configurations
    first_config: int = 0
    execute_steps: int = 10  # actions executed from each predicted chunk
    max_steps: int = 450  # actions per trial (15 s at 30 Hz)
    control_hz: float = 30.0
    seed: int = 0  # trial k samples its flow-matching noise from seed + k
    videos: int = 3  # record the first ``videos`` trials
    video_camera: str = "left"


def trial_indices(cfg: EvalConfig) -> list[int]:
    if cfg.trials < 1 or cfg.first_config < 0 or cfg.first_config + cfg.trials > NUM_CONFIGS:
        raise ValueError(
            f"trials {cfg.first_config}..{cfg.first_config + cfg.trials - 1} are outside the {NUM_CONFIGS} "
            "fixed configurations (0..49)"
        )
    return list(range(cfg.first_config, cfg.first_config + cfg.trials))


class FrameRecorder:
    """Wraps a robot so every observation after an action also renders one camera, for a trial video.

    The control loop renders only when it predicts a new chunk; a video wants every control step, so only
    recorded trials pay for the extra rendering.
    """

    def __init__(self, robot: Robot, camera: str):
        self.robot, self.key = robot, f"{C.IMAGE_PREFIX}{camera}"
        self.frames: list[np.ndarray] = []

    def observe(self, render: bool = True) -> dict[str, Any]:
        obs = self.robot.observe(render=True)
        if self.key not in obs:
            raise ValueError(f"cannot record a video of camera {self.key!r}: the robot has {sorted(obs)}")
        if not render or not self.frames:  # a render=True call repeats the state of the step before it
            self.frames.append(np.asarray(obs[self.key]))
        return obs

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)


def run_trials(
    robot: Robot,
    policy_fn: PolicyFn,
    task: str,
    metric: str,
    cfg: EvalConfig,
    reset_options: Callable[[int], Mapping[str, Any]] = lambda k: {"config_index": k},
    progress: bool = True,
) -> tuple[list[dict[str, Any]], list[EpisodeRecord], dict[int, list[np.ndarray]]]:
    """Run the trials; returns per-trial JSON rows, the episode records, and video frames by trial."""
    loop = LoopConfig(
        control_hz=cfg.control_hz, execute_steps=cfg.execute_steps, max_steps=cfg.max_steps, realtime=False
    )
    indices = trial_indices(cfg)
    rows, records, videos = [], [], {}
    bar = tqdm(indices, desc=f"eval {task}", unit="trial", disable=not progress, dynamic_ncols=True)
    successes = 0
    for n, k in enumerate(bar):
        torch.manual_seed(cfg.seed + k)
        robot.reset(**reset_options(k))
        target: Any = FrameRecorder(robot, cfg.video_camera) if n < cfg.videos else robot
        t0 = time.monotonic()
        record = run_episode(target, policy_fn, loop, task=task)
        if isinstance(target, FrameRecorder):
            videos[k] = target.frames
        row = {"config_index": k, **record.summary(), "wall_s": time.monotonic() - t0}
        rows.append(row)
        records.append(record)
        successes += bool(row["success"])
        bar.set_postfix(success=f"{successes}/{n + 1}")
    return rows, records, videos


def summary_of(rows: Sequence[Mapping[str, Any]], metric: str) -> dict[str, Any]:
    waypoints = [r.get("waypoints") or 0 for r in rows] if metric == "task_progress" else None
    return summarise(metric, [bool(r["success"]) for r in rows], waypoints)
