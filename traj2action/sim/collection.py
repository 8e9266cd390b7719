"""Record scripted demonstrations into a dataset of one embodiment (docs/data.md).

Robot episodes store the left and wrist cameras, the state, the endpoint, the object poses and the action
``a_t = (pose_delta(EE_t, EE_{t+1}), gripper command_t)``. Human episodes store the left and hand ("ego")
cameras, the endpoint, the object poses relative to it (the robot's layout), the 21 3D keypoints, the top / side_left / side_right views, and the keypoints
projected into every static camera; ``meta/cameras.json`` holds those cameras' intrinsics and extrinsics.
Failed attempts are discarded and counted.

Recovery demonstrations (``push``): a scripted demonstrator never leaves its own path, so a policy that
drifts a few centimetres off it meets states no demonstration shows. With ``push > 0`` every attempt is
nudged once, during a random motion phase, by up to ``push`` metres over ``PUSH_S`` (an outside force on
the arm, not the operator's command), and the episode is recorded from the end of the nudge on: the
operator's correction back to the task, from a state off its path. The nudge itself is never recorded, so
no label teaches a policy to leave its path.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from traj2action.constants import (
    ACTION,
    BODY_POSE_DIM,
    CAMERAS,
    ENVIRONMENT_STATE,
    HAND_KEYPOINTS_3D,
    IMAGE_PREFIX,
    STATE,
    TRAJECTORY_STATE,
)
from traj2action.errors import RunError
from traj2action.files import read_json, write_json_atomic
from traj2action.geometry import pose_delta
from traj2action.sim.env import SimEnv
from traj2action.sim.experts import HUMAN_REACHES, make_expert
from traj2action.sim.scene import STATIC_CAMERAS

HUMAN_EXTRA_CAMERAS = ("top", "side_left", "side_right")
KEYPOINTS_2D_PREFIX = "observation.hand.keypoints_2d."
CAMERAS_META = "meta/cameras.json"
COLLECTION_META = "meta/sim_collection.json"  # the settings and seeds used, for --resume
# Bumped, per embodiment, whenever the simulation records different demonstrations for the same seed; the
# experiment pipeline recollects datasets of an older version and refuses runs trained on one (2: the servo
# closes each period's pose error; 3: the state quaternion keeps the sign of
# constants.STATE_QUAT_REFERENCE's hemisphere; 4: environment-state positions are relative to the endpoint;
# 5: human episodes record the environment state too; human 6: the hand takes hold where a hand grips,
# ``Pick.human_grasp``; human 7: PWB's and PTT's hands grip with thumb and index opposed, ``OPPOSED_PINCH``;
# robot 6, human 8: the environment state reports of a round body's orientation only its tilt,
# ``Task.observed_quat``).
SIM_VERSIONS = {"robot": 6, "human": 8}


def sim_version(embodiments: Iterable[str]) -> int | str:
    """The simulation version of data of these embodiments: one embodiment's number, or ``"5+7"`` (robot,
    then human) for a run on both, so a change to one embodiment retires only the data and runs it made."""
    used = sorted(set(embodiments), key=list(SIM_VERSIONS).index)
    if len(used) == 1:
        return SIM_VERSIONS[used[0]]
    return "+".join(str(SIM_VERSIONS[e]) for e in used)


# Modelled reset effort per episode (s): a fixed part (robot: drive the arm back with the SpaceMouse) and
# a part per object the demonstration moved, which someone has to put back.
RESET_BASE_S = {"robot": 8.0, "human": 0.6}
RESET_PER_OBJECT_S = {"robot": 6.0, "human": 1.5}


def project(points: np.ndarray, camera: dict) -> np.ndarray:
    """(N, 3) world points -> (N, 2) pixel coordinates (OpenCV convention) for a cameras.json entry."""
    world_from_cam = np.asarray(camera["world_from_camera"])
    k = np.asarray(camera["K"])
    cam = (points - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    uvw = cam @ k.T
    return uvw[:, :2] / uvw[:, 2:3]


def _features(env: SimEnv, image_size: int) -> dict:
    from traj2action.data import human_features, robot_features

    if env.embodiment == "robot":
        return robot_features(image_size, CAMERAS, environment_state_dim=env.environment_state_dim)
    extra = {HAND_KEYPOINTS_3D: {"dtype": "float32", "shape": [21, 3], "names": None}}
    for cam in STATIC_CAMERAS:
        extra[f"{KEYPOINTS_2D_PREFIX}{cam}"] = {"dtype": "float32", "shape": [21, 2], "names": None}
    return human_features(
        image_size,
        CAMERAS,
        extra_cameras=HUMAN_EXTRA_CAMERAS,
        extra=extra,
        environment_state_dim=env.environment_state_dim,
    )


PUSH_S = 0.3  # s, how long a recovery demonstration's nudge lasts
PUSH_PHASES = ("approach", "move", "lift", "carry")  # the expert's motion phases a nudge may start in
PUSH_MIN_FRACTION = 0.5  # a nudge moves the arm between this fraction of ``push`` and all of it


class _Push:
    """When and how one attempt is nudged: in a random motion phase of the expert's plan, a random delay
    into it, by a random horizontal displacement (the approach heights stay the expert's)."""

    def __init__(self, expert, push: float, fps: int, rng: np.random.Generator):
        phases = [i for i, g in enumerate(expert.goals) if g.kind in PUSH_PHASES]
        self.phase = int(rng.choice(phases))
        self.delay = rng.uniform(0.0, 0.5)  # s into the phase
        angle, size = rng.uniform(0, 2 * np.pi), push * rng.uniform(PUSH_MIN_FRACTION, 1.0)
        self.steps = max(1, round(PUSH_S * fps))
        self.step_delta = size / self.steps * np.array([np.cos(angle), np.sin(angle), 0.0])
        self.done_at: int | None = None  # index of the first frame after the nudge
        self._left = self.steps

    def apply(self, expert, action: np.ndarray, frame: int) -> np.ndarray:
        started = self._left < self.steps
        due = expert.k > self.phase or (expert.k == self.phase and expert.timer >= self.delay)
        if self._left == 0 or not (started or due):
            return action
        self._left -= 1
        if self._left == 0:
            self.done_at = frame + 1
        return np.concatenate([action[:3] + self.step_delta, action[3:]])


def _run_episode(
    env: SimEnv,
    seed: int,
    tray: str | None,
    push: float = 0.0,
    reach: str = "hover",
    after_success: float = 0.0,
) -> tuple[list[dict], list[float], dict]:
    """One scripted attempt: (observations incl. the final one, gripper commands, final info). With
    ``push``, only what follows the nudge (module docstring); an attempt that ends first is a failure.
    ``after_success`` (s): a successful attempt goes on being recorded this long, the operator finishing its
    plan, where it otherwise stops at the first frame that counts as success."""
    env.reset(seed=seed, options={"tray": tray} if tray else None)
    expert = make_expert(env, np.random.default_rng(seed), reach)
    nudge = _Push(expert, push, env.control_hz, np.random.default_rng([seed, 1])) if push > 0 else None
    obs = env.observe(render=True)
    frames, grips = [obs], []
    extra = -1  # control steps still to record after success; -1 before it
    while True:
        action = expert.act()
        if nudge is not None:
            action = nudge.apply(expert, action, len(grips))
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        grips.append(float(action[6]))
        if extra < 0 and info["success"] and after_success > 0:
            extra, final = round(after_success * env.control_hz), info
        if extra > 0 and not truncated:
            extra -= 1
            continue
        if extra >= 0:  # the attempt's outcome is its success, whatever the extra steps did
            info, terminated = final, True
        if terminated or truncated:
            if nudge is None:
                return frames, grips, info
            if nudge.done_at is None or nudge.done_at >= len(grips):  # nothing recorded after the nudge
                return frames[-1:], [], {**info, "success": False}
            return frames[nudge.done_at :], grips[nudge.done_at :], info


def _robot_rows(frames: list[dict], grips: list[float]) -> list[dict]:
    rows = []
    for t, obs in enumerate(frames):
        s = obs[STATE]
        if t + 1 < len(frames):
            nxt = frames[t + 1][STATE]
            delta = pose_delta(s[:3], s[3:7], nxt[:3], nxt[3:7])
            grip = grips[t]
        else:
            delta, grip = np.zeros(6), grips[-1]
        rows.append(
            {
                f"{IMAGE_PREFIX}left": obs[f"{IMAGE_PREFIX}left"],
                f"{IMAGE_PREFIX}ego": obs[f"{IMAGE_PREFIX}ego"],
                STATE: s,
                TRAJECTORY_STATE: obs[TRAJECTORY_STATE],
                ENVIRONMENT_STATE: obs[ENVIRONMENT_STATE],
                ACTION: np.concatenate([delta, [grip]]).astype(np.float32),
            }
        )
    return rows


def _human_rows(frames: list[dict], cameras: dict) -> list[dict]:
    rows = []
    for obs in frames:
        kp = obs[HAND_KEYPOINTS_3D]
        row = {f"{IMAGE_PREFIX}{c}": obs[f"{IMAGE_PREFIX}{c}"] for c in (*CAMERAS, *HUMAN_EXTRA_CAMERAS)}
        row[TRAJECTORY_STATE] = obs[TRAJECTORY_STATE]
        row[ENVIRONMENT_STATE] = obs[ENVIRONMENT_STATE]  # the robot's layout, relative to the hand's endpoint
        row[HAND_KEYPOINTS_3D] = kp
        for cam in STATIC_CAMERAS:
            row[f"{KEYPOINTS_2D_PREFIX}{cam}"] = project(kp.astype(np.float64), cameras[cam]).astype(
                np.float32
            )
        rows.append(row)
    return rows


def _reset_time(env: SimEnv, frames: list[dict]) -> float:
    """Modelled time to put the scene back: base + per displaced object."""

    def position(frame: dict, i: int) -> np.ndarray:  # environment-state positions are endpoint-relative
        k = BODY_POSE_DIM * i
        return frame[ENVIRONMENT_STATE][k : k + 3] + frame[TRAJECTORY_STATE]

    moved = sum(
        np.linalg.norm(position(frames[-1], i) - position(frames[0], i)) > 0.01
        for i, name in enumerate(env.task.bodies)
        if name in env.task.free_bodies
    )
    return RESET_BASE_S[env.embodiment] + RESET_PER_OBJECT_S[env.embodiment] * moved


def attempt_seeds(seed: int, attempts: int) -> np.ndarray:
    """(attempts,) uint32: the reset seed of each attempt of a collection seeded ``seed`` (a prefix of a
    longer draw, so a collection's first n seeds do not depend on how many attempts it allowed)."""
    return np.random.SeedSequence(seed).generate_state(attempts)


def collection_layouts(dataset_dir: str | Path) -> tuple[str, list[int]]:
    """The task and the reset seed of every episode a simulated collection saved, in episode order:
    ``SimEnv.reset(seed=...)`` with seed k restores episode k's layout and start pose, so a policy can be
    scored on the layouts it was trained on (``traj2action eval --layouts``)."""
    path = Path(dataset_dir) / COLLECTION_META
    if not path.is_file():
        raise RunError(f"{dataset_dir} is not a simulated collection: {COLLECTION_META} is missing")
    record = read_json(path, "collection record")
    settings, episodes = record["settings"], record["episodes"]
    seeds = record.get("seeds")
    if seeds is None and record["attempts"] == episodes:  # written before seeds were kept, none failed
        seeds = attempt_seeds(settings["seed"], episodes).tolist()
    if seeds is None or len(seeds) != episodes:
        raise RunError(
            f"{path} does not say which seeds its {episodes} episodes were collected from "
            f"({record['attempts']} attempts); collect it again to score on its layouts"
        )
    return settings["task"], [int(s) for s in seeds]


def collect(
    task: str,
    embodiment: str = "robot",
    episodes: int = 10,
    out_dir: str | Path = "data/sim",
    seed: int = 0,
    image_size: int = 96,
    fps: int = 30,
    tray: str | None = None,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    resume: bool = False,
    push: float = 0.0,
    reach: str = "hover",
    after_success: float = 0.0,
) -> dict:
    """Write ``episodes`` successful scripted demonstrations; returns a summary (counts, timing).

    ``tray`` restricts PTT to one target tray (the zero-shot experiment). At most ``max_attempts``
    (default 3x episodes) are tried; failures are discarded and counted. ``resume`` continues a killed or
    shorter collection of the same settings in ``out_dir`` where it stopped (``meta/sim_collection.json``
    records the settings and the seeds used), giving the dataset an uninterrupted run would have written.
    ``push`` (m, robot only) records recovery demonstrations instead (module docstring). ``reach`` (human
    only) is how the hand reaches for an object (``traj2action.sim.experts.HUMAN_REACHES``).
    ``after_success`` (s) goes on recording each demonstration that long past its first successful frame,
    so its last trajectory points lie past the success threshold, not on it (docs/simulation.md).
    """
    from traj2action.data import DatasetWriter

    out_dir = Path(out_dir)
    settings = {
        "sim_version": sim_version([embodiment]),
        "task": task,
        "embodiment": embodiment,
        "seed": seed,
        "image_size": image_size,
        "fps": fps,
        "tray": tray,
    }
    if push:  # recorded only when set, so collections made before the option resume as they were
        settings["push"] = push
    if reach != "hover":  # recorded only when set, as push
        settings["reach"] = reach
    if after_success:  # recorded only when set, as push
        settings["after_success"] = after_success
    if not 0.0 <= after_success < float("inf"):
        raise ValueError(f"after_success must be a finite number of seconds >= 0, got {after_success}")
    if reach not in HUMAN_REACHES or (reach != "hover" and embodiment != "human"):
        raise ValueError(
            f"reach must be one of {sorted(HUMAN_REACHES)} and applies to human demonstrations only, got "
            f"{reach!r} for {embodiment}"
        )
    if push < 0 or (push and embodiment != "robot"):
        raise ValueError(
            f"push must be >= 0 and applies to robot demonstrations only, got {push} for {embodiment}"
        )
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    cameras = (*CAMERAS, *HUMAN_EXTRA_CAMERAS) if embodiment == "human" else CAMERAS
    env = SimEnv(
        task, embodiment=embodiment, image_size=image_size, control_hz=fps, render=True, cameras=cameras
    )
    if tray is not None and env.task.name != "ptt":
        raise ValueError(f"--tray only applies to ptt, not {task!r}")
    progress_path = out_dir / COLLECTION_META
    start, skip = 0, 0
    if resume and (out_dir / "meta" / "info.json").exists():
        record = read_json(progress_path, "collection record") if progress_path.exists() else None
        if record is None or record["settings"] != settings:
            raise RunError(
                f"{out_dir} holds a collection of other settings ({record and record['settings']}, now "
                f"{settings}); --resume continues only the same command"
            )
        writer = DatasetWriter.open(out_dir)
        # A kill between an episode's save and this record's update leaves episodes the record does not
        # count: their seeds are simulated again and skipped, not written twice.
        start, skip = record["attempts"], writer.num_episodes - record["episodes"]
        kept = record.get("seeds")  # absent in a record written before they were kept
    else:
        kept = []
        writer = DatasetWriter.create(
            out_dir,
            fps=fps,
            embodiment=embodiment,
            features=_features(env, image_size),
            robot_type="franka" if embodiment == "robot" else "human_hand",
            overwrite=overwrite,
        )
    camera_params = env.camera_parameters()
    seeds = attempt_seeds(seed, max_attempts or 3 * episodes)
    saved, failures, frames_total, t0 = writer.num_episodes, 0, 0, time.perf_counter()
    bar = tqdm(total=episodes, initial=saved, desc=f"{task} {embodiment}", unit="demo", disable=not progress)
    try:
        for attempt in range(start, len(seeds)):
            if saved >= episodes and not skip:
                break
            frames, grips, info = _run_episode(env, int(seeds[attempt]), tray, push, reach, after_success)
            if not info["success"]:
                failures += 1
                bar.set_postfix(failed=failures)
                continue
            if kept is not None:
                kept.append(int(seeds[attempt]))
            if skip:
                skip -= 1
            else:
                rows = (
                    _robot_rows(frames, grips)
                    if embodiment == "robot"
                    else _human_rows(frames, camera_params)
                )
                for row in rows:
                    writer.add_frame(row)
                writer.save_episode(
                    task=env.task_text, collect_time_s=len(rows) / fps, reset_time_s=_reset_time(env, frames)
                )
                saved += 1
                frames_total += len(rows)
                bar.update(1)
            if skip:  # the record advances only past episodes it can count, seeds and all
                continue
            record = {"settings": settings, "episodes": saved, "attempts": attempt + 1}
            if kept is not None:
                record["seeds"] = kept  # episode k's reset seed: its layout and start pose
            write_json_atomic(progress_path, record)
    finally:
        bar.close()
        writer.close()
        env.close()
    write_json_atomic(out_dir / CAMERAS_META, {"convention": "opencv", "cameras": camera_params})
    if saved < episodes:
        raise RunError(
            f"only {saved} of {episodes} {task} {embodiment} demos succeeded in {len(seeds)} attempts "
            f"({failures} failures); the saved ones are in {out_dir}"
        )
    wall = time.perf_counter() - t0
    return {
        "task": env.task.name,
        "embodiment": embodiment,
        "episodes": saved,
        "failures": failures,
        "frames": frames_total,
        "wall_s": round(wall, 2),
        "demos_per_min": round(60 * saved / wall, 2),
        "out_dir": str(out_dir),
    }
