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
