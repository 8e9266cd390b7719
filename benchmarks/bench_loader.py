"""Loader throughput: samples/s for state-only samples and for samples with two 96x96 video views.

Generates a robot and a human dataset (30 fps, mixed 50/50), then times batches from
``train.data.make_dataloader``, the loader training reads, for the ``sim-state`` and ``sim`` presets.
Video decoding is amortised by the per-worker decoded-episode cache; ``decode_fps`` reports the raw
decoding speed (whole episodes, both cameras) so the cost of a cold cache is visible too.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=10, help="episodes per dataset")
    p.add_argument("--length", type=int, default=150, help="frames per episode")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=60, help="timed batches per setting")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--root", type=Path, help="where to write the generated datasets (default: a temp dir)")


def _time(loader, batches: int) -> tuple[float, int]:
    it = iter(loader)
    next(it)  # warm-up: worker start
    n = 0
    t = time.perf_counter()
    for _ in range(batches):
        b = next(it)
        n += len(b["task"])
    return time.perf_counter() - t, n


def run(args: argparse.Namespace) -> dict:
    from traj2action.config import override
    from traj2action.data import Dataset
    from traj2action.data.synthetic import write_synthetic
    from traj2action.train.config import TRAIN_PRESETS
    from traj2action.train.data import build_training_data, fit_environment_state_dim, make_dataloader

    tmp = None
    if args.root is None:
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
    else:
        root = args.root
    t0 = time.perf_counter()
    env = {"environment_state_dim": 14, "overwrite": True}  # two objects: what a state preset reads
    robot = write_synthetic(root / "robot", "robot", args.episodes, args.length, 96, **env)
    human = write_synthetic(root / "human", "human", args.episodes, args.length, 96, seed=1, **env)
    write_s = time.perf_counter() - t0
    print(f"[bench loader] wrote 2 x {args.episodes} episodes in {write_s:.1f} s", file=sys.stderr)

    ds = Dataset(robot)
    t = time.perf_counter()
    for k in range(ds.num_episodes):
        for cam in ds.camera_keys:
            ds.frames(cam, k)
    decode_fps = ds.num_frames * len(ds.camera_keys) / (time.perf_counter() - t)

    out = {
        "machine_cpus": os.cpu_count(),
        "workers": args.workers,
        "batch_size": args.batch_size,
        "frames_per_dataset": args.episodes * args.length,
        "write_s": round(write_s, 2),
        "decode_fps": round(decode_fps, 1),
    }
    for name, preset in (("state_only", "sim-state"), ("two_views_96", "sim")):
        cfg = override(
            TRAIN_PRESETS[preset],
            [
                f"batch_size={args.batch_size}",
                f"num_workers={args.workers}",
                "data.mixing=ratio",
                "data.human_ratio=0.5",
            ],
        )
        cfg = fit_environment_state_dim(cfg, [robot])
        loader = make_dataloader(build_training_data(cfg, [robot], [human]), cfg)
        dt, n = _time(loader, args.batches)
        out[f"{name}_samples_per_s"] = round(n / dt, 1)
        print(f"[bench loader] {name}: {n / dt:.0f} samples/s", file=sys.stderr)
        del loader
    out["targets"] = {"state_only_samples_per_s": 2000, "two_views_96_samples_per_s": 200}
    if tmp is not None:
        tmp.cleanup()
    return out
