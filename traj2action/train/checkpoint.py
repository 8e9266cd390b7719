"""Atomic, self-contained training checkpoints.

Layout of a run directory::

    RUN/train_config.json                 the TrainConfig of the run (resuming checks it)
    RUN/checkpoints/step_000100/          one complete checkpoint
        pretrained/                       the policy via traj2action.model.save_pretrained (weights, config, stats)
        training_state.pt                 optimiser, scheduler, RNG states, step, samples seen
        train_config.json                 copy of the run's TrainConfig
        data.json                         the training datasets, their sizes and language tasks
        COMPLETE                          written last: JSON manifest of every file, its size and SHA-256

A checkpoint is written into a hidden temporary folder beside its final place, every file is fsynced, the
manifest is written last, and only then is the folder renamed into place (``os.replace``). A save killed at
any moment therefore leaves either nothing or a stale temporary folder that no reader will look at, and a
folder whose files do not match its manifest is refused: sizes whenever checkpoints are listed, checksums
too when one is loaded (same-size corruption). Folders leave by a rename first (pruning, or a step saved
again), so a kill mid-delete leaves a hidden folder that the next run clears, never a half-deleted
``step_*``; a replaced step's old folder is kept until the new one is in place, and put back if the new one
never arrived.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from traj2action.files import read_json, write_json_atomic

CHECKPOINTS = "checkpoints"
PRETRAINED = "pretrained"
TRAINING_STATE = "training_state.pt"
TRAIN_CONFIG = "train_config.json"
DATA_SUMMARY = "data.json"  # datasets, sizes and language tasks the checkpoint was trained on
MARKER = "COMPLETE"
_STEP_DIR = re.compile(r"^step_(\d{6,})$")
_TMP_PREFIX = ".tmp-"  # a save in progress, or a folder being deleted
_OLD_PREFIX = ".old-"  # a replaced checkpoint, kept until its replacement is in place


class CheckpointError(ValueError):
    """A path that should be a checkpoint (or a run holding one) is not a complete, consistent one."""


def step_dir_name(step: int) -> str:
    return f"step_{step:06d}"


def _fsync_tree(root: Path) -> None:
    for path in sorted(root.rglob("*")):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(root: Path) -> dict[str, dict[str, Any]]:
    return {
        str(p.relative_to(root)): {"size": p.stat().st_size, "sha256": _sha256(p)}
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != MARKER
    }


def _remove(path: Path) -> None:
    """Rename ``path`` out of the checkpoint namespace, then delete it (a kill mid-way leaves a hidden
    folder that :func:`remove_stale` clears)."""
    trash = path.parent / f"{_TMP_PREFIX}rm-{path.name}-{os.getpid()}"
    os.replace(path, trash)
    shutil.rmtree(trash, ignore_errors=True)


def save_checkpoint(
    run_dir: Path,
    step: int,
    write_pretrained: Callable[[Path], None],
    training_state: dict[str, Any],
    config: dict,
    extra_json: dict[str, Any] | None = None,
) -> Path:
    """Write checkpoint ``step`` of ``run_dir`` atomically; returns its final path.

    ``write_pretrained(dir)`` writes the self-contained policy (weights, config, stats) into ``dir``;
    ``extra_json`` maps file names to JSON-able objects stored beside it (e.g. the training data summary).
    """
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / step_dir_name(step)
    tmp = root / f"{_TMP_PREFIX}{step_dir_name(step)}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    write_pretrained(tmp / PRETRAINED)
    torch.save(training_state, tmp / TRAINING_STATE)
    write_json_atomic(tmp / TRAIN_CONFIG, config)
    for name, obj in (extra_json or {}).items():
        write_json_atomic(tmp / name, obj)
    _fsync_tree(tmp)
    marker = {"step": step, "files": _manifest(tmp)}
    with open(tmp / MARKER, "w") as f:
        json.dump(marker, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    old = None
    if final.exists():  # an identical step re-saved (e.g. a resumed run saving its start again)
        old = root / f"{_OLD_PREFIX}{final.name}-{os.getpid()}"
        os.replace(final, old)
    os.replace(tmp, final)
    _fsync_dir(root)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def verify_checkpoint(path: Path, checksums: bool = False) -> int:
    """Raise :class:`CheckpointError` unless ``path`` is a complete checkpoint; return its step. Sizes are
    always compared with the manifest, SHA-256 sums too with ``checksums`` (before loading one)."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a directory")
    marker = path / MARKER
    if not marker.is_file():
        raise CheckpointError(
            f"{path}: no {MARKER} marker, so the save did not finish (or this is not a checkpoint)"
        )
    try:
        info = json.loads(marker.read_text())
        files, step = dict(info["files"]), int(info["step"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{marker}: unreadable marker ({e})") from e
    for rel, entry in files.items():
        f = path / rel
        if not f.is_file():
            raise CheckpointError(f"{path}: file {rel} listed in {MARKER} is missing")
        size, digest = (entry, None) if isinstance(entry, int) else (entry["size"], entry.get("sha256"))
        if f.stat().st_size != size:
            raise CheckpointError(f"{path}: file {rel} has {f.stat().st_size} bytes, {MARKER} says {size}")
        if checksums and digest is not None and _sha256(f) != digest:
            raise CheckpointError(f"{path}: file {rel} does not match its SHA-256 in {MARKER} (corrupted)")
    for required in (PRETRAINED, TRAINING_STATE, TRAIN_CONFIG):
        if not (path / required).exists():
            raise CheckpointError(f"{path}: {required} is missing")
    return step


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of the run's complete checkpoints, oldest first; incomplete ones are skipped."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    out = []
    for p in root.iterdir():
        m = _STEP_DIR.match(p.name)
        if m and (p / MARKER).is_file():
            try:
                out.append((verify_checkpoint(p), p))
            except CheckpointError:
                continue
    return sorted(out)


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint folder, or a run folder (-> its latest complete checkpoint); clear error otherwise."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint or run directory")
    if (path / MARKER).exists() or _STEP_DIR.match(path.name):
        verify_checkpoint(path, checksums=True)
        return path
    latest = latest_checkpoint(path)
    if latest is None:
        raise CheckpointError(
            f"{path}: not a checkpoint (no {MARKER} marker) and not a run with a complete checkpoint under "
            f"{CHECKPOINTS}/"
        )
    verify_checkpoint(latest, checksums=True)
    return latest


def remove_stale(run_dir: Path) -> list[Path]:
    """Delete folders left by killed saves and deletes; return what was removed. A replaced checkpoint whose
    replacement never arrived (a kill between the two renames) is put back instead."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    for old in sorted(root.glob(f"{_OLD_PREFIX}*")):
        name = old.name[len(_OLD_PREFIX) :].rsplit("-", 1)[0]
        if _STEP_DIR.match(name) and not (root / name).exists():
            os.replace(old, root / name)
    stale = [*root.glob(f"{_TMP_PREFIX}*"), *root.glob(f"{_OLD_PREFIX}*")]
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)
    return stale


def prune(run_dir: Path, keep: int) -> None:
    """Keep the ``keep`` newest complete checkpoints (``keep <= 0`` keeps all)."""
    if keep <= 0:
        return
    for _, p in list_checkpoints(run_dir)[:-keep]:
        _remove(p)


def load_training_state(path: Path) -> dict[str, Any]:
    return torch.load(Path(path) / TRAINING_STATE, map_location="cpu", weights_only=True)


def load_train_config(path: Path) -> dict[str, Any]:
    return read_json(Path(path) / TRAIN_CONFIG, "training config")


def load_data_summary(path: Path) -> dict[str, Any]:
    """The training-data summary of a checkpoint ({} for checkpoints saved without one)."""
    f = Path(path) / DATA_SUMMARY
    return read_json(f, "training-data summary") if f.is_file() else {}
