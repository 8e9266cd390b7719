"""Simulation environments: API, errors, determinism of the evaluation configurations, warnings."""

from __future__ import annotations

import numpy as np
import pytest

from traj2action.constants import (
    ENVIRONMENT_STATE,
    IMAGE_EGO,
    IMAGE_LEFT,
    INDEX_TIP,
    STATE,
    STATE_QUAT_REFERENCE,
    THUMB_TIP,
    TRAJECTORY_STATE,
)
from traj2action.geometry import hand_endpoint as endpoint
from traj2action.geometry import pose_delta
from traj2action.sim import TASKS, eval_configs, make_env
from traj2action.sim.experts import make_expert
from traj2action.sim.hand_agent import keypoints_local
from traj2action.sim.panda import gripper_hysteresis


def test_unknown_task_lists_tasks():
    with pytest.raises(ValueError, match="pwb, ptt, srp, spc"):
        make_env("juggle")


@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((1, 7)), np.array([np.nan] + [0.0] * 6)])
def test_bad_action_is_rejected(bad):
    env = make_env("pwb", image_size=16, render=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_bad_config_index_and_tray():
    env = make_env("ptt", image_size=16, render=False)
    with pytest.raises(ValueError, match="config_index"):
        env.reset(options={"config_index": 50})
    with pytest.raises(ValueError, match="tray"):
        env.reset(seed=0, options={"tray": "green"})


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("embodiment", ["robot", "human"])
def test_reset_and_step_without_warnings(task, embodiment):
    env = make_env(task, embodiment=embodiment, image_size=16, render=True)
    obs, info = env.reset(options={"config_index": 3})
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([0.002, -0.001, -0.002, 0, 0, 0.01, -1.0]))
    assert obs[IMAGE_LEFT].shape == (16, 16, 3) and obs[IMAGE_LEFT].dtype == np.uint8
    assert obs[IMAGE_EGO].shape == (16, 16, 3)
    assert obs[STATE].shape == (8,) and obs[TRAJECTORY_STATE].shape == (3,)
    assert obs[ENVIRONMENT_STATE].shape == (env.environment_state_dim,)
    np.testing.assert_allclose(np.linalg.norm(obs[STATE][3:7]), 1.0, atol=1e-5)
    assert info["task"] == env.task_text and info["waypoints"] == 0 and not info["success"]
    assert [w.number for w in env.data.warning] == [0] * len(env.data.warning)
    env.close()


def test_render_false_gives_no_images_and_observe_renders():
    env = make_env("pwb", image_size=16, render=False)
    obs, _ = env.reset(seed=0)
    assert IMAGE_LEFT not in obs
    assert env.observe(render=True)[IMAGE_LEFT].shape == (16, 16, 3)


def test_robot_moves_by_the_commanded_delta():
    env = make_env("pwb", image_size=16, render=False)
    obs, _ = env.reset(options={"config_index": 0})
    start = obs[STATE][:3].copy()
    for _ in range(30):
        obs, *_ = env.step(np.array([0.003, 0.0, 0.0, 0, 0, 0, -1.0]))
    moved = obs[STATE][:3] - start
    assert abs(moved[0] - 0.09) < 0.001  # 30 x 3 mm: the servo closes each period's error
    assert np.abs(moved[1:]).max() < 0.001


def test_recorded_actions_replay_the_demonstration():
    """The dataset's action (the achieved pose delta) is what the controller executes: replaying a
    scripted PWB demo's recorded actions open loop stays within 2 mm of it and succeeds too."""
    env = make_env("pwb", image_size=16, render=False)
    env.reset(seed=3)
    expert = make_expert(env, np.random.default_rng(3))
    states, grips, info = [env.observe(render=False)[STATE]], [], {}
    while not info.get("success"):
        a = expert.act()
        obs, _, terminated, truncated, info = env.step(a)
        states.append(obs[STATE])
        grips.append(a[6])
        assert not (truncated or (terminated and not info["success"])), "the scripted demo failed"
    env.reset(seed=3)
    replayed = [env.observe(render=False)[STATE]]
    for s0, s1, grip in zip(states[:-1], states[1:], grips, strict=True):
        obs, _, _, _, info = env.step(np.array([*pose_delta(s0[:3], s0[3:7], s1[:3], s1[3:7]), grip]))
        replayed.append(obs[STATE])
    err = np.linalg.norm(np.array(replayed)[:, :3] - np.array(states)[:, :3], axis=1)
    assert err.max() < 0.002
    assert info["success"]
    # the state quaternion is continuous (no q -> -q flips of the down-pointing gripper, whose w is ~0)
    quats = np.array(states)[:, 3:7]
    assert np.abs(np.diff(quats, axis=0)).max() < 0.05
    assert (quats @ np.array(STATE_QUAT_REFERENCE) > 0).all()


@pytest.mark.parametrize("task", TASKS)
def test_eval_configs_are_fixed(task):
    a, b = eval_configs(task), eval_configs(task)
    assert len(a) == 50 and a == b
    assert [c.index for c in a] == list(range(50))
    assert len({c.poses for c in a}) >= 25


GOLDEN_PWB0 = (0.455365, -0.1685)


def test_eval_configs_golden_value():
    """Identical on every machine: a value pinned from the seeded generator."""
    name, x, y, _ = eval_configs("pwb")[0].poses[0]
    assert name == "bottle"
    assert (round(x, 6), round(y, 6)) == GOLDEN_PWB0


def test_ptt_design():
    configs = eval_configs("ptt")
    assert [c.tray for c in configs] == ["yellow", "blue"] * 25
    assert [c.distractor for c in configs] == [False] * 48 + [True] * 2
    for k in range(0, 50, 2):
        assert configs[k].poses == configs[k + 1].poses
    assert len({c.poses for c in configs}) == 25
    env = make_env("ptt", image_size=16, render=False)
    env.reset(options={"config_index": 1})
    assert env.task_text == "pick up the tomato and put it in the blue tray"


def test_gripper_hysteresis_table():
    assert gripper_hysteresis(0.96, False) is True
    assert gripper_hysteresis(0.5, True) is True
    assert gripper_hysteresis(0.5, False) is False
    assert gripper_hysteresis(-0.96, True) is False
    assert gripper_hysteresis(-0.9, True) is True


def test_hand_endpoint_is_pinch_midpoint():
    for aperture in (0.0, 0.5, 1.0):
        kp = keypoints_local(aperture)
        assert kp.shape == (21, 3)
        np.testing.assert_allclose(endpoint(kp), 0.0, atol=1e-12)
    assert np.linalg.norm(keypoints_local(0.0)[THUMB_TIP] - keypoints_local(0.0)[INDEX_TIP]) < 0.02
    assert np.linalg.norm(keypoints_local(1.0)[THUMB_TIP] - keypoints_local(1.0)[INDEX_TIP]) > 0.07


def test_human_observation_has_keypoints():
    env = make_env("pwb", embodiment="human", image_size=16, render=False)
    obs, _ = env.reset(seed=0)
    kp = obs["observation.hand.keypoints_3d"]
    assert kp.shape == (21, 3)
    np.testing.assert_allclose(endpoint(kp), obs[TRAJECTORY_STATE], atol=1e-5)


@pytest.mark.parametrize("task", TASKS)
def test_validation_split_is_fixed_and_disjoint_from_evaluation(task):
    val, again, ev = eval_configs(task, "val"), eval_configs(task, "val"), eval_configs(task)
    assert len(val) == 50 and val == again
    assert not {c.poses for c in val} & {c.poses for c in ev}
    with pytest.raises(ValueError, match="unknown configuration split 'test'"):
        eval_configs(task, "test")


@pytest.mark.parametrize("task", TASKS)
def test_environment_state_reports_of_a_round_body_only_what_can_be_seen(task):
    """A sphere's orientation and a round body's turn about its axis are drawn at random for every layout
    and cannot be observed: reported, they let a state policy tell its training layouts apart."""
    env = make_env(task, image_size=16, render=False)
    env.reset(options={"config_index": 0})
    names = env.task.bodies
    shapes = env.task.round_bodies
    assert set(shapes) <= set(names) and set(shapes.values()) <= {"sphere", "axis"}
    state = env.environment_state(env.observe(render=False)[STATE][:3]).reshape(len(names), 7)
    turned = []
    for i, n in enumerate(names):
        quat = state[i, 3:]
        if shapes.get(n) is not None:  # upright at reset: nothing of the layout's random turn shows
            np.testing.assert_allclose(quat, [0, 0, 0, 1], atol=1e-5)
        else:
            turned.append(n)
            np.testing.assert_allclose(quat, env.body_quat(n), atol=1e-6)
    assert {"pwb": [], "ptt": ["tray_yellow", "tray_blue"], "srp": [], "spc": []}[task] == turned
    tilt = np.array([np.sin(0.3), 0.0, 0.0, np.cos(0.3)])  # 34 degrees about x
    assert env.task.observed_quat(names[0], tilt)[3] == pytest.approx(
        1.0 if shapes[names[0]] == "sphere" else np.cos(0.3)
    )
