"""Env demo: every task's scripted expert, a mosaic of the five tasks, and a short benchmark.

    python -m franka_pref_envs.demo [--out docs/tasks.png] [--episodes 20] [--no-bench]

For each task, ``--episodes`` seeded episodes run in one vector env under the scripted expert;
the success rate and the mean step of first success are printed. The mosaic shows each task
(one row) at reset, and after 10, 20, 30 and 45 expert steps; its last row shows the five tasks
(one per column, in the same order) after 40 steps of uniformly random actions from the same
reset. Then the benchmark of ``franka_pref_envs.bench`` runs on 50 envs with and without
rendering.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import franka_pref_envs
from franka_pref_envs import experts
from franka_pref_envs.tasks import EPISODE_STEPS, TASK_IDS

SNAP_STEPS = (0, 10, 20, 30, 45)
RANDOM_STEPS = 40


def run_task(task_id, episodes, seed=0, snap_env=0):
    """Expert episodes: step of first success per env (-1: none), the snapshot frames of env
    ``snap_env``, and its frame after ``RANDOM_STEPS`` random actions from the same reset."""
    env = gym.make_vec(task_id, num_envs=episodes, render_mode="rgb_array")
    _, info = env.reset(seed=seed)
    first = np.full(episodes, -1)
    snaps = []
    for t in range(EPISODE_STEPS):
        if t in SNAP_STEPS:
            snaps.append(env.unwrapped.render_batch()[snap_env])
        _, _, _, _, info = env.step(experts.expert_action(env))
        newly = info["success"] & (first < 0)
        first[newly] = t + 1
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(RANDOM_STEPS):
        env.step(rng.uniform(-1, 1, (episodes, 8)).astype(np.float32))
    random_frame = env.unwrapped.render_batch()[snap_env]
    env.close()
    return first, np.stack(snaps), random_frame


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/tasks.png", help="where to write the mosaic (PNG)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-bench", action="store_true")
    args = p.parse_args(argv)

    from PIL import Image

    rows, randoms = [], []
    print("| task | goal phrase | expert success | mean steps to success | max |")
    print("|---|---|---|---|---|")
    for task_id in TASK_IDS:
        t0 = time.perf_counter()
        first, snaps, random_frame = run_task(task_id, args.episodes, args.seed)
        ok = first > 0
        goal = franka_pref_envs.get_task(task_id).goal_phrase
        print(f"| {task_id} | {goal} | {ok.sum()}/{len(ok)} | "
              f"{first[ok].mean() if ok.any() else float('nan'):.1f} | {first[ok].max() if ok.any() else '-'} |"
              f"  ({time.perf_counter() - t0:.1f} s)", flush=True)
        rows.append(snaps)
        randoms.append(random_frame)
    mosaic = franka_pref_envs.tile_images(np.concatenate(rows + [np.stack(randoms)]), cols=len(SNAP_STEPS), pad=2)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    Image.fromarray(mosaic).save(args.out)
    print(f"wrote {args.out}: rows = tasks, columns = expert steps {SNAP_STEPS}; last row: each task "
          f"after {RANDOM_STEPS} random actions")
    if not args.no_bench:
        from franka_pref_envs import bench

        bench.main(["--all", "--num-envs", "50", "--steps", "100", "--repeats", "1"])
        bench.main(["--all", "--num-envs", "50", "--steps", "20", "--repeats", "1", "--render"])


if __name__ == "__main__":
    main()
