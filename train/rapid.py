"""The training loop (the paper's Algorithm 1): SAC on a reward learned from image preferences,
with every RAPID component behind a flag and the paper's ablation rows as presets.

    python train/rapid.py --env FrankaOpenDrawer-v0                    # RL-VLM-F baseline, oracle
    python train/rapid.py --env FrankaOpenDrawer-v0 --config C5        # full RAPID (paper's C5)
    python train/rapid.py --env FrankaOpenDrawer-v0 --labeler vlm      # preferences from a VLM
    python train/rapid.py --resume runs/<dir>                          # continue a stopped run

Reading order of this file:

  flags and presets      ``build_parser``, ``PRESETS`` (C1..C5, C3-two), ``apply_preset``
  component 1            ``UpdateBudget``: parallel rollout with the adaptive SAC update budget
  component 2            single vs two-stage prompt: the labeller flag ``--prompt one|two``
                         (train/labelers.py); the presets set it
  component 3            ``StabilityMonitor``: stop querying once the reward model is stable
  component 4            ``pixel_features``, ``farthest_point_sample``, ``RepresentativePool``:
                         diverse query images (greedy farthest-point sampling)
  baseline pool          ``FifoPool`` (RL-VLM-F: the most recent images)
  labelled pairs         ``LabelStore`` (crash-safe, on disk)
  the loop               ``Trainer``

The components plug into three seams of the ``Trainer``:

* ``self.schedule``  -- how many SAC updates per loop iteration: ``updates_for(dN)`` with dN the
                        transitions stored since its previous call. ``--update-cap 0`` (baseline):
                        ``sac.UpdatesPerTransition(--updates-per-step)``, seed phase earns nothing;
                        ``--update-cap U > 0``: ``UpdateBudget(alpha=--updates-per-step, u_max=U)``,
                        which also counts the seed-phase transitions.
* ``self.stability`` -- ``None`` without ``--stability``; else a ``StabilityMonitor`` called after
                        each reward update; when it says so the run freezes: no more queries,
                        reward training or relabelling (SAC goes on; new transitions are scored
                        once by the frozen model as they are stored; the buffer's images are freed,
                        ``SpeedConfig.drop_images_after_freeze``).
* ``self.pool``      -- where query pairs come from (``build(buffer, ensemble)`` before each round,
                        then ``sample_pairs(n, rng)`` returning replay slots): ``FifoPool``
                        (``--sampling fifo``) or ``RepresentativePool`` (``--sampling representative``).

Algorithm (env steps count stored transitions over all envs):
  1. ``--seed-steps`` steps of uniform random actions (each env its own), stored with the images
     of the next states.
  2. First labelling: ``--pairs-per-round`` pairs from the pool are labelled but, as in the
     paper's public code, not trained on yet (``--train-first-round`` trains on them at once); the
     buffer is relabelled by the (untrained) model, the critic reset, then ``--first-updates``
     updates. The first round is no stability check (nothing was learned); its labels join the
     second round's training. With ``--reward privileged`` no one is asked: SAC learns from the
     env's progress from here on (the upper bound through the same loop).
  3. From then on SAC updates every step; every ``--query-every`` env steps another round (label,
     train, relabel) until ``--max-feedback`` pairs were asked.
  4. Every ``--eval-every`` env steps: ``--eval-episodes`` deterministic episodes on separate eval
     envs, a line in metrics.jsonl and a checkpoint.

Run directory (read by analysis/):
  config.json    every resolved flag (top level: config = preset name or baseline/custom, env, seed,
                 num_envs, prompt, stability, sampling, sample_features, feature_res,
                 updates_per_step, update_cap, fast_numerics, fast_schedule, ...), speed (the resolved
                 SpeedConfig of train/fast.py), preset_overrides, the code version, never a secret
  metrics.jsonl  one line per evaluation: env_steps, wall_s, success, success_final,
                 final_progress, labeler_calls, labels, labels_valid, frozen, sac_updates, SAC's
                 losses, reward_recent_mean / _max (the rewards stored since the last one), ...
  events.jsonl   start/resume, label rounds (counts, source, calls, timings, SAC updates so far),
                 pool (how the query pool was built), sac_updates (the first scheduled iterations:
                 transitions, updates, credit), stability (rho, delta, streak), freeze,
                 stopped (labeller out of credits, --max-wall-s), finish
  labels.jsonl   one line per labelled pair (round, pair, label, progress/success of both), fsync'ed
                 as the labeller answers
  labels/round_NNNN.npz   the images of every pair of a round, written before the labeller is asked
  checkpoint.pt  (+ checkpoint.json, replay.npz) at every evaluation
  summary.json   at the end (or when the labeller stops the run)

Resume (``--resume DIR``) restores from checkpoint.pt: SAC (nets, targets, optimisers,
temperature), the reward ensemble and its optimiser, the update schedule, counters and random
generators; the labelled pairs of the finished rounds come from labels.jsonl and labels/. The replay
buffer is restored from replay.npz when it was saved (``--checkpoint-buffer-gb``, default 2 GiB of
stored entries); a larger buffer is not saved, and the resumed run starts with an empty buffer that
the restored policy refills (SAC updates wait until it holds a batch). Envs start new episodes.
Label rounds that happened after the checkpoint are replayed from disk: the stored pairs and labels
are reused and the labeller is asked only for pairs of a round that it never answered.
metrics.jsonl lines after the checkpoint are dropped (they are re-measured).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import pathlib
import signal
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
import labelers  # noqa: E402
from replay import VIEW_FIELDS, ReplayBuffer  # noqa: E402
from fast import SpeedConfig  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
from sac import (SAC, EpisodeClock, Evaluation, UpdatesPerTransition, add_sac_args, add_scene_args,  # noqa: E402
                 make_vec_env, random_actions, sac_config_from_args, scene_from_args, scene_record,
                 take_rows)

IMAGE_SIZE = 128
SCHEDULE_EVENTS = 5   # the first scheduled SAC iterations each get a line in events.jsonl


# --------------------------------------------------------------------------------------------
# flags
# --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("run")
    g.add_argument("--env", default="FrankaOpenDrawer-v0")
    g.add_argument("--config", default=None, choices=list(PRESETS),
                   help="a row of the paper's ablation (sets the component flags below; explicit flags win). "
                        "Without it the run is called 'baseline' (no component on) or 'custom'")
    g.add_argument("--num-envs", type=int, default=1, help="parallel envs (env steps count all)")
    g.add_argument("--total-steps", type=int, default=1_000_000, help="env steps of the run (paper 1M)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", default="auto", help="auto, cpu or cuda")
    g.add_argument("--backend", default="auto", choices=["auto", "mujoco", "warp"],
                   help="env backend of the training and evaluation envs: auto = MuJoCo Warp on a CUDA device "
                        "(when installed; then envs, replay, SAC and reward model all stay on the GPU), else MuJoCo on the CPU")
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--run-dir", default=None, help="default runs/<env>-<config>-s<seed>-<time>")
    g.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    g.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=None,
                   help="tqdm bar (default: when stderr is a terminal)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=True,
                   help="TensorBoard scalars under <run-dir>/tb when tensorboard is installed")
    g.add_argument("--max-wall-s", type=float, default=None, help="stop cleanly after this many seconds")
    g.add_argument("--debug-kill-after-round", type=int, default=None, help=argparse.SUPPRESS)

    g = p.add_argument_group("rollout and SAC schedule")
    g.add_argument("--seed-steps", type=int, default=10_000, help="random-action env steps first (paper 10k)")
    g.add_argument("--updates-per-step", type=float, default=1.0,
                   help="SAC updates per stored transition (the budget's alpha; paper 0.5 with --update-cap 50)")
    g.add_argument("--update-cap", type=int, default=0,
                   help="u_max of the update budget: at most this many SAC updates per loop iteration "
                        "(paper 50; 0 = no budget, the baseline's fixed ratio)")
    g.add_argument("--first-updates", type=int, default=100,
                   help="SAC updates right after the first labelling (after the critic reset)")
    g.add_argument("--replay-capacity", type=int, default=None,
                   help="transitions with images (default: the paper's 500k = ~25 GB on CUDA, 100k = ~5 GB on the CPU)")
    g.add_argument("--checkpoint-buffer-gb", type=float, default=2.0,
                   help="save the replay buffer with each checkpoint when it holds at most this many GB")
    add_sac_args(p)
    fast.add_speed_args(p)

    add_scene_args(p)

    g = p.add_argument_group("preferences and reward model")
    g.add_argument("--reward", choices=["learned", "privileged"], default="learned",
                   help="what SAC learns from: the reward model trained on preferences (default) or the env's "
                        "privileged progress in [0, 1] (an upper bound through the identical loop: no labeller, "
                        "no reward model; config.json records reward_source)")
    g.add_argument("--reward-output", choices=["tanh", "linear"], default="tanh",
                   help="the reward head's output: tanh (bounded to (-1, 1), the paper's) or linear (unbounded, "
                        "so that the Bradley-Terry fit need not saturate the reward to separate pairs)")
    g.add_argument("--reward-centre", choices=["none", "anchors"], default="none",
                   help="beyond the paper: after each trained reward update, shift the reward so that fixed "
                        "seed-phase frames (the stability anchors, --anchors of them) score 0 on average "
                        "(changes no preference; keeps an unbounded reward from drifting under SAC's critic)")
    g.add_argument("--reward-scale", choices=["none", "unit"], default="none",
                   help="beyond the paper, on in every preset (needs --reward-centre anchors): after each centring, scale SAC's reward to "
                        "unit std over the centre frames and the labelled images (a positive factor: no preference "
                        "changes; keeps an unbounded reward's Q targets in the range the tanh head gave)")
    g.add_argument("--reward-clip", choices=["none", "labelled"], default="none",
                   help="beyond the paper (needs --reward-centre anchors): after each centring, clamp SAC's reward to "
                        "the range it gives the centre frames and the labelled images, so that frames unlike any "
                        "of them cannot score above the best labelled one (the bound a tanh head has built in)")
    g.add_argument("--train-first-round", action=argparse.BooleanOptionalAction, default=False,
                   help="train the reward model on the first round's labels at once (the paper's code does not: "
                        "its first labels are trained on from the second round on, with the next round's)")
    g.add_argument("--query-every", type=int, default=4000, help="env steps between label rounds (paper 4000)")
    g.add_argument("--pairs-per-round", type=int, default=40, help="pairs labelled per round (paper 40)")
    g.add_argument("--max-feedback", type=int, default=20_000, help="stop querying after this many pairs")
    g.add_argument("--query-pool", type=int, default=4000,
                   help="FIFO pool: the most recent stored images that query pairs are drawn from")
    g.add_argument("--reward-epochs", type=int, default=5, help="max passes over all labels per round")
    g.add_argument("--reward-batch", type=int, default=64)
    g.add_argument("--reward-lr", type=float, default=3e-4)
    g.add_argument("--reward-early-stop", type=float, default=0.97, help="stop a round above this train accuracy")

    g = p.add_argument_group("stability stopping (component 3)")
    g.add_argument("--stability", action=argparse.BooleanOptionalAction, default=False,
                   help="freeze the reward model (no more queries) once its predictions on fixed anchors are stable")
    g.add_argument("--anchors", type=int, default=512, help="anchor images, spread evenly over the replay buffer (paper 512)")
    g.add_argument("--stability-rho", type=float, default=0.99, help="a check is stable when Pearson rho >= this (paper 0.99)")
    g.add_argument("--stability-delta", type=float, default=0.025,
                   help="... and the mean absolute change of the anchor rewards <= this (paper 0.025; with "
                        "--reward-output linear: after centring, in half-ranges of the previous rewards)")
    g.add_argument("--stability-patience", type=int, default=2, help="freeze after this many stable checks in a row (paper 2)")
    g.add_argument("--stability-frames", choices=list(STABILITY_FRAMES), default="anchors",
                   help="what the stability check scores: the seed-phase anchors (the paper's) or, beyond the paper, "
                        "the anchors and every image labelled so far, so that a reward still changing where the "
                        "labels go (e.g. an object the seed phase never moved) is not taken for stable; "
                        "anchors+labels+round also compares the round's new frames with their reward before the "
                        "update (the round's own delta must pass too)")

    g = p.add_argument_group("query sampling (component 4)")
    g.add_argument("--sampling", choices=["fifo", "representative"], default="fifo",
                   help="fifo: pairs from the --query-pool most recent images (RL-VLM-F); representative: from a "
                        "pool chosen by farthest-point sampling (RAPID)")
    g.add_argument("--candidates", type=int, default=5000, help="representative: the most recent images considered (paper 5000)")
    g.add_argument("--pool-size", type=int, default=50, help="representative: images kept in the pool (paper 50)")
    g.add_argument("--sample-features", choices=["pixels", "encoder"], default="pixels",
                   help="representative: grayscale pixels or the reward ensemble's conv features")
    g.add_argument("--feature-res", type=int, default=16, help="representative, pixels: side of the grayscale thumbnail (paper 16)")
    g.add_argument("--top-pairs", type=int, default=0,
                   help="beyond the paper: the N considered images the current reward scores highest, each "
                        "against a pool image, as the first N pairs of every round: the labels test the reward's "
                        "maximum, where the policy goes (0 = the paper's uniform pairs)")
    g.add_argument("--champion-pairs", type=int, default=0,
                   help="beyond the paper (needs --top-pairs >= N): the first N top pairs face labelled images that "
                        "no label has ranked below another (kept after they leave the buffer, the lowest-scored "
                        "first) instead of pool images, so a success seen once keeps meeting the reward's maximum")
    g.add_argument("--explore-bonus", type=float, default=0.0,
                   help="beyond the paper (needs --reward-centre anchors): SAC's reward is the ensemble mean plus BETA "
                        "x the members' spread (their std, each member less its own mean on the centre frames), an "
                        "optimism bonus where the labels have not yet settled the reward (0 = none)")

    g = p.add_argument_group("evaluation")
    g.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations (paper 10k)")
    g.add_argument("--eval-episodes", type=int, default=10)
    g.add_argument("--eval-envs", type=int, default=10, help="parallel eval envs (at most --eval-episodes)")
    labelers.add_labeler_args(p)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """Flags with the preset applied, or on ``--resume DIR`` the stored config.json (already
    resolved) with explicitly given flags on top."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume is None:
        return apply_preset(args, _explicit_flags(parser, argv))
    if args.config is not None:
        parser.error("--config cannot be combined with --resume (the run keeps its configuration)")
    stored = json.loads((pathlib.Path(args.resume) / "config.json").read_text())
    explicit = _explicit_flags(parser, argv)
    merged = vars(parser.parse_args([]))          # defaults (for flags newer than the run)
    merged.update({k: v for k, v in stored.items() if k in merged})
    merged.update(fast.recorded_switches(stored))   # runs before SpeedConfig: from the flags they replace
    merged.update({k: getattr(args, k) for k in explicit})
    merged["resume"] = args.resume
    merged["debug_kill_after_round"] = args.debug_kill_after_round   # never inherited
    merged["run_dir"] = args.resume
    merged["preset_overrides"] = stored.get("preset_overrides", [])
    return argparse.Namespace(**merged)


def _explicit_flags(parser: argparse.ArgumentParser, argv) -> set:
    """Names of the flags that appear on the command line (not their defaults)."""
    shadow = argparse.ArgumentParser(add_help=False)
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            kwargs = dict(dest=action.dest, default=argparse.SUPPRESS)
            if isinstance(action, argparse.BooleanOptionalAction):
                shadow.add_argument(*action.option_strings, action=argparse.BooleanOptionalAction, **kwargs)
            elif action.nargs == 0:
                shadow.add_argument(*action.option_strings, action="store_const", const=True, **kwargs)
            else:
                shadow.add_argument(*action.option_strings, nargs=action.nargs, **kwargs)
    ns, _ = shadow.parse_known_args(argv if argv is not None else sys.argv[1:])
    return set(vars(ns))


# --------------------------------------------------------------------------------------------
# presets: the paper's ablation rows
# --------------------------------------------------------------------------------------------
# Every preset sets every component flag, so a row never depends on the defaults. Rows are
# cumulative, as in the paper's ablation: C1 is RL-VLM-F (1 env, two-stage prompt, FIFO); C2 adds
# the single-request prompt; C3 50 parallel envs with the update budget; C4 stability stopping;
# C5 representative sampling. C3-two is C3 with the two-stage prompt (what parallelism alone buys).
# Every row runs in the scene and with the reward head that made learning work here
# (results/learning/README.md): the paper's scene (the robot not drawn, one object pose, 0.1 rad
# of joint noise at reset) with the arm's home a few cm from the object (home_pose="near": random
# actions then move the objects, so robot-free labels carry a preference from the first round;
# from the standard home nothing moved, section 17), an unbounded reward head (the paper's tanh
# saturated and the policy exploited it), centred on the anchors after every update (the
# unbounded head's constant drifts, and SAC's Q targets follow it), and, where stability is on, a
# check that also scores the labelled frames (the anchors alone froze Open Drawer before any
# opening was labelled; section 6 there). The centred reward is also scaled to unit std
# (reward_scale="unit"): the unbounded head's rewards put Q in the thousands and the critic's
# loss in the hundreds of thousands; scaled, Q stayed within its bound on four tasks (section 20).
_SCENE = dict(hide_robot=True, randomize_objects=False, home_noise=0.1, home_pose="near", reward_output="linear",
              reward_centre="anchors", reward_scale="unit")
_BASELINE = dict(num_envs=1, prompt="two", updates_per_step=1.0, update_cap=0, stability=False,
                 sampling="fifo", **_SCENE)
_PARALLEL = dict(num_envs=50, updates_per_step=0.5, update_cap=50)
_STABLE = dict(stability=True, anchors=512, stability_rho=0.99, stability_delta=0.025, stability_patience=2,
               stability_frames="anchors+labels")
_REPRESENTATIVE = dict(sampling="representative", candidates=5000, pool_size=50, sample_features="pixels",
                       feature_res=16)
PRESETS: dict[str, dict] = {
    "C1": {**_BASELINE},
    "C2": {**_BASELINE, "prompt": "one"},
    "C3": {**_BASELINE, **_PARALLEL, "prompt": "one"},
    "C4": {**_BASELINE, **_PARALLEL, "prompt": "one", **_STABLE},
    "C5": {**_BASELINE, **_PARALLEL, "prompt": "one", **_STABLE, **_REPRESENTATIVE},
    "C3-two": {**_BASELINE, **_PARALLEL, "prompt": "two"},
}
# the flags that make a run without a preset 'custom' rather than 'baseline' when changed
_COMPONENT_DEFAULTS = dict(update_cap=0, stability=False, sampling="fifo")


def apply_preset(args: argparse.Namespace, explicit: set) -> argparse.Namespace:
    """Resolve ``--config``: the preset's values for every flag not given explicitly.

    Records ``args.preset_overrides`` (explicit flags that the preset would have set). Without a
    preset ``args.config`` becomes ``"baseline"`` when no component is switched on (no budget, no
    stability, FIFO sampling) and ``"custom"`` otherwise."""
    if args.config is None:
        on = any(getattr(args, k) != v for k, v in _COMPONENT_DEFAULTS.items())
        args.config = "custom" if on else "baseline"
        args.preset_overrides = []
        return args
    preset = PRESETS[args.config]
    for key, value in preset.items():
        if key not in explicit:
            setattr(args, key, value)
    if getattr(args, "hide_arm", False) and "hide_robot" not in explicit:
        args.hide_robot = False     # an explicit --hide-arm (draw the hand) replaces the preset's robot-free camera
    args.preset_overrides = sorted(k for k in preset if k in explicit and getattr(args, k) != preset[k])
    if getattr(args, "hide_arm", False) and "hide_robot" not in explicit and preset.get("hide_robot"):
        args.preset_overrides = sorted(set(args.preset_overrides) | {"hide_robot"})
    return args


# --------------------------------------------------------------------------------------------
# component 1: parallel rollout with the adaptive update budget
# --------------------------------------------------------------------------------------------
class UpdateBudget:
    """RAPID's SAC update budget for N parallel envs.

    One loop iteration steps all envs once; it earns ``alpha`` updates per new transition, but
    never runs more than ``u_max`` of them, and at most one update of credit is carried over:

        b~ = min(b + alpha * dN, u_max + 1)
        n  = floor(min(b~, u_max))           SAC updates run in this iteration
        b  = b~ - n                          credit kept for the next one

    dN = transitions stored since the previous budgeted iteration. The seed-phase transitions
    count (``counts_seed_transitions``): with 50 envs and 10k seed steps the first budgeted
    iteration runs 50 updates and keeps 1 credit, the next runs 26, then 25 each.
    """

    counts_seed_transitions = True

    def __init__(self, alpha: float = 0.5, u_max: int = 50):
        if alpha < 0 or u_max < 1:
            raise ValueError(f"the update budget needs alpha >= 0 and u_max >= 1 (got {alpha}, {u_max})")
        self.alpha, self.u_max = float(alpha), int(u_max)
        self.credit = 0.0   # b

    def updates_for(self, new_transitions: int) -> int:
        b_tilde = min(self.credit + self.alpha * new_transitions, self.u_max + 1)
        n = int(math.floor(min(b_tilde, self.u_max)))
        self.credit = b_tilde - n
        return n

    def state_dict(self) -> dict:
        return {"credit": self.credit}

    def load_state_dict(self, state: dict) -> None:
        self.credit = float(state["credit"])


def make_schedule(args: argparse.Namespace):
    """``--update-cap 0``: the baseline's fixed ratio; else the RAPID budget."""
    if args.update_cap and args.update_cap > 0:
        return UpdateBudget(args.updates_per_step, args.update_cap)
    return UpdatesPerTransition(args.updates_per_step)


# --------------------------------------------------------------------------------------------
# component 2: single-request vs two-stage prompt
# --------------------------------------------------------------------------------------------
# The labeller owns the prompt (train/labelers.py, flag --prompt): 'two' = RL-VLM-F's analysis
# call then a text-only label call (two requests per comparison); 'one' = RAPID's single request
# that ends with 'LABEL: <0|1|-1>'. The presets above set it; config.json records it as 'prompt'.


# --------------------------------------------------------------------------------------------
# component 3: stability stopping
# --------------------------------------------------------------------------------------------
def pair_view(pairs: dict, side: str, rows) -> dict | None:
    """The labeller's ``view_a``/``view_b`` for ``rows`` of a round's pairs: the stored
    ``VIEW_FIELDS`` of side ``a`` or ``b`` as a dict of arrays (None for a round written before
    they were stored)."""
    v = pairs.get(f"view_{side}")
    if v is None:
        return None
    v = np.asarray(v)[np.asarray(rows)]
    return {k: v[:, j] for j, k in enumerate(VIEW_FIELDS)}


class StabilityMonitor:
    """Decides when the reward model has stopped changing, so that VLM queries can stop.

    Anchors: ``n_anchors`` images of the replay buffer, evenly spaced over the stored entries
    (oldest to newest), taken at the first check (right after the first labelling) and then
    fixed (copied, so the ring buffer overwriting them changes nothing). After each reward
    update the ensemble-mean rewards r_t on the anchors are compared with those of the previous
    update r_{t-1}:

        rho_t   = Pearson(r_t, r_{t-1})
        delta_t = mean |r_t - r_{t-1}|
        stable  = rho_t >= rho_min  and  delta_t <= delta_max

    ``delta_max`` is in the units of the paper's tanh-bounded reward (a range of width 2). An
    unbounded (linear) reward head has no such units, and Bradley-Terry fixes it only up to an
    additive constant, which drifts from round to round. With ``scale_free`` both anchor vectors
    are first centred on their means and the difference is measured in half-ranges of r_{t-1}:

        delta_t = mean |(r_t - mean r_t) - (r_{t-1} - mean r_{t-1})| / ((max r_{t-1} - min r_{t-1}) / 2)

    so a reward spanning [-1, 1] on the anchors gets the same delta as the paper's, and a shift
    of the whole reward counts as no change (it changes no preference and no policy gradient).

    ``streak`` counts consecutive stable checks (an unstable one resets it to 0); at
    ``streak == patience`` the monitor says freeze. The first check only records r_1. A constant
    prediction has no correlation (NaN) and is never stable.

    A round that gave the model nothing new to learn (no valid label: every answer -1, or the
    first round, which is not trained on) is not a check: :meth:`skip` records it and leaves the
    streak and the reference rewards as they were. Otherwise a labeller that answers mostly -1
    would freeze the run on an untrained reward (nothing moves when nothing is learned).
    """

    def __init__(self, n_anchors: int = 512, rho_min: float = 0.99, delta_max: float = 0.025, patience: int = 2,
                 scale_free: bool = False):
        if n_anchors < 2 or patience < 1:
            raise ValueError(f"stability needs at least 2 anchors and patience >= 1 (got {n_anchors}, {patience})")
        self.n_anchors, self.rho_min, self.delta_max, self.patience = int(n_anchors), rho_min, delta_max, int(patience)
        self.scale_free = bool(scale_free)
        self.anchor_images: torch.Tensor | None = None
        self.anchor_slots: torch.Tensor | None = None
        self.previous: torch.Tensor | None = None
        self.primed_from: int | None = None     # prime(): where the round's new frames start in previous
        self.streak = 0
        self.checks = 0
        self.last: dict = {}

    def set_anchors(self, buffer: ReplayBuffer) -> None:
        self.anchor_slots, self.anchor_images = evenly_spaced(buffer, self.n_anchors)

    def observe(self, predictions: torch.Tensor) -> bool:
        """Record the anchor rewards of one reward update; True once the model counts as stable.
        The frames may grow from check to check (``--stability-frames anchors+labels``: new
        labelled images appended): a check compares the frames both updates scored, the
        previous check's, which come first. After :meth:`prime` (``anchors+labels+round``) the
        previous rewards also cover the frames new since the last check, scored by the model
        before this update; those new frames' own delta (``delta_round``, measured as ``delta``
        is, against the whole previous vector's mean and range) must pass ``delta_max`` too."""
        current = torch.as_tensor(predictions).detach().double().flatten().cpu()
        self.checks += 1
        if self.previous is None:
            self.last = {"check": self.checks, "rho": None, "delta": None, "stable": False, "streak": 0,
                         "frames": len(current)}
        else:
            if len(current) < len(self.previous):
                raise ValueError(f"stability frames shrank from {len(self.previous)} to {len(current)}")
            shared = current[:len(self.previous)]
            rho = float(common.pearson(shared, self.previous))
            delta = self.delta(shared, self.previous)
            stable = rho >= self.rho_min and delta <= self.delta_max   # NaN rho: False
            self.last = {"check": self.checks, "rho": None if math.isnan(rho) else round(rho, 6),
                         "delta": round(delta, 6) if math.isfinite(delta) else None}
            if self.primed_from is not None:
                new = slice(self.primed_from, len(self.previous))
                d_round = self.delta(shared, self.previous, part=new) if new.stop > new.start else 0.0
                stable = stable and d_round <= self.delta_max
                self.last.update(delta_round=round(d_round, 6) if math.isfinite(d_round) else None,
                                 round_frames=new.stop - new.start)
            self.streak = self.streak + 1 if stable else 0
            self.last.update(stable=bool(stable), streak=self.streak, frames=len(self.previous))
        self.previous = current
        self.primed_from = None
        return self.streak >= self.patience

    def prime(self, ensemble: RewardEnsemble, extra: torch.Tensor | None) -> None:
        """``--stability-frames anchors+labels+round``, right before a reward update: score the
        anchors and ``extra`` (every labelled frame, the round's new ones last) with the model as
        it is, i.e. the previous check's model, so that the check after the update also sees how
        the round's labels moved the reward on their own frames. Only once a check has been made
        (the first check has nothing to compare with)."""
        if self.previous is None or self.anchor_images is None:
            return
        frames = self.frames(extra)
        if len(frames) > len(self.previous):
            before = torch.as_tensor(ensemble.reward(frames, centred=False)).detach().double().flatten().cpu()
            self.primed_from = len(self.previous)
            self.previous = torch.cat([self.previous, before[len(self.previous):]])

    def frames(self, extra: torch.Tensor | None) -> torch.Tensor:
        return self.anchor_images if extra is None or not len(extra) else \
            torch.cat([self.anchor_images, extra.to(self.anchor_images.device)])

    def delta(self, current: torch.Tensor, previous: torch.Tensor, part: slice = slice(None)) -> float:
        """delta_t of the class docstring (raw, or centred and in half-ranges with ``scale_free``);
        inf when ``scale_free`` and the previous rewards are constant (no scale to measure in).
        ``part``: the mean over those frames only (centring and range still from all of them)."""
        if not self.scale_free:
            return float((current - previous)[part].abs().mean())
        half_range = float(previous.max() - previous.min()) / 2
        if not half_range > 0:
            return math.inf
        return float(((current - current.mean()) - (previous - previous.mean()))[part].abs().mean()) / half_range

    def update(self, ensemble: RewardEnsemble, buffer: ReplayBuffer, extra: torch.Tensor | None = None) -> bool:
        """The Trainer's seam: called after every reward update. ``extra``: more frames scored
        after the anchors (a prefix of them must be the previous check's extra frames)."""
        if self.anchor_images is None:
            self.set_anchors(buffer)
        return self.observe(ensemble.reward(self.frames(extra), centred=False))

    def skip(self, buffer: ReplayBuffer, reason: str) -> None:
        """A round that is not a check (see the class docstring): the anchors are taken if this
        is the first round, nothing else changes."""
        if self.anchor_images is None:
            self.set_anchors(buffer)
        self.primed_from = None   # the primed frames were scored by the unchanged model: they stay as reference
        self.last = {"check": None, "skipped": reason, "stable": False, "streak": self.streak}

    def state_dict(self) -> dict:
        return {"anchor_images": None if self.anchor_images is None else self.anchor_images.cpu(),
                "anchor_slots": self.anchor_slots, "previous": self.previous, "primed_from": self.primed_from,
                "streak": self.streak, "checks": self.checks, "last": self.last}

    def load_state_dict(self, state: dict, device: torch.device | str = "cpu") -> None:
        images = state["anchor_images"]
        self.anchor_images = None if images is None else images.to(device)
        self.anchor_slots, self.previous = state["anchor_slots"], state["previous"]
        self.streak, self.checks, self.last = int(state["streak"]), int(state["checks"]), dict(state["last"])
        self.primed_from = state.get("primed_from")


def evenly_spaced(buffer: ReplayBuffer, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` stored entries evenly spaced over the replay buffer: their slots (CPU) and a copy of
    their images (the stability anchors, and the frames ``--reward-centre`` centres on)."""
    stored = buffer.stored_indices()
    n = min(int(n), len(stored))
    if n < 2:
        raise RuntimeError("anchor frames need at least two stored images")
    pick = torch.linspace(0, len(stored) - 1, n, device=stored.device).round().long()
    return stored[pick].cpu(), buffer.images[stored[pick]].clone()


STABILITY_FRAMES = ("anchors", "anchors+labels", "anchors+labels+round")


def make_stability(args: argparse.Namespace) -> StabilityMonitor | None:
    if not args.stability:
        return None
    return StabilityMonitor(args.anchors, args.stability_rho, args.stability_delta, args.stability_patience,
                            scale_free=getattr(args, "reward_output", "tanh") == "linear")


def drop_replay_images(buffer: ReplayBuffer) -> int:
    """After the freeze nothing reads the stored images (no pool, no relabelling, the reward of a
    new transition is computed once before it is stored): free them. Later ``add`` calls ignore
    images, and checkpoints save the buffer without them. Returns the bytes freed. On CUDA the
    freed blocks go back to the device (not only to torch's cache), for other runs on the card."""
    if buffer.images is None:
        return 0
    freed = buffer.images.numel()
    buffer.images = None
    buffer.image_shape = None
    if buffer.device.type == "cuda":
        torch.cuda.empty_cache()
    return int(freed)


# --------------------------------------------------------------------------------------------
# component 4: representative sampling (greedy farthest-point selection of the query pool)
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def pixel_features(images, res: int = 16) -> torch.Tensor:
    """uint8 RGB (B, H, W, 3) -> grayscale, resized to res x res (bilinear, anti-aliased so every
    pixel contributes), flattened and L2-normalised: (B, res*res) float32."""
    x = torch.as_tensor(images)
    luma = torch.tensor([0.299, 0.587, 0.114], device=x.device) / 255.0   # ITU-R BT.601 weights
    gray = (x.float() @ luma).unsqueeze(1)                                  # (B, 1, H, W) in [0, 1]
    small = F.interpolate(gray, size=(res, res), mode="bilinear", align_corners=False, antialias=True)
    return F.normalize(small.flatten(1), dim=1)


@torch.no_grad()
def farthest_point_sample(features: torch.Tensor, k: int) -> torch.Tensor:
    """Greedy farthest-point selection of ``min(k, M)`` rows of ``features`` (M, D).

    Starts at the middle candidate (index M // 2); each step adds the candidate whose minimum L2
    distance to the already selected set is largest. Keeps one running minimum-distance vector,
    so the cost is O(M * K) distance evaluations. Returns the selected row indices in the order
    they were picked, without duplicates (selected rows are excluded even when distances tie at 0).
    """
    features = torch.as_tensor(features).float()
    m = features.shape[0]
    k = min(int(k), m)
    if k <= 0:
        return torch.zeros(0, dtype=torch.long)
    chosen = torch.empty(k, dtype=torch.long, device=features.device)
    chosen[0] = m // 2
    min_dist = torch.linalg.vector_norm(features - features[m // 2], dim=1)
    min_dist[m // 2] = -1.0
    for i in range(1, k):
        nxt = torch.argmax(min_dist)
        chosen[i] = nxt
        min_dist = torch.minimum(min_dist, torch.linalg.vector_norm(features - features[nxt], dim=1))
        min_dist[chosen[:i + 1]] = -1.0
    return chosen.cpu()


# --------------------------------------------------------------------------------------------
# the query pools
# --------------------------------------------------------------------------------------------
class FifoPool:
    """RL-VLM-F's query pool: the ``size`` most recently stored images; pairs are two distinct
    entries drawn uniformly from it.

    ``top_pairs`` (beyond the paper, both pools; default 0): the ``top_pairs`` considered images
    that the current reward scores highest (by the buffer's stored rewards) are each put against
    a pool image drawn uniformly, on a random side: the first pairs of every round. A policy climbs to the
    reward's maximum; these pairs ask the labeller about exactly those frames, so that a maximum
    beside success (results/learning section 7) meets a label while it can still be corrected."""

    name = "fifo"

    def __init__(self, size: int, top_pairs: int = 0):
        if top_pairs < 0:
            raise ValueError(f"--top-pairs must be >= 0, got {top_pairs}")
        self.size, self.top_pairs = size, int(top_pairs)
        self.candidates = torch.zeros(0, dtype=torch.long)
        self.top = torch.zeros(0, dtype=torch.long)
        self.last_top = (0, np.zeros(0, bool))

    def build(self, buffer: ReplayBuffer, ensemble: RewardEnsemble | None = None) -> None:
        self.candidates = buffer.recent_indices(self.size).cpu()
        self.info = {"sampling": self.name, "pool": len(self.candidates)}
        self.find_top(buffer, self.candidates)

    def find_top(self, buffer: ReplayBuffer, slots: torch.Tensor) -> None:
        """The ``top_pairs`` of ``slots`` with the highest stored rewards."""
        if not self.top_pairs:
            return
        rewards = buffer.reward[slots.to(buffer.device)].float().cpu()
        k = min(self.top_pairs, len(slots))
        order = torch.topk(rewards, k).indices
        self.top = slots.cpu()[order]
        self.info.update({"top_pairs": self.top_pairs, "top_reward_min": round(float(rewards[order].min()), 4),
                          "top_reward_max": round(float(rewards[order].max()), 4)})

    def sample_pairs(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        m = len(self.candidates)
        if m < 2:
            raise RuntimeError("the query pool needs at least two images")
        a = rng.integers(0, m, size=n)
        b = (a + rng.integers(1, m, size=n)) % m  # never the same entry as a
        a, b = self.candidates[a].numpy(), self.candidates[b].numpy()
        t = min(self.top_pairs, n) if len(self.top) else 0
        if t:
            top = self.top[:t].numpy()
            other = self.candidates[rng.integers(0, m, size=t)].numpy()
            same = other == top     # a top image may be in the pool too: take the next pool image
            if same.any():
                nxt = {int(c): int(self.candidates[(i + 1) % m]) for i, c in enumerate(self.candidates.tolist())}
                other[same] = [nxt[int(x)] for x in other[same]]
            flip = rng.random(t) < 0.5   # the top image on either side, as a VLM may favour one
            a[:t], b[:t] = np.where(flip, other, top), np.where(flip, top, other)
        self.last_top = (t, flip if t else np.zeros(0, bool))   # for ChampionArchive: pairs [0, t), top on b
        return a, b


class RepresentativePool(FifoPool):
    """RAPID's query pool: of the ``candidates`` most recently stored images, the ``pool_size``
    most spread out, chosen by ``farthest_point_sample`` on their features (``pixels``: a
    ``feature_res`` x ``feature_res`` grayscale thumbnail, L2-normalised; ``encoder``: the
    current reward ensemble's concatenated conv features, 3 x 2048). Rebuilt before every
    labelling round; pairs are two distinct pool images drawn uniformly (as ``FifoPool``)."""

    name = "representative"

    def __init__(self, candidates: int = 5000, pool_size: int = 50, features: str = "pixels", res: int = 16,
                 batch: int = 512, top_pairs: int = 0):
        if features not in ("pixels", "encoder"):
            raise ValueError(f"unknown --sample-features {features!r} (pixels or encoder)")
        super().__init__(pool_size, top_pairs)
        self.n_candidates, self.features, self.res, self.batch = int(candidates), features, int(res), int(batch)

    def candidate_features(self, buffer: ReplayBuffer, slots: torch.Tensor, ensemble: RewardEnsemble | None):
        out = []
        for start in range(0, len(slots), self.batch):
            images = buffer.images[slots[start:start + self.batch]]
            if self.features == "pixels":
                out.append(pixel_features(images, self.res))
            else:
                if ensemble is None:
                    raise ValueError("--sample-features encoder needs the reward ensemble")
                out.append(ensemble.features(images).float())
        return torch.cat(out)

    def build(self, buffer: ReplayBuffer, ensemble: RewardEnsemble | None = None) -> None:
        t = time.time()
        slots = buffer.recent_indices(self.n_candidates)
        feats = self.candidate_features(buffer, slots, ensemble)
        picked = farthest_point_sample(feats, self.size)
        self.candidates = slots.cpu()[picked]
        self.info = {"sampling": self.name, "method": "farthest_point", "candidates": len(slots),
                     "pool": len(self.candidates), "features": self.features,
                     "feature_dim": int(feats.shape[1]), "build_s": round(time.time() - t, 3),
                     "slots": self.candidates.tolist()}
        self.find_top(buffer, slots)


class ChampionArchive:
    """Beyond the paper (``--champion-pairs N``): the labelled images that no label has ranked
    below another one yet, kept (with what the oracle reads of them) after they leave the replay
    buffer, so that the reward's maximum keeps being asked about against the best frames the
    labeller has seen.

    * in: the winner of a top pair (a top image that beat its pool image, or a pool image that
      beat a top image), unless it lost a pair before;
    * out: losing any later pair, or being the oldest entry of a full archive (``capacity``);
    * asked: in each round the first N top pairs (the N images the reward scores highest, the
      highest first) face the N entries the current reward scores *lowest*, in place of their
      pool images: where the labels and the reward disagree most. An entry that wins stays and
      is asked again; one that loses leaves.

    A policy that reached a success once and then drifted to a maximum beside it (results/learning
    section 10, Push Button seed 1: hovering over the cap scored above pressing it) then meets
    "that success beats your maximum" in every round until the reward ranks the success above.
    Images are keyed by their bytes (the same frame twice is one entry). The archive is a
    function of the stored rounds (labels/ and their answers): ``rebuild`` restores it on resume."""

    FIELDS = ("images", "progress", "success", "view")

    def __init__(self, pairs: int, capacity: int = 64):
        if pairs < 0 or capacity < 1:
            raise ValueError(f"--champion-pairs must be >= 0 (got {pairs}), capacity >= 1 (got {capacity})")
        self.pairs, self.capacity = int(pairs), int(capacity)
        self.entries: dict[bytes, dict] = {}      # insertion order: the oldest first
        self.defeated: set[bytes] = set()

    @staticmethod
    def key(image) -> bytes:
        return hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).digest()

    def challenge(self, pairs: dict, top: tuple[int, np.ndarray], score) -> int:
        """Put entries on the pool side of the first top pairs of ``pairs`` (in place), lowest
        ``score`` (a function of uint8 images returning rewards) first; returns how many."""
        t, top_is_b = top
        c = min(self.pairs, t, len(self.entries))
        if not c:
            return 0
        entries = list(self.entries.values())
        scores = np.asarray(score(np.stack([e["images"] for e in entries])), dtype=np.float64)
        for i, j in enumerate(np.argsort(scores, kind="stable")[:c]):
            side = "a" if top_is_b[i] else "b"              # the pool image's side
            for f in self.FIELDS:
                if f"{f}_{side}" in pairs:
                    pairs[f"{f}_{side}"][i] = entries[j][f]
            pairs["slots" if side == "a" else "slots_b"][i] = -1   # not a replay slot
        return c

    def update(self, pairs: dict, labels) -> dict:
        """Apply one finished round's answers (0: a preferred, 1: b, -1: none)."""
        t = int(pairs.get("top_count", 0))
        added = removed = 0
        for i, y in enumerate(np.asarray(labels).tolist()):
            if y not in (0, 1):
                continue
            win, lose = ("a", "b") if y == 0 else ("b", "a")
            lost, won = self.key(pairs[f"images_{lose}"][i]), self.key(pairs[f"images_{win}"][i])
            self.defeated.add(lost)
            removed += self.entries.pop(lost, None) is not None
            if i < t and won not in self.defeated and won not in self.entries:
                self.entries[won] = {f: np.array(pairs[f"{f}_{win}"][i]) for f in self.FIELDS if f"{f}_{win}" in pairs}
                added += 1
        while len(self.entries) > self.capacity:
            self.entries.pop(next(iter(self.entries)))
        return {"added": added, "removed": removed, "size": len(self.entries),
                "successes": int(sum(bool(e.get("success", False)) for e in self.entries.values()))}

    def rebuild(self, labels: "LabelStore", rounds: int) -> None:
        self.entries, self.defeated = {}, set()
        for r in range(rounds):
            answers = labels.answers.get(r, {})
            pairs = labels.load_round(r)
            self.update(pairs, [answers.get(i, -1) for i in range(len(pairs["images_a"]))])


def make_champions(args: argparse.Namespace) -> ChampionArchive | None:
    n = getattr(args, "champion_pairs", 0) or 0
    if not n:
        return None
    if n > args.top_pairs:
        raise SystemExit(f"--champion-pairs {n} needs --top-pairs >= {n}: champions face the reward's top images")
    return ChampionArchive(n)


SCALE_FRAMES = 4096  # --reward-scale unit: at most this many labelled images enter the scale


def check_explore_bonus(args: argparse.Namespace) -> float:
    beta = float(getattr(args, "explore_bonus", 0.0) or 0.0)
    if beta < 0:
        raise SystemExit(f"--explore-bonus must be >= 0, got {beta}")
    if beta and args.reward_centre != "anchors":
        raise SystemExit("--explore-bonus needs --reward-centre anchors: the members' spread is taken with each member "
                         "less its own mean on the centre frames (their free constants are not disagreement)")
    if beta and args.reward == "privileged":
        raise SystemExit("--explore-bonus needs --reward learned: the privileged progress has no ensemble to disagree")
    if getattr(args, "reward_scale", "none") != "none" and args.reward_centre != "anchors":
        raise SystemExit("--reward-scale unit needs --reward-centre anchors: the scale is taken after the centring")
    if getattr(args, "reward_clip", "none") != "none" and args.reward_centre != "anchors":
        raise SystemExit("--reward-clip labelled needs --reward-centre anchors: the range is taken after the centring")
    return beta


def make_pool(args: argparse.Namespace):
    if args.sampling == "representative":
        return RepresentativePool(args.candidates, args.pool_size, args.sample_features, args.feature_res,
                                  top_pairs=args.top_pairs)
    return FifoPool(args.query_pool, top_pairs=args.top_pairs)


# --------------------------------------------------------------------------------------------
# labelled pairs on disk
# --------------------------------------------------------------------------------------------
class LabelStore:
    """The labelled pairs of a run, on disk as they arrive.

    ``labels/round_NNNN.npz`` holds a round's images (and privileged progress/success) and is
    written *before* the labeller is asked; ``labels.jsonl`` gets one fsync'ed line per answered
    pair. A round whose npz exists is never sampled again: after a crash or resume its stored
    answers are reused and only unanswered pairs go to the labeller.
    """

    def __init__(self, run: common.RunDir, device: torch.device | str = "cpu"):
        self.run = run
        self.dir = run / "labels"
        self.dir.mkdir(exist_ok=True)
        self.answers: dict[int, dict[int, int]] = {}  # round -> pair -> label
        for rec in run.read_jsonl("labels.jsonl"):
            self.answers.setdefault(int(rec["round"]), {})[int(rec["pair"])] = int(rec["label"])
        # the answered pairs of the rounds in self._cached, on the device, for reward training
        self.device = torch.device(device)
        self._cached: list[int] = []
        self._a = self._b = None
        self._n = 0
        self._labels: list[np.ndarray] = []

    def round_path(self, r: int) -> pathlib.Path:
        return self.dir / f"round_{r:04d}.npz"

    def has_round(self, r: int) -> bool:
        return self.round_path(r).exists()

    def save_round(self, r: int, pairs: dict) -> None:
        common.atomic_savez(self.round_path(r), **pairs)

    def load_round(self, r: int) -> dict:
        with np.load(self.round_path(r)) as z:
            return {k: z[k] for k in z.files}

    def append_answers(self, r: int, pairs: dict, labels: np.ndarray, which: np.ndarray, env_steps: int) -> None:
        recs = []
        for i in which:
            recs.append({"round": r, "pair": int(i), "label": int(labels[i]), "env_steps": env_steps,
                         "progress_a": float(pairs["progress_a"][i]), "progress_b": float(pairs["progress_b"][i]),
                         "success_a": bool(pairs["success_a"][i]), "success_b": bool(pairs["success_b"][i]),
                         **{f"{k}_{side}": round(float(v[k][0]), 5) for side in "ab"
                            for v in [pair_view(pairs, side, [i])] if v is not None for k in v}})
            self.answers.setdefault(r, {})[int(i)] = int(labels[i])
        self.run.append_jsonl("labels.jsonl", recs)

    def dataset(self, rounds: range) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """All answered pairs of ``rounds`` (finished rounds): images_a, images_b as uint8 tensors
        on the store's device, and the labels (numpy; -1 included).

        The images live in one growing buffer per side on the device: a round's answered pairs
        are appended once, when a call first includes it (the trainer asks for range(k) with k
        growing), so a round costs its own 40 pairs of copying, not all the labels again. A call
        that is not an extension of the previous one rebuilds the buffer."""
        rounds = list(rounds)
        if rounds[:len(self._cached)] != self._cached:
            self._cached, self._n, self._labels = [], 0, []
        for r in rounds[len(self._cached):]:
            answers = self.answers.get(r, {})
            idx = np.array(sorted(answers), dtype=np.int64)
            if len(idx):
                d = self.load_round(r)
                self._append(d["images_a"][idx], d["images_b"][idx])
                self._labels.append(np.array([answers[i] for i in idx], np.int64))
            self._cached.append(r)
        if self._n == 0:
            empty = torch.zeros((0, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=torch.uint8, device=self.device)
            return empty, empty, np.zeros(0, np.int64)
        return self._a[:self._n], self._b[:self._n], np.concatenate(self._labels)

    def _append(self, images_a: np.ndarray, images_b: np.ndarray) -> None:
        k = len(images_a)
        if self._a is None or self._n + k > len(self._a):      # grow (doubling: amortised copies)
            cap = max(2 * (0 if self._a is None else len(self._a)), self._n + k, 256)
            grown = [torch.empty((cap, *images_a.shape[1:]), dtype=torch.uint8, device=self.device) for _ in range(2)]
            if self._a is not None:
                grown[0][:self._n], grown[1][:self._n] = self._a[:self._n], self._b[:self._n]
            self._a, self._b = grown
        self._a[self._n:self._n + k] = torch.as_tensor(images_a, device=self.device)
        self._b[self._n:self._n + k] = torch.as_tensor(images_b, device=self.device)
        self._n += k

    def count(self, rounds: range) -> tuple[int, int]:
        """(answered pairs, answered with a preference) over ``rounds``."""
        n = v = 0
        for r in rounds:
            ans = self.answers.get(r, {})
            n += len(ans)
            v += sum(1 for x in ans.values() if x >= 0)
        return n, v


# --------------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------------
class Trainer:
    def __init__(self, args: argparse.Namespace, speed: dict | None = None):
        """``speed``: SpeedConfig fields to set beyond ``--fast-numerics`` / ``--fast-schedule``
        (train/bench.py's ``--speed``, ``--sync-timers``, ``--profile-steps``)."""
        self.args = args
        self.device = common.resolve_device(args.device)
        self.backend = common.resolve_backend(args.backend, self.device)
        common.set_threads(args.threads)
        self.speed = SpeedConfig.for_device(self.device, args.fast_numerics, args.fast_schedule, **(speed or {}))
        fast.apply_process_settings(self.speed, self.device)
        self.rng = common.seed_everything(args.seed)
        self.resuming = args.resume is not None
        run_path = args.run_dir or common.default_run_dir(args.env, args.config, args.seed)
        self.run = common.RunDir(run_path)
        args.run_dir = str(self.run.path)
        if args.replay_capacity is None:
            args.replay_capacity = 500_000 if self.device.type == "cuda" else 100_000
        self.privileged = args.reward == "privileged"
        if not self.resuming:
            if (self.run / "checkpoint.pt").exists() or (self.run / "labels.jsonl").exists():
                raise SystemExit(f"{self.run.path} already holds a run: use --resume {self.run.path}")
            config = dict(vars(args), device_resolved=str(self.device), backend_resolved=self.backend,
                          reward_source="privileged progress" if self.privileged else f"learned from {args.labeler} preferences",
                          scene=scene_record(args), speed=self.speed.record(),
                          script="train/rapid.py",
                          pool=args.sampling, **common.code_version())
            key = os.environ.get(getattr(args, "api_key_env", "") or "", "")
            self.run.write_json("config.json", common.strip_secrets(config, (key,)))

        # envs: training envs render the next-state images; eval envs need no camera
        # stream priorities (CUDA): the loop's latency-bound chains first (see train())
        self.streams = fast.Streams(self.device, self.speed)
        scene = scene_from_args(args)
        self.env = make_vec_env(args.env, args.num_envs, render=True, image_size=IMAGE_SIZE,
                                backend=self.backend, device=self.device, stream_priority=self.streams.env_priority,
                                scene=scene)
        self.eval_env = make_vec_env(args.env, max(1, min(args.eval_envs, args.eval_episodes)),
                                     backend=self.backend, device=self.device, scene=scene)
        self.goal_phrase = getattr(self.env.unwrapped, "goal_phrase", args.env)
        obs_dim = self.env.single_observation_space.shape[0]
        act_dim = self.env.single_action_space.shape[0]
        self.act_dim = act_dim

        self.agent = SAC(obs_dim, act_dim, sac_config_from_args(args), self.device, speed=self.speed,
                         stream_priority=self.streams.high)
        self.ensemble = RewardEnsemble(3, IMAGE_SIZE, lr=args.reward_lr, device=self.device, output=args.reward_output,
                                       speed=self.speed)
        self.buffer = ReplayBuffer(args.replay_capacity, obs_dim, act_dim,
                                   image_shape=(IMAGE_SIZE, IMAGE_SIZE, 3), device=self.device)
        self.labels = LabelStore(self.run, self.device)
        # overlap_reward: new frames are scored by a copy of the model while it trains
        self.scorer = self.ensemble.inference_copy() if self.speed.overlap_reward else self.ensemble
        self.bonus = check_explore_bonus(args)    # beyond the paper: --explore-bonus
        self.reward_job = None        # overlap_reward: the reward update in flight
        self.labeler = labelers.make_labeler(args, self.goal_phrase, self.run.path)
        # the three seams of the RAPID components
        self.schedule = make_schedule(args)        # component 1
        self.stability = make_stability(args)      # component 3
        # --reward-centre anchors: the frames the reward is centred on (the anchors when stability is on)
        self.centre_images: torch.Tensor | None = None
        self.pool = make_pool(args)                # component 4
        self.champions = make_champions(args)      # beyond the paper: --champion-pairs

        # counters (all in the checkpoint)
        self.env_steps = 0
        self.rounds_done = 0          # label rounds finished (their labels are in the dataset)
        self.pairs_asked = 0          # pairs of finished rounds (counts towards --max-feedback)
        self.labeled_once = False     # first labelling done: SAC updates run
        self.frozen = False
        self.freeze_step = None
        self.next_query = args.seed_steps
        self.pending_transitions = 0  # stored transitions not yet passed to the schedule
        self.schedule_logged = 0      # scheduled iterations written to events.jsonl (the first few)
        self.next_eval = args.eval_every
        self.evals = 0
        self.last_eval_step = None
        self.wall_before = 0.0        # wall seconds of earlier processes of this run
        self.calls_before = 0         # labeller calls of earlier processes of this run
        self.vlm_calls_before = 0     # ... and the VLM API calls they made (or an oracle stands in for)
        self.timers = fast.Timers(("env", "render", "reward_infer", "store", "update", "label",
                                   "label_wait", "reward_train", "relabel", "eval", "checkpoint"), self.device,
                                  self.speed.sync_timers)
        self.clock = EpisodeClock(args.num_envs, self.env.unwrapped.max_episode_steps)
        self.last_done = None         # (terminated, truncated) of the latest step, for clock.check
        self.labelled_at = None       # (env_steps, wall_s) when the first labelling finished
        self.gpu_queue = fast.QueueDepth(self.device)
        self.stopped_reason = None
        self.exit_code = common.EXIT_COMPLETE   # non-zero once the run stops before its last step
        self.stops = None             # a common.StopRequests (main() installs SIGTERM / Ctrl-C)
        self.train_info: dict = {}
        self.in_flight = None         # async_labels: (job, future) of the round being labelled
        self.pending_eval = None      # overlap_eval: the evaluation being played alongside training
        self._label_thread = None
        self.profiler = fast.StepProfiler(self.speed.profile_steps, self.device, self.run)

    # -- accounting helpers
    def wall_s(self) -> float:
        return self.wall_before + time.time() - self.t0

    def labeler_calls(self) -> int:
        return self.calls_before + int(self.labeler.calls)

    def vlm_calls(self) -> int:
        """API calls a VLM made, or would have made for an oracle standing in for one (two per
        comparison under the two-stage prompt): the number to compare with the paper's."""
        return self.vlm_calls_before + int(self.labeler.vlm_calls)

    # -- checkpoints
    def save_checkpoint(self) -> None:
        self.join_reward()               # the checkpoint holds the model of every finished round
        t = time.time()
        save_buffer = self.buffer.stored_bytes() <= self.args.checkpoint_buffer_gb * 1e9
        if save_buffer:
            self.buffer.save(self.run / "replay.npz")
        state = {
            "sac": self.agent.state_dict(), "reward": self.ensemble.state_dict(),
            "schedule": self.schedule.state_dict(),
            "stability": None if self.stability is None else self.stability.state_dict(),
            "centre_images": (None if self.centre_images is None or self.stability is not None
                              else self.centre_images.cpu()),
            "counters": {k: getattr(self, k) for k in ("env_steps", "rounds_done", "pairs_asked", "labeled_once",
                                                        "frozen", "freeze_step", "next_query", "next_eval", "evals",
                                                        "last_eval_step", "pending_transitions", "schedule_logged")},
            "wall_s": self.wall_s(), "labeler_calls": self.labeler_calls(),
            "numpy_rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
            "buffer_saved": save_buffer, "buffer_total_added": self.buffer.total_added,
        }
        common.atomic_torch_save(state, self.run / "checkpoint.pt")
        self.run.write_json("checkpoint.json", {"env_steps": self.env_steps, "rounds_done": self.rounds_done,
                                                "pairs_asked": self.pairs_asked, "buffer_saved": save_buffer,
                                                "wall_s": round(self.wall_s(), 2)})
        self.timers.totals["checkpoint"] += time.time() - t

    def load_checkpoint(self) -> None:
        path = self.run / "checkpoint.pt"
        if not path.exists():
            raise SystemExit(f"--resume: no checkpoint.pt in {self.run.path} (the run stopped before "
                             f"its first evaluation); start it again")
        state = torch.load(path, map_location=self.device, weights_only=False)
        self.agent.load_state_dict(state["sac"])
        self.ensemble.load_state_dict(state["reward"])
        if self.scorer is not self.ensemble:
            self.scorer.copy_weights_from(self.ensemble)
        self.schedule.load_state_dict(state["schedule"])
        if self.stability is not None and state.get("stability") is not None:
            self.stability.load_state_dict(state["stability"], self.device)
        if self.args.reward_centre == "anchors":
            saved = state.get("centre_images")
            self.centre_images = (saved.to(self.device) if saved is not None
                                  else None if self.stability is None else self.stability.anchor_images)
        for k, v in state["counters"].items():
            setattr(self, k, v)
        if self.champions is not None:               # a function of the stored rounds
            self.champions.rebuild(self.labels, self.rounds_done)
        if self.frozen and self.speed.drop_images_after_freeze:
            drop_replay_images(self.buffer)        # the saved buffer has no images either
        self.wall_before = float(state["wall_s"])
        if self.labeled_once:
            self.labelled_at = (self.env_steps, self.wall_before)
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        if self.device.type == "cuda" and state.get("cuda_rng") is not None:
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)
        if state["buffer_saved"] and (self.run / "replay.npz").exists():
            self.buffer.load(self.run / "replay.npz")
        else:
            print(f"rapid.py: warning: resuming {self.run.path} with an empty replay buffer: the checkpoint "
                  f"did not keep it (it held more than --checkpoint-buffer-gb {self.args.checkpoint_buffer_gb:g} "
                  "GB); the policy, the reward model, the labels and the counters are restored, the "
                  "transitions are collected anew", file=sys.stderr)
        # labeller calls: everything earlier processes asked for, including rounds after the
        # checkpoint (their events are on disk even though the checkpoint predates them)
        events = self.run.read_jsonl("events.jsonl")
        rounds = [e for e in events if e.get("event") == "label_round"]
        self.calls_before = sum(int(e.get("new_calls", 0)) for e in rounds)
        self.vlm_calls_before = sum(int(e.get("new_vlm_calls", e.get("new_calls", 0))) for e in rounds)
        # drop evaluations after the checkpoint: they are measured again
        metrics = [m for m in self.run.read_jsonl("metrics.jsonl") if m["env_steps"] <= self.env_steps]
        self.run.rewrite_jsonl("metrics.jsonl", metrics)
        self.run.append_jsonl("events.jsonl", {"event": "resume", "env_steps": self.env_steps,
                                               "rounds_done": self.rounds_done, "buffer_restored": len(self.buffer),
                                               "labeler_calls_before": self.calls_before, "time": time.time()})

    # -- labelling
    def label_round(self) -> None:
        """One round, synchronously: pairs from the pool (or from disk), answers from disk or the
        labeller, then reward training on every label so far and relabelling of the buffer."""
        job = self.ask_round()
        self.finish_round(job, self.run_labeler(job))

    def ask_round(self) -> dict:
        """The first half of a round: its pairs, from disk (a round from before a crash or
        resume: reused) or drawn from the pool and written to disk *before* anyone is asked;
        which of them still need an answer."""
        a = self.args
        self.join_reward()               # the pool and the new round see the latest reward model
        r = self.rounds_done
        t = time.time()
        if self.labels.has_round(r):           # a round from before a crash/resume: reuse it
            pairs = self.labels.load_round(r)
            source = "stored"
        else:
            n = min(a.pairs_per_round, a.max_feedback - self.pairs_asked)
            self.pool.build(self.buffer, self.ensemble)
            self.run.append_jsonl("events.jsonl", {"event": "pool", "round": r, "env_steps": self.env_steps,
                                                   **self.pool.info})
            ia, ib = self.pool.sample_pairs(n, self.rng)
            ia_t, ib_t = torch.as_tensor(ia, device=self.device), torch.as_tensor(ib, device=self.device)
            pairs = {"images_a": self.buffer.images[ia_t].cpu().numpy(), "images_b": self.buffer.images[ib_t].cpu().numpy(),
                     "progress_a": self.buffer.progress[ia_t].cpu().numpy(), "progress_b": self.buffer.progress[ib_t].cpu().numpy(),
                     "success_a": self.buffer.success[ia_t].cpu().numpy(), "success_b": self.buffer.success[ib_t].cpu().numpy(),
                     "view_a": self.buffer.view[ia_t].cpu().numpy(), "view_b": self.buffer.view[ib_t].cpu().numpy(),
                     "slots": ia.astype(np.int64), "slots_b": ib.astype(np.int64), "env_steps": np.array(self.env_steps),
                     "top_count": np.array(self.pool.last_top[0])}
            if self.champions is not None:
                pairs["champion_pairs"] = np.array(self.champions.challenge(
                    pairs, self.pool.last_top, lambda im: self.ensemble.reward(torch.as_tensor(im, device=self.device)).float().cpu().numpy()))
            self.labels.save_round(r, pairs)
            source = "labeler"
        known = self.labels.answers.get(r, {})
        missing = np.array([i for i in range(len(pairs["images_a"])) if i not in known], dtype=np.int64)
        if len(missing) and source == "stored":
            source = "mixed" if len(known) else "labeler"   # images stored, (partly) never answered
        self.timers.totals["label"] += time.time() - t
        return {"round": r, "pairs": pairs, "missing": missing, "source": source, "asked_at": self.env_steps}

    def run_labeler(self, job: dict) -> dict:
        """The labeller's half: answers for the job's missing pairs. Touches nothing of the
        trainer, so it may run in a background thread (``--fast-schedule``: ``async_labels``)."""
        pairs, missing = job["pairs"], job["missing"]
        t, calls_before, vlm_before = time.time(), self.labeler.calls, self.labeler.vlm_calls
        got, done, reason = np.zeros(0, np.int64), np.zeros(0, bool), None
        if len(missing):
            try:
                got = self.labeler.label(pairs["images_a"][missing], pairs["images_b"][missing],
                                         pairs["progress_a"][missing], pairs["progress_b"][missing],
                                         pairs["success_a"][missing], pairs["success_b"][missing],
                                         *(pair_view(pairs, side, missing) for side in "ab"))
                done = np.ones(len(missing), bool)
            except labelers.LabelingStopped as stop:
                got, done, reason = stop.labels, stop.done, stop.reason
                if len(got) != len(missing) or len(done) != len(missing):   # nothing usable came back
                    got, done = np.full(len(missing), -1), np.zeros(len(missing), bool)
        return {"got": got, "done": done, "stopped": reason, "label_s": time.time() - t,
                "new_calls": self.labeler.calls - calls_before, "new_vlm_calls": self.labeler.vlm_calls - vlm_before}

    def start_round(self) -> None:
        """``async_labels`` (``--fast-schedule``): ask for a round in the background (its pairs
        are on disk first)."""
        from concurrent.futures import ThreadPoolExecutor

        if self._label_thread is None:
            self._label_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="labeler")
        job = dict(self.ask_round(), **{"async": True})
        self.in_flight = (job, self._label_thread.submit(self.run_labeler, job))

    def collect_round(self, wait: bool) -> None:
        """``async_labels`` (``--fast-schedule``): finish the round in flight once its answers
        are in (``wait``: block until they are; the time spent blocked is the ``label_wait``
        timer)."""
        if self.in_flight is None:
            return
        job, future = self.in_flight
        if not wait and not future.done():
            return
        with self.timers("label_wait"):
            answer = future.result()
        self.in_flight = None
        self.finish_round(job, answer)

    def finish_round(self, job: dict, answer: dict) -> None:
        """The second half of a round: the answers go to disk; once the round is complete, the
        reward model trains on every label so far, the buffer is relabelled and the stability
        check runs (round boundaries are where a freeze can happen)."""
        a = self.args
        r, pairs, missing = job["round"], job["pairs"], job["missing"]
        n = len(pairs["images_a"])
        if answer["stopped"] is not None:
            self.stop(answer["stopped"], common.EXIT_LABELER)
        if len(missing):
            full = np.full(n, -1, np.int64)
            full[missing] = answer["got"]
            self.labels.append_answers(r, pairs, full, missing[answer["done"]], self.env_steps)
        if not job.get("async"):
            self.timers.totals["label"] += answer["label_s"]
        answers = self.labels.answers.get(r, {})
        round_labels = np.array([answers[i] for i in sorted(answers)])
        complete = len(answers) == n
        self.run.append_jsonl("events.jsonl", {
            "event": "label_round", "round": r, "env_steps": self.env_steps, "asked_at_steps": job["asked_at"],
            "async": bool(job.get("async")), "pairs": n,
            "answered": len(answers), "source": job["source"], "new_calls": answer["new_calls"],
            "new_vlm_calls": answer["new_vlm_calls"], "complete": complete,
            "labels": {str(v): int(np.sum(round_labels == v)) for v in (0, 1, -1)},
            "label_s": round(answer["label_s"], 3), "wall_s": round(self.wall_s(), 2),
            "sac_updates": self.agent.num_updates})
        if not complete:   # the labeller stopped the run: resume asks for the rest of this round
            return
        if a.debug_kill_after_round is not None and r >= a.debug_kill_after_round:
            os.kill(os.getpid(), signal.SIGKILL)   # tests: a real kill -9 right after persisting

        self.rounds_done = r + 1
        self.pairs_asked += n
        if self.champions is not None:
            self.run.append_jsonl("events.jsonl", {"event": "champions", "round": r, "env_steps": self.env_steps,
                                                   "pairs": int(pairs.get("champion_pairs", 0)),
                                                   **self.champions.update(pairs, round_labels)})
        if self.speed.overlap_reward and self.labeled_once:
            self.prime_stability()
            self.start_reward_update(r)
            return
        # train on every label so far, then relabel the whole buffer (the first round's labels,
        # as in the paper's code, wait for the second round unless --train-first-round)
        t = time.time()
        if self.labeled_once or a.train_first_round:
            self.prime_stability()
            ia, ib, y = self.labels.dataset(range(self.rounds_done))
            train = self.ensemble.train_round(ia, ib, y, epochs=a.reward_epochs, batch_size=a.reward_batch,
                                              early_stop_acc=a.reward_early_stop, rng=self.rng)
            self.centre_reward(train)
        else:
            train = {"trained": False, "reason": "first round: its labels are trained on from the next round on"}
        train_s = time.time() - t
        t = time.time()
        batch = self.speed.relabel_batch
        relabelled = self.buffer.relabel(lambda im: self.ensemble.reward(im, batch, bonus=self.bonus), batch)
        common.synchronize(self.device)     # the relabel timer covers the GPU work
        relabel_s = time.time() - t
        self.timers.totals["reward_train"] += train_s
        self.timers.totals["relabel"] += relabel_s
        self.reward_updated(r, train, relabelled, train_s, relabel_s)

    def labelled_frames(self) -> torch.Tensor | None:
        """``--stability-frames anchors+labels``: every image labelled so far, the two of each pair
        side by side in label order (so each round's frames extend the previous ones)."""
        if self.args.stability_frames == "anchors":
            return None
        ia, ib, _ = self.labels.dataset(range(self.rounds_done))
        return torch.stack([ia, ib], 1).flatten(0, 1)

    def prime_stability(self) -> None:
        """``--stability-frames anchors+labels+round``: before a reward update, the frames new since
        the last check are scored by the model as it is (:meth:`StabilityMonitor.prime`)."""
        if self.args.stability_frames == "anchors+labels+round" and self.stability is not None and not self.frozen:
            self.stability.prime(self.ensemble, self.labelled_frames())

    def centre_reward(self, train: dict) -> None:
        """``--reward-centre anchors``, after a reward update and before its relabelling: shift the
        reward so that the centre frames (the stability anchors, else frames picked the same way
        at the first update) score 0 on average. Bradley-Terry fixes the reward only up to a
        constant, which drifts from round to round; under SAC a drift of the constant moves every
        Q target by drift / (1 - discount). The offset goes into ``train`` (the round's event)."""
        if self.args.reward_centre != "anchors":
            return
        if self.centre_images is None:
            if self.stability is not None:
                if self.stability.anchor_images is None:
                    self.stability.set_anchors(self.buffer)
                self.centre_images = self.stability.anchor_images
            else:
                self.centre_images = evenly_spaced(self.buffer, self.args.anchors)[1]
        self.ensemble.clip = None      # the range below is taken on the new weights' own output
        train["centre_offset"] = round(self.ensemble.centre_on(self.centre_images, self.speed.relabel_batch), 6)
        clip = getattr(self.args, "reward_clip", "none") == "labelled"
        if self.args.reward_scale == "unit" or clip:
            ia, ib, _ = self.labels.dataset(range(self.rounds_done))
            labelled = torch.cat([ia, ib])
            if len(labelled) > SCALE_FRAMES:     # bounded cost: evenly spaced over the labelled images
                labelled = labelled[torch.linspace(0, len(labelled) - 1, SCALE_FRAMES).long()]
            frames = torch.cat([self.centre_images, labelled.to(self.centre_images.device)])
            if self.args.reward_scale == "unit":
                train["reward_scale"] = round(self.ensemble.scale_on(frames, self.speed.relabel_batch), 6)
            if clip:
                train["reward_clip"] = [round(v, 6) for v in self.ensemble.clip_on(frames, self.speed.relabel_batch)]

    def reward_updated(self, r: int, train: dict, relabelled: int, train_s: float, relabel_s: float,
                       **extra) -> None:
        """A round's reward update is in the buffer: its event, then the stability check."""
        pairs_total, valid_total = self.labels.count(range(r + 1))
        self.run.append_jsonl("events.jsonl", {
            "event": "reward_update", "round": r, "env_steps": self.env_steps,
            "labels_total": pairs_total, "labels_valid_total": valid_total, "reward_train": train,
            "relabelled": relabelled, "train_s": round(train_s, 3), "relabel_s": round(relabel_s, 3),
            "buffer_reward": self.buffer.reward_summary(), **extra})   # its Pearson r with the privileged progress
        if self.stability is not None and not self.frozen:
            _, valid_round = self.labels.count(range(r, r + 1))
            if not train.get("trained", True) or valid_round == 0:
                self.stability.skip(self.buffer, "not trained on (first round)" if not train.get("trained", True)
                                    else "no valid label this round")
                self.run.append_jsonl("events.jsonl", {"event": "stability", "round": r, "env_steps": self.env_steps,
                                                       **self.stability.last})
                return
            freeze = self.stability.update(self.ensemble, self.buffer, self.labelled_frames())
            self.run.append_jsonl("events.jsonl", {"event": "stability", "round": r, "env_steps": self.env_steps,
                                                   **self.stability.last})
            if freeze:
                self.freeze()

    # -- overlap_reward: the reward update alongside training
    def start_reward_update(self, r: int) -> None:
        """Queue round ``r``'s reward training (every label so far) on the reward stream; the
        loop advances it (``advance_reward``) and the per-step scoring keeps the previous model."""
        a = self.args
        t = time.time()
        ia, ib, y = self.labels.dataset(range(self.rounds_done))
        job = self.ensemble.start_round(ia, ib, y, epochs=a.reward_epochs, batch_size=a.reward_batch,
                                        early_stop_acc=a.reward_early_stop, rng=self.rng, stream=self.streams.reward)
        self.reward_job = {"round": r, "train": job, "phase": "train", "t0": t, "started_at_steps": self.env_steps}
        self.timers.totals["reward_train"] += time.time() - t
        self.advance_reward()

    def advance_reward(self, wait: bool = False) -> None:
        """Move the reward update in flight on as far as it goes without waiting for the GPU
        (``wait``: to its end): training epoch by epoch, then the relabelling of the buffer as it
        is now (into a new tensor, on the reward stream), then, on the main stream, the new
        rewards into the buffer, the entries stored since scored again, the scoring copy
        refreshed, the event and the stability check."""
        job = self.reward_job
        if job is None:
            return
        a = self.args
        t = time.time()
        if job["phase"] == "train":
            done = job["train"].poll(wait)
            self.timers.totals["reward_train"] += time.time() - t
            if not done:
                return
            job.update(phase="relabel", train_s=time.time() - job["t0"], trained_at_steps=self.env_steps,
                       t1=time.time(), total_then=self.buffer.total_added, event=None)
            self.centre_reward(job["train"].stats)
            t = time.time()
            stream = self.streams.reward
            if stream is not None:
                stream.wait_stream(torch.cuda.current_stream(self.device))   # the images stored so far
            with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
                batch = self.speed.relabel_batch
                job["values"] = self.buffer.relabel_values(lambda im: self.ensemble.reward(im, batch, bonus=self.bonus),
                                                           batch)
                if stream is not None:
                    job["event"] = torch.cuda.Event()
                    job["event"].record()
            self.timers.totals["relabel"] += time.time() - t
            if not wait:
                return
            t = time.time()
        event = job["event"]
        if event is not None:
            if not wait and not event.query():
                self.timers.totals["relabel"] += time.time() - t
                return
            torch.cuda.current_stream(self.device).wait_event(event)
            job["values"].record_stream(torch.cuda.current_stream(self.device))
        rescored = self.buffer.apply_relabel(job["values"], job["total_then"],
                                             lambda im: self.ensemble.reward(im, self.speed.relabel_batch, bonus=self.bonus),
                                             self.speed.relabel_batch)
        self.scorer.copy_weights_from(self.ensemble)
        self.reward_job = None
        self.timers.totals["relabel"] += time.time() - t
        self.reward_updated(job["round"], job["train"].stats, len(job["values"]), job["train_s"],
                            time.time() - job["t1"],
                            overlap={"started_at_steps": job["started_at_steps"],
                                     "trained_at_steps": job["trained_at_steps"],
                                     "applied_at_steps": self.env_steps, "rescored": rescored})

    def join_reward(self) -> None:
        """Finish the reward update in flight (``overlap_reward``), waiting for the GPU."""
        if self.reward_job is not None:
            self.advance_reward(wait=True)

    def freeze(self) -> None:
        """Component 3 acts: no more queries, reward training or relabelling from now on."""
        self.frozen, self.freeze_step = True, self.env_steps
        freed = drop_replay_images(self.buffer) if self.speed.drop_images_after_freeze else 0
        self.run.append_jsonl("events.jsonl", {"event": "freeze", "env_steps": self.env_steps,
                                               "labels": self.pairs_asked, "labeler_calls": self.labeler_calls(),
                                               "vlm_calls": self.vlm_calls(),
                                               "image_bytes_freed": freed, "wall_s": round(self.wall_s(), 2)})

    def first_labelling(self) -> None:
        """The end of the seed phase: the first label round (none with ``--reward privileged``),
        the critic reset and the first SAC updates."""
        if not self.privileged:
            self.label_round()
        if self.stopped_reason is not None:
            return
        self.agent.reset_critic()
        if len(self.buffer) >= self.args.batch_size:
            with self.timers("update"):
                self.train_info = self.agent.update_from(self.buffer, self.args.first_updates)
        self.labeled_once = True
        self.labelled_at = (self.env_steps, self.wall_s())
        if not getattr(self.schedule, "counts_seed_transitions", False):
            self.pending_transitions = 0   # baseline: the seed phase earns no SAC updates
        self.run.append_jsonl("events.jsonl", {"event": "critic_reset", "env_steps": self.env_steps,
                                               "first_updates": self.args.first_updates})

    # -- evaluation
    def start_eval(self) -> dict:
        """An evaluation of the current policy (a frozen copy): what is known now goes in its
        metrics record; the episodes are played by ``finish_eval`` or, with ``overlap_eval``
        (``--fast-schedule``), one env step per loop iteration (``advance_eval``) alongside training."""
        a = self.args
        if self.last_done is not None:
            self.clock.check(*self.last_done)    # the host's episode count still matches the env
        with self.timers("eval"):
            ev = Evaluation(self.agent, self.eval_env, a.eval_episodes, seed=a.seed + 1_000_003 * (self.evals + 1),
                            own_stream=self.speed.overlap_eval)
        self.evals += 1
        self.last_eval_step = self.env_steps
        pairs_total, valid_total = self.labels.count(range(self.rounds_done))
        rec = {"env_steps": self.env_steps, "wall_s": round(self.wall_s(), 2),
               "labeler_calls": self.labeler_calls(), "vlm_calls": self.vlm_calls(),
               "labels": pairs_total, "labels_valid": valid_total,
               "label_rounds": self.rounds_done, "frozen": self.frozen, "sac_updates": self.agent.num_updates}
        sac_info = {k: v.detach().clone() if torch.is_tensor(v) else v for k, v in self.train_info.items()}
        # the rewards SAC was given since the last evaluation (the frozen model's too): a reward the
        # policy drives far above the labelled frames' range shows here first
        recent = self.buffer.reward[self.buffer.recent_indices(min(a.eval_every, len(self.buffer)))]
        reward_info = {} if not len(recent) else {"reward_recent_mean": recent.mean(), "reward_recent_max": recent.max()}
        return {"eval": ev, "record": rec, "sac_info": sac_info, "reward_info": reward_info}

    def advance_eval(self) -> dict | None:
        """One env step of the evaluation in flight; its record once it is done."""
        if self.pending_eval is None:
            return None
        with self.timers("eval"):
            done = self.pending_eval["eval"].advance()
        return self.finish_eval() if done else None

    def finish_eval(self) -> dict | None:
        """Play the evaluation in flight to its end, write its metrics record (its env_steps are
        those of the policy it evaluated) and checkpoint."""
        job, self.pending_eval = self.pending_eval, None
        if job is None:
            return None
        with self.timers("eval"):
            ev = job["eval"].run()
        sac_info = {k: round(float(v), 5) for k, v in job["sac_info"].items()}   # reads the device: here only
        reward_info = {k: round(float(v), 5) for k, v in job.get("reward_info", {}).items()}
        rec = dict(job["record"], **ev, **sac_info, **reward_info)
        step = rec["env_steps"]
        self.run.append_jsonl("metrics.jsonl", rec)
        self.logger.scalars(step, {f"eval/{k}": v for k, v in ev.items()})
        self.logger.scalars(step, {"labels/calls": rec["labeler_calls"], "labels/pairs": rec["labels"]})
        self.logger.scalars(step, {f"sac/{k}": v for k, v in sac_info.items()})
        self.save_checkpoint()
        return rec

    def evaluate(self) -> dict:
        """An evaluation now, to its end (after finishing one still in flight)."""
        self.finish_eval()
        self.pending_eval = self.start_eval()
        return self.finish_eval()

    # -- the loop
    def train(self) -> dict:
        """The loop (``_train``); with stream priorities (CUDA) on a high-priority CUDA stream of
        its own, ordered after and before the work of the stream current when it is called."""
        with self.streams.on_loop():
            return self._train()

    def _train(self) -> dict:
        a = self.args
        self.t0 = time.time()
        if self.resuming:
            self.load_checkpoint()
        else:
            self.run.append_jsonl("events.jsonl", {"event": "start", "time": time.time(), "env": a.env,
                                                   "num_envs": a.num_envs, "goal_phrase": self.goal_phrase})
        self.logger = common.ScalarLogger(self.run.path, enabled=a.tensorboard)
        bar = common.make_progress(a.total_steps, initial=self.env_steps, enabled=a.progress_bar)
        obs, _ = self.env.reset(seed=a.seed + 7919 * (1 + self.evals if self.resuming else 0))
        self.clock.reset()
        autoreset = self.clock.pending
        try:
            while self.env_steps < a.total_steps and self.stopped_reason is None:
                if self.stop_requested():
                    break
                self.profiler.at(self.env_steps)
                if self.labelled_at is not None:
                    self.gpu_queue.tick()     # the steady loop: is the GPU or the host the limit?
                obs, autoreset = self.step(obs, autoreset, bar)
                if self.env_steps >= self.next_query and len(self.buffer) >= 2:
                    self.join_reward()                         # its stability check may freeze
                    if not self.labeled_once:
                        self.first_labelling()
                    elif self.privileged:
                        pass                                   # the upper bound asks no one
                    elif self.speed.async_labels:
                        self.collect_round(wait=True)          # at most one round in flight
                        if not self.frozen and self.pairs_asked < a.max_feedback and self.stopped_reason is None:
                            self.start_round()
                    elif not self.frozen and self.pairs_asked < a.max_feedback:
                        self.label_round()
                    self.next_query = self.env_steps + a.query_every
                    if self.stopped_reason is not None:
                        break
                self.collect_round(wait=False)                 # answers in? train and relabel now
                self.advance_reward()                          # overlap_reward: the update in flight
                if self.stopped_reason is not None:
                    break
                rec = self.advance_eval()
                if self.env_steps >= self.next_eval:
                    self.next_eval += a.eval_every
                    if self.speed.overlap_eval:
                        rec = self.finish_eval() or rec         # at most one in flight
                        self.pending_eval = self.start_eval()
                    else:
                        rec = self.evaluate()
                if rec is not None:
                    bar.set_postfix(success=f"{rec['success']:.2f}", labels=rec["labels"], refresh=False)
            self.collect_round(wait=True)      # a round still in flight: its answers are paid for, keep them
            self.join_reward()                 # and its reward update
            self.finish_eval()                 # an evaluation still in flight: its record
            if self.stopped_reason is not None:
                self.save_checkpoint()         # resume continues from here
                self.run.append_jsonl("events.jsonl", {"event": "stopped", "reason": self.stopped_reason,
                                                       "env_steps": self.env_steps})
            elif self.last_eval_step != self.env_steps:
                self.evaluate()                # final evaluation
        finally:
            self.profiler.at(self.env_steps, end=True)
            if self._label_thread is not None:
                self._label_thread.shutdown(wait=True)
            bar.close()
            self.logger.close()
        summary = self.summary()
        self.run.write_json("summary.json", summary)
        self.run.append_jsonl("events.jsonl", {"event": "finish", "env_steps": self.env_steps,
                                               "complete": summary["complete"], "time": time.time()})
        self.labeler.close()
        self.env.close()
        self.eval_env.close()
        return summary

    def stop(self, reason: str, code: int) -> None:
        """End the run before its last step (the first reason stands): the loop saves a
        checkpoint, summary.json records the reason and main() exits with ``code``."""
        if self.stopped_reason is None:
            self.stopped_reason, self.exit_code = reason, code

    def stop_requested(self) -> bool:
        """--max-wall-s or a signal (SIGTERM, Ctrl-C): stop before the next step?"""
        a = self.args
        if self.stops is not None and self.stops.reason is not None:
            self.stop(self.stops.reason, self.stops.code)
        elif a.max_wall_s is not None and time.time() - self.t0 > a.max_wall_s:
            self.stop(f"--max-wall-s {a.max_wall_s} reached", common.EXIT_WALL_CLOCK)
        return self.stopped_reason is not None

    def step(self, obs, autoreset, bar):
        """One vector step: act, step, render, score and store, and the scheduled SAC updates
        (with ``overlap_updates`` queued before the step, on the buffer without its transitions,
        so that the GPU runs them alongside the step's physics, rendering and scoring).

        Nothing here reads a device array on the host: on the warp backend observations,
        actions, frames, rewards and the replay buffer stay on the GPU, which transitions to
        keep is counted on the host (``EpisodeClock``), and the updates only queue GPU work."""
        a = self.args
        keep = ~autoreset   # a step after a final step only resets that env: no transition
        n_new = int(keep.sum())
        with self.timers("env"):
            if self.env_steps < a.seed_steps and not self.labeled_once:
                action = random_actions(a.num_envs, self.act_dim, obs, self.rng)
            else:
                action = self.agent.act(obs)
        if self.speed.overlap_updates:
            self.pending_transitions += n_new
            self.sac_updates(self.agent.queue_updates, self.env_steps + n_new)
        with self.timers("env"):
            next_obs, _, term, trunc, info = self.env.step(action)
        with self.timers("render"):
            images = self.env.unwrapped.render_batch()
        if n_new:
            view = self.env.unwrapped.visible_state()    # for the oracle's "visible" rule
            view = (torch.stack if torch.is_tensor(view[VIEW_FIELDS[0]]) else np.stack)(
                [view[k] for k in VIEW_FIELDS], 1)
            o, act, no, te, im, prog, succ, view = take_rows(keep, obs, action, next_obs, term, images,
                                                            info["progress"], info["success"], view)
            with self.timers("reward_infer"):
                reward = (torch.as_tensor(prog, dtype=torch.float32, device=self.device) if self.privileged
                          else self.scorer.reward(im, self.speed.relabel_batch, bonus=self.bonus))
        with self.timers("update"):
            self.agent.join_updates()   # the buffer is written from here on
        if n_new:
            with self.timers("store"):
                self.buffer.add(o, act, reward, no, te, images=im, progress=prog, success=succ, view=view)
        self.last_done = (term, trunc)
        self.env_steps += n_new
        bar.update(n_new)
        if not self.speed.overlap_updates:
            self.pending_transitions += n_new
            self.sac_updates(self.agent.update_from, self.env_steps)
        return next_obs, self.clock.step(info)

    def sac_updates(self, run_updates, env_steps: int) -> None:
        """The SAC updates that the schedule grants the transitions counted so far (none before
        the first labelling), through ``run_updates(buffer, n)``; ``env_steps`` (with this step's
        transitions) goes in the first few iterations' events."""
        a = self.args
        if not (self.labeled_once and len(self.buffer) >= a.batch_size):
            return
        n_updates = self.schedule.updates_for(self.pending_transitions)
        if self.schedule_logged < SCHEDULE_EVENTS:
            self.schedule_logged += 1
            self.run.append_jsonl("events.jsonl", {
                "event": "sac_updates", "env_steps": env_steps, "transitions": self.pending_transitions,
                "updates": n_updates, "credit": round(float(self.schedule.credit), 6),
                "schedule": type(self.schedule).__name__})
        self.pending_transitions = 0
        with self.timers("update"):
            self.train_info = run_updates(self.buffer, n_updates)

    def rate_after_labelling(self) -> float | None:
        """Env steps per wall second from the end of the first labelling (seed phase, first
        reward training and the critic's first updates done) to now: the loop's steady speed."""
        if self.labelled_at is None:
            return None
        steps, wall = self.env_steps - self.labelled_at[0], self.wall_s() - self.labelled_at[1]
        return round(steps / wall, 1) if wall > 0 and steps > 0 else None

    def summary(self) -> dict:
        metrics = self.run.read_jsonl("metrics.jsonl")
        last = [m["success"] for m in metrics[-10:]]
        pairs_total, valid_total = self.labels.count(range(self.rounds_done))
        return {
            "env": self.args.env, "config": self.args.config, "seed": self.args.seed,
            "complete": self.env_steps >= self.args.total_steps and self.stopped_reason is None,
            "stopped_reason": self.stopped_reason, "exit_code": self.exit_code,
            "env_steps": self.env_steps, "wall_s": round(self.wall_s(), 2),
            "final_success": float(np.mean(last)) if last else None,
            "best_success": max((m["success"] for m in metrics), default=None),
            "labeler_calls": self.labeler_calls(), "vlm_calls": self.vlm_calls(),
            "labels": pairs_total, "labels_valid": valid_total,
            "label_rounds": self.rounds_done, "freeze_step": self.freeze_step,
            "sac_updates": self.agent.num_updates, "evaluations": len(metrics),
            "timers_s": self.timers.rounded(),
            "sync_timers": bool(self.speed.sync_timers),
            "backend": self.backend, "device": str(self.device),
            "env_steps_per_s_after_first_labelling": self.rate_after_labelling(),
            # CUDA: loop iterations the GPU was behind the host at (null on the CPU; see QueueDepth)
            "gpu_queue": self.gpu_queue.stats(),
            "labeler_stats": self.labeler.stats(),
        }


def main(argv=None, speed: dict | None = None) -> dict:
    """Run (or resume) one run and return its summary. As a script, the exit code is the
    summary's ``exit_code``: 0 only when the run reached its last step (README, "Exit codes").
    ``speed``: SpeedConfig fields to set (train/bench.py; see ``Trainer``)."""
    args = parse_args(argv)
    trainer = Trainer(args, speed)
    with common.StopRequests() as stops:
        trainer.stops = stops
        summary = trainer.train()
    print(json.dumps({k: summary[k] for k in ("env_steps", "wall_s", "final_success", "labeler_calls", "vlm_calls",
                                              "labels", "complete", "stopped_reason", "exit_code")}))
    return summary


if __name__ == "__main__":
    sys.exit(common.exit_status(main(), "rapid.py"))
