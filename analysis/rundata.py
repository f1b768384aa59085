"""Reading run directories and VLM-benchmark results for the scripts in analysis/.

A run directory (written by ``train/rapid.py``; README.md, "Where results go") holds

    config.json    every resolved flag: ``config`` (preset name), ``env``, ``seed``, ``num_envs``,
                   ``prompt``, ``stability``, ``sampling``, ``sample_features``, ``feature_res``, ...
    metrics.jsonl  one line per evaluation: ``env_steps``, ``wall_s``, ``success``,
                   ``labeler_calls``, ``vlm_calls`` (newer runs), ``labels``, ``frozen``, ...
    events.jsonl   label rounds, ``{"event": "freeze", "env_steps": N}``, ...
    summary.json   at the end: ``final_success``, ``wall_s``, ``labeler_calls``, ``freeze_step``,
                   ``complete``, ...

Two call counts: ``labeler_calls`` (the labeller's own requests: a VLM's HTTP requests, or one
per pair for the scripted oracle) and ``vlm_calls`` (the API calls a VLM made, or would have made
in the oracle's place: two per comparison under the two-stage prompt). Runs written before
rapid.py recorded ``vlm_calls`` get it from what they do record: a VLM run's ``labeler_calls``, an
oracle run's ``labeler_calls`` (one per comparison) times the requests per comparison of its
``prompt`` (2 for ``two``, else 1).

Nothing here invents a number: a key a run does not have is ``None`` and shows as a missing cell.
A JSON-lines file whose last line is torn (a run killed mid-write) is read up to its last whole
line, with a warning.

This module is imported by ``make_tables.py`` and ``make_figures.py`` (which put analysis/ on
``sys.path``); it has no command line of its own.
"""

from __future__ import annotations

import gzip
import json
import math
import pathlib
import statistics
import warnings
from dataclasses import dataclass, field

ANALYSIS_DIR = pathlib.Path(__file__).resolve().parent
PAPER_FILE = ANALYSIS_DIR / "paper_numbers.json"

# the paper's ablation presets in the order of its tables
PRESETS = ("C1", "C2", "C3", "C4", "C5", "C3-two")
# the five tasks in the order of the paper's tables
TASKS = ("FrankaOpenDrawer-v0", "FrankaOpenWindow-v0", "FrankaPushButton-v0", "FrankaSoccer-v0",
         "FrankaSweepInto-v0")
TASK_SHORT = {"FrankaOpenDrawer-v0": "Open Drawer", "FrankaOpenWindow-v0": "Open Window",
              "FrankaPushButton-v0": "Push Button", "FrankaSoccer-v0": "Soccer",
              "FrankaSweepInto-v0": "Sweep Into"}
# a labelled pair whose two sides' env progress differ by less than this is a near tie (the threshold
# of the oracle's --oracle-equal that docs/study.md uses): the two images hardly differ in the task
NEAR_TIE = 0.02
# the representative-sampling features of the paper's sampling ablation (the first is C5's default)
FEATURE_VARIANTS = ("16 px", "32 px", "64 px", "encoder")
DEFAULT_FEATURE = "16 px"
LAST_EVALS = 10  # final success of a run: mean success of its last 10 evaluations


class TruncatedFileWarning(UserWarning):
    """A JSON-lines file ended in a torn or unreadable line; it was read up to the last whole line."""


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------
def read_json(path: pathlib.Path) -> dict | None:
    """A JSON file, or None when it is missing or unreadable (with a warning for the latter)."""
    path = pathlib.Path(path)
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        warnings.warn(f"{path}: not valid JSON ({exc}); ignored", TruncatedFileWarning, stacklevel=2)
        return None


def read_jsonl(path: pathlib.Path) -> tuple[list[dict], list[str]]:
    """The records of a JSON-lines file and the warnings met reading it.

    Lines are read in order up to the last whole line: a last line without its newline that does
    not parse (a writer killed mid-line) is dropped, and so is every line from the first unreadable
    one on (nothing after a corrupt spot is trusted). Each such case gives one warning.

    A file kept gzip-compressed (``labels.jsonl.gz`` beside no ``labels.jsonl``, as committed
    results store their larger files) is read the same; asking for either name finds it."""
    path = pathlib.Path(path)
    if not path.exists():
        other = path.with_name(path.name[:-3]) if path.name.endswith(".gz") else path.with_name(path.name + ".gz")
        if not other.exists():
            return [], []
        path = other
    raw = path.read_bytes()
    if path.name.endswith(".gz"):
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:     # not gzip, or cut off: nothing in it is trusted
            note = f"{path}: not a whole gzip file ({exc}); nothing read"
            warnings.warn(note, TruncatedFileWarning, stacklevel=2)
            return [], [note]
    records, notes = [], []
    lines = raw.split(b"\n")
    ends_whole = raw.endswith(b"\n") or not raw
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        last = i == len(lines) - 1
        try:
            rec = json.loads(line.decode())
        except (json.JSONDecodeError, UnicodeDecodeError):
            where = "its last line is torn" if last and not ends_whole else f"line {i + 1} is unreadable"
            notes.append(f"{path}: {where}; read the {len(records)} whole line(s) before it")
            break
        if not isinstance(rec, dict):
            notes.append(f"{path}: line {i + 1} is not a JSON object; read the {len(records)} line(s) before it")
            break
        records.append(rec)
    for note in notes:
        warnings.warn(note, TruncatedFileWarning, stacklevel=2)
    return records, notes


# --------------------------------------------------------------------------------------------
# one run
# --------------------------------------------------------------------------------------------
def _number(value) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def pair_facts(recs: list[dict]) -> dict:
    """Labelled pairs (labels.jsonl records with ``progress_a``, ``progress_b`` and ``label``) read
    against the env's progress: ``pairs``; ``answered`` (0 or 1, not -1); ``agree``, the share of the
    answered pairs of unequal progress whose label names the side of higher progress (label 0: the
    first), None when there is none; ``near_ties``, the share of pairs whose two sides' progress differ
    by less than ``NEAR_TIE``; ``median_gap``, the median progress difference; ``success_shown``, the
    share of the answered pairs with a successful state on either side (a reward frozen before any
    such pair was answered has never been told what the goal looks like), None when none was
    answered or the records carry no ``success_a``/``success_b``."""
    gaps = sorted(abs(float(r["progress_a"]) - float(r["progress_b"])) for r in recs)
    answered = [r for r in recs if r.get("label") in (0, 1)]
    ordered = [r for r in answered if float(r["progress_a"]) != float(r["progress_b"])]
    agree = [(r["label"] == 0) == (float(r["progress_a"]) > float(r["progress_b"])) for r in ordered]
    mid = len(gaps) // 2
    with_success = [r for r in answered if "success_a" in r and "success_b" in r]
    shown = (sum(bool(r["success_a"]) or bool(r["success_b"]) for r in with_success) / len(with_success)
             if with_success else None)
    return {"pairs": len(recs), "answered": len(answered), "success_shown": shown,
            "agree": sum(agree) / len(agree) if agree else None,
            "near_ties": sum(g < NEAR_TIE for g in gaps) / len(gaps) if gaps else None,
            "median_gap": (gaps[mid] if len(gaps) % 2 else 0.5 * (gaps[mid - 1] + gaps[mid])) if gaps else None}


@dataclass
class Run:
    path: pathlib.Path
    config: dict
    summary: dict | None
    metrics: list[dict]
    events: list[dict]
    notes: list[str] = field(default_factory=list)   # warnings met reading the run
    card: dict | None = None                         # card.json: the card stated for a run that predates device_name
    label: str = ""                                  # the group name in tables (see assign_labels)
    _labels: list[dict] | None = field(default=None, repr=False)   # labels.jsonl, read on first use

    # -- what the run is
    def _get(self, key):
        if key in self.config:
            return self.config[key]
        return (self.summary or {}).get(key)

    @property
    def env(self) -> str | None:
        return self._get("env")

    @property
    def config_name(self) -> str:
        return str(self._get("config") or "unnamed")

    @property
    def seed(self):
        return self._get("seed")

    @property
    def num_envs(self):
        return self.config.get("num_envs")

    @property
    def prompt(self):
        return self.config.get("prompt")

    @property
    def acted_on_host(self) -> bool:
        """The policy acted on the host with the actor's weights of two update calls ago
        (``--act-on-host``, config.json ``speed.act_on_host``; beyond the paper, a speed setting for
        one-env runs on the CPU backend): the same configuration, its acting policy two updates
        behind; the tables name such runs in a note rather than give them rows of their own."""
        return bool((self.config.get("speed") or {}).get("act_on_host"))

    @property
    def stacked_updates(self) -> bool:
        """The run's SAC updates ran as one stacked update with the other members of its
        train/group.py process (``--stacked-updates``, config.json ``group.stacked_updates``)."""
        return bool((self.config.get("group") or {}).get("stacked_updates"))

    @property
    def privileged(self) -> bool:
        """SAC learned from the env's own progress (``--reward privileged``, the upper bound): no
        labels, so no query sampling and no stability stopping took part."""
        return self.config.get("reward") == "privileged"

    @property
    def stability(self):
        return None if self.privileged else self.config.get("stability")

    @property
    def sampling(self):
        return None if self.privileged else self.config.get("sampling")

    @property
    def feature(self) -> str | None:
        """The representative-sampling feature ('16 px', '32 px', '64 px', 'encoder'), or None when
        the run does not use representative sampling (or does not say which)."""
        if self.sampling != "representative":
            return None
        kind = self.config.get("sample_features")
        if kind == "encoder":
            return "encoder"
        if kind == "pixels":
            res = self.config.get("feature_res")
            return f"{res} px" if res is not None else None
        return None

    @property
    def variant(self) -> str | None:
        """The changes of the paper's method beyond it that the run makes ('freeze guard 0.55':
        ``--freeze-guard``; 'noise-aware loss 0.35': ``--reward-label-noise``; "freeze at 700 labels' worth":
        ``--freeze-min-worth``; 'early stop 0.651': a ``--reward-early-stop`` other than the paper's
        0.97; 'pessimism 1': ``--reward-pessimism``), or None; such runs
        are never pooled with the paper's configuration."""
        if self.privileged:
            return None
        parts = []
        guard = _number(self.config.get("freeze_guard"))
        if guard is not None:
            parts.append(f"freeze guard {guard:g}")
        eps = _number(self.config.get("reward_label_noise"))
        if eps:
            parts.append(f"noise-aware loss {eps:g}")
        worth = _number(self.config.get("freeze_min_worth"))
        if worth is not None:
            parts.append(f"freeze at {worth:g} labels' worth")
        stop = _number(self.config.get("reward_early_stop"))
        if stop is not None and stop != 0.97:      # the paper's round stop is at train accuracy 0.97
            parts.append(f"early stop {stop:g}")
        k = _number(self.config.get("reward_pessimism"))
        if k:
            parts.append(f"pessimism {k:g}")
        return ", ".join(parts) or None

    # -- what the run says
    @property
    def successes(self) -> list[float]:
        return [x for x in (_number(m.get("success")) for m in self.metrics) if x is not None]

    @property
    def final_success(self) -> float | None:
        """Mean success of the last 10 evaluations in metrics.jsonl (the summary's value when the
        run has no evaluation lines)."""
        s = self.successes
        if s:
            return sum(s[-LAST_EVALS:]) / len(s[-LAST_EVALS:])
        return _number((self.summary or {}).get("final_success"))

    @property
    def device(self) -> str:
        """The card (or CPU) the run ran on: config.json's ``device_name`` (runs since 2026-12-23),
        else the one stated in ``card.json`` when the run was collected (``collect_runs.py --card``),
        else only the device type."""
        name = self.config.get("device_name") or (self.card or {}).get("device_name")
        if name:
            return str(name)
        kind = self.config.get("device_resolved") or self.config.get("device")
        return f"{kind}, card not recorded" if kind else "device not recorded"

    @property
    def device_type(self) -> str | None:
        """'cuda' or 'cpu' (config.json's resolved device, without its index), or None."""
        kind = self.config.get("device_resolved") or self.config.get("device")
        return str(kind).split(":")[0] if kind else None

    @property
    def card_processes_recorded(self) -> int | None:
        """The most GPU processes seen on the run's card while it ran (rapid.py samples them since
        2026-12-24: summary.json ``card_processes``), or None."""
        rec = (self.summary or {}).get("card_processes") or {}
        return int(rec["max"]) if rec.get("samples") and _number(rec.get("max")) is not None else None

    @property
    def group_size(self) -> int:
        """How many runs made up the run's process (train/group.py), else 1: the members that
        stepped beside it on average (summary.json ``group.members_stepping_mean``, rounded; less
        than the group's size once members left; or as stated when collected, card.json
        ``group_members``), else the group's size (config.json ``group``)."""
        share = _number(((self.summary or {}).get("group") or {}).get("members_stepping_mean"))
        if share is None:      # stated when collected (collect_runs.py --group-members)
            share = _number((self.card or {}).get("group_members"))
        if share is not None:
            return max(1, int(share + 0.5))
        size = _number((self.config.get("group") or {}).get("size"))
        return int(size) if size is not None else 1

    @property
    def runs_on_card(self) -> int | None:
        """How many runs shared the run's card (itself included): the GPU processes on it,
        recorded, else as stated in card.json (``collect_runs.py --runs-at-once``), times the
        runs of the run's own process (``group_size``; other processes counted as groups of that
        size); None when the processes are unknown (a CPU run: None). A count of runs stated when
        collected (card.json ``runs_on_card``, ``collect_runs.py --runs-on-card``) comes first: the
        processes cannot tell a group beside single runs from groups alone."""
        exact = _number((self.card or {}).get("runs_on_card"))
        if exact is not None:
            return int(exact)
        rec = self.card_processes_recorded
        if rec is None:
            stated = _number((self.card or {}).get("processes_max"))
            rec = int(stated) if stated is not None else None
        return None if rec is None else rec * self.group_size

    @property
    def total_steps(self) -> float | None:
        """The run's planned length (``--total-steps`` in config.json), else the env steps it made."""
        planned = _number(self.config.get("total_steps"))
        return planned if planned is not None else self.env_steps

    def success_at(self, steps: float) -> float | None:
        """Final success as if the run had ended at ``steps`` env steps: the mean success of its
        last 10 evaluations at or before ``steps`` (None without one)."""
        s = [x for x in (_number(m.get("success")) for m in self.metrics
                         if (_number(m.get("env_steps")) or 0) <= steps) if x is not None]
        return sum(s[-LAST_EVALS:]) / len(s[-LAST_EVALS:]) if s else None

    def success_profile(self, skip: float = 0.1, high: float = 0.8, low: float = 0.3) -> dict | None:
        """How the run's success went between evaluations, beside the final value: ``mean`` over
        every evaluation; over those after the first ``skip`` of the run's length (``after``,
        ``evals_after``), the ``mean_after`` and the shares at ``high`` or more (``share_high``)
        and at ``low`` or less (``share_low``). A run that learned and keeps it has share_low ~0; one
        whose success comes and goes (a reward that keeps moving) has both shares large.
        ``reward_low`` and ``reward_high``: the mean ``reward_recent_mean`` (the rewards SAC was
        given for the transitions since the previous evaluation) over those late evaluations at
        ``low`` or less and at ``high`` or more (None without one): a dip whose own behaviour the
        reward ranked as high as the successes' is the policy gaming the reward; one it ranked low
        is the policy losing what it had. None without evaluations."""
        pts = [(s, x, _number(m.get("reward_recent_mean")))
               for s, x, m in ((_number(m.get("env_steps")), _number(m.get("success")), m) for m in self.metrics)
               if s is not None and x is not None]
        if not pts:
            return None
        cut = skip * (self.total_steps or max(s for s, _, _ in pts))
        late = [(x, g) for s, x, g in pts if s > cut]
        out = {"evals": len(pts), "mean": sum(x for _, x, _ in pts) / len(pts), "after": cut, "evals_after": len(late),
               "mean_after": None, "share_high": None, "share_low": None, "reward_low": None, "reward_high": None}
        if late:
            xs = [x for x, _ in late]
            lows = [g for x, g in late if x <= low + 1e-9 and g is not None]
            highs = [g for x, g in late if x >= high - 1e-9 and g is not None]
            out.update(mean_after=sum(xs) / len(xs), share_high=sum(x >= high - 1e-9 for x in xs) / len(xs),
                       share_low=sum(x <= low + 1e-9 for x in xs) / len(xs),
                       reward_low=sum(lows) / len(lows) if lows else None,
                       reward_high=sum(highs) / len(highs) if highs else None)
        return out

    def relabel_pearson(self, skip: float = 0.1) -> list[float]:
        """The r between the buffer's rewards before and after each relabelling (``relabel_change``
        of events.jsonl, runs since 2026-12-24f), for the trained updates after the first ``skip``
        of the run and up to the freeze: how far each round moved the reward SAC trains on."""
        cut = skip * (self.total_steps or 0)
        fs = self.freeze_step
        out = []
        for e in self.events:
            if e.get("event") != "reward_update" or (e.get("reward_train") or {}).get("trained") is False:
                continue          # an untrained round relabels with the model that scored the buffer
            steps = _number(e.get("env_steps")) or 0
            r = _number((e.get("relabel_change") or {}).get("pearson"))
            if r is not None and steps > cut and (fs is None or steps <= fs):
                out.append(r)
        return out

    def _last(self, key: str) -> float | None:
        """The summary's value, else the last evaluation line's."""
        if self.summary is not None and _number(self.summary.get(key)) is not None:
            return _number(self.summary[key])
        for m in reversed(self.metrics):
            if _number(m.get(key)) is not None:
                return _number(m[key])
        return None

    @property
    def wall_s(self) -> float | None:
        return self._last("wall_s")

    @property
    def wall_h(self) -> float | None:
        return None if self.wall_s is None else self.wall_s / 3600.0

    @property
    def labeler_calls(self) -> float | None:
        return self._last("labeler_calls")

    @property
    def env_steps(self) -> float | None:
        return self._last("env_steps")

    @property
    def labeller(self) -> str:
        """Who labelled: the VLM's model id, 'oracle-like NAME', or 'oracle' with its noise flags."""
        return labeller_name(self.config)

    @property
    def vlm_calls_factor(self) -> int:
        """VLM API calls per labeller call, for runs that do not record ``vlm_calls``: 1 for a VLM
        (its calls are API calls), the prompt's requests per comparison for the oracle."""
        if self.config.get("labeler", "oracle") == "oracle":
            return 2 if self.config.get("prompt", "one") == "two" else 1
        return 1

    def vlm_calls_of(self, record: dict | None) -> float | None:
        """``vlm_calls`` of a metrics line or summary, else derived from its ``labeler_calls``."""
        if record is None:
            return None
        if _number(record.get("vlm_calls")) is not None:
            return _number(record["vlm_calls"])
        calls = _number(record.get("labeler_calls"))
        return None if calls is None else calls * self.vlm_calls_factor

    @property
    def vlm_calls(self) -> float | None:
        """API calls a VLM made, or would have made in the oracle's place (see the module doc)."""
        v = self.vlm_calls_of(self.summary)
        if v is not None:
            return v
        for m in reversed(self.metrics):
            v = self.vlm_calls_of(m)
            if v is not None:
                return v
        return None

    @property
    def vlm_calls_recorded(self) -> bool:
        """True when the run itself records ``vlm_calls`` (not derived)."""
        return any(_number(r.get("vlm_calls")) is not None for r in [self.summary or {}, *self.metrics])

    @property
    def freeze_step(self) -> int | None:
        """The env step of the reward freeze: summary.json's ``freeze_step``, else the freeze event."""
        if self.summary is not None and self.summary.get("freeze_step") is not None:
            return int(self.summary["freeze_step"])
        for e in self.events:
            if e.get("event") == "freeze" and _number(e.get("env_steps")) is not None:
                return int(e["env_steps"])
        return None

    def success_around_freeze(self) -> dict | None:
        """The evaluations' success on either side of the reward freeze: ``before`` (the last
        evaluation before it: what the policy could do when the reward stopped learning),
        ``first_after``, ``lowest_after`` (None where that side has no evaluation); None when the
        run did not freeze. An evaluation counts as after the freeze by its ``frozen`` flag where
        every evaluation records one, else by its env step (at or past the freeze step)."""
        fs = self.freeze_step
        if fs is None:
            return None
        evals = [m for m in self.metrics if _number(m.get("success")) is not None]
        has_flag = bool(evals) and all(isinstance(m.get("frozen"), bool) for m in evals)
        after_freeze = (lambda m: m["frozen"]) if has_flag else (lambda m: (_number(m.get("env_steps")) or -1) >= fs)
        before = [m for m in evals if not after_freeze(m)]
        after = [m for m in evals if after_freeze(m)]
        return {"before": float(before[-1]["success"]) if before else None,
                "first_after": float(after[0]["success"]) if after else None,
                "lowest_after": min(float(m["success"]) for m in after) if after else None}

    @property
    def frozen_reward_r(self) -> float | None:
        """How well the frozen reward tracked the task: the Pearson r of the replay buffer's
        rewards with the env's progress after the last reward update at or before the freeze
        (events.jsonl ``reward_update`` ``buffer_reward.pearson_progress``), or None (no freeze,
        or runs that do not record it)."""
        return self._last_update_before_freeze(lambda e: (e.get("buffer_reward") or {}).get("pearson_progress"))

    @property
    def frozen_reward_heldout_acc(self) -> float | None:
        """How well the frozen reward agreed with the labeller on labels it had not trained on:
        events.jsonl ``reward_update`` ``new_labels.acc`` (the reward before a round's update,
        scored on that round's answers) at the last update at or before the freeze; None (no
        freeze, or runs from before it was recorded). Unlike :attr:`frozen_reward_r` it needs
        no privileged progress."""
        return self._last_update_before_freeze(lambda e: (e.get("new_labels") or {}).get("acc"))

    @property
    def labels(self) -> list[dict]:
        """The labelled pairs (labels.jsonl, or labels.jsonl.gz as committed results keep it), read on
        first use; [] when the run directory has none."""
        if self._labels is None:
            records, notes = read_jsonl(self.path / "labels.jsonl")
            self._labels = records
            self.notes.extend(notes)
        return self._labels

    def _labels_with_progress(self, up_to_freeze: bool = True) -> list[dict]:
        fs = self.freeze_step if up_to_freeze else None
        return [r for r in self.labels
                if _number(r.get("progress_a")) is not None and _number(r.get("progress_b")) is not None
                and (fs is None or (_number(r.get("env_steps")) or 0) <= fs)]

    def label_facts(self) -> dict | None:
        """What the labeller was asked and answered up to the freeze (all rounds when the run never
        froze), from the env's progress of each side that labels.jsonl records (:func:`pair_facts`).
        None when the run has no labels with progress (an older run, or one not collected with them)."""
        recs = self._labels_with_progress()
        return pair_facts(recs) if recs else None

    def label_rounds(self) -> list[dict]:
        """:func:`pair_facts` per label round, every round of the run (after the freeze too, where
        a run asked on), each with its ``round`` and ``env_steps``; [] without labels."""
        by_round: dict = {}
        for r in self._labels_with_progress(up_to_freeze=False):
            by_round.setdefault(r.get("round"), []).append(r)
        out = []
        for k, recs in by_round.items():
            steps = [s for s in (_number(r.get("env_steps")) for r in recs) if s is not None]
            out.append({"round": k, "env_steps": max(steps) if steps else None, **pair_facts(recs)})
        return sorted(out, key=lambda x: (x["env_steps"] is None, x["env_steps"] or 0))

    @property
    def frozen_reward_progress_acc(self) -> float | None:
        """Privileged, like :attr:`frozen_reward_r`: how often the frozen reward ordered the last
        round's new pairs as the env's progress does (near ties left out; events.jsonl
        ``new_labels.progress_acc``, runs since 2026-12-24b), at the last update up to the freeze."""
        return self._last_update_before_freeze(lambda e: (e.get("new_labels") or {}).get("progress_acc"))

    @property
    def label_flip_rate(self) -> float | None:
        """The rate at which the run's labeller flips an answer at random, where that is known: an
        oracle's (its ``--oracle-like`` preset's rate for the run's prompt, else ``--oracle-mistake``;
        0 for the noiseless one), among its answered labels (less under ``--oracle-abstain``). None for a VLM (whether its mistakes are random is not known), for
        an oracle whose mistakes depend on the pair (``--oracle-beta``) and for the privileged bound."""
        c = self.config
        if c.get("reward") == "privileged" or c.get("labeler", "oracle") != "oracle" \
                or c.get("oracle_beta") not in (None, 0, 0.0):
            return None
        try:
            lab = train_module("labelers")
            m = (lab.oracle_like_mistake(str(c["oracle_like"]), str(c.get("prompt", "one"))) if c.get("oracle_like")
                 else _number(c.get("oracle_mistake")) or 0.0)
            # among the answered labels, the only ones trained on (--oracle-abstain: some mistakes are -1)
            return lab.answered_flip_rate(m, _number(c.get("oracle_abstain")) or 0.0)
        except (ImportError, ValueError):
            return None

    def reward_fit(self) -> dict | None:
        """How the learned reward went over the run, up to its freeze (the whole run without one),
        from events.jsonl's trained ``reward_update`` events: ``updates``; ``peak_r`` and
        ``peak_steps`` (the best Pearson r of the replay buffer's rewards with the env's progress,
        ``buffer_reward.pearson_progress``, and when); at the last update ``last_r``, ``last_acc``
        and ``last_loss`` (the round's train accuracy and loss, ``reward_train``), ``last_pairs``
        and ``last_steps``. None for a run without trained updates (the privileged bound, older
        runs)."""
        fs = self.freeze_step
        ups = [e for e in self.events if e.get("event") == "reward_update"
               and _number((e.get("reward_train") or {}).get("acc")) is not None
               and (fs is None or (_number(e.get("env_steps")) or 0) <= fs)]
        if not ups:
            return None
        r_of = lambda e: _number((e.get("buffer_reward") or {}).get("pearson_progress"))  # noqa: E731
        last, train = ups[-1], ups[-1]["reward_train"]
        out = {"updates": len(ups), "last_steps": _number(last.get("env_steps")), "last_r": r_of(last),
               "last_acc": _number(train.get("acc")), "last_loss": _number(train.get("loss")),
               "last_pairs": _number(train.get("pairs")), "peak_r": None, "peak_steps": None}
        with_r = [e for e in ups if r_of(e) is not None]
        if with_r:
            peak = max(with_r, key=r_of)
            out.update(peak_r=r_of(peak), peak_steps=_number(peak.get("env_steps")))
        return out

    def reward_track(self) -> list[dict]:
        """The learned reward round by round, from events.jsonl's trained ``reward_update`` events
        (after the freeze there are none): per update ``env_steps``; ``r``, the Pearson r of the replay
        buffer's rewards with the env's progress (``buffer_reward.pearson_progress``; privileged, and
        moved by what the buffer holds); and on the round's new labels, scored by the reward before it
        trained on them (``new_labels``): ``new_pairs`` and ``new_acc``, how often it ordered them as
        the labeller answered (label-free; chance 0.5), ``progress_pairs`` and ``progress_acc``, how
        often it ordered those of unequal progress as the env's progress does (privileged; runs since
        2026-12-24b). A value a run does not record is None; [] without trained updates."""
        out = []
        for e in self.events:
            if e.get("event") != "reward_update" or _number((e.get("reward_train") or {}).get("acc")) is None:
                continue
            new = e.get("new_labels") or {}
            out.append({"env_steps": _number(e.get("env_steps")),
                        "r": _number((e.get("buffer_reward") or {}).get("pearson_progress")),
                        "new_pairs": _number(new.get("pairs")), "new_acc": _number(new.get("acc")),
                        "progress_pairs": _number(new.get("progress_pairs")),
                        "progress_acc": _number(new.get("progress_acc"))})
        return out

    @property
    def label_worth(self) -> float | None:
        """What the labels the reward last trained on (up to the freeze; :meth:`reward_fit`'s
        ``last_pairs``) carry, counted in noiseless labels: their number times
        :func:`flip_information_ratio` of the labeller's flip rate. None where either is unknown (a
        VLM, the privileged bound, a run without trained updates)."""
        rate, fit = self.label_flip_rate, self.reward_fit()
        if rate is None or fit is None or fit["last_pairs"] is None:
            return None
        return fit["last_pairs"] * flip_information_ratio(rate)

    def _last_update_before_freeze(self, read) -> float | None:
        fs = self.freeze_step
        if fs is None:
            return None
        r = None
        for e in self.events:
            if e.get("event") == "reward_update" and (_number(e.get("env_steps")) or 0) <= fs:
                value = _number(read(e))
                r = value if value is not None else r
        return r

    @property
    def complete(self) -> bool:
        return bool(self.summary is not None and self.summary.get("complete") is True)

    def incomplete_reason(self) -> str | None:
        if self.summary is None:
            return "no summary.json (still running or killed)"
        if self.summary.get("complete") is not True:
            why = self.summary.get("stopped_reason")
            return f"stopped early{': ' + str(why) if why else ''}"
        if self.notes:
            return "metrics.jsonl truncated"
        return None

    def describe(self) -> str:
        return f"{self.env} {self.label} seed {self.seed} ({self.path})"


def group(runs, key) -> dict:
    """``runs`` by ``key(run)``, in the order the keys first appear."""
    out: dict = {}
    for r in runs:
        out.setdefault(key(r), []).append(r)
    return out


def timed_runs(runs) -> list:
    """The runs of one group (a configuration, or a task and configuration) whose wall clock a time
    statistic pools: those on a GPU where the group has any, else all of them. A run on a CPU takes
    hours where the card's take minutes (a 200k C1 on a 2-core machine: ~2.5 h, on a lent card
    ~0.35 h), so pooling both would make the group's time a statement about the mix;
    ``cpu_time_note`` names the runs it leaves out."""
    runs = list(runs)
    gpu = [r for r in runs if r.device_type == "cuda"]
    return gpu if gpu else runs


def cpu_time_note(groups: dict) -> str | None:
    """A footnote naming the runs ``timed_runs`` leaves out of each group's time (``groups``: name ->
    runs), where they ran and how long they took; None when it leaves out none."""
    parts = []
    for name, g in groups.items():
        kept = {id(r) for r in timed_runs(g)}
        for r in g:
            if id(r) not in kept:
                h = r.wall_h
                parts.append(f"{name} {r.env} seed {r.seed} on {r.device}" + ("" if h is None else f", {h:.2f} h"))
    if not parts:
        return None
    return ("Time pools the runs on a GPU where a configuration has any; its runs on a CPU are left out "
            "of it: " + "; ".join(parts) + ".")


def devices(runs) -> str:
    """The cards (or CPUs) of ``runs``, for a figure's title: '' without runs."""
    return ", ".join(sorted({r.device for r in runs}))


def load_run(path: pathlib.Path) -> Run:
    path = pathlib.Path(path)
    config = read_json(path / "config.json") or {}
    summary = read_json(path / "summary.json")
    metrics, n1 = read_jsonl(path / "metrics.jsonl")
    events, n2 = read_jsonl(path / "events.jsonl")
    return Run(path=path, config=config, summary=summary, metrics=metrics, events=events, notes=n1 + n2,
               card=read_json(path / CARD_FILE))


def is_run_dir(path: pathlib.Path) -> bool:
    return (path / "config.json").is_file() and ((path / "metrics.jsonl").exists() or (path / "summary.json").exists())


def find_run_dirs(roots) -> list[pathlib.Path]:
    """Every run directory under ``roots`` (a root may itself be one), sorted, each once."""
    found = set()
    for root in roots:
        root = pathlib.Path(root)
        if not root.exists():
            continue
        if is_run_dir(root):
            found.add(root.resolve())
        for cfg in root.rglob("config.json"):
            if is_run_dir(cfg.parent):
                found.add(cfg.parent.resolve())
    return sorted(found)


def load_runs(roots) -> list[Run]:
    runs = [load_run(p) for p in find_run_dirs(roots)]
    runs = [r for r in runs if r.env is not None]
    assign_labels(runs)
    return runs


def _signature(run: Run) -> str:
    parts = []
    if run.num_envs is not None:
        parts.append(f"{run.num_envs} env" + ("s" if run.num_envs != 1 else ""))
    if run.prompt is not None:
        parts.append(f"prompt {run.prompt}")
    if run.stability is not None:
        parts.append("stability" if run.stability else "no stability")
    if run.sampling is not None:
        parts.append(str(run.sampling))
    return ", ".join(parts)


def assign_labels(runs: list[Run]) -> None:
    """The group name of each run: its preset name (C1..C5, C3-two); a C5-style run with other
    sampling features than the default gets them appended ("C5 (32 px)"); a run of no preset
    ("baseline", "custom", ...) keeps its name, with its component flags appended when runs of the
    same name differ in them. Runs of one name with different labellers are never pooled: each
    gets its labeller appended ("C5 [oracle]", "C5 [oracle-like gemma-3-12b]"); so does the
    privileged bound always ("C5 [privileged progress]"). A run with ``--freeze-guard A`` (beyond the
    paper) gets "(freeze guard A)", one with ``--reward-label-noise E`` "(noise-aware loss E)"."""
    by_name: dict[str, set] = {}
    labellers: dict[str, set] = {}
    for r in runs:
        by_name.setdefault(r.config_name, set()).add(_signature(r))
        labellers.setdefault(r.config_name, set()).add(r.labeller)
    for r in runs:
        name = r.config_name
        if name not in PRESETS and len(by_name[name]) > 1:
            name = f"{name} [{_signature(r)}]"
        if len(labellers[r.config_name]) > 1 or r.privileged:      # the bound is never the preset's row
            name = f"{name} [{r.labeller}]"
        feat = r.feature
        if feat is not None and feat != DEFAULT_FEATURE:
            name = f"{name} ({feat})"
        if r.variant is not None:      # beyond the paper: never pooled with the paper's rule
            name = f"{name} ({r.variant})"
        r.label = name


def base_config(label: str) -> str:
    """The preset (or config) name a group label starts with: 'C5 (32 px)' -> 'C5'."""
    return label.split(" ")[0]


PRIVILEGED = "privileged progress"     # the labeller name of --reward privileged runs (labeller_name)


def paper_beside(labels) -> dict[str, str]:
    """Which of our group labels (in the order given) the paper's numbers are drawn beside: the
    first label of each preset the paper ran ('C5 [oracle-like gemma-3-12b]' -> 'C5' when C5 has
    several labellers), never the privileged bound; label -> the paper's configuration."""
    out, seen = {}, set()
    for lab in labels:
        base = paper_config(lab)
        if base is not None and base not in seen:
            seen.add(base)
            out[lab] = base
    return out


def paper_config(label: str) -> str | None:
    """The paper's configuration a group of ours is compared with: its preset, or None for the
    privileged bound ('C5 [privileged progress]'), which the paper did not run."""
    return None if f"[{PRIVILEGED}" in label else base_config(label)


def label_order(labels) -> list[str]:
    """Our group labels in the presets' order; within a preset the plain labels (a labeller with no
    variant: 'C5 [oracle-like gemma-3-12b]', 'C5 [oracle]') before those with a variant or a
    labeller option in parentheses ('C5 [oracle-like gemma-3-12b (1 of mistakes -1)]', '... (pessimism
    1)'), so that the study's own row comes first and the paper's numbers are drawn beside it."""
    def key(label: str):
        base = base_config(label)
        variant = "(" in label
        if base in PRESETS:
            return (0, PRESETS.index(base), variant, label)
        return (1, 0, variant, label)
    return sorted(set(labels), key=key)


def task_order(tasks) -> list[str]:
    return sorted(set(tasks), key=lambda t: (TASKS.index(t) if t in TASKS else len(TASKS), t))


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------
@dataclass
class Stat:
    """Mean and sample standard deviation of the values a group of runs has, and how many runs
    the group has (runs without the value count in ``runs`` but not in ``n``)."""
    values: list[float]
    runs: int

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float | None:
        return sum(self.values) / self.n if self.n else None

    @property
    def std(self) -> float | None:
        return statistics.stdev(self.values) if self.n >= 2 else None

    @property
    def min(self) -> float | None:
        return min(self.values) if self.values else None

    @property
    def max(self) -> float | None:
        return max(self.values) if self.values else None


def stat(runs: list[Run], getter) -> Stat:
    vals = [getter(r) for r in runs]
    return Stat([float(v) for v in vals if v is not None], len(runs))


# --------------------------------------------------------------------------------------------
# the offline VLM benchmark (train/vlm_benchmark.py run --out FILE)
# --------------------------------------------------------------------------------------------
CARD_FILE = "card.json"      # collect_runs.py --card: the card of a run whose config.json does not name it
RUN_FILES = {"config.json", "summary.json", "checkpoint.json", CARD_FILE}


def is_benchmark_result(obj) -> bool:
    return isinstance(obj, dict) and isinstance(obj.get("overall"), dict) and "per_task" in obj and "config" in obj


def find_benchmark_files(roots) -> list[pathlib.Path]:
    """Result files of ``vlm_benchmark.py run`` under ``roots`` (files or directories)."""
    out = set()
    for root in roots:
        root = pathlib.Path(root)
        if root.is_file():
            out.add(root.resolve())
            continue
        if not root.exists():
            continue
        for p in root.rglob("*.json"):
            if p.name in RUN_FILES or p.parent.name == "label_cache":
                continue
            try:
                if p.stat().st_size > 50_000_000:
                    continue
                obj = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError, UnicodeDecodeError):
                continue
            if is_benchmark_result(obj):
                out.add(p.resolve())
    return sorted(out)


def train_module(name: str):
    """A module of train/ (e.g. ``labelers``, for a preset's flip rate), imported with train/ on sys.path."""
    import importlib
    import sys
    train = str(pathlib.Path(__file__).resolve().parents[1] / "train")
    if train not in sys.path:
        sys.path.insert(1, train)
    return importlib.import_module(name)


def flip_loss_floor(flip_rate: float, loss_noise: float = 0.0) -> float:
    """The lowest expected training loss (nats per pair) of a reward that does not fit a labeller's
    random flips: with answers flipped at random at rate ``flip_rate`` a pair's label is the
    noiseless answer with probability 1 - flip_rate whatever the reward, so a prediction that does
    not depend on which answer was drawn scores at best the cross-entropy of that coin with the
    closest probability the loss allows: the coin's entropy for the paper's loss (any
    probability) and for the noise-aware loss at ``loss_noise`` <= flip_rate, the cross-entropy with
    1 - ``loss_noise`` above it (its probabilities stay within [loss_noise, 1 - loss_noise]).
    A run's train loss below it means the reward has fitted flips, pair by pair."""
    e = float(flip_rate)
    if not 0.0 < e < 0.5:
        return 0.0
    q = max(e, float(loss_noise or 0.0))
    return -((1.0 - e) * math.log(1.0 - q) + e * math.log(q))


def flip_information_ratio(flip_rate: float) -> float:
    """How much of a noiseless label's information a label flipped at random at ``flip_rate`` holds,
    at most, (1 - 2 flip_rate)^2: train/components.py's ``flip_information_ratio`` (the derivation is
    there; rapid.py's ``--freeze-min-worth`` counts labels with it). 0.091 at 34.9 %."""
    return train_module("components").flip_information_ratio(flip_rate)


def flip_loss_margin(flip_rate: float, pairs: float, loss_noise: float = 0.0) -> float:
    """Three standard errors of a mean train loss over ``pairs`` labels at the floor of
    :func:`flip_loss_floor`: below floor - margin the fit of the flips is beyond chance."""
    e = float(flip_rate)
    if not 0.0 < e < 0.5 or not pairs:
        return 0.0
    q = max(e, float(loss_noise or 0.0))
    sd = abs(math.log((1.0 - q) / q)) * math.sqrt(e * (1.0 - e))
    return 3.0 * sd / math.sqrt(float(pairs))


def labeller_name(config: dict) -> str:
    """Who labels, from a run's or benchmark's config: the VLM's model id; 'oracle-like NAME' (the
    oracle standing in for a VLM, ``--oracle-like``); 'oracle' with its noise flags; or, for a run
    whose SAC learns from the env's own progress (``--reward privileged``, the upper bound), no one:
    'privileged progress' (with '+ B x success' under ``--success-bonus B``)."""
    if config.get("reward") == "privileged":
        bonus = _number(config.get("success_bonus"))
        return PRIVILEGED + (f" + {bonus:g} x success" if bonus else "")
    if config.get("labeler", "oracle") == "vlm":
        return str(config.get("vlm_model", "?"))
    abstain = _number(config.get("oracle_abstain"))
    if config.get("oracle_like"):
        # --oracle-abstain: a share of the preset's mistakes answered -1, not flipped (another labeller
        # than the preset's, with the same benchmark accuracy)
        return f"oracle-like {config['oracle_like']}" + (f" ({abstain:g} of mistakes -1)" if abstain else "")
    noise = [f"{name} {config[key]}" for key, name in (("oracle_mistake", "mistake"), ("oracle_abstain", "abstain"),
                                                         ("oracle_beta", "beta"), ("oracle_equal", "equal"),
                                                         ("oracle_skip", "skip"))
             if config.get(key) not in (None, 0, 0.0)]
    return "oracle" + (f" ({', '.join(noise)})" if noise else "")


def benchmark_labeller(config: dict) -> tuple[str, str]:
    """(model, prompt format) of a benchmark result: the VLM's model id and prompt; 'oracle-like
    NAME' and the prompt whose flip rate it uses; or 'oracle' with its noise flags (a plain oracle
    has no prompt format: '-')."""
    name = labeller_name(config)
    if config.get("labeler", "oracle") == "oracle" and not config.get("oracle_like"):
        return (name, "-")
    return (name, str(config.get("prompt", "?")))


def labeller_family(name: str, paper: dict | None = None) -> str | None:
    """The VLM a labeller is or stands for, as the key of the paper's benchmark rows
    ('gemma-3-12b'): 'oracle-like NAME' -> NAME; a model id -> the family whose ``model_id`` in
    paper_numbers.json it is; else None."""
    if name.startswith("oracle-like "):
        return name[len("oracle-like "):].split(" (")[0]
    for e in (paper or {}).get("entries", []):
        if e.get("table") == "vlm_benchmark" and e.get("model_id") == name:
            return e.get("family")
    return None


def is_calibration_result(obj) -> bool:
    """A ``vlm_benchmark.py calibrate --out FILE`` result."""
    return isinstance(obj, dict) and isinstance(obj.get("presets"), dict) and "oracle_at_mistake_0" in obj


def find_calibration_files(roots) -> list[pathlib.Path]:
    out = set()
    for root in roots:
        root = pathlib.Path(root)
        files = [root] if root.is_file() else (root.rglob("*.json") if root.exists() else [])
        for p in files:
            if p.name in RUN_FILES:
                continue
            try:
                if p.stat().st_size > 5_000_000:
                    continue
                obj = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError, UnicodeDecodeError):
                continue
            if is_calibration_result(obj):
                out.add(p.resolve())
    return sorted(out)


def load_calibrations(paths) -> list[dict]:
    return [dict(obj, path=str(p)) for p in paths if is_calibration_result(obj := read_json(p))]


def load_benchmarks(paths) -> list[dict]:
    """One row per result file: model, prompt, path and the overall numbers."""
    rows = []
    for p in paths:
        obj = read_json(p)
        if not is_benchmark_result(obj):
            continue
        model, prompt = benchmark_labeller(obj["config"])
        rows.append({"model": model, "prompt": prompt, "path": str(p), "stopped": obj.get("stopped"),
                     **obj["overall"]})
    rows.sort(key=lambda r: (r["model"], r["prompt"], r["path"]))
    return rows


def load_paper(path: pathlib.Path = PAPER_FILE) -> dict:
    return json.loads(pathlib.Path(path).read_text())


def paper_entries(paper: dict | None, table: str, **match) -> list[dict]:
    """The paper's entries of one table whose fields equal ``match`` (e.g. config="C5"); a field
    given as None matches nothing (a group of ours with no counterpart, ``paper_config``)."""
    if any(v is None for v in match.values()):
        return []
    return [e for e in (paper or {}).get("entries", [])
            if e.get("table") == table and all(e.get(k) == v for k, v in match.items())]


def paper_value(paper: dict | None, table: str, metric: str, **match) -> dict | None:
    """The one entry of ``table`` with this ``metric`` and fields, or None when unpublished."""
    found = paper_entries(paper, table, metric=metric, **match)
    if len(found) > 1:
        raise ValueError(f"paper_numbers.json: {len(found)} entries for {table} {metric} {match}")
    return found[0] if found else None
