"""The deployment path on the MuJoCo simulation: recording, and serve -> client -> control loop."""

import json

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.robot import control_loop as L
from traj2action.robot.config import SimRobotConfig
from traj2action.robot.sim import SimRobot

pytest.importorskip("mujoco")


@pytest.fixture
def sim_robot():
    r = SimRobot(SimRobotConfig(task="pwb", image_size=32))
    r.connect()
    yield r
    r.disconnect()


def test_sim_robot_renders_only_when_asked_and_reaches_a_start_pose(sim_robot):
    sim_robot.reset(seed=1, start_position=np.array([0.5, 0.05, 0.3]))
    obs = sim_robot.observe(render=False)
    assert f"{C.IMAGE_PREFIX}left" not in obs and obs[C.TASK] == "pick up the water bottle"
    np.testing.assert_allclose(obs[C.STATE][:3], [0.5, 0.05, 0.3], atol=0.01)
    img = sim_robot.observe(render=True)[f"{C.IMAGE_PREFIX}ego"]
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8


def test_known_policy_moves_the_sim_arm_through_the_loop(sim_robot):
    sim_robot.reset(config_index=0)
    z0 = sim_robot.observe(render=False)[C.STATE][2]

    def down(obs):
        return {"action": np.tile([0, 0, -0.004, 0, 0, 0, -1.0], (10, 1))}

    rec = L.run_episode(sim_robot, down, execute_steps=5, max_steps=20, realtime=False)
    assert rec.stop_reason == L.MAX_STEPS and len(rec.chunks) == 4
    assert rec.ee_path[-1, 2] < z0 - 0.04
    assert rec.steps[-1]["task_id"] == "pwb"


def test_record_robot_in_simulation_with_the_scripted_operator(tmp_path, sim_robot):
    from traj2action.data import Dataset
    from traj2action.robot.recorder import RecordConfig, record_robot
    from traj2action.robot.sim import SimOperator

    cfg = RecordConfig(task="pick up the water bottle", image_size=32, max_episodes=1, realtime=False)
    summary = record_robot(sim_robot, SimOperator(sim_robot), tmp_path / "ds", cfg)
    assert summary.saved == [0] and summary.stop_reason == "max_episodes"
    ds = Dataset(tmp_path / "ds")
    assert ds.num_episodes == 1 and ds.features[C.ENVIRONMENT_STATE]["shape"] == [7]
    assert 20 < ds.episodes[0]["length"] < 600


def test_record_human_in_simulation(tmp_path):
    from traj2action.calib.camera import load_calibration
    from traj2action.hand.session import load_session
    from traj2action.robot.recorder import HumanRecordConfig, record_human_sim
    from traj2action.robot.sim import SimHumanRig

    rig = SimHumanRig("pwb", image_size=32)
    summary = record_human_sim(
        rig, tmp_path, HumanRecordConfig(task="pwb", static_cameras=rig.static_cameras), 1
    )
    rig.close()
    assert summary.saved == [0]
    s = load_session(tmp_path / "session_0000")
    assert s.meta.ego_camera == "ego" and len(s.meta.static_cameras) == 3
    assert s.ground_truth()["endpoint"].shape == (s.num_frames, 3)
    kp = s.keypoints_2d()
    assert set(kp) == set(rig.static_cameras) and kp["left"].shape == (s.num_frames, 21, 3)
    assert set(load_calibration(tmp_path / "calibration.json")) == set(rig.static_cameras)


def test_run_cli_drives_the_sim_from_a_served_known_policy(tmp_path):
    from traj2action.cli.main import main
    from traj2action.serve.protocol import ObservationSpec
    from traj2action.serve.server import BackgroundServer, PolicyServer, ServerConfig

    def down(obs):
        assert obs[f"{C.IMAGE_PREFIX}left"].shape == (96, 96, 3)
        return {
            "action": np.tile(np.float32([0, 0, -0.003, 0, 0, 0, -1]), (8, 1)),
            "trajectory": np.zeros((8, 3)),
        }

    server = PolicyServer(
        down, {"action_horizon": 8}, ObservationSpec(), ServerConfig(host="127.0.0.1", port=0)
    )
    with BackgroundServer(server) as port:
        rc = main(
            ["run", "--server", f"127.0.0.1:{port}", "--robot", "sim", "--task", "pwb", "--episodes", "2",
             "--execute-steps", "4", "--max-steps", "12", "--out", str(tmp_path)]
        )  # fmt: skip
    assert rc == 0
    result = json.loads((tmp_path / "episodes.json").read_text())
    assert result["episodes"] == 2 and all(s["stop_reason"] == "max_steps" for s in result["summaries"])
    rec = np.load(tmp_path / "episode_001.npz")
    assert rec["states"].shape == (13, 8) and rec["chunk_trajectories"].shape == (3, 8, 3)
    assert rec["states"][-1, 2] < rec["states"][0, 2] - 0.02
    assert server.requests == 6
