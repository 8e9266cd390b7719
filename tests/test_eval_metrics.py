"""Confidence intervals of evaluation summaries: golden values and edge cases."""

import pytest

from traj2action.eval.metrics import summarise, t_interval, wilson_interval


def test_wilson_golden_values():
    # 38/50: Wilson 95% interval (0.6259, 0.8570), worked by hand from the score formula (z = 1.95996).
    lo, hi = wilson_interval(38, 50)
    assert lo == pytest.approx(0.6259, abs=1e-4) and hi == pytest.approx(0.8570, abs=1e-4)
    lo, hi = wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(0.0713, abs=1e-4)
    assert wilson_interval(50, 50)[1] == 1.0
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(6, 5)


def test_t_interval_and_progress_summary():
    lo, hi = t_interval([0.25, 0.5, 0.75, 0.5])
    assert (lo + hi) / 2 == pytest.approx(0.5)
    assert hi - lo == pytest.approx(2 * 3.182446 * (0.204124 / 2), abs=1e-4)
    s = summarise("task_progress", [False, False, True, False], [2, 4, 8, 0])
    assert s["task_progress"] == pytest.approx(14 / 32)
    assert s["score"] == s["task_progress"] and s["successes"] == 1
    assert 0.0 <= s["score_ci95"][0] <= s["score"] <= s["score_ci95"][1] <= 1.0
    with pytest.raises(ValueError, match="waypoint"):
        summarise("task_progress", [True], None)
    with pytest.raises(ValueError, match="unknown metric"):
        summarise("reward", [True])
