"""The shipped stand-in hand: a MANO-format right hand of plausible adult proportions, so the pipeline runs
without the MANO licence. ``python -m traj2action.hand.standin`` regenerates the asset deterministically.

Same layout as the official model: 778 vertices, 16 joints in the MANO kinematic tree and order, 10 shape
directions, 135 pose correctives, 45 x 45 pose components, the fingertips at the standard MANO vertex ids.
The mesh is one closed tube per finger and one for the palm (rings at every joint, so the joint regressor is
an exact ring average). Frame: wrist at the origin, fingers along +x, back of the hand +y, thumb towards -z.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .mano import NUM_JOINTS, TIP_VERTEX_IDS

STANDIN_PATH = Path(__file__).resolve().parent / "assets" / "mano_standin_right.npz"
NUM_VERTICES = 778
FINGER_RINGS, FINGER_RING_SIZE = 10, 10
PALM_RINGS, PALM_RING_SIZE = 14, 19
# Per finger, in the order of the tips (thumb, index, middle, ring, pinky): MANO joint ids (base, mid, end),
# base position (m), direction in the rest pose, segment lengths (base->mid, mid->end, end->tip), radius.
FINGERS = (
    ((13, 14, 15), (0.022, -0.008, -0.022), (0.72, -0.25, -0.65), (0.046, 0.032, 0.028), 0.0105),
    ((1, 2, 3), (0.090, 0.0, -0.026), (1.0, 0.0, -0.06), (0.040, 0.024, 0.021), 0.0090),
    ((4, 5, 6), (0.093, 0.0, -0.004), (1.0, 0.0, 0.0), (0.044, 0.028, 0.022), 0.0092),
    ((10, 11, 12), (0.087, 0.0, 0.017), (1.0, 0.0, 0.05), (0.041, 0.026, 0.021), 0.0087),
    ((7, 8, 9), (0.078, -0.002, 0.036), (1.0, 0.0, 0.12), (0.032, 0.020, 0.019), 0.0078),
)
PALM_LENGTH, PALM_HALF_WIDTH, PALM_HALF_THICKNESS = 0.090, 0.040, 0.014


def _frame(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to ``direction``: the first close to +y (the back of the hand)."""
    d = direction / np.linalg.norm(direction)
    u = np.array([0.0, 1.0, 0.0]) - d[1] * d
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def _tube(centres: np.ndarray, radii: np.ndarray, n: int, direction: np.ndarray, squash: float = 1.0):
    """Closed tube: ring vertices (R*n, 3), end-cap apex positions, and triangles (local ids)."""
    u, w = _frame(direction)
    ang = 2 * np.pi * np.arange(n) / n
    ring = np.cos(ang)[:, None] * u * squash + np.sin(ang)[:, None] * w  # (n, 3)
    verts = (centres[:, None, :] + radii[:, None, None] * ring[None]).reshape(-1, 3)
    faces = []
    for r in range(len(centres) - 1):
        for k in range(n):
            a, b = r * n + k, r * n + (k + 1) % n
            c, d = a + n, b + n
            faces += [(a, c, b), (b, c, d)]
    return verts, faces


def _cap(faces: list, first_ring: int, n: int, apex: int, flip: bool) -> None:
    for k in range(n):
        a, b = first_ring + k, first_ring + (k + 1) % n
        faces.append((a, b, apex) if flip else (b, a, apex))


def build_standin() -> dict[str, np.ndarray]:
    """MANO-layout arrays of the stand-in hand (deterministic)."""
    verts: list[np.ndarray] = []
    faces: list[tuple[int, int, int]] = []
    joints = np.zeros((NUM_JOINTS, 3))
    driver: list[np.ndarray] = []  # per vertex (16,) skinning weights
    tips: list[int] = []

    def add(v: np.ndarray, w: np.ndarray) -> int:
        verts.append(v)
        driver.append(w)
        return len(verts) - 1

    def onehot(*pairs: tuple[int, float]) -> np.ndarray:
        w = np.zeros(NUM_JOINTS)
        for j, x in pairs:
            w[j] += x
        return w

    # Palm: wrist (joint 0) to the knuckle line, flattened ellipse rings.
    palm_dir = np.array([1.0, 0.0, 0.0])
    s = np.linspace(0.0, PALM_LENGTH, PALM_RINGS)
    centres = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    half_w = PALM_HALF_WIDTH * (0.8 + 0.2 * np.sin(np.pi * s / PALM_LENGTH))
    pv, pf = _tube(centres, half_w, PALM_RING_SIZE, palm_dir, squash=PALM_HALF_THICKNESS / PALM_HALF_WIDTH)
    base = len(verts)
    for v in pv:
        add(v, onehot((0, 1.0)))
    faces += [(a + base, b + base, c + base) for a, b, c in pf]
    start_apex = add(centres[0] - [0.004, 0, 0], onehot((0, 1.0)))
    end_apex = add(centres[-1] + [0.004, 0, 0], onehot((0, 1.0)))
    _cap(faces, base, PALM_RING_SIZE, start_apex, flip=False)
    _cap(faces, base + (PALM_RINGS - 1) * PALM_RING_SIZE, PALM_RING_SIZE, end_apex, flip=True)

    # Fingers: rings at the three joints (0, 4, 7) and between them; apex beyond the last ring is the tip.
    ring_at = (0, 4, 7)
    for (j0, j1, j2), origin, direction, lengths, radius in FINGERS:
        d = np.asarray(direction) / np.linalg.norm(direction)
        p0 = np.asarray(origin, dtype=np.float64)
        knots = np.cumsum([0.0, *lengths])  # joint arc lengths and the tip
        joints[[j0, j1, j2]] = p0 + knots[:3, None] * d
        tip_len = knots[3] - radius * 0.35
        arc = np.concatenate(
            [
                np.linspace(knots[0], knots[1], 5)[:-1],
                np.linspace(knots[1], knots[2], 4)[:-1],
                np.linspace(knots[2], tip_len, 3),
            ]
        )  # 10 rings
        radii = radius * (1.0 - 0.25 * arc / knots[3])
        radii[-1] *= 0.7
        fv, ff = _tube(p0 + arc[:, None] * d, radii, FINGER_RING_SIZE, d)
        base = len(verts)
        for r in range(FINGER_RINGS):
            seg = np.searchsorted(knots[1:3], arc[r], side="right")  # 0, 1, 2: which bone carries the ring
            owner = (j0, j1, j2)[seg]
            parent = (0, j0, j1)[seg]
            w = onehot((owner, 0.5), (parent, 0.5)) if r in ring_at else onehot((owner, 1.0))
            for k in range(FINGER_RING_SIZE):
                add(fv[r * FINGER_RING_SIZE + k], w)
        faces += [(a + base, b + base, c + base) for a, b, c in ff]
        root_apex = add(p0 - 0.3 * radius * d, onehot((0, 0.5), (j0, 0.5)))
        tip = add(p0 + knots[3] * d, onehot((j2, 1.0)))
        _cap(faces, base, FINGER_RING_SIZE, root_apex, flip=False)
        _cap(faces, base + (FINGER_RINGS - 1) * FINGER_RING_SIZE, FINGER_RING_SIZE, tip, flip=True)
        tips.append(tip)

    v = np.asarray(verts)
    weights = np.asarray(driver)
    assert len(v) == NUM_VERTICES, len(v)

    # Joint regressor: mean of the ring centred on each joint (wrist: the palm's first ring).
    j_reg = np.zeros((NUM_JOINTS, NUM_VERTICES))
    j_reg[0, :PALM_RING_SIZE] = 1.0 / PALM_RING_SIZE
    finger_base = PALM_RINGS * PALM_RING_SIZE + 2
    per_finger = FINGER_RINGS * FINGER_RING_SIZE + 2
    for f, (ids, *_rest) in enumerate(FINGERS):
        for j, r in zip(ids, ring_at, strict=True):
            first = finger_base + f * per_finger + r * FINGER_RING_SIZE
            j_reg[j, first : first + FINGER_RING_SIZE] = 1.0 / FINGER_RING_SIZE
    assert np.allclose(j_reg @ v, joints)

    # Move the five tip vertices to the standard MANO fingertip ids.
    perm = np.arange(NUM_VERTICES)
    for tip, target in zip(tips, TIP_VERTEX_IDS, strict=True):
        i, k = int(np.flatnonzero(perm == tip)[0]), target
        perm[i], perm[k] = perm[k], perm[i]
    new_of_old = np.argsort(perm)
    v, weights, j_reg = v[perm], weights[perm], j_reg[:, perm]
    f = new_of_old[np.asarray(faces)]

    # Shape: 0 size, 1 finger length, 2 palm width, 3 thickness; 4-9 small smooth deformations.
    rng = np.random.default_rng(20250101)
    shapedirs = np.zeros((NUM_VERTICES, 3, 10))
    shapedirs[:, :, 0] = 0.05 * v
    along = np.clip(v[:, 0] - PALM_LENGTH * 0.9, 0, None)
    shapedirs[:, 0, 1] = 0.06 * along
    shapedirs[:, 2, 2] = 0.06 * v[:, 2]
    shapedirs[:, 1, 3] = 0.08 * v[:, 1]
    for s_i in range(4, 10):
        a = rng.normal(size=(3, 3)) * 0.01
        shapedirs[:, :, s_i] = np.sin(v @ a.T * 40.0) * 0.001

    # Pose correctives: skin bulges outwards along the radial direction as a joint bends,
    # driven by trace(R - I) of that joint (zero at rest), only where two bones blend.
    posedirs = np.zeros((NUM_VERTICES, 3, 9 * (NUM_JOINTS - 1)))
    for vi in range(NUM_VERTICES):
        w = weights[vi]
        owners = np.flatnonzero(w > 0)
        if len(owners) < 2:
            continue
        child = owners.max()
        radial = v[vi] - j_reg[child] @ v
        norm = np.linalg.norm(radial)
        if child == 0 or norm < 1e-9:
            continue
        for diag in (0, 4, 8):
            posedirs[vi, :, 9 * (child - 1) + diag] = -0.08 * radial
    # Fingertip pads flatten a little as the last joint bends (so the tips' own correctives are not zero).
    for (ids, *_rest), tip in zip(FINGERS, TIP_VERTEX_IDS, strict=True):
        for diag in (0, 4, 8):
            posedirs[tip, :, 9 * (ids[2] - 1) + diag] = 0.05 * (v[tip] - j_reg[ids[2]] @ v)
    # Pose space: first component curls every finger joint, the rest an orthonormal complement.
    curl = np.zeros(45)
    for j in range(1, NUM_JOINTS):
        curl[3 * (j - 1) + 2] = -1.0  # flexion: rotation about -z brings +x towards the palm (-y)
    basis = np.linalg.qr(np.column_stack([curl, rng.normal(size=(45, 44))]))[0].T
    basis[0] *= np.sign(basis[0] @ curl)
    hands_mean = 0.15 * curl
    kintree = np.array(
        [[4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], np.arange(NUM_JOINTS)], dtype=np.int64
    )
    return {
        "v_template": v,
        "shapedirs": shapedirs,
        "posedirs": posedirs,
        "J_regressor": j_reg,
        "weights": weights,
        "kintree_table": kintree,
        "hands_components": basis,
        "hands_mean": hands_mean,
        "f": f.astype(np.uint32),
    }


def write_standin(path: Path = STANDIN_PATH) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **build_standin())
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=STANDIN_PATH)
    print(write_standin(parser.parse_args().out))


if __name__ == "__main__":
    main()
