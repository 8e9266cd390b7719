"""Writing files so that a kill or a full disk never leaves a half-written one, and reading JSON so that a
damaged file is an error naming it. Every module that keeps state on disk (datasets, checkpoints, runs,
reports) goes through these.

New files get mode ``0o666`` less the umask, as ``open`` gives (``tempfile.mkstemp`` makes them 0600, which
left shared datasets and checkpoints unreadable to the rest of a group).
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class FileFormatError(ValueError):
    """A file the project wrote (or was given) cannot be read as what it should be; names the file."""


def temp_path(path: Path, suffix: str = ".tmp") -> Path:
    """A new, empty, hidden file beside ``path`` (same file system, so ``os.replace`` is atomic), created with
    the umask's mode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}{suffix}"
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return tmp
        except FileExistsError:
            continue


def _umask() -> int:
    """The process umask, read without changing it where Linux tells it (os.umask can only swap it)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


@contextmanager
def atomic_write(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path`` in one step, on any error (a full
    disk included) it is removed and ``path`` keeps its old content."""
    path = Path(path)
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # a writer that recreated the file (safetensors does) made it 0600
        fsync(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def locked(*folders: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on each folder (created if missing), in a fixed order, until the
    block ends: for read-merge-write of files that processes side by side update (a suite's record). The
    lock is the kernel's (``flock`` on the folder), so a killed holder leaves nothing stale behind."""
    held = []
    try:
        for folder in sorted({Path(f).resolve() for f in folders}):
            folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(folder, os.O_RDONLY)
            held.append(fd)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        for fd in reversed(held):
            os.close(fd)  # closing the descriptor releases its lock


def write_json_atomic(path: Path, data: Any, indent: int = 2) -> None:
    with atomic_write(path, ".tmp.json") as tmp:
        tmp.write_text(json.dumps(data, indent=indent, ensure_ascii=False) + "\n")


def read_json(path: Path, what: str = "JSON file", error: type[Exception] = FileFormatError) -> Any:
    """The JSON in ``path``; a missing or unreadable file raises ``error`` (one message argument; the
    caller's own error type, e.g. CheckpointError) naming the file and what it should have been."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} is missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path}: {what} is not valid JSON ({e}); damaged or half-written?") from None


def read_json_object(path: Path, what: str = "JSON file", error: type[Exception] = FileFormatError) -> dict:
    """:func:`read_json` of a file that must hold a JSON object (a list or a number is damage too)."""
    data = read_json(path, what, error)
    if not isinstance(data, dict):
        raise error(f"{path}: {what} must be a JSON object, got a {type(data).__name__}")
    return data


def read_jsonl(path: Path) -> list[Any]:
    """The records of a JSON-lines log. A torn last line (the process was killed, or the disk filled, while
    appending it) is dropped; a bad line before the last is damage, and an error naming the line."""
    path = Path(path)
    if not path.exists():
        return []
    lines = [
        (i, line) for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1) if line.strip()
    ]
    out = []
    for n, (i, line) in enumerate(lines):
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as e:
            if n == len(lines) - 1:
                break
            raise FileFormatError(f"{path}: line {i} is not valid JSON ({e})") from None
    return out
