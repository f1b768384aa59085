"""Reward audit of one training run: what the learned reward says about frames whose true
progress is known, on fresh rollouts in the run's own env and scene.

    python analysis/audit_reward.py RUN_DIR                     # -> RUN_DIR/audit.json, audit.png
    python analysis/audit_reward.py RUN_DIR --episodes 8 --num-envs 4 --out /tmp/audit

The run directory is one that train/rapid.py wrote (config.json, checkpoint.pt, events.jsonl,
labels.jsonl, labels/round_NNNN.npz). The reward ensemble is rebuilt as rapid.py's Trainer builds
it and loaded from checkpoint.pt; the frames are rendered at 128x128 by the CPU backend
(``render_batch()`` after every step, the next-state images rapid.py stores) in the run's scene
(``hide_robot``, ``randomize_objects``, ``home_noise``, ``gripper_marker`` from config.json) and scored with
``ensemble.reward(images)``.

Progress has the same structure in every task (franka_pref_envs/tasks/*.py):

    progress = 0.25 * reach * (1 - done) + done

``reach`` scores how close the gripper is to where it acts, ``done`` how far the task itself has
got (drawer pulled, button pressed, ball at the goal, ...). Only ``reach`` reads the gripper
position, so ``done`` is the progress of the same state with the gripper moved out of reach
(``Task.task_progress``, in ``progress_parts``); ``reach`` follows from the formula.

Rollouts (``--episodes`` of each, full episodes, ``--num-envs`` envs at a time; every kind starts
from the same seeded resets, so the classes differ by behaviour, not by scene):

  expert   the task's scripted expert (franka_pref_envs/experts.py) to the end of the episode
  hover    the expert until a step of it would start the task part (``done`` rising more than
           HOVER_EPS above its value at reset): that step is undone (the env's MjData restored to
           the state before it, velocities zeroed) and the arm holds that pose for the rest of the
           episode: the gripper at the object, reached, the task not begun
  random   uniform random actions (rapid.py's seed phase)
  policy   the run's SAC policy (checkpoint "sac"), deterministic actions

Classes of the scripted frames (expert, hover, random):

  random              every frame of the random rollouts
  expert, in progress expert and hover frames that are in neither class below
  reached, not done   hover frames with reach >= REACHED_MIN, done at most NOT_DONE_MAX above
                      its value at reset, no success
  done                expert frames with success

audit.json holds: ``run`` (env, config, seed, scene, what the checkpoint holds), ``audit`` (the
settings; ``env_scene``: the scene the env reports), ``classes`` (per class: n, reward mean/std,
progress mean, reach mean), ``margin`` (mean reward of "done" minus "reached, not done", also in
units of the reward's std over every scripted frame, and the share of (done, hover) frame pairs
ordered correctly), ``spearman`` (Spearman's rho of reward and progress: scripted frames, the
policy's frames, the labelled pairs' images), ``policy`` (its episodes' success and progress),
``labels`` (how informative the labelled pairs were, overall and per round), ``buffer_pearson``
(rapid.py's per-round Pearson r of the buffer's rewards with the progress, events.jsonl),
``exploit`` and the two figures.

``exploit`` asks whether the policy has found a maximum of the reward away from success: the share
of its frames scoring above the median expert "done" frame, the reward and progress of its top
decile, the labelled images' highest reward (and the progress of the images scored highest), the
share of policy frames above that, and per member (each less its own mean over the labelled
images) the policy's mean minus the done frames' mean, with how many members rank the policy above
done. A policy well above done at low progress, with every member agreeing, is an exploit that an
ensemble-disagreement penalty would not see. ``disagreement`` asks the converse: the members'
spread (std over members, each centred as in ``exploit``) per class and on the policy's frames,
and the smallest beta for which "mean + beta x spread" (an ensemble-disagreement exploration
bonus) would score the done frames above the policy's; None when done is no less agreed on than
the policy's frames, so that no bonus of this kind could lead there. audit.png plots reward against progress;
audit_frames.png shows the frames: the policy's and the expert's first episode, and the labelled
images with the highest reward and with the highest progress, each titled with both.

Runs with ``reward: privileged`` trained on the progress itself and have no reward model: the
script says so and exits with status 0, writing nothing (there is nothing learned to audit).
A directory without config.json or checkpoint.pt is an error (status 2).

The hover rollouts edit the CPU env's MjData (restore one step), as experts.py reads its internals.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
import common  # noqa: E402
import rundata  # noqa: E402
from components import IMAGE_SIZE  # noqa: E402  (the frames rapid.py stores and scores)

HOVER_EPS = 0.002      # done may rise this much above its reset value before the hover holds
REACHED_MIN = 0.5      # "reached": reach at least this (tolerance(d, 0.15) = 0.5 at d = 5 cm)
NOT_DONE_MAX = 0.02    # "not done": done at most this much above its value at reset
from sac import SCENE_DEFAULTS  # noqa: E402  (the scene flags and their defaults)
CLASSES = ("random", "expert, in progress", "reached, not done", "done")
COLORS = {"random": "tab:gray", "expert, in progress": "tab:blue", "reached, not done": "tab:orange",
          "done": "tab:green", "policy": "tab:purple"}


class AuditError(SystemExit):
    """A run directory the audit cannot read (exit status 2, with the message)."""

    def __init__(self, message: str):
        print(f"audit_reward: {message}", file=sys.stderr)
        super().__init__(2)


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------
def load_run(run_dir: pathlib.Path) -> tuple[dict, pathlib.Path]:
    """config.json (read with analysis/rundata.py) and the checkpoint's path; AuditError when
    either is missing."""
    run_dir = pathlib.Path(run_dir)
    if not run_dir.is_dir():
        raise AuditError(f"{run_dir} is not a directory")
    config = rundata.read_json(run_dir / "config.json")
    if config is None:
        raise AuditError(f"{run_dir} has no (readable) config.json: not a run directory of train/rapid.py")
    ckpt = run_dir / "checkpoint.pt"
    if not ckpt.exists():
        raise AuditError(f"{run_dir} has no checkpoint.pt, so no reward model to load (rapid.py writes it at "
                         f"every evaluation; copied results often leave it out)")
    return config, ckpt


def scene_of(config: dict) -> dict:
    """The run's scene flags (top-level keys of config.json, else its ``scene`` dict; missing:
    the envs' defaults)."""
    nested = config.get("scene") if isinstance(config.get("scene"), dict) else {}
    return {k: type(v)(config.get(k, nested.get(k, v))) for k, v in SCENE_DEFAULTS.items()}


def make_env(env_id: str, num_envs: int, scene: dict):
    """The CPU env with the run's camera frames (as rapid.py renders them); scene options are
    passed only where they differ from the defaults (envs without them keep working)."""
    import gymnasium
    import franka_pref_envs  # noqa: F401  (registers the ids)

    kwargs = {k: v for k, v in scene.items() if v != SCENE_DEFAULTS[k]}
    return gymnasium.make_vec(env_id, num_envs=num_envs, render_mode="rgb_array", width=IMAGE_SIZE,
                              height=IMAGE_SIZE, **kwargs)


def build_ensemble(config: dict, state: dict, device):
    """The run's RewardEnsemble, as rapid.py's Trainer builds it (on ``device``), with the
    checkpoint's weights."""
    from reward_model import RewardEnsemble

    import fast

    # the recorded speed fields that shape the model (config.json's "speed" dict, or the flat
    # flags of runs from before it); nothing is compiled or captured: the audit only scores
    ens = RewardEnsemble(3, IMAGE_SIZE, lr=config.get("reward_lr", 3e-4), device=device,
                         output=state["reward"].get("output", config.get("reward_output", "tanh")),
                         cuda_graphs=False, compile=False, **fast.reward_model_fields(config))
    load_weights(ens.net, state["reward"]["net"])
    ens.rounds_trained = int(state["reward"].get("rounds_trained", 0))
    ens.offset = float(state["reward"].get("offset", 0.0))
    ens.scale = float(state["reward"].get("scale", 1.0))
    return ens


def build_policy(config: dict, state: dict, env, device):
    """The run's SAC agent (dims from the env, nets from ``sac_config_from_args``), checkpoint
    weights loaded."""
    import sac

    parser = argparse.ArgumentParser(add_help=False)
    sac.add_sac_args(parser)
    args = parser.parse_args([])
    for k in vars(args):
        if config.get(k) is not None:
            setattr(args, k, config[k])
    agent = sac.SAC(env.single_observation_space.shape[0], env.single_action_space.shape[0],
                    sac.sac_config_from_args(args), device, cuda_graphs=False, compile=False)
    load_weights(agent.actor, state["sac"]["actor"])
    return agent


def weights_only(state: dict) -> dict:
    """What the audit reads of a checkpoint: the policy's and the reward ensemble's weights and
    the counters, without optimiser states, critics and stability anchors (a few MB instead of
    tens: small enough to bring back from a remote machine and audit here)."""
    sac, reward = state["sac"], state["reward"]
    return {"sac": {"actor": sac["actor"], "num_updates": sac.get("num_updates"), "config": sac.get("config")},
            "reward": {k: reward[k] for k in ("net", "output", "offset", "scale", "rounds_trained") if k in reward},
            **{k: state[k] for k in ("counters", "wall_s", "labeler_calls") if k in state}}


def load_weights(module, weights: dict) -> None:
    """Network weights only: the audit scores and acts, it never trains, so a checkpoint stripped
    of its optimiser states, critics and stability anchors (e.g. to bring it back from a remote
    machine) audits the same as the full one."""
    module.load_state_dict(weights)


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------
def ranks(x) -> np.ndarray:
    """Ranks 0..n-1 of ``x``, ties given their mean rank (what Spearman's rho needs)."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(inverse, weights=r) / counts)[inverse]


def pearson(x, y) -> float | None:
    """Pearson's r (rapid.py's, the stability check's); None for fewer than 3 points or a constant side."""
    if len(x) < 3:
        return None
    r = float(common.pearson(torch.as_tensor(np.asarray(x, np.float64)), torch.as_tensor(np.asarray(y, np.float64))))
    return None if math.isnan(r) else r


def spearman(x, y) -> float | None:
    """Spearman's rho (Pearson's r of the ranks; scipy is not a dependency of the project)."""
    return pearson(ranks(x), ranks(y)) if len(x) >= 3 else None


def share_above(a, b) -> float | None:
    """P(a > b) for a random pair, ties counting half (the Mann-Whitney AUC), from ranks."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if not len(a) or not len(b):
        return None
    r = ranks(np.concatenate([a, b]))[:len(a)] + 1
    return float((r.sum() - len(a) * (len(a) + 1) / 2) / (len(a) * len(b)))


def _r(x, digits: int = 5):
    return None if x is None or not np.isfinite(x) else round(float(x), digits)


# --------------------------------------------------------------------------------------------
# rollouts
# --------------------------------------------------------------------------------------------
def progress_parts(task, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(progress, reach, done) of a batched state: ``done`` = the progress with the gripper out
    of reach (``Task.task_progress``: only reach reads it), ``reach`` from progress =
    0.25 reach (1 - done) + done."""
    p = np.asarray(task.progress(s), np.float64)
    done = np.asarray(task.task_progress(s), np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(done < 1, (p - done) / (0.25 * (1 - done)), 1.0)
    return p, np.clip(reach, 0.0, 1.0), done


class Hover:
    """The expert until its next step would start the task part; that step undone, then hold."""

    def __init__(self, venv):
        import mujoco

        self.venv, self.mj = venv, mujoco
        self.saved = [mujoco.MjData(venv.model) for _ in range(venv.num_envs)]

    def start(self, done0: np.ndarray) -> None:
        self.done0, self.holding = done0, np.zeros(self.venv.num_envs, bool)
        self.hold_action = np.zeros((self.venv.num_envs, 8), np.float32)

    def act(self, obs) -> np.ndarray:
        from franka_pref_envs import experts

        v = self.venv
        for d, keep in zip(v._datas, self.saved):
            self.mj.mj_copyData(keep, v.model, d)
        action = experts.expert_action(v)
        self.grip = action[:, 7].copy()
        action[self.holding] = self.hold_action[self.holding]
        return action

    def after_step(self) -> None:
        v = self.venv
        _, _, done = progress_parts(v.task, v.state())
        started = ~self.holding & (done > self.done0 + HOVER_EPS)
        for i in np.flatnonzero(started):
            d = v._datas[i]
            self.mj.mj_copyData(d, v.model, self.saved[i])
            d.qvel[:] = 0.0
            self.mj.mj_forward(v.model, d)
            q = d.qpos[v._arm_qadr][None]
            self.hold_action[i] = v.actions_for(q, self.grip[i:i + 1])[0]
        self.holding |= started


def rollout(env, kind: str, episodes: int, seed: int, agent=None) -> dict:
    """``episodes`` full episodes of one kind (expert, hover, random, policy): per frame the image
    (after each step), progress, reach, done, done at reset, success."""
    from franka_pref_envs import experts
    import sac

    venv, n = env.unwrapped, env.num_envs
    steps = int(venv.max_episode_steps)
    rng = np.random.default_rng(seed)
    hover = Hover(venv) if kind == "hover" else None
    out = {k: [] for k in ("images", "progress", "reach", "done", "done0", "success", "episode")}
    for r in range(math.ceil(episodes / n)):
        keep = min(n, episodes - r * n)
        obs, _ = env.reset(seed=seed + 1009 * r)
        _, _, done0 = progress_parts(venv.task, venv.state())
        if hover:
            hover.start(done0)
        for _ in range(steps):
            if kind == "expert":
                action = experts.expert_action(venv)
            elif kind == "hover":
                action = hover.act(obs)
            elif kind == "random":
                action = sac.random_actions(n, env.single_action_space.shape[0], obs, rng)
            else:
                action = agent.act(obs, deterministic=True)
            obs, _, _, _, _ = env.step(action)
            if hover:
                hover.after_step()
            s = venv.state()
            p, reach, done = progress_parts(venv.task, s)
            success = np.asarray(venv.task.success(s), bool)
            out["images"].append(np.asarray(venv.render_batch())[:keep].copy())
            for k, v in (("progress", p), ("reach", reach), ("done", done), ("done0", done0),
                         ("success", success), ("episode", r * n + np.arange(n))):
                out[k].append(v[:keep])
    return {k: np.concatenate(v) for k, v in out.items()}


def classify(frames: dict, kind: str) -> np.ndarray:
    """Class names of one rollout kind's frames (see the module docstring)."""
    n = len(frames["progress"])
    if kind == "random":
        return np.full(n, "random", dtype=object)
    cls = np.full(n, "expert, in progress", dtype=object)
    if kind == "expert":
        cls[frames["success"]] = "done"
    else:
        hovering = (~frames["success"] & (frames["reach"] >= REACHED_MIN)
                    & (frames["done"] <= frames["done0"] + NOT_DONE_MAX))
        cls[hovering] = "reached, not done"
    return cls


def score(ensemble, images: np.ndarray, batch: int = 256) -> np.ndarray:
    return ensemble.reward(images, batch).float().cpu().numpy().astype(np.float64)


def member_scores(ensemble, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """(members, frames) rewards, each less the ensemble's offset and times its scale, so that
    their mean is ``score``."""
    with torch.no_grad():
        m = ensemble.member_rewards(images, batch).float().cpu().numpy().astype(np.float64)
    return (m - float(ensemble.offset or 0.0)) * float(getattr(ensemble, "scale", 1.0))


# --------------------------------------------------------------------------------------------
# labels and events
# --------------------------------------------------------------------------------------------
MOVED = 0.1   # an object "visibly moved" in a labelled frame: its task progress above this


def object_moved(records: list[dict]) -> np.ndarray | None:
    """Per pair: did either frame show the object moved (``task_progress`` > MOVED)? None when
    labels.jsonl has no view fields (runs without the env's ``visible_state``)."""
    if not records or "task_progress_a" not in records[0]:
        return None
    return np.array([max(float(r["task_progress_a"]), float(r["task_progress_b"])) > MOVED for r in records])


def label_stats(records: list[dict]) -> dict:
    """How informative a set of labelled pairs was."""
    if not records:
        return {"pairs": 0}
    moved = object_moved(records)
    lab = np.array([int(r["label"]) for r in records])
    pa = np.array([float(r["progress_a"]) for r in records])
    pb = np.array([float(r["progress_b"]) for r in records])
    sa = np.array([bool(r["success_a"]) for r in records])
    sb = np.array([bool(r["success_b"]) for r in records])
    gap = np.abs(pa - pb)
    clear = (lab >= 0) & (gap >= 0.02)
    agree = ((lab == 0) & (pa > pb)) | ((lab == 1) & (pb > pa))
    return {"pairs": int(len(lab)), "no_preference": _r(np.mean(lab == -1), 4),
            "progress_gap_lt_0.005": _r(np.mean(gap < 0.005), 4), "progress_gap_lt_0.02": _r(np.mean(gap < 0.02), 4),
            "success_either": _r(np.mean(sa | sb), 4),
            "object_moved": None if moved is None else _r(np.mean(moved), 4),
            # of the answers with a preference on pairs 0.02 or more apart: the higher progress chosen
            "agrees_with_progress": _r(agree[clear].mean(), 4) if clear.any() else None}


def labels_section(run_dir: pathlib.Path) -> dict:
    """Label statistics overall and per round, and whether the labels had seen the task happen
    (a success, the object moved) before the reward froze: a frozen reward that never saw it
    can only reward the approach (results/learning section 14)."""
    records, _ = rundata.read_jsonl(run_dir / "labels.jsonl")
    rounds = sorted({int(r["round"]) for r in records})
    events, _ = rundata.read_jsonl(run_dir / "events.jsonl")      # or events.jsonl.gz; [] without either
    freeze = next((int(e["env_steps"]) for e in events if e.get("event") == "freeze"), None)
    moved = object_moved(records)
    success = [bool(r["success_a"]) or bool(r["success_b"]) for r in records]

    def first(flags):
        steps = [int(r["env_steps"]) for r, f in zip(records, flags) if f]
        return min(steps) if steps else None

    before = [r for r in records if freeze is None or int(r["env_steps"]) <= freeze]
    return {"overall": label_stats(records),
            "per_round": [{"round": k, **label_stats([r for r in records if int(r["round"]) == k])} for k in rounds],
            "freeze_step": freeze,
            "first_success_step": first(success),
            "first_object_moved_step": None if moved is None else first(moved),
            "before_freeze": {"success_pairs": int(sum(bool(r["success_a"]) or bool(r["success_b"]) for r in before)),
                              "object_moved_pairs": None if moved is None else int(object_moved(before).sum()) if before else 0,
                              "pairs": len(before)}}


def labelled_images(run_dir: pathlib.Path, ensemble) -> tuple[dict, dict]:
    """Spearman's rho of reward and progress on every image of labels/round_*.npz and the share
    of valid answers whose preferred image the reward scores higher; with the images themselves
    (``images``, ``progress``, ``members``: per-member rewards) for the exploit section."""
    members, progress, images, label_hit = [], [], [], []
    answers = {}
    for r in rundata.read_jsonl(run_dir / "labels.jsonl")[0]:
        answers[(int(r["round"]), int(r["pair"]))] = int(r["label"])
    files = sorted((run_dir / "labels").glob("round_*.npz"))
    for f in files:
        k = int(f.stem.split("_")[1])
        with np.load(f) as z:
            ma, mb = member_scores(ensemble, z["images_a"]), member_scores(ensemble, z["images_b"])
            members += [ma, mb]
            images += [z["images_a"], z["images_b"]]
            progress += [z["progress_a"].astype(np.float64), z["progress_b"].astype(np.float64)]
        ra, rb = ma.mean(0), mb.mean(0)
        for i in range(len(ra)):
            y = answers.get((k, i), -1)
            if y >= 0 and ra[i] != rb[i]:
                label_hit.append((ra[i] > rb[i]) == (y == 0))
    if not members:
        return {"rho": None, "images": 0, "rounds": 0}, {}
    m, p = np.concatenate(members, 1), np.concatenate(progress)
    r = m.mean(0)
    stats = {"rho": _r(spearman(r, p), 4), "images": int(len(r)), "rounds": len(files),
             "reward_agrees_with_label": _r(np.mean(label_hit), 4) if label_hit else None}
    return stats, {"images": np.concatenate(images), "progress": p, "members": m, "reward": r}


def buffer_pearson(run_dir: pathlib.Path) -> list[dict]:
    events, _ = rundata.read_jsonl(run_dir / "events.jsonl")
    out = []
    for e in events:
        if e.get("event") == "reward_update":
            br = e.get("buffer_reward") or {}
            out.append({"round": e.get("round"), "env_steps": e.get("env_steps"),
                        "pearson_progress": br.get("pearson_progress"), "reward_std": br.get("std")})
    return out


# --------------------------------------------------------------------------------------------
# the figure and the table
# --------------------------------------------------------------------------------------------
def figure(path: pathlib.Path, frames: dict, policy: dict, curve: list[dict], title: str) -> None:
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.8))
    rng = np.random.default_rng(0)
    for name, p, r in [("policy", policy["progress"], policy["reward"])] + [
            (c, frames["progress"][frames["cls"] == c], frames["reward"][frames["cls"] == c]) for c in CLASSES]:
        label = f"{name} ({len(p)})"
        if len(p) > 1500:   # keep the plot readable: a random subset of a large class
            pick = rng.choice(len(p), 1500, replace=False)
            p, r = p[pick], r[pick]
        ax.scatter(p, r, s=6, alpha=0.5, color=COLORS[name], label=label, edgecolors="none")
    ax.set_xlabel("privileged progress")
    ax.set_ylabel("learned reward (ensemble mean)")
    ax.set_title("audit frames")
    ax.legend(fontsize=8, markerscale=2)
    pts = [(c["env_steps"], c["pearson_progress"]) for c in curve if c["pearson_progress"] is not None]
    if pts:
        x, y = zip(*pts)
        bx.plot(x, y, "o-", ms=3)
    else:
        bx.text(0.5, 0.5, "no reward_update events with a Pearson r", ha="center", transform=bx.transAxes)
    bx.axhline(0, color="0.7", lw=0.8)
    bx.set_ylim(-1.05, 1.05)
    bx.set_xlabel("env steps")
    bx.set_ylabel("Pearson r (buffer reward, progress)")
    bx.set_title("per round, replay buffer (events.jsonl)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


STRIP = 8     # frames per row of audit_frames.png


def strip_of(images: np.ndarray, f: dict) -> dict:
    """STRIP evenly spaced frames of the first episode of a rollout (images in step order)."""
    idx = np.flatnonzero(f["episode"] == f["episode"][0])
    idx = idx[np.linspace(0, len(idx) - 1, STRIP).astype(int)]
    return {"images": images[idx], "reward": f["reward"][idx], "progress": f["progress"][idx]}


def top_of(lab: dict, key: str) -> dict:
    """The STRIP labelled images ranked highest by ``key`` (reward or progress; ties: reward)."""
    order = np.lexsort((-lab["reward"], -lab[key]))[:STRIP]
    return {k: lab[k][order] for k in ("images", "reward", "progress")}


def exploit_section(frames: dict, pol: dict, lab: dict) -> dict:
    """Does the policy sit on a maximum of the reward away from success? The policy's frames
    against the expert's done frames and against the labelled images' range, in the ensemble
    mean and per member (each member less its own mean over the labelled images, so that the
    members' free constants do not read as disagreement)."""
    done_sel = frames["cls"] == "done"
    done, policy = frames["reward"][done_sel], pol["reward"]
    out = {"done_mean": _r(done.mean()) if done.size else None, "policy_mean": _r(policy.mean())}
    if done.size:
        out["policy_above_done_median"] = _r(np.mean(policy > np.median(done)), 4)
    top = policy >= np.quantile(policy, 0.9)
    out["policy_top_decile"] = {"reward_mean": _r(policy[top].mean()), "progress_mean": _r(pol["progress"][top].mean(), 4),
                                "success_share": _r(pol["success"][top].mean(), 4)}
    if lab:
        out["labelled_reward_max"] = _r(lab["reward"].max())
        out["labelled_top_progress"] = _r(top_of(lab, "reward")["progress"].mean(), 4)
        out["policy_above_labelled_max"] = _r(np.mean(policy > lab["reward"].max()), 4)
        if done.size:
            c = lab["members"].mean(1, keepdims=True)
            gap = (pol["members"] - c).mean(1) - (frames["members"][:, done_sel] - c).mean(1)
            out["members_policy_minus_done"] = [_r(g) for g in gap]
            out["members_policy_above_done"] = int(np.sum(gap > 0))
    return out


def member_spread(members: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per frame, the std over members of their rewards, each member less its own mean over
    ``reference`` (members, frames). The members' free constants (a Bradley-Terry reward is fixed
    only up to one) differ by several reward units and would otherwise read as disagreement."""
    c = reference.mean(1, keepdims=True)
    return (members - c).std(0)


def disagreement_section(frames: dict, pol: dict, lab: dict) -> dict:
    """Would an optimism bonus (mean + beta x member spread, as in ensemble-disagreement
    exploration) lead the policy from its frames to success? The mean member spread per class
    and on the policy's frames, members centred on the labelled images (else on the scripted
    frames), and the smallest beta at which the done frames' bonused mean exceeds the policy's
    (None where the spread is no larger on done than on the policy's frames: no beta would)."""
    ref = lab["members"] if lab else frames["members"]
    spread = member_spread(frames["members"], ref)
    out = {"centred_on": "labelled images" if lab else "scripted frames",
           "classes": {c: _r(spread[frames["cls"] == c].mean()) if np.any(frames["cls"] == c) else None
                       for c in CLASSES},
           "policy": _r(member_spread(pol["members"], ref).mean())}
    done_sel = frames["cls"] == "done"
    out["beta_done_above_policy"] = None
    if done_sel.any():
        gain = out["classes"]["done"] - out["policy"]
        gap = float(pol["reward"].mean() - frames["reward"][done_sel].mean())
        out["beta_done_above_policy"] = 0.0 if gap < 0 else (_r(gap / gain, 4) if gain > 0 else None)
    return out


def frames_figure(path: pathlib.Path, rows: list[tuple[str, dict]], title: str) -> None:
    """audit_frames.png: one row of STRIP frames per (name, strip), each titled with its reward
    and progress."""
    fig, axes = plt.subplots(len(rows), STRIP, figsize=(1.6 * STRIP, 1.85 * len(rows)), squeeze=False)
    for ax_row, (name, st) in zip(axes, rows):
        for j, ax in enumerate(ax_row):
            ax.axis("off")
            if j < len(st["images"]):
                ax.imshow(st["images"][j])
                ax.set_title(f"r {st['reward'][j]:.2f}  p {st['progress'][j]:.2f}", fontsize=7)
        ax_row[0].text(-0.08, 0.5, name, transform=ax_row[0].transAxes, rotation=90, ha="right", va="center",
                       fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def print_table(report: dict) -> None:
    run = report["run"]
    print(f"reward audit: {run['env']} {run['config']} seed {run['seed']}, env step {run['env_steps']}, "
          f"{run['label_rounds']} label rounds; scene {run['scene']}")
    print(f"{'class':<22}{'n':>7}{'reward mean':>13}{'std':>9}{'progress':>10}")
    rows = list(report["classes"].items()) + [("policy", report["policy"])]
    for name, c in rows:
        fmt = lambda v, w, d: f"{v:>{w}.{d}f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
        print(f"{name:<22}{c['n']:>7}{fmt(c['reward_mean'], 13, 4)}{fmt(c['reward_std'], 9, 4)}"
              f"{fmt(c['progress_mean'], 10, 3)}")
    m, s = report["margin"], report["spearman"]
    print(f"margin done - reached: {m['done_minus_reached']} ({m['in_reward_std']} std); "
          f"P(done > reached) = {m['p_done_above_reached']}")
    print(f"Spearman rho (reward, progress): scripted frames {s['scripted_frames']}, policy {s['policy']}, "
          f"labelled pairs {s['labelled_pairs']['rho']} ({s['labelled_pairs']['images']} images)")
    e = report["exploit"]
    if e.get("policy_above_done_median") is not None:
        print(f"exploit: {e['policy_above_done_median']} of the policy's frames score above the done median "
              f"{e['done_mean']}; its top decile: reward {e['policy_top_decile']['reward_mean']} at progress "
              f"{e['policy_top_decile']['progress_mean']}; members ranking policy above done: "
              f"{e.get('members_policy_above_done', '-')}")
    d = report["disagreement"]
    print(f"member spread (centred on the {d['centred_on']}): " + ", ".join(
        f"{k} {v}" for k, v in [*d["classes"].items(), ("policy", d["policy"])]) +
        f"; beta for done above the policy: {d['beta_done_above_policy']}")
    o = report["labels"]["overall"]
    if o.get("pairs"):
        print(f"labels: {o['pairs']} pairs, -1 {o['no_preference']}, |dprogress| < 0.005 {o['progress_gap_lt_0.005']}, "
              f"< 0.02 {o['progress_gap_lt_0.02']}, success on either side {o['success_either']}, "
              f"object moved (task progress > {MOVED}) {o['object_moved']}")
        lb = report["labels"]
        b = lb["before_freeze"]
        print(f"labels up to the freeze ({lb['freeze_step'] or 'never frozen: all'}): {b['pairs']} pairs, "
              f"{b['success_pairs']} with a success, {b['object_moved_pairs']} with the object moved; first success "
              f"label at {lb['first_success_step']}, first object moved at {lb['first_object_moved_step']}")


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------
def class_row(reward, progress, reach=None) -> dict:
    n = len(reward)
    return {"n": int(n), "reward_mean": _r(np.mean(reward)) if n else None,
            "reward_std": _r(np.std(reward)) if n else None,
            "progress_mean": _r(np.mean(progress), 4) if n else None,
            **({"reach_mean": _r(np.mean(reach), 4) if n else None} if reach is not None else {})}


def margin(frames: dict) -> dict:
    """Mean reward of "done" minus "reached, not done", in reward units and in units of the
    reward's std over every scripted frame, and P(a done frame scores above a hover frame)."""
    done = frames["reward"][frames["cls"] == "done"]
    hover = frames["reward"][frames["cls"] == "reached, not done"]
    std_all = float(np.std(frames["reward"]))
    diff = float(done.mean() - hover.mean()) if len(done) and len(hover) else None
    return {"done_minus_reached": _r(diff),
            "in_reward_std": _r(diff / std_all, 4) if diff is not None and std_all > 0 else None,
            "reward_std_all": _r(std_all), "p_done_above_reached": _r(share_above(done, hover), 4)}


def policy_summary(pol: dict) -> dict:
    """The policy's frames as a class row, plus its episodes' success (at any step) and final progress."""
    episodes = np.unique(pol["episode"])
    success = [bool(pol["success"][pol["episode"] == e].any()) for e in episodes]
    final = [pol["progress"][pol["episode"] == e][-1] for e in episodes]
    return {**class_row(pol["reward"], pol["progress"], pol["reach"]), "episodes": len(episodes),
            "success": _r(np.mean(success), 4), "final_progress": _r(np.mean(final), 4)}


def run_info(run_dir: pathlib.Path, config: dict, state: dict, scene: dict) -> dict:
    counters = state.get("counters", {})
    return {"run_dir": str(run_dir), "env": config["env"], "config": config.get("config"), "seed": config.get("seed"),
            "labeler": config.get("labeler"), "reward": config.get("reward", "learned"), "scene": scene,
            "env_steps": counters.get("env_steps"), "label_rounds": counters.get("rounds_done"),
            "labels": counters.get("pairs_asked"), "reward_rounds_trained": state["reward"].get("rounds_trained"),
            "sac_updates": state["sac"].get("num_updates")}


def audit(run_dir, episodes: int = 4, num_envs: int = 4, seed: int = 0, out=None, device: str = "cpu",
          quiet: bool = False) -> dict | None:
    t0 = time.time()
    run_dir = pathlib.Path(run_dir)
    config, ckpt = load_run(run_dir)
    if config.get("reward", "learned") == "privileged":
        print(f"audit_reward: {run_dir} trained SAC on the privileged progress (reward: privileged): no learned "
              f"reward to audit; nothing written")
        return None
    out = pathlib.Path(out) if out is not None else run_dir
    out.mkdir(parents=True, exist_ok=True)
    dev = common.resolve_device(device)
    state = torch.load(ckpt, map_location=dev, weights_only=False)
    if "reward" not in state or "sac" not in state:
        raise AuditError(f"{ckpt} holds no 'reward' and 'sac' state: not a train/rapid.py checkpoint")
    ensemble = build_ensemble(config, state, dev)
    scene = scene_of(config)
    env = make_env(config["env"], num_envs, scene)
    agent = build_policy(config, state, env, dev)
    steps = int(env.unwrapped.max_episode_steps)
    env_scene = env.unwrapped.metadata.get("scene")     # what the env says it was made with (newer envs)

    parts, strips = [], {}   # every kind starts from the same seeded resets: the classes differ by behaviour only
    for kind in ("expert", "hover", "random", "policy"):
        f = rollout(env, kind, episodes, seed, agent=agent if kind == "policy" else None)
        images = f.pop("images")
        f["members"] = member_scores(ensemble, images)
        f["reward"] = f["members"].mean(0)
        if kind in ("policy", "expert"):
            strips[kind] = strip_of(images, f)
        if kind == "policy":
            pol = f
        else:
            f["cls"] = classify(f, kind)
            parts.append(f)
        del images
    frames = {k: np.concatenate([p[k] for p in parts]) for k in ("progress", "reach", "done", "cls", "reward")}
    frames["members"] = np.concatenate([p["members"] for p in parts], axis=1)
    env.close()
    labelled, lab = labelled_images(run_dir, ensemble)

    report = {
        "run": run_info(run_dir, config, state, scene),
        "audit": {"episodes": episodes, "num_envs": num_envs, "seed": seed, "device": str(dev), "backend": "mujoco",
                  "env_scene": env_scene, "episode_steps": steps, "image_size": IMAGE_SIZE,
                  "hover_eps": HOVER_EPS, "reached_min": REACHED_MIN, "not_done_max": NOT_DONE_MAX},
        "classes": {c: class_row(frames["reward"][frames["cls"] == c], frames["progress"][frames["cls"] == c],
                                 frames["reach"][frames["cls"] == c]) for c in CLASSES},
        "margin": margin(frames),
        "spearman": {"scripted_frames": _r(spearman(frames["reward"], frames["progress"]), 4),
                     "policy": _r(spearman(pol["reward"], pol["progress"]), 4),
                     "labelled_pairs": labelled},
        "policy": policy_summary(pol),
        "exploit": exploit_section(frames, pol, lab),
        "disagreement": disagreement_section(frames, pol, lab),
        "labels": labels_section(run_dir),
        "buffer_pearson": buffer_pearson(run_dir),
        "figure": "audit.png",
        "frames_figure": "audit_frames.png",
    }
    title = f"{config['env']} {config.get('config')} s{config.get('seed')} at {report['run']['env_steps']} env steps"
    figure(out / "audit.png", frames, pol, report["buffer_pearson"], title)
    rows = [("policy, episode 1", strips["policy"]), ("expert, episode 1", strips["expert"])]
    if lab:
        rows += [("labelled: top reward", top_of(lab, "reward")), ("labelled: top progress", top_of(lab, "progress"))]
    frames_figure(out / "audit_frames.png", rows, title)
    report["audit"]["wall_s"] = round(time.time() - t0, 2)
    common.RunDir(out).write_json("audit.json", report)
    if not quiet:
        print_table(report)
        print(f"wrote {out / 'audit.json'} and {out / 'audit.png'}")
    return report


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=4,
                   help="episodes of each rollout kind (expert, hover, random, policy)")
    p.add_argument("--num-envs", type=int, default=4, help="CPU envs stepped together")
    p.add_argument("--seed", type=int, default=0, help="seeds the rollouts' resets and random actions")
    p.add_argument("--out", type=pathlib.Path, default=None,
                   help="where audit.json and audit.png go (default: RUN_DIR)")
    p.add_argument("--device", default="cpu", help="torch device of the reward model and the policy")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.num_envs < 1:
        p.error("--episodes and --num-envs must be >= 1")
    return audit(a.run_dir, a.episodes, a.num_envs, a.seed, a.out, a.device)


if __name__ == "__main__":
    main()
