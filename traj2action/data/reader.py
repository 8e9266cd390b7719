"""``Dataset``: read a LeRobot dataset (v3.0, written here or by LeRobot, or the older v2.1 layout).

Every non-video column is loaded into memory as numpy (datasets here are small: state, actions and
trajectories); camera frames are decoded on demand, a whole episode at a time, and kept in a
memory-bounded LRU cache (one per process, so each loader worker has its own).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from traj2action import constants as C

from . import layout as L
from .errors import DatasetError
from .features import camera_keys, data_keys, infer_embodiment, normalise_features
from .io import arrow_to_numpy, read_info, read_json, read_jsonl, read_parquet
from .video import decode_range

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")


class FrameCache:
    """LRU of decoded episodes: (video key, episode) -> uint8 (N, H, W, 3), bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self.bytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, key):
        arr = self._items.get(key)
        if arr is not None:
            self._items.move_to_end(key)
            self.hits += 1
        else:
            self.misses += 1
        return arr

    def put(self, key, arr: np.ndarray) -> None:
        if arr.nbytes > self.max_bytes:
            return
        self._items[key] = arr
        self.bytes += arr.nbytes
        while self.bytes > self.max_bytes:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes

    def clear(self) -> None:
        self._items.clear()
        self.bytes = 0


PHYSICAL = (C.STATE, C.ACTION, C.TRAJECTORY_STATE, C.ENVIRONMENT_STATE)  # checked against C.MAX_PHYSICAL


class Dataset:
    """A LeRobot dataset on disk.

    Attributes: ``root``, ``version``, ``info``, ``embodiment``, ``fps``, ``features``, ``robot_type``,
    ``num_episodes``, ``num_frames``, ``tasks`` (list, by task index), ``episodes`` (per-episode dicts).
    """

    def __init__(self, root: str | Path, cache_mb: float = 512):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(self.root, None, "dataset folder does not exist")
        info_path = self.root / L.INFO_PATH
        self.info: dict[str, Any] = read_info(self.root)
        for k in ("codebase_version", "fps", "features"):
            if k not in self.info:
                raise DatasetError(info_path, k, "required key is missing")
        self.version: str = str(self.info["codebase_version"])
        if self.version not in SUPPORTED_VERSIONS:
            raise DatasetError(
                info_path, "codebase_version", f"{self.version!r} is not one of {SUPPORTED_VERSIONS}"
            )
        try:
            self.fps = float(self.info["fps"])
        except (TypeError, ValueError) as e:
            raise DatasetError(info_path, "fps", f"not a number: {self.info['fps']!r}") from e
        if not 0 < self.fps < float("inf"):  # NaN fails this too
            raise DatasetError(
                info_path, "fps", f"must be a positive finite number, got {self.info['fps']!r}"
            )
        self.features: dict[str, Any] = normalise_features(self.info["features"], info_path)
        self.robot_type = self.info.get("robot_type")
        self.embodiment: str = self.info.get(L.INFO_EMBODIMENT) or infer_embodiment(self.features)
        if self.embodiment not in C.EMBODIMENTS:
            raise DatasetError(
                info_path, L.INFO_EMBODIMENT, f"{self.embodiment!r} is not one of {', '.join(C.EMBODIMENTS)}"
            )
        self.camera_keys = camera_keys(self.features)
        self.video_keys = [k for k in self.camera_keys if self.features[k]["dtype"] == "video"]
        self.data_keys = [k for k in data_keys(self.features)]
        self.chunks_size = int(self.info.get("chunks_size", L.DEFAULT_CHUNK_SIZE))
        if self.version == "v3.0":
            self.tasks = self._load_tasks_v3()
            self._episode_rows = self._load_episodes_v3()
        else:
            self.tasks = self._load_tasks_v2()
            self._episode_rows = self._load_episodes_v2()
        self._check_episode_indices()
        self.stats_json = self._load_stats()
        self._columns: dict[str, np.ndarray] | None = None
        self._bounds: np.ndarray | None = None
        self.cache = FrameCache(int(cache_mb * 2**20))

    # ------------------------------------------------------------------ metadata
    def _load_tasks_v3(self) -> list[str]:
        path = self.root / L.TASKS_PATH
        t = read_parquet(path)
        names = t.column_names
        task_col = (
            "task" if "task" in names else ("__index_level_0__" if "__index_level_0__" in names else None)
        )
        if task_col is None or "task_index" not in names:
            raise DatasetError(path, "task", f"expected columns 'task' and 'task_index', found {names}")
        tasks = t.column(task_col).to_pylist()
        idx = t.column("task_index").to_pylist()
        out: list[str | None] = [None] * len(tasks)
        for i, name in zip(idx, tasks, strict=True):
            if i is None or not 0 <= i < len(tasks) or out[i] is not None:
                raise DatasetError(
                    path, "task_index", f"task indices must be 0..{len(tasks) - 1}, found {sorted(idx)}"
                )
            out[i] = name
        return out  # type: ignore[return-value]

    def _load_tasks_v2(self) -> list[str]:
        path = self.root / L.LEGACY_TASKS_PATH
        rows = read_jsonl(path)
        out: dict[int, str] = {}
        for r in rows:
            if "task_index" not in r or "task" not in r:
                raise DatasetError(path, "task_index", f"each line needs task_index and task, got {r}")
            out[int(r["task_index"])] = r["task"]
        if sorted(out) != list(range(len(out))):
            raise DatasetError(
                path, "task_index", f"task indices must be 0..{len(out) - 1}, found {sorted(out)}"
            )
        return [out[i] for i in range(len(out))]

    def _load_episodes_v3(self) -> list[dict]:
        folder = self.root / L.EPISODES_DIR
        paths = sorted(folder.glob("*/*.parquet"))
        if not paths:
            if int(self.info.get("total_episodes", 0)) == 0:
                return []
            raise DatasetError(folder, None, "episode metadata is missing (no parquet file)")
        rows: list[dict] = []
        required = (
            "episode_index",
            "length",
            "dataset_from_index",
            "dataset_to_index",
            "data/chunk_index",
            "data/file_index",
        )
        for p in paths:
            t = read_parquet(p)
            cols = [c for c in t.column_names if not c.startswith("stats/")]
            for k in required:
                if k not in t.column_names:
                    raise DatasetError(p, k, "required episode column is missing")
            for k in self.video_keys:
                for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
                    if f"videos/{k}/{s}" not in t.column_names:
                        raise DatasetError(p, f"videos/{k}/{s}", "required episode column is missing")
            stats_cols = [c for c in t.column_names if c.startswith("stats/")]
            part = t.select(cols).to_pylist()
            if stats_cols:
                st = t.select(stats_cols).to_pylist()
                for r, s in zip(part, st, strict=True):
                    r["_stats"] = s
            for r in part:
                r["_file"] = p
            rows += part
        rows.sort(key=lambda r: r["episode_index"])
        return rows

    def _load_episodes_v2(self) -> list[dict]:
        path = self.root / L.LEGACY_EPISODES_PATH
        rows = read_jsonl(path)
        rows.sort(key=lambda r: r.get("episode_index", -1))
        start = 0
        for r in rows:
            for k in ("episode_index", "length"):
                if k not in r:
                    raise DatasetError(path, k, f"missing in episode line {r}")
            n = int(r["length"])
            r["dataset_from_index"], r["dataset_to_index"] = start, start + n
            start += n
            chunk = int(r["episode_index"]) // self.chunks_size
            r["data/chunk_index"], r["data/file_index"] = chunk, int(r["episode_index"])
            r["_file"] = path
            for k in self.video_keys:
                r[f"videos/{k}/from_timestamp"] = 0.0
                r[f"videos/{k}/to_timestamp"] = n / self.fps
        stats_path = self.root / L.LEGACY_EPISODES_STATS_PATH
        if stats_path.exists():
            by_ep = {int(s["episode_index"]): s.get("stats", {}) for s in read_jsonl(stats_path)}
            for r in rows:
                st = by_ep.get(int(r["episode_index"]))
                if st:
                    r["_stats"] = {f"stats/{k}/{s}": v for k, d in st.items() for s, v in d.items()}
        return rows

    def _check_episode_indices(self) -> None:
        idx = [int(r["episode_index"]) for r in self._episode_rows]
        where = self.root / L.EPISODES_DIR if self.version == "v3.0" else self.root / L.LEGACY_EPISODES_PATH
        if idx != list(range(len(idx))):
            expected = set(range(max(idx) + 1)) if idx else set()
            missing = sorted(expected - set(idx))
            dup = sorted({i for i in idx if idx.count(i) > 1})
            raise DatasetError(
                where,
                "episode_index",
                f"episode indices must be 0..{len(idx) - 1} without gaps; missing {missing[:10]}, duplicated {dup[:10]}",
            )
        prev = 0
        for r in self._episode_rows:
            a, b, n = int(r["dataset_from_index"]), int(r["dataset_to_index"]), int(r["length"])
            if b - a != n or a < prev or n <= 0:
                raise DatasetError(
                    r["_file"],
                    "dataset_from_index",
                    f"episode {r['episode_index']}: [{a}, {b}) does not match length {n} or overlaps the previous episode",
                )
            prev = b
        for r in self._episode_rows:
            for t in r.get("tasks") or []:
                if t not in self.tasks:
                    raise DatasetError(
                        r["_file"], "tasks", f"episode {r['episode_index']} names unknown task {t!r}"
                    )

    def _load_stats(self) -> dict | None:
        p = self.root / L.STATS_PATH
        if not p.exists():
            return None
        return read_json(p)

    def __getstate__(self) -> dict:
        # sent to loader workers: they reload columns lazily and start with an empty frame cache
        state = dict(self.__dict__)
        state["_columns"] = None
        state["_bounds"] = None
        state["cache"] = FrameCache(self.cache.max_bytes)
        return state

    # ------------------------------------------------------------------ properties
    @property
    def num_episodes(self) -> int:
        return len(self._episode_rows)

    @property
    def num_frames(self) -> int:
        return sum(int(r["length"]) for r in self._episode_rows)

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """Per-episode metadata: index, tasks, length, collect/reset times (None when not recorded)."""
        out = []
        for r in self._episode_rows:
            ct, rt = r.get(L.EP_COLLECT_TIME), r.get(L.EP_RESET_TIME)
            out.append(
                {
                    "episode_index": int(r["episode_index"]),
                    "tasks": list(r.get("tasks") or []),
                    "length": int(r["length"]),
                    "dataset_from_index": int(r["dataset_from_index"]),
                    "dataset_to_index": int(r["dataset_to_index"]),
                    L.EP_COLLECT_TIME: None if ct is None else float(ct),
                    L.EP_RESET_TIME: None if rt is None else float(rt),
                }
            )
        return out

    def episode_length(self, k: int) -> int:
        return int(self._row(k)["length"])

    def episode_task(self, k: int) -> str:
        tasks = self._row(k).get("tasks") or []
        if tasks:
            return tasks[0]
        # LeRobot v2.0 stores the task per frame only
        ti = int(self.episode(k, keys=["task_index"])["task_index"][0])
        return self.tasks[ti]

    def _row(self, k: int) -> dict:
        if not 0 <= k < self.num_episodes:
            raise IndexError(f"{self.root}: episode {k} out of range 0..{self.num_episodes - 1}")
        return self._episode_rows[k]

    # ------------------------------------------------------------------ frame data
    def _data_files(self) -> list[tuple[Path, list[dict]]]:
        files: dict[Path, list[dict]] = {}
        for r in self._episode_rows:
            if self.version == "v3.0":
                p = L.file_in(
                    self.root,
                    self.info.get("data_path", L.DATA_PATH),
                    "data_path",
                    chunk_index=int(r["data/chunk_index"]),
                    file_index=int(r["data/file_index"]),
                )
            else:
                ep = int(r["episode_index"])
                p = L.file_in(
                    self.root,
                    self.info.get("data_path", L.LEGACY_DATA_PATH),
                    "data_path",
                    episode_chunk=ep // self.chunks_size,
                    episode_index=ep,
                )
            files.setdefault(p, []).append(r)
        return list(files.items())

    def _load(self) -> None:
        if self._columns is not None:
            return
        keys = self.data_keys
        parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
        bounds = np.zeros((self.num_episodes, 2), np.int64)
        pos = 0
        for path, eps in self._data_files():
            t = read_parquet(path)
            for k in keys:
                if k not in t.column_names:
                    raise DatasetError(path, k, f"column is missing (columns: {t.column_names})")
            ep_col = arrow_to_numpy(t.column("episode_index"), "int64", [1], path, "episode_index").reshape(
                -1
            )
            fi_col = arrow_to_numpy(t.column("frame_index"), "int64", [1], path, "frame_index").reshape(-1)
            rows = []
            for r in eps:
                e = int(r["episode_index"])
                sel = np.flatnonzero(ep_col == e)
                if len(sel) != int(r["length"]):
                    what = (
                        "truncated data file?"
                        if len(sel) < int(r["length"])
                        else "duplicated or foreign rows?"
                    )
                    raise DatasetError(
                        path,
                        "episode_index",
                        f"episode {e} has {len(sel)} rows, metadata says {r['length']} ({what})",
                    )
                sel = sel[np.argsort(fi_col[sel], kind="stable")]
                if not np.array_equal(fi_col[sel], np.arange(len(sel))):
                    raise DatasetError(
                        path, "frame_index", f"episode {e}'s frame indices are not 0..{len(sel) - 1}"
                    )
                bounds[e] = (pos, pos + len(sel))
                pos += len(sel)
                rows.append(sel)
            take_np = np.concatenate(rows) if rows else np.zeros(0, np.int64)
            take = pa.array(take_np, pa.int64())
            t = t.select(keys).take(take)
            for k in keys:
                ft = self.features[k]
                arr = arrow_to_numpy(t.column(k), ft["dtype"], ft["shape"], path, k)
                if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                    bad = np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(1))[0]
                    row = int(take_np[bad])
                    raise DatasetError(path, k, f"NaN or inf at row {row} (episode {int(ep_col[row])})")
                if k in PHYSICAL and len(arr) and np.abs(arr).max() > C.MAX_PHYSICAL:
                    bad = np.flatnonzero((np.abs(arr.reshape(len(arr), -1)) > C.MAX_PHYSICAL).any(1))[0]
                    row = int(take_np[bad])
                    raise DatasetError(
                        path,
                        k,
                        f"|value| > {C.MAX_PHYSICAL:g} at row {row} (episode {int(ep_col[row])}): not metres or "
                        "radians; a damaged or foreign file",
                    )
                parts[k].append(arr)
        cols = {}
        for k in keys:
            ft = self.features[k]
            if parts[k]:
                cols[k] = np.concatenate(parts[k])
            else:
                cols[k] = np.zeros(
                    (0, *ft["shape"]), np.dtype(ft["dtype"]) if ft["dtype"] != "bool" else bool
                )
            if ft["shape"] == [1]:
                cols[k] = cols[k].reshape(-1)
        self._columns = cols
        self._bounds = bounds

    def column(self, key: str) -> np.ndarray:
        """One non-video feature over every frame, episode after episode: (num_frames, *shape)."""
        self._load()
        if key not in self._columns:
            raise KeyError(f"{self.root}: no non-video feature {key!r}; features: {self.data_keys}")
        return self._columns[key]

    def episode_bounds(self) -> np.ndarray:
        """(num_episodes, 2) [start, end) row ranges into :meth:`column` arrays."""
        self._load()
        return self._bounds

    def episode(self, k: int, keys: list[str] | None = None) -> dict[str, np.ndarray]:
        """Every non-video column of episode ``k``, frame-ordered."""
        self._row(k)
        self._load()
        a, b = self._bounds[k]
        return {key: self._columns[key][a:b] for key in (keys or self.data_keys)}

    # ------------------------------------------------------------------ video
    def video_path(self, key: str, k: int) -> Path:
        r = self._row(k)
        if self.version == "v3.0":
            return L.file_in(
                self.root,
                self.info.get("video_path") or L.VIDEO_PATH,
                "video_path",
                video_key=key,
                chunk_index=int(r[f"videos/{key}/chunk_index"]),
                file_index=int(r[f"videos/{key}/file_index"]),
            )
        return L.file_in(
            self.root,
            self.info.get("video_path") or L.LEGACY_VIDEO_PATH,
            "video_path",
            episode_chunk=k // self.chunks_size,
            video_key=key,
            episode_index=k,
        )

    def video_span(self, key: str, k: int) -> tuple[Path, float, float]:
        """Where episode ``k`` of camera ``key`` lies: its video file and the first and end timestamps (s)
        within it (v2.1 files hold one episode: from 0 to its length)."""
        r = self._row(k)
        start = float(r.get(f"videos/{key}/from_timestamp") or 0.0)
        end = r.get(f"videos/{key}/to_timestamp")
        return (
            self.video_path(key, k),
            start,
            float(end) if end is not None else start + r["length"] / self.fps,
        )

    def episode_frames(self, key: str, k: int) -> np.ndarray:
        """All decoded frames of camera ``key`` in episode ``k``: uint8 (length, H, W, 3), cached."""
        if key not in self.camera_keys:
            raise KeyError(f"{self.root}: no camera {key!r}; cameras: {self.camera_keys}")
        cached = self.cache.get((key, k))
        if cached is not None:
            return cached
        r = self._row(k)
        n = int(r["length"])
        if self.features[key]["dtype"] == "image":
            frames = self._image_frames(key, k)
        else:
            path = self.video_path(key, k)
            t0 = float(r[f"videos/{key}/from_timestamp"])
            frames = decode_range(path, t0, t0 + n / self.fps, self.fps, key)
            h, w, _ = self.features[key]["shape"]
            if frames.shape[1:3] != (h, w):
                raise DatasetError(
                    path, key, f"video frames are {frames.shape[2]}x{frames.shape[1]}, info.json says {w}x{h}"
                )
        frames.setflags(write=False)
        self.cache.put((key, k), frames)
        return frames

    def _image_frames(self, key: str, k: int) -> np.ndarray:
        import cv2

        self._load()
        path = self._data_files()[0][0]
        for p, eps in self._data_files():
            if any(int(e["episode_index"]) == k for e in eps):
                path = p
        t = read_parquet(path, columns=[key, "episode_index", "frame_index"])
        ep = np.asarray(t.column("episode_index").to_numpy())
        sel = np.flatnonzero(ep == k)
        sel = sel[np.argsort(np.asarray(t.column("frame_index").to_numpy())[sel])]
        out = []
        for item in t.column(key).take(pa.array(sel)).to_pylist():
            data = item["bytes"] if isinstance(item, dict) else item
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise DatasetError(path, key, f"cannot decode an image of episode {k}")
            out.append(img[..., ::-1])
        return np.stack(out)

    def frames(self, key: str, k: int, indices=None) -> np.ndarray:
        """Decoded frames of camera ``key`` in episode ``k`` at ``indices`` (all when None): uint8 (N, H, W, 3)."""
        if indices is None:
            return self.episode_frames(key, k)
        n = self.episode_length(k)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"{self.root}: frame indices out of range 0..{n - 1} for episode {k}")
        cached = self.cache.get((key, k))
        if cached is not None:
            return cached[idx]
        h, w, _ = self.features.get(key, {"shape": [0, 0, 3]})["shape"]
        if key not in self.video_keys or n * h * w * 3 <= self.cache.max_bytes // 4 or not idx.size:
            return self.episode_frames(key, k)[idx]
        # an episode too large to cache: decode just the span asked for (seek to the keyframe before it)
        r = self._row(k)
        t0 = float(r[f"videos/{key}/from_timestamp"])
        lo, hi = int(idx.min()), int(idx.max()) + 1
        span = decode_range(self.video_path(key, k), t0 + lo / self.fps, t0 + hi / self.fps, self.fps, key)
        return span[idx - lo]

    # ------------------------------------------------------------------ summary
    def task_summary(self) -> list[dict[str, Any]]:
        """Per task: demos, collect and reset minutes, seconds per demo (None where times are unknown)."""
        by: dict[str, list[dict]] = {}
        for e in self.episodes:
            task = e["tasks"][0] if e["tasks"] else self.episode_task(e["episode_index"])
            by.setdefault(task, []).append(e)
        out = []
        for task, eps in by.items():
            ct = [e[L.EP_COLLECT_TIME] for e in eps]
            rt = [e[L.EP_RESET_TIME] for e in eps]
            known_c = None if any(v is None for v in ct) else sum(ct)
            known_r = None if any(v is None for v in rt) else sum(rt)
            total = None if known_c is None or known_r is None else known_c + known_r
            out.append(
                {
                    "task": task,
                    "demos": len(eps),
                    "frames": sum(e["length"] for e in eps),
                    "collect_min": None if known_c is None else known_c / 60,
                    "reset_min": None if known_r is None else known_r / 60,
                    "seconds_per_demo": None if total is None else total / len(eps),
                }
            )
        return out

    def summary(self) -> dict[str, Any]:
        return {
            "root": str(self.root),
            "codebase_version": self.version,
            "embodiment": self.embodiment,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "episodes": self.num_episodes,
            "frames": self.num_frames,
            "tasks": list(self.tasks),
            "features": {
                k: {"dtype": ft["dtype"], "shape": list(ft["shape"])} for k, ft in self.features.items()
            },
            "per_task": self.task_summary(),
        }

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.root)!r}, {self.version}, {self.embodiment}, {self.num_episodes} episodes, "
            f"{self.num_frames} frames, {self.fps:g} fps)"
        )
