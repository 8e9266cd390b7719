"""Reconstruction of a simulated human demonstration, scored against the simulator's true endpoint."""

import json

import numpy as np

from traj2action import constants as C
from traj2action.cli.main import main


def test_reconstruct_simulated_human_episode(tmp_path, capsys):
    from traj2action.data import Dataset
    from traj2action.hand.reconstruct import VALID
    from traj2action.sim.collection import collect

    collect("pwb", "human", episodes=1, out_dir=tmp_path / "sim", image_size=64, progress=False)
    assert (
        main(["hand", "from-sim", "--dataset", str(tmp_path / "sim"), "--out", str(tmp_path / "sessions")])
        == 0
    )
    made = json.loads(capsys.readouterr().out)
    argv = ["hand", "reconstruct", "--session", str(tmp_path / "sessions"), "--calib", made["calibration"]]
    assert main([*argv, "--out", str(tmp_path / "human")]) == 0
    ep = Dataset(tmp_path / "human").episode(0)
    truth = Dataset(tmp_path / "sim").episode(0)[C.TRAJECTORY_STATE]
    assert ep[VALID].all()
    err = np.linalg.norm(ep[C.TRAJECTORY_STATE] - truth, axis=-1)
    # The simulated hand is not MANO-shaped (its own bone lengths) and the fit keeps beta = 0, so this
    # measures model mismatch as well as the fit: ~1 cm, against ~3 mm on MANO-generated motion.
    assert np.median(err) < 0.015, np.median(err)
    # The scene travels too, relative to the reconstructed endpoint: the objects stay where they were.
    sim_env = Dataset(tmp_path / "sim").episode(0)[C.ENVIRONMENT_STATE].reshape(len(truth), -1, 7)
    env = ep[C.ENVIRONMENT_STATE].reshape(len(truth), -1, 7)
    world = env[..., :3] + ep[C.TRAJECTORY_STATE][:, None]
    np.testing.assert_allclose(world, sim_env[..., :3] + truth[:, None], atol=1e-5)
    np.testing.assert_allclose(env[..., 3:], sim_env[..., 3:], atol=1e-6)


def test_a_bad_scene_file_and_mixed_scenes_are_clear_errors(tmp_path):
    import pytest

    from traj2action.hand.reconstruct import ReconstructConfig, dataset_layout
    from traj2action.hand.session import SCENE_FILE, SessionError, load_session
    from traj2action.hand.sim_sessions import sim_episode_to_session
    from traj2action.sim.collection import collect

    collect("pwb", "human", episodes=1, out_dir=tmp_path / "sim", image_size=32, progress=False)
    with_scene = load_session(sim_episode_to_session(tmp_path / "sim", 0, tmp_path / "a"))
    bare = load_session(sim_episode_to_session(tmp_path / "sim", 0, tmp_path / "b"))
    (bare.root / SCENE_FILE).unlink()
    assert dataset_layout([with_scene], ReconstructConfig()).environment_state_dim == 7
    with pytest.raises(ValueError, match="scenes of different sizes"):
        dataset_layout([with_scene, bare], ReconstructConfig())
    np.savez(bare.root / SCENE_FILE, body_poses=np.zeros((3, 1, 7)))
    with pytest.raises(SessionError, match=r"body_poses: expected \(\d+, bodies, 7\)"):
        bare.scene()
    (bare.root / SCENE_FILE).write_bytes(b"not a zip")
    with pytest.raises(SessionError, match="cannot read the scene"):
        bare.scene()
