"""Benchmarks that no CI machine runs at full size still run: their CPU self-checks."""

import json

import pytest

from traj2action.cli.main import main


def test_gpu_smoke_self_check_on_cpu_prints_its_figures(capsys):
    assert (
        main(["bench", "gpu_smoke", "--device", "cpu", "--preset", "tiny", "--steps", "1", "--repeats", "1"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["device"] == "cpu" and out["train_bf16_autocast"]["samples_per_s"] > 0
    assert set(out["chunk_latency_bf16_s"]) == {"traj2action", "baseline"}
    assert out["latency_ratio_traj2action_over_baseline"] > 0


def test_gpu_smoke_without_a_gpu_says_so(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the same on a machine with a GPU
    with pytest.raises(SystemExit, match="no CUDA device"):
        main(["bench", "gpu_smoke"])
