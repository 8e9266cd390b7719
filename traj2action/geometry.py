"""Rotation helpers in numpy, quaternions in ``xyzw`` order. Shared by data, sim, robot and hand code."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw unit quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape((*q.shape[:-1], 3, 3))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) xyzw quaternions with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            out[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            out[i] = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            out[i] = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            out[i] = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    out[out[:, 3] < 0] *= -1
    return out.reshape((*batch, 4))


def quat_hemisphere(q: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions with the sign that puts them in ``reference``'s hemisphere (q . ref >= 0):
    the same rotations, but continuous along any path that stays less than 180 degrees from it."""
    q = np.asarray(q, dtype=np.float64)
    sign = np.where((q * np.asarray(reference, dtype=np.float64)).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    return q * sign


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors (angle = norm) -> (..., 3, 3) rotation matrices (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)[..., None]  # (..., 1, 1)
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle vectors with angle in [0, pi]."""
    q = matrix_to_quat(m)
    return quat_to_axis_angle(q)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw quaternions -> (..., 3) axis-angle vectors, shortest rotation."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:4] < 0, -q, q)
    xyz, w = q[..., :3], q[..., 3]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2 * np.arctan2(s, w)
    scale = np.where(s < 1e-8, 2.0 / np.maximum(w, 1e-8), angle / np.maximum(s, 1e-12))
    return xyz * scale[..., None]


def axis_angle_to_quat(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors -> (..., 4) xyzw quaternions."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = angle / 2
    scale = np.where(angle < 1e-8, 0.5 - angle**2 / 48, np.sin(half) / np.maximum(angle, 1e-12))
    return np.concatenate([v * scale, np.cos(half)], axis=-1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) xyzw quaternions (apply b, then a)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit (..., 4) xyzw quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_swing(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw: the part of ``q`` that tilts the body's z axis, its turn about that axis removed.

    ``q = swing * twist`` with ``twist`` a rotation about the body's own z axis; the swing (w >= 0) is the
    same for every turn of a body about its axis, so it is the orientation one can observe of a body that is
    round about it (a bottle, a cup). A body turned half over has no defined twist; its swing is then ``q``.
    """
    q = np.asarray(q, dtype=np.float64)
    twist = np.zeros_like(q)
    twist[..., 2:] = q[..., 2:]
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    twist = np.where(norm > 1e-9, twist / np.maximum(norm, 1e-12), [0.0, 0.0, 0.0, 1.0])
    swing = quat_multiply(q, quat_conjugate(twist))
    return np.where(swing[..., 3:] < 0, -swing, swing)


def pose_delta(pos0: np.ndarray, quat0: np.ndarray, pos1: np.ndarray, quat1: np.ndarray) -> np.ndarray:
    """The 6-D action part between two poses: (dpos (3), world-frame axis-angle of q1 * q0^-1 (3))."""
    dpos = np.asarray(pos1, dtype=np.float64) - np.asarray(pos0, dtype=np.float64)
    drot = quat_to_axis_angle(quat_multiply(quat1, quat_conjugate(quat0)))
    return np.concatenate([dpos, drot], axis=-1)


def apply_delta(pos: np.ndarray, quat: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_delta`: the pose reached from (pos, quat) by a 6-D delta."""
    delta = np.asarray(delta, dtype=np.float64)
    new_pos = np.asarray(pos, dtype=np.float64) + delta[..., :3]
    new_quat = quat_multiply(axis_angle_to_quat(delta[..., 3:6]), quat)
    return new_pos, new_quat / np.linalg.norm(new_quat, axis=-1, keepdims=True)


def hand_endpoint(keypoints):
    """(..., 21, 3) MANO-21 keypoints (numpy or torch) -> (..., 3) midpoint of the thumb and index tips."""
    from traj2action.constants import INDEX_TIP, THUMB_TIP

    return 0.5 * (keypoints[..., THUMB_TIP, :] + keypoints[..., INDEX_TIP, :])
