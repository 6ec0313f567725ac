"""The ``grabdata`` command line: every subcommand is a thin shell over a library call.

Examples::

    grabdata demo                                   # synthetic session through the whole pipeline
    grabdata ingest session/ --root data            # C3D files → Parquet + MCAP
    grabdata ingest take.c3d --root data --subject s3 --object mug --intent use
    grabdata run pipelines/grab.toml --root data    # every stage of a pipeline, skipping what is current
    grabdata run pipelines/grab.toml --root data --executor ray --address auto
    grabdata validate data                          # re-check every artifact's schema and hash
    grabdata info data --json                       # sequences, frames, subjects, objects, intents
    grabdata view data s1_mug_pass_1                # → data/recordings/s1_mug_pass_1.rrd
    grabdata capture --out session --subjects 2 --objects mug,apple --seed 0
    grabdata fit data                               # object poses from their markers
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from grabdata import __version__
from grabdata.errors import GrabdataError, InputError

app = typer.Typer(
    name="grabdata",
    help="Motion capture of human grasping → schema-versioned ML datasets → dexterous robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

EXIT_INPUT = 2  # bad input: a file, a path or an argument the user must fix
EXIT_FAILED = 1  # anything else grabdata refused to do


def _fail(exc: GrabdataError) -> typer.Exit:
    console.print(f"[bold red]error:[/bold red] {exc}", highlight=False)
    return typer.Exit(EXIT_INPUT if isinstance(exc, InputError) else EXIT_FAILED)


def _version(value: bool) -> None:
    if value:
        out.print(f"grabdata {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[Optional[bool], typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = None,
) -> None:
    """grabdata: ingest, fit, annotate, split, train, simulate, view."""


RootOpt = Annotated[Path, typer.Option("--root", "-r", help="Dataset root folder (created if missing).")]
ExecutorOpt = Annotated[str, typer.Option("--executor", help="Where work units run: local (process pool) or ray.")]
AddressOpt = Annotated[Optional[str], typer.Option("--address", help="Ray cluster address (with --executor ray).")]
WorkersOpt = Annotated[Optional[int], typer.Option("--workers", "-j", help="Parallel workers (default: all cores).")]


def _print_report(report) -> None:
    r = report.to_json()
    out.print(f"[bold]{r['stage']}[/bold]: {len(r['ran'])} written, {len(r['skipped'])} up to date, {len(r['failed'])} failed", highlight=False)
    for key, notes in r["notes"].items():
        for note in notes:
            console.print(f"  [yellow]warning[/yellow] {key}: {note}", highlight=False)
    for key, err in r["failed"].items():
        console.print(f"  [red]failed[/red] {key}: {err}", highlight=False)


def _run_stages(root: Path, config: dict, executor: str, workers: int | None, address: str | None) -> list:
    """Run a pipeline config (a dict) over ``root`` on the chosen executor; print each stage's report.

    Exits 2 when a unit failed on bad input, after the others were committed.
    """
    from grabdata.pipeline.executors import make_executor
    from grabdata.pipeline.runner import run_pipeline

    try:
        ex = make_executor(executor, workers=workers, address=address)
        try:
            reports = run_pipeline(config, root, executor=ex)
        finally:
            ex.close()
    except GrabdataError as exc:
        raise _fail(exc) from None
    for report in reports:
        _print_report(report)
    return reports


def _exit_if_failed(reports) -> None:
    if any(r.failed for r in reports):
        raise typer.Exit(EXIT_INPUT)


@app.command()
def ingest(
    sources: Annotated[list[Path], typer.Argument(help="C3D files or folders (searched recursively).")],
    root: RootOpt,
    subject: Annotated[Optional[str], typer.Option(help="Subject id (default: from the path, e.g. s1/).")] = None,
    object: Annotated[Optional[str], typer.Option("--object", help="Object name (default: from the file name).")] = None,
    intent: Annotated[Optional[str], typer.Option(help="use, pass, lift or offhand (default: from the file name).")] = None,
    mcap: Annotated[bool, typer.Option(help="Also write one MCAP per sequence.")] = True,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    workers: WorkersOpt = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the run report as JSON here.")] = None,
) -> None:
    """Ingest C3D files into ROOT: markers and sequences as Parquet, one MCAP per sequence."""
    params = {"sources": [str(s) for s in sources], "subject": subject, "object": object, "intent": intent, "mcap": mcap}
    params = {k: v for k, v in params.items() if v is not None}
    reports = _run_stages(root, {"pipeline": {"stages": ["ingest"]}, "ingest": params}, executor, workers, address)
    if json_out:
        json_out.write_text(json.dumps(reports[0].to_json(), indent=2) + "\n")
    _exit_if_failed(reports)


@app.command()
def run(
    config: Annotated[Path, typer.Argument(help="Pipeline config (TOML), e.g. pipelines/grab.toml.")],
    root: RootOpt,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Run every stage of a pipeline config over ROOT, skipping units whose inputs and config are unchanged."""
    from grabdata.pipeline.runner import load_config

    try:
        loaded = load_config(config)
    except GrabdataError as exc:
        raise _fail(exc) from None
    _exit_if_failed(_run_stages(root, loaded, executor, workers, address))


@app.command()
def validate(root: Annotated[Path, typer.Argument(help="Dataset root.")]) -> None:
    """Re-check every artifact in ROOT against its schema and hash; exit 1 naming what is wrong."""
    from grabdata.store import Store

    if not root.is_dir():
        raise _fail(InputError(f"{root}: no such folder"))
    problems = Store(root).validate()
    if problems:
        for p in problems:
            console.print(f"[red]✗[/red] {p}", highlight=False)
        console.print(f"{len(problems)} problem(s) in {root}", highlight=False)
        raise typer.Exit(EXIT_FAILED)
    n = len(Store(root).artifacts())
    out.print(f"[green]✓[/green] {root}: {n} artifacts match their schemas and hashes", highlight=False)


@app.command()
def info(
    root: Annotated[Path, typer.Argument(help="Dataset root.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Summarise ROOT: sequences, frames, markers, subjects, objects, intents."""
    from grabdata.info import summarise

    if not root.is_dir():
        raise _fail(InputError(f"{root}: no such folder"))
    try:
        s = summarise(root)
    except GrabdataError as exc:
        raise _fail(exc) from None
    if as_json:
        print(json.dumps(s, indent=2))
        return
    t = Table(title=f"grabdata root {root}", show_header=False)
    for key in ("sequences", "frames", "duration_s", "markers"):
        t.add_row(key, str(s[key]))
    for key in ("subjects", "objects", "intents", "writers", "artifacts"):
        t.add_row(key, ", ".join(f"{k} ({v})" for k, v in s[key].items()) or "-")
    t.add_row("size", f"{s['bytes'] / 1e6:.1f} MB")
    out.print(t)


@app.command()
def view(
    root: Annotated[Path, typer.Argument(help="Dataset root.")],
    sequence: Annotated[str, typer.Argument(help="Sequence id (see grabdata info).")],
    out_path: Annotated[Optional[Path], typer.Option("--out", help="Where to write the .rrd (default ROOT/recordings/SEQUENCE.rrd).")] = None,
    truth: Annotated[Optional[Path], typer.Option("--truth", help="Ground-truth root of a synthetic capture (OUT/truth): its meshes are shown beside the markers.")] = None,
) -> None:
    """Write a rerun recording of one sequence: markers, object and hand meshes on a frame timeline (open with `rerun FILE`)."""
    from grabdata.view import write_recording

    try:
        path = write_recording(root, sequence, out=out_path, truth=truth)
    except GrabdataError as exc:
        raise _fail(exc) from None
    out.print(f"wrote {path}  (open with: rerun {path})", highlight=False)


@app.command()
def fit(
    root: Annotated[Path, typer.Argument(help="Dataset root with ingested sequences.")],
    betas_root: Annotated[Optional[Path], typer.Option("--betas-root", help="Root whose body_pose holds each subject's known shape (S.8), e.g. a capture's truth; default: mean shape.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of stage I's frame picker (and 1-ring start with --init ring).")] = 0,
    init: Annotated[str, typer.Option(help="Stage I start: nominal (the marker set) or ring (S.8: random 1-ring points).")] = "nominal",
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Fit every sequence of ROOT: objects' rigid poses (object_pose), hands by MoSh-style stage I + II (body_pose, marker_placement)."""
    if not root.is_dir():
        raise _fail(InputError(f"{root}: no such folder; ingest C3D files into it first (grabdata ingest FILES --root {root})"))
    hands = {"seed": seed, "init": init, **({"betas_root": str(betas_root)} if betas_root else {})}
    config = {"pipeline": {"stages": ["fit_objects", "fit_hands", "poses_mcap"]}, "fit_objects": {}, "fit_hands": hands, "poses_mcap": {}}
    _exit_if_failed(_run_stages(root, config, executor, workers, address))


eval_app = typer.Typer(help="Evaluate a stage's output against ground truth.", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


@eval_app.command("fit")
def eval_fit(
    root: Annotated[Path, typer.Argument(help="A fitted root (grabdata fit).")],
    truth: Annotated[Path, typer.Option("--truth", help="The capture's ground-truth root (OUT/truth).")],
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the figures as JSON here.")] = None,
) -> None:
    """Table S.1's figures (stage-I latent markers, stage-II vertex-to-vertex) and object pose error, beside GRAB's."""
    from grabdata.fit.metrics import evaluate, format_report, object_pose_error

    for p in (root, truth):
        if not p.is_dir():
            raise _fail(InputError(f"{p}: no such folder"))
    try:
        report = evaluate(truth, root)
        report["object_pose"] = object_pose_error(truth, root)
    except (GrabdataError, KeyError, FileNotFoundError) as exc:
        raise _fail(InputError(f"cannot evaluate {root} against {truth}: {exc}")) from None
    out.print(format_report(report), highlight=False)
    if json_out:
        json_out.write_text(json.dumps(report, indent=2) + "\n")


@app.command()
def contact(
    root: Annotated[Path, typer.Argument(help="Root with body_pose and object_pose (fitted, or a capture's truth root).")],
    exact: Annotated[bool, typer.Option("--exact", help="Brute-force exact distances (the slow reference; seconds per frame).")] = False,
    contact_distance: Annotated[float, typer.Option(help="A vertex this close (m) to the other surface, or inside it, is in contact.")] = 0.0045,
    executor: ExecutorOpt = "local",
    address: AddressOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Annotate per-vertex hand–object contact, part labels and penetration for every sequence of ROOT."""
    if not root.is_dir():
        raise _fail(InputError(f"{root}: no such folder"))
    config = {"pipeline": {"stages": ["contact"]}, "contact": {"exact": exact, "contact_distance": contact_distance}}
    _exit_if_failed(_run_stages(root, config, executor, workers, address))


@app.command()
def demo(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the demo's capture, root and recordings.")] = Path("grabdata-demo"),
    seed: Annotated[int, typer.Option(help="Seed of the synthetic session.")] = 0,
    workers: WorkersOpt = None,
) -> None:
    """Run the whole pipeline on an embedded synthetic capture session and print where the outputs are."""
    from grabdata.demo import run_demo

    try:
        summary = run_demo(out_dir, seed=seed, workers=workers, console=out)
    except GrabdataError as exc:
        raise _fail(exc) from None
    out.print_json(json.dumps(summary))


@app.command()
def capture(
    out_dir: Annotated[Path, typer.Option("--out", help="Session folder: OUT/<subject>/<object>_<intent>_<rep>.c3d and the truth root OUT/truth.")],
    subjects: Annotated[int, typer.Option(help="Number of synthetic subjects (s1 … sN).")] = 2,
    objects: Annotated[str, typer.Option(help="Comma-separated catalog objects.")] = "mug,apple,cubesmall,wineglass",
    intents: Annotated[str, typer.Option(help="Comma-separated intents: use, pass, lift, offhand.")] = "use,pass,lift,offhand",
    seconds: Annotated[float, typer.Option(help="Length of each sequence, seconds.")] = 4.0,
    seed: Annotated[int, typer.Option(help="Session seed: the same seed writes the same bytes.")] = 0,
    repetitions: Annotated[int, typer.Option(help="Sequences per subject × object × intent.")] = 1,
    body: Annotated[Optional[bool], typer.Option("--body/--no-body", help="Include the whole body (IK behind the hands, 45 body markers); default: grabdata.capture.session.BODY_MODEL.")] = None,
) -> None:
    """Write a synthetic capture session: Vicon-like C3D files (S.8 noise, occlusion) and their ground truth."""
    from grabdata.capture import generate_session

    try:
        summary = generate_session(out_dir, subjects=subjects, objects=objects.split(","), intents=intents.split(","),
                                   seconds=seconds, seed=seed, repetitions=repetitions, progress=True, body=body)
    except GrabdataError as exc:
        raise _fail(exc) from None
    out.print(f"wrote {len(summary.files)} C3D files ({summary.frames} frames) to {summary.out}; "
              f"ground truth in {summary.truth}  (next: grabdata ingest {summary.out} --root ROOT)", highlight=False)


train_app = typer.Typer(help="Train a model on a root's tables (GrabNet, robot policies, the affordance model).", no_args_is_help=True)
app.add_typer(train_app, name="train")
sim_app = typer.Typer(help="Simulate dexterous robot grasping in MuJoCo (Adroit hand) and log rollouts.", no_args_is_help=True)
app.add_typer(sim_app, name="sim")


# --- contact statistics and plots (issue 5): `grabdata stats` ---


# --- GrabNet (issue 6): `grabdata split`, `train grabnet`, `eval grabnet`, `grasp` ---


# --- robot side (issue 7): `sim rollout`, `train policy`, `train affordance`, `eval policy` ---


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
