import json

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.calib import save_calibration
from traj2action.cli.main import main
from traj2action.hand.detect import DetectorConfig, MediaPipeDetector, labels_mirrored, pick_hand
from traj2action.hand.mano import MEDIAPIPE_TO_MANO21, ManoLayer, load_mano
from traj2action.hand.reconstruct import (
    INTERPOLATED,
    MANO_POSE,
    VALID,
    ReconstructConfig,
    fill_gaps,
    reconstruct,
)
from traj2action.hand.session import load_session
from traj2action.hand.standin import STANDIN_PATH
from traj2action.hand.synthetic import synthetic_session, virtual_cameras


@pytest.fixture(scope="module")
def layer():
    return ManoLayer(load_mano(STANDIN_PATH))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, layer):
    root = tmp_path_factory.mktemp("hand")
    cams = virtual_cameras(3, image_size=(320, 240), focal=300.0)
    session, motion, det = synthetic_session(root / "session", layer, cams, 45, seed=3)
    save_calibration(root / "calibration.json", {c.name: c for c in cams})
    return root, session, motion, det, cams


def test_fill_gaps():
    v = np.array([[0.0], [np.nan], [np.nan], [3.0], [np.nan]])
    ok = np.isfinite(v[:, 0])
    np.testing.assert_allclose(fill_gaps(np.nan_to_num(v), ok, "interpolate")[:, 0], [0, 1, 2, 3, 3])
    np.testing.assert_allclose(fill_gaps(np.nan_to_num(v), ok, "hold")[:, 0], [0, 0, 0, 3, 3])
    with pytest.raises(ValueError, match="no valid frame"):
        fill_gaps(v, np.zeros(5, bool), "hold")


def test_cli_reconstruct_end_to_end(recorded):
    from traj2action.data import Dataset

    root, session, _, _, _ = recorded
    out = root / "dataset"
    argv = ["hand", "reconstruct", "--session", str(session), "--calib", str(root / "calibration.json")]
    assert main([*argv, "--out", str(out), "--report", str(root / "report")]) == 0
    assert (root / "report" / "episode_000000.png").stat().st_size > 10_000
    ds = Dataset(out)
    assert ds.num_episodes == 1 and ds.num_frames == 45
    ep = ds.episode(0)
    ok = ep[VALID].reshape(-1).astype(bool)
    np.testing.assert_array_equal(ep[INTERPOLATED].reshape(-1).astype(bool), ~ok)
    truth = load_session(session).ground_truth()["endpoint"]
    err = np.linalg.norm(ep[C.TRAJECTORY_STATE] - truth, axis=-1)
    assert np.median(err[ok]) < 0.006, np.median(err[ok])
    assert ep[C.HAND_KEYPOINTS_3D].shape == (45, 21, 3) and ep[MANO_POSE].shape == (45, 48)
    left = ds.frames(f"{C.IMAGE_PREFIX}left", 0)
    assert left.shape == (45, 240, 320, 3)
    assert json.loads((out / "meta" / "info.json").read_text())["embodiment"] == "human"


def test_detector_path_and_calibration_mismatch(recorded, layer, tmp_path):
    from traj2action.calib import CalibrationError, Camera

    _, session, _, det, cams = recorded
    s = load_session(session)

    class ReplayDetector:
        """Returns the fake detections for the frame at the given timestamp (MediaPipe order)."""

        def __init__(self, v):
            self.v = v

        def detect(self, image, timestamp_ms):
            assert image.shape == (240, 320, 3)
            kp = det[round(timestamp_ms * 30 / 1000), self.v][list(MEDIAPIPE_TO_MANO21)]
            return None if kp[0, 2] == 0 else np.nan_to_num(kp)

    names = [c.name for c in cams]
    cfg = ReconstructConfig(use_session_keypoints=False)
    summary = reconstruct(
        [s],
        {c.name: c for c in cams},
        layer,
        tmp_path / "ds",
        cfg,
        lambda n: ReplayDetector(names.index(n)),
        progress=False,
    )
    assert summary["episodes"][0]["fitted_frames"] > 38 and not summary["skipped"]
    wrong = {
        c.name: Camera(
            name=c.name, image_size=(640, 480), K=c.K, dist=c.dist, T_world_camera=c.T_world_camera
        )
        for c in cams
    }
    with pytest.raises(CalibrationError, match="records 320x240 frames but was calibrated at 640x480"):
        reconstruct([s], wrong, layer, tmp_path / "ds2", cfg, None, progress=False)
    with pytest.raises(CalibrationError, match=r"cameras \['cam2'\] are not in the calibration"):
        reconstruct([s], {c.name: c for c in cams[:2]}, layer, tmp_path / "ds3", cfg, None, progress=False)


def test_mediapipe_model_missing_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.task"):
        MediaPipeDetector(DetectorConfig(model_path=str(tmp_path / "nope.task")))


def test_pick_hand_undoes_each_interfaces_labelling():
    uv = np.zeros((21, 2))
    hands = [("Left", 0.9, uv), ("Right", 0.95, uv + 1)]
    # The legacy solution assumes selfie images: on an unmirrored image its "Left" is a real right hand.
    score, got = pick_hand(hands, "right", labels_mirrored("legacy", images_mirrored=False))
    assert score == 0.9 and np.all(got == 0)
    # The Tasks API labels what it sees: its "Right" is the right hand, unless the image is mirrored.
    assert pick_hand(hands, "right", labels_mirrored("tasks", images_mirrored=False))[0] == 0.95
    assert pick_hand(hands, "right", labels_mirrored("tasks", images_mirrored=True))[0] == 0.9
    assert pick_hand([("Left", 0.9, uv)], "left", labels_mirrored("legacy", False)) is None
