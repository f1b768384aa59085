"""Throughput benchmark of the vector envs, and a report on what each task's camera shows.

    python -m franka_pref_envs.bench --env FrankaSoccer-v0 --num-envs 50 --steps 500 [--render]
    python -m franka_pref_envs.bench --all --render          # every task, one table
    python -m franka_pref_envs.bench --all --camera          # camera report of every task

Env steps/s counts every env (``num_envs`` per ``step`` call). With ``--render`` each step is
followed by one ``render_batch()`` of all envs (the one-call batch that train/ reads), and
frames/s is reported too. Actions are uniformly random (seeded), so the arm moves and contacts
happen. The first step and the first render (model compile, GL context) are timed apart from the
steady state. ``--threads 1,2`` compares thread counts of the CPU backend.

``--camera`` (CPU backend) rolls out the scripted expert in ``--num-envs`` seeded envs for a
whole episode and reports, per task (see ``camera_report``): the smallest margin in pixels between
the gripper centre's projection and the image border (at the home pose and every expert step),
how much the frame changes along the approach and under random actions, how many pixels the
task's object and goal cover, and how much of the success evidence the arm leaves visible.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import gymnasium as gym
import numpy as np

import franka_pref_envs
from franka_pref_envs import experts
from franka_pref_envs.tasks import TASK_IDS


def _is_cuda(env):
    dev = getattr(env.unwrapped, "device", None)
    return dev is not None and getattr(dev, "type", "") == "cuda"


def _sync(env):
    dev = getattr(env.unwrapped, "device", None)
    if dev is not None and getattr(dev, "type", "") == "cuda":
        import torch

        torch.cuda.synchronize(dev)


def run_one(env_id, num_envs, steps, render, threads=None, repeats=3, seed=0, backend="mujoco", device=None, **kw):
    """Median throughput of ``repeats`` timed runs of ``steps`` steps (after one warm-up step)."""
    kwargs = dict(kw)
    if threads is not None and backend == "mujoco":
        kwargs["num_threads"] = threads
    if backend != "mujoco":
        kwargs["backend"] = backend
        if device:
            kwargs["device"] = device
    t0 = time.perf_counter()
    env = gym.make_vec(env_id, num_envs=num_envs, render_mode="rgb_array" if render else None, **kwargs)
    make_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    actions = rng.uniform(-1, 1, size=(steps, num_envs, 8)).astype(np.float32)
    if backend == "warp":  # actions already on the env's device, as a GPU learner would give them
        import torch

        actions = torch.as_tensor(actions, device=env.unwrapped.device)
    frames = env.unwrapped.render_batch
    t0 = time.perf_counter()
    env.step(actions[0])
    if render:
        frames()
    _sync(env)
    first_s = time.perf_counter() - t0
    # a second step: on CUDA the first one compiles and the second captures the graph
    env.step(actions[1 % steps])
    if render:
        frames()
    _sync(env)
    rates, render_share = [], []
    for _ in range(repeats):
        t_render = 0.0
        t0 = time.perf_counter()
        for k in range(steps):
            env.step(actions[k])
            if render:
                t1 = time.perf_counter()
                frames()
                t_render += time.perf_counter() - t1
        _sync(env)
        dt = time.perf_counter() - t0
        rates.append(steps * num_envs / dt)
        render_share.append(t_render / dt)
    env.close()
    sps = statistics.median(rates)
    return {
        "env": env_id,
        "backend": backend,
        "num_envs": num_envs,
        "threads": (threads or min(num_envs, os.cpu_count() or 1)) if backend == "mujoco" else None,
        "device": str(getattr(env.unwrapped, "device", "cpu")),
        "render": bool(render),
        "env_steps_per_s": round(sps, 1),
        "frames_per_s": round(sps, 1) if render else None,
        # on CUDA rendering only queues kernels, so host-side time says nothing: left out there
        "render_share": round(statistics.median(render_share), 3) if render and not _is_cuda(env) else None,
        "make_s": round(make_s, 3),
        "first_step_s": round(first_s, 3),
        "runs": [round(r, 1) for r in rates],
    }


# ----------------------------------------------------------------------------- camera report
class SegmentationCamera:
    """Which geom every pixel of the task camera shows (MuJoCo's segmentation rendering), for
    counting the pixels of a task's object, goal and evidence. Geoms drawn at least half
    transparent (glass) are left out: they do not hide what lies behind them."""

    def __init__(self, model, width, height):
        import mujoco

        self.model = model
        self._renderer = mujoco.Renderer(model, height, width)
        self._renderer.enable_segmentation_rendering()
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[:] = 0
        self._opt.geomgroup[:3] = 1
        self._opt.sitegroup[:] = 0
        mat = model.geom_matid
        alpha = np.where(mat >= 0, model.mat_rgba[np.maximum(mat, 0), 3], model.geom_rgba[:, 3])
        self._glass = np.flatnonzero((alpha < 0.5) & (model.geom_group <= 2))
        self._robot = np.flatnonzero(model.body_rootid[model.geom_bodyid] == model.body("panda_base").id)

    def __call__(self, data, without_robot=False) -> np.ndarray:
        """(height, width) geom ids (-1: no geom)."""
        import mujoco

        m = self.model
        groups = m.geom_group.copy()
        try:
            m.geom_group[self._glass] = 5
            if without_robot:
                m.geom_group[self._robot] = 5
            self._renderer.update_scene(data, camera="task_cam", scene_option=self._opt)
            seg = self._renderer.render()
        finally:
            m.geom_group[:] = groups
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)

    def close(self):
        self._renderer.close()


def geom_corners(model, data, geoms) -> np.ndarray:
    """World positions (n, 3) of the corners of the geoms' bounding boxes."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    out = []
    for g in geoms:
        c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        out.append(data.geom_xpos[g] + (c + signs * h) @ data.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(out) if out else np.zeros((0, 3))


def _mad(a, b) -> np.ndarray:
    """Mean absolute difference per frame (of 255)."""
    return np.abs(a.astype(np.int16) - b.astype(np.int16)).mean(axis=(1, 2, 3))


def camera_report(env_id, num_envs=50, seed=0, steps=None, random_steps=40, evidence_every=8):
    """What the task camera shows over ``num_envs`` seeded resets (CPU backend). Returns a dict:

    * ``min_margin`` / ``home_margin``: the smallest margin (pixels) between the projection of the
      gripper centre (``grip_site``, through ``Task.camera.project``) and the image border, over
      the home pose and every step of the scripted expert's episode / at the home pose only;
      ``object_goal_margin``: the same for the corners of the object's and goal's bounding boxes
      at reset and at the end (< 0: part of them is outside the frame);
    * ``approach_mad``: mean absolute difference (of 255) between the reset frame and the last
      frame of the expert's approach before the object moves (> 2 mm), [min, mean] over envs;
    * ``random_mad``: the same between the reset frame and the frame after ``random_steps``
      uniformly random actions, [min, mean];
    * ``object_px`` / ``goal_px``: pixels showing the task's object / goal at reset, [min, mean];
    * ``evidence_visible``: at success (the first success step of each env, every
      ``evidence_every``-th step while it holds, and the last step), the evidence pixels with the
      arm drawn over those without it, [min, mean]; ``evidence_px``: [min, mean] of the evidence
      pixels without the arm at those frames;
    * ``expert_success``: share of envs the expert solved.
    """
    env = gym.make_vec(env_id, num_envs=num_envs, render_mode="rgb_array")
    venv = env.unwrapped
    m, task, W, H = venv.model, venv.task, venv.width, venv.height
    cam = task.camera
    roles = task.view_geoms(m)
    steps = int(steps or venv.max_episode_steps)
    seg = SegmentationCamera(m, W, H)
    try:
        env.reset(seed=seed)
        s0 = venv.state()
        frame0 = np.array(venv.render_batch())
        margins = [cam.margin(s0.ee, W, H)]
        both = np.concatenate([roles["object"], roles["goal"]])
        og_margin = [min(cam.margin(geom_corners(m, d, both), W, H).min() for d in venv._datas)]
        obj_px = [np.isin(seg(d), roles["object"]).sum() for d in venv._datas]
        goal_px = [np.isin(seg(d), roles["goal"]).sum() for d in venv._datas]
        before = frame0.copy()  # last frame before the object moved, per env
        moved = np.zeros(num_envs, bool)
        solved = np.zeros(num_envs, bool)
        visible, ev_px = [], []
        for t in range(1, steps + 1):
            _, _, _, _, info = env.step(experts.expert_action(env))
            s = venv.state()
            margins.append(cam.margin(s.ee, W, H))
            moved_now = np.linalg.norm(s.site_pos[:, 0] - s0.site_pos[:, 0], axis=1) > 0.002
            if not moved.all():
                frame = venv.render_batch()
                keep = ~(moved | moved_now)
                before[keep] = frame[keep]
            moved |= moved_now
            success = np.asarray(info["success"], bool)
            look = success & (~solved | (t % evidence_every == 0) | (t == steps))
            solved |= success
            for i in np.flatnonzero(look):
                d = venv._datas[i]
                with_arm = np.isin(seg(d), roles["evidence"]).sum()
                alone = np.isin(seg(d, without_robot=True), roles["evidence"]).sum()
                visible.append(with_arm / max(alone, 1))
                ev_px.append(alone)
        og_margin.append(min(cam.margin(geom_corners(m, d, both), W, H).min() for d in venv._datas))
        margins = np.stack(margins)
        approach = _mad(before, frame0)
        # random actions from the same initial states
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(random_steps):
            env.step(rng.uniform(-1, 1, (num_envs, 8)).astype(np.float32))
        rand = _mad(np.array(venv.render_batch()), frame0)
    finally:
        seg.close()
        env.close()

    def mm(x, nd=2):
        x = np.asarray(x, dtype=float)
        return [round(float(x.min()), nd), round(float(x.mean()), nd)] if x.size else [None, None]

    return {
        "env": env_id, "num_envs": num_envs, "seed": seed, "steps": steps,
        "camera": {"pos": list(cam.pos), "lookat": list(cam.lookat), "fovy": cam.fovy},
        "min_margin": round(float(margins.min()), 2), "home_margin": round(float(margins[0].min()), 2),
        "object_goal_margin": round(float(min(og_margin)), 2),
        "approach_mad": mm(approach), "random_mad": mm(rand),
        "object_px": mm(obj_px, 0), "goal_px": mm(goal_px, 0),
        "evidence_visible": mm(visible, 3), "evidence_px": mm(ev_px, 0),
        "expert_success": round(float(solved.mean()), 3),
    }


def print_camera_table(rows):
    print("| task | gripper margin, min over home + expert (px) | at home | approach frame diff min / mean | "
          "random-action frame diff min / mean | object px min / mean | goal px min / mean | "
          "evidence visible at success min / mean |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        f = lambda k: " / ".join(str(v) for v in r[k])
        print(f"| {r['env']} | {r['min_margin']} | {r['home_margin']} | {f('approach_mad')} | {f('random_mad')} | "
              f"{f('object_px')} | {f('goal_px')} | {f('evidence_visible')} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="FrankaOpenDrawer-v0", help="task id")
    p.add_argument("--all", action="store_true", help="benchmark every task")
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--steps", type=int, default=200, help="steps per timed run")
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the median is reported")
    p.add_argument("--render", action="store_true", help="render all envs after every step")
    p.add_argument("--threads", default=None, help="comma-separated thread counts to compare, e.g. 1,2")
    p.add_argument("--backend", default="mujoco", choices=["mujoco", "warp"])
    p.add_argument("--device", default=None, help="warp backend: cuda (default when available) or cpu")
    p.add_argument("--num-envs-list", default=None, help="comma-separated env counts, e.g. 50,1024,4096")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--camera", action="store_true",
                   help="camera report instead of throughput (expert rollouts in --num-envs envs, --seed)")
    p.add_argument("--seed", type=int, default=0, help="--camera: seed of the resets")
    args = p.parse_args(argv)

    ids = TASK_IDS if args.all else (args.env,)
    if args.camera:
        rows = []
        for env_id in ids:
            rows.append(camera_report(env_id, num_envs=args.num_envs, seed=args.seed))
            print(json.dumps(rows[-1]), flush=True)
        print_camera_table(rows)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        return rows
    threads = [int(t) for t in args.threads.split(",")] if args.threads else [None]
    counts = [int(n) for n in args.num_envs_list.split(",")] if args.num_envs_list else [args.num_envs]
    rows = []
    for env_id in ids:
        for n in counts:
            for th in threads:
                rows.append(run_one(env_id, n, args.steps, args.render, th, args.repeats,
                                    backend=args.backend, device=args.device))
                print(json.dumps(rows[-1]), flush=True)
    print(f"# franka_pref_envs {franka_pref_envs.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, MUJOCO_GL={os.environ.get('MUJOCO_GL', '')}")
    print("| env | backend | device | envs | threads | render | env-steps/s | frames/s | render share | first step (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['env']} | {r['backend']} | {r['device']} | {r['num_envs']} | {r['threads'] or '-'} | {'yes' if r['render'] else 'no'} | "
              f"{r['env_steps_per_s']:,.0f} | {'-' if r['frames_per_s'] is None else format(r['frames_per_s'], ',.0f')} | "
              f"{'-' if r['render_share'] is None else r['render_share']} | {r['first_step_s']} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
