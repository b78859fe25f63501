"""The native format: Parquet, one row per step, the tether header in the schema metadata."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tether.data import host
from tether.data.formats.header import header_json, parse_header
from tether.data.spaces import Discrete
from tether.errors import DatasetError

VECTOR = "fixed_size_list<float32>"  # stands for any list size in the column checks below
BATCH_ROWS = 1 << 17


# The column types tether writes, as NumPy dtypes. Reading goes through the arrays' buffers:
# pyarrow's to_numpy imports pandas where it is installed (Ray Tune installs it), 40 MB of a
# training process's memory for nothing.
DTYPES = {pa.int64(): np.dtype(np.int64), pa.float32(): np.dtype(np.float32), pa.bool_(): np.dtype(bool)}


def _numpy(arr: pa.Array) -> np.ndarray:
    """A primitive Arrow array with no nulls (a column batch, its validity, a flattened list) as a
    NumPy array, read from its buffers (booleans are bit-packed)."""
    data = arr.buffers()[1]
    if arr.type == pa.bool_():
        bits = np.frombuffer(data, np.uint8) if data is not None else np.zeros(0, np.uint8)
        return np.unpackbits(bits, count=arr.offset + len(arr), bitorder="little")[arr.offset:].astype(bool)
    dtype = DTYPES[arr.type]
    return np.frombuffer(data, dtype, count=len(arr), offset=arr.offset * dtype.itemsize)


def _arrow(x: np.ndarray) -> pa.Array:
    """A 1-D NumPy array of a DTYPES type as an Arrow array with no nulls, built from its buffer
    (pa.array checks for pandas objects, importing pandas where it is installed)."""
    x = np.ascontiguousarray(x)
    if x.dtype == bool:
        bits = np.packbits(x, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(x), [None, pa.py_buffer(bits)])
    (kind,) = [t for t, d in DTYPES.items() if d == x.dtype]
    return pa.Array.from_buffers(kind, len(x), [None, pa.py_buffer(x)])


def _vectors(x: np.ndarray, null: np.ndarray | None = None) -> pa.FixedSizeListArray:
    mask = None if null is None else _arrow(null)
    return pa.FixedSizeListArray.from_arrays(_arrow(x.reshape(-1)), x.shape[1], mask=mask)


def write(ds, file: BinaryIO, row_group_rows: int = BATCH_ROWS) -> None:
    last = ds.episode_ends - 1
    is_last = np.zeros(ds.num_steps, dtype=bool)
    is_last[last] = True
    # Fixed-size lists keep child slots even for null rows; Parquet does not store them.
    final = np.zeros_like(ds.observations)
    final[last] = ds.final_observations
    columns = {
        "episode": _arrow(ds.episode_index.astype(np.int64, copy=False)),
        "step": _arrow(
            (np.arange(ds.num_steps) - np.repeat(ds.episode_starts, ds.episode_lengths)).astype(np.int64)
        ),
        "observation": _vectors(ds.observations),
        "action": _arrow(ds.actions) if ds.discrete else _vectors(ds.actions),
        "reward": _arrow(ds.rewards),
        "terminal": _arrow(ds.terminals),
        "timeout": _arrow(ds.timeouts),
        "final_observation": _vectors(final, null=~is_last),
    }
    if ds.behavior_probs is not None:
        columns["behavior_prob"] = _arrow(ds.behavior_probs)
    table = pa.table(columns, metadata={b"tether": header_json(ds).encode()})
    # Dictionaries pay off for the integer columns only; on float columns they made reading a
    # 1M x 17 observation column 4x slower. Page checksums turn a flipped byte into an error on
    # read instead of a wrong number.
    dictionary = ["episode", "step", "action"] if ds.discrete else ["episode", "step"]
    # Row groups of BATCH_ROWS steps: a streamed dataset (tether.data.stream) reads one at a time,
    # so they bound its memory (pyarrow's default of 1 Mi rows held 170 MB of a 17-dim set).
    pq.write_table(table, file, use_dictionary=dictionary, write_page_checksum=True,
                   row_group_size=row_group_rows)


def read(path: Path) -> dict:
    """The Dataset's fields stored in a Parquet file."""
    origin = path.name
    try:
        # pre_buffer off: reading a column's row groups ahead held 110 MB more on a 2M x 17 set
        with pq.ParquetFile(path, page_checksum_verification=True, pre_buffer=False) as pf:
            return _read(pf, origin)
    except (pa.ArrowException, OSError) as e:
        raise unreadable(origin, e) from None
    finally:
        # Arrow's allocator keeps the decoded batches' pages for reuse: on a 1M x 17 set that was
        # 150 MB held after the arrays were copied out. Nothing Arrow-side outlives the read.
        pa.default_memory_pool().release_unused()


def unreadable(origin: str, e: Exception) -> DatasetError:
    """The one-line error for a file pyarrow cannot read."""
    return DatasetError(f"{origin} is not a readable Parquet file: {' '.join(str(e).split()) or type(e).__name__}")


def check_type(name: str, t: pa.DataType, expected: pa.DataType | str, origin: str) -> None:
    """Column `name` of type `t` is what tether writes there (VECTOR: a fixed-size float32 list)."""
    vector = pa.types.is_fixed_size_list(t)
    if not (vector and t.value_type == pa.float32() if expected == VECTOR else t == expected):
        raise DatasetError(f"column {name} must be {expected}, got {t} in {origin}")


def _column(
    pf: pq.ParquetFile,
    name: str,
    expected: pa.DataType | str,
    origin: str,
    present: np.ndarray | None = None,
    into: np.ndarray | None = None,
) -> np.ndarray:
    """One column as a NumPy array of its non-null rows; ``present``: the rows that must be set.

    Decoding a batch at a time keeps peak memory near the size of the result; decoding a whole
    1M x 17 observation column at once peaked at 5x its size.
    """
    schema = pf.schema_arrow
    if name not in schema.names:
        raise DatasetError(f"{origin} has no column {name!r}")
    t = schema.field(name).type
    check_type(name, t, expected, origin)
    vector = pa.types.is_fixed_size_list(t)

    if present is None:
        present = np.ones(pf.metadata.num_rows, dtype=bool)
    rows = int(present.sum())
    dtype = DTYPES[t.value_type if vector else t]
    shape = (rows, t.list_size) if vector else (rows,)
    out = into if into is not None and into.shape == shape and into.dtype == dtype else host.empty(shape, dtype)
    row = filled = 0
    for batch in pf.iter_batches(batch_size=BATCH_ROWS, columns=[name]):
        arr = batch.column(0)
        valid = _numpy(arr.is_valid())
        wrong = np.flatnonzero(valid != present[row : row + len(arr)])
        if len(wrong):
            i = int(wrong[0])
            state, must = ("set", "null") if valid[i] else ("null", "set")
            raise DatasetError(
                f"column {name} is {state} at row {row + i}, where it must be {must}, in {origin}"
            )
        values = _numpy(arr.flatten() if vector else arr.drop_null())
        k = int(valid.sum())
        out[filled : filled + k] = values.reshape(out[filled : filled + k].shape)
        row += len(arr)
        filled += k
    pa.default_memory_pool().release_unused()  # the batches' pages, before the next column's
    return out


def _read(pf: pq.ParquetFile, origin: str) -> dict:
    meta = pf.schema_arrow.metadata or {}
    if b"tether" not in meta:
        raise DatasetError(
            f"{origin} is a Parquet file without tether metadata (schema key 'tether'); "
            f"tether reads only Parquet files it wrote"
        )
    space, metadata = parse_header(meta[b"tether"], origin)

    episode = _column(pf, "episode", pa.int64(), origin)
    n = len(episode)
    change = np.diff(episode)
    down = np.flatnonzero(change < 0)
    if len(down):
        r = int(down[0]) + 1
        raise DatasetError(
            f"column episode decreases at row {r} ({int(episode[r - 1])} then {int(episode[r])}); "
            f"rows must be stored episode by episode in {origin}"
        )
    starts = np.flatnonzero(change) + 1
    starts = np.concatenate([[0], starts]).astype(np.int64) if n else np.zeros(0, np.int64)
    lengths = np.diff(np.append(starts, n))
    step = _column(pf, "step", pa.int64(), origin)
    expected = np.arange(n) - np.repeat(starts, lengths)
    wrong = np.flatnonzero(step != expected)
    if len(wrong):
        r = int(wrong[0])
        raise DatasetError(
            f"column step is {int(step[r])} at row {r}, expected {int(expected[r])}; "
            f"rows must be stored in step order in {origin}"
        )
    is_last = np.zeros(n, dtype=bool)
    is_last[starts + lengths - 1] = True

    probs = None
    if "behavior_prob" in pf.schema_arrow.names:
        probs = _column(pf, "behavior_prob", pa.float32(), origin)
    discrete = isinstance(space, Discrete)
    # observations and final observations as the two halves of one aligned array (tether.data.host):
    # the CPU backend takes it as its device buffer, with no copy on the host
    t = pf.schema_arrow.field("observation").type if "observation" in pf.schema_arrow.names else None
    joint = (host.empty((n + len(starts), t.list_size), np.float32)
             if t is not None and pa.types.is_fixed_size_list(t) and t.value_type == pa.float32() else None)
    observations = _column(pf, "observation", VECTOR, origin, into=None if joint is None else joint[:n])
    return dict(
        observations=observations,
        actions=_column(pf, "action", pa.int64() if discrete else VECTOR, origin),
        rewards=_column(pf, "reward", pa.float32(), origin),
        terminals=_column(pf, "terminal", pa.bool_(), origin),
        timeouts=_column(pf, "timeout", pa.bool_(), origin),
        episode_starts=starts,
        final_observations=_column(pf, "final_observation", VECTOR, origin, present=is_last,
                                   into=None if joint is None else joint[n:]),
        action_space=space,
        behavior_probs=probs,
        metadata=metadata,
        origin=origin,
    )
