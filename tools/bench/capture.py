"""Benchmark synthetic capture generation, and render a frame of it to a PNG for a look.

Examples::

    python tools/bench/capture.py --json
    python tools/bench/capture.py --json --objects mug,apple --intents use,lift --seconds 3
    python tools/bench/capture.py --png frame.png --objects mug --intents lift

``--json`` prints one JSON object: the time to synthesise the session's
grasps (``grabdata.capture.grasps``, over up to 4 processes), then frames
generated per second by ``generate_session`` with those grasps cached
(motion, batched hand forward, markers, occlusion, noise, C3D and truth
tables, in a temporary folder), and both together. ``--png`` renders one
mid-grasp frame (hands, object, table, markers) with a tiny PIL painter's
renderer: no matplotlib, no GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

# Image size, pixels, and the virtual viewer's distance from what it looks at, metres.
IMAGE_SIZE = (800, 600)
VIEW_DISTANCE = 0.4
FOCAL = 900.0  # pixels
MARKER_DRAW_RADIUS = 0.004  # metres, markers drawn at about their real size


def bench(objects: list[str], intents: list[str], seconds: float, subjects: int) -> dict:
    import torch

    from grabdata.capture import generate_session
    from grabdata.capture import session as cs

    people = [cs.make_subject(int(np.random.SeedSequence([0, k]).generate_state(1)[0]), f"s{k + 1}") for k in range(subjects)]
    keys = cs._session_grasps(people, objects, intents, seconds)
    t0 = time.perf_counter()
    cs._precompute_grasps(keys, min(4, os.cpu_count() or 1))
    grasp_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = generate_session(Path(tmp) / "a", subjects=subjects, objects=objects, intents=intents,
                                   seconds=seconds, seed=0, progress=False)
        wall = time.perf_counter() - t0
    return {
        "benchmark": "capture.generate_session",
        "subjects": subjects,
        "objects": objects,
        "intents": intents,
        "seconds_per_sequence": seconds,
        "sequences": len(summary.sequences),
        "frames": summary.frames,
        "grasps": len(keys),
        "grasp_synthesis_s": round(grasp_s, 3),
        "sequences_wall_s": round(wall, 3),
        "total_wall_s": round(grasp_s + wall, 3),
        "frames_per_s": round(summary.frames / wall, 1),
        "frames_per_s_with_grasps": round(summary.frames / (grasp_s + wall), 1),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
    }


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World → camera rotation (rows: right, down, forward) for a viewer at ``eye`` looking at ``target``."""
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f])


def render_png(result, frame: int, path: str | Path, view=(0.55, -0.75, 0.45)) -> Path:
    """Paint one frame of a :class:`~grabdata.capture.session.SequenceResult`: meshes shaded, markers as dots.

    Hands are skin-coloured, the object blue, the table brown; markers seen in
    the C3D file are filled (hands orange, object green, table/floor grey),
    missing ones are red rings drawn at their true position. view: (3,)
    direction from the object to the viewer, world frame.
    """
    from PIL import Image, ImageDraw

    from grabdata.capture.session import _hand_model
    from grabdata.objects import get_object

    obj = get_object(result.object)
    R, p = result.motion.object_R[frame], result.motion.object_p[frame]
    target = p + R @ obj.centroid
    eye = target + VIEW_DISTANCE * np.asarray(view, np.float64) / np.linalg.norm(view)
    C = _look_at(eye, target)
    W, H = IMAGE_SIZE

    def project(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = (x - eye) @ C.T
        z = np.maximum(c[..., 2], 1e-3)
        return np.stack([W / 2 + FOCAL * c[..., 0] / z, H / 2 + FOCAL * c[..., 1] / z], -1), c[..., 2]

    tris, colours = [], []
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)

    def add(vertices: np.ndarray, faces: np.ndarray, rgb) -> None:
        t = vertices[faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        facing = ((eye - t.mean(1)) * n).sum(1) > 0
        shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
        tris.append(t[facing])
        colours.append((np.asarray(rgb)[None] * shade[facing, None]).astype(int))

    h = result.scene.table_height
    sx, sy = result.scene.table_size / 2
    table_v = np.array([[-sx, -sy, h], [sx, -sy, h], [sx, sy, h], [-sx, sy, h]])
    add(table_v, np.array([[0, 1, 2], [0, 2, 3]]), (150, 110, 70))
    add(obj.vertices @ R.T + p, obj.faces, (70, 110, 200))
    for side in ("right", "left"):
        add(result.hand_vertices[side][frame], _hand_model(side).faces.numpy(), (235, 190, 160))
    tri = np.concatenate(tris)
    col = np.concatenate(colours)
    xy, depth = project(tri)
    order = np.argsort(-depth.mean(1))
    img = Image.new("RGB", (W, H), (245, 245, 245))
    draw = ImageDraw.Draw(img)
    for k in order:
        draw.polygon([tuple(q) for q in xy[k]], fill=tuple(col[k]))
    mxy, mdepth = project(result.clean[frame])
    missing = result.noisy.missing[frame]
    for m in np.argsort(-mdepth):
        label = result.labels[m]
        x, y = mxy[m]
        rad = max(2.0, FOCAL * MARKER_DRAW_RADIUS / mdepth[m])
        if missing[m]:
            draw.ellipse([x - rad, y - rad, x + rad, y + rad], outline=(220, 30, 30), width=2)
            continue
        fill = (240, 140, 20) if label.startswith(result.subject + ":") else (40, 170, 60) if label.startswith(result.object + ":") else (110, 110, 110)
        draw.ellipse([x - rad, y - rad, x + rad, y + rad], fill=fill, outline=(0, 0, 0))
    draw.text((10, 10), f"{result.sequence}  frame {frame}  ({result.motion.action})", fill=(0, 0, 0))
    img.save(path)
    return Path(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the benchmark as JSON")
    ap.add_argument("--objects", default="mug,apple", help="comma-separated catalog names")
    ap.add_argument("--intents", default="use,pass,lift,offhand")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--subjects", type=int, default=1)
    ap.add_argument("--png", type=Path, help="render a mid-grasp frame of the first object/intent here")
    args = ap.parse_args()
    objects = [o for o in args.objects.split(",") if o]
    intents = [i for i in args.intents.split(",") if i]
    if args.png:
        from grabdata.capture.session import make_subject, simulate_sequence
        from grabdata.objects import get_object

        r = simulate_sequence(make_subject(0), get_object(objects[0]), intents[0], seconds=args.seconds)
        held = np.flatnonzero(r.motion.holder >= 0)
        frame = int(held[min(len(held) - 1, 10)]) if len(held) else r.n_frames // 2
        print(render_png(r, frame, args.png))
    if args.json or not args.png:
        print(json.dumps(bench(objects, intents, args.seconds, args.subjects), indent=2))


if __name__ == "__main__":
    main()
