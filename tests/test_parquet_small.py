"""grabdata.io.parquet_small: small tables encoded without pyarrow's writer read back as pyarrow's files do.

The reference is what :func:`grabdata.io.parquet.write_table` (pyarrow) writes for the same table and schema:
the tables read back (schema, metadata, values; floats bit for bit), the footers (schema elements, key-value
metadata, statistics byte for byte, encodings) and other readers (duckdb, polars).
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ingest import ingest, session
from test_markers_parquet import as_dict, footer

from grabdata import schema as schemas
from grabdata.errors import SchemaError
from grabdata.ingest import stage as ingest_stage
from grabdata.ingest.naming import infer_identity
from grabdata.ingest.tables import sequence_row
from grabdata.io import atomic, parquet, parquet_small
from grabdata.io import parquet_encoder as pe
from grabdata.io.c3d import read_c3d
from grabdata.store import Store

KINDS = ("string", "int32", "int64", "float32", "float64", "bool", "list<string>")
_FLOATS = {"float32": (np.uint32, np.float32, 32), "float64": (np.uint64, np.float64, 64)}


def make_schema(columns: list[tuple[str, str, bool]]) -> schemas.Schema:
    fields = tuple(schemas.Field(name, kind, "m" if kind.startswith("float") else None, nullable, f"the {name} column")
                   for name, kind, nullable in columns)
    return schemas.Schema(table="small", version=1, description="a test table", fields=fields)


def make_table(s: schemas.Schema, columns: dict[str, list], *, offset_rows: int = 0, chunks: int = 1) -> pa.Table:
    """``columns``: name → values (floats as their bit patterns, None for null). ``offset_rows`` leading rows
    are dropped again (the arrays start at an offset); ``chunks`` > 1 splits the columns into chunks."""
    arrow_schema = s.arrow(with_partition=False)
    arrays = []
    for f in arrow_schema:
        values = columns[f.name]
        kind = s._by_name[f.name].type
        values = values[:1] * offset_rows + values if values else [None] * offset_rows
        if kind in _FLOATS:
            bits_t, float_t, _ = _FLOATS[kind]
            bits = np.array([0 if v is None else v for v in values], bits_t)
            arrays.append(pa.array(bits.view(float_t), mask=np.array([v is None for v in values], bool), type=f.type))
        else:
            arrays.append(pa.array(values, f.type))
    table = pa.Table.from_arrays(arrays, schema=arrow_schema).slice(offset_rows)
    if chunks > 1 and table.num_rows > 1:
        cut = table.num_rows // 2
        table = pa.concat_tables([table.slice(0, cut), table.slice(cut)])
    return table


def float_bits(column: pa.ChunkedArray, kind: str) -> list:
    """Each value's bit pattern (None where null): NaN payloads and signs compared, not values."""
    bits_t, float_t, _ = _FLOATS[kind]
    arr = column.combine_chunks()
    data = np.frombuffer(arr.buffers()[1], float_t)[arr.offset:arr.offset + len(arr)].view(bits_t) if len(arr) else []
    return [None if v is None else int(b) for v, b in zip(arr.to_pylist(), data)]


def assert_same_read_back(ours: Path, ref: Path, s: schemas.Schema) -> None:
    a, b = pq.read_table(ref), pq.read_table(ours)
    assert b.schema.equals(a.schema, check_metadata=True)
    assert b.schema.metadata == a.schema.metadata and b.schema.metadata[b"grabdata.schema"] == s.tag.encode()
    for f in a.schema:
        assert b.schema.field(f.name).metadata == f.metadata, f.name
        kind = s._by_name[f.name].type
        if kind in _FLOATS:
            assert float_bits(b[f.name], kind) == float_bits(a[f.name], kind), f.name
        else:
            assert b[f.name].to_pylist() == a[f.name].to_pylist(), f.name
    assert b.num_rows == a.num_rows


def chunk_meta(path: Path) -> tuple[dict, list[dict]]:
    meta = as_dict(footer(path)[0])
    return meta, [c[3] for g in meta[4] for c in g[1]]


def assert_footer_like_pyarrows(ours: Path, ref: Path, codec: int | None = pe.Codec.UNCOMPRESSED) -> None:
    """Schema elements, key-value metadata, column orders and every chunk's type, encodings, path, value count,
    page encoding stats and Statistics (byte for byte: the decoded structs re-encode to the same bytes); every
    chunk's codec is ``codec`` (None: the reference's)."""
    (om, oc), (rm, rc) = chunk_meta(ours), chunk_meta(ref)
    assert om[1] == rm[1] == 2
    assert om[2] == rm[2]  # schema elements: repetition, converted and logical types, list groups
    assert om[3] == rm[3]  # rows
    assert om[5] == rm[5]  # key-value metadata, ARROW:schema included
    assert om[7] == rm[7]  # column orders
    assert len(om[4]) == len(rm[4]) == 1
    for o, r in zip(oc, rc, strict=True):
        name = r[3]
        for key in (1, 2, 3, 5, 13):
            assert o.get(key) == r.get(key), (name, key, o.get(key), r.get(key))
        assert o.get(12) == r.get(12), (name, o.get(12), r.get(12))
        assert o[4] == (r[4] if codec is None else codec), name


def write_both(table: pa.Table, s: schemas.Schema, folder: Path) -> tuple[Path, Path]:
    ref, ours = folder / "ref.parquet", folder / "ours.parquet"
    parquet.write_table(table, ref, s, codec="lz4")
    parquet_small.write_table(table, ours, s)
    return ours, ref


# --- values -----------------------------------------------------------------------------------------------------

_TEXT = st.one_of(st.text(max_size=6), st.text(alphabet="aé€😀\x00z", max_size=4),
                  st.sampled_from(["", "a" * 4096, "b" * 4097, "é" * 2048, "é" * 2048 + "a", "\U0010ffff"]))
_INT32 = st.one_of(st.integers(-2**31, 2**31 - 1), st.sampled_from([-2**31, 2**31 - 1, 0, -1]))
_INT64 = st.one_of(st.integers(-2**63, 2**63 - 1), st.sampled_from([-2**63, 2**63 - 1, 0, -1, 2**31]))


def _float_bits(width: int):
    pack, unpack = {32: ("<f", "<I"), 64: ("<d", "<Q")}[width]
    special = [struct.unpack(unpack, struct.pack(pack, x))[0] for x in (0.0, -0.0, math.inf, -math.inf, math.nan, -math.nan, 1.5, -2.0)]
    special += [0x7FA00000, 0x00000001, 0x7F7FFFFF] if width == 32 else [0x7FF4000000000001, 0x0000000000000001, 0x7FEFFFFFFFFFFFFF]
    return st.one_of(st.sampled_from(special), st.integers(0, 2**width - 1),
                     st.floats(width=width).map(lambda x: struct.unpack(unpack, struct.pack(pack, x))[0]))


_VALUES = {
    "string": _TEXT, "int32": _INT32, "int64": _INT64, "float32": _float_bits(32), "float64": _float_bits(64),
    "bool": st.booleans(), "list<string>": st.lists(st.one_of(st.none(), _TEXT), max_size=4),
}


@st.composite
def tables(draw):
    n_cols = draw(st.integers(1, 6))
    columns = [(f"c{i}", draw(st.sampled_from(KINDS)), draw(st.booleans())) for i in range(n_cols)]
    rows = draw(st.integers(0, 5))
    values = {}
    for name, kind, nullable in columns:
        v = _VALUES[kind]
        values[name] = draw(st.lists(st.one_of(st.none(), v) if nullable else v, min_size=rows, max_size=rows))
    s = make_schema(columns)
    return s, make_table(s, values, offset_rows=draw(st.sampled_from([0, 0, 3])), chunks=draw(st.sampled_from([1, 1, 2])))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(case=tables())
def test_random_tables_read_back_as_pyarrows(tmp_path, case):
    s, table = case
    ours, ref = write_both(table, s, tmp_path)
    assert_same_read_back(ours, ref, s)
    assert_footer_like_pyarrows(ours, ref)


def test_statistics_edges_byte_for_byte(tmp_path):
    """The cases where parquet-cpp's statistics have rules: NaN, ±0, all null, string bounds at the size limit."""
    s = make_schema([("f", "float64", True), ("g", "float32", False), ("t", "string", True), ("u", "string", False),
                     ("b", "bool", True), ("i", "int32", True)])
    nan, neg0, pos0 = (struct.unpack("<Q", struct.pack("<d", x))[0] for x in (math.nan, -0.0, 0.0))
    cases = [
        {"f": [nan, nan], "t": [None, None], "b": [None, None], "i": [None, None], "u": ["a" * 4097, "a" * 4096]},
        {"f": [pos0, None], "t": ["é" * 2048, "é" * 2048 + "a"], "b": [True, True], "i": [5, None], "u": ["", ""]},
        {"f": [neg0, 7 << 52], "t": ["z", None], "b": [False, None], "i": [-1, 2**31 - 1], "u": ["x" * 5000, "b"]},
    ]
    for i, values in enumerate(cases):
        values["g"] = [0x7FC00001, 0]
        folder = tmp_path / str(i)
        folder.mkdir()
        ours, ref = write_both(make_table(s, values), s, folder)
        assert_same_read_back(ours, ref, s)
        assert_footer_like_pyarrows(ours, ref)
    f = pq.ParquetFile(ours).metadata.row_group(0)
    assert not f.column(1).is_stats_set  # float32: no statistics (the writer policy)
    assert struct.pack("<d", f.column(0).statistics.min) == struct.pack("<d", -0.0)


# --- the real sequences row -----------------------------------------------------------------------------------------


def test_ingest_writes_the_sequences_row_as_pyarrow_would(tmp_path):
    session(tmp_path / "capture")
    report = ingest(tmp_path / "root", [tmp_path / "capture"])
    assert len(report.ran) == 3
    root, s = tmp_path / "root", schemas.load("sequences")
    files = sorted((root / "sequences").rglob("*.parquet"))
    assert len(files) == 3
    for f in files:
        written = pq.read_table(f)
        (c3d,) = (tmp_path / "capture").rglob(written["source"][0].as_py())
        table = sequence_row(read_c3d(c3d), infer_identity(c3d), source=c3d.name, source_hash=written["source_hash"][0].as_py())
        ref = tmp_path / "ref.parquet"
        parquet.write_table(table, ref, s, codec="lz4")
        assert_same_read_back(f, ref, s)
        assert_footer_like_pyarrows(f, ref, codec=None)  # ingest's parquet_codec, lz4, as for every table it writes
        assert pq.read_table(f).equals(table)
    assert Store(root).validate() == []
    back = parquet.read_table(root / "sequences", "sequences")
    assert back.num_rows == 3 and set(back["subject"].to_pylist()) == {"s1", "s2"}
    assert sorted(back["processor"].to_pylist()) == ["dec", "intel", "mips"]


def test_the_stage_falls_back_to_pyarrow_when_the_encoder_declines(tmp_path, monkeypatch):
    session(tmp_path / "capture")

    def decline(*args, **kwargs):
        raise parquet_small.UnsupportedTable("not today")

    monkeypatch.setattr(ingest_stage.parquet_small, "write_table", decline)
    ingest(tmp_path / "root", [tmp_path / "capture"])
    files = sorted((tmp_path / "root" / "sequences").rglob("*.parquet"))
    assert len(files) == 3 and pq.read_metadata(files[0]).created_by.startswith("parquet-cpp")
    assert Store(tmp_path / "root").validate() == []


# --- other readers, determinism, atomicity --------------------------------------------------------------------------

MIXED = make_schema([("name", "string", False), ("note", "string", True), ("n", "int32", False), ("big", "int64", True),
                     ("x", "float64", True), ("y", "float32", False), ("ok", "bool", True), ("tags", "list<string>", False),
                     ("maybe", "list<string>", True)])
NAN64 = struct.unpack("<Q", struct.pack("<d", math.nan))[0]
MIXED_VALUES = {
    "name": ["a", "", "ünï €"], "note": [None, "x", ""], "n": [-2**31, 0, 2**31 - 1], "big": [2**63 - 1, None, -2**63],
    "x": [NAN64, None, struct.unpack("<Q", struct.pack("<d", -0.0))[0]], "y": [0x3FC00000, 0x7F800000, 0],
    "ok": [True, None, False], "tags": [["s1", "mug"], [], ["", None]], "maybe": [None, [], ["q"]],
}


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def test_duckdb_and_polars_read_the_same_values(tmp_path):
    ours, ref = write_both(make_table(MIXED, MIXED_VALUES), MIXED, tmp_path)
    assert_same_read_back(ours, ref, MIXED)
    assert_footer_like_pyarrows(ours, ref)
    for reader in (lambda p: duckdb.sql(f"select * from read_parquet('{p}')").fetchall(),
                   lambda p: [tuple(r.values()) for r in pl.read_parquet(p).to_dicts()]):
        got, want = reader(ours), reader(ref)
        assert len(got) == len(want) == 3
        for g, w in zip(got, want):
            assert _same(list(g), list(w)), (g, w)
    assert duckdb.sql(f"select count(*) from read_parquet('{ours}') where n > 0 and name = 'ünï €'").fetchall() == [(1,)]
    empty = make_table(MIXED, {k: [] for k in MIXED_VALUES})
    (tmp_path / "zero").mkdir()
    ours0, ref0 = write_both(empty, MIXED, tmp_path / "zero")
    assert duckdb.sql(f"select count(*) from read_parquet('{ours0}')").fetchall() == [(0,)]
    assert pl.read_parquet(ours0).shape == (0, len(MIXED.fields))
    assert_footer_like_pyarrows(ours0, ref0)


def test_deterministic(tmp_path):
    t = make_table(MIXED, MIXED_VALUES)
    once = b"".join(bytes(b) for b in parquet_small.encode_table(t, MIXED))
    parquet_small._PLANS.clear()
    again = make_table(MIXED, MIXED_VALUES, offset_rows=2, chunks=2)  # other buffers, other chunks: the same table
    assert b"".join(bytes(b) for b in parquet_small.encode_table(again, MIXED)) == once
    parquet_small.write_table(t, tmp_path / "a.parquet", MIXED)
    assert (tmp_path / "a.parquet").read_bytes() == once


def test_codecs_are_honest_and_read_back(tmp_path):
    """Every column chunk names the codec its page went through, as pyarrow's file for that codec does."""
    t = make_table(MIXED, MIXED_VALUES)
    for codec in ("lz4", "zstd", "none", None):
        ref, ours = tmp_path / f"ref-{codec}.parquet", tmp_path / f"{codec}.parquet"
        parquet.write_table(t, ref, MIXED, codec=codec)
        parquet_small.write_table(t, ours, MIXED, codec=codec)
        codecs = [[m.row_group(0).column(i).compression for i in range(m.num_columns)] for m in map(pq.read_metadata, (ours, ref))]
        assert codecs[0] == codecs[1]
        assert_same_read_back(ours, ref, MIXED)
        assert [c[4] for c in chunk_meta(ours)[1]] == [c[4] for c in chunk_meta(ref)[1]]
    assert set(codecs[0]) == {"ZSTD", "LZ4"}  # None: the per-column default of grabdata.io.parquet (lz4 for float32)


def test_an_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    t = make_table(MIXED, MIXED_VALUES)
    target = tmp_path / "seq" / "a.parquet"
    parquet_small.write_table(t, target, MIXED)
    before = target.read_bytes()

    def half_then_fail(fd, buffers):
        os.write(fd, bytes(buffers[0]))
        raise OSError("disk full")

    monkeypatch.setattr(atomic, "write_buffers", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        parquet_small.write_table(make_table(MIXED, {k: v[:1] for k, v in MIXED_VALUES.items()}), target, MIXED)
    assert target.read_bytes() == before and os.listdir(target.parent) == ["a.parquet"]
    with pytest.raises(OSError):
        parquet_small.write_table(t, tmp_path / "fresh" / "b.parquet", MIXED)
    assert os.listdir(tmp_path / "fresh") == []


# --- what is refused ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["uint8", "dictionary<string>", "fixed_size_list<float32, 3>", "list<int32>", "binary"])
def test_unsupported_columns_are_declined_before_writing(tmp_path, kind):
    s = make_schema([("a", "string", False), ("b", kind, False)])
    t = pa.Table.from_arrays([pa.array(["x"]), pa.array([None], s.arrow(with_partition=False).field("b").type)],
                             schema=s.arrow(with_partition=False).remove_metadata())
    with pytest.raises(parquet_small.UnsupportedTable, match=r"column 'b' is"):
        parquet_small.write_table(t, tmp_path / "a.parquet", s)
    assert not (tmp_path / "a.parquet").exists()


def test_too_many_rows_are_declined(tmp_path):
    s = make_schema([("n", "int32", False)])
    t = make_table(s, {"n": list(range(parquet_small.MAX_ROWS + 1))})
    with pytest.raises(parquet_small.UnsupportedTable, match="rows"):
        parquet_small.write_table(t, tmp_path / "a.parquet", s)
    assert not (tmp_path / "a.parquet").exists()
    assert pq.read_table(write_both(t.slice(0, parquet_small.MAX_ROWS), s, tmp_path)[0])["n"].to_pylist() == list(range(parquet_small.MAX_ROWS))


@pytest.mark.parametrize("edit", ["nulls", "nulls under the schema's own fields", "missing", "extra", "type", "order"])
def test_schema_problems_are_reported_as_validate_reports_them(tmp_path, edit):
    t = make_table(MIXED, MIXED_VALUES)
    if edit == "nulls":
        t = t.set_column(0, "name", pa.array(["a", None, "c"]))
    elif edit.startswith("nulls under"):  # the table's schema is the schema's (not-null fields), its arrays hold nulls
        t = make_table(MIXED, {**MIXED_VALUES, "n": [1, None, 3], "tags": [None, [], ["x"]]})
        assert t.schema.equals(MIXED.arrow(with_partition=False))
    elif edit == "missing":
        t = t.drop_columns(["n", "tags"])
    elif edit == "extra":
        t = t.append_column("more", pa.array([1, 2, 3]))
    elif edit == "type":
        t = t.set_column(2, "n", pa.array([1.0, 2.0, 3.0]))
    if edit == "order":  # only the order differs: validate reorders, and the file is the same
        shuffled = t.select(list(reversed(t.column_names)))
        assert parquet_small.encode_table(shuffled, MIXED) == parquet_small.encode_table(t, MIXED)
        return
    with pytest.raises(SchemaError) as want:
        MIXED.validate(t)
    with pytest.raises(SchemaError) as got:
        parquet_small.write_table(t, tmp_path / "a.parquet", MIXED)
    assert str(got.value) == str(want.value)
    assert not (tmp_path / "a.parquet").exists()


def test_large_types_are_cast_as_validate_casts_them(tmp_path):
    s = make_schema([("a", "string", False), ("l", "list<string>", False)])
    t = pa.table({"a": pa.array(["x", "é"], pa.large_string()), "l": pa.array([["p"], []], pa.large_list(pa.large_string()))})
    t = t.set_column(1, "l", t["l"].cast(pa.large_list(pa.string())))
    ours = tmp_path / "a.parquet"
    parquet_small.write_table(t, ours, s)
    assert pq.read_table(ours).to_pylist() == [{"a": "x", "l": ["p"]}, {"a": "é", "l": []}]


# --- the generic encoder pieces this module added ---------------------------------------------------------------------


def test_levels_and_single_page_chunks():
    assert pe.levels_v1([], 1) == b"\x00\x00\x00\x00"
    assert pe.levels_v1([0, 1, 1, 1, 2], 2) == b"\x06\x00\x00\x00\x02\x00\x06\x01\x02\x02"
    assert pe.levels_v1([5] * 300, 5) == b"\x03\x00\x00\x00\xd8\x04\x05"
    cols = (pe.Column("a", pe.Type.INT32, encodings=(3, 0)),
            pe.Column("element", pe.Type.BYTE_ARRAY, pe.Repetition.OPTIONAL, codec=pe.Codec.LZ4_RAW, signed=False, encodings=(3, 0),
                      parents=(pe.Group("b", pe.Repetition.REQUIRED, pe.ConvertedType.LIST), pe.Group("list", pe.Repetition.REPEATED))))
    layout = pe.FileLayout(cols, ((b"k", b"v"),), "test")
    for stats in (None, pe.ChunkStats(b"\x01\x00\x00\x00", b"\x02\x00\x00\x00", 1), pe.ChunkStats(None, b"\x02", 0)):
        general, single = pe.Assembler(layout), pe.Assembler(layout)
        general.column([pe.Page(pe.PageType.DATA_PAGE, 3, 0, b"abcdefghijkl")], stats)
        general.column([pe.Page(pe.PageType.DATA_PAGE, 2, 0, [b"xyzzy" * 30, b"q"])], stats)
        single.single_page(3, 0, memoryview(b"abcdefghijkl"), stats)
        single.single_page(2, 0, [b"xyzzy" * 30, b"q"], stats)
        for a in (general, single):
            a.end_row_group(3)
        assert b"".join(map(bytes, general.finish())) == b"".join(map(bytes, single.finish()))
    assert ".".join(cols[1].path) == "b.list.element"


def test_statistics_without_bounds_equal_the_generic_encoder():
    for mn, mx in ((None, None), (b"a", None), (None, b"z")):
        s = pe.ChunkStats(mn, mx, 4)
        tail = [(3, pe.I64, 4), (5, pe.BINARY, mx), (6, pe.BINARY, mn), (7, pe.BOOL, True if mx is not None else None),
                (8, pe.BOOL, True if mn is not None else None)]
        assert pe.statistics(s, True) == pe.statistics(s, False) == pe.encode_struct(tail)
