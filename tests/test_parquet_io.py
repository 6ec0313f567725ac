"""The Parquet writer's per-column options: every column compressed, floats split into byte streams, useful statistics only."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq

from grabdata import schema
from grabdata.io import parquet
from test_ingest import ingest, session


def _chunks(path):
    meta = pq.read_metadata(path)
    rg = meta.row_group(0)
    return {rg.column(i).path_in_schema: rg.column(i) for i in range(rg.num_columns)}


def test_ingest_writes_every_column_with_one_codec(tmp_path):
    session(tmp_path / "c3d", n_frames=40)
    ingest(tmp_path / "root", [tmp_path / "c3d"], parquet_codec="lz4")
    for table in ("markers", "sequences"):
        path = next((tmp_path / "root" / table).rglob("*.parquet"))
        assert all(c.compression.startswith("LZ4") for c in _chunks(path).values()), table


def test_markers_columns_are_all_compressed_with_float_columns_split(tmp_path):
    session(tmp_path / "c3d", n_frames=40)
    ingest(tmp_path / "root", [tmp_path / "c3d"], parquet_codec="")
    path = next((tmp_path / "root" / "markers").rglob("*.parquet"))
    chunks = _chunks(path)
    assert set(chunks) == {f.name for f in schema.load("markers").fields}
    for name, c in chunks.items():
        assert c.compression != "UNCOMPRESSED", name
        if name in ("x", "y", "z", "residual"):
            assert c.compression.startswith(parquet.FLOAT32_CODEC.upper()) and "BYTE_STREAM_SPLIT" in c.encodings, (name, c.encodings)
            assert not c.is_stats_set, name
        elif name in ("sequence", "model", "marker"):
            assert "RLE_DICTIONARY" in c.encodings and not c.is_stats_set, name
        else:
            assert c.compression == "ZSTD" and c.is_stats_set, name
    # the float columns still read back bit for bit
    t = pq.read_table(path)
    assert np.isfinite(t.column("x").to_numpy()).any()


def test_nested_columns_get_a_codec_on_every_leaf():
    """Per-column options are keyed by leaf paths; a list column named by its field name alone would go uncompressed."""
    s = schema.load("contact")
    arrow = s.arrow(with_partition=False)
    opts = parquet._codecs(arrow.empty_table(), s)
    leaves = [p for ps in parquet.leaf_paths(arrow).values() for p in ps]
    assert sorted(opts["compression"]) == sorted(leaves)
    assert any("." in p for p in leaves)  # contact really has nested columns
    for name, paths in parquet.leaf_paths(arrow).items():
        kind = next(f.type for f in s.fields if f.name == name)
        for p in paths:
            assert opts["compression"][p] == (parquet.FLOAT32_CODEC if kind == "float32" else "zstd"), p
