"""Who answers "which of these two images shows more progress towards the goal?".

Two labellers share one small interface (:class:`Labeler`):

* :class:`OracleLabeler` - a scripted teacher that reads the privileged ``success`` and
  ``progress`` of the two states (success first, then progress), with the optional noise models of
  the BPref scripted teacher (skip, equal, Boltzmann-rational, mistake) and an optional simulated
  latency, so that runs and timing studies work without any network. ``--oracle-like MODEL``
  picks a preset from :data:`ORACLE_LIKE`: the oracle with the mistake rate, per prompt format,
  that gives it a published VLM's accuracy on the offline benchmark's clear pairs.
* :class:`~vlm_labeler.VLMLabeler` (train/vlm_labeler.py) - a vision-language model behind an OpenAI-compatible chat-completions API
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
import logging
import math
import pathlib
import threading
import time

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
    "LabelingStopped",
    "ORACLE_LIKE",
    "mistake_rate_for",
    "oracle_like_mistake",
    "answered_flip_rate",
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


def answered_flip_rate(mistake: float, abstain: float = 0.0) -> float:
    """The share of an oracle's answered (0/1) labels that are flipped, when a share ``mistake``
    of its answers are mistakes and a share ``abstain`` of those mistakes come back as -1 (no
    preference) instead of the wrong side: ``mistake (1 - abstain) / (1 - mistake abstain)``. A
    benchmark that counts -1 as wrong (the paper's accuracy on clear pairs; ``vlm_benchmark.py``)
    sees the same accuracy, 1 - ``mistake``, whatever ``abstain`` is; training, which drops -1,
    sees fewer flips. (Other -1s, of near ties or alike frames, leave the rate among the answered
    unchanged: they are drawn independently of the mistakes.)"""
    m, a = float(mistake), float(abstain)
    if not (0.0 <= m <= 1.0 and 0.0 <= a <= 1.0):
        raise ValueError(f"mistake and abstain are probabilities in [0, 1], got {m}, {a}")
    answered = 1.0 - m * a
    return 0.0 if answered <= 0.0 else m * (1.0 - a) / answered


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
    4. ``mistake``: each remaining label is wrong with probability ``mistake``: flipped, or, with
       probability ``abstain`` (0 by default: every mistake a flip), answered ``-1`` instead, as a
       VLM that says "no preference" where it cannot tell. A benchmark that counts -1 as wrong sees
       the same accuracy either way; the training, which drops -1, sees
       :func:`answered_flip_rate` of its labels flipped.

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
                 visible_task: float = 1e-3, gripper_visible: bool = True, abstain: float = 0.0):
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
        if not 0.0 <= abstain <= 1.0:
            raise ValueError(f"--oracle-abstain must be a share of the mistakes in [0, 1], got {abstain}")
        if beta is not None and not (beta > 0 and math.isfinite(beta)):
            raise ValueError(f"--oracle-beta must be a finite number > 0 (omit it for a perfectly rational teacher), got {beta}")
        if latency < 0:
            raise ValueError(f"--oracle-latency must be >= 0, got {latency}")
        if concurrency < 1:
            raise ValueError(f"oracle concurrency must be >= 1, got {concurrency}")
        self.equal, self.mistake, self.beta, self.skip = float(equal), float(mistake), beta, float(skip)
        self.abstain = float(abstain)
        self.latency, self.concurrency = float(latency), int(concurrency)
        self.rng = np.random.default_rng(seed)
        self.noise_counts = {"skipped": 0, "equal": 0, "flipped": 0, "unseen": 0, "abstained": 0}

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
        abstained = np.zeros(n, bool)
        if self.mistake > 0:
            flip = self.rng.random(n) < self.mistake
            if self.abstain > 0:     # drawn only then: without it the stream is the plain flip model's
                abstained = flip & (self.rng.random(n) < self.abstain)
                flip &= ~abstained
            labels = np.where(flip, 1 - labels, labels).astype(np.int8)
        else:
            flip = np.zeros(n, bool)
        equal = (sa == sb) & (np.abs(pa - pb) <= self.equal)
        skipped = ~sa & ~sb & (np.maximum(pa, pb) < self.skip)
        unseen = (self.look_alike(n, sa, sb, view_a, view_b) if self.rule == "visible"
                  else np.zeros(n, bool)) & ~equal & ~skipped
        no_pref = equal | skipped | unseen
        abstained &= ~no_pref
        labels[no_pref | abstained] = -1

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
            self.noise_counts["abstained"] += int(abstained.sum())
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
                  "oracle_like": self.oracle_like, "mistake": self.mistake, "abstain": self.abstain, "beta": self.beta,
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
                   help="oracle: 'visible' (a VLM's stand-in: -1 where the frames look alike; docs/learning.md) or "
                        "'progress' (every pair by the privileged progress)")
    g.add_argument("--oracle-visible-dist", type=float, default=0.02,
                   help="oracle, 'visible' rule: gripper-object distances closer than this (m) look alike (default 0.02)")
    g.add_argument("--oracle-equal", type=float, default=0.0,
                   help="oracle: -1 (no preference) when both states have the same success and their progress differs by at most this")
    g.add_argument("--oracle-mistake", type=float, default=0.0, help="oracle: probability of flipping a label (BPref 'mistake')")
    g.add_argument("--oracle-abstain", type=float, default=0.0, metavar="SHARE",
                   help="oracle: the share of its mistakes (--oracle-mistake, --oracle-like) answered -1 (no "
                        "preference, dropped in training) instead of flipped; a benchmark counting -1 as wrong "
                        "sees the same accuracy (default 0: every mistake a flip)")
    g.add_argument("--oracle-beta", type=float, default=None,
                   help="oracle: Boltzmann rationality; prefer the second with prob. sigmoid(beta*(u2-u1)), u = progress + success (default: perfectly rational)")
    g.add_argument("--oracle-skip", type=float, default=0.0,
                   help="oracle: -1 when neither state succeeded and both progress values are below this (BPref 'skip')")
    g.add_argument("--oracle-latency", type=float, default=0.0,
                   help="oracle: simulated seconds per request (requests overlap --vlm-concurrency at a time)")
    g.add_argument("--oracle-like", choices=sorted(ORACLE_LIKE), default=None,
                   help="oracle: flip labels at this VLM's measured error rate for --prompt (gemma-3-12b: 0.349 with one)")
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
            abstain=oracle_abstain(args),
        )
    if kind == "vlm":
        if like is not None:
            raise ValueError("--oracle-like is a setting of the scripted oracle; drop it with --labeler vlm")
        return _make_vlm_labeler(args, goal_phrase, run_dir)
    raise ValueError(f"unknown labeller {kind!r} (choose oracle or vlm)")


def oracle_abstain(args) -> float:
    """``--oracle-abstain``, checked against the mistakes it splits: a share of mistakes needs
    some (``--oracle-mistake`` or ``--oracle-like``)."""
    a = float(getattr(args, "oracle_abstain", 0.0) or 0.0)
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"--oracle-abstain must be a share of the mistakes in [0, 1], got {a}")
    if a > 0 and oracle_mistake(args) == 0:
        raise ValueError("--oracle-abstain splits the oracle's mistakes into flips and -1 answers; it needs "
                         "--oracle-mistake or --oracle-like")
    return a


def oracle_mistake(args) -> float:
    """The oracle's flip rate that ``args`` ask for: the ``--oracle-like`` preset's rate for
    ``--prompt``, else ``--oracle-mistake``. A preset with other noise flags is refused (the
    preset's accuracy holds for the plain flip model only); ``--oracle-abstain`` goes with a
    preset, as it leaves the benchmark's accuracy as it is.)"""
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
                   help="VLM: OpenAI-compatible API (OpenRouter; vLLM http://localhost:8000/v1; Ollama http://localhost:11434/v1)")
    g.add_argument("--vlm-model", default=DEFAULT_MODEL, help="VLM: model id, e.g. google/gemma-3-12b-it or openai/gpt-4.1-mini")
    g.add_argument("--prompt", choices=["one", "two"], default="one",
                   help="'one' request per comparison (RAPID) or 'two', analysis then label (RL-VLM-F); the oracle counts calls by it")
    g.add_argument("--vlm-concurrency", type=int, default=40, help="VLM: requests in flight at once (also the oracle's simulated concurrency)")
    g.add_argument("--vlm-timeout", type=float, default=20.0, help="VLM: seconds to wait for a response (connect and each read)")
    g.add_argument("--vlm-retries", type=int, default=3, help="VLM: retries of a request after 408/429/5xx/timeouts/connection errors/error bodies")
    g.add_argument("--vlm-backoff", type=float, default=1.0, help="VLM: first retry delay in seconds (doubles each retry, with jitter) when no Retry-After")
    g.add_argument("--vlm-max-wait", type=float, default=60.0, help="VLM: longest single wait before a retry, Retry-After included")
    g.add_argument("--vlm-breaker", type=int, default=10,
                   help="VLM: stop the run after this many comparisons in a row failed (circuit breaker)")
    g.add_argument("--vlm-max-calls", type=int, default=0, help="VLM: stop the run cleanly before more HTTP requests than this (0 = no cap)")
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
                   help="VLM: the environment variable holding the API key (never a flag, never written anywhere)")
    g.add_argument("--label-cache", default=None,
                   help="VLM: on-disk label cache (default <run dir>/label_cache); share one across runs to never pay twice")


def _make_vlm_labeler(args, goal_phrase, run_dir):
    from vlm_labeler import VLMLabeler   # the HTTP client: only a VLM run needs it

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
