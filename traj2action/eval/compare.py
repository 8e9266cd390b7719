"""Paired comparison of evaluations on the same fixed configurations (``traj2action compare``).

Trial k of every evaluation of a split is configuration k, so two policies evaluated on one split meet the
same layouts and start poses. Differencing per configuration removes the layouts' own difficulty, which is
most of the variance between 50 trials; the paired interval is then far narrower than the two separate
intervals suggest. The interval holds the configurations' variance only: a second training seed is the
only measure of the seed's.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from scipy import stats as sps

from .metrics import FAILURE_KINDS, t_interval, trial_scores
from .report import REPORT


def load_report(path: str | Path) -> dict[str, Any]:
    """An evaluation's ``report.json`` (or the folder holding one), checked for what a comparison reads."""
    p = Path(path)
    if p.is_dir():
        p = p / REPORT
    if not p.is_file():
        raise FileNotFoundError(f"no evaluation report at {p} (give a report.json or its folder)")
    try:
        report = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{p} is not readable JSON ({e})") from None
    trials = report.get("trials") if isinstance(report, dict) else None
    summary = report.get("summary") if isinstance(report, dict) else None
    if not isinstance(trials, list) or not trials or not isinstance(summary, dict) or "metric" not in summary:
        raise ValueError(f"{p} is not an evaluation report (it needs 'trials' and 'summary.metric')")
    for n, row in enumerate(trials):
        if not isinstance(row, dict) or "config_index" not in row or "success" not in row:
            raise ValueError(f"{p}: trial {n} has no 'config_index' / 'success'")
    return {**report, "path": str(p)}


def _key(report: Mapping[str, Any]) -> tuple[Any, ...]:
    """What two reports must share to be paired: task, metric, split and the configurations, in order."""
    split = (report.get("config") or {}).get("split", "eval")
    configs = [row["config_index"] for row in report["trials"]]
    return report.get("task"), report["summary"]["metric"], split, configs


def report_scores(report: Mapping[str, Any]) -> list[float]:
    """(trials,) each trial's score in [0, 1], in the report's order."""
    metric = report["summary"]["metric"]
    rows = report["trials"]
    values = (
        [r.get("waypoints") or 0 for r in rows] if metric == "task_progress" else [r["success"] for r in rows]
    )
    return trial_scores(metric, values)


def paired(scores: Sequence[float], base: Sequence[float]) -> dict[str, Any]:
    """``scores`` minus ``base``, configuration by configuration: mean, Student-t interval, how many
    configurations went up and down, and the exact two-sided sign test over those that changed."""
    if len(scores) != len(base) or not scores:
        raise ValueError(
            f"paired scores need one per configuration on both sides ({len(scores)} vs {len(base)})"
        )
    diffs = [a - b for a, b in zip(scores, base, strict=True)]
    up, down = sum(d > 0 for d in diffs), sum(d < 0 for d in diffs)
    lo, hi = t_interval(diffs, lo=-1.0, hi=1.0)
    p = float(sps.binomtest(up, up + down, 0.5).pvalue) if up + down else 1.0
    return {"diff": sum(diffs) / len(diffs), "ci95": [lo, hi], "better": up, "worse": down, "sign_test_p": p}


def compare_reports(paths: Sequence[str | Path]) -> dict[str, Any]:
    """The first report is the reference; every other is paired with it. Reports of another task, metric,
    split or set of configurations are refused, naming the one that differs."""
    if len(paths) < 2:
        raise ValueError("compare needs a reference report and at least one other")
    reports = [load_report(p) for p in paths]
    ref = reports[0]
    names = ("task", "metric", "split", "configurations")
    for other in reports[1:]:
        for name, a, b in zip(names, _key(ref), _key(other), strict=True):
            if a != b:
                raise ValueError(
                    f"{other['path']} cannot be paired with {ref['path']}: its {name} differ "
                    f"({_short(b)} vs {_short(a)})"
                )
    base = report_scores(ref)
    rows = []
    for r in reports:
        s, config = r["summary"], r.get("config") or {}
        row = {
            "report": r["path"],
            "checkpoint": r.get("checkpoint"),
            "variant": r.get("variant"),
            "plan": config.get("plan", "own"),  # what the action expert acted on
            "plan_positions": bool(config.get("plan_positions")),  # and whether its positions were executed
            "score": s["score"],
            "score_ci95": s["score_ci95"],
            "failures": s.get("failures"),
        }
        if r is not ref:
            row["paired"] = paired(report_scores(r), base)
        rows.append(row)
    task, metric, split, configs = _key(ref)
    return {"task": task, "metric": metric, "split": split, "trials": len(configs), "rows": rows}


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def format_comparison(result: Mapping[str, Any]) -> str:
    """A markdown table: each report's score and, against the first, the paired difference."""
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    kinds = [k for k in FAILURE_KINDS if any((r.get("failures") or {}).get(k) for r in result["rows"])]
    head = ["report", "variant", result["metric"], "paired diff [95%]", "up / down", "sign p", *kinds]
    lines = [
        f"{result['task']}, {result['split']} split, {result['trials']} configurations; the first row is the "
        "reference",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in result["rows"]:
        lo, hi = r["score_ci95"]
        variant = str(r["variant"]) + ("" if r.get("plan", "own") == "own" else f", {r['plan']} plan")
        variant += ", plan executed" if r.get("plan_positions") else ""
        cells = [r["report"], variant, f"{pct(r['score'])} [{pct(lo)}, {pct(hi)}]"]
        p = r.get("paired")
        if p is None:
            cells += ["-", "-", "-"]
        else:
            d_lo, d_hi = p["ci95"]
            cells += [
                f"{100 * p['diff']:+.1f} [{100 * d_lo:+.1f}, {100 * d_hi:+.1f}]",
                f"{p['better']} / {p['worse']}",
                f"{p['sign_test_p']:.3f}",
            ]
        cells += [str((r.get("failures") or {}).get(k, 0)) for k in kinds]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
