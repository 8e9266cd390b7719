"""What the console's pages drive, on the project's own machinery: recording through
``robot.recorder.record_robot`` (so a dataset is the CLI's), evaluation trial by trial through
``robot.control_loop.run_episode`` with ``eval``'s configurations and report, and a frame buffer that
the robot's thread fills and the browser streams (MJPEG).

Threads: each controller owns one worker thread that alone touches its robot; the web server only posts
events to it and reads snapshots, so a slow browser never stalls the control loop.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj2action import constants as C
from traj2action.robot.interfaces import DISCARD, RESET, START, STOP, SUCCESS, TeleopCommand

EVENTS = {"start": START, "keep": SUCCESS, "discard": DISCARD, "reset": RESET}


class FrameBuffer:
    """The latest JPEG of every camera, a sequence number per camera, and the publishing rate."""

    def __init__(self, quality: int = 80):
        self.quality = quality
        self._cond = threading.Condition()
        self._jpeg: dict[str, bytes] = {}
        self._seq: dict[str, int] = collections.defaultdict(int)
        self._times: dict[str, collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=60)
        )

    def publish(self, images: dict[str, np.ndarray]) -> None:
        """RGB uint8 (H, W, 3) images by camera name."""
        encoded = {}
        for name, img in images.items():
            ok, buf = cv2.imencode(
                ".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.quality]
            )
            if ok:
                encoded[name] = buf.tobytes()
        now = time.monotonic()
        with self._cond:
            for name, jpeg in encoded.items():
                self._jpeg[name] = jpeg
                self._seq[name] += 1
                self._times[name].append(now)
            self._cond.notify_all()

    def wait(self, camera: str, after: int, timeout: float = 1.0) -> tuple[int, bytes | None]:
        """The camera's next frame after sequence number ``after`` (or the current one on timeout)."""
        with self._cond:
            self._cond.wait_for(lambda: self._seq[camera] > after, timeout)
            return self._seq[camera], self._jpeg.get(camera)

    def cameras(self) -> list[str]:
        with self._cond:
            return sorted(self._jpeg)

    def rates(self) -> dict[str, float]:
        """Frames per second each camera was published at over its last 60 frames."""
        with self._cond:
            out = {}
            for name, t in self._times.items():
                out[name] = round((len(t) - 1) / (t[-1] - t[0]), 1) if len(t) > 1 and t[-1] > t[0] else 0.0
            return out


def camera_images(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k.removeprefix(C.IMAGE_PREFIX): v for k, v in obs.items() if k.startswith(C.IMAGE_PREFIX)}


class PreviewRobot:
    """A robot whose rendered observations also go to the frame buffer (everything else passes through)."""

    def __init__(self, robot, frames: FrameBuffer):
        self._robot, self._frames = robot, frames

    def observe(self, render: bool = True) -> dict[str, Any]:
        obs = self._robot.observe(render=render)
        if render:
            self._frames.publish(camera_images(obs))
        return obs

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)


class ConsoleTeleop:
    """The recorder's teleop device: episode events from the page's buttons, motion from the real device
    (the SpaceMouse, or in simulation the scripted operator) while an episode is being collected. While idle
    it renders the robot's cameras now and then, so the preview stays live."""

    def __init__(self, motion, robot: PreviewRobot, preview_every: int = 3):
        self.motion, self.robot, self.preview_every = motion, robot, preview_every
        self.events: queue.Queue[str] = queue.Queue()
        self.collecting = False
        self.motion_done = False  # the scripted operator finished (the task succeeded): hold still
        self._idle = 0

    def connect(self) -> None:
        self.motion.connect()

    def disconnect(self) -> None:
        self.motion.disconnect()

    def read(self) -> TeleopCommand:
        # One button press per control period, in the order pressed (a Start and a Discard pressed in quick
        # succession must reach the recorder as two events, not one set it reads as "start").
        events = set()
        if not self.events.empty():
            events.add(self.events.get_nowait())
        if START in events and not self.collecting:
            self.collecting, self.motion_done = True, False
        elif events & {SUCCESS, DISCARD, RESET}:
            self.collecting, self.motion_done = False, False
        still = np.zeros(6)
        if not self.collecting:
            self._idle += 1
            if self._idle % self.preview_every == 0:
                self.robot.observe(render=True)
            return TeleopCommand(still, None, frozenset(events))
        cmd = self.motion.read()
        if cmd.events & {SUCCESS, DISCARD, STOP}:
            self.motion_done = True  # the operator decides with the page's buttons; until then, stillness
        if self.motion_done:
            return TeleopCommand(still, None, frozenset(events))
        return TeleopCommand(cmd.twist, cmd.gripper, frozenset(events))


class RecordController:
    """The Record page: one ``record_robot`` run in a worker thread, fed by the page's buttons."""

    def __init__(
        self,
        setup: Callable[[], tuple[Any, Any, Any]],
        out: Path,
        task: str,
        target: int,
        frames: FrameBuffer,
        teleop_name: str,
    ):
        """``setup(prompt) -> (robot, teleop device, RecordConfig)``, connected (``recording_setup``; prompt
        None: the task's own); it runs in the worker thread, which alone touches the robot (a simulator's
        renderer is bound to a thread)."""
        self.setup, self.out, self.task = setup, Path(out), task
        self.prompt: str | None = None
        self.target, self.frames, self.teleop_name = target, frames, teleop_name
        self.log: list[dict[str, Any]] = []
        self.error: str | None = None
        self.summary = None
        self.started_at: float | None = None  # wall clock of the episode's start
        self.idle_since = time.time()
        self.saved = 0
        self.discarded = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._teleop: ConsoleTeleop | None = None
        self._ended = False
        self._lock = threading.Lock()

    def _event(self, name: str, info: dict) -> None:
        with self._lock:
            self.log.append({"t": time.time(), "event": name, **info})
            if name == "start":
                self.started_at = time.time()
            elif name in ("saved", "discarded"):
                self.started_at, self.idle_since = None, time.time()
                self.saved += name == "saved"
                self.discarded += name == "discarded"

    def _run(self) -> None:
        from traj2action.robot.recorder import record_robot

        robot = None
        try:
            raw, motion, cfg = self.setup(self.prompt)
            # Paced in real time, whatever the device: a person watches and presses the buttons.
            cfg = dataclasses.replace(cfg, realtime=True)
            self.task = cfg.task
            robot = PreviewRobot(raw, self.frames)
            teleop = ConsoleTeleop(motion, robot)
            self._teleop = teleop
            self.summary = record_robot(robot, teleop, self.out, cfg, stop=self._stop, on_event=self._event)
            self.error = self.summary.error
        except Exception as e:  # shown on the page; the saved episodes are already on disk
            self.error = f"{type(e).__name__}: {e}"
        finally:
            if self._teleop is not None:
                self._teleop.disconnect()
            if robot is not None:
                robot.disconnect()
            self._ended = True

    def set_prompt(self, prompt: str) -> None:
        """Store ``prompt`` with the episodes recorded from now on (between episodes only): the recorder
        restarts with it; the saved episodes stay as they are."""
        if not prompt.strip():
            raise ValueError("the prompt is empty")
        if self.started_at is not None:
            raise RuntimeError("an episode is being recorded: keep or discard it first")
        self.close()
        self.prompt = prompt.strip()
        self._stop, self._thread, self._teleop, self._ended = threading.Event(), None, None, False
        self.ensure_started()

    def ensure_started(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="console-record", daemon=True)
            self._thread.start()
            deadline = time.monotonic() + 60
            while self._teleop is None and not self._ended and time.monotonic() < deadline:
                time.sleep(0.02)

    def press(self, button: str) -> None:
        if button not in EVENTS:
            raise ValueError(f"unknown button {button!r}; buttons: {', '.join(EVENTS)}")
        self.ensure_started()
        if self.error is not None or self._teleop is None:
            raise RuntimeError(self.error or "the recorder did not start")
        self._teleop.events.put(EVENTS[button])

    def state(self) -> dict[str, Any]:
        now = time.time()
        with self._lock:
            collecting = self.started_at is not None
            return {
                "running": self._thread is not None and self._thread.is_alive(),
                "dataset": str(self.out),
                "task": self.task,
                "collecting": collecting,
                "collect_s": round(now - self.started_at, 1) if collecting else None,
                "reset_s": None if collecting else round(now - self.idle_since, 1),
                "saved": self.saved,
                "discarded": self.discarded,
                "target": self.target,
                "teleop": self.teleop_name,
                "scripted_done": bool(self._teleop and self._teleop.motion_done),
                "error": self.error,
                "log": self.log[-8:],
            }

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)


@dataclasses.dataclass
class Trial:
    config_index: int
    row: dict[str, Any] | None = None
    redone: list[dict[str, Any]] = dataclasses.field(default_factory=list)


class EvalController:
    """The Evaluate page: the fixed trials of ``eval`` one at a time, set up, run (sim: scored by the
    simulation) or entered by the operator, redone with a kept reason, and reported as ``eval`` reports."""

    def __init__(
        self, checkpoint: Path, task: str, out: Path, cfg, frames: FrameBuffer, make_robot=None, realtime=True
    ):
        from traj2action.eval.evaluate import EvalConfig, task_metric, trial_indices

        self.checkpoint, self.task, self.out, self.frames = Path(checkpoint), task, Path(out), frames
        self.cfg: EvalConfig = cfg
        self.metric = task_metric(task)
        self.trials = {k: Trial(k) for k in trial_indices(cfg)}
        self.make_robot, self.realtime = make_robot, realtime
        self.current: int | None = None
        self.running = False
        self.error: str | None = None
        self._policy = None
        self._robot = None
        self._lock = threading.Lock()
        # Every robot call runs on this one thread (a simulator's renderer is bound to the thread).
        self._robot_thread = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="console-eval"
        )
        self._t0 = time.monotonic()

    def _load(self) -> None:
        from traj2action.eval.evaluate import check_trained_for, load_policy, make_sim_robot
        from traj2action.serve.policy import InferenceConfig, ModelPolicy
        from traj2action.sim import get_task
        from traj2action.train import checkpoint as ck

        if self._policy is not None:
            return
        path = ck.resolve_checkpoint(self.checkpoint)
        check_trained_for(self.task, ck.load_data_summary(path).get("tasks"), str(path))
        policy = load_policy(path)
        hz = self.cfg.control_hz or policy.cfg.control_hz
        self.cfg = dataclasses.replace(
            self.cfg,
            control_hz=hz,
            max_steps=self.cfg.max_steps or round(get_task(self.task).max_seconds * hz),
        )
        self.checkpoint = path
        self._variant = policy.cfg.variant
        robot = (self.make_robot or make_sim_robot)(self.task, policy.cfg.vision.image_size, hz)
        self._robot = PreviewRobot(robot, self.frames)
        self._robot.connect()
        self._policy = ModelPolicy(policy, InferenceConfig())

    def setup(self, k: int) -> None:
        """Put configuration ``k`` on the table (in simulation: reset to it) and show it."""
        from traj2action.eval.evaluate import sim_reset_options

        if k not in self.trials:
            raise ValueError(f"configuration {k} is not one of this protocol's trials")
        with self._lock:
            if self.running:
                raise RuntimeError("a trial is running")

        def work() -> None:
            self._load()
            self._robot.reset(**sim_reset_options(k, self.cfg.start, self.cfg.split))
            self._robot.observe(render=True)

        self._robot_thread.submit(work).result()
        self.current = k

    def start(self) -> None:
        """Run the set-up trial in the worker thread (the loop of ``eval``; the frames go to the page)."""
        with self._lock:
            if self.current is None:
                raise RuntimeError("set up a configuration first")
            if self.running:
                raise RuntimeError("a trial is running")
            if self.trials[self.current].row is not None:
                raise RuntimeError(f"trial {self.current} has a result; redo it (with a reason) first")
            self.running, self.error = True, None
        self._robot_thread.submit(self._run_trial, self.current)

    def _run_trial(self, k: int) -> None:
        from traj2action.robot.control_loop import LoopConfig, run_episode

        try:
            import torch

            torch.manual_seed(self.cfg.seed + k)
            loop = LoopConfig(
                execute_steps=self.cfg.execute_steps,
                max_steps=self.cfg.max_steps,
                control_hz=self.cfg.control_hz,
                realtime=self.realtime,
                mode=self.cfg.mode,
            )
            t0 = time.monotonic()
            record = run_episode(_RenderEveryStep(self._robot), self._policy, loop)
            row = {"config_index": k, **record.summary(), "wall_s": time.monotonic() - t0}
            with self._lock:
                self.trials[k].row = row
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
        finally:
            self.running = False

    def enter(self, k: int, success: bool, waypoints: int | None = None) -> None:
        """The operator's score of trial ``k`` (a real robot, where nothing scores it)."""
        with self._lock:
            trial = self.trials[k]
            if trial.row is not None:
                raise RuntimeError(f"trial {k} has a result; redo it (with a reason) first")
            trial.row = {"config_index": k, "success": bool(success), "waypoints": waypoints, "entered": True}

    def redo(self, k: int, reason: str) -> None:
        if not reason.strip():
            raise ValueError("a redo needs a reason (it is kept in the report)")
        with self._lock:
            trial = self.trials[k]
            if trial.row is None:
                raise RuntimeError(f"trial {k} has no result to redo")
            trial.redone.append({"reason": reason.strip(), "previous": trial.row})
            trial.row = None

    def rows(self) -> list[dict[str, Any]]:
        return [t.row for t in self.trials.values() if t.row is not None]

    def state(self) -> dict[str, Any]:
        from traj2action.eval.evaluate import summary_of

        rows = self.rows()
        return {
            "checkpoint": str(self.checkpoint),
            "task": self.task,
            "split": self.cfg.split,
            "metric": self.metric,
            "current": self.current,
            "running": self.running,
            "error": self.error,
            "done": len(rows),
            "trials": [
                {"config_index": t.config_index, "row": t.row, "redone": t.redone}
                for t in self.trials.values()
            ],
            "summary": summary_of(rows, self.metric) if rows else None,
        }

    def finish(self) -> Path:
        """Write ``report.json`` in ``eval``'s format (plus every redo and its reason)."""
        from traj2action.eval.evaluate import build_report
        from traj2action.eval.report import REPORT, write_json

        rows = self.rows()
        if not rows:
            raise RuntimeError("no trial has a result yet")
        self.out.mkdir(parents=True, exist_ok=True)
        report = build_report(
            self.checkpoint,
            self.task,
            getattr(self, "_variant", None),
            self.cfg,
            rows,
            self.metric,
            time.monotonic() - self._t0,
        )
        report["redone"] = [
            {"config_index": t.config_index, **r} for t in self.trials.values() for r in t.redone
        ]
        report["source"] = "console"
        write_json(self.out / REPORT, report)
        return self.out / REPORT

    def close(self) -> None:
        if self._robot is not None:
            self._robot_thread.submit(self._robot.disconnect)
        self._robot_thread.shutdown(wait=True, cancel_futures=True)


class _RenderEveryStep:
    """The evaluation robot rendering on every step (the live view), not only at chunk boundaries."""

    def __init__(self, robot):
        self._robot = robot

    def send_action(self, action):
        out = self._robot.send_action(action)
        self._robot.observe(render=True)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)
