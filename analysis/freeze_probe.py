"""Why do our C5 runs never freeze? An offline probe of the stability rule (CPU, ~15 min).

The labelling rounds of rapid.py without SAC: one fixed set of Push Button frames (scripted
expert, noisy expert and random rollouts, as the offline VLM benchmark builds them), 40 pairs per
round drawn uniformly from it, the real ``OracleLabeler``, ``RewardEnsemble.train_round`` (5
epochs, minibatch 64, early stop 0.97, continuing from the previous round's weights, as in
rapid.py) and ``StabilityMonitor`` (512 anchors, rho >= 0.99, delta <= 0.025, patience 2). The
same frames, pairs and seeds for every labeller variant; only the labels differ:

  noiseless      the oracle our GPU runs used (never "no preference")
  equal0.02      the oracle, -1 when |progress_a - progress_b| <= 0.02 (dropped, as a VLM's -1)
  gemma-one      the oracle with the flip rate of --oracle-like gemma-3-12b --prompt one (0.349)
  gemma-two      ... --prompt two (0.291)
  gemma-one+equal0.02   both: the flips, and -1 on near ties
  gemma-one+abst0.5, gemma-one+abst1   the same mistakes, half / all of them answered -1 instead of
                 flipped (--oracle-abstain): the benchmark's accuracy unchanged, fewer flips trained on
  boltzmann      the oracle's Boltzmann-rational teacher (--oracle-beta): mistakes likelier the
                 nearer the pair, beta set so that the held-out clear pairs expect 65.1%
  image-noise    not a labeller of train/: mistakes that repeat, as a VLM's do. Each frame gets a
                 fixed perceived utility u + sigma * z (u = progress + success, z ~ N(0, 1) drawn
                 once per frame), and every pair is answered by it; sigma is set so that the
                 held-out clear pairs are answered with Gemma 3 12B's 65.1%

Any variant with a flip rate may end in ``+nal`` ("gemma-one+nal"): the same labels, the reward model
trained with the noise-aware loss at that rate (``--reward-label-noise``, train/reward_model.py
``bradley_terry_loss``) instead of the paper's plain one; or in ``+es``: each round's epochs stop
once the train accuracy passes 1 - that rate (``--reward-early-stop``; a model that orders every pair
by progress answers that share of the labels right, so training on past it fits the flips).
``--loss-noise EPS`` trains the ``+nal`` variants at another rate than the labeller's (a misjudged one).

Per round it writes the labels kept, train accuracy, epochs run, anchor rho / delta / streak,
the anchors' mean reward, the ensemble's accuracy on 500 held-out clear pairs
(|progress_a - progress_b| > 0.1 or one success) and on up to 500 hard ones (neither a success,
progress 0.01-0.1 apart), and the Pearson r of its reward with progress over every frame
(``progress_r``, as the GPU runs' buffer reward's r) and their rank correlation, Spearman's rho
(``progress_rho``: a reward that orders the frames right on a bent scale reads a low r and a high
rho). Usage (from the repository root):

  python analysis/freeze_probe.py --rounds 30 --out results/study/freeze_probe/rounds.jsonl
  python analysis/freeze_probe.py --sampling representative --variants noiseless,equal0.02 ...

``--sampling`` draws the pairs from a window of recent frames that slides forward each round,
uniformly (``fifo``) or from the 50 that farthest-point sampling picks (``representative``,
C5's pool, with rapid.py's own feature and selection functions); ``fresh`` draws every pair from
frames no earlier pair used (each frame labelled once, as in a run, where every pair is two new
frames): a reward can then fit a flipped label by its two frames alone, which a frame that comes
back in other pairs, with other labels, does not allow.

The measured tables (2026-12-16) are in results/study/freeze_probe/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(ROOT, "train"))

from labelers import OracleLabeler, answered_flip_rate, oracle_like_mistake  # noqa: E402
from components import StabilityMonitor, farthest_point_sample, pixel_features  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
import rapid_config  # noqa: E402
from vlm_benchmark import ROLLOUT_KINDS, collect_frames  # noqa: E402
from audit_reward import spearman  # noqa: E402  (analysis/: the rank correlation, no scipy)

VARIANTS = {
    "noiseless": dict(),
    "equal0.02": dict(equal=0.02),
    "gemma-one": dict(mistake=oracle_like_mistake("gemma-3-12b", "one")),
    "gemma-two": dict(mistake=oracle_like_mistake("gemma-3-12b", "two")),
    "gemma-one+equal0.02": dict(mistake=oracle_like_mistake("gemma-3-12b", "one"), equal=0.02),
    # the same mistakes, a share of them answered -1 instead of flipped (--oracle-abstain)
    "gemma-one+abst0.5": dict(mistake=oracle_like_mistake("gemma-3-12b", "one"), abstain=0.5),
    "gemma-one+abst1": dict(mistake=oracle_like_mistake("gemma-3-12b", "one"), abstain=1.0),
}


def _base(variant: str) -> str:
    """The labeller variant a name starts with: 'gemma-one+nal' -> 'gemma-one'."""
    for suffix in ("+nal", "+es"):
        if variant.endswith(suffix):
            return variant[:-len(suffix)]
    return variant


def pessimistic_readout(model: RewardEnsemble, anchors, frames, progress, k: float, clear, hard) -> dict:
    """The round's reward as ``--reward-pessimism k`` gives it to SAC, read on a scoring copy (the
    model, its offsets and the stability monitor's view stay as they are): centred on the anchors,
    the members' mean less k x ``RewardEnsemble.spread``. Its Pearson r and Spearman rho with
    progress over the frames, its accuracy on the held-out clear and hard pairs, and
    ``spread_ratio``: the members' mean spread over the frames over the std of their mean reward
    there (the penalty's size against the reward's own variation; 1/k of it moves a frame by one
    std)."""
    c = model.inference_copy()
    c.pessimism = float(k)
    c.centre_on(anchors)
    m = c.member_rewards(frames)
    scores = c.reward(frames).double().cpu().numpy()
    rho = spearman(scores, progress)
    return {"pessimism": float(k), "progress_r_pess": round(float(np.corrcoef(scores, progress)[0, 1]), 4),
            "progress_rho_pess": None if rho is None else round(rho, 4),
            "clear_acc_pess": round(float(c.accuracy(*clear)), 4), "hard_acc_pess": round(float(c.accuracy(*hard)), 4),
            "spread_ratio": round(float(c.spread(m).mean() / m.mean(0).std().clamp_min(1e-12)), 4)}


def fresh_pairs(n: int, rounds: int, pairs: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """``--sampling fresh``: ``rounds`` rounds of ``pairs`` pairs over frames 0..n-1, no frame in
    two pairs (nor twice in one); ValueError when the frames are too few."""
    need = 2 * pairs * rounds
    if need > n:
        raise ValueError(f"{rounds} rounds of {pairs} pairs need {need} distinct frames and there are {n} "
                         f"(at most {n // (2 * pairs)} rounds)")
    order = rng.permutation(n)[:need].reshape(rounds, 2, pairs)
    return [(o[0], o[1]) for o in order]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="FrankaPushButton-v0")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--frame-every", type=int, default=2)
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--variants", default=",".join([*VARIANTS, "image-noise", "boltzmann"]))
    p.add_argument("--sampling", choices=["uniform", "fifo", "representative", "fresh"], default="uniform",
                   help="uniform: pairs from all frames; fifo / representative: from a window of the most recent "
                        "frames that slides forward each round (the frames in rollout order), uniformly (RL-VLM-F's "
                        "pool) or from the --pool-size frames farthest-point sampling picks on 16x16 grayscale "
                        "features (RAPID's); fresh: each pair from two frames no pair before used (needs "
                        "2 x --pairs x --rounds frames)")
    p.add_argument("--window", type=int, default=1000, help="fifo / representative: frames in the window")
    p.add_argument("--pool-size", type=int, default=50)
    p.add_argument("--held-out", type=int, default=500, help="held-out clear pairs, and at most as many hard ones")
    p.add_argument("--anchors", type=int, default=512, help="anchor frames of the stability check (rapid.py: 512)")
    p.add_argument("--loss-noise", type=float, default=None, metavar="EPS",
                   help="+nal variants: the loss's flip rate, if not the labeller's own (a misjudged rate)")
    p.add_argument("--reward-output", choices=["tanh", "linear"], default="tanh",
                   help="the reward head: tanh (the paper's) or linear (the presets' --reward-output)")
    p.add_argument("--scene", choices=["default", "presets"], default="default",
                   help="the frames' scene: the env's defaults (robot drawn, objects random; the tables of "
                        "2026-12-16 to 24d) or the presets' (robot hidden, gripper marker, one object pose, "
                        "home noise 0.1 near the objects: what the labeller sees in the study's runs)")
    p.add_argument("--rollouts", default=",".join(ROLLOUT_KINDS),
                   help="the rollout kinds the envs cycle through (comma-separated: expert, noisyW = the expert "
                        "plus noise of std W, random); e.g. 'random' for frames like a run's seed phase, where "
                        "nothing is done on purpose")
    p.add_argument("--pessimism", type=float, default=None, metavar="K",
                   help="also read each round's reward as --reward-pessimism K gives it to SAC (the members' mean "
                        "less K x their std, each member centred on the anchors): its r, rank correlation and "
                        "held-out accuracies (*_pess), and the members' mean std over the frames against the "
                        "mean reward's std (spread_ratio); training is unchanged")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.pessimism is not None and not a.pessimism > 0:
        p.error(f"--pessimism is a number of standard deviations > 0, got {a.pessimism}")
    known = {*VARIANTS, "image-noise", "boltzmann"}
    unknown = {v for v in a.variants.split(",") if _base(v) not in known}
    unknown |= {v for v in a.variants.split(",") if _base(v) != v and not VARIANTS.get(_base(v), {}).get("mistake")}
    if unknown:
        p.error(f"unknown --variants {sorted(unknown)}; known: {', '.join([*VARIANTS, 'image-noise', 'boltzmann'])} "
                f"(those with a flip rate also as NAME+nal and NAME+es)")

    t0 = time.time()
    try:
        collected = collect_frames(a.task, a.num_envs, a.episodes, a.frame_every, a.seed,
                                   scene=rapid_config.preset_scene() if a.scene == "presets" else None,
                                   kinds=tuple(a.rollouts.split(",")))
    except ValueError as e:
        p.error(f"--rollouts: {e}")
    frames, progress, success, _goal, _view = collected
    n = len(frames)
    print(f"{n} frames in {time.time() - t0:.0f} s; progress quantiles 10/50/90%: "
          f"{np.quantile(progress, [0.1, 0.5, 0.9]).round(3).tolist()}, success {success.mean():.2f}", flush=True)
    rng = np.random.default_rng(a.seed + 1)
    # held-out clear pairs and the anchors (evenly spaced, as rapid.py takes them over the buffer)
    ta, tb = rng.integers(0, n, 4000), rng.integers(0, n, 4000)
    clear = (np.abs(progress[ta] - progress[tb]) > 0.1) | (success[ta] != success[tb])
    ta, tb = ta[clear][:a.held_out], tb[clear][:a.held_out]
    tl = np.where(success[ta] != success[tb], success[tb], progress[tb] > progress[ta]).astype(np.int8)
    # and held-out hard pairs: neither succeeded, progress apart by 0.01-0.1 (the bulk of random data)
    ha, hb = rng.integers(0, n, 20000), rng.integers(0, n, 20000)
    d = np.abs(progress[ha] - progress[hb])
    hard = ~success[ha] & ~success[hb] & (d > 0.01) & (d < 0.1)
    ha, hb = ha[hard][:a.held_out], hb[hard][:a.held_out]
    hl = (progress[hb] > progress[ha]).astype(np.int8)
    if len(ta) == 0:
        p.error(f"the {n} frames hold no clear pair (progress apart by more than 0.1, or one a success) to score "
                "the rewards on: more --num-envs / --episodes, or --rollouts with the expert in them")
    anchors = torch.as_tensor(frames[np.linspace(0, n - 1, a.anchors).round().astype(int)])
    # image-noise: one z per frame; sigma by bisection to 65.1% on the clear pairs
    utility = progress + success
    z = np.random.default_rng(a.seed + 2).standard_normal(n)

    def clear_accuracy(sigma):
        u = utility + sigma * z
        return float(np.mean((u[tb] > u[ta]).astype(np.int8) == tl))

    lo, hi = 0.0, 10.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clear_accuracy(mid) > 0.651 else (lo, mid)
    sigma = 0.5 * (lo + hi)
    perceived = utility + sigma * z
    perceived -= perceived.min()      # the oracle's progress is >= 0 (its skip rule reads values below 0)
    print(f"image-noise: sigma {sigma:.4f}, clear-pair accuracy {clear_accuracy(sigma):.3f}", flush=True)
    # boltzmann: beta by bisection to an expected 65.1% on the clear pairs
    gap = np.abs(utility[tb] - utility[ta])
    lo, hi = 0.0, 100.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if np.mean(1 / (1 + np.exp(-mid * gap))) > 0.651 else (mid, hi)
    variants = dict(VARIANTS, boltzmann=dict(beta=0.5 * (lo + hi)))
    print(f"boltzmann: beta {0.5 * (lo + hi):.4f}", flush=True)
    if a.sampling == "uniform":
        pairs = [(rng.integers(0, n, a.pairs), rng.integers(0, n, a.pairs)) for _ in range(a.rounds)]
    elif a.sampling == "fresh":
        try:
            pairs = fresh_pairs(n, a.rounds, a.pairs, rng)
        except ValueError as e:
            p.error(f"--sampling fresh: {e}; fewer --rounds or --pairs, or more --num-envs / --episodes")
    else:
        # the window's end moves from `window` frames to the last frame over the rounds
        ends = np.linspace(min(a.window, n), n, a.rounds).round().astype(int)
        feats = pixel_features(torch.as_tensor(frames)) if a.sampling == "representative" else None
        pairs = []
        for end in ends:
            cand = np.arange(max(0, end - a.window), end)
            if feats is not None:
                cand = cand[farthest_point_sample(feats[cand], a.pool_size).numpy()]
            i = rng.integers(0, len(cand), a.pairs)
            j = (i + rng.integers(1, len(cand), a.pairs)) % len(cand)    # two distinct entries
            pairs.append((cand[i], cand[j]))
    out = open(a.out, "w") if a.out else None
    rows = []
    for name in a.variants.split(","):
        base = _base(name)
        # image-noise: the oracle's rule (no noise) on the perceived utility, success folded in
        labeler = OracleLabeler(seed=a.seed, **variants.get(base, {}))   # image-noise: no noise of its own
        # +nal: the loss allows for the labeller's own flip rate; +es: stop at its accuracy ceiling
        flips = answered_flip_rate(variants[base].get("mistake", 0.0), variants[base].get("abstain", 0.0))
        eps = (flips if a.loss_noise is None else a.loss_noise) if name.endswith("+nal") else 0.0
        early_stop = 1.0 - flips if name.endswith("+es") else 0.97
        model = RewardEnsemble(3, 128, seed=a.seed, device="cpu", label_noise=eps, output=a.reward_output)
        monitor = StabilityMonitor(a.anchors, 0.99, 0.025, 2, scale_free=a.reward_output == "linear")   # as rapid.py
        monitor.anchor_images = anchors
        ia, ib, lab = [], [], []
        freeze = None
        for r, (pa, pb) in enumerate(pairs):
            if base == "image-noise":
                labels = labeler.label(frames[pa], frames[pb], perceived[pa], perceived[pb], None, None)
            else:
                labels = labeler.label(frames[pa], frames[pb], progress[pa], progress[pb], success[pa], success[pb])
            keep = labels >= 0
            ia.append(pa[keep]); ib.append(pb[keep]); lab.append(labels[keep])
            A, B, L = np.concatenate(ia), np.concatenate(ib), np.concatenate(lab)
            t1 = time.time()
            stats = model.train_round(frames[A], frames[B], L, epochs=5, batch_size=64, early_stop_acc=early_stop,
                                      rng=np.random.default_rng(a.seed + r))
            anchor_r = model.reward(anchors)
            previous = monitor.previous
            froze = monitor.observe(anchor_r)
            # delta with each round's mean taken out: the part of the change that is not the level
            cur = anchor_r.double().cpu()
            centred = None if previous is None else float(((cur - cur.mean()) - (previous - previous.mean())).abs().mean())
            if froze and freeze is None:
                freeze = r
            row = {"task": a.task, "scene": a.scene, "rollouts": a.rollouts, "sampling": a.sampling,
                   "output": a.reward_output, "variant": name, "loss_noise": eps,
                   "round": r, "labels": int(len(L)), "train_acc": round(float(stats["acc"]), 4),
                   "epochs": int(stats["epochs"]), **{k: monitor.last[k] for k in ("rho", "delta", "streak")},
                   "delta_centred": None if centred is None else round(centred, 6),
                   "anchor_mean": round(float(anchor_r.mean()), 4), "anchor_std": round(float(anchor_r.std()), 4),
                   "clear_acc": round(float(model.accuracy(frames[ta], frames[tb], tl)), 4),
                   "hard_acc": round(float(model.accuracy(frames[ha], frames[hb], hl)), 4),
                   "progress_r": round(float(np.corrcoef(scores := model.reward(frames).double().cpu().numpy(),
                                                          progress)[0, 1]), 4),
                   "progress_rho": None if (rho := spearman(scores, progress)) is None else round(rho, 4),
                   "train_s": round(time.time() - t1, 2), "frozen": freeze is not None}
            if a.pessimism is not None:
                row.update(pessimistic_readout(model, anchors, frames, progress, a.pessimism,
                                               (frames[ta], frames[tb], tl), (frames[ha], frames[hb], hl)))
            rows.append(row)
            print(json.dumps(row), flush=True)
            if out:
                out.write(json.dumps(row) + "\n"); out.flush()
        print(f"{name}: first freeze at round {freeze}", flush=True)
    if out:
        out.close()
    return rows


if __name__ == "__main__":
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    main()
