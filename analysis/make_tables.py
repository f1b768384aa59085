"""Regenerate the paper's tables from the run directories on disk, the paper's numbers beside ours.

    python analysis/make_tables.py                                  # runs/ -> runs/analysis/
    python analysis/make_tables.py --runs runs/sweep --out paper/tables --format md,tex,csv
    python analysis/make_tables.py --runs results/study --out results/study --format md,csv \
        --readme README.md --figures results/study/figures --note-file results/study/NOTES.md

Tables (each as Markdown, LaTeX with booktabs, and CSV). Every table has a ``source`` column: the
rows of ours, and beside them the paper's published numbers (analysis/paper_numbers.json;
``--no-paper`` leaves them out); a published number the paper does not give is 'n/p'.

  success_by_task  final success (%) per task x configuration. Per run: the mean success of its last
                   10 evaluations (metrics.jsonl); per cell: mean +- sample std over seeds; an
                   Aggregate row over all task-seed runs of a configuration. With the paper: all five
                   tasks and all six presets (C1..C5, C3-two), whether we have runs or not.
  components       the ablation summary: configuration, labeller, envs, prompt, stability,
                   representative sampling, success (%), wall time (h), the labeller's own calls and
                   the VLM API calls (made, or that a VLM would have made in the oracle's place: two
                   per comparison under the two-stage prompt); mean +- sample std over task-seed runs.
  features         the sampling-feature ablation of representative sampling (16/32/64 px, encoder):
                   success, time, calls, runs that froze.
  stability        stability stopping: runs that froze out of runs, freeze step min / mean / max,
                   runs whose success dipped right after the freeze, final success of frozen runs.
  reward_fit       (runs with trained reward updates) per configuration and task: the learned
                   reward's best and last r with progress up to the freeze, the last round's train
                   accuracy and loss, and the loss floor of a reward that has not fitted its
                   labeller's random flips (rundata.flip_loss_floor), with the runs below it.
  curve            per configuration and task: success between the evaluations beside the final
                   (last-10) value: the mean over the run and after its first 10 %, the shares of
                   evaluations at 80 % or more and 30 % or less, and how far each relabelling moved
                   the buffer's rewards (events.jsonl ``relabel_change``, newer runs).
  vlm_benchmark    the offline VLM benchmark (``train/vlm_benchmark.py run --out FILE``): model x
                   prompt format, accuracy on clear pairs, -1 share, latency, requests and VLM API
                   calls and cost per comparison; an oracle-like labeller next to the paper's row of
                   the VLM it stands for; the spread over labeller seeds from ``calibrate --out FILE``.
  differences      (with the paper) the cells where ours and the paper's differ by more than the
                   spread over seeds (the larger of the two sample stds).

Only what the runs say is reported: a cell without runs (or whose runs lack the value) shows '-'
with the count of runs found, a cell with fewer runs than the others says how many it has, and a
footnote lists incomplete groups (runs without summary.json, stopped early or with a truncated
metrics.jsonl) and groups with fewer seeds than the others. Time is the run's own wall clock
(summary.json, else its last evaluation line); labeller calls are HTTP requests (retries included)
or oracle calls; runs of one configuration with different labellers are never pooled.
"""

from __future__ import annotations

import argparse
import csv
import io
import pathlib
import statistics
import sys
from collections import Counter
from dataclasses import dataclass, field

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import rundata  # noqa: E402
from rundata import FEATURE_VARIANTS, Run, Stat, group, stat  # noqa: E402

MISSING = "-"


# --------------------------------------------------------------------------------------------
# formatting of cells
# --------------------------------------------------------------------------------------------
def fmt_pct(x: float) -> str:
    """A success rate (a fraction) as a percentage with one decimal."""
    return f"{100.0 * x:.1f}"


def fmt_hours(x: float) -> str:
    """Hours: two decimals, four below 0.1 h (short CPU runs)."""
    return f"{x:.2f}" if abs(x) >= 0.1 else f"{x:.4f}"


def fmt_int(x: float) -> str:
    """A count, with thousands separators (9,920), as the paper's tables print theirs."""
    return f"{x:,.0f}"


def fmt_stat(st: Stat, fmt, expected: int | None = None) -> str:
    """``mean ± std``; '-' with the count of runs when no run has the value; the number of values
    when it is one or differs from ``expected`` (the count most cells of the table have)."""
    if st.n == 0:
        return f"{MISSING} ({st.runs} run{'s' if st.runs != 1 else ''})"
    if st.n == 1:
        return f"{fmt(st.mean)} (n=1)"
    text = f"{fmt(st.mean)} ± {fmt(st.std)}"
    if st.n != st.runs:
        text += f" (n={st.n} of {st.runs})"
    elif expected is not None and st.n != expected:
        text += f" (n={st.n})"
    return text


def fmt_plain(x, fmt) -> str:
    return MISSING if x is None else fmt(x)


# --------------------------------------------------------------------------------------------
# a table, rendered three ways
# --------------------------------------------------------------------------------------------
@dataclass
class Table:
    name: str                     # file stem (CSV) and anchor
    title: str
    columns: list[str]
    rows: list[list[str]]         # formatted cells (Markdown / LaTeX)
    records: list[dict]           # full-precision numbers (CSV)
    notes: list[str] = field(default_factory=list)
    empty: str = "no runs"        # the body of a table without rows

    def markdown(self) -> str:
        out = [f"**{self.title}**", "", "| " + " | ".join(self.columns) + " |",
               "|" + "|".join(["---"] + ["---:"] * (len(self.columns) - 1)) + "|"]
        out += ["| " + " | ".join(_md_escape(c) for c in row) + " |" for row in self.rows]
        if not self.rows:
            out.append("| " + " | ".join([self.empty] + [""] * (len(self.columns) - 1)) + " |")
        out += [""] + [f"{note}  " for note in self.notes]
        return "\n".join(out).rstrip() + "\n"

    def latex(self) -> str:
        spec = "l" + "r" * (len(self.columns) - 1)
        out = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex(self.title)}}}", f"\\label{{tab:{self.name}}}",
               f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
               " & ".join(_tex(c) for c in self.columns) + " \\\\", "\\midrule"]
        for row in self.rows:
            if row and row[0] == "Aggregate":
                out.append("\\midrule")
            out.append(" & ".join(_tex(c) for c in row) + " \\\\")
        if not self.rows:
            out.append(f"\\multicolumn{{{len(self.columns)}}}{{l}}{{{_tex(self.empty)}}} \\\\")
        out += ["\\bottomrule", "\\end{tabular}"]
        if self.notes:
            out.append("\\par\\smallskip\\footnotesize")
            out += [_tex(n) + "\\\\" for n in self.notes]
        out.append("\\end{table}")
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        keys: list[str] = []
        for rec in self.records:
            keys += [k for k in rec if k not in keys]
        keys = keys or list(self.columns)   # a table without rows: its header only
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
        w.writeheader()
        for rec in self.records:
            w.writerow({k: ("" if rec.get(k) is None else rec.get(k)) for k in keys})
        return buf.getvalue()


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|")


def _tex(text: str) -> str:
    text = str(text)
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("#", "\\#"), ("_", "\\_"),
                 ("$", "\\$"), ("{", "\\{"), ("}", "\\}")):
        text = text.replace(a, b)
    return text.replace("±", "$\\pm$").replace("≥", "$\\geq$").replace("~", "\\textasciitilde{}")


# --------------------------------------------------------------------------------------------
# grouping and footnotes
# --------------------------------------------------------------------------------------------
def by_label_and_task(runs: list[Run]):
    """(configuration label, task, its runs) in the tables' order: labels as rundata.label_order
    sorts them, then tasks as rundata.task_order does."""
    by_label = group(runs, lambda r: r.label)
    for c in rundata.label_order(set(by_label)):
        by_task = group(by_label[c], lambda r: r.env)
        for t in rundata.task_order(by_task):
            yield c, t, by_task[t]


def expected_count(groups) -> int | None:
    """The run count most groups have (ties: the largest)."""
    counts = Counter(len(g) for g in groups if g)
    if not counts:
        return None
    return max(counts, key=lambda c: (counts[c], c))


def incomplete_notes(groups: dict, describe, compare_counts: bool = True) -> list[str]:
    """One footnote line per group with incomplete runs (or, with ``compare_counts``, fewer runs
    than most groups)."""
    notes = []
    expected = expected_count(groups.values()) if compare_counts else None
    for key, runs in groups.items():
        bad = [(r, r.incomplete_reason()) for r in runs]
        bad = [(r, why) for r, why in bad if why]
        parts = []
        if expected is not None and len(runs) < expected:
            parts.append(f"{len(runs)} of {expected} runs")
        for r, why in bad:
            steps = r.env_steps
            at = f" at {steps:.0f} env steps" if steps is not None else ""
            parts.append(f"seed {r.seed}: {why}{at}")
        if parts:
            notes.append(f"{describe(key)}: " + "; ".join(parts))
    return notes


def with_footnotes(notes: list[str]) -> list[str]:
    return ["Incomplete groups: " + " | ".join(notes)] if notes else []


def coverage_note(by_label: dict) -> list[str]:
    """A footnote when the configurations of an aggregate were run on different task sets (their
    means are then over different tasks)."""
    tasks = {c: tuple(rundata.task_order(r.env for r in g)) for c, g in by_label.items() if g}
    if len(set(tasks.values())) <= 1:
        return []
    return ["Configurations cover different tasks (aggregates are over different task sets): " + " | ".join(
        f"{c}: {', '.join(rundata.TASK_SHORT.get(t, t) for t in tasks[c])}" for c in rundata.label_order(tasks))]


def _one(values) -> str:
    """The common value of a column over a group's runs ('a/b' when they differ, '-' when missing)."""
    vals = [v for v in values if v is not None]
    if not vals:
        return MISSING
    uniq = list(dict.fromkeys(str(_yes_no(v)) for v in vals))
    return "/".join(uniq) + ("" if len(vals) == len(values) else " (some -)")


def _yes_no(v):
    if isinstance(v, bool):
        return "yes" if v else "no"
    return v


# --------------------------------------------------------------------------------------------
# the paper's cells
# --------------------------------------------------------------------------------------------
NOT_PUBLISHED = "n/p"
PAPER_LEGEND = ("Rows marked 'paper' are the paper's published numbers (analysis/paper_numbers.json, from its "
                "tables: 1M env steps, 3 seeds per task, IsaacLab on one RTX 5090; mean ± sample std over seeds, "
                "over the 15 task-seed runs for an aggregate); 'n/p' = not published. Rows marked 'ours' are the "
                "runs found; '- (k runs)' = no value yet (k runs in the group).")
PAPER_SHORT = "'paper' rows: the paper's published numbers (analysis/paper_numbers.json); n/p = not published."


def fmt_paper(entry: dict | None, fmt) -> str:
    """A published number with its std when the paper gives one; 'n/p' when it gives none."""
    if entry is None:
        return NOT_PUBLISHED
    v = entry["value"]
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, str):
        return v
    text = fmt(v)
    if entry.get("std") is not None:
        text += f" ± {fmt(entry['std'])}"
    return text


def _paper_num(entry: dict | None, key: str = "value"):
    return None if entry is None else entry.get(key)


def _pct1(x: float) -> str:
    return f"{x:.1f}"


def _hours2(x: float) -> str:
    return f"{x:.2f}"


def _steps_k(x: float) -> str:
    return f"{x / 1000:.1f}K" if abs(x) >= 1000 else f"{x:.0f}"


# --------------------------------------------------------------------------------------------
# the tables
# --------------------------------------------------------------------------------------------
def _last_of_base(ordered: list[str], label: str) -> bool:
    """True when ``label`` is the last of the labels sharing its preset (where the paper's row goes)."""
    i = ordered.index(label)
    return i + 1 == len(ordered) or rundata.base_config(ordered[i + 1]) != rundata.base_config(label)


def _labels_with_presets(runs: list[Run], paper: dict | None) -> list[str]:
    """Our group labels, plus (with the paper) every preset of its tables that no group of ours
    is named after, so that the paper's columns always show."""
    labels = {r.label for r in runs}
    if paper is not None:
        bases = {rundata.paper_config(lab) for lab in labels}
        labels |= {c for c in rundata.PRESETS if c not in bases}
    return rundata.label_order(labels)


def _tasks_with_paper(runs: list[Run], paper: dict | None) -> list[str]:
    tasks = {r.env for r in runs}
    if paper is not None:
        tasks |= set(rundata.TASKS)
    return rundata.task_order(tasks)


def table_success_by_task(runs: list[Run], paper: dict | None = None) -> Table:
    labels = _labels_with_presets(runs, paper)
    tasks = _tasks_with_paper(runs, paper)
    cells = group(runs, lambda r: (r.env, r.label))
    expected = expected_count([cells.get((t, c), []) for t in tasks for c in labels if cells.get((t, c))])
    by_label = group(runs, lambda r: r.label)
    cols = ["task"] + (["source"] if paper is not None else []) + labels
    rows, records = [], []

    def ours_row(name, getter_runs, exp):
        row = [name] + (["ours"] if paper is not None else [])
        for c in labels:
            st = stat(getter_runs(c), lambda r: r.final_success)
            row.append(fmt_stat(st, fmt_pct, exp))
            records.append({"task": name, "config": c, "source": "ours", "runs": st.runs, "n": st.n,
                            "success_pct_mean": _pct(st.mean), "success_pct_std": _pct(st.std)})
        rows.append(row)

    def paper_row(name, task_key):
        row = [name, "paper"]
        for c in labels:
            e = rundata.paper_value(paper, "success_by_task", "success_pct", task=task_key, config=rundata.paper_config(c))
            row.append(fmt_paper(e, _pct1))
            records.append({"task": name, "config": c, "source": "paper", "runs": _paper_num(e, "n"),
                            "n": _paper_num(e, "n"), "success_pct_mean": _paper_num(e), "success_pct_std": _paper_num(e, "std")})
        rows.append(row)

    for t in tasks:
        ours_row(t, lambda c, t=t: cells.get((t, c), []), expected)
        if paper is not None:
            paper_row(t, t)
    if tasks:
        ours_row("Aggregate", lambda c: by_label.get(c, []), None)
        if paper is not None:
            paper_row("Aggregate", "Aggregate")
    notes = with_footnotes(incomplete_notes(cells, lambda k: f"{k[0]} / {k[1]}"))
    notes += coverage_note(by_label)
    notes += length_note(runs)
    notes += host_acting_note(runs)
    if paper is not None:
        notes.append(PAPER_LEGEND + " The paper gives C3-two per task for Open Window and Push Button only.")
    return Table("success_by_task", "Final success (%) per task and configuration "
                 "(mean of the last 10 evaluations per run; mean ± sample std over seeds)",
                 cols, rows, records, notes)


def run_lengths(runs: list[Run]) -> dict:
    """Per label, the median planned length of its runs (env steps)."""
    out = {}
    for label, rs in group(runs, lambda r: r.label).items():
        steps = [r.total_steps for r in rs if r.total_steps is not None]
        if steps:
            out[label] = statistics.median(steps)
    return out


def common_length(runs: list[Run]) -> float | None:
    """Where configurations ran for different lengths (C1 and C2 shortened to fit a machine: docs/
    study.md), the shortest: the length at which ``table_success_at_steps`` compares them all;
    None when every configuration ran as long."""
    lengths = run_lengths(runs)
    return min(lengths.values()) if len(set(lengths.values())) > 1 else None


def length_note(runs: list[Run]) -> list[str]:
    """A footnote naming each configuration's run length when they differ."""
    lengths = run_lengths(runs)
    if len(set(lengths.values())) <= 1:
        return []
    parts = [f"{label} {lengths[label]:,.0f}" for label in rundata.label_order(lengths)]
    return [f"Run length (env steps per run) differs: {'; '.join(parts)} (the paper's runs: 1M); the table "
            f"'Success at {min(lengths.values()):,.0f} env steps' compares every configuration at the shortest."]


def _runs_named_note(runs: list[Run], chosen, text: str) -> list[str]:
    """A footnote naming, per configuration, how many of its runs ``chosen(run)`` holds for (none
    when no run does): ``text`` then "C1 k of n; ..."."""
    parts = []
    for label, rs in group(runs, lambda r: r.label).items():
        n = sum(bool(chosen(r)) for r in rs)
        if n:
            parts.append((label, f"{label} {n} of {len(rs)}"))
    if not parts:
        return []
    order = {lab: i for i, lab in enumerate(rundata.label_order({lab for lab, _ in parts}))}
    return [text + "; ".join(t for lab, t in sorted(parts, key=lambda x: order[x[0]])) + "."]


def host_acting_note(runs: list[Run]) -> list[str]:
    """Runs whose policy acted on the host (``--act-on-host``) and runs whose SAC updates ran
    stacked with their group's (``group.py --stacked-updates``), per configuration, when any did:
    speed settings that keep the configuration but change its arithmetic."""
    return (_runs_named_note(runs, lambda r: r.acted_on_host,
                             "Runs whose policy acted on the host with the actor's weights of two update calls ago "
                             "(--act-on-host, a speed setting for one-env runs on the CPU backend, beyond the paper): ")
            + _runs_named_note(runs, lambda r: r.stacked_updates,
                               "Runs whose SAC updates ran as one stacked update with their group's (group.py "
                               "--stacked-updates, a speed setting; the same updates, batched): "))


def table_success_at_steps(runs: list[Run], paper: dict | None = None) -> Table | None:
    """Success per task and configuration at the shortest run length, where lengths differ: every
    run's mean success over its last 10 evaluations up to that step (``Run.success_at``). None
    when every configuration ran as long (then it is the final-success table)."""
    steps = common_length(runs)
    if steps is None:
        return None
    labels = rundata.label_order({r.label for r in runs})
    tasks = rundata.task_order({r.env for r in runs if r.env})
    cells = group(runs, lambda r: (r.env, r.label))
    by_label = group(runs, lambda r: r.label)
    rows, records = [], []
    for name, getter in [(t, lambda c, t=t: cells.get((t, c), [])) for t in tasks] + [("Aggregate", lambda c: by_label.get(c, []))]:
        row = [name]
        for c in labels:
            st = stat(getter(c), lambda r: r.success_at(steps))
            row.append(fmt_stat(st, fmt_pct))
            records.append({"task": name, "config": c, "env_steps": int(steps), "runs": st.runs, "n": st.n,
                            "success_pct_mean": _pct(st.mean), "success_pct_std": _pct(st.std)})
        rows.append(row)
    notes = length_note(runs) + host_acting_note(runs)
    return Table("success_at_steps", f"Success (%) at {steps:,.0f} env steps per task and configuration (mean "
                 f"of the last 10 evaluations up to that step per run; mean ± sample std over seeds; ours only: the "
                 f"paper reports its 1M runs)", ["task"] + labels, rows, records, notes)


def _pct(x):
    return None if x is None else 100.0 * x


def _component_cells(group_runs: list[Run]) -> dict:
    return {"labeller": _one([r.labeller for r in group_runs]),
            "envs": _one([r.num_envs for r in group_runs]),
            "prompt": _one([r.prompt for r in group_runs]),
            "stability": _one([r.stability for r in group_runs]),
            "representative": _one([None if r.sampling is None else r.sampling == "representative" for r in group_runs])}


def _derived_calls_note(runs: list[Run]) -> list[str]:
    derived = [r for r in runs if not r.vlm_calls_recorded and r.vlm_calls is not None]
    if not derived:
        return []
    two = sum(1 for r in derived if r.vlm_calls_factor == 2)
    return [f"VLM API calls of {len(derived)} run(s) that do not record `vlm_calls` are derived: a VLM run's labeller "
            f"calls, an oracle run's labeller calls (one per comparison) x 2 under the two-stage prompt ({two} run(s)) "
            "or x 1 under the single request."]


def table_components(runs: list[Run], paper: dict | None = None) -> Table:
    by_label = group(runs, lambda r: r.label)
    labels = _labels_with_presets(runs, paper) if paper is not None else rundata.label_order(by_label)
    cols = ["config", "labeller", "envs", "prompt", "stability", "representative", "runs", "success (%)", "time (h)",
            "labeller calls", "VLM API calls"]
    if paper is not None:
        cols.insert(1, "source")
    rows, records = [], []
    for c in labels:
        g = by_label.get(c, [])
        comp = _component_cells(g) if g else {k: MISSING for k in ("labeller", "envs", "prompt", "stability", "representative")}
        s, h = stat(g, lambda r: r.final_success), stat(rundata.timed_runs(g), lambda r: r.wall_h)
        k, v = stat(g, lambda r: r.labeler_calls), stat(g, lambda r: r.vlm_calls)
        row = [c, comp["labeller"], comp["envs"], comp["prompt"], comp["stability"], comp["representative"], str(len(g)),
               fmt_stat(s, fmt_pct), fmt_stat(h, fmt_hours), fmt_stat(k, fmt_int), fmt_stat(v, fmt_int)]
        if paper is not None:
            row.insert(1, "ours")
        rows.append(row)
        records.append({"config": c, "source": "ours", **comp, "runs": len(g),
                        "success_pct_mean": _pct(s.mean), "success_pct_std": _pct(s.std), "success_n": s.n,
                        "time_h_mean": h.mean, "time_h_std": h.std, "time_n": h.n,
                        "labeller_calls_mean": k.mean, "labeller_calls_std": k.std, "labeller_calls_n": k.n,
                        "vlm_calls_mean": v.mean, "vlm_calls_std": v.std, "vlm_calls_n": v.n})
        base = rundata.base_config(c)
        if paper is not None and _last_of_base(labels, c) and rundata.paper_entries(paper, "components", config=base):
            rows.append(_paper_component_row(paper, base))
            records.append(_paper_component_record(paper, base))
    notes = with_footnotes(incomplete_notes(by_label, str, compare_counts=False)) + coverage_note(by_label)
    notes += _derived_calls_note(runs)
    notes += _card_sharing_note(runs)
    notes += [n for n in [rundata.cpu_time_note(by_label)] if n]
    notes += host_acting_note(runs)
    if paper is not None:
        notes.append(PAPER_SHORT + " Labeller calls are the labeller's own requests (an oracle answers each "
                     "comparison with one); VLM API calls are what a VLM made, or would have made in the oracle's "
                     "place (two per comparison under the two-stage prompt); the paper's labeller was a VLM, so its "
                     "API calls fill both columns. The paper's per-task time: "
                     + "; ".join(f"{c} {_hours2(lo['value'])}-{_hours2(hi['value'])} h" for c in rundata.PRESETS
                                 if (lo := rundata.paper_value(paper, "components", "time_h_task_min", config=c))
                                 and (hi := rundata.paper_value(paper, "components", "time_h_task_max", config=c))) + ".")
    return Table("components", "Ablation summary: the RAPID components (mean ± sample std over task-seed runs)",
                 cols, rows, records, notes)


def _card_sharing_note(runs: list[Run]) -> list[str]:
    """Which groups' hours include sharing the card with other runs (GPU processes time-slice a
    card, and the runs of one train/group.py process take turns, so a run among k takes up to k
    times as long as alone)."""
    parts = []
    for label, g in sorted(group([r for r in runs if r.device_type == "cuda"], lambda r: r.label).items()):
        counts = [r.runs_on_card for r in g]
        known = [k for k in counts if k is not None]
        if not known:
            continue
        alone = sum(1 for k in known if k <= 1)
        shared = sorted({k for k in known if k > 1})
        text = f"{label}: {alone} of {len(g)} alone"
        if shared:
            text += f", {len(known) - alone} sharing it ({'/'.join(map(str, shared))} runs at once)"
        if len(known) < len(g):
            text += f", {len(g) - len(known)} unknown"
        parts.append(text)
    if not parts:
        return []
    return ["Time on a GPU counts any sharing of the card: runs at once time-slice it, so the hours of runs that "
            "shared it are longer than alone (rapid.py's `card_processes`, or as stated when collected, times "
            "the runs of a train/group.py process). "
            + "; ".join(parts) + "."]


def _paper_component_row(paper: dict, c: str) -> list[str]:
    get = lambda m: rundata.paper_value(paper, "components", m, config=c)  # noqa: E731
    calls = fmt_paper(get("api_calls"), fmt_int)
    n = get("success_pct")
    return [c, "paper", "VLM", fmt_paper(get("envs"), str), fmt_paper(get("prompt"), str),
            fmt_paper(get("stability"), str), fmt_paper(get("representative"), str),
            str(n["n"]) if n and n.get("n") else NOT_PUBLISHED, fmt_paper(get("success_pct"), _pct1),
            fmt_paper(get("time_h"), _hours2), calls, calls]


def _paper_component_record(paper: dict, c: str) -> dict:
    get = lambda m: rundata.paper_value(paper, "components", m, config=c)  # noqa: E731
    rec = {"config": c, "source": "paper", "labeller": "VLM"}
    for m in ("envs", "prompt", "stability", "representative"):
        rec[m] = _paper_num(get(m))
    rec["runs"] = _paper_num(get("success_pct"), "n")
    for m, key in (("success_pct", "success_pct"), ("time_h", "time_h"), ("api_calls", "vlm_calls")):
        rec[f"{key}_mean"], rec[f"{key}_std"] = _paper_num(get(m)), _paper_num(get(m), "std")
    rec["labeller_calls_mean"], rec["labeller_calls_std"] = rec["vlm_calls_mean"], rec["vlm_calls_std"]
    return rec


def table_features(runs: list[Run], paper: dict | None = None) -> Table:
    rep = [r for r in runs if r.sampling == "representative" and r.variant is None]
    variants = Counter(r.variant for r in runs if r.sampling == "representative" and r.variant is not None)
    # runs of different labellers are never pooled: with more than one, each group names its labeller
    several = len({r.labeller for r in rep if r.feature is not None}) > 1
    by_feat = group([r for r in rep if r.feature is not None],
                    lambda r: f"{r.feature} [{r.labeller}]" if several else r.feature)
    unknown = [r for r in rep if r.feature is None]
    bases = list(FEATURE_VARIANTS) + sorted({g[0].feature for g in by_feat.values()} - set(FEATURE_VARIANTS))
    cols = ["features", "configs", "runs", "success (%)", "time (h)", "labeller calls", "VLM API calls", "froze / runs"]
    if paper is not None:
        cols.insert(1, "source")
    rows, records = [], []

    def ours_row(f: str, g: list[Run]) -> None:
        s, h = stat(g, lambda r: r.final_success), stat(rundata.timed_runs(g), lambda r: r.wall_h)
        k, v = stat(g, lambda r: r.labeler_calls), stat(g, lambda r: r.vlm_calls)
        froze = sum(r.freeze_step is not None for r in g)
        cfgs = ", ".join(rundata.label_order(r.config_name for r in g)) or MISSING
        row = [f, cfgs, str(len(g)), fmt_stat(s, fmt_pct), fmt_stat(h, fmt_hours), fmt_stat(k, fmt_int),
               fmt_stat(v, fmt_int), f"{froze} / {len(g)}" if g else MISSING]
        if paper is not None:
            row.insert(1, "ours")
        rows.append(row)
        records.append({"features": f, "source": "ours", "configs": cfgs, "runs": len(g),
                        "success_pct_mean": _pct(s.mean), "success_pct_std": _pct(s.std), "success_n": s.n,
                        "time_h_mean": h.mean, "time_h_std": h.std, "labeller_calls_mean": k.mean,
                        "labeller_calls_std": k.std, "vlm_calls_mean": v.mean, "vlm_calls_std": v.std,
                        "froze": froze if g else None})

    def paper_row(f: str) -> None:
        get = lambda m: rundata.paper_value(paper, "features", m, features=f)  # noqa: E731
        fr, n = get("froze_runs"), get("success_pct")
        calls = fmt_paper(get("api_calls"), fmt_int)
        rows.append([f, "paper", "C5", str(n["n"]) if n and n.get("n") else NOT_PUBLISHED,
                     fmt_paper(get("success_pct"), _pct1), fmt_paper(get("time_h"), _hours2), calls, calls,
                     f"{fr['value']} / {fr['n']}" if fr else NOT_PUBLISHED])
        records.append({"features": f, "source": "paper", "configs": "C5", "runs": _paper_num(n, "n"),
                        "success_pct_mean": _paper_num(get("success_pct")),
                        "success_pct_std": _paper_num(get("success_pct"), "std"),
                        "time_h_mean": _paper_num(get("time_h")), "labeller_calls_mean": _paper_num(get("api_calls")),
                        "vlm_calls_mean": _paper_num(get("api_calls")), "froze": _paper_num(fr)})

    if rep or paper is not None:
        for base in bases:        # our groups of a feature (one per labeller), then the paper's row of it
            for f in sorted(k for k, g in by_feat.items() if g[0].feature == base) or [base]:
                ours_row(f, by_feat.get(f, []))
            if paper is not None and rundata.paper_entries(paper, "features", features=base):
                paper_row(base)
    notes = with_footnotes(incomplete_notes(by_feat, str, compare_counts=False)) + coverage_note(by_feat)
    notes += [n for n in [rundata.cpu_time_note(by_feat)] if n]
    if unknown:
        notes.append(f"{len(unknown)} representative-sampling run(s) do not record their features and are left out.")
    if variants:
        named = "; ".join(f"{v}: {n}" for v, n in sorted(variants.items()))
        notes.append(f"{sum(variants.values())} run(s) of variants beyond the paper ({named}) are left out: they are "
                     "not the paper's method.")
    if paper is not None:
        notes.append(PAPER_SHORT + " Features: 16/32/64 px = grayscale thumbnails of that side (16 px is C5's "
                     "default); encoder = the reward ensemble's conv features (6,144 dims in the paper).")
    return Table("features", "Sampling-feature ablation of representative sampling (mean ± sample std over task-seed runs)",
                 cols, rows, records, notes)


def freeze_facts(run: Run) -> dict:
    """Around the freeze of one run: froze?, success at the last evaluation before it and the first
    after it (a dip = the first after is lower), final success."""
    fs = run.freeze_step
    if fs is None:
        return {"froze": False, "freeze_step": None, "before": None, "first_after": None, "dip": None,
                "final": run.final_success, "critic_after_max": None}
    evals = [m for m in run.metrics if rundata._number(m.get("success")) is not None]
    has_flag = evals and all(isinstance(m.get("frozen"), bool) for m in evals)
    after_freeze = (lambda m: m["frozen"]) if has_flag else (lambda m: m.get("env_steps", -1) >= fs)
    before = [float(m["success"]) for m in evals if not after_freeze(m)]
    after = [float(m["success"]) for m in evals if after_freeze(m)]
    b, a = (before[-1] if before else None), (after[0] if after else None)
    critic = [c for c in (rundata._number(m.get("critic_loss")) for m in run.metrics
                          if rundata._number(m.get("env_steps")) is not None and after_freeze(m)) if c is not None]
    return {"froze": True, "freeze_step": fs, "before": b, "first_after": a,
            "lowest_after": min(after) if after else None,
            "dip": None if a is None or b is None else a < b, "final": run.final_success,
            "critic_after_max": max(critic) if critic else None}


def table_stability(runs: list[Run], paper: dict | None = None) -> Table:
    """Runs with stability stopping on (or that froze): how many froze, when, and what followed."""
    stab = [r for r in runs if r.stability is True or r.freeze_step is not None]
    by_label = group(stab, lambda r: r.label)
    labels = set(by_label)
    if paper is not None:
        bases = {rundata.base_config(lab) for lab in labels}
        labels |= {e["config"] for e in rundata.paper_entries(paper, "stability") if e["config"] not in bases}
    cols = ["config", "task", "froze / runs", "freeze step min", "mean", "max", "dip right after the freeze",
            "final success of frozen runs (%)", "frozen reward's r with progress",
            "frozen reward's agreement with new labels (%)", "critic loss after the freeze, max"]
    if paper is not None:
        cols.insert(2, "source")
    rows, records = [], []
    ordered = rundata.label_order(labels)
    for c in ordered:
        g = by_label.get(c, [])
        by_task = group(g, lambda r: r.env)
        keys = rundata.task_order(by_task) + (["all tasks"] if len(by_task) > 1 or not g else [])
        for t in keys:
            gg = g if t == "all tasks" else by_task[t]
            facts = [freeze_facts(r) for r in gg]
            fs = stat(gg, lambda r: r.freeze_step)
            frozen = [f for f in facts if f["froze"]]
            dips = [f for f in frozen if f["dip"] is not None]
            finals = [f["final"] for f in frozen if f["final"] is not None]
            rs = [x for x in (r.frozen_reward_r for r in gg) if x is not None]
            accs = [x for x in (r.frozen_reward_heldout_acc for r in gg) if x is not None]
            critic = [f["critic_after_max"] for f in frozen if f["critic_after_max"] is not None]
            row = [c, t, f"{fs.n} / {len(gg)}" if gg else MISSING + " (0 runs)", fmt_plain(fs.min, _steps_k),
                   fmt_plain(fs.mean, _steps_k), fmt_plain(fs.max, _steps_k),
                   f"{sum(f['dip'] for f in dips)} / {len(dips)}" if dips else MISSING,
                   f"{100 * min(finals):.1f}-{100 * max(finals):.1f}" if finals else MISSING,
                   (f"{min(rs):.2f}" if len(rs) == 1 else f"{min(rs):.2f} to {max(rs):.2f}") if rs else MISSING,
                   (f"{100 * min(accs):.0f}" if len(accs) == 1 else f"{100 * min(accs):.0f}-{100 * max(accs):.0f}")
                   if accs else MISSING,
                   (f"{min(critic):.1f}" if len(critic) == 1 else f"{min(critic):.1f} to {max(critic):.1f}")
                   if critic else MISSING]
            if paper is not None:
                row.insert(2, "ours")
            rows.append(row)
            records.append({"config": c, "task": t, "source": "ours", "runs": len(gg), "froze": fs.n,
                            "freeze_step_min": fs.min, "freeze_step_mean": fs.mean, "freeze_step_max": fs.max,
                            "dip_after_freeze": sum(f["dip"] for f in dips) if dips else None,
                            "dip_checked": len(dips),
                            "final_success_min_pct": _pct(min(finals)) if finals else None,
                            "final_success_max_pct": _pct(max(finals)) if finals else None,
                            "frozen_reward_r_min": round(min(rs), 4) if rs else None,
                            "frozen_reward_r_max": round(max(rs), 4) if rs else None,
                            "frozen_reward_new_labels_acc_min_pct": _pct(min(accs)) if accs else None,
                            "frozen_reward_new_labels_acc_max_pct": _pct(max(accs)) if accs else None,
                            "critic_loss_after_freeze_max_min": round(min(critic), 4) if critic else None,
                            "critic_loss_after_freeze_max_max": round(max(critic), 4) if critic else None})
        base = rundata.base_config(c)
        if paper is not None and _last_of_base(ordered, c) and rundata.paper_entries(paper, "stability", config=base):
            get = lambda m: rundata.paper_value(paper, "stability", m, config=base, task="all tasks")  # noqa: E731
            fr, dip = get("froze_runs"), get("dip_after_freeze_runs")
            lo, hi = get("final_success_min_pct"), get("final_success_max_pct")
            rows.append([base, "all tasks", "paper", f"{fr['value']} / {fr['n']}" if fr else NOT_PUBLISHED,
                         fmt_paper(get("freeze_step_min"), _steps_k), fmt_paper(get("freeze_step_mean"), _steps_k),
                         fmt_paper(get("freeze_step_max"), _steps_k),
                         f"{dip['value']} / {fr['value']}" if dip and fr else NOT_PUBLISHED,
                         f"{lo['value']:.0f}-{hi['value']:.0f}" if lo and hi else NOT_PUBLISHED, NOT_PUBLISHED,
                         NOT_PUBLISHED, NOT_PUBLISHED])
            records.append({"config": base, "task": "all tasks", "source": "paper", "runs": _paper_num(fr, "n"),
                            "froze": _paper_num(fr), "freeze_step_min": _paper_num(get("freeze_step_min")),
                            "freeze_step_mean": _paper_num(get("freeze_step_mean")),
                            "freeze_step_max": _paper_num(get("freeze_step_max")),
                            "dip_after_freeze": _paper_num(dip), "final_success_min_pct": _paper_num(lo),
                            "final_success_max_pct": _paper_num(hi)})
    notes = with_footnotes(incomplete_notes(group(stab, lambda r: (r.env, r.label)), lambda k: f"{k[0]} / {k[1]}"))
    notes.append("Freeze step: the env step at which the reward model froze (no more VLM queries). A dip: the first "
                 "evaluation after the freeze has lower success than the last one before it (out of the frozen runs "
                 "with evaluations on both sides). The frozen reward's r: the Pearson correlation of the replay "
                 "buffer's rewards with the env's true progress after the last reward update before the freeze "
                 "(events.jsonl), per run (min to max); how well the reward the rest of the run trains on tracks "
                 "the task. Its agreement with new labels: how often the reward before the last update before the freeze "
                 "ordered that round's labelled pairs as the labeller did (labels it had not trained on; chance is "
                 "50%, the ceiling the labeller's own agreement with the task), per run; it needs no privileged "
                 "progress. Critic loss after the freeze: per run the largest SAC critic loss (metrics.jsonl "
                 "critic_loss) over the evaluations after the freeze, min to max over runs; with the reward fixed, "
                 "a loss that grows there is the critic failing to settle on it (docs/study.md, 'The critic after "
                 "the freeze').")
    if paper is not None:
        notes.append(PAPER_SHORT + " The paper's C5 row: all 15 frozen runs end at 92-100% success.")
    return Table("stability", "Stability stopping: runs whose reward model froze, the freeze step (env steps) and "
                 "success around it", cols, rows, records, notes)


def _range(values, fmt) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return MISSING
    lo, hi = min(values), max(values)
    return fmt(lo) if len(values) == 1 or fmt(lo) == fmt(hi) else f"{fmt(lo)} to {fmt(hi)}"


def table_reward_fit(runs: list[Run]) -> Table:
    """Per configuration and task: how the learned reward tracked the task over the run (its best
    and its last r with progress up to the freeze) and whether it fitted its labeller's random flips
    (the last round's train loss against :func:`rundata.flip_loss_floor`)."""
    fitted = [r for r in runs if r.reward_fit() is not None]
    cols = ["config", "task", "runs", "flip rate", "labels trained on", "worth in noiseless labels",
            "peak r with progress", "at (env steps)", "r at the last update", "last train accuracy (%)",
            "last train loss", "loss floor without fitting flips", "runs below it"]
    rows, records = [], []
    for c, t, gg in by_label_and_task(fitted):
        fits = [(r, r.reward_fit()) for r in gg]
        rates = {r.label_flip_rate for r in gg}
        rate = rates.pop() if len(rates) == 1 else None
        noise = {float(r.config.get("reward_label_noise") or 0.0) for r in gg}
        floor = rundata.flip_loss_floor(rate, max(noise)) if rate else None
        below = [f["last_loss"] < floor - rundata.flip_loss_margin(rate, f["last_pairs"], max(noise))
                 for _, f in fits if floor and f["last_loss"] is not None and f["last_pairs"]]
        pairs = [f["last_pairs"] for _, f in fits]
        worth = [r.label_worth for r in gg]
        rows.append([c, t, str(len(gg)), MISSING if rate is None else f"{rate:.3f}",
                     _range(pairs, lambda x: f"{x:,.0f}"), _range(worth, lambda x: f"{x:,.0f}"),
                     _range([f["peak_r"] for _, f in fits], lambda x: f"{x:.2f}"),
                     _range([f["peak_steps"] for _, f in fits], _steps_k),
                     _range([f["last_r"] for _, f in fits], lambda x: f"{x:.2f}"),
                     _range([None if f["last_acc"] is None else 100 * f["last_acc"] for _, f in fits],
                            lambda x: f"{x:.0f}"),
                     _range([f["last_loss"] for _, f in fits], lambda x: f"{x:.2f}"),
                     MISSING if not floor else f"{floor:.3f}",
                     f"{sum(below)} / {len(below)}" if below else MISSING])
        get = lambda key: [f[key] for _, f in fits if f[key] is not None]  # noqa: E731
        records.append({"config": c, "task": t, "runs": len(gg), "flip_rate": rate,
                        "labels_min": min(get("last_pairs"), default=None),
                        "labels_max": max(get("last_pairs"), default=None),
                        "noiseless_worth_min": min([w for w in worth if w is not None], default=None),
                        "noiseless_worth_max": max([w for w in worth if w is not None], default=None),
                        "peak_r_min": min(get("peak_r"), default=None), "peak_r_max": max(get("peak_r"), default=None),
                        "peak_steps_min": min(get("peak_steps"), default=None),
                        "peak_steps_max": max(get("peak_steps"), default=None),
                        "last_r_min": min(get("last_r"), default=None), "last_r_max": max(get("last_r"), default=None),
                        "last_acc_min": min(get("last_acc"), default=None),
                        "last_acc_max": max(get("last_acc"), default=None),
                        "last_loss_min": min(get("last_loss"), default=None),
                        "last_loss_max": max(get("last_loss"), default=None),
                        "loss_floor": round(floor, 4) if floor else None,
                        "runs_below_floor": sum(below) if below else None, "runs_checked": len(below)})
    notes = ["Per run (min to max over the runs), from events.jsonl's reward updates up to the freeze (the whole run "
             "without one). Labels trained on: the answered pairs of the last update. Their worth in noiseless labels: "
             "times (1 - 2 x flip rate)^2, the most of a noiseless label's information a randomly flipped one holds "
             "(rundata.flip_information_ratio; 9.1% at 34.9%). r: the Pearson correlation of the replay buffer's rewards with the env's true progress "
             "after an update (privileged; what the buffer holds moves it too). Last train accuracy and loss: the last "
             "round's, on every label so far. Flip rate: the labeller's rate of random flips where known (an oracle's; "
             "'-' for a VLM). Loss floor: with answers flipped at that rate a pair's label is a coin whatever the "
             "reward, so a reward that has not fitted the flips themselves cannot score a mean train loss below the "
             "coin's entropy (0.647 nats at 34.9%; for the noise-aware loss the cross-entropy with the closest "
             "probability it allows); runs below it: the last loss under the floor by more than three standard errors "
             "(analysis/rundata.py flip_loss_floor). docs/study.md, 'The noise-aware loss on the GPU'."]
    return Table("reward_fit", "The learned reward over the run: how well it tracked the task, and whether it fitted "
                 "its labeller's random flips", cols, rows, records, notes)


def table_curve(runs: list[Run]) -> Table:
    """Per configuration and task: the run's success between its evaluations, beside the final
    (last-10) value the other tables report. A final value can sit far under what a run held for
    most of its length (a success that comes and goes), or above it; this table says which."""
    prof = [(r, r.success_profile()) for r in runs]
    prof = [(r, p) for r, p in prof if p is not None]
    of = {id(r): p for r, p in prof}
    cols = ["config", "task", "runs", "final success (%)", "mean over the run (%)", "mean after the first 10% (%)",
            "evaluations at 80% or more (%)", "evaluations at 30% or less (%)", "relabelling r, median (min)",
            "reward given at 30% or less / at 80% or more (runs)"]
    rows, records = [], []
    for c, t, gg in by_label_and_task([r for r, _ in prof]):
        ps = [of[id(r)] for r in gg]
        fin = stat(gg, lambda r: r.final_success)
        mean = stat(gg, lambda r: of[id(r)]["mean"])
        after = stat(gg, lambda r: of[id(r)]["mean_after"])
        high = [None if p["share_high"] is None else 100 * p["share_high"] for p in ps]
        low = [None if p["share_low"] is None else 100 * p["share_low"] for p in ps]
        rel = [statistics.median(v) for v in (r.relabel_pearson() for r in gg) if v]
        rel_min = [min(v) for v in (r.relabel_pearson() for r in gg) if v]
        both = [p for p in ps if p["reward_low"] is not None and p["reward_high"] is not None]
        given_mean = {k: sum(p[k] for p in both) / len(both) if both else None for k in ("reward_low", "reward_high")}
        rows.append([c, t, str(len(gg)), fmt_stat(fin, fmt_pct), fmt_stat(mean, fmt_pct), fmt_stat(after, fmt_pct),
                     _range(high, lambda x: f"{x:.0f}"), _range(low, lambda x: f"{x:.0f}"),
                     MISSING if not rel else f"{_range(rel, lambda x: f'{x:.3f}')} ({min(rel_min):.3f})",
                     MISSING if not both else
                     f"{given_mean['reward_low']:.2f} / {given_mean['reward_high']:.2f} ({len(both)})"])
        records.append({"config": c, "task": t, "runs": len(gg), "final_success_pct_mean": _pct(fin.mean),
                        "mean_pct_mean": _pct(mean.mean), "mean_after_pct_mean": _pct(after.mean),
                        "share_high_pct_min": min([x for x in high if x is not None], default=None),
                        "share_high_pct_max": max([x for x in high if x is not None], default=None),
                        "share_low_pct_min": min([x for x in low if x is not None], default=None),
                        "share_low_pct_max": max([x for x in low if x is not None], default=None),
                        "relabel_r_median_min": min(rel, default=None), "relabel_r_median_max": max(rel, default=None),
                        "relabel_r_min": min(rel_min, default=None),
                        "reward_given_low_mean": given_mean["reward_low"], "reward_given_high_mean": given_mean["reward_high"],
                        "runs_with_both": len(both)})
    notes = ["Per run, from metrics.jsonl (10 episodes an evaluation, every 10k env steps in the study): final = "
             "the mean of the last 10 evaluations (as the paper, and every other table here); mean over the run = over "
             "all of them; after the first 10% = those past a tenth of the run's length, mean ± sample std over runs; "
             "the shares at 80% or more and at 30% or less of those evaluations, min to max over runs (a run that "
             "learned and kept it has ~0% at 30% or less; one whose success comes and goes has both shares large). "
             "Relabelling r: the Pearson r between the replay buffer's rewards before and after each round's "
             "relabelling (events.jsonl relabel_change, runs since 2026-12-24f), median over the rounds after the "
             "first 10% and up to the freeze, min to max over runs, and the lowest single round in brackets: how far "
             "each round moves the reward SAC trains on, label-free. Reward given: the mean over runs of each run's "
             "mean reward_recent_mean (the rewards SAC was given for the transitions since the previous evaluation, "
             "as the buffer held them) over its evaluations after the first 10% at 30% or less and at 80% or more, "
             "over the runs that have both (their count in brackets): "
             "a dip whose behaviour got as much reward as the successes is the policy gaming the reward, one that "
             "got little is the policy losing what it had (docs/study.md, 'What C3's dips are')."]
    return Table("curve", "Success over the run, beside the final value", cols, rows, records, notes)


def table_labels(runs: list[Run]) -> Table:
    """Per run with labels.jsonl: what its labeller was asked up to the freeze and how that went.

    The runs of one configuration can end far apart (one seed at 95 %, the next at 0); this table
    sets each run's outcome beside its labels: how many of the asked pairs were near ties (the two
    images hardly differ in the task, so a label on them teaches little and a wrong one a lot), and
    how often the answers followed the env's progress."""
    cols = ["config", "task", "seed", "final success (%)", "freeze step", "success at the freeze (%)",
            "frozen reward's r with progress",
            "agreement with new labels (%)", "... with their progress order (%)", "pairs", "answered", "answered showing a success (%)",
            "answers following progress (%)", f"near ties, progress gap < {rundata.NEAR_TIE:g} (%)", "median progress gap"]
    rows, records = [], []
    facts = [(r, r.label_facts()) for r in runs if not r.privileged]
    facts = [(r, f) for r, f in facts if f is not None]
    order = {lab: i for i, lab in enumerate(rundata.label_order({r.label for r, _ in facts}))}
    tasks = {t: i for i, t in enumerate(rundata.TASKS)}
    facts.sort(key=lambda rf: (order[rf[0].label], tasks.get(rf[0].env, len(tasks)), str(rf[0].env),
                               str(rf[0].seed)))
    for r, f in facts:
        final, frozen_r, acc = r.final_success, r.frozen_reward_r, r.frozen_reward_heldout_acc
        pacc = r.frozen_reward_progress_acc
        at_freeze = (r.success_around_freeze() or {}).get("before")
        rows.append([r.label, r.env, str(r.seed), fmt_plain(_pct(final), _pct1),
                     fmt_plain(r.freeze_step, _steps_k) if r.freeze_step is not None else "no freeze",
                     fmt_plain(_pct(at_freeze), lambda x: f"{x:.0f}"),
                     fmt_plain(frozen_r, lambda x: f"{x:.2f}"), fmt_plain(_pct(acc), lambda x: f"{x:.0f}"),
                     fmt_plain(_pct(pacc), lambda x: f"{x:.0f}"),
                     str(f["pairs"]), str(f["answered"]), fmt_plain(_pct(f["success_shown"]), lambda x: f"{x:.0f}"),
                     fmt_plain(_pct(f["agree"]), _pct1),
                     f"{100 * f['near_ties']:.0f}", f"{f['median_gap']:.3f}"])
        records.append({"config": r.label, "task": r.env, "seed": r.seed, "final_success_pct": _pct(final),
                        "freeze_step": r.freeze_step, "success_at_freeze_pct": _pct(at_freeze),
                        "frozen_reward_r": frozen_r,
                        "frozen_reward_new_labels_acc_pct": _pct(acc),
                        "frozen_reward_new_pairs_progress_acc_pct": _pct(pacc), "pairs": f["pairs"], "answered": f["answered"],
                        "answered_showing_success_pct": _pct(f["success_shown"]),
                        "answers_following_progress_pct": _pct(f["agree"]),
                        "near_ties_pct": round(100 * f["near_ties"], 2), "median_progress_gap": round(f["median_gap"], 4)})
    notes = ["Per run whose labels.jsonl is here (collect_runs.py copies it as labels.jsonl.gz; runs collected "
             "before 2026-12-24 lack it): its success at the freeze (the last evaluation before it, what the policy "
             "could do when the reward stopped learning; '-' without a freeze), and its labelled pairs up to the "
             "freeze (all of them when it never froze), read against the env's progress of each side, which the "
             "labeller's records carry and a VLM would not see: pairs asked, pairs answered (0 or 1, not -1), the share of the answered pairs with a successful state on "
             "either side (what the reward was shown of the goal before it froze), the share of the answered pairs of unequal "
             "progress whose label names the side further along, the share of pairs whose two sides' progress "
             f"differ by less than {rundata.NEAR_TIE:g} (near ties: the images hardly differ in the task), and the "
             "median progress difference. The frozen reward's r and its agreement with new labels are those of "
             "the stability table; '... with their progress order': how often that reward ordered the same "
             "new pairs as the env's progress does (near ties left out; privileged like r, but blind to what "
             "the replay buffer holds; runs since 2026-12-24b)."]
    return Table("labels", "The labels of each run up to its freeze: how far apart the asked pairs were, and the "
                 "outcome", cols, rows, records, notes)


def _bench_family(b: dict, paper: dict | None) -> str:
    return rundata.labeller_family(b["model"], paper) or ""


def table_vlm_benchmark(rows_in: list[dict], paper: dict | None = None, calibrations: list[dict] | None = None) -> Table:
    def pct(x):
        return fmt_plain(x, fmt_pct)

    def sec(x):
        return fmt_plain(x, lambda v: f"{v:.2f}")

    cols = ["model", "prompt", "pairs", "accuracy (%)", "accuracy answered (%)", "-1 share (%)", "latency p50 (s)",
            "latency p95 (s)", "requests / comparison", "VLM API calls / comparison", "cost / comparison (USD)"]
    if paper is not None:
        cols.insert(1, "source")
    items = []   # (sort key, row, record)
    for b in rows_in:
        vlm_per = b.get("vlm_calls_per_comparison", b.get("requests_per_comparison"))
        row = [b["model"], b["prompt"], fmt_plain(b.get("pairs"), fmt_int), pct(b.get("accuracy_clear")),
               pct(b.get("accuracy_clear_answered")), pct(b.get("no_preference_share")),
               sec(b.get("latency_p50_s")), sec(b.get("latency_p95_s")),
               fmt_plain(b.get("requests_per_comparison"), lambda v: f"{v:.2f}"),
               fmt_plain(vlm_per, lambda v: f"{v:.2f}"),
               fmt_plain(b.get("cost_per_comparison_usd"), lambda v: f"{v:.6f}")]
        if paper is not None:
            row.insert(1, "ours")
        rec = {k: b.get(k) for k in ("model", "prompt", "path", "pairs", "clear_pairs", "accuracy_clear",
                                     "accuracy_clear_answered", "no_preference_share", "latency_mean_s",
                                     "latency_p50_s", "latency_p95_s", "requests_per_comparison",
                                     "cost_per_comparison_usd", "cost_usd", "stopped")}
        rec.update({"source": "ours", "vlm_calls_per_comparison": vlm_per})
        fam = _bench_family(b, paper)
        items.append(((0 if fam else 1, fam, b["prompt"], 1, b["model"]), row, rec))
    if paper is not None:
        seen = set()
        for e in rundata.paper_entries(paper, "vlm_benchmark", metric="accuracy_clear_pct"):
            key = (e["model"], e["prompt"])
            if key in seen:
                continue
            seen.add(key)
            get = lambda m: rundata.paper_value(paper, "vlm_benchmark", m, model=e["model"], prompt=e["prompt"])  # noqa: E731
            per = get("requests_per_comparison")
            per_text = fmt_plain(_paper_num(per), lambda v: f"{v:.2f}")
            row = [e["model"], "paper", e["prompt"], fmt_plain(_paper_num(get("pairs")), fmt_int),
                   f"{e['value']:.1f}", NOT_PUBLISHED, NOT_PUBLISHED, NOT_PUBLISHED, NOT_PUBLISHED, per_text, per_text,
                   NOT_PUBLISHED]
            rec = {"model": e["model"], "source": "paper", "prompt": e["prompt"], "pairs": _paper_num(get("pairs")),
                   "clear_pairs": e.get("n"), "accuracy_clear": e["value"] / 100.0,
                   "requests_per_comparison": _paper_num(per), "vlm_calls_per_comparison": _paper_num(per)}
            items.append(((0, e.get("family") or "", e["prompt"], 0, e["model"]), row, rec))
    items.sort(key=lambda x: x[0])
    rows, records = [x[1] for x in items], [x[2] for x in items]
    notes = []
    stopped = [b for b in rows_in if b.get("stopped")]
    if stopped:
        notes.append("Stopped before all pairs were labelled: " + " | ".join(f"{b['model']} {b['prompt']}: {b['stopped']}"
                                                                            for b in stopped))
    notes.append("Accuracy: share of the clear pairs answered with the privileged oracle's label (a -1 counts as "
                 "wrong), as the paper's accuracy on its 750 clear pairs; 'answered' leaves the -1 answers out. "
                 "'oracle-like NAME' is the scripted oracle with the flip rate that gives it NAME's published "
                 "accuracy for that prompt format (`--oracle-like`, train/labelers.py ORACLE_LIKE); its prompt "
                 "format changes only the flip rate and the API calls a VLM would make.")
    for cal in calibrations or []:
        parts = []
        for name, by_prompt in sorted(cal.get("presets", {}).items()):
            for prompt, c in sorted(by_prompt.items()):
                acc = c.get("accuracy_per_seed") or []
                if len(acc) >= 2:
                    parts.append(f"oracle-like {name} prompt {prompt}: flip rate {c['mistake_in_table']:.3f}, "
                                 f"{100 * c['accuracy_mean']:.1f} ± {100 * c['accuracy_std']:.1f}% "
                                 f"(min {100 * min(acc):.1f}, max {100 * max(acc):.1f}; published "
                                 f"{100 * c['published_accuracy']:.1f}%)")
        if parts:
            z = cal.get("oracle_at_mistake_0", {})
            notes.append(f"Over {len(cal.get('seeds', []))} labeller seeds ({pathlib.Path(cal['path']).name}; the noiseless "
                         f"oracle answers {100 * z.get('correct', float('nan')):.1f}% of the {z.get('clear_pairs')} clear "
                         "pairs correctly, so the flip rate is 1 - the published accuracy): " + "; ".join(parts) + ".")
    if paper is not None:
        rel = {e["metric"]: e["value"] for e in rundata.paper_entries(paper, "vlm_benchmark", model="Gemma 3 12B", prompt="one")}
        notes.append("Rows marked 'paper' are the paper's published numbers (analysis/paper_numbers.json; 1,000 pairs, "
                     "200 per task, 150 clear and 50 ambiguous; latency and cost at 40 requests in flight); 'n/p' = not "
                     "published." + (f" The paper gives Gemma 3 12B's costs and latencies only relative to each other: its "
                                     f"single request is {abs(rel['cost_vs_two_stage_pct']):.1f}% cheaper and "
                                     f"{abs(rel['latency_vs_two_stage_pct']):.1f}% faster than its two-stage prompt, and "
                                     f"about {rel['cheaper_than_gpt_4_1_mini_one_x']:.1f}x cheaper per comparison than "
                                     "GPT-4.1 mini's single request." if {"cost_vs_two_stage_pct", "latency_vs_two_stage_pct",
                                                                         "cheaper_than_gpt_4_1_mini_one_x"} <= set(rel) else ""))
    return Table("vlm_benchmark", "Offline VLM benchmark (accuracy on clear pairs, a -1 counting as wrong; "
                 "latency per comparison; cost in USD per comparison)", cols, rows, records, notes,
                 empty="no benchmark results found")


def table_differences(runs: list[Run], paper: dict | None) -> Table:
    """Where ours and the paper's differ by more than the spread over seeds: every cell of the
    success, ablation and freeze tables that both have, with the difference and the spread
    (the larger of our and the paper's sample std; one of them when the other has none)."""
    rows, records = [], []
    if paper is None:
        return Table("differences", "Ours vs the paper: differences beyond the spread over seeds", [], [], [], [],
                     empty="(--no-paper)")
    by_label = group(runs, lambda r: r.label)
    cells = group(runs, lambda r: (r.env, r.label))
    checks = []   # (where, metric, stat of ours (scaled), paper entry, formatter)
    for (task, label), g in cells.items():
        e = rundata.paper_value(paper, "success_by_task", "success_pct", task=task, config=rundata.paper_config(label))
        checks.append((f"{rundata.TASK_SHORT.get(task, task)} / {label}", "success (%)",
                       stat(g, lambda r: None if r.final_success is None else 100 * r.final_success), e, _pct1))
    for label, g in by_label.items():
        base = rundata.paper_config(label)
        e = rundata.paper_value(paper, "success_by_task", "success_pct", task="Aggregate", config=base)
        checks.append((f"Aggregate / {label}", "success (%)",
                       stat(g, lambda r: None if r.final_success is None else 100 * r.final_success), e, _pct1))
        checks.append((f"{label}", "VLM API calls", stat(g, lambda r: r.vlm_calls),
                       rundata.paper_value(paper, "components", "api_calls", config=base), fmt_int))
        checks.append((f"{label}", "time (h)", stat(rundata.timed_runs(g), lambda r: r.wall_h),
                       rundata.paper_value(paper, "components", "time_h", config=base), _hours2))
        frozen = [r for r in g if r.freeze_step is not None]
        if frozen:
            checks.append((f"{label}", "freeze step", stat(frozen, lambda r: r.freeze_step),
                           rundata.paper_value(paper, "stability", "freeze_step_mean", config=base, task="all tasks"),
                           _steps_k))
    compared = 0
    for where, metric, st, e, fmt in sorted(checks, key=lambda x: (x[1], x[0])):
        if e is None or st.mean is None:
            continue
        compared += 1
        spreads = [x for x in (st.std, e.get("std")) if x is not None]
        spread = max(spreads) if spreads else None
        diff = st.mean - e["value"]
        beyond = spread is not None and abs(diff) > spread
        if not beyond:
            continue
        rows.append([where, metric, fmt(st.mean) + (f" ± {fmt(st.std)}" if st.std is not None else " (n=1)"),
                     fmt_paper(e, fmt), ("+" if diff > 0 else "-") + fmt(abs(diff)), fmt(spread), str(st.n)])
        records.append({"where": where, "metric": metric, "ours_mean": st.mean, "ours_std": st.std, "ours_n": st.n,
                        "paper": e["value"], "paper_std": e.get("std"), "difference": diff, "spread": spread})
    notes = [f"{compared} cells of ours have a published counterpart; {len(rows)} differ by more than the spread over "
             "seeds (the larger of our and the paper's sample std). Cells without any spread (one run of ours and no "
             "published std) are not judged. Hours depend on the hardware (the paper: one RTX 5090)."]
    return Table("differences", "Ours vs the paper: differences beyond the spread over seeds",
                 ["where", "metric", "ours", "paper", "difference", "spread", "our runs"], rows, records, notes,
                 empty="none (no cell of ours differs beyond the spread)" if compared else "no runs to compare yet")


STUDY_CONFIGS = ("C1", "C2", "C3", "C4", "C5", "C3-two", "C5 (32 px)", "C5 (64 px)", "C5 (encoder)")
STUDY_SEEDS = (0, 1, 2)
STUDY_LABELLER = "oracle-like gemma-3-12b"     # the study's labeller (issue 25): the grid counts its runs


def _study_key(run: Run, labeller: str | None = STUDY_LABELLER) -> str:
    """The run's cell of the study's grid ('C5', 'C5 (32 px)'); a run labelled by anyone but the
    study's labeller (or by no one: the privileged bound) gets a row of its own, 'C5 [oracle]'."""
    feat = run.feature
    key = run.config_name if feat in (None, rundata.DEFAULT_FEATURE) else f"{run.config_name} ({feat})"
    if run.variant is not None:
        key = f"{key} ({run.variant})"
    return key if labeller is None or run.labeller == labeller else f"{key} [{run.labeller}]"


def table_coverage(runs: list[Run], labeller: str | None = STUDY_LABELLER) -> Table:
    """Which runs of the paper's grid (5 tasks x C1..C5, C3-two and the three feature variants of
    C5 x seeds 0-2, with the study's labeller; None: any labeller) are here: per cell the seeds
    with a complete run, and those still running or stopped; runs beside the grid (other
    labellers, the privileged bound) in rows of their own."""
    keys = list(STUDY_CONFIGS) + sorted({_study_key(r, labeller) for r in runs} - set(STUDY_CONFIGS))
    tasks = rundata.task_order(set(rundata.TASKS) | {r.env for r in runs})
    cells = group(runs, lambda r: (_study_key(r, labeller), r.env))
    rows, records, owed = [], [], 0
    for k in keys:
        row = [k]
        for t in tasks:
            g = cells.get((k, t), [])
            done = sorted({r.seed for r in g if r.complete}, key=str)
            part = sorted({r.seed for r in g if not r.complete} - set(done), key=str)
            if k in STUDY_CONFIGS and t in rundata.TASKS:
                owed += sum(1 for sd in STUDY_SEEDS if sd not in done)
            text = " ".join(f"s{sd}" for sd in done) or MISSING
            if part:
                text += " (" + " ".join(f"s{sd}" for sd in part) + " unfinished)"
            row.append(text)
            records.append({"config": k, "task": t, "complete_seeds": " ".join(map(str, done)),
                            "unfinished_seeds": " ".join(map(str, part)), "runs": len(g)})
        rows.append(row)
    total = len(STUDY_CONFIGS) * len(rundata.TASKS) * len(STUDY_SEEDS)
    notes = [f"Seeds with a complete run (summary.json `complete`). The paper's grid has {total} runs "
             f"({len(STUDY_CONFIGS)} configurations x {len(rundata.TASKS)} tasks x seeds "
             f"{STUDY_SEEDS[0]}-{STUDY_SEEDS[-1]}); {owed} of them are not here yet "
             "(`python train/sweep.py --dry-run` lists the commands; the sweep names the feature variants "
             "C5-px32, C5-px64 and C5-encoder)."
             + (f" The grid counts the runs labelled by {labeller} (`--study-labeller`); the rows in brackets are "
                "runs beside it." if labeller else "")]
    twice = {k: g for k, g in group([r for r in runs if r.complete], lambda r: (r.label, r.env, str(r.seed))).items()
             if len(g) > 1}
    if twice:
        notes.append("Complete runs of one configuration, task and seed, each counted as a sample of its own in "
                     "every mean (on a GPU two runs of a seed differ; drop a copy that should not count): "
                     + "; ".join(f"{k[0]} / {rundata.TASK_SHORT.get(k[1], k[1])} / s{k[2]}: "
                                 + ", ".join(r.path.name for r in g) for k, g in sorted(twice.items())) + ".")
    return Table("coverage", "Runs here: seeds with a complete run, per configuration and task",
                 ["config"] + [rundata.TASK_SHORT.get(t, t) for t in tasks], rows, records, notes)


def make_all(runs: list[Run], bench: list[dict], paper: dict | None = None,
             calibrations: list[dict] | None = None, study_labeller: str | None = STUDY_LABELLER) -> list[Table]:
    at_steps = table_success_at_steps(runs, paper)
    tables = [table_coverage(runs, study_labeller), table_success_by_task(runs, paper)] + ([at_steps] if at_steps else []) + [
        table_components(runs, paper), table_features(runs, paper), table_stability(runs, paper)] + (
        [fit] if (fit := table_reward_fit(runs)).rows else []) + (
        [curve] if (curve := table_curve(runs)).rows else []) + (
        [labels] if (labels := table_labels(runs)).rows else []) + [
        table_vlm_benchmark(bench, paper, calibrations)]
    if paper is not None:
        tables.append(table_differences(runs, paper))
    return tables


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
def write(tables: list[Table], out: pathlib.Path, formats: set) -> list[pathlib.Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if "md" in formats:
        p = out / "tables.md"
        p.write_text("\n".join(t.markdown() for t in tables))
        written.append(p)
    if "tex" in formats:
        p = out / "tables.tex"
        p.write_text("% generated by analysis/make_tables.py; needs \\usepackage{booktabs}\n\n"
                     + "\n".join(t.latex() for t in tables))
        written.append(p)
    if "csv" in formats:
        for t in tables:
            p = out / f"{t.name}.csv"
            p.write_text(t.csv())
            written.append(p)
    return written


# the figures of make_figures.py that the Results section shows, in this order, with their captions
FIGURES = (
    ("learning_curves", "Learning curves: success vs env steps per task (mean ± sample std over seeds; hollow "
                        "markers: the paper's final success at 1M env steps)"),
    ("success_vs_calls", "Success vs VLM API calls: a dot per run, per configuration the mean ± sample std over "
                         "its task-seed runs, the paper's configurations hollow"),
    ("success_vs_time", "Success vs wall-clock time per task (mean ± sample std over seeds; hollow markers: the "
                        "paper's final success at its mean run time of that configuration; a log time axis where ours take "
                        "minutes and the paper's hours)"),
    ("freeze_success", "Success around the reward freeze: success vs env steps since the freeze (mean ± std over "
                       "the frozen runs of a configuration), and per configuration the last evaluation before the "
                       "freeze, the first after it, the lowest after it and the final success (a long configuration name "
                       "goes under its bars by number, listed under the panels)"),
    ("calls_per_config", "API calls per configuration: the labeller's own calls and the VLM API calls (made, or "
                         "that a VLM would have made in the oracle's place) beside the paper's (long configuration names by "
                         "number, listed under the panels), and VLM API calls over env steps"),
    ("label_gaps", "What each run's labeller was asked: near ties (progress gap < 0.02) among each label round's "
                   "pairs, a line per run (red: final success below 50%), and the frozen reward's r with progress "
                   "vs the near ties among the pairs it was taught on"),
    ("label_worth", "Success vs what the labels carried: per run, the labels its reward last trained on counted "
                    "in noiseless labels' worth, (1 - 2 x flip rate)^2 each (log axis), against its final success "
                    "and its mean success after the first tenth (hollow: the reward never froze)"),
    ("reward_tracking", "The learned reward while it was trained, a line per run (blue: final success 50% or more): "
                        "the replay buffer's r with progress, and how often the reward ordered each round's new labels "
                        "as answered and its new pairs as the progress does, before training on them (10 rounds pooled; "
                        "dotted: chance)"),
    ("summary_vs_paper", "Success, wall time and VLM API calls per configuration, ours beside the paper's (long "
                         "configuration names by number, listed under the panels)"),
    ("vlm_benchmark", "The offline VLM benchmark: accuracy on clear pairs (ours and the paper's), latency and cost "
                      "per comparison"),
)


def figures_markdown(figures_dir, readme: pathlib.Path | None) -> list[str]:
    """Markdown image lines for the PNGs of ``figures_dir`` (paths relative to the README)."""
    figures_dir = pathlib.Path(figures_dir)
    base = (readme.parent if readme is not None else pathlib.Path(".")).resolve()
    out = []
    for stem, caption in FIGURES:
        png = figures_dir / f"{stem}.png"
        if not png.exists():
            continue
        try:
            rel = png.resolve().relative_to(base)
        except ValueError:
            rel = png.resolve()
        out += [f"![{stem}]({rel.as_posix()})", "", f"*{caption}.*", ""]
    return out


def results_section(tables: list[Table], runs: list[Run], command: str, roots, note: str | None = None,
                    figures_dir=None, readme: pathlib.Path | None = None, figures_command: str | None = None,
                    shown_tables: list[str] | None = None, all_tables: str | None = None) -> str:
    """The README's Results section. ``shown_tables`` (names) picks the tables printed in it, the
    rest are named with a pointer to ``all_tables`` (where every table is); None shows them all."""
    complete = sum(r.complete for r in runs)
    lines = ["## Results", "",
             f"Generated by `{command}` from {len(runs)} run director{'y' if len(runs) == 1 else 'ies'} "
             f"({complete} complete) under {', '.join(f'`{r}`' for r in roots)}; rerun it after new runs. "
             "Success is the share of evaluation episodes that succeeded (at any step; `success` in metrics.jsonl), "
             "per run the mean of its last 10 evaluations; time is the run's wall clock; labeller calls are the "
             "labeller's own requests, VLM API calls those a VLM made or would have made in the oracle's place.", ""]
    if runs:
        envs = Counter(r.env for r in runs)
        steps = sorted({int(r.env_steps) for r in runs if r.env_steps is not None})
        lines += [f"Runs found: {', '.join(f'{t} x{n}' for t, n in sorted(envs.items()))}; env steps per run: "
                  f"{', '.join(map(str, steps)) or '-'}.", ""]
    else:
        lines += ["No run has been found yet: every cell of ours is '- (0 runs)' and the tables show the paper's "
                  "published numbers alone.", ""]
    if note:
        lines += [note.rstrip(), ""]
    fig_cmd = figures_command or ("python analysis/make_figures.py --runs " + " ".join(str(r) for r in roots))
    if figures_dir is not None:
        shown = figures_markdown(figures_dir, readme)
        lines += [f"The figures come from `{fig_cmd}` (PNG; the numbers drawn are in a CSV beside each)."
                  + ("" if shown else " None has been generated yet."), ""]
        lines += shown
    else:
        lines += [f"The figures (success vs wall-clock time per task, success around the reward freeze, calls per "
                  f"configuration, the VLM benchmark) come from `{fig_cmd}`.", ""]
    shown = [t for t in tables if shown_tables is None or t.name in shown_tables]
    for t in shown:
        lines += [t.markdown(), ""]
    rest = [t for t in tables if t not in shown]
    if rest:
        lines += ["The other tables (" + "; ".join(t.title.split(" (")[0] for t in rest) + ") are in "
                  + (f"`{all_tables}`" if all_tables else "the tables file") + ".", ""]
    return "\n".join(lines).rstrip() + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=["runs"], help="directories searched for run directories (default runs/)")
    p.add_argument("--bench", nargs="*", default=None,
                   help="VLM-benchmark (and calibration) result files or directories (default: the --runs directories)")
    p.add_argument("--out", default="runs/analysis", help="where the tables go (default runs/analysis)")
    p.add_argument("--format", default="md,tex,csv", help="comma-separated: md, tex, csv")
    p.add_argument("--paper", action=argparse.BooleanOptionalAction, default=True,
                   help="the paper's published numbers beside ours (analysis/paper_numbers.json; default on)")
    p.add_argument("--paper-file", default=str(rundata.PAPER_FILE), help=argparse.SUPPRESS)
    p.add_argument("--complete-only", action="store_true", help="leave out runs that did not finish")
    p.add_argument("--study-labeller", default=STUDY_LABELLER,
                   help="the labeller whose runs fill the study's grid in the coverage table (others get rows "
                        "of their own); '' = any labeller")
    p.add_argument("--readme", default=None, metavar="FILE",
                   help="also write the README's Results section to FILE; a file that holds the markers "
                        f"{RESULTS_START} ... {RESULTS_END} (README.md) gets the section replaced between them")
    p.add_argument("--figures", default=None, metavar="DIR",
                   help="with --readme: show the PNGs of make_figures.py found in DIR in the Results section "
                        "(default: <first --runs directory>/figures when it exists)")
    p.add_argument("--note", default=None, help="a paragraph for --readme (e.g. the commands that made the runs)")
    p.add_argument("--note-file", default=None, metavar="FILE",
                   help="a Markdown file whose text goes into the Results section (after --note)")
    p.add_argument("--readme-tables", nargs="+", default=None, metavar="NAME",
                   help="only these tables in --readme's section (names as the CSV files: success_by_task, components, "
                        "...); the others are pointed to in OUT/tables.md. Default: every table")
    p.add_argument("--readme-no-variants", action="store_true",
                   help="with --readme: its tables leave out the runs of variants (a configuration name with a "
                        "labeller option or a remedy in parentheses, beyond the paper); OUT/tables.md keeps them")
    p.add_argument("--quiet", action="store_true", help="do not print the Markdown tables")
    return p


def is_variant(label: str) -> bool:
    """A group label of a variant beyond the study's grid: a labeller option or a remedy in
    parentheses ('C5 [oracle-like gemma-3-12b (1 of mistakes -1)]', 'C5 [...] (pessimism 1)')."""
    return "(" in label


RESULTS_START = "<!-- results:start (generated by analysis/make_tables.py --readme) -->"
RESULTS_END = "<!-- results:end -->"


def write_results(path: pathlib.Path, section: str) -> None:
    """Write the Results section to ``path`` between the markers, keeping the rest of the file.
    A new or empty file gets the section alone; a file with text but no markers gets it appended
    (between markers, so the next run replaces it in place); a file with only one of the two
    markers is left untouched and is an error."""
    text = path.read_text() if path.exists() else ""
    block = f"{RESULTS_START}\n{section.rstrip()}\n{RESULTS_END}"
    has_start, has_end = RESULTS_START in text, RESULTS_END in text
    if has_start and has_end:
        head, rest = text.split(RESULTS_START, 1)
        _, tail = rest.split(RESULTS_END, 1)
        path.write_text(f"{head}{block}{tail}")
    elif has_start or has_end:
        raise SystemExit(f"--readme {path}: it has only one of the markers {RESULTS_START!r} and {RESULTS_END!r}; "
                         "fix the file (both, or neither) and run again")
    elif text.strip():
        path.write_text(f"{text.rstrip()}\n\n{block}\n")
    else:
        path.write_text(section)


def main(argv=None) -> list[Table]:
    args = build_parser().parse_args(argv)
    formats = {f.strip() for f in args.format.split(",") if f.strip()}
    bad = formats - {"md", "tex", "csv"}
    if bad:
        raise SystemExit(f"--format: unknown {sorted(bad)} (md, tex, csv)")
    runs = rundata.load_runs(args.runs)
    if args.complete_only:
        runs = [r for r in runs if r.complete]
        rundata.assign_labels(runs)
    bench_roots = args.runs if args.bench is None else args.bench
    bench = rundata.load_benchmarks(rundata.find_benchmark_files(bench_roots))
    calibrations = rundata.load_calibrations(rundata.find_calibration_files(bench_roots))
    paper = rundata.load_paper(args.paper_file) if args.paper else None
    tables = make_all(runs, bench, paper, calibrations, args.study_labeller or None)
    if args.readme_tables:
        unknown = set(args.readme_tables) - {t.name for t in tables}
        if unknown:
            raise SystemExit(f"--readme-tables: unknown {sorted(unknown)}; the tables are {', '.join(t.name for t in tables)}")
    written = write(tables, pathlib.Path(args.out), formats)
    if args.readme:
        shown = list(argv if argv is not None else sys.argv[1:])
        if "--note" in shown:        # the note is printed as its own paragraph
            i = shown.index("--note")
            shown[i:i + 2] = ["--note", "'...'"]
        cmd = "python analysis/make_tables.py " + " ".join(shown)
        note = "\n\n".join(x for x in (args.note, pathlib.Path(args.note_file).read_text().strip()
                                         if args.note_file else None) if x)
        readme = pathlib.Path(args.readme)
        figures = args.figures
        if figures is None and (pathlib.Path(args.runs[0]) / "figures").is_dir():
            figures = str(pathlib.Path(args.runs[0]) / "figures")
        fig_cmd = ("python analysis/make_figures.py --runs " + " ".join(map(str, args.runs))
                   + (f" --out {figures} --formats png" if figures else ""))
        all_md = pathlib.Path(args.out) / "tables.md" if "md" in formats else None
        readme_tables, readme_runs = tables, runs
        if args.readme_no_variants:
            readme_runs = [r for r in runs if not is_variant(r.label)]
            variants = sorted({r.label for r in runs if is_variant(r.label)}, key=rundata.label_order(
                {r.label for r in runs}).index)
            readme_tables = make_all(readme_runs, bench, paper, calibrations, args.study_labeller or None)
            if variants:
                where = f"`{all_md}`" if all_md is not None else "the tables file"
                note = "\n\n".join(x for x in (note, f"The tables below leave out the runs of {len(variants)} "
                                                 f"variant{'s' if len(variants) > 1 else ''} beyond the paper "
                                                 f"({sum(is_variant(r.label) for r in runs)} runs: "
                                                 + "; ".join(variants) + f"); {where} has them.") if x)
        write_results(readme, results_section(readme_tables, runs, cmd.strip(), args.runs, note or None, figures,
                                              readme, fig_cmd, args.readme_tables,
                                              str(all_md) if all_md is not None else None))
        written.append(readme)
    if not args.quiet:
        print("\n".join(t.markdown() for t in tables))
    print(f"{len(runs)} runs, {len(bench)} benchmark results; wrote {', '.join(map(str, written))}", file=sys.stderr)
    return tables


if __name__ == "__main__":
    main()
