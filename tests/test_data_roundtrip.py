"""Write -> read round trips of the LeRobot v3.0 writer and reader, appending, and durability."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from traj2action import constants as C
from traj2action.data import Dataset, DatasetError, DatasetWriter, human_features, robot_features


def robot_frame(rng, i, size=32, env=None):
    f = {
        C.IMAGE_LEFT: np.full((size, size, 3), (i * 7) % 250, np.uint8),
        C.IMAGE_EGO: np.full((size, size, 3), 255 - (i * 7) % 250, np.uint8),
        C.STATE: rng.normal(size=8).astype(np.float32),
        C.TRAJECTORY_STATE: rng.normal(size=3).astype(np.float32),
        C.ACTION: rng.normal(size=7).astype(np.float32),
    }
    if env:
        f[C.ENVIRONMENT_STATE] = rng.normal(size=env).astype(np.float32)
    return f


def write_robot(root, lengths=(12, 9, 15), size=32, env=None, times=True, fps=30):
    rng = np.random.default_rng(0)
    frames = []
    with DatasetWriter.create(
        root, fps=fps, features=robot_features(size, environment_state_dim=env), robot_type="franka"
    ) as w:
        for e, n in enumerate(lengths):
            ep = [robot_frame(rng, i, size, env) for i in range(n)]
            for f in ep:
                w.add_frame(f)
            w.save_episode(
                task=f"task {e % 2}",
                collect_time_s=10.0 + e if times else None,
                reset_time_s=2.0 if times else None,
            )
            frames.append(ep)
    return frames


def test_robot_round_trip(tmp_path):
    root = tmp_path / "robot"
    frames = write_robot(root, env=5)
    ds = Dataset(root)
    assert ds.version == "v3.0" and ds.embodiment == "robot" and ds.fps == 30
    assert ds.num_episodes == 3 and ds.num_frames == 36 and ds.tasks == ["task 0", "task 1"]
    assert ds.robot_type == "franka"
    assert [e["length"] for e in ds.episodes] == [12, 9, 15]
    assert ds.episodes[1]["collect_time_s"] == 11.0 and ds.episodes[1]["reset_time_s"] == 2.0
    for k, ep in enumerate(frames):
        got = ds.episode(k)
        for key in (C.STATE, C.TRAJECTORY_STATE, C.ACTION, C.ENVIRONMENT_STATE):
            np.testing.assert_array_equal(got[key], np.stack([f[key] for f in ep]))
        np.testing.assert_array_equal(got["frame_index"], np.arange(len(ep)))
        np.testing.assert_array_equal(got["episode_index"], np.full(len(ep), k))
        np.testing.assert_allclose(got["timestamp"], np.arange(len(ep)) / 30, atol=1e-6)
        for cam in (C.IMAGE_LEFT, C.IMAGE_EGO):
            vid = ds.frames(cam, k, np.arange(len(ep)))
            want = np.stack([f[cam] for f in ep])
            assert vid.shape == want.shape and vid.dtype == np.uint8
            assert np.abs(vid.astype(int) - want).mean() < 6  # lossy codec, flat images
    idx = np.concatenate([ds.episode(k)["index"] for k in range(3)])
    np.testing.assert_array_equal(idx, np.arange(36))


def test_layout_matches_lerobot_v3(tmp_path):
    root = tmp_path / "robot"
    write_robot(root)
    info = json.loads((root / "meta/info.json").read_text())
    for key in (
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    ):
        assert key in info
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["splits"] == {"train": "0:3"} and info["total_frames"] == 36 and info["total_tasks"] == 2
    assert info["embodiment"] == "robot"
    vid = info["features"][C.IMAGE_LEFT]
    assert (
        vid["dtype"] == "video" and vid["shape"] == [32, 32, 3] and vid["info"]["video.pix_fmt"] == "yuv420p"
    )
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][k]["shape"] == [1]
    assert (root / "data/chunk-000/file-000.parquet").exists()
    assert (root / f"videos/{C.IMAGE_LEFT}/chunk-000/file-000.mp4").exists()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for col in (
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        f"videos/{C.IMAGE_LEFT}/chunk_index",
        f"videos/{C.IMAGE_LEFT}/file_index",
        f"videos/{C.IMAGE_LEFT}/from_timestamp",
        f"videos/{C.IMAGE_LEFT}/to_timestamp",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
        "collect_time_s",
        "reset_time_s",
        f"stats/{C.ACTION}/mean",
    ):
        assert col in eps.column_names, col
    assert eps.column("videos/observation.images.left/from_timestamp").to_pylist() == pytest.approx(
        [0, 0.4, 0.7]
    )
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    st = data.schema.field(C.STATE).type
    assert pa.types.is_fixed_size_list(st) and st.list_size == 8 and st.value_type == pa.float32()
    assert str(data.schema.field("timestamp").type) == "float"
    assert C.IMAGE_LEFT not in data.column_names
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["task 0", "task 1"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert b"pandas" in tasks.schema.metadata  # so pandas.read_parquet restores the 'task' index
    stats = json.loads((root / "meta/stats.json").read_text())
    assert stats[C.ACTION]["count"] == [36] and len(stats[C.ACTION]["mean"]) == 7
    assert np.asarray(stats[C.IMAGE_LEFT]["mean"]).shape == (3, 1, 1)


def test_human_dataset_and_extra_feature(tmp_path):
    root = tmp_path / "human"
    extra = {C.HAND_KEYPOINTS_3D: {"dtype": "float32", "shape": [21, 3], "names": None}}
    feats = human_features(32, cameras=("left", "ego"), extra_cameras=("right",), extra=extra)
    rng = np.random.default_rng(1)
    kp = rng.normal(size=(10, 21, 3)).astype(np.float32)
    with DatasetWriter.create(root, fps=30, features=feats) as w:
        assert w.embodiment == "human"
        for i in range(10):
            w.add_frame(
                {
                    C.IMAGE_LEFT: np.zeros((32, 32, 3), np.uint8),
                    C.IMAGE_EGO: np.zeros((32, 32, 3), np.uint8),
                    "observation.images.right": np.zeros((32, 32, 3), np.uint8),
                    C.TRAJECTORY_STATE: kp[i, 0],
                    C.HAND_KEYPOINTS_3D: kp[i],
                }
            )
        w.save_episode("pick up the water bottle")
    ds = Dataset(root)
    assert ds.embodiment == "human" and C.ACTION not in ds.features
    np.testing.assert_array_equal(ds.episode(0)[C.HAND_KEYPOINTS_3D], kp)


def test_append_and_discard(tmp_path):
    root = tmp_path / "robot"
    write_robot(root, lengths=(5, 6))
    rng = np.random.default_rng(5)
    w = DatasetWriter.open(root)
    for i in range(4):
        w.add_frame(robot_frame(rng, i))
    w.discard_episode()
    ep = [robot_frame(rng, i) for i in range(7)]
    for f in ep:
        w.add_frame(f)
    assert w.save_episode("task 9") == 2
    w.close()
    ds = Dataset(root)
    assert ds.num_episodes == 3 and ds.num_frames == 18 and ds.tasks == ["task 0", "task 1", "task 9"]
    np.testing.assert_array_equal(ds.episode(2)[C.STATE], np.stack([f[C.STATE] for f in ep]))
    assert ds.episodes[2]["collect_time_s"] is None
    assert ds.frames(C.IMAGE_LEFT, 2).shape == (7, 32, 32, 3)
    assert ds.frames(C.IMAGE_LEFT, 0).shape == (5, 32, 32, 3)


def test_interrupted_episode_keeps_earlier_ones(tmp_path):
    root = tmp_path / "robot"
    write_robot(root, lengths=(5, 6))
    rng = np.random.default_rng(5)
    w = DatasetWriter.open(root)
    for i in range(4):
        w.add_frame(robot_frame(rng, i))
    del w  # the process dies mid-episode: nothing of it reaches the disk
    ds = Dataset(root)
    assert ds.num_episodes == 2 and ds.num_frames == 11
    w = DatasetWriter.open(root)
    for i in range(3):
        w.add_frame(robot_frame(rng, i))
    w.save_episode("task 0")
    assert Dataset(root).num_episodes == 3


def test_frame_validation(tmp_path):
    w = DatasetWriter.create(tmp_path / "r", fps=30, features=robot_features(32))
    rng = np.random.default_rng(0)
    bad = robot_frame(rng, 0)
    bad[C.STATE] = np.zeros(7)
    with pytest.raises(DatasetError, match=r"observation.state.*shape"):
        w.add_frame(bad)
    bad = robot_frame(rng, 0)
    bad[C.ACTION] = np.array([0, 0, np.nan, 0, 0, 0, 0])
    with pytest.raises(DatasetError, match=r"'action'.*NaN"):
        w.add_frame(bad)
    bad = robot_frame(rng, 0)
    bad[C.IMAGE_EGO] = np.zeros((30, 32, 3), np.uint8)
    with pytest.raises(DatasetError, match=r"observation.images.ego"):
        w.add_frame(bad)
    bad = robot_frame(rng, 0)
    del bad[C.ACTION]
    with pytest.raises(DatasetError, match="lacks"):
        w.add_frame(bad)
    with pytest.raises(DatasetError, match="no frames"):
        w.save_episode("x")
    with pytest.raises(DatasetError, match="not empty"):
        DatasetWriter.create(tmp_path / "r", fps=30, features=robot_features(32))


def test_file_and_chunk_rollover(tmp_path):
    root = tmp_path / "small_files"
    rng = np.random.default_rng(0)
    feats = robot_features(32)
    w = DatasetWriter.create(
        root, fps=30, features=feats, chunks_size=2, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6
    )
    eps = []
    for e in range(3):
        ep = [robot_frame(rng, i) for i in range(4 + e)]
        for f in ep:
            w.add_frame(f)
        w.save_episode("t")
        eps.append(ep)
    w.close()
    assert (root / "data/chunk-000/file-001.parquet").exists() and (
        root / "data/chunk-001/file-000.parquet"
    ).exists()
    assert (root / f"videos/{C.IMAGE_LEFT}/chunk-001/file-000.mp4").exists()
    ds = Dataset(root)
    for k, ep in enumerate(eps):
        np.testing.assert_array_equal(ds.episode(k)[C.ACTION], np.stack([f[C.ACTION] for f in ep]))
        assert ds.frames(C.IMAGE_EGO, k).shape == (len(ep), 32, 32, 3)


@pytest.mark.parametrize("earlier", [0, 2])
def test_crash_between_data_and_metadata(tmp_path, monkeypatch, earlier):
    """Data parquet and mp4 already replaced, then the process dies before meta/episodes is written."""
    root = tmp_path / "robot"
    if earlier:
        write_robot(root, lengths=(5, 6)[:earlier])
        w = DatasetWriter.open(root)
    else:
        w = DatasetWriter.create(root, fps=30, features=robot_features(32))
    rng = np.random.default_rng(7)
    for i in range(4):
        w.add_frame(robot_frame(rng, i))

    def die():
        raise KeyboardInterrupt

    monkeypatch.setattr(w, "_write_episodes", die)
    with pytest.raises(KeyboardInterrupt):
        w.save_episode("lost")
    ds = Dataset(root)  # readable, the lost episode is not there
    assert ds.num_episodes == earlier and ds.num_frames == (11 if earlier else 0)
    if earlier:
        assert ds.frames(C.IMAGE_LEFT, 1).shape == (6, 32, 32, 3)
    # the next append drops the orphan rows and packets
    w = DatasetWriter.open(root)
    ep = [robot_frame(rng, i) for i in range(3)]
    for f in ep:
        w.add_frame(f)
    w.save_episode("kept")
    w.close()
    ds = Dataset(root)
    assert ds.num_episodes == earlier + 1
    np.testing.assert_array_equal(ds.episode(earlier)[C.ACTION], np.stack([f[C.ACTION] for f in ep]))
    assert ds.frames(C.IMAGE_LEFT, earlier).shape == (3, 32, 32, 3)
    assert pq.read_metadata(root / "data/chunk-000/file-000.parquet").num_rows == ds.num_frames
    import av

    with av.open(str(root / f"videos/{C.IMAGE_LEFT}/chunk-000/file-000.mp4")) as c:
        assert sum(1 for p in c.demux(c.streams.video[0]) if p.dts is not None) == ds.num_frames


def test_multi_file_nan_names_the_episode_and_task_from_frames(tmp_path):
    root = tmp_path / "r"
    rng = np.random.default_rng(0)
    w = DatasetWriter.create(root, fps=30, features=robot_features(32), data_files_size_in_mb=1e-6)
    for e in range(3):
        for i in range(4):
            w.add_frame({**robot_frame(rng, i), "task": f"from frames {e}"})
        w.save_episode()
    w.close()
    ds = Dataset(root)
    assert ds.tasks == ["from frames 0", "from frames 1", "from frames 2"]
    p = root / "data/chunk-000/file-001.parquet"
    t = pq.read_table(p)
    act = np.stack(t.column(C.ACTION).to_pylist()).astype(np.float32)
    act[2, 0] = np.nan
    t = t.set_column(
        t.column_names.index(C.ACTION), C.ACTION, pa.array(act.tolist(), pa.list_(pa.float32(), 7))
    )
    pq.write_table(t, p)
    with pytest.raises(
        DatasetError, match=r"file-001.parquet: field 'action': NaN or inf at row 2 \(episode 1\)"
    ):
        Dataset(root).episode(0)
