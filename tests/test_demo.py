"""The demo chain end to end (a smaller session than the embedded default, same code path)."""

import json
from pathlib import Path

from typer.testing import CliRunner

import grabdata.demo as demo
from grabdata.cli import app
from grabdata.store import Store


def test_demo_runs_the_whole_pipeline(tmp_path, monkeypatch):
    monkeypatch.setattr(demo, "SESSION", dict(subjects=1, objects=("mug",), intents=("lift", "use"), seconds=1.5))
    monkeypatch.setattr(demo, "ROLLOUT", dict(demo.ROLLOUT, episodes=1, env_kwargs={"episode_steps": 30}))
    r = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "d"), "--workers", "1"])
    assert r.exit_code == 0, r.output
    summary, _ = json.JSONDecoder().raw_decode(r.output[r.output.index("\n{") + 1:])  # the summary JSON, after the progress lines
    assert summary["sequences"] == 2 and summary["c3d_files"] == 2
    assert [s["stage"] for s in summary["stages"]] == ["ingest", "fit_objects", "fit_hands", "poses_mcap", "contact", "affordance", "split"]
    assert summary["fit_vs_truth_mm"]["stage_ii"]["mean"] < 15  # a real fit, not noise
    assert all(s["failed"] == {} for s in summary["stages"])
    assert Store(summary["root"]).validate() == [] and Store(summary["truth"]).validate() == []
    assert len(summary["recordings"]) == 2
    assert summary["contact"]["penetration_use"]["rows"] > 0 and any(Path(summary["contact"]["plots"]).glob("*.png"))
    assert set(summary["grabnet"]["splits"]) <= {"train", "val", "test"} and summary["grabnet"]["splits"].get("train", 0) == 0  # the mug is a test object
    assert summary["robot"]["episodes"] == 1 and any(Path(summary["robot"]["recordings"]).glob("*.rrd"))
    for rrd in summary["recordings"]:
        assert Path(rrd).stat().st_size > 10_000


def test_view_with_truth_shows_the_ground_truth_meshes_beside_the_markers(tmp_path):
    from rerun.chunk import RrdReader

    from grabdata.capture import generate_session
    from grabdata.pipeline.executors import LocalExecutor
    from grabdata.pipeline.runner import run_stage
    from grabdata.view import write_recording

    session = generate_session(tmp_path / "cap", subjects=1, objects=["mug"], intents=["lift"], seconds=1.0, seed=1, progress=False, workers=1)
    root = tmp_path / "root"
    run_stage("ingest", Store(root), {"sources": [str(tmp_path / "cap")]}, executor=LocalExecutor(1), progress=False)
    run_stage("fit_objects", Store(root), {}, executor=LocalExecutor(1), progress=False)
    rrd = write_recording(root, "s1_mug_lift_1", truth=session.truth)
    entities = {c.entity_path for c in RrdReader(rrd).stream()}
    assert {"/world/markers", "/world/mug", "/world/truth/mug", "/world/truth/right_hand"} <= entities, entities


def test_per_object_intents_take_only_the_sequences_asked_for(tmp_path):
    """object_intents: the listed objects get their own intents; every sequence is the one a plain session makes."""
    import pytest

    from grabdata.capture import generate_session
    from grabdata.errors import InputError

    kw = dict(subjects=1, seconds=0.5, seed=2, progress=False, workers=1)
    mixed = generate_session(tmp_path / "mixed", objects=["cubesmall", "apple"], intents=["lift", "use"],
                             object_intents={"apple": ["lift"]}, **kw)
    assert sorted(p.name for p in mixed.files) == ["apple_lift_1.c3d", "cubesmall_lift_1.c3d", "cubesmall_use_1.c3d"]
    plain = generate_session(tmp_path / "plain", objects=["apple"], intents=["lift"], **kw)
    assert (tmp_path / "mixed/s1/apple_lift_1.c3d").read_bytes() == (tmp_path / "plain/s1/apple_lift_1.c3d").read_bytes()
    assert Store(mixed.truth).validate() == [] and len(plain.sequences) == 1
    with pytest.raises(InputError, match="not among the session's objects"):
        generate_session(tmp_path / "bad", objects=["apple"], intents=["lift"], object_intents={"mug": ["use"]}, **kw)
    with pytest.raises(InputError, match="unknown intent"):
        generate_session(tmp_path / "bad", objects=["apple"], intents=["lift"], object_intents={"apple": ["juggle"]}, **kw)


def test_demo_grabnet_trains_and_grasps_the_held_out_object(tmp_path, monkeypatch):
    """The demo's GrabNet step: both nets trained on the split, then grasps of the test object with a recording."""
    from rich.console import Console

    from grabdata.grabnet.data import grasp_frames, write_frames

    root = tmp_path / "root"
    write_frames(root, "train", grasp_frames(["cubesmall"], 8, seed=0), name="cubesmall")
    write_frames(root, "val", grasp_frames(["apple"], 4, seed=1), name="apple")
    monkeypatch.setattr(demo, "GRABNET", dict(demo.GRABNET, epochs=1, batch_size=4))
    monkeypatch.setattr(demo, "GRABNET_GRASPS", dict(object_name="cubesmall", n=2))
    results, grasps = demo._grabnet(root, tmp_path / "grabnet", 0, Console(quiet=True))
    assert set(results) == {"coarsenet", "refinenet"} and all(r.epochs_run == 1 for r in results.values())
    assert grasps["object"] == "cubesmall" and grasps["n"] == 2 and 0.0 <= grasps["thumb_and_finger_ratio"] <= 1.0
    assert Path(grasps["recording"]).stat().st_size > 10_000 and Path(grasps["png"]).is_file()
    report = json.loads((tmp_path / "grabnet" / "grasps" / "grasps.json").read_text())
    assert report["rotate"] == "yaw" and len(report["grasps"]) == 2
