"""Small file helpers: atomic writes (temp file + os.replace) and arrow <-> numpy conversion."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from traj2action import files

from . import layout as L
from .errors import DatasetError


def write_json_atomic(path: Path, data: Any) -> None:
    files.write_json_atomic(path, data, indent=4)  # LeRobot's metadata files are indented by 4


def write_parquet_atomic(path: Path, table: pa.Table) -> None:
    with files.atomic_write(path, ".tmp.parquet") as tmp:
        pq.write_table(table, tmp, compression="snappy")


def read_json(path: Path) -> Any:
    if not path.exists():
        raise DatasetError(path, None, "metadata file is missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, None, f"not valid JSON ({e})") from e


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of the dataset at ``root``; it must be a JSON object."""
    path = Path(root) / L.INFO_PATH
    info = read_json(path)
    if not isinstance(info, dict):
        raise DatasetError(path, None, f"must be a JSON object, got a {type(info).__name__}")
    return info


def read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise DatasetError(path, None, "metadata file is missing")
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise DatasetError(path, None, f"line {i + 1} is not valid JSON ({e})") from e
    return rows


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    if not path.exists():
        raise DatasetError(path, None, "parquet file is missing")
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(path, None, f"cannot read parquet (truncated or corrupt?): {e}") from e


_PA = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "int8": pa.int8(),
    "uint8": pa.uint8(),
    "bool": pa.bool_(),
}


def arrow_type(dtype: str) -> pa.DataType:
    try:
        return _PA[dtype]
    except KeyError:
        return pa.from_numpy_dtype(np.dtype(dtype))


def numpy_to_arrow(arr: np.ndarray, dtype: str, shape: list[int]) -> pa.Array:
    """(N, *shape) array -> the arrow column LeRobot's HF features give: scalar for shape (1,),
    fixed-size list for 1-D, nested lists (Array2D/3D storage) for more."""
    n = arr.shape[0]
    t = arrow_type(dtype)
    flat = pa.array(np.ascontiguousarray(arr).reshape(-1), type=t)
    if list(shape) == [1]:
        return flat
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    out = flat
    count = n * int(np.prod(shape))
    for d in reversed(shape):
        count //= d
        offsets = pa.array(np.arange(count + 1, dtype=np.int32) * d)
        out = pa.ListArray.from_arrays(offsets, out)
    return out


def arrow_to_numpy(
    col: pa.ChunkedArray | pa.Array, dtype: str, shape: list[int], path: Path, key: str
) -> np.ndarray:
    """Inverse of :func:`numpy_to_arrow` (accepts list, large_list or fixed-size list nesting)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    n = len(col)
    if col.null_count:
        raise DatasetError(path, key, f"{col.null_count} null values")
    values = col
    depth = 0
    while (
        pa.types.is_list(values.type)
        or pa.types.is_large_list(values.type)
        or pa.types.is_fixed_size_list(values.type)
    ):
        if values.null_count:
            raise DatasetError(path, key, "null values inside lists")
        values = values.flatten()
        depth += 1
    expected_depth = 0 if list(shape) == [1] else len(shape)
    size = int(np.prod(shape))
    if len(values) != n * size or (depth != expected_depth and not (depth == 1 and list(shape) == [1])):
        got = len(values) / n if n else 0
        raise DatasetError(
            path, key, f"expected shape {tuple(shape)} per frame, got {got:g} values at nesting depth {depth}"
        )
    try:
        arr = np.asarray(values.to_numpy(zero_copy_only=False))
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
        raise DatasetError(path, key, f"cannot convert to numpy: {e}") from e
    try:
        want = np.dtype(dtype) if dtype != "bool" else np.dtype(np.bool_)
    except TypeError:
        raise DatasetError(path, key, f"unknown dtype {dtype!r} in meta/info.json") from None
    # A cast that loses the values is refused: floats read as a declared int (or bool) become zeros.
    allowed = {"f": "fiub", "i": "iub", "u": "iub", "b": "b"}.get(want.kind, want.kind)
    if arr.dtype.kind not in allowed:
        raise DatasetError(
            path, key, f"stored as {arr.dtype}, but meta/info.json declares {dtype!r}: refusing a lossy cast"
        )
    return arr.astype(want, copy=False).reshape((n, *shape))
