"""The markers Parquet encoder: files that read back as the reference (pyarrow-written) file's table.

The reference is today's path: ``markers_table`` per row group written by
``grabdata.io.parquet.write_row_groups``. Float columns are compared by their
bits (``Table.equals`` treats NaN as unequal to itself).
"""

from __future__ import annotations

import dataclasses
import os
import struct
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grabdata import schema
from grabdata.errors import SchemaError
from grabdata.ingest import markers_parquet as mp
from grabdata.ingest.tables import markers_row_groups, markers_table
from grabdata.io import atomic, parquet
from grabdata.io import parquet_encoder as pe
from grabdata.io.c3d import C3DRecording, read_c3d
from grabdata.io.c3d_writer import write_c3d

SEQ = "s1_mug_pass_1"


# --- fixtures ------------------------------------------------------------------------------------------------------


def recording(T: int, M: int, *, seed: int = 0, prefixes=("",), missing: float = 0.1, masks: str = "random",
              rate: float = 120.0) -> C3DRecording:
    """A recording as the reader returns it: points a strided view of (T, M, 4) words, NaN where missing."""
    rng = np.random.default_rng(seed)
    words = rng.normal(0.0, 0.5, (T, M, 4)).astype(np.float32)
    points = words[:, :, :3]
    residuals = np.abs(rng.normal(0.0, 1e-3, (T, M))).astype(np.float32)
    gone = rng.random((T, M)) < missing
    points[gone] = np.nan
    residuals[gone] = np.nan
    if masks == "random":
        cam = rng.integers(0, 256, (T, M), dtype=np.uint8)
    elif masks == "constant":
        cam = np.full((T, M), 7, np.uint8)
    else:
        cam = np.zeros((T, M), np.uint8)
    cam[gone] = 0 if masks != "constant" else cam[gone]
    subjects = tuple(prefixes[i % len(prefixes)] for i in range(M))
    markers = tuple(f"M{(i * 7) % max(M, 1):02d}" for i in range(M))  # shuffled names; the same name under two prefixes
    labels = tuple(f"{s}:{m}" if s else m for s, m in zip(subjects, markers))
    return C3DRecording(path="x.c3d", labels=labels, subjects=subjects, markers=markers, points=points, residuals=residuals,
                        camera_masks=cam, rate=rate, first_frame=1, processor="intel", storage="float", units="m", scale=-1.0)


def write_reference(rec: C3DRecording, path: Path, rows: int = parquet.ROW_GROUP_ROWS, codec: str | None = "lz4") -> Path:
    groups = markers_row_groups(rec, rows)
    parquet.write_row_groups((markers_table(rec, SEQ, *g) for g in groups), path, schema.load("markers"), codec=codec)
    return path


def write_ours(rec: C3DRecording, path: Path, rows: int = parquet.ROW_GROUP_ROWS, codec: str | None = "lz4", page_rows: int = mp.PAGE_ROWS) -> Path:
    path.write_bytes(b"".join(bytes(b) for b in mp.encode_markers(rec, SEQ, row_group_rows=rows, codec=codec, page_rows=page_rows)))
    return path


def assert_same_table(a: pa.Table, b: pa.Table) -> None:
    assert a.schema.equals(b.schema, check_metadata=True), (a.schema, b.schema)
    assert a.num_rows == b.num_rows
    for name in a.column_names:
        x, y = a[name], b[name]
        if pa.types.is_floating(x.type):
            assert np.array_equal(x.to_numpy().view(np.uint8), y.to_numpy().view(np.uint8)), name
        else:
            assert x.equals(y), name


def decoded(table: pa.Table) -> pa.Table:
    """Dictionary columns decoded to strings (two readers' dictionaries need not be laid out alike)."""
    cols = [c.combine_chunks().dictionary_decode() if pa.types.is_dictionary(c.type) else c.combine_chunks() for c in table.columns]
    return pa.table(cols, names=table.column_names)


def assert_same_values(a: pa.Table, b: pa.Table) -> None:
    a, b = decoded(a), decoded(b)
    assert a.column_names == b.column_names and a.num_rows == b.num_rows
    for name in a.column_names:
        x, y = a[name], b[name]
        assert x.type == y.type, name
        if pa.types.is_floating(x.type):
            assert np.array_equal(x.to_numpy(zero_copy_only=False), y.to_numpy(zero_copy_only=False), equal_nan=True), name
        else:
            assert x.equals(y), name


# --- a Thrift compact decoder (tests only): keeps each field's type, so a decoded struct can be re-encoded -------


def _varint(b: bytes, i: int) -> tuple[int, int]:
    r = s = 0
    while True:
        c = b[i]
        i += 1
        r |= (c & 0x7F) << s
        s += 7
        if not c & 0x80:
            return r, i


def _unzig(n: int) -> int:
    return (n >> 1) ^ -(n & 1)


def _read_value(b: bytes, i: int, t: int):
    if t in (pe.I16, pe.I32, pe.I64):
        v, i = _varint(b, i)
        return _unzig(v), i
    if t == pe.BYTE:
        return struct.unpack_from("<b", b, i)[0], i + 1
    if t == pe.DOUBLE:
        return struct.unpack_from("<d", b, i)[0], i + 8
    if t == pe.BINARY:
        n, i = _varint(b, i)
        return bytes(b[i:i + n]), i + n
    if t == pe.LIST:
        h = b[i]
        i += 1
        n, et = h >> 4, h & 15
        if n == 15:
            n, i = _varint(b, i)
        items = []
        for _ in range(n):
            if et in (1, 2):
                items.append(b[i] == 1)
                i += 1
            else:
                v, i = _read_value(b, i, et)
                items.append(v)
        return (pe.BOOL if et in (1, 2) else et, items), i
    if t == pe.STRUCT:
        return read_struct(b, i)
    raise ValueError(t)


def read_struct(b: bytes, i: int = 0) -> tuple[list, int]:
    """``[(field id, type, value)]`` of the struct at ``b[i:]`` and the offset after it."""
    fields, last = [], 0
    while True:
        h = b[i]
        i += 1
        if h == 0:
            return fields, i
        t, d = h & 15, h >> 4
        if d:
            fid = last + d
        else:
            v, i = _varint(b, i)
            fid = _unzig(v)
        if t in (1, 2):
            fields.append((fid, pe.BOOL, t == 1))
        else:
            v, i = _read_value(b, i, t)
            fields.append((fid, t, v))
        last = fid


def as_dict(fields) -> dict:
    """A decoded struct as nested ``{field id: value}`` (lists of structs as lists of dicts)."""
    out = {}
    for fid, t, v in fields:
        if t == pe.STRUCT:
            v = as_dict(v)
        elif t == pe.LIST:
            et, items = v
            v = [as_dict(x) for x in items] if et == pe.STRUCT else items
        out[fid] = v
    return out


def footer(path: Path) -> tuple[list, bytes]:
    data = path.read_bytes()
    n = struct.unpack("<I", data[-8:-4])[0]
    fields, end = read_struct(data, len(data) - 8 - n)
    assert end == len(data) - 8
    return fields, data[len(data) - 8 - n:len(data) - 8]


# --- Thrift compact encoding ----------------------------------------------------------------------------------------


def test_varint_and_zigzag_vectors():
    assert [pe.varint(n) for n in (0, 1, 127, 128, 300, 16383, 16384, 2**32)] == [
        b"\x00", b"\x01", b"\x7f", b"\x80\x01", b"\xac\x02", b"\xff\x7f", b"\x80\x80\x01", b"\x80\x80\x80\x80\x10"]
    assert [pe.zigzag(n) for n in (0, -1, 1, -2, 2, 2147483647, -2147483648)] == [0, 1, 2, 3, 4, 4294967294, 4294967295]


def test_encode_struct_known_bytes():
    # field 1 i32 = 2 (delta 1), field 3 binary "ab" (delta 2), field 20 i64 = -1 (long form), bool, list<i32>, nested, stop
    got = pe.encode_struct([(1, pe.I32, 2), (3, pe.BINARY, b"ab"), (20, pe.I64, -1), (21, pe.BOOL, False),
                            (22, pe.LIST, (pe.I32, [1, 2, 3])), (23, pe.STRUCT, [(1, pe.BYTE, -2)]), (24, pe.I32, None)])
    assert got == b"\x15\x04\x28\x02ab\x06\x28\x01\x12\x19\x35\x02\x04\x06\x1c\x13\xfe\x00\x00"
    long_list = pe.encode_struct([(1, pe.LIST, (pe.I32, list(range(15))))])
    assert long_list[:3] == b"\x19\xf5\x0f"


def test_specialised_structs_equal_the_generic_encoder():
    for raw, comp, n, enc in [(0, 0, 0, 0), (5, 9, 20000, 8), (1 << 20, 70000, 1 << 18, 9)]:
        assert pe.data_page_header(raw, comp, n, enc) == pe.encode_struct([
            (1, pe.I32, 0), (2, pe.I32, raw), (3, pe.I32, comp),
            (5, pe.STRUCT, [(1, pe.I32, n), (2, pe.I32, enc), (3, pe.I32, 3), (4, pe.I32, 3)])])
        assert pe.dictionary_page_header(raw, comp, n, enc) == pe.encode_struct([
            (1, pe.I32, 2), (2, pe.I32, raw), (3, pe.I32, comp), (7, pe.STRUCT, [(1, pe.I32, n), (2, pe.I32, enc)])])
    s = pe.ChunkStats(b"\x01\x00\x00\x00", b"\x02\x00\x00\x00", 3)
    tail = [(3, pe.I64, 3), (5, pe.BINARY, s.max), (6, pe.BINARY, s.min), (7, pe.BOOL, True), (8, pe.BOOL, True)]
    assert pe.statistics(s, True) == pe.encode_struct([(1, pe.BINARY, s.max), (2, pe.BINARY, s.min)] + tail)
    assert pe.statistics(s, False) == pe.encode_struct(tail)


def test_pyarrows_own_footer_reencodes_to_its_bytes(tmp_path):
    """The encoder writes every construct of a real footer exactly as parquet-cpp does."""
    ref = write_reference(recording(30, 5, prefixes=("s1", "")), tmp_path / "ref.parquet", rows=50)
    fields, raw = footer(ref)
    assert pe.encode_struct(fields) == raw


# --- the file -------------------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(T=st.integers(0, 50), M=st.integers(0, 20), seed=st.integers(0, 2**16),
       prefixes=st.sampled_from([("",), ("s1",), ("s1", "mug", ""), ("b", "a")]),
       missing=st.sampled_from([0.0, 0.3, 1.0]), masks=st.sampled_from(["random", "constant", "zero"]),
       rows=st.sampled_from([1, 7, 64, parquet.ROW_GROUP_ROWS]), page_rows=st.sampled_from([1, 5, 40, mp.PAGE_ROWS]),
       codec=st.sampled_from(["lz4", "lz4", None, "none", "zstd"]))
def test_reads_back_as_the_reference(tmp_path, T, M, seed, prefixes, missing, masks, rows, page_rows, codec):
    rec = recording(T, M, seed=seed, prefixes=prefixes, missing=missing, masks=masks)
    ref = write_reference(rec, tmp_path / "ref.parquet", rows, codec)
    ours = write_ours(rec, tmp_path / "ours.parquet", rows, codec, page_rows)
    assert_same_table(pq.read_table(ref), pq.read_table(ours))
    a, b = pq.read_metadata(ref), pq.read_metadata(ours)
    assert [a.row_group(i).num_rows for i in range(a.num_row_groups)] == [b.row_group(i).num_rows for i in range(b.num_row_groups)]
    assert b.num_row_groups == len(markers_row_groups(rec, rows))
    for g in range(b.num_row_groups):
        for i in range(b.num_columns):
            assert a.row_group(g).column(i).compression == b.row_group(g).column(i).compression
    check_statistics(ours)
    assert statistics_of(ours) == statistics_of(ref)  # byte for byte as parquet-cpp writes them (-0.0 minima included)


def statistics_of(path: Path) -> list[dict]:
    """Every non-empty row group's Statistics structs by column name, as decoded from the footer."""
    meta = as_dict(footer(path)[0])
    return [{c[3][3][0]: c[3].get(12) for c in group[1]} for group in meta[4] if group[3]]


def check_statistics(path: Path) -> None:
    """min/max of frame, time and camera_mask in every non-empty row group, right; none for the other columns."""
    f = pq.ParquetFile(path)
    for g in range(f.metadata.num_row_groups):
        group = f.metadata.row_group(g)
        if group.num_rows == 0:
            continue
        values = f.read_row_group(g)
        for i in range(group.num_columns):
            col = group.column(i)
            name = col.path_in_schema
            if name in ("frame", "time", "camera_mask"):
                assert col.is_stats_set and col.statistics.has_min_max, name
                v = values[name].to_numpy()
                assert col.statistics.min == v.min() and col.statistics.max == v.max(), name
                assert col.statistics.null_count == 0
            else:
                assert not (col.is_stats_set and col.statistics.has_min_max), name


def test_a_real_c3d_file_through_every_reader(tmp_path):
    """A file from the C3D reader (points a strided view) reads the same in pyarrow, grabdata, duckdb and polars."""
    rng = np.random.default_rng(3)
    T, M = 130, 11
    pts = rng.normal(0, 300, (T, M, 3))
    pts[rng.random((T, M)) < 0.2] = np.nan
    labels = [f"s1:RTH{i}" for i in range(6)] + [f"mug:P{i}" for i in range(4)] + ["FLOOR"]
    path = write_c3d(tmp_path / "a.c3d", pts, labels, 100.0, camera_masks=rng.integers(0, 128, (T, M)))
    rec = read_c3d(path)
    part = Path("markers", "subject=s1", "object=mug", "intent=pass", f"{SEQ}.parquet")
    (tmp_path / "ref" / part).parent.mkdir(parents=True)
    ref = write_reference(rec, tmp_path / "ref" / part, rows=300)
    ours = tmp_path / "ours" / part
    mp.write_markers(rec, SEQ, ours, row_group_rows=300)
    assert_same_table(pq.read_table(ref), pq.read_table(ours))
    assert_same_table(parquet.read_table(ref, "markers"), parquet.read_table(ours, "markers"))
    whole = parquet.read_table(tmp_path / "ours" / "markers", "markers")
    assert_same_table(parquet.read_table(tmp_path / "ref" / "markers", "markers"), whole)
    assert whole.column("subject").to_pylist() == ["s1"] * (T * M)
    sql = "select * from read_parquet('{}') order by frame, marker, model"
    assert_same_values(duckdb.sql(sql.format(ref)).to_arrow_table(), duckdb.sql(sql.format(ours)).to_arrow_table())
    assert_same_values(pl.read_parquet(ref).to_arrow(), pl.read_parquet(ours).to_arrow())
    # statistics prune: duckdb and pyarrow skip the row groups outside a frame or time range
    assert duckdb.sql(f"select count(*) from read_parquet('{ours}') where frame = 77").fetchall()[0][0] == M
    t = 90 / 100.0
    assert duckdb.sql(f"select count(*) from read_parquet('{ours}') where time >= {t}").fetchall()[0][0] == (T - 90) * M
    fragment = next(iter(ds.dataset(ours, format="parquet").get_fragments()))
    groups = fragment.split_by_row_group(filter=ds.field("frame") >= 100)
    assert len(groups) == 2 < pq.read_metadata(ours).num_row_groups  # frames 81-107, 108-129 of 27-frame groups
    assert pq.read_table(ours, filters=[("time", "<", 0.05)]).num_rows == 5 * M


def test_long_recordings_and_wide_dictionaries(tmp_path):
    """Frame indices over 16 bits (3-byte RLE values) and marker indices over 8 bits (a 9-bit bit-packed run)."""
    for T, M, page_rows in [(70_001, 2, mp.PAGE_ROWS), (3, 300, 7), (40, 257, 1000)]:
        rec = recording(T, M, prefixes=("a", "b", ""), masks="zero" if M == 2 else "random")
        ref = write_reference(rec, tmp_path / "ref.parquet")
        ours = write_ours(rec, tmp_path / "ours.parquet", page_rows=page_rows)
        assert_same_table(pq.read_table(ref), pq.read_table(ours))
        sql = "select * from read_parquet('{}')"
        assert_same_values(duckdb.sql(sql.format(ref)).to_arrow_table(), duckdb.sql(sql.format(ours)).to_arrow_table())
        assert_same_values(pl.read_parquet(ours).to_arrow(), pl.read_parquet(ref).to_arrow())


def test_pages_are_cut_in_whole_frames_and_counted(tmp_path):
    rec = recording(50, 6)
    ours = write_ours(rec, tmp_path / "ours.parquet", rows=120, page_rows=25)  # groups of 20 frames, pages of <= 4
    fields, _ = footer(ours)
    meta = as_dict(fields)
    for group in meta[4]:
        frames = group[3] // 6
        pages = -(-frames // 4)
        for chunk in group[1]:
            data_pages = sum(s[3] for s in chunk[3][13] if s[1] == pe.PageType.DATA_PAGE)
            assert data_pages == pages
    assert_same_table(pq.read_table(write_reference(rec, tmp_path / "ref.parquet", rows=120)), pq.read_table(ours))


def test_footer_mirrors_parquet_cpp(tmp_path):
    rec = recording(20, 4, prefixes=("s1",))
    ref_meta = as_dict(footer(write_reference(rec, tmp_path / "ref.parquet"))[0])
    ours_meta = as_dict(footer(write_ours(rec, tmp_path / "ours.parquet"))[0])
    assert ours_meta[1] == ref_meta[1] == 2  # format version
    assert ours_meta[2] == ref_meta[2]  # the schema elements, logical and converted types included
    assert ours_meta[5] == ref_meta[5]  # key-value metadata, ARROW:schema included
    assert ours_meta[7] == ref_meta[7]  # column orders
    assert ours_meta[6].startswith(b"grabdata version ")
    assert pq.read_metadata(tmp_path / "ours.parquet").created_by.startswith("grabdata version")


def test_frame_and_time_plain_below_two_markers(tmp_path):
    rec = recording(40, 1, prefixes=("s1",))
    ours = write_ours(rec, tmp_path / "ours.parquet", rows=15)
    meta = pq.read_metadata(ours)
    assert set(meta.row_group(0).column(1).encodings) == {"PLAIN", "RLE"}
    write_ours(recording(40, 2), tmp_path / "two.parquet")
    assert set(pq.read_metadata(tmp_path / "two.parquet").row_group(0).column(1).encodings) == {"PLAIN", "RLE", "RLE_DICTIONARY"}
    assert_same_table(pq.read_table(write_reference(rec, tmp_path / "ref.parquet", rows=15)), pq.read_table(ours))


def test_deterministic(tmp_path):
    rec = recording(33, 9, prefixes=("s1", "mug"))
    once = b"".join(bytes(b) for b in mp.encode_markers(rec, SEQ, row_group_rows=40))
    mp._labels.cache_clear()
    twice = b"".join(bytes(b) for b in mp.encode_markers(dataclasses.replace(rec, points=np.array(rec.points)), SEQ, row_group_rows=40))
    assert once == twice
    mp.write_markers(rec, SEQ, tmp_path / "a.parquet", row_group_rows=40)
    assert (tmp_path / "a.parquet").read_bytes() == once


@pytest.mark.parametrize("T", [0, 5])
def test_zero_rows(tmp_path, T):
    rec = recording(T, 0)
    ref = write_reference(rec, tmp_path / "ref.parquet")
    ours = tmp_path / "ours.parquet"
    mp.write_markers(rec, SEQ, ours)
    assert_same_table(pq.read_table(ref), pq.read_table(ours))
    assert pq.read_metadata(ours).num_row_groups == pq.read_metadata(ref).num_row_groups
    assert duckdb.sql(f"select count(*) from read_parquet('{ours}')").fetchall()[0][0] == 0
    assert pl.read_parquet(ours).shape == (0, 10)
    assert parquet.read_table(ours, "markers").num_rows == 0


def test_unsupported_codec_is_refused():
    with pytest.raises(ValueError, match="snappy"):
        mp.encode_markers(recording(2, 2), SEQ, codec="snappy")


@pytest.fixture
def edited_schema(monkeypatch):
    """Swap the markers schema for an edited one; the encoder's once-per-process check is reset around it."""

    def edit(change):
        base = schema.load("markers")
        fields = change(list(base.fields))
        monkeypatch.setattr(mp.schema, "load", lambda name, version=None: dataclasses.replace(base, fields=tuple(fields), _by_name={}, _arrow={}))
        mp._checked_schema.cache_clear()
        mp._layouts.cache_clear()

    yield edit
    monkeypatch.undo()
    mp._checked_schema.cache_clear()
    mp._layouts.cache_clear()


@pytest.mark.parametrize("change, message", [
    (lambda fs: [dataclasses.replace(f, nullable=True) if f.name == "frame" else f for f in fs], "'frame' is nullable"),
    (lambda fs: [dataclasses.replace(f, type="float64") if f.name == "x" else f for f in fs], "'x' is double"),
    (lambda fs: [f for f in fs if f.name != "residual"], "'residual' missing"),
    (lambda fs: fs + [dataclasses.replace(fs[-1], name="extra")], "'extra' in the schema is not encoded"),
    (lambda fs: fs[1:] + fs[:1], "column order"),
])
def test_a_schema_edit_is_refused_naming_the_difference(edited_schema, tmp_path, change, message):
    edited_schema(change)
    with pytest.raises(SchemaError, match=message):
        mp.write_markers(recording(3, 2), SEQ, tmp_path / "a.parquet")
    assert not (tmp_path / "a.parquet").exists()


def test_an_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "m" / "a.parquet"
    mp.write_markers(recording(4, 3), SEQ, target)
    before = target.read_bytes()

    def half_then_fail(fd, buffers):
        os.write(fd, bytes(buffers[0]))
        raise OSError("disk full")

    monkeypatch.setattr(atomic, "write_buffers", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        mp.write_markers(recording(9, 5, seed=1), SEQ, target)
    assert target.read_bytes() == before
    assert os.listdir(target.parent) == ["a.parquet"]
    monkeypatch.undo()
    fresh = tmp_path / "n" / "b.parquet"
    monkeypatch.setattr(atomic, "write_buffers", half_then_fail)
    with pytest.raises(OSError):
        mp.write_markers(recording(9, 5), SEQ, fresh)
    assert os.listdir(fresh.parent) == []


def test_short_writes_are_resumed(tmp_path, monkeypatch):
    """writev may write less than asked: the rest follows, in order."""
    real = os.writev
    monkeypatch.setattr(os, "writev", lambda fd, bufs: real(fd, [bytes(bufs[0])[:3]]) if len(bufs[0]) > 3 else real(fd, bufs[:1]))
    rec = recording(6, 4)
    mp.write_markers(rec, SEQ, tmp_path / "a.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == b"".join(bytes(b) for b in mp.encode_markers(rec, SEQ))
