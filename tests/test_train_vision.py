"""``traj2action pretrain-vision`` and ``init_vision``: the tower trains, travels into a fresh policy
exactly, and bad folders, other towers and state-only presets are refused by name."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from traj2action.cli.main import main
from traj2action.config import ConfigError, override
from traj2action.data.synthetic import write_synthetic
from traj2action.model import MODEL_PRESETS, build_policy, unit_stats
from traj2action.model.layers import SiglipVision
from traj2action.model.pretrained import CheckpointError
from traj2action.train.config import TRAIN_PRESETS
from traj2action.train.vision import (
    CONFIG,
    WEIGHTS,
    VisionPretrainConfig,
    init_vision,
    load_vision,
    position_columns,
    pretrain_vision,
)

TINY = MODEL_PRESETS["tiny"]
FAST = VisionPretrainConfig(
    steps=3, batch_size=4, eval_batches=1, warmup_steps=1, torch_threads=1, bf16=False
)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("vision")
    kw = dict(episodes=2, length=12, image_size=32, environment_state_dim=14, fps=10)
    return {
        "root": root,
        "robot": write_synthetic(root / "robot", "robot", **kw),
        "held_out": write_synthetic(root / "held_out", "robot", **kw, seed=3),
        "no_env": write_synthetic(root / "no_env", "robot", episodes=1, length=12, image_size=32, fps=10),
    }


@pytest.fixture(scope="module")
def pretrained(data):
    out = data["root"] / "tower"
    torch.manual_seed(FAST.seed)
    scratch = SiglipVision(TINY.vision).state_dict()
    record = pretrain_vision(TINY, FAST, [data["robot"]], out, held_out=[data["held_out"]], progress=False)
    return out, record, scratch


def test_position_columns_pick_each_bodys_position():
    assert position_columns(14).tolist() == [0, 1, 2, 7, 8, 9]
    with pytest.raises(ConfigError, match="not 7 per body"):
        position_columns(6)


def test_pretrain_writes_the_tower_and_its_errors(pretrained, data):
    out, record, _ = pretrained
    assert (out / WEIGHTS).is_file() and (out / CONFIG).is_file()
    meta = json.loads((out / CONFIG).read_text())
    assert meta["format"] == "traj2action-vision" and meta["cameras"] == list(TINY.cameras)
    assert [c["step"] for c in meta["curve"]] == [0, 2]
    assert len(record["train"]["error_cm"]) == 2  # two bodies
    (held,) = record["held_out"].values()
    assert all(e > 0 for e in held["error_cm"] + held["mean_error_cm"])
    assert set(load_file(str(out / WEIGHTS))) == set(SiglipVision(TINY.vision).state_dict())


def test_the_tower_learns_and_a_fresh_policy_starts_from_it_exactly(pretrained):
    out, _, scratch = pretrained
    saved = load_file(str(out / WEIGHTS))
    assert not torch.equal(
        saved["patch_embedding.weight"], scratch["patch_embedding.weight"]
    )  # gradients flowed
    policy = build_policy(TINY, unit_stats(TINY))
    init_vision(policy, out)
    for k, v in policy.vision.state_dict().items():
        assert torch.equal(v, saved[k]), k


def test_train_starts_from_the_pretrained_tower(pretrained, data, monkeypatch):
    out, _, _ = pretrained
    seen = []
    import traj2action.train.vision as tv

    monkeypatch.setattr(tv, "init_vision", lambda policy, d: seen.append(str(d)))
    run = data["root"] / "run"
    args = ["train", "--preset", "tiny", "--robot", str(data["robot"]), "--out", str(run), "--steps", "1"]
    assert main([*args, "--no-progress", f"init_vision={out}"]) == 0
    assert seen == [str(out)]
    assert json.loads((run / "train_config.json").read_text())["init_vision"] == str(out)


def test_another_tower_or_a_broken_folder_is_refused(pretrained, tmp_path):
    out, _, _ = pretrained
    wider = dataclasses.replace(TINY.vision, width=64)
    with pytest.raises(CheckpointError, match="width"):
        load_vision(out, wider)
    with pytest.raises(CheckpointError, match="not a pretrain-vision folder"):
        load_vision(tmp_path, TINY.vision)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / CONFIG).write_text((out / CONFIG).read_text())
    (broken / WEIGHTS).write_bytes((out / WEIGHTS).read_bytes()[:100])
    with pytest.raises(CheckpointError, match="unreadable"):
        load_vision(broken, TINY.vision)


def test_bad_inputs_are_named(pretrained, data):
    out, _, _ = pretrained
    with pytest.raises(ConfigError, match=r"no observation\.environment_state"):
        pretrain_vision(TINY, FAST, [data["no_env"]], data["root"] / "x", progress=False)
    with pytest.raises(FileExistsError, match="exists"):
        pretrain_vision(TINY, FAST, [data["robot"]], out, progress=False)
    state_only = override(TRAIN_PRESETS["tiny"], ["model.use_images=false", f"init_vision={out}"])
    with pytest.raises(ConfigError, match="reads no images"):
        state_only.validate()


def test_the_cli_prints_the_errors(data, capsys):
    out = data["root"] / "cli_tower"
    args = ["pretrain-vision", "--preset", "tiny", "--data", str(data["robot"]), "--out", str(out)]
    assert main([*args, "--no-progress", "steps=2", "batch_size=2", "eval_batches=1", "bf16=false"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["out"] == str(out) and len(printed["train"]["error_cm"]) == 2
