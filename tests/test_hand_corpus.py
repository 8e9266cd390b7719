"""Corpora of sessions -> one human dataset as jobs (traj2action.hand.corpus): Ray output equals the serial
engine's byte for byte, a failing session fails alone, a stopped run resumes from its parts, and a
dataset appears only once complete."""

import filecmp
import shutil
from pathlib import Path

import numpy as np
import pytest

from traj2action.calib import save_calibration
from traj2action.data import Dataset
from traj2action.hand.corpus import CorpusError, part_name, reconstruct_corpus
from traj2action.hand.mano import ManoLayer, load_mano
from traj2action.hand.reconstruct import ReconstructConfig
from traj2action.hand.standin import STANDIN_PATH
from traj2action.hand.synthetic import synthetic_session, virtual_cameras
from traj2action.parallel import EngineConfig

SERIAL = EngineConfig(engine="serial")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    layer = ManoLayer(load_mano(STANDIN_PATH))
    cams = virtual_cameras(3, image_size=(160, 120), focal=150.0)
    for k in range(3):
        synthetic_session(root / "sessions" / f"s{k}", layer, cams, num_frames=12, seed=k)
    calib = save_calibration(root / "calibration.json", {c.name: c for c in cams})
    return root, sorted((root / "sessions").iterdir()), calib


def _run(corpus, out, engine=SERIAL, config=None, **kw):
    _, sessions, calib = corpus
    config = config or ReconstructConfig()
    return reconstruct_corpus(sessions, calib, STANDIN_PATH, out, config, engine, progress=False, **kw)


def _files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def test_ray_output_equals_the_serial_engines_byte_for_byte(corpus, tmp_path):
    pytest.importorskip("ray", reason="the [ray] extra is not installed")
    serial = _run(corpus, tmp_path / "serial")
    _run(corpus, tmp_path / "ray", EngineConfig(engine="ray", workers=2))
    assert [e["episode_index"] for e in serial["episodes"]] == [0, 1, 2] and not serial["failed"]
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")
    for rel in _files(tmp_path / "serial"):
        assert filecmp.cmp(tmp_path / "serial" / rel, tmp_path / "ray" / rel, shallow=False), rel
    assert not (tmp_path / "ray.parts").exists()  # committed: the parts are gone


def test_a_failing_session_fails_alone_and_the_run_resumes(corpus, tmp_path):
    root = corpus[0]
    broken = tmp_path / "broken"
    shutil.copytree(root / "sessions", broken)
    kp = broken / "s1" / "keypoints_2d.npz"
    good = kp.read_bytes()
    kp.write_bytes(good[: len(good) // 3])  # truncated
    corpus_b = (root, sorted(broken.iterdir()), corpus[2])
    out = tmp_path / "ds"
    resized = ReconstructConfig(image_size=(48, 64))  # a tuple setting survives the settings check
    with pytest.raises(CorpusError, match=r"1 of 3 sessions failed.*s1") as e:
        _run(corpus_b, out, config=resized)
    assert [f["session"] for f in e.value.summary["failed"]] == [str(broken / "s1")]
    assert not out.exists()  # nothing half-written at the dataset's path
    parts = out.with_name("ds.parts")
    done = {p.name: p.stat().st_mtime_ns for p in parts.glob("*.npz")}
    assert set(done) == {part_name(broken / "s0"), part_name(broken / "s2")}

    kp.write_bytes(good)  # the session is mended; the next run computes only it
    summary = _run(corpus_b, out, config=resized)
    assert summary["reused"] == 2 and len(summary["episodes"]) == 3 and not parts.exists()
    assert Dataset(out).features["observation.images.left"]["shape"][:2] == [48, 64]
    with pytest.raises(CorpusError, match="already exists"):
        _run(corpus_b, out)


def test_a_failing_session_can_be_left_out_on_request(corpus, tmp_path):
    root, _, calib = corpus
    broken = tmp_path / "sessions"
    shutil.copytree(root / "sessions", broken)
    (broken / "s0" / "keypoints_2d.npz").write_bytes(b"not a zip")
    summary = _run((root, sorted(broken.iterdir()), calib), tmp_path / "ds", allow_failures=True)
    assert len(summary["failed"]) == 1 and [Path(e["session"]).name for e in summary["episodes"]] == [
        "s1",
        "s2",
    ]
    from traj2action.data import Dataset

    assert Dataset(tmp_path / "ds").num_episodes == 2


def test_parts_of_other_settings_are_not_reused(corpus, tmp_path):
    out = tmp_path / "ds"
    (tmp_path / "ds.parts").mkdir()
    (tmp_path / "ds.parts" / "settings.json").write_text('{"config": "another"}')
    with pytest.raises(CorpusError, match="other settings"):
        _run(corpus, out)


def test_the_corpus_equals_the_in_process_reconstruction(corpus, tmp_path):
    from traj2action.hand.reconstruct import reconstruct
    from traj2action.hand.session import load_session

    _, sessions, calib = corpus
    from traj2action.calib import load_calibration

    layer = ManoLayer(load_mano(STANDIN_PATH))
    reconstruct(
        [load_session(s) for s in sessions],
        load_calibration(calib),
        layer,
        tmp_path / "a",
        ReconstructConfig(),
        progress=False,
    )
    _run(corpus, tmp_path / "b")
    a, b = Dataset(tmp_path / "a"), Dataset(tmp_path / "b")
    for k in range(3):
        ea, eb = a.episode(k), b.episode(k)
        for key in ea:
            np.testing.assert_allclose(
                np.asarray(ea[key], float), np.asarray(eb[key], float), atol=1e-4, err_msg=key
            )
