"""``grabdata demo``: a synthetic capture session through every stage that exists, on the embedded default.

It writes a synthetic capture session (``grabdata.capture``: C3D files and their
ground truth, ``OUT/capture``), runs ``pipelines/demo.toml`` over it into a
dataset root (``OUT/root``), validates the root, writes a rerun recording of
every sequence with the ground-truth meshes beside the markers
(``OUT/root/recordings``) and returns a summary of where everything is.
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console

from grabdata.capture import generate_session
from grabdata.errors import StoreError
from grabdata.info import summarise
from grabdata.pipeline.executors import LocalExecutor
from grabdata.pipeline.runner import load_config, run_pipeline
from grabdata.query import sequence_ids
from grabdata.store import Store
from grabdata.view import write_recording

__all__ = ["DEMO_CONFIG", "SESSION", "run_demo"]

DEMO_CONFIG = Path(__file__).resolve().parent / "configs" / "demo.toml"
# The embedded default session: small enough for a few minutes on a 2-core laptop,
# varied enough to exercise every intent of S.6 and a thin-walled object.
SESSION = dict(subjects=2, objects=("mug", "apple", "cubesmall"), intents=("use", "pass", "lift", "offhand"), seconds=3.0)


def run_demo(out: str | Path = "grabdata-demo", *, seed: int = 0, workers: int | None = None, console: Console | None = None) -> dict:
    """Run the demo into ``out`` and return a summary (paths, counts)."""
    console = console or Console()
    out = Path(out)
    capture, root = out / "capture", out / "root"
    console.print(f"[bold]1/4[/bold] writing a synthetic capture session to {capture}")
    session = generate_session(capture, seed=seed, workers=workers, progress=True, **SESSION)

    console.print(f"[bold]2/4[/bold] running {DEMO_CONFIG.name} into {root}")
    config = load_config(DEMO_CONFIG)
    config["ingest"] = {**config.get("ingest", {}), "sources": [str(capture)]}
    if "fit_hands" in config["pipeline"]["stages"]:
        config["fit_hands"] = {**config.get("fit_hands", {}), "betas_root": str(session.truth)}
    reports = run_pipeline(config, root, executor=LocalExecutor(workers))

    console.print("[bold]3/4[/bold] validating the root and evaluating the fit against the ground truth")
    problems = Store(root).validate()
    if problems:
        raise StoreError("demo root failed validation:\n" + "\n".join(problems))
    evaluation = None
    if "fit_hands" in config["pipeline"]["stages"]:
        from grabdata.fit.metrics import evaluate, format_report, object_pose_error

        evaluation = evaluate(session.truth, root)
        evaluation["object_pose"] = object_pose_error(session.truth, root)
        console.print(format_report(evaluation), highlight=False)

    console.print("[bold]4/4[/bold] writing rerun recordings")
    recordings = [str(write_recording(root, seq, truth=session.truth)) for seq in sequence_ids(root)]
    info = summarise(root)
    return {
        "capture": str(capture),
        "c3d_files": len(session.files),
        "truth": str(session.truth),
        "root": str(root),
        "stages": [r.to_json() | {"ran": len(r.ran), "skipped": len(r.skipped)} for r in reports],
        "sequences": info["sequences"],
        "fit_vs_truth_mm": None if evaluation is None else {
            "stage_i": evaluation["stage_i"], "stage_ii": evaluation["stage_ii"],
            "object_translation": evaluation["object_pose"]["translation_mm"]},
        "frames": info["frames"],
        "recordings": recordings,
        "next": [f"grabdata info {root}", f"rerun {recordings[0]}" if recordings else ""],
    }
