"""GPU smoke run at pi0 size, for whoever has a GPU: what the project's CPU machines cannot measure.

Random weights (timings and memory do not depend on values), the ``pi0`` model preset with the byte
tokenizer (no vocabulary file needed; the embedding keeps pi0's size). Measures, in one run:
- ``--steps`` bf16-autocast training steps of traj2action (fp32 master weights, AdamW, as the trainer runs
  on a GPU): median step time, samples/s, peak GPU memory;
- one sampled chunk at batch 1 (KV cache, the preset's Euler steps) for traj2action and for the baseline,
  in bf16, median of ``--repeats``, and their latency ratio.

``--device cpu --preset tiny`` runs the same code on a CPU in seconds (the tests do), so the script cannot
rot unseen; the figures worth quoting come from a GPU.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from traj2action.config import override
from traj2action.model import MODEL_PRESETS, build_policy, synthetic_batch, unit_stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu (a self-check only)")
    parser.add_argument("--preset", default="pi0", help="model preset (pi0; tiny for the CPU self-check)")
    parser.add_argument("--steps", type=int, default=20, help="timed training steps (after 2 warm-up steps)")
    parser.add_argument("--batch-size", type=int, default=8, help="training rows per step")
    parser.add_argument("--repeats", type=int, default=10, help="timed chunks per variant")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _config(preset: str, variant: str):
    cfg = MODEL_PRESETS[preset]
    fields = [f"variant={variant}"]
    if cfg.tokenizer == "paligemma":
        fields.append("tokenizer=bytes")  # timing needs no vocabulary file
    return override(cfg, fields)


def _train(cfg, device: torch.device, steps: int, batch_size: int) -> dict:
    torch.manual_seed(0)
    policy = build_policy(cfg, unit_stats(cfg)).to(device).train()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-5, fused=device.type == "cuda")
    batch = synthetic_batch(cfg, batch_size, human_rows=batch_size // 4)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for i in range(steps + 2):  # two warm-up steps: allocator, kernels, optimiser state
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss = policy.compute_loss(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        _sync(device)
        if i >= 2:
            times.append(time.perf_counter() - t0)
    if not torch.isfinite(loss):
        raise RuntimeError(f"gpu-smoke: the training loss is {loss.item()} after {steps + 2} steps")
    step_s = statistics.median(times)
    out = {
        "batch_size": batch_size,
        "median_step_s": round(step_s, 4),
        "samples_per_s": round(batch_size / step_s, 2),
        "final_loss": round(loss.item(), 4),
        "parameters_m": round(sum(p.numel() for p in policy.parameters()) / 1e6, 1),
    }
    if device.type == "cuda":
        out["peak_gpu_memory_gib"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
    del policy, optimizer
    return out


def _latency(cfg, device: torch.device, repeats: int) -> float:
    torch.manual_seed(0)
    policy = build_policy(cfg, unit_stats(cfg)).to(device=device, dtype=torch.bfloat16).eval()
    obs = synthetic_batch(cfg, 1)
    policy.sample(obs)  # warm-up
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        policy.sample(obs)
        _sync(device)
        times.append(time.perf_counter() - t0)
    del policy
    return statistics.median(times)


def run(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(
            "gpu-smoke: no CUDA device is visible to torch (torch.cuda.is_available() is False); install a "
            "CUDA build of torch (README, 'On a GPU machine'), or run `--device cpu --preset tiny` as a self-check"
        )
    if args.preset not in MODEL_PRESETS:
        raise SystemExit(f"gpu-smoke: unknown preset {args.preset!r}; presets: {', '.join(MODEL_PRESETS)}")
    print(f"[gpu-smoke] {args.steps} training steps, {args.preset}, batch {args.batch_size}", file=sys.stderr)
    train = _train(_config(args.preset, "traj2action"), device, args.steps, args.batch_size)
    if device.type == "cuda":
        torch.cuda.empty_cache()
    print("[gpu-smoke] chunk latency, traj2action and baseline (bf16)", file=sys.stderr)
    latency = {
        v: _latency(_config(args.preset, v), device, args.repeats) for v in ("traj2action", "baseline")
    }
    return {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "preset": args.preset,
        "train_bf16_autocast": train,
        "chunk_latency_bf16_s": {v: round(s, 4) for v, s in latency.items()},
        "latency_ratio_traj2action_over_baseline": round(latency["traj2action"] / latency["baseline"], 3),
    }
