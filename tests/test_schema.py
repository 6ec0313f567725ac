"""Schemas: loading, pyarrow types, validation at the write boundary, migration, refusal of newer versions."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from grabdata import schema
from grabdata.errors import SchemaError, SchemaVersionError
from grabdata.io import parquet


def markers_rows(n=4, *, camera=True):
    cols = {
        "sequence": pa.array(["s1_mug_pass_1"] * n).dictionary_encode(),
        "frame": pa.array(np.arange(n, dtype=np.int32)),
        "time": pa.array(np.arange(n) / 120.0),
        "model": pa.array(["s1"] * n).dictionary_encode(),
        "marker": pa.array(["RTHM"] * n).dictionary_encode(),
        "x": pa.array(np.ones(n, np.float32)),
        "y": pa.array(np.ones(n, np.float32)),
        "z": pa.array(np.full(n, np.nan, np.float32)),
        "residual": pa.array(np.zeros(n, np.float32)),
    }
    if camera:
        cols["camera_mask"] = pa.array(np.full(n, 3, np.uint8))
    return pa.table(cols)


def test_every_schema_file_loads_and_builds_arrow():
    assert {"markers", "sequences", "analog"} <= set(schema.tables())
    for name in schema.tables():
        s = schema.load(name)
        arrow = s.arrow()
        assert arrow.metadata[b"grabdata.schema"] == s.tag.encode()
        assert arrow.names[: len(s.partition)] == list(s.partition)
        for f in s.fields:
            assert f.description, f"{s.tag}.{f.name} has no description"


def test_type_strings():
    assert schema.arrow_type("fixed_size_list<float32, 3>") == pa.list_(pa.float32(), 3)
    assert schema.arrow_type("list<string>") == pa.list_(pa.string())
    assert schema.arrow_type("dictionary<string>") == pa.dictionary(pa.int32(), pa.string())
    with pytest.raises(SchemaError, match="unknown type"):
        schema.arrow_type("float16x")


def test_units_travel_in_field_metadata():
    f = schema.load("markers").arrow().field("x")
    assert f.metadata[b"unit"] == b"m"


def test_validate_accepts_a_good_table_and_orders_columns():
    t = markers_rows()
    shuffled = t.select(list(reversed(t.column_names)))
    out = schema.load("markers").validate(shuffled)
    assert out.column_names == [f.name for f in schema.load("markers").fields]


def test_validate_collects_every_mismatch_into_one_error():
    t = markers_rows().drop_columns(["x", "residual"]).append_column("bogus", pa.array([1, 2, 3, 4]))
    t = t.set_column(t.column_names.index("frame"), "frame", pa.array([0.0, 1.0, 2.0, 3.0]))
    with pytest.raises(SchemaError) as err:
        schema.load("markers").validate(t)
    msg = str(err.value)
    for needle in ("missing column 'x'", "missing column 'residual'", "extra column 'bogus'", "column 'frame' is double"):
        assert needle in msg
    assert msg.count("\n  - ") == 4


def test_validate_refuses_nulls_in_non_nullable_fields():
    t = markers_rows()
    t = t.set_column(t.column_names.index("frame"), "frame", pa.array([0, None, 2, 3], pa.int32()))
    with pytest.raises(SchemaError, match="'frame' has 1 nulls"):
        schema.load("markers").validate(t)


def test_older_version_is_migrated_on_read(tmp_path):
    v1 = schema.load("markers", 1)
    path = tmp_path / "markers" / "subject=s1" / "object=mug" / "intent=pass" / "old.parquet"
    parquet.write_table(markers_rows(camera=False), path, v1)
    assert parquet.read_schema_tag(path)[0] == "markers/1"
    t = parquet.read_table(tmp_path / "markers", "markers")
    assert t.schema.metadata[b"grabdata.schema"] == b"markers/2"
    assert t.column("camera_mask").null_count == 4
    assert t.column("subject").to_pylist() == ["s1"] * 4
    assert np.isnan(t.column("z").to_numpy()).all()


def test_newer_version_is_refused_naming_the_grabdata_that_reads_it(tmp_path):
    t = schema.load("markers").validate(markers_rows())
    meta = dict(t.schema.metadata)
    meta[b"grabdata.schema"] = b"markers/9"
    meta[b"grabdata.version"] = b"7.1.0"
    path = tmp_path / "new.parquet"
    pq.write_table(t.replace_schema_metadata(meta), path)
    with pytest.raises(SchemaVersionError) as err:
        parquet.read_table(path, "markers")
    assert "grabdata>=7.1.0" in str(err.value) and "markers v9" in str(err.value) and str(path) in str(err.value)


def test_loading_an_unknown_version():
    with pytest.raises(SchemaVersionError, match="newer"):
        schema.load("markers", 99)
    with pytest.raises(SchemaError, match="no schema for table"):
        schema.load("nonsense")


def test_reading_a_file_of_another_table_is_refused(tmp_path):
    path = tmp_path / "m.parquet"
    parquet.write_table(markers_rows(), path, schema.load("markers"))
    with pytest.raises(SchemaError, match="holds table 'markers'"):
        parquet.read_table(path, "sequences")


def test_schema_files_are_language_neutral_json():
    for path in sorted(schema.SCHEMA_DIR.glob("*/v*.json")):
        doc = json.loads(path.read_text())
        assert set(doc) >= {"table", "version", "fields", "description"}
