"""``grabdata demo``: a synthetic capture session through the whole pipeline, on the embedded default.

It writes a synthetic capture session (``grabdata.capture``: C3D files and their
ground truth, ``OUT/capture``), runs ``pipelines/demo.toml`` over it into a
dataset root (``OUT/root``: ingest, object and hand fits, pose MCAPs, contact,
affordances, GrabNet splits), validates the root, scores the fit against the
truth (Table S.1) and writes the contact statistics and plots (``OUT/plots``),
trains GrabNet for a few epochs (``OUT/grabnet``), rolls the scripted Adroit
grasp out on the mug at its human affordance (run ``demo_mug_scripted``, with
rerun recordings in ``OUT/recordings``), writes a rerun recording of every
sequence with the ground-truth meshes beside the markers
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


#: The demo's robot rollouts: the scripted grasp on the mug, reaching for the human affordance.
ROLLOUT = dict(object_name="mug", policy_spec="scripted", episodes=2, run="demo_mug_scripted")
#: The demo's GrabNet run: a few epochs to show the path end to end (it is far from converged).
GRABNET_EPOCHS = 3


def run_demo(out: str | Path = "grabdata-demo", *, seed: int = 0, workers: int | None = None, console: Console | None = None) -> dict:
    """Run the demo into ``out`` and return a summary (paths, counts, figures)."""
    console = console or Console()
    out = Path(out)
    capture, root = out / "capture", out / "root"
    console.print(f"[bold]1/6[/bold] writing a synthetic capture session to {capture}")
    session = generate_session(capture, seed=seed, workers=workers, progress=True, **SESSION)

    console.print(f"[bold]2/6[/bold] running {DEMO_CONFIG.name} into {root}")
    config = load_config(DEMO_CONFIG)
    config["ingest"] = {**config.get("ingest", {}), "sources": [str(capture)]}
    if "fit_hands" in config["pipeline"]["stages"]:
        config["fit_hands"] = {**config.get("fit_hands", {}), "betas_root": str(session.truth)}
    reports = run_pipeline(config, root, executor=LocalExecutor(workers))

    console.print("[bold]3/6[/bold] validating the root; the fit against the ground truth; contact statistics")
    problems = Store(root).validate()
    if problems:
        raise StoreError("demo root failed validation:\n" + "\n".join(problems))
    from grabdata.contact.stats import contact_stats
    from grabdata.fit.metrics import evaluate, format_report, object_pose_error

    evaluation = evaluate(session.truth, root)
    evaluation["object_pose"] = object_pose_error(session.truth, root)
    console.print(format_report(evaluation), highlight=False)
    stats = contact_stats(root, out / "plots", intent="use")
    pen = stats["penetration"]["max"]
    console.print(f"contact: {stats['penetration']['rows']} 'use' hand-frames; per-frame max penetration "
                  f"{pen['mean_mm']:.2f} ± {pen['std_mm']:.2f} mm; plots in {out / 'plots'}", highlight=False)

    split_counts = _split_counts(root)
    grabnet = {}
    if split_counts.get("train") and split_counts.get("val"):
        console.print(f"[bold]4/6[/bold] training GrabNet for {GRABNET_EPOCHS} epochs on the split {split_counts} (CoarseNet, then RefineNet)")
        from grabdata.train.grabnet import TrainConfig, train_grabnet

        grabnet = train_grabnet(root, out / "grabnet", TrainConfig(epochs=GRABNET_EPOCHS, seed=seed), console=console)
    else:
        console.print(f"[bold]4/6[/bold] GrabNet: the split has no train or val frames ({split_counts}); training skipped")

    console.print(f"[bold]5/6[/bold] robot: {ROLLOUT['episodes']} scripted Adroit episodes grasping the {ROLLOUT['object_name']} "
                  "at its human affordance (MuJoCo)")
    from grabdata.sim.rollout import run_rollouts

    rollouts = run_rollouts(root, seed=seed, rrd=out / "recordings", overwrite=True, **ROLLOUT)

    console.print("[bold]6/6[/bold] writing rerun recordings")
    recordings = [str(write_recording(root, seq, truth=session.truth)) for seq in sequence_ids(root)]
    info = summarise(root)
    return {
        "capture": str(capture),
        "c3d_files": len(session.files),
        "truth": str(session.truth),
        "root": str(root),
        "stages": [r.to_json() | {"ran": len(r.ran), "skipped": len(r.skipped)} for r in reports],
        "sequences": info["sequences"],
        "fit_vs_truth_mm": {
            "stage_i": evaluation["stage_i"], "stage_ii": evaluation["stage_ii"],
            "object_translation": evaluation["object_pose"]["translation_mm"]},
        "contact": {"penetration_use": stats["penetration"], "plots": str(out / "plots")},
        "grabnet": {"splits": split_counts, "models": {k: str(r.checkpoint) for k, r in grabnet.items()},
                    "best_val": {k: r.best_val for k, r in grabnet.items()}},
        "robot": {k: rollouts[k] for k in ("run", "episodes", "success_rate") if k in rollouts} | {"recordings": str(out / "recordings")},
        "frames": info["frames"],
        "recordings": recordings,
        "next": [f"grabdata info {root}", f"rerun {recordings[0]}" if recordings else "",
                 f"grabdata sim rollout --object apple --policy scripted --episodes 5 --root {root}",
                 f"grabdata train policy --object mug --steps 20000 --out {out / 'policy'}",
                 f"grabdata grasp MESH --model {out / 'grabnet'} --n 10 --out grasps"],
    }


def _split_counts(root: Path) -> dict[str, int]:
    """Frames per GrabNet split in ``root`` (splits with none left out)."""
    import pyarrow.parquet as pq

    counts: dict[str, int] = {}
    for f in sorted((root / "grabnet_frame").glob("split=*/*.parquet")):
        split = f.parent.name.split("=", 1)[1]
        counts[split] = counts.get(split, 0) + pq.read_metadata(f).num_rows
    return counts
