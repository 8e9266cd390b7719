"""The method's settings the pipeline must keep (issue: the trajectory expert must help): human rows carry
the scene, the robot's actions run on the robot trajectory's clock, human rows come beside a full robot
batch, and the checkpoint tells evaluation the rate it was trained at."""

import json

import numpy as np
import pytest

from traj2action import constants as C
from traj2action.cli.main import main
from traj2action.config import ConfigError, override
from traj2action.data import Dataset
from traj2action.data.synthetic import write_synthetic
from traj2action.sim import get_task
from traj2action.sim.collection import collect
from traj2action.train.config import TRAIN_PRESETS, with_data_clock
from traj2action.train.data import build_training_data
from traj2action.train.sampler import StepBatchSampler


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("fidelity")
    collect("pwb", "robot", 1, root / "robot", seed=0, image_size=32, progress=False)
    collect("pwb", "human", 1, root / "human", seed=1, image_size=32, progress=False)
    return root


def test_simulated_human_sessions_record_the_scene_relative_to_the_hand(sim_data):
    robot, human = Dataset(sim_data / "robot"), Dataset(sim_data / "human")
    assert human.features[C.ENVIRONMENT_STATE]["shape"] == robot.features[C.ENVIRONMENT_STATE]["shape"]
    ep = human.episode(0)
    env, hand = ep[C.ENVIRONMENT_STATE], ep[C.TRAJECTORY_STATE]
    bottle = env[:, :3] + hand  # endpoint-relative position + endpoint = world position
    assert np.linalg.norm(hand[5] - hand[0]) > 0.005  # the hand moves ...
    np.testing.assert_allclose(bottle[5], bottle[0], atol=1e-4)  # ... the untouched bottle does not


def test_human_rows_come_beside_a_full_robot_batch(sim_data):
    tiny = override(TRAIN_PRESETS["tiny"], ["model.environment_state_dim=7"])
    cfg = override(tiny, ["batch_size=6", "data.human_batch_size=4"]).validate()
    data = build_training_data(cfg, [sim_data / "robot"], [sim_data / "human"])
    assert data.summary["rows_per_step"] == {"robot": 6, "human": 4}
    human = data.dataset.is_human
    for step in range(3):
        batch = next(iter(StepBatchSampler(data.mixture(cfg), cfg.seed, start_step=step)))
        assert len(batch) == 10 and int(human[batch].sum()) == 4
    ratio = override(tiny, ["data.mixing=ratio", "data.human_ratio=0.5"]).validate()
    assert len(build_training_data(ratio, [sim_data / "robot"], [sim_data / "human"]).pools) == 1
    with pytest.raises(ConfigError, match=r"human_ratio applies to data\.mixing=ratio"):
        override(TRAIN_PRESETS["tiny"], ["data.human_ratio=0.5"]).validate()


def test_human_samples_feed_their_environment_state(sim_data):
    cfg = TRAIN_PRESETS["tiny"]
    cfg = override(cfg, ["model.use_images=false", "model.environment_state_dim=7"]).validate()
    data = build_training_data(cfg, [sim_data / "robot"], [sim_data / "human"])
    i = int(np.flatnonzero(data.dataset.is_human)[3])
    _, e, t = data.dataset.locate(i)
    np.testing.assert_array_equal(
        data.dataset[i][C.ENVIRONMENT_STATE], Dataset(sim_data / "human").episode(e)[C.ENVIRONMENT_STATE][t]
    )


def test_a_state_model_refuses_human_data_without_a_scene(sim_data, tmp_path):
    blind = write_synthetic(tmp_path / "blind", "human", episodes=1, length=20, image_size=32)
    cfg = override(TRAIN_PRESETS["tiny"], ["model.use_images=false", "model.environment_state_dim=7"])
    with pytest.raises(ValueError, match=r"blind.*needs 'observation\.environment_state' in every dataset"):
        build_training_data(cfg.validate(), [sim_data / "robot"], [blind])


def test_the_checkpoint_executes_at_its_training_rate(sim_data, tmp_path):
    cfg = with_data_clock(override(TRAIN_PRESETS["tiny"], ["data.robot_trajectory_fps=15"]))
    assert cfg.validate().model.control_hz == 15
    with pytest.raises(ConfigError, match=r"must equal data\.robot_trajectory_fps"):
        override(TRAIN_PRESETS["tiny"], ["data.robot_trajectory_fps=15"]).validate()
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--robot", str(sim_data / "robot"), "--out", str(run)]
    assert main([*args, "--steps", "1", "--no-progress", "data.robot_trajectory_fps=15"]) == 0
    saved = json.loads(next(run.glob("checkpoints/*/pretrained/config.json")).read_text())
    assert saved["model"]["control_hz"] == 15
    out = tmp_path / "eval"
    ev = ["eval", "--checkpoint", str(run), "--task", "pwb", "--trials", "1", "--videos", "0"]
    assert main([*ev, "--execute-steps", "8", "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["control_hz"] == 15
    assert report["config"]["max_steps"] == round(get_task("pwb").max_seconds * 15)
