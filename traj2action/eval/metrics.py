"""Summary statistics of an evaluation, each with a 95% confidence interval.

Success rates use the Wilson score interval (well behaved at 0% and 100% and for 25-50 trials, where the
normal approximation is not); task progress (waypoints / 8 per trial, a bounded mean) uses Student's t,
clipped to [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from scipy import stats as sps

NUM_WAYPOINTS = 8


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    if trials <= 0:
        raise ValueError("wilson_interval needs at least one trial")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes={successes} must lie in [0, trials={trials}]")
    z = float(sps.norm.ppf(0.5 + confidence / 2))
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return round(max(0.0, centre - half), 6), round(min(1.0, centre + half), 6)


def t_interval(values: Sequence[float], confidence: float = 0.95, lo: float = 0.0, hi: float = 1.0):
    """Student-t interval of a mean, clipped to [lo, hi]; a single value gives a zero-width interval."""
    n = len(values)
    if n == 0:
        raise ValueError("t_interval needs at least one value")
    mean = sum(values) / n
    if n == 1:
        return mean, mean
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    half = float(sps.t.ppf(0.5 + confidence / 2, n - 1)) * math.sqrt(var / n)
    return round(max(lo, mean - half), 6), round(min(hi, mean + half), 6)


def waypoint_progress(waypoints: Sequence[int]) -> list[float]:
    """Each trial's task progress in [0, 1]: waypoints reached, clipped to [0, NUM_WAYPOINTS], over 8."""
    return [min(NUM_WAYPOINTS, max(0, int(w))) / NUM_WAYPOINTS for w in waypoints]


def trial_scores(metric: str, values: Sequence[Any]) -> list[float]:
    """Each trial's score in [0, 1] from its recorded value: success (``success_rate``) or the waypoints
    reached (``task_progress``, as their fraction)."""
    if metric == "task_progress":
        return waypoint_progress(values)
    if metric != "success_rate":
        raise ValueError(f"unknown metric {metric!r}; known: success_rate, task_progress")
    return [float(bool(v)) for v in values]


# why a trial failed, in the order they are tested: knocked over; held at some step, then slipped,
# dropped or not lifted far enough; moved without being held; left where it stood
FAILURE_KINDS = ("toppled", "held", "pushed", "not_moved")
PUSHED_M = 0.02  # m: a first object shifted this far without being held was pushed
TOPPLED_DEG = 45.0


def failure_kind(obj: Mapping[str, Any] | None, success: bool) -> str | None:
    """Why a failed trial failed, from what happened to the first object the task picks (the simulation's
    ``info["object"]``: held at any step, its largest shift, lift and tilt): the first of
    ``FAILURE_KINDS`` that applies. None for a success or a robot that does not report it."""
    if success or not obj:
        return None
    if obj.get("tilt_deg") is not None and obj["tilt_deg"] > TOPPLED_DEG:  # None: a sphere, which rolls
        return "toppled"
    if obj["held"]:
        return "held"
    return "pushed" if obj["shift_m"] > PUSHED_M else "not_moved"


def summarise(metric: str, successes: Sequence[bool], waypoints: Sequence[int] | None = None) -> dict:
    """The summary block of an evaluation report for ``metric`` ('success_rate' or 'task_progress')."""
    n = len(successes)
    if n == 0:
        raise ValueError("no trials to summarise")
    k = int(sum(bool(s) for s in successes))
    rate_lo, rate_hi = wilson_interval(k, n)
    out = {
        "metric": metric,
        "trials": n,
        "successes": k,
        "success_rate": k / n,
        "success_rate_ci95": [rate_lo, rate_hi],
    }
    if metric == "task_progress":
        if waypoints is None or len(waypoints) != n:
            raise ValueError("task_progress needs one waypoint count per trial")
        progress = waypoint_progress(waypoints)
        p_lo, p_hi = t_interval(progress)
        out.update(task_progress=sum(progress) / n, task_progress_ci95=[p_lo, p_hi])
    elif metric != "success_rate":
        raise ValueError(f"unknown metric {metric!r}; known: success_rate, task_progress")
    out["score"] = out["task_progress"] if metric == "task_progress" else out["success_rate"]
    out["score_ci95"] = out["task_progress_ci95"] if metric == "task_progress" else out["success_rate_ci95"]
    return out
