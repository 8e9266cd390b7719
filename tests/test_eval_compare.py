"""Paired comparison of evaluation reports: the differences, the refusals, the command."""

from __future__ import annotations

import json

import pytest

from traj2action.cli.main import main
from traj2action.eval.compare import compare_reports, format_comparison, paired
from traj2action.eval.evaluate import summary_of


def _report(
    tmp_path,
    name,
    successes,
    task="pwb",
    split="eval",
    configs=None,
    waypoints=None,
    metric=None,
    plan=None,
    plan_positions=None,
):
    """A report.json as ``evaluate_checkpoint`` writes it (the fields a comparison reads)."""
    configs = list(range(len(successes))) if configs is None else configs
    rows = [
        {"config_index": k, "success": bool(s), "waypoints": None if waypoints is None else waypoints[n]}
        for n, (k, s) in enumerate(zip(configs, successes, strict=True))
    ]
    metric = metric or ("task_progress" if waypoints is not None else "success_rate")
    report = {
        "checkpoint": f"runs/{name}",
        "task": task,
        "variant": name,
        "config": {
            "split": split,
            **({"plan": plan} if plan else {}),
            **({} if plan_positions is None else {"plan_positions": plan_positions}),
        },
        "summary": summary_of(rows, metric),
        "trials": rows,
    }
    out = tmp_path / name
    out.mkdir()
    (out / "report.json").write_text(json.dumps(report))
    return out


def test_paired_difference_counts_each_configuration_once():
    got = paired([1, 1, 1, 1, 1, 1, 0, 1], [0, 0, 0, 0, 0, 0, 0, 1])
    assert got["diff"] == pytest.approx(6 / 8)
    assert (got["better"], got["worse"]) == (6, 0)
    assert got["sign_test_p"] == pytest.approx(2 / 2**6)  # exact two-sided sign test, 6 of 6 up
    lo, hi = got["ci95"]
    assert lo < got["diff"] < hi <= 1.0
    same = paired([1, 0, 1], [1, 0, 1])
    assert same["diff"] == 0 and same["ci95"] == [0, 0] and same["sign_test_p"] == 1.0


def test_pairing_is_narrower_than_the_two_separate_intervals(tmp_path):
    """The same hard configurations fail on both sides: the paired interval excludes zero although the
    two success intervals overlap."""
    base = [1] * 10 + [0] * 40
    better = [1] * 20 + [0] * 30  # the base's 10 successes, and 10 more
    result = compare_reports([_report(tmp_path, "base", base), _report(tmp_path, "t2a", better)])
    ref, other = result["rows"]
    assert ref["score"] == pytest.approx(0.2) and "paired" not in ref
    assert other["score"] == pytest.approx(0.4)
    assert other["score_ci95"][0] < ref["score_ci95"][1]  # the separate intervals overlap
    p = other["paired"]
    assert p["diff"] == pytest.approx(0.2) and p["ci95"][0] > 0 and (p["better"], p["worse"]) == (10, 0)
    table = format_comparison(result)
    assert "+20.0 [" in table and "| 10 / 0 |" in table and "eval split, 50 configurations" in table


def test_a_report_of_another_plan_says_so_in_its_row(tmp_path):
    """``eval --plan oracle`` of the same checkpoint pairs with its own-plan report (same trials)."""
    own = _report(tmp_path, "own", [1, 0, 0, 0])
    oracle = _report(tmp_path, "oracle", [1, 1, 1, 0], plan="oracle")
    result = compare_reports([own, oracle])
    assert [r["plan"] for r in result["rows"]] == ["own", "oracle"]
    table = format_comparison(result)
    assert "| oracle, oracle plan | 75.0 [" in table and "| own | 25.0 [" in table
    executed = _report(tmp_path, "pp", [1, 1, 0, 0], plan="oracle", plan_positions=True)
    quiet = _report(tmp_path, "quiet", [1, 1, 0, 0], plan_positions=False)
    table = format_comparison(compare_reports([own, executed, quiet]))
    assert "| pp, oracle plan, plan executed | 50.0 [" in table and "| quiet | 50.0 [" in table


def test_task_progress_is_paired_over_the_fraction_of_waypoints(tmp_path):
    a = _report(tmp_path, "a", [0, 0, 0, 1], task="srp", waypoints=[0, 2, 4, 8])
    b = _report(tmp_path, "b", [0, 0, 1, 1], task="srp", waypoints=[2, 2, 8, 8])
    p = compare_reports([a, b])["rows"][1]["paired"]
    assert p["diff"] == pytest.approx((2 / 8 + 0 + 4 / 8 + 0) / 4)
    assert (p["better"], p["worse"]) == (2, 0)


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"split": "val"}, "split"),
        ({"task": "ptt"}, "task"),
        ({"configs": [1, 0, 2, 3]}, "configurations"),
        ({"waypoints": [0, 1, 2, 3], "task": "pwb"}, "metric"),
    ],
)
def test_reports_of_other_trials_are_refused_naming_what_differs(tmp_path, kwargs, named):
    a = _report(tmp_path, "a", [1, 0, 1, 0])
    b = _report(tmp_path, "b", [1, 1, 1, 0], **kwargs)
    with pytest.raises(ValueError, match=f"its {named} differ"):
        compare_reports([a, b])


def test_bad_reports_get_clear_errors(tmp_path):
    good = _report(tmp_path, "good", [1, 0])
    with pytest.raises(ValueError, match="at least one other"):
        compare_reports([good])
    with pytest.raises(FileNotFoundError, match="no evaluation report"):
        compare_reports([good, tmp_path / "missing"])
    (tmp_path / "torn.json").write_text('{"trials": [')
    with pytest.raises(ValueError, match=r"torn\.json is not readable JSON"):
        compare_reports([good, tmp_path / "torn.json"])
    (tmp_path / "other.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(ValueError, match="not an evaluation report"):
        compare_reports([good, tmp_path / "other.json"])
    (tmp_path / "rowless.json").write_text(
        json.dumps({"summary": {"metric": "success_rate"}, "trials": [{}]})
    )
    with pytest.raises(ValueError, match="trial 0 has no 'config_index'"):
        compare_reports([good, tmp_path / "rowless.json"])


def test_the_command_prints_a_table_or_json_and_writes_json(tmp_path, capsys):
    a = _report(tmp_path, "a", [1, 0, 0, 0])
    b = _report(tmp_path, "b", [1, 1, 1, 0])
    assert main(["compare", str(a), str(b / "report.json")]) == 0
    assert "| 2 / 0 |" in capsys.readouterr().out
    out = tmp_path / "cmp" / "compare.json"
    assert main(["compare", str(a), str(b), "--json", "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["rows"][1]["paired"]["diff"] == pytest.approx(0.5)
    assert main(["compare", str(a), str(tmp_path / "nowhere")]) == 2
    assert "no evaluation report" in capsys.readouterr().err
