import threading

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.data import Dataset
from traj2action.robot.interfaces import (
    DISCARD,
    RESET,
    START,
    STOP,
    SUCCESS,
    CameraError,
    RobotError,
    TeleopCommand,
)
from traj2action.robot.kinematic import KinematicRobot, KinematicRobotConfig
from traj2action.robot.recorder import HumanRecordConfig, RecordConfig, record_human, record_robot
from traj2action.robot.teleop import ScriptedTeleop, demo_script

CFG = RecordConfig(task="pick up the cube", image_size=16, realtime=False)


def robot():
    return KinematicRobot(KinematicRobotConfig(image_size=16))


def test_scripted_episodes_become_a_dataset_with_measured_actions(tmp_path):
    script = demo_script(episodes=2, fps=30, seconds=1.0, discard_every=2)
    summary = record_robot(robot(), ScriptedTeleop(script), tmp_path / "ds", CFG)
    assert summary.saved == [0, 1] and summary.discarded == 1 and summary.stop_reason == "stopped"
    ds = Dataset(tmp_path / "ds")
    assert ds.embodiment == "robot" and ds.num_episodes == 2 and ds.fps == 30
    assert C.ENVIRONMENT_STATE not in ds.features
    ep = ds.episodes[0]
    assert ep["collect_time_s"] == pytest.approx(ep["length"] / 30 + 1 / 30)
    states, actions = ds.column(C.STATE)[: ep["length"]], ds.column(C.ACTION)[: ep["length"]]
    # a_t moves frame t to frame t + 1: positions integrate exactly on the kinematic robot
    np.testing.assert_allclose(states[1:, :3] - states[:-1, :3], actions[:-1, :3], atol=1e-6)
    np.testing.assert_allclose(actions[:15, 2], -0.08 / 30, atol=1e-6)
    assert set(np.unique(actions[:, 6])) == {-1.0, 1.0}


def test_appends_to_an_existing_dataset_and_reset_key_redraws_the_start(tmp_path):
    record_robot(robot(), ScriptedTeleop(demo_script(1, seconds=0.5)), tmp_path / "ds", CFG)
    r = robot()
    starts = []
    original = r.reset
    r.reset = lambda start_position=None, **kw: (starts.append(start_position), original(start_position))
    still = TeleopCommand(np.zeros(6))
    script = [TeleopCommand(np.zeros(6), None, frozenset({RESET})), *demo_script(1, seconds=0.5)]
    record_robot(r, ScriptedTeleop([still, *script]), tmp_path / "ds", CFG)
    assert Dataset(tmp_path / "ds").num_episodes == 2
    assert len(starts) == 3 and not np.allclose(starts[0], starts[1])
    for s in starts:
        assert np.all(s >= CFG.start_low) and np.all(s <= CFG.start_high)


class BreaksAfter(KinematicRobot):
    def __init__(self, n, error):
        super().__init__(KinematicRobotConfig(image_size=16))
        self.n, self.error, self.sent = n, error, 0

    def send_action(self, action):
        self.sent += 1
        if self.sent > self.n:
            raise self.error
        return super().send_action(action)


@pytest.mark.parametrize(
    "error, reason",
    [(RobotError("reflex triggered"), "robot_error"), (CameraError("no frame"), "camera_error")],
)
def test_fault_ends_recording_and_keeps_saved_episodes(tmp_path, error, reason):
    script = demo_script(episodes=3, fps=30, seconds=1.0)
    r = BreaksAfter(45, error)  # the first episode takes 30 actions, the second breaks
    summary = record_robot(r, ScriptedTeleop(script), tmp_path / "ds", CFG)
    assert summary.stop_reason == reason and str(error) in summary.error
    assert summary.saved == [0] and summary.discarded == 1
    assert Dataset(tmp_path / "ds").num_episodes == 1


def test_stop_event_mid_episode_drops_only_that_episode(tmp_path):
    stop = threading.Event()
    script = demo_script(episodes=2, fps=30, seconds=1.0)
    events = []

    def on_event(name, info):
        events.append(name)
        if events.count("start") == 2:
            stop.set()

    summary = record_robot(
        robot(), ScriptedTeleop(script), tmp_path / "ds", CFG, stop=stop, on_event=on_event
    )
    assert summary.saved == [0] and Dataset(tmp_path / "ds").num_episodes == 1


def test_fps_mismatch_on_append_is_an_error(tmp_path):
    record_robot(robot(), ScriptedTeleop(demo_script(1, seconds=0.5)), tmp_path / "ds", CFG)
    with pytest.raises(ValueError, match=r"recorded at 30\.0 fps"):
        record_robot(
            robot(), ScriptedTeleop([]), tmp_path / "ds", RecordConfig(task="t", fps=10, image_size=16)
        )


class FakeCamera:
    def __init__(self, name, frames=10**9):
        self.name, self.left = name, frames

    def connect(self): ...

    def disconnect(self): ...

    def read(self):
        self.left -= 1
        if self.left < 0:
            raise CameraError(f"camera {self.name!r}: no new frame")
        return np.full((24, 32, 3), 40, np.uint8)


def keys(*seq):
    return ScriptedTeleop([TeleopCommand(np.zeros(6), None, frozenset(e)) for e in seq])


HUMAN = HumanRecordConfig(task="pick", fps=200.0, static_cameras=("left", "side_left", "side_right"))


def test_human_sessions_from_cameras(tmp_path):
    from traj2action.hand.session import find_sessions, load_session

    cams = {n: FakeCamera(n) for n in ("left", "side_left", "side_right", "ego")}
    seq = [{START}, *[()] * 6, {SUCCESS}, {START}, (), (), {DISCARD}, {START}, *[()] * 3, {SUCCESS}, {STOP}]
    summary = record_human(cams, keys(*seq), tmp_path, HUMAN)
    assert summary.saved == [0, 1] and summary.discarded == 1
    sessions = find_sessions(tmp_path)
    assert len(sessions) == 2
    s = load_session(sessions[0])
    assert s.num_frames == 6 and s.meta.static_cameras == HUMAN.static_cameras and s.meta.collect_time_s > 0


def test_human_camera_stop_keeps_earlier_sessions(tmp_path):
    from traj2action.hand.session import find_sessions

    cams = {n: FakeCamera(n) for n in ("left", "side_left", "side_right")}
    cams["ego"] = FakeCamera("ego", frames=8)
    seq = [{START}, *[()] * 5, {SUCCESS}, {START}, *[()] * 10, {SUCCESS}]
    summary = record_human(cams, keys(*seq), tmp_path, HUMAN)
    assert summary.stop_reason == "camera_error" and "ego" in summary.error
    assert len(find_sessions(tmp_path)) == 1 and summary.discarded == 1


def test_human_missing_camera_is_named(tmp_path):
    with pytest.raises(ValueError, match="side_right"):
        record_human({"left": FakeCamera("left")}, keys(), tmp_path, HUMAN)


def test_human_needs_two_static_views_including_left(tmp_path):
    cams = {n: FakeCamera(n) for n in ("front", "ego")}
    cfg = HumanRecordConfig(task="pick", static_cameras=("front",))
    with pytest.raises(ValueError, match="at least two static cameras"):
        record_human(cams, keys(), tmp_path, cfg)


def test_each_episode_can_keep_the_robots_own_prompt(tmp_path):
    """A simulated task whose prompt changes per episode (PTT's tray) stores each episode's own prompt."""

    class Prompting(KinematicRobot):
        resets = 0

        def reset(self, start_position=None, **options):
            super().reset(start_position, **options)
            self.resets += 1

        @property
        def info(self):
            return {**super().info, "task": f"put it in tray {self.resets % 2}"}

    script = demo_script(episodes=2, fps=30, seconds=0.5)
    cfg = RecordConfig(task="fallback", image_size=16, realtime=False, task_from_robot=True)
    record_robot(Prompting(KinematicRobotConfig(image_size=16)), ScriptedTeleop(script), tmp_path / "ds", cfg)
    prompts = [e["tasks"][0] for e in Dataset(tmp_path / "ds").episodes]
    assert len(set(prompts)) == 2 and all(p.startswith("put it in tray") for p in prompts)  # one per episode
    record_robot(robot(), ScriptedTeleop(demo_script(1, 30, 0.5)), tmp_path / "plain", cfg)
    assert Dataset(tmp_path / "plain").episodes[0]["tasks"] == ["fallback"]  # no prompt of its own
