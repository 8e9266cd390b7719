"""Collect → train → evaluate, each step skipped when its result already exists.

The demo and the experiment suites are lists of these steps; rerunning one after an interruption picks up
where it stopped: finished datasets, trainings (a killed training resumes from its checkpoint) and
evaluations are reused, and every run records its command, seed, data sizes and wall time.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from traj2action.config import frozen, to_dict
from traj2action.errors import RunError
from traj2action.files import locked

DONE = "collected.json"
LOCKS = ".locks"  # under a data or runs root: one folder a dataset or run, locked while it is made


@frozen
class Scale:
    """How big a collect -> train -> evaluate run is: demos per embodiment, training preset and steps, trials."""

    robot_demos: int
    human_demos: int
    preset: str
    steps: int
    trials: int
    image_size: int
    overrides: tuple[str, ...] = ()


@frozen
class DataSpec:
    """A simulated demonstration set: who, which task, how many episodes, from which seed."""

    task: str
    embodiment: str  # "robot" or "human"
    episodes: int
    seed: int = 0
    image_size: int = 96
    tray: str | None = None  # PTT only: restrict the target tray (the zero-shot experiment)
    push: float = 0.0  # m: recovery demonstrations, each from the end of a nudge (traj2action.sim.collection)
    reach: str = "hover"  # human only: how the hand reaches for an object (traj2action.sim.experts)
    after_success: float = (
        0.0  # s recorded past each demo's first successful frame (traj2action.sim.collection)
    )

    @property
    def name(self) -> str:
        tray = f"_{self.tray}" if self.tray else ""
        push = f"_push{round(self.push * 1000)}mm" if self.push else ""
        reach = f"_{self.reach}" if self.reach != "hover" else ""
        after = f"_after{self.after_success:g}s" if self.after_success else ""
        return (
            f"{self.task}_{self.embodiment}{tray}{push}{reach}{after}_{self.episodes}ep_s{self.seed}_"
            f"{self.image_size}px"
        )


@frozen
class VisionSpec:
    """A vision tower pretrained on simulated frames (``traj2action pretrain-vision``) that runs start from:
    the datasets whose frames it regresses body positions on, and how long."""

    data: tuple[DataSpec, ...]
    steps: int = 3000
    seed: int = 0

    @property
    def name(self) -> str:
        return "vision_" + "+".join(d.name for d in self.data) + f"_{self.steps}steps_s{self.seed}"


def ensure_vision(
    vision_root: Path, data_root: Path, spec: VisionSpec, preset: str, progress: bool = True
) -> Path:
    """The pretrained tower of ``spec`` for ``preset``'s model under ``vision_root``, pretrained unless a
    finished one is there (its folder appears only when complete)."""
    from traj2action.train.config import TRAIN_PRESETS
    from traj2action.train.vision import CONFIG, VisionPretrainConfig, pretrain_vision

    data = [ensure_dataset(data_root, d, progress) for d in spec.data]
    out = Path(vision_root) / f"{preset}_{spec.name}"
    with locked(Path(vision_root) / LOCKS / out.name):
        if (out / CONFIG).is_file():
            return out
        partial = out.with_name(out.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        cfg = VisionPretrainConfig(steps=spec.steps, seed=spec.seed)
        pretrain_vision(TRAIN_PRESETS[preset].model, cfg, data, partial, progress=progress)
        partial.rename(out)
    return out


# Studies beyond the paper, chosen on PWB's validation configurations (docs/results.md, thirteenth session):
# the plan runs ahead of the actions in flow time and lives in the environment state's endpoint frame.
PLAN_AHEAD_ENDPOINT = ("model.trajectory_time_lead=0.5", "model.trajectory_frame=endpoint")
# ... and the policy moves along its own plan's points (model.plan_positions, inference only): the setting
# in which the trajectory expert beats naive co-training at PWB's scarce-robot scale.
PLAN_EXECUTED_OVERRIDES = (*PLAN_AHEAD_ENDPOINT, "model.plan_positions=true")


@frozen
class RunSpec:
    """One training run and its evaluation."""

    name: str
    preset: str
    variant: str
    robot: tuple[DataSpec, ...]
    human: tuple[DataSpec, ...] = ()
    label: str = ""  # the paper's row this run reproduces (experiments)
    tags: tuple[tuple[str, object], ...] = ()  # extra table columns, e.g. (("human_fps", 30),)
    eval_task: str = "pwb"
    eval_configs: tuple[int, ...] | None = None  # explicit fixed configurations (default: the first trials)
    # "val" scores on the held-out validation configurations, where scales and settings are chosen; the
    # reported tables use "eval", the 50 fixed evaluation configurations.
    eval_split: str = "eval"
    steps: int | None = None
    seed: int = 0
    overrides: tuple[str, ...] = ()
    trials: int = 50
    # The experiment that owns this run when several share it (e.g. scaling's 0-human point is main's
    # robot-only run): it is trained and evaluated once, in that experiment's runs folder.
    shared_with: str = ""
    # A pretrained vision tower the run starts from (``init_vision``); None: from scratch.
    vision: VisionSpec | None = None
    # The training seeds of a run a suite's conclusion rests on, where the scale's are too few to settle it
    # (``suites.over_seeds``); (): the scale's seeds.
    seeds: tuple[int, ...] = ()
    # Inference-only settings (``EvalConfig`` fields, e.g. ``(("plan_noise_scale", 0.0),)``) this row scores
    # the checkpoint of run ``trained_as`` under: a setting chosen after training is a row of its own,
    # reproduced by its suite like any other, without training the same run twice.
    eval_settings: tuple[tuple[str, object], ...] = ()
    trained_as: str = ""  # the run (of the same runs folder) whose checkpoint this row scores; "": its own


def ensure_dataset(data_root: Path, spec: DataSpec, progress: bool = True) -> Path:
    """The dataset of ``spec`` under ``data_root``, collected unless a finished copy is there."""
    from traj2action.sim.collection import collect, sim_version

    out = Path(data_root) / spec.name
    done = out / DONE
    # Parts of a suite run side by side share datasets: one collects, the others wait and reuse it (unlocked,
    # a second part would take the first's half-written copy for an interrupted one and delete it).
    with locked(Path(data_root) / LOCKS / spec.name):
        made = json.loads(done.read_text()).get("sim_version") if done.is_file() else None
        if made == sim_version([spec.embodiment]):
            return out
        if out.exists():  # an interrupted collection, or one by an older simulation: start it again
            shutil.rmtree(out)
        t0 = time.monotonic()
        collect(
            spec.task,
            spec.embodiment,
            spec.episodes,
            out,
            seed=spec.seed,
            image_size=spec.image_size,
            tray=spec.tray,
            push=spec.push,
            reach=spec.reach,
            after_success=spec.after_success,
            progress=progress,
        )
        mark_collected(out, spec, time.monotonic() - t0)
    return out


def mark_collected(out: Path, spec: DataSpec, wall_s: float) -> None:
    """Record ``out`` as the finished dataset of ``spec`` under this simulation (``ensure_dataset`` reuses it
    from then on; tests mark generated datasets the same way)."""
    from traj2action.sim.collection import sim_version

    done = {**to_dict(spec), "sim_version": sim_version([spec.embodiment]), "wall_s": wall_s}
    (Path(out) / DONE).write_text(json.dumps(done, indent=2) + "\n")


def train_command(spec: RunSpec, robot: Sequence[Path], human: Sequence[Path], out: Path) -> list[str]:
    """The ``traj2action train`` command line equivalent to the run (recorded, and shown to the user)."""
    cmd = ["traj2action", "train", "--preset", spec.preset, "--variant", spec.variant, "--out", str(out)]
    for p in robot:
        cmd += ["--robot", str(p)]
    for p in human:
        cmd += ["--human", str(p)]
    if spec.steps is not None:
        cmd += ["--steps", str(spec.steps)]
    cmd += ["--seed", str(spec.seed), *spec.overrides]
    return cmd


def ensure_trained(runs_root: Path, data_root: Path, spec: RunSpec, progress: bool = True) -> Path:
    """Train the run (or resume it, or skip it if finished); returns its run directory."""
    robot = [ensure_dataset(data_root, d, progress) for d in spec.robot]
    human = [ensure_dataset(data_root, d, progress) for d in spec.human]
    if spec.vision is not None:
        tower = ensure_vision(
            Path(data_root).parent / "vision", data_root, spec.vision, spec.preset, progress
        )
        spec = dataclasses.replace(spec, overrides=(*spec.overrides, f"init_vision={tower}"))
    name = spec.trained_as or spec.name
    out = Path(runs_root) / name
    with locked(Path(runs_root) / LOCKS / name):  # a run two suites (or rows) share trains once
        return _train_unless_finished(spec, robot, human, out, progress)


def _train_unless_finished(
    spec: RunSpec, robot: list[Path], human: list[Path], out: Path, progress: bool
) -> Path:
    import shlex

    from traj2action.train.data import build_training_data, training_config
    from traj2action.train.trainer import train

    info = out / "run.json"
    cmd = train_command(spec, robot, human, out)
    marker = out / "sim_version.json"  # the simulation that made the run's data (datasets are recollected
    # in place when it changes, so the command alone cannot tell)
    version = run_sim_version(spec)
    if info.is_file():
        saved = json.loads(info.read_text())
        if saved.get("command") != shlex.join(cmd):
            raise RunError(
                f"{out} holds a run of another command ({saved.get('command')!r}, now {shlex.join(cmd)!r}); "
                "move it away or pass another --out"
            )
        if saved.get("status") == "finished":
            made_by = json.loads(marker.read_text())["sim_version"] if marker.is_file() else None
            if made_by != version:
                raise RunError(
                    f"{out} was trained on data of simulation version {made_by} (now {version}); "
                    "move it away or pass another --out"
                )
            return out
    cfg = training_config(spec.preset, robot, spec.variant, spec.overrides, spec.steps, spec.seed)
    data = build_training_data(cfg, robot, human)
    train(cfg, out, data, command=shlex.join(cmd), progress=progress)
    marker.write_text(json.dumps({"sim_version": version}) + "\n")
    return out


def run_sim_version(spec: RunSpec) -> int | str:
    """The simulation version of the data ``spec`` trains on (``sim.collection.sim_version``)."""
    from traj2action.sim.collection import sim_version

    return sim_version(d.embodiment for d in (*spec.robot, *spec.human))


def ensure_evaluated(
    run_dir: Path, spec: RunSpec, progress: bool = True, **eval_fields: Any
) -> dict[str, Any]:
    """Evaluate the run's final checkpoint on ``spec.eval_task`` (skipped if the same evaluation exists)."""
    from traj2action.eval.evaluate import EvalConfig, evaluate_checkpoint

    if spec.eval_configs is not None:
        eval_fields = {**eval_fields, "configs": tuple(spec.eval_configs)}
    settings = dict(spec.eval_settings)
    cfg = EvalConfig(trials=spec.trials, split=spec.eval_split, **settings, **eval_fields)
    suffix = "" if spec.eval_split == "eval" else f"_{spec.eval_split}"
    out = Path(run_dir) / f"eval_{spec.eval_task}{suffix}{settings_suffix(settings)}"
    report_path = out / "report.json"
    if report_path.is_file():
        report = json.loads(report_path.read_text())
        # Fields left to evaluate_checkpoint (None) match what it filled in.
        filled = ("max_steps", "control_hz", "plan_positions", "plan_noise_scale")
        wanted = {k: v for k, v in dataclasses.asdict(cfg).items() if not (k in filled and v is None)}
        saved = report.get("config", {})
        if all(_same(saved.get(k), v) for k, v in wanted.items()):
            return report
    return evaluate_checkpoint(run_dir, spec.eval_task, out, cfg, progress=progress)


def settings_suffix(settings: dict[str, Any]) -> str:
    """The evaluation folder's suffix for inference-only settings: ``_plan_positions`` for a flag set,
    ``_plan_noise_scale0`` for a value (so each setting of one checkpoint has a folder of its own)."""
    return "".join(
        f"_{k}" if v is True else f"_{k}{v:g}" if isinstance(v, float) else f"_{k}{v}"
        for k, v in settings.items()
    )


def _same(a: Any, b: Any) -> bool:
    """JSON round-trips turn tuples into lists."""
    return list(a) == list(b) if isinstance(a, list | tuple) and isinstance(b, list | tuple) else a == b


def result_row(run_dir: Path, spec: RunSpec, report: dict[str, Any]) -> dict[str, Any]:
    """One line of a results table: what was trained on what, for how long, and how well it did."""
    info = json.loads((Path(run_dir) / "run.json").read_text())
    data = info.get("data", {})
    s = report["summary"]
    return {
        "run": spec.name,
        "label": spec.label,
        "variant": spec.variant,
        **dict(spec.tags),
        "task": spec.eval_task,
        "split": spec.eval_split,
        **(
            {"eval_settings": " ".join(f"{k}={v}" for k, v in spec.eval_settings)}
            if spec.eval_settings
            else {}
        ),
        "robot_demos": data.get("robot_episodes"),
        "human_demos": data.get("human_episodes"),
        "steps": info.get("step"),
        "seed": info.get("seed"),
        "precision": info.get("mixed_precision"),  # as resolved on the machine that trained it ("no": fp32)
        "train_min": round(info.get("wall_s", 0.0) / 60, 2),
        "eval_min": round(report.get("wall_s", 0.0) / 60, 2),
        "metric": s["metric"],
        "score": s["score"],
        "ci95": s["score_ci95"],
        "trials": s["trials"],
        # per trial: success, or waypoints reached (task progress); pooled over seeds by the runner
        "per_trial": [
            (r.get("waypoints") or 0) if s["metric"] == "task_progress" else bool(r["success"])
            for r in report.get("trials", [])
        ],
        "command": info.get("command"),
        "spec": dataclasses.asdict(spec),
    }
