"""``grabdata demo``: a synthetic capture session through every stage that exists, on the embedded default.

It writes the session's C3D files (``OUT/capture``), runs ``pipelines/demo.toml``
over them into a dataset root (``OUT/root``), validates the root, writes a rerun
recording of every sequence (``OUT/root/recordings``) and returns a summary of
where everything is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console

from grabdata.errors import StoreError
from grabdata.info import summarise
from grabdata.io.c3d_writer import write_c3d
from grabdata.pipeline.executors import LocalExecutor
from grabdata.pipeline.runner import load_config, run_pipeline
from grabdata.query import sequence_ids
from grabdata.store import Store
from grabdata.view import write_recording

__all__ = ["DEMO_CONFIG", "run_demo", "write_demo_session"]

DEMO_CONFIG = Path(__file__).resolve().parent / "configs" / "demo.toml"
RATE = 120.0  # Hz, GRAB's Vicon rate
SECONDS = 2.0
OBJECT_MARKERS = 8
HAND_MARKERS = 12
# (subject, object, action) of the demo session; each file is <subject>/<object>_<action>_1.c3d
SESSION = [
    ("s1", "mug", "drink"),
    ("s1", "mug", "pass"),
    ("s1", "apple", "lift"),
    ("s2", "cubesmall", "offhand"),
]
# Writers emulated, one per file, so that the demo exercises the reader's formats.
WRITERS = [
    dict(processor="intel", storage="float", manufacturer={"COMPANY": "Vicon", "SOFTWARE": "Nexus", "VERSION_LABEL": "2.12"}),
    dict(processor="dec", storage="int", manufacturer={"COMPANY": "Vicon", "SOFTWARE": "370", "VERSION_LABEL": "1"}),
    dict(processor="mips", storage="float", manufacturer={"COMPANY": "Motion Analysis", "SOFTWARE": "Cortex", "VERSION_LABEL": "9"}),
    dict(processor="intel", storage="int", manufacturer={"COMPANY": "Qualisys", "SOFTWARE": "QTM", "VERSION_LABEL": "2023"}),
]


def write_demo_session(capture: Path, *, seed: int = 0) -> list[Path]:
    """Write the demo's C3D files: an object lifted and moved by a hand, with occlusions.

    Object markers ride the object rigidly; hand markers follow it with a small
    lag; 1 mm Gaussian noise (S.8) and up to 5 dropped markers per frame.
    """
    rng = np.random.default_rng(seed)
    T = int(RATE * SECONDS)
    t = np.arange(T) / RATE
    paths = []
    for (subject, obj, action), writer in zip(SESSION, WRITERS):
        lift = 0.15 * np.clip(np.sin(np.pi * t / SECONDS), 0, None)  # metres above the table
        yaw = 0.6 * np.sin(2 * np.pi * t / SECONDS)
        centre = np.stack([0.3 * t / SECONDS, 0.05 * np.sin(2 * np.pi * t), 0.8 + lift], axis=-1)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.stack([np.stack([c, -s, 0 * c], -1), np.stack([s, c, 0 * c], -1), np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2)
        body_obj = rng.normal(scale=0.04, size=(OBJECT_MARKERS, 3))
        body_hand = rng.normal(scale=0.05, size=(HAND_MARKERS, 3)) + [0.0, -0.08, 0.04]
        obj_pts = np.einsum("tij,mj->tmi", rot, body_obj) + centre[:, None]
        lagged = np.concatenate([np.repeat(centre[:1], 6, 0), centre[:-6]])
        hand_pts = np.einsum("tij,mj->tmi", rot, body_hand) + lagged[:, None]
        points = np.concatenate([obj_pts, hand_pts], axis=1)
        points += rng.normal(scale=0.001, size=points.shape)  # 1 mm, S.8
        M = points.shape[1]
        for frame in range(T):
            drop = rng.choice(M, size=rng.integers(0, 6), replace=False)
            points[frame, drop] = np.nan
        labels = [f"{obj}:M{i + 1:02d}" for i in range(OBJECT_MARKERS)] + [f"{subject}:RH{i + 1:02d}" for i in range(HAND_MARKERS)]
        path = capture / subject / f"{obj}_{action}_1.c3d"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_c3d(path, points * 1000.0, labels, RATE, units="mm", **writer)
        paths.append(path)
    return paths


def run_demo(out: str | Path = "grabdata-demo", *, seed: int = 0, workers: int | None = None, console: Console | None = None) -> dict:
    """Run the demo into ``out`` and return a summary (paths, counts)."""
    console = console or Console()
    out = Path(out)
    capture, root = out / "capture", out / "root"
    console.print(f"[bold]1/4[/bold] writing a synthetic capture session to {capture}")
    files = write_demo_session(capture, seed=seed)

    console.print(f"[bold]2/4[/bold] running {DEMO_CONFIG.name} into {root}")
    config = load_config(DEMO_CONFIG)
    config["ingest"] = {**config.get("ingest", {}), "sources": [str(capture)]}
    reports = run_pipeline(config, root, executor=LocalExecutor(workers))

    console.print("[bold]3/4[/bold] validating the root")
    problems = Store(root).validate()
    if problems:
        raise StoreError("demo root failed validation:\n" + "\n".join(problems))

    console.print("[bold]4/4[/bold] writing rerun recordings")
    recordings = [str(write_recording(root, seq)) for seq in sequence_ids(root)]
    info = summarise(root)
    return {
        "capture": str(capture),
        "c3d_files": len(files),
        "root": str(root),
        "stages": [r.to_json() | {"ran": len(r.ran), "skipped": len(r.skipped)} for r in reports],
        "sequences": info["sequences"],
        "frames": info["frames"],
        "recordings": recordings,
        "next": [f"grabdata info {root}", f"rerun {recordings[0]}" if recordings else ""],
    }
