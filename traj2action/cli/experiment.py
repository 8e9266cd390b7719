"""``traj2action experiment NAME``: run one of the paper's experiment suites in simulation.

Suites: select (choose the scale on validation configurations), main, scaling, substitution, fps,
zero-shot, fidelity, plan (does the plan reach the actions: PWB from images), plan-val (plan's runs on the
validation configurations). Finished runs are skipped
and unfinished ones resumed, so a suite can be completed over several sittings; ``--only`` runs a
subset, ``--list`` shows the runs with their recorded scores, ``--missing`` names those not yet recorded,
``--report`` rewrites the results and docs section from the recorded rows without training.
The docs section is made from the rows recorded in ``docs/results/NAME.json`` and this call's: a part run
with ``--only`` adds its rows to those of earlier parts (rows whose run changed are retired).
``--workers N`` (a local Ray) or ``--address`` (a cluster) runs the independent runs in parallel, each
with its own thread budget (``--threads``); the default runs them one after another here.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import add_engine_arguments, engine_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="run a paper experiment suite (resumable)", description=__doc__)
    p.add_argument(
        "name", help="select, main, scaling, substitution, fps, zero-shot, fidelity, plan or plan-val"
    )
    p.add_argument("--scale", default="cpu", help="cpu (default) or tiny (smoke test)")
    p.add_argument("--out", type=Path, default=Path("outputs/experiments"))
    p.add_argument(
        "--only",
        nargs="+",
        metavar="RUN",
        help="run only these runs of the suite (a part: the rows recorded for the others stay)",
    )
    p.add_argument("--results-md", type=Path, default=Path("docs/results.md"), help="section written here")
    p.add_argument(
        "--no-docs", action="store_true", help="do not touch docs/results.md or the suite's record beside it"
    )
    p.add_argument(
        "--list", action="store_true", help="list the suite's runs, each with its recorded score, and exit"
    )
    p.add_argument(
        "--missing",
        action="store_true",
        help="print the names of the runs with no recorded row, one a line (for --only), and exit",
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="train nothing: rewrite the suite's results, plot and docs section from its recorded rows",
    )
    p.add_argument("--no-progress", action="store_true")
    add_engine_arguments(p, "run", default="serial")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from traj2action.experiments.runner import run_suite, suite_recorded_rows
    from traj2action.experiments.suites import suite_runs

    if args.list or args.missing:
        specs = suite_runs(args.name, args.scale)
        docs = None if args.no_docs else args.results_md
        recorded = suite_recorded_rows(args.name, args.out / args.name, docs, specs)[0]
        width = max(len(spec.name) for spec in specs)
        for spec in specs:
            if args.missing:
                if spec.name not in recorded:
                    print(spec.name)
                continue
            human = sum(d.episodes for d in spec.human)
            robot = sum(d.episodes for d in spec.robot)
            shared = f" (run of {spec.shared_with})" if spec.shared_with else ""
            shared += f" from {spec.vision.name}" if spec.vision else ""
            shared += f" scoring {spec.trained_as} with {dict(spec.eval_settings)}" if spec.trained_as else ""
            row = recorded.get(spec.name)
            status = f"{100 * row['score']:5.1f}" if row else "    -"
            print(
                f"{spec.name:<{width}} {status} {spec.variant:<14} {spec.eval_task} robot={robot} human={human} "
                f"{spec.overrides}{shared}"
            )
        if args.list:
            print(f"{len(recorded)} of {len(specs)} runs recorded (score in percent; - not yet)")
        return 0
    result = run_suite(
        args.name,
        args.out,
        args.scale,
        only=args.only,
        results_md=None if args.no_docs else args.results_md,
        progress=not args.no_progress,
        engine=engine_config(args),
        train=not args.report,
    )
    print((args.out / args.name / "table.md").read_text())
    print(
        json.dumps(
            {"results": str(args.out / args.name / "results.json"), "wall_s": round(result["wall_s"], 1)}
        )
    )
    return 0
