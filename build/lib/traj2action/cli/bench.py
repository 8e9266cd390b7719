"""``traj2action bench NAME``: run a benchmark from the repository's ``benchmarks/`` folder, print JSON.

Each benchmark is ``benchmarks/bench_<name>.py`` with ``add_arguments(parser)`` (optional) and
``run(args) -> dict``; the dict is printed as JSON on stdout (progress goes to stderr).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


def _available() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in BENCH_DIR.glob("bench_*.py"))


def _load(name: str):
    path = BENCH_DIR / f"bench_{name}.py"
    if not path.exists():
        raise ValueError(f"unknown benchmark {name!r}; available: {', '.join(_available()) or 'none'}")
    spec = importlib.util.spec_from_file_location(f"benchmarks.bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print JSON", description=__doc__)
    p.add_argument("name", help=f"benchmark name or 'all' ({', '.join(_available())})")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    names = _available() if args.name == "all" else [args.name]
    results = {}
    for name in names:
        module = _load(name)
        parser = argparse.ArgumentParser(prog=f"traj2action bench {name}")
        if hasattr(module, "add_arguments"):
            module.add_arguments(parser)
        print(f"[bench] {name}", file=sys.stderr)
        results[name] = module.run(parser.parse_args(args.rest if args.name != "all" else []))
    out = results[names[0]] if len(names) == 1 else results
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0
