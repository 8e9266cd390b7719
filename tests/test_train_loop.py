"""Training loop: resume equals an uninterrupted run weight for weight; killed saves are never loaded."""

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from traj2action import constants as C
from traj2action.config import ConfigError, override
from traj2action.train import checkpoint as ck
from traj2action.train.config import TRAIN_PRESETS
from traj2action.train.data import TrainingData
from traj2action.train.trainer import read_metrics, train


class FakeSamples(torch.utils.data.Dataset):
    """Deterministic samples in the contract's form for the tiny model (8-step chunks, 32 px images)."""

    def __init__(self, n=12, chunk=8, size=32, env_dim=6):
        self.n, self.chunk, self.size, self.env_dim = n, chunk, size, env_dim

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        g = np.random.default_rng(i)
        human = i % 3 == 2
        h = self.chunk
        out = {
            f"{C.IMAGE_PREFIX}{cam}": g.uniform(-1, 1, (3, self.size, self.size)).astype(np.float32)
            for cam in C.CAMERAS
        }
        out.update({f"{C.IMAGE_MASK_PREFIX}{cam}": np.bool_(True) for cam in C.CAMERAS})
        out[C.STATE] = np.zeros(8, np.float32) if human else g.normal(size=8).astype(np.float32)
        out[C.TRAJECTORY_STATE] = g.normal(size=3).astype(np.float32)
        out[C.ENVIRONMENT_STATE] = g.normal(size=self.env_dim).astype(np.float32)
        out[C.ACTION] = np.zeros((h, 7), np.float32) if human else g.normal(size=(h, 7)).astype(np.float32)
        out[C.ACTION_IS_PAD] = np.full(h, human)
        out[C.TRAJECTORY] = g.normal(size=(h, 3)).astype(np.float32)
        out[C.TRAJECTORY_IS_PAD] = np.arange(h) >= h - (i % 3)
        out[C.HAS_ACTION] = np.bool_(not human)
        out[C.TASK] = "pick up the water bottle"
        return out


def _stats():
    def s(n):
        return {"mean": [0.0] * n, "std": [1.0] * n}

    return {
        C.STATE: s(8),
        C.ACTION: s(7),
        C.TRAJECTORY_STATE: s(3),
        C.TRAJECTORY: s(3),
        C.ENVIRONMENT_STATE: s(6),
    }


def _data():
    ds = FakeSamples()
    return TrainingData(ds, (torch.ones(len(ds)),), _stats(), {"datasets": ["fake"], "tasks": ["pick"]})


def _cfg(*extra):
    return override(TRAIN_PRESETS["tiny"], ["steps=3", "save_every=1", "keep_checkpoints=0", *extra])


def _weights(run, step):
    return load_file(str(run / ck.CHECKPOINTS / ck.step_dir_name(step) / ck.PRETRAINED / "model.safetensors"))


def test_resume_matches_uninterrupted_run(tmp_path):
    straight = train(_cfg(), tmp_path / "a", _data(), progress=False)
    assert straight.step == 3 and straight.resumed_from == 0
    first = train(_cfg("steps=2"), tmp_path / "b", _data(), progress=False)
    assert first.step == 2
    resumed = train(_cfg(), tmp_path / "b", _data(), progress=False)
    assert resumed.resumed_from == 2 and resumed.step == 3
    a, b = _weights(tmp_path / "a", 3), _weights(tmp_path / "b", 3)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # training actually moved the weights
    w1 = _weights(tmp_path / "a", 1)
    assert any(not torch.equal(w1[k], a[k]) for k in a)
    info = json.loads((tmp_path / "b" / "run.json").read_text())
    assert info["status"] == "finished" and [s["from_step"] for s in info["segments"]] == [0, 2]
    assert [m["step"] for m in read_metrics(tmp_path / "b")] == [1, 2, 3]


def test_gradient_accumulation_runs_end_to_end(tmp_path):
    # Two micro-batches of 2 hold the rows of one batch of 4 (test_train_optim checks the indices), so the
    # loss is close; not equal, as each micro-batch draws its own noise and flow times.
    one = train(_cfg("steps=1"), tmp_path / "one", _data(), progress=False)
    two = train(_cfg("steps=1", "grad_accum=2"), tmp_path / "two", _data(), progress=False)
    assert two.step == 1 and np.isfinite(two.last_losses["loss"])
    assert abs(two.last_losses["loss"] - one.last_losses["loss"]) < 0.5 * one.last_losses["loss"]


def test_auto_precision_is_bf16_only_where_the_device_computes_it_natively(tmp_path, monkeypatch):
    # An AVX2-only CPU emulates bf16 matmuls (0.3 against 54 GFLOP/s in fp32): there "auto" trains in fp32.
    from traj2action.train import config

    assert (
        TRAIN_PRESETS["sim-state"].mixed_precision == "auto"
        and TRAIN_PRESETS["pi0"].mixed_precision == "auto"
    )
    for native, precision in ((True, "bf16"), (False, "no")):
        monkeypatch.setattr(config, "bf16_is_native", lambda device, native=native: native)
        assert config.resolve_precision("auto", "cpu") == precision
        assert (
            config.resolve_precision("no", "cpu") == "no"
            and config.resolve_precision("bf16", "cpu") == "bf16"
        )
    # The run records what it trained in, not "auto" (accelerate's state is per process: fp32 here, as in
    # every other test of this process).
    train(_cfg("steps=1", "mixed_precision=auto"), tmp_path / "r", _data(), progress=False)
    assert json.loads((tmp_path / "r" / "run.json").read_text())["mixed_precision"] == "no"


def test_rerun_of_finished_run_does_nothing(tmp_path):
    train(_cfg("steps=1"), tmp_path / "r", _data(), progress=False)
    again = train(_cfg("steps=1"), tmp_path / "r", _data(), progress=False)
    assert again.resumed_from == 1 and again.wall_s == 0.0


def test_resume_with_other_config_is_refused(tmp_path):
    train(_cfg("steps=1"), tmp_path / "r", _data(), progress=False)
    with pytest.raises(ConfigError, match=r"optim\.lr"):
        train(_cfg("steps=2", "optim.lr=3e-4"), tmp_path / "r", _data(), progress=False)


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed")
def test_wandb_without_the_package_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match=r"traj2action\[wandb\]"):
        train(_cfg("steps=1", "log_with=tensorboard,wandb"), tmp_path / "r", _data(), progress=False)


def test_out_dir_that_is_not_a_run_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not a training run"):
        train(_cfg("steps=1"), tmp_path, _data(), progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_killed_save_is_never_loaded(tmp_path, monkeypatch):
    run = tmp_path / "r"
    train(_cfg("steps=1"), run, _data(), progress=False)
    real_save = torch.save

    def dying_save(obj, path, *a, **k):
        real_save(obj, path, *a, **k)
        raise KeyboardInterrupt  # killed right after writing the training state

    monkeypatch.setattr(ck.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg("steps=2"), run, _data(), progress=False)
    monkeypatch.undo()
    assert [s for s, _ in ck.list_checkpoints(run)] == [1]
    assert any(p.name.startswith(".tmp-") for p in (run / ck.CHECKPOINTS).iterdir())
    resumed = train(_cfg("steps=2"), run, _data(), progress=False)
    assert resumed.resumed_from == 1 and resumed.step == 2
    assert not any(p.name.startswith(".tmp-") for p in (run / ck.CHECKPOINTS).iterdir())


def test_a_killed_segment_keeps_its_time_up_to_its_last_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "r"
    real_save = ck.save_checkpoint

    def dying_save(run_dir, step, *a, **k):
        if step == 2:
            raise KeyboardInterrupt  # killed before the second checkpoint
        return real_save(run_dir, step, *a, **k)

    monkeypatch.setattr(ck, "save_checkpoint", dying_save)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(), run, _data(), progress=False)
    monkeypatch.undo()
    (killed,) = json.loads((run / "run.json").read_text())["segments"]
    assert killed["to_step"] == 1 and killed["wall_s"] > 0
    train(_cfg(), run, _data(), progress=False)
    info = json.loads((run / "run.json").read_text())
    assert [(s["from_step"], s["to_step"]) for s in info["segments"]] == [(0, 1), (1, 3)]
    assert info["wall_s"] == pytest.approx(sum(s["wall_s"] for s in info["segments"]))


def test_truncated_checkpoint_is_refused(tmp_path):
    run = tmp_path / "r"
    train(_cfg("steps=1"), run, _data(), progress=False)
    path = run / ck.CHECKPOINTS / ck.step_dir_name(1)
    weights = path / ck.PRETRAINED / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ck.CheckpointError, match=r"model\.safetensors"):
        ck.verify_checkpoint(path)
    assert ck.latest_checkpoint(run) is None
    (path / ck.MARKER).unlink()
    with pytest.raises(ck.CheckpointError, match="COMPLETE"):
        ck.resolve_checkpoint(path)
    with pytest.raises(ck.CheckpointError, match="not a checkpoint"):
        ck.resolve_checkpoint(tmp_path)


@pytest.mark.slow
def test_compiled_training_matches_eager(tmp_path):
    """``compile=true`` trains the same model: the same losses, to float32 rounding, over a few steps."""
    eager = train(_cfg("steps=3"), tmp_path / "eager", _data(), progress=False)
    compiled = train(_cfg("steps=3", "compile=true"), tmp_path / "compiled", _data(), progress=False)
    for key in ("loss", "trajectory_loss", "action_loss"):
        assert compiled.last_losses[key] == pytest.approx(eager.last_losses[key], rel=1e-4), key


def test_a_run_of_an_older_version_is_refused_naming_its_config(tmp_path):
    run = tmp_path / "old"
    train(_cfg("steps=1"), run, _data(), progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    saved["data"]["robot_fps"] = None  # a field of the two-clock versions
    (run / "train_config.json").write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match=r"train_config\.json.*robot_fps.*another traj2action version"):
        train(_cfg("steps=2"), run, _data(), progress=False)


def test_compiled_loss_does_not_recompile_for_each_arrangement_of_prompts(monkeypatch):
    """Prompts are tokenized before the compiled loss: a batch's strings never reach a dynamo guard, so
    PTT's two prompts in ever new orders compile once (they recompiled up to the cache limit, then ran
    eager)."""
    import torch._dynamo.testing

    from traj2action import constants as C
    from traj2action.model import InputError, build_policy, synthetic_batch, unit_stats
    from traj2action.train.trainer import TrainingLoss

    torch._dynamo.reset()
    counter = torch._dynamo.testing.CompileCounter()
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real_compile(fn, backend=counter, dynamic=False))
    cfg = TRAIN_PRESETS["tiny"].model
    loss = TrainingLoss(build_policy(cfg, unit_stats(cfg)), compile=True)
    prompts = ["put the tomato in the yellow tray", "put the tomato in the blue tray!!"]  # same length
    frames = []
    for order in ([0, 1, 0, 1], [1, 0, 0, 1], [1, 1, 0, 0]):
        batch = synthetic_batch(cfg, 4, human_rows=1)
        batch[C.TASK] = [prompts[i] for i in order]
        assert torch.isfinite(loss(batch)["loss"])
        frames.append(counter.frame_count)
    assert frames[0] >= 1 and frames == [frames[0]] * 3
    batch[C.STATE] = torch.full_like(batch[C.STATE], float("nan"))  # checked before the graph, by name
    with pytest.raises(InputError, match=r"observation\.state.*NaN"):
        loss(batch)


def test_nan_weights_are_never_saved_and_the_run_is_not_reported_finished(tmp_path, monkeypatch):
    """A step that leaves NaN weights behind a finite loss (the loss is computed before the update) stops
    the run before its checkpoint; run.json says failed, and the last good checkpoint stays the latest."""
    real_step = torch.optim.AdamW.step

    def poisoning_step(self, *a, **k):
        out = real_step(self, *a, **k)
        if self.state[self.param_groups[0]["params"][0]]["step"] == 3:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", poisoning_step)
    run = tmp_path / "nan"
    with pytest.raises(
        FloatingPointError, match=r"not finite at step 3.*Last good checkpoint: .*step_000002"
    ):
        train(_cfg(), run, _data(), progress=False)
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "failed" and "FloatingPointError" in info["error"]
    assert ck.latest_checkpoint(run).name == ck.step_dir_name(2)


@pytest.mark.parametrize("damaged", ["metrics.jsonl", "train_config.json", "run.json"])
def test_a_half_written_json_does_not_block_resume(tmp_path, damaged):
    """As a full disk or a kill leaves them: a torn last metrics line, a torn train_config.json (the
    checkpoint holds a copy) or run.json (rebuilt); the resumed run ends where an uninterrupted one does."""
    straight = train(_cfg(), tmp_path / "a", _data(), progress=False)
    run = tmp_path / "b"
    train(_cfg("steps=2"), run, _data(), progress=False)
    path = run / damaged
    if damaged == "metrics.jsonl":
        with open(path, "a") as f:
            f.write('{"step": 3, "loss": 0.')
    else:
        path.write_text(path.read_text()[:40])
    resumed = train(_cfg(), run, _data(), progress=False)
    assert resumed.resumed_from == 2 and resumed.step == 3
    assert resumed.last_losses["loss"] == pytest.approx(straight.last_losses["loss"])
    assert [m["step"] for m in read_metrics(run)] == [1, 2, 3]
    assert json.loads((run / "run.json").read_text())["status"] == "finished"


def test_a_full_disk_is_one_clear_error_and_run_json_stays_truthful(tmp_path, monkeypatch):
    import errno

    from traj2action.errors import RunError

    real_save = ck.save_checkpoint

    def full_disk(run_dir, step, *a, **k):
        if step == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(run_dir / "checkpoints"))
        return real_save(run_dir, step, *a, **k)

    monkeypatch.setattr(ck, "save_checkpoint", full_disk)
    run = tmp_path / "full"
    with pytest.raises(RunError, match=r"no space left on the device .*checkpoints.*step_000001"):
        train(_cfg(), run, _data(), progress=False)
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "failed" and "No space left" in info["error"]


def test_same_size_corruption_of_a_checkpoint_is_refused_by_its_checksum(tmp_path):
    run = tmp_path / "r"
    train(_cfg("steps=1"), run, _data(), progress=False)
    path = run / ck.CHECKPOINTS / ck.step_dir_name(1)
    weights = path / ck.PRETRAINED / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-10] ^= 0xFF  # same size, one byte of a weight changed
    weights.write_bytes(bytes(raw))
    assert ck.verify_checkpoint(path) == 1  # listing checks sizes only (cheap)
    with pytest.raises(ck.CheckpointError, match=r"model\.safetensors does not match its SHA-256"):
        ck.resolve_checkpoint(run)
    with pytest.raises(ck.CheckpointError, match="SHA-256"):
        train(_cfg("steps=2"), run, _data(), progress=False)  # never resumed from


def test_a_kill_while_pruning_or_replacing_leaves_no_half_checkpoint(tmp_path, monkeypatch):
    import shutil

    run = tmp_path / "r"
    train(_cfg("keep_checkpoints=0"), run, _data(), progress=False)
    real_rmtree = shutil.rmtree

    def killed_rmtree(path, *a, **k):
        raise KeyboardInterrupt  # killed mid-delete

    monkeypatch.setattr(shutil, "rmtree", killed_rmtree)
    with pytest.raises(KeyboardInterrupt):
        ck.prune(run, keep=1)
    monkeypatch.setattr(shutil, "rmtree", real_rmtree)
    names = sorted(p.name for p in (run / ck.CHECKPOINTS).iterdir())
    assert [n for n in names if n.startswith("step_")] == ["step_000002", "step_000003"]  # step 1 left whole
    assert [s for s, _ in ck.list_checkpoints(run)] == [2, 3]
    ck.remove_stale(run)
    assert sorted(p.name for p in (run / ck.CHECKPOINTS).iterdir()) == ["step_000002", "step_000003"]

    real_replace = os.replace

    def killed_between_renames(src, dst):
        if Path(dst).name == "step_000003":  # the old step 3 is already aside; the new one never arrives
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed_between_renames)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(run, 3, lambda d: d.mkdir(), {"step": 3}, {})
    monkeypatch.setattr(os, "replace", real_replace)
    assert not (run / ck.CHECKPOINTS / "step_000003").exists()
    ck.remove_stale(run)  # puts the old step 3 back
    assert [s for s, _ in ck.list_checkpoints(run)] == [2, 3]
    ck.resolve_checkpoint(run / ck.CHECKPOINTS / "step_000003")
