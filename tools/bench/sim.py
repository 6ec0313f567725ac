"""Benchmark of the grasping simulation and its rollout logging, against raw MuJoCo on the same model.

Examples::

    python tools/bench/sim.py --json
    python tools/bench/sim.py --json --object mug --episodes 1000 --render-steps 40

Measures, in one process, on one GraspEnv model (default object ``mug``,
random policy, ``frame_skip`` 5):

- ``raw_mj_step``: ``mujoco.mj_step(model, data, nstep=frame_skip)`` on the
  env's own MjModel with random controls, i.e. the physics alone; reported per
  env step (one call = ``frame_skip`` physics steps) and per physics step;
  measured before and after the state-only env timings, the faster kept;
- ``env_state``: ``GraspEnv.step`` without rendering (observations, rewards,
  contact checks on top of the physics); ``env_state_logged``: the same, each
  step and episode logged by :class:`grabdata.sim.rollout.RolloutWriter`
  (Parquet + one MCAP per episode, committed at the end);
- ``env_render`` / ``env_render_logged``: with 128×128 RGB, depth and
  affordance images (software EGL rendering here, so few steps);
- ``logging_overhead``: logged / unlogged wall time for the same steps (1.0 =
  free), without and with images (``*_wall_ratio``); and, steadier on a shared
  machine, 1 + the time spent inside the writer (create, add_step, end_episode,
  finalize) over the time spent outside it in the same logged run
  (``*_writer_ratio``);
- ``writer_memory`` (measured first, in a fresh process): the writer alone over ``--episodes`` short episodes
  (``--episode-steps`` steps each, state only, replayed from real env steps
  so that the env's own memory does not blur it): process RSS and Arrow's
  allocated bytes after every tenth of the episodes, and the growth between
  the first and last marks (it holds at most one row group: RSS steps up once,
  when the first row group is written, then stays); plus a smaller run with images;
- ``bytes_per_step``: on-disk bytes of the step table and of the MCAP files
  per logged step, state only and with images.

Prints one JSON object. Timings are wall seconds, best of ``--repeats`` where
repeated; the machine is shared, so compare the ratios measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

SEED = 0  # the same inputs on every run


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc), bytes."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def raw_mj_step(env, steps: int) -> dict:
    """env steps/s of bare mj_step on the env's model (same frame_skip), random controls."""
    import mujoco

    model = env.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(SEED)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    ctrls = rng.uniform(lo, hi, (steps, model.nu))
    t0 = time.perf_counter()
    for i in range(steps):
        data.ctrl[:] = ctrls[i]
        mujoco.mj_step(model, data, nstep=env.frame_skip)
    dt = time.perf_counter() - t0
    return {"steps": steps, "seconds": round(dt, 4), "env_steps_per_s": round(steps / dt, 1),
            "physics_steps_per_s": round(steps * env.frame_skip / dt, 1)}


def drive(env, policy, episodes: int, writer=None, keep: list | None = None) -> tuple[int, float, float]:
    """Run episodes (optionally logging them); return (steps, wall seconds, seconds inside the writer)."""
    steps = 0
    in_writer = 0.0
    clock = time.perf_counter
    t0 = clock()
    for e in range(episodes):
        obs, info = env.reset(seed=SEED + e)
        policy.reset(obs, info)
        while True:
            action = policy.act(obs, info)
            next_obs, reward, terminated, truncated, info = env.step(action)
            if writer is not None:
                w0 = clock()
                writer.add_step(obs, action, reward, terminated, truncated, info)
                in_writer += clock() - w0
            if keep is not None:
                keep.append((obs, action, reward, terminated, truncated, info))
            obs = next_obs
            steps += 1
            if terminated or truncated:
                break
        if writer is not None:
            w0 = clock()
            writer.end_episode()
            in_writer += clock() - w0
    return steps, clock() - t0, in_writer


def logged_vs_plain(make_env, policy_spec: str, episodes: int, repeats: int, root: Path, run: str) -> dict:
    """Best-of-`repeats` wall time of the same episodes, plain and logged (writer commit included)."""
    from grabdata.sim.policies import load_policy
    from grabdata.sim.rollout import RolloutWriter

    env = make_env()
    policy = load_policy(policy_spec, env, seed=SEED)
    try:
        drive(env, policy, 1)  # warm-up: renderer, caches
        plain, logged, shares = [], [], []
        for r in range(repeats):
            steps, t, _ = drive(env, policy, episodes)
            plain.append(t)
            shutil.rmtree(root, ignore_errors=True)
            t0 = time.perf_counter()
            w = RolloutWriter(root, run, env_config={"object_name": env.object_name}, policy=policy_spec, seed=SEED,
                              dt=env.model.opt.timestep * env.frame_skip, overwrite=True)
            t1 = time.perf_counter()
            _, t_run, t_writer = drive(env, policy, episodes, writer=w)
            t2 = time.perf_counter()
            w.finalize()
            t3 = time.perf_counter()
            logged.append(t3 - t0)
            writer_s = (t1 - t0) + t_writer + (t3 - t2)  # create + add_step/end_episode + finalize
            shares.append(writer_s / (t3 - t0 - writer_s))  # writer time per second of everything else
    finally:
        env.close()
    tp, tl = min(plain), min(logged)
    step_bytes = sum(p.stat().st_size for p in (root / "rollout_step").rglob("*.parquet"))
    mcap_bytes = sum(p.stat().st_size for p in (root / "mcap").rglob("*.mcap"))
    return {
        "episodes": episodes, "steps": steps,
        "plain": {"seconds": round(tp, 4), "steps_per_s": round(steps / tp, 1)},
        "logged": {"seconds": round(tl, 4), "steps_per_s": round(steps / tl, 1)},
        "logging_overhead": round(tl / tp, 3),
        "writer_time_ratio": round(1 + min(shares), 3),
        "bytes_per_step": {"rollout_step": round(step_bytes / steps, 1), "mcap": round(mcap_bytes / steps, 1)},
    }


def writer_memory(pool: list, episodes: int, episode_steps: int, root: Path, run: str, *, mcap: bool = True) -> dict:
    """RSS and Arrow bytes while the writer logs `episodes` episodes replayed from `pool` (real env steps)."""
    import pyarrow as pa

    from grabdata.sim.rollout import RolloutWriter

    shutil.rmtree(root, ignore_errors=True)
    from grabdata.sim.rollout import ROW_GROUP_ROWS

    marks = sorted({max(1, episodes * k // 10) for k in range(1, 11)})
    out: dict = {"episodes": episodes, "episode_steps": episode_steps, "row_group_rows": ROW_GROUP_ROWS,
                 "first_row_group_at_episode": -(-ROW_GROUP_ROWS // episode_steps), "marks": {}}
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    with RolloutWriter(root, run, env_config={"object_name": "bench"}, policy="random", seed=SEED, mcap=mcap) as w:
        i = 0
        for e in range(episodes):
            for _ in range(episode_steps):
                w.add_step(*pool[i % len(pool)])
                i += 1
            w.end_episode()
            if e + 1 in marks:
                out["marks"][str(e + 1)] = {"rss_mb": round(rss_bytes() / 2**20, 2), "arrow_mb": round(pa.total_allocated_bytes() / 2**20, 3)}
    seconds = time.perf_counter() - t0
    first, last = out["marks"][str(marks[0])], out["marks"][str(marks[-1])]
    out["rss_start_mb"] = round(rss0 / 2**20, 2)
    out["rss_growth_mb"] = round(last["rss_mb"] - first["rss_mb"], 2)
    out["rss_growth_per_1000_episodes_mb"] = round((last["rss_mb"] - first["rss_mb"]) / max(1, marks[-1] - marks[0]) * 1000, 2)
    out["seconds"] = round(seconds, 3)
    out["episodes_per_s"] = round(episodes / seconds, 1)
    out["steps_per_s"] = round(episodes * episode_steps / seconds, 1)
    out["bytes_per_step"] = round(sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / (episodes * episode_steps), 1)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object (the default output)")
    ap.add_argument("--object", default="mug", help="catalog object of the scene")
    ap.add_argument("--policy", default="random", help="policy spec for the env runs (random, scripted)")
    ap.add_argument("--state-episodes", type=int, default=4, help="episodes of 200 steps for the state-only timings")
    ap.add_argument("--render-steps", type=int, default=40, help="steps of the rendered timings (one episode)")
    ap.add_argument("--raw-steps", type=int, default=4000, help="env steps of the raw mj_step reference")
    ap.add_argument("--episodes", type=int, default=1000, help="episodes of the writer-memory run")
    ap.add_argument("--episode-steps", type=int, default=10, help="steps per episode of the writer-memory run")
    ap.add_argument("--image-episodes", type=int, default=50, help="episodes of the writer-memory run with images")
    ap.add_argument("--repeats", type=int, default=2, help="best of this many for the state-only timings")
    args = ap.parse_args(argv)

    from grabdata.sim.env import GraspEnv
    from grabdata.sim.policies import load_policy

    tmp = Path(tempfile.mkdtemp(prefix="grabdata-bench-sim-"))
    try:
        state_env = GraspEnv(args.object, render=False)
        result: dict = {
            "benchmark": "sim", "object": args.object, "policy": args.policy, "frame_skip": state_env.frame_skip,
            "timestep_s": state_env.model.opt.timestep, "python": platform.python_version(), "cpus": os.cpu_count(),
        }
        # first, while the process is fresh: the writer's memory, replaying pools of real
        # env steps (state only; with images)
        pool: list = []
        env = GraspEnv(args.object, render=False, episode_steps=args.episode_steps)
        drive(env, load_policy("random", env, seed=SEED), 20, keep=pool)
        env.close()
        result["writer_memory"] = writer_memory(pool, args.episodes, args.episode_steps, tmp / "memory", "memory")
        image_pool: list = []
        env = GraspEnv(args.object, render=True, episode_steps=20)
        drive(env, load_policy("random", env, seed=SEED), 1, keep=image_pool)
        env.close()
        result["writer_memory_images"] = writer_memory(image_pool, args.image_episodes, 20, tmp / "memory_images", "memory_images")
        raw_before = raw_mj_step(state_env, args.raw_steps)
        state = logged_vs_plain(lambda: GraspEnv(args.object, render=False), args.policy, args.state_episodes, args.repeats, tmp / "state", "state")
        raw_after = raw_mj_step(state_env, args.raw_steps)  # around the env timings: the machine's load drifts
        result["raw_mj_step"] = min((raw_before, raw_after), key=lambda r: r["seconds"])
        result["env_state"] = state["plain"]
        result["env_state_logged"] = state["logged"]
        result["env_state"]["vs_raw_mj_step"] = round(state["plain"]["steps_per_s"] / result["raw_mj_step"]["env_steps_per_s"], 3)
        render = logged_vs_plain(
            lambda: GraspEnv(args.object, render=True, episode_steps=args.render_steps), args.policy, 1, 1, tmp / "render", "render"
        )
        result["env_render"] = render["plain"]
        result["env_render_logged"] = render["logged"]
        result["logging_overhead"] = {
            "state_wall_ratio": state["logging_overhead"], "render_wall_ratio": render["logging_overhead"],
            "state_writer_ratio": state["writer_time_ratio"], "render_writer_ratio": render["writer_time_ratio"],
        }
        result["bytes_per_step"] = {"state": state["bytes_per_step"], "render": render["bytes_per_step"]}

    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
