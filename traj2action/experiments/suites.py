"""The paper's experiments as lists of runs (issue 6), at a scale this CPU can train.

Every suite uses the simulation's scripted demonstrators; robot data is scarce on purpose (the paper's
regime: a few hundred robot demos for a 2B-parameter model; here a few dozen for a small one). Each run
carries a ``label`` naming the paper's row it reproduces, so tables put the paper's figure beside ours.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from traj2action.config import frozen
from traj2action.constants import TASKS

from .pipeline import PLAN_AHEAD_ENDPOINT, PLAN_EXECUTED_OVERRIDES, DataSpec, RunSpec, Scale, VisionSpec


@frozen
class TaskScale:
    """A task's own demo counts and training steps, where the scale's defaults leave its robot-only
    baseline at the floor on the validation configurations (chosen by ``experiment select``, recorded in
    docs/results.md)."""

    robot_demos: int
    human_demos: int
    steps: int


@frozen
class SuiteScale(Scale):
    tasks: tuple[tuple[str, TaskScale], ...] = ()  # per-task departures from the defaults above
    image_preset: str = "sim"  # the image-based PWB rows kept beside the state-based suite
    # PWB from images, 30 robot demos x 1,500 steps: 30% [19, 44] on validation with the 16 px / hashed-word
    # `sim` preset (34% with the earlier 12 px / bytes one; docs/results.md), and 40% [28, 54] on simulation
    # versions 6/8 (eighteenth session): inside 15-70%.
    image_steps: int = 1500
    # The task of the scaling, substitution and fps suites: the paper runs them on PTT. A scale where PTT
    # sits at the floor for every variant would run them elsewhere: the curves would only measure zeros.
    curve_task: str = "ptt"
    # Training seeds of the suites in SEEDED_SUITES: every run is trained once per seed on the same data
    # (seed 0 keeps the run's name, seed k adds "_sk"), and the tables pool each row over its seeds.
    seeds: tuple[int, ...] = (0,)
    # The seeds of the plan suite's frozen-tower pair, the first image rows where the plan ahead scored
    # above its baseline: over three seeds +18.0 on evaluation but +3.3 on validation, so more seeds decide
    # (five: +10.8 and +3.6; docs/results.md, twenty-ninth session).
    pair_seeds: tuple[int, ...] = (0,)
    # How the simulated human reaches for an object (traj2action.sim.experts.HUMAN_REACHES): "hover" as a
    # gripper must, or "direct", in one arc as people do (docs/simulation.md).
    human_reach: str = "hover"
    # The pretrained vision tower's corpus (robot and human episodes of seeds no training set uses) and its
    # steps: the plan suite's "_pv" rows start from it (traj2action.train.vision says why).
    vision_demos: int = 60
    vision_steps: int = 3000


SCALES = {
    # A few minutes of training per run on 2 CPU cores: object poses instead of images (docs/results.md).
    "cpu": SuiteScale(
        robot_demos=30,
        human_demos=90,
        preset="sim-state",
        steps=1500,
        trials=50,
        image_size=96,
        overrides=("save_every=500", "schedule.decay_steps=1500", "torch_threads=1", "compile=true"),
        # Validation baselines (docs/results.md, "Choosing the benchmark's scale"); human demos stay three times
        # the robot's. PTT at 30 demos x 1,500 steps: 0/50 (memorised); at 120 x 4,000: 30% and 24% over two
        # seeds. SPC: 12.0 progress at 30 x 1,500, 32.5 at 120 x 4,000. SRP: 3.2 at 30 x 1,500, 12.5 at
        # 120 x 4,000 and 13.5 at 120 x 8,000: still below the band, and twice the steps buy one point.
        # PWB, the one task learned from few demos: 30 robot demos sit at the ceiling (88% over three seeds),
        # and on validation 10 score 76% [62.6, 85.7] and 5 score 22% [12.8, 35.2]; 5 robot demos beside
        # 120 human ones is inside the band and the paper's regime of scarce robot data (sixth session).
        # Since the environment state stopped reporting round bodies' random turn (simulation versions robot
        # 6, human 8; fifteenth session), PTT's baseline learns from few demos: 8% at 20 and 34% at 40 robot
        # demos x 1,500 steps on validation, so PTT runs at 40 robot beside 120 human demos; SRP's is 9.0
        # progress at 30 x 1,500, still below the band.
        tasks=(
            ("pwb", TaskScale(robot_demos=5, human_demos=120, steps=1500)),
            ("ptt", TaskScale(robot_demos=40, human_demos=120, steps=1500)),
            *((task, TaskScale(robot_demos=120, human_demos=360, steps=4000)) for task in ("srp", "spc")),
        ),
        # The paper's task for the curves: since simulation versions 6/8 PTT is learned at this scale (`main`
        # over three seeds: robot-only 36%, co-trained 88-93%), so the curves no longer run on PWB.
        curve_task="ptt",
        seeds=(0, 1, 2),  # issue 15: every cell of main, zero-shot and the curves from at least 3 seeds
        pair_seeds=(0, 1, 2, 3, 4),
    ),
    # Smoke test of the suite definitions.
    "tiny": SuiteScale(
        robot_demos=2,
        human_demos=2,
        preset="tiny",
        steps=2,
        trials=2,
        image_size=32,
        overrides=("save_every=2",),
        image_preset="tiny",  # the image rows too (the defaults train the full image preset 1,500 steps)
        image_steps=2,
        vision_demos=2,
        vision_steps=2,
    ),
}


def for_task(scale: SuiteScale, task: str) -> SuiteScale:
    """The scale as it applies to ``task``: its own demo counts and steps (the learning-rate decay follows
    the steps) where ``scale.tasks`` has them."""
    own = dict(scale.tasks).get(task)
    if own is None:
        return scale
    decay = f"schedule.decay_steps={own.steps}"
    overrides = tuple(decay if o.startswith("schedule.decay_steps=") else o for o in scale.overrides)
    return dataclasses.replace(
        scale, robot_demos=own.robot_demos, human_demos=own.human_demos, steps=own.steps, overrides=overrides
    )


def _data(task: str, who: str, n: int, scale: SuiteScale, tray: str | None = None) -> DataSpec:
    # Human sets come from another seed than robot sets, so the two never replay one episode layout.
    seed, reach = (1, scale.human_reach) if who == "human" else (0, "hover")
    return DataSpec(
        task=task, embodiment=who, episodes=n, seed=seed, image_size=scale.image_size, tray=tray, reach=reach
    )


def _run(scale: SuiteScale, name: str, label: str, variant: str, task: str, robot, human=(), **kw) -> RunSpec:
    return RunSpec(
        name=name,
        label=label,
        preset=scale.preset,
        variant=variant,
        robot=tuple(robot),
        human=tuple(human),
        eval_task=task,
        steps=scale.steps,
        overrides=(*scale.overrides, *kw.pop("overrides", ())),
        trials=scale.trials,
        **kw,
    )


def suite_main(scale: SuiteScale) -> list[RunSpec]:
    """Baseline / +trajectory expert (robot only) / +trajectory expert + human / naive co-training / the
    plan-executed study, per task, the same robot data for every variant."""
    runs = []
    for task in TASKS:
        s = for_task(scale, task)
        robot = [_data(task, "robot", s.robot_demos, s)]
        human = [_data(task, "human", s.human_demos, s)]
        runs += [
            _run(s, f"{task}_baseline", "baseline_pi0", "baseline", task, robot),
            _run(s, f"{task}_traj_robot", "traj_expert_robot_only", "traj2action", task, robot),
            _run(s, f"{task}_traj_human", "traj_expert_with_human", "traj2action", task, robot, human),
            _run(s, f"{task}_naive", "naive_cotrain", "naive_cotrain", task, robot, human),
            # Beyond the paper (pipeline.PLAN_EXECUTED_OVERRIDES): the with-human run, its plan ahead and in the
            # endpoint frame, executed by position.
            _run(
                s,
                f"{task}_traj_plan",
                "traj_expert_plan_executed",
                "traj2action",
                task,
                robot,
                human,
                overrides=PLAN_EXECUTED_OVERRIDES,
            ),
        ]
    return runs + _image_runs(scale)


# The control beside the image rows: the with-human run whose action expert never attends the plan, so
# traj_human minus it is what the plan adds, and it minus naive what the trajectory expert's training of
# the shared VLM adds (ModelConfig.action_attends_trajectory).
PLAN_BLIND_OVERRIDES = ("model.action_attends_trajectory=false",)


def _image_runs(scale: SuiteScale) -> list[RunSpec]:
    """PWB from images (the paper's observation) beside the state-based suite: on the state proxy the prefix
    hands the action expert exact object poses, so only here can a plan carry what the observation lacks.
    The scale's default robot demos (not PWB's own: from images the baseline needs more) beside PWB's human
    set; the plan-blind control only here, where a plan could matter."""
    robot = [_data("pwb", "robot", scale.robot_demos, scale)]
    human = [_data("pwb", "human", for_task(scale, "pwb").human_demos, scale)]
    image = {"preset": scale.image_preset, "steps": scale.image_steps}
    rows = [
        ("pwb_img_baseline", "baseline_pi0", "baseline", (), ()),
        ("pwb_img_traj_human", "traj_expert_with_human", "traj2action", human, ()),
        ("pwb_img_naive", "naive_cotrain", "naive_cotrain", human, ()),
        ("pwb_img_traj_plan", "traj_expert_plan_executed", "traj2action", human, PLAN_EXECUTED_OVERRIDES),
        ("pwb_img_traj_blind", "traj_expert_plan_blind", "traj2action", human, PLAN_BLIND_OVERRIDES),
    ]
    return [
        dataclasses.replace(_run(scale, n, lab, v, "pwb", robot, h, overrides=o), **image)
        for n, lab, v, h, o in rows
    ]


def _from_main(scale: SuiteScale, name: str, **fields) -> RunSpec:
    """``main``'s run ``name`` under another suite's label and tags: the same command, so it is trained and
    evaluated once, in ``main``'s folder, and both tables quote the same result."""
    spec = next(s for s in suite_main(scale) if s.name == name)
    return dataclasses.replace(spec, shared_with="main", **fields)


def suite_scaling(scale: SuiteScale) -> list[RunSpec]:
    """Success as human demos grow from 0 to all, at fixed robot data (both ends are ``main``'s runs)."""
    task = scale.curve_task
    scale = for_task(scale, task)
    robot = [_data(task, "robot", scale.robot_demos, scale)]
    runs = [_from_main(scale, f"{task}_traj_robot", label="human_0", tags=(("human_demos", 0),))]
    for n in sorted({max(1, round(scale.human_demos * frac)) for frac in (0.25, 0.5)} - {scale.human_demos}):
        human = [_data(task, "human", n, scale)]
        runs.append(
            _run(
                scale,
                f"{task}_human_{n}",
                f"human_{n}",
                "traj2action",
                task,
                robot,
                human,
                tags=(("human_demos", n),),
            )
        )
    n = scale.human_demos
    runs.append(_from_main(scale, f"{task}_traj_human", label=f"human_{n}", tags=(("human_demos", n),)))
    return runs


def suite_substitution(scale: SuiteScale) -> list[RunSpec]:
    """Fewer robot demos plus human demos against robot-only; collection minutes come from the datasets.
    The robot-only rows are ``main``'s runs."""
    task = scale.curve_task
    scale = for_task(scale, task)
    fewer = [_data(task, "robot", max(1, round(scale.robot_demos * 270 / 408)), scale)]  # the paper's 270/408
    runs = [
        _from_main(scale, f"{task}_baseline", label="baseline"),
        _from_main(scale, f"{task}_traj_robot", label="traj_expert"),
    ]
    for n in sorted(
        {max(1, round(scale.human_demos * frac)) for frac in (120 / 635, 240 / 635, 1.0)}
    ):  # paper: of 635
        human = [_data(task, "human", n, scale)]
        runs.append(_run(scale, f"sub_fewer_human_{n}", "traj_expert", "traj2action", task, fewer, human))
    return runs


def suite_fps(scale: SuiteScale) -> list[RunSpec]:
    """The grid of human vs robot trajectory sampling fps (the datasets record at 30 fps). The training
    default (human 30, robot 10: the paper's best) is ``main``'s run with human data."""
    from traj2action.train.config import DataConfig

    task = scale.curve_task
    scale = for_task(scale, task)
    default = (DataConfig.human_trajectory_fps, DataConfig.robot_trajectory_fps)
    robot = [_data(task, "robot", scale.robot_demos, scale)]
    human = [_data(task, "human", scale.human_demos, scale)]
    runs = []
    for hf in (30, 15, 10):
        for rf in (30, 10, 5):
            tags = (("human_fps", hf), ("robot_fps", rf))
            if (hf, rf) == default:
                runs.append(_from_main(scale, f"{task}_traj_human", label=f"h{hf}_r{rf}", tags=tags))
                continue
            runs.append(
                _run(
                    scale,
                    f"fps_h{hf}_r{rf}",
                    f"h{hf}_r{rf}",
                    "traj2action",
                    task,
                    robot,
                    human,
                    overrides=(f"data.human_trajectory_fps={hf}", f"data.robot_trajectory_fps={rf}"),
                    tags=tags,
                )
            )
    return runs


def blue_tray_configs() -> tuple[int, ...]:
    from traj2action.sim import eval_configs

    return tuple(k for k, c in enumerate(eval_configs("ptt")) if c.tray == "blue")


def suite_zero_shot(scale: SuiteScale) -> list[RunSpec]:
    """PTT with robot demos for the yellow tray only and human demos for both; scored on blue-tray prompts.
    Beside the paper's two rows, naive co-training on the same data (do human demos alone carry the blue
    tray, without a trajectory expert?) and the plan-executed study."""
    scale = for_task(scale, "ptt")
    robot = [_data("ptt", "robot", scale.robot_demos, scale, tray="yellow")]
    human = [_data("ptt", "human", scale.human_demos, scale)]
    blue = {"eval_configs": blue_tray_configs()[: scale.trials]}
    return [
        _run(scale, "zs_baseline", "baseline", "baseline", "ptt", robot, **blue),
        _run(scale, "zs_traj_human", "traj_expert_with_human", "traj2action", "ptt", robot, human, **blue),
        _run(scale, "zs_naive", "naive_cotrain", "naive_cotrain", "ptt", robot, human, **blue),
        _run(
            scale,
            "zs_traj_plan",
            "traj_expert_plan_executed",
            "traj2action",
            "ptt",
            robot,
            human,
            overrides=PLAN_EXECUTED_OVERRIDES,
            **blue,
        ),
    ]


FIDELITY_SEEDS = (0, 1, 2)
# Each departure from the method that config can still express, undone on its own (seed 0): the fixes'
# leave-one-out ablations. The two-clock setting and human rows without a scene are no longer expressible.
FIDELITY_ABLATIONS = {
    "ratio_mixing": ("data.mixing=ratio",),  # half of each batch human: fewer robot rows than the baseline
    "no_padding_loss": ("model.loss_on_padding=false",),
    "public_masks": (  # the public code's attention and random mask
        "model.robot_state_attends_trajectory_state=true",
        "model.action_attends_trajectory_state=true",
        "model.mask_per_batch=true",
    ),
    "no_prefix_drop": ("model.traj_to_action_mask_prob=0",),
}


# Human rows beside each step's full robot batch: half as many as robot rows (32 + 32 rows train at ~1.8 s a
# step on this CPU); every run with human data sees exactly the baseline's robot rows either way.
FIDELITY_HUMAN_ROWS = ("data.human_batch_size=16",)
FIDELITY_SCARCE_ROBOT = 15


def suite_fidelity(scale: SuiteScale) -> list[RunSpec]:
    """Does the trajectory expert help once the pipeline follows the method? PWB (the task learned at this
    scale), baseline / trajectory expert robot-only / + human data over ``FIDELITY_SEEDS`` on the same data,
    then the leave-one-out ablations of the fixes (issue 14)."""
    task = "pwb"
    robot = [_data(task, "robot", scale.robot_demos, scale)]
    human = [_data(task, "human", scale.human_demos, scale)]
    runs = []
    for seed in FIDELITY_SEEDS:
        kw = {"seed": seed, "tags": (("seed", seed),)}
        runs += [
            _run(scale, f"{task}_baseline_s{seed}", "baseline_pi0", "baseline", task, robot, **kw),
            _run(
                scale,
                f"{task}_traj_robot_s{seed}",
                "traj_expert_robot_only",
                "traj2action",
                task,
                robot,
                **kw,
            ),
            _run(
                scale,
                f"{task}_traj_human_s{seed}",
                "traj_expert_with_human",
                "traj2action",
                task,
                robot,
                human,
                overrides=FIDELITY_HUMAN_ROWS,
                **kw,
            ),
        ]
    # Scarce robot data beside the same human data (the paper's regime, where human demos are the cheap
    # part): half the robot demos, so the baseline is off its ceiling. Fixed before any run, not tuned.
    scarce = [_data(task, "robot", FIDELITY_SCARCE_ROBOT, scale)]
    for seed in FIDELITY_SEEDS:
        kw = {"seed": seed, "tags": (("seed", seed),)}
        runs += [
            _run(
                scale,
                f"{task}_r{FIDELITY_SCARCE_ROBOT}_baseline_s{seed}",
                "baseline_pi0_scarce",
                "baseline",
                task,
                scarce,
                **kw,
            ),
            _run(
                scale,
                f"{task}_r{FIDELITY_SCARCE_ROBOT}_traj_human_s{seed}",
                "traj_expert_with_human_scarce",
                "traj2action",
                task,
                scarce,
                human,
                overrides=FIDELITY_HUMAN_ROWS,
                **kw,
            ),
        ]
    # A study beyond the paper: the plan runs ahead of the actions in flow time (ModelConfig), to test
    # whether shared time is why the action expert ignores the plan's content (docs/results.md).
    runs.append(
        _run(
            scale,
            f"{task}_traj_human_lead05",
            "study_trajectory_time_lead_0.5",
            "traj2action",
            task,
            robot,
            human,
            overrides=(*FIDELITY_HUMAN_ROWS, "model.trajectory_time_lead=0.5"),
            seed=0,
            tags=(("seed", 0),),
        )
    )
    for name, overrides in FIDELITY_ABLATIONS.items():
        extra = () if name == "ratio_mixing" else FIDELITY_HUMAN_ROWS
        runs.append(
            _run(
                scale,
                f"{task}_traj_human_{name}",
                f"ablation_{name}",
                "traj2action",
                task,
                robot,
                human,
                overrides=(*extra, *overrides),
                seed=0,
                tags=(("seed", 0),),
            )
        )
    return runs


# The plan's studies beside main's image rows: the action side blind to the prefix (every scene fact reaches
# the actions through the trajectory tokens, ModelConfig.action_attends_prefix), with and without human data,
# and the plan-blind control's pair without the training-time prefix drop (whose rows in the control see
# neither the prefix nor the plan); and the plan ahead in flow time (the demo's setting, PLAN_AHEAD_ENDPOINT),
# under which the action expert reads a plan cleaner than its own noisy chunk where at the paper's shared
# time the two are equally noisy, executed by the action expert rather than by plan_positions; and that
# setting with its human rows drawn past the lead, so none of them has a clean plan and trains nothing; and
# the plan ahead trained twice as long, or with pi0's image augmentation, since its plan is 2-3 cm off and
# mostly by a rigid offset (where it goes), 1.5 cm on its training frames and 2.4 on held-out ones.
PREFIX_BLIND_OVERRIDES = ("model.action_attends_prefix=false",)
NO_PREFIX_DROP_OVERRIDES = ("model.traj_to_action_mask_prob=0",)
# pi0's training-time image augmentation (traj2action.train.augment), which the sim presets leave off.
PI0_AUGMENT_OVERRIDES = ("augment.enabled=true",)


def suite_plan(scale: SuiteScale) -> list[RunSpec]:
    """Which route of the trajectory expert reaches the actions (PWB from images, where a plan could carry
    what the observation lacks): main's image baseline, naive co-training, the paper's setting and its
    plan-blind control (shared, trained once), then the studies above. Read the paper's setting against
    the control (what the plan adds), each prefix-blind run against the other (what human data add
    when the scene reaches the actions only through the trajectory expert), and the plan ahead against it
    without human demos (what human data add to the plan)."""
    image = {s.name: s for s in _image_runs(scale)}  # main's image rows, built once
    shared = ("pwb_img_baseline", "pwb_img_naive", "pwb_img_traj_human", "pwb_img_traj_blind")
    main = [dataclasses.replace(image[n], shared_with="main") for n in shared]
    paper = image["pwb_img_traj_human"]
    studies = [
        ("pwb_img_traj_prefix_blind", "traj_expert_prefix_blind", paper.human, PREFIX_BLIND_OVERRIDES),
        (
            "pwb_img_traj_robot_prefix_blind",
            "traj_expert_robot_only_prefix_blind",
            (),
            PREFIX_BLIND_OVERRIDES,
        ),
        (
            "pwb_img_traj_human_nodrop",
            "traj_expert_with_human_no_prefix_drop",
            paper.human,
            NO_PREFIX_DROP_OVERRIDES,
        ),
        (
            "pwb_img_traj_blind_nodrop",
            "traj_expert_plan_blind_no_prefix_drop",
            paper.human,
            (*PLAN_BLIND_OVERRIDES, *NO_PREFIX_DROP_OVERRIDES),
        ),
        ("pwb_img_traj_ahead", "traj_expert_with_human_plan_ahead", paper.human, PLAN_AHEAD_ENDPOINT),
        (
            "pwb_img_traj_ahead_past_lead",
            "traj_expert_with_human_plan_ahead_plan_rows_past_lead",
            paper.human,
            (*PLAN_AHEAD_ENDPOINT, "model.plan_rows_past_lead=true"),
        ),
    ]
    rows = main + [
        dataclasses.replace(
            paper, name=n, label=lab, human=tuple(h), overrides=(*paper.overrides, *o), tags=()
        )
        for n, lab, h, o in studies
    ]
    ahead = next(r for r in rows if r.name == "pwb_img_traj_ahead")
    # The plan ahead without human demos, on two threads: whether human data make the plan more accurate.
    robot_only = dataclasses.replace(
        ahead,
        name="pwb_img_traj_ahead_robot",
        label="traj_expert_robot_only_plan_ahead",
        human=(),
        overrides=_alone(ahead.overrides),
    )
    longer = [
        _twice_as_long(image["pwb_img_baseline"], "pwb_img_baseline_3k"),
        _twice_as_long(ahead, "pwb_img_traj_ahead_3k"),
    ]
    augmented = [
        _augmented(ahead, "pwb_img_traj_ahead_aug"),
        _augmented(image["pwb_img_baseline"], "pwb_img_baseline_aug"),
    ]
    # From a vision tower pretrained on other simulated frames, the stand-in for pi0's pretrained backbone:
    # the baseline, the plan ahead, and the plan ahead without human demos, on one thread each as main's.
    tower = _vision(scale)
    pretrained = [
        dataclasses.replace(
            r, name=f"{r.name}_pv", label=f"{r.label}_pretrained_vision", overrides=o, vision=tower
        )
        for r, o in (
            (image["pwb_img_baseline"], image["pwb_img_baseline"].overrides),
            (ahead, ahead.overrides),
            (robot_only, ahead.overrides),
        )
    ]
    # ... and with that tower frozen, as pi0 freezes SigLIP: the setting chosen on validation (baseline 52
    # against 38 fine-tuned, the plan ahead 34 against 32; docs/results.md, twenty-eighth session). The pair
    # over more seeds; beside it, from the same frozen tower, the plan ahead without human demos (what human
    # data add) and naive co-training (the paper's other comparison).
    naive = image["pwb_img_naive"]
    naive_pv = dataclasses.replace(
        naive, name=f"{naive.name}_pv", label=f"{naive.label}_pretrained_vision", vision=tower
    )
    frozen = [
        dataclasses.replace(
            r,
            name=f"{r.name}f",
            label=f"{r.label}_frozen",
            overrides=(*r.overrides, "model.freeze_vision=true"),
            seeds=seeds,
        )
        for r, seeds in (
            (pretrained[0], scale.pair_seeds),
            (pretrained[1], scale.pair_seeds),
            (pretrained[2], ()),
            (naive_pv, ()),
        )
    ]
    # The frozen plan ahead's own checkpoints, each plan sampled from zero noise (the inference-only
    # model.trajectory_noise_scale=0): chosen on validation (+6.0 over the sampled plan, seeds 0-4), not
    # confirmed on evaluation (-2.4; docs/results.md, twenty-ninth session), so not the default.
    zero_noise = dataclasses.replace(
        frozen[1],
        name=f"{frozen[1].name}_ns0",
        label=f"{frozen[1].label}_plan_from_zero_noise",
        eval_settings=(("plan_noise_scale", 0.0),),
        trained_as=frozen[1].name,
    )
    # The frozen plan ahead with each chunk step's offset normalised by its own statistics
    # (model.trajectory_frame=endpoint_step): the first points, the ones executed, no longer a tenth of the
    # noise the flow starts from.
    per_step = dataclasses.replace(
        frozen[1],
        name=f"{frozen[1].name}_step",
        label=f"{frozen[1].label}_per_step_offsets",
        overrides=tuple(
            "model.trajectory_frame=endpoint_step" if o.startswith("model.trajectory_frame=") else o
            for o in frozen[1].overrides
        ),
        seeds=(),
    )
    return [*rows, robot_only, *longer, *augmented, *pretrained, *frozen, zero_noise, per_step]


def _vision(scale: SuiteScale) -> VisionSpec:
    """The plan suite's pretrained tower: PWB robot and human frames from seeds 20 and 21 (training sets use
    0 and 1, held-out sets 7 and 9), so the tower never sees a training or evaluation layout."""
    data = tuple(
        dataclasses.replace(_data("pwb", who, scale.vision_demos, scale), seed=seed)
        for who, seed in (("robot", 20), ("human", 21))
    )
    return VisionSpec(data=data, steps=scale.vision_steps)


def _twice_as_long(spec: RunSpec, name: str) -> RunSpec:
    """``spec`` trained twice the steps, its learning-rate decay stretched to match, on two threads."""
    steps = 2 * spec.steps
    return dataclasses.replace(
        spec,
        name=name,
        label=f"{spec.label}_{steps}_steps",
        steps=steps,
        overrides=_alone(spec.overrides, {"schedule.decay_steps": str(steps)}),
    )


def _augmented(spec: RunSpec, name: str) -> RunSpec:
    """``spec`` trained with pi0's image augmentation (crop, rotation, colour jitter), on two threads."""
    return dataclasses.replace(
        spec,
        name=name,
        label=f"{spec.label}_augmented",
        overrides=(*_alone(spec.overrides), *PI0_AUGMENT_OVERRIDES),
    )


def _alone(overrides: tuple[str, ...], values: dict[str, str] | None = None) -> tuple[str, ...]:
    """``overrides`` of a plan study trained alone on the CPU: on two threads (each row's own setting: a
    two-thread run is not a one-thread one resumed), and the fields in ``values`` set where present."""
    values = {"torch_threads": "2", **(values or {})}
    return tuple(f"{k}={values[k]}" if (k := o.split("=", 1)[0]) in values else o for o in overrides)


# Robot demos per task whose robot-only baselines ``select`` compares (issue 15: each task's baseline must
# land between about 15% and 70%, chosen on validation configurations before any other variant is trained;
# 5 and 10 are the scarce end, the paper's regime of few robot demos beside many human ones).
SELECT_ROBOT_DEMOS = (5, 10, 15, 30)


def suite_select(scale: SuiteScale) -> list[RunSpec]:
    """Scale selection: the robot-only baseline of every task at each of ``SELECT_ROBOT_DEMOS``, scored on
    the validation configurations (never the evaluation ones), so the scale of ``main`` is chosen from the
    baseline alone. The row at a task's own scale (its demos and steps) is ``main``'s baseline, trained
    once."""
    runs = []
    for task in TASKS:
        own = for_task(scale, task)
        rows = []
        for n in sorted({*SELECT_ROBOT_DEMOS, scale.robot_demos}):
            if n == own.robot_demos and own.steps == scale.steps:
                continue  # main's own baseline, added below: trained once
            rows.append(
                _run(
                    scale,
                    f"{task}_r{n}_baseline",
                    f"baseline_robot_{n}",
                    "baseline",
                    task,
                    [_data(task, "robot", n, scale)],
                    eval_split="val",
                )
            )
        rows.append(
            _run(
                own,
                f"{task}_baseline",
                f"baseline_robot_{own.robot_demos}",
                "baseline",
                task,
                [_data(task, "robot", own.robot_demos, own)],
                eval_split="val",
                shared_with="main",
            )
        )
        runs += sorted(rows, key=lambda r: r.robot[0].episodes)
    # PWB from images: main's image baseline, scored on validation before its other image rows are read.
    return [*runs, dataclasses.replace(_image_runs(scale)[0], eval_split="val", shared_with="main")]


def suite_plan_val(scale: SuiteScale) -> list[RunSpec]:
    """The plan suite's runs scored on the validation configurations, where its settings are chosen and
    an evaluation-split effect is confirmed or not: the same checkpoints (trained once, in the plan suite's
    folder or main's), a second evaluation each."""
    return [
        dataclasses.replace(r, eval_split="val", shared_with=r.shared_with or "plan")
        for r in suite_plan(scale)
    ]


SUITES: dict[str, Callable[[SuiteScale], list[RunSpec]]] = {
    "select": suite_select,
    "fidelity": suite_fidelity,
    "main": suite_main,
    "scaling": suite_scaling,
    "substitution": suite_substitution,
    "fps": suite_fps,
    "zero-shot": suite_zero_shot,
    "plan": suite_plan,
    "plan-val": suite_plan_val,
}


# Suites trained once per ``SuiteScale.seeds``; ``select`` chooses the scale from one seed and ``fidelity``
# names its own seeds.
SEEDED_SUITES = ("main", "scaling", "substitution", "zero-shot", "plan", "plan-val")


def over_seeds(runs: list[RunSpec], seeds: tuple[int, ...]) -> list[RunSpec]:
    """Every run once per training seed (``seeds``, or the run's own ``RunSpec.seeds``), seed by seed (a
    suite's first seed completes before the next starts). Seed 0 keeps the run's name; a run shared with
    another suite gets the same seeded name there. The seeded runs carry no ``seeds`` of their own, so a
    run's spec is the same whichever seeds its suite trains."""
    return [
        dataclasses.replace(r, seeds=())
        if seed == 0
        else dataclasses.replace(
            r,
            name=f"{r.name}_s{seed}",
            seed=seed,
            seeds=(),
            trained_as=r.trained_as and f"{r.trained_as}_s{seed}",
        )
        for seed in sorted({*seeds, *(s for r in runs for s in r.seeds)})
        for r in runs
        if seed in (r.seeds or seeds)
    ]


def suite_runs(name: str, scale: str) -> list[RunSpec]:
    if name not in SUITES:
        raise ValueError(f"unknown experiment {name!r}; experiments: {', '.join(SUITES)}")
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; scales: {', '.join(SCALES)}")
    runs = SUITES[name](SCALES[scale])
    return over_seeds(runs, SCALES[scale].seeds) if name in SEEDED_SUITES else runs
