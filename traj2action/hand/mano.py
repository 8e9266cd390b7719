"""MANO in torch: a chumpy-free model loader and a layer with a joints-and-tips fast path for fitting.

Keypoint order (21): the 16 MANO joints (0 wrist; 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb,
each proximal to distal) followed by the five fingertips taken from mesh vertices, in the order thumb,
index, middle, ring, pinky (16-20). The endpoint is the midpoint of keypoints 16 (thumb tip) and 17
(index tip), docs/hand.md.
"""

from __future__ import annotations

import io
import itertools
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from traj2action import constants as C

NUM_JOINTS = 16
NUM_KEYPOINTS = C.NUM_HAND_KEYPOINTS
# The standard MANO fingertip vertex ids (as used by smplx), thumb, index, middle, ring, pinky.
TIP_VERTEX_IDS = (744, 320, 443, 554, 671)
# Landmark orders: mediapipe[i] == mano21[MEDIAPIPE_TO_MANO21[i]] and mano21[k] == mediapipe[MANO21_TO_MEDIAPIPE[k]].
MEDIAPIPE_TO_MANO21 = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
MANO21_TO_MEDIAPIPE = tuple(int(i) for i in np.argsort(MEDIAPIPE_TO_MANO21))
MANO_KEYS = (
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "hands_components",
    "hands_mean",
    "f",
)


class ManoFileError(ValueError):
    """A MANO model file is missing, unreadable, or lacks a key; the message names the file and the key."""


class _ChumpyShim:
    """Stands in for any chumpy class while unpickling: keeps the pickled state, exposes ``.r``."""

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    @property
    def r(self) -> np.ndarray:
        if "x" not in self.__dict__:
            raise ManoFileError(f"chumpy object of type {type(self).__name__} holds an expression, not data")
        return np.asarray(self.__dict__["x"])

    def __array__(self, dtype=None, copy=None):
        return self.r if dtype is None else self.r.astype(dtype)


# Exactly the (module, name) pairs a MANO release pickle (Python 2, numpy, scipy.sparse, chumpy) and its
# numpy-2 re-saves need, after the renames below. Whole modules were allowed before, and numpy and scipy
# hold callables that run code (e.g. ``numpy.testing`` helpers calling ``exec``): a crafted file could
# write files before the loader noticed anything (tests/test_hand_mano.py keeps such a pickle out).
_ALLOWED = {
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("scipy.sparse", "csc_matrix"),
    ("scipy.sparse", "csr_matrix"),
    ("copyreg", "_reconstructor"),
    ("_codecs", "encode"),
    *(("builtins", n) for n in ("set", "frozenset", "dict", "list", "tuple", "object", "slice", "complex")),
}


class _ManoUnpickler(pickle.Unpickler):
    """Resolves only the pairs of ``_ALLOWED``; chumpy classes become the shim."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (_ChumpyShim,), {})
        # Python 2 pickles name these modules as they were then.
        module = {"copy_reg": "copyreg", "__builtin__": "builtins"}.get(module, module)
        if module.startswith("numpy.core"):
            module = "numpy._core" + module[len("numpy.core") :]
        if module.startswith("scipy.sparse.") and name.endswith("_matrix"):
            module = "scipy.sparse"  # the release names scipy.sparse.csc, which SciPy 2 removes
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a MANO pickle")


def _dense(value: Any) -> np.ndarray:
    if hasattr(value, "toarray"):  # scipy.sparse J_regressor
        return np.asarray(value.toarray())
    return np.asarray(value.r if isinstance(value, _ChumpyShim) else value)


@dataclass(frozen=True)
class ManoModel:
    """The numeric content of a MANO model file (float64 arrays, MANO key names)."""

    v_template: np.ndarray  # (V, 3)
    shapedirs: np.ndarray  # (V, 3, S)
    posedirs: np.ndarray  # (V, 3, 135)
    J_regressor: np.ndarray  # (16, V)
    weights: np.ndarray  # (V, 16)
    parents: np.ndarray  # (16,) int, parents[0] = -1
    hands_components: np.ndarray  # (45, 45)
    hands_mean: np.ndarray  # (45,)
    f: np.ndarray  # (F, 3) int
    source: str = ""

    def as_dict(self) -> dict[str, np.ndarray]:
        """MANO-layout dict (``kintree_table`` rebuilt with the official uint32 root), e.g. for ``np.savez``."""
        kintree = np.stack([self.parents.astype(np.int64), np.arange(len(self.parents))]).astype(np.int64)
        kintree[0, 0] = 4294967295
        return {
            "v_template": self.v_template,
            "shapedirs": self.shapedirs,
            "posedirs": self.posedirs,
            "J_regressor": self.J_regressor,
            "weights": self.weights,
            "kintree_table": kintree,
            "hands_components": self.hands_components,
            "hands_mean": self.hands_mean,
            "f": self.f,
        }


def model_from_dict(data: dict[str, Any], source: str = "") -> ManoModel:
    """Build a :class:`ManoModel` from MANO-layout data (pickle dict or npz), checking keys and shapes."""
    missing = [k for k in MANO_KEYS if k not in data]
    if missing:
        raise ManoFileError(f"{source}: missing MANO keys {missing}")
    arr = {k: _dense(data[k]) for k in MANO_KEYS}
    v = arr["v_template"].astype(np.float64)
    n = v.shape[0]
    expect = {
        "v_template": (n, 3),
        "posedirs": (n, 3, 9 * (NUM_JOINTS - 1)),
        "J_regressor": (NUM_JOINTS, n),
        "weights": (n, NUM_JOINTS),
        "kintree_table": (2, NUM_JOINTS),
        "hands_components": (45, 45),
        "hands_mean": (45,),
    }
    for key, shape in expect.items():
        if arr[key].shape != shape:
            raise ManoFileError(f"{source}: key {key!r} has shape {arr[key].shape}, expected {shape}")
    if arr["shapedirs"].ndim != 3 or arr["shapedirs"].shape[:2] != (n, 3):
        raise ManoFileError(
            f"{source}: key 'shapedirs' has shape {arr['shapedirs'].shape}, expected ({n}, 3, S)"
        )
    if n <= max(TIP_VERTEX_IDS):
        raise ManoFileError(f"{source}: {n} vertices; the fingertip vertex ids need at least 745")
    parents = arr["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    if np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, NUM_JOINTS)):
        raise ManoFileError(f"{source}: key 'kintree_table' is not a tree with parents before children")
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights"):
        if not np.all(np.isfinite(arr[key])):
            raise ManoFileError(f"{source}: key {key!r} contains NaN or inf")
    return ManoModel(
        v_template=v,
        shapedirs=arr["shapedirs"].astype(np.float64),
        posedirs=arr["posedirs"].astype(np.float64),
        J_regressor=arr["J_regressor"].astype(np.float64),
        weights=arr["weights"].astype(np.float64),
        parents=parents,
        hands_components=arr["hands_components"].astype(np.float64),
        hands_mean=arr["hands_mean"].astype(np.float64),
        f=arr["f"].astype(np.int64),
        source=source,
    )


def load_mano(path: str | Path) -> ManoModel:
    """Load the official MANO pickle (no chumpy needed) or an npz with the same keys."""
    path = Path(path)
    if not path.exists():
        raise ManoFileError(f"{path}: MANO model file not found")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                return model_from_dict({k: data[k] for k in data.files}, str(path))
        except (OSError, ValueError) as e:
            if isinstance(e, ManoFileError):
                raise
            raise ManoFileError(f"{path}: cannot read npz: {e}") from e
    try:
        data = _ManoUnpickler(io.BytesIO(path.read_bytes()), encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError) as e:
        raise ManoFileError(f"{path}: cannot read MANO pickle: {e}") from e
    if not isinstance(data, dict):
        raise ManoFileError(f"{path}: expected a dict of MANO arrays, got {type(data).__name__}")
    return model_from_dict(data, str(path))


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues; smooth at zero through the 1e-8 offset)."""
    angle = torch.linalg.vector_norm(aa + 1e-8, dim=-1, keepdim=True)  # (..., 1)
    axis = aa / angle
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + s * k + (1 - c) * (k @ k)


def _depth_order(parents: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, np.ndarray | None]]]:
    """Joints sorted by tree depth, and per depth the (start, end) slice of that order plus the parents'
    positions within the previous depth (None where no gather is needed: one parent, or the same order)."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    groups = [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]
    order = np.concatenate(groups)
    levels, start = [], 1
    for prev, group in itertools.pairwise(groups):
        pos = np.array([int(np.flatnonzero(prev == parents[j])[0]) for j in group])
        same = len(prev) == 1 or (len(prev) == len(group) and np.array_equal(pos, np.arange(len(group))))
        levels.append((start, start + len(group), None if same else pos))
        start += len(group)
    return order, levels


class ManoLayer(nn.Module):
    """MANO forward kinematics (the mesh) and :meth:`keypoints`, the 21 keypoints without the mesh.

    ``hand_pose`` (B, 45) is relative to ``hands_mean`` unless ``flat_hand_mean`` (as in the MANO release
    and smplx), so zeros are the mean (neutral) pose. All outputs are in metres, model frame + ``transl``.
    Internally joints are kept in tree-depth order, so the kinematic chain is one batched step per depth.
    """

    def __init__(self, model: ManoModel, flat_hand_mean: bool = False, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.source = model.source
        self.faces = model.f
        self.num_betas = model.shapedirs.shape[2]
        order, self._levels = _depth_order(model.parents)
        self._order = torch.as_tensor(order)
        self._inverse = torch.as_tensor(np.argsort(order))
        pos_in_order = np.argsort(order)
        self._parent_pos = torch.as_tensor(pos_in_order[model.parents[order[1:]]])  # (15,) into the order
        # posedirs rows belong to joints 1..15 (9 each); reorder the row blocks to the depth order.
        rows = np.concatenate([9 * (j - 1) + np.arange(9) for j in order[1:]])
        tips = list(TIP_VERTEX_IDS)

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a), dtype=dtype)

        posedirs = model.posedirs.reshape(-1, model.posedirs.shape[2]).T  # (135, V*3)
        self.register_buffer("v_template", t(model.v_template))  # (V, 3)
        self.register_buffer("shapedirs", t(model.shapedirs))  # (V, 3, S)
        self.register_buffer("posedirs", t(posedirs[rows]))  # (135, V*3), depth order
        self.register_buffer("J_regressor", t(model.J_regressor[order]))  # (16, V), depth order
        self.register_buffer("weights", t(model.weights[:, order]))  # (V, 16), depth order
        mean = np.zeros(45) if flat_hand_mean else model.hands_mean
        self.register_buffer("pose_mean", t(np.concatenate([np.zeros(3), mean])))  # (48,)
        self.register_buffer("hands_components", t(model.hands_components))  # (45, 45)
        self.register_buffer("eye", t(np.eye(3)))
        # Fast path: the joint regressor applied to the template and to each shape direction, and the
        # five tip vertices with their own blend shapes and skinning weights.
        j_template = model.J_regressor @ model.v_template  # (16, 3)
        self.register_buffer("J_template", t(j_template))  # (16, 3) MANO order
        self.register_buffer("J_rest", t(j_template[order]))  # (16, 3) depth order
        self.register_buffer(
            "J_shapedirs", t(np.einsum("jv,vcs->jcs", model.J_regressor[order], model.shapedirs))
        )
        self.register_buffer("tip_template", t(model.v_template[tips]))  # (5, 3)
        self.register_buffer("tip_shapedirs", t(model.shapedirs[tips]))  # (5, 3, S)
        self.register_buffer("tip_posedirs", t(posedirs[rows].reshape(135, -1, 3)[:, tips].reshape(135, -1)))
        self.register_buffer("tip_weights", t(model.weights[tips][:, order]))  # (5, 16), depth order

    def _rotations(self, full_pose: torch.Tensor) -> torch.Tensor:
        """(B, 48) [global_orient, hand_pose] -> (B, 16, 3, 3) local rotations in depth order."""
        aa = (full_pose + self.pose_mean).reshape(-1, NUM_JOINTS, 3)[:, self._order]
        return axis_angle_to_matrix(aa)

    def _chain(self, rot: torch.Tensor, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth-ordered local rotations (B, 16, 3, 3) and rest joints (B|1, 16, 3) -> world rotations
        (B, 16, 3, 3) and posed joints (B, 16, 3), depth order."""
        rel = torch.cat([joints[:, :1], joints[:, 1:] - joints[:, self._parent_pos]], dim=1)
        world_r, world_t = [rot[:, :1]], [rel[:, :1].expand(rot.shape[0], -1, -1)]
        for start, end, parent in self._levels:
            rp, tp = world_r[-1], world_t[-1]
            if parent is not None:
                rp, tp = rp[:, parent], tp[:, parent]
            world_r.append(rp @ rot[:, start:end])
            world_t.append((rp @ rel[:, start:end, :, None])[..., 0] + tp)
        return torch.cat(world_r, dim=1), torch.cat(world_t, dim=1)

    def _rest(self, betas: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest joints (B|1, 16, 3), depth order, and rest tip vertices (B|1, 5, 3) for the given shape."""
        if betas is None:
            return self.J_rest[None], self.tip_template[None]
        b = betas[:, : self.num_betas]
        j = self.J_rest + torch.einsum("jcs,bs->bjc", self.J_shapedirs[..., : b.shape[1]], b)
        tips = self.tip_template + torch.einsum("vcs,bs->bvc", self.tip_shapedirs[..., : b.shape[1]], b)
        return j, tips

    def keypoints_full(
        self, full_pose: torch.Tensor, transl: torch.Tensor | None = None, betas: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, 48) [global_orient, hand_pose], (B, 3), (B, S) -> (B, 21, 3), skinning only the five tips."""
        batch = full_pose.shape[0]
        rot = self._rotations(full_pose)
        j_rest, tip_rest = self._rest(betas)
        world_r, joints = self._chain(rot, j_rest)
        pose_feature = (rot[:, 1:] - self.eye).reshape(batch, -1)  # (B, 135)
        tip_posed = tip_rest + (pose_feature @ self.tip_posedirs).reshape(batch, -1, 3)
        skin_t = joints - (world_r @ j_rest[..., None])[..., 0]  # (B, 16, 3)
        tr = torch.einsum("vj,bjkl->bvkl", self.tip_weights, world_r)  # (B, 5, 3, 3)
        tips = (tr @ tip_posed[..., None])[..., 0] + self.tip_weights @ skin_t
        out = torch.cat([joints[:, self._inverse], tips], dim=1)
        return out if transl is None else out + transl[:, None]

    def keypoints(
        self,
        global_orient: torch.Tensor,
        hand_pose: torch.Tensor,
        transl: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, 3), (B, 45), (B, 3), (B, S) -> (B, 21, 3) without the mesh."""
        return self.keypoints_full(torch.cat([global_orient, hand_pose], dim=-1), transl, betas)

    def forward(
        self,
        global_orient: torch.Tensor,
        hand_pose: torch.Tensor,
        transl: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Full mesh: -> vertices (B, V, 3), keypoints (B, 21, 3)."""
        batch = global_orient.shape[0]
        rot = self._rotations(torch.cat([global_orient, hand_pose], dim=-1))
        v = self.v_template.expand(batch, -1, -1)
        if betas is not None:
            b = betas[:, : self.num_betas]
            v = v + torch.einsum("vcs,bs->bvc", self.shapedirs[..., : b.shape[1]], b)
        j_rest = self.J_regressor @ v  # (B, 16, 3) depth order
        world_r, joints = self._chain(rot, j_rest)
        pose_feature = (rot[:, 1:] - self.eye).reshape(batch, -1)
        v_posed = v + (pose_feature @ self.posedirs).reshape(batch, -1, 3)
        skin_t = joints - (world_r @ j_rest[..., None])[..., 0]
        tr = torch.einsum("vj,bjkl->bvkl", self.weights, world_r)
        verts = (tr @ v_posed[..., None])[..., 0] + self.weights @ skin_t
        kp = torch.cat([joints[:, self._inverse], verts[:, list(TIP_VERTEX_IDS)]], dim=1)
        if transl is not None:
            verts, kp = verts + transl[:, None], kp + transl[:, None]
        return verts, kp
