"""Benchmark per-frame contact distances: the grid-SDF fast path against the exact brute-force reference.

Examples::

    python tools/bench/contact.py --json
    python tools/bench/contact.py --json --objects mug --frames 128 --ref-frames 1
    python tools/bench/contact.py --json --threads 2

``--json`` prints one JSON object. Per object (default: the thin-walled mug,
a sphere and the Stanford bunny), on the same random right-hand poses
placed near the surface (one hand vertex within ±6 mm of a random surface
point, the rest wherever the pose puts them), one torch/numpy thread:

* ``hand_to_object``: the signed distance of every hand vertex to the
  object (grid SDF, exact inside the 10 mm band) against
  ``grabdata.objects.sdf.exact_signed_distance`` (every vertex against every
  triangle, sign by winding number): frames/s of each, the speed-up, the
  largest error in mm over the vertices within the band, whether every sign
  agrees;
* ``contact``: the whole per-frame work of the contact stage after posing
  (both directions with the stage's bands: hand → object exact out to the
  contact threshold + 2.5 mm outside and 10 mm inside, object → hand out to
  the threshold + 1 mm, + labels) against the brute-force reference of both
  directions (``exact=True``), and object → hand alone over the full 10 mm band;
  the ``stage_*`` fields check those narrower bands against the reference
  (largest error in mm, vertices skipped, signs);
* the one-off grid build time.

Every speed-up is given twice: ``speedup`` from wall-clock time and
``cpu_speedup`` from the process's CPU time. Both measure one thread; on a
shared machine the wall clock also counts other processes' work, and since
the fast path and the reference run at different moments their loads differ
(``load_average_1min_at_start`` / ``_at_end`` say how busy it was).

``trimesh.proximity.signed_distance`` is tried first; without rtree (not a
grabdata dependency) it cannot run, and the JSON says so under
``trimesh_reference``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

#: Objects benchmarked by default: thin-walled, convex, organic.
DEFAULT_OBJECTS = ("mug", "spheremedium", "stanfordbunny")
#: Timed runs of each fast path; the fastest counts (the reference runs once: seconds per frame).
REPEATS = 3
#: Half-width (metres) of the offset along the normal at which a hand vertex is put.
PLACE_OFFSET = 0.006


def near_poses(hand, obj, n: int, seed: int) -> np.ndarray:
    """(n, V, 3) float64 hand vertices, object frame, each pose touching the object somewhere."""
    import torch
    import trimesh
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    normals = trimesh.Trimesh(obj.vertices, obj.faces, process=False).vertex_normals
    go = torch.from_numpy(Rotation.random(n, random_state=seed).as_rotvec())
    hp = torch.from_numpy(rng.normal(0.0, 0.25, (n, 45)))
    with torch.no_grad():
        v = hand(go, hp).vertices.numpy()
    for b in range(n):
        i, j = rng.integers(hand.num_vertices), rng.integers(len(obj.vertices))
        v[b] += obj.vertices[j] + normals[j] * rng.uniform(-PLACE_OFFSET, PLACE_OFFSET) - v[b, i]
    return v


def _trimesh_reference() -> str | None:
    """None when trimesh.proximity.signed_distance runs here, else why not."""
    import trimesh

    try:
        trimesh.proximity.signed_distance(trimesh.creation.icosphere(), np.zeros((1, 3)))
    except Exception as exc:  # noqa: BLE001 - report whatever stops it
        return f"{type(exc).__name__}: {exc}"
    return None


def bench_object(name: str, frames: int, ref_frames: int, seed: int) -> dict:
    import torch

    from grabdata.contact import CONTACT_BAND, CONTACT_DISTANCE, contact_labels, hand_to_object, object_to_hand
    from grabdata.contact.stage import HAND_BAND_MARGIN, OBJECT_BAND_MARGIN
    from grabdata.models.hand import HandModel
    from grabdata.objects import get_object
    from grabdata.objects.sdf import object_sdf

    hand = HandModel("right", dtype=torch.float64)
    faces, parts = hand.faces.numpy(), hand.part_labels.numpy()
    obj = get_object(name)
    t0 = time.perf_counter()
    sdf = object_sdf(obj)
    build = time.perf_counter() - t0
    pv = near_poses(hand, obj, frames, seed)
    hand_to_object(sdf, pv[:2])  # warm the torch tensors of the grid

    def best(fn):
        """(wall, cpu seconds per frame, result): the fastest of REPEATS runs, each clock on its own
        (the machine may be shared: wall time then counts others' work, CPU time does not)."""
        walls, cpus, out = [], [], None
        for _ in range(REPEATS):
            w0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            walls.append((time.perf_counter() - w0) / frames)
            cpus.append((time.process_time() - c0) / frames)
        return min(walls), min(cpus), out

    def once(fn, n):
        """(wall, cpu seconds per frame, result) of one run over n frames."""
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n, out

    fast_h2o, fast_h2o_cpu, d = best(lambda: hand_to_object(sdf, pv))
    fast_o2h, _, s = best(lambda: object_to_hand(pv, faces, sdf.vertices, hand_sdf=d))
    stage_band = CONTACT_DISTANCE + OBJECT_BAND_MARGIN
    hand_band = CONTACT_DISTANCE + HAND_BAND_MARGIN
    stage_h2o, stage_h2o_cpu, ds = best(lambda: hand_to_object(sdf, pv, band=hand_band, inside_band=CONTACT_BAND))

    def stage_rest():
        surf = object_to_hand(pv, faces, sdf.vertices, hand_sdf=ds, band=stage_band)
        return contact_labels(ds, surf, parts), surf

    rest, rest_cpu, (_, ss) = best(stage_rest)
    fast_contact, fast_contact_cpu = stage_h2o + rest, stage_h2o_cpu + rest_cpu

    exact_h2o, exact_h2o_cpu, ref = once(lambda: hand_to_object(sdf, pv[:ref_frames], exact=True), ref_frames)
    exact_o2h, exact_o2h_cpu, ref_s = once(lambda: object_to_hand(pv[:1], faces, sdf.vertices, exact=True), 1)
    exact_contact, exact_contact_cpu = exact_h2o + exact_o2h, exact_h2o_cpu + exact_o2h_cpu

    band = np.abs(ref) < CONTACT_BAND
    err = np.abs(d[:ref_frames] - ref)[band]
    sband = np.abs(ref_s.distance) < CONTACT_BAND
    serr = np.abs(s.distance[:1] - ref_s.distance)[sband]
    # the stage's narrower bands, where the table needs exact values: hand vertices out to the contact
    # threshold and inside down to the full band (less the 2 mm level's reading error), object vertices
    # out to the object band
    hmask = (ref <= CONTACT_DISTANCE) & (ref > -(CONTACT_BAND - 0.002))
    herr = np.abs(ds[:ref_frames] - ref)[hmask]
    omask = np.abs(ref_s.distance) < stage_band
    oerr = np.abs(ss.distance[:1] - ref_s.distance)[omask]
    return {
        "object": name,
        "object_vertices": int(len(obj.vertices)),
        "object_faces": int(len(obj.faces)),
        "thin_walled": bool(obj.thin_walled),
        "grid_build_s": round(build, 3),
        "grid_nodes": list(sdf.num_nodes),
        "hand_to_object": {
            "fast_frames_per_s": round(1 / fast_h2o, 2),
            "exact_frames_per_s": round(1 / exact_h2o, 4),
            "speedup": round(exact_h2o / fast_h2o, 1),
            "fast_cpu_frames_per_s": round(1 / fast_h2o_cpu, 2),
            "exact_cpu_frames_per_s": round(1 / exact_h2o_cpu, 4),
            "cpu_speedup": round(exact_h2o_cpu / fast_h2o_cpu, 1),
            "band_vertices_checked": int(band.sum()),
            "max_error_in_band_mm": float(err.max() * 1e3) if len(err) else 0.0,
            "signs_agree": bool((np.sign(d[:ref_frames]) == np.sign(ref)).all()),
        },
        "contact": {
            "object_to_hand_fast_frames_per_s_10mm_band": round(1 / fast_o2h, 2),
            "object_band_m": stage_band,
            "hand_band_m": hand_band,
            "fast_frames_per_s": round(1 / fast_contact, 2),
            "exact_frames_per_s": round(1 / exact_contact, 4),
            "speedup": round(exact_contact / fast_contact, 1),
            "fast_cpu_frames_per_s": round(1 / fast_contact_cpu, 2),
            "exact_cpu_frames_per_s": round(1 / exact_contact_cpu, 4),
            "cpu_speedup": round(exact_contact_cpu / fast_contact_cpu, 1),
            "signs_agree": bool((np.sign(s.distance[:1][sband]) == np.sign(ref_s.distance[sband])).all()),
            "object_band_vertices_checked": int(sband.sum()),
            "max_object_error_in_band_mm": float(serr.max() * 1e3) if len(serr) else 0.0,
            "object_vertices_skipped_in_band": int((~np.isfinite(s.distance[:1]) & sband).sum()),
            "stage_hand_vertices_checked": int(hmask.sum()),
            "stage_max_hand_error_mm": float(herr.max() * 1e3) if len(herr) else 0.0,
            "stage_object_vertices_checked": int(omask.sum()),
            "stage_max_object_error_mm": float(oerr.max() * 1e3) if len(oerr) else 0.0,
            "stage_object_vertices_skipped": int((~np.isfinite(ss.distance[:1]) & omask).sum()),
            "stage_signs_agree": bool((np.sign(ds[:ref_frames]) == np.sign(ref)).all()
                                      and (np.sign(ss.distance[:1][omask]) == np.sign(ref_s.distance[omask])).all()),
        },
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--objects", default=",".join(DEFAULT_OBJECTS), help="comma-separated catalog names")
    ap.add_argument("--frames", type=int, default=64, help="frames timed on the fast path")
    ap.add_argument("--ref-frames", type=int, default=2, help="frames of the brute-force reference (seconds each)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the goal is stated for one)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if not 1 <= args.ref_frames <= args.frames:
        ap.error("--ref-frames must be between 1 and --frames")
    result = {
        "benchmark": "contact.distances",
        "reference": "grabdata.objects.sdf.exact_signed_distance (brute force, winding-number sign)",
        "trimesh_reference": _trimesh_reference() or "available (not used: same frames would take as long as brute force here)",
        "threads": args.threads,
        "frames": args.frames,
        "ref_frames": args.ref_frames,
        "hand_vertices": None,
        "objects": [],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        "timing": (f"fast paths: best of {REPEATS} runs over all frames; reference: one run over ref_frames; "
                   "speedup from wall-clock time, cpu_speedup from process CPU time (the same single thread; "
                   "it leaves out other processes' load on a shared machine)"),
    }
    from grabdata.models.hand import HandModel

    result["hand_vertices"] = HandModel("right").num_vertices
    for k, name in enumerate(args.objects.split(",")):
        result["objects"].append(bench_object(name.strip(), args.frames, args.ref_frames, args.seed + k))
    result["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for o in result["objects"]:
            h, c = o["hand_to_object"], o["contact"]
            print(f"{o['object']:>14}: hand→object {h['fast_frames_per_s']:8.1f} frames/s ({h['speedup']:.0f}x, "
                  f"max err {h['max_error_in_band_mm']:.2e} mm); contact {c['fast_frames_per_s']:7.1f} frames/s ({c['speedup']:.0f}x)")
    return result


if __name__ == "__main__":
    main()
