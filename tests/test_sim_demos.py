"""Scripted demonstrators, waypoint predicates, dataset collection and the sim CLI."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from traj2action.constants import ACTION, HAND_KEYPOINTS_3D, STATE, TASKS, TRAJECTORY_STATE
from traj2action.geometry import apply_delta
from traj2action.sim import collect, make_env
from traj2action.sim.collection import CAMERAS_META, KEYPOINTS_2D_PREFIX, project
from traj2action.sim.experts import ROBOT_PROFILE, ScriptedExpert, make_expert


def _demo(task: str, embodiment: str, seed: int, options=None, reach="hover", profile=None):
    """One scripted episode: (final info, waypoints per step); ``profile`` overrides the embodiment's."""
    env = make_env(task, embodiment=embodiment, image_size=16, render=False)
    env.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    expert = make_expert(env, rng, reach) if profile is None else ScriptedExpert(env, profile, rng)
    history = []
    while True:
        _, _, terminated, truncated, info = env.step(expert.act())
        history.append(info["waypoints"])
        if terminated or truncated:
            return info, history


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("embodiment", ["robot", "human"])
def test_scripted_demo_succeeds(task, embodiment):
    for seed in (1, 2):
        info, _ = _demo(task, embodiment, seed)
        assert info["success"], (task, embodiment, seed, info)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # ~30 s per task on an idle machine; much longer when the CPU is shared
@pytest.mark.parametrize("task", TASKS)
def test_robot_expert_solves_the_eval_configs(task):
    """The issue's bar: at least 95% scripted success on the 50 evaluation configurations."""
    wins = sum(_demo(task, "robot", k, options={"config_index": k})[0]["success"] for k in range(50))
    assert wins >= 48, f"{task}: {wins}/50"


def test_human_is_faster_than_robot():
    robot = len(_demo("ptt", "robot", 3)[1])
    human = len(_demo("ptt", "human", 3)[1])
    assert 2.0 < robot / human < 4.5


def _hold_offset(embodiment: str, seed: int) -> np.ndarray:
    """Where the endpoint holds the PWB bottle, relative to the bottle's origin, once it is lifted 1 cm."""
    env = make_env("pwb", embodiment=embodiment, image_size=16, render=False)
    env.reset(seed=seed)
    expert = make_expert(env, np.random.default_rng(seed))
    rest = env.body_pos("bottle")[2]
    while env.body_pos("bottle")[2] < rest + 0.01:
        env.step(expert.act())
    return env.agent.state()[:3] - env.body_pos("bottle")


def test_a_hand_takes_hold_where_a_hand_grips_and_the_gripper_where_it_must():
    """The embodiment gap of grasping (Pick.human_grasp): the gripper straddles the bottle's axis at the
    grasp point, the hand grips it off the axis (its endpoint inside the bottle), at a height that varies
    between demonstrations."""
    (grasp,) = make_env("pwb", image_size=16, render=False).task.plan(None)
    (r_lo, r_hi), (z_lo, z_hi) = grasp.human_grasp
    robot = np.array([_hold_offset("robot", s) for s in (1, 2)])
    hand = np.array([_hold_offset("human", s) for s in (1, 2, 3)])
    assert np.abs(robot[:, :2]).max() < 0.01
    radius = np.hypot(hand[:, 0], hand[:, 1])
    assert r_hi < 0.028 / 2 + 1e-9  # thumb and index opposed: the midpoint of their tips is inside the bottle
    assert (radius > r_lo - 0.006).all() and (radius < r_hi + 0.006).all(), radius
    heights = hand[:, 2] - grasp.grasp_offset[2]
    assert (heights > z_lo - 0.006).all() and (heights < z_hi + 0.006).all(), heights
    assert np.ptp(heights) > 0.005  # the height is drawn per demonstration


def test_each_embodiment_versions_its_own_data():
    """A change to the simulated hand retires human data and the runs trained on it, not robot-only runs."""
    from traj2action.sim.collection import SIM_VERSIONS, sim_version

    robot, human = SIM_VERSIONS["robot"], SIM_VERSIONS["human"]
    assert sim_version(["robot"]) == robot and sim_version(["human", "human"]) == human
    assert sim_version(["human", "robot"]) == f"{robot}+{human}" == sim_version(["robot", "human"])


@pytest.mark.parametrize("task", ["srp", "spc"])
def test_waypoints_fire_in_order(task):
    info, history = _demo(task, "robot", 0, options={"config_index": 0})
    assert info["success"] and history[-1] == 8
    assert all(b >= a for a, b in itertools.pairwise(history))
    first = [next(i for i, h in enumerate(history) if h >= k) for k in range(1, 9)]
    assert first == sorted(first)
    # Grasping comes after touching, and the second object is only touched after the first is placed.
    assert first[1] > first[0] and first[4] > first[3] and first[5] > first[4]


@pytest.mark.parametrize("task", TASKS)
def test_do_nothing_reaches_nothing(task):
    env = make_env(task, image_size=16, render=False, max_seconds=2.0)
    env.reset(options={"config_index": 0})
    while True:
        _, _, terminated, truncated, info = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        if terminated or truncated:
            break
    assert truncated and not info["success"] and info["waypoints"] == 0


def test_collect_robot_reads_back(tmp_path):
    from traj2action.data import Dataset

    summary = collect("pwb", "robot", 2, tmp_path / "r", seed=0, image_size=16, progress=False)
    assert summary["episodes"] == 2
    ds = Dataset(tmp_path / "r")
    assert ds.embodiment == "robot" and ds.num_episodes == 2
    ep = ds.episode(0)
    s, a = ep[STATE], ep[ACTION]
    pos, quat = apply_delta(s[:-1, :3], s[:-1, 3:7], a[:-1, :6])
    np.testing.assert_allclose(pos, s[1:, :3], atol=1e-5)
    np.testing.assert_allclose(np.abs(np.sum(quat * s[1:, 3:7], axis=-1)), 1.0, atol=1e-5)
    assert set(np.unique(a[:, 6])) <= {-1.0, 1.0}
    np.testing.assert_allclose(ep[TRAJECTORY_STATE], s[:, :3])
    assert ds.episode_frames("observation.images.ego", 0).shape == (len(s), 16, 16, 3)
    row = ds.episodes[0]
    assert row["collect_time_s"] == pytest.approx(len(s) / 30) and row["reset_time_s"] > 0
    assert ds.episode_task(0) == "pick up the water bottle"


def test_a_collection_names_the_seed_that_restores_each_episodes_layout(tmp_path):
    from traj2action.data import Dataset
    from traj2action.errors import RunError
    from traj2action.sim.collection import COLLECTION_META, collection_layouts

    collect("pwb", "robot", 2, tmp_path / "r", seed=3, image_size=16, progress=False)
    task, seeds = collection_layouts(tmp_path / "r")
    assert task == "pwb" and len(seeds) == 2
    env = make_env("pwb", embodiment="robot", image_size=16, render=False)
    for k, seed in enumerate(seeds):  # the layout and start pose of episode k
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(obs[STATE], Dataset(tmp_path / "r").episode(k)[STATE][0], atol=1e-6)
    meta = tmp_path / "r" / COLLECTION_META
    record = json.loads(meta.read_text())
    del record["seeds"]  # a record of before seeds were kept: derived where no attempt failed
    meta.write_text(json.dumps(record))
    assert collection_layouts(tmp_path / "r") == (task, seeds)
    meta.write_text(json.dumps({**record, "attempts": 3}))
    with pytest.raises(RunError, match="does not say which seeds"):
        collection_layouts(tmp_path / "r")
    with pytest.raises(RunError, match="not a simulated collection"):
        collection_layouts(tmp_path)


def _kill_after_saves(monkeypatch, n: int) -> None:
    """Make the n-th ``DatasetWriter.save_episode`` raise KeyboardInterrupt once it has saved (a kill
    between an episode's save and the collection record's update)."""
    from traj2action.data import DatasetWriter

    real_save = DatasetWriter.save_episode
    saves = []

    def killed(self, *a, **k):
        out = real_save(self, *a, **k)
        saves.append(out)
        if len(saves) == n:
            raise KeyboardInterrupt
        return out

    monkeypatch.setattr(DatasetWriter, "save_episode", killed)


def test_a_collection_killed_after_its_last_save_resumes_to_a_complete_record(tmp_path, monkeypatch):
    """Killed between the last episode's save and the record's update: ``--resume`` simulates that episode
    again (skipping its write), so the record counts it and names its seed."""
    from traj2action.sim.collection import collection_layouts

    collect("pwb", "robot", 2, tmp_path / "straight", seed=0, image_size=16, progress=False)
    _kill_after_saves(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        collect("pwb", "robot", 2, tmp_path / "killed", seed=0, image_size=16, progress=False)
    monkeypatch.undo()
    assert (
        collect("pwb", "robot", 2, tmp_path / "killed", seed=0, image_size=16, progress=False, resume=True)[
            "episodes"
        ]
        == 2
    )
    assert collection_layouts(tmp_path / "killed") == collection_layouts(tmp_path / "straight")


def test_collect_human_reads_back(tmp_path):
    from traj2action.data import Dataset

    collect("ptt", "human", 1, tmp_path / "h", seed=0, image_size=16, tray="blue", progress=False)
    ds = Dataset(tmp_path / "h")
    assert ds.embodiment == "human" and ACTION not in ds.features
    assert ds.episode_task(0).endswith("blue tray")
    ep = ds.episode(0)
    kp = ep[HAND_KEYPOINTS_3D]
    np.testing.assert_allclose(0.5 * (kp[:, 16] + kp[:, 17]), ep[TRAJECTORY_STATE], atol=1e-5)
    cams = json.loads((tmp_path / "h" / CAMERAS_META).read_text())["cameras"]
    for cam in ("left", "top", "side_left", "side_right"):
        np.testing.assert_allclose(
            ep[f"{KEYPOINTS_2D_PREFIX}{cam}"][5], project(kp[5].astype(float), cams[cam]), atol=1e-3
        )
        assert ds.episode_frames(f"observation.images.{cam}", 0).shape[1:] == (16, 16, 3)


def test_projection_matches_rendering():
    """A keypoint projected with cameras.json lands on the rendered hand (pixel convention check)."""
    env = make_env("pwb", embodiment="human", image_size=64, render=False)
    env.reset(options={"config_index": 0})
    cam = env.camera_parameters()["top"]
    img = env.render_camera("top").astype(int)
    skin = np.abs(img - [222, 176, 148]).sum(-1) < 60
    ys, xs = np.nonzero(skin)
    assert len(xs) > 5
    wrist_uv = project(env.agent.keypoints()[[0, 4]], cam)
    assert (
        xs.min() - 3 <= wrist_uv[:, 0].mean() <= xs.max() + 3
        and ys.min() - 3 <= wrist_uv[:, 1].mean() <= ys.max() + 3
    )


def test_collect_tray_only_for_ptt(tmp_path):
    with pytest.raises(ValueError, match="tray"):
        collect("pwb", "robot", 1, tmp_path / "x", tray="blue", progress=False)


def test_cli_view_and_replay(tmp_path):
    from traj2action.cli.main import main

    assert main(["sim", "view", "--task", "spc", "--out", str(tmp_path / "v"), "--size", "32"]) in (0, None)
    assert (tmp_path / "v" / "spc_robot.png").exists() and (tmp_path / "v" / "spc_robot_ego.png").exists()
    collect("pwb", "human", 1, tmp_path / "h", seed=0, image_size=16, progress=False)
    assert main(
        ["sim", "replay", str(tmp_path / "h"), "--episode", "0", "--out", str(tmp_path / "r.mp4")]
    ) in (0, None)
    assert (tmp_path / "r.mp4").stat().st_size > 0


def test_a_killed_collection_resumes_to_the_dataset_an_uninterrupted_one_writes(tmp_path, monkeypatch):
    """``sim collect`` killed after its second episode (before its record was updated), then ``--resume``:
    the same episodes as one straight run; a stale temporary video is removed; other settings refused."""
    from traj2action.data import Dataset
    from traj2action.errors import RunError

    straight = tmp_path / "straight"
    collect("pwb", "robot", 3, straight, seed=0, image_size=16, progress=False)
    _kill_after_saves(monkeypatch, 2)
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        collect("pwb", "robot", 3, killed, seed=0, image_size=16, progress=False)
    monkeypatch.undo()
    stale = next((killed / "videos").rglob("*.mp4")).parent / ".file-000.mp4.0badc0de.tmp.mp4"
    stale.write_bytes(b"half an encode")
    with pytest.raises(Exception, match="not empty"):
        collect("pwb", "robot", 3, killed, seed=0, image_size=16, progress=False)
    with pytest.raises(RunError, match="other settings"):
        collect("pwb", "robot", 3, killed, seed=1, image_size=16, progress=False, resume=True)
    summary = collect("pwb", "robot", 3, killed, seed=0, image_size=16, progress=False, resume=True)
    assert summary["episodes"] == 3 and not stale.exists()
    a, b = Dataset(straight), Dataset(killed)
    assert a.num_episodes == b.num_episodes == 3
    for key in (STATE, ACTION, TRAJECTORY_STATE):
        np.testing.assert_array_equal(a.column(key), b.column(key))
    from traj2action.sim.collection import collection_layouts

    assert collection_layouts(killed) == collection_layouts(straight)  # the resumed record's seeds too
    assert (
        collect("pwb", "robot", 3, killed, seed=0, image_size=16, progress=False, resume=True)["episodes"]
        == 3
    )


def test_recovery_demonstrations_start_off_the_experts_path_after_the_nudge(tmp_path):
    from traj2action.data import Dataset
    from traj2action.sim.collection import PUSH_MIN_FRACTION, _run_episode

    env = make_env("pwb", embodiment="robot", image_size=16, render=False)
    push, moved = 0.04, []
    for seed in range(4):
        plain, _, plain_info = _run_episode(env, seed, None)
        nudged, grips, info = _run_episode(env, seed, None, push)
        assert plain_info["success"] and info["success"]
        assert len(nudged) == len(grips) + 1 < len(plain)  # only what follows the nudge is kept
        # The same expert draws until the nudge: the first kept frame lies off the plain run's whole path.
        path = np.stack([f[STATE][:3] for f in plain])
        moved.append(np.linalg.norm(path - nudged[0][STATE][:3], axis=1).min())
    assert min(moved) > 0.25 * PUSH_MIN_FRACTION * push  # the expert corrects part of it while pushed
    collect("pwb", "robot", 2, tmp_path / "r", seed=0, image_size=16, progress=False, push=push)
    ds = Dataset(tmp_path / "r")
    assert ds.num_episodes == 2
    record = json.loads((tmp_path / "r" / "meta" / "sim_collection.json").read_text())
    assert record["settings"]["push"] == push  # so --resume refuses to mix nudged and plain demos
    with pytest.raises(ValueError, match="robot demonstrations only"):
        collect("pwb", "human", 1, tmp_path / "h", push=push, progress=False)
    with pytest.raises(ValueError, match="push must be"):
        collect("pwb", "robot", 1, tmp_path / "n", push=-0.01, progress=False)


def _arrival_offset(reach: str, seed: int) -> float:
    """How far (m, horizontally) the hand still is from where it takes hold of the PWB bottle when it is
    last 3 cm above that height: about zero for a vertical descent."""
    env = make_env("pwb", embodiment="human", image_size=16, render=False)
    env.reset(seed=seed)
    expert = make_expert(env, np.random.default_rng(seed), reach)
    path = []
    while expert.grip < 0:
        env.step(expert.act())
        path.append(env.agent.state()[:3].copy())
    path = np.array(path)
    last_above = path[path[:, 2] > path[-1, 2] + 0.03][-1]
    return float(np.linalg.norm(last_above[:2] - path[-1, :2]))


def test_a_direct_human_reach_arrives_in_an_arc_and_a_hover_reach_from_above():
    """The embodiment gap of motion (HUMAN_REACHES): a direct hand reaches for the bottle along a line
    that still has centimetres to go sideways 3 cm above it, where a gripper (and the hover hand) descends
    vertically; a direct demonstration still succeeds on every task."""
    seeds = (1, 2, 4)
    assert max(_arrival_offset("hover", s) for s in seeds) < 0.006
    assert np.mean([_arrival_offset("direct", s) for s in seeds]) > 0.015
    for task in TASKS:
        info, _ = _demo(task, "human", 1, reach="direct")
        assert info["success"], (task, info)
    with pytest.raises(ValueError, match="unknown human reach 'sideways'"):
        _demo("pwb", "human", 0, reach="sideways")


def test_a_gripper_that_reaches_as_the_direct_hand_does_fails_where_reaching_from_above_succeeds():
    """The direct reach is a gap a robot cannot cross by copying it (docs/simulation.md: 14 of 20 PWB demos
    against 20 of 20 over seeds 0-19)."""
    from dataclasses import replace

    profiles = {"hover": ROBOT_PROFILE, "direct": replace(ROBOT_PROFILE, direct_reach=True)}
    wins = {
        name: sum(_demo("pwb", "robot", seed, profile=profile)[0]["success"] for seed in range(6))
        for name, profile in profiles.items()
    }
    assert wins["hover"] == 6 and wins["direct"] <= 4, wins


def test_collect_records_the_reach_and_refuses_it_for_the_robot(tmp_path):
    collect("pwb", "human", 1, tmp_path / "h", seed=0, image_size=16, progress=False, reach="direct")
    record = json.loads((tmp_path / "h" / "meta" / "sim_collection.json").read_text())
    assert record["settings"]["reach"] == "direct"  # so --resume refuses to mix the two reaches
    with pytest.raises(ValueError, match="human demonstrations only"):
        collect("pwb", "robot", 1, tmp_path / "r", reach="direct", progress=False)
    with pytest.raises(ValueError, match="reach must be one of"):
        collect("pwb", "human", 1, tmp_path / "x", reach="sideways", progress=False)


@pytest.mark.parametrize("embodiment", ["robot", "human"])
def test_recording_past_success_ends_a_pwb_demo_above_the_threshold_not_on_it(embodiment):
    """Without ``after_success`` every PWB demo ends at its first frame over the 10 cm lift, so a plan
    trained on it ends on the threshold; 0.5 s more carries the bottle well past it, and the attempt
    still counts as the success it was."""
    from traj2action.sim.collection import _run_episode

    env = make_env("pwb", embodiment=embodiment, image_size=16, render=False)

    def lift(frame):  # the bottle's height: environment state is relative to the endpoint
        return frame["observation.environment_state"][2] + frame[TRAJECTORY_STATE][2]

    frames, _, info = _run_episode(env, 3, None)
    longer, grips, more = _run_episode(env, 3, None, after_success=0.5)
    assert info["success"] and more["success"]
    assert len(longer) == len(frames) + 15 and len(grips) == len(longer) - 1
    assert 0.1 < lift(frames[-1]) < 0.12 and lift(longer[-1]) > 0.15
    for a, b in zip(frames, longer, strict=False):  # the same demonstration up to its success
        np.testing.assert_array_equal(a[TRAJECTORY_STATE], b[TRAJECTORY_STATE])


def test_collect_records_after_success_and_refuses_negative_times(tmp_path):
    collect("pwb", "robot", 1, tmp_path / "r", seed=0, image_size=16, progress=False, after_success=0.5)
    record = json.loads((tmp_path / "r" / "meta" / "sim_collection.json").read_text())
    assert record["settings"]["after_success"] == 0.5  # so --resume refuses to mix the two
    with pytest.raises(ValueError, match="after_success must be a finite number of seconds >= 0"):
        collect("pwb", "robot", 1, tmp_path / "x", after_success=-1.0, progress=False)
    assert not (tmp_path / "x").exists()
