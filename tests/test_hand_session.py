import json

import numpy as np
import pytest

from traj2action.hand.session import SessionError, SessionMeta, SessionWriter, find_sessions, load_session


def _meta(**kw):
    base = dict(fps=30.0, task="pick", static_cameras=("a", "b"), left_camera="a", ego_camera="ego")
    return SessionMeta(**{**base, **kw})


def _write(root, n=5, ts_b=None):
    w = SessionWriter(root, _meta())
    rng = np.random.default_rng(0)
    for i in range(n):
        frames = {c: np.full((32, 48, 3), 20 * i, np.uint8) for c in ("a", "b", "ego")}
        frames["a"][:4, :4] = rng.integers(0, 255, (4, 4, 3))
        w.add(frames, i / 30.0)
    kp = {c: np.zeros((n, 21, 3)) for c in ("a", "b")}
    return w.close(keypoints_2d=kp, ground_truth={"endpoint": np.zeros((n, 3))})


def test_round_trip(tmp_path):
    root = _write(tmp_path / "s")
    s = load_session(root)
    assert s.meta == _meta()
    assert s.num_frames == 5
    assert set(s.cameras) == {"a", "b", "ego"}
    frames = list(s.synced_frames(["a", "ego"]))
    assert len(frames) == 5
    assert frames[3]["ego"].shape == (32, 48, 3)
    assert abs(int(frames[3]["ego"].mean()) - 60) <= 2  # lossy codec, constant colour survives
    assert s.keypoints_2d()["b"].shape == (5, 21, 3)
    assert find_sessions(tmp_path) == [root]


def test_sync_marks_missing_frames(tmp_path):
    root = _write(tmp_path / "s")
    np.save(root / "b" / "timestamps.npy", np.array([0.0, 1, 2, 3, 4]) / 30 + np.array([0, 0, 0.03, 0, 0]))
    idx = load_session(root).sync()
    np.testing.assert_array_equal(idx["a"], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(idx["b"], [0, 1, -1, 3, 4])


def test_frame_folder_and_bad_inputs(tmp_path):
    import cv2

    root = tmp_path / "s"
    for cam in ("a", "b"):
        (root / cam / "frames").mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(root / cam / "frames" / f"{i:06d}.png"), np.full((8, 8, 3), i, np.uint8))
    meta = _meta(ego_camera=None).to_json()
    (root / "session.json").write_text(json.dumps(meta))
    assert load_session(root).num_frames == 3
    np.save(root / "b" / "timestamps.npy", np.zeros(2))
    with pytest.raises(SessionError, match="2 timestamps for 3 frames"):
        load_session(root)
    (root / "session.json").write_text(json.dumps({**meta, "left_camera": "zzz"}))
    with pytest.raises(SessionError, match="left_camera"):
        load_session(root)
    (root / "session.json").write_text("{not json")
    with pytest.raises(SessionError, match="not valid JSON"):
        load_session(root)
    with pytest.raises(SessionError, match="already exists"):
        SessionWriter(root, _meta())
    odd = SessionWriter(tmp_path / "odd", _meta())
    with pytest.raises(ValueError, match=r"camera 'a': H\.264 needs even frame sizes, got 33x32"):
        odd.add({c: np.zeros((32, 33, 3), np.uint8) for c in ("a", "b", "ego")}, 0.0)
