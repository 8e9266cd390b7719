"""Experiment suites: definitions, a tiny zero-shot suite end to end, docs/results.md sections."""

import dataclasses
import json
import shutil

import pytest

from traj2action.errors import RunError
from traj2action.experiments.demo import SCALES as DEMO_SCALES
from traj2action.experiments.pipeline import PLAN_EXECUTED_OVERRIDES, run_sim_version
from traj2action.experiments.runner import run_suite, update_results_md
from traj2action.experiments.suites import PLAN_BLIND_OVERRIDES, SCALES, SUITES, blue_tray_configs, suite_runs


def test_suite_definitions():
    main = [s for s in suite_runs("main", "cpu") if s.seed == 0]
    assert len(main) == 25 and {s.eval_task for s in main} == {"pwb", "ptt", "srp", "spc"}
    image = {s.name: s for s in main if s.preset == "sim"}  # PWB from images: its own variants and control
    assert len(image) == 5
    assert {s.variant for s in image.values()} == {"baseline", "traj2action", "naive_cotrain"}
    assert image["pwb_img_baseline"].robot[0].episodes == 30
    assert image["pwb_img_naive"].human[0].episodes == 120  # PWB's human set, as the state rows
    for task in ("pwb", "srp"):
        for preset in ("sim-state", "sim"):  # the image pair is its own comparison, on its own data
            robot = {s.robot for s in main if s.eval_task == task and s.preset == preset}
            assert len(robot) <= 1  # every variant of a task trains on the same robot data
    pwb = {s.name: s for s in main if s.eval_task == "pwb" and s.preset == "sim-state"}
    assert pwb["pwb_baseline"].robot[0].episodes == 5 and pwb["pwb_traj_human"].human[0].episodes == 120
    # The plan-executed study: the with-human run plus its settings, on every task and from images.
    for task in ("pwb", "ptt", "srp", "spc", "pwb_img"):
        paper, plan = (next(s for s in main if s.name == f"{task}_{n}") for n in ("traj_human", "traj_plan"))
        assert plan.overrides == (*paper.overrides, *PLAN_EXECUTED_OVERRIDES)
        assert (
            dataclasses.replace(plan, name=paper.name, label=paper.label, overrides=paper.overrides) == paper
        )
    # The plan-blind control: the paper's image run but for the mask option.
    paper, blind = image["pwb_img_traj_human"], image["pwb_img_traj_blind"]
    assert blind.overrides == (*paper.overrides, *PLAN_BLIND_OVERRIDES)
    assert dataclasses.replace(blind, name=paper.name, label=paper.label, overrides=paper.overrides) == paper
    assert set(DEMO_SCALES["default"].traj_overrides) < set(PLAN_EXECUTED_OVERRIDES)  # the demo's setting
    fps = suite_runs("fps", "cpu")  # one seed: not a suite the issue asks seeds of
    assert {dict(s.tags)["human_fps"] for s in fps} == {30, 15, 10} and len(fps) == 9
    zs = [s for s in suite_runs("zero-shot", "cpu") if s.seed == 0]
    assert all(d.tray == "yellow" for s in zs for d in s.robot) and len(zs) == 4
    assert {s.eval_configs for s in zs} == {blue_tray_configs()} and 0 < len(blue_tray_configs()) < 50
    assert {s.variant for s in zs if s.human} == {"traj2action", "naive_cotrain"}
    scaling = [sum(d.episodes for d in s.human) for s in suite_runs("scaling", "cpu") if s.seed == 0]
    assert scaling == sorted(scaling) and scaling[0] == 0
    for name in ("scaling", "substitution", "fps"):  # the curves run on the scale's task
        assert {s.eval_task for s in suite_runs(name, "cpu")} == {SCALES["cpu"].curve_task}
        assert {s.eval_task for s in suite_runs(name, "tiny")} == {"ptt"}  # the paper's
    select = suite_runs("select", "cpu")  # scale selection: baselines only, on the validation split
    assert {(s.variant, s.eval_split, s.human) for s in select} == {("baseline", "val", ())}
    assert {(s.eval_task, s.robot[0].episodes) for s in select} == {
        (t, n) for t in ("pwb", "ptt", "srp", "spc") for n in (5, 10, 15, 30)
    } | {("ptt", 40)} | {
        (t, 120) for t in ("srp", "spc")
    }  # the tasks' own scales (SuiteScale.tasks), shared with main
    image_select = [s.name for s in select if s.preset == "sim"]
    assert image_select == ["pwb_img_baseline"]  # main's image baseline, scored on validation
    ptt = {s.name: s for s in main if s.eval_task == "ptt"}  # 40 robot demos beside 120 human ones
    assert {(s.steps, s.robot[0].episodes) for s in ptt.values()} == {(1500, 40)}
    assert ptt["ptt_traj_human"].human[0].episodes == 120
    for task in ("srp", "spc"):
        runs = {s.name: s for s in main if s.eval_task == task}
        assert {s.steps for s in runs.values()} == {4000} and {
            s.robot[0].episodes for s in runs.values()
        } == {120}
        assert "schedule.decay_steps=4000" in runs[f"{task}_baseline"].overrides
        assert runs[f"{task}_traj_human"].human[0].episodes == 360  # human demos stay the larger, cheap part
    validation = ("select", "plan-val")  # the suites scored on the validation configurations
    assert all(
        s.eval_split == "eval" for name in SUITES if name not in validation for s in suite_runs(name, "cpu")
    )
    assert all(s.eval_split == "val" for name in validation for s in suite_runs(name, "cpu"))
    for name in SUITES:
        names = [s.name for s in suite_runs(name, "tiny")]
        assert len(names) == len(set(names))
    with pytest.raises(ValueError, match="unknown experiment"):
        suite_runs("ablation", "cpu")


def test_the_plan_suites_studies_are_the_papers_image_run_but_for_their_masks_or_flow_time():
    from traj2action.experiments.pipeline import PLAN_AHEAD_ENDPOINT
    from traj2action.experiments.suites import NO_PREFIX_DROP_OVERRIDES, PREFIX_BLIND_OVERRIDES

    plan = {s.name: s for s in suite_runs("plan", "cpu") if s.seed == 0}
    paper = next(s for s in suite_runs("main", "cpu") if s.name == "pwb_img_traj_human")
    assert {n for n, s in plan.items() if s.shared_with == "main"} == {
        "pwb_img_baseline",
        "pwb_img_naive",
        "pwb_img_traj_human",
        "pwb_img_traj_blind",
    }
    studies = {
        "pwb_img_traj_prefix_blind": (paper.human, PREFIX_BLIND_OVERRIDES),
        "pwb_img_traj_robot_prefix_blind": ((), PREFIX_BLIND_OVERRIDES),
        "pwb_img_traj_human_nodrop": (paper.human, NO_PREFIX_DROP_OVERRIDES),
        "pwb_img_traj_blind_nodrop": (paper.human, (*PLAN_BLIND_OVERRIDES, *NO_PREFIX_DROP_OVERRIDES)),
        "pwb_img_traj_ahead": (paper.human, PLAN_AHEAD_ENDPOINT),
        "pwb_img_traj_ahead_past_lead": (
            paper.human,
            (*PLAN_AHEAD_ENDPOINT, "model.plan_rows_past_lead=true"),
        ),
    }
    for name, (human, overrides) in studies.items():
        study = plan[name]
        assert study.human == human and study.overrides == (*paper.overrides, *overrides)
        assert (
            dataclasses.replace(
                study, name=paper.name, label=paper.label, human=paper.human, overrides=paper.overrides
            )
            == paper
        )
    longer = plan["pwb_img_traj_ahead_3k"]  # the plan ahead, twice the steps and the decay, on two threads
    ahead = plan["pwb_img_traj_ahead"]
    assert longer.steps == 2 * ahead.steps and longer.label == f"{ahead.label}_3000_steps"
    swapped = {"schedule.decay_steps=1500": "schedule.decay_steps=3000", "torch_threads=1": "torch_threads=2"}
    assert longer.overrides == tuple(swapped.get(o, o) for o in ahead.overrides) != ahead.overrides
    base, base_3k = plan["pwb_img_baseline"], plan["pwb_img_baseline_3k"]  # the longer run's control
    assert base_3k.steps == 2 * base.steps and base_3k.variant == "baseline" and not base_3k.shared_with
    assert base_3k.overrides == tuple(swapped.get(o, o) for o in base.overrides)
    threads = {"torch_threads=1": "torch_threads=2"}
    robot_only = plan["pwb_img_traj_ahead_robot"]  # the plan ahead without human demos, on two threads
    assert robot_only.human == () and robot_only.robot == ahead.robot and robot_only.steps == ahead.steps
    assert robot_only.variant == "traj2action" and not robot_only.shared_with
    assert robot_only.overrides == tuple(threads.get(o, o) for o in ahead.overrides)
    for short, name in ((ahead, "pwb_img_traj_ahead_aug"), (base, "pwb_img_baseline_aug")):
        augmented = plan[name]  # with pi0's augmentation, on two threads: the plan ahead and its control
        assert augmented.steps == short.steps and augmented.label == f"{short.label}_augmented"
        assert augmented.variant == short.variant and not augmented.shared_with
        assert augmented.overrides == (*(threads.get(o, o) for o in short.overrides), "augment.enabled=true")
    for short, name in (
        (base, "pwb_img_baseline_pv"),
        (ahead, "pwb_img_traj_ahead_pv"),
        (robot_only, "pwb_img_traj_ahead_robot_pv"),
    ):
        pv = plan[name]  # from the pretrained tower, on main's one thread: the run but for its start
        assert pv.vision is not None and pv.vision == plan["pwb_img_baseline_pv"].vision
        assert (pv.variant, pv.human, pv.steps) == (short.variant, short.human, short.steps)
        assert pv.overrides == (base.overrides if short is base else ahead.overrides) and not pv.shared_with
    seeds = {d.seed for d in plan["pwb_img_baseline_pv"].vision.data}
    assert not seeds & {
        d.seed for s in plan.values() for d in (*s.robot, *s.human)
    }  # never a training layout
    for name in ("pwb_img_baseline_pv", "pwb_img_traj_ahead_pv", "pwb_img_traj_ahead_robot_pv"):
        frozen = plan[f"{name}f"]  # the same start, its tower frozen
        assert frozen.overrides == (*plan[name].overrides, "model.freeze_vision=true")
        assert frozen.vision == plan[name].vision and frozen.label == f"{plan[name].label}_frozen"
    naive = plan["pwb_img_naive_pvf"]  # main's naive co-training from the same frozen tower
    assert naive.overrides == (*plan["pwb_img_naive"].overrides, "model.freeze_vision=true")
    assert naive.vision == plan["pwb_img_baseline_pv"].vision and not naive.shared_with
    assert (naive.variant, naive.human) == (plan["pwb_img_naive"].variant, plan["pwb_img_naive"].human)
    per_step = plan["pwb_img_traj_ahead_pvf_step"]  # the frozen plan ahead, each step's offset its own scale
    frame = {"model.trajectory_frame=endpoint": "model.trajectory_frame=endpoint_step"}
    ahead_pvf = plan["pwb_img_traj_ahead_pvf"]
    assert per_step.overrides == tuple(frame.get(o, o) for o in ahead_pvf.overrides) != ahead_pvf.overrides
    assert (per_step.vision, per_step.human, per_step.steps) == (
        ahead_pvf.vision,
        ahead_pvf.human,
        ahead_pvf.steps,
    )
    unseeded = {s.name: s for s in SUITES["plan"](SCALES["cpu"])}
    # the question's pair: more seeds (and the pair's plan ahead scored with its plan from zero noise)
    pair = {"pwb_img_baseline_pvf", "pwb_img_traj_ahead_pvf", "pwb_img_traj_ahead_pvf_ns0"}
    assert {n for n, s in unseeded.items() if s.seeds} == pair
    assert unseeded["pwb_img_baseline_pvf"].seeds == SCALES["cpu"].pair_seeds
    extra = len(SCALES["cpu"].pair_seeds) - len(SCALES["cpu"].seeds)
    assert extra >= 2 and len(plan) == 24
    assert len(suite_runs("plan", "cpu")) == 24 * len(SCALES["cpu"].seeds) + 3 * extra


def test_the_pretrained_vision_rows_start_from_one_tower(tmp_path):
    from traj2action.train.vision import CONFIG

    only = ["pwb_img_baseline_pv", "pwb_img_traj_ahead_robot_pv"]
    result = run_suite(
        "plan", tmp_path, "tiny", only=only, results_md=tmp_path / "results.md", progress=False
    )
    assert [r["run"] for r in result["rows"]] == only
    (tower,) = (p for p in (tmp_path / "vision").iterdir() if p.name != ".locks")
    assert (tower / CONFIG).is_file() and not tower.name.endswith(".partial")
    for run in only:
        train_cfg = json.loads((tmp_path / "plan" / "runs" / run / "train_config.json").read_text())
        assert train_cfg["init_vision"] == str(tower)
    # plan-val: the same checkpoints, not trained again, each scored on the validation configurations
    runs = tmp_path / "plan" / "runs"
    trained = {run: (runs / run / "run.json").read_text() for run in only}
    val = run_suite(
        "plan-val", tmp_path, "tiny", only=only, results_md=tmp_path / "results.md", progress=False
    )
    assert {run: (runs / run / "run.json").read_text() for run in only} == trained
    assert [(r["run"], r["split"]) for r in val["rows"]] == [(run, "val") for run in only]
    assert all((runs / run / "eval_pwb_val" / "report.json").is_file() for run in only)
    assert "<!-- experiment:plan-val -->" in (tmp_path / "results.md").read_text()
    plan = {s.name: s for s in suite_runs("plan", "cpu")}
    for s in suite_runs("plan-val", "cpu"):  # every run of plan, trained where plan trains it
        assert s == dataclasses.replace(plan[s.name], eval_split="val", shared_with=s.shared_with)
        assert s.shared_with == (plan[s.name].shared_with or "plan")


def test_a_suite_shows_the_shared_runs_its_owner_recorded_without_their_checkpoints(tmp_path):
    """``plan`` beside ``main``'s recorded image baseline, on a machine without main's checkpoints; and
    ``scaling``'s shared end under its own label and tags."""
    from traj2action.experiments.runner import suite_recorded_rows

    md = tmp_path / "docs" / "results.md"
    run_suite("main", tmp_path / "a", "tiny", only=["pwb_img_baseline", "ptt_traj_robot"], results_md=md)
    only = ["pwb_img_traj_prefix_blind", "pwb_img_traj_robot_prefix_blind"]
    result = run_suite("plan", tmp_path / "b", "tiny", only=only, results_md=md, progress=False)
    assert [r["run"] for r in result["rows"]] == ["pwb_img_baseline", *only]
    assert not (tmp_path / "b" / "main").exists()  # read from main's record, not trained again
    main_rows = {
        r["run"]: r for r in json.loads((tmp_path / "docs" / "results" / "main.json").read_text())["rows"]
    }
    base = result["rows"][0]
    assert (
        base["per_trial"] == main_rows["pwb_img_baseline"]["per_trial"]
        and base["spec"]["shared_with"] == "main"
    )
    cells = {c["runs"][0]: c for c in result["cells"]}
    assert cells["pwb_img_traj_robot_prefix_blind"]["vs_baseline"] is not None  # paired with main's baseline
    blind = json.loads(
        (tmp_path / "b" / "plan" / "runs" / "pwb_img_traj_prefix_blind" / "run.json").read_text()
    )
    assert "model.action_attends_prefix=false" in blind["command"]
    specs = suite_runs("scaling", "tiny")
    (end,) = suite_recorded_rows("scaling", tmp_path / "b" / "scaling", md, specs)[0].values()
    assert (end["run"], end["label"], end["human_demos"]) == ("ptt_traj_robot", "human_0", 0)
    shutil.copytree(md.parent, tmp_path / "copy")  # for the report below, before main's record changes
    # A recorded row whose run the owner has since changed is not shown.
    record = tmp_path / "docs" / "results" / "main.json"
    saved = json.loads(record.read_text())
    for r in saved["rows"]:
        r["spec"]["steps"] = 999
    record.write_text(json.dumps(saved))
    assert suite_recorded_rows("scaling", tmp_path / "b" / "scaling", md, specs)[0] == {}
    # A report trains nothing and writes the section from the recorded rows, the shared ones included.
    md = tmp_path / "copy" / "results.md"
    md.write_text(md.read_text() + "<!-- experiment:scaling -->\nstale\n<!-- /experiment:scaling -->\n")
    report = run_suite("scaling", tmp_path / "c", "tiny", results_md=md, progress=False, train=False)
    assert [r["run"] for r in report["rows"]] == ["ptt_traj_robot"] and not (tmp_path / "c" / "main").exists()
    section = md.read_text().split("<!-- experiment:scaling -->")[1]
    assert "stale" not in section and f"1 of the suite's {len(specs)} runs are recorded" in section
    with pytest.raises(RunError, match="no run of 'fidelity' is recorded"):
        run_suite("fidelity", tmp_path / "c", "tiny", results_md=md, progress=False, train=False)
    with pytest.raises(ValueError, match="--only names runs to train"):
        run_suite("scaling", tmp_path / "c", "tiny", only=["ptt_traj_robot"], results_md=md, train=False)


def test_a_scales_human_reach_reaches_its_human_data_only():
    from traj2action.experiments import suites

    scale = dataclasses.replace(SCALES["tiny"], human_reach="direct")
    runs = suites.suite_main(scale)
    assert {d.reach for s in runs for d in s.human} == {"direct"}
    assert {d.reach for s in runs for d in s.robot} == {"hover"}
    human = next(d for s in runs for d in s.human)
    assert human.name.startswith(f"{human.task}_human_direct_")  # its own dataset folder
    assert all("direct" not in d.name for s in suites.suite_main(SCALES["tiny"]) for d in s.human)


def test_data_recorded_past_success_gets_its_own_folder():
    from traj2action.experiments.pipeline import DataSpec

    plain = DataSpec(task="pwb", embodiment="robot", episodes=5)
    longer = dataclasses.replace(plain, after_success=0.5)
    assert plain.name == "pwb_robot_5ep_s0_96px" and longer.name == "pwb_robot_after0.5s_5ep_s0_96px"


def test_seeded_suites_train_every_run_once_per_seed():
    from traj2action.experiments.suites import SEEDED_SUITES, over_seeds

    seeds = SCALES["cpu"].seeds
    assert len(seeds) >= 3  # issue 15: every cell from at least 3 seeds
    for name in SEEDED_SUITES:
        runs = [s for s in suite_runs(name, "cpu") if s.seed in seeds]  # runs of more seeds: below
        first = [s for s in runs if s.seed == seeds[0]]
        assert len(runs) == len(seeds) * len(first) and len({s.name for s in runs}) == len(runs)
        for seed in seeds[1:]:  # the same command but the seed, under the seeded name
            again = [s for s in runs if s.seed == seed]
            assert [s.name for s in again] == [f"{s.name}_s{seed}" for s in first]
            assert [
                dataclasses.replace(s, name=f.name, seed=0, trained_as=f.trained_as)
                for s, f in zip(again, first, strict=True)
            ] == first
            # a row scoring another run's checkpoint scores that run's own seed
            assert all(
                s.trained_as in ("", f"{f.trained_as}_s{seed}") for s, f in zip(again, first, strict=True)
            )
    one = suite_runs("main", "tiny")
    assert over_seeds(one, (0,)) == one and all(s.seed == 0 for s in one)
    more = dataclasses.replace(one[1], seeds=(0, 3))  # a run of its own seeds, beside the scale's
    runs = over_seeds([one[0], more], (0, 1))
    assert [(s.name, s.seed) for s in runs] == [
        (one[0].name, 0),
        (one[1].name, 0),
        (f"{one[0].name}_s1", 1),
        (f"{one[1].name}_s3", 3),
    ]
    assert all(s.seeds == () for s in runs)  # a seeded run's spec does not depend on the seeds trained


def test_a_row_under_inference_settings_scores_a_run_of_its_suite_trained_as_itself():
    """``RunSpec.trained_as``: the named run is in the same suite, trained the same (same seed too), and
    the row differs from it only in its name, label and inference-only settings."""
    from traj2action.eval.evaluate import EvalConfig

    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    scoring = 0
    for name in SUITES:
        runs = {s.name: s for s in suite_runs(name, "cpu")}
        for s in runs.values():
            if not s.trained_as:
                assert not s.eval_settings  # a setting is scored on a checkpoint that another row trains
                continue
            scoring += 1
            trained = runs[s.trained_as]
            assert s.eval_settings and {k for k, _ in s.eval_settings} <= fields
            again = dataclasses.replace(
                s, name=trained.name, label=trained.label, eval_settings=(), trained_as=""
            )
            assert again == trained
    zero_noise = [s for s in suite_runs("plan", "cpu") if s.name.startswith("pwb_img_traj_ahead_pvf_ns0")]
    assert [s.seed for s in zero_noise] == list(SCALES["cpu"].pair_seeds)  # every seed of the pair
    assert {s.eval_settings for s in zero_noise} == {(("plan_noise_scale", 0.0),)}
    assert scoring == 2 * len(zero_noise)  # plan's rows and plan-val's


def test_a_row_under_inference_settings_reuses_the_checkpoint_and_keeps_its_own_evaluation(tmp_path):
    from traj2action.experiments.runner import load_paper_reference, run_cell

    out, paper = tmp_path / "out" / "zero-shot", load_paper_reference()
    trained = next(s for s in suite_runs("zero-shot", "tiny") if s.name == "zs_traj_human")
    zero = dataclasses.replace(
        trained, name="zs_zero_noise", eval_settings=(("plan_noise_scale", 0.0),), trained_as=trained.name
    )
    first = run_cell("zero-shot", trained, out, paper)
    stamps = _stamps(out / "runs" / trained.name)
    row = run_cell("zero-shot", zero, out, paper)
    assert not (out / "runs" / "zs_zero_noise").exists()  # nothing trained under the row's own name
    run = out / "runs" / trained.name
    assert _stamps(run).items() >= stamps.items()  # the checkpoint and its first evaluation untouched
    report = json.loads((run / "eval_ptt_plan_noise_scale0" / "report.json").read_text())
    assert report["config"]["plan_noise_scale"] == 0.0
    assert row["run"] == "zs_zero_noise" and row["eval_settings"] == "plan_noise_scale=0.0"
    assert row["command"] == first["command"] and "eval_settings" not in first
    assert run_cell("zero-shot", zero, out, paper) == row  # finished: reused, not scored again


def test_a_sections_scale_line_names_what_each_task_trains_on():
    from traj2action.experiments.runner import scale_summary

    line = scale_summary(suite_runs("zero-shot", "cpu"))
    assert line.startswith("PTT `sim-state` 40 robot + 0/120 human demos, 1,500 steps;")
    blue = len(blue_tray_configs())  # the runs score on the blue-tray configurations only
    assert "PWB" not in line and line.endswith(f"; {blue} trials per run; training seeds 0, 1, 2")
    pair = (
        "(0, 1, 2, 3, 4 for `pwb_img_baseline_pvf`, `pwb_img_traj_ahead_pvf`, `pwb_img_traj_ahead_pvf_ns0`)"
    )
    assert scale_summary(suite_runs("plan", "cpu")).endswith(f"training seeds 0, 1, 2 {pair}")
    main = scale_summary(suite_runs("main", "cpu"))
    assert "PWB `sim-state` 5 robot + 0/120 human demos, 1,500 steps" in main
    assert "PWB `sim` 30 robot + 0/120 human demos" in main


def test_shared_runs_are_mains_runs_with_the_same_command(tmp_path):
    from traj2action.experiments.pipeline import train_command

    main = {s.name: s for s in suite_runs("main", "cpu")}
    # plan-val shares every run of plan (test_the_pretrained_vision_rows_start_from_one_tower)
    shared = [s for name in SUITES if name != "plan-val" for s in suite_runs(name, "cpu") if s.shared_with]
    task = SCALES["cpu"].curve_task
    selected = {f"{t}_baseline" for t in ("pwb", "ptt", "srp", "spc", "pwb_img")}  # select's, at main's scale
    seeded = ("", "_s1", "_s2")  # the curves' ends are main's runs, seed by seed
    curves = {f"{task}_{run}{k}" for run in ("baseline", "traj_robot", "traj_human") for k in seeded}
    plan = {f"pwb_img_{run}{k}" for run in ("baseline", "naive", "traj_human", "traj_blind") for k in seeded}
    assert {s.name for s in shared} == curves | selected | plan
    for s in shared:
        assert s.shared_with == "main"
        assert train_command(s, [], [], tmp_path) == train_command(main[s.name], [], [], tmp_path)
        assert s.eval_task == main[s.name].eval_task and s.trials == main[s.name].trials


def test_a_shared_run_is_trained_once_in_mains_folder(tmp_path):
    out = tmp_path / "out"
    first = run_suite("scaling", out, "tiny", only=["ptt_traj_robot"], progress=False)
    run = out / "main" / "runs" / "ptt_traj_robot"
    assert (run / "run.json").is_file() and not (out / "scaling" / "runs").exists()
    stamp = (run / "run.json").stat().st_mtime_ns
    again = run_suite("main", out, "tiny", only=["ptt_traj_robot"], progress=False)
    assert (run / "run.json").stat().st_mtime_ns == stamp  # main found it finished: not retrained
    assert again["rows"][0]["score"] == first["rows"][0]["score"]
    assert first["rows"][0]["human_demos"] == 0 and first["rows"][0]["label"] == "human_0"
    assert first["rows"][0]["precision"] == json.loads((run / "run.json").read_text())["mixed_precision"]


def test_mains_plan_executed_row_evaluates_its_checkpoint_moving_along_the_plan(tmp_path):
    out = tmp_path / "out"
    result = run_suite("main", out, "tiny", only=["pwb_traj_plan"], progress=False)
    (row,) = result["rows"]
    assert row["label"] == "traj_expert_plan_executed" and row["variant"] == "traj2action"
    assert (
        "model.plan_positions=true" in row["command"] and "model.trajectory_frame=endpoint" in row["command"]
    )
    report = json.loads((out / "main" / "runs" / "pwb_traj_plan" / "eval_pwb" / "report.json").read_text())
    assert report["config"]["plan_positions"] is True  # the checkpoint's setting, recorded as executed
    assert run_suite("main", out, "tiny", only=["pwb_traj_plan"], progress=False)["rows"] == result["rows"]


def test_results_md_sections_are_replaced_not_duplicated(tmp_path):
    md = tmp_path / "results.md"
    update_results_md(md, "main", "## main\nold")
    update_results_md(md, "fps", "## fps\nkeep")
    update_results_md(md, "main", "## main\nnew")
    text = md.read_text()
    assert (
        text.count("<!-- experiment:main -->") == 1 and "new" in text and "old" not in text and "keep" in text
    )


def test_tiny_zero_shot_suite_end_to_end(tmp_path):
    md = tmp_path / "docs" / "results.md"
    result = run_suite("zero-shot", tmp_path / "out", "tiny", results_md=md, progress=False)
    rows = result["rows"]
    assert [r["run"] for r in rows] == ["zs_baseline", "zs_traj_human", "zs_naive", "zs_traj_plan"]
    assert [r["paper"] for r in rows] == [None, 12, None, None]
    assert all(r["trials"] == 2 for r in rows)
    saved = json.loads((tmp_path / "out" / "zero-shot" / "results.json").read_text())
    assert saved["rows"][1]["command"].startswith("traj2action train")
    assert (tmp_path / "docs" / "results" / "zero-shot.png").is_file()
    assert "zs_traj_human" in md.read_text()
    finished = _stamps(tmp_path / "out")
    again = run_suite("zero-shot", tmp_path / "out", "tiny", results_md=md, progress=False)
    assert _stamps(tmp_path / "out") == finished  # finished datasets, runs and evaluations are not rewritten
    assert [r["score"] for r in again["rows"]] == [r["score"] for r in rows]


def test_a_suite_run_in_parts_keeps_every_recorded_row_and_retires_stale_ones(tmp_path):
    md = tmp_path / "docs" / "results.md"
    record = tmp_path / "docs" / "results" / "zero-shot.json"
    run_suite("zero-shot", tmp_path / "a", "tiny", only=["zs_traj_human"], results_md=md, progress=False)
    # Another sitting, another output folder (another machine): the first part's row stays in the tables.
    both = run_suite("zero-shot", tmp_path / "b", "tiny", only=["zs_baseline"], results_md=md, progress=False)
    assert [r["run"] for r in both["rows"]] == ["zs_baseline", "zs_traj_human"]  # the suite's order
    assert [r["run"] for r in json.loads(record.read_text())["rows"]] == ["zs_baseline", "zs_traj_human"]
    assert "2 of the suite's 4 runs are recorded" in md.read_text()
    # A row whose spec is no longer the suite's (here: other steps) is retired, not mixed in.
    for path in (record, tmp_path / "b" / "zero-shot" / "results.json"):
        saved = json.loads(path.read_text())
        saved["rows"][1]["spec"]["steps"] = 999
        path.write_text(json.dumps(saved))
    again = run_suite(
        "zero-shot", tmp_path / "b", "tiny", only=["zs_baseline"], results_md=md, progress=False
    )
    assert [r["run"] for r in again["rows"]] == ["zs_baseline"]
    assert "zs_traj_human" not in md.read_text().split("<!-- experiment:zero-shot -->")[1]
    record.write_text('{"rows": [')
    with pytest.raises(RunError, match=r"zero-shot\.json: results record is not valid JSON"):
        run_suite("zero-shot", tmp_path / "b", "tiny", only=["zs_baseline"], results_md=md, progress=False)
    assert record.read_text() == '{"rows": ['  # nothing is rewritten over a damaged record
    record.write_text('{"rows": [], "other_rows": {}}')
    with pytest.raises(RunError, match="list of row objects under 'other_rows'"):
        run_suite("zero-shot", tmp_path / "b", "tiny", only=["zs_baseline"], results_md=md, progress=False)


def test_two_parts_finishing_at_once_both_stay_in_the_record(tmp_path, monkeypatch):
    """Parts run side by side merge their rows one after the other, never over each other's read."""
    import threading
    import time

    from traj2action.experiments import runner

    md, out = tmp_path / "docs" / "results.md", tmp_path / "out"
    parts = [["zs_baseline"], ["zs_traj_human"]]
    for only in parts:  # trained and evaluated once, so the parts below only merge
        run_suite("zero-shot", out, "tiny", only=only, progress=False)
    (out / "zero-shot" / "results.json").unlink()
    read = runner.suite_recorded_rows

    def slow_read(*args):  # both parts would read an empty record before either writes
        rows = read(*args)
        time.sleep(0.5)
        return rows

    monkeypatch.setattr(runner, "suite_recorded_rows", slow_read)
    threads = [
        threading.Thread(
            target=run_suite, args=("zero-shot", out, "tiny"), kwargs=dict(only=o, results_md=md)
        )
        for o in parts
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    record = json.loads((tmp_path / "docs" / "results" / "zero-shot.json").read_text())
    assert [r["run"] for r in record["rows"]] == ["zs_baseline", "zs_traj_human"]
    assert "2 of the suite's 4 runs are recorded" in md.read_text()


def test_locked_holds_out_a_second_holder_until_the_first_leaves(tmp_path):
    import threading

    from traj2action.files import locked

    order, entered = [], threading.Event()

    def second():
        with locked(tmp_path / "record"):
            order.append("second")

    with locked(tmp_path / "record", tmp_path / "docs"):
        t = threading.Thread(target=lambda: (entered.set(), second()))
        t.start()
        entered.wait()
        t.join(timeout=0.3)
        assert t.is_alive()  # still waiting for the lock
        order.append("first")
    t.join()
    assert order == ["first", "second"]


def test_a_suite_run_in_parts_without_docs_keeps_every_part_in_its_results_json(tmp_path):
    """Rows of a run this definition of the suite does not name (written by a newer one, e.g. a part started
    after an upgrade) are kept as they are, and not shown."""
    later = {"run": "zs_added_later", "score": 0.5, "spec": {"name": "zs_added_later"}}
    (tmp_path / "zero-shot").mkdir()
    (tmp_path / "zero-shot" / "results.json").write_text(json.dumps({"rows": [later]}))
    run_suite("zero-shot", tmp_path, "tiny", only=["zs_traj_human"], progress=False)
    run_suite("zero-shot", tmp_path, "tiny", only=["zs_baseline"], progress=False)
    saved = json.loads((tmp_path / "zero-shot" / "results.json").read_text())
    assert [r["run"] for r in saved["rows"]] == ["zs_baseline", "zs_traj_human"]
    assert saved["other_rows"] == [later]
    table = (tmp_path / "zero-shot" / "table.md").read_text()
    assert "zs_traj_human" in table and "zs_added_later" not in table


def test_a_change_to_the_hand_retires_the_rows_of_runs_on_human_data_only(tmp_path):
    import dataclasses

    from traj2action.experiments.runner import recorded_rows
    from traj2action.experiments.suites import suite_runs
    from traj2action.sim.collection import SIM_VERSIONS

    specs = {s.name: s for s in suite_runs("zero-shot", "tiny")}
    robot_only, with_human = specs["zs_baseline"], specs["zs_traj_human"]
    assert not robot_only.human and with_human.human
    before = SIM_VERSIONS["robot"]  # what every run recorded before the versions were split
    rows = [
        {"run": s.name, "spec": json.loads(json.dumps(dataclasses.asdict(s))), "sim_version": before}
        for s in (robot_only, with_human)
    ]
    record = tmp_path / "zero-shot.json"
    record.write_text(json.dumps({"rows": rows}))
    assert list(recorded_rows(record, list(specs.values()))) == ["zs_baseline"]
    rows[1]["sim_version"] = f"{SIM_VERSIONS['robot']}+{SIM_VERSIONS['human']}"
    record.write_text(json.dumps({"rows": rows}))
    assert list(recorded_rows(record, list(specs.values()))) == ["zs_baseline", "zs_traj_human"]


def test_a_row_recorded_before_a_spec_field_existed_still_counts_and_a_changed_one_does_not(tmp_path):
    """Fields are added with defaults that keep the command and data (``DataSpec.reach``, ``after_success``):
    a row recorded without them describes the same run; one whose field differs from the default does not."""
    from traj2action.experiments.runner import recorded_rows
    from traj2action.experiments.suites import suite_runs

    specs = {s.name: s for s in suite_runs("main", "tiny") if s.name in ("pwb_baseline", "pwb_traj_human")}
    rows = []
    for s in specs.values():
        spec = json.loads(json.dumps(dataclasses.asdict(s)))
        for d in (*spec["robot"], *spec["human"]):
            del d["after_success"], d["reach"]
        del spec["shared_with"]
        rows.append({"run": s.name, "spec": spec, "sim_version": run_sim_version(s)})
    record = tmp_path / "main.json"
    record.write_text(json.dumps({"rows": rows}))
    kept = recorded_rows(record, list(specs.values()))
    assert list(kept) == ["pwb_baseline", "pwb_traj_human"]
    assert kept["pwb_baseline"]["spec"]["robot"][0]["reach"] == "hover"  # filled: cells compare robot data
    rows[1]["spec"]["human"][0]["reach"] = "direct"  # recorded on other data: retired
    rows[0]["spec"]["tags"] = [["seed", 0]]
    record.write_text(json.dumps({"rows": rows}))
    assert list(recorded_rows(record, list(specs.values()))) == []


def _stamps(root):
    """Modification times of every dataset, checkpoint, run record and evaluation report under ``root``."""
    kept = ("collected.json", "run.json", "report.json", "COMPLETE", "model.safetensors")
    return {str(p): p.stat().st_mtime_ns for p in sorted(root.rglob("*")) if p.name in kept}


def _generated_data(data_root, spec):
    """Generated stand-ins (no simulation) for the run's datasets, marked finished where the pipeline looks:
    the refusals below read run records, not motion."""
    from traj2action.data.synthetic import write_synthetic
    from traj2action.experiments.pipeline import mark_collected
    from traj2action.train.config import TRAIN_PRESETS

    env_dim = TRAIN_PRESETS[spec.preset].model.environment_state_dim or None
    for d in (*spec.robot, *spec.human):
        out = data_root / d.name
        write_synthetic(
            out, d.embodiment, 2, 30, d.image_size, tasks=(d.task,), environment_state_dim=env_dim
        )
        mark_collected(out, d, 0.0)


def test_a_run_dir_of_another_command_is_refused_not_reused(tmp_path):
    import dataclasses

    import pytest

    from traj2action.experiments.pipeline import ensure_trained
    from traj2action.experiments.suites import suite_runs

    spec = suite_runs("zero-shot", "tiny")[0]
    _generated_data(tmp_path / "data", spec)
    run = ensure_trained(tmp_path / "runs", tmp_path / "data", spec, progress=False)
    assert ensure_trained(tmp_path / "runs", tmp_path / "data", spec, progress=False) == run
    longer = dataclasses.replace(spec, steps=spec.steps + 2)
    with pytest.raises(RuntimeError, match="another command"):
        ensure_trained(tmp_path / "runs", tmp_path / "data", longer, progress=False)
    (run / "sim_version.json").write_text('{"sim_version": 1}')  # trained on an older simulation's data
    with pytest.raises(RuntimeError, match="simulation version 1"):
        ensure_trained(tmp_path / "runs", tmp_path / "data", spec, progress=False)


def test_cli_refuses_a_run_dir_of_another_command_without_a_traceback(tmp_path, capsys):
    from traj2action.cli.main import main
    from traj2action.experiments.suites import suite_runs

    _generated_data(tmp_path / "data", suite_runs("zero-shot", "tiny")[0])
    run = tmp_path / "zero-shot" / "runs" / "zs_baseline"
    run.mkdir(parents=True)
    (run / "run.json").write_text('{"command": "traj2action train --steps 1"}')
    code = main(
        [
            "experiment",
            "zero-shot",
            "--scale",
            "tiny",
            "--out",
            str(tmp_path),
            "--no-docs",
            "--no-progress",
            "--only",
            "zs_baseline",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "holds a run of another command" in err and "Traceback" not in err
    assert (run / "run.json").read_text() == '{"command": "traj2action train --steps 1"}'  # left as it was


def test_cli_lists_a_suites_runs_with_their_recorded_scores_and_names_the_missing_ones(tmp_path, capsys):
    from traj2action.cli.main import main

    specs = suite_runs("zero-shot", "tiny")
    spec = json.loads(json.dumps(dataclasses.asdict(specs[0])))
    row = {"run": specs[0].name, "score": 0.4, "spec": spec, "sim_version": run_sim_version(specs[0])}
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "zero-shot.json").write_text(json.dumps({"rows": [row]}))
    common = ["experiment", "zero-shot", "--scale", "tiny", "--out", str(tmp_path / "out")]
    common += ["--results-md", str(tmp_path / "docs" / "results.md")]
    assert main([*common, "--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[0].split()[:2] == [specs[0].name, "40.0"]
    assert [line.split()[1] for line in listed[1:-1]] == ["-"] * (len(specs) - 1)
    assert listed[-1].startswith(f"1 of {len(specs)} runs recorded")
    assert main([*common, "--missing"]) == 0
    assert capsys.readouterr().out.split() == [s.name for s in specs[1:]]
    assert main([*common, "--missing", "--no-docs"]) == 0  # the output folder alone records nothing
    assert capsys.readouterr().out.split() == [s.name for s in specs]


def _row(score, run="r", seed=0, **tags):
    base = {"run": run, "label": run.removesuffix("_s1"), "variant": "baseline", "task": "pwb", "seed": seed}
    base.update(robot_demos=30, score=score, ci95=[score / 2, 1.0], trials=2, metric="success_rate")
    return {**base, "per_trial": [score > 0.25, score > 0.5], **tags}


@pytest.mark.parametrize(
    "suite, rows",
    [
        ("scaling", [_row(0.5, "a", human_demos=90, paper=None), _row(0.2, "b", human_demos=0, paper=50.0)]),
        ("fps", [_row(0.4, human_fps=30, robot_fps=10), _row(0.1, human_fps=10, robot_fps=5)]),
        ("main", [_row(0.3, paper=48.0), _row(0.5, "r_s1", seed=1, paper=48.0), _row(0.1, "other")]),
    ],
    ids=["curve", "grid-with-missing-cells", "bars-pooled-over-seeds"],
)
def test_every_suite_plots(tmp_path, suite, rows):
    from traj2action.experiments.runner import plot_suite

    plot_suite(tmp_path / "plot.png", suite, rows)
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_paper_figures_only_where_the_paper_reports_the_task():
    from traj2action.experiments.runner import load_paper_reference, paper_figure

    paper = load_paper_reference()
    fps_default = {"human_fps": 30, "robot_fps": 10, "label": "h30_r10"}
    assert paper_figure("fps", {**fps_default, "task": "ptt"}, paper) == 76
    assert paper_figure("fps", {**fps_default, "task": "pwb"}, paper) is None
    assert paper_figure("scaling", {"task": "spc", "human_demos": 0, "label": "human_0"}, paper) == 37.75
    assert paper_figure("scaling", {"task": "pwb", "human_demos": 0, "label": "human_0"}, paper) is None


def test_fidelity_suite_is_seeds_of_the_same_data_and_leave_one_out_ablations():
    from traj2action.experiments.suites import FIDELITY_ABLATIONS, FIDELITY_SEEDS

    runs = suite_runs("fidelity", "cpu")
    main = [s for s in runs if s.label.split("_")[0] not in ("ablation", "study") and "scarce" not in s.label]
    scarce = [s for s in runs if "scarce" in s.label]
    assert len(main) == 3 * len(FIDELITY_SEEDS) and len(scarce) == 2 * len(FIDELITY_SEEDS)
    assert len(runs) == len(main) + len(scarce) + len(FIDELITY_ABLATIONS) + 1  # + the time-lead study
    assert {s.robot for s in runs if s not in scarce} == {main[0].robot}  # one robot dataset per setting
    assert {sum(d.episodes for d in s.robot) for s in scarce} == {15}
    for label in ("baseline_pi0", "traj_expert_robot_only", "traj_expert_with_human"):
        assert sorted(s.seed for s in main if s.label == label) == list(FIDELITY_SEEDS)
    with_human = [s for s in runs if s.human]
    assert all("data.human_batch_size=16" in s.overrides for s in with_human if "ratio" not in s.name)
    ratio = next(s for s in runs if s.name.endswith("ratio_mixing"))
    assert "data.mixing=ratio" in ratio.overrides and not any("human_batch" in o for o in ratio.overrides)


def test_seeds_are_pooled_over_their_trials_and_a_one_seed_cell_keeps_its_paired_difference():
    from traj2action.eval.metrics import t_interval, wilson_interval
    from traj2action.experiments.runner import cell_table, cells, compared_cells

    FROZEN, LEAD, AUG = "model.freeze_vision=true", "model.trajectory_time_lead=0.5", "augment.enabled=true"

    def row(
        run, label, variant, seed, per_trial, preset="sim-state", human=(), vision=None, overrides=(), **spec
    ):
        spec.update(name=run, preset=preset, variant=variant, robot=[{"episodes": 5}], seed=seed)
        spec["vision"] = vision
        spec["overrides"] = ["torch_threads=1", *overrides]
        spec["human"] = list(human)
        spec["tags"] = [["seed", seed]]  # a seed tag (the fidelity suite's) does not split a cell
        score = sum(per_trial) / len(per_trial)
        base = {"task": "pwb", "metric": "success_rate", "spec": spec, "score": score, "ci95": [0, 1]}
        base["trials"] = len(per_trial)
        base["human_demos"] = sum(d["episodes"] for d in human)
        return {**base, "run": run, "label": label, "variant": variant, "seed": seed, "per_trial": per_trial}

    rows = [
        row("b", "baseline_pi0", "baseline", 0, [True, True, True, False]),
        row("b_s1", "baseline_pi0", "baseline", 1, [True, False, False, False]),
        row("t", "traj", "traj2action", 0, [True, True, True, True]),
        row("t_s1", "traj", "traj2action", 1, [False, True, False, False]),
        # the image pair shares the labels but is its own cell, with its own baseline (none here)
        row("img_t", "traj", "traj2action", 0, [True] * 4, preset="sim"),
        row("img_t_s1", "traj", "traj2action", 1, [True] * 4, preset="sim"),
        # one seed and no baseline: not shown
        row("single", "single", "traj2action", 0, [True], preset="sim-fast"),
        row("naive", "naive", "naive_cotrain", 0, [False, False, True, True], human=[{"episodes": 9}]),
        # a trajectory expert on naive's human data is also paired with naive; on other human data it is not
        row("th", "th", "traj2action", 0, [True, True, False, True], human=[{"episodes": 9}]),
        row("th_other", "th_other", "traj2action", 0, [True] * 4, human=[{"episodes": 3}]),
        # from a pretrained vision tower: paired with the baseline from that tower, never with b
        row("b_pv", "baseline_pi0", "baseline", 0, [False] * 4, vision={"steps": 3000}),
        row("t_pv", "traj", "traj2action", 0, [True, True, False, False], vision={"steps": 3000}),
        # ... and of two baselines from it, with the one trained most like it (its tower frozen too)
        row("b_pvf", "b_frozen", "baseline", 0, [True] * 4, vision={"steps": 3000}, overrides=[FROZEN]),
        row(
            "t_pvf",
            "t_frozen",
            "traj2action",
            0,
            [True] * 4,
            vision={"steps": 3000},
            overrides=[FROZEN, LEAD],
        ),
        # on another thread count the baseline is still its baseline; equally close to two: paired with none
        row("t_lead", "t_lead", "traj2action", 0, [True] * 4, overrides=["torch_threads=2", LEAD]),
        row("b_aug", "b_aug", "baseline", 0, [False] * 4, overrides=[AUG]),
        row("t_frz_aug", "t_frz_aug", "traj2action", 0, [True] * 4, overrides=[FROZEN, AUG]),
        row("b_frz", "b_frz", "baseline", 0, [False] * 4, overrides=[FROZEN]),
    ]
    by_run = {c["runs"][0]: c for c in cells(rows)}
    assert by_run["t_pv"]["vs_baseline"]["diff"] == 0.5 and by_run["t_pvf"]["vs_baseline"]["diff"] == 0.0
    assert (
        by_run["t_lead"]["vs_baseline"]["per_seed"] == [0.25] and by_run["t_frz_aug"]["vs_baseline"] is None
    )
    # a row under an inference-only setting pairs with the baseline under the same where there is one,
    # else with the plain one; its seeds' rows are one cell though each scores its own seed's checkpoint
    NS0 = {"eval_settings": [["plan_noise_scale", 0.0]]}
    ns0 = [
        row(f"t_ns0{k}", "ns0", "traj2action", s, [True] * 4, trained_as=f"t{k}", **NS0)
        for k, s in (("", 0), ("_s1", 1))
    ]
    (cell,) = [c for c in cells(rows[:4] + ns0) if c["label"] == "ns0"]
    assert cell["runs"] == ["t_ns0", "t_ns0_s1"] and cell["vs_baseline"]["per_seed"] == [0.25, 0.75]
    b_ns0 = row("b_ns0", "b_ns0", "baseline", 0, [False] * 4, **NS0)
    (cell,) = [c for c in cells([*rows[:2], b_ns0, *ns0[:1]]) if c["label"] == "ns0"]
    assert cell["vs_baseline"]["per_seed"] == [1.0]  # against b_ns0, not b
    rows = rows[:-6]
    b, t, img, naive, th, th_other, t_pv = compared_cells(rows)
    assert t_pv["vs_baseline"]["diff"] == 0.5 and t_pv["runs"] == ["t_pv"]
    assert th["vs_naive"]["diff"] == 0.25 and th["vs_naive"]["per_seed"] == [0.25]
    assert th_other["vs_naive"] is None and t["vs_naive"] is None and naive["vs_naive"] is None
    assert b["score"] == 0.5 and b["trials"] == 8 and b["seed_scores"] == [0.75, 0.25]
    assert b["seed_spread"] == 0.5 and tuple(b["ci95"]) == wilson_interval(4, 8)
    assert b["vs_baseline"] is None and img["vs_baseline"] is None and img["runs"] == ["img_t", "img_t_s1"]
    # seed 0 differs by [0, 0, 0, +1], seed 1 by [-1, +1, 0, 0]; per configuration, their mean:
    per_config = [-0.5, 0.5, 0.0, 0.5]
    assert t["vs_baseline"]["diff"] == 0.125 and t["vs_baseline"]["per_seed"] == [0.25, 0.0]
    assert tuple(t["vs_baseline"]["ci95"]) == t_interval(per_config, lo=-1.0, hi=1.0)
    assert not naive["pooled"] and naive["score"] == 0.5 and naive["vs_baseline"]["per_seed"] == [-0.25]
    assert tuple(naive["vs_baseline"]["ci95"]) == t_interval([-1.0, -1.0, 0.0, 1.0], lo=-1.0, hi=1.0)
    table = cell_table([b, t, naive])
    assert "75 / 25" in table and "+12.5 [" in table and "+25 / +0" in table and "-25.0 [" in table
    assert "vs naive co-training, paired" in table and "| +25.0 [" in cell_table([th])


def test_a_suite_on_ray_equals_the_serial_run(tmp_path):
    """The runs of a suite as parallel Ray jobs (each one thread): the same checkpoints and scores."""
    pytest.importorskip("ray", reason="the [ray] extra is not installed")
    import filecmp

    import torch

    from traj2action.parallel import EngineConfig

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the Ray jobs' thread budget
    try:
        serial = run_suite("zero-shot", tmp_path / "a", "tiny", progress=False)
    finally:
        torch.set_num_threads(threads)
    ray = run_suite(
        "zero-shot", tmp_path / "b", "tiny", progress=False, engine=EngineConfig(engine="ray", workers=2)
    )
    assert [(r["run"], r["score"]) for r in ray["rows"]] == [(r["run"], r["score"]) for r in serial["rows"]]
    for name in ("zs_baseline", "zs_traj_human"):
        a, b = (
            sorted((root / "zero-shot" / "runs" / name).rglob("model.safetensors"))
            for root in (tmp_path / "a", tmp_path / "b")
        )
        assert a and all(filecmp.cmp(x, y, shallow=False) for x, y in zip(a, b, strict=True))


def test_parts_side_by_side_collect_a_shared_dataset_once(tmp_path, monkeypatch):
    """Two parts of a suite need the same dataset at once: the first collects it, the second waits and
    reuses it (without the lock it took the half-written copy for an interrupted one and deleted it)."""
    import threading
    import time

    from traj2action.experiments.pipeline import DONE, DataSpec, ensure_dataset
    from traj2action.sim import collection

    calls = []

    def slow_collect(task, embodiment, episodes, out, **kwargs):
        calls.append(out)
        out.mkdir(parents=True)
        time.sleep(0.3)  # the second part asks while this one is still writing
        (out / "episode_0.bin").write_text("data")

    monkeypatch.setattr(collection, "collect", slow_collect)
    spec = DataSpec(task="pwb", embodiment="robot", episodes=1)
    got = []
    threads = [
        threading.Thread(target=lambda: got.append(ensure_dataset(tmp_path, spec, progress=False)))
        for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out = tmp_path / spec.name
    assert calls == [out] and got == [out, out]
    assert (out / "episode_0.bin").read_text() == "data" and (out / DONE).is_file()
