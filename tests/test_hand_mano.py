import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from traj2action.geometry import hand_endpoint as endpoint
from traj2action.hand.mano import (
    MANO21_TO_MEDIAPIPE,
    MEDIAPIPE_TO_MANO21,
    TIP_VERTEX_IDS,
    ManoFileError,
    ManoLayer,
    load_mano,
    model_from_dict,
)
from traj2action.hand.standin import STANDIN_PATH, build_standin


@pytest.fixture(scope="module")
def model():
    return load_mano(STANDIN_PATH)


def _params(batch, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(batch, 3, generator=g, dtype=dtype) * 0.8,
        torch.randn(batch, 45, generator=g, dtype=dtype) * 0.4,
        torch.randn(batch, 3, generator=g, dtype=dtype) * 0.3,
        torch.randn(batch, 10, generator=g, dtype=dtype),
    )


def test_shipped_standin_is_the_generated_one(model):
    fresh = model_from_dict(build_standin())
    for key, value in fresh.as_dict().items():
        np.testing.assert_allclose(model.as_dict()[key], value, atol=1e-12, err_msg=key)


def test_matches_smplx(model):
    smplx = pytest.importorskip("smplx")
    from smplx.utils import Struct

    ref = smplx.MANO(
        model_path="unused",
        data_struct=Struct(**model.as_dict()),
        use_pca=False,
        num_pca_comps=45,
        flat_hand_mean=False,
        dtype=torch.float64,
    )
    layer = ManoLayer(model, dtype=torch.float64)
    g, h, t, b = _params(8)
    out = ref(betas=b, global_orient=g, hand_pose=h, transl=t)
    verts, kp = layer(g, h, t, b)
    np.testing.assert_allclose(verts.numpy(), out.vertices.numpy(), atol=1e-5)
    ref_kp = torch.cat([out.joints, out.vertices[:, list(TIP_VERTEX_IDS)]], 1)
    np.testing.assert_allclose(kp.numpy(), ref_kp.numpy(), atol=1e-5)
    np.testing.assert_allclose(layer.keypoints(g, h, t, b).numpy(), ref_kp.numpy(), atol=1e-5)


def test_fast_path_equals_mesh_in_float32(model):
    layer = ManoLayer(model)
    g, h, t, _ = _params(16, seed=3, dtype=torch.float32)
    _, kp = layer(g, h, t)
    np.testing.assert_allclose(layer.keypoints(g, h, t).numpy(), kp.numpy(), atol=1e-6)


def test_endpoint_and_orders():
    kp = np.arange(63, dtype=float).reshape(21, 3)
    np.testing.assert_allclose(endpoint(kp), (kp[16] + kp[17]) / 2)
    mp = kp[list(MEDIAPIPE_TO_MANO21)]
    np.testing.assert_array_equal(mp[list(MANO21_TO_MEDIAPIPE)], kp)
    assert MEDIAPIPE_TO_MANO21[4] == 16 and MEDIAPIPE_TO_MANO21[8] == 17  # thumb tip, index tip


class _FakeCh:
    """Pickles like chumpy.ch.Ch (module path and state dict with 'x')."""

    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()
        self._itr = None
        self._make_dense = False


def _official_pickle(tmp_path, data):
    fake = types.ModuleType("chumpy.ch")
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    fake.Ch = _FakeCh
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = types.ModuleType("chumpy"), fake
    try:
        official = dict(data)
        official["shapedirs"] = _FakeCh(data["shapedirs"])
        official["J_regressor"] = scipy.sparse.csc_matrix(data["J_regressor"])
        official["bs_style"], official["bs_type"] = "lbs", "lrotmin"
        path = tmp_path / "MANO_RIGHT.pkl"
        raw = pickle.dumps(official, protocol=2)
        # Name the modules as the 2017 release does (protocol 2 stores them as plain text).
        raw = raw.replace(b"numpy._core.multiarray\n", b"numpy.core.multiarray\n")
        raw = raw.replace(b"scipy.sparse._csc\n", b"scipy.sparse.csc\n")
        assert b"scipy.sparse.csc\n" in raw and b"numpy.core.multiarray\n" in raw
        path.write_bytes(raw)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    return path


def test_chumpy_free_pickle(tmp_path, model):
    path = _official_pickle(tmp_path, model.as_dict())
    assert "chumpy" not in sys.modules
    loaded = load_mano(path)
    for key, value in model.as_dict().items():
        np.testing.assert_allclose(loaded.as_dict()[key], value, err_msg=key)


def test_bad_files(tmp_path, model):
    with pytest.raises(ManoFileError, match="not found"):
        load_mano(tmp_path / "nope.pkl")
    bad = {k: v for k, v in model.as_dict().items() if k != "weights"}
    np.savez(tmp_path / "m.npz", **bad)
    with pytest.raises(ManoFileError, match=r"missing MANO keys \['weights'\]"):
        load_mano(tmp_path / "m.npz")
    np.savez(tmp_path / "m.npz", **{**model.as_dict(), "hands_mean": np.zeros(44)})
    with pytest.raises(ManoFileError, match="hands_mean"):
        load_mano(tmp_path / "m.npz")
    (tmp_path / "t.pkl").write_bytes(pickle.dumps(model.as_dict())[:100])
    with pytest.raises(ManoFileError, match="cannot read MANO pickle"):
        load_mano(tmp_path / "t.pkl")
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"x": print}))
    with pytest.raises(ManoFileError, match="refusing"):
        load_mano(tmp_path / "evil.pkl")


def test_a_pickle_that_would_write_a_file_is_refused_before_anything_runs(tmp_path):
    """numpy holds callables that act on the file system; only exact (module, name) pairs load."""
    victim = tmp_path / "written_by_pickle.npy"

    class Evil:
        def __reduce__(self):
            return np.lib.format.open_memmap, (str(victim), "w+", "<f4", (1,))

    (tmp_path / "MANO_RIGHT.pkl").write_bytes(pickle.dumps({"weights": Evil()}, protocol=2))
    with pytest.raises(ManoFileError, match=r"refusing to load numpy\.lib\._?format.*open_memmap"):
        load_mano(tmp_path / "MANO_RIGHT.pkl")
    assert not victim.exists()
