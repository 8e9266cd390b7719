import json

import cv2
import numpy as np
import pytest

from traj2action.calib import CalibrationError, Camera, load_calibration, save_calibration
from traj2action.calib.board import default_board, load_board, save_board
from traj2action.calib.extrinsics import calibrate_extrinsics, detect_tags
from traj2action.calib.render import render_tag_board
from traj2action.cli.main import main
from traj2action.geometry import matrix_to_axis_angle
from traj2action.hand.synthetic import look_at

K = np.array([[900.0, 0, 639.5], [0, 900.0, 359.5], [0, 0, 1]])
EYES = [(0.6, -0.5, 0.6), (0.9, 0.05, 0.7), (0.55, 0.55, 0.65)]


def _truth(board):
    cams = {}
    for i, eye in enumerate(EYES):
        pose = board.T_world_board @ look_at(eye, (0.03 * i, -0.02, 0.0))
        dist = np.array([-0.25, 0.08, 0.001, -0.001, 0.0]) if i == 1 else np.zeros(5)  # one strong lens
        cams[f"cam{i}"] = Camera(name=f"cam{i}", image_size=(1280, 720), K=K, dist=dist, T_world_camera=pose)
    return cams


def _errors(est, truth):
    dp = np.linalg.norm(est.T_world_camera[:3, 3] - truth.T_world_camera[:3, 3])
    da = np.degrees(
        np.linalg.norm(matrix_to_axis_angle(est.T_world_camera[:3, :3] @ truth.T_world_camera[:3, :3].T))
    )
    return dp, da


@pytest.fixture(scope="module")
def scene():
    board = default_board()
    # The board sits 2 cm above a table, turned by 30 degrees about the world z axis.
    pose = np.eye(4)
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [0.5, 0.0, 0.02]
    from dataclasses import replace

    board = replace(board, T_world_board=pose)
    truth = _truth(board)
    images = {n: render_tag_board(board, cam, seed=i) for i, (n, cam) in enumerate(truth.items())}
    return board, truth, images


def test_board_layout_round_trip(tmp_path):
    board = default_board()
    assert len(board.tags) == 5 and board.tag_size_m == 0.07
    centres = np.array([t[1:] for t in board.tags])
    np.testing.assert_allclose(np.unique(centres[:, 0]), [-0.091, 0.0, 0.091], atol=1e-12)  # 70 mm + 21 mm
    corners = board.tag_corners()
    assert corners[1][0, 0] - corners[0][1, 0] == pytest.approx(2 * 0.091 - 0.07)  # row neighbours' gap
    loaded = load_board(save_board(tmp_path / "b.json", board))
    assert loaded.tags == board.tags and loaded.tag_size_m == board.tag_size_m
    corners = board.tag_corners()[2]
    np.testing.assert_allclose(corners[0], [-0.035, 0.035, 0])  # top-left as printed (y up)
    np.testing.assert_allclose(corners[2], [0.035, -0.035, 0])


def test_extrinsics_within_2mm_and_0_2deg(scene):
    board, truth, images = scene
    dets = [detect_tags([images[n]], board, n) for n in truth]
    assert all(sorted(d.corners) == [0, 1, 2, 3, 4] for d in dets)
    intr = {n: Camera(name=n, image_size=c.image_size, K=c.K, dist=c.dist) for n, c in truth.items()}
    res = calibrate_extrinsics(dets, intr, board)
    for n, cam in res.cameras.items():
        dp, da = _errors(cam, truth[n])
        assert dp < 0.002 and da < 0.2, (n, dp, da)
        assert cam.reprojection_error_px < 0.3
    refined = calibrate_extrinsics(dets, intr, board, refine_tags=True)
    for n, cam in refined.cameras.items():
        dp, da = _errors(cam, truth[n])
        assert dp < 0.002 and da < 0.2, (n, dp, da)
        assert all(np.abs(o[:2]).max() < 0.002 for o in refined.tag_offsets.values())


def test_too_few_tags_and_size_mismatch(scene):
    board, _, images = scene
    img = images["cam0"].copy()
    dets = detect_tags([img], board, "cam0")
    keep = dict(list(dets.corners.items())[:1])
    one = type(dets)(camera="cam0", image_size=dets.image_size, corners=keep)
    intr = {"cam0": Camera(name="cam0", image_size=(1280, 720), K=K, dist=np.zeros(5))}
    with pytest.raises(CalibrationError, match=r"sees 1 board tag\(s\)"):
        calibrate_extrinsics([one], intr, board)
    with pytest.raises(CalibrationError, match="calibrated at 640x480"):
        calibrate_extrinsics(
            [dets], {"cam0": Camera(name="cam0", image_size=(640, 480), K=K, dist=np.zeros(5))}, board
        )
    with pytest.raises(CalibrationError, match="image 1 is 640x360"):
        detect_tags([img, cv2.resize(img, (640, 360))], board, "cam0")


def test_cli_end_to_end(tmp_path, scene, capsys):
    board, truth, images = scene
    (tmp_path / "board").mkdir()
    for n, img in images.items():
        cv2.imwrite(str(tmp_path / "board" / f"{n}.png"), img)
    save_board(tmp_path / "board.json", board)
    save_calibration(
        tmp_path / "intr.json",
        {n: Camera(name=n, image_size=c.image_size, K=c.K, dist=c.dist) for n, c in truth.items()},
    )
    out = tmp_path / "calib" / "calibration.json"
    args = [
        "calib",
        "extrinsics",
        "--images",
        str(tmp_path / "board"),
        "--intrinsics",
        str(tmp_path / "intr.json"),
    ]
    assert main([*args, "--board", str(tmp_path / "board.json"), "--out", str(out)]) == 0
    cams = load_calibration(out)
    for n, cam in cams.items():
        dp, da = _errors(cam, truth[n])
        assert dp < 0.002 and da < 0.2
    report = json.loads((out.parent / "calibration_report.json").read_text())
    assert report["cameras"]["cam1"]["tags_seen"] == [0, 1, 2, 3, 4]
    assert all((out.parent / f"overlay_{n}.png").exists() for n in truth)
    # A camera whose images are missing is named in the error.
    assert main([*args, "--out", str(out), "--cameras", "cam0", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_cli_board_print(tmp_path):
    from PIL import Image

    assert (
        main(
            [
                "calib",
                "board",
                "--out",
                str(tmp_path / "b.json"),
                "--print",
                str(tmp_path / "b.png"),
                "--dpi",
                "100",
            ]
        )
        == 0
    )
    assert load_board(tmp_path / "b.json").ids == [0, 1, 2, 3, 4]
    printed = Image.open(tmp_path / "b.png")
    assert round(printed.info["dpi"][0]) == 100
    det = detect_tags([np.asarray(printed)], default_board(), "print")
    assert sorted(det.corners) == [0, 1, 2, 3, 4]
    side = np.linalg.norm(det.corners[2][0][1] - det.corners[2][0][0])
    assert side == pytest.approx(0.07 / 0.0254 * 100, abs=1.5)  # 70 mm at 100 dpi
