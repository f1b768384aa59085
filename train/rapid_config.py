"""train/rapid.py's configuration: its flags (``build_parser``; ``--help`` shows the common
ones, ``--help-all`` every one), the paper's ablation rows as presets (``PRESETS``, C1..C5 and
C3-two; ``apply_preset``) and how a resumed run's stored configuration meets the command line
(``parse_args``). Each component's flags and the paper's values: docs/rapid_components.md.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
import labelers  # noqa: E402
from components import STABILITY_FRAMES  # noqa: E402
from sac import SCENE_DEFAULTS, add_sac_args, add_scene_args  # noqa: E402


# --------------------------------------------------------------------------------------------
# flags
# --------------------------------------------------------------------------------------------
# Flags kept out of --help (``--help-all`` lists them): the paper's hyperparameters at its values,
# the labeller's transport and noise settings, and knobs of the components' internals.
ADVANCED = frozenset({
    "first_updates", "hidden", "depth", "actor_lr", "critic_lr", "alpha_lr", "init_temperature", "discount",
    "tau", "target_update_every", "grad_clip", "hide_arm", "success_bonus", "train_first_round", "query_pool", "reward_epochs",
    "reward_batch", "reward_lr", "reward_early_stop", "stability_rho", "stability_delta", "stability_patience",
    "stability_frames", "sample_features", "feature_res", "oracle_visible_dist", "oracle_equal", "oracle_mistake",
    "oracle_abstain",
    "oracle_beta", "oracle_skip", "oracle_latency", "vlm_timeout", "vlm_retries", "vlm_backoff", "vlm_max_wait",
    "vlm_breaker", "vlm_max_tokens", "vlm_label_tokens", "vlm_temperature", "vlm_price_prompt",
    "vlm_price_completion", "vlm_app_url", "vlm_app_name", "stage_transitions", "act_on_host", "freeze_guard_rounds",
    "reward_label_noise", "freeze_min_worth", "reward_pessimism"})


def label_noise(text: str) -> float | str:
    """``--reward-label-noise``: a flip probability in [0, 0.5), or 'auto' (resolved after parsing
    from the labeller: ``resolve_label_noise``) (an argparse type)."""
    if text == "auto":
        return text
    try:
        eps = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0.0 <= eps < 0.5:
        raise argparse.ArgumentTypeError(f"a flip probability in [0, 0.5) (at 0.5 a label says nothing), got {eps}")
    return eps


def stage_size(text: str) -> int:
    """``--stage-transitions``: an integer >= 1 (an argparse type)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, not {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (1: every step, no staging), not {n}")
    return n

def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The flags, in the order of Algorithm 1. ``--help`` shows the common ones, ``--help-all``
    also ``ADVANCED``; docs/rapid_components.md gives each component's flags with the paper's
    values."""
    p = argparse.ArgumentParser(prog="rapid.py", description=description or __doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("run")
    g.add_argument("--env", default="FrankaOpenDrawer-v0", help="task id (FrankaOpenDrawer-v0, FrankaOpenWindow-v0, "
                   "FrankaPushButton-v0, FrankaSoccer-v0, FrankaSweepInto-v0)")
    g.add_argument("--config", default=None, choices=list(PRESETS),
                   help="a row of the paper's ablation: sets the component flags (explicit flags win)")
    g.add_argument("--num-envs", type=int, default=1, help="parallel envs (env steps count all of them)")
    g.add_argument("--total-steps", type=int, default=1_000_000, help="env steps of the run (paper 1M)")
    g.add_argument("--seed", type=int, default=0, help="seed of envs, networks, sampling and labeller noise")
    g.add_argument("--device", default="auto", help="auto, cpu or cuda")
    g.add_argument("--backend", default="auto", choices=["auto", "mujoco", "warp"],
                   help="env physics: auto = MuJoCo Warp on a CUDA device (all on the GPU), else MuJoCo on the CPU")
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--run-dir", default=None, help="default runs/<env>-<config>-s<seed>-<time>")
    g.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    g.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=None,
                   help="tqdm bar (default: when stderr is a terminal)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=True,
                   help="TensorBoard scalars under <run-dir>/tb when tensorboard is installed")
    g.add_argument("--max-wall-s", type=float, default=None, help="stop cleanly after this many seconds (exit 3)")
    g.add_argument("--debug-kill-after-round", type=int, default=None, help=argparse.SUPPRESS)

    g = p.add_argument_group("rollout and SAC update budget (component 1)")
    g.add_argument("--seed-steps", type=int, default=10_000, help="random-action env steps first (paper 10k)")
    g.add_argument("--updates-per-step", type=float, default=1.0,
                   help="SAC updates per stored transition, the budget's alpha (paper 0.5 with --update-cap 50)")
    g.add_argument("--update-cap", type=int, default=0,
                   help="the budget's u_max: SAC updates per loop iteration at most (paper 50; 0 = no budget)")
    g.add_argument("--first-updates", type=int, default=100,
                   help="SAC updates right after the first labelling (after the critic reset)")
    g.add_argument("--replay-capacity", type=int, default=None,
                   help="transitions with images (default: the paper's 500k on CUDA, 100k on the CPU)")
    g.add_argument("--checkpoint-buffer-gb", type=float, default=2.0,
                   help="save the replay buffer with each checkpoint when it holds at most this many GB")
    add_sac_args(p)
    fast.add_speed_args(p)

    add_scene_args(p)

    g = p.add_argument_group("preferences and reward model")
    g.add_argument("--reward", choices=["learned", "privileged"], default="learned",
                   help="SAC's reward: learned from preferences, or the env's privileged progress (the upper bound)")
    g.add_argument("--success-bonus", type=float, default=0.0,
                   help="with --reward privileged: SAC's reward is progress + this x success (1 = the oracle's "
                        "utility, where a success counts as one more unit of progress); 0 = the progress alone")
    g.add_argument("--reward-output", choices=["tanh", "linear"], default="tanh",
                   help="the reward head: tanh-bounded (the paper's) or linear (unbounded; in the presets)")
    g.add_argument("--reward-centre", choices=["none", "anchors"], default="none",
                   help="beyond the paper, in the presets: shift the reward so that fixed seed-phase frames score 0")
    g.add_argument("--reward-scale", choices=["none", "unit"], default="none",
                   help="beyond the paper, in the presets: scale the centred reward to unit std on fixed and labelled frames")
    g.add_argument("--reward-clip", choices=["none", "labelled"], default="none",
                   help="beyond the paper: clamp the centred reward to its range on fixed and labelled frames")
    g.add_argument("--train-first-round", action=argparse.BooleanOptionalAction, default=False,
                   help="train on the first round's labels at once (the paper's code waits for the second round)")
    g.add_argument("--query-every", type=int, default=4000, help="env steps between label rounds (paper 4000)")
    g.add_argument("--pairs-per-round", type=int, default=40, help="pairs labelled per round (paper 40)")
    g.add_argument("--max-feedback", type=int, default=20_000, help="stop querying after this many pairs")
    g.add_argument("--async-labels", action=argparse.BooleanOptionalAction, default=None,
                   help="label each round in the background while rollout and SAC go on (the first round "
                        "waits; default: on with --fast-schedule, else off)")
    g.add_argument("--stage-transitions", type=stage_size, default=None, metavar="N",
                   help="score and store the new transitions N at a time (one batch of frames, one write) "
                        "instead of every step; for one-env runs (C1, C2); default 1 (every step, as the paper)")
    g.add_argument("--act-on-host", action=argparse.BooleanOptionalAction, default=None,
                   help="CPU backend: act on the host with the actor's weights of two steps' updates ago, so that "
                        "acting never waits for the GPU's updates (beyond the paper; for one-env runs, C1 and C2)")
    g.add_argument("--query-pool", type=int, default=4000,
                   help="FIFO pool: the most recent stored images that query pairs are drawn from")
    g.add_argument("--reward-epochs", type=int, default=5, help="max passes over all labels per round")
    g.add_argument("--reward-batch", type=int, default=64, help="pairs per reward-model minibatch")
    g.add_argument("--reward-lr", type=float, default=3e-4, help="reward-model Adam learning rate")
    g.add_argument("--reward-early-stop", type=float, default=0.97, help="stop a round above this train accuracy")
    g.add_argument("--reward-label-noise", type=label_noise, default=0.0, metavar="EPS",
                   help="train the reward model with a loss that allows for a labeller flipping each answer at "
                        "random with probability EPS (forward correction), e.g. 1 - its accuracy on the offline "
                        "benchmark; 'auto': the oracle's own flip rate (--oracle-like, --oracle-mistake), or 1 - the "
                        "published accuracy of --vlm-model for --prompt; 0 (default): the paper's plain Bradley-Terry loss")

    g.add_argument("--reward-pessimism", type=float, default=0.0, metavar="K",
                   help="beyond the paper: SAC's reward is the members' mean less K times their disagreement "
                        "(their std, each member centred on the anchors), so that frames unlike the labelled ones, "
                        "where the members part, pay less; needs --reward-centre anchors (in the presets); "
                        "0 (default): the paper's mean")

    g = p.add_argument_group("stability stopping (component 3)")
    g.add_argument("--stability", action=argparse.BooleanOptionalAction, default=False,
                   help="freeze the reward model (no more queries) once its predictions on fixed anchors are stable")
    g.add_argument("--anchors", type=int, default=512, help="anchor images, spread evenly over the replay buffer (paper 512)")
    g.add_argument("--stability-rho", type=float, default=0.99, help="a check is stable when Pearson rho >= this (paper 0.99)")
    g.add_argument("--stability-delta", type=float, default=0.025,
                   help="... and the mean absolute change of the anchor rewards <= this (paper 0.025; linear head: "
                        "in half-ranges of the previous rewards)")
    g.add_argument("--stability-patience", type=int, default=2, help="freeze after this many stable checks in a row (paper 2)")
    g.add_argument("--stability-frames", choices=list(STABILITY_FRAMES), default="anchors",
                   help="what the check scores: the anchors (the paper's), also every labelled image (in the presets), "
                        "also each round's new frames before the update")

    g.add_argument("--freeze-guard", type=float, default=None, metavar="A",
                   help="beyond the paper: freeze only when the reward also agrees with the labeller on the last "
                        "rounds' new labels (before training on them) at least this often, pooled (e.g. 0.55; "
                        "chance 0.5; default: off, the paper's rule)")
    g.add_argument("--freeze-guard-rounds", type=int, default=5, metavar="N",
                   help="--freeze-guard: the label rounds pooled (default 5: 200 pairs at 40 a round)")
    g.add_argument("--freeze-min-worth", type=float, default=None, metavar="N",
                   help="beyond the paper: freeze only once the answered labels carry what N noiseless ones do, "
                        "each worth (1 - 2 eps)^2 of one, eps the labeller's flip rate (the oracle's own, or 1 - the "
                        "published accuracy of --vlm-model, else --reward-label-noise's); e.g. 350 (at eps 0.349: 3,838 "
                        "labels, ~130 rounds); default: off")

    g = p.add_argument_group("query sampling (component 4)")
    g.add_argument("--sampling", choices=["fifo", "representative"], default="fifo",
                   help="pairs from the most recent images (RL-VLM-F) or from a farthest-point pool (RAPID)")
    g.add_argument("--candidates", type=int, default=5000, help="representative: the most recent images considered (paper 5000)")
    g.add_argument("--pool-size", type=int, default=50, help="representative: images kept in the pool (paper 50)")
    g.add_argument("--sample-features", choices=["pixels", "encoder"], default="pixels",
                   help="representative: grayscale pixels or the reward ensemble's conv features")
    g.add_argument("--feature-res", type=int, default=16, help="representative, pixels: side of the grayscale thumbnail (paper 16)")
    g.add_argument("--pair-scope", choices=["any", "episode"], default="any",
                   help="any two pool images (paper), or a pool image and another frame of its episode (same placement)")

    g = p.add_argument_group("evaluation")
    g.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations (paper 10k)")
    g.add_argument("--eval-episodes", type=int, default=10, help="deterministic episodes per evaluation")
    g.add_argument("--eval-envs", type=int, default=10, help="parallel eval envs (at most --eval-episodes)")
    labelers.add_labeler_args(p)
    common.hide_advanced(p, ADVANCED, "the paper's hyperparameters, labeller transport and noise, component internals")
    return p


def parse_args(argv=None, parser: argparse.ArgumentParser | None = None) -> argparse.Namespace:
    """Flags with the preset applied, or on ``--resume DIR`` the stored config.json (already
    resolved) with explicitly given flags on top."""
    parser = parser or build_parser()
    args = parser.parse_args(argv)
    if args.resume is None:
        return _check_guard(parser, apply_preset(args, _explicit_flags(parser, argv)))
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
    return _check_guard(parser, argparse.Namespace(**merged))


def resolve_label_noise(args: argparse.Namespace) -> float:
    """``--reward-label-noise auto``: the flip rate of the labeller ``args`` ask for. The oracle: its
    own (``labelers.oracle_mistake``: the ``--oracle-like`` preset's or ``--oracle-mistake``; 0 for
    the noiseless one), among its answered labels (``labelers.answered_flip_rate``: less where
    ``--oracle-abstain`` turns some mistakes into -1). A VLM: 1 - the published accuracy of ``--vlm-model`` for ``--prompt``
    (``labelers.ORACLE_LIKE``; the accuracy counts a -1 as wrong and -1s are not trained on, so the
    rate among its answered labels may be lower). ValueError for a VLM without a published accuracy."""
    if args.labeler == "oracle":     # -1 answers are not trained on: the rate among the answered
        return round(labelers.answered_flip_rate(labelers.oracle_mistake(args), labelers.oracle_abstain(args)), 6)
    for preset in labelers.ORACLE_LIKE.values():
        if preset["model"] == args.vlm_model:
            return round(1.0 - float(preset["accuracy"][args.prompt]), 6)
    known = ", ".join(sorted(p["model"] for p in labelers.ORACLE_LIKE.values()))
    raise ValueError(f"--reward-label-noise auto: no published accuracy for --vlm-model {args.vlm_model} (known: "
                     f"{known}); give the rate, 1 - its accuracy from `python train/vlm_benchmark.py run`")


def _check_guard(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    """``--freeze-guard`` needs the stability check it guards, an agreement in (0, 1] and >= 1 round;
    ``--reward-label-noise auto`` is resolved to the labeller's rate (``resolve_label_noise``);
    ``--freeze-min-worth`` needs the stability check too, and gets the labeller's flip rate
    (``freeze_flip_rate``, recorded in config.json); ``--reward-pessimism`` needs the learned reward
    centred on the anchors."""
    if getattr(args, "reward_label_noise", 0.0) == "auto":
        try:
            args.reward_label_noise = resolve_label_noise(args)
        except ValueError as e:
            parser.error(str(e))
    worth = getattr(args, "freeze_min_worth", None)
    args.freeze_flip_rate = None
    if worth is not None:
        if not args.stability:
            parser.error("--freeze-min-worth guards the stability check's freeze: it needs --stability (C4, C5)")
        if not worth > 0:
            parser.error(f"--freeze-min-worth is a count of noiseless labels > 0, got {worth}")
        try:
            args.freeze_flip_rate = resolve_label_noise(args)
        except ValueError:
            if not getattr(args, "reward_label_noise", 0.0):
                parser.error(f"--freeze-min-worth needs the labeller's flip rate: --vlm-model {args.vlm_model} has no "
                             "published accuracy; give it as --reward-label-noise EPS (1 - its accuracy from "
                             "`python train/vlm_benchmark.py run`)")
            args.freeze_flip_rate = float(args.reward_label_noise)
    k = getattr(args, "reward_pessimism", 0.0)
    if k:
        if not (k > 0 and math.isfinite(k)):
            parser.error(f"--reward-pessimism is a number of standard deviations >= 0, got {k}")
        if getattr(args, "reward_centre", "none") != "anchors":
            parser.error("--reward-pessimism needs --reward-centre anchors (the presets' setting): the members' "
                         "disagreement is read with each member centred on the anchors")
        if getattr(args, "reward", "learned") != "learned":
            parser.error("--reward-pessimism acts on the learned reward; --reward privileged has none")
    guard = getattr(args, "freeze_guard", None)
    if guard is not None:
        if not args.stability:
            parser.error("--freeze-guard guards the stability check's freeze: it needs --stability (C4, C5)")
        if not 0.0 < guard <= 1.0:
            parser.error(f"--freeze-guard is an agreement in (0, 1], got {guard}")
        if args.freeze_guard_rounds < 1:
            parser.error(f"--freeze-guard-rounds must be >= 1, got {args.freeze_guard_rounds}")
    return args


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
# With the robot hidden a small marker is drawn at the gripper (gripper_marker: on the CPU
# backend Sweep Into's robot-free labels were all ties by round 4 and with the marker 498 of 520
# carried a preference, section 22), the critics get LayerNorm and SAC's reward is clipped to
# its labelled range (critic_norm="layer", reward_clip="labelled": Sweep Into seed 0's critic
# diverged on the GPU, section 20; with all three Open Drawer held 0.8-1.0 from 50k on two cores
# and Push Button and Open Window reached 1.0 by 30-50k, sections 25-27).
_SCENE = dict(hide_robot=True, randomize_objects=False, home_noise=0.1, home_pose="near", reward_output="linear",
              reward_centre="anchors", reward_scale="unit", gripper_marker=True, critic_norm="layer",
              reward_clip="labelled")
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


def preset_scene(config: str = "C5") -> dict:
    """The scene options of preset ``config`` (what its camera and labeller see: every preset has
    the same), as the env's keyword arguments (train/sac.py ``SCENE_DEFAULTS``' keys)."""
    return {k: v for k, v in PRESETS[config].items() if k in SCENE_DEFAULTS}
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
