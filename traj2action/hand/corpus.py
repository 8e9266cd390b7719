"""Whole corpora of recording sessions -> one human dataset, as independent jobs (``traj2action.parallel``:
in this process, on a local Ray, or on a cluster).

One job per session: keypoints (the detector on its pixels, or its own ``keypoints_2d.npz``) and the MANO
fit, saved as a *part* next to the output (``OUT.parts/``, written atomically). Then this process writes
the parts into the dataset in session order, creating it under a temporary name and renaming it into place,
so a dataset at ``OUT`` is always complete. Parts make the run resumable: a killed or failed run keeps the
parts it finished, and the next run with the same settings computes only the rest. A failing session is
reported with its error while the others finish; the dataset is committed when every session succeeded
(or with ``allow_failures``, without the failed ones). Output equals the serial engine's, byte for byte
(the fit runs with the same thread budget in both; tested).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from traj2action.config import to_dict
from traj2action.errors import RunError
from traj2action.files import atomic_write, read_json_object
from traj2action.parallel import EngineConfig, run_jobs

from .fit import FitResult
from .reconstruct import (
    EpisodeArrays,
    ReconstructConfig,
    SessionFit,
    dataset_layout,
    fit_session,
    open_writer,
    write_session,
)

SETTINGS = "settings.json"


class CorpusError(RunError):
    """A corpus run that cannot start or cannot be committed; names the sessions and what to do.
    ``summary``: what the run did (failed sessions with their errors), when it ran."""

    def __init__(self, message: str, summary: dict[str, Any] | None = None):
        super().__init__(message)
        self.summary = summary


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def part_name(session_root: Path) -> str:
    """A session's part file: its folder name and a hash of its absolute path (two folders named alike
    from different places do not collide)."""
    root = Path(session_root).resolve()
    return f"{root.name}-{hashlib.sha256(str(root).encode()).hexdigest()[:10]}.npz"


def fit_job(
    session_root: str, calib: str, mano: str, config: ReconstructConfig, hand: str, part: str
) -> dict:
    """One session's keypoints and fit, saved to ``part``; runs in a worker (everything loaded here)."""
    from traj2action.calib import load_calibration

    from .detect import MediaPipeDetector
    from .mano import ManoLayer, load_mano
    from .session import load_session

    session = load_session(session_root)
    layer = ManoLayer(load_mano(mano))
    result = fit_session(
        session, load_calibration(calib), layer, config, lambda _cam: MediaPipeDetector(config.detector, hand)
    )
    arrays = result.arrays
    fields = {f"fit.{k}": v for k, v in vars(result.fit).items()}
    if arrays is not None:
        fields.update({f"arrays.{k}": v for k, v in vars(arrays).items()})
    with atomic_write(Path(part), suffix=".tmp.npz") as tmp:
        np.savez(tmp, keypoints=result.keypoints, summary=json.dumps(result.summary), **fields)
    return result.summary


def load_part(path: Path) -> SessionFit:
    """A saved job result back as the :class:`SessionFit` the writer takes."""
    with np.load(path) as z:
        fit = FitResult(**{k[4:]: z[k] for k in z.files if k.startswith("fit.")})
        has_arrays = any(k.startswith("arrays.") for k in z.files)
        arrays = (
            EpisodeArrays(**{k[7:]: z[k] for k in z.files if k.startswith("arrays.")}) if has_arrays else None
        )
        return SessionFit(fit, z["keypoints"], arrays, json.loads(str(z["summary"])))


def _check_settings(parts: Path, settings: dict[str, Any]) -> None:
    """Parts are reused only by a run of the same settings (config, calibration, MANO model, hand)."""
    path = parts / SETTINGS
    if path.exists():
        saved = read_json_object(path, "corpus settings", CorpusError)
        if saved != settings:
            raise CorpusError(
                f"{parts} holds parts of a run with other settings ({saved}, now {settings}); rerun with "
                "those settings to resume it, or delete the folder to start again"
            )
    else:
        parts.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp:
            tmp.write_text(json.dumps(settings, indent=2) + "\n")


def reconstruct_corpus(
    session_roots: list[Path],
    calib: Path,
    mano: Path,
    out: Path,
    config: ReconstructConfig,
    engine: EngineConfig,
    hand: str = "right",
    append: bool = False,
    allow_failures: bool = False,
    report_dir: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Reconstruct every session into the dataset ``out``; returns the per-session summary (episodes,
    skipped, failed, reused parts). Raises :class:`CorpusError` when sessions failed and nothing was
    committed (their errors are in the summary it carries)."""
    from .session import load_session

    out = Path(out)
    if out.exists() and not append:
        raise CorpusError(f"{out} already exists; pass --append to add episodes to it, or another --out")
    sessions = [load_session(r) for r in session_roots]
    layout = dataset_layout(sessions, config)
    parts = out.with_name(out.name + ".parts")
    settings = {
        "config": to_dict(config),
        "calibration": _digest(calib),
        "mano": _digest(mano),
        "hand": hand,
        "threads": engine.threads,
    }
    settings = json.loads(json.dumps(settings))  # as read back from disk (tuples become lists)
    _check_settings(parts, settings)
    summary: dict[str, Any] = {"dataset": str(out), "episodes": [], "skipped": [], "failed": [], "reused": 0}
    todo = []
    for s in sessions:
        if (s.meta.ego_camera is not None) != layout.with_ego:
            summary["skipped"].append({"session": str(s.root), "reason": "ego camera presence differs"})
        elif (parts / part_name(s.root)).is_file():
            summary["reused"] += 1
        else:
            todo.append(s)
    jobs = [(str(s.root), str(calib), str(mano), config, hand, str(parts / part_name(s.root))) for s in todo]
    for i, _result, error in run_jobs(fit_job, jobs, engine, desc="sessions", progress=progress):
        if error is not None:
            summary["failed"].append({"session": str(todo[i].root), "error": error.strip()})
    if summary["failed"] and not allow_failures:
        raise CorpusError(
            f"{len(summary['failed'])} of {len(sessions)} sessions failed (the others are saved in {parts} "
            f"and are not recomputed by the next run): "
            + "; ".join(f"{f['session']}: {f['error'].splitlines()[0]}" for f in summary["failed"]),
            summary,
        )
    _commit(sessions, parts, out, layout, append, calib, report_dir, summary)
    return summary


def _commit(sessions, parts, out, layout, append, calib, report_dir, summary) -> None:
    """Write the parts in session order; a new dataset appears at ``out`` only once it is complete."""
    from traj2action.calib import load_calibration

    cameras = load_calibration(calib)
    target = out if append and out.exists() else out.with_name(f".{out.name}.writing")
    if target != out and target.exists():
        shutil.rmtree(target)  # an earlier commit that was killed half way
    failed = {f["session"] for f in summary["failed"]}
    writer = open_writer(target, layout, append and out.exists())
    try:
        for s in sessions:
            part = parts / part_name(s.root)
            if str(s.root) in failed or not part.is_file():
                continue
            result = load_part(part)
            if result.arrays is None:
                summary["skipped"].append(result.summary)
                continue
            entry = write_session(writer, s, cameras, result, layout.image_size, report_dir)
            summary["episodes"].append(entry)
    finally:
        writer.close()
    if target != out:
        os.replace(target, out)
    if not failed:
        shutil.rmtree(parts)
