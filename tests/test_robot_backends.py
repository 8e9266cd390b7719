"""Hardware backends against fakes of their libraries' interfaces (franky, pyrealsense2, OpenCV,
pyspacemouse), installed as modules in sys.modules."""

import os
import sys
import time
import types
from collections import namedtuple
from typing import ClassVar

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.robot import control_loop as L
from traj2action.robot.cameras import OpenCVCamera, RealSenseCamera, make_camera
from traj2action.robot.config import CameraConfig, FrankaConfig, SpaceMouseConfig
from traj2action.robot.franka import FrankaRobot
from traj2action.robot.interfaces import START, STOP, CameraError, MissingExtraError, RobotError
from traj2action.robot.safety import SafetyConfig, SafetyStop
from traj2action.robot.teleop import SpaceMouse, TerminalKeys, spacemouse_twist


# ----------------------------------------------------------------------------- franky
def fake_franky(fail_moves_after=None):
    m = types.ModuleType("franky")

    class ControlException(RuntimeError):
        pass

    class Affine:
        def __init__(self, translation=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0)):
            self.translation = np.array(translation, dtype=float)
            self.quaternion = np.array(quaternion, dtype=float)

    class CartesianMotion:
        def __init__(self, target, reference_type=None):
            self.target = target

    class CartesianStopMotion:
        pass

    class Robot:
        instances: ClassVar[list] = []

        def __init__(self, fci_hostname):
            self.host, self.moves, self.recovered = fci_hostname, [], False
            self.relative_dynamics_factor = 1.0
            self._pose = Affine([0.4, 0.0, 0.4], [1.0, 0.0, 0.0, 0.0])
            Robot.instances.append(self)

        def recover_from_errors(self):
            self.recovered = True

        @property
        def current_cartesian_state(self):
            return types.SimpleNamespace(pose=types.SimpleNamespace(end_effector_pose=self._pose))

        def move(self, motion, asynchronous=False):
            if fail_moves_after is not None and len(self.moves) >= fail_moves_after:
                raise ControlException("cartesian_reflex: motion aborted by reflex")
            self.moves.append((motion, asynchronous))
            if isinstance(motion, CartesianMotion):
                self._pose = motion.target

    class Gripper:
        def __init__(self, fci_hostname):
            self.width, self.calls = 0.08, []

        def move_async(self, width, speed):
            self.calls.append(("move", width))
            self.width = width
            return types.SimpleNamespace(wait=lambda t=None: True, get=lambda: True)

        def grasp_async(self, width, speed, force, epsilon_inner=0.005, epsilon_outer=0.005):
            self.calls.append(("grasp", force))
            self.width = 0.02
            return types.SimpleNamespace(wait=lambda t=None: True, get=lambda: True)

    for obj in (ControlException, Affine, CartesianMotion, CartesianStopMotion, Robot, Gripper):
        setattr(m, obj.__name__, obj)
    return m


class StaticCamera:
    def __init__(self, name):
        self.name, self.connected = name, False

    def connect(self):
        self.connected = True

    def read(self):
        return np.zeros((48, 64, 3), np.uint8)

    def disconnect(self):
        self.connected = False


SAFE = SafetyConfig(workspace_low=(0.2, -0.5, 0.35), workspace_high=(0.8, 0.5, 0.7), max_translation_m=0.01)


def franka(monkeypatch, **kw):
    fake = fake_franky(**kw)
    monkeypatch.setitem(sys.modules, "franky", fake)
    cams = {n: StaticCamera(n) for n in C.CAMERAS}
    robot = FrankaRobot(FrankaConfig(host="10.0.0.2", relative_dynamics_factor=0.2), cams, SAFE)
    robot.connect()
    return robot, fake.Robot.instances[-1], cams


def test_franka_observe_send_and_gripper(monkeypatch):
    robot, arm, cams = franka(monkeypatch)
    assert arm.host == "10.0.0.2" and arm.recovered and arm.relative_dynamics_factor == 0.2
    assert all(c.connected for c in cams.values())
    obs = robot.observe()
    np.testing.assert_allclose(obs[C.STATE], [0.4, 0, 0.4, 1, 0, 0, 0, 0.08])
    assert obs[f"{C.IMAGE_PREFIX}ego"].shape == (48, 64, 3)
    assert f"{C.IMAGE_PREFIX}left" not in robot.observe(render=False)

    sent = robot.send_action(np.array([0.03, 0, -0.06, 0, 0, 0, 1.0]))
    # target clipped by the workspace (z >= 0.35) and then to 1 cm per step
    np.testing.assert_allclose(np.linalg.norm(sent[:3]), 0.01)
    assert sent[2] < 0 and arm.moves[-1][1] is True
    np.testing.assert_allclose(arm._pose.translation, robot.target_pos)
    robot.send_action(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    robot.send_action(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert [c[0] for c in robot.gripper.calls] == ["grasp", "move"]  # one command per state change
    with pytest.raises(SafetyStop):
        robot.send_action(np.array([np.nan, 0, 0, 0, 0, 0, 0]))


def test_franka_reset_is_blocking_and_targets_accumulate(monkeypatch):
    robot, arm, _ = franka(monkeypatch)
    robot.reset(start_position=np.array([0.5, 0.1, 0.45]))
    motion, asynchronous = arm.moves[-1]
    assert asynchronous is False
    np.testing.assert_allclose(motion.target.translation, [0.5, 0.1, 0.45])
    for _ in range(3):
        robot.send_action(np.array([0.005, 0, 0, 0, 0, 0, -1.0]))
    np.testing.assert_allclose(robot.target_pos, [0.515, 0.1, 0.45])


def test_franka_reflex_ends_the_episode_cleanly(monkeypatch):
    robot, _, _ = franka(monkeypatch, fail_moves_after=3)

    def policy(obs):
        return {"action": np.tile([0.002, 0, 0, 0, 0, 0, -1.0], (10, 1))}

    rec = L.run_episode(robot, policy, execute_steps=5, realtime=False)
    assert rec.stop_reason == L.ROBOT_ERROR and "reflex" in rec.error and len(rec.sent) == 3
    assert isinstance(rec.error, str)
    with pytest.raises(RobotError, match=r"10\.0\.0\.2"):
        robot.send_action(np.zeros(7))


def test_missing_franky_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "franky", None)
    with pytest.raises(MissingExtraError, match=r"traj2action\[franka\]"):
        FrankaRobot(FrankaConfig(), {}, SAFE).connect()


# ----------------------------------------------------------------------------- cameras
def fake_realsense(frames=10**9, serials=("123",)):
    rs = types.ModuleType("pyrealsense2")
    rs.stream = types.SimpleNamespace(color="color", depth="depth")
    rs.format = types.SimpleNamespace(rgb8="rgb8", bgr8="bgr8")
    state = {"left": frames, "enabled": None}

    class config:
        def enable_device(self, serial):
            if serial not in serials:
                raise RuntimeError(f"No device connected with serial {serial}")
            state["serial"] = serial

        def enable_stream(self, stream, width, height, fmt, fps):
            state["enabled"] = (stream, width, height, fmt, fps)

    class Frame:
        def __init__(self, img):
            self.img = img

        def __bool__(self):
            return True

        def get_data(self):
            return memoryview(self.img)

    class pipeline:
        def start(self, cfg):
            _, w, h, _, _ = state["enabled"]
            intr = types.SimpleNamespace(width=w, height=h, fx=600.0, fy=601.0, ppx=w / 2, ppy=h / 2)
            vsp = types.SimpleNamespace(get_intrinsics=lambda: intr)
            return types.SimpleNamespace(
                get_stream=lambda s: types.SimpleNamespace(as_video_stream_profile=lambda: vsp)
            )

        def wait_for_frames(self, timeout_ms=5000):
            if state["left"] <= 0:
                time.sleep(timeout_ms / 1000)
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            state["left"] -= 1
            time.sleep(0.005)
            _, w, h, _, _ = state["enabled"]
            img = np.full((h, w, 3), 200, np.uint8)
            return types.SimpleNamespace(get_color_frame=lambda: Frame(img))

        def stop(self):
            state["stopped"] = True

    rs.config, rs.pipeline = config, pipeline
    return rs, state


def test_realsense_camera_reads_and_reports_intrinsics(monkeypatch):
    rs, state = fake_realsense()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = make_camera(CameraConfig(name="left", backend="realsense", serial="123", width=64, height=48))
    assert isinstance(cam, RealSenseCamera)
    cam.connect()
    img = cam.read()
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img[0, 0, 0] == 200
    assert cam.intrinsics["fx"] == 600.0 and state["enabled"][3] == "rgb8"
    cam.disconnect()
    assert state["stopped"]


def test_realsense_stops_delivering_then_camera_error(monkeypatch):
    rs, _ = fake_realsense(frames=3)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = make_camera(
        CameraConfig(name="ego", backend="realsense", serial="123", width=8, height=6, timeout_s=0.3)
    )
    cam.connect()
    cam.read()
    with pytest.raises(CameraError, match=r"'ego'.*no new frame"):
        read_until_error(cam)
    cam.disconnect()


def read_until_error(cam, seconds=5.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        cam.read()
        time.sleep(0.02)


def test_realsense_unknown_serial_is_a_camera_error(monkeypatch):
    rs, _ = fake_realsense()
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    with pytest.raises((CameraError, RuntimeError), match="999"):
        make_camera(CameraConfig(name="left", backend="realsense", serial="999")).connect()


def test_missing_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingExtraError, match=r"traj2action\[realsense\]"):
        make_camera(CameraConfig(name="left", backend="realsense")).connect()


def test_opencv_camera_converts_bgr_and_detects_unplugging(monkeypatch):
    import cv2

    class FakeCapture:
        def __init__(self, device):
            self.device, self.props, self.n = device, {}, 0

        def isOpened(self):
            return self.device == 2

        def set(self, prop, value):
            self.props[prop] = value
            return True

        def read(self):
            self.n += 1
            time.sleep(0.005)
            if self.n > 5:
                return False, None
            bgr = np.zeros((6, 8, 3), np.uint8)
            bgr[..., 0] = 255  # blue in BGR
            return True, bgr

        def release(self):
            self.released = True

    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    with pytest.raises(CameraError, match="cannot open device '0'"):
        OpenCVCamera(CameraConfig(name="left", device="0")).connect()
    cam = OpenCVCamera(CameraConfig(name="left", device="2", width=8, height=6, timeout_s=1.0))
    cam.connect()
    img = cam.read()
    assert img[0, 0].tolist() == [0, 0, 255]  # RGB now
    assert cam._cap.props[cv2.CAP_PROP_FRAME_WIDTH] == 8
    with pytest.raises(CameraError, match="returned no frame"):
        read_until_error(cam)
    cam.disconnect()


def test_unknown_camera_backend_in_a_config_file(tmp_path):
    from traj2action.config import ConfigError
    from traj2action.robot.config import load_device_config

    path = tmp_path / "dev.json"
    path.write_text('{"cameras": [{"name": "left", "backend": "gopro"}]}')
    with pytest.raises(ConfigError, match="gopro"):
        load_device_config(path)


# ----------------------------------------------------------------------------- spacemouse and keys
State = namedtuple("SpaceNavigator", ["t", "x", "y", "z", "roll", "pitch", "yaw", "buttons"])


def fake_pyspacemouse(states, present=True):
    m = types.ModuleType("pyspacemouse")
    it = iter(states)
    m.opened = None

    def open(dof_callback=None, button_callback=None, button_callback_arr=None, device=None):
        m.opened = device
        return object() if present else None

    m.open = open
    m.read = lambda: next(it)
    m.close = lambda: setattr(m, "closed", True)
    return m


def test_spacemouse_twist_mapping_and_gripper_toggle(monkeypatch):
    cfg = SpaceMouseConfig(max_linear_m_s=0.1, max_angular_rad_s=0.5, deadzone=0.1,
                           axis_order=(1, 0, 2, 3, 4, 5), axis_sign=(-1, 1, 1, 1, 1, -1))  # fmt: skip
    states = [
        State(0.0, 0.5, 0.05, 1.0, 0, 0, 0.2, [0, 0]),
        State(0.1, 0, 0, 0, 0, 0, 0, [1, 0]),
        State(0.2, 0, 0, 0, 0, 0, 0, [1, 0]),
        State(0.3, 0, 0, 0, 0, 0, 0, [0, 0]),
        State(0.4, 0, 0, 0, 0, 0, 0, [1, 0]),
    ]
    monkeypatch.setitem(sys.modules, "pyspacemouse", fake_pyspacemouse(states))
    sm = SpaceMouse(cfg)
    sm.connect()
    first = sm.read()
    np.testing.assert_allclose(first.twist, [0.0, 0.05, 0.1, 0, 0, -0.1])  # y in deadzone, axes swapped
    assert [sm.read().gripper for _ in range(4)] == [1.0, 1.0, 1.0, -1.0]
    sm.disconnect()
    assert sys.modules["pyspacemouse"].closed


def test_spacemouse_absent(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyspacemouse", fake_pyspacemouse([], present=False))
    with pytest.raises(RobotError, match="no SpaceMouse"):
        SpaceMouse(SpaceMouseConfig()).connect()
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)
    with pytest.raises(MissingExtraError, match=r"traj2action\[spacemouse\]"):
        SpaceMouse(SpaceMouseConfig()).connect()


def test_spacemouse_twist_full_deflection():
    twist = spacemouse_twist(np.ones(6), SpaceMouseConfig(max_linear_m_s=0.2, max_angular_rad_s=1.0))
    np.testing.assert_allclose(twist, [0.2, 0.2, 0.2, 1, 1, 1])


def test_terminal_keys_from_a_pipe():
    r, w = os.pipe()
    stream = os.fdopen(r, "r")
    keys = TerminalKeys(stream)
    keys.connect()
    os.write(w, b"sxQ")
    deadline = time.monotonic() + 2
    got = set()
    while time.monotonic() < deadline and len(got) < 2:
        got |= keys.read().events
        time.sleep(0.01)
    keys.disconnect()
    os.close(w)
    assert got == {START, STOP}


def test_stop_key_sets_the_stop_event_and_ends_the_loop():
    import threading

    from traj2action.robot.kinematic import KinematicRobot

    r, w = os.pipe()
    stop = threading.Event()
    keys = TerminalKeys(os.fdopen(r, "r"), stop=stop)
    keys.connect()
    timer = threading.Timer(0.1, os.write, (w, b"q"))
    timer.start()

    def policy(obs):
        return {"action": np.zeros((5, 7))}

    rec = L.run_episode(KinematicRobot(), policy, control_hz=100, max_steps=2000, stop=stop)
    keys.disconnect()
    os.close(w)
    assert rec.stop_reason == L.STOPPED and len(rec.sent) < 2000


def test_record_cli_reports_a_missing_extra(monkeypatch, tmp_path, capsys):
    from traj2action.cli.main import main
    from traj2action.robot.config import CONFIG_DIR

    monkeypatch.setitem(sys.modules, "franky", None)
    argv = ["record", "robot", "--task", "pick", "--out", str(tmp_path / "ds"), "--config"]
    assert main([*argv, str(CONFIG_DIR / "franka_example.json")]) == 2
    assert "pip install 'traj2action[franka]'" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
