"""The hand pipeline from pixels: the model bundle built offline from the installed MediaPipe, handedness
with both MediaPipe interfaces, and rendered sessions reconstructed end to end against the true endpoint."""

import zipfile

import numpy as np
import pytest

from traj2action.hand.detect import BUNDLE_FILES, DetectorConfig, MediaPipeDetector, landmarker_bundle
from traj2action.hand.mano import MEDIAPIPE_TO_MANO21, ManoLayer, load_mano
from traj2action.hand.render import motion_vertices, render_mesh, rendered_session, rig_cameras, table_image
from traj2action.hand.standin import STANDIN_PATH
from traj2action.hand.synthetic import hand_motion

mp = pytest.importorskip("mediapipe", reason="the [hand] extra is not installed (docs/hand.md)")


@pytest.fixture(scope="module")
def layer():
    return ManoLayer(load_mano(STANDIN_PATH))


@pytest.fixture(scope="module")
def views(layer):
    """Eight frames of the stand-in right hand from the first rig camera, with the true MediaPipe-order
    pixels of each."""
    cam = rig_cameras(3)[0]
    motion = hand_motion(layer, 8, seed=0, reach=0.06)
    background = table_image(cam.image_size)
    images = [render_mesh(v, layer.faces, cam, background) for v in motion_vertices(layer, motion)]
    truth = [cam.project(kp)[list(MEDIAPIPE_TO_MANO21)] for kp in motion.keypoints_3d]
    return images, truth


def test_the_bundle_is_built_from_the_installed_package_once(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJ2ACTION_CACHE", str(tmp_path))
    path = landmarker_bundle()
    assert path.is_relative_to(tmp_path) and zipfile.is_zipfile(path)
    assert sorted(zipfile.ZipFile(path).namelist()) == sorted(BUNDLE_FILES)
    stamp = path.stat().st_mtime_ns
    assert landmarker_bundle() == path and path.stat().st_mtime_ns == stamp  # reused, not rebuilt


def test_rendering_is_deterministic(layer):
    cam = rig_cameras(1)[0]
    verts = motion_vertices(layer, hand_motion(layer, 1, seed=3, reach=0.06))[0]
    a = render_mesh(verts, layer.faces, cam, table_image(cam.image_size))
    b = render_mesh(verts, layer.faces, cam, table_image(cam.image_size))
    assert np.array_equal(a, b) and (a != table_image(cam.image_size)).any(axis=-1).sum() > 2000


@pytest.mark.parametrize("api", ["tasks", "legacy"])
def test_both_interfaces_keep_the_right_hand_and_its_good_detections(views, api):
    """The Tasks API labels a right hand in an unmirrored image "Right" in its good detections, the legacy
    solution "Left" (it assumes a selfie); undoing each interface's own convention keeps the well-fitting
    detections as the right hand, and what is left over as "left" fits worse and is rarer."""
    images, truth = views

    def errors(hand):
        det = MediaPipeDetector(DetectorConfig(api=api), hand)
        out = []
        for t, img in enumerate(images):
            kp = det.detect(img, 33 * t)
            if kp is not None:
                assert kp.shape == (21, 3)
                out.append(np.median(np.linalg.norm(kp[:, :2] - truth[t], axis=1)))
        det.close()
        return out

    right, left = errors("right"), errors("left")
    assert len(right) >= len(images) // 2 and np.median(right) < 15.0  # px, on a 640x480 view
    assert len(left) < len(right) and (not left or np.median(left) > np.median(right))


def test_bad_detector_input_is_refused(views):
    det = MediaPipeDetector(DetectorConfig(), "right")
    with pytest.raises(ValueError, match="RGB uint8"):
        det.detect(views[0][0].astype(np.float32), 0)
    with pytest.raises(ValueError, match=r"detector\.api"):
        MediaPipeDetector(DetectorConfig(api="mediapipe2"))


def test_pixels_to_endpoint_on_a_rendered_session(layer, tmp_path):
    """The whole chain from pixels: rendered views -> MediaPipe -> multi-view fit -> endpoint (mm)."""
    from traj2action.hand.reconstruct import ReconstructConfig, fit_session
    from traj2action.hand.session import load_session

    cams = rig_cameras(3)
    path, _ = rendered_session(tmp_path / "s", layer, cams, num_frames=8, seed=0)
    session = load_session(path)
    assert session.keypoints_2d() is None  # nothing but pixels
    cfg = ReconstructConfig()
    result = fit_session(
        session, {c.name: c for c in cams}, layer, cfg, lambda _c: MediaPipeDetector(cfg.detector)
    )
    truth = np.load(path / "ground_truth.npz")["endpoint"]
    ok = result.fit.valid
    err_mm = 1000 * np.linalg.norm(result.arrays.endpoint[ok] - truth[ok], axis=1)
    assert ok.sum() >= 5
    assert np.median(err_mm) < 80.0  # the stand-in's tube fingers cost MediaPipe ~2 cm at the tips
