"""Bad training and evaluation input is refused before any work starts, with a message naming the problem."""

import pytest

from traj2action.cli.main import main
from traj2action.data import DatasetWriter, robot_features
from traj2action.data.synthetic import write_synthetic


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    # Generated datasets (no simulation): refusals depend on the datasets' metadata, not on their motion.
    for embodiment, seed in (("robot", 0), ("human", 1)):
        write_synthetic(
            root / embodiment,
            embodiment,
            episodes=1,
            length=40,
            image_size=32,
            environment_state_dim=7,
            seed=seed,
        )
    with DatasetWriter.create(root / "empty", fps=30, embodiment="robot", features=robot_features(32)):
        pass
    return root


def _train(root, tmp_path, *args):
    return main(["train", "--preset", "tiny", "--out", str(tmp_path / "run"), "--no-progress", *args])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robot", "{root}/human"], "is a human dataset but was passed as robot data; use --human"),
        (
            ["--robot", "{root}/robot", "--human", "{root}/robot"],
            "is a robot dataset but was passed as human",
        ),
        (["--robot", "{root}/empty"], "empty"),
        (["--robot", "{root}/nowhere"], "does not exist"),
        (["--robot", "{root}/robot", "model.environment_state_dim=12"], "the model expects 12"),
        (["--robot", "{root}/robot", "--human", "{root}/human", "--variant", "baseline"], "robot data only"),
        (["--robot", "{root}/robot", "model.widht=3"], "no field 'widht'"),
        (["--robot", "{root}/robot", "--preset", "huge"], "unknown training preset"),
    ],
)
def test_bad_training_input_is_refused(sim_data, tmp_path, capsys, args, message):
    code = _train(sim_data, tmp_path, *[a.format(root=sim_data) for a in args])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing was started


def test_train_then_eval_and_bad_eval_input(sim_data, tmp_path, capsys):
    assert (
        _train(
            sim_data,
            tmp_path,
            "--robot",
            str(sim_data / "robot"),
            "--human",
            str(sim_data / "human"),
            "--steps",
            "1",
        )
        == 0
    )
    run = tmp_path / "run"
    assert main(["eval", "--checkpoint", str(run), "--task", "srp", "--trials", "1", "--no-progress"]) == 2
    assert "not on task 'srp'" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(tmp_path), "--task", "pwb", "--no-progress"]) == 2
    assert "not a checkpoint" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(run), "--task", "pwc", "--no-progress"]) == 2
    assert "unknown task" in capsys.readouterr().err
    args = [
        "eval",
        "--checkpoint",
        str(run),
        "--task",
        "pwb",
        "--trials",
        "2",
        "--max-steps",
        "15",
        "--videos",
        "1",
    ]
    assert main([*args, "--no-progress", "--out", str(tmp_path / "ev")]) == 0
    assert (tmp_path / "ev" / "report.json").is_file() and (
        tmp_path / "ev" / "videos" / "trial_00.mp4"
    ).is_file()
