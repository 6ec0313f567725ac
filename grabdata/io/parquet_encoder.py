"""A minimal Parquet file assembler: Thrift compact structs, page framing, compression and the footer.

Why: pyarrow's writer is general, and for a small file its fixed costs (a
column writer per leaf, statistics and encoders probed per batch, ~0.1 ms a
column before any value is encoded) outweigh the encoding itself. A caller that
knows its table's structure (runs, repeats, a handful of labels) can produce
each page's bytes with a few numpy operations; this module turns those pages
into a valid file. It knows nothing about any particular table: the caller
hands it encoded page payloads, column by column and row group by row group.

What it writes (mirroring what parquet-cpp writes, so that pyarrow, duckdb and
polars read the files as they read pyarrow's):

* format version 2 footer (``FileMetaData``) with the schema, key-value
  metadata (the caller supplies ``ARROW:schema`` and its own keys), one
  ``TypeDefinedOrder`` per column and the caller's ``created_by``;
* data pages v1 (levels and values compressed together) and dictionary pages;
  flat columns and lists of a primitive (one leaf under each top-level field);
* per column chunk: encodings, page encoding stats, dictionary/data page
  offsets, sizes including page headers, and optional min/max statistics (the
  deprecated ``min``/``max`` fields too where the sort order is signed, as
  parquet-cpp does).

Thrift compact protocol: field headers carry the id delta from the previous
field in the struct (ids ascend), integers are zigzag varints, lists carry a
size/element-type byte. Structs are given as lists of ``(id, type, value)``
tuples; a ``bytes`` value of type STRUCT is taken as an already encoded struct
(its stop byte included), so constant parts are encoded once by the caller.
"""

from __future__ import annotations

import base64
import struct as _struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import pyarrow as pa

from grabdata import __version__

__all__ = [
    "BOOL", "BYTE", "I16", "I32", "I64", "DOUBLE", "BINARY", "LIST", "STRUCT",
    "varint", "zigzag", "encode_struct",
    "Type", "Encoding", "PageType", "Codec", "ConvertedType", "Repetition",
    "Group", "Column", "Page", "Compressed", "ChunkStats", "FileLayout", "Assembler", "codec_id", "rle_run", "bit_width",
    "levels_v1", "data_page_header", "dictionary_page_header", "statistics",
]

# The writer named in every file's footer.
CREATED_BY = f"grabdata version {__version__}"

# Thrift compact type ids (BOOL is written as 1 = true / 2 = false in the field header)
BOOL, BYTE, I16, I32, I64, DOUBLE, BINARY, LIST, STRUCT = 1, 3, 4, 5, 6, 7, 8, 9, 12
_BOOL_TRUE, _BOOL_FALSE = 1, 2


class Type:  # parquet.thrift Type
    BOOLEAN, INT32, INT64, INT96, FLOAT, DOUBLE, BYTE_ARRAY, FIXED_LEN_BYTE_ARRAY = range(8)


class Encoding:
    PLAIN, PLAIN_DICTIONARY, RLE, BIT_PACKED, DELTA_BINARY_PACKED = 0, 2, 3, 4, 5
    RLE_DICTIONARY, BYTE_STREAM_SPLIT = 8, 9


class PageType:
    DATA_PAGE, INDEX_PAGE, DICTIONARY_PAGE, DATA_PAGE_V2 = range(4)


class Codec:  # parquet.thrift CompressionCodec
    UNCOMPRESSED, SNAPPY, GZIP, LZO, BROTLI, LZ4, ZSTD, LZ4_RAW = range(8)


class ConvertedType:
    UTF8, LIST, INT_8, UINT_8 = 0, 3, 15, 11


class Repetition:
    REQUIRED, OPTIONAL, REPEATED = range(3)


_VARINT1 = [bytes([i]) for i in range(128)]


def varint(n: int) -> bytes:
    """Unsigned LEB128 varint of ``n`` ≥ 0 (Thrift compact and the Parquet RLE run headers)."""
    if n < 0x80:
        return _VARINT1[n]
    if n < 0x4000:
        return bytes((n & 0x7F | 0x80, n >> 7))
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def zigzag(n: int) -> int:
    """Zigzag mapping of a signed integer to an unsigned one (0, -1, 1, -2 → 0, 1, 2, 3)."""
    return n << 1 if n >= 0 else ((-n) << 1) - 1


def _field_header(out: bytearray, fid: int, last: int, ttype: int) -> None:
    delta = fid - last
    if 0 < delta <= 15:
        out.append((delta << 4) | ttype)
    else:
        out.append(ttype)
        out += varint(zigzag(fid))


def _value(out: bytearray, ttype: int, value) -> None:
    if ttype in (I32, I64, I16):
        out += varint(zigzag(value))
    elif ttype == BINARY:
        if isinstance(value, str):
            value = value.encode()
        out += varint(len(value))
        out += value
    elif ttype == STRUCT:
        if isinstance(value, (bytes, bytearray)):
            out += value
        else:
            _struct_into(out, value)
    elif ttype == LIST:
        etype, items = value
        n = len(items)
        out.append((n << 4) | etype if n < 15 else 0xF0 | etype)
        if n >= 15:
            out += varint(n)
        if etype == BOOL:
            out += bytes(_BOOL_TRUE if v else _BOOL_FALSE for v in items)
        else:
            for v in items:
                _value(out, etype, v)
    elif ttype == BYTE:
        out += _struct.pack("<b", value)
    elif ttype == DOUBLE:
        out += _struct.pack("<d", value)
    else:
        raise ValueError(f"unknown Thrift compact type {ttype}")


def _fields_into(out: bytearray, fields, last: int = 0) -> int:
    """Append the fields (no stop byte) after field id ``last``; returns the last id written."""
    for fid, ttype, value in fields:
        if value is None:
            continue
        if ttype == BOOL:
            _field_header(out, fid, last, _BOOL_TRUE if value else _BOOL_FALSE)
        else:
            _field_header(out, fid, last, ttype)
            _value(out, ttype, value)
        last = fid
    return last


def _struct_into(out: bytearray, fields) -> None:
    _fields_into(out, fields)
    out.append(0)


def _fields(fields, last: int = 0) -> bytes:
    """Fields encoded as a run to splice into a struct right after field ``last`` (constant parts, encoded once)."""
    out = bytearray()
    _fields_into(out, fields, last)
    return bytes(out)


def encode_struct(fields: Sequence[tuple[int, int, object]]) -> bytes:
    """A Thrift compact struct of ``(field id, type, value)`` in ascending id order; ``None`` values are left out.

    Values: ints for I16/I32/I64/BYTE, float for DOUBLE, bytes/str for BINARY,
    bool for BOOL, ``(element type, items)`` for LIST, and a nested field list
    or already encoded ``bytes`` for STRUCT.
    """
    out = bytearray()
    _struct_into(out, fields)
    return bytes(out)


# --- levels and dictionary indices: the RLE / bit-packed hybrid -------------------------------------------------


def bit_width(n_values: int) -> int:
    """Bits per dictionary index for a dictionary of ``n_values`` entries (at least 1, as parquet-cpp writes)."""
    return max(1, (n_values - 1).bit_length())


def rle_run(count: int, value: int, width: int) -> bytes:
    """One RLE run of the hybrid encoding: ``count`` repeats of ``value`` at ``width`` bits."""
    return varint(count << 1) + value.to_bytes((width + 7) // 8, "little")


def levels_v1(levels: Sequence[int], max_level: int) -> bytes:
    """Repetition or definition levels as a data page v1 wants them: a 4-byte length, then the hybrid encoding.

    Every run of equal levels becomes one RLE run (at the bit width of
    ``max_level``); readers take any mix of RLE and bit-packed runs, and for
    the short level sequences this is meant for (a few rows, lists of a few
    items) runs are as small as packing.
    """
    width = max(1, max_level.bit_length())
    out = bytearray(4)
    n = len(levels)
    i = 0
    while i < n:
        v = levels[i]
        j = i + 1
        while j < n and levels[j] == v:
            j += 1
        out += rle_run(j - i, v, width)
        i = j
    out[:4] = _struct.pack("<I", len(out) - 4)
    return bytes(out)


# --- the structs written for every page and column chunk, encoded directly (the generic encoder's calls per
# field were most of a small file's Thrift time); tests check them against encode_struct


# Thrift compact encodings of the integers 0 .. 8191 (zigzag then varint): page and chunk fields are mostly small
_ZV = [varint(n << 1) for n in range(8192)]


def _zv(n: int) -> bytes:
    """A Thrift compact integer: zigzag, then varint."""
    if 0 <= n < 8192:
        return _ZV[n]
    return varint(n << 1 if n >= 0 else ((-n) << 1) - 1)


def data_page_header(uncompressed: int, compressed: int, num_values: int, encoding: int) -> bytes:
    """PageHeader{DATA_PAGE, sizes, DataPageHeader{num_values, encoding, RLE levels}}."""
    return (b"\x15\x00\x15" + _zv(uncompressed) + b"\x15" + _zv(compressed) + b"\x2c\x15" + _zv(num_values)
            + b"\x15" + _zv(encoding) + b"\x15\x06\x15\x06\x00\x00")


def dictionary_page_header(uncompressed: int, compressed: int, num_values: int, encoding: int) -> bytes:
    """PageHeader{DICTIONARY_PAGE, sizes, DictionaryPageHeader{num_values, encoding}}."""
    return (b"\x15\x04\x15" + _zv(uncompressed) + b"\x15" + _zv(compressed) + b"\x4c\x15" + _zv(num_values)
            + b"\x15" + _zv(encoding) + b"\x00\x00")


def statistics(stats: "ChunkStats", signed: bool) -> bytes:
    """Statistics{[max, min,] null_count, max_value, min_value, exact, exact}: the deprecated pair only for a signed sort order.

    A bound that is None is left out with its ``exact`` flag (parquet-cpp
    writes no bounds for a chunk of nulls or NaNs only, and drops a string
    bound longer than its statistics size limit); the deprecated pair is
    written only when both bounds are there.
    """
    mx, mn = stats.max, stats.min
    if mx is None or mn is None:
        fields = [(1, BINARY, mx), (2, BINARY, mn)] if signed and mx is not None and mn is not None else []
        fields += [(3, I64, stats.null_count), (5, BINARY, mx), (6, BINARY, mn),
                   (7, BOOL, True if mx is not None else None), (8, BOOL, True if mn is not None else None)]
        return encode_struct(fields)
    parts = [b"\x18", varint(len(mx)), mx, b"\x18", varint(len(mn)), mn, b"\x16"] if signed else [b"\x36"]
    parts += [_zv(stats.null_count), b"\x28", varint(len(mx)), mx, b"\x18", varint(len(mn)), mn, b"\x11\x11\x00"]
    return b"".join(parts)


# _HEADERS[delta][type]: a field header byte (id delta 1..15)
_HEADERS = [[bytes([(d << 4) | t]) for t in range(16)] for d in range(16)]
_DATA_PAGE, _DICTIONARY_PAGE = PageType.DATA_PAGE, PageType.DICTIONARY_PAGE


def _list_header(n: int, etype: int) -> bytes:
    return bytes([(n << 4) | etype]) if n < 15 else bytes([0xF0 | etype]) + varint(n)


def _page_encoding_stats(page_type: int, encoding: int, count: int) -> bytes:
    return b"\x15" + _zv(page_type) + b"\x15" + _zv(encoding) + b"\x15" + _zv(count) + b"\x00"


# --- files ------------------------------------------------------------------------------------------------------

_CODECS = {"none": Codec.UNCOMPRESSED, "uncompressed": Codec.UNCOMPRESSED, "lz4": Codec.LZ4_RAW, "lz4_raw": Codec.LZ4_RAW,
           "zstd": Codec.ZSTD, "snappy": Codec.SNAPPY, "gzip": Codec.GZIP, "brotli": Codec.BROTLI}
# pyarrow's name of each Parquet codec: what parquet-cpp writes for "lz4" is LZ4_RAW (the frame-less block format)
_ARROW_CODECS = {Codec.LZ4_RAW: "lz4_raw", Codec.ZSTD: "zstd", Codec.SNAPPY: "snappy", Codec.GZIP: "gzip", Codec.BROTLI: "brotli"}


def codec_id(name: str) -> int:
    """The Parquet codec of a pyarrow-style codec name ("lz4" is LZ4_RAW, as pyarrow writes it)."""
    try:
        return _CODECS[name.lower()]
    except KeyError:
        raise ValueError(f"unsupported Parquet codec {name!r}; one of {sorted(_CODECS)}") from None


@dataclass(frozen=True)
class Group:
    """A group schema element above a leaf column: name, repetition and annotations (a list's outer group and
    its repeated ``list`` group). Each group has exactly one child, the next group or the leaf."""

    name: str
    repetition: int = Repetition.REQUIRED
    converted: int | None = None
    logical: bytes | None = None


@dataclass(frozen=True)
class Column:
    """One leaf column: name, physical type, repetition, annotations, codec and statistics policy.

    ``logical`` is the encoded LogicalType union (``bytes``) or None;
    ``signed`` whether its sort order is signed (the deprecated min/max
    statistics fields are written only then, as parquet-cpp does);
    ``encodings`` the column chunk's encodings list (every encoding its
    pages and levels use); ``level`` the codec's compression level or None;
    ``parents`` the groups above the leaf, outermost first: none for a flat
    column; for a ``list<T>`` column its outer group (the top-level field)
    and the repeated ``list`` group, the leaf being ``element``. Each
    top-level field holds one leaf (no structs of several). The caller's
    pages carry the repetition and definition levels these imply
    (:func:`levels_v1`).
    """

    name: str
    physical: int
    repetition: int = Repetition.REQUIRED
    converted: int | None = None
    logical: bytes | None = None
    codec: int = Codec.UNCOMPRESSED
    level: int | None = None
    signed: bool = True
    encodings: tuple[int, ...] = ()
    parents: tuple[Group, ...] = ()

    @property
    def path(self) -> tuple[str, ...]:
        """The leaf's path in the schema (``path_in_schema``)."""
        return tuple(g.name for g in self.parents) + (self.name,)


class Page(NamedTuple):
    """One page's uncompressed payload (levels and values, as the page format wants them), before compression.

    ``kind``: PageType.DATA_PAGE or DICTIONARY_PAGE; ``num_values``: values
    (nulls included) or dictionary entries; ``encoding``: of the values;
    ``payload``: a bytes-like object (or a list of them, joined here), or a
    :class:`Compressed` one.
    """

    kind: int
    num_values: int
    encoding: int
    payload: object


class Compressed(NamedTuple):
    """A page payload already through its column's codec (:meth:`Assembler.compress`): its raw size and the bytes to write."""

    raw_len: int
    body: object


@dataclass
class ChunkStats:
    """min/max already in PLAIN bytes (little-endian), either None when not written, and the null count."""

    min: bytes | None
    max: bytes | None
    null_count: int = 0


def arrow_key_value(arrow_schema: pa.Schema) -> tuple[tuple[bytes, bytes], ...]:
    """The key-value metadata pyarrow writes for ``arrow_schema``: the schema's own pairs, then ``ARROW:schema``
    (its IPC serialisation, base64), from which readers restore Arrow types such as dictionaries."""
    return tuple((arrow_schema.metadata or {}).items()) + ((b"ARROW:schema", base64.b64encode(arrow_schema.serialize().to_pybytes())),)


@dataclass
class FileLayout:
    """What every file of one table shares: its columns, key-value metadata and writer name, encoded once."""

    columns: tuple[Column, ...]
    key_value: tuple[tuple[str, bytes | str], ...]
    created_by: str
    _meta_prefix: bytes = field(init=False, repr=False)
    _tail: bytes = field(init=False, repr=False)
    _column_prefix: list = field(init=False, repr=False)
    _compressors: list = field(init=False, repr=False)

    def __post_init__(self) -> None:
        root = [(3, I32, Repetition.REQUIRED), (4, BINARY, "schema"), (5, I32, len(self.columns))]
        elements = [root]
        for c in self.columns:
            elements += [[(3, I32, g.repetition), (4, BINARY, g.name), (5, I32, 1), (6, I32, g.converted), (10, STRUCT, g.logical)]
                         for g in c.parents]
            elements.append([(1, I32, c.physical), (3, I32, c.repetition), (4, BINARY, c.name), (6, I32, c.converted),
                             (10, STRUCT, c.logical)])
        # FileMetaData fields 1, 2 (version, schema) ahead of num_rows and row_groups (3, 4); 5, 6, 7 after them
        self._meta_prefix = _fields([(1, I32, 2), (2, LIST, (STRUCT, elements))])
        kv = [[(1, BINARY, k), (2, BINARY, v)] for k, v in self.key_value]
        orders = [encode_struct([(1, STRUCT, b"\x00")])] * len(self.columns)  # ColumnOrder{TYPE_ORDER: TypeDefinedOrder{}}
        self._tail = _fields([(5, LIST, (STRUCT, kv)), (6, BINARY, self.created_by), (7, LIST, (STRUCT, orders))], 4) + b"\x00"
        # each column's constant ColumnMetaData fields 1-4 (type, encodings, path_in_schema, codec)
        self._column_prefix = [
            b"\x26\x00\x1c" + _fields([(1, I32, c.physical), (2, LIST, (I32, list(c.encodings))), (3, LIST, (BINARY, list(c.path))),
                                          (4, I32, c.codec)])
            for c in self.columns]
        self._compressors = [pa.Codec(_ARROW_CODECS[c.codec], c.level) if c.codec in _ARROW_CODECS else None for c in self.columns]


_SINGLE_PAGE_HEAD = b"\x16"  # an i64 field right after the previous one (num_values, sizes: fields 5, 6, 7)
_ONE_DATA_PAGE: dict[int, bytes] = {}


def _one_data_page(encoding: int) -> bytes:
    """encoding_stats of a chunk of one data page, and the ends of ColumnMetaData and ColumnChunk."""
    out = _ONE_DATA_PAGE[encoding] = _list_header(1, STRUCT) + _page_encoding_stats(_DATA_PAGE, encoding, 1) + b"\x00\x00"
    return out


class Assembler:
    """Builds one Parquet file as a list of buffers: ``PAR1``, column chunks row group by row group, the footer.

    Call :meth:`column` once per column of a row group, in schema order, then
    :meth:`end_row_group`; :meth:`finish` returns the buffers (hand them to one
    ``writev``, or join them).
    """

    def __init__(self, layout: FileLayout) -> None:
        self.layout = layout
        self.buffers: list = [b"PAR1"]
        self.offset = 4
        self.num_rows = 0
        self._groups: list[bytes] = []
        self._chunks: list[bytes] = []
        self._group_start = 4
        self._group_bytes = 0

    def column(self, pages: Iterable[Page], stats: ChunkStats | None = None) -> None:
        """Frame, compress and append one column chunk of the current row group: an optional dictionary page first.

        ``pages`` is consumed one page at a time, each compressed before the
        next is taken, so a producer may reuse one scratch buffer for every
        page's payload (uncompressed payloads are copied). A chunk of no rows
        may have no pages (as parquet-cpp writes an empty row group).
        """
        i = len(self._chunks)
        layout = self.layout
        codec = layout._compressors[i]
        buffers = self.buffers
        start = offset = self.offset
        dict_offset = data_offset = None
        uncompressed = num_values = 0
        dict_pages = 0
        data_encodings: list[list[int]] = []  # [encoding, pages] in order of first use
        for kind, n, encoding, payload in pages:
            if payload.__class__ is Compressed:
                raw_len, body = payload
                body_len = len(body) if codec is None else body.size
            else:
                if payload.__class__ is list:
                    payload = b"".join(payload)
                raw_len = len(payload) if payload.__class__ is bytes else memoryview(payload).nbytes
                if codec is None:
                    body, body_len = bytes(payload), raw_len
                else:
                    body = codec.compress(payload)
                    body_len = body.size
            if kind == _DICTIONARY_PAGE:
                header = dictionary_page_header(raw_len, body_len, n, encoding)
                dict_offset = offset
                dict_pages += 1
                dict_encoding = encoding
            else:
                header = data_page_header(raw_len, body_len, n, encoding)
                if data_offset is None:
                    data_offset = offset
                num_values += n
                for e in data_encodings:
                    if e[0] == encoding:
                        e[1] += 1
                        break
                else:
                    data_encodings.append([encoding, 1])
            buffers.append(header)
            buffers.append(body)
            offset += len(header) + body_len
            uncompressed += len(header) + raw_len
        if data_offset is None:
            if num_values:
                raise ValueError(f"column {layout.columns[i].name!r}: values but no data page")
            data_offset = start  # an empty chunk (a row group of no rows): no data page to point at
        self.offset = offset
        # ColumnChunk{file_offset 0 (deprecated, as parquet-cpp writes it), meta_data: ColumnMetaData{the layout's
        # constant fields 1-4, then 5-7, 9, 11, 12, 13}}
        parts = [layout._column_prefix[i],
                 b"\x16", _zv(num_values), b"\x16", _zv(uncompressed), b"\x16", _zv(offset - start), b"\x26", _zv(data_offset)]
        if dict_offset is not None:
            parts += (b"\x26", _zv(dict_offset))
            last = 11
        else:
            last = 9
        if stats is not None:
            parts += (_HEADERS[12 - last][STRUCT], statistics(stats, layout.columns[i].signed))
            last = 12
        n_stats = (1 if dict_pages else 0) + len(data_encodings)
        parts += (_HEADERS[13 - last][LIST], _list_header(n_stats, STRUCT))
        if dict_pages:
            parts.append(_page_encoding_stats(_DICTIONARY_PAGE, dict_encoding, dict_pages))
        for encoding, n in data_encodings:
            parts.append(_page_encoding_stats(_DATA_PAGE, encoding, n))
        parts.append(b"\x00\x00")  # ColumnMetaData and ColumnChunk end
        self._chunks.append(b"".join(parts))
        self._group_bytes += uncompressed
        if i == 0:
            self._group_start = start

    def single_page(self, num_values: int, encoding: int, payload, stats: ChunkStats | None = None) -> None:
        """One column chunk of a single data page (no dictionary), framed and appended: :meth:`column` with one page,
        the same bytes, in a third of the time (a small table's columns are each one page of a few bytes, and the
        general loop was most of their cost).

        ``payload``: bytes-like or a list of them (levels and values), uncompressed.
        """
        i = len(self._chunks)
        layout = self.layout
        codec = layout._compressors[i]
        if payload.__class__ is list:
            payload = b"".join(payload)
        elif payload.__class__ is not bytes:
            payload = bytes(payload)
        raw_len = len(payload)
        if codec is None:
            body, body_len = payload, raw_len
        else:
            body = codec.compress(payload)
            body_len = body.size
        header = data_page_header(raw_len, body_len, num_values, encoding)
        start = self.offset
        total = len(header) + body_len
        self.buffers += (header, body)
        self.offset = start + total
        uncompressed = len(header) + raw_len
        head = _SINGLE_PAGE_HEAD
        if stats is not None:
            parts = [layout._column_prefix[i], head, _zv(num_values), head, _zv(uncompressed), head, _zv(total), b"\x26", _zv(start),
                     _HEADERS[3][STRUCT], statistics(stats, layout.columns[i].signed), _HEADERS[1][LIST]]
        else:
            parts = [layout._column_prefix[i], head, _zv(num_values), head, _zv(uncompressed), head, _zv(total), b"\x26", _zv(start),
                     _HEADERS[4][LIST]]
        parts.append(_ONE_DATA_PAGE.get(encoding) or _one_data_page(encoding))
        self._chunks.append(b"".join(parts))
        self._group_bytes += uncompressed
        if i == 0:
            self._group_start = start

    def compress(self, column: int, payload) -> Compressed:
        """``payload`` through column ``column``'s codec now, to hand to :meth:`column` later as a page's payload.

        For a producer that computes pages of several columns together (they
        share their input while it is in cache) but must give the columns one
        after the other.
        """
        codec = self.layout._compressors[column]
        if payload.__class__ is list:
            payload = b"".join(payload)
        if codec is None:
            body = bytes(payload)
            return Compressed(len(body), body)
        return Compressed(memoryview(payload).nbytes, codec.compress(payload))

    def end_row_group(self, num_rows: int) -> None:
        """Close the current row group of ``num_rows`` rows (every column given)."""
        if len(self._chunks) != len(self.layout.columns):
            raise ValueError(f"row group has {len(self._chunks)} column chunks, the schema {len(self.layout.columns)}")
        head = b"\x19" + _list_header(len(self._chunks), STRUCT)
        self._groups.append(b"".join([head] + self._chunks + [
            b"\x16", _zv(self._group_bytes), b"\x16", _zv(num_rows), b"\x26", _zv(self._group_start),
            b"\x16", _zv(self.offset - self._group_start), b"\x00"]))
        self.num_rows += num_rows
        self._chunks = []
        self._group_bytes = 0

    def finish(self) -> list:
        """The file's buffers, footer included; the assembler is spent afterwards."""
        if self._chunks:
            raise ValueError("a row group was started but not ended")
        lay = self.layout
        out = bytearray(lay._meta_prefix)
        _fields_into(out, ((3, I64, self.num_rows), (4, LIST, (STRUCT, self._groups))), 2)
        meta = bytes(out + lay._tail)
        self.buffers += [meta, _struct.pack("<I", len(meta)), b"PAR1"]
        return self.buffers
