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


def test_failure_kind_table_and_a_rolling_sphere_is_not_toppled():
    from traj2action.eval.metrics import failure_kind

    def obj(held=False, shift=0.0, tilt=0.0):
        return {"name": "x", "held": held, "shift_m": shift, "lift_m": 0.0, "tilt_deg": tilt}

    assert failure_kind(obj(tilt=60.0, held=True), False) == "toppled"
    assert failure_kind(obj(held=True), False) == "held"
    assert failure_kind(obj(shift=0.05), False) == "pushed"
    assert failure_kind(obj(), False) == "not_moved"
    assert failure_kind(obj(tilt=None, held=True), False) == "held"  # a sphere reports no tilt
    assert failure_kind(obj(tilt=60.0), True) is None and failure_kind(None, False) is None
    from traj2action.sim import make_env

    env = make_env("ptt", image_size=16, render=False)
    _, info = env.reset(options={"config_index": 0})
    assert info["object"]["name"] == "tomato" and info["object"]["tilt_deg"] is None
