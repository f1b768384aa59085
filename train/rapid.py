"""The training loop (the paper's Algorithm 1): SAC on a reward learned from image preferences,
with every RAPID component behind a flag and the paper's ablation rows as presets.

    python train/rapid.py --env FrankaOpenDrawer-v0                    # RL-VLM-F baseline, oracle
    python train/rapid.py --env FrankaOpenDrawer-v0 --config C5        # full RAPID (paper's C5)
    python train/rapid.py --env FrankaOpenDrawer-v0 --labeler vlm      # preferences from a VLM
    python train/rapid.py --resume runs/<dir>                          # continue a stopped run

Reading order:

  this file              the loop: ``Trainer`` (``_train`` is Algorithm 1; its steps are the
                         methods below it, in the order they run) and ``main``
  train/rapid_config.py  the flags (``--help`` the common ones, ``--help-all`` every one) and the
                         presets, the paper's ablation rows (``PRESETS`` C1..C5 and C3-two)
  train/components.py    the RAPID components: 1 ``UpdateBudget``, 3 ``StabilityMonitor``,
                         4 ``RepresentativePool`` (farthest-point sampling; ``FifoPool`` is the
                         baseline's), and ``LabelStore`` (every labelled pair on disk, crash-safe);
                         component 2, the single-request prompt, is the labeller's ``--prompt one``
                         (train/labelers.py)
  train/sac.py           SAC, the vector env and the evaluation; train/reward_model.py the ensemble
  train/fast.py          every speed switch (``SpeedConfig``), wrapped around pure functions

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

The run directory (config.json, metrics.jsonl, events.jsonl, labels.jsonl, labels/, checkpoints,
summary.json: what analysis/ reads) and ``--resume DIR`` are described in docs/runs.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pathlib
import signal
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
import labelers  # noqa: E402
from components import (IMAGE_SIZE, SCALE_FRAMES, LabelStore, check_reward_options,  # noqa: E402
                        drop_replay_images, evenly_spaced, make_freeze_guard, make_information_guard, make_pool, make_schedule,
                        make_stability, pair_view, privileged_source)
from replay import VIEW_FIELDS, ReplayBuffer, TransitionStage  # noqa: E402
from fast import SpeedConfig  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
import rapid_config  # noqa: E402
from sac import (SAC, EpisodeClock, Evaluation,  # noqa: E402
                 make_vec_env, rollout_step, sac_config_from_args, scene_from_args, scene_record,
                 take_rows)

SCHEDULE_EVENTS = 5   # the first scheduled SAC iterations each get a line in events.jsonl
TD_SAMPLE = 4096      # replay transitions an evaluation's td_profile reads (SAC's TD error, where it lies)


def build_parser() -> argparse.ArgumentParser:
    """rapid.py's flags (train/rapid_config.py), with this file's docstring as ``--help``'s text."""
    return rapid_config.build_parser(__doc__)


def parse_args(argv=None) -> argparse.Namespace:
    """The flags with the preset applied, or a resumed run's configuration (``rapid_config.parse_args``)."""
    return rapid_config.parse_args(argv, build_parser())


def speed_config(args: argparse.Namespace, device: torch.device, speed: dict | None = None) -> SpeedConfig:
    """The run's speed switches: the device's defaults, ``--fast-numerics`` / ``--fast-schedule``,
    the flags that set one field (``--async-labels``, ``--stage-transitions``, ``--act-on-host``),
    then ``speed``."""
    speed = dict(speed or {})
    if getattr(args, "async_labels", None) is not None:     # --async-labels / --no-async-labels
        speed.setdefault("async_labels", bool(args.async_labels))
    if getattr(args, "stage_transitions", None) is not None:
        speed.setdefault("stage_transitions", int(args.stage_transitions))
    if getattr(args, "act_on_host", None) is not None:
        speed.setdefault("act_on_host", bool(args.act_on_host))
    return SpeedConfig.for_device(device, args.fast_numerics, args.fast_schedule, **speed)


# --------------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------------
# pairs whose two sides' env progress differ by less than this are near ties: left out of the
# progress-order agreement of ``new_labels`` (the labels table's threshold, analysis/rundata.NEAR_TIE)
PROGRESS_TIE = 0.02


class Trainer:
    def __init__(self, args: argparse.Namespace, speed: dict | None = None, env=None, group: dict | None = None):
        """``speed``: SpeedConfig fields to set beyond ``--fast-numerics`` / ``--fast-schedule``
        (train/bench.py's ``--speed``, ``--sync-timers``, ``--profile-steps``). ``env``: the
        training envs to use instead of building them (train/group.py: a member's slice of a
        shared batch; ``--num-envs`` of them), with ``group`` (size, index, members) recorded in
        config.json and summary.json."""
        self.args = args
        self.group = group
        self.device = common.resolve_device(args.device)
        self.backend = common.resolve_backend(args.backend, self.device)
        common.set_threads(args.threads)
        self.speed = speed_config(args, self.device, speed)
        if self.speed.act_on_host and self.backend != "mujoco":
            raise SystemExit("--act-on-host acts on host observations: it needs --backend mujoco (the warp "
                             "backend's observations stay on the GPU, where acting needs no copy)")
        fast.apply_process_settings(self.speed, self.device)
        self.rng = common.seed_everything(args.seed)
        self.resuming = args.resume is not None
        run_path = args.run_dir or common.default_run_dir(args.env, args.config, args.seed)
        self.run = common.RunDir(run_path)
        args.run_dir = str(self.run.path)
        if args.replay_capacity is None:
            args.replay_capacity = 500_000 if self.device.type == "cuda" else 100_000
        self.privileged = args.reward == "privileged"
        check_reward_options(args)
        if not self.resuming:
            if (self.run / "checkpoint.pt").exists() or (self.run / "labels.jsonl").exists():
                raise SystemExit(f"{self.run.path} already holds a run: use --resume {self.run.path}")
            config = dict(vars(args), device_resolved=str(self.device), device_name=common.device_name(self.device),
                          backend_resolved=self.backend,
                          reward_source=(privileged_source(args.success_bonus) if self.privileged
                                         else f"learned from {args.labeler} preferences"),
                          scene=scene_record(args), speed=self.speed.record(),
                          script="train/rapid.py",
                          pool=args.sampling, **({"group": group} if group else {}), **common.code_version())
            key = os.environ.get(getattr(args, "api_key_env", "") or "", "")
            self.run.write_json("config.json", common.strip_secrets(config, (key,)))

        # envs: training envs render the next-state images; eval envs need no camera; with
        # --reward privileged no frame is ever scored, labelled or relabelled: no camera, no images
        # stream priorities (CUDA): the loop's latency-bound chains first (see train())
        self.streams = fast.Streams(self.device, self.speed)
        scene = scene_from_args(args)
        self.uses_images = not self.privileged
        if env is not None:
            if env.num_envs != args.num_envs:
                raise ValueError(f"the given env has {env.num_envs} envs, --num-envs says {args.num_envs}")
            self.env = env
        else:
            self.env = make_vec_env(args.env, args.num_envs, render=self.uses_images, image_size=IMAGE_SIZE,
                                    backend=self.backend, device=self.device,
                                    stream_priority=self.streams.env_priority, scene=scene)
        self.eval_env = make_vec_env(args.env, max(1, min(args.eval_envs, args.eval_episodes)),
                                     backend=self.backend, device=self.device, scene=scene)
        self.goal_phrase = getattr(self.env.unwrapped, "goal_phrase", args.env)
        obs_dim = self.env.single_observation_space.shape[0]
        act_dim = self.env.single_action_space.shape[0]

        self.agent = SAC(obs_dim, act_dim, sac_config_from_args(args), self.device, speed=self.speed,
                         stream_priority=self.streams.high)
        self.ensemble = RewardEnsemble(3, IMAGE_SIZE, lr=args.reward_lr, device=self.device, output=args.reward_output,
                                       speed=self.speed, label_noise=args.reward_label_noise,
                                       pessimism=args.reward_pessimism)
        self.buffer = ReplayBuffer(args.replay_capacity, obs_dim, act_dim,
                                   image_shape=(IMAGE_SIZE, IMAGE_SIZE, 3) if self.uses_images else None,
                                   device=self.device)
        # stage_transitions: new transitions scored and stored that many at a time
        self.stage = TransitionStage(self.speed.stage_transitions) if self.speed.stage_transitions > 1 else None
        self.labels = LabelStore(self.run, self.device)
        # overlap_reward: new frames are scored by a copy of the model while it trains
        self.scorer = self.ensemble.inference_copy() if self.speed.overlap_reward else self.ensemble
        self.reward_job = None        # overlap_reward: the reward update in flight
        self.labeler = labelers.make_labeler(args, self.goal_phrase, self.run.path)
        # the three seams of the RAPID components
        self.schedule = make_schedule(args)        # component 1
        self.stability = make_stability(args)      # component 3
        self.freeze_guard = make_freeze_guard(args)   # beyond the paper: --freeze-guard (None: off)
        self.info_guard = make_information_guard(args)   # beyond the paper: --freeze-min-worth (None: off)
        # --reward-centre anchors: the frames the reward is centred on (the anchors when stability is on)
        self.centre_images: torch.Tensor | None = None
        self.pool = make_pool(args)                # component 4

        # counters (all in the checkpoint)
        self.env_steps = 0
        self.rounds_done = 0          # label rounds finished (their labels are in the dataset)
        self.pairs_asked = 0          # pairs of finished rounds (counts towards --max-feedback)
        self.labeled_once = False     # first labelling done: SAC updates run
        # draws the diagnostic replay samples of the evaluations (``td_profile``): the training's
        # random streams stay as they would be without them
        self.diag_gen = torch.Generator(device=self.device).manual_seed(args.seed + 7_919)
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
        self.card_share = None         # common.CardShare, sampling from begin() to end()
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
        self.flush_stage()               # and the buffer every transition so far
        t = time.time()
        save_buffer = self.buffer.stored_bytes() <= self.args.checkpoint_buffer_gb * 1e9
        if save_buffer:
            self.buffer.save(self.run / "replay.npz")
        state = {
            "sac": self.agent.state_dict(), "reward": self.ensemble.state_dict(),
            "schedule": self.schedule.state_dict(),
            "stability": None if self.stability is None else self.stability.state_dict(),
            "freeze_guard": None if self.freeze_guard is None else self.freeze_guard.state_dict(),
            "info_guard": None if self.info_guard is None else self.info_guard.state_dict(),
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
        if self.freeze_guard is not None and state.get("freeze_guard") is not None:
            self.freeze_guard.load_state_dict(state["freeze_guard"])
        if self.info_guard is not None and state.get("info_guard") is not None:
            self.info_guard.load_state_dict(state["info_guard"])
        if self.args.reward_centre == "anchors":
            saved = state.get("centre_images")
            self.centre_images = (saved.to(self.device) if saved is not None
                                  else None if self.stability is None else self.stability.anchor_images)
        for k, v in state["counters"].items():
            setattr(self, k, v)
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
                                               "labeler_calls_before": self.calls_before, "time": time.time(),
                                               **({"group": self.group} if self.group else {})})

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
            ia, ib = self.pool.sample_pairs(n, self.rng)
            self.run.append_jsonl("events.jsonl", {"event": "pool", "round": r, "env_steps": self.env_steps,
                                                   **self.pool.info})
            ia_t, ib_t = torch.as_tensor(ia, device=self.device), torch.as_tensor(ib, device=self.device)
            pairs = {"images_a": self.buffer.images[ia_t].cpu().numpy(), "images_b": self.buffer.images[ib_t].cpu().numpy(),
                     "progress_a": self.buffer.progress[ia_t].cpu().numpy(), "progress_b": self.buffer.progress[ib_t].cpu().numpy(),
                     "success_a": self.buffer.success[ia_t].cpu().numpy(), "success_b": self.buffer.success[ib_t].cpu().numpy(),
                     "view_a": self.buffer.view[ia_t].cpu().numpy(), "view_b": self.buffer.view[ib_t].cpu().numpy(),
                     "slots": ia.astype(np.int64), "slots_b": ib.astype(np.int64), "env_steps": np.array(self.env_steps)}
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
        self.start_reward_update(r)
        if not (self.speed.overlap_reward and self.labeled_once):
            self.join_reward()   # synchronous: the update waited on (the first round's always is)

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
        if self.freeze_guard is not None and not self.frozen:
            self.freeze_guard.observe(r, extra.get("new_labels"))
        if self.stability is not None and not self.frozen:
            _, valid_round = self.labels.count(range(r, r + 1))
            if not train.get("trained", True) or valid_round == 0:
                self.stability.skip(self.buffer, "not trained on (first round)" if not train.get("trained", True)
                                    else "no valid label this round")
                self.run.append_jsonl("events.jsonl", {"event": "stability", "round": r, "env_steps": self.env_steps,
                                                       **self.stability.last})
                return
            freeze = self.stability.update(self.ensemble, self.buffer, self.labelled_frames())
            guard = {}
            if freeze and self.freeze_guard is not None:
                guard["guard"] = self.freeze_guard.check()
            if freeze and self.info_guard is not None:
                guard["information"] = self.info_guard.check(valid_total)
            freeze = freeze and all(g["allows"] for g in guard.values())
            self.run.append_jsonl("events.jsonl", {"event": "stability", "round": r, "env_steps": self.env_steps,
                                                   **self.stability.last, **guard})
            if freeze:
                self.freeze()

    # -- the reward update of a round: train, centre, relabel, stability (one job; waited on at once
    #    unless overlap_reward lets it run alongside training)
    def start_reward_update(self, r: int) -> None:
        """Start round ``r``'s reward update: the ensemble trains on every label so far (the first
        round's labels, as in the paper's code, wait for the second round unless
        ``--train-first-round``). The job is moved on by ``advance_reward``; until it is applied,
        new frames are scored by the previous model (``self.scorer``)."""
        a = self.args
        t = time.time()
        overlap = bool(self.speed.overlap_reward and self.labeled_once)
        train = None
        heldout = None
        if self.labeled_once or a.train_first_round:
            self.prime_stability()
            ia, ib, y = self.labels.dataset(range(self.rounds_done))
            heldout = self.new_labels_accuracy(r, ia, ib, y)
            train = self.ensemble.start_round(ia, ib, y, epochs=a.reward_epochs, batch_size=a.reward_batch,
                                              early_stop_acc=a.reward_early_stop, rng=self.rng,
                                              stream=self.streams.reward if overlap else None)
        self.reward_job = {"round": r, "train": train, "phase": "train", "t0": t, "started_at_steps": self.env_steps,
                           "overlap": overlap, "heldout": heldout}
        self.timers.totals["reward_train"] += time.time() - t
        self.advance_reward()

    def new_labels_accuracy(self, r: int, ia, ib, y) -> dict | None:
        """How often the reward as it is (trained on the rounds before ``r``) agrees with round
        ``r``'s answers, before it trains on them: a held-out check of the learned reward that
        needs nothing but the labeller (the ``buffer_reward`` r needs the env's privileged
        progress, which a real task does not have). ``ia, ib, y``: every answered pair so far,
        round ``r``'s last. None before the first trained round or without a valid label; the
        ceiling is the labeller's own agreement with the task (about 65 % under
        ``--oracle-like gemma-3-12b``), chance is 50 %. With the env's progress recorded for the
        round (labels/round_NNNN.npz) it adds ``progress_acc`` over ``progress_pairs``: the same
        reward against the progress order of those pairs, near ties (``PROGRESS_TIE``) left out."""
        answers = self.labels.answers.get(r, {})
        n = len(answers)
        if self.ensemble.rounds_trained == 0 or n == 0:
            return None
        labels = np.asarray(y[-n:])
        valid = int(np.sum(labels >= 0))
        if valid == 0:
            return None
        out = {"acc": round(self.ensemble.accuracy(ia[-n:], ib[-n:], labels), 4), "pairs": valid}
        # privileged, for analysis only (as buffer_reward's r): the same reward against the env's own
        # progress order of the round's pairs, near ties left out; unlike the buffer's r it does not
        # depend on what the buffer holds (a buffer of solved episodes has little progress to order)
        try:
            with np.load(self.labels.round_path(r)) as z:
                idx = np.array(sorted(answers), dtype=np.int64)
                pa, pb = z["progress_a"][idx], z["progress_b"][idx]
        except (OSError, KeyError):
            return out
        order = np.where(np.abs(pb - pa) < PROGRESS_TIE, -1, (pb > pa).astype(int))
        if np.any(order >= 0):
            out.update(progress_acc=round(self.ensemble.accuracy(ia[-n:], ib[-n:], order), 4),
                       progress_pairs=int(np.sum(order >= 0)))
        return out

    def advance_reward(self, wait: bool = False) -> None:
        """Move the reward update in flight on as far as it goes without waiting for the GPU
        (``wait``: to its end): training epoch by epoch, then the centring and the relabelling of
        the buffer as it is now (into a new tensor; on the reward stream when overlapped), then,
        on the main stream, the new rewards into the buffer, the entries stored since scored
        again, the scoring copy refreshed, the event and the stability check."""
        job = self.reward_job
        if job is None:
            return
        t = time.time()
        if job["phase"] == "train":
            done = job["train"] is None or job["train"].poll(wait)
            if not done:
                self.timers.totals["reward_train"] += time.time() - t
                return
            if job["train"] is None:
                job["stats"] = {"trained": False, "reason": "first round: its labels are trained on from the next round on"}
            else:
                job["stats"] = job["train"].stats
                self.centre_reward(job["stats"])
            self.timers.totals["reward_train"] += time.time() - t
            job.update(phase="relabel", train_s=time.time() - job["t0"], trained_at_steps=self.env_steps,
                       t1=time.time(), total_then=self.buffer.total_added, event=None)
            t = time.time()
            stream = self.streams.reward if job["overlap"] else None
            if stream is not None:
                stream.wait_stream(torch.cuda.current_stream(self.device))   # the images stored so far
            with torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext():
                batch = self.speed.relabel_batch
                job["values"] = self.buffer.relabel_values(lambda im: self.ensemble.reward(im, batch), batch)
                if stream is not None:
                    job["event"] = torch.cuda.Event()
                    job["event"].record()
            self.timers.totals["relabel"] += time.time() - t
            if not wait and job["overlap"]:
                return
            t = time.time()
        event = job["event"]
        if event is not None:
            if not wait and not event.query():
                self.timers.totals["relabel"] += time.time() - t
                return
            torch.cuda.current_stream(self.device).wait_event(event)
            job["values"].record_stream(torch.cuda.current_stream(self.device))
        change = self.buffer.relabel_change(job["values"])
        rescored = self.buffer.apply_relabel(job["values"], job["total_then"],
                                             lambda im: self.ensemble.reward(im, self.speed.relabel_batch),
                                             self.speed.relabel_batch)
        if self.scorer is not self.ensemble:
            self.scorer.copy_weights_from(self.ensemble)
        if not job["overlap"]:
            common.synchronize(self.device)     # the relabel timer covers the GPU work
        self.reward_job = None
        self.timers.totals["relabel"] += time.time() - t
        overlap = {} if not job["overlap"] else {"overlap": {
            "started_at_steps": job["started_at_steps"], "trained_at_steps": job["trained_at_steps"],
            "applied_at_steps": self.env_steps, "rescored": rescored}}
        heldout = {} if job.get("heldout") is None else {"new_labels": job["heldout"]}
        self.reward_updated(job["round"], job["stats"], len(job["values"]), job["train_s"],
                            time.time() - job["t1"], relabel_change=change, **heldout, **overlap)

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
        # where the critics' error lies (SAC's ``td_profile`` on a replay sample of its own): a loss
        # carried by a few transitions with extreme rewards reads otherwise than one spread evenly
        td_info = {}
        if self.labeled_once and len(self.buffer) >= a.batch_size:
            self.agent.join_updates()
            td_info = self.agent.td_profile(self.buffer.sample(TD_SAMPLE, generator=self.diag_gen), self.diag_gen)
        return {"eval": ev, "record": rec, "sac_info": sac_info, "reward_info": reward_info, "td_info": td_info}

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
        td_info = {k: None if math.isnan(float(v)) else round(float(v), 5) for k, v in job.get("td_info", {}).items()}
        rec = dict(job["record"], **ev, **sac_info, **reward_info, **td_info)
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
        """Algorithm 1. Every iteration: one step of every env, with the SAC updates that the
        budget grants (component 1); every ``--query-every`` env steps a label round: pairs from
        the query pool (component 4) answered by the labeller (component 2), the reward model
        trained on every label so far, the stability check (component 3) and the buffer
        relabelled; every ``--eval-every`` env steps an evaluation."""
        a = self.args
        obs, autoreset, bar = self.begin()
        try:
            while self.env_steps < a.total_steps and not self.stop_requested():
                obs, autoreset = self.step(obs, autoreset, bar)     # rollout and SAC updates
                if self.env_steps >= self.next_query:
                    self.flush_stage()                               # the pool samples the whole buffer
                    if len(self.buffer) >= 2:
                        self.query()                                 # label round, reward update, stability
                        if self.stopped_reason is not None:
                            break
                self.collect_round(wait=False)     # async_labels: answers in? reward update now
                self.advance_reward()              # overlap_reward: the update in flight
                if self.stopped_reason is not None:
                    break
                self.evaluation_due(bar)
            self.release_env()
            self.collect_round(wait=True)      # a round still in flight: its answers are paid for, keep them
            self.join_reward()                 # and its reward update
            self.flush_stage()                 # the staged transitions into the buffer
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
        return self.end()

    def group_record(self) -> dict:
        """A group member's ``group`` record (train/group.py) with its share of the batch so
        far (``batch_calls``, ``members_stepping_mean``)."""
        stats = getattr(self.env, "group_stats", None)
        return {**self.group, **(stats() if stats is not None else {})}

    def release_env(self) -> None:
        """The loop steps the training envs no more: a member of a group (train/group.py) tells
        its shared batch, so that the others stop waiting for it."""
        release = getattr(self.env, "release", None)
        if release is not None:
            release()

    def begin(self):
        """Before the first iteration: restore a resumed run, open the logs, reset the envs."""
        a = self.args
        self.t0 = time.time()
        if self.resuming:
            self.load_checkpoint()
        else:
            self.run.append_jsonl("events.jsonl", {"event": "start", "time": time.time(), "env": a.env,
                                                   "num_envs": a.num_envs, "goal_phrase": self.goal_phrase,
                                                   **({"group": self.group} if self.group else {})})
        self.logger = common.ScalarLogger(self.run.path, enabled=a.tensorboard)
        if self.device.type == "cuda":
            self.card_share = common.CardShare.of(self.device)
        bar = common.make_progress(a.total_steps, initial=self.env_steps, enabled=a.progress_bar)
        obs, _ = self.env.reset(seed=a.seed + 7919 * (1 + self.evals if self.resuming else 0))
        self.clock.reset()
        if self.resuming:   # episodes of this process get keys above those in a restored buffer
            self.clock.keys += int(self.buffer.episode.max()) + 1
        return obs, self.clock.pending, bar

    def query(self) -> None:
        """Every ``--query-every`` env steps: at the end of the seed phase the first labelling,
        then a label round (none once frozen, past ``--max-feedback`` or with ``--reward
        privileged``; with ``async_labels`` asked in the background, at most one in flight)."""
        a = self.args
        self.join_reward()                         # its stability check may freeze
        if not self.labeled_once:
            self.first_labelling()
        elif self.privileged:
            pass                                   # the upper bound asks no one
        elif self.speed.async_labels:
            self.collect_round(wait=True)          # the previous round first
            if not self.frozen and self.pairs_asked < a.max_feedback and self.stopped_reason is None:
                self.start_round()
        elif not self.frozen and self.pairs_asked < a.max_feedback:
            self.label_round()
        self.next_query = self.env_steps + a.query_every

    def evaluation_due(self, bar) -> None:
        """Every ``--eval-every`` env steps an evaluation (with ``overlap_eval`` played one env
        step per iteration alongside training, at most one in flight)."""
        rec = self.advance_eval()
        if self.env_steps >= self.next_eval:
            self.next_eval += self.args.eval_every
            if self.speed.overlap_eval:
                rec = self.finish_eval() or rec
                self.pending_eval = self.start_eval()
            else:
                rec = self.evaluate()
        if rec is not None:
            extra = {} if rec.get("reward_recent_mean") is None else {"reward": f"{rec['reward_recent_mean']:.2f}"}
            bar.set_postfix(success=f"{rec['success']:.2f}", labels=rec["labels"], **extra, refresh=False)

    def end(self) -> dict:
        """After the loop: summary.json, the finish event, envs and labeller closed."""
        if self.card_share is not None:
            self.card_share.close()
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
        """One step of every env (``sac.rollout_step``): act, step, render and score the new
        frames, store them, and the SAC updates the schedule grants (with ``overlap_updates``
        queued before the step, on the buffer without its transitions, so that the GPU runs them
        alongside the step's physics, rendering and scoring).

        Nothing here reads a device array on the host: on the warp backend observations,
        actions, frames, rewards and the replay buffer stay on the GPU, which transitions to
        keep is counted on the host (``EpisodeClock``), and the updates only queue GPU work."""
        a = self.args
        self.profiler.at(self.env_steps)
        if self.labelled_at is not None:
            self.gpu_queue.tick()     # the steady loop: is the GPU or the host the limit?
        next_obs, term, trunc, info, n_new = rollout_step(
            self.env, self.agent, self.stage or self.buffer, obs, ~autoreset,
            explore=self.env_steps < a.seed_steps and not self.labeled_once, rng=self.rng,
            overlap=self.speed.overlap_updates, updates=self.sac_updates, transitions=self.transitions,
            timers=self.timers)
        if self.stage is not None and self.stage.full:
            self.flush_stage()
        self.last_done = (term, trunc)
        self.env_steps += n_new
        bar.update(n_new)
        return next_obs, self.clock.step(info)

    def transitions(self, keep, obs, action, next_obs, term, info) -> dict:
        """The step's new transitions as the buffer stores them: with the next states' frames
        (one render of every env), their reward from the current reward model and what the
        oracle's ``visible`` rule reads; with ``--reward privileged`` no frames, the reward is the
        privileged progress."""
        view = self.env.unwrapped.visible_state()
        view = (torch.stack if torch.is_tensor(view[VIEW_FIELDS[0]]) else np.stack)([view[k] for k in VIEW_FIELDS], 1)
        if not self.uses_images:
            o, act, no, te, prog, succ, view = take_rows(keep, obs, action, next_obs, term, info["progress"],
                                                         info["success"], view)
            reward, im = torch.as_tensor(prog, dtype=torch.float32, device=self.device), None
            if self.args.success_bonus:
                reward = reward + self.args.success_bonus * torch.as_tensor(succ, device=self.device).float()
        else:
            with self.timers("render"):
                images = self.env.unwrapped.render_batch()
            o, act, no, te, im, prog, succ, view = take_rows(keep, obs, action, next_obs, term, images,
                                                            info["progress"], info["success"], view)
            if self.stage is not None:
                reward = None                  # scored with the stage, by the model of that moment
            else:
                with self.timers("reward_infer"):
                    reward = self.scorer.reward(im, self.speed.relabel_batch)
        # the episode keys only where the pool reads them (a host-to-device copy per step otherwise)
        episode = self.clock.keys[keep] if self.args.pair_scope == "episode" else None
        return dict(obs=o, action=act, reward=reward, next_obs=no, terminated=te, images=im, progress=prog,
                    success=succ, view=view, episode=episode)

    def flush_stage(self) -> None:
        """``stage_transitions``: the staged transitions' frames scored in one batch by the
        current reward model (with ``--reward privileged`` their reward is already there) and
        the transitions written to the buffer in one ``add``."""
        fields = self.stage.take() if self.stage is not None else None
        if fields is None:
            return
        if fields["reward"] is None:
            with self.timers("reward_infer"):
                fields["reward"] = self.scorer.reward(fields["images"], self.speed.relabel_batch)
        with self.timers("store"):
            self.buffer.add(**fields)

    def sac_updates(self, run_updates, n_new: int) -> None:
        """The SAC updates that the schedule grants the transitions counted so far, ``n_new`` of
        this step's among them (none before the first labelling), through ``run_updates(buffer,
        n)``; the first few iterations get a line in events.jsonl."""
        a = self.args
        self.pending_transitions += n_new
        if not (self.labeled_once and len(self.buffer) >= a.batch_size):
            return
        n_updates = self.schedule.updates_for(self.pending_transitions)
        if self.schedule_logged < SCHEDULE_EVENTS:
            self.schedule_logged += 1
            self.run.append_jsonl("events.jsonl", {
                "event": "sac_updates", "env_steps": self.env_steps + n_new, "transitions": self.pending_transitions,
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
            **({"freeze_guard": {"min_agreement": self.freeze_guard.min_agreement, "rounds": self.freeze_guard.rounds,
                                 "held": self.freeze_guard.held}} if self.freeze_guard is not None else {}),
            **({"freeze_min_worth": {"min_worth": self.info_guard.min_worth, "flip_rate": self.info_guard.flip_rate,
                                     "labels_needed": self.info_guard.labels_needed(), "held": self.info_guard.held}}
               if self.info_guard is not None else {}),
            "sac_updates": self.agent.num_updates, "evaluations": len(metrics),
            "timers_s": self.timers.rounded(),
            "sync_timers": bool(self.speed.sync_timers),
            "backend": self.backend, "device": str(self.device),
            "env_steps_per_s_after_first_labelling": self.rate_after_labelling(),
            # CUDA: loop iterations the GPU was behind the host at (null on the CPU; see QueueDepth)
            "gpu_queue": self.gpu_queue.stats(),
            "card_processes": None if self.card_share is None else self.card_share.stats(),
            **({"group": self.group_record()} if self.group else {}),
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
