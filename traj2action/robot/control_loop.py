"""THE control loop (DESIGN.md section 7), shared by evaluation, deployment and the policy-server client.

observe -> predict a chunk -> execute its first ``execute_steps`` actions at ``control_hz`` (motion
commands are asynchronous in the backends; the gripper goes through hysteresis) -> repeat until the
episode is done, stopped, unsafe, or ``max_steps`` actions were sent. In simulation ``realtime=False``
drops the wall-clock pacing and the robot renders only when a new chunk is predicted.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np

from traj2action import constants as C
from traj2action.config import frozen

from .gripper import GripperHysteresis
from .interfaces import CameraError, Robot, RobotError
from .safety import SafetyConfig, SafetyStop, check_action

PolicyFn = Callable[[dict[str, Any]], Mapping[str, Any]]

# Why an episode ended.
SUCCESS = "success"
TERMINATED = "terminated"
TRUNCATED = "truncated"
MAX_STEPS = "max_steps"
STOPPED = "stopped"
UNSAFE_ACTION = "unsafe_action"
POLICY_TIMEOUT = "policy_timeout"
POLICY_ERROR = "policy_error"
ROBOT_ERROR = "robot_error"
CAMERA_ERROR = "camera_error"
_HOLD_AFTER = (STOPPED, UNSAFE_ACTION, POLICY_TIMEOUT, POLICY_ERROR, CAMERA_ERROR)


@frozen
class LoopConfig:
    control_hz: float = 30.0
    execute_steps: int = 10  # actions executed open-loop from each predicted chunk
    max_steps: int = 600  # actions sent (hold steps included) before the episode is cut
    realtime: bool = True  # pace at control_hz; False for simulation (steps as fast as it can)
    # Realtime only (simulated time simply waits for the policy): past policy_timeout_s the robot holds
    # still while the policy thinks; past policy_giveup_s the episode ends with policy_timeout.
    policy_timeout_s: float | None = 1.0
    policy_giveup_s: float | None = 10.0
    stop_on_success: bool = True
    gripper_closed: bool = False  # initial hysteresis state


@dataclasses.dataclass
class Chunk:
    """One prediction: at loop step ``step``, from ``state`` (8,)."""

    step: int
    state: np.ndarray  # (8,)
    action: np.ndarray  # (H, 7) as predicted (before hysteresis and safety)
    trajectory: np.ndarray | None  # (H, 3) predicted endpoint plan, None for the baseline
    latency_s: float


@dataclasses.dataclass
class EpisodeRecord:
    """What happened in one episode. ``ee_path[0]`` is the start; ``ee_path[i + 1]`` follows ``sent[i]``."""

    stop_reason: str
    states: np.ndarray  # (N + 1, 8)
    sent: np.ndarray  # (N, 7) actions actually sent (hysteresis + safety applied)
    commanded: np.ndarray  # (N, 7) actions as the policy gave them (zeros for hold steps)
    chunks: list[Chunk]
    steps: list[dict[str, Any]]  # per sent action: chunk index, hold, limits hit, robot info
    info: dict[str, Any]  # the robot's last info (success, waypoints, ...)
    error: str | None
    duration_s: float

    @property
    def ee_path(self) -> np.ndarray:
        """(N + 1, 3) executed end-effector positions."""
        return self.states[:, :3]

    @property
    def success(self) -> bool:
        return bool(self.info.get("success", False))

    def summary(self) -> dict[str, Any]:
        """JSON-ready digest for logs and reports."""
        latencies = [c.latency_s for c in self.chunks]
        return {
            "stop_reason": self.stop_reason,
            "success": self.success,
            "waypoints": self.info.get("waypoints"),
            "steps": len(self.sent),
            "hold_steps": sum(bool(s["hold"]) for s in self.steps),
            "chunks": len(self.chunks),
            "median_latency_s": float(np.median(latencies)) if latencies else None,
            "duration_s": self.duration_s,
            "error": self.error,
        }


class _Stop(Exception):
    def __init__(self, reason: str, error: str | None = None):
        super().__init__(reason)
        self.reason, self.error = reason, error


def _check_chunk(out: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """Policy output -> ((H, 7) actions, (H, 3) trajectory or None); malformed output is a policy error."""
    if not isinstance(out, Mapping) or C.ACTION not in out:
        raise _Stop(POLICY_ERROR, f"policy output needs an {C.ACTION!r} key, got {type(out).__name__}")
    action = _numeric(out[C.ACTION], C.ACTION)
    if action.ndim == 3 and action.shape[0] == 1:
        action = action[0]
    if action.ndim != 2 or action.shape[1] != C.ACTION_DIM or action.shape[0] == 0:
        raise _Stop(POLICY_ERROR, f"policy action chunk must be (H, {C.ACTION_DIM}), got {action.shape}")
    traj = out.get(C.TRAJECTORY)
    if traj is not None:
        traj = _numeric(traj, C.TRAJECTORY)
        traj = traj[0] if traj.ndim == 3 and traj.shape[0] == 1 else traj
        if traj.ndim != 2 or traj.shape[1] != 3:
            raise _Stop(POLICY_ERROR, f"policy trajectory chunk must be (H, 3), got {traj.shape}")
    return action, traj


def _numeric(value: Any, key: str) -> np.ndarray:
    """A float64 array of the policy's ``key``; ragged or non-numeric output is a policy error, not a crash."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _Stop(POLICY_ERROR, f"policy {key!r} is not a numeric array: {e}") from None


class _Episode:
    """State of one run of the loop; the public entry point is :func:`run_episode`."""

    def __init__(
        self,
        robot: Robot,
        policy_fn: PolicyFn,
        cfg: LoopConfig,
        task: str | None,
        stop: threading.Event | None,
    ):
        self.robot, self.policy_fn, self.cfg, self.task = robot, policy_fn, cfg, task
        self.stop = stop or threading.Event()
        self.gripper = GripperHysteresis(closed=cfg.gripper_closed)
        self.period = 1.0 / cfg.control_hz
        self.states: list[np.ndarray] = []
        self.sent: list[np.ndarray] = []
        self.commanded: list[np.ndarray] = []
        self.chunks: list[Chunk] = []
        self.steps: list[dict[str, Any]] = []
        self.next_tick = time.monotonic()
        self.pool: concurrent.futures.ThreadPoolExecutor | None = None

    # -- robot IO, with errors turned into stop reasons
    def observe(self, render: bool) -> dict[str, Any]:
        try:
            obs = dict(self.robot.observe(render=render))
        except CameraError as e:
            raise _Stop(CAMERA_ERROR, str(e)) from e
        except RobotError as e:
            raise _Stop(ROBOT_ERROR, str(e)) from e
        if self.task is not None:
            obs[C.TASK] = self.task
        return obs

    def wait_tick(self) -> None:
        if self.stop.is_set():
            raise _Stop(STOPPED)
        if not self.cfg.realtime:
            return
        delay = self.next_tick - time.monotonic()
        if delay > 0 and self.stop.wait(delay):
            raise _Stop(STOPPED)
        self.next_tick = max(self.next_tick + self.period, time.monotonic() - self.period)

    def send(self, commanded: np.ndarray, hold: bool, chunk: int | None) -> None:
        if len(self.sent) >= self.cfg.max_steps:
            raise _Stop(MAX_STEPS)
        self.wait_tick()
        try:
            # The policy's own command is checked (shape, finite, step sizes, gripper within
            # max_gripper_command) before the hysteresis turns any number into +-1: 50 is unsafe, not "close".
            safety = getattr(self.robot, "safety", None) or SafetyConfig()
            action = check_action(commanded, safety, policy_command=True)
            action[6] = self.gripper(action[6])
            sent = np.asarray(self.robot.send_action(action), dtype=np.float64)
        except SafetyStop as e:
            raise _Stop(UNSAFE_ACTION, str(e)) from e
        except RobotError as e:
            raise _Stop(ROBOT_ERROR, str(e)) from e
        state = np.asarray(self.observe(render=False)[C.STATE], dtype=np.float64)
        info = dict(self.robot.info)
        self.sent.append(sent)
        self.commanded.append(np.asarray(commanded, dtype=np.float64))
        self.states.append(state)
        self.steps.append({"chunk": chunk, "hold": hold, "clipped": not np.allclose(sent, action), **info})
        if self.cfg.stop_on_success and info.get("success"):
            raise _Stop(SUCCESS)
        if info.get("terminated"):
            raise _Stop(TERMINATED)
        if info.get("truncated"):
            raise _Stop(TRUNCATED)

    def hold_action(self) -> np.ndarray:
        return np.array([0, 0, 0, 0, 0, 0, self.gripper.value], dtype=np.float64)

    # -- prediction, with the hold-still fallback when the policy is slow
    def predict(self, obs: dict[str, Any]) -> Mapping[str, Any]:
        cfg = self.cfg
        if not cfg.realtime or (cfg.policy_timeout_s is None and cfg.policy_giveup_s is None):
            try:
                return self.policy_fn(obs)
            except Exception as e:
                raise _Stop(POLICY_ERROR, f"{type(e).__name__}: {e}") from e
        if self.pool is None:
            self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        future = self.pool.submit(self.policy_fn, obs)
        start = time.monotonic()
        first_wait = cfg.policy_timeout_s if cfg.policy_timeout_s is not None else cfg.policy_giveup_s
        try:
            done = concurrent.futures.wait([future], timeout=first_wait).done
            while not done:
                if cfg.policy_giveup_s is not None and time.monotonic() - start >= cfg.policy_giveup_s:
                    future.cancel()
                    raise _Stop(POLICY_TIMEOUT, f"policy gave no answer within {cfg.policy_giveup_s} s")
                self.send(self.hold_action(), hold=True, chunk=None)
                done = concurrent.futures.wait([future], timeout=0).done
            return future.result()
        except _Stop:
            raise
        except Exception as e:
            raise _Stop(POLICY_ERROR, f"{type(e).__name__}: {e}") from e

    def run(self) -> None:
        """Runs until a `_Stop` is raised (the only way out)."""
        obs = self.observe(render=True)
        self.states.append(np.asarray(obs[C.STATE], dtype=np.float64))
        self.next_tick = time.monotonic()
        while True:
            if self.stop.is_set():
                raise _Stop(STOPPED)
            if len(self.sent) >= self.cfg.max_steps:
                raise _Stop(MAX_STEPS)
            t0 = time.monotonic()
            out = self.predict(obs)
            action, traj = _check_chunk(out)
            index = len(self.chunks)
            self.chunks.append(Chunk(len(self.sent), self.states[-1], action, traj, time.monotonic() - t0))
            self.next_tick = max(self.next_tick, time.monotonic())
            for a in action[: self.cfg.execute_steps]:
                self.send(a, hold=False, chunk=index)
            obs = self.observe(render=True)

    def finish(self, reason: str) -> None:
        """Leave the robot still after an abnormal stop (best effort: it may be the robot that failed)."""
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
        if reason in _HOLD_AFTER:
            with contextlib.suppress(RobotError, SafetyStop, CameraError):
                self.robot.send_action(self.hold_action())


def run_episode(
    robot: Robot,
    policy_fn: PolicyFn,
    config: LoopConfig | None = None,
    *,
    task: str | None = None,
    stop: threading.Event | None = None,
    **overrides: Any,
) -> EpisodeRecord:
    """Run one episode on an already reset robot and return its record.

    ``policy_fn(raw_obs) -> {"action": (H, 7), "trajectory": (H, 3) optional}`` gets the robot's raw
    observation plus ``task`` (when given). ``overrides`` replace fields of ``config`` (a
    :class:`LoopConfig`), e.g. ``run_episode(robot, fn, execute_steps=5, realtime=False)``.
    Setting ``stop`` (e.g. from :func:`stop_on_sigint` or a stop key) ends the episode cleanly.
    """
    cfg = dataclasses.replace(config or LoopConfig(), **overrides)
    if cfg.execute_steps < 1 or cfg.max_steps < 1 or cfg.control_hz <= 0:
        raise ValueError(f"execute_steps, max_steps and control_hz must be positive, got {cfg}")
    episode = _Episode(robot, policy_fn, cfg, task, stop)
    start = time.monotonic()
    try:
        episode.run()
    except _Stop as s:
        reason, error = s.reason, s.error
    except BaseException:
        episode.finish(STOPPED)
        raise
    episode.finish(reason)
    empty = np.zeros((0, C.ACTION_DIM))
    states = np.stack(episode.states) if episode.states else np.zeros((0, C.STATE_DIM))
    return EpisodeRecord(
        stop_reason=reason,
        states=states,
        sent=np.stack(episode.sent) if episode.sent else empty,
        commanded=np.stack(episode.commanded) if episode.commanded else empty,
        chunks=episode.chunks,
        steps=episode.steps,
        info=dict(robot.info),
        error=error,
        duration_s=time.monotonic() - start,
    )


@contextlib.contextmanager
def stop_on_sigint(event: threading.Event | None = None) -> Iterator[threading.Event]:
    """Within the block, the first Ctrl-C sets the returned event (the loop ends cleanly after the current
    step); a second one raises ``KeyboardInterrupt`` as usual. Main thread only."""
    event = event or threading.Event()

    def handler(signum, frame):
        if event.is_set():
            raise KeyboardInterrupt
        event.set()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield event
    finally:
        signal.signal(signal.SIGINT, previous)
