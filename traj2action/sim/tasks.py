"""The paper's four tasks (docs/simulation.md): objects, seeded configurations, plans and metrics.

A task knows its objects (free bodies that move, mocap bodies that stay where a configuration puts them),
how to sample a configuration, its 50 fixed evaluation configurations, the pick-and-place steps a
demonstrator performs, and its predicates. Predicates read the simulation through :class:`SimView`
(implemented by the environment), so they work the same for the Panda and for the hand.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from traj2action.config import frozen
from traj2action.constants import NUM_EVAL_CONFIGS
from traj2action.constants import TASKS as TASK_IDS
from traj2action.geometry import quat_swing

EVAL_SEED = 20250417  # the 50 evaluation configurations of every task derive from this and the task id
# Two fixed sets of 50 per task: "eval" (the reported numbers) and "val" (held out for choosing scales and
# settings; never report on it, never tune on "eval").
SPLITS = ("eval", "val")


def _split_rng(split: str, task_id: int) -> np.random.Generator:
    if split not in SPLITS:
        raise ValueError(f"unknown configuration split {split!r}; splits: {', '.join(SPLITS)}")
    return np.random.default_rng([EVAL_SEED, task_id] + ([1] if split == "val" else []))


TRAYS = ("yellow", "blue")
ROUND_SHAPES = ("sphere", "axis")  # Task.round_bodies


@frozen
class EpisodeConfig:
    """One episode's layout: (body, x, y, yaw) per object, plus PTT's target tray and distractor flag."""

    task: str
    index: int  # 0..49 for evaluation configurations, -1 for a sampled one
    poses: tuple[tuple[str, float, float, float], ...]
    tray: str | None = None
    distractor: bool = False


@dataclass(frozen=True)
class Pick:
    """One pick-and-place step of a demonstration.

    ``grasp_offset`` is the grasp point relative to the object origin (world frame); ``target`` names the
    body to put the object on or in (None: lift and hold), ``place_dz`` the object-origin height above the
    target origin at which it is released.

    ``human_grasp`` is where a human takes hold instead: a gripper must straddle the object at its grasp
    point, a hand grips it wherever it meets it. Each demonstration moves the hand's pinch point from the
    grasp point by a horizontal distance drawn from the first range (m), in a random direction, and by a
    height drawn from the second (m).
    """

    obj: str
    grasp_offset: tuple[float, float, float]
    target: str | None
    place_dz: float = 0.0
    free_yaw: bool = False  # the object is round: turn the hand to keep its long side clear of neighbours
    human_grasp: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))


class SimView(Protocol):
    """What predicates may ask of a running simulation."""

    def body_pos(self, name: str) -> np.ndarray: ...
    def body_quat(self, name: str) -> np.ndarray: ...
    def rest_z(self, name: str) -> float: ...
    def in_contact(self, a: str, b: str) -> bool: ...
    def touching(self, name: str) -> bool: ...
    def holding(self, name: str) -> bool: ...


def _c(rgba: tuple[float, ...]) -> str:
    return " ".join(str(v) for v in rgba)


def _free_body(name: str, geoms: str) -> str:
    return f'<body name="{name}" pos="0 0 -1"><freejoint name="{name}_joint"/>{geoms}</body>'


def _pose(name: str, xy, yaw: float) -> tuple[str, float, float, float]:
    return (name, float(xy[0]), float(xy[1]), float(yaw))


def _scatter(rng: np.random.Generator, n: int, box, min_dist: float, avoid=()) -> list[np.ndarray]:
    """n points uniform in box ((x0, x1), (y0, y1)) at least min_dist apart (and from ``avoid``)."""
    (x0, x1), (y0, y1) = box
    for _ in range(10_000):
        pts = [np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]) for _ in range(n)]
        allp = list(avoid) + pts
        if all(np.linalg.norm(a - b) >= min_dist for i, a in enumerate(allp) for b in allp[i + 1 :]):
            return pts
    raise RuntimeError(f"cannot place {n} objects {min_dist} m apart in {box}")


class Task(abc.ABC):
    """Base class; subclasses fill in objects, sampling, plan and success."""

    name: str = ""
    free_bodies: ClassVar[dict[str, float]] = {}  # name -> z of the body origin when resting on the table
    fixed_bodies: tuple[str, ...] = ()  # mocap bodies
    # Bodies round in shape (ROUND_SHAPES): "sphere" or "axis" (round about their own z axis). The
    # environment state reports of their orientation only what one can observe (``observed_quat``).
    round_bodies: ClassVar[dict[str, str]] = {}
    max_seconds: float = 15.0
    num_waypoints: int = 0

    @abc.abstractmethod
    def text(self, cfg: EpisodeConfig) -> str:
        """The language instruction."""

    @abc.abstractmethod
    def objects_xml(self) -> str:
        """MJCF bodies of the task's objects."""

    @abc.abstractmethod
    def sample(self, rng: np.random.Generator, **kwargs) -> EpisodeConfig:
        """A random configuration."""

    @abc.abstractmethod
    def plan(self, cfg: EpisodeConfig) -> tuple[Pick, ...]:
        """The demonstrator's pick-and-place steps."""

    def eval_configs(self, split: str = "eval") -> list[EpisodeConfig]:
        rng = _split_rng(split, TASK_IDS.index(self.name))
        return [_with_index(self.sample(rng), i) for i in range(NUM_EVAL_CONFIGS)]

    @property
    def bodies(self) -> tuple[str, ...]:
        """Bodies whose poses make ``observation.environment_state``, in order."""
        return (*self.free_bodies, *self.fixed_bodies)

    def observed_quat(self, name: str, quat: np.ndarray) -> np.ndarray:
        """(4,) xyzw: the orientation of body ``name`` as the environment state reports it.

        A sphere's orientation cannot be seen and a round body's turn about its axis cannot either (its
        tilt can); both are drawn at random for every layout, so, reported, they are a key by which a state
        policy trained on a few demonstrations tells its training layouts apart, and a tomato that turns a
        few degrees in the gripper, which no demonstration shows, sends it off its plan (docs/results.md,
        fifteenth session). A sphere reports the identity, a round body its tilt (``quat_swing``).
        """
        shape = self.round_bodies.get(name)
        if shape is None:
            return np.asarray(quat, dtype=np.float64)
        if shape == "sphere":
            return np.array([0.0, 0.0, 0.0, 1.0])
        return quat_swing(quat)

    def waypoints(self, view: SimView, cfg: EpisodeConfig, reached: int) -> int:
        """Waypoints reached so far: the next predicate only counts once every earlier one has fired."""
        preds = self.waypoint_predicates(cfg)
        while reached < len(preds) and preds[reached](view):
            reached += 1
        return reached

    def waypoint_predicates(self, cfg: EpisodeConfig) -> list:
        return []

    def success(self, view: SimView, cfg: EpisodeConfig, reached: int) -> bool:
        return reached == self.num_waypoints

    def failed(self, view: SimView, cfg: EpisodeConfig) -> bool:
        """An unrecoverable outcome that ends the episode early (e.g. the wrong tray)."""
        return False


def _with_index(cfg: EpisodeConfig, index: int) -> EpisodeConfig:
    return EpisodeConfig(
        task=cfg.task, index=index, poses=cfg.poses, tray=cfg.tray, distractor=cfg.distractor
    )


def _lifted(view: SimView, name: str, height: float) -> bool:
    return float(view.body_pos(name)[2] - view.rest_z(name)) > height


def _grasped(view: SimView, name: str) -> bool:
    return view.holding(name) and _lifted(view, name, 0.01)


# The hand's endpoint is the midpoint of the thumb and index tips. Fingers in opposition on a round object
# of radius R, their contacts at 120-180 degrees apart around it, put it R cos(angle / 2) <= R / 2 from the
# axis: at most 1.4 cm for the 2.8 cm bottle and tomato (human data 7; 6 put it on the surface, 2-3 cm
# out, as if both fingertips touched one point).
OPPOSED_PINCH = 0.014


# -- PWB -------------------------------------------------------------------------------------------------
class PickWaterBottle(Task):
    name = "pwb"
    free_bodies: ClassVar[dict[str, float]] = {"bottle": 0.0}
    round_bodies: ClassVar[dict[str, str]] = {"bottle": "axis"}
    max_seconds = 12.0
    lift_height = 0.1

    def text(self, cfg):
        return "pick up the water bottle"

    def objects_xml(self):
        return _free_body(
            "bottle",
            '<geom type="cylinder" size="0.028 0.075" pos="0 0 0.075" density="800" rgba="0.45 0.7 0.95 1"'
            ' friction="1 0.01 0.001"/>'
            '<geom type="cylinder" size="0.0285 0.025" pos="0 0 0.07" rgba="0.95 0.95 0.95 1" contype="0"'
            ' conaffinity="0" mass="0"/>'
            '<geom type="cylinder" size="0.013 0.006" pos="0 0 0.155" rgba="0.1 0.3 0.8 1" mass="0.005"/>',
        )

    def sample(self, rng, **kwargs):
        (p,) = _scatter(rng, 1, ((0.4, 0.6), (-0.2, 0.2)), 0.0)
        return EpisodeConfig(
            task=self.name, index=-1, poses=(_pose("bottle", p, rng.uniform(-np.pi, np.pi)),)
        )

    def plan(self, cfg):
        # A hand grips the bottle (radius 2.8 cm) anywhere on its upper body, thumb against fingers: the
        # endpoint, the midpoint of thumb and index tips, lies inside the bottle (``OPPOSED_PINCH``).
        return (Pick("bottle", (0.0, 0.0, 0.125), None, human_grasp=((0.0, OPPOSED_PINCH), (-0.06, 0.0))),)

    def success(self, view, cfg, reached):
        return _grasped(view, "bottle") and _lifted(view, "bottle", self.lift_height)


# -- PTT -------------------------------------------------------------------------------------------------
TRAY_HALF = (0.075, 0.065)  # inner half extents of a tray, m
TRAY_RGBA = {"yellow": (0.95, 0.8, 0.1, 1), "blue": (0.15, 0.35, 0.85, 1)}
DISTRACTOR_PARK = (-0.6, 0.9)  # where the distractor waits when unused: behind the robot, out of every view


def _tray_xml(color: str) -> str:
    hx, hy = TRAY_HALF
    w, h = 0.005, 0.018
    rgba = _c(TRAY_RGBA[color])
    walls = [
        (0, hy + w, hx + 2 * w, w),
        (0, -hy - w, hx + 2 * w, w),
        (hx + w, 0, w, hy),
        (-hx - w, 0, w, hy),
    ]
    geoms = f'<geom type="box" size="{hx + 2 * w} {hy + 2 * w} 0.004" pos="0 0 0.004" rgba="{rgba}"/>'
    geoms += "".join(
        f'<geom type="box" size="{sx} {sy} {h}" pos="{x} {y} {h}" rgba="{rgba}"/>' for x, y, sx, sy in walls
    )
    return f'<body name="tray_{color}" mocap="true" pos="0 0 -1">{geoms}</body>'


class PickTomatoTray(Task):
    name = "ptt"
    free_bodies: ClassVar[dict[str, float]] = {"tomato": 0.028, "apple": 0.03}
    round_bodies: ClassVar[dict[str, str]] = {"tomato": "sphere", "apple": "sphere"}
    fixed_bodies = ("tray_yellow", "tray_blue")
    max_seconds = 15.0
    num_triplets = 24

    def text(self, cfg):
        return f"pick up the tomato and put it in the {cfg.tray} tray"

    def objects_xml(self):
        tomato = _free_body(
            "tomato",
            '<geom type="sphere" size="0.028" density="600" rgba="0.85 0.12 0.08 1" friction="1.2 0.01 0.001"/>'
            '<geom type="cylinder" size="0.008 0.004" pos="0 0 0.028" rgba="0.2 0.55 0.15 1" contype="0"'
            ' conaffinity="0" mass="0"/>',
        )
        apple = _free_body(
            "apple",
            '<geom type="sphere" size="0.03" density="600" rgba="0.45 0.8 0.2 1" friction="1 0.01 0.001"/>',
        )
        return tomato + apple + _tray_xml("yellow") + _tray_xml("blue")

    def _triplet(self, rng, distractor: bool):
        yellow, blue = _scatter(rng, 2, ((0.42, 0.64), (-0.28, 0.28)), 0.24)
        avoid = [yellow, blue]
        (tomato,) = _scatter(rng, 1, ((0.36, 0.62), (-0.25, 0.25)), 0.17, avoid=avoid)
        poses = [
            _pose("tomato", tomato, rng.uniform(-np.pi, np.pi)),
            _pose("tray_yellow", yellow, rng.uniform(-0.3, 0.3)),
            _pose("tray_blue", blue, rng.uniform(-0.3, 0.3)),
        ]
        if distractor:
            (apple,) = _scatter(rng, 1, ((0.36, 0.62), (-0.25, 0.25)), 0.15, avoid=[*avoid, tomato])
            poses.append(_pose("apple", apple, 0.0))
        else:
            poses.append(_pose("apple", DISTRACTOR_PARK, 0.0))
        return tuple(poses)

    def sample(self, rng, tray: str | None = None, distractor_prob: float = 0.1, **kwargs):
        if tray is not None and tray not in TRAYS:
            raise ValueError(f"unknown tray {tray!r}; trays: {', '.join(TRAYS)}")
        distractor = bool(rng.uniform() < distractor_prob)
        poses = self._triplet(rng, distractor)
        target = tray or TRAYS[int(rng.integers(2))]
        return EpisodeConfig(task=self.name, index=-1, poses=poses, tray=target, distractor=distractor)

    def eval_configs(self, split: str = "eval"):
        """24 position triplets x both prompts, then one triplet with a distractor, x both prompts."""
        rng = _split_rng(split, TASK_IDS.index(self.name))
        triplets = [self._triplet(rng, False) for _ in range(self.num_triplets)] + [self._triplet(rng, True)]
        out = []
        for t, poses in enumerate(triplets):
            for tray in TRAYS:
                out.append(
                    EpisodeConfig(task=self.name, index=len(out), poses=poses, tray=tray, distractor=t == 24)
                )
        return out

    def plan(self, cfg):
        # Thumb and index pinch the tomato (radius 2.8 cm) from opposite sides (``OPPOSED_PINCH``).
        side = ((0.0, OPPOSED_PINCH), (-0.01, 0.01))
        return (Pick("tomato", (0.0, 0.0, 0.0), f"tray_{cfg.tray}", place_dz=0.075, human_grasp=side),)

    def _in_tray(self, view, color: str) -> bool:
        rel = view.body_pos("tomato") - view.body_pos(f"tray_{color}")
        *_, z, w = view.body_quat(f"tray_{color}")
        yaw = 2 * np.arctan2(z, w)  # trays only turn about z
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]
        return abs(lx) < TRAY_HALF[0] and abs(ly) < TRAY_HALF[1] and rel[2] < 0.06

    def success(self, view, cfg, reached):
        return self._in_tray(view, cfg.tray) and not view.holding("tomato")

    def failed(self, view, cfg):
        other = TRAYS[1 - TRAYS.index(cfg.tray)]
        return self._in_tray(view, other) and not view.holding("tomato")


# -- SRP -------------------------------------------------------------------------------------------------
RING_RADIUS = 0.04  # to the corners of the octagon through the capsule axes
RING_SEGMENTS = 8
RING_TUBE = 0.009  # capsule radius: the ring is 18 mm tall
PILLAR_TOP = 0.14


def _ring_xml(name: str, rgba) -> str:
    """An octagonal ring of capsules: few, cheap contacts (a ring of boxes costs ~4 per segment)."""
    corners = [
        (RING_RADIUS * np.cos(a), RING_RADIUS * np.sin(a))
        for a in 2 * np.pi * (np.arange(RING_SEGMENTS) + 0.5) / RING_SEGMENTS
    ]
    geoms = "".join(
        f'<geom type="capsule" size="{RING_TUBE}" fromto="{x0:.5f} {y0:.5f} {RING_TUBE} {x1:.5f} {y1:.5f} {RING_TUBE}"'
        f' rgba="{_c(rgba)}" density="500" friction="1.2 0.01 0.001"/>'
        for (x0, y0), (x1, y1) in zip(corners, corners[1:] + corners[:1], strict=True)
    )
    return _free_body(name, geoms)


class StackRingsPillar(Task):
    name = "srp"
    free_bodies: ClassVar[dict[str, float]] = {"ring_yellow": 0.0, "ring_red": 0.0}
    fixed_bodies = ("pillar",)
    # An octagon's turn shows only modulo 45 degrees, and the demonstrator grasps every ring alike.
    round_bodies: ClassVar[dict[str, str]] = {"ring_yellow": "axis", "ring_red": "axis", "pillar": "axis"}
    max_seconds = 30.0
    num_waypoints = 8

    def text(self, cfg):
        return "stack the yellow and red rings on the pillar"

    def objects_xml(self):
        pillar = (
            '<body name="pillar" mocap="true" pos="0 0 -1">'
            '<geom type="cylinder" size="0.05 0.005" pos="0 0 0.005" rgba="0.35 0.25 0.18 1"/>'
            f'<geom type="cylinder" size="0.012 {PILLAR_TOP / 2 - 0.0025}" pos="0 0 {PILLAR_TOP / 2 + 0.0025}"'
            ' rgba="0.55 0.42 0.3 1"/></body>'
        )
        return (
            pillar
            + _ring_xml("ring_yellow", (0.95, 0.8, 0.1, 1))
            + _ring_xml("ring_red", (0.85, 0.15, 0.1, 1))
        )

    def sample(self, rng, **kwargs):
        pillar, yellow, red = _scatter(rng, 3, ((0.4, 0.62), (-0.24, 0.24)), 0.14)
        return EpisodeConfig(
            task=self.name,
            index=-1,
            poses=(
                _pose("pillar", pillar, 0.0),
                _pose("ring_yellow", yellow, rng.uniform(-np.pi, np.pi)),
                _pose("ring_red", red, rng.uniform(-np.pi, np.pi)),
            ),
        )

    def plan(self, cfg):
        grasp = (-RING_RADIUS, 0.0, 0.03)
        rim = ((0.0, 0.01), (-0.01, 0.0))  # fingers pinch the tube near where the gripper would
        return (
            Pick("ring_yellow", grasp, "pillar", 0.17, human_grasp=rim),
            Pick("ring_red", grasp, "pillar", 0.17, human_grasp=rim),
        )

    def _placed(self, view, ring: str) -> bool:
        rel = view.body_pos(ring) - view.body_pos("pillar")
        return np.hypot(rel[0], rel[1]) < 0.025 and rel[2] < PILLAR_TOP - 0.04 and not view.holding(ring)

    def waypoint_predicates(self, cfg):
        def steps(ring, targets):
            return [
                lambda v: v.touching(ring),
                lambda v: _grasped(v, ring),
                lambda v: any(v.in_contact(ring, t) for t in targets),
                lambda v: self._placed(v, ring),
            ]

        return steps("ring_yellow", ("pillar",)) + steps("ring_red", ("pillar", "ring_yellow"))


# -- SPC -------------------------------------------------------------------------------------------------
CUP_HEIGHT = 0.07
CUPS = {"cup_a": (0.95, 0.95, 0.92, 1), "cup_b": (0.55, 0.75, 0.95, 1), "cup_c": (0.95, 0.6, 0.55, 1)}


class StackPaperCups(Task):
    name = "spc"
    free_bodies: ClassVar[dict[str, float]] = dict.fromkeys(CUPS, 0.0)
    round_bodies: ClassVar[dict[str, str]] = dict.fromkeys(CUPS, "axis")
    max_seconds = 30.0
    num_waypoints = 8

    def text(self, cfg):
        return "stack the paper cups"

    def objects_xml(self):
        return "".join(
            _free_body(
                name,
                f'<geom type="cylinder" size="0.03 {CUP_HEIGHT / 2}" pos="0 0 {CUP_HEIGHT / 2}" rgba="{_c(rgba)}"'
                ' density="300" friction="1.2 0.01 0.001"/>'
                f'<geom type="cylinder" size="0.025 0.0008" pos="0 0 {CUP_HEIGHT}" rgba="0.3 0.3 0.3 1"'
                ' contype="0" conaffinity="0" mass="0"/>',  # the opening, drawn just above the top face
            )
            for name, rgba in CUPS.items()
        )

    def sample(self, rng, **kwargs):
        pts = _scatter(rng, 3, ((0.4, 0.62), (-0.24, 0.24)), 0.12)
        return EpisodeConfig(
            task=self.name,
            index=-1,
            poses=tuple(_pose(n, p, rng.uniform(-np.pi, np.pi)) for n, p in zip(CUPS, pts, strict=True)),
        )

    def plan(self, cfg):
        grasp = (0.0, 0.0, CUP_HEIGHT - 0.028)
        wall = ((0.015, 0.03), (-0.02, 0.0))  # a hand grips a cup (radius 3 cm) by its wall
        return (
            Pick("cup_b", grasp, "cup_a", CUP_HEIGHT + 0.012, free_yaw=True, human_grasp=wall),
            Pick("cup_c", grasp, "cup_b", CUP_HEIGHT + 0.012, free_yaw=True, human_grasp=wall),
        )

    def _placed(self, view, cup: str, base: str) -> bool:
        rel = view.body_pos(cup) - view.body_pos(base)
        return np.hypot(rel[0], rel[1]) < 0.02 and abs(rel[2] - CUP_HEIGHT) < 0.012 and not view.holding(cup)

    def waypoint_predicates(self, cfg):
        def steps(cup, base):
            return [
                lambda v: v.touching(cup),
                lambda v: _grasped(v, cup),
                lambda v: v.in_contact(cup, base),
                lambda v: self._placed(v, cup, base),
            ]

        return steps("cup_b", "cup_a") + steps("cup_c", "cup_b")

    def success(self, view, cfg, reached):
        return reached == self.num_waypoints and self._placed(view, "cup_b", "cup_a")


_TASKS: dict[str, Task] = {
    t.name: t for t in (PickWaterBottle(), PickTomatoTray(), StackRingsPillar(), StackPaperCups())
}


def get_task(name: str) -> Task:
    """The task called ``name``; an unknown name raises ValueError listing the tasks."""
    key = str(name).lower()
    if key not in _TASKS:
        raise ValueError(f"unknown task {name!r}; tasks: {', '.join(TASK_IDS)}")
    return _TASKS[key]


def eval_configs(task: str, split: str = "eval") -> list[EpisodeConfig]:
    """The 50 fixed configurations of a task's ``split`` (seeded; identical on every machine)."""
    return get_task(task).eval_configs(split)
