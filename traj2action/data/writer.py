"""``DatasetWriter``: record episodes into a LeRobot v3.0 dataset, one durable ``save_episode`` at a time.

Commit order of a save: data parquet, then each camera's mp4 (each written to a temp file and
``os.replace``d), then ``meta/episodes`` (the commit point), then ``meta/tasks.parquet``,
``meta/stats.json`` and ``meta/info.json``. Rows or video packets written before a crash but not yet
referenced by ``meta/episodes`` are ignored by the reader and dropped by the next append, so an interrupted
episode loses only itself.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from traj2action import constants as C

from . import layout as L
from . import stats as S
from .errors import DatasetError
from .features import camera_keys, check_value, data_keys, infer_embodiment, normalise_features
from .io import numpy_to_arrow, read_parquet, write_json_atomic, write_parquet_atomic
from .video import append_episode, can_append, default_encoder, video_info

_AUTO = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _mb(path: Path) -> float:
    return path.stat().st_size / 2**20 if path.exists() else 0.0


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes LeRobot's DataFrame: column task_index, index named 'task'."""
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class DatasetWriter:
    """Append episodes to a LeRobot v3.0 dataset. Use :meth:`create` or :meth:`open`, not the constructor."""

    def __init__(self, root: Path, info: dict, tasks: list[str], episodes: list[dict]):
        self.root = Path(root)
        self.info = info
        self.features: dict[str, Any] = info["features"]
        self.fps = float(info["fps"])
        self.embodiment: str = info.get(L.INFO_EMBODIMENT) or infer_embodiment(self.features)
        self.tasks = list(tasks)
        self.episodes = episodes  # rows of meta/episodes, as python dicts
        self._cams = camera_keys(self.features)
        self._data = data_keys(self.features)
        self._user_keys = [k for k in self._data if k not in _AUTO] + self._cams
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffer_task: str | None = None
        self._closed = False
        self._global_stats: dict[str, Any] | None = None

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(
        cls,
        root: str | Path,
        fps: float,
        embodiment: str | None = None,
        features: Mapping[str, Any] | None = None,
        robot_type: str | None = None,
        *,
        chunks_size: int = L.DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = L.DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = L.DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        overwrite: bool = False,
    ) -> DatasetWriter:
        """Start a new, empty dataset at ``root`` (which must not hold one, unless ``overwrite``)."""
        root = Path(root)
        if features is None:
            raise DatasetError(
                root, "features", "features are required (see robot_features / human_features)"
            )
        if (root / L.INFO_PATH).exists() or (root.exists() and any(root.iterdir())):
            if not overwrite:
                raise DatasetError(
                    root,
                    None,
                    "folder exists and is not empty; append with DatasetWriter.open (`sim collect --resume`, "
                    "`record robot`), or delete it with overwrite",
                )
            shutil.rmtree(root)
        if not fps or fps <= 0:
            raise DatasetError(root, "fps", f"fps must be positive, got {fps!r}")
        feats = normalise_features(features, root / L.INFO_PATH)
        inferred = infer_embodiment(feats)
        embodiment = embodiment or inferred
        if embodiment not in C.EMBODIMENTS:
            raise DatasetError(root, "embodiment", f"must be one of {C.EMBODIMENTS}, got {embodiment!r}")
        if embodiment != inferred:
            raise DatasetError(
                root,
                "embodiment",
                f"{embodiment!r} does not fit the features ({'an' if C.ACTION in feats else 'no'} action feature)",
            )
        cams = camera_keys(feats)
        encoder = default_encoder() if cams else None
        for k in cams:
            h, w, _ = feats[k]["shape"]
            if feats[k]["dtype"] == "image":
                raise DatasetError(root, k, "the writer stores cameras as video; use dtype 'video'")
            if h % 2 or w % 2:
                raise DatasetError(root, k, f"video needs even height and width, got {h}x{w}")
            feats[k]["info"] = video_info(h, w, fps, encoder)
        info = {
            "codebase_version": L.CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 0,
            "chunks_size": int(chunks_size),
            "data_files_size_in_mb": data_files_size_in_mb,
            "video_files_size_in_mb": video_files_size_in_mb,
            "fps": int(fps) if float(fps).is_integer() else float(fps),
            "splits": {},
            "data_path": L.DATA_PATH,
            "video_path": L.VIDEO_PATH if cams else None,
            "features": feats,
            L.INFO_EMBODIMENT: embodiment,
        }
        root.mkdir(parents=True, exist_ok=True)
        w = cls(root, info, [], [])
        w._write_meta()
        return w

    @classmethod
    def open(cls, root: str | Path) -> DatasetWriter:
        """Reopen a v3.0 dataset (ours or LeRobot's) to append episodes."""
        from .reader import Dataset

        ds = Dataset(root)
        if ds.version != L.CODEBASE_VERSION:
            raise DatasetError(
                ds.root / L.INFO_PATH,
                "codebase_version",
                f"can only append to {L.CODEBASE_VERSION}, found {ds.version}",
            )
        info = json.loads(json.dumps(ds.info))
        info.setdefault(L.INFO_EMBODIMENT, ds.embodiment)
        info["features"] = normalise_features(info["features"], ds.root / L.INFO_PATH)
        rows = []
        for r in ds._episode_rows:
            row = {k: v for k, v in r.items() if not k.startswith("_")}
            row.update(r.get("_stats") or {})
            rows.append(row)
        w = cls(ds.root, info, list(ds.tasks), rows)
        for k in w._cams:
            if info["features"][k]["dtype"] != "video":
                raise DatasetError(
                    ds.root / L.INFO_PATH, k, "appending to image (non-video) features is not supported"
                )
        w._global_stats = ds.stats_json
        for stale in ds.root.rglob(".*.tmp*"):  # temporary files of a writer that was killed mid-write
            if stale.is_file():
                stale.unlink()
        return w

    # ------------------------------------------------------------------ recording
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(self.episodes[-1]["dataset_to_index"]) if self.episodes else 0

    @property
    def buffered_frames(self) -> int:
        return len(self._buffer)

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame: every feature of the dataset except the index columns, which are added here."""
        if self._closed:
            raise DatasetError(self.root, None, "writer is closed")
        where = f"{self.root} (episode {self.num_episodes}, frame {len(self._buffer)})"
        missing = [k for k in self._user_keys if k not in frame]
        if missing:
            raise DatasetError(where, missing[0], f"frame lacks feature(s) {missing}")
        unknown = [k for k in frame if k not in self.features and k != "task"]
        if unknown:
            raise DatasetError(
                where, unknown[0], f"not a feature of this dataset (features: {self._user_keys})"
            )
        row = {k: check_value(k, self.features[k], frame[k], where) for k in self._user_keys}
        if "task" in frame:
            self._buffer_task = frame["task"]
        if self._cams:
            for k in self._cams:
                row[k] = np.array(row[k], copy=True)
        self._buffer.append(row)

    def discard_episode(self) -> None:
        """Drop the frames buffered since the last save."""
        self._buffer = []
        self._buffer_task = None

    def save_episode(
        self, task: str | None = None, collect_time_s: float | None = None, reset_time_s: float | None = None
    ) -> int:
        """Write the buffered frames as one episode, durably. Returns its episode index.

        ``task`` defaults to the ``"task"`` entry of the frames (LeRobot's ``add_frame`` convention)."""
        if task is None and self._buffer:
            task = self._buffer_task
        if self._closed:
            raise DatasetError(self.root, None, "writer is closed")
        if not self._buffer:
            raise DatasetError(self.root, None, "no frames buffered; add_frame before save_episode")
        if not isinstance(task, str) or not task:
            raise DatasetError(self.root, "task", "each episode needs a non-empty task string")
        for name, v in (("collect_time_s", collect_time_s), ("reset_time_s", reset_time_s)):
            if v is not None and not np.isfinite(v):
                raise DatasetError(self.root, name, f"must be finite or None, got {v!r}")
        ep = self.num_episodes
        n = len(self._buffer)
        start = self.num_frames
        if task not in self.tasks:
            self.tasks.append(task)
        task_index = self.tasks.index(task)
        cols: dict[str, np.ndarray] = {k: np.stack([r[k] for r in self._buffer]) for k in self._user_keys}
        cols["timestamp"] = (np.arange(n) / self.fps).astype(np.float32)
        cols["frame_index"] = np.arange(n, dtype=np.int64)
        cols["episode_index"] = np.full(n, ep, dtype=np.int64)
        cols["index"] = np.arange(start, start + n, dtype=np.int64)
        cols["task_index"] = np.full(n, task_index, dtype=np.int64)

        row: dict[str, Any] = {"episode_index": ep, "tasks": [task], "length": n}
        row.update(self._write_data(cols, start))
        row["dataset_from_index"] = start
        row["dataset_to_index"] = start + n
        for k in self._cams:
            row.update(self._write_video(k, cols[k]))
        ep_stats = {}
        for k in self._data:
            ft = self.features[k]
            vals = cols[k].reshape(n, *ft["shape"]) if ft["shape"] != [1] else cols[k].reshape(n, 1)
            ep_stats[k] = S.feature_stats(vals)
        for k in self._cams:
            ep_stats[k] = S.image_stats(cols[k])
        for k, st in ep_stats.items():
            for s, v in st.items():
                row[f"stats/{k}/{s}"] = np.asarray(v).tolist()
        last_row = self.episodes[-1] if self.episodes else {}
        row["meta/episodes/chunk_index"] = int(last_row.get("meta/episodes/chunk_index", 0))
        row["meta/episodes/file_index"] = int(last_row.get("meta/episodes/file_index", 0))
        row[L.EP_COLLECT_TIME] = None if collect_time_s is None else float(collect_time_s)
        row[L.EP_RESET_TIME] = None if reset_time_s is None else float(reset_time_s)
        self.episodes.append(row)
        try:
            self._write_episodes()
        except BaseException:
            self.episodes.pop()
            raise
        self._buffer = []
        self._buffer_task = None
        # global stats: pooled from the previous global stats and this episode
        prev = self._global_stats
        new = {}
        for k, st in ep_stats.items():
            if prev and k in prev and all(s in prev[k] for s in S.STAT_KEYS):
                new[k] = S.aggregate([prev[k], st])
            else:
                new[k] = st
        self._global_stats = S.to_json(new)
        self._write_meta()
        return ep

    # ------------------------------------------------------------------ files
    def _last_file(self, prefix: str) -> tuple[int, int] | None:
        if not self.episodes:
            return None
        r = self.episodes[-1]
        if f"{prefix}/chunk_index" not in r:
            return None
        return int(r[f"{prefix}/chunk_index"]), int(r[f"{prefix}/file_index"])

    def _next(self, chunk: int, file: int) -> tuple[int, int]:
        cs = int(self.info["chunks_size"])
        return (chunk + 1, 0) if file >= cs - 1 else (chunk, file + 1)

    def _write_data(self, cols: dict[str, np.ndarray], start: int) -> dict[str, int]:
        new = pa.table(
            {
                k: numpy_to_arrow(cols[k], self.features[k]["dtype"], self.features[k]["shape"])
                for k in self._data
            }
        )
        last = self._last_file("data")
        chunk, file = last or (0, 0)
        path = L.file_in(self.root, self.info["data_path"], "data_path", chunk_index=chunk, file_index=file)
        table = new
        if last is not None:
            if _mb(path) >= float(self.info["data_files_size_in_mb"]):
                chunk, file = self._next(chunk, file)
                path = L.file_in(
                    self.root, self.info["data_path"], "data_path", chunk_index=chunk, file_index=file
                )
            else:
                in_file = [
                    e for e in self.episodes if (e["data/chunk_index"], e["data/file_index"]) == (chunk, file)
                ]
                keep = sum(int(e["length"]) for e in in_file)
                old = read_parquet(path).select(self._data).slice(0, keep)
                try:
                    table = pa.concat_tables([old, new.cast(old.schema)])
                except (pa.ArrowInvalid, pa.ArrowTypeError):
                    table = pa.concat_tables([old.cast(new.schema), new])
        write_parquet_atomic(path, table)
        return {"data/chunk_index": chunk, "data/file_index": file}

    def _write_video(self, key: str, frames: np.ndarray) -> dict[str, Any]:
        last = self._last_file(f"videos/{key}")
        chunk, file = last or (0, 0)
        keep_until = None
        fmt = self.info["video_path"] or L.VIDEO_PATH
        path = L.file_in(self.root, fmt, "video_path", video_key=key, chunk_index=chunk, file_index=file)
        if last is not None:
            h, w, _ = self.features[key]["shape"]
            if (
                _mb(path) >= float(self.info["video_files_size_in_mb"])
                or (path.exists() and not can_append(path, h, w))  # e.g. another codec (LeRobot's files)
            ):
                chunk, file = self._next(chunk, file)
                path = L.file_in(
                    self.root, fmt, "video_path", video_key=key, chunk_index=chunk, file_index=file
                )
            else:
                keep_until = float(self.episodes[-1][f"videos/{key}/to_timestamp"])
        t0, t1 = append_episode(path, frames, self.fps, keep_until)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": t0,
            f"videos/{key}/to_timestamp": t1,
        }

    def _write_episodes(self) -> None:
        """Rewrite the meta/episodes file that holds the newest episode (others are left untouched)."""
        last = self.episodes[-1]
        where = (int(last["meta/episodes/chunk_index"]), int(last["meta/episodes/file_index"]))
        rows = [
            r
            for r in self.episodes
            if (int(r["meta/episodes/chunk_index"]), int(r["meta/episodes/file_index"])) == where
        ]
        keys: list[str] = []
        for r in rows:
            for k in r:
                if k not in keys:
                    keys.append(k)
        columns = {}
        for k in keys:
            values = [r.get(k) for r in rows]
            if k == "tasks":
                columns[k] = pa.array(values, pa.list_(pa.string()))
            elif k in (L.EP_COLLECT_TIME, L.EP_RESET_TIME) or k.endswith("timestamp"):
                columns[k] = pa.array(values, pa.float64())
            elif k.endswith(("_index", "/length")) or k in (
                "length",
                "dataset_from_index",
                "dataset_to_index",
            ):
                columns[k] = pa.array(values, pa.int64())
            else:
                columns[k] = pa.array(values)
        path = self.root / L.EPISODES_PATH.format(chunk_index=where[0], file_index=where[1])
        write_parquet_atomic(path, pa.table(columns))

    def _write_meta(self) -> None:
        info = self.info
        info["total_episodes"] = self.num_episodes
        info["total_frames"] = self.num_frames
        info["total_tasks"] = len(self.tasks)
        info["splits"] = {"train": f"0:{self.num_episodes}"} if self.episodes else {}
        write_parquet_atomic(self.root / L.TASKS_PATH, tasks_table(self.tasks))
        if self._global_stats:
            write_json_atomic(self.root / L.STATS_PATH, self._global_stats)
        write_json_atomic(self.root / L.INFO_PATH, info)

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Finalise the metadata. Buffered frames not saved with :meth:`save_episode` are dropped."""
        if self._closed:
            return
        self._buffer = []
        self._write_meta()
        self._closed = True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"DatasetWriter({self.root}, {self.embodiment}, {self.num_episodes} episodes, {self.fps:g} fps)"
        )
