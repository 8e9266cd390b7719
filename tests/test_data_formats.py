"""Datasets not written by us: a LeRobot v3.0 dataset built by hand in LeRobot's exact layout (LeRobot
itself cannot be installed here: it needs torchvision), the v2.1 layout, and every kind of bad input."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from traj2action import constants as C
from traj2action.cli.main import main
from traj2action.data import Dataset, DatasetError, DatasetWriter
from traj2action.data.io import numpy_to_arrow
from traj2action.data.synthetic import write_synthetic
from traj2action.data.video import encode_frames, video_info
from traj2action.data.writer import tasks_table

CAM = "observation.images.laptop"


def _frames(n, size=32, base=0):
    return np.stack([np.full((size, size, 3), (base + 9 * i) % 250, np.uint8) for i in range(n)])


def lerobot_v3_fixture(root, lengths=(6, 4), with_action=True, encoder=None, split_meta=False):
    """What LeRobot v3.0 writes for a so100-like dataset: no embodiment key, no collection times."""
    fps = 30
    feats = {
        CAM: {
            "dtype": "video",
            "shape": [32, 32, 3],
            "names": ["height", "width", "channels"],
            "info": video_info(32, 32, fps, encoder or "libsvtav1"),
        },
        "observation.state": {"dtype": "float32", "shape": [6], "names": [f"j{i}" for i in range(6)]},
        C.TRAJECTORY_STATE: {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
    }
    if with_action:
        feats["action"] = {"dtype": "float32", "shape": [6], "names": [f"j{i}" for i in range(6)]}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    n = sum(lengths)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "so100",
        "total_episodes": len(lengths),
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": feats,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    pq.write_table(tasks_table(["grab the cube"]), root / "meta/tasks.parquet")
    rng = np.random.default_rng(0)
    cols = {
        "observation.state": rng.normal(size=(n, 6)).astype(np.float32),
        C.TRAJECTORY_STATE: rng.normal(size=(n, 3)).astype(np.float32),
        "action": rng.normal(size=(n, 6)).astype(np.float32),
        "timestamp": np.concatenate([np.arange(k) / fps for k in lengths]).astype(np.float32),
        "frame_index": np.concatenate([np.arange(k) for k in lengths]),
        "episode_index": np.concatenate([np.full(k, e) for e, k in enumerate(lengths)]),
        "index": np.arange(n),
        "task_index": np.zeros(n, np.int64),
    }
    table = pa.table(
        {k: numpy_to_arrow(v, feats[k]["dtype"], feats[k]["shape"]) for k, v in cols.items() if k in feats}
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    vid = root / f"videos/{CAM}/chunk-000/file-000.mp4"
    vid.parent.mkdir(parents=True)
    encode_frames(vid, _frames(n), fps, encoder)  # both episodes in one file, back to back
    starts = np.cumsum([0, *lengths])
    eps = {
        "episode_index": list(range(len(lengths))),
        "tasks": [["grab the cube"]] * len(lengths),
        "length": list(lengths),
        "data/chunk_index": [0] * len(lengths),
        "data/file_index": [0] * len(lengths),
        "dataset_from_index": starts[:-1].tolist(),
        "dataset_to_index": starts[1:].tolist(),
        f"videos/{CAM}/chunk_index": [0] * len(lengths),
        f"videos/{CAM}/file_index": [0] * len(lengths),
        f"videos/{CAM}/from_timestamp": (starts[:-1] / fps).tolist(),
        f"videos/{CAM}/to_timestamp": (starts[1:] / fps).tolist(),
        "stats/observation.state/mean": [[0.0] * 6] * len(lengths),
        "meta/episodes/chunk_index": [0] * len(lengths),
        "meta/episodes/file_index": [0] * len(lengths),
    }
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    if split_meta:  # one metadata file per episode, as LeRobot does when a file grows past its size limit
        eps["meta/episodes/file_index"] = list(range(len(lengths)))
        table = pa.table(eps)
        for e in range(len(lengths)):
            pq.write_table(table.slice(e, 1), root / f"meta/episodes/chunk-000/file-{e:03d}.parquet")
    else:
        pq.write_table(pa.table(eps), root / "meta/episodes/chunk-000/file-000.parquet")
    return cols


def test_reads_lerobot_v3_dataset(tmp_path, capsys):
    root = tmp_path / "lerobot"
    cols = lerobot_v3_fixture(root)
    ds = Dataset(root)
    assert (
        ds.embodiment == "robot" and ds.robot_type == "so100" and ds.num_episodes == 2 and ds.num_frames == 10
    )
    assert ds.episodes[0]["collect_time_s"] is None and ds.episodes[1]["reset_time_s"] is None
    np.testing.assert_array_equal(ds.episode(1)["action"], cols["action"][6:])
    got = ds.frames(CAM, 1)
    assert got.shape == (4, 32, 32, 3)
    assert np.abs(got.astype(int) - _frames(10)[6:]).mean() < 6
    assert main(["dataset", "info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "unknown" in out and "grab the cube" in out
    # we can append to it; LeRobot's columns stay, ours are added
    w = DatasetWriter.open(root)
    for _ in range(3):
        w.add_frame(
            {
                CAM: _frames(1)[0],
                "observation.state": np.zeros(6),
                C.TRAJECTORY_STATE: np.ones(3),
                "action": np.zeros(6),
            }
        )
    w.save_episode("grab the cube", collect_time_s=5.0, reset_time_s=1.0)
    w.close()
    ds = Dataset(root)
    assert (
        ds.num_episodes == 3
        and ds.episodes[2]["collect_time_s"] == 5.0
        and ds.episodes[0]["collect_time_s"] is None
    )
    assert ds.frames(CAM, 2).shape == (3, 32, 32, 3) and ds.frames(CAM, 0).shape == (6, 32, 32, 3)
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert "stats/observation.state/mean" in eps.column_names


def test_append_to_h264_lerobot_dataset_with_split_metadata(tmp_path):
    root = tmp_path / "lerobot_h264"
    lerobot_v3_fixture(root, encoder="libx264", split_meta=True)
    w = DatasetWriter.open(root)
    for _ in range(3):
        w.add_frame(
            {
                CAM: _frames(1)[0],
                "observation.state": np.zeros(6),
                C.TRAJECTORY_STATE: np.ones(3),
                "action": np.zeros(6),
            }
        )
    w.save_episode("grab the cube")
    w.close()
    # our encoder differs from the file's codec: the new episode goes to a new file, the old one is untouched
    assert (root / f"videos/{CAM}/chunk-000/file-001.mp4").exists()
    # only the metadata file of the newest episode was rewritten
    assert sorted(p.name for p in (root / "meta/episodes/chunk-000").iterdir()) == [
        "file-000.parquet",
        "file-001.parquet",
    ]
    ds = Dataset(root)
    assert ds.num_episodes == 3
    assert ds.frames(CAM, 0).shape == (6, 32, 32, 3) and ds.frames(CAM, 2).shape == (3, 32, 32, 3)
    assert np.abs(ds.frames(CAM, 1).astype(int) - _frames(10)[6:]).mean() < 6


def test_embodiment_inferred_without_action(tmp_path):
    root = tmp_path / "lerobot_human"
    lerobot_v3_fixture(root, with_action=False)
    assert Dataset(root).embodiment == "human"


def test_string_features_are_skipped(tmp_path):
    root = tmp_path / "strings"
    lerobot_v3_fixture(root)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["language_instruction"] = {"dtype": "string", "shape": [1], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    ds = Dataset(root)
    assert "language_instruction" not in ds.episode(0) and ds.num_frames == 10


def v21_fixture(root, lengths=(5, 7)):
    fps = 30
    feats = {
        CAM: {
            "dtype": "video",
            "shape": [32, 32, 3],
            "names": ["height", "width", "channels"],
            "info": video_info(32, 32, fps, "libx264"),
        },
        "observation.state": {"dtype": "float32", "shape": [8], "names": None},
        C.TRAJECTORY_STATE: {"dtype": "float32", "shape": [3], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v2.1",
        "robot_type": "franka",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 2,
        "total_videos": len(lengths),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": feats,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(
        '{"task_index": 0, "task": "pour"}\n{"task_index": 1, "task": "stack"}\n'
    )
    (root / "meta/episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": [["pour", "stack"][e % 2]], "length": n}) + "\n"
            for e, n in enumerate(lengths)
        )
    )
    (root / "meta/episodes_stats.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "stats": {"action": {"mean": [0.0] * 7}}}) + "\n"
            for e in range(len(lengths))
        )
    )
    rng = np.random.default_rng(2)
    start = 0
    want = []
    for e, n in enumerate(lengths):
        cols = {
            "observation.state": rng.normal(size=(n, 8)).astype(np.float32),
            C.TRAJECTORY_STATE: rng.normal(size=(n, 3)).astype(np.float32),
            "action": rng.normal(size=(n, 7)).astype(np.float32),
            "timestamp": (np.arange(n) / fps).astype(np.float32),
            "frame_index": np.arange(n),
            "episode_index": np.full(n, e),
            "index": np.arange(start, start + n),
            "task_index": np.full(n, e % 2),
        }
        p = root / f"data/chunk-000/episode_{e:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(
            pa.table({k: numpy_to_arrow(v, feats[k]["dtype"], feats[k]["shape"]) for k, v in cols.items()}), p
        )
        v = root / f"videos/chunk-000/{CAM}/episode_{e:06d}.mp4"
        v.parent.mkdir(parents=True, exist_ok=True)
        encode_frames(v, _frames(n, base=50 * e), fps)
        start += n
        want.append(cols)
    return want


def test_reads_v21(tmp_path):
    root = tmp_path / "v21"
    want = v21_fixture(root)
    ds = Dataset(root)
    assert ds.version == "v2.1" and ds.embodiment == "robot" and ds.tasks == ["pour", "stack"]
    assert ds.num_episodes == 2 and ds.num_frames == 12
    np.testing.assert_array_equal(ds.episode(1)["action"], want[1]["action"])
    assert ds.episode_task(1) == "stack"
    f = ds.frames(CAM, 1)
    assert f.shape == (7, 32, 32, 3) and np.abs(f.astype(int) - _frames(7, base=50)).mean() < 6
    with pytest.raises(DatasetError, match=r"v3\.0"):
        DatasetWriter.open(root)


# ---------------------------------------------------------------------------------------------- bad input
@pytest.fixture
def good(tmp_path):
    return write_synthetic(tmp_path / "ds", "robot", episodes=3, length=12, image_size=32)


def test_missing_meta_files(good):
    (good / "meta/tasks.parquet").unlink()
    with pytest.raises(DatasetError, match=r"meta/tasks.parquet: parquet file is missing"):
        Dataset(good)
    shutil.rmtree(good / "meta/episodes")
    (good / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"meta/info.json: metadata file is missing"):
        Dataset(good)


def test_missing_episodes_meta(good):
    shutil.rmtree(good / "meta/episodes")
    with pytest.raises(DatasetError, match=r"meta/episodes: episode metadata is missing"):
        Dataset(good)


def test_bad_info_json(good):
    (good / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetError, match=r"info\.json: not valid JSON"):
        Dataset(good)


def test_truncated_parquet(good):
    p = good / "data/chunk-000/file-000.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    ds = Dataset(good)  # metadata is intact
    with pytest.raises(DatasetError, match=r"file-000.parquet: cannot read parquet"):
        ds.episode(0)


def test_corrupt_parquet_meta(good):
    (good / "meta/episodes/chunk-000/file-000.parquet").write_bytes(b"garbage" * 10)
    with pytest.raises(DatasetError, match=r"meta/episodes/chunk-000/file-000.parquet: cannot read parquet"):
        Dataset(good)


def test_truncated_mp4(good):
    p = good / f"videos/{C.IMAGE_LEFT}/chunk-000/file-000.mp4"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    ds = Dataset(good)
    with pytest.raises(DatasetError, match=rf"file-000.mp4: field '{C.IMAGE_LEFT}'"):
        ds.frames(C.IMAGE_LEFT, 2)


def test_garbage_mp4(good):
    p = good / f"videos/{C.IMAGE_EGO}/chunk-000/file-000.mp4"
    p.write_bytes(b"\x00" * 1000)
    with pytest.raises(DatasetError, match=rf"file-000.mp4: field '{C.IMAGE_EGO}'"):
        Dataset(good).frames(C.IMAGE_EGO, 0)


def test_wrong_feature_shape_on_disk(good):
    info = json.loads((good / "meta/info.json").read_text())
    info["features"][C.STATE]["shape"] = [9]
    (good / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=rf"file-000.parquet: field '{C.STATE}': expected shape \(9,\)"):
        Dataset(good).episode(0)


def _set_action_on_disk(root, row, dim, value):
    """Overwrite one action value in the dataset's first data file, as damage would."""
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    act = np.stack(t.column(C.ACTION).to_pylist()).astype(np.float32)
    act[row, dim] = value
    t = t.set_column(t.column_names.index(C.ACTION), C.ACTION, numpy_to_arrow(act, "float32", [7]))
    pq.write_table(t, p)


def test_nan_on_disk(good):
    _set_action_on_disk(good, 20, 3, np.inf)
    with pytest.raises(
        DatasetError, match=r"file-000.parquet: field 'action': NaN or inf at row 20 \(episode 1\)"
    ):
        Dataset(good).column(C.ACTION)


def test_episode_index_gap(good):
    p = good / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    t = t.filter(pa.array([True, False, True]))
    pq.write_table(t, p)
    with pytest.raises(DatasetError, match=r"meta/episodes: field 'episode_index': .*missing \[1\]"):
        Dataset(good)


def test_missing_column(good):
    p = good / "data/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(p).drop_columns([C.TRAJECTORY_STATE]), p)
    with pytest.raises(DatasetError, match=rf"field '{C.TRAJECTORY_STATE}': column is missing"):
        Dataset(good).episode(0)


def test_unknown_version_and_bad_fps(good):
    info = json.loads((good / "meta/info.json").read_text())
    (good / "meta/info.json").write_text(json.dumps({**info, "fps": 0}))
    with pytest.raises(DatasetError, match="field 'fps'"):
        Dataset(good)
    (good / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DatasetError, match="field 'codebase_version'"):
        Dataset(good)


def test_reads_lerobot_image_features(tmp_path):
    """LeRobot's `image` dtype: PNG bytes in the parquet (HF Image struct), no mp4."""
    import cv2

    root = tmp_path / "images"
    lerobot_v3_fixture(root)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.wrist"] = {
        "dtype": "image",
        "shape": [16, 16, 3],
        "names": ["height", "width", "channel"],
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    imgs = [np.full((16, 16, 3), (10 * i, 0, 255 - 10 * i), np.uint8) for i in range(t.num_rows)]
    structs = [{"bytes": cv2.imencode(".png", im[..., ::-1])[1].tobytes(), "path": None} for im in imgs]
    t = t.append_column(
        "observation.images.wrist",
        pa.array(structs, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
    )
    pq.write_table(t, p)
    ds = Dataset(root)
    got = ds.frames("observation.images.wrist", 1)
    np.testing.assert_array_equal(got, np.stack(imgs[6:]))


# ---------------------------------------------------------------------------------------------- hostile
@pytest.mark.parametrize("field", ["data_path", "video_path"])
@pytest.mark.parametrize("template", ["../victim.txt", "/tmp/victim-{chunk_index}.txt", "data/{0.__class__}"])
def test_path_templates_outside_the_dataset_are_refused_for_reading_and_appending(good, field, template):
    """meta/info.json's templates never lead outside the dataset root: a writer appending to a dataset
    whose data_path was ``../victim.txt`` overwrote that file."""
    victim = good.parent / "victim.txt"
    victim.write_text("precious")
    info = json.loads((good / "meta/info.json").read_text())
    (good / "meta/info.json").write_text(json.dumps({**info, field: template}))
    with pytest.raises(DatasetError, match=rf"info\.json: field '{field}'"):
        ds = Dataset(good)
        ds.column(C.ACTION) if field == "data_path" else ds.frames(C.IMAGE_LEFT, 0)
    with pytest.raises(DatasetError, match=rf"field '{field}'"):
        w = DatasetWriter.open(good)
        for i in range(4):
            w.add_frame(_robot_frame(i))
        w.save_episode("pick")
    assert victim.read_text() == "precious"


def _robot_frame(i, size=32):
    from traj2action.data.synthetic import synthetic_episode, synthetic_image

    ep = synthetic_episode(np.random.default_rng(0), 8)
    frame = {k: v[i] for k, v in ep.items()}
    for j, cam in enumerate(C.CAMERAS):
        frame[f"{C.IMAGE_PREFIX}{cam}"] = synthetic_image(ep[C.TRAJECTORY_STATE][i], size, 60 * j)
    return frame


def test_duplicated_rows_of_an_episode_are_refused(good):
    p = good / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    pq.write_table(pa.concat_tables([t, t.slice(0, 12)]), p)  # episode 0's rows twice
    with pytest.raises(DatasetError, match=r"episode 0 has 24 rows, metadata says 12 \(duplicated"):
        Dataset(good).episode(0)


def test_frame_indices_must_count_from_zero(good):
    p = good / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    fi = np.asarray(t.column("frame_index").to_numpy()).copy()
    fi[1] = 0  # 0, 0, 2, 3, ...
    t = t.set_column(t.column_names.index("frame_index"), "frame_index", pa.array(fi))
    pq.write_table(t, p)
    with pytest.raises(DatasetError, match=r"field 'frame_index': episode 0's frame indices are not 0\.\.11"):
        Dataset(good).episode(0)


def test_a_declared_dtype_that_would_zero_the_values_is_refused(good):
    info = json.loads((good / "meta/info.json").read_text())
    info["features"][C.STATE]["dtype"] = "int64"
    (good / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=rf"field '{C.STATE}': stored as float32, but .* declares 'int64'"):
        Dataset(good).episode(0)
    info["features"][C.STATE]["dtype"] = "float128x"
    (good / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"unknown dtype 'float128x'"):
        Dataset(good).episode(0)


def test_absurd_physical_values_are_refused(good):
    _set_action_on_disk(good, 5, 0, 1e30)
    with pytest.raises(DatasetError, match=r"field 'action': \|value\| > 10000 at row 5 \(episode 0\)"):
        Dataset(good).column(C.ACTION)


def test_bit_flipped_mp4s_are_dataset_errors_naming_the_file(good):
    """Random bit flips anywhere in the file (200 damaged copies): each read gives the episode's frames or a
    DatasetError naming file and field (they gave IndexError, AttributeError, ValueError, UnicodeDecodeError)."""
    p = good / f"videos/{C.IMAGE_LEFT}/chunk-000/file-000.mp4"
    original = p.read_bytes()
    errors = 0
    for seed in range(200):
        raw = bytearray(original)
        rng = np.random.default_rng(seed)
        for i in rng.integers(0, len(raw), size=int(rng.integers(1, 20))):
            raw[i] ^= 1 << int(rng.integers(8))
        p.write_bytes(bytes(raw))
        ds = Dataset(good)
        for k in range(ds.num_episodes):
            try:
                frames = ds.frames(C.IMAGE_LEFT, k)
            except DatasetError as e:
                assert "file-000.mp4" in str(e) and C.IMAGE_LEFT in str(e)
                errors += 1
            else:  # damage the decoder survives still yields the episode's frames
                assert frames.shape == (12, 32, 32, 3)
    assert errors > 100


@pytest.mark.parametrize(
    "info_change, message",
    [
        (lambda i: [i], r"info\.json: must be a JSON object, got a list"),
        (lambda i: {**i, "features": []}, r"field 'features': must be a non-empty mapping"),
        (lambda i: {**i, "features": {}}, r"field 'features': must be a non-empty mapping"),
        (lambda i: {**i, "fps": float("nan")}, r"field 'fps': must be a positive finite number"),
        (lambda i: {**i, "fps": float("inf")}, r"field 'fps': must be a positive finite number"),
        (lambda i: {**i, "embodiment": "robott"}, r"field 'embodiment': 'robott' is not one of robot, human"),
        (
            lambda i: {**i, "features": {**i["features"], C.STATE: {"dtype": "float32", "shape": ["x"]}}},
            rf"field '{C.STATE}': shape must be a list of integers",
        ),
    ],
)
def test_damaged_info_json_is_a_dataset_error_naming_the_field(good, info_change, message):
    info = json.loads((good / "meta/info.json").read_text())
    (good / "meta/info.json").write_text(json.dumps(info_change(info)))
    with pytest.raises(DatasetError, match=message):
        Dataset(good)


def test_train_on_a_dataset_with_bad_json_names_the_file(good, tmp_path, capsys):
    (good / "meta/info.json").write_text('{"codebase_version": "v3.0", "fps": 30,')
    code = main(
        ["train", "--preset", "tiny", "--robot", str(good), "--out", str(tmp_path / "run"), "--steps", "1"]
    )
    assert code != 0
    err = capsys.readouterr().err
    assert "info.json" in err and "not valid JSON" in err and "Traceback" not in err


def test_dataset_and_checkpoint_files_honour_the_umask(tmp_path):
    """Written through temporary files, they still get 0666 less the umask (mkstemp made them 0600)."""
    import os
    import stat

    from traj2action.model import MODEL_PRESETS, build_policy, save_pretrained, unit_stats

    old = os.umask(0o022)
    try:
        root = write_synthetic(tmp_path / "ds", "robot", episodes=1, length=6, image_size=32)
        cfg = MODEL_PRESETS["tiny"]
        ckpt = save_pretrained(build_policy(cfg, unit_stats(cfg)), tmp_path / "ckpt")
    finally:
        os.umask(old)
    files = [p for d in (root, ckpt) for p in d.rglob("*") if p.is_file()]
    assert len(files) > 5
    assert {stat.S_IMODE(p.stat().st_mode) for p in files} == {0o644}, [
        (str(p), oct(stat.S_IMODE(p.stat().st_mode))) for p in files
    ]


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling interface")
def test_encoding_leaves_the_scheduling_policy_as_it_was(tmp_path):
    """SVT-AV1, run as root, turns the encoding thread real-time (SCHED_FIFO 99); a training run after
    ``sim collect`` in the same process then starved every other process of the machine."""
    from traj2action.data.video import append_episode, keep_scheduling

    before = os.sched_getscheduler(0), os.sched_getparam(0)
    frames = np.zeros((4, 16, 16, 3), np.uint8)
    encode_frames(tmp_path / "a.mp4", frames, 30)
    append_episode(tmp_path / "b.mp4", frames, 30, 0.0)
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
    with keep_scheduling():  # a policy change inside is undone; SCHED_BATCH needs no privilege
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        assert os.sched_getscheduler(0) == os.SCHED_BATCH
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
