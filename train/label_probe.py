"""Which labels can a reward model learn from, in which scene? An offline probe (CPU).

The question of the learning issue: our C5 runs learned nothing because the learned reward
tracked the true progress at r = 0.35-0.55. This probe replays rapid.py's labelling rounds
without SAC, on frames of the early phase of a run, and measures, per scene and labelling rule:

  informative   the share of asked pairs that get a preference (a -1 answer is dropped, as the
                paper's code drops it)
  fit           the reward ensemble's train accuracy on the labels kept (last round)
  rho           Spearman's rho between the learned reward and the privileged progress on
                held-out frames (other envs, same phase), after each round; also against the
                task part of the progress alone (the object's state: the reach term taken out)

Frames (per scene, ``--envs`` envs, one episode each kind):
  seed      uniform random actions (rapid.py's seed phase)
  early     an early policy's stand-in: the scripted expert's actions blended with uniform noise,
            the blend weight of the noise spread over the envs from 0.3 to 1.0 (some envs reach
            and touch the object, most wander)

Scenes: ``drawn-random`` (robot drawn, objects randomised: today's default), ``drawn-fixed``
(robot drawn, one object pose, 0.1 rad joint noise at reset), ``hidden-fixed`` (the paper's: robot
not drawn, one object pose, 0.1 rad), ``marker-fixed`` (as hidden-fixed, with the green ball at the
gripper's centre, ``gripper_marker``: the frames show where the gripper is, nothing of the arm),
``hand-fixed`` (as drawn-fixed with only the hand and fingers drawn, ``hide_arm``), and
``drawn-near`` / ``hidden-near`` (as drawn-fixed / hidden-fixed with the arm's home pose a few cm
from the object, ``home_pose="near"``: random actions reach and move the objects), and
``hidden-near-random`` (hidden-near with the objects randomised; the home is solved for their
nominal pose).

Rules (the oracle of train/labelers.py, what it compares):
  progress      the privileged progress (reach + task), every pair answered (today's oracle)
  margin0.01    the same, -1 when both states have the same success and differ by <= 0.01
  object        the task part only (what a robot-free frame shows), -1 when equal within 1e-3
  dist0.02      the progress, but -1 where the eye could not tell: same success, the same task
                part (within 1e-3) and gripper-object distances within 2 cm of each other (the
                oracle's ``visible`` rule, rapid.py --oracle-rule visible)

Rounds: ``--rounds`` rounds of 40 pairs drawn uniformly from the training frames of the phase
(``--phase seed``: seed frames only; ``early``: seed and early frames), ``RewardEnsemble.train_round``
as rapid.py calls it (5 epochs, minibatch 64, early stop 0.97), weights kept across rounds; the
first round is trained on with the second (as rapid.py's default, after the paper's code).

    python train/label_probe.py --task FrankaPushButton-v0 --out results/learning/label_probe/button.jsonl

``--envelope`` measures instead where uniform random actions take the gripper (the seed phase's
reach): its mean and spread, its distance to the task's object, and whether it moves the object
(the task part's gain over the episode's start), over ``--envs`` envs and two episodes, in the
scene ``--scenes`` names first (the object's site: ``Task.sites[0]``). ``--mapping paper`` maps
the actions as the paper's code does (onto the joint ranges, smoothed 50/50).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from labelers import OracleLabeler  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402

SCENES = {
    "drawn-random": dict(hide_robot=False, randomize_objects=True, home_noise=0.0),
    "drawn-fixed": dict(hide_robot=False, randomize_objects=False, home_noise=0.1),
    "hidden-fixed": dict(hide_robot=True, randomize_objects=False, home_noise=0.1),
    "marker-fixed": dict(hide_robot=True, randomize_objects=False, home_noise=0.1, gripper_marker=True),
    "hand-fixed": dict(hide_robot=False, randomize_objects=False, home_noise=0.1, hide_arm=True),
    "drawn-near": dict(hide_robot=False, randomize_objects=False, home_noise=0.1, home_pose="near"),
    "hidden-near": dict(hide_robot=True, randomize_objects=False, home_noise=0.1, home_pose="near"),
    "hidden-near-random": dict(hide_robot=True, randomize_objects=True, home_noise=0.1, home_pose="near"),
}
RULES = ("progress", "margin0.01", "object", "dist0.02")


def spearman(x, y) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN for a constant input."""
    def ranks(v):
        v = np.asarray(v, dtype=np.float64)
        order = np.argsort(v, kind="mergesort")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        # average the ranks of ties
        _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return sums[inv] / counts[inv]
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def task_progress(venv) -> np.ndarray:
    """The task part of the progress (``Task.task_progress``): what the object's state alone scores."""
    return np.asarray(venv.visible_state()["task_progress"], dtype=np.float64)


def collect(task: str, scene: dict, envs: int, kind: str, seed: int):
    """One episode per env of ``kind`` (seed / early); every step's frame, progress, task
    progress, success and env index."""
    import gymnasium

    import franka_pref_envs  # noqa: F401
    from franka_pref_envs.experts import expert_action

    rng = np.random.default_rng(seed)
    env = gymnasium.make_vec(task, num_envs=envs, render_mode="rgb_array", **scene)
    venv = env.unwrapped
    w = np.linspace(0.3, 1.0, envs)[:, None]
    out = {k: [] for k in ("frames", "progress", "task", "success", "env", "dist")}
    try:
        env.reset(seed=seed)
        for _ in range(int(venv.max_episode_steps)):
            rand = rng.uniform(-1, 1, (envs, 8)).astype(np.float32)
            act = rand if kind == "seed" else ((1 - w) * expert_action(env) + w * rand).astype(np.float32)
            _, _, _, _, info = env.step(np.clip(act, -1, 1))
            out["frames"].append(np.array(venv.render_batch()))
            out["progress"].append(np.asarray(info["progress"], np.float64))
            out["task"].append(task_progress(venv))
            out["success"].append(np.asarray(info["success"], bool))
            out["env"].append(np.arange(envs))
            out["dist"].append(np.asarray(venv.visible_state()["gripper_distance"], dtype=np.float64))
    finally:
        env.close()
    return {k: np.concatenate(v) for k, v in out.items()}


MAPPINGS = ("ours", "paper")


def paper_joint_targets(prev: np.ndarray, actions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The paper's arm mapping: action -1..1 onto the joint's range [lo, hi], averaged 50/50
    with the previous target ``prev`` (N, 7)."""
    return 0.5 * prev + 0.5 * (lo + (actions[:, :7] + 1.0) / 2.0 * (hi - lo))


def envelope(task: str, scene: dict, envs: int, seed: int, mapping: str = "ours") -> dict:
    """Where the seed phase's uniform random actions take the gripper, against the object, and
    whether they move it: the largest gain of the task part of the progress over its value at
    the episode's start (Soccer's and Sweep Into's task part is above 0 from the start).

    ``mapping="paper"`` drives the arm as the paper's code maps its actions (the facts in
    ../shared/REFERENCES.md): each action in [-1, 1] is a joint target spread over the joint's
    whole range, averaged 50/50 with the previous target (the episode's start pose at first). The
    probe applies it by replacing this env instance's ``joint_targets``; the envs' own mapping is
    the home pose plus action x ``panda.ACTION_SCALE``."""
    import gymnasium

    import franka_pref_envs  # noqa: F401

    if mapping not in MAPPINGS:
        raise ValueError(f"mapping must be one of {MAPPINGS}, got {mapping!r}")
    env = gymnasium.make_vec(task, num_envs=envs, **scene)
    venv = env.unwrapped
    lo, hi = venv._q_lo.copy(), venv._q_hi.copy()
    target = {"prev": None}
    if mapping == "paper":
        def paper_targets(actions, target=target):
            target["prev"] = paper_joint_targets(target["prev"], actions, lo, hi)
            return target["prev"].copy()
        venv.joint_targets = paper_targets
    rng = np.random.default_rng(seed)
    steps = int(venv.max_episode_steps)
    ee, dist, task_max, gain = [], [], 0.0, np.zeros(envs)
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(2):
            target["prev"] = np.asarray(obs[:, :7], dtype=np.float64)   # the episode's start pose
            tp0 = task_progress(venv)
            for _ in range(steps):
                obs, *_ = env.step(rng.uniform(-1, 1, (envs, 8)).astype(np.float32))
                ee.append(np.array(venv.state().ee))
                dist.append(np.asarray(venv.visible_state()["gripper_distance"], dtype=np.float64))
                tp = task_progress(venv)
                task_max, gain = max(task_max, float(tp.max())), np.maximum(gain, tp - tp0)
            obs, *_ = env.step(np.zeros((envs, 8), np.float32))         # the autoreset step
        obj = np.asarray(venv.state().site_pos)[:, 0].mean(0)
    finally:
        env.close()
    ee, dist = np.concatenate(ee), np.concatenate(dist)
    return {"task": task, **scene, "mapping": mapping, "frames": int(len(dist)), "object_site": obj.round(4).tolist(),
            "ee_mean": ee.mean(0).round(4).tolist(), "ee_std": ee.std(0).round(4).tolist(),
            "dist_min": round(float(dist.min()), 4), "dist_q01": round(float(np.quantile(dist, 0.01)), 4),
            "dist_median": round(float(np.median(dist)), 4), "task_progress_max": round(task_max, 6),
            "task_gain_max": round(float(gain.max()), 6), "envs_moved": int((gain > 1e-3).sum())}


def labels_for(rule: str, d: dict, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    if rule == "object":
        oracle = OracleLabeler(equal=1e-3)
        return oracle.label(d["frames"][ia], d["frames"][ib], d["task"][ia], d["task"][ib],
                            d["success"][ia], d["success"][ib])
    oracle = OracleLabeler(equal=0.01 if rule == "margin0.01" else 0.0,
                           rule="visible" if rule == "dist0.02" else "progress", visible_dist=0.02)
    view = [{"task_progress": d["task"][i], "gripper_distance": d["dist"][i]} for i in (ia, ib)]
    return oracle.label(d["frames"][ia], d["frames"][ib], d["progress"][ia], d["progress"][ib],
                        d["success"][ia], d["success"][ib], *view)


def probe(d: dict, train_idx: np.ndarray, held: np.ndarray, rule: str, rounds: int, seed: int, meta: dict,
          output: str = "tanh"):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ens = RewardEnsemble(3, 128, device="cpu", output=output)
    ia_all, ib_all, y_all, rows = [], [], [], []
    for r in range(rounds):
        ia = rng.choice(train_idx, 40)
        ib = rng.choice(train_idx, 40)
        keep = ia != ib
        ia, ib = ia[keep], ib[keep]
        y = labels_for(rule, d, ia, ib)
        ia_all.append(ia), ib_all.append(ib), y_all.append(y)
        row = dict(meta, round=r, asked=int(sum(len(v) for v in y_all)),
                   informative=float(np.mean(np.concatenate(y_all) >= 0)))
        if r >= 1:    # the first round is trained on with the second
            A, B, Y = np.concatenate(ia_all), np.concatenate(ib_all), np.concatenate(y_all)
            stats = ens.train_round(d["frames"][A], d["frames"][B], Y, epochs=5, batch_size=64,
                                    early_stop_acc=0.97, rng=rng) if (Y >= 0).any() else {"acc": None}
            with torch.no_grad():
                rew = ens.reward(d["frames"][held]).cpu().numpy()
            row.update(train_acc=stats.get("acc"), reward_std=float(rew.std()),
                       rho_progress=spearman(rew, d["progress"][held]),
                       rho_task=spearman(rew, d["task"][held]))
        rows.append(row)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FrankaPushButton-v0")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--rules", default=",".join(RULES))
    p.add_argument("--phases", default="seed,early")
    p.add_argument("--envs", type=int, default=20, help="envs per kind of rollout (one episode each)")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--outputs", default="tanh", help="reward heads to compare: tanh, linear or both (tanh,linear)")
    p.add_argument("--envelope", action="store_true",
                   help="measure where random actions take the gripper (no labels, no training)")
    p.add_argument("--mapping", choices=MAPPINGS, default="ours",
                   help="--envelope: the envs' action mapping, or the paper's (joint range, 50/50 smoothing)")
    p.add_argument("--out", required=True, help="JSON lines, one per round of every variant")
    a = p.parse_args(argv)
    if a.envelope:
        row = envelope(a.task, SCENES[a.scenes.split(",")[0]], a.envs, a.seed, a.mapping)
        print(json.dumps(row))
        with open(a.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        return
    torch.set_num_threads(a.threads)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    for scene_name in a.scenes.split(","):
        scene = SCENES[scene_name]
        t = time.time()
        parts = [collect(a.task, scene, a.envs, kind, a.seed + i) for i, kind in enumerate(("seed", "early"))]
        print(f"{scene_name}: frames in {time.time() - t:.0f} s", flush=True)
        for phase in a.phases.split(","):
            use = parts[:1] if phase == "seed" else parts
            d = {k: np.concatenate([u[k] for u in use]) for k in use[0]}
            kind = np.concatenate([np.full(len(u["env"]), i) for i, u in enumerate(use)])
            held_env = d["env"] >= int(0.8 * a.envs)          # the last fifth of the envs: held out
            train_idx, held = np.flatnonzero(~held_env), np.flatnonzero(held_env)
            desc = {"progress_q50": float(np.median(d["progress"])), "progress_max": float(d["progress"].max()),
                    "task_max": float(d["task"].max()), "success_share": float(d["success"].mean()),
                    "frames": int(len(d["env"])), "early_frames": int((kind == 1).sum())}
            for rule, output in [(r, o) for r in a.rules.split(",") for o in a.outputs.split(",")]:
                t = time.time()
                meta = dict(task=a.task, scene=scene_name, phase=phase, rule=rule, output=output, **scene, **desc)
                rows = probe(d, train_idx, held, rule, a.rounds, a.seed, meta, output)
                with open(a.out, "a") as f:
                    for row in rows:
                        f.write(json.dumps(row) + "\n")
                last = rows[-1]
                print(f"{scene_name:13s} {phase:5s} {rule:10s} {output:6s} informative {last['informative']:.2f} "
                      f"acc {last.get('train_acc')} rho {last.get('rho_progress'):.3f} "
                      f"rho_task {last.get('rho_task'):.3f} ({time.time() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
