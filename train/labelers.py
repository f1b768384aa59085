"""Who answers "which of these two images shows more progress towards the goal?".

Two labellers share one small interface (:class:`Labeler`):

* :class:`OracleLabeler` - a scripted teacher that reads the privileged ``success`` and
  ``progress`` of the two states (success first, then progress), with the optional noise models of
  the BPref scripted teacher (skip, equal, Boltzmann-rational, mistake) and an optional simulated
  latency, so that runs and timing studies work without any network. ``--oracle-like MODEL``
  picks a preset from :data:`ORACLE_LIKE`: the oracle with the mistake rate, per prompt format,
  that gives it a published VLM's accuracy on the offline benchmark's clear pairs.
* :class:`VLMLabeler` - a vision-language model behind an OpenAI-compatible chat-completions API
  (OpenRouter by default; vLLM, Ollama, llama.cpp or any compatible server by base URL), with a
  single-request prompt (RAPID) or a two-stage prompt (RL-VLM-F), many requests in flight, retries,
  cost and call caps, a circuit breaker and an on-disk label cache.

Labels are ``int8`` in pair order: ``0`` = the first image is preferred, ``1`` = the second,
``-1`` = no preference or no answer (the training loop drops those). A failure is never turned
into a preference.

When a VLM run cannot go on (no credits, a cost or call cap, bad credentials, a dead endpoint)
:meth:`Labeler.label` raises :class:`LabelingStopped` *after* every label obtained so far has been
written to the label cache; the exception carries this batch's labels (``-1`` where not done) and a
``done`` mask, so the loop can store them and exit for a later ``--resume``.

The training loop uses three entry points::

    add_labeler_args(parser)                       # the command-line flags
    labeler = make_labeler(args, goal_phrase, run_dir)
    labels = labeler.label(img_a, img_b, prog_a, prog_b, succ_a, succ_b)
    labeler.stats(); labeler.close()

Two counters: :attr:`Labeler.calls` (the labeller's own requests: HTTP requests of a VLM, retries
included; one per pair for the oracle) and :attr:`Labeler.vlm_calls` (the API calls a VLM makes for
these comparisons: the VLM's own request count; for the oracle, the requests a VLM *would* have made:
two per comparison under ``--prompt two``, one under ``--prompt one``).
"""

from __future__ import annotations

import argparse
import base64
import concurrent.futures
import datetime
import email.utils
import hashlib
import io
import json
import logging
import math
import os
import pathlib
import random
import re
import threading
import time
import urllib.parse

import numpy as np

log = logging.getLogger("labelers")

DEFAULT_BASE_URL = "https://openrouter.ai/api/v1"
# the numbers a "visible" oracle reads per state (the env's visible_state())
VIEW_KEYS = ("task_progress", "gripper_distance")
# the oracle's rules (see OracleLabeler)
ORACLE_RULES = ("visible", "progress")
DEFAULT_MODEL = "google/gemma-3-12b-it"

__all__ = [
    "Labeler",
    "OracleLabeler",
    "VLMLabeler",
    "LabelingStopped",
    "ORACLE_LIKE",
    "mistake_rate_for",
    "oracle_like_mistake",
    "vlm_requests_per_comparison",
    "add_labeler_args",
    "make_labeler",
]


# --------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------


class LabelingStopped(Exception):
    """The labeller cannot go on (402, a cost or call cap, bad credentials, circuit breaker).

    Raised only after every label obtained so far has been persisted (label cache) and is handed
    back here. Attributes:

    * ``reason`` - a human-readable explanation (what to do next).
    * ``labels`` - int8 (B,) labels of the batch that was being labelled, ``-1`` for pairs that
      were not done.
    * ``done`` - bool (B,), True where the labeller did answer (an answered ``-1`` is a real
      "no preference"; a not-done pair can be asked again after ``--resume``).
    """

    def __init__(self, reason: str, labels: np.ndarray | None = None, done: np.ndarray | None = None):
        super().__init__(reason)
        self.reason = reason
        self.labels = np.asarray(labels if labels is not None else [], dtype=np.int8)
        self.done = np.asarray(done if done is not None else np.zeros(len(self.labels), bool), dtype=bool)


def _percentile(values, q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else None


class Labeler:
    """Base class: answers a batch of image comparisons.

    Subclasses implement :meth:`_label`; the base class validates inputs, keeps the accounting
    and exposes :attr:`calls` (labeller requests made so far: HTTP requests for a VLM, retries
    included; one per pair for the oracle) and :attr:`vlm_calls` (API calls a VLM made, or would
    have made, for the comparisons so far).
    """

    name = "base"

    def __init__(self):
        self._lock = threading.Lock()
        self._comparisons = 0
        self._requests = 0
        self._label_counts = {0: 0, 1: 0, -1: 0}
        self._latencies: list[float] = []
        self.last_batch: dict = {}

    # -- public API ------------------------------------------------------------------------
    @property
    def calls(self) -> int:
        return self._requests

    @property
    def vlm_calls(self) -> int:
        """API calls a VLM made for the comparisons so far (here: the labeller's own requests;
        the oracle overrides this with the calls a VLM would have made)."""
        return self._requests

    @property
    def latencies(self) -> list[float]:
        """Seconds per answered comparison so far (what the latency statistics summarise)."""
        with self._lock:
            return list(self._latencies)

    def label(self, images_a, images_b, progress_a=None, progress_b=None, success_a=None, success_b=None,
              view_a=None, view_b=None) -> np.ndarray:
        """Label B pairs.

        images_*: (B,H,W,3) uint8; progress_*: (B,) float; success_*: (B,) bool; view_*: dicts of
        (B,) arrays ``task_progress`` and ``gripper_distance`` (the env's ``visible_state()``)
        (privileged, used by the oracle only). Returns int8 (B,) in {0, 1, -1}, in pair order.
        """
        views = [v[k] for v in (view_a, view_b) if v is not None for k in VIEW_KEYS if k in v]
        n = self._batch_size(images_a, images_b, progress_a, progress_b, success_a, success_b, *views)
        before = self.stats()
        t0 = time.perf_counter()
        try:
            labels = self._label(n, images_a, images_b, progress_a, progress_b, success_a, success_b,
                                 view_a, view_b)
        except LabelingStopped as stop:
            self._count_labels(stop.labels[stop.done])
            self.last_batch = self._diff(before, time.perf_counter() - t0)
            raise
        labels = np.asarray(labels, dtype=np.int8)
        self._count_labels(labels)
        self.last_batch = self._diff(before, time.perf_counter() - t0)
        return labels

    def stats(self) -> dict:
        """Cumulative accounting (JSON-serialisable)."""
        lat = list(self._latencies)
        return {
            "labeler": self.name,
            "comparisons": self._comparisons,
            "requests": self._requests,
            "vlm_calls": self.vlm_calls,
            "labels": {str(k): v for k, v in self._label_counts.items()},
            "unparseable": 0,
            "failed": 0,
            "cache_hits": 0,
            "prompt_tokens": 0,
            "completion_tokens": 0,
            "cost_usd": 0.0,
            "latency_mean_s": float(np.mean(lat)) if lat else None,
            "latency_p50_s": _percentile(lat, 50),
            "latency_p95_s": _percentile(lat, 95),
        }

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- for subclasses ---------------------------------------------------------------------
    def _label(self, n, images_a, images_b, progress_a, progress_b, success_a, success_b,
               view_a=None, view_b=None) -> np.ndarray:
        raise NotImplementedError

    @staticmethod
    def _batch_size(*arrays) -> int:
        sizes = {len(a) for a in arrays if a is not None}
        if len(sizes) > 1:
            raise ValueError(f"label(): all inputs must have the same batch size, got sizes {sorted(sizes)}")
        return sizes.pop() if sizes else 0

    def _count_labels(self, labels) -> None:
        with self._lock:
            for v in (0, 1, -1):
                self._label_counts[v] += int(np.sum(np.asarray(labels) == v))

    def _diff(self, before: dict, wall_s: float) -> dict:
        """This batch's accounting: counters of stats() minus those before the batch."""
        after = self.stats()
        out = {"wall_s": wall_s}
        for k, v in after.items():
            if k == "labels":
                out[k] = {c: v[c] - before[k][c] for c in v}
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and not k.startswith("latency"):
                out[k] = v - before[k]
        return out


# --------------------------------------------------------------------------------------------
# Oracle-like presets: the scripted oracle tuned to a published VLM's benchmark accuracy
# --------------------------------------------------------------------------------------------


def vlm_requests_per_comparison(prompt: str) -> int:
    """HTTP requests a VLM makes per comparison: 2 for the two-stage prompt, 1 for the single one."""
    if prompt not in ("one", "two"):
        raise ValueError(f"--prompt must be 'one' or 'two', got {prompt!r}")
    return 2 if prompt == "two" else 1


def mistake_rate_for(target: float, correct: float, wrong: float) -> float:
    """The flip probability that moves a labeller's clear-pair accuracy to ``target``.

    ``correct`` and ``wrong`` are the shares of the clear pairs that the labeller answers
    correctly and wrongly at mistake 0 (the rest are -1 answers, which a flip leaves alone and
    which count as wrong). Flipping each 0/1 answer with probability eps gives the expected
    accuracy ``correct * (1 - eps) + wrong * eps``; solved for eps::

        eps = (correct - target) / (correct - wrong)

    For the privileged oracle on the benchmark's clear pairs (correct 1, wrong 0) this is
    ``1 - target``.
    """
    if not (0.0 <= wrong < correct <= 1.0 and correct + wrong <= 1.0 + 1e-12):
        raise ValueError(f"need 0 <= wrong < correct <= 1 and correct + wrong <= 1, got correct={correct}, wrong={wrong}")
    if not wrong <= target <= correct:
        raise ValueError(f"target accuracy {target} is outside what flips can reach ([{wrong}, {correct}])")
    return (correct - target) / (correct - wrong)


# Presets of ``--oracle-like NAME``. Each one stands in for a VLM: ``accuracy`` is the VLM's
# published accuracy on the clear pairs of the paper's offline benchmark, per prompt format
# (``one`` = single request, ``two`` = two-stage), and ``mistake`` the oracle's flip rate that
# gives the same expected accuracy on our benchmark's clear pairs:
# mistake_rate_for(accuracy, correct, wrong) with ``correct``/``wrong`` the shares measured with
# ``python train/vlm_benchmark.py calibrate`` (the noiseless oracle answers all 750 clear pairs of
# ``build --seed 0`` correctly: correct 1.0, wrong 0.0, measured 2026-12-14 on the pairs rebuilt
# after the camera change). tests/test_labelers.py checks the rates against the paper's numbers.
# To add a model: its published accuracies, then run `calibrate` and copy the rates it prints.
ORACLE_LIKE: dict[str, dict] = {
    "gemma-3-12b": {
        "model": "google/gemma-3-12b-it",
        "accuracy": {"one": 0.651, "two": 0.709},
        "mistake": {"one": 0.349, "two": 0.291},
        "source": "the paper's offline VLM benchmark: Gemma 3 12B, 65.1% single request, 70.9% two-stage "
                  "(accuracy on the 750 clear pairs of 1,000)",
    },
    "gpt-4.1-mini": {
        "model": "openai/gpt-4.1-mini",
        "accuracy": {"one": 0.740, "two": 0.720},
        "mistake": {"one": 0.260, "two": 0.280},
        "source": "the paper's offline VLM benchmark: GPT-4.1 mini, 74.0% single request, 72.0% two-stage "
                  "(accuracy on the 750 clear pairs of 1,000)",
    },
}


def oracle_like_mistake(name: str, prompt: str) -> float:
    """The flip rate of preset ``name`` (see :data:`ORACLE_LIKE`) for prompt format ``prompt``."""
    if name not in ORACLE_LIKE:
        raise ValueError(f"--oracle-like: unknown preset {name!r} (known: {', '.join(sorted(ORACLE_LIKE))})")
    vlm_requests_per_comparison(prompt)  # validates the prompt
    return float(ORACLE_LIKE[name]["mistake"][prompt])


# --------------------------------------------------------------------------------------------
# Scripted oracle (BPref-style noisy teacher on privileged success/progress)
# --------------------------------------------------------------------------------------------


class OracleLabeler(Labeler):
    """Scripted teacher on the privileged ``success`` and ``progress`` of the two states.

    Rule without noise: a successful state beats an unsuccessful one; otherwise the larger
    progress wins; when both have the same success and ``|progress_a - progress_b| <= equal`` the
    answer is ``-1`` (no preference).

    ``rule`` says which pairs get an answer at all:

    - ``"progress"``: every pair (but those of ``equal``/``skip``), however small the difference:
      0.002 of progress decides, which no camera shows (the Push Button reach term changes by
      that much over centimetres far from the button).
    - ``"visible"`` (the stand-in for a VLM): the same answer where the two frames differ
      visibly, ``-1`` where they do not. Two states look alike when they have the same success,
      the same object state (``task_progress`` within ``visible_task``, 1e-3 by default: the
      object has not visibly moved between them) and the gripper at the same distance from the
      object (``gripper_distance`` within ``visible_dist``, 2 cm by default; 128 px frames
      show ~0.5 cm per pixel at the object). With ``gripper_visible=False`` (the robot is not
      drawn, ``--hide-robot`` without ``--gripper-marker``) the gripper's distance shows nothing, and only the object's
      state and success tell frames apart. It needs ``view_a``/``view_b`` (the env's
      ``visible_state()``). On Push Button's early frames it answers 84-86% of the pairs, and
      the reward it trains ranks held-out frames at Spearman 0.70-0.72 with the progress
      (results/learning/README.md).

    The noise models follow the BPref scripted teacher, applied in this order:

    1. ``skip``: neither state succeeded and both progress values are below ``skip`` -> ``-1``
       (BPref drops such queries; here they come back as "no preference", which the loop drops).
    2. ``equal``: as above -> ``-1``.
    3. ``beta`` (Boltzmann rationality, off when ``None``): the second state is preferred with
       probability ``sigmoid(beta * (u_b - u_a))`` = softmax(beta * [u_a, u_b])[1], where the
       utility ``u = progress + success`` (a success counts as one whole unit of progress).
    4. ``mistake``: each remaining label is flipped with probability ``mistake``.

    ``latency`` (seconds per request, 0 = none) simulates a remote labeller: a batch of B pairs
    sleeps ``ceil(B / concurrency) * latency``, as B requests ``concurrency`` at a time would.

    ``prompt`` is the prompt format a VLM in the oracle's place would use; it changes no label,
    only :attr:`vlm_calls` (two requests per comparison for ``"two"``, one for ``"one"``).
    ``oracle_like`` names the :data:`ORACLE_LIKE` preset the mistake rate came from (recorded in
    :meth:`stats`); :func:`make_labeler` resolves it.
    """

    name = "oracle"

    def __init__(self, equal: float = 0.0, mistake: float = 0.0, beta: float | None = None, skip: float = 0.0,
                 latency: float = 0.0, concurrency: int = 40, seed: int | None = 0, prompt: str = "one",
                 oracle_like: str | None = None, rule: str = "progress", visible_dist: float = 0.02,
                 visible_task: float = 1e-3, gripper_visible: bool = True):
        super().__init__()
        if rule not in ORACLE_RULES:
            raise ValueError(f"--oracle-rule must be one of {', '.join(ORACLE_RULES)}, got {rule!r}")
        if not (visible_dist >= 0 and visible_task >= 0):
            raise ValueError(f"--oracle-visible-dist and the task margin must be >= 0, got {visible_dist}, {visible_task}")
        self.rule, self.visible_dist, self.visible_task = rule, float(visible_dist), float(visible_task)
        self.gripper_visible = bool(gripper_visible)
        self.prompt = prompt
        self.requests_per_comparison = vlm_requests_per_comparison(prompt)
        if oracle_like is not None and oracle_like not in ORACLE_LIKE:
            raise ValueError(f"--oracle-like: unknown preset {oracle_like!r} (known: {', '.join(sorted(ORACLE_LIKE))})")
        self.oracle_like = oracle_like
        if equal < 0:
            raise ValueError(f"--oracle-equal must be >= 0, got {equal}")
        if not 0.0 <= mistake <= 1.0:
            raise ValueError(f"--oracle-mistake must be a probability in [0, 1], got {mistake}")
        if beta is not None and not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"--oracle-beta must be a finite number > 0 (omit it for a perfectly rational teacher), got {beta}")
        if latency < 0:
            raise ValueError(f"--oracle-latency must be >= 0, got {latency}")
        if concurrency < 1:
            raise ValueError(f"oracle concurrency must be >= 1, got {concurrency}")
        self.equal, self.mistake, self.beta, self.skip = float(equal), float(mistake), beta, float(skip)
        self.latency, self.concurrency = float(latency), int(concurrency)
        self.rng = np.random.default_rng(seed)
        self.noise_counts = {"skipped": 0, "equal": 0, "flipped": 0, "unseen": 0}

    def look_alike(self, n, success_a, success_b, view_a, view_b) -> np.ndarray:
        """(n,) bool: the pairs whose frames the ``visible`` rule cannot tell apart."""
        if view_a is None or view_b is None or any(k not in v for v in (view_a, view_b) for k in VIEW_KEYS):
            raise ValueError("the oracle's 'visible' rule needs view_a and view_b with task_progress and "
                             "gripper_distance (the env's visible_state()) for both states; for pairs stored "
                             "without them use --oracle-rule progress")
        ta, tb, da, db = (np.asarray(v[k], dtype=np.float64).reshape(n)
                          for k in ("task_progress", "gripper_distance") for v in (view_a, view_b))
        same = (success_a == success_b) & (np.abs(ta - tb) <= self.visible_task)
        if self.gripper_visible:
            same &= np.abs(da - db) < self.visible_dist
        return same

    def _label(self, n, images_a, images_b, progress_a, progress_b, success_a, success_b, view_a=None, view_b=None):
        if progress_a is None or progress_b is None:
            raise ValueError("the oracle labeller needs progress_a and progress_b (privileged progress)")
        pa = np.asarray(progress_a, dtype=np.float64).reshape(n)
        pb = np.asarray(progress_b, dtype=np.float64).reshape(n)
        if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pb))):
            raise ValueError("the oracle labeller got non-finite progress values")
        sa = np.zeros(n, bool) if success_a is None else np.asarray(success_a, dtype=bool).reshape(n)
        sb = np.zeros(n, bool) if success_b is None else np.asarray(success_b, dtype=bool).reshape(n)

        t0 = time.perf_counter()
        ua, ub = pa + sa, pb + sb
        if self.beta is None:
            # Lexicographic: success decides, then progress.
            labels = np.where(sa != sb, sb.astype(np.int8), (pb > pa).astype(np.int8)).astype(np.int8)
        else:
            p_second = 1.0 / (1.0 + np.exp(-self.beta * (ub - ua)))
            labels = (self.rng.random(n) < p_second).astype(np.int8)
        if self.mistake > 0:
            flip = self.rng.random(n) < self.mistake
            labels = np.where(flip, 1 - labels, labels).astype(np.int8)
        else:
            flip = np.zeros(n, bool)
        equal = (sa == sb) & (np.abs(pa - pb) <= self.equal)
        skipped = ~sa & ~sb & (np.maximum(pa, pb) < self.skip)
        unseen = (self.look_alike(n, sa, sb, view_a, view_b) if self.rule == "visible"
                  else np.zeros(n, bool)) & ~equal & ~skipped
        no_pref = equal | skipped | unseen
        labels[no_pref] = -1

        if self.latency > 0 and n > 0:
            time.sleep(math.ceil(n / self.concurrency) * self.latency)
        per = self.latency if self.latency > 0 else (time.perf_counter() - t0) / max(n, 1)
        with self._lock:
            self._comparisons += n
            self._requests += n
            self._latencies.extend([per] * n)
            self.noise_counts["skipped"] += int(skipped.sum())
            self.noise_counts["equal"] += int((equal & ~skipped).sum())
            self.noise_counts["flipped"] += int((flip & ~no_pref).sum())
            self.noise_counts["unseen"] += int(unseen.sum())
        return labels

    @property
    def vlm_calls(self) -> int:
        """The API calls a VLM would have made for the comparisons so far (2 per comparison under
        the two-stage prompt, 1 under the single request); the oracle itself made :attr:`calls`."""
        return self._comparisons * self.requests_per_comparison

    def stats(self) -> dict:
        s = super().stats()
        s.update(self.noise_counts)
        s.update({"prompt": self.prompt, "vlm_calls_per_comparison": self.requests_per_comparison,
                  "oracle_like": self.oracle_like, "mistake": self.mistake, "beta": self.beta,
                  "equal": self.equal, "skip": self.skip, "rule": self.rule})
        if self.rule == "visible":
            s.update({"visible_dist": self.visible_dist, "visible_task": self.visible_task,
                      "gripper_visible": self.gripper_visible})
        return s


# --------------------------------------------------------------------------------------------
# Command line and factory
# --------------------------------------------------------------------------------------------


def add_labeler_args(parser: argparse.ArgumentParser) -> None:
    """Add the labeller flags (oracle and VLM) to ``parser``."""
    g = parser.add_argument_group("labeller")
    g.add_argument("--labeler", choices=["oracle", "vlm"], default="oracle",
                   help="who answers the comparisons: the scripted oracle on privileged progress (default) or a VLM")
    g.add_argument("--oracle-rule", choices=ORACLE_RULES, default="visible",
                   help="oracle: which pairs it answers: 'visible' (default; a VLM's stand-in: -1 where the frames look "
                        "alike: same success and object state, gripper distances within --oracle-visible-dist) or "
                        "'progress' (every pair, by the privileged progress, however small the difference)")
    g.add_argument("--oracle-visible-dist", type=float, default=0.02,
                   help="oracle, 'visible' rule: gripper-object distances closer than this (m) look alike (default 0.02)")
    g.add_argument("--oracle-equal", type=float, default=0.0,
                   help="oracle: -1 (no preference) when both states have the same success and their progress differs by at most this")
    g.add_argument("--oracle-mistake", type=float, default=0.0, help="oracle: probability of flipping a label (BPref 'mistake')")
    g.add_argument("--oracle-beta", type=float, default=None,
                   help="oracle: Boltzmann rationality; prefer the second with prob. sigmoid(beta*(u2-u1)), u = progress + success (default: perfectly rational)")
    g.add_argument("--oracle-skip", type=float, default=0.0,
                   help="oracle: -1 when neither state succeeded and both progress values are below this (BPref 'skip')")
    g.add_argument("--oracle-latency", type=float, default=0.0,
                   help="oracle: simulated seconds per request (requests overlap --vlm-concurrency at a time)")
    g.add_argument("--oracle-like", choices=sorted(ORACLE_LIKE), default=None,
                   help="oracle: stand in for a VLM: the mistake rate that gives the oracle this VLM's published "
                        "clear-pair accuracy on the offline benchmark, for the --prompt format "
                        "(gemma-3-12b: 0.349 with --prompt one, 0.291 with two); not combined with other --oracle-* noise")
    _add_vlm_args(g)


def make_labeler(args, goal_phrase: str, run_dir: pathlib.Path | str | None) -> Labeler:
    """Build the labeller that ``args`` (from :func:`add_labeler_args`) asks for."""
    kind = getattr(args, "labeler", "oracle")
    like = getattr(args, "oracle_like", None)
    prompt = getattr(args, "prompt", "one")
    if kind == "oracle":
        return OracleLabeler(
            equal=getattr(args, "oracle_equal", 0.0),
            mistake=oracle_mistake(args),
            beta=getattr(args, "oracle_beta", None),
            skip=getattr(args, "oracle_skip", 0.0),
            latency=getattr(args, "oracle_latency", 0.0),
            concurrency=getattr(args, "vlm_concurrency", 40),
            seed=getattr(args, "seed", 0),
            prompt=prompt,
            oracle_like=like,
            rule=getattr(args, "oracle_rule", "visible"),
            visible_dist=getattr(args, "oracle_visible_dist", 0.02),
            gripper_visible=not getattr(args, "hide_robot", False) or getattr(args, "gripper_marker", False),
        )
    if kind == "vlm":
        if like is not None:
            raise ValueError("--oracle-like is a setting of the scripted oracle; drop it with --labeler vlm")
        return _make_vlm_labeler(args, goal_phrase, run_dir)
    raise ValueError(f"unknown labeller {kind!r} (choose oracle or vlm)")


def oracle_mistake(args) -> float:
    """The oracle's flip rate that ``args`` ask for: the ``--oracle-like`` preset's rate for
    ``--prompt``, else ``--oracle-mistake``. A preset with other noise flags is refused (the
    preset's accuracy holds for the plain flip model only)."""
    like = getattr(args, "oracle_like", None)
    if like is None:
        return float(getattr(args, "oracle_mistake", 0.0) or 0.0)
    clash = [flag for flag, key, off in (("--oracle-mistake", "oracle_mistake", (0, 0.0, None)),
                                         ("--oracle-beta", "oracle_beta", (None,)),
                                         ("--oracle-equal", "oracle_equal", (0, 0.0, None)),
                                         ("--oracle-skip", "oracle_skip", (0, 0.0, None)))
             if getattr(args, key, None) not in off]
    if clash:
        raise ValueError(f"--oracle-like {like} sets the oracle's noise itself; drop {', '.join(clash)}")
    return oracle_like_mistake(like, getattr(args, "prompt", "one"))


def _add_vlm_args(g) -> None:
    g.add_argument("--vlm-base-url", default=DEFAULT_BASE_URL,
                   help="VLM: base URL of an OpenAI-compatible API (OpenRouter; vLLM http://localhost:8000/v1; Ollama http://localhost:11434/v1)")
    g.add_argument("--vlm-model", default=DEFAULT_MODEL, help="VLM: model id, e.g. google/gemma-3-12b-it or openai/gpt-4.1-mini")
    g.add_argument("--prompt", choices=["one", "two"], default="one",
                   help="VLM: 'one' = one request per comparison ending in 'LABEL: <0|1|-1>' (RAPID); 'two' = analysis call then label call (RL-VLM-F); "
                        "the oracle counts the calls a VLM would make with it (vlm_calls) and --oracle-like picks its rate by it")
    g.add_argument("--vlm-concurrency", type=int, default=40, help="VLM: requests in flight at once (also the oracle's simulated concurrency)")
    g.add_argument("--vlm-timeout", type=float, default=20.0, help="VLM: seconds to wait for a response (connect and each read)")
    g.add_argument("--vlm-retries", type=int, default=3, help="VLM: retries of a request after 408/429/5xx/timeouts/connection errors/error bodies")
    g.add_argument("--vlm-backoff", type=float, default=1.0, help="VLM: first retry delay in seconds (doubles each retry, with jitter) when no Retry-After")
    g.add_argument("--vlm-max-wait", type=float, default=60.0, help="VLM: longest single wait before a retry, Retry-After included")
    g.add_argument("--vlm-breaker", type=int, default=10,
                   help="VLM: stop the run after this many comparisons in a row failed (circuit breaker)")
    g.add_argument("--vlm-max-calls", type=int, default=0, help="VLM: stop the run cleanly before making more than this many HTTP requests (0 = no cap)")
    g.add_argument("--vlm-max-cost", type=float, default=0.0, help="VLM: stop the run cleanly once this many USD are spent (0 = no cap)")
    g.add_argument("--vlm-max-tokens", type=int, default=1024, help="VLM: output token cap of the single request and of the analysis call")
    g.add_argument("--vlm-label-tokens", type=int, default=16, help="VLM: output token cap of the two-stage label call")
    g.add_argument("--vlm-temperature", type=float, default=0.0, help="VLM: sampling temperature")
    g.add_argument("--vlm-price-prompt", type=float, default=0.0,
                   help="VLM: USD per million prompt tokens, to estimate cost when the server reports none (OpenRouter reports usage.cost)")
    g.add_argument("--vlm-price-completion", type=float, default=0.0, help="VLM: USD per million completion tokens (see --vlm-price-prompt)")
    g.add_argument("--vlm-app-url", default=None, help="VLM: OpenRouter attribution header HTTP-Referer (optional)")
    g.add_argument("--vlm-app-name", default=None, help="VLM: OpenRouter attribution header X-Title (optional)")
    g.add_argument("--api-key-env", default="OPENROUTER_API_KEY",
                   help="VLM: name of the environment variable holding the API key (the key itself is never a flag and never written anywhere)")
    g.add_argument("--label-cache", default=None,
                   help="VLM: directory of the on-disk label cache (default: <run dir>/label_cache); share one across runs to never pay twice")


def _make_vlm_labeler(args, goal_phrase, run_dir):
    cache_dir = getattr(args, "label_cache", None)
    if cache_dir is None and run_dir is not None:
        cache_dir = pathlib.Path(run_dir) / "label_cache"
    return VLMLabeler(
        goal_phrase=goal_phrase,
        base_url=getattr(args, "vlm_base_url", DEFAULT_BASE_URL),
        model=getattr(args, "vlm_model", DEFAULT_MODEL),
        prompt=getattr(args, "prompt", "one"),
        api_key_env=getattr(args, "api_key_env", "OPENROUTER_API_KEY"),
        concurrency=getattr(args, "vlm_concurrency", 40),
        timeout=getattr(args, "vlm_timeout", 20.0),
        retries=getattr(args, "vlm_retries", 3),
        backoff=getattr(args, "vlm_backoff", 1.0),
        max_wait=getattr(args, "vlm_max_wait", 60.0),
        breaker=getattr(args, "vlm_breaker", 10),
        max_calls=getattr(args, "vlm_max_calls", 0),
        max_cost=getattr(args, "vlm_max_cost", 0.0),
        max_tokens=getattr(args, "vlm_max_tokens", 1024),
        label_tokens=getattr(args, "vlm_label_tokens", 16),
        temperature=getattr(args, "vlm_temperature", 0.0),
        price_prompt=getattr(args, "vlm_price_prompt", 0.0),
        price_completion=getattr(args, "vlm_price_completion", 0.0),
        app_url=getattr(args, "vlm_app_url", None),
        app_name=getattr(args, "vlm_app_name", None),
        cache_dir=cache_dir,
        seed=getattr(args, "seed", None),
    )


# --------------------------------------------------------------------------------------------
# VLM labeller over the OpenAI-compatible chat-completions API
# --------------------------------------------------------------------------------------------


# The prompts (our own wording). {goal} is the task's goal phrase, e.g. "open the drawer".
PROMPT_ONE = """You are judging the progress of a robot arm on a task. The goal of the task is: {goal}.

You get two camera images of the same scene, in this order: Image 1, then Image 2.
Decide which image shows the goal more fully achieved.

Answer in exactly this format:
Image 1: <one short sentence on how far the goal is achieved in Image 1>
Image 2: <one short sentence on how far the goal is achieved in Image 2>
LABEL: <0, 1 or -1>

Use LABEL: 0 if Image 1 shows the goal better achieved, LABEL: 1 if Image 2 does, and LABEL: -1 if you
cannot tell or there is no real difference. The LABEL line must be the last line."""

PROMPT_TWO_ANALYSIS = """You are looking at a robot arm working on a task. The goal of the task is: {goal}.

You get two camera images of the same scene, in this order: Image 1, then Image 2.
1. What does Image 1 show, with respect to the goal?
2. What does Image 2 show, with respect to the goal?
3. Do the two images differ in how far the goal "{goal}" is achieved? If they do, which one is further along?"""

PROMPT_TWO_LABEL = """A robot arm is working on a task whose goal is: {goal}.
Someone compared two camera images of the scene (Image 1 and Image 2) and wrote this analysis:

---
{analysis}
---

Based on the analysis, reply with one line holding a single number:
0 if Image 1 shows the goal better achieved, 1 if Image 2 does, -1 if the analysis is unsure or finds no difference."""

# "LABEL: 1", "**Label** = -1", "label 0" ... on a line of its own (markdown marks tolerated).
_LABEL_LINE = re.compile(r"^[\s*_`#>\-]*label[\s*_`]*[:=]?[\s*_`]*(-1|0|1)(?!\.?\d)[\s*_`.]*$", re.IGNORECASE | re.MULTILINE)
_BARE_LABEL = re.compile(r"^[\s*_`\"'(\[]*(-1|0|1)[\s*_`\"')\].]*$")


def parse_label(text: str | None) -> int | None:
    """The label in a VLM answer, or None when the answer cannot be read (never guessed).

    1. Every line of the form ``LABEL: <0|1|-1>`` (case, spaces, ``=`` and markdown emphasis
       tolerated); all such lines must agree, else None.
    2. Fallback: the whole answer, or else its last non-empty line, is nothing but ``0``, ``1``
       or ``-1`` (quotes, brackets, a full stop or markdown marks around it tolerated).
    Anything else is None (the caller records -1 and counts it as unparseable).
    """
    if not text:
        return None
    found = {int(m) for m in _LABEL_LINE.findall(text)}
    if found:
        return found.pop() if len(found) == 1 else None
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    for candidate in ([text.strip()] + lines[-1:]) if lines else []:
        m = _BARE_LABEL.match(candidate)
        if m:
            return int(m.group(1))
    return None


def parse_retry_after(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delay seconds or an HTTP date), or None."""
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError, IndexError):
        return None
    if when is None:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return max(0.0, (when - datetime.datetime.now(datetime.timezone.utc)).total_seconds())


def image_hash(img: np.ndarray) -> str:
    """Content hash of one image (shape, dtype and pixels)."""
    a = np.ascontiguousarray(img)
    h = hashlib.sha256(f"{a.shape}|{a.dtype}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def png_data_url(img: np.ndarray) -> str:
    """A (H,W,3) uint8 image as a PNG ``data:`` URL."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG", compress_level=1)  # lossless; speed over a few bytes
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


class LabelCache:
    """Answers already paid for, on disk: one JSON line per comparison in ``<dir>/labels.jsonl``.

    Appends are flushed and fsynced one by one (a kill loses at most the line being written; a torn
    last line is skipped on load). Several runs may share one directory.
    """

    def __init__(self, directory):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / "labels.jsonl"
        self._lock = threading.Lock()
        self._entries: dict[str, dict] = {}
        if self.path.exists():
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                        self._entries[rec["key"]] = rec
                    except (ValueError, KeyError, TypeError):
                        continue  # torn or foreign line
        self._file = open(self.path, "a", encoding="utf-8")

    def __len__(self):
        return len(self._entries)

    def get(self, key: str) -> dict | None:
        with self._lock:
            return self._entries.get(key)

    def put(self, key: str, record: dict) -> None:
        rec = dict(record, key=key)
        line = json.dumps(rec, sort_keys=True) + "\n"
        with self._lock:
            self._entries[key] = rec
            self._file.write(line)
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self):
        with self._lock:
            if not self._file.closed:
                self._file.close()


class _Stop(Exception):
    """The whole run must stop (402, caps, credentials, unknown model)."""


class _Failed(Exception):
    """This comparison failed (no label), after any retries."""


class _NotDone(Exception):
    """Abandoned because the labeller is stopping."""


class VLMLabeler(Labeler):
    """Preference labels from a VLM behind an OpenAI-compatible ``/chat/completions`` endpoint.

    Each comparison is one request (``prompt="one"``) or two (``prompt="two"``: an analysis call with
    both images, then a text-only label call). Up to ``concurrency`` comparisons are in flight (one
    thread pool, one ``requests.Session``); results come back in pair order. See the module
    docstring and the README section "Labelling with a VLM" for faults, caps and the cache.
    """

    name = "vlm"

    def __init__(self, goal_phrase: str, base_url: str = DEFAULT_BASE_URL, model: str = DEFAULT_MODEL,
                 prompt: str = "one", api_key_env: str = "OPENROUTER_API_KEY", concurrency: int = 40,
                 timeout: float = 20.0, retries: int = 3, backoff: float = 1.0, max_wait: float = 60.0,
                 breaker: int = 10, max_calls: int = 0, max_cost: float = 0.0, max_tokens: int = 1024,
                 label_tokens: int = 16, temperature: float = 0.0, price_prompt: float = 0.0,
                 price_completion: float = 0.0, app_url: str | None = None, app_name: str | None = None,
                 cache_dir=None, seed: int | None = None):
        super().__init__()
        import requests  # only the VLM labeller needs it
        import requests.adapters

        self._requests_mod = requests
        if prompt not in ("one", "two"):
            raise ValueError(f"--prompt must be 'one' or 'two', got {prompt!r}")
        if not goal_phrase or not str(goal_phrase).strip():
            raise ValueError("the VLM labeller needs the task's goal phrase")
        if concurrency < 1:
            raise ValueError(f"--vlm-concurrency must be >= 1, got {concurrency}")
        if retries < 0 or timeout <= 0 or breaker < 1:
            raise ValueError("--vlm-retries must be >= 0, --vlm-timeout > 0 and --vlm-breaker >= 1")
        self.goal = str(goal_phrase).strip()
        self.base_url = base_url.rstrip("/")
        self.url = self.base_url + "/chat/completions"
        self.model, self.prompt = model, prompt
        self.concurrency, self.timeout, self.retries = int(concurrency), float(timeout), int(retries)
        self.backoff, self.max_wait, self.breaker = float(backoff), float(max_wait), int(breaker)
        self.max_calls, self.max_cost = int(max_calls or 0), float(max_cost or 0.0)
        self.max_tokens, self.label_tokens, self.temperature = int(max_tokens), int(label_tokens), float(temperature)
        self.price_prompt, self.price_completion = float(price_prompt), float(price_completion)
        self.api_key_env = api_key_env

        key = os.environ.get(api_key_env, "").strip() if api_key_env else ""
        host = urllib.parse.urlparse(self.base_url).hostname or ""
        if not key and host.endswith("openrouter.ai"):
            raise ValueError(f"no API key: set the environment variable {api_key_env} (or pick another with --api-key-env)")
        self._secret = key  # never logged, never written; only sent in the Authorization header

        self.prompts = self._prompt_texts()
        # The cache key covers model, prompt format and the exact prompt text (goal included).
        self._key_prefix = json.dumps([self.model, self.prompt, self.prompts], sort_keys=True)
        self.cache = LabelCache(cache_dir) if cache_dir is not None else None

        self._session = requests.Session()
        adapter = requests.adapters.HTTPAdapter(pool_connections=1, pool_maxsize=self.concurrency, max_retries=0)
        self._session.mount("http://", adapter)
        self._session.mount("https://", adapter)
        self._session.headers.update({"Content-Type": "application/json", "Accept": "application/json"})
        if key:
            self._session.headers["Authorization"] = f"Bearer {key}"
        if app_url:
            self._session.headers["HTTP-Referer"] = app_url
        if app_name:
            self._session.headers["X-Title"] = app_name
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.concurrency, thread_name_prefix="vlm")
        self._rng = random.Random(seed)
        self._stop_event = threading.Event()
        self.stop_reason: str | None = None
        self._consecutive_failures = 0
        self._counts = {"cache_hits": 0, "retries": 0, "failed": 0, "unparseable": 0,
                        "prompt_tokens": 0, "completion_tokens": 0}
        self._cost = 0.0
        self._errors: dict[str, int] = {}

    def __repr__(self):  # no secret in here
        return f"VLMLabeler(model={self.model!r}, prompt={self.prompt!r}, base_url={self.base_url!r})"

    # -- prompts -----------------------------------------------------------------------------
    def _prompt_texts(self) -> list[str]:
        if self.prompt == "one":
            return [PROMPT_ONE.format(goal=self.goal)]
        return [PROMPT_TWO_ANALYSIS.format(goal=self.goal), PROMPT_TWO_LABEL.format(goal=self.goal, analysis="{analysis}")]

    def _image_payload(self, text, url_a, url_b, max_tokens):
        return {
            "model": self.model,
            "messages": [{"role": "user", "content": [
                {"type": "text", "text": text},
                {"type": "image_url", "image_url": {"url": url_a}},
                {"type": "image_url", "image_url": {"url": url_b}},
            ]}],
            "max_tokens": max_tokens,
            "temperature": self.temperature,
        }

    def _text_payload(self, text, max_tokens):
        return {"model": self.model, "messages": [{"role": "user", "content": text}],
                "max_tokens": max_tokens, "temperature": self.temperature}

    def cache_key(self, img_a, img_b) -> str:
        h = hashlib.sha256(self._key_prefix.encode())
        h.update(image_hash(img_a).encode())
        h.update(image_hash(img_b).encode())
        return h.hexdigest()

    # -- the batch -----------------------------------------------------------------------------
    def _label(self, n, images_a, images_b, progress_a, progress_b, success_a, success_b, view_a=None, view_b=None):
        images_a, images_b = _as_images(images_a, "images_a"), _as_images(images_b, "images_b")
        labels = np.full(n, -1, np.int8)
        done = np.zeros(n, bool)
        keys = [self.cache_key(images_a[i], images_b[i]) for i in range(n)]
        todo: dict[str, list[int]] = {}  # one request per distinct comparison
        for i, k in enumerate(keys):
            rec = self.cache.get(k) if self.cache is not None else None
            if rec is not None:
                labels[i], done[i] = rec["label"], True
                with self._lock:
                    self._counts["cache_hits"] += 1
            else:
                todo.setdefault(k, []).append(i)
        with self._lock:
            self._comparisons += n
        if todo and self.stop_reason is None:
            futures = {self._pool.submit(self._compare_safe, images_a[idx[0]], images_b[idx[0]], k): idx
                       for k, idx in todo.items()}
            for fut, idx in futures.items():  # pair order
                status, label = fut.result()
                labels[idx] = label
                done[idx] = status in ("ok", "unparseable")  # a failure may be asked again after --resume
        if todo:
            log.info("VLM batch: %d comparisons, %d cached, %d answered, %d requests so far, $%.4f so far",
                     n, n - sum(len(v) for v in todo.values()), int(done.sum()), self._requests, self._cost)
        if self.stop_reason is not None and not done.all():
            raise LabelingStopped(self.stop_reason, labels, done)
        return labels

    def _compare_safe(self, img_a, img_b, key):
        """One comparison: (status, label) with status ok / unparseable / failed / not_done."""
        if self._stop_event.is_set():
            return "not_done", -1
        t0 = time.perf_counter()
        try:
            label, text = self._compare(img_a, img_b)
        except _NotDone:
            return "not_done", -1
        except _Stop as e:
            self._halt(str(e))
            return "not_done", -1
        except _Failed as e:
            self._record_failure(str(e))
            return "failed", -1
        except Exception as e:  # a bug must not lose the batch's other labels
            log.exception("VLM comparison crashed")
            self._record_failure(f"internal error: {type(e).__name__}")
            return "failed", -1
        with self._lock:
            self._latencies.append(time.perf_counter() - t0)
            self._consecutive_failures = 0
            if label is None:
                self._counts["unparseable"] += 1
        if self.cache is not None:
            self.cache.put(key, {"label": -1 if label is None else label, "unparseable": label is None,
                                 "model": self.model, "prompt": self.prompt, "answer": self._redact(text)[-2000:],
                                 "time": time.time()})
        return ("unparseable", -1) if label is None else ("ok", label)

    def _compare(self, img_a, img_b):
        url_a, url_b = png_data_url(img_a), png_data_url(img_b)
        if self.prompt == "one":
            text = self._post(self._image_payload(self.prompts[0], url_a, url_b, self.max_tokens))
            return parse_label(text), text
        analysis = self._post(self._image_payload(self.prompts[0], url_a, url_b, self.max_tokens))
        if self._stop_event.is_set():
            raise _NotDone()
        answer = self._post(self._text_payload(self.prompts[1].replace("{analysis}", analysis.strip()), self.label_tokens))
        return parse_label(answer), analysis + "\n=== label ===\n" + answer

    # -- one request, with retries --------------------------------------------------------------
    def _post(self, payload) -> str:
        requests = self._requests_mod
        error = "no attempt"
        for attempt in range(self.retries + 1):
            self._reserve_request(retry=attempt > 0)
            retry_after = None
            try:
                r = self._session.post(self.url, json=payload, timeout=self.timeout)
            except requests.Timeout:
                error = f"timeout after {self.timeout:g} s"
            except requests.ConnectionError as e:
                error = f"connection error ({type(e).__name__})"
            else:
                status = r.status_code
                if status == 200:
                    content, error, code = self._read_body(r)
                    if error is None:
                        return content
                    if code in (401, 402, 403):
                        self._fatal_status(code, error)
                elif status in (401, 402, 403, 404):
                    self._fatal_status(status, self._describe_error(r))
                elif status in (408, 429) or 500 <= status <= 599:
                    error = f"HTTP {status}: {self._describe_error(r)}"
                    retry_after = parse_retry_after(r.headers.get("Retry-After"))
                else:  # 400, 413, 422, ...: the request itself is wrong; retrying would not help
                    raise _Failed(f"HTTP {status}: {self._describe_error(r)}")
            if attempt == self.retries:
                break
            if retry_after is not None:
                delay = retry_after * (1.0 + 0.1 * self._rng.random())
            else:
                base = self.backoff * (2.0 ** attempt)
                delay = base * (0.5 + 0.5 * self._rng.random())
            delay = min(delay, self.max_wait)
            log.debug("VLM request failed (%s); retry %d in %.2f s", self._redact(error), attempt + 1, delay)
            if self._stop_event.wait(delay):
                raise _NotDone()
        raise _Failed(error)

    def _reserve_request(self, retry: bool) -> None:
        """Count one HTTP request, or stop first when a cap is reached or the run is stopping."""
        with self._lock:
            if self._stop_event.is_set():
                raise _NotDone()
            if self.max_calls and self._requests >= self.max_calls:
                raise _Stop(f"VLM call cap reached: {self._requests} requests made (--vlm-max-calls {self.max_calls}); "
                            "raise the cap and --resume to continue")
            if self.max_cost and self._cost >= self.max_cost:
                raise _Stop(f"VLM cost cap reached: ${self._cost:.4f} spent (--vlm-max-cost {self.max_cost:g}); "
                            "raise the cap and --resume to continue")
            self._requests += 1
            if retry:
                self._counts["retries"] += 1

    def _read_body(self, r):
        """(content, error, error_code) from an HTTP 200 response; errors inside the body count."""
        try:
            body = r.json()
        except ValueError:
            return None, "HTTP 200 with a body that is not JSON", None
        if not isinstance(body, dict):
            return None, "HTTP 200 with a JSON body that is not an object", None
        self._account_usage(body.get("usage"))
        err = body.get("error")
        if err:
            code = err.get("code") if isinstance(err, dict) else None
            msg = err.get("message") if isinstance(err, dict) else err
            code = int(code) if isinstance(code, int) or (isinstance(code, str) and code.isdigit()) else None
            return None, f"error in HTTP 200 body: {code} {str(msg)[:300]}", code
        choices = body.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            return None, "HTTP 200 without choices", None
        choice = choices[0]
        if choice.get("finish_reason") == "error" or choice.get("error"):
            return None, f"generation error in HTTP 200 body: {str(choice.get('error'))[:300]}", None
        content = (choice.get("message") or {}).get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str) or not content.strip():
            return None, f"HTTP 200 with empty content (finish_reason {choice.get('finish_reason')!r})", None
        return content, None, None

    def _account_usage(self, usage) -> None:
        if not isinstance(usage, dict):
            return
        pt, ct = usage.get("prompt_tokens") or 0, usage.get("completion_tokens") or 0
        cost = usage.get("cost")
        if not isinstance(cost, (int, float)):
            cost = (pt * self.price_prompt + ct * self.price_completion) / 1e6
        with self._lock:
            self._counts["prompt_tokens"] += int(pt)
            self._counts["completion_tokens"] += int(ct)
            self._cost += float(cost)

    def _describe_error(self, r) -> str:
        try:
            err = r.json().get("error")
            msg = err.get("message", err) if isinstance(err, dict) else err
        except (ValueError, AttributeError):
            msg = r.text
        return self._redact(str(msg or r.reason)[:300])

    def _fatal_status(self, status, detail):
        detail = self._redact(str(detail))
        if status == 402:
            raise _Stop(f"VLM endpoint says 402 (out of credits): {detail}. Add credits, then --resume; every label so far is stored")
        if status in (401, 403):
            raise _Stop(f"VLM endpoint refused the credentials (HTTP {status}): {detail}. "
                        f"Check the key in ${self.api_key_env} (--api-key-env picks another variable)")
        raise _Stop(f"VLM endpoint says 404 for {self.url} with model {self.model!r}: {detail}. "
                    "Check --vlm-base-url (it must end before /chat/completions, e.g. .../v1) and --vlm-model")

    def _redact(self, text: str) -> str:
        return text.replace(self._secret, "***") if self._secret else text

    # -- failures and stopping ------------------------------------------------------------------
    def _record_failure(self, error: str) -> None:
        error = self._redact(error)
        with self._lock:
            self._counts["failed"] += 1
            self._consecutive_failures += 1
            self._errors[error[:80]] = self._errors.get(error[:80], 0) + 1
            tripped = self._consecutive_failures >= self.breaker
            n = self._consecutive_failures
        log.warning("VLM comparison failed, recorded as no label: %s", error)
        if tripped:
            self._halt(f"VLM circuit breaker: {n} comparisons in a row failed (last: {error}). "
                       f"Check {self.base_url}, then --resume; every label so far is stored")

    def _halt(self, reason: str) -> None:
        reason = self._redact(reason)
        with self._lock:
            if self.stop_reason is None:
                self.stop_reason = reason
                log.error("VLM labelling stopped: %s", reason)
        self._stop_event.set()

    # -- accounting --------------------------------------------------------------------------
    def stats(self) -> dict:
        s = super().stats()
        with self._lock:
            s.update(self._counts)
            s["cost_usd"] = self._cost
            s["errors"] = dict(self._errors)
        s.update({"model": self.model, "prompt": self.prompt, "base_url": self.base_url, "stopped": self.stop_reason})
        return s

    def close(self) -> None:
        self._stop_event.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._session.close()
        if self.cache is not None:
            self.cache.close()


def _as_images(images, name) -> np.ndarray:
    if hasattr(images, "detach"):  # a torch tensor from the GPU backend
        images = images.detach().cpu().numpy()
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[-1] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} must be (B,H,W,3) uint8, got shape {a.shape} dtype {a.dtype}")
    return a
