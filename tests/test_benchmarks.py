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


def test_bench_train_times_a_reference_commit_in_the_same_run_and_cleans_up(capsys):
    """``--reference REV`` runs REV's own ``bench train`` in a temporary worktree and reports the ratio;
    the worktree is gone afterwards."""
    import subprocess
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    if subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout")

    def worktrees():
        return subprocess.run(
            ["git", "-C", str(repo), "worktree", "list"], capture_output=True, text=True
        ).stdout

    before = worktrees()
    args = ["bench", "train", "--preset", "tiny", "--steps", "1", "--loader-steps", "0", "--threads", "1"]
    assert main([*args, "--reference", "HEAD"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reference"]["commit"] == "HEAD" and out["reference"]["preset"] == "tiny"
    # the reported ratio is rounded to 0.01: a slow reference (a loaded machine) makes that more than 1%
    assert out["speedup_vs_reference"] == pytest.approx(
        out["samples_per_s"] / out["reference"]["samples_per_s"], abs=0.006
    )
    assert worktrees() == before
