"""THE control loop (docs/deployment.md), shared by evaluation, deployment and the policy-server client.

observe -> predict a chunk -> execute its first ``execute_steps`` actions at ``control_hz`` (motion
commands are asynchronous in the backends; the gripper goes through hysteresis) -> repeat until the
episode is done, stopped, unsafe, or ``max_steps`` actions were sent. In simulation ``realtime=False``
drops the wall-clock pacing and the robot renders only when a new chunk is predicted.

Execution modes (``LoopConfig.mode``; docs/deployment.md):

- ``sync``: the robot holds still while the policy thinks (the paper's Algorithm 2).
- ``async``: after ``execute_steps`` actions of a chunk the next inference starts and the current chunk
  keeps running while it does; the new chunk takes over at the step where it arrives (the ``d`` steps of
  inference delay are skipped), so the robot never idles while the current chunk has actions left.
- ``rtc``: ``async``, and the new chunk is sampled guided to agree with the current one over their overlap,
  exactly on the ``d`` actions already committed (real-time chunking, ``model.rtc``); the observation
  carries the previous chunk as ``C.RTC_ACTION_PREFIX`` / ``C.RTC_TRAJECTORY_PREFIX`` and the delay
  as ``C.RTC_DELAY``, which a policy that does not know them ignores.
- ``temporal-ensemble`` (ACT's, Zhao et al. 2023; a baseline): a new chunk is requested as soon as the last
  one arrives, and every command is the weighted mean of what all chunks that cover the step predicted for
  it, weight ``exp(-ensemble_decay * i)`` for the i-th oldest (the oldest counts most); while the policy
  thinks the robot executes the ensemble of the chunks it has. ``execute_steps`` is not used.

Without pacing (simulation), ``inference_delay_steps`` simulates the delay: the world advances that many
control periods while the policy thinks, and the policy sees the observation from when it started.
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


MODES = ("sync", "async", "rtc", "temporal-ensemble")


@frozen
class LoopConfig:
    control_hz: float = 30.0
    execute_steps: int = 10  # actions executed from each chunk before the next inference starts
    mode: str = "sync"  # sync, async, rtc or temporal-ensemble (module doc)
    ensemble_decay: float = 0.01  # temporal-ensemble: weight exp(-decay * i) of the i-th oldest chunk (ACT's)
    # Simulated inference delay in control periods (realtime=False only; paced loops measure the real one).
    inference_delay_steps: int = 0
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

    def jumps(self) -> tuple[float | None, float | None]:
        """Largest change of the sent translation (m per step) between consecutive steps at a seam (the
        source changes: another chunk, or holding still while the policy thinks, or back) and within one
        chunk; None where there is none. The start of the episode (from rest into the first chunk) is no
        seam."""
        chunk = [s["chunk"] for s in self.steps]
        first = next((i for i, c in enumerate(chunk) if c is not None), len(chunk))
        if len(self.sent) - first < 2:
            return None, None
        delta = np.linalg.norm(np.diff(self.sent[first:, :3], axis=0), axis=1)
        pairs = list(zip(delta, chunk[first:], chunk[first + 1 :], strict=False))
        seam = [d for d, a, b in pairs if a != b]
        within = [d for d, a, b in pairs if a is not None and a == b]
        return (float(max(seam)) if seam else None), (float(max(within)) if within else None)

    def idle_after_start(self) -> int:
        """Steps held still after the first action was executed (the first inference always waits)."""
        holds = [bool(s["hold"]) for s in self.steps]
        return sum(holds[holds.index(False) :]) if False in holds else len(holds)

    def summary(self) -> dict[str, Any]:
        """JSON-ready digest for logs and reports."""
        latencies = [c.latency_s for c in self.chunks]
        seam, within = self.jumps()
        return {
            "hold_steps_after_start": self.idle_after_start(),
            "seam_jump_m": seam,
            "within_chunk_jump_m": within,
            "stop_reason": self.stop_reason,
            "success": self.success,
            "waypoints": self.info.get("waypoints"),
            "object": self.info.get("object"),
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
        self.safety = getattr(robot, "safety", None) or SafetyConfig()  # checks the policy's own commands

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
            action = check_action(commanded, self.safety, policy_command=True)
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
        first_wait = cfg.policy_timeout_s if cfg.policy_timeout_s is not None else cfg.policy_giveup_s
        return self._await(obs, first_wait, self._hold)[0]

    def _hold(self, _period: int) -> None:
        self.send(self.hold_action(), hold=True, chunk=None)

    def _await(
        self, obs: dict[str, Any], first_wait: float | None, each_period: Callable[[int], None]
    ) -> tuple[Mapping[str, Any], int]:
        """Run the policy on ``obs`` in the worker thread; after ``first_wait`` s, call ``each_period(n)``
        (which sends one paced command) until it answers. Returns the answer and the periods waited; past
        ``policy_giveup_s`` the episode ends with ``policy_timeout``, a raising policy with ``policy_error``."""
        if self.pool is None:
            self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        future = self.pool.submit(self.policy_fn, obs)
        start, n, giveup = time.monotonic(), 0, self.cfg.policy_giveup_s
        try:
            done = concurrent.futures.wait([future], timeout=first_wait).done if first_wait else future.done()
            while not done:
                if giveup is not None and time.monotonic() - start >= giveup:
                    future.cancel()
                    raise _Stop(POLICY_TIMEOUT, f"policy gave no answer within {giveup} s")
                each_period(n)
                n += 1
                done = future.done()
            return future.result(), n
        except _Stop:
            raise
        except Exception as e:
            raise _Stop(POLICY_ERROR, f"{type(e).__name__}: {e}") from e

    def run(self) -> None:
        """Runs until a `_Stop` is raised (the only way out)."""
        obs = self.observe(render=True)
        self.states.append(np.asarray(obs[C.STATE], dtype=np.float64))
        self.next_tick = time.monotonic()
        if self.cfg.mode == "sync":
            self._run_sync(obs)
        if self.cfg.mode == "temporal-ensemble":
            self._run_ensembled(obs)
        self._run_overlapped(obs)

    def _new_chunk(self, out: Mapping[str, Any], state: np.ndarray, t0: float) -> tuple[int, np.ndarray]:
        action, traj = _check_chunk(out)
        self.chunks.append(Chunk(len(self.sent), state, action, traj, time.monotonic() - t0))
        return len(self.chunks) - 1, action

    def _run_sync(self, obs: dict[str, Any]) -> None:
        while True:
            if self.stop.is_set():
                raise _Stop(STOPPED)
            if len(self.sent) >= self.cfg.max_steps:
                raise _Stop(MAX_STEPS)
            t0, state = time.monotonic(), self.states[-1]
            out = self.predict(obs)
            for _ in range(self.cfg.inference_delay_steps if not self.cfg.realtime else 0):
                self.send(self.hold_action(), hold=True, chunk=None)  # the robot waits while it thinks
            index, action = self._new_chunk(out, state, t0)
            self.next_tick = max(self.next_tick, time.monotonic())
            for a in action[: self.cfg.execute_steps]:
                self.send(a, hold=False, chunk=index)
            obs = self.observe(render=True)

    def _run_overlapped(self, obs: dict[str, Any]) -> None:
        """async / rtc: inference of the next chunk overlaps the execution of the current one."""
        s = self.cfg.execute_steps
        index, action, k = None, np.zeros((0, C.ACTION_DIM)), 0
        while True:
            if self.stop.is_set():
                raise _Stop(STOPPED)
            if len(self.sent) >= self.cfg.max_steps:
                raise _Stop(MAX_STEPS)
            while k < min(s, len(action)):
                self.send(action[k], hold=False, chunk=index)
                k += 1
            if index is not None:
                obs = self.observe(render=True)
            running = action[k:]  # what the current chunk still holds: executed while the policy thinks
            if self.cfg.mode == "rtc" and index is not None:
                # Guided over what the current chunk would still have executed: the committed steps and
                # the rest of one execution horizon (its plan further out is stale, and slows the new one).
                delay = self._expected_delay()
                prefix = running[: max(s, delay)]
                obs = {**obs, C.RTC_ACTION_PREFIX: prefix, C.RTC_DELAY: min(delay, len(prefix))}
                if self.chunks[index].trajectory is not None:
                    obs[C.RTC_TRAJECTORY_PREFIX] = self.chunks[index].trajectory[k : k + len(prefix)]
            t0, state = time.monotonic(), self.states[-1]
            out, d = self._predict_while(obs, running, index)
            index, action = self._new_chunk(out, state, t0)
            # The new chunk starts where the robot is: past the steps the running chunk executed while it
            # was computed (none for the first chunk, whose inference the robot waited for).
            k = min(d, len(running), len(action))

    def _run_ensembled(self, obs: dict[str, Any]) -> None:
        """temporal-ensemble: one inference after another, each step's command averaged over the chunks."""
        while True:
            if self.stop.is_set():
                raise _Stop(STOPPED)
            if len(self.sent) >= self.cfg.max_steps:
                raise _Stop(MAX_STEPS)
            t0, state, step = time.monotonic(), self.states[-1], len(self.sent)

            def send_ensembled(_n: int) -> None:
                t = len(self.sent)
                a, newest = ensemble_action(self.chunks, t, self.cfg.ensemble_decay)
                if a is None:
                    self._hold(_n)
                else:
                    self.send(a, hold=False, chunk=newest)

            if self.cfg.realtime:
                out, d = self._await(obs, None, send_ensembled)
            else:
                out, d = self.predict(obs), self.cfg.inference_delay_steps
                for n in range(d):
                    send_ensembled(n)
            action, traj = _check_chunk(out)
            self.chunks.append(Chunk(step, state, action, traj, time.monotonic() - t0))
            if d == 0:
                send_ensembled(0)  # the chunk answered within the period: its first step runs now
            obs = self.observe(render=True)

    def _expected_delay(self) -> int:
        """Control periods the next inference will take: the simulated delay, or the last measured one."""
        if not self.cfg.realtime:
            return self.cfg.inference_delay_steps
        last = self.chunks[-1].latency_s if self.chunks else 0.0
        return int(np.ceil(last / self.period))

    def _predict_while(
        self, obs: dict[str, Any], running: np.ndarray, index: int | None
    ) -> tuple[Mapping[str, Any], int]:
        """The policy's answer for ``obs`` and the control periods it took, during which ``running``'s
        actions were sent one per period (holding still once they ran out)."""

        def send_next(n: int) -> None:
            if n < len(running):
                self.send(running[n], hold=False, chunk=index)
            else:
                self._hold(n)

        if not self.cfg.realtime:
            out = self.predict(obs)
            for n in range(self.cfg.inference_delay_steps):
                send_next(n)
            return out, self.cfg.inference_delay_steps
        return self._await(obs, None, send_next)  # paced: one action per control period

    def finish(self, reason: str) -> None:
        """Leave the robot still after an abnormal stop (best effort: it may be the robot that failed)."""
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
        if reason in _HOLD_AFTER:
            with contextlib.suppress(RobotError, SafetyStop, CameraError):
                self.robot.send_action(self.hold_action())


def ensemble_action(chunks: list[Chunk], t: int, decay: float) -> tuple[np.ndarray | None, int | None]:
    """ACT's temporal ensemble at loop step ``t``: the weighted mean (7,) of what every chunk that covers
    ``t`` predicted for it (chunk ``c`` predicts step ``c.step + j`` as ``c.action[j]``), weight
    ``exp(-decay * i)`` for the i-th oldest; and the newest contributing chunk's index. (None, None) if no
    chunk covers ``t``."""
    covering = [(i, c.action[t - c.step]) for i, c in enumerate(chunks) if 0 <= t - c.step < len(c.action)]
    if not covering:
        return None, None
    w = np.exp(-decay * np.arange(len(covering)))
    a = np.stack([a for _, a in covering])  # (n, 7), oldest first
    return (w[:, None] * a).sum(0) / w.sum(), covering[-1][0]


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
    if cfg.mode not in MODES or cfg.inference_delay_steps < 0 or not cfg.ensemble_decay >= 0:
        raise ValueError(
            f"mode must be one of {MODES}, inference_delay_steps and ensemble_decay >= 0, got {cfg}"
        )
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
