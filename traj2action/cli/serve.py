"""``traj2action serve --checkpoint RUN --port P``: serve a trained policy over websockets (openpi protocol)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a checkpoint to remote robots (openpi websocket protocol)")
    p.add_argument(
        "--checkpoint", required=True, type=Path, help="run folder, checkpoint folder or pretrained/"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="interface to listen on (default: loopback only; 0.0.0.0 for every interface, with --token)",
    )
    p.add_argument(
        "--token",
        default=os.environ.get("TRAJ2ACTION_SERVE_TOKEN"),
        help="shared secret clients must send (default: $TRAJ2ACTION_SERVE_TOKEN; none: no check)",
    )
    p.add_argument("--max-connections", type=int, default=8)
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-steps", type=int, default=None, help="Euler steps (default: the checkpoint's)")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (fast on CPUs with bf16 matrix units)")
    p.add_argument("--seed", type=int, default=None, help="fixed sampling noise, for reproducible replies")
    p.add_argument("--max-message-mb", type=float, default=16.0)
    p.set_defaults(func=_run)


def pretrained_dir(path: Path) -> Path:
    """A folder written by ``save_pretrained``, found from a run, a checkpoint, or itself."""
    from traj2action.model.pretrained import CONFIG
    from traj2action.train.checkpoint import PRETRAINED, resolve_checkpoint

    path = Path(path)
    if (path / CONFIG).is_file():
        return path
    return resolve_checkpoint(path) / PRETRAINED


def _run(args: argparse.Namespace) -> int:
    import asyncio

    from traj2action.serve.policy import InferenceConfig, load_policy_fn
    from traj2action.serve.server import PolicyServer, ServerConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    inference = InferenceConfig(
        device=args.device, num_steps=args.num_steps, autocast="bf16" if args.bf16 else "none", seed=args.seed
    )
    policy_fn, meta, spec = load_policy_fn(pretrained_dir(args.checkpoint), inference)
    server = PolicyServer(
        policy_fn,
        meta,
        spec,
        ServerConfig(
            host=args.host,
            port=args.port,
            max_message_bytes=int(args.max_message_mb * 2**20),
            max_connections=args.max_connections,
            token=args.token or None,
        ),
    )
    if args.host not in ("127.0.0.1", "localhost", "::1") and not args.token:
        print(
            f"warning: serving on {args.host} without --token: anyone who reaches it drives the robot",
            file=sys.stderr,
        )
    print(f"serving {args.checkpoint} on ws://{args.host}:{args.port} (Ctrl-C stops)", file=sys.stderr)
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        print(f"stopped after {server.requests} requests ({server.errors} rejected)", file=sys.stderr)
    return 0
