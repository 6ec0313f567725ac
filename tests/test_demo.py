"""The demo chain end to end (a smaller session than the embedded default, same code path)."""

import json
from pathlib import Path

from typer.testing import CliRunner

import grabdata.demo as demo
from grabdata.cli import app
from grabdata.store import Store


def test_demo_runs_capture_ingest_fit_validate_and_recordings(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "SESSION", dict(subjects=1, objects=("mug",), intents=("lift", "use"), seconds=1.5))
    r = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "d"), "--workers", "1"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output[r.output.index("{"):])
    assert summary["sequences"] == 2 and summary["c3d_files"] == 2
    assert [s["stage"] for s in summary["stages"]] == ["ingest", "fit_objects"]
    assert all(s["failed"] == {} for s in summary["stages"])
    assert Store(summary["root"]).validate() == [] and Store(summary["truth"]).validate() == []
    assert len(summary["recordings"]) == 2
    for rrd in summary["recordings"]:
        assert Path(rrd).stat().st_size > 10_000
