import numpy as np
import pytest

from traj2action.robot.gripper import GripperHysteresis
from traj2action.robot.safety import SafetyConfig, SafetyStop, check_action, clip_action

CFG = SafetyConfig(
    workspace_low=(0.0, -0.5, 0.0),
    workspace_high=(1.0, 0.5, 0.5),
    max_translation_m=0.02,
    max_rotation_rad=0.1,
    stop_translation_m=0.1,
    stop_rotation_rad=0.5,
)
CENTRE = np.array([0.5, 0.0, 0.25])


def act(dpos=(0, 0, 0), drot=(0, 0, 0), g=-1.0):
    return np.array([*dpos, *drot, g], dtype=np.float64)


def test_small_action_passes_unchanged():
    a = act((0.01, -0.005, 0.002), (0.02, 0.0, -0.03), 0.3)
    sent, hit = clip_action(a, CENTRE, CFG)
    np.testing.assert_allclose(sent, a)
    assert hit == ()


def test_translation_is_clipped_to_norm_keeping_direction():
    sent, hit = clip_action(act((0.03, 0.04, 0.0)), CENTRE, CFG)
    np.testing.assert_allclose(sent[:3], [0.012, 0.016, 0.0])
    assert hit == ("translation",)


def test_rotation_is_clipped_to_angle():
    sent, hit = clip_action(act(drot=(0.0, 0.3, 0.0)), CENTRE, CFG)
    np.testing.assert_allclose(sent[3:6], [0.0, 0.1, 0.0])
    assert hit == ("rotation",)


def test_workspace_box_stops_at_the_wall():
    sent, hit = clip_action(act((0.0, 0.0, -0.015)), np.array([0.5, 0.0, 0.005]), CFG)
    np.testing.assert_allclose(sent[:3], [0.0, 0.0, -0.005])
    assert hit == ("workspace",)


def test_outside_the_box_comes_back_at_most_one_step():
    sent, hit = clip_action(act(), np.array([1.2, 0.0, 0.25]), CFG)
    np.testing.assert_allclose(sent[:3], [-0.02, 0.0, 0.0])
    assert hit == ("workspace", "translation")


def test_gripper_slightly_out_of_range_is_clipped():
    sent, hit = clip_action(act(g=1.03), CENTRE, CFG)
    assert sent[6] == 1.0 and hit == ("gripper",)


@pytest.mark.parametrize(
    "bad, words",
    [
        (act((np.nan, 0, 0)), "NaN"),
        (act(drot=(np.inf, 0, 0)), "NaN or inf"),
        (act((0.2, 0, 0)), "stop_translation_m"),
        (act(drot=(0, 0, 1.0)), "stop_rotation_rad"),
        (act(g=3.0), "outside [-1.05, 1.05]"),
        (np.zeros(6), "shape"),
    ],
)
def test_unsafe_actions_stop(bad, words):
    with pytest.raises(SafetyStop, match=words.replace("[", r"\[").replace("]", r"\]")):
        check_action(bad, CFG)


def test_a_policy_command_may_overshoot_the_gripper_range_up_to_its_limit():
    """Flow samples of a +-1 target overshoot; only nonsense is unsafe before the hysteresis."""
    assert check_action(act(g=-2.4), CFG, policy_command=True)[6] == -2.4
    with pytest.raises(SafetyStop, match=r"gripper command 50\.000 is outside \[-3, 3\]"):
        check_action(act(g=50.0), CFG, policy_command=True)


def test_gripper_hysteresis_table():
    g = GripperHysteresis()
    seq = [0.0, 0.9, 0.96, 0.5, -0.5, -0.94, -0.96, 0.2, 1.0]
    assert [g(c) for c in seq] == [-1, -1, 1, 1, 1, 1, -1, -1, 1]


def test_gripper_hysteresis_rejects_inverted_band():
    with pytest.raises(ValueError, match="open_below < close_above"):
        GripperHysteresis(close_above=-0.5, open_below=0.5)
