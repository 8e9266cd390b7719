"""Run an experiment suite: every run's collect → train → evaluate (finished steps are skipped), then a
table, a plot, ``results.json``, and the suite's section of ``docs/results.md`` beside the paper's figures.

Beside the section, ``docs/results/<suite>.json`` records every row the tables were made from. A suite too
long for one sitting or one machine is run in parts (``--only``): each part's rows join the record's, a
recorded row counting while its run's spec and simulation version are still the suite's, so the tables
always show every finished run and never a stale one.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

from traj2action.errors import RunError
from traj2action.files import locked, read_json_object, write_json_atomic
from traj2action.parallel import EngineConfig, run_jobs

from .pipeline import (
    DataSpec,
    RunSpec,
    ensure_dataset,
    ensure_evaluated,
    ensure_trained,
    result_row,
    run_sim_version,
)
from .suites import SCALES, suite_runs

# The paper's reported figures (real-robot results and settings), shipped with the package so that a
# clone or an installed wheel has them.
PAPER_REFERENCE = Path(__file__).with_name("paper_reference.json")


def load_paper_reference() -> dict[str, Any]:
    return json.loads(PAPER_REFERENCE.read_text())


def paper_figure(suite: str, row: dict[str, Any], paper: dict[str, Any]) -> float | None:
    """The paper's number (percent) for the row a run reproduces, where the paper reports one."""
    task = row["task"].upper()
    if suite == "main":
        return paper.get("main_results_percent", {}).get(row["label"], {}).get(task)
    if suite == "zero-shot" and row["label"] == "traj_expert_with_human":
        return paper.get("zero_shot_blue_tray", {}).get("success")
    if suite == "fps" and (row.get("human_fps"), row.get("robot_fps")) == (30, 10):
        return paper.get("trajectory_fps_best", {}).get(f"{task}_success")
    if suite == "scaling" and row.get("human_demos") == 0:
        return paper.get("human_data_scaling", {}).get(task, {}).get("0")
    return None


def collection_minutes(run_dir: Path) -> float | None:
    """Collect + reset minutes of every dataset a run trained on, from the datasets' own episode times."""
    from traj2action.data import Dataset

    info = json.loads((Path(run_dir) / "run.json").read_text())
    total = 0.0
    for d in info.get("data", {}).get("datasets", []):
        for t in Dataset(d["root"]).task_summary():
            if t["collect_min"] is None or t["reset_min"] is None:
                return None
            total += t["collect_min"] + t["reset_min"]
    return round(total, 2)


def markdown_table(suite: str, rows: list[dict[str, Any]]) -> str:
    extra = [k for k in ("human_fps", "robot_fps", "collect_reset_min") if any(k in r for r in rows)]
    if any(r.get("split", "eval") != "eval" for r in rows):
        extra.append("split")  # scores on the validation configurations (scale selection)
    if any(r.get("eval_settings") for r in rows):
        extra.append("eval_settings")  # a checkpoint scored under inference-only settings
    head = [
        "run",
        "variant",
        "task",
        "robot demos",
        "human demos",
        *extra,
        "steps",
        "score (95% CI)",
        "trials",
        "paper",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lo, hi = r["ci95"]
        paper = "" if r.get("paper") is None else f"{r['paper']:g}"
        cells = [
            r["run"],
            r["variant"],
            r["task"].upper(),
            str(r["robot_demos"]),
            str(r["human_demos"]),
            *[str(r.get(k, "")) for k in extra],
            str(r["steps"]),
            f"{100 * r['score']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]",
            str(r["trials"]),
            paper,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seedless(row: dict[str, Any]) -> str:
    """What a row's run is but for its training seed: its spec without name, seed and seed tag (rows of an
    older record without a spec: label and task). Rows of one key are one cell trained from several seeds;
    the label alone is not enough (the image PWB pair shares its labels with the state-based runs)."""
    spec = row.get("spec")
    if not isinstance(spec, dict):
        return json.dumps([row["label"], row["task"]])
    tags = [t for t in spec.get("tags", ()) if not (isinstance(t, list | tuple) and t and t[0] == "seed")]
    # trained_as names the seed's own checkpoint; the training fields say what it is
    rest = {k: v for k, v in spec.items() if k not in ("name", "seed", "tags", "trained_as")}
    return json.dumps({**rest, "tags": tags}, sort_keys=True, default=str)


def trial_scores(row: dict[str, Any]) -> list[float]:
    """Each trial's score in [0, 1]: success, or the fraction of waypoints reached (task progress)."""
    from traj2action.eval.metrics import trial_scores as scores

    return scores(row["metric"], row["per_trial"])


def paired_difference(rows: list[dict[str, Any]], baseline: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Score minus the baseline's, paired by seed and by trial (trial k of every run is evaluation
    configuration k): each configuration's difference averaged over the seeds both have, and a Student-t
    interval over configurations. The interval holds the configurations' variance, not that of training
    seeds beyond those run; the per-seed differences show the latter."""
    from traj2action.eval.compare import paired

    base = {r.get("seed"): trial_scores(r) for r in baseline}
    pairs = [(trial_scores(r), base[r.get("seed")]) for r in rows if r.get("seed") in base]
    if not pairs or len({len(a) for a, _ in pairs} | {len(b) for _, b in pairs}) != 1:
        return None
    # Each configuration's score averaged over the seeds, on both sides: their difference is the
    # configuration's mean paired difference, which eval.compare.paired turns into the interval.
    mean = lambda side: [sum(p[side][k] for p in pairs) / len(pairs) for k in range(len(pairs[0][0]))]  # noqa: E731
    got = paired(mean(0), mean(1))
    return {
        "diff": got["diff"],
        "ci95": got["ci95"],
        "per_seed": [sum(a) / len(a) - sum(b) / len(b) for a, b in pairs],
    }


def cells(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every cell of the rows (``seedless``: one run but for its training seed), in the rows' order: the
    score over all its seeds' trials with its 95% interval, each seed's score, the seed spread (max - min),
    and the paired difference to the baseline trained on the same robot data, task and preset, from the same
    vision tower (``vs_baseline``) and, for a trajectory expert with human data, to naive co-training on the same robot
    and human data (``vs_naive``); of several such, the one trained most like it (``_closest``). A cell of
    one seed, or of rows without per-trial outcomes, keeps its row's score."""
    from traj2action.eval.metrics import NUM_WAYPOINTS, summarise

    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(seedless(r), []).append(r)

    def robot_cell(rs: list[dict[str, Any]]) -> str:
        spec = rs[0].get("spec") or {}
        # ... and the tower it starts from: a run from a pretrained one pairs with the baseline from it
        keep = ("preset", "robot", "eval_task", "eval_split", "eval_configs", "steps", "trials", "vision")
        return json.dumps([rs[0]["task"], *(spec.get(k) for k in keep)], default=str)

    def data_cell(rs: list[dict[str, Any]]) -> str:
        return robot_cell(rs) + json.dumps((rs[0].get("spec") or {}).get("human"), default=str)

    baselines: dict[str, list[list[dict[str, Any]]]] = {}
    naives: dict[str, list[list[dict[str, Any]]]] = {}
    for rs in groups.values():
        if rs[0]["variant"] == "baseline":
            baselines.setdefault(robot_cell(rs), []).append(rs)
        elif rs[0]["variant"] == "naive_cotrain":
            naives.setdefault(data_cell(rs), []).append(rs)
    out = []
    for rs in groups.values():
        scores = [r["score"] for r in rs]
        score, ci, trials = rs[0]["score"], rs[0]["ci95"], rs[0]["trials"]
        pooled = len({r.get("seed") for r in rs}) > 1 and all(r.get("per_trial") for r in rs)
        if pooled:
            metric = rs[0]["metric"]
            outcomes = [v for r in rs for v in r["per_trial"]]
            waypoints = outcomes if metric == "task_progress" else None
            s = summarise(
                metric, [v >= NUM_WAYPOINTS if metric == "task_progress" else v for v in outcomes], waypoints
            )
            score, ci, trials = s["score"], s["score_ci95"], s["trials"]

        paired = _against(rs, _closest(rs, baselines.get(robot_cell(rs), [])))
        # The paper's other comparison: a trajectory expert with human data against naive co-training on
        # the same robot and human demos.
        with_human = rs[0]["variant"] == "traj2action" and rs[0].get("human_demos")
        vs_naive = _against(rs, _closest(rs, naives.get(data_cell(rs), []))) if with_human else None
        out.append(
            {
                "label": rs[0]["label"],
                "task": rs[0]["task"],
                "variant": rs[0]["variant"],
                "robot_demos": rs[0].get("robot_demos"),
                "human_demos": rs[0].get("human_demos"),
                "paper": rs[0].get("paper"),
                "runs": [r["run"] for r in rs],
                "seeds": [r.get("seed") for r in rs],
                "seed_scores": scores,
                "seed_spread": max(scores) - min(scores),
                "score": score,
                "ci95": ci,
                "trials": trials,
                "vs_baseline": paired,
                "vs_naive": vs_naive,
                "pooled": pooled,
            }
        )
    return out


def _setting(rows: list[dict[str, Any]]) -> set[str]:
    """A cell's overrides that change what it learns, less those a resume may change too
    (``RESUMABLE_FIELDS``: a baseline on another thread count or checkpoint interval is still its baseline),
    and its inference-only settings (a row under one pairs with the baseline under the same, if any)."""
    # imported here: traj2action.train.config loads torch, which the runner's start-up does without
    from traj2action.train.config import RESUMABLE_FIELDS

    spec = rows[0].get("spec") or {}
    learned = {o for o in spec.get("overrides") or () if o.split("=", 1)[0] not in RESUMABLE_FIELDS}
    return learned | {f"eval:{k}={v}" for k, v in spec.get("eval_settings") or ()}


def _closest(
    rows: list[dict[str, Any]], candidates: list[list[dict[str, Any]]]
) -> list[dict[str, Any]] | None:
    """Of the cells ``rows`` may be compared with, the one whose overrides differ from its own in fewest
    (a run from a frozen tower pairs with the frozen baseline, an augmented one with the augmented); None
    when two are equally close, since either pairing would be a guess."""
    if len(candidates) < 2:
        return candidates[0] if candidates else None
    own = _setting(rows)
    ranked = sorted((len(own ^ _setting(c)), i) for i, c in enumerate(candidates))
    (best, i), (second, _) = ranked[:2]
    return candidates[i] if best < second else None


def _against(rows: list[dict[str, Any]], other: list[dict[str, Any]] | None) -> dict[str, Any] | None:
    """``paired_difference`` of one cell's rows against another cell's, None where there is nothing to pair."""
    if other is None or other is rows or not all(r.get("per_trial") for r in (*rows, *other)):
        return None
    return paired_difference(rows, other)


def compared_cells(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cells (``cells``) that say more than their rows: those trained from several seeds, and those
    with a paired difference to their baseline (a one-seed cell's difference is nowhere else)."""
    return [c for c in cells(rows) if c["pooled"] or c["vs_baseline"] is not None]


def cell_table(shown: list[dict[str, Any]]) -> str:
    head = ["run", "variant", "task", "seeds", "per seed", "over seeds (95% CI)", "trials", "seed spread"]
    head += ["vs baseline, paired (95% CI)", "per seed", "vs naive co-training, paired", "per seed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def diff(d: dict[str, Any] | None) -> list[str]:
        if d is None:
            return ["", ""]
        lo, hi = d["ci95"]
        per_seed = " / ".join(f"{100 * v:+.0f}" for v in d["per_seed"])
        return [f"{100 * d['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]", per_seed]

    for p in shown:
        lo, hi = p["ci95"]
        cells = [
            p["runs"][0],
            p["variant"],
            p["task"].upper(),
            ",".join(str(x) for x in p["seeds"]),
            " / ".join(f"{100 * v:.0f}" for v in p["seed_scores"]),
            f"{100 * p['score']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]",
            str(p["trials"]),
            f"{100 * p['seed_spread']:.0f}",
            *diff(p.get("vs_baseline")),
            *diff(p.get("vs_naive")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_suite(path: Path, suite: str, rows: list[dict[str, Any]]) -> None:
    """Scores with 95% intervals, ours and the paper's where it reports one: success against human demos for
    ``scaling``, the human x robot fps grid for ``fps``, one bar per cell (its seeds pooled) otherwise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [] if suite == "fps" else cells(rows)
    wide = suite not in ("scaling", "fps")
    fig, ax = plt.subplots(figsize=(max(5.0, 0.6 * len(shown) + 2) if wide else 5.0, 4))
    if suite == "fps":
        _fps_grid(fig, ax, rows)
    else:
        _scores(ax, suite, shown)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _scores(ax, suite: str, shown: list[dict[str, Any]]) -> None:
    """A curve over human demos (``scaling``) or one bar per cell, each pooled over its seeds (``cells``)
    with every seed's score as a dot, and the paper's figures as markers."""
    if suite == "scaling":
        shown = sorted(shown, key=lambda c: c["human_demos"])
        x = [c["human_demos"] for c in shown]
        ax.errorbar(x, [100 * c["score"] for c in shown], yerr=_err(shown), fmt="o-", capsize=4, label="ours")
        ax.set_xlabel(f"human demos ({shown[0]['robot_demos']} robot demos, {shown[0]['task'].upper()})")
    else:
        x = list(range(len(shown)))
        scores = [100 * c["score"] for c in shown]
        ax.bar(x, scores, yerr=_err(shown), capsize=4, color="#2a7ab9", label="ours (simulation, 95% CI)")
        names = [c["runs"][0] + (f" x{len(c['seeds'])}" if c["pooled"] else "") for c in shown]
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=8)
    seeds = [(xi, 100 * v) for xi, c in zip(x, shown, strict=True) if c["pooled"] for v in c["seed_scores"]]
    if seeds:
        ax.plot(*zip(*seeds, strict=True), "o", color="#f28e2b", ms=4, label="one training seed")
    paper = [(xi, c["paper"]) for xi, c in zip(x, shown, strict=True) if c.get("paper") is not None]
    if paper:
        ax.plot([i for i, _ in paper], [p for _, p in paper], "k_", ms=18, mew=2, label="paper (real robot)")
    ax.set_ylim(0, 100)
    ax.set_ylabel("success rate / task progress (%)")
    ax.set_title(f"experiment: {suite}")
    ax.legend(fontsize=8)


def _fps_grid(fig, ax, rows: list[dict[str, Any]]) -> None:
    """Human fps (rows) x robot fps (columns), each cell its score and 95% interval."""
    human = sorted({r["human_fps"] for r in rows}, reverse=True)
    robot = sorted({r["robot_fps"] for r in rows}, reverse=True)
    grid = {(r["human_fps"], r["robot_fps"]): r for r in rows}
    cells = [[100 * grid[h, r]["score"] if (h, r) in grid else float("nan") for r in robot] for h in human]
    image = ax.imshow(cells, cmap="viridis", vmin=0, vmax=100)
    for (i, h), (j, r) in ((a, b) for a in enumerate(human) for b in enumerate(robot)):
        if (h, r) in grid:
            lo, hi = grid[h, r]["ci95"]
            label = f"{cells[i][j]:.0f}\n[{100 * lo:.0f}, {100 * hi:.0f}]"
            ax.text(j, i, label, ha="center", va="center", color="w", fontsize=8)
    ax.set_xticks(range(len(robot)), [str(r) for r in robot])
    ax.set_yticks(range(len(human)), [str(h) for h in human])
    ax.set_xlabel("robot trajectory fps")
    ax.set_ylabel("human trajectory fps")
    ax.set_title(f"experiment: fps ({rows[0]['task'].upper()}, score % [95% CI])")
    fig.colorbar(image, ax=ax, label="success (%)")


def _err(rows: list[dict[str, Any]]) -> list[list[float]]:
    """(2, N) distances from each score down and up to its 95% interval, in percent."""
    return [
        [100 * (r["score"] - r["ci95"][0]) for r in rows],
        [100 * (r["ci95"][1] - r["score"]) for r in rows],
    ]


def update_results_md(path: Path, suite: str, body: str) -> None:
    """Replace (or append) the suite's section between its markers; other sections are left alone."""
    path = Path(path)
    text = path.read_text() if path.exists() else "# Results\n\nGenerated by `traj2action experiment NAME`.\n"
    start, end = f"<!-- experiment:{suite} -->", f"<!-- /experiment:{suite} -->"
    block = f"{start}\n{body.rstrip()}\n{end}"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    text = (
        pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    )
    path.write_text(text)


def scale_summary(specs: list[RunSpec]) -> str:
    """What the suite's runs train on, per task and preset: demo counts, steps, trials and seeds as the
    runs use them (a scale's own fields mix defaults with per-task departures that do not all apply)."""
    groups: dict[tuple[str, str], dict[str, set]] = {}
    for s in specs:
        g = groups.setdefault((s.eval_task, s.preset), {"robot": set(), "human": set(), "steps": set()})
        g["robot"].add(sum(d.episodes for d in s.robot))
        g["human"].add(sum(d.episodes for d in s.human))
        g["steps"].add(s.steps)

    def values(xs: set) -> str:
        return "/".join(f"{x:,}" for x in sorted(xs - {None})) or "the preset's"

    parts = [
        f"{task.upper()} `{preset}` {values(g['robot'])} robot + {values(g['human'])} human demos, "
        f"{values(g['steps'])} steps"
        for (task, preset), g in groups.items()
    ]
    trials = values({s.trials if s.eval_configs is None else len(s.eval_configs) for s in specs})
    return f"{'; '.join(parts)}; {trials} trials per run; training seeds {_seeds_summary(specs)}"


def _seeds_summary(specs: list[RunSpec]) -> str:
    """The seeds most runs train on, and those of the runs trained on others (``RunSpec.seeds``)."""
    per_run: dict[str, set[int]] = {}
    for s in specs:  # seed k of a run is named "{name}_s{k}" (suites.over_seeds)
        per_run.setdefault(s.name.removesuffix(f"_s{s.seed}") if s.seed else s.name, set()).add(s.seed)
    listed = {n: tuple(sorted(x)) for n, x in per_run.items()}
    common = max(set(listed.values()), key=list(listed.values()).count)

    def text(seeds: tuple[int, ...]) -> str:
        return ", ".join(str(x) for x in seeds)

    others: dict[tuple[int, ...], list[str]] = {}
    for n, seeds in listed.items():
        if seeds != common:
            others.setdefault(seeds, []).append(f"`{n}`")
    return text(common) + "".join(f" ({text(x)} for {', '.join(ns)})" for x, ns in others.items())


def _record_rows(path: Path) -> list[dict[str, Any]]:
    """Every row of the record at ``path``: its suite's (``rows``) and those of runs the suite that wrote it
    did not name (``other_rows``)."""
    if not Path(path).is_file():
        return []
    record = read_json_object(path, "results record", RunError)
    rows = record.get("rows")
    others = record.get("other_rows", [])
    for key, value in (("rows", rows), ("other_rows", others)):
        if not isinstance(value, list) or not all(isinstance(r, dict) for r in value):
            raise RunError(f"{path}: a results record needs a list of row objects under {key!r}")
    return rows + others


def recorded_rows(path: Path, specs: list[RunSpec]) -> dict[str, dict[str, Any]]:
    """The rows of the record at ``path`` that still describe one of ``specs``, by run name: same spec and
    same simulation version (a changed suite or simulation retires a row instead of mixing it in), each with
    its spec as the suite's now."""
    return _split_rows(_record_rows(path), specs)[0]


def _split_rows(
    rows: list[dict[str, Any]], specs: list[RunSpec]
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """``rows`` by run name: those that still describe one of ``specs`` (``recorded_rows``), and those of
    runs none of ``specs`` names, kept as they are."""
    current = {s.name: json.loads(json.dumps(dataclasses.asdict(s))) for s in specs}
    version = {s.name: run_sim_version(s) for s in specs}
    kept, unnamed = {}, {}
    for r in rows:
        run, spec = r.get("run"), r.get("spec")
        if run not in current:
            unnamed[run] = r
        elif (
            r.get("sim_version") == version[run]
            and isinstance(spec, dict)
            and current[run] == _with_defaults(spec, RunSpec)
        ):
            kept[run] = {**r, "spec": current[run]}  # as the suite writes it now (cells compare specs)
    return kept, unnamed


def suite_record(results_md: Path | None, suite: str) -> Path | None:
    """The suite's record beside the docs (``docs/results/<suite>.json``), or None without docs."""
    return None if results_md is None else Path(results_md).parent / "results" / f"{suite}.json"


def suite_recorded_rows(
    suite: str, out: Path, results_md: Path | None, specs: list[RunSpec]
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """The rows recorded for the suite's runs (``specs``) in its record and its output folder's
    ``results.json`` (the latter's win), and those of runs the suite does not name: kept as they are,
    unshown, so that a part run by an older or newer definition of the suite (a process started before an
    upgrade) does not drop the rows of runs it does not know. ``out``: the suite's output folder."""
    kept, unnamed = _shared_rows(suite, out, results_md, specs), {}
    for path in (suite_record(results_md, suite), Path(out) / "results.json"):
        if path is not None:
            k, u = _split_rows(_record_rows(path), specs)
            kept.update(k)
            unnamed.update(u)
    return kept, unnamed


# What names a run in a suite but not what it trains or how it is scored: a run shared with another suite
# (``RunSpec.shared_with``) carries that suite's own label and tags there.
_NAMING_FIELDS = ("label", "tags", "shared_with")


def _shared_rows(
    suite: str, out: Path, results_md: Path | None, specs: list[RunSpec]
) -> dict[str, dict[str, Any]]:
    """The rows of ``specs`` shared with another suite as that suite recorded them (the same run, trained
    and evaluated once), named as this suite names them: so a suite whose shared runs its owner has
    recorded shows them without a checkpoint on this machine."""
    rows, paper = {}, None
    for owner in sorted({s.shared_with for s in specs if s.shared_with}):
        mine = {s.name: s for s in specs if s.shared_with == owner}
        recorded = []
        for path in (suite_record(results_md, owner), Path(out).parent / owner / "results.json"):
            if path is not None:
                recorded += _record_rows(path)
        originals = {
            r["run"]: r for r in recorded if r.get("run") in mine and isinstance(r.get("spec"), dict)
        }
        renamed = [{**r, "spec": {**r["spec"], **_naming(mine[n])}} for n, r in originals.items()]
        paper = paper or load_paper_reference()
        for name, r in _split_rows(renamed, list(mine.values()))[0].items():
            s = mine[name]
            owner_tags = {t[0] for t in originals[name]["spec"].get("tags") or ()}
            row = {k: v for k, v in r.items() if k not in owner_tags}
            row.update(label=s.label, **dict(s.tags))
            rows[name] = {**row, "paper": paper_figure(suite, row, paper)}
    return rows


def _naming(spec: RunSpec) -> dict[str, Any]:
    """The fields of ``_NAMING_FIELDS`` as a recorded spec holds them (JSON)."""
    return {k: json.loads(json.dumps(getattr(spec, k))) for k in _NAMING_FIELDS}


def _with_defaults(recorded: dict[str, Any], cls: type) -> dict[str, Any]:
    """A recorded spec (a ``cls`` as JSON) with the fields added since it was recorded at their defaults,
    which keep a run's command and data as they were (e.g. ``DataSpec.reach``, ``after_success``)."""
    out = dict(recorded)
    for f in dataclasses.fields(cls):
        if f.name not in out and f.default is not dataclasses.MISSING:
            out[f.name] = json.loads(json.dumps(f.default))
    if cls is RunSpec:  # its datasets are DataSpecs
        for key in ("robot", "human"):
            out[key] = [_with_defaults(d, DataSpec) if isinstance(d, dict) else d for d in out.get(key) or ()]
    return out


def run_cell(suite: str, spec: RunSpec, out: Path, paper: dict, progress: bool = False) -> dict[str, Any]:
    """Train (or reuse) and evaluate one run of the suite; its results row. One job of the suite."""
    runs = out.parent / spec.shared_with / "runs" if spec.shared_with else out / "runs"
    run = ensure_trained(runs, out.parent / "data", spec, progress=progress)
    report = ensure_evaluated(run, spec, progress=progress)
    row = result_row(run, spec, report)
    row["paper"] = paper_figure(suite, row, paper)
    row["sim_version"] = run_sim_version(spec)
    if suite == "substitution":
        row["collect_reset_min"] = collection_minutes(run)
    return row


def _run_cells(suite, specs, out, paper, engine, progress) -> list[dict[str, Any]]:
    """Every run's row, in the suite's order. In parallel, the shared datasets are collected first (once,
    here), then each run is a job with its own thread budget; a failed run is reported with the others'."""
    engine = engine or EngineConfig()
    if engine.engine == "serial":
        rows = []
        for i, spec in enumerate(specs, 1):
            print(f"[experiment {suite}] {i}/{len(specs)} {spec.name}", file=sys.stderr)
            rows.append(run_cell(suite, spec, out, paper, progress))
        return rows
    for d in sorted({d for s in specs for d in (*s.robot, *s.human)}, key=lambda d: d.name):
        ensure_dataset(out.parent / "data", d, progress)
    rows: list[dict[str, Any] | None] = [None] * len(specs)
    errors = []
    jobs = [(suite, spec, out, paper) for spec in specs]
    for i, row, error in run_jobs(run_cell, jobs, engine, desc=f"experiment {suite}", progress=progress):
        if error is not None:
            errors.append(f"{specs[i].name}: {error.splitlines()[0]}")
        rows[i] = row
    if errors:
        raise RunError(
            f"{len(errors)} of {len(specs)} runs failed (the others are kept): " + "; ".join(errors)
        )
    return rows


def run_suite(
    suite: str,
    out: Path,
    scale: str = "cpu",
    only: list[str] | None = None,
    results_md: Path | None = None,
    progress: bool = True,
    engine: EngineConfig | None = None,
    train: bool = True,
) -> dict[str, Any]:
    """Train and evaluate the suite's runs (skipping finished ones), then write its results, table, plot
    and docs section. ``engine``: where the runs go (``traj2action.parallel``; default: one after another
    in this process). The rows of this call join those that still match the suite in the output folder's
    ``results.json`` (a suite run in parts, ``--only``) and, with ``results_md``, in the record beside it
    (``docs/results/<suite>.json``); the tables show them all. ``train=False`` runs nothing and writes
    them from the recorded rows alone (a section made current after its suite changed, or from the rows
    of the runs it shares with another suite)."""
    every: list[RunSpec] = suite_runs(suite, scale)
    specs = every if train else []
    if only and not train:
        raise ValueError("--only names runs to train, and --report trains none: it shows every recorded row")
    if only:
        unknown = sorted(set(only) - {s.name for s in every})
        if unknown:
            raise ValueError(f"unknown runs {unknown} in {suite!r}; runs: {', '.join(s.name for s in every)}")
        specs = [s for s in every if s.name in only]
    out = Path(out) / suite
    paper = load_paper_reference()
    record = suite_record(results_md, suite)
    t0 = time.monotonic()
    fresh = {r["run"]: r for r in _run_cells(suite, specs, out, paper, engine, progress)}
    # Read after the runs and under the lock, so parts run side by side keep each other's rows: the last to
    # finish sees all, and two that finish at once merge one after the other.
    with locked(out.parent, *([] if results_md is None else [Path(results_md).parent])):
        recorded, unnamed = suite_recorded_rows(suite, out, results_md, every)
        rows = [fresh.get(s.name) or recorded[s.name] for s in every if s.name in fresh or s.name in recorded]
        if not rows:
            raise RunError(f"no run of {suite!r} is recorded yet: run it (or a part, --only) first")
        others = {"other_rows": list(unnamed.values())} if unnamed else {}
        shown = compared_cells(rows)
        result = {
            "suite": suite,
            "scale": scale,
            "scale_settings": SCALES[scale].__dict__,
            "rows": rows,
            **others,
        }
        result.update(cells=shown, wall_s=time.monotonic() - t0)
        # A suite whose runs are all shared has no folder of its own yet.
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "results.json", json.loads(json.dumps(result, default=str)))
        table = markdown_table(suite, rows)
        if shown:
            table += (
                "\n\nCells: one run but for its training seed, its seeds pooled over their trials (same data, one "
                "training seed each). `vs baseline`: the score minus that of the baseline on the same robot data, "
                "paired by seed and evaluation configuration, with a Student-t interval over the configurations "
                "(for a one-seed cell, that seed's configurations); `vs naive co-training` likewise, for a "
                "trajectory expert with human data against naive co-training on the same robot and human "
                "data:\n\n" + cell_table(shown)
            )
        (out / "table.md").write_text(table + "\n")
        plot_suite(out / "plot.png", suite, rows)
        if results_md is not None:
            import shutil

            figure = record.with_suffix(".png")
            figure.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(out / "plot.png", figure)
            write_json_atomic(
                record,
                json.loads(json.dumps({"suite": suite, "scale": scale, "rows": rows, **others}, default=str)),
            )
            body = (
                f"## {suite}\n\nScale `{scale}`: {scale_summary(every)}. Scores in percent with 95% intervals (Wilson for "
                f"success rates, Student-t for task progress); `paper` is the real-robot figure of the paper.\n"
                f"Reproduce: `traj2action experiment {suite} --scale {scale}`.\n\n{table}\n\n"
                f"![{suite}](results/{suite}.png)\n\n"
                f"Every row with its command, spec and per-trial outcomes: `{record.name}` beside the plot "
                f"(`docs/results/`); {len(rows)} of the suite's {len(every)} runs are recorded.\n"
            )
            update_results_md(results_md, suite, body)
    return result
