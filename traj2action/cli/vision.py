"""``traj2action pretrain-vision``: pretrain an image preset's vision tower on simulated frames, then train
policies from it with ``init_vision=DIR`` (traj2action.train.vision says why)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pretrain-vision",
        help="pretrain the vision tower on simulated frames (object positions)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: traj2action pretrain-vision --preset sim --data data/pwb_robot_60ep_s20_96px "
        "--data data/pwb_human_60ep_s21_96px --held-out data/pwb_robot_10ep_s7_96px --out runs/vision steps=3000",
    )
    p.add_argument("--preset", default="sim", help="training preset whose model's tower is pretrained")
    p.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="dataset with observation.environment_state (repeatable; robot or human)",
    )
    p.add_argument(
        "--held-out", type=Path, action="append", default=[], help="dataset measured, never trained on"
    )
    p.add_argument("--out", type=Path, required=True, help="folder for vision.safetensors and vision.json")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "overrides", nargs="*", metavar="FIELD=VALUE", help="VisionPretrainConfig fields, e.g. steps=3000"
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from traj2action.config import override
    from traj2action.train.config import TRAIN_PRESETS
    from traj2action.train.vision import VisionPretrainConfig, describe, pretrain_vision

    cfg = override(VisionPretrainConfig(), args.overrides)
    model = TRAIN_PRESETS[args.preset].model
    record = pretrain_vision(model, cfg, args.data, args.out, args.held_out, progress=not args.no_progress)
    print(f"[pretrain-vision] {args.out}: position error {describe(record)}", file=sys.stderr)
    print(json.dumps({"out": str(args.out), "train": record["train"], "held_out": record["held_out"]}))
    return 0
