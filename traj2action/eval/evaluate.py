"""Evaluation over a task's fixed trial set, through THE control loop (``traj2action.robot.control_loop``).

A trial = reset the robot to fixed configuration ``k`` (0..49), run one episode of the policy, record
success / waypoints. Trials are seeded by their index, so re-running an evaluation reproduces it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from traj2action import constants as C
from traj2action.config import frozen
from traj2action.robot.control_loop import EpisodeRecord, LoopConfig, PolicyFn, run_episode
from traj2action.robot.interfaces import Robot

from .metrics import FAILURE_KINDS, failure_kind, summarise

NUM_CONFIGS = C.NUM_EVAL_CONFIGS
START_SEED = 10_000


@frozen
class EvalConfig:
    trials: int = NUM_CONFIGS  # the first ``trials`` of the task's fixed configurations
    first_config: int = 0
    configs: tuple[int, ...] | None = None  # explicit configuration indices (overrides trials/first_config)
    # Which fixed set: "eval" (reported numbers) or "val" (held out for choosing scales and settings).
    split: str = "eval"
    # Where trial k starts the arm: "random" draws a start pose from the demonstrations' start box with
    # seed START_SEED + k (fixed per trial, inside the training distribution); "home" uses the env's home
    # pose, which the scripted demonstrations never start from.
    start: Literal["random", "home"] = "random"
    execute_steps: int = 10  # actions executed from each predicted chunk
    mode: str = "sync"  # the control loop's execution mode (robot.control_loop.MODES)
    # Simulated inference delay: the simulation advances this long (rounded up to control periods) while the
    # policy thinks, and the policy sees the observation from when it started.
    inference_delay_ms: float = 0.0
    max_steps: int | None = None  # actions per trial; None: the task's time limit at control_hz
    control_hz: float | None = None  # None: the rate the checkpoint was trained at (its model.control_hz)
    seed: int = 0  # trial k samples its flow-matching noise from seed + k
    videos: int = 3  # record the first ``videos`` trials
    video_camera: str = "left"
    # CPU threads for the policy while evaluating (0: leave torch's setting). One observation at a time
    # means small matrices, where a second thread mostly waits; on a shared machine it is ~10x slower.
    torch_threads: int = 1
    # Which plan the action expert acts on (traj2action.eval.plans): "own" (the policy as trained), "noise"
    # (pure-noise trajectory tokens) or "oracle" (the robot operator's path from the scene as it is; one-pick
    # simulated tasks). Only variants with a trajectory expert take "noise" or "oracle".
    plan: str = "own"
    # Execute the plan's positions (model.plan_positions) or not; None: as the checkpoint says (the report
    # records the setting used).
    plan_positions: bool | None = None
    # The plan's initial-noise scale (model.trajectory_noise_scale); None: as the checkpoint says.
    plan_noise_scale: float | None = None
    # A simulated dataset folder: trial k starts as its episode k did (layout and start pose) instead of
    # configuration k of ``split``, to score a policy on its own training layouts (a policy that fails
    # there is under-fitted or broken, not short of data).
    layouts: str | None = None


def trial_indices(cfg: EvalConfig) -> list[int]:
    from traj2action.sim.tasks import SPLITS

    if cfg.split not in SPLITS:
        raise ValueError(f"unknown configuration split {cfg.split!r}; splits: {', '.join(SPLITS)}")
    if cfg.configs is not None:
        bad = [k for k in cfg.configs if not 0 <= k < NUM_CONFIGS]
        if bad or not cfg.configs:
            raise ValueError(f"configs {list(cfg.configs)} must be a non-empty list of indices in 0..49")
        return list(cfg.configs)
    if cfg.trials < 1 or cfg.first_config < 0 or cfg.first_config + cfg.trials > NUM_CONFIGS:
        raise ValueError(
            f"trials {cfg.first_config}..{cfg.first_config + cfg.trials - 1} are outside the {NUM_CONFIGS} "
            "fixed configurations (0..49)"
        )
    return list(range(cfg.first_config, cfg.first_config + cfg.trials))


class TrialRobot:
    """Wraps the robot for one trial: renders only what is needed, and records a video if asked.

    The control loop asks for images only when it predicts a new chunk. A policy without images needs
    none (``policy_images=False`` skips that rendering); a video wants every control step, so only
    recorded trials (``video_camera`` set) pay for rendering after each action.
    """

    def __init__(self, robot: Robot, policy_images: bool = True, video_camera: str | None = None):
        self.robot, self.policy_images = robot, policy_images
        self.key = None if video_camera is None else f"{C.IMAGE_PREFIX}{video_camera}"
        self.frames: list[np.ndarray] = []
        self.prompt: str | None = None  # the trial's own task text, from its first observation

    def observe(self, render: bool = True) -> dict[str, Any]:
        obs = self.robot.observe(render=(render and self.policy_images) or self.key is not None)
        if self.prompt is None and obs.get(C.TASK) is not None:
            self.prompt = str(obs[C.TASK])
        if self.key is not None:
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
    reset_options: Callable[[int], Mapping[str, Any]] | None = None,
    progress: bool = True,
    policy_images: bool = True,
) -> tuple[list[dict[str, Any]], list[EpisodeRecord], dict[int, list[np.ndarray]]]:
    """Run the trials; returns per-trial JSON rows, the episode records, and video frames by trial."""
    if cfg.max_steps is None:
        raise ValueError(
            "run_trials needs EvalConfig.max_steps (evaluate_checkpoint fills in the task's limit)"
        )
    # Not paced (realtime=False): the simulated robot steps at the rate it was built with.
    rate = {"control_hz": cfg.control_hz} if cfg.control_hz else {}
    hz = cfg.control_hz or LoopConfig().control_hz
    loop = LoopConfig(
        execute_steps=cfg.execute_steps,
        max_steps=cfg.max_steps,
        realtime=False,
        mode=cfg.mode,
        inference_delay_steps=math.ceil(cfg.inference_delay_ms / 1000 * hz - 1e-9),
        **rate,
    )
    indices = trial_indices(cfg)
    reset_options = reset_options or (lambda k: sim_reset_options(k, cfg.start, cfg.split))
    rows, records, videos = [], [], {}
    bar = tqdm(indices, desc=f"eval {task}", unit="trial", disable=not progress, dynamic_ncols=True)
    successes = 0
    for n, k in enumerate(bar):
        torch.manual_seed(cfg.seed + k)
        robot.reset(**reset_options(k))
        target = TrialRobot(robot, policy_images, cfg.video_camera if n < cfg.videos else None)
        t0 = time.monotonic()
        # No task override: the robot's observation carries the trial's own prompt (PTT's depends on the
        # tray), which is what the policy was trained on; ``task`` is only the env's name.
        record = run_episode(target, policy_fn, loop)
        if target.frames:
            videos[k] = target.frames
        row = {"config_index": k, "prompt": target.prompt, **record.summary()}
        row.update(failure=failure_kind(row["object"], row["success"]), wall_s=time.monotonic() - t0)
        rows.append(row)
        records.append(record)
        successes += bool(row["success"])
        bar.set_postfix(success=f"{successes}/{n + 1}")
    return rows, records, videos


def layout_reset_options(cfg: EvalConfig, task: str) -> Callable[[int], dict[str, Any]]:
    """Reset options that start trial k as episode k of the collection ``cfg.layouts`` started."""
    from traj2action.sim.collection import collection_layouts

    collected, seeds = collection_layouts(cfg.layouts)
    if collected != task:
        raise ValueError(f"--layouts {cfg.layouts} holds {collected} layouts, not {task}")
    last = max(trial_indices(cfg))
    if last >= len(seeds):
        raise ValueError(
            f"--layouts {cfg.layouts} has {len(seeds)} episodes (0..{len(seeds) - 1}); trial {last} has none"
        )
    return lambda k: {"seed": seeds[k]}


def sim_reset_options(k: int, start: str, split: str = "eval") -> dict[str, Any]:
    """Reset options of fixed configuration ``k`` of ``split`` for the simulated robot (the validation
    split also draws its start poses from other seeds)."""
    if start == "home":
        return {"config_index": k, "start": "home", "split": split}
    seed = START_SEED + k + (NUM_CONFIGS if split == "val" else 0)
    return {"config_index": k, "start": "random", "seed": seed, "split": split}


def summary_of(rows: Sequence[Mapping[str, Any]], metric: str) -> dict[str, Any]:
    """The score over ``rows``; with trials of several prompts (PTT's two trays) also the score of each
    prompt's trials under ``by_prompt``, since the pooled number hides which target the policy learned."""
    waypoints = [r.get("waypoints") or 0 for r in rows] if metric == "task_progress" else None
    summary = summarise(metric, [bool(r["success"]) for r in rows], waypoints)
    # A simulated robot says what happened to the object (every row has "failure", None on success), so
    # its summary always has the table, all zeros where every trial succeeded.
    if any("failure" in r for r in rows):
        kinds = [r["failure"] for r in rows if not r["success"]]
        summary["failures"] = {k: kinds.count(k) for k in FAILURE_KINDS}
    prompts = sorted({r["prompt"] for r in rows if r.get("prompt") is not None})
    if len(prompts) > 1:
        summary["by_prompt"] = {
            p: summary_of([r for r in rows if r.get("prompt") == p], metric) for p in prompts
        }
    return summary


def task_metric(task: str) -> str:
    """'task_progress' for the long-horizon tasks scored over waypoints (SRP, SPC), else 'success_rate'."""
    from traj2action.sim import get_task

    return "task_progress" if get_task(task).num_waypoints > 0 else "success_rate"


def task_prompts(task: str) -> set[str]:
    """Every prompt of a simulation task (from its evaluation configurations; both splits share them)."""
    from traj2action.sim import eval_configs, get_task

    t = get_task(task)
    return {t.text(c) for c in eval_configs(task)}


def check_trained_for(task: str, trained_tasks: Sequence[str] | None, source: str) -> None:
    """Refuse to evaluate a checkpoint on a task none of whose prompts it was trained on.

    The check is per task, not per prompt: a PTT policy trained on yellow-tray prompts may be scored on
    blue-tray ones (the zero-shot experiment).
    """
    if not trained_tasks:
        return
    prompts = sorted(task_prompts(task))
    if not set(prompts) & set(trained_tasks):
        raise ValueError(
            f"{source} was trained on tasks {sorted(trained_tasks)}, not on task {task!r} "
            f"(its prompts: {prompts})"
        )


def evaluate_checkpoint(
    checkpoint: str | Path,
    task: str,
    out_dir: str | Path,
    cfg: EvalConfig | None = None,
    progress: bool = True,
    make_robot: Callable[..., Robot] | None = None,
) -> dict[str, Any]:
    """Evaluate a checkpoint (or a run's latest) on ``task``; write the report, videos and plot to ``out_dir``.

    Everything that can be checked is checked before the first trial: the checkpoint is complete, the task
    exists, and the checkpoint was trained on it.
    """
    import dataclasses

    from traj2action.serve.policy import InferenceConfig, ModelPolicy
    from traj2action.sim import get_task
    from traj2action.train import checkpoint as ck

    from .report import REPORT, plot_trajectories, write_json, write_videos

    cfg = cfg or EvalConfig()
    path = ck.resolve_checkpoint(Path(checkpoint))
    sim_task = get_task(task)  # unknown names fail here, listing the tasks
    trial_indices(cfg)  # a bad trial range or split fails before anything is loaded
    reset_options = layout_reset_options(cfg, task) if cfg.layouts else None
    summary_in = ck.load_data_summary(path)
    check_trained_for(task, summary_in.get("tasks"), str(path))
    policy = load_policy(path)
    # Inference-only fields, set where the evaluation chooses them: the weights do not depend on them.
    inference = {"plan_positions": cfg.plan_positions, "trajectory_noise_scale": cfg.plan_noise_scale}
    chosen = {k: v for k, v in inference.items() if v is not None}
    if chosen:
        policy.cfg = dataclasses.replace(policy.cfg, **chosen).validate()
    mcfg = policy.cfg
    # the report says what was executed
    cfg = dataclasses.replace(
        cfg, plan_positions=mcfg.plan_positions, plan_noise_scale=mcfg.trajectory_noise_scale
    )
    check_plan(cfg.plan, mcfg, task)
    if (
        cfg.control_hz is None
    ):  # chunks execute at the rate they were trained at (docs/data.md, the one clock)
        cfg = dataclasses.replace(cfg, control_hz=mcfg.control_hz)
    if cfg.max_steps is None:
        cfg = dataclasses.replace(cfg, max_steps=round(sim_task.max_seconds * cfg.control_hz))
    robot = (make_robot or make_sim_robot)(task, mcfg.vision.image_size, cfg.control_hz)
    metric = task_metric(task)
    t0 = time.monotonic()
    threads = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    robot.connect()
    planner = None
    try:
        acting, planner = plan_policy(policy, cfg.plan, robot, task)
        fn = ModelPolicy(acting, InferenceConfig())
        rows, records, videos = run_trials(
            robot, fn, task, metric, cfg, reset_options, progress=progress, policy_images=mcfg.use_images
        )
    finally:
        if planner is not None:
            planner.close()
        robot.disconnect()
        torch.set_num_threads(threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    video_paths = write_videos(out, videos, fps=cfg.control_hz)
    shown = list(range(min(3, len(records))))
    plot_trajectories(
        out / "trajectories.png",
        [records[i] for i in shown],
        [rows[i]["config_index"] for i in shown],
        f"{task.upper()} - {mcfg.variant} - {path.name}",
    )
    report = build_report(path, task, mcfg.variant, cfg, rows, metric, time.monotonic() - t0)
    report.update(videos=video_paths, plot="trajectories.png")
    write_json(out / REPORT, report)
    return report


def check_plan(plan: str, mcfg: Any, task: str) -> None:
    """A plan the checkpoint and task can take (``EvalConfig.plan``), checked before anything runs."""
    from traj2action.eval.plans import NO_EXPERT
    from traj2action.sim import get_task

    if plan not in C.PLANS:
        raise ValueError(f"unknown plan {plan!r}; plans: {', '.join(C.PLANS)}")
    if plan != "own" and not mcfg.has_trajectory_expert:
        raise ValueError(f"--plan {plan}: " + NO_EXPERT.format(variant=mcfg.variant))
    if plan == "oracle":
        sim_task = get_task(task)
        if len(sim_task.plan(sim_task.eval_configs("eval")[0])) != 1:
            raise ValueError(
                f"--plan oracle resumes the operator in one-pick tasks (pwb, ptt); {task} is not one"
            )


def plan_policy(policy, plan: str, robot: Robot, task: str):
    """(what ``ModelPolicy`` samples from, the oracle planner to close or None) for ``EvalConfig.plan``."""
    from traj2action.eval.plans import NoisePlanPolicy, OraclePlanPolicy

    if plan == "own":
        return policy, None
    if plan == "noise":
        return NoisePlanPolicy(policy), None
    from traj2action.sim.oracle import OraclePlanner

    env = getattr(robot, "env", None)
    if env is None:
        raise ValueError(
            "--plan oracle needs the simulated robot (its env is the scene the operator plans in)"
        )
    planner = OraclePlanner(task, policy.cfg.chunk, policy.cfg.control_hz)
    return OraclePlanPolicy(policy, lambda: planner.plan(env)), planner


def build_report(
    checkpoint, task: str, variant: str | None, cfg: EvalConfig, rows, metric: str, wall_s: float
):
    """The ``report.json`` of an evaluation (``eval`` and the console write the same one)."""
    import dataclasses

    return {
        "checkpoint": str(checkpoint),
        "task": task,
        "variant": variant,
        "config": dataclasses.asdict(cfg),
        "summary": summary_of(rows, metric),
        "trials": list(rows),
        "videos": {},
        "plot": None,
        "wall_s": wall_s,
    }


def load_policy(checkpoint: Path):
    """The policy of a training checkpoint (its ``pretrained/`` folder) or of a bare save_pretrained folder."""
    from traj2action.model.pretrained import load_pretrained
    from traj2action.train import checkpoint as ck

    folder = checkpoint / ck.PRETRAINED
    return load_pretrained(folder if folder.is_dir() else checkpoint)


def make_sim_robot(task: str, image_size: int, control_hz: float) -> Robot:
    """The simulated Franka of ``traj2action.robot.sim`` on ``task``."""
    from traj2action.robot.config import SimRobotConfig
    from traj2action.robot.sim import SimRobot

    return SimRobot(SimRobotConfig(task=task, image_size=image_size, control_hz=control_hz))
