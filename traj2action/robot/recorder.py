"""Teleoperated recording: robot episodes into a LeRobot dataset, human demonstrations into sessions.

Robot recording runs one tick per frame at ``fps``: read the device, send ``twist * dt`` (clipped by the
robot's safety limits), observe. The stored action of frame t is what the architecture defines: the
measured pose delta from frame t to t + 1 and the gripper command sent. Each saved episode is durable
at once; a camera that stops, a robot that refuses a command or a stop request discards only the episode
in progress.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from traj2action import constants as C
from traj2action.config import frozen
from traj2action.geometry import pose_delta

from .gripper import GripperHysteresis
from .interfaces import (
    DISCARD,
    RESET,
    START,
    STOP,
    SUCCESS,
    Camera,
    CameraError,
    Robot,
    RobotError,
    TeleopDevice,
)
from .safety import SafetyStop


@frozen
class RecordConfig:
    task: str  # language instruction stored with each episode
    fps: float = 30.0
    image_size: int = 96  # stored images: resized with padding to this square size
    cameras: tuple[str, ...] = C.CAMERAS
    environment_state: bool = True  # store observation.environment_state when the robot has one (sim)
    max_episodes: int | None = None  # stop after this many saved episodes
    max_episode_s: float = 120.0  # an episode running longer is discarded
    start_low: tuple[float, float, float] = (0.45, -0.1, 0.25)  # start poses uniform in this box
    start_high: tuple[float, float, float] = (0.55, 0.1, 0.35)
    realtime: bool = True  # pace at fps on a wall clock; False (simulation): as fast as possible
    seed: int = 0
    robot_type: str = "franka"
    # Store the robot's own prompt of each episode (the simulation's, e.g. PTT's tray changes per episode)
    # instead of ``task``, where the robot reports one.
    task_from_robot: bool = False


@dataclasses.dataclass
class RecordSummary:
    saved: list[int]  # episode indices written in this run
    discarded: int
    stop_reason: str  # "stopped", "max_episodes", "camera_error", "robot_error", "unsafe_action"
    error: str | None
    collect_time_s: list[float]
    reset_time_s: list[float]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class _Clock:
    """Wall clock when realtime; otherwise simulated time advancing one period per tick."""

    def __init__(self, fps: float, realtime: bool):
        self.period, self.realtime = 1.0 / fps, realtime
        self.ticks = 0
        self.start = time.monotonic()
        self.next = self.start

    def tick(self, stop: threading.Event) -> None:
        self.ticks += 1
        if self.realtime:
            self.next += self.period
            delay = self.next - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                self.next = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self.start if self.realtime else self.ticks * self.period


def _frame(obs: dict[str, Any], nxt: dict[str, Any], gripper: float, cfg: RecordConfig, env_dim: int) -> dict:
    from traj2action.data.transforms import resize_with_pad

    s0, s1 = np.asarray(obs[C.STATE], np.float64), np.asarray(nxt[C.STATE], np.float64)
    action = np.concatenate([pose_delta(s0[:3], s0[3:7], s1[:3], s1[3:7]), [gripper]])
    frame = {
        C.STATE: s0.astype(np.float32),
        C.TRAJECTORY_STATE: np.asarray(obs[C.TRAJECTORY_STATE], np.float32),
        C.ACTION: action.astype(np.float32),
    }
    for cam in cfg.cameras:
        key = f"{C.IMAGE_PREFIX}{cam}"
        if key not in obs:
            raise CameraError(f"observation has no image {key!r}")
        frame[key] = resize_with_pad(np.asarray(obs[key], np.uint8), cfg.image_size)
    if env_dim:
        frame[C.ENVIRONMENT_STATE] = np.asarray(obs[C.ENVIRONMENT_STATE], np.float32)
    return frame


def open_dataset(out: str | Path, cfg: RecordConfig, first_obs: dict[str, Any]):
    """Append to the dataset at ``out`` if there is one, else create it with features fitting the robot."""
    from traj2action.data import DatasetWriter, robot_features
    from traj2action.data.layout import INFO_PATH

    out = Path(out)
    if (out / INFO_PATH).exists():
        writer = DatasetWriter.open(out)
        if abs(writer.fps - cfg.fps) > 1e-9:
            writer.close()
            raise ValueError(f"{out}: dataset is recorded at {writer.fps} fps, this recording at {cfg.fps}")
        return writer
    env = first_obs.get(C.ENVIRONMENT_STATE) if cfg.environment_state else None
    feats = robot_features(
        cfg.image_size, cfg.cameras, environment_state_dim=None if env is None else len(env)
    )
    return DatasetWriter.create(out, cfg.fps, "robot", features=feats, robot_type=cfg.robot_type)


def recording_setup(
    device,
    task: str,
    instruction: str | None = None,
    episodes: int | None = None,
    seed: int = 0,
    keys: bool = True,
):
    """The connected robot, teleop device and :class:`RecordConfig` of a recording with ``device`` (a
    ``robot.config.DeviceConfig``): what ``traj2action record robot`` and the console both record with.
    ``keys``: the SpaceMouse takes its events from the terminal (the console sends its own)."""
    from .factory import make_robot, make_teleop

    sim_task = task if device.robot == "sim" else None
    if sim_task is not None and sim_task not in C.TASKS:
        raise ValueError(f"simulated recording needs a task id, one of {C.TASKS}; got {task!r}")
    robot = make_robot(device, task=sim_task)
    robot.connect()
    if device.teleop == "spacemouse" and not keys:
        from .teleop import SpaceMouse

        teleop = SpaceMouse(device.spacemouse, None)
    else:
        teleop = make_teleop(device, robot, seed=seed)
    teleop.connect()
    follow = instruction is None and sim_task is not None  # each episode's own prompt (PTT's tray varies)
    if follow:
        robot.reset(seed=seed)
        instruction = robot.info.get("task") or task
    rec = RecordConfig(
        task=instruction or task,
        fps=device.control_hz,
        image_size=device.image_size,
        max_episodes=episodes,
        start_low=device.start_low,
        start_high=device.start_high,
        realtime=device.teleop != "scripted",
        seed=seed,
        robot_type="franka" if device.robot == "franka" else "franka_sim",
        task_from_robot=follow,
    )
    return robot, teleop, rec


def record_robot(
    robot: Robot,
    teleop: TeleopDevice,
    out: str | Path,
    cfg: RecordConfig,
    stop: threading.Event | None = None,
    on_event=None,
) -> RecordSummary:
    """Record teleoperated episodes into the dataset at ``out`` until STOP, ``stop`` or ``max_episodes``.

    Keys: START begins an episode, SUCCESS saves it, DISCARD drops it, RESET (while idle) draws a new start
    pose. Collect time runs from START to SUCCESS, reset time from the end of the previous episode (or
    the beginning) to START. ``on_event(name, info)`` is called for every state change (progress display).
    """
    stop = stop or threading.Event()
    rng = np.random.default_rng(cfg.seed)
    clock = _Clock(cfg.fps, cfg.realtime)
    notify = on_event or (lambda name, info: None)
    dt = 1.0 / cfg.fps
    summary = RecordSummary([], 0, "stopped", None, [], [])

    def new_start() -> None:
        start = rng.uniform(cfg.start_low, cfg.start_high)
        robot.reset(start_position=start, seed=int(rng.integers(2**31)))
        notify("ready", {"start_position": start.tolist()})

    writer = None
    try:
        new_start()
        writer = open_dataset(out, cfg, robot.observe(render=False))
        feats = writer.features
        env_dim = int(feats[C.ENVIRONMENT_STATE]["shape"][0]) if C.ENVIRONMENT_STATE in feats else 0
        collecting, obs, reset_from, started = False, None, clock.now(), 0.0
        gripper = GripperHysteresis()
        while not stop.is_set():
            cmd = teleop.read()
            events = cmd.events
            if STOP in events:
                break
            if not collecting:
                if RESET in events:
                    new_start()
                if START in events:
                    collecting, started = True, clock.now()
                    gripper = GripperHysteresis()
                    obs = robot.observe(render=True)
                    notify("start", {"episode": writer.num_episodes})
                clock.tick(stop)
                continue
            if SUCCESS in events or DISCARD in events or RESET in events:
                if SUCCESS in events and writer.buffered_frames:
                    collect, reset = clock.now() - started, started - reset_from
                    prompt = (robot.info.get("task") if cfg.task_from_robot else None) or cfg.task
                    summary.saved.append(writer.save_episode(prompt, collect, reset))
                    summary.collect_time_s.append(collect)
                    summary.reset_time_s.append(reset)
                    notify(
                        "saved", {"episode": summary.saved[-1], "frames": int(writer.episodes[-1]["length"])}
                    )
                else:
                    writer.discard_episode()
                    summary.discarded += 1
                    notify("discarded", {})
                collecting, reset_from = False, clock.now()
                if cfg.max_episodes is not None and len(summary.saved) >= cfg.max_episodes:
                    summary.stop_reason = "max_episodes"
                    break
                new_start()
                continue
            if clock.now() - started > cfg.max_episode_s:
                writer.discard_episode()
                summary.discarded += 1
                notify("discarded", {"why": f"longer than max_episode_s={cfg.max_episode_s}"})
                collecting, reset_from = False, clock.now()
                new_start()
                continue
            g = gripper(cmd.gripper) if cmd.gripper is not None else gripper.value
            sent = robot.send_action(np.concatenate([np.asarray(cmd.twist, np.float64) * dt, [g]]))
            clock.tick(stop)
            nxt = robot.observe(render=True)
            writer.add_frame(_frame(obs, nxt, float(sent[6]), cfg, env_dim))
            obs = nxt
    except (CameraError, RobotError, SafetyStop) as e:
        kind = {CameraError: "camera_error", RobotError: "robot_error", SafetyStop: "unsafe_action"}
        summary.stop_reason = next(v for k, v in kind.items() if isinstance(e, k))
        summary.error = str(e)
    finally:
        if writer is not None:
            if writer.buffered_frames:
                writer.discard_episode()
                summary.discarded += 1
            writer.close()
    return summary


@frozen
class HumanRecordConfig:
    task: str
    fps: float = 30.0
    static_cameras: tuple[str, ...] = ("left", "side_left", "side_right")
    left_camera: str = "left"
    ego_camera: str | None = "ego"
    hand: str = "right"
    max_episodes: int | None = None
    max_episode_s: float = 60.0


def _session_dir(out: Path) -> Path:
    k = 0
    while (out / f"session_{k:04d}").exists():
        k += 1
    return out / f"session_{k:04d}"


def _meta(cfg: HumanRecordConfig, task: str, collect: float, reset: float):
    from traj2action.hand.session import SessionMeta

    return SessionMeta(
        fps=cfg.fps,
        task=task,
        static_cameras=cfg.static_cameras,
        left_camera=cfg.left_camera,
        ego_camera=cfg.ego_camera,
        hand=cfg.hand,
        collect_time_s=collect,
        reset_time_s=reset,
    )


def record_human(
    cameras: dict[str, Camera],
    keys: TeleopDevice,
    out: str | Path,
    cfg: HumanRecordConfig,
    stop: threading.Event | None = None,
    on_event=None,
) -> RecordSummary:
    """Record human sessions (``out/session_NNNN/``, docs/hand.md) from synchronised cameras at ``fps``.

    ``keys`` supplies START / SUCCESS / DISCARD / STOP (its twist is ignored). A camera that stops ends the
    recording; the session in progress is removed, earlier ones stay.
    """
    from traj2action.hand.session import SessionWriter

    stop = stop or threading.Event()
    notify = on_event or (lambda name, info: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = [*cfg.static_cameras, *([cfg.ego_camera] if cfg.ego_camera else [])]
    missing = [n for n in names if n not in cameras]
    if missing:
        raise ValueError(f"human recording needs cameras {names}; missing {missing}")
    if len(cfg.static_cameras) < 2 or cfg.left_camera not in cfg.static_cameras:
        raise ValueError(
            f"human recording needs at least two static cameras including left_camera {cfg.left_camera!r}, "
            f"got {list(cfg.static_cameras)}"
        )
    clock = _Clock(cfg.fps, True)
    summary = RecordSummary([], 0, "stopped", None, [], [])
    writer, root, started, reset_from = None, None, 0.0, clock.now()
    try:
        while not stop.is_set():
            events = keys.read().events
            if STOP in events:
                break
            if writer is None:
                if START in events:
                    root = _session_dir(out)
                    writer, started = SessionWriter(root, _meta(cfg, cfg.task, 0.0, 0.0)), clock.now()
                    notify("start", {"session": str(root)})
                clock.tick(stop)
                continue
            if SUCCESS in events or DISCARD in events or clock.now() - started > cfg.max_episode_s:
                if SUCCESS in events:
                    collect, reset = clock.now() - started, started - reset_from
                    writer.meta = _meta(cfg, cfg.task, collect, reset)
                    writer.close()
                    summary.saved.append(len(summary.saved))
                    summary.collect_time_s.append(collect)
                    summary.reset_time_s.append(reset)
                    notify("saved", {"session": str(root)})
                else:
                    _drop(writer, root)
                    summary.discarded += 1
                    notify("discarded", {"session": str(root)})
                writer, reset_from = None, clock.now()
                if cfg.max_episodes is not None and len(summary.saved) >= cfg.max_episodes:
                    summary.stop_reason = "max_episodes"
                    break
                continue
            frames = {n: cameras[n].read() for n in names}
            writer.add(frames, clock.now() - started)
            clock.tick(stop)
    except CameraError as e:
        summary.stop_reason, summary.error = "camera_error", str(e)
    finally:
        if writer is not None:
            _drop(writer, root)
            summary.discarded += 1
    return summary


def _drop(writer: Any, root: Path | None) -> None:
    """Abandon a session in progress: finish its files, then remove the folder."""
    writer.close()
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)


def record_human_sim(
    rig: Any,
    out: str | Path,
    cfg: HumanRecordConfig,
    episodes: int,
    seed: int = 0,
    on_event=None,
    detection_noise_px: float | None = 1.0,
):
    """Simulated human sessions: the rig's demonstrator performs each episode; successful ones are saved
    with the simulation's camera calibration (``out/calibration.json``) and ground truth.

    With ``detection_noise_px`` set, each session also carries simulated 2D detections
    (``keypoints_2d.npz``: the true keypoints projected into every static view, with that pixel noise),
    so ``traj2action hand reconstruct`` runs on it without MediaPipe.
    """
    from traj2action.calib.camera import save_calibration
    from traj2action.hand.mano import MEDIAPIPE_TO_MANO21
    from traj2action.hand.session import SessionWriter
    from traj2action.hand.synthetic import fake_detections

    notify = on_event or (lambda name, info: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = RecordSummary([], 0, "max_episodes", None, [], [])
    rng = np.random.default_rng(seed)
    max_frames = round(cfg.max_episode_s * cfg.fps)
    while len(summary.saved) < episodes:
        rig.reset(int(rng.integers(2**31)))
        if not (out / "calibration.json").exists():
            save_calibration(out / "calibration.json", rig.calibration(), extra={"source": "simulation"})
        root = _session_dir(out)
        writer = SessionWriter(root, _meta(cfg, rig.task_text, 0.0, 0.0))
        truth: dict[str, list] = {"endpoint": [], "keypoints_3d": []}
        done, success, n = False, False, 0
        while not done and n < max_frames:
            frames, gt, done, success = rig.step()
            writer.add({k: frames[k] for k in writer.names}, n / cfg.fps)
            for k in truth:
                truth[k].append(gt[k])
            n += 1
        if success:
            gt = {k: np.stack(v) for k, v in truth.items()}
            keypoints = None
            if detection_noise_px is not None:
                cams = list(rig.calibration().values())
                det = fake_detections(
                    gt["keypoints_3d"], cams, detection_noise_px, 0.0, int(rng.integers(2**31))
                )
                keypoints = {c.name: det[:, v][:, list(MEDIAPIPE_TO_MANO21)] for v, c in enumerate(cams)}
            writer.meta = _meta(cfg, rig.task_text, n / cfg.fps, 0.0)
            writer.close(keypoints_2d=keypoints, ground_truth=gt)
            summary.saved.append(len(summary.saved))
            summary.collect_time_s.append(n / cfg.fps)
            summary.reset_time_s.append(0.0)
            notify("saved", {"session": str(root), "frames": n})
        else:
            _drop(writer, root)
            summary.discarded += 1
            notify("discarded", {"session": str(root)})
        if summary.discarded > 4 * episodes + 10:
            summary.stop_reason, summary.error = "too_many_failures", "the demonstrator keeps failing"
            break
    return summary
