"""Stats pooling rules, JSON Stats, fps resampling with recomputed actions, and the dataset CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.cli.main import main
from traj2action.data import Dataset, DatasetError, Stats, compute_stats
from traj2action.data.resample import resample_actions, resample_dataset
from traj2action.data.stats import aggregate, feature_stats
from traj2action.data.synthetic import write_synthetic
from traj2action.geometry import apply_delta


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("st")
    robot = write_synthetic(root / "robot", "robot", episodes=3, length=31, image_size=32)
    human = write_synthetic(root / "human", "human", episodes=2, length=45, image_size=32, seed=1)
    return robot, human


def test_aggregate_equals_pooled():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 4)), rng.normal(2, 3, size=(70, 4))
    got = aggregate([feature_stats(a), feature_stats(b)])
    want = feature_stats(np.concatenate([a, b]))
    for k in ("mean", "std", "min", "max", "count"):
        np.testing.assert_allclose(got[k], want[k], rtol=1e-10)


def test_pooling_rules(pair):
    robot, human = pair
    r, h = Dataset(robot), Dataset(human)
    st = compute_stats([r, h])
    both = np.concatenate([r.column(C.TRAJECTORY_STATE), h.column(C.TRAJECTORY_STATE)])
    np.testing.assert_allclose(st.array(C.TRAJECTORY_STATE, "mean"), both.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.array(C.TRAJECTORY, "std"), both.std(0), rtol=1e-5)
    np.testing.assert_allclose(st.array(C.ACTION, "mean"), r.column(C.ACTION).mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(st.array(C.STATE, "max"), r.column(C.STATE).max(0))
    assert st[C.ACTION]["count"] == [r.num_frames]  # human rows never enter robot stats
    assert st[C.TRAJECTORY_STATE]["count"] == [r.num_frames + h.num_frames]
    again = Stats.from_json(json.dumps(st.to_dict()))
    assert again.to_dict() == st.to_dict()
    # the writer's stats.json matches the exact stats of its columns
    disk = json.loads((robot / "meta/stats.json").read_text())
    np.testing.assert_allclose(disk[C.ACTION]["mean"], r.column(C.ACTION).mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(disk[C.ACTION]["std"], r.column(C.ACTION).std(0), rtol=1e-4, atol=1e-7)


def test_resample_actions_integrate_to_kept_states(pair, tmp_path):
    robot, _ = pair
    src = Dataset(robot)
    dst = resample_dataset(src, tmp_path / "r10", 10)
    assert dst.fps == 10 and dst.num_episodes == 3 and dst.embodiment == "robot"
    assert [e["length"] for e in dst.episodes] == [11, 11, 11]  # frames 0, 3, .., 30 of 31
    assert dst.episodes[0]["collect_time_s"] == src.episodes[0]["collect_time_s"]
    s_ep, d_ep = src.episode(0), dst.episode(0)
    np.testing.assert_array_equal(d_ep[C.STATE], s_ep[C.STATE][::3])
    np.testing.assert_array_equal(d_ep[C.TRAJECTORY_STATE], s_ep[C.TRAJECTORY_STATE][::3])
    st, act = d_ep[C.STATE], d_ep[C.ACTION]
    for i in range(len(st) - 1):
        pos, quat = apply_delta(st[i, :3], st[i, 3:7], act[i, :6])
        np.testing.assert_allclose(pos, st[i + 1, :3], atol=1e-5)
        assert abs(abs(np.dot(quat, st[i + 1, 3:7])) - 1) < 1e-5
    np.testing.assert_array_equal(act[-1, :6], 0)  # last kept frame is the last frame
    # gripper: command of the last source frame of each interval
    np.testing.assert_array_equal(act[:-1, 6], s_ep[C.ACTION][2:30:3, 6])
    assert dst.frames(C.IMAGE_LEFT, 0).shape == (11, 32, 32, 3)


def test_resample_gripper_rule():
    state = np.zeros((7, 8))
    state[:, 6] = 1
    state[:, 0] = np.arange(7) * 0.1
    action = np.zeros((7, 7))
    action[:, 6] = [-1, -1, 1, 1, 1, -1, -1]
    out = resample_actions(state, action, 3)  # kept 0, 3, 6
    np.testing.assert_allclose(out[:, 0], [0.3, 0.3, 0.0], atol=1e-7)
    np.testing.assert_array_equal(out[:, 6], [1, -1, -1])


def test_resample_bad_fps(pair, tmp_path):
    with pytest.raises(DatasetError, match=r"'fps'.*must divide"):
        resample_dataset(pair[0], tmp_path / "x", 7)


def test_cli_info_and_resample(pair, tmp_path, capsys):
    robot, human = pair
    assert main(["dataset", "info", str(robot)]) == 0
    out = capsys.readouterr().out
    assert "embodiment: robot" in out and "fps: 30" in out and "pick up the water bottle" in out
    assert "collect min" in out and "s/demo" in out
    assert main(["dataset", "info", str(human), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["embodiment"] == "human" and s["episodes"] == 2 and s["per_task"][0]["demos"] == 2
    assert s["per_task"][0]["seconds_per_demo"] > 0
    assert main(["dataset", "resample", str(robot), str(tmp_path / "r10"), "--fps", "10"]) == 0
    assert Dataset(tmp_path / "r10").fps == 10
    assert main(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
