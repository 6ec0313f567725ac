"""The fit_objects stage: C3D of a moving catalog object → ingest → object_pose equal to the truth."""

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from grabdata.io.c3d_writer import write_c3d
from grabdata.objects import get_object
from grabdata.pipeline.executors import LocalExecutor
from grabdata.pipeline.runner import run_stage
from grabdata.store import Store


def test_object_poses_from_an_ingested_capture(tmp_path):
    mug = get_object("mug")
    T = 120
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec(np.linspace(0, 1.0, T)[:, None] * np.array([0.3, 0.2, 1.0])).as_matrix()
    t = np.stack([np.linspace(0.1, 0.4, T), np.zeros(T), 0.9 + 0.1 * np.sin(np.linspace(0, np.pi, T))], axis=1)
    pts = np.einsum("tij,kj->tki", R, mug.markers) + t[:, None]
    pts += rng.normal(scale=0.0005, size=pts.shape)
    pts[40:50, 2:] = np.nan  # occluded: interpolated
    stray = rng.normal(size=(T, 1, 3))  # a label the layout does not know
    labels = [f"mug:{n}" for n in mug.marker_names] + ["mug:EXTRA"]
    path = tmp_path / "s1" / "mug_lift_1.c3d"
    path.parent.mkdir()
    write_c3d(path, np.concatenate([pts, stray], axis=1) * 1000, labels, 120.0)

    store = Store(tmp_path / "root")
    run_stage("ingest", store, {"sources": [str(path)]}, executor=LocalExecutor(1), progress=False)
    report = run_stage("fit_objects", store, {}, executor=LocalExecutor(1), progress=False)
    assert report.ran == ["s1_mug_lift_1"]
    assert any("mug:EXTRA" in n for n in report.notes["s1_mug_lift_1"])

    pose = pd.read_parquet(tmp_path / "root" / "object_pose").sort_values("frame")
    assert set(pose["model"]) == {"mug"} and len(pose) == T
    trans = np.stack(pose["translation"].to_numpy())
    assert np.linalg.norm(trans - t, axis=1).max() < 0.002
    rot = Rotation.from_rotvec(np.stack(pose["rotation"].to_numpy()).astype(np.float64))
    err = np.degrees((rot.inv() * Rotation.from_matrix(R)).magnitude())
    assert err.max() < 2.0
    assert (pose["flag"].to_numpy()[40:50] == "interpolated").all()
    assert store.validate() == []
    again = run_stage("fit_objects", store, {}, executor=LocalExecutor(1), progress=False)
    assert again.skipped == ["s1_mug_lift_1"]


def test_the_table_gets_a_pose_from_its_own_markers(tmp_path):
    from grabdata.capture.markers import SURFACE_MARKER_RADIUS, table_markers

    mug = get_object("mug")
    T, height = 60, 0.93
    names, where = table_markers(height, (1.0, 0.7))
    rng = np.random.default_rng(1)
    table = np.broadcast_to(where, (T, len(names), 3)) + rng.normal(scale=0.001, size=(T, len(names), 3))
    table[10:30, 1] = np.nan
    cup = np.broadcast_to(mug.markers + [0.1, 0.0, height], (T, len(mug.markers), 3))
    path = tmp_path / "s1" / "mug_lift_1.c3d"
    path.parent.mkdir()
    write_c3d(path, np.concatenate([table, cup], axis=1) * 1000, [f"table:{n}" for n in names] + [f"mug:{n}" for n in mug.marker_names], 120.0)
    store = Store(tmp_path / "root")
    run_stage("ingest", store, {"sources": [str(path)]}, executor=LocalExecutor(1), progress=False)
    run_stage("fit_objects", store, {}, executor=LocalExecutor(1), progress=False)
    pose = pd.read_parquet(tmp_path / "root" / "object_pose")
    rows = pose[pose["model"] == "table"].sort_values("frame")
    assert set(pose["model"].astype(str)) == {"mug", "table"} and len(rows) == T
    trans = np.stack(rows["translation"].to_numpy())
    np.testing.assert_allclose(trans.mean(0), [0.0, 0.0, height + SURFACE_MARKER_RADIUS], atol=0.001)  # the top's middle
    assert np.degrees(np.linalg.norm(np.stack(rows["rotation"].to_numpy()), axis=1)).max() < 0.5
    assert (rows["flag"] == "fit").all()
