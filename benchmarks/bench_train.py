"""Training throughput of a training preset, and how much of the machine's matmul throughput it uses.

Measures, in one run: (1) dense matmul GFLOP/s in the preset's dtype (bf16 under autocast, else fp32);
(2) the model's FLOPs per training sample (forward + backward, counted by torch's FLOP counter);
(3) optimiser steps on a fixed in-memory batch (the model's own speed), eager and, with ``--compile``,
through ``torch.compile`` (the ``compile=true`` training path, after its compile time) and (4) steps through
the real data loader on a generated dataset (what a run sees, video decoding included). Reports medians;
a batch is ``batch_size`` robot rows plus the human rows beside them (``data.human_batch_size``).

``--reference REV`` also runs ``bench train`` of an earlier commit (a temporary git worktree, the same preset,
variant, threads and steps, eager as that code trained) right after, in the same process tree, and reports
``speedup_vs_reference``: this code's training path (compiled with ``--compile``) over REV's samples/s.
Compare at the same rows per step: issue 15's code (9d4b787) drew 32 rows, half of them human on the
generated data, which ``--batch-size 16 --human-batch-size 16`` reproduces here.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="sim", help="training preset")
    p.add_argument("--variant", default="traj2action")
    p.add_argument("--steps", type=int, default=8, help="timed optimiser steps (after 2 warm-up steps)")
    p.add_argument("--batch-size", type=int, help="default: the preset's")
    p.add_argument(
        "--loader-steps", type=int, default=4, help="timed steps through the data loader (0: skip)"
    )
    p.add_argument("--no-fp32", action="store_true", help="skip the fp32 comparison of a bf16 preset")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument(
        "--human-batch-size", type=int, help="human rows beside the robot rows (default: the preset's)"
    )
    p.add_argument("--compile", action="store_true", help="also time the torch.compile training path")
    p.add_argument("--reference", metavar="REV", help="also time this git commit's code (see the docstring)")


def matmul_gflops(dtype: torch.dtype, n: int = 2048, repeats: int = 5, enough_s: float = 0.05) -> float:
    """Median GFLOP/s of an n x n x n matmul (2 n^3 FLOPs) in ``dtype``, n doubling from 256 up to ``n``
    until one product takes ``enough_s``: where a dtype is emulated (bf16 on an AVX2 CPU, 0.3 GFLOP/s), a
    2048-cube product takes a minute."""
    size = 256
    while True:
        a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
        t0 = time.perf_counter()
        a @ b
        if size >= n or time.perf_counter() - t0 >= enough_s:
            break
        size *= 2
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * size**3 / statistics.median(times) / 1e9


def flops_per_sample(policy, batch, batch_size: int, autocast: bool) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        policy.compute_loss(batch)["loss"].backward()
    policy.zero_grad(set_to_none=True)
    return counter.get_total_flops() / batch_size


def _timed_steps(policy, optimizer, batches, autocast: bool, loss_fn=None) -> list[float]:
    loss_fn = loss_fn or policy.compute_loss
    times = []
    for batch in batches:
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss = loss_fn(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - t0)
    return times


def reference_run(args: argparse.Namespace) -> dict:
    """``bench train`` of commit ``args.reference`` in a temporary worktree (its own benchmark file and its
    package, on this interpreter), eager, with this run's preset, variant, threads and steps."""
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "reference"
        subprocess.run(
            ["git", "-C", str(repo), "worktree", "add", "--detach", str(tree), args.reference],
            check=True,
            capture_output=True,
        )
        try:
            cmd = [sys.executable, "-c", "from traj2action.cli.main import main; main()", "bench", "train"]
            cmd += ["--preset", args.preset, "--variant", args.variant, "--threads", str(args.threads)]
            cmd += ["--steps", str(args.steps), "--loader-steps", "0", "--no-fp32"]
            env = {**os.environ, "PYTHONPATH": str(tree)}
            print(f"[bench train] reference {args.reference}: {' '.join(cmd[3:])}", file=sys.stderr)
            out = subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True, text=True).stdout
        finally:
            subprocess.run(
                ["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)], capture_output=True
            )
    return {"commit": args.reference, **json.loads(out)}


def run(args: argparse.Namespace) -> dict:
    from traj2action.config import override
    from traj2action.data.synthetic import write_synthetic
    from traj2action.model.policy import build_policy
    from traj2action.train.config import TRAIN_PRESETS, resolve_precision, with_variant
    from traj2action.train.data import build_training_data, fit_environment_state_dim, make_dataloader
    from traj2action.train.optim import build_optimizer
    from traj2action.train.trainer import TrainingLoss

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    cfg = with_variant(TRAIN_PRESETS[args.preset], args.variant)
    if args.batch_size:
        cfg = override(cfg, [f"batch_size={args.batch_size}"])
    if args.human_batch_size:
        cfg = override(cfg, [f"data.human_batch_size={args.human_batch_size}"])
    m = cfg.model
    autocast = resolve_precision(cfg.mixed_precision, "cpu") == "bf16"  # as training would on this CPU
    dtype = torch.bfloat16 if autocast else torch.float32
    print("[bench train] matmul throughput (bf16, fp32)", file=sys.stderr)
    gflops = {d: matmul_gflops(d) for d in (torch.bfloat16, torch.float32)}
    with tempfile.TemporaryDirectory() as tmp:
        env_dim = m.environment_state_dim or None
        robot = write_synthetic(
            Path(tmp) / "robot",
            "robot",
            episodes=4,
            length=80,
            image_size=m.vision.image_size,
            environment_state_dim=env_dim,
        )
        human = write_synthetic(
            Path(tmp) / "human",
            "human",
            episodes=4,
            length=80,
            image_size=m.vision.image_size,
            environment_state_dim=env_dim,
            seed=1,
        )
        cfg = fit_environment_state_dim(cfg, [robot])
        data = build_training_data(cfg, [robot], [human] if m.variant != "baseline" else [])
        torch.manual_seed(0)
        policy = build_policy(cfg.model, data.stats)
        optimizer = build_optimizer(list(policy.parameters()), cfg.optim)
        rows = data.mixture(cfg).batch_size
        loader = make_dataloader(data, cfg)  # what training reads
        it = iter(loader)
        batch = next(it)
        fps = flops_per_sample(policy, batch, rows, autocast)
        print(f"[bench train] {args.steps} model steps, batch {rows}", file=sys.stderr)
        _timed_steps(policy, optimizer, [batch] * 2, autocast)
        model_times = _timed_steps(policy, optimizer, [batch] * args.steps, autocast)
        compiled_times, compile_s = [], None
        if args.compile:
            print("[bench train] compiling (forward + backward)", file=sys.stderr)
            fn = TrainingLoss(policy, compile=True)  # the trainer's compiled loss
            t0 = time.perf_counter()
            _timed_steps(policy, optimizer, [batch] * 2, autocast, fn)
            compile_s = time.perf_counter() - t0
            compiled_times = _timed_steps(policy, optimizer, [batch] * args.steps, autocast, fn)
        fp32_times = []
        if autocast and not args.no_fp32:
            print(f"[bench train] {args.steps} model steps in fp32 for comparison", file=sys.stderr)
            fp32_times = _timed_steps(policy, optimizer, [batch] * args.steps, False)
        loader_times = []
        if args.loader_steps:
            print(f"[bench train] {args.loader_steps} steps through the loader", file=sys.stderr)
            for _ in range(args.loader_steps):
                t0 = time.perf_counter()
                b = next(it)
                _timed_steps(policy, optimizer, [b], autocast)
                loader_times.append(time.perf_counter() - t0)
    step_s = statistics.median(model_times)
    samples_s = rows / step_s
    achieved = fps * samples_s / 1e9
    fp32_samples_s = rows / statistics.median(fp32_times) if fp32_times else None
    compiled_s = rows / statistics.median(compiled_times) if compiled_times else None
    result = {
        "preset": args.preset,
        "variant": m.variant,
        "dtype": str(dtype).removeprefix("torch."),
        "batch_size": cfg.batch_size,
        "rows_per_step": rows,
        "threads": torch.get_num_threads(),
        "parameters_m": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
        "model_gflop_per_sample": round(fps / 1e9, 3),
        "median_step_s": round(step_s, 4),
        "samples_per_s": round(samples_s, 2),
        "compiled_samples_per_s": round(compiled_s, 2) if compiled_s else None,
        "compile_speedup": round(compiled_s / samples_s, 2) if compiled_s else None,
        "compile_warmup_s": round(compile_s, 1) if compile_s else None,
        "samples_per_s_with_loader": round(rows / statistics.median(loader_times), 2)
        if loader_times
        else None,
        "achieved_gflop_s": round(achieved, 1),
        "matmul_gflop_s": round(gflops[dtype], 1),
        "fraction_of_matmul": round(achieved / gflops[dtype], 3),
        "matmul_gflop_s_by_dtype": {str(d).removeprefix("torch."): round(g, 1) for d, g in gflops.items()},
        "fp32_samples_per_s": round(fp32_samples_s, 2) if fp32_samples_s else None,
        "bf16_speedup_over_fp32": round(samples_s / fp32_samples_s, 2) if fp32_samples_s else None,
    }
    if args.reference:
        ref = reference_run(args)
        result["reference"] = ref
        result["speedup_vs_reference"] = round((compiled_s or samples_s) / ref["samples_per_s"], 2)
    return result
