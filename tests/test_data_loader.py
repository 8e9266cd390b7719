"""Loader semantics: chunk and padding at episode ends, trajectory stride, human rows, mixing ratios."""

from __future__ import annotations

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.data import Dataset, DatasetError
from traj2action.data.loader import LoaderConfig, TrajectoryDataset
from traj2action.data.synthetic import write_synthetic
from traj2action.data.transforms import prepare_observation, resize_with_pad


def _training_loader(robot, human=(), *overrides):
    """The loader training reads (train.data.make_dataloader), for the tiny preset."""
    from traj2action.config import override
    from traj2action.train.config import TRAIN_PRESETS
    from traj2action.train.data import build_training_data, fit_environment_state_dim, make_dataloader

    cfg = fit_environment_state_dim(override(TRAIN_PRESETS["tiny"], list(overrides)), [robot])
    data = build_training_data(cfg, [robot], list(human))
    return make_dataloader(data, cfg), data


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    robot = write_synthetic(
        root / "robot", "robot", episodes=3, length=40, image_size=32, environment_state_dim=4
    )
    human = write_synthetic(
        root / "human", "human", episodes=2, length=50, image_size=32, cameras=("left",), seed=1
    )
    return robot, human


def test_robot_chunks_and_padding_at_the_recorded_rate(pair):
    robot, _ = pair
    cfg = LoaderConfig(image_size=32, chunk_size=8, robot_trajectory_fps=30)
    td = TrajectoryDataset([robot], cfg)
    ep = Dataset(robot).episode(1)
    n = len(ep[C.ACTION])
    base = 40  # episode 1 starts at item 40
    s = td[base + 5]
    np.testing.assert_array_equal(s[C.ACTION], ep[C.ACTION][5:13])
    assert not s[C.ACTION_IS_PAD].any() and s[C.HAS_ACTION]
    np.testing.assert_array_equal(s[C.STATE], ep[C.STATE][5])
    np.testing.assert_array_equal(s[C.TRAJECTORY_STATE], ep[C.TRAJECTORY_STATE][5])
    # action k ends where trajectory point k is: positions t+1 .. t+8
    np.testing.assert_array_equal(s[C.TRAJECTORY], ep[C.TRAJECTORY_STATE][6:14])
    # near the end the chunk holds still: last position repeated, zero motion with the last gripper command
    s = td[base + n - 3]
    np.testing.assert_array_equal(s[C.ACTION_IS_PAD], np.arange(8) >= 3)
    np.testing.assert_array_equal(s[C.ACTION][:3], ep[C.ACTION][n - 3 :])
    assert not s[C.ACTION][3:, :6].any() and (s[C.ACTION][3:, 6] == ep[C.ACTION][-1, 6]).all()
    np.testing.assert_array_equal(s[C.TRAJECTORY_IS_PAD], np.arange(8) >= 2)
    np.testing.assert_array_equal(s[C.TRAJECTORY][2:], np.repeat(ep[C.TRAJECTORY_STATE][-1:], 6, 0))
    assert s[C.ENVIRONMENT_STATE].shape == (4,)
    assert s[C.TASK] == "pick up the water bottle" and s["embodiment"] == "robot"
    for cam in C.CAMERAS:
        img = s[f"{C.IMAGE_PREFIX}{cam}"]
        assert img.shape == (3, 32, 32) and img.dtype == np.float32 and img.min() >= -1 and img.max() <= 1
        assert s[f"{C.IMAGE_MASK_PREFIX}{cam}"]


def test_actions_follow_the_robot_trajectory_clock(pair, tmp_path):
    """At 10 fps from 30 fps data, action k moves the robot from trajectory point k-1 to point k, and the
    sample equals the one of the dataset resampled to 10 fps on disk (the paper's preprocessing)."""
    from traj2action.data.resample import resample_dataset
    from traj2action.geometry import apply_delta

    robot, _ = pair
    cfg = LoaderConfig(image_size=32, chunk_size=8, robot_trajectory_fps=10)
    td = TrajectoryDataset([robot], cfg)
    ep = Dataset(robot).episode(1)
    s = td[40 + 6]
    pos, quat = ep[C.STATE][6, :3].astype(np.float64), ep[C.STATE][6, 3:7].astype(np.float64)
    for k in range(8):
        pos, quat = apply_delta(pos, quat, s[C.ACTION][k])
        np.testing.assert_allclose(pos, s[C.TRAJECTORY][k], atol=1e-5)  # trajectory_state = EE position
        np.testing.assert_allclose(np.abs(quat @ ep[C.STATE][6 + 3 * (k + 1), 3:7]), 1, atol=1e-5)
    assert s[C.ACTION][-1, 6] == ep[C.ACTION][6 + 3 * 8 - 1, 6]  # latest gripper command of the interval
    slow = resample_dataset(robot, tmp_path / "r10", fps=10)
    td10 = TrajectoryDataset([slow], cfg)
    for t in (0, 3, 9, 36, 39):  # phase-0 frames, the last ones padded
        a, b = td[40 + t], td10[14 + t // 3]
        for key in (C.ACTION, C.ACTION_IS_PAD, C.TRAJECTORY, C.TRAJECTORY_IS_PAD, C.STATE):
            np.testing.assert_allclose(a[key], b[key], atol=1e-6, err_msg=f"{key} at frame {t}")
    end = td[40 + 39]
    assert end[C.ACTION_IS_PAD][1:].all() and not end[C.ACTION][:, :6].any()


def test_trajectory_offsets_are_the_chunks_less_the_endpoint_and_feed_per_step_stats(pair):
    """``trajectory_offsets`` is every item's chunk (as ``__getitem__`` builds it, strides and padding
    included) less its trajectory state; training stores their per-step stats for ``endpoint_step``."""
    robot, human = pair
    td = TrajectoryDataset([robot, human], LoaderConfig(image_size=32, chunk_size=8, images=False))
    offsets = td.trajectory_offsets()
    assert offsets.shape == (len(td), 8, 3)
    for i in (0, 39, 45, len(td) - 1):  # robot (stride 3 at 10 fps), its end (padded), human (stride 1)
        s = td[i]
        np.testing.assert_allclose(offsets[i], s[C.TRAJECTORY] - s[C.TRAJECTORY_STATE], atol=1e-6)
    _, data = _training_loader(robot, [human], "model.trajectory_frame=endpoint_step")
    stats = data.stats[C.TRAJECTORY_OFFSET]
    chunk = data.dataset.trajectory_offsets()  # the training samples' (the tiny preset's chunk)
    np.testing.assert_allclose(np.reshape(stats["std"], (-1, 3)), chunk.std(0), rtol=1e-6)
    np.testing.assert_allclose(np.reshape(stats["mean"], (-1, 3)), chunk.mean(0), rtol=1e-6, atol=1e-9)
    first, last = np.reshape(stats["std"], (-1, 3))[[0, -1]]
    assert (first < last).all()  # a step ahead spans less than the chunk's end: why each has its own
    _, plain = _training_loader(robot, [human])
    assert C.TRAJECTORY_OFFSET not in plain.stats  # only the frame that uses them stores them


def test_human_rows(pair):
    robot, human = pair
    cfg = LoaderConfig(image_size=32, chunk_size=8)
    td = TrajectoryDataset([robot, human], cfg)
    s = td[120 + 10]  # human episode 0, frame 10
    ep = Dataset(human).episode(0)
    assert not s[C.HAS_ACTION] and s[C.ACTION_IS_PAD].all() and not s[C.ACTION].any() and not s[C.STATE].any()
    # human trajectory at 30 fps from 30 fps data: stride 1
    np.testing.assert_array_equal(s[C.TRAJECTORY], ep[C.TRAJECTORY_STATE][11:19])
    assert s[f"{C.IMAGE_MASK_PREFIX}left"] and not s[f"{C.IMAGE_MASK_PREFIX}ego"]
    assert (s[f"{C.IMAGE_PREFIX}ego"] == -1).all()
    assert not s[C.ENVIRONMENT_STATE].any()  # a human dataset without a scene state: zeros


def test_human_rows_carry_their_own_environment_state(pair, tmp_path):
    robot, _ = pair
    human = write_synthetic(
        tmp_path / "h", "human", episodes=1, length=30, image_size=32, environment_state_dim=4, seed=2
    )
    td = TrajectoryDataset([robot, human], LoaderConfig(images=False, chunk_size=4))
    s = td[120 + 7]
    np.testing.assert_array_equal(s[C.ENVIRONMENT_STATE], Dataset(human).episode(0)[C.ENVIRONMENT_STATE][7])
    assert s[C.ENVIRONMENT_STATE].any()


def test_batches_collate(pair):
    loader, _ = _training_loader(
        pair[0], [pair[1]], "batch_size=6", "data.mixing=ratio", "data.human_ratio=0.5"
    )
    b = next(iter(loader))
    assert b[C.ACTION].shape == (6, 8, 7) and b[C.TRAJECTORY].shape == (6, 8, 3)
    assert b[f"{C.IMAGE_PREFIX}left"].shape == (6, 3, 32, 32)
    assert b[C.HAS_ACTION].dtype.is_floating_point is False and len(b[C.TASK]) == 6


@pytest.mark.parametrize("ratio", [0.0, 0.25, 0.8, 1.0])
def test_mixing_ratio(pair, ratio):
    """``ratio`` mixing draws a human row with probability ``ratio``, the same rows for the same seed."""
    import itertools

    overrides = ("batch_size=100", "data.mixing=ratio", f"data.human_ratio={ratio}", "seed=3")

    def draws():
        loader, data = _training_loader(pair[0], [pair[1]], *overrides)
        return np.concatenate(list(itertools.islice(iter(loader.batch_sampler), 40))), data

    idx, data = draws()
    frac = data.dataset.is_human[idx].mean()
    assert abs(frac - ratio) < 0.03
    np.testing.assert_array_equal(idx, draws()[0])


def test_state_only_and_workers(pair):
    import itertools

    loader, _ = _training_loader(pair[0], (), "model.use_images=false", "batch_size=8", "num_workers=1")
    batches = list(itertools.islice(iter(loader), 2))
    assert len(batches) == 2 and f"{C.IMAGE_PREFIX}left" not in batches[0]


def test_fps_mismatch_is_an_error(pair, tmp_path):
    robot, human = pair
    other = write_synthetic(tmp_path / "r10", "robot", episodes=1, length=20, image_size=32, fps=10)
    mixed = TrajectoryDataset([robot, other], LoaderConfig(images=False))  # both give 10 Hz actions
    assert mixed.strides == [3, 1]
    with pytest.raises(DatasetError, match=r"r10.*'fps'.*trajectory fps 30 must divide the dataset fps 10"):
        TrajectoryDataset([robot, other], LoaderConfig(robot_trajectory_fps=30))
    with pytest.raises(DatasetError, match=r"human.*'fps'.*trajectory fps 7 must divide"):
        TrajectoryDataset([human], LoaderConfig(human_trajectory_fps=7))
    with pytest.raises(ValueError, match="needs both"):
        TrajectoryDataset([robot], LoaderConfig()).sample_weights(0.5)


def test_prepare_observation_resize_with_pad():
    img = np.full((20, 40, 3), 255, np.uint8)
    out = resize_with_pad(img, 32)
    assert out.shape == (32, 32, 3)
    assert (out[8:24] == 255).all() and (out[:8] == 0).all() and (out[24:] == 0).all()
    obs = prepare_observation({C.IMAGE_LEFT: img, C.TRAJECTORY_STATE: [1, 2, 3]}, 32, ("left", "ego"))
    assert (
        obs[C.IMAGE_LEFT].shape == (3, 32, 32)
        and obs[C.IMAGE_LEFT].max() == 1
        and obs[C.IMAGE_LEFT].min() == -1
    )
    assert obs[f"{C.IMAGE_MASK_PREFIX}left"] and not obs[f"{C.IMAGE_MASK_PREFIX}ego"]
    assert (obs[C.IMAGE_EGO] == -1).all()
    assert obs[C.TRAJECTORY_STATE].dtype == np.float32 and obs[C.STATE].shape == (8,)
    # a config object works too
    obs2 = prepare_observation({C.IMAGE_LEFT: img}, LoaderConfig(image_size=16, cameras=("left",)))
    assert obs2[C.IMAGE_LEFT].shape == (3, 16, 16)


@pytest.mark.timeout(120)
def test_forked_workers_after_parent_decoded(pair):
    """swscale's thread pool does not survive fork(): converting frames must not deadlock workers."""
    import itertools

    robot, _ = pair
    Dataset(robot).frames(C.IMAGE_LEFT, 0)  # the parent decodes (and converts) video first
    loader, _ = _training_loader(robot, (), "batch_size=4", "num_workers=1")
    batches = list(itertools.islice(iter(loader), 2))
    assert len(batches) == 2 and batches[0][C.IMAGE_LEFT].shape == (4, 3, 32, 32)


def test_a_sample_is_the_servers_transform_of_its_raw_frame(pair):
    """Training and serving share one observation transform: every observation key of a dataset item is
    ``prepare_observation`` of the item's raw frame (what a robot would send), human rows included."""
    robot, human = pair
    cfg = LoaderConfig(image_size=32, chunk_size=8)
    td = TrajectoryDataset([robot, human], cfg)
    for i in (3, 60, 120 + 7):  # robot rows, a human row (no state, one camera, no environment state)
        item, raw = td[i], td.raw_frame(i)
        obs = prepare_observation(raw, cfg.image_size, cfg.cameras, td.env_dim)
        assert set(obs) <= set(item)
        for key, value in obs.items():
            np.testing.assert_array_equal(item[key], value, err_msg=key)
    assert C.STATE not in td.raw_frame(127) and not td[127][C.STATE].any()
    assert td.raw_frame(3)[C.IMAGE_LEFT].dtype == np.uint8
