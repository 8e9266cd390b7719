import json

import numpy as np
import pytest

from traj2action.calib import CalibrationError, Camera, load_calibration, save_calibration, select_cameras
from traj2action.hand.synthetic import look_at


def _cam():
    k = np.array([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]])
    return Camera(
        name="a",
        image_size=(640, 480),
        K=k,
        dist=np.array([0.1, -0.05, 0.001, 0.002, 0.01]),
        T_world_camera=look_at((1, 0.2, 0.8), (0.4, 0, 0.1)),
        reprojection_error_px=0.3,
    )


def test_round_trip_and_projection(tmp_path):
    cam = _cam()
    path = save_calibration(tmp_path / "c.json", {"a": cam})
    back = load_calibration(path)["a"]
    for f in ("K", "dist", "T_world_camera"):
        np.testing.assert_allclose(getattr(back, f), getattr(cam, f))
    assert back.image_size == (640, 480) and back.reprojection_error_px == 0.3
    pts = np.random.default_rng(0).normal([0.4, 0, 0.1], 0.05, size=(20, 3))
    uv = cam.project(pts)
    np.testing.assert_allclose(cam.undistort_pixels(uv), cam.project(pts, distort=False), atol=1e-3)
    homo = np.c_[pts, np.ones(20)] @ cam.projection.T
    np.testing.assert_allclose(homo[:, :2] / homo[:, 2:], cam.project(pts, distort=False), atol=1e-9)


def test_bad_files(tmp_path):
    with pytest.raises(CalibrationError, match="calibration file is missing"):
        load_calibration(tmp_path / "none.json")
    p = tmp_path / "c.json"
    p.write_text("{")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(p)
    p.write_text("[1, 2]")  # valid JSON, wrong shape: was an AttributeError
    with pytest.raises(CalibrationError, match="calibration file must be a JSON object, got a list"):
        load_calibration(p)
    good = json.loads(save_calibration(p, {"a": _cam()}).read_text())
    good["cameras"]["a"]["K"] = [[1, 0], [0, 1]]
    p.write_text(json.dumps(good))
    with pytest.raises(CalibrationError, match=r"camera 'a': field 'K' has shape \(2, 2\)"):
        load_calibration(p)
    good["cameras"]["a"]["K"] = _cam().K.tolist()
    good["cameras"]["a"]["T_world_camera"] = (2 * np.eye(4)).tolist()
    p.write_text(json.dumps(good))
    with pytest.raises(CalibrationError, match="not a rigid transform"):
        load_calibration(p)
    with pytest.raises(CalibrationError, match=r"cameras \['b'\] are not in the calibration"):
        select_cameras({"a": _cam()}, ["a", "b"])
