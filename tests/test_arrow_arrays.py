"""grabdata.io.arrow: Arrow arrays from buffers equal pyarrow's own conversions, and the ingest path never imports pandas."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from grabdata.io import arrow


@pytest.mark.parametrize("dtype", ["int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float32", "float64"])
def test_numeric_columns_equal_pa_array(dtype):
    values = (np.arange(-5, 12) * 3).astype(dtype)
    if values.dtype.kind == "f":
        values[[2, 7]] = [np.nan, np.inf]
    got = arrow.numeric(values[::2])  # a strided view is copied to contiguous memory first
    want = pa.array(values[::2])
    assert got.type == want.type and got.null_count == 0
    assert got.equals(want) or np.array_equal(got.to_numpy(), want.to_numpy(), equal_nan=True)


def test_strings_lists_and_dictionaries_equal_pa_array():
    words = ["", "mug", "s1:RTHM", "größe", "手"]
    assert arrow.strings(words).equals(pa.array(words, pa.string()))
    assert arrow.strings([]).equals(pa.array([], pa.string()))
    rows = [["a", "b"], [], ["ç"]]
    assert arrow.string_lists(rows).equals(pa.array(rows, pa.list_(pa.string())))
    d = arrow.dictionary(np.array([2, 0, 1, 2]), ["x", "y", "z"])
    assert d.equals(pa.DictionaryArray.from_arrays(pa.array([2, 0, 1, 2], pa.int32()), pa.array(["x", "y", "z"])))
    assert arrow.column([3], pa.int32()).equals(pa.array([3], pa.int32()))
    assert arrow.column([["a"]], pa.list_(pa.string())).equals(pa.array([["a"]], pa.list_(pa.string())))
    schema = pa.schema([("a", pa.dictionary(pa.int32(), pa.string())), ("b", pa.list_(pa.float32()))])
    assert arrow.empty(schema).equals(schema.empty_table())


def test_unsupported_inputs_are_refused():
    with pytest.raises(TypeError, match="numpy dtype bool"):
        arrow.numeric(np.zeros(3, bool))
    with pytest.raises(ValueError, match="1-D"):
        arrow.numeric(np.zeros((2, 2)))
    with pytest.raises(TypeError, match="Arrow type"):
        arrow.column([1.0], pa.float16())


def test_ingesting_a_file_never_imports_pandas(tmp_path):
    """pyarrow's pandas probe imports pandas (~0.3 s a process); the ingest path builds its tables without it."""
    from grabdata.io.c3d_writer import write_c3d

    rng = np.random.default_rng(0)
    pts = rng.uniform(-500, 500, (40, 4, 3))
    (tmp_path / "s1").mkdir()
    write_c3d(tmp_path / "s1/mug_lift_1.c3d", pts, ["s1:A", "s1:B", "C", "D"], 100.0)
    code = (
        "import sys; from grabdata.cli import app\n"
        f"sys.argv = ['grabdata', 'ingest', {str(tmp_path / 's1')!r}, '--root', {str(tmp_path / 'root')!r}]\n"
        "try:\n    app()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "assert 'pandas' not in sys.modules, 'pandas was imported'\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]
    assert (tmp_path / "root/manifest.json").is_file()
