"""The end-to-end demo (``make demo``): collect PWB demonstrations of the simulated robot and human hand,
train a ``baseline`` (pi0, robot data only) and a ``traj2action`` policy (+ trajectory expert + human
data), evaluate both on the fixed PWB configurations, and the ``traj2action`` checkpoint once more
executing its own plan's positions (``model.plan_positions``); print a table and write plots.

Scales: ``default`` is the benchmark's scarce-robot PWB setting (5 robot and 120 human demos, 1,500 steps,
50 trials; docs/results.md) and takes about 30 minutes on this project's 2-core CPU, the two variants
training side by side (state-based policies; docs/training.md); ``tiny`` is a smoke test of every step in
about a minute.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

from traj2action.config import frozen

from .pipeline import (
    PLAN_AHEAD_ENDPOINT,
    DataSpec,
    RunSpec,
    Scale,
    ensure_dataset,
    ensure_evaluated,
    ensure_trained,
    result_row,
)


@frozen
class DemoScale(Scale):
    max_steps: int | None = None  # per trial; None: the task's time limit
    traj_overrides: tuple[str, ...] = ()  # the traj2action run's own settings, after ``overrides``


SCALES = {
    "default": DemoScale(
        # PWB at the benchmark's scale (main's PWB runs and data seeds), where the baseline is off its
        # ceiling: chosen on the validation split (docs/results.md, thirteenth session).
        robot_demos=5,
        human_demos=120,
        preset="sim-state",
        steps=1500,
        trials=50,
        image_size=96,
        # One torch thread: on this shared 2-core machine it trains >10x faster than two (docs/training.md).
        overrides=("save_every=500", "schedule.decay_steps=1500", "torch_threads=1", "compile=true"),
        # Plan ahead in flow time (validation 46 vs 36) and in the endpoint frame (executed plan 86 vs 78).
        traj_overrides=PLAN_AHEAD_ENDPOINT,
    ),
    "tiny": DemoScale(
        robot_demos=2,
        human_demos=2,
        preset="tiny",
        steps=2,
        trials=2,
        image_size=32,
        overrides=("save_every=2",),
        max_steps=20,
    ),
}
TASK = "pwb"


def demo_runs(scale: DemoScale, seed: int = 0) -> list[RunSpec]:
    robot = (
        DataSpec(
            task=TASK, embodiment="robot", episodes=scale.robot_demos, seed=seed, image_size=scale.image_size
        ),
    )
    human = (
        DataSpec(
            task=TASK,
            embodiment="human",
            episodes=scale.human_demos,
            seed=seed + 1,
            image_size=scale.image_size,
        ),
    )
    common = dict(
        preset=scale.preset,
        robot=robot,
        eval_task=TASK,
        steps=scale.steps,
        seed=seed,
        overrides=scale.overrides,
        trials=scale.trials,
    )
    traj = {**common, "overrides": (*scale.overrides, *scale.traj_overrides)}
    return [
        RunSpec(name="baseline", variant="baseline", **common),
        RunSpec(name="traj2action", variant="traj2action", human=human, **traj),
    ]


PLAN_EXECUTED = "traj2action, plan executed"  # the traj2action checkpoint with model.plan_positions


def format_table(rows: list[dict[str, Any]]) -> str:
    head = f"{'variant':<27} {'robot':>5} {'human':>5} {'steps':>5} {'train min':>9} {'score':>7}  95% CI"
    lines = [head, "-" * len(head)]
    footer = (
        f"One training seed and {rows[0]['trials']} trials per row, so this table shows the pipeline and the "
        "effect at one seed: PWB success moves 10-30 points between seeds. 'traj2action' acts with its action "
        "expert (the paper's method; its plan ahead in flow time and in the endpoint frame); 'plan executed' "
        "is the same checkpoint moving along its own plan's points (model.plan_positions, a departure from "
        "the paper): an action expert trained on 5 robot demos does not follow a plan, not even the "
        "operator's own. At seed 0 on these settings: baseline 46%, traj2action 40%, plan executed "
        "84%, naive co-training 82% (docs/results.md, fifteenth session)."
    )
    for r in rows:
        lo, hi = r["ci95"]
        lines.append(
            f"{r['variant']:<27} {r['robot_demos']:>5} {r['human_demos']:>5} {r['steps']:>5} "
            f"{r['train_min']:>9.1f} {100 * r['score']:>6.1f}%  [{100 * lo:.0f}, {100 * hi:.0f}]"
        )
    return "\n".join([*lines, "", textwrap.fill(footer, 110)])


def plot_demo(path: Path, rows: list[dict[str, Any]], run_dirs: list[Path]) -> None:
    """Training losses of both runs, and the success rates with their 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from traj2action.train.trainer import read_metrics

    fig, (ax_loss, ax_score) = plt.subplots(1, 2, figsize=(11, 3.8))
    trained = {r["run"]: run for r, run in zip(rows, run_dirs, strict=True)}  # one curve a training run
    for row in rows:
        if row["variant"] == PLAN_EXECUTED:
            continue
        m = read_metrics(trained[row["run"]])
        if m:
            ax_loss.plot(
                [x["step"] for x in m], [x["action_loss"] for x in m], label=f"{row['variant']} action"
            )
            if any(x["trajectory_loss"] for x in m):
                ax_loss.plot(
                    [x["step"] for x in m],
                    [x["trajectory_loss"] for x in m],
                    "--",
                    label=f"{row['variant']} traj",
                )
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("flow-matching loss")
    ax_loss.set_yscale("log")
    ax_loss.legend(fontsize=8)
    ax_loss.set_title("training")
    names = [r["variant"] for r in rows]
    scores = [100 * r["score"] for r in rows]
    err = [
        [100 * (r["score"] - r["ci95"][0]) for r in rows],
        [100 * (r["ci95"][1] - r["score"]) for r in rows],
    ]
    ax_score.bar(names, scores, yerr=err, capsize=6, color=["#999999", "#2a7ab9", "#e08a2c"][: len(rows)])
    ax_score.tick_params(axis="x", labelsize=8)
    ax_score.set_ylim(0, 100)
    ax_score.set_ylabel(f"{TASK.upper()} success (%)")
    ax_score.set_title(f"evaluation ({rows[0]['trials']} trials, 95% Wilson CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _train_and_evaluate(spec: RunSpec, out: Path, scale: DemoScale, progress: bool) -> list[tuple[dict, str]]:
    """One variant: train (or reuse) and evaluate; its results rows and run folder (a trajectory-expert run
    twice: as trained, and executing its plan's positions). A demo job (its thread budget is the run's own
    ``torch_threads`` override)."""
    run = ensure_trained(out / "runs", out / "data", spec, progress=progress)
    print(f"[demo] {spec.name}: trained; evaluating on {spec.trials} {TASK.upper()} trials", file=sys.stderr)
    eval_fields = {"max_steps": scale.max_steps} if scale.max_steps else {}
    rows = [(result_row(run, spec, ensure_evaluated(run, spec, progress=progress, **eval_fields)), str(run))]
    if spec.variant == "traj2action":
        executed = dataclasses.replace(spec, eval_settings=(("plan_positions", True),))
        report = ensure_evaluated(run, executed, progress=progress, **eval_fields)
        rows.append(({**result_row(run, spec, report), "variant": PLAN_EXECUTED}, str(run)))
    return rows


def run_demo(
    out: Path, scale_name: str = "default", seed: int = 0, progress: bool = True, jobs: int | None = None
) -> dict[str, Any]:
    """Collect the datasets, then train and evaluate both variants, each in its own process on its own core
    where the machine has two (``jobs``: processes; default one a variant, at most the CPU count): the two
    trainings are independent, and one torch thread a run is the fast setting on a small CPU
    (docs/training.md). The longer run (``traj2action``) shows its progress bars."""
    import os
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    if scale_name not in SCALES:
        raise ValueError(f"unknown demo scale {scale_name!r}; scales: {', '.join(SCALES)}")
    scale = SCALES[scale_name]
    out = Path(out)
    t0 = time.monotonic()
    specs = demo_runs(scale, seed)
    for d in dict.fromkeys(d for s in specs for d in (*s.robot, *s.human)):
        print(f"[demo] collect (if needed) {d.name}", file=sys.stderr)
        ensure_dataset(out / "data", d, progress)
    jobs = jobs or min(len(specs), os.cpu_count() or 1)
    print(f"[demo] train and evaluate {', '.join(s.name for s in specs)} ({jobs} at a time)", file=sys.stderr)
    shown = specs[-1].name  # one progress bar at a time on the terminal
    if jobs == 1:
        done = [row for s in specs for row in _train_and_evaluate(s, out, scale, progress)]
    else:
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            futures = [
                pool.submit(_train_and_evaluate, s, out, scale, progress and s.name == shown) for s in specs
            ]
            done = [row for f in futures for row in f.result()]
    rows = [row for row, _ in done]
    run_dirs = [Path(run) for _, run in done]
    plot_demo(out / "demo.png", rows, run_dirs)
    result = {"scale": scale_name, "task": TASK, "rows": rows, "wall_s": time.monotonic() - t0}
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
