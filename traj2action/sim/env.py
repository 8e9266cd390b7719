"""Gymnasium-style environments for the four tasks, driven by the Panda or by the kinematic hand.

Physics runs at ``control_hz * substeps``; cameras render only when an observation with images is asked
for (``render=True`` at construction for every step, or ``observe(render=True)`` on demand), which is what
keeps two 96x96 cameras above real time on a CPU.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from traj2action.constants import (
    ACTION_DIM,
    EMBODIMENTS,
    ENVIRONMENT_STATE,
    HAND_KEYPOINTS_3D,
    IMAGE_PREFIX,
    STATE,
    STATE_DIM,
    TRAJECTORY_STATE,
)
from traj2action.geometry import axis_angle_to_quat, quat_multiply, quat_to_matrix
from traj2action.sim.hand_agent import Hand, hand_xml
from traj2action.sim.panda import DOWN_QUAT, FINGER_OPEN, HOME_QPOS, Panda
from traj2action.sim.scene import ALL_CAMERAS, CAMERA_FOVY, STATIC_CAMERAS, build_xml, panda_xml
from traj2action.sim.tasks import EpisodeConfig, get_task

MAX_PHYSICS_DT = 0.002  # s; substeps per control step are chosen so the physics step stays below this
ROBOT_START_BOX = ((0.35, 0.55), (-0.15, 0.15), (0.25, 0.4))  # TCP start positions for sampled episodes
HAND_START_BOX = ((0.3, 0.5), (-0.2, 0.2), (0.25, 0.4))
START_YAW = 0.3  # rad, uniform +- around the nominal orientation
HAND_DOWN_QUAT = np.array([0.0, np.sin(np.pi / 5), 0.0, np.cos(np.pi / 5)])  # fingers forward, pitched down
PINCH_REACH = 0.015  # m: the hand pinches a body whose surface is this close to the endpoint
DEFAULT_CAMERAS = ("left", "ego")


def _validate_action(action) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},) [dpos(3), drot(3), gripper], got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action has non-finite values: {a.tolist()}")
    return a


class SimEnv(gym.Env):
    """One task with one embodiment. See docs/simulation.md for observations, actions and metrics."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        task: str,
        embodiment: str = "robot",
        image_size: int = 96,
        control_hz: float = 30,
        render: bool = True,
        cameras: tuple[str, ...] = DEFAULT_CAMERAS,
        max_seconds: float | None = None,
    ):
        if embodiment not in EMBODIMENTS:
            raise ValueError(f"unknown embodiment {embodiment!r}; embodiments: {', '.join(EMBODIMENTS)}")
        unknown = [c for c in cameras if c not in ALL_CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; cameras: {', '.join(ALL_CAMERAS)}")
        if image_size < 8 or control_hz <= 0:
            raise ValueError(f"need image_size >= 8 and control_hz > 0, got {image_size}, {control_hz}")
        self.task = get_task(task)
        self.embodiment = embodiment
        self.image_size = int(image_size)
        self.control_hz = float(control_hz)
        self.render_images = render
        self.cameras = tuple(cameras)
        self.substeps = math.ceil(1.0 / (self.control_hz * MAX_PHYSICS_DT))
        agent_xml = panda_xml() if embodiment == "robot" else hand_xml()
        self.xml = build_xml(
            self.task.objects_xml(), agent_xml, timestep=1.0 / (self.control_hz * self.substeps)
        )
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.agent = Panda(self.model, self.data) if embodiment == "robot" else Hand(self.model, self.data)
        self.max_steps = round((max_seconds or self.task.max_seconds) * self.control_hz)
        self._body_id = {n: self.model.body(n).id for n in self.task.bodies}
        self._geom_owner = self._geom_owners()
        self._renderer: mujoco.Renderer | None = None
        self._rng = np.random.default_rng()
        self.config: EpisodeConfig | None = None
        self._eval_configs: dict[str, list[EpisodeConfig]] = {}  # fixed configurations by split
        self.observation_space = gym.spaces.Dict(self._space())
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float64)

    # -- construction helpers ------------------------------------------------------------------------
    def _geom_owners(self) -> tuple[list[str], np.ndarray]:
        """Owner names (task bodies, then "finger" for the Panda's fingers) and geom id -> owner index (-1)."""
        names = [*self._body_id, "finger"]
        owner = np.full(self.model.ngeom, -1, dtype=np.int64)
        for i, bid in enumerate(self._body_id.values()):
            owner[self.model.geom_bodyid == bid] = i
        if self.embodiment == "robot":
            owner[list(self.agent.finger_geoms)] = len(names) - 1
        return names, owner

    def _space(self) -> dict:
        s = self.image_size
        space = {f"{IMAGE_PREFIX}{c}": gym.spaces.Box(0, 255, (s, s, 3), np.uint8) for c in self.cameras}
        space[STATE] = gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        space[TRAJECTORY_STATE] = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        space[ENVIRONMENT_STATE] = gym.spaces.Box(-np.inf, np.inf, (self.environment_state_dim,), np.float32)
        return space

    @property
    def environment_state_dim(self) -> int:
        return 7 * len(self.task.bodies)

    @property
    def task_text(self) -> str:
        return self.task.text(self.config) if self.config is not None else ""

    # -- SimView (what task predicates read) ---------------------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self._body_id[name]].copy()

    def body_quat(self, name: str) -> np.ndarray:
        w, x, y, z = self.data.xquat[self._body_id[name]]
        return np.array([x, y, z, w])

    def rest_z(self, name: str) -> float:
        return self.task.free_bodies[name]

    def in_contact(self, a: str, b: str) -> bool:
        return frozenset((a, b)) in self._contacts

    def touching(self, name: str) -> bool:
        if self.embodiment == "robot":
            return frozenset(("finger", name)) in self._contacts
        return self._held_name() == name or self._pinch_distance(name) < PINCH_REACH

    def holding(self, name: str) -> bool:
        if self.embodiment == "robot":
            return self.agent.closed and self._finger_contacts.get(name, 0) == 2
        return self._held_name() == name

    def copy_state(self, other: SimEnv) -> None:
        """Put this env where ``other``'s episode is now: its physics (``mjSTATE_INTEGRATION``), gripper,
        configuration and progress, with a fresh step count, so that a scripted operator can be rolled out
        from there (:mod:`traj2action.sim.oracle`) without touching ``other``. Robot envs of one task."""
        if (other.task.name, other.embodiment) != (
            self.task.name,
            self.embodiment,
        ) or self.embodiment != "robot":
            raise ValueError(
                f"copy_state copies a robot env of the same task: {other.task.name}/{other.embodiment} into "
                f"{self.task.name}/{self.embodiment}"
            )
        if other.config is None:
            raise RuntimeError("call reset() on the env to copy before copy_state()")
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(other.model, spec))
        mujoco.mj_getState(other.model, other.data, state, spec)
        mujoco.mj_setState(self.model, self.data, state, spec)
        mujoco.mj_forward(self.model, self.data)
        self.agent.closed = other.agent.closed
        self.config, self.steps, self.waypoints_reached = other.config, 0, other.waypoints_reached
        self._contacts, self._finger_contacts = set(other._contacts), dict(other._finger_contacts)
        self._trace_start, self._trace = other._trace_start.copy(), dict(other._trace)

    # -- gym API -------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode on ``options["config_index"]`` (0..49, of ``options["split"]``: "eval" or the
        held-out "val" set), ``options["config"]``, or a sampled one.

        Evaluation configurations start the agent at its home pose; sampled ones start it uniformly in a
        Cartesian box (override with ``options["start"] = "home" | "random"``). ``options["tray"]``
        restricts PTT's sampled target tray.
        """
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        if "config" in options:
            cfg = options["config"]
        elif options.get("config_index") is not None:
            k = int(options["config_index"])
            split = options.get("split", "eval")
            if split not in self._eval_configs:
                self._eval_configs[split] = self.task.eval_configs(split)
            configs = self._eval_configs[split]
            if not 0 <= k < len(configs):
                raise ValueError(f"config_index must be in 0..{len(configs) - 1}, got {k}")
            cfg = configs[k]
        else:
            cfg = self.task.sample(self._rng, tray=options.get("tray"))
        if cfg.task != self.task.name:
            raise ValueError(f"config is for task {cfg.task!r}, env is {self.task.name!r}")
        self.config = cfg
        start = options.get("start", "home" if cfg.index >= 0 else "random")
        if start not in ("home", "random"):
            raise ValueError(f"options['start'] must be 'home' or 'random', got {start!r}")
        mujoco.mj_resetData(self.model, self.data)
        self._place_objects(cfg)
        self._place_agent(start == "random")
        mujoco.mj_forward(self.model, self.data)
        self._settle()
        self.steps, self.waypoints_reached = 0, 0
        self._contacts, self._finger_contacts = set(), {}
        first = self.task.plan(cfg)[0].obj
        self._trace_start = self.body_pos(first)
        sphere = self.task.round_bodies.get(first) == "sphere"  # rolls: a tilt is no sign of toppling
        self._trace = {
            "name": first,
            "held": False,
            "shift_m": 0.0,
            "lift_m": 0.0,
            "tilt_deg": None if sphere else 0.0,
        }
        return self.observe(self.render_images), self._info(success=False, failed=False)

    def step(self, action):
        a = _validate_action(action)
        if self.config is None:
            raise RuntimeError("call reset() before step()")
        dt = 1.0 / self.control_hz
        self._contacts, self._finger_contacts = set(), {}
        if self.embodiment == "robot":
            self.agent.apply(a, dt)
            for _ in range(self.substeps):
                self.agent.servo(self.model.opt.timestep)
                mujoco.mj_step(self.model, self.data)
                self._collect_contacts()
            mujoco.mj_kinematics(self.model, self.data)  # observe the pose the last step reached
        else:
            self._step_hand(a, dt)
        self.steps += 1
        self._update_trace()
        self.waypoints_reached = self.task.waypoints(self, self.config, self.waypoints_reached)
        success = bool(self.task.success(self, self.config, self.waypoints_reached))
        failed = bool(self.task.failed(self, self.config))
        truncated = self.steps >= self.max_steps and not (success or failed)
        obs = self.observe(self.render_images)
        return obs, float(success), success or failed, truncated, self._info(success, failed)

    def observe(self, render: bool = True, cameras: tuple[str, ...] | None = None) -> dict:
        """Current observation; images only when ``render`` (for ``cameras``, default the env's)."""
        state = self.agent.state()
        obs = {
            STATE: state,
            TRAJECTORY_STATE: state[:3].copy(),
            ENVIRONMENT_STATE: self.environment_state(state[:3]),
        }
        if self.embodiment == "human":
            obs[HAND_KEYPOINTS_3D] = self.agent.keypoints().astype(np.float32)
        if render:
            for cam in cameras or self.cameras:
                obs[f"{IMAGE_PREFIX}{cam}"] = self.render_camera(cam)
        return obs

    def environment_state(self, endpoint: np.ndarray) -> np.ndarray:
        """(7 * bodies,) [pos (3) relative to ``endpoint`` (3,), the agent's, quat xyzw (4)] per task body, in
        ``task.bodies`` order. Relative positions are what a state policy must act on; with absolute ones
        the from-scratch PWB baseline scored 0/50, with relative ones 15/20 (docs/results.md). A round
        body's quaternion is only what can be observed of it (``Task.observed_quat``)."""
        endpoint = np.asarray(endpoint, np.float64)
        return np.concatenate(
            [
                np.concatenate([self.body_pos(n) - endpoint, self.task.observed_quat(n, self.body_quat(n))])
                for n in self.task.bodies
            ]
        ).astype(np.float32)

    def render_camera(self, camera: str, size: int | None = None) -> np.ndarray:
        """(S, S, 3) uint8 image of one camera."""
        if camera not in ALL_CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; cameras: {', '.join(ALL_CAMERAS)}")
        s = size or self.image_size
        if self._renderer is None or self._renderer.height != s:
            if self._renderer is not None:
                self._renderer.close()
            self._renderer = mujoco.Renderer(self.model, s, s)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def camera_parameters(self) -> dict:
        """Intrinsics and OpenCV-convention extrinsics of the static cameras (see docs/simulation.md)."""
        f = 0.5 * self.image_size / math.tan(math.radians(CAMERA_FOVY) / 2)
        c = 0.5 * (self.image_size - 1)  # pixel centres at integers
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        out = {}
        for cam in STATIC_CAMERAS:
            cid = self.model.camera(cam).id
            rot = self.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
            world_from_cam = np.eye(4)
            world_from_cam[:3, :3], world_from_cam[:3, 3] = rot, self.data.cam_xpos[cid]
            out[cam] = {
                "width": self.image_size,
                "height": self.image_size,
                "K": [[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]],
                "world_from_camera": world_from_cam.tolist(),
            }
        return out

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- internals -----------------------------------------------------------------------------------
    def _update_trace(self) -> None:
        """What has happened to the first object the task picks, so far this episode: held at any step,
        and the largest horizontal shift from its start, lift above its rest height and tilt (None for a
        sphere, which rolls; why a trial failed: ``eval.metrics.failure_kind``)."""
        t, name = self._trace, self._trace["name"]
        pos = self.body_pos(name)
        up = quat_to_matrix(self.body_quat(name))[2, 2]  # the body z axis's world z component
        t["held"] = t["held"] or self.holding(name)
        t["shift_m"] = max(t["shift_m"], round(float(np.linalg.norm(pos[:2] - self._trace_start[:2])), 4))
        t["lift_m"] = max(t["lift_m"], round(float(pos[2] - self.rest_z(name)), 4))
        if t["tilt_deg"] is not None:
            t["tilt_deg"] = max(t["tilt_deg"], round(math.degrees(math.acos(np.clip(up, -1.0, 1.0))), 4))

    def _info(self, success: bool, failed: bool) -> dict:
        return {
            "object": dict(self._trace),
            "success": success,
            "failed": failed,
            "waypoints": self.waypoints_reached,
            "num_waypoints": self.task.num_waypoints,
            "task": self.task_text,
            "task_id": self.task.name,
            "config_index": self.config.index,
            "step": self.steps,
        }

    def _place_objects(self, cfg: EpisodeConfig) -> None:
        placed = set()
        for name, x, y, yaw in cfg.poses:
            wxyz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            body = self.model.body(name)
            if name in self.task.fixed_bodies:
                self.data.mocap_pos[body.mocapid[0]] = (x, y, 0.0)
                self.data.mocap_quat[body.mocapid[0]] = wxyz
            else:
                adr = self.model.jnt_qposadr[body.jntadr[0]]
                z = self.task.free_bodies[name] + 0.001  # let it settle onto the table
                self.data.qpos[adr : adr + 7] = (x, y, z, *wxyz)
            placed.add(name)
        missing = set(self.task.bodies) - placed
        if missing:
            raise ValueError(f"config for {cfg.task!r} does not place {sorted(missing)}")

    def _start_pose(self, box, nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([self._rng.uniform(lo, hi) for lo, hi in box])
        yaw = self._rng.uniform(-START_YAW, START_YAW)
        return pos, quat_multiply(axis_angle_to_quat(np.array([0.0, 0.0, yaw])), nominal)

    def _place_agent(self, random_start: bool) -> None:
        if self.embodiment == "robot":
            self.agent.set_gripper(False)
            self.data.qpos[self.agent.finger_qpos] = FINGER_OPEN
            if random_start:
                self.agent.solve_ik(*self._start_pose(ROBOT_START_BOX, DOWN_QUAT))
            else:
                self.data.qpos[self.agent.qpos_idx] = HOME_QPOS
            self.agent.hold()
        else:
            self.agent.closed, self.agent.aperture = False, 1.0
            self.agent.release()
            if random_start:
                pos, quat = self._start_pose(HAND_START_BOX, HAND_DOWN_QUAT)
            else:
                pos, quat = np.array([0.4, 0.0, 0.35]), HAND_DOWN_QUAT
            self.agent.set_pose(pos, quat)

    def _settle(self, seconds: float = 0.1) -> None:
        """Let objects come to rest on the table before the first observation."""
        for _ in range(round(seconds / self.model.opt.timestep)):
            mujoco.mj_step(self.model, self.data)

    def _collect_contacts(self) -> None:
        """Accumulate the task-body contact pairs of this substep (and finger counts per body)."""
        geoms = self.data.contact.geom  # (ncon, 2)
        if len(geoms) == 0:
            return
        names, owner = self._geom_owner
        own = owner[geoms]
        keep = (own >= 0).all(axis=1) & (own[:, 0] != own[:, 1])
        finger = len(names) - 1
        fingers: dict[str, set[int]] = {}
        for (a, b), (ga, gb) in zip(own[keep], geoms[keep], strict=True):
            self._contacts.add(frozenset((names[a], names[b])))
            if finger in (a, b):
                obj, g = (names[b], ga) if a == finger else (names[a], gb)
                fingers.setdefault(obj, set()).add(int(self.model.geom_bodyid[g]))
        for obj, bodies in fingers.items():
            self._finger_contacts[obj] = max(self._finger_contacts.get(obj, 0), len(bodies))

    # -- the hand --------------------------------------------------------------------------------------
    def _held_name(self) -> str | None:
        if self.agent.attached is None:
            return None
        adr = self.agent.attached[0]
        for name in self.task.free_bodies:
            if self.model.jnt_qposadr[self.model.body(name).jntadr[0]] == adr:
                return name
        return None

    def _pinch_distance(self, name: str) -> float:
        """Distance from the endpoint to the surface of a body's nearest geom (negative inside)."""
        point = self.agent.pos
        best = np.inf
        for g in np.flatnonzero(self.model.geom_bodyid == self._body_id[name]):
            if self.model.geom_contype[g] == 0:
                continue
            best = min(best, _point_geom_distance(self.model, self.data, int(g), point))
        return best

    def _step_hand(self, a: np.ndarray, dt: float) -> None:
        hand = self.agent
        was_closed = hand.closed
        start_pos, start_quat = hand.pos.copy(), hand.quat.copy()
        target_pos, target_quat = hand.command(a)
        if hand.closed and not was_closed:
            near = [(self._pinch_distance(n), n) for n in self.task.free_bodies]
            dist, name = min(near)
            if dist < PINCH_REACH:
                body = self.model.body(name)
                hand.set_pose(start_pos, start_quat)
                hand.attach(
                    int(self.model.jnt_qposadr[body.jntadr[0]]), int(self.model.jnt_dofadr[body.jntadr[0]])
                )
        elif not hand.closed and was_closed:
            hand.release()
        hand.advance_aperture(dt)
        for k in range(1, self.substeps + 1):
            s = k / self.substeps
            q = (1 - s) * start_quat + s * (
                target_quat if np.dot(start_quat, target_quat) >= 0 else -target_quat
            )
            hand.set_pose((1 - s) * start_pos + s * target_pos, q, bones=k == self.substeps)
            mujoco.mj_step(self.model, self.data)
            hand.zero_attached_velocity()
            self._collect_contacts()


def _point_geom_distance(model: mujoco.MjModel, data: mujoco.MjData, g: int, point: np.ndarray) -> float:
    """Signed distance from a world point to a box, sphere or cylinder geom (conservative elsewhere)."""
    local = data.geom_xmat[g].reshape(3, 3).T @ (point - data.geom_xpos[g])
    size = model.geom_size[g]
    kind = model.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(np.linalg.norm(local) - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        radial = np.hypot(local[0], local[1]) - size[0]
        axial = abs(local[2]) - size[1]
        return float(np.hypot(max(radial, 0), max(axial, 0)) + min(max(radial, axial), 0))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        q = np.abs(local) - size[:3]
        return float(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0))
    return float(np.linalg.norm(local) - model.geom_rbound[g])


def make_env(
    task: str,
    embodiment: str = "robot",
    image_size: int = 96,
    control_hz: float = 30,
    render: bool = True,
    **kwargs,
) -> SimEnv:
    """The environment for one of ``TASKS`` ("pwb", "ptt", "srp", "spc"); unknown names raise ValueError."""
    return SimEnv(
        task, embodiment=embodiment, image_size=image_size, control_hz=control_hz, render=render, **kwargs
    )
