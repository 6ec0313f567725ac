"""The ``markers`` Parquet file encoded straight from a recording's arrays, exploiting the table's structure.

Why: a small C3D file (100 markers × 600 frames) cost ~3 ms of one core in
its ``markers`` file through pyarrow (building the Arrow table, validating,
``pq.write_table``), half of its whole ingest, and pyarrow was at its floor for
that layout. The long-form table is almost all structure: ``sequence`` is one
value, ``frame``/``time`` repeat each value M times, ``model``/``marker`` repeat
the M labels every frame, ``camera_mask`` is mostly constant. Each page of
those is a few bytes built with numpy; only the four float32 columns carry data
(split into byte streams and lz4-compressed, as pyarrow writes them).
:mod:`grabdata.io.parquet_encoder` assembles the file.

The file reads back (pyarrow, duckdb, polars, :func:`grabdata.io.parquet.read_table`)
as exactly the table :func:`grabdata.ingest.tables.markers_table` builds, row
group by row group (:func:`~grabdata.ingest.tables.markers_row_groups`, whole
frames), with the same Arrow schema and key-value metadata, and min/max
statistics for ``frame``, ``time`` and ``camera_mask`` (the policy of
:func:`grabdata.io.parquet.column_options`). The bytes differ from pyarrow's.

Encodings chosen, each deterministic in the recording's shape:

* ``sequence``: dictionary of one value, one RLE run per page;
* ``frame``, ``time``: dictionary of the row group's frames (PLAIN), data pages
  of RLE runs of length M, when M ≥ :data:`FRAME_DICTIONARY_MIN_MARKERS`;
  PLAIN below (every value distinct: a dictionary would only add bytes);
* ``model``, ``marker``: dictionary of the sorted distinct labels; the indices
  one long bit-packed run, one block of lcm(M, 8) values packed once and tiled
  (one RLE run when the dictionary has one entry);
* ``x``, ``y``, ``z``, ``residual``: BYTE_STREAM_SPLIT, then the codec;
* ``camera_mask`` (OPTIONAL INT32, UINT_8): definition levels one RLE run;
  a row group whose masks are all one value: a one-entry dictionary and one
  RLE run; else a dictionary of 0..255 whose indices at 8 bits are the mask
  bytes themselves.

Data pages hold at most :data:`PAGE_ROWS` rows, whole frames, the row group's
frames split evenly between ceil(rows / PAGE_ROWS) pages.
"""

from __future__ import annotations

import functools
import math
import os
import struct
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa

from grabdata import schema
from grabdata.errors import SchemaError
from grabdata.ingest.tables import label_dictionary, markers_row_groups
from grabdata.io import parquet
from grabdata.io import parquet_encoder as pe
from grabdata.io.atomic import atomic_write_buffers
from grabdata.io.c3d import C3DRecording

__all__ = ["encode_markers", "write_markers", "SUPPORTED_CODECS", "PAGE_ROWS", "FRAME_DICTIONARY_MIN_MARKERS"]

# Rows per data page at most: 256 KiB of float32 values, whose frames' points (16 bytes a marker in the
# reader's buffer: 1 MiB) stay in a core's L2 cache while x, y and z are split (pyarrow cuts pages of 20,000 rows).
PAGE_ROWS = 1 << 16
# frame and time dictionary-encoded from this many markers a frame (at M = 1 every value is distinct).
FRAME_DICTIONARY_MIN_MARKERS = 2
# Label sets whose dictionaries and packed indices are kept (a folder of files mostly shares a few).
LABEL_CACHE_SIZE = 64
# Codecs this encoder writes: one codec for every column, or None for grabdata's per-column default
# (parquet.FLOAT32_CODEC for float32 columns, zstd level 1 for the rest; see parquet.column_options).
SUPPORTED_CODECS = (None, "lz4", "zstd", "none")

_DICT = pa.dictionary(pa.int32(), pa.string())
# (name, Arrow type, nullable, Parquet physical type, converted type, LogicalType, statistics) of every column encoded here
_STRING = pe.encode_struct([(1, pe.STRUCT, b"\x00")])  # LogicalType{STRING: StringType{}}
_UINT8 = pe.encode_struct([(10, pe.STRUCT, [(1, pe.BYTE, 8), (2, pe.BOOL, False)])])  # LogicalType{INTEGER: IntType{8, unsigned}}
_COLUMNS = (
    ("sequence", _DICT, False, pe.Type.BYTE_ARRAY, pe.ConvertedType.UTF8, _STRING, False),
    ("frame", pa.int32(), False, pe.Type.INT32, None, None, True),
    ("time", pa.float64(), False, pe.Type.DOUBLE, None, None, True),
    ("model", _DICT, False, pe.Type.BYTE_ARRAY, pe.ConvertedType.UTF8, _STRING, False),
    ("marker", _DICT, False, pe.Type.BYTE_ARRAY, pe.ConvertedType.UTF8, _STRING, False),
    ("x", pa.float32(), False, pe.Type.FLOAT, None, None, False),
    ("y", pa.float32(), False, pe.Type.FLOAT, None, None, False),
    ("z", pa.float32(), False, pe.Type.FLOAT, None, None, False),
    ("residual", pa.float32(), False, pe.Type.FLOAT, None, None, False),
    ("camera_mask", pa.uint8(), True, pe.Type.INT32, pe.ConvertedType.UINT_8, _UINT8, True),
)
_ENC = pe.Encoding
_ENCODINGS = {  # each column chunk's encodings list (levels' RLE included, as parquet-cpp lists it)
    "sequence": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
    "frame": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
    "time": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
    "model": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
    "marker": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
    "x": (_ENC.RLE, _ENC.BYTE_STREAM_SPLIT),
    "y": (_ENC.RLE, _ENC.BYTE_STREAM_SPLIT),
    "z": (_ENC.RLE, _ENC.BYTE_STREAM_SPLIT),
    "residual": (_ENC.RLE, _ENC.BYTE_STREAM_SPLIT),
    "camera_mask": (_ENC.PLAIN, _ENC.RLE, _ENC.RLE_DICTIONARY),
}
_PLAIN_FRAMES = (_ENC.RLE, _ENC.PLAIN)  # frame and time when written PLAIN (M < FRAME_DICTIONARY_MIN_MARKERS)
_X = [c[0] for c in _COLUMNS].index("x")  # x, y, z: consecutive columns


@functools.cache
def _checked_schema() -> pa.Schema:
    """The ``markers`` Arrow schema, checked once per process against what this module encodes.

    A schema edit (a column added, renamed, retyped, made nullable) must not
    silently give a file that no longer matches it: the difference is raised.
    """
    s = schema.load("markers")
    arrow_schema = s.arrow(with_partition=False)
    want = [(name, kind, nullable) for name, kind, nullable, *_ in _COLUMNS]
    got = [(f.name, f.type, f.nullable) for f in arrow_schema]
    if got != want:
        problems = []
        want_d, got_d = {n: (t, z) for n, t, z in want}, {n: (t, z) for n, t, z in got}
        problems += [f"column {n!r} missing from the schema" for n in want_d if n not in got_d]
        problems += [f"column {n!r} in the schema is not encoded here" for n in got_d if n not in want_d]
        for n in want_d.keys() & got_d.keys():
            (wt, wz), (gt, gz) = want_d[n], got_d[n]
            if wt != gt:
                problems.append(f"column {n!r} is {gt} in the schema, encoded as {wt}")
            if wz != gz:
                kinds = ("not nullable", "nullable")
                problems.append(f"column {n!r} is {kinds[gz]} in the schema, encoded {kinds[wz]}")
        if not problems:
            problems.append(f"column order {[n for n, *_ in got]} in the schema, encoded {[n for n, *_ in want]}")
        raise SchemaError(f"schema {s.tag} does not match the markers encoder (grabdata/ingest/markers_parquet.py):\n  - "
                          + "\n  - ".join(sorted(problems)))
    return arrow_schema


@functools.cache
def _layouts(codec: str | None) -> tuple[pe.FileLayout, pe.FileLayout]:
    """The file layouts for ``codec``: frame/time dictionary-encoded, and PLAIN (encoded once per process)."""
    if codec not in SUPPORTED_CODECS:
        raise ValueError(f"markers encoder: codec {codec!r} not supported; one of {SUPPORTED_CODECS}")
    arrow_schema = _checked_schema()
    key_value = pe.arrow_key_value(arrow_schema)
    # the codecs of grabdata's writer policy (flat columns: a leaf's path is its name)
    options = parquet.column_options(arrow_schema, schema.load("markers"), codec=codec)
    out = []
    for plain_frames in (False, True):
        cols = []
        for name, _, nullable, physical, converted, logical, _ in _COLUMNS:
            cid = pe.codec_id(options["compression"][name])
            encodings = _PLAIN_FRAMES if plain_frames and name in ("frame", "time") else _ENCODINGS[name]
            cols.append(pe.Column(
                name=name, physical=physical, repetition=pe.Repetition.OPTIONAL if nullable else pe.Repetition.REQUIRED,
                converted=converted, logical=logical, codec=cid,
                level=options["compression_level"].get(name) if cid == pe.Codec.ZSTD else None,
                signed=logical is None, encodings=encodings))
        out.append(pe.FileLayout(tuple(cols), key_value, pe.CREATED_BY))
    return out[0], out[1]


# --- page payloads ------------------------------------------------------------------------------------------------


def _plain_strings(values) -> bytes:
    return b"".join(struct.pack("<I", len(b)) + b for b in (v.encode() for v in values))


def _one_run(n: int) -> bytes:
    """Dictionary indices (bit width 1) of ``n`` zeros: one RLE run."""
    return b"\x01" + pe.rle_run(n, 0, 1)


def _pack_bits(values: np.ndarray, width: int) -> np.ndarray:
    """Bit-pack ``values`` (a multiple of 8 of them) at ``width`` bits, least significant bit first (Parquet's order)."""
    bits = (values[:, None] >> np.arange(width, dtype=values.dtype)) & 1
    return np.packbits(bits.astype(np.uint8).reshape(-1), bitorder="little")


class _Tiled:
    """A label column: its dictionary page (the sorted distinct labels, PLAIN) and its indices, which repeat
    every M values (the labels of a frame), as one bit-packed run per page."""

    def __init__(self, labels: tuple[str, ...]) -> None:
        idx, values = label_dictionary(labels)
        n_dict = len(values)
        self.n_dict = n_dict
        self.dictionary = _plain_strings(values)
        self.M = len(idx)
        self.single = n_dict <= 1
        if self.single:
            return
        self.width = pe.bit_width(n_dict)
        self.block = math.lcm(self.M, 8)  # values in one block: whole frames, whole groups of 8
        self.packed = _pack_bits(np.tile(idx.astype(np.uint32), self.block // self.M), self.width).tobytes()

    def page(self, n: int) -> list:
        """Indices of ``n`` values (whole frames from a frame boundary)."""
        if self.single:
            return [_one_run(n)]
        reps, tail = divmod(n, self.block)
        groups = (n + 7) // 8
        # the padding of the last group of 8 holds the block's next (valid) indices; readers stop at num_values
        return [bytes([self.width]), pe.varint((groups << 1) | 1), self.packed * reps, self.packed[:((tail + 7) // 8) * self.width]]


@functools.lru_cache(maxsize=LABEL_CACHE_SIZE)
def _labels(labels: tuple[str, ...]) -> _Tiled:
    """The label column of ``labels``, kept for the next file: a folder of files mostly shares one marker set."""
    return _Tiled(labels)


def _frame_runs(first: int, count: int, M: int, width: int) -> bytes:
    """Dictionary indices first .. first + count - 1, each repeated M times: ``count`` RLE runs."""
    head = np.frombuffer(pe.varint(M << 1), np.uint8)
    nbytes = (width + 7) // 8
    runs = np.empty((count, len(head) + nbytes), np.uint8)
    runs[:, :len(head)] = head
    k = np.arange(first, first + count, dtype=np.uint32)
    for j in range(nbytes):
        runs[:, len(head) + j] = k >> (8 * j)  # numpy casts to uint8, keeping the low byte
    return bytes([width]) + runs.tobytes()


class _Splitter:
    """BYTE_STREAM_SPLIT of float32 pages into one scratch buffer, reused page after page.

    Fresh page-sized arrays for every page cost more than the split itself
    (new memory is faulted in page by page); the assembler compresses (or
    copies) each payload before asking for the next one.
    """

    def __init__(self, max_values: int) -> None:
        self.values = np.empty(max_values, np.uint32)
        self.halves = np.empty(2 * max_values, np.uint16)
        self.out = np.empty(4 * max_values, np.uint8)

    def split(self, values: np.ndarray) -> np.ndarray:
        """Byte k of every value, for k = 0 .. 3 (values: float32, any shape, any strides).

        Through 16-bit halves: two passes over 32-bit words and two over 16-bit
        ones cost ~20 % less than four shifts of the words.
        """
        n = values.size
        words = values.view(np.uint32)
        if words.flags.c_contiguous:
            v = words.reshape(n)
        else:  # copied first: shifting a strided view is ~4x slower than copying it and shifting the copy
            v = self.values[:n]
            np.copyto(v.reshape(values.shape), words)
        halves = self.halves[:2 * n].reshape(2, n)
        np.copyto(halves[0], v, casting="unsafe")  # the casts keep the low bits
        np.right_shift(v, 16, out=halves[1], casting="unsafe")
        out = self.out[:4 * n].reshape(4, n)
        np.copyto(out[0::2], halves, casting="unsafe")  # bytes 0 and 2
        np.right_shift(halves, 8, out=out[1::2], casting="unsafe")  # bytes 1 and 3
        return self.out[:4 * n]


_SCRATCH = threading.local()


def _splitter(max_values: int) -> _Splitter:
    """This thread's splitter, kept between files: a fresh one faulted its ~0.7 MB in again at every small file (~0.1 ms)."""
    sp = getattr(_SCRATCH, "splitter", None)
    if sp is None or sp.values.size < max_values:
        sp = _SCRATCH.splitter = _Splitter(max(max_values, 1))
    return sp


def _zero_min(x: float) -> float:
    return -0.0 if x == 0 else x  # float statistics: a zero min is written -0.0, a zero max +0.0 (Parquet spec)


def _page_bounds(frames: int, M: int, page_rows: int) -> list[tuple[int, int]]:
    """Frame ranges of a row group's data pages: at most ``page_rows`` rows each (at least one frame), evenly split."""
    if frames == 0 or M == 0:
        return [(0, frames)]
    n = -(-frames // max(1, page_rows // M))
    return [(frames * i // n, frames * (i + 1) // n) for i in range(n)]


def encode_markers(rec: C3DRecording, sequence: str, *, row_group_rows: int = parquet.ROW_GROUP_ROWS, codec: str | None = "lz4",
                   page_rows: int = PAGE_ROWS) -> list:
    """The ``markers`` file of ``rec`` (partition keys excluded) as a list of buffers, to be written in order.

    Rows as :func:`grabdata.ingest.tables.markers_table` (frame-major, the
    file's label order within a frame), row groups of whole frames as
    :func:`~grabdata.ingest.tables.markers_row_groups`; the same recording
    gives the same bytes.
    """
    if row_group_rows > parquet.ROW_GROUP_ROWS:
        raise ValueError(f"row groups of at most {parquet.ROW_GROUP_ROWS} rows, got {row_group_rows}")
    dict_layout, plain_layout = _layouts(codec)
    for name, array, dtype in (("points", rec.points, np.float32), ("residuals", rec.residuals, np.float32),
                               ("camera_masks", rec.camera_masks, np.uint8)):
        if array.dtype != dtype:  # the schema's types; markers_table would fail validation the same way
            raise SchemaError(f"markers: recording {name} are {array.dtype}, the schema wants {np.dtype(dtype)}")
    M = rec.n_markers
    plain_frames = M < FRAME_DICTIONARY_MIN_MARKERS
    asm = pe.Assembler(plain_layout if plain_frames else dict_layout)
    seq_dict = _plain_strings([sequence])
    model, marker = _labels(tuple(rec.subjects)), _labels(tuple(rec.markers))
    DICT, DATA = pe.PageType.DICTIONARY_PAGE, pe.PageType.DATA_PAGE
    RLE_DICT, PLAIN, BSS = _ENC.RLE_DICTIONARY, _ENC.PLAIN, _ENC.BYTE_STREAM_SPLIT
    points, residuals, masks = rec.points, rec.residuals, rec.camera_masks
    rate = rec.rate
    split = _splitter(min(M * rec.n_frames, max(M, page_rows))).split

    for start, stop in markers_row_groups(rec, row_group_rows):
        F = stop - start
        rows = F * M
        if rows == 0:  # no rows (no markers or no frames): dictionaries of no values, as pyarrow writes it
            for i, (name, *_) in enumerate(_COLUMNS):
                has_dict = name in ("sequence", "model", "marker")
                asm.column([pe.Page(DICT, 0, PLAIN, b"")] if has_dict else [])
            asm.end_row_group(0)
            continue
        bounds = _page_bounds(F, M, page_rows)
        counts = [(b - a) * M for a, b in bounds]
        frames = np.arange(start, stop, dtype="<i4")
        times = np.arange(start, stop, dtype="<f8") / rate

        asm.column([pe.Page(DICT, 1, PLAIN, seq_dict)] + [pe.Page(DATA, n, RLE_DICT, _one_run(n)) for n in counts])

        f_stats = pe.ChunkStats(struct.pack("<i", start), struct.pack("<i", stop - 1))
        t_min, t_max = (float(times[0]), float(times[-1])) if rate > 0 else (float(times.min()), float(times.max()))
        t_stats = (pe.ChunkStats(struct.pack("<d", _zero_min(t_min)), struct.pack("<d", t_max if t_max != 0 else 0.0))
                   if math.isfinite(t_min) and math.isfinite(t_max) else None)  # no NaN bounds (a rate the reader let through)
        if plain_frames:
            asm.column([pe.Page(DATA, (b - a) * M, PLAIN, np.repeat(frames[a:b], M)) for a, b in bounds], f_stats)
            asm.column([pe.Page(DATA, (b - a) * M, PLAIN, np.repeat(times[a:b], M)) for a, b in bounds], t_stats)
        else:
            width = pe.bit_width(F)
            runs = [_frame_runs(a, b - a, M, width) for a, b in bounds]
            asm.column([pe.Page(DICT, F, PLAIN, frames)] + [pe.Page(DATA, n, RLE_DICT, r) for n, r in zip(counts, runs)], f_stats)
            asm.column([pe.Page(DICT, F, PLAIN, times)] + [pe.Page(DATA, n, RLE_DICT, r) for n, r in zip(counts, runs)], t_stats)

        for labels in (model, marker):
            asm.column([pe.Page(DICT, labels.n_dict, PLAIN, labels.dictionary)]
                       + [pe.Page(DATA, n, RLE_DICT, labels.page(n)) for n in counts])

        # x, y, z page by page: a page's frames are read from memory once, for x, and are still in cache for y
        # and z (a large file's points are ~100 MB: three passes over them cost a fifth of its encoding)
        xyz = [[], [], []]
        for a, b in bounds:
            block = points[start + a:start + b]
            for c in range(3):
                xyz[c].append(asm.compress(_X + c, split(block[:, :, c])))
        for c in range(3):
            asm.column(pe.Page(DATA, n, BSS, page) for n, page in zip(counts, xyz[c]))
        asm.column(pe.Page(DATA, n, BSS, split(residuals[start + a:start + b])) for (a, b), n in zip(bounds, counts))

        m = np.ascontiguousarray(masks[start:stop]).reshape(rows)  # no copy when contiguous (the reader's masks are)
        first = int(m[0])
        constant = bool((m == first).all())
        levels = [struct.pack("<I", len(r)) + r for r in (pe.rle_run(n, 1, 1) for n in counts)]
        if constant:
            m_stats = pe.ChunkStats(struct.pack("<i", first), struct.pack("<i", first))
            pages = [pe.Page(DICT, 1, PLAIN, struct.pack("<i", first))]
            pages += [pe.Page(DATA, n, RLE_DICT, [lv, _one_run(n)]) for n, lv in zip(counts, levels)]
        else:
            m_stats = pe.ChunkStats(struct.pack("<i", int(m.min())), struct.pack("<i", int(m.max())))
            pages = [pe.Page(DICT, 256, PLAIN, _ALL_BYTES)]
            for (a, b), n, lv in zip(bounds, counts, levels):
                pad = -n % 8
                pages.append(pe.Page(DATA, n, RLE_DICT, [lv, b"\x08", pe.varint(((n + pad) // 8) << 1 | 1), m[a * M:b * M], bytes(pad)]))
        asm.column(pages, m_stats)
        asm.end_row_group(rows)
    return asm.finish()


_ALL_BYTES = np.arange(256, dtype="<i4").tobytes()  # camera_mask's dictionary when its values vary: index = value


def write_markers(rec: C3DRecording, sequence: str, path: str | os.PathLike[str], *, codec: str | None = "lz4",
                  row_group_rows: int = parquet.ROW_GROUP_ROWS, hasher=None) -> None:
    """Encode the ``markers`` file of ``rec`` (:func:`encode_markers`) and write it atomically with one ``writev``
    (``hasher``: fed the file's bytes, see :func:`grabdata.io.atomic.atomic_write_buffers`)."""
    atomic_write_buffers(Path(path), encode_markers(rec, sequence, row_group_rows=row_group_rows, codec=codec), hasher=hasher)
