"""Chunk sampling latency: traj2action vs baseline on a pi0-shaped model, and the small simulation preset.

One run builds each policy from the same preset (random weights: timing does not depend on values),
samples one chunk at batch 1 with KV caching and ``num_steps`` Euler steps, and reports the median over
``--repeats`` after one warm-up, peak resident memory and the parameter count of every part.
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import statistics
import sys
import time

import torch

from traj2action.config import override
from traj2action.model import MODEL_PRESETS, build_policy, synthetic_batch, unit_stats

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pi0-depth", type=int, default=18, help="layers of the pi0-shaped model (pi0: 18)")
    parser.add_argument("--vision-depth", type=int, default=27, help="SigLIP layers (So400m: 27)")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="bf16", help="weights and compute dtype")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--small-repeats", type=int, default=20)
    parser.add_argument("--skip-pi0", action="store_true", help="only the small preset")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux reports KiB


def _params(policy) -> dict[str, int]:
    parts = {
        "vision": ["vision.", "projector."],
        "vlm": ["vlm.", "embed_tokens.", "env_proj."],
        "action_expert": ["action_expert.", "action_head."],
        "trajectory_expert": ["trajectory_expert.", "trajectory_head."],
    }
    out = {name: 0 for name in parts}
    for key, p in policy.named_parameters():
        for name, prefixes in parts.items():
            if key.startswith(tuple(prefixes)):
                out[name] += p.numel()
    out["total"] = sum(p.numel() for p in policy.parameters())
    return out


def _time_chunk(policy, obs, repeats: int) -> dict[str, float]:
    """Wall time, and process CPU time (all threads; steadier than wall time on a shared machine)."""
    policy.sample(obs)  # warm-up: allocator, oneDNN kernels
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        policy.sample(obs)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "median_s": statistics.median(wall),
        "min_s": min(wall),
        "max_s": max(wall),
        "median_cpu_s": statistics.median(cpu),
    }


def _measure(cfg, dtype: torch.dtype, repeats: int, label: str) -> dict:
    print(f"[latency] building {label} ({cfg.variant})", file=sys.stderr)
    torch.manual_seed(0)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # build in the target dtype: a pi0 never exists in fp32 here
    try:
        policy = build_policy(cfg, unit_stats(cfg)).eval()
    finally:
        torch.set_default_dtype(previous)
    obs = synthetic_batch(cfg, 1)
    print(f"[latency] timing {label} ({cfg.variant})", file=sys.stderr)
    timing = _time_chunk(policy, obs, repeats)
    with torch.no_grad():
        prefix_tokens = policy.embed_prefix(obs)[0].shape[1]
    result = {
        "variant": cfg.variant,
        **timing,
        "prefix_tokens": prefix_tokens,
        "suffix_tokens": (2 if cfg.has_trajectory_expert else 1) * (cfg.chunk + 1),
        "params": _params(policy),
        "peak_rss_gib": _peak_rss_gib(),
    }
    del policy
    gc.collect()
    return result


def _pair(cfg, dtype, repeats, label) -> dict:
    runs = {
        v: _measure(override(cfg, [f"variant={v}"]), dtype, repeats, label)
        for v in ("traj2action", "baseline")
    }
    return {
        "traj2action": runs["traj2action"],
        "baseline": runs["baseline"],
        "ratio_traj2action_over_baseline": runs["traj2action"]["median_s"] / runs["baseline"]["median_s"],
        "cpu_ratio_traj2action_over_baseline": runs["traj2action"]["median_cpu_s"]
        / runs["baseline"]["median_cpu_s"],
    }


def run(args: argparse.Namespace) -> dict:
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = DTYPES[args.dtype]
    out = {
        "dtype": args.dtype,
        "torch_threads": torch.get_num_threads(),
        "batch_size": 1,
        "note": "one chunk = prefix once + KV cache + Euler steps; medians; machine shared with other jobs",
        "load_average_1min": os.getloadavg()[0],
    }
    if not args.skip_pi0:
        cfg = override(
            MODEL_PRESETS["pi0"],
            [
                "tokenizer=bytes",  # timing needs no vocabulary; the 257152-row embedding is kept
                f"vlm.depth={args.pi0_depth}",
                f"expert.depth={args.pi0_depth}",
                f"vision.depth={args.vision_depth}",
            ],
        )
        pi0 = _pair(cfg, dtype, args.repeats, "pi0-shaped")
        pi0["shape"] = {
            "depth": args.pi0_depth,
            "full_pi0_depth": args.pi0_depth == 18 and args.vision_depth == 27,
            "vision_depth": args.vision_depth,
            "cameras": len(cfg.cameras),
            "image_size": cfg.vision.image_size,
            "chunk": cfg.chunk,
            "num_steps": cfg.num_steps,
        }
        pi0["target_ratio"] = 1.12
        out["pi0"] = pi0
    small = _pair(MODEL_PRESETS["small"], dtype, args.small_repeats, "small")
    small["target_s"] = 0.050
    out["small"] = small
    return out
