import numpy as np
import pytest

from traj2action import geometry as g


@pytest.fixture
def quats():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_quat_matrix_round_trip(quats):
    back = g.matrix_to_quat(g.quat_to_matrix(quats))
    same_sign = np.where(quats[:, 3:4] < 0, -quats, quats)
    np.testing.assert_allclose(back, same_sign, atol=1e-10)


def test_axis_angle_round_trip(quats):
    v = g.quat_to_axis_angle(quats)
    assert np.all(np.linalg.norm(v, axis=-1) <= np.pi + 1e-9)
    np.testing.assert_allclose(g.axis_angle_to_matrix(v), g.quat_to_matrix(quats), atol=1e-10)
    np.testing.assert_allclose(g.quat_to_matrix(g.axis_angle_to_quat(v)), g.quat_to_matrix(quats), atol=1e-10)


def test_golden_rotation_about_z():
    q = g.axis_angle_to_quat(np.array([0, 0, np.pi / 2]))
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_pose_delta_inverts_apply_delta(quats):
    rng = np.random.default_rng(1)
    p0, p1 = rng.normal(size=(2, 64, 3))
    d = g.pose_delta(p0, quats, p1, quats[::-1])
    pos, quat = g.apply_delta(p0, quats, d)
    np.testing.assert_allclose(pos, p1, atol=1e-12)
    np.testing.assert_allclose(g.quat_to_matrix(quat), g.quat_to_matrix(quats[::-1]), atol=1e-9)


def test_small_angles_are_stable():
    v = np.array([1e-10, 0, 0])
    np.testing.assert_allclose(g.axis_angle_to_matrix(v), np.eye(3), atol=1e-9)
    np.testing.assert_allclose(g.quat_to_axis_angle(g.axis_angle_to_quat(v)), v, atol=1e-15)


def test_quat_hemisphere_keeps_the_rotation_and_picks_the_sign():
    ref = np.array([0.5**0.5, 0.5**0.5, 0.0, 0.0])
    q = np.array([[-0.7, -0.7, 0.1, 0.1], [0.7, 0.7, 0.1, 0.1], [0.0, 0.0, 0.0, 1.0]])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    out = g.quat_hemisphere(q, ref)
    assert np.allclose(out[0], -q[0]) and np.allclose(out[1], q[1]) and np.allclose(out[2], q[2])
    assert np.allclose(g.quat_to_matrix(out), g.quat_to_matrix(q))


def test_quat_swing_drops_the_turn_about_the_body_axis_and_keeps_the_tilt(quats):
    turn = g.axis_angle_to_quat(np.array([0.0, 0.0, 1.0])[None] * np.linspace(-3, 3, 64)[:, None])
    swing = g.quat_swing(quats)
    np.testing.assert_allclose(g.quat_swing(g.quat_multiply(quats, turn)), swing, atol=1e-9)
    # the body axis points where it did: the swing is the tilt, and has no turn of its own
    np.testing.assert_allclose(g.quat_to_matrix(swing)[:, :, 2], g.quat_to_matrix(quats)[:, :, 2], atol=1e-9)
    assert np.all(swing[:, 3] >= 0) and np.allclose(swing[:, 2], 0.0, atol=1e-9)
    # golden: an upright body turned about z has no tilt; one tipped 30 degrees about x keeps it
    np.testing.assert_allclose(g.quat_swing(turn[5]), [0, 0, 0, 1], atol=1e-12)
    tip = g.axis_angle_to_quat(np.array([np.pi / 6, 0, 0]))
    np.testing.assert_allclose(g.quat_swing(g.quat_multiply(tip, turn[9])), tip, atol=1e-12)
    # half over (no defined turn): the swing is the rotation itself
    np.testing.assert_allclose(g.quat_swing(np.array([1.0, 0, 0, 0])), [1.0, 0, 0, 0], atol=1e-12)
