import os
import signal
import threading
import time

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.robot import control_loop as L
from traj2action.robot.interfaces import CameraError, RobotError
from traj2action.robot.kinematic import KinematicRobot, KinematicRobotConfig
from traj2action.robot.safety import SafetyConfig

H = 8


def constant_policy(step=(0.005, 0.0, 0.0), gripper=-1.0, traj=True):
    """A known policy: every chunk moves +x by ``step`` per action."""

    def fn(obs):
        a = np.tile([*step, 0.0, 0.0, 0.0, gripper], (H, 1))
        out = {"action": a}
        if traj:
            out["trajectory"] = obs[C.STATE][:3] + np.cumsum(a[:, :3], axis=0)
        return out

    return fn


def test_executes_first_steps_of_each_chunk_and_records_the_path():
    robot = KinematicRobot()
    rec = L.run_episode(robot, constant_policy(), execute_steps=3, max_steps=10, realtime=False, task="t")
    assert rec.stop_reason == L.MAX_STEPS
    assert len(rec.sent) == 10 and rec.ee_path.shape == (11, 3)
    assert [c.step for c in rec.chunks] == [0, 3, 6, 9]
    np.testing.assert_allclose(rec.ee_path[:, 0], 0.5 + 0.005 * np.arange(11), atol=1e-6)
    assert rec.chunks[1].trajectory.shape == (H, 3)
    np.testing.assert_allclose(rec.chunks[1].state[:3], rec.ee_path[3], atol=1e-6)
    assert rec.summary()["steps"] == 10 and rec.summary()["hold_steps"] == 0


def test_policy_sees_task_and_images_only_at_chunk_starts():
    seen = []

    class Counting(KinematicRobot):
        renders = 0

        def observe(self, render=True):
            Counting.renders += render
            return super().observe(render)

    def fn(obs):
        seen.append((obs["task"], f"{C.IMAGE_PREFIX}left" in obs))
        return constant_policy()(obs)

    L.run_episode(Counting(), fn, execute_steps=4, max_steps=8, realtime=False, task="pick")
    assert seen == [("pick", True), ("pick", True)]
    assert Counting.renders == 3  # two chunk starts + the observation after the last chunk


def test_gripper_goes_through_hysteresis():
    cmds = iter([0.5, 0.97, 0.0, -0.97, 0.2])

    def fn(obs):
        return {"action": np.array([[0, 0, 0, 0, 0, 0, next(cmds)]])}

    rec = L.run_episode(KinematicRobot(), fn, execute_steps=1, max_steps=5, realtime=False)
    assert rec.sent[:, 6].tolist() == [-1, 1, 1, -1, -1]


def test_success_stops_the_episode():
    robot = KinematicRobot(KinematicRobotConfig(goal_position=(0.55, 0.0, 0.3), goal_radius_m=0.001))
    rec = L.run_episode(robot, constant_policy(), execute_steps=4, max_steps=100, realtime=False)
    assert rec.stop_reason == L.SUCCESS and rec.success and len(rec.sent) == 10


def test_safety_clips_and_nan_stops():
    robot = KinematicRobot(KinematicRobotConfig(safety=SafetyConfig(max_translation_m=0.002)))
    rec = L.run_episode(robot, constant_policy(), execute_steps=2, max_steps=4, realtime=False)
    np.testing.assert_allclose(np.diff(rec.ee_path[:, 0]), 0.002, atol=1e-6)
    assert all(s["clipped"] for s in rec.steps)

    rec = L.run_episode(KinematicRobot(), constant_policy(step=(np.nan, 0, 0)), realtime=False)
    assert rec.stop_reason == L.UNSAFE_ACTION and "NaN" in rec.error and len(rec.sent) == 0


@pytest.mark.parametrize(
    "out, words",
    [
        ({"nope": 1}, "'action' key"),
        ({"action": np.zeros((4, 6))}, "(H, 7)"),
        ("text", "'action' key"),
        ({"action": [["a"] * 7]}, "'action' is not a numeric array"),
        ({"action": [[0.0] * 7, [0.0] * 3]}, "'action' is not a numeric array"),  # ragged
        ({"action": np.zeros((4, 7)), "trajectory": [[0.0], [0.0, 1.0]]}, "'trajectory' is not a numeric"),
        ({"action": np.zeros((4, 7)), "trajectory": np.zeros((4, 2))}, "trajectory chunk must be (H, 3)"),
    ],
)
def test_malformed_policy_output_is_a_policy_error(out, words):
    rec = L.run_episode(KinematicRobot(), lambda obs: out, realtime=False)
    assert rec.stop_reason == L.POLICY_ERROR and words in rec.error


@pytest.mark.parametrize("gripper", [50.0, -1e6])
def test_an_out_of_range_gripper_command_is_unsafe_not_clipped_by_the_hysteresis(gripper):
    rec = L.run_episode(KinematicRobot(), constant_policy(gripper=gripper), realtime=False)
    assert rec.stop_reason == L.UNSAFE_ACTION and "gripper command" in rec.error and len(rec.sent) == 0


def test_a_sampled_gripper_overshoot_still_closes_the_gripper():
    """A trained policy's -1.08 or 1.6 (flow-sample overshoot) is an open or close command, not a stop: the
    strict check stopped every SRP and SPC trial at once."""
    rec = L.run_episode(KinematicRobot(), constant_policy(gripper=1.6), max_steps=4, realtime=False)
    assert rec.stop_reason == L.MAX_STEPS and rec.sent[:, 6].tolist() == [1, 1, 1, 1]


def test_policy_exception_is_a_policy_error():
    def fn(obs):
        raise RuntimeError("boom")

    rec = L.run_episode(KinematicRobot(), fn, realtime=False)
    assert rec.stop_reason == L.POLICY_ERROR and "boom" in rec.error


def test_slow_policy_holds_still_then_continues():
    calls = []

    def fn(obs):
        calls.append(1)
        if len(calls) == 1:
            time.sleep(0.3)
        return constant_policy()(obs)

    rec = L.run_episode(
        KinematicRobot(), fn, control_hz=100, execute_steps=2, max_steps=60, policy_timeout_s=0.05
    )
    holds = [s["hold"] for s in rec.steps]
    assert holds[0] and sum(holds) >= 3 and not all(holds) and len(rec.chunks) >= 2
    hold_rows = rec.sent[np.array(holds)]
    np.testing.assert_allclose(hold_rows[:, :6], 0.0)


def test_policy_that_never_answers_times_out():
    release = threading.Event()
    rec = L.run_episode(
        KinematicRobot(),
        lambda obs: release.wait(5),
        control_hz=100,
        policy_timeout_s=0.01,
        policy_giveup_s=0.1,
    )
    release.set()
    assert rec.stop_reason == L.POLICY_TIMEOUT and rec.summary()["hold_steps"] >= 2


def test_realtime_paces_at_control_hz():
    t0 = time.monotonic()
    L.run_episode(KinematicRobot(), constant_policy(), control_hz=50, execute_steps=4, max_steps=10)
    assert time.monotonic() - t0 >= 9 / 50


def test_stop_event_ends_cleanly():
    stop = threading.Event()
    calls = []

    def fn(obs):
        calls.append(1)
        if len(calls) == 2:
            stop.set()
        return constant_policy()(obs)

    rec = L.run_episode(KinematicRobot(), fn, stop=stop, execute_steps=3, realtime=False)
    assert rec.stop_reason == L.STOPPED and len(rec.sent) == 3


def test_sigint_sets_the_stop_event():
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN when the suite runs in a background job
    with L.stop_on_sigint() as stop:
        timer = threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        rec = L.run_episode(KinematicRobot(), constant_policy(), stop=stop, control_hz=100, max_steps=1000)
        timer.join()
    assert rec.stop_reason == L.STOPPED and 0 < len(rec.sent) < 1000
    assert signal.getsignal(signal.SIGINT) == before


class Failing(KinematicRobot):
    def __init__(self, fail_at, error):
        super().__init__()
        self.fail_at, self.error, self.n = fail_at, error, 0

    def send_action(self, action):
        self.n += 1
        if self.n == self.fail_at:
            raise self.error
        return super().send_action(action)


@pytest.mark.parametrize(
    "error, reason", [(RobotError("reflex"), L.ROBOT_ERROR), (CameraError("no frame"), L.CAMERA_ERROR)]
)
def test_robot_and_camera_faults_end_the_episode(error, reason):
    if isinstance(error, CameraError):

        class Blind(KinematicRobot):
            def observe(self, render=True):
                if render and getattr(self, "seen", False):
                    raise error
                self.seen = True
                return super().observe(render)

        robot = Blind()
    else:
        robot = Failing(4, error)
    rec = L.run_episode(robot, constant_policy(), execute_steps=3, realtime=False)
    assert rec.stop_reason == reason and len(rec.sent) == 3 and str(error) in rec.error


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="positive"):
        L.run_episode(KinematicRobot(), constant_policy(), execute_steps=0)
