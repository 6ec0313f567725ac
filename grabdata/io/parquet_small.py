"""Small Parquet tables (a few rows) encoded here, without pyarrow's writer: the one-row ``sequences`` file.

Why: pyarrow's writer has a fixed cost of ~20 µs per column before it encodes
any value (a column writer, encoders and statistics set up per leaf, the
footer built through its metadata objects); the 21-column, one-row
``sequences`` file of every ingested C3D file cost ~0.6 ms of one core that
way (validation, encoding and the write). A table of a few rows is mostly
metadata: each column is one data page of a few bytes. This module computes
those pages in Python and has :mod:`grabdata.io.parquet_encoder` assemble the
file: ~0.17 ms, the write included.

What a file holds, as :func:`grabdata.io.parquet.write_table` would write it
(``pq.read_table`` gives the same schema, field and key-value metadata, types,
nullability and values; duckdb and polars read the same values):

* the schema's columns, REQUIRED or OPTIONAL as its fields' nullability says;
  ``list<T>`` as pyarrow writes it (an outer group annotated LIST, a
  repeated ``list`` group, the leaf ``element``, OPTIONAL when the list's
  item field is nullable, as ``pa.list_`` makes it);
* key-value metadata: the schema's (``grabdata.schema``,
  ``grabdata.version``) and ``ARROW:schema``;
* one row group, one PLAIN data page (v1) per column; float32 columns split
  into byte streams (BYTE_STREAM_SPLIT), as the writer policy wants them;
* min/max statistics where :func:`grabdata.io.parquet.column_options` asks
  for them (scalar columns but float32), byte for byte as parquet-cpp writes
  them: NaNs left out of float bounds (none when every value is NaN), a zero
  minimum written -0.0 and a zero maximum +0.0, a string bound longer than
  :data:`STATISTICS_SIZE_LIMIT` bytes dropped (parquet-cpp's
  ``max_statistics_size``), the deprecated min/max pair for signed sort
  orders, no statistics in a row group of no rows;
* the codec of the caller's choice, named in every column chunk. The default
  is none (:data:`DEFAULT_CODEC`): a one-row table's pages are a few bytes
  each, which a codec cannot shrink much (lz4 made the ``sequences`` file
  33 bytes smaller of 7.5 kB, the footer being most of it), and each page
  through a codec costs ~1-2 µs.

Not written (optional in the format; readers do without): page statistics,
``SizeStatistics`` (pyarrow ≥ 16 adds level histograms and string byte
counts), page indexes, dictionary pages. The bytes differ from pyarrow's; the
same table gives the same bytes.

Supported columns: ``string``, ``int32``, ``int64``, ``float32``, ``float64``,
``bool`` and ``list<string>`` (items nullable or not), at most
:data:`MAX_ROWS` rows. Anything else raises :class:`UnsupportedTable` before
any byte is written; the caller falls back to pyarrow's writer
(:func:`grabdata.io.parquet.write_table`). A table that does not match its
schema raises :class:`~grabdata.errors.SchemaError` naming every problem,
exactly as ``schema.validate`` does (it is what runs then).
"""

from __future__ import annotations

import dataclasses
import os
import struct
from dataclasses import dataclass

import pyarrow as pa

from grabdata import schema as schemas
from grabdata.errors import SchemaError
from grabdata.io import parquet
from grabdata.io import parquet_encoder as pe
from grabdata.io.atomic import atomic_write_buffers

__all__ = ["encode_table", "write_table", "UnsupportedTable", "MAX_ROWS", "STATISTICS_SIZE_LIMIT", "DEFAULT_CODEC"]

# Rows at most: every value goes through a Python loop here (~0.1-0.3 µs each); pyarrow's writer is faster past this.
MAX_ROWS = 4096
# A string min or max longer than this many bytes is not written (parquet-cpp's default max_statistics_size).
STATISTICS_SIZE_LIMIT = 4096
# Schema and codec plans kept (ingest uses one).
PLAN_CACHE_SIZE = 64
# No compression: see the module docstring.
DEFAULT_CODEC = "none"


class UnsupportedTable(ValueError):
    """The table has a column type, null or size this encoder does not write: write it with pyarrow instead."""


_STRING = pe.encode_struct([(1, pe.STRUCT, b"\x00")])  # LogicalType{STRING: StringType{}}
_LIST = pe.encode_struct([(3, pe.STRUCT, b"\x00")])  # LogicalType{LIST: ListType{}}
_PLAIN = (pe.Encoding.RLE, pe.Encoding.PLAIN)  # a chunk's encodings as parquet-cpp lists them: levels' RLE, then the values'
_SPLIT = (pe.Encoding.RLE, pe.Encoding.BYTE_STREAM_SPLIT)
_REQUIRED, _OPTIONAL, _REPEATED = pe.Repetition.REQUIRED, pe.Repetition.OPTIONAL, pe.Repetition.REPEATED

# Arrow type → (kind, Parquet physical type, struct format, signed sort order: the deprecated min/max pair is written)
_SCALARS = {
    pa.string(): ("string", pe.Type.BYTE_ARRAY, None, False),
    pa.int32(): ("int", pe.Type.INT32, "<i", True),
    pa.int64(): ("int", pe.Type.INT64, "<q", True),
    pa.float32(): ("float", pe.Type.FLOAT, "<f", True),
    pa.float64(): ("float", pe.Type.DOUBLE, "<d", True),
    pa.bool_(): ("bool", pe.Type.BOOLEAN, None, True),  # parquet-cpp writes BOOLEAN's pair too
}


@dataclass(frozen=True)
class _Leaf:
    """How one column is encoded: its kind, levels and statistics."""

    name: str
    kind: str  # "string", "int", "float", "bool", "list"
    fmt: str | None  # struct format of one value (int and float)
    width: int  # bytes per value (int and float)
    optional: bool  # the field is nullable
    items_optional: bool  # list: its items are nullable
    max_def: int
    split: bool  # BYTE_STREAM_SPLIT (float32)
    stats: bool  # min/max statistics written


@dataclass(frozen=True)
class _Plan:
    """Everything one schema's files share, built once per schema and codec."""

    schema: schemas.Schema
    arrow: pa.Schema
    layout: pe.FileLayout
    empty: pe.FileLayout  # a file of no rows: its chunks list only the levels' RLE (no page uses PLAIN), as parquet-cpp's do
    leaves: tuple[_Leaf, ...]


_PLANS: dict[tuple[int, str | None], _Plan] = {}


def _plan(schema: schemas.Schema, codec: str | None) -> _Plan:
    """The plan of ``schema`` and ``codec`` (cached; keyed by the schema object, which ``schema.load`` keeps)."""
    plan = _PLANS.get((id(schema), codec))
    if plan is not None and plan.schema is schema:
        return plan
    arrow_schema = schema.arrow(with_partition=False)
    options = parquet.column_options(arrow_schema, schema, codec=codec)
    stats_paths = set(options["write_statistics"])
    leaf_paths = parquet.leaf_paths(arrow_schema)
    columns, leaves, problems = [], [], []
    for f in arrow_schema:
        t = f.type
        parents: tuple[pe.Group, ...] = ()
        items_optional = False
        if pa.types.is_list(t) and t.value_type == pa.string():
            items_optional = t.value_field.nullable
            parents = (pe.Group(f.name, _OPTIONAL if f.nullable else _REQUIRED, pe.ConvertedType.LIST, _LIST),
                       pe.Group("list", _REPEATED))
            kind, physical, fmt, signed = "list", pe.Type.BYTE_ARRAY, None, False
            name, repetition = "element", _OPTIONAL if items_optional else _REQUIRED
        elif t in _SCALARS:
            kind, physical, fmt, signed = _SCALARS[t]
            name, repetition = f.name, _OPTIONAL if f.nullable else _REQUIRED
        else:
            problems.append(f"column {f.name!r} is {t}")
            continue
        is_string = kind in ("string", "list")
        path = ".".join(g.name for g in parents) + ("." if parents else "") + name
        if leaf_paths.get(f.name) != [path]:  # what pyarrow names the leaf; statistics and codecs are keyed by it
            problems.append(f"column {f.name!r}: leaf {path!r}, pyarrow writes {leaf_paths.get(f.name)}")
            continue
        split = path in options["use_byte_stream_split"]
        c = options["compression"][path]
        cid = pe.codec_id(c)
        columns.append(pe.Column(
            name=name, physical=physical, repetition=repetition,
            converted=pe.ConvertedType.UTF8 if is_string else None, logical=_STRING if is_string else None,
            codec=cid, level=options["compression_level"].get(path) if cid == pe.Codec.ZSTD else None,
            signed=signed, encodings=_SPLIT if split else _PLAIN, parents=parents))
        max_def = (1 if f.nullable else 0) + ((1 + items_optional) if kind == "list" else 0)
        leaves.append(_Leaf(f.name, kind, fmt, struct.calcsize(fmt) if fmt else 0, f.nullable, items_optional, max_def, split,
                            path in stats_paths))
    if problems:
        raise UnsupportedTable(f"schema {schema.tag}: not encoded by grabdata.io.parquet_small (string, int32, int64, float32, "
                               f"float64, bool and list<string> columns): " + "; ".join(problems))
    key_value = pe.arrow_key_value(arrow_schema)
    layout = pe.FileLayout(tuple(columns), key_value, pe.CREATED_BY)
    empty = pe.FileLayout(tuple(dataclasses.replace(c, encodings=(pe.Encoding.RLE,)) for c in columns), key_value, layout.created_by)
    if len(_PLANS) >= PLAN_CACHE_SIZE:  # schemas made at run time (tests) must not pile up: a plan holds its schema
        _PLANS.clear()
    plan = _PLANS[(id(schema), codec)] = _Plan(schema, arrow_schema, layout, empty, tuple(leaves))
    return plan


# --- page payloads ------------------------------------------------------------------------------------------------

_PACK_LEN = struct.Struct("<I").pack
_ONE_RUNS = [pe.levels_v1([1] * n, 1) for n in range(65)]  # an OPTIONAL flat column without nulls: one run of 1s


def _plain_strings(data: list[bytes]) -> bytes:
    return b"".join([_PACK_LEN(len(b)) + b for b in data])


def _string_stats(data: list[bytes], null_count: int) -> pe.ChunkStats:
    if not data:
        return pe.ChunkStats(None, None, null_count)
    mn, mx = min(data), max(data)
    limit = STATISTICS_SIZE_LIMIT
    return pe.ChunkStats(mn if len(mn) <= limit else None, mx if len(mx) <= limit else None, null_count)


def _float_stats(values: list, fmt: str, null_count: int) -> pe.ChunkStats:
    finite = [v for v in values if v == v]  # NaN left out
    if not finite:
        return pe.ChunkStats(None, None, null_count)
    mn, mx = min(finite), max(finite)
    return pe.ChunkStats(struct.pack(fmt, -0.0 if mn == 0 else mn), struct.pack(fmt, 0.0 if mx == 0 else mx), null_count)


def _levels(leaf: _Leaf, values: list | None, nulls: int, n: int) -> list:
    """The definition levels of a flat column (none when REQUIRED)."""
    if not leaf.optional:
        return []
    if not nulls and n < len(_ONE_RUNS):
        return [_ONE_RUNS[n]]
    return [pe.levels_v1([0 if v is None else 1 for v in values], 1)]


def _string_column(leaf: _Leaf, arr: pa.Array, n: int):
    values = arr.to_pylist()
    nulls = arr.null_count
    parts = _levels(leaf, values, nulls, n)
    data = [v.encode() for v in values if v is not None] if nulls else [v.encode() for v in values]
    parts.append(_plain_strings(data))
    return n, parts, _string_stats(data, nulls) if leaf.stats else None


def _number_column(leaf: _Leaf, arr: pa.Array, n: int):
    nulls = arr.null_count
    values = arr.to_pylist() if nulls or leaf.stats else None
    parts = _levels(leaf, values, nulls, n)
    w = leaf.width
    off = arr.offset
    buf = arr.buffers()[1]
    raw = memoryview(buf)[off * w:(off + n) * w] if buf is not None else bytes(n * w)  # the values' own bytes: NaN payloads kept
    if nulls:
        raw = b"".join([raw[i * w:(i + 1) * w] for i, v in enumerate(values) if v is not None])
        values = [v for v in values if v is not None]
    if leaf.split:  # byte k of every value, k = 0 .. w - 1
        raw = bytes(raw)
        raw = b"".join([raw[k::w] for k in range(w)])
    parts.append(raw)
    if not leaf.stats:
        return n, parts, None
    if leaf.kind == "float":
        return n, parts, _float_stats(values, leaf.fmt, nulls)
    if not values:
        return n, parts, pe.ChunkStats(None, None, nulls)
    return n, parts, pe.ChunkStats(struct.pack(leaf.fmt, min(values)), struct.pack(leaf.fmt, max(values)), nulls)


def _bool_column(leaf: _Leaf, arr: pa.Array, n: int):
    values = arr.to_pylist()
    nulls = arr.null_count
    parts = _levels(leaf, values, nulls, n)
    if nulls:
        values = [v for v in values if v is not None]
    bits = 0  # bit-packed, least significant bit first
    for i, v in enumerate(values):
        if v:
            bits |= 1 << i
    parts.append(bits.to_bytes((len(values) + 7) // 8, "little"))
    if not leaf.stats:
        return n, parts, None
    if not values:
        return n, parts, pe.ChunkStats(None, None, nulls)
    return n, parts, pe.ChunkStats(b"\x01" if all(values) else b"\x00", b"\x01" if any(values) else b"\x00", nulls)


def _list_column(leaf: _Leaf, arr: pa.Array, n: int):
    """list<string>: repetition levels 0 at a row's first item (or its null or empty list), 1 at the next ones;
    definition levels 0 for a null list, then one more for a list that is there, an item there, its value there."""
    reps: list[int] = []
    defs: list[int] = []
    items: list[bytes] = []
    d_list = 1 if leaf.optional else 0  # definition level of an empty list
    top = leaf.max_def
    for r in arr.to_pylist():
        if not r:  # None (a null list) or []
            reps.append(0)
            defs.append(0 if r is None else d_list)
            continue
        reps.append(0)
        reps += [1] * (len(r) - 1)
        for v in r:
            if v is None:
                if not leaf.items_optional:
                    raise UnsupportedTable(f"column {leaf.name!r}: a null item in a list whose items are not nullable")
                defs.append(d_list + 1)
            else:
                defs.append(top)
                items.append(v.encode())
    parts = [pe.levels_v1(reps, 1), pe.levels_v1(defs, top), _plain_strings(items)]
    return len(defs), parts, _string_stats(items, len(defs) - len(items)) if leaf.stats else None


# each returns (levels, page payload parts, statistics) of one column of n > 0 rows
_ENCODERS = {"string": _string_column, "int": _number_column, "float": _number_column, "bool": _bool_column, "list": _list_column}


def encode_table(table: pa.Table, schema: schemas.Schema, *, codec: str | None = DEFAULT_CODEC) -> list:
    """``table`` validated against ``schema`` (partition keys excluded) and encoded as one Parquet file: a list of buffers.

    codec: a codec name for every column ("none", the default, "lz4",
    "zstd", …) or None for :func:`grabdata.io.parquet.column_options`'
    per-column default. Raises :class:`~grabdata.errors.SchemaError` when the
    table does not match ``schema`` and :class:`UnsupportedTable` when it is
    not one this module encodes (see the module docstring).
    """
    n = table.num_rows
    if n > MAX_ROWS:
        raise UnsupportedTable(f"{n} rows; grabdata.io.parquet_small encodes at most {MAX_ROWS}")
    plan = _plan(schema, codec)
    if not table.schema.equals(plan.arrow):  # names, order, types, nullability: else validate says what differs (or casts)
        table = schema.validate(table, with_partition=False)
    if n == 0:
        asm = pe.Assembler(plan.empty)
        for _ in plan.leaves:
            asm.column(())
        asm.end_row_group(0)
        return asm.finish()
    asm = pe.Assembler(plan.layout)
    PLAIN, BSS = pe.Encoding.PLAIN, pe.Encoding.BYTE_STREAM_SPLIT
    for leaf, col in zip(plan.leaves, table.columns):
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        if arr.null_count and not leaf.optional:
            schema.validate(table, with_partition=False)  # raises, listing every problem
            raise SchemaError(f"column {leaf.name!r} has {arr.null_count} nulls but is not nullable")
        levels, parts, stats = _ENCODERS[leaf.kind](leaf, arr, n)
        asm.single_page(levels, BSS if leaf.split else PLAIN, parts, stats)
    asm.end_row_group(n)
    return asm.finish()


def write_table(table: pa.Table, path: str | os.PathLike[str], schema: schemas.Schema, *, codec: str | None = DEFAULT_CODEC,
                hasher=None) -> None:
    """Encode ``table`` (:func:`encode_table`) and write it atomically; nothing is written when encoding raises.

    ``hasher``: fed the file's bytes (:func:`grabdata.io.atomic.atomic_write_buffers`).
    """
    atomic_write_buffers(path, encode_table(table, schema, codec=codec), hasher=hasher)
