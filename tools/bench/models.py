"""Benchmark the open hand model's forward pass against a naive per-vertex loop.

Examples::

    python tools/bench/models.py --json
    python tools/bench/models.py --json --repeats 20 --naive-frames 4

Prints one JSON object: frames per second of ``HandModel.forward`` (vertices
+ joints + keypoints, float32, CPU, ``torch.set_num_threads(1)``) at batch 1
and batch 1024, and of the reference: forward kinematics and skinning in
plain numpy with a Python loop over vertices and joints, one frame at a time
(batch does not change its rate). Timings are medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np
import torch

from grabdata.models.hand import PARENTS, HandModel


def naive_forward(model: HandModel, global_orient: np.ndarray, hand_pose: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """One frame, the obvious way: numpy Rodrigues, FK recursion, per-vertex blend.

    global_orient: (3,), hand_pose: (45,) radians; transl: (3,) metres.
    Returns vertices (V, 3) float64, metres.
    """
    v = model.v_template.double().numpy()
    W = model.weights.double().numpy()
    J = model.j_template.double().numpy()
    aa = np.concatenate([global_orient, hand_pose]).reshape(16, 3)
    G = []
    for j, p in enumerate(PARENTS):
        t = np.linalg.norm(aa[j])
        R = np.eye(3)
        if t > 0:
            k = aa[j] / t
            K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            R = np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K
        L = np.eye(4)
        L[:3, :3], L[:3, 3] = R, J[j] - (J[p] if p >= 0 else 0)
        G.append(L if p < 0 else G[p] @ L)
    out = np.zeros_like(v)
    for i in range(len(v)):
        for j in range(16):
            out[i] += W[i, j] * (G[j][:3, :3] @ (v[i] - J[j]) + G[j][:3, 3])
    return out + transl


def _median_time(fn, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    ap.add_argument("--repeats", type=int, default=10, help="timed repetitions per case")
    ap.add_argument("--naive-frames", type=int, default=3, help="frames timed for the naive loop")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = HandModel("right")
    result = {
        "bench": "models.hand_forward",
        "device": "cpu",
        "torch_threads": torch.get_num_threads(),
        "dtype": "float32",
        "torch": torch.__version__,
        "machine": platform.machine(),
        "vertices": model.num_vertices,
        "faces": int(model.faces.shape[0]),
        "frames_per_s": {},
    }
    with torch.no_grad():
        for B in (1, 1024):
            go, hp = 0.3 * torch.randn(B, 3), 0.4 * torch.randn(B, 45)
            tr, be = 0.1 * torch.randn(B, 3), torch.randn(B, 10)
            dt = _median_time(lambda: model(global_orient=go, hand_pose=hp, transl=tr, betas=be), args.repeats)
            result["frames_per_s"][f"torch_batch_{B}"] = round(B / dt, 1)
    rng = np.random.default_rng(0)
    frames = [(0.3 * rng.normal(size=3), 0.4 * rng.normal(size=45), 0.1 * rng.normal(size=3)) for _ in range(args.naive_frames)]
    dt = _median_time(lambda: [naive_forward(model, *f) for f in frames], max(1, args.repeats // 5))
    result["frames_per_s"]["naive_numpy_loop"] = round(len(frames) / dt, 2)
    # the reference and the model agree on the timed inputs
    go, hp, tr = (torch.tensor(x, dtype=torch.float32)[None] for x in frames[0])
    err = (model(global_orient=go, hand_pose=hp, transl=tr).vertices[0].double().numpy() - naive_forward(model, *frames[0]))
    result["max_abs_diff_vs_naive_m"] = float(np.abs(err).max())
    fps = result["frames_per_s"]
    result["speedup_vs_naive"] = {k: round(fps[k] / fps["naive_numpy_loop"], 1) for k in fps if k.startswith("torch")}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
