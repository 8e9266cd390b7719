"""The robot operator's plan in closed loop: copying a scene, resuming the operator, the plan it gives."""

from __future__ import annotations

import numpy as np
import pytest

from traj2action.sim.env import SimEnv
from traj2action.sim.experts import ROBOT_PROFILE, ScriptedExpert, make_expert
from traj2action.sim.oracle import OraclePlanner

START = {"config_index": 3, "start": "random", "seed": 10_003}


def _env(task="pwb", hz=10, embodiment="robot"):
    env = SimEnv(task, embodiment, image_size=8, control_hz=hz, render=False)
    env.reset(options=START if task == "pwb" else None, seed=0)
    return env


def _run_operator(env, until, max_steps=300):
    """Drive ``env`` with its robot operator until ``until(env)``; the number of steps it took."""
    expert = make_expert(env, np.random.default_rng(0))
    for n in range(max_steps):
        if until(env):
            return n
        env.step(expert.act())
    raise AssertionError("the operator never got there")


def _physics(env):
    return np.concatenate([env.data.qpos, env.data.qvel, env.data.ctrl])


def test_a_copied_scene_observes_the_same_and_leaves_the_original_alone():
    env = _env()
    _run_operator(env, lambda e: e.steps >= 15)
    shadow = SimEnv("pwb", "robot", image_size=8, control_hz=30, render=False)
    shadow.copy_state(env)
    before = _physics(env)
    a, b = env.observe(render=False), shadow.observe(render=False)
    for key in a:
        np.testing.assert_allclose(b[key], a[key], atol=1e-6, err_msg=key)
    assert shadow.config is env.config and shadow.steps == 0 and shadow.agent.closed == env.agent.closed
    for _ in range(20):
        shadow.step(np.array([0.01, 0, 0, 0, 0, 0, 1.0]))
    np.testing.assert_array_equal(_physics(env), before)
    assert not np.allclose(shadow.observe(render=False)["observation.state"], a["observation.state"])


def test_copy_state_refuses_other_tasks_hands_and_unstarted_envs():
    env = _env()
    with pytest.raises(ValueError, match="same task"):
        SimEnv("ptt", "robot", image_size=8, render=False).copy_state(env)
    with pytest.raises(ValueError, match="robot env"):
        _env(embodiment="human").copy_state(_env(embodiment="human"))
    with pytest.raises(RuntimeError, match="reset"):
        env.copy_state(SimEnv("pwb", "robot", image_size=8, render=False))


def _resumed(env, holding=None):
    expert = ScriptedExpert(env, ROBOT_PROFILE, np.random.default_rng(0))
    expert.resume(env.holding("bottle") if holding is None else holding)
    return expert.goals[expert.k]


def test_the_operator_resumes_at_the_phase_the_scene_shows():
    env = _env()
    assert _resumed(env).kind == "approach"
    bottle = env.body_pos("bottle")
    _run_operator(env, lambda e: np.linalg.norm(e.agent.state()[:2] - bottle[:2]) < 0.004)
    assert env.agent.state()[2] < bottle[2] + 0.2  # over the grasp point, at or below the hover height
    goal = _resumed(env)
    assert goal.kind == "move" and goal.grip < 0  # the descent, gripper open
    _run_operator(env, lambda e: e.holding("bottle"))
    goal = _resumed(env)
    assert goal.kind == "move" and goal.grip > 0  # the lift, holding on
    with pytest.raises(ValueError, match="one-pick plan"):
        ScriptedExpert(_env("srp"), ROBOT_PROFILE, np.random.default_rng(0)).resume(False)


def test_the_oracle_plan_reaches_and_lifts_the_bottle_from_the_start():
    env = _env()
    before = _physics(env)
    planner = OraclePlanner("pwb", horizon=50, fps=10)
    plan = planner.plan(env)
    assert plan.shape == (50, 3) and plan.dtype == np.float32
    np.testing.assert_array_equal(_physics(env), before)  # the scene asked about is left as it was
    bottle = env.body_pos("bottle")
    lowest = plan[np.argmin(plan[:, 2])]
    assert np.linalg.norm(lowest[:2] - bottle[:2]) < 0.01  # down to the grasp point
    assert (
        plan[-1, 2] > lowest[2] + 0.09 and np.linalg.norm(plan[-1, :2] - bottle[:2]) < 0.02
    )  # lifted to success (0.1 m)
    step = np.linalg.norm(np.diff(plan, axis=0), axis=1)
    assert step.max() < 0.16 / 10 * np.sqrt(3) + 1e-3  # no faster than the operator moves at 10 fps
    np.testing.assert_array_equal(planner.plan(env), plan)  # noise-free: the same scene, the same plan
    with pytest.raises(ValueError, match="fps dividing 30"):
        OraclePlanner("pwb", horizon=50, fps=7)
