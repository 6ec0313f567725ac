"""A grabnet_frame root from synthesised grasps of catalog objects, S.9.1's object split kept.

Examples::

    python tools/grabnet_synth_root.py /tmp/gn/root --grasps 3 --poses 8 --cache /tmp/gn/grasps
    GRABDATA_SDF_CACHE=/tmp/gn/sdf grabdata train grabnet /tmp/gn/root --batch-size 32 --sdf-mm 2 --out /tmp/gn/run

Train = every catalog object outside S.9.1's val and test objects (41 of
them, :func:`grabdata.grabnet.data.training_objects`); val = ``--val``
(default apple), test = ``--test`` (default mug). Each object gets
``--grasps`` optimised grasps (:func:`grabdata.capture.grasps.synthesize_grasp`,
seeds ``1000 k + g``; cached as .npz in ``--cache``, ~4-8 s each without it),
grasps without thumb + another finger in contact dropped (S.9.1 rule iv),
seen under ``--poses`` yaw rotations with ``--tilt`` radians of tilt, every
grasp at every pose (``grasp_frames(..., every_grasp=True)``), written with
:func:`grabdata.grabnet.data.write_frames` (one file per object). Prints a
JSON summary (rows per split, seconds).
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--grasps", type=int, default=3, help="optimised grasps per object")
    ap.add_argument("--poses", type=int, default=8, help="yaw rotations per object")
    ap.add_argument("--tilt", type=float, default=0.1, help="tilt standard deviation, radians")
    ap.add_argument("--cache", default=None, help="folder caching the optimised grasps")
    ap.add_argument("--val", default="apple", help="comma-separated val objects")
    ap.add_argument("--test", default="mug", help="comma-separated test objects")
    ap.add_argument("--objects", default=None, help="comma-separated train objects (default: all S.9.1 train objects)")
    args = ap.parse_args()

    from grabdata.grabnet.data import grasp_frames, training_objects, write_frames

    t0 = time.perf_counter()
    kw = dict(rotations="yaw", tilt=args.tilt, cache_dir=args.cache, require_thumb_finger=True, every_grasp=True,
              grasps_per_object=args.grasps)
    counts = {"train": 0, "val": 0, "test": 0}
    everyone = training_objects()
    train = everyone if args.objects is None else [o for o in args.objects.split(",") if o]
    held = {"val": [o for o in args.val.split(",") if o], "test": [o for o in args.test.split(",") if o]}
    leak = sorted(set(train) & (set(held["val"]) | set(held["test"])))
    if leak:
        raise SystemExit(f"objects in train and val/test: {leak}")
    for o in train:
        k = everyone.index(o) if o in everyone else 900 + train.index(o)
        rows = grasp_frames([o], args.poses, seed=1000 * k, **kw)
        if rows:
            write_frames(args.root, "train", rows, name=o)
            counts["train"] += len(rows)
    for split, seed0 in (("val", 500), ("test", 600)):
        for j, o in enumerate(held[split]):
            rows = grasp_frames([o], args.poses, seed=seed0 + 10 * j, **kw)
            if rows:
                write_frames(args.root, split, rows, name=o)
                counts[split] += len(rows)
    print(json.dumps({"root": args.root, "rows": counts, "objects": {"train": len(train), **{k: v for k, v in held.items()}},
                      "seconds": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
