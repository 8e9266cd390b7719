"""``traj2action compare``: paired comparison of evaluations on the same fixed configurations.

The first report is the reference. Each other report is differenced with it configuration by
configuration (trial k is configuration k on every run of a split): the mean difference with its 95%
Student-t interval, the configurations that went up and down, and the exact sign test over those that
changed. Prints a markdown table, or JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="paired comparison of evaluation reports",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: traj2action compare runs/pwb_base/eval_pwb runs/pwb_t2a/eval_pwb runs/pwb_naive/eval_pwb",
    )
    p.add_argument(
        "reports", nargs="+", type=Path, help="report.json files or their folders; the first is the reference"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from traj2action.eval.compare import compare_reports, format_comparison

    result = compare_reports(args.reports)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2) if args.json else format_comparison(result))
    return 0
