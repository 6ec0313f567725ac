"""Benchmark of the ``markers`` Parquet file: grabdata's direct encoder against pyarrow on the same recording.

Examples::

    python tools/bench/markers_parquet.py --json
    python tools/bench/markers_parquet.py --json --cases small:300

Per case (``small``: 100 markers × 600 frames; ``large``: 100 × 60,000), one
thread (pyarrow's CPU and IO pools set to 1), best and median milliseconds of:

- ``pyarrow_table_ms``: :func:`grabdata.ingest.tables.markers_table` per row group (the Arrow table alone);
- ``pyarrow_encode_ms``: that table validated and ``pq.write_table`` into memory, with ingest's options (the peer);
- ``pyarrow_write_ms``: the same through :func:`grabdata.io.parquet.write_row_groups` to a file (what ingest did);
- ``grabdata_encode_ms`` / ``grabdata_write_ms``: :mod:`grabdata.ingest.markers_parquet` into memory / to a file.

Files are written below a deferred-sync folder, as ingest writes them (the
store fsyncs at its commit), each to a new name, removed outside the timing.
Also the file sizes both ways and the speed-ups. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import ingest_read  # noqa: E402

from grabdata import schema  # noqa: E402
from grabdata.ingest import markers_parquet  # noqa: E402
from grabdata.ingest.tables import markers_row_groups, markers_table  # noqa: E402
from grabdata.io import parquet  # noqa: E402
from grabdata.io.atomic import deferred_sync  # noqa: E402
from grabdata.io.c3d import read_c3d  # noqa: E402

CASES = {"small": (600, 100), "large": (60_000, 100)}
CODEC = "lz4"  # ingest's default (grabdata.ingest.stage.PARQUET_CODEC)


def timed(fn, repeats: int, path: Path | None = None) -> list[float]:
    """[best, median] milliseconds of ``fn(path_i)`` over ``repeats`` calls (one warm-up), each to a new file."""
    fn(None if path is None else path.with_name(f"warm-{path.name}"))
    times = []
    for i in range(repeats):
        p = None if path is None else path.with_name(f"{i}-{path.name}")
        t0 = time.perf_counter()
        fn(p)
        times.append(time.perf_counter() - t0)
        if p is not None:
            os.unlink(p)
    return [round(min(times) * 1e3, 4), round(float(np.median(times)) * 1e3, 4)]


def bench_case(rec, repeats: int, work: Path) -> dict:
    s = schema.load("markers")
    groups = markers_row_groups(rec, parquet.ROW_GROUP_ROWS)

    def pyarrow_write(p):
        parquet.write_row_groups((markers_table(rec, "seq", *g) for g in groups), p, s, codec=CODEC)

    def pyarrow_encode(_):
        for g in groups:
            t = s.validate(markers_table(rec, "seq", *g))
            pq.write_table(t, pa.BufferOutputStream(), row_group_size=parquet.ROW_GROUP_ROWS, **parquet.column_options(t.schema, s, codec=CODEC))

    out = {"frames": rec.n_frames, "markers": rec.n_markers, "repeats": repeats}
    with deferred_sync(work):
        out["pyarrow_table_ms"] = timed(lambda _: [markers_table(rec, "seq", *g) for g in groups], repeats)
        out["pyarrow_encode_ms"] = timed(pyarrow_encode, repeats)
        out["pyarrow_write_ms"] = timed(pyarrow_write, repeats, work / "pyarrow.parquet")
        out["grabdata_encode_ms"] = timed(lambda _: markers_parquet.encode_markers(rec, "seq", codec=CODEC), repeats)
        out["grabdata_write_ms"] = timed(lambda p: markers_parquet.write_markers(rec, "seq", p, codec=CODEC), repeats, work / "grabdata.parquet")
        pyarrow_write(work / "pyarrow.parquet")
        markers_parquet.write_markers(rec, "seq", work / "grabdata.parquet", codec=CODEC)
    out["pyarrow_bytes"] = os.path.getsize(work / "pyarrow.parquet")
    out["grabdata_bytes"] = os.path.getsize(work / "grabdata.parquet")
    a, b = pq.read_table(work / "pyarrow.parquet"), pq.read_table(work / "grabdata.parquet")
    for name in a.column_names:  # the same table (floats bit for bit: Arrow's equals holds NaN unequal to itself)
        x, y = a[name].combine_chunks(), b[name].combine_chunks()
        assert x.equals(y) if not pa.types.is_floating(x.type) else np.array_equal(x.to_numpy().view(np.uint32), y.to_numpy().view(np.uint32)), name
    out["speedup_encode"] = round(out["pyarrow_encode_ms"][0] / out["grabdata_encode_ms"][0], 2)
    out["speedup_write"] = round(out["pyarrow_write_ms"][0] / out["grabdata_write_ms"][0], 2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--cases", nargs="*", default=["small:300", "large:20"], help="NAME:REPEATS, NAME one of " + ", ".join(CASES))
    args = ap.parse_args(argv)
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    rng = np.random.default_rng(ingest_read.SEED)
    result = {"benchmark": "markers_parquet", "codec": CODEC, "load_1min": round(os.getloadavg()[0], 2), "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for spec in args.cases:
            name, repeats = spec.split(":") if ":" in spec else (spec, "20")
            frames, markers = CASES[name]
            rec = read_c3d(ingest_read.make_file(tmp / f"{name}.c3d", frames, markers, rng, "smooth"))
            work = tmp / name
            work.mkdir()
            result["cases"][name] = bench_case(rec, int(repeats), work)
    print(json.dumps(result, indent=2) if args.json else result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
