"""Evaluation through the control loop: a scripted policy's known success is reproduced, gripper
commands go through hysteresis, and the report, plot and videos are written."""

import json

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.eval.evaluate import (
    EvalConfig,
    check_trained_for,
    run_trials,
    sim_reset_options,
    summary_of,
    trial_indices,
)
from traj2action.eval.report import plot_trajectories, write_json, write_videos
from traj2action.robot.kinematic import KinematicRobot, KinematicRobotConfig

GOAL = np.array([0.5, 0.0, 0.3])
STEP = 0.005  # m per action
H = 10


def scripted_policy(obs):
    """Moves STEP towards GOAL along x per action; plans the straight line; gripper in the dead band."""
    pos = np.asarray(obs[C.STATE][:3], dtype=np.float64)
    actions = np.zeros((H, 7))
    actions[:, 0] = np.sign(GOAL[0] - pos[0]) * STEP
    actions[:, 6] = 0.5
    plan = pos + np.cumsum(actions[:, :3], axis=0)
    return {C.ACTION: actions, C.TRAJECTORY: plan}


def _robot():
    return KinematicRobot(KinematicRobotConfig(goal_position=tuple(GOAL), goal_radius_m=0.02, image_size=16))


def _start(k):
    return {"start_position": GOAL - np.array([0.025 * k, 0.0, 0.0])}


def test_scripted_policy_success_is_reproduced(tmp_path):
    # 20 actions of 5 mm reach 0.1 m + the 0.02 m radius: starts 0, 25, .., 100 mm away succeed (k = 0..4),
    # 125 mm and beyond fail: exactly 5 of 10.
    cfg = EvalConfig(trials=10, max_steps=20, execute_steps=H, videos=2)
    rows, records, videos = run_trials(
        _robot(), scripted_policy, "reach", "success_rate", cfg, _start, progress=False
    )
    assert [r["success"] for r in rows] == [True] * 5 + [False] * 5
    assert [r["stop_reason"] for r in rows[4:6]] == ["success", "max_steps"]
    summary = summary_of(rows, "success_rate")
    assert summary["successes"] == 5 and summary["trials"] == 10
    lo, hi = summary["score_ci95"]
    assert lo < 0.5 < hi
    # the videos hold one frame per executed step plus the first observation
    assert sorted(videos) == [0, 1] and len(videos[1]) == len(records[1].sent) + 1
    # evaluation is deterministic
    again, _, _ = run_trials(_robot(), scripted_policy, "reach", "success_rate", cfg, _start, progress=False)
    timing = ("wall_s", "duration_s", "median_latency_s")
    assert [{k: v for k, v in r.items() if k not in timing} for r in again] == [
        {k: v for k, v in r.items() if k not in timing} for r in rows
    ]

    write_videos(tmp_path, videos, fps=30)
    assert (tmp_path / "videos" / "trial_00.mp4").stat().st_size > 0
    plot_trajectories(tmp_path / "plot.png", records[:2], [0, 1], "reach")
    assert (tmp_path / "plot.png").stat().st_size > 10_000
    write_json(tmp_path / "report.json", {"summary": summary, "trials": rows, "x": np.float32(1.5)})
    assert json.loads((tmp_path / "report.json").read_text())["summary"]["successes"] == 5


def test_gripper_commands_go_through_hysteresis():
    commands = iter([0.5, 0.97, 0.5, 0.0, -0.5, -0.97, 0.3])

    def policy(obs):
        a = np.zeros((1, 7))
        a[0, 6] = next(commands)
        return {C.ACTION: a}

    cfg = EvalConfig(trials=1, max_steps=7, execute_steps=1, videos=0)
    robot = KinematicRobot(KinematicRobotConfig(image_size=16))  # no goal: never succeeds
    _, records, _ = run_trials(robot, policy, "reach", "success_rate", cfg, lambda k: {}, progress=False)
    assert records[0].sent[:, 6].tolist() == [-1, 1, 1, 1, 1, -1, -1]


def test_trial_range_and_untrained_task_are_refused():
    assert trial_indices(EvalConfig(trials=3, first_config=47)) == [47, 48, 49]
    assert trial_indices(EvalConfig(configs=(3, 9))) == [3, 9]
    with pytest.raises(ValueError, match=r"in 0\.\.49"):
        trial_indices(EvalConfig(configs=(50,)))
    with pytest.raises(ValueError, match="outside the 50"):
        trial_indices(EvalConfig(trials=5, first_config=48))
    with pytest.raises(ValueError, match="not on task 'srp'"):
        check_trained_for("srp", ["pick up the water bottle"], "ckpt")
    check_trained_for("srp", None, "ckpt")  # checkpoints without a data summary are not refused
    check_trained_for(
        "ptt", ["pick up the tomato and put it in the yellow tray"], "ckpt"
    )  # zero-shot prompts


def test_scripted_sim_expert_success_is_reproduced_through_the_loop():
    """The simulation's scripted operator, run as a policy through THE control loop on the fixed PWB
    configurations, succeeds exactly where the same operator succeeds driving the env directly."""
    from traj2action.robot.config import SimRobotConfig
    from traj2action.robot.sim import SimRobot
    from traj2action.sim import make_env
    from traj2action.sim.experts import make_expert

    configs, limit = (0, 1, 2), 240

    def direct(k):
        env = make_env("pwb", render=False, image_size=16)
        options = sim_reset_options(k, "random")
        env.reset(seed=options.pop("seed"), options=options)
        expert = make_expert(env, np.random.default_rng(k))
        for _ in range(limit):
            *_, info = env.step(expert.act())
            if info["success"]:
                return True
        return False

    robot = SimRobot(SimRobotConfig(task="pwb", image_size=16))
    robot.connect()
    experts = {}

    def policy(obs):
        k = robot.env.config.index
        if k not in experts:
            experts[k] = make_expert(robot.env, np.random.default_rng(k))
        return {C.ACTION: experts[k].act()[None]}

    cfg = EvalConfig(configs=configs, max_steps=limit, execute_steps=1, videos=0)
    rows, _, _ = run_trials(robot, policy, "pwb", "success_rate", cfg, progress=False, policy_images=False)
    robot.disconnect()
    known = [direct(k) for k in configs]
    assert any(known)
    assert [r["success"] for r in rows] == known


def test_the_policy_sees_each_trials_own_prompt_not_the_task_name():
    """PTT's prompt names the trial's tray; the policy must get that text, as in training, not "ptt"."""
    from traj2action.eval.evaluate import make_sim_robot
    from traj2action.sim import eval_configs, get_task

    seen = []

    def policy(obs):
        seen.append(obs[C.TASK])
        return {C.ACTION: np.tile([0, 0, 0, 0, 0, 0, -1.0], (H, 1))}

    configs = eval_configs("ptt")
    ks = [next(k for k, c in enumerate(configs) if c.tray == tray) for tray in ("yellow", "blue")]
    robot = make_sim_robot("ptt", 16, 30.0)
    robot.connect()
    try:
        cfg = EvalConfig(configs=tuple(ks), max_steps=2, execute_steps=H, videos=0)
        rows, _, _ = run_trials(
            robot, policy, "ptt", "success_rate", cfg, progress=False, policy_images=False
        )
    finally:
        robot.disconnect()
    task = get_task("ptt")
    assert seen == [task.text(configs[k]) for k in ks] == [r["prompt"] for r in rows]  # and reported
    assert "yellow" in seen[0] and "blue" in seen[1]


def test_trials_of_several_prompts_are_also_scored_per_prompt():
    # PTT's two trays: a pooled 50% can be one tray learned and the other not
    rows = [{"prompt": "yellow", "success": True}] * 3 + [{"prompt": "blue", "success": False}] * 3
    summary = summary_of(rows, "success_rate")
    assert summary["score"] == 0.5
    assert {p: s["score"] for p, s in summary["by_prompt"].items()} == {"blue": 0.0, "yellow": 1.0}
    assert summary["by_prompt"]["yellow"]["trials"] == 3
    assert "by_prompt" not in summary_of(rows[:3], "success_rate")  # one prompt: nothing to split
    assert "by_prompt" not in summary_of([{"success": True}], "success_rate")  # robots without a prompt


def test_a_failed_trial_says_what_happened_to_the_object():
    """A trial that left the bottle standing, one that knocked it over, and the scripted operator's
    success: each row says which (``failure``), from the simulation's trace of the bottle, and the summary
    counts the kinds; a robot that reports no trace gets none."""
    from traj2action.eval.evaluate import make_sim_robot
    from traj2action.eval.metrics import FAILURE_KINDS
    from traj2action.sim.experts import make_expert

    robot = make_sim_robot("pwb", 16, 10.0)
    robot.connect()
    experts = {}

    def policy(obs):
        env = robot.env
        k = env.config.index
        if k == 0:  # stand still, gripper open
            return {C.ACTION: np.tile([0, 0, 0, 0, 0, 0, -1.0], (H, 1))}
        if k == 1:  # down beside the bottle, then sweep through it, gripper open
            b, ee = env.body_pos("bottle"), obs[C.STATE][:3]
            low = ee[2] < 0.07
            goal = np.array([b[0] + 0.2, b[1], 0.05]) if low else np.array([b[0] - 0.1, b[1], 0.05])
            return {C.ACTION: np.array([[*np.clip(goal - ee, -0.02, 0.02), 0, 0, 0, -1.0]])}
        if k not in experts:
            experts[k] = make_expert(env, np.random.default_rng(k))
        return {C.ACTION: experts[k].act()[None]}

    try:
        cfg = EvalConfig(configs=(0, 1, 2), max_steps=120, execute_steps=1, videos=0)
        rows, _, _ = run_trials(
            robot, policy, "pwb", "success_rate", cfg, progress=False, policy_images=False
        )
    finally:
        robot.disconnect()
    still, swept, scripted = rows
    assert still["failure"] == "not_moved" and still["object"]["shift_m"] < 0.005
    assert swept["failure"] in ("pushed", "toppled") and swept["object"]["shift_m"] > 0.02
    assert not swept["object"]["held"]
    assert scripted["success"] and scripted["failure"] is None
    assert scripted["object"]["held"] and scripted["object"]["lift_m"] > 0.1
    failures = summary_of(rows, "success_rate")["failures"]
    assert list(failures) == list(FAILURE_KINDS) and sum(failures.values()) == 2
    assert failures["not_moved"] == 1
    assert "failures" not in summary_of([{"success": False}], "success_rate")  # a robot that cannot tell
    assert summary_of([scripted], "success_rate")["failures"] == dict.fromkeys(FAILURE_KINDS, 0)
