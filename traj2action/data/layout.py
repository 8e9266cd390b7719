"""LeRobot on-disk layout constants (v3.0, and the v2.1 names the reader still understands).

The names and defaults follow ``lerobot.datasets.utils`` of the v3.0 codebase.
"""

from __future__ import annotations

from pathlib import Path

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # files per chunk folder
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"

# v2.1
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"
LEGACY_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
LEGACY_TASKS_PATH = "meta/tasks.jsonl"
LEGACY_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
LEGACY_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

# Columns every LeRobot frame table holds (shape (1,) -> a scalar column).
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# Our extras, stored where LeRobot ignores them.
INFO_EMBODIMENT = "embodiment"  # meta/info.json top-level key
EP_COLLECT_TIME = "collect_time_s"  # meta/episodes column
EP_RESET_TIME = "reset_time_s"  # meta/episodes column


def chunk_file(index: int, chunks_size: int) -> tuple[int, int]:
    """Sequential file number -> (chunk_index, file_index)."""
    return index // chunks_size, index % chunks_size


def file_in(root: Path, template: str, field: str, **fields: object) -> Path:
    """``root / template.format(**fields)``, refused unless it lies inside ``root``: the templates come from
    ``meta/info.json`` (``data_path``, ``video_path``), which a hostile or damaged dataset may point at
    ``../`` or an absolute path, and the writer would then overwrite files outside the dataset."""
    from .errors import DatasetError

    info = Path(root) / INFO_PATH
    if not isinstance(template, str):
        raise DatasetError(info, field, f"must be a path template string, got {type(template).__name__}")
    try:
        rel = template.format(**fields)
    except (KeyError, IndexError, ValueError, AttributeError) as err:
        raise DatasetError(info, field, f"bad path template {template!r}: {err!r}") from None
    base = Path(root).resolve()
    path = (base / rel).resolve()
    if not path.is_relative_to(base):
        raise DatasetError(info, field, f"path template {template!r} leads outside the dataset ({path})")
    return path
