"""The ``traj2action`` command. Command groups are discovered from the modules of this package, so a new
group is one new file with a ``register(subparsers)`` function; heavy imports stay inside the handlers."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

import traj2action
import traj2action.cli as cli_pkg
from traj2action.errors import RunError

_NOT_COMMANDS = {"main", "common"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="traj2action",
        description="Traj2Action: learn robot manipulation from human hand and robot demonstrations.",
    )
    parser.add_argument("--version", action="version", version=f"traj2action {traj2action.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in sorted(m.name for m in pkgutil.iter_modules(cli_pkg.__path__)):
        if mod in _NOT_COMMANDS or mod.startswith("_"):
            continue
        importlib.import_module(f"traj2action.cli.{mod}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, KeyError, RunError) as e:
        if os.environ.get("TRAJ2ACTION_DEBUG"):
            raise
        print(f"traj2action {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
