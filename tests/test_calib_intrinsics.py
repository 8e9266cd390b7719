import json

import cv2
import numpy as np
import pytest

from traj2action.calib import CalibrationError, Camera, load_calibration, save_calibration
from traj2action.calib.intrinsics import PatternSpec, calibrate_intrinsics
from traj2action.calib.render import checkerboard_texture, render_plane
from traj2action.cli.main import main
from traj2action.geometry import axis_angle_to_matrix

K = np.array([[700.0, 0, 321.0], [0, 705.0, 238.0], [0, 0, 1]])


def _views(texture, to_px, centre, n=6, seed=0):
    cam = Camera(name="c", image_size=(640, 480), K=K, dist=np.zeros(5))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pose = np.eye(4)
        pose[:3, :3] = axis_angle_to_matrix(rng.normal(0, 0.35, 3))
        pose[:3, 3] = -pose[:3, :3] @ centre + [
            rng.normal(0, 0.04),
            rng.normal(0, 0.03),
            rng.uniform(0.5, 0.65),
        ]
        img = render_plane(texture, to_px, cam, pose).astype(float) + rng.normal(0, 2, (480, 640))
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


def test_checkerboard_recovers_camera_matrix():
    tex, to_px = checkerboard_texture(6, 9, 0.03, 2000)
    images = _views(tex, to_px, np.array([0.12, 0.075, 0.0]))
    cam, report = calibrate_intrinsics(images, PatternSpec("checkerboard", 6, 9, 0.03), "c")
    np.testing.assert_allclose(cam.K, K, rtol=0, atol=2.0)
    assert report["rms_px"] < 0.2 and not report["images_rejected"]


def test_charuco_recovers_camera_matrix():
    spec = PatternSpec("charuco", 5, 7, 0.04, 0.03, "5x5_100")
    board = spec.charuco_board()
    px_per_m = 3000
    tex = board.generateImage((int(7 * 0.04 * px_per_m), int(5 * 0.04 * px_per_m)))
    # generateImage puts the board's (0, 0) at the image's top-left corner, y down the image.
    to_px = np.array([[px_per_m, 0, -0.5], [0, px_per_m, -0.5], [0, 0, 1]])
    images = _views(tex, to_px, np.array([0.14, 0.10, 0.0]), seed=1)
    cam, report = calibrate_intrinsics(images, spec, "c")
    np.testing.assert_allclose(cam.K, K, rtol=0, atol=3.0)
    assert report["rms_px"] < 0.3


def test_bad_inputs(tmp_path):
    blank = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(CalibrationError, match="found in 0 of 3 images"):
        calibrate_intrinsics(blank, PatternSpec("checkerboard", 6, 9, 0.03), "c")
    with pytest.raises(CalibrationError, match=r"b\.png is 320x240"):
        calibrate_intrinsics(
            [blank[0], np.zeros((240, 320), np.uint8)],
            PatternSpec("checkerboard", 6, 9, 0.03),
            "c",
            ["a.png", "b.png"],
        )
    with pytest.raises(CalibrationError, match="marker size"):
        PatternSpec("charuco", 5, 7, 0.04, 0.05).charuco_board()


def test_cli_keeps_other_cameras(tmp_path):
    tex, to_px = checkerboard_texture(6, 9, 0.03, 2000)
    (tmp_path / "imgs").mkdir()
    for i, img in enumerate(_views(tex, to_px, np.array([0.12, 0.075, 0.0]), n=4, seed=2)):
        cv2.imwrite(str(tmp_path / "imgs" / f"{i}.png"), img)
    out = tmp_path / "intr.json"
    save_calibration(out, {"other": Camera(name="other", image_size=(10, 10), K=np.eye(3), dist=np.zeros(5))})
    argv = [
        "calib",
        "intrinsics",
        "--camera",
        "left",
        "--images",
        str(tmp_path / "imgs"),
        "--rows",
        "6",
        "--cols",
        "9",
    ]
    assert main([*argv, "--square-mm", "30", "--out", str(out)]) == 0
    cams = load_calibration(out)
    assert set(cams) == {"other", "left"} and cams["left"].image_size == (640, 480)
    assert json.loads(out.read_text())["format"] == "traj2action-calibration"
