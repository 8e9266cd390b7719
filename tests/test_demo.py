"""The demo end to end at tiny scale: collect, train both variants, evaluate, table, plots; a rerun reuses
everything that finished."""

import json

from traj2action.experiments.demo import format_table, run_demo


def test_tiny_demo_end_to_end_and_rerun_skips(tmp_path):
    result = run_demo(tmp_path, "tiny", progress=False)
    rows = result["rows"]
    assert [r["variant"] for r in rows] == ["baseline", "traj2action", "traj2action, plan executed"]
    assert [(r["robot_demos"], r["human_demos"]) for r in rows] == [(2, 0), (2, 2), (2, 2)]
    assert all(r["trials"] == 2 and 0.0 <= r["score"] <= 1.0 and r["command"] for r in rows)
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    for name in ("baseline", "traj2action"):
        report = json.loads((tmp_path / "runs" / name / "eval_pwb" / "report.json").read_text())
        assert report["variant"] == name and len(report["trials"]) == 2
        assert (tmp_path / "runs" / name / "eval_pwb" / "trajectories.png").is_file()
    executed = json.loads(
        (tmp_path / "runs" / "traj2action" / "eval_pwb_plan_positions" / "report.json").read_text()
    )
    assert executed["config"]["plan_positions"] is True and len(executed["trials"]) == 2
    assert "traj2action, plan executed" in format_table(rows)
    kept = ("collected.json", "run.json", "report.json", "COMPLETE", "model.safetensors")
    finished = {str(p): p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.name in kept}
    assert len(finished) >= 8
    again = run_demo(tmp_path, "tiny", progress=False, jobs=1)  # in this process: the same rows
    assert {str(p): p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.name in kept} == finished
    assert [r["score"] for r in again["rows"]] == [r["score"] for r in rows]
