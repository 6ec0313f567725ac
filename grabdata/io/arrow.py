"""Arrow arrays built straight from buffers, without pyarrow's pandas probe.

``pa.array`` (and ``pa.table`` / ``Table.from_pylist`` on Python values) first
asks whether its input is a pandas object, and the first such question imports
pandas with ``pyarrow.compute``: ~0.3 s, paid once by every process that builds
a table. For ``grabdata ingest`` that was a quarter of a one-file run and, in a
pool, the first ~0.25 s of every worker, longer than the 50 small files it
then ingested. The writers' columns are numpy arrays and short lists of
strings whose layout is known, so they are wrapped here as Arrow buffers
(``Array.from_buffers``): the same arrays, the same Parquet bytes, no pandas.
"""

from __future__ import annotations

import array
import itertools
from collections.abc import Mapping, Sequence

import numpy as np
import pyarrow as pa

__all__ = ["numeric", "strings", "dictionary", "string_lists", "column", "empty", "table"]

# Arrow types of the numpy dtypes the writers use (native byte order; booleans are bit-packed in Arrow, so not here).
_TYPES = {np.dtype(k): v for k, v in {
    "int8": pa.int8(), "int16": pa.int16(), "int32": pa.int32(), "int64": pa.int64(),
    "uint8": pa.uint8(), "uint16": pa.uint16(), "uint32": pa.uint32(), "uint64": pa.uint64(),
    "float32": pa.float32(), "float64": pa.float64(),
}.items()}
_DTYPES = {v: k for k, v in _TYPES.items()}


def numeric(values: np.ndarray) -> pa.Array:
    """A 1-D numeric numpy array as an Arrow array without nulls (NaN stays a value), sharing its memory when contiguous."""
    values = np.ascontiguousarray(values)
    if values.ndim != 1:
        raise ValueError(f"numeric columns are 1-D, got shape {values.shape}")
    kind = _TYPES.get(values.dtype)
    if kind is None:
        raise TypeError(f"no Arrow column for numpy dtype {values.dtype} here (one of {sorted(map(str, _TYPES))})")
    return pa.Array.from_buffers(kind, len(values), [None, pa.py_buffer(values)])


def strings(values: Sequence[str]) -> pa.Array:
    """UTF-8 strings (none null) as an Arrow ``string`` array."""
    data = [v.encode() for v in values]
    return pa.Array.from_buffers(pa.string(), len(data), [None, _offsets(map(len, data)), pa.py_buffer(b"".join(data))])


def _offsets(lengths) -> pa.Buffer:
    """int32 offsets 0, l0, l0 + l1, … (a Python array: numpy's call overhead outweighs the few values here)."""
    out = array.array("i", [0])
    out.extend(itertools.accumulate(lengths))
    return pa.py_buffer(out)


def dictionary(indices: np.ndarray, values: Sequence[str]) -> pa.DictionaryArray:
    """``dictionary<int32, string>`` from int32 indices built in range by the caller (Arrow's check is skipped)."""
    return pa.DictionaryArray.from_arrays(numeric(np.asarray(indices, dtype=np.int32)), strings(values), safe=False)


def string_lists(rows: Sequence[Sequence[str]]) -> pa.ListArray:
    """A ``list<string>`` array, one list (none null) per row."""
    offsets = pa.Array.from_buffers(pa.int32(), len(rows) + 1, [None, _offsets(map(len, rows))])
    return pa.ListArray.from_arrays(offsets, strings([s for r in rows for s in r]))


def column(values: Sequence, kind: pa.DataType) -> pa.Array:
    """Python values (none None) as a column of Arrow type ``kind``: a numeric type, ``string`` or ``list<string>``."""
    if kind == pa.string():
        return strings(values)
    if kind == pa.list_(pa.string()):
        return string_lists(values)
    dtype = _DTYPES.get(kind)
    if dtype is None:
        raise TypeError(f"no column of Arrow type {kind} from Python values here")
    return numeric(np.asarray(values, dtype=dtype))


def empty(schema: pa.Schema) -> pa.Table:
    """A table of ``schema`` with no rows (``schema.empty_table()`` asks the pandas question too)."""
    return pa.Table.from_batches([], schema=schema)


def table(columns: Mapping[str, pa.Array]) -> pa.Table:
    """A table of the given columns, in the given order."""
    return pa.Table.from_arrays(list(columns.values()), names=list(columns))
