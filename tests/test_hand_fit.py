import numpy as np
import pytest
import torch

from traj2action.geometry import hand_endpoint as endpoint
from traj2action.hand.fit import FitConfig, MultiViewFitter, cosine_lr, kabsch, triangulate
from traj2action.hand.mano import ManoLayer, load_mano
from traj2action.hand.standin import STANDIN_PATH
from traj2action.hand.synthetic import fake_detections, hand_motion, virtual_cameras


@pytest.fixture(scope="module")
def layer():
    return ManoLayer(load_mano(STANDIN_PATH))


@pytest.fixture(scope="module")
def cams():
    return virtual_cameras(3, distortion=(0.05, -0.02, 0.0, 0.0, 0.0))


def test_cosine_lr():
    assert cosine_lr(0, 20, 0.14, 0.08) == pytest.approx(0.14)
    assert cosine_lr(19, 20, 0.14, 0.08) == pytest.approx(0.08)
    assert cosine_lr(0, 1, 0.14, 0.08) == pytest.approx(0.08)


def test_triangulate_exact_and_masked(cams):
    pts = np.random.default_rng(0).normal([0.5, 0, 0.15], 0.1, size=(7, 3))
    proj = np.stack([c.projection for c in cams])
    uv = np.stack([c.project(pts, distort=False) for c in cams], axis=1)  # (7, V, 2)
    w = np.ones((7, 3))
    w[0, 0] = 0  # still two views
    w[1, :2] = 0  # one view: not triangulated
    x, ok = triangulate(proj, uv, w)
    np.testing.assert_array_equal(ok, [True, False, True, True, True, True, True])
    np.testing.assert_allclose(x[ok], pts[ok], atol=1e-9)


def test_kabsch():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(6, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r = q * np.sign(np.linalg.det(q))
    r_hat, t_hat = kabsch(src, src @ r.T + [1, 2, 3])
    np.testing.assert_allclose(r_hat, r, atol=1e-12)
    np.testing.assert_allclose(t_hat, [1, 2, 3], atol=1e-12)


def test_fit_accuracy_with_noise_and_missing(layer, cams):
    torch.manual_seed(0)
    gt = hand_motion(layer, 90, seed=1)
    det = fake_detections(gt.keypoints_3d, cams, noise_px=2.0, missing=0.1, seed=2)
    res = MultiViewFitter(layer, cams).fit(det)
    ok = res.valid
    assert 0.9 < ok.mean() < 1.0
    err = np.linalg.norm(res.endpoint[ok] - endpoint(gt.keypoints_3d[ok]), axis=-1)
    assert np.median(err) < 0.005, np.median(err)
    assert np.median(res.reprojection_error_px[ok]) < 3.5  # 2 px noise per axis: RMS floor ~2.8 px
    # Frames below two usable views are flagged, not invented.
    usable = (det[..., 2] > 0.3).sum(-1) >= 8
    np.testing.assert_array_equal(ok, usable.sum(-1) >= 2)
    assert np.all(np.isnan(res.keypoints_3d[~ok]))


def test_noiseless_fit_is_tight(layer, cams):
    gt = hand_motion(layer, 30, seed=4)
    det = fake_detections(gt.keypoints_3d, cams, noise_px=0.0, missing=0.0)
    res = MultiViewFitter(layer, cams, FitConfig(iterations_later=40)).fit(det)
    err = np.linalg.norm(res.keypoints_3d - gt.keypoints_3d, axis=-1)
    assert np.median(err) < 0.002


def test_bad_shapes(layer, cams):
    with pytest.raises(ValueError, match=r"keypoints_2d must be \(T, 3, 21, 3\)"):
        MultiViewFitter(layer, cams).fit(np.zeros((4, 2, 21, 3)))
    res = MultiViewFitter(layer, cams).fit(np.zeros((4, 3, 21, 3)))  # nothing detected anywhere
    assert not res.valid.any() and np.all(res.num_views == 0)


def test_robust_penalty_resists_a_wrong_view(layer):
    cams = virtual_cameras(4)
    gt = hand_motion(layer, 60, seed=5)
    det = fake_detections(gt.keypoints_3d, cams, 2.0, 0.0, seed=6)
    rng = np.random.default_rng(7)
    bad = rng.random(60) < 0.3  # view 0 reports a wrong hand: shifted 60 px, fingers shuffled
    det[bad, 0, :, :2] += 60
    det[bad, 0, 1:, :2] = det[bad, 0, 1:, :2][:, rng.permutation(20)]
    truth = endpoint(gt.keypoints_3d[bad])
    plain = MultiViewFitter(layer, cams).fit(det)
    robust = MultiViewFitter(layer, cams, FitConfig(robust_px=20.0)).fit(det)
    err_plain = np.median(np.linalg.norm(plain.endpoint[bad] - truth, axis=-1))
    err_robust = np.median(np.linalg.norm(robust.endpoint[bad] - truth, axis=-1))
    assert err_plain > 0.015 and err_robust < 0.006, (err_plain, err_robust)
