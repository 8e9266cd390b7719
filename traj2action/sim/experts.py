"""Scripted demonstrators: a SpaceMouse-like robot operator and a faster, more varied human hand.

Both follow a task's pick-and-place plan (:class:`traj2action.sim.tasks.Pick`) as a sequence of
Cartesian goals and emit what a teleoperator emits: a bounded, low-pass-filtered velocity with
Ornstein-Uhlenbeck operator noise, and a binary grasp button (+1 close, -1 open). The human profile moves
about 3x faster, routes every transfer through a random via point, so its paths vary, and takes hold of
each object where a hand grips it (``Pick.human_grasp``), not where a gripper must. The ``direct`` human
reach (``HUMAN_REACHES``) also reaches for each object in one arc, as people do, where a gripper (and the
``hover`` reach) must stop above it and descend: a hand's motion that is not the robot's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from traj2action.config import frozen
from traj2action.geometry import axis_angle_to_quat, quat_conjugate, quat_multiply, quat_to_axis_angle
from traj2action.sim.env import HAND_DOWN_QUAT, SimEnv
from traj2action.sim.panda import DOWN_QUAT
from traj2action.sim.tasks import Pick

RETREAT_HEIGHT = 0.08  # m, straight up after releasing an object
YAW_TOLERANCE = 0.1  # rad: a move is done only once the hand is turned as wanted
OVER_GRASP = 0.01  # m: an endpoint this close (horizontally) to the grasp point is over it (resume)


LIFT_HEIGHT = 0.18  # m, how high a pick-only task (PWB) lifts its object above the grasp point


def _up(h: float) -> np.ndarray:
    return np.array([0.0, 0.0, h])


@frozen
class ExpertProfile:
    """How an operator moves: speeds in m/s and rad/s, times in s, distances in m."""

    max_speed: float  # per axis
    gain: float  # 1/s, proportional velocity towards the goal
    smoothing: float  # per-step low-pass coefficient of the commanded velocity (0 = none)
    noise: float  # m/s, std of the OU operator noise (fades near the goal)
    max_rot_speed: float = 1.0
    via_offset: float = 0.0  # m, max lateral/vertical offset of a random via point on each move
    hover: float = 0.08  # approach height above a grasp point
    clearance: float = 0.05  # extra height of a carried object above its release height while moving
    grip_wait: float = 0.4  # time to wait after pressing the grasp button
    tolerance: float = 0.006  # m, goal reached
    free_grasp: bool = False  # take hold where a hand grips (Pick.human_grasp), not at the grasp point
    direct_reach: bool = False  # reach for the grasp point in one arc (no hover, no vertical descent)


ROBOT_PROFILE = ExpertProfile(max_speed=0.16, gain=3.5, smoothing=0.8, noise=0.015)
HUMAN_PROFILE = ExpertProfile(
    max_speed=0.5,
    gain=9.0,
    smoothing=0.55,
    noise=0.03,
    max_rot_speed=2.5,
    via_offset=0.08,
    grip_wait=0.15,
    free_grasp=True,
)
# How a simulated human reaches for an object: "hover" as the robot does (above it, then down; the human
# data of sim_version 7), "direct" in one arc through a raised via point.
HUMAN_REACHES = {"hover": HUMAN_PROFILE, "direct": replace(HUMAN_PROFILE, direct_reach=True)}


@dataclass
class _Goal:
    """One phase: where the endpoint (or the carried object) should go and the button state."""

    kind: str  # "approach"/"move" (endpoint goal), "lift"/"carry" (object goal), "retreat" (up), "wait"
    grip: float
    point: np.ndarray | None = None
    obj: str | None = None
    seconds: float = 0.0
    via: bool = False
    pick: Pick | None = None  # set on a pick's first phase: where the hand's yaw is chosen


class ScriptedExpert:
    """Drives one episode of ``env`` through the task's plan; call :meth:`act` once per control step."""

    def __init__(self, env: SimEnv, profile: ExpertProfile, rng: np.random.Generator):
        self.env, self.p, self.rng = env, profile, rng
        self.dt = 1.0 / env.control_hz
        self.nominal_quat = DOWN_QUAT if env.embodiment == "robot" else HAND_DOWN_QUAT
        self.target_quat = self.nominal_quat
        self.goals = [g for pick in env.task.plan(env.config) for g in self._phases(pick)]
        self.k = 0
        self.velocity = np.zeros(3)
        self.noise = np.zeros(3)
        self.timer = 0.0
        self.via_point: np.ndarray | None = None
        self._anchor = np.zeros(3)
        self.grip = -1.0

    @property
    def done(self) -> bool:
        return self.k >= len(self.goals)

    def _phases(self, pick: Pick) -> list[_Goal]:
        """Approach, descend, grasp, lift; then carry above the target, lower, release and retreat."""
        p, env = self.p, self.env
        obj = pick.obj
        offset = np.asarray(pick.grasp_offset) + (self._hand_hold(pick) if p.free_grasp else 0.0)

        # Goals are read live: objects move while the demonstrator works.
        def grasp() -> np.ndarray:
            return env.body_pos(obj) + offset

        def hover() -> np.ndarray:
            return grasp() + _up(p.hover)

        def lift() -> np.ndarray:  # straight up from where the hand holds it
            return grasp() * [1, 1, 0] + _up(offset[2] + LIFT_HEIGHT)

        def release() -> np.ndarray:
            return env.body_pos(pick.target) + _up(pick.place_dz)

        def above() -> np.ndarray:
            return release() + _up(p.clearance)

        reach = (
            [_Goal("approach", -1.0, point=grasp, via=True, pick=pick)]
            if p.direct_reach
            else [_Goal("approach", -1.0, point=hover, via=True, pick=pick), _Goal("move", -1.0, point=grasp)]
        )
        phases = [*reach, _Goal("wait", 1.0, seconds=p.grip_wait)]
        if pick.target is None:
            return [*phases, _Goal("move", 1.0, point=lift), _Goal("wait", 1.0, seconds=0.5)]
        return [
            *phases,
            _Goal("lift", 1.0, obj=obj, point=above),
            _Goal("carry", 1.0, obj=obj, point=above, via=True),
            _Goal("carry", 1.0, obj=obj, point=release),
            _Goal("wait", -1.0, seconds=p.grip_wait),
            _Goal("retreat", -1.0),
        ]

    def resume(self, holding: bool) -> None:
        """Start where the scene shows the operator to be, in a one-pick plan: past the grasp when the
        gripper holds the object (``holding``, as the env measured it at its last step), at the descent when
        the endpoint is already over the grasp point and below the hover height, else at the approach."""
        if self.k or self.timer:
            raise RuntimeError("resume() sets the first phase of a fresh expert")
        picks = [g.pick for g in self.goals if g.pick is not None]
        if len(picks) != 1:
            raise ValueError(f"resume() needs a one-pick plan; {self.env.task.name}'s has {len(picks)} picks")
        if holding:
            self.k = next(i for i, g in enumerate(self.goals) if g.kind == "wait" and g.grip > 0) + 1
        elif not self.p.direct_reach:
            hover, grasp = self.goals[0].point(), self.goals[1].point()
            pos = self._endpoint()
            over = np.linalg.norm(pos[:2] - grasp[:2]) < OVER_GRASP
            self.k = int(over and pos[2] < hover[2] + self.p.tolerance)
        self.target_quat = self._pick_quat(picks[0])  # what the skipped approach would have turned to

    def _hand_hold(self, pick: Pick) -> np.ndarray:
        """(3,) this demonstration's offset of the pinch point from the grasp point (``Pick.human_grasp``)."""
        (r_lo, r_hi), (z_lo, z_hi) = pick.human_grasp
        r, angle = self.rng.uniform(r_lo, r_hi), self.rng.uniform(-np.pi, np.pi)
        return np.array([r * np.cos(angle), r * np.sin(angle), self.rng.uniform(z_lo, z_hi)])

    def _endpoint(self) -> np.ndarray:
        return self.env.agent.state()[:3].astype(np.float64)

    def _endpoint_goal(self, goal: _Goal) -> np.ndarray:
        """The endpoint position that realises a goal (carry goals move the held object's origin)."""
        if goal.kind == "retreat":
            return self._anchor
        if goal.kind == "approach" and not self.p.direct_reach:
            # Never lower than where the move started: clear what stands between, then descend.
            target = np.asarray(goal.point(), dtype=np.float64)
            target[2] = max(target[2], self._anchor[2] - RETREAT_HEIGHT)
            return target
        if goal.kind in ("carry", "lift"):
            target = self._endpoint() + goal.point() - self.env.body_pos(goal.obj)
            if goal.kind == "lift":  # straight up first, then across
                target[:2] = self._anchor[:2]
            return target
        return np.asarray(goal.point(), dtype=np.float64)

    def _start_phase(self, goal: _Goal) -> None:
        self.timer = 0.0
        self.via_point = None
        self._anchor = self._endpoint() + _up(RETREAT_HEIGHT)
        if goal.pick is not None:
            self.target_quat = self._pick_quat(goal.pick)
        if goal.via and self.p.via_offset > 0:
            start, end = self._endpoint(), self._endpoint_goal(goal)
            d = end - start
            lateral = np.array([-d[1], d[0], 0.0])
            lateral /= max(np.linalg.norm(lateral), 1e-9)
            off = self.p.via_offset
            self.via_point = (
                0.5 * (start + end) + lateral * self.rng.uniform(-off, off) + [0, 0, self.rng.uniform(0, off)]
            )

    def _pick_quat(self, pick: Pick) -> np.ndarray:
        yaw = self._clear_yaw(pick) if pick.free_yaw else 0.0
        return quat_multiply(axis_angle_to_quat(_up(yaw)), self.nominal_quat)

    def act(self) -> np.ndarray:
        """The (7,) action for this control step."""
        if self.done:
            return np.concatenate([np.zeros(6), [self.grip]])
        goal = self.goals[self.k]
        if self.timer == 0.0:
            self._start_phase(goal)
        self.timer += self.dt
        self.grip = goal.grip
        pos = self._endpoint()
        if goal.kind == "wait":
            target = None
            reached = self.timer >= goal.seconds
        else:
            target = self._endpoint_goal(goal)
            if self.via_point is not None:
                if np.linalg.norm(self.via_point - pos) < 0.04:
                    self.via_point = None
                else:
                    target = self.via_point
            reached = (
                self.via_point is None
                and np.linalg.norm(target - pos) < self.p.tolerance
                and np.linalg.norm(self._rotation_error()) < YAW_TOLERANCE
            )
        v = np.zeros(3) if target is None else self._velocity(target - pos)
        if reached:
            self.k += 1
            self.timer = 0.0
        return np.concatenate([v * self.dt, self._rotation(), [self.grip]])

    def _velocity(self, err: np.ndarray) -> np.ndarray:
        p = self.p
        if p.direct_reach:  # a hand moves along the line to its goal: one speed limit for all axes
            want = p.gain * err * min(1.0, p.max_speed / max(p.gain * float(np.linalg.norm(err)), 1e-9))
        else:  # per-axis limits, as on a SpaceMouse: a long vertical move does not starve lateral corrections
            want = np.clip(p.gain * err, -p.max_speed, p.max_speed)
        self.noise = 0.9 * self.noise + np.sqrt(1 - 0.81) * self.rng.normal(0.0, p.noise, 3)
        fade = min(1.0, np.linalg.norm(err) / 0.05)
        self.velocity = p.smoothing * self.velocity + (1 - p.smoothing) * (want + fade * self.noise)
        return self.velocity

    def _clear_yaw(self, pick: Pick) -> float:
        """Yaw in [-pi/2, pi/2] that puts the finger axis (the hand's long side) across the direction to
        the nearest other object, so the hand does not sweep into it."""
        here = self.env.body_pos(pick.obj)[:2]
        others = [self.env.body_pos(n)[:2] for n in self.env.task.bodies if n != pick.obj]
        if not others:
            return 0.0
        d = min(others, key=lambda o: np.linalg.norm(o - here)) - here
        yaw = np.arctan2(d[1], d[0]) + np.pi / 2  # finger axis is world x at yaw 0
        return float((yaw + np.pi / 2) % np.pi - np.pi / 2)

    def _rotation_error(self) -> np.ndarray:
        q = self.env.agent.state()[3:7].astype(np.float64)
        return quat_to_axis_angle(quat_multiply(self.target_quat, quat_conjugate(q)))

    def _rotation(self) -> np.ndarray:
        w = 3.0 * self._rotation_error()
        n = np.linalg.norm(w)
        if n > self.p.max_rot_speed:
            w *= self.p.max_rot_speed / n
        return w * self.dt


def make_expert(env: SimEnv, rng: np.random.Generator, reach: str = "hover") -> ScriptedExpert:
    """The robot operator for a robot env, the human hand reaching as ``reach`` says for a human env."""
    if reach not in HUMAN_REACHES:
        raise ValueError(f"unknown human reach {reach!r}; known: {sorted(HUMAN_REACHES)}")
    return ScriptedExpert(env, ROBOT_PROFILE if env.embodiment == "robot" else HUMAN_REACHES[reach], rng)
