"""Regenerate the paper's figures from the run directories on disk (matplotlib, Agg backend).

    python analysis/make_figures.py                               # runs/ -> runs/analysis/
    python analysis/make_figures.py --runs results/study --out results/study/figures --formats png

Figures (PNG and PDF by default, ``--formats``; the numbers drawn are in a CSV beside each):

  learning_curves   success rate vs env steps, one panel per task, one line per configuration: each
                    seed's evaluations interpolated on a grid of ``--grid-steps`` env steps (10k) over
                    the range its seeds share, mean +- sample std over seeds; with the paper's numbers a
                    hollow marker at its final success on the task at 1M env steps.

  success_vs_time   success rate vs wall-clock time, one panel per task, one line per configuration:
                    each seed's evaluations (metrics.jsonl: wall_s, success) linearly interpolated on a
                    5-minute grid (``--grid-min``) over the time range all seeds of the configuration
                    share, then mean +- sample std over seeds (a band where there are two or more).
                    Runs shorter than two grid steps get a grid of 20 steps over their shared range
                    (said in the CSV and on the axis). With the paper's numbers: a hollow marker per
                    configuration at the paper's final success on that task and its mean run time. The
                    time axis is logarithmic where the longest time is over 20x the shortest run's.
  success_vs_calls  final success vs VLM API calls: a dot per run, per configuration the mean +- sample
                    std of both over its task-seed runs (log axis: runs without calls, the privileged
                    bound, are in the CSV only), the paper's configurations as hollow markers.
  freeze_success    success around the reward freeze: (a) success vs env steps since the freeze, per
                    configuration, mean +- sample std over its frozen runs (each run interpolated on a
                    common offset grid, inside its own range only); (b) per configuration, the mean over
                    its frozen runs of the last evaluation before the freeze, the first after it, the
                    lowest after it and the final success (mean of the last 10), with how many dipped.
                    The CSV has the per-run numbers.
  calls_per_config  (a) per configuration: the labeller's own calls and the VLM API calls (made, or that
                    a VLM would have made in the oracle's place; two per comparison under the two-stage
                    prompt), mean +- sample std over task-seed runs, beside the paper's API calls;
                    (b) VLM API calls vs env steps, mean over the runs of a configuration.
  label_gaps        what each run's labeller was asked (runs whose labels.jsonl is kept): (a) the share of
                    near ties (progress gap < 0.02) per label round vs env steps, a line per run, blue when
                    the run's final success reached 50%, red when not; (b) per run, its frozen reward's r
                    with progress vs the near-tie share of its pairs up to the freeze. CSVs: per round and
                    per run.
  label_worth       success vs what the labels carried: per run whose labeller's flip rate is known (an
                    oracle's), the labels its reward last trained on (up to the freeze) times
                    (1 - 2 x flip rate)^2 (log axis), against its final success and its mean success after
                    the first tenth; colour: configuration, marker: task, hollow: never froze. CSV per run.
  reward_tracking   the learned reward while it was trained, a line per run (blue: final success >= 50%):
                    the buffer's r with progress after each update; how often the reward, before a
                    round's update, ordered that round's new labels as answered (label-free) and its
                    pairs of unequal progress as the progress does (privileged), each pooled over 10
                    rounds; below chance there, the policy is exploiting the reward. CSV per update.
  summary_vs_paper  success, wall time and VLM API calls per configuration, ours (mean +- sample std over
                    task-seed runs) beside the paper's published numbers.
  vlm_benchmark     the offline VLM benchmark: accuracy on clear pairs (ours and the paper's), p50
                    latency and cost per comparison, per model and prompt format.

The paper's numbers (analysis/paper_numbers.json) are drawn by default (``--no-paper`` leaves them
out). A figure with nothing of ours to show is still written, and says so.
"""

from __future__ import annotations

import argparse
import csv
import math
import pathlib
import sys
import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import rundata  # noqa: E402
from rundata import Run, stat  # noqa: E402

FALLBACK_STEPS = 20
OURS_COLOR, VLM_COLOR, PAPER_COLOR = "tab:blue", "tab:orange", "0.55"


# --------------------------------------------------------------------------------------------
# the numbers behind the figures (plain functions, so the tests can check them)
# --------------------------------------------------------------------------------------------
def curve(run: Run, x: str = "wall_s") -> tuple[np.ndarray, np.ndarray]:
    """(x, success) of a run's evaluation lines that have both, in x order (x: ``wall_s`` or
    ``env_steps``)."""
    pts = [(float(m[x]), float(m["success"])) for m in run.metrics
           if rundata._number(m.get(x)) is not None and rundata._number(m.get("success")) is not None]
    pts.sort()
    if not pts:
        return np.zeros(0), np.zeros(0)
    t, s = zip(*pts)
    return np.asarray(t), np.asarray(s)


def time_grid(curves, step_s: float) -> tuple[np.ndarray, float]:
    """The grid over the time range every curve covers: multiples of ``step_s``, or 20 equal steps
    over the range when it is shorter than two grid steps. Empty when the curves share no time."""
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return np.zeros(0), step_s
    lo = max(float(c[0][0]) for c in curves)
    hi = min(float(c[0][-1]) for c in curves)
    if hi < lo:
        return np.zeros(0), step_s
    grid = np.arange(math.ceil(lo / step_s) * step_s, hi + 1e-9, step_s)
    if len(grid) >= 2:
        return grid, step_s
    if hi == lo:
        return np.array([lo]), 0.0
    step = (hi - lo) / FALLBACK_STEPS
    return np.linspace(lo, hi, FALLBACK_STEPS + 1), step


def interpolated(runs: list[Run], step_s: float, x: str = "wall_s") -> dict:
    """Mean and sample std of the runs' success on their shared grid of ``x`` (wall-clock time or
    env steps; ``step_s`` is the grid step in that unit)."""
    curves = [curve(r, x) for r in runs]
    grid, step = time_grid(curves, step_s)
    curves = [c for c in curves if len(c[0])]
    if not len(grid):
        return {"t": grid, "mean": grid, "std": grid, "n": len(curves), "step_s": step}
    ys = np.stack([np.interp(grid, t, s) for t, s in curves])
    std = ys.std(axis=0, ddof=1) if len(ys) >= 2 else np.full(len(grid), np.nan)
    return {"t": grid, "mean": ys.mean(axis=0), "std": std, "n": len(ys), "step_s": step}


def freeze_numbers(run: Run) -> dict | None:
    """Success around the reward freeze of one run, or None when it did not freeze (or has no
    evaluation on one side of the freeze)."""
    around = run.success_around_freeze()
    if around is None:
        return None
    return {"run": run, "freeze_step": run.freeze_step, **around, "final10": run.final_success}


def _nan_mean_std(ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column mean, sample std (NaN below two values) and count of a 2-D array with NaN gaps."""
    n = np.sum(~np.isnan(ys), axis=0)
    total = np.nansum(ys, axis=0)
    mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    dev = np.where(np.isnan(ys), 0.0, ys - mean) ** 2
    std = np.where(n >= 2, np.sqrt(np.sum(dev, axis=0) / np.maximum(n - 1, 1)), np.nan)
    return mean, std, n


def offset_grid(series, points: int = 41) -> np.ndarray:
    """A common grid over the union of the series' x ranges: the median spacing of their points
    (``points`` equal steps when that is unknown)."""
    series = [x for x, _ in series if len(x)]
    if not series:
        return np.zeros(0)
    lo, hi = min(float(x[0]) for x in series), max(float(x[-1]) for x in series)
    gaps = np.concatenate([np.diff(x) for x in series if len(x) >= 2]) if any(len(x) >= 2 for x in series) else []
    step = float(np.median(gaps)) if len(gaps) and np.median(gaps) > 0 else (hi - lo) / (points - 1) if hi > lo else 0.0
    if step <= 0:
        return np.array([lo])
    return np.arange(math.floor(lo / step) * step, hi + 1e-9, step)


def on_grid(series, grid: np.ndarray) -> np.ndarray:
    """Each (x, y) series interpolated on ``grid`` inside its own x range, NaN outside it."""
    rows = []
    for x, y in series:
        row = np.full(len(grid), np.nan)
        if len(x):
            inside = (grid >= x[0] - 1e-9) & (grid <= x[-1] + 1e-9)
            row[inside] = np.interp(grid[inside], x, y)
        rows.append(row)
    return np.stack(rows) if rows else np.zeros((0, len(grid)))


def freeze_aligned(runs: list[Run]) -> dict:
    """Success vs env steps since the freeze of the frozen runs: their mean, std and count on one
    offset grid (each run only inside its own range)."""
    series = []
    for r in runs:
        fs = r.freeze_step
        if fs is None:
            continue
        pts = sorted((float(m["env_steps"]) - fs, float(m["success"])) for m in r.metrics
                     if rundata._number(m.get("env_steps")) is not None and rundata._number(m.get("success")) is not None)
        if pts:
            series.append((np.array([p[0] for p in pts]), np.array([p[1] for p in pts])))
    grid = offset_grid(series)
    if not series or not len(grid):
        return {"offset": np.zeros(0), "mean": np.zeros(0), "std": np.zeros(0), "count": np.zeros(0, int), "runs": 0}
    mean, std, n = _nan_mean_std(on_grid(series, grid))
    return {"offset": grid, "mean": mean, "std": std, "count": n, "runs": len(series)}


def calls_curve(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, VLM API calls so far) of a run's evaluation lines."""
    pts = sorted((float(m["env_steps"]), v) for m in run.metrics
                 if rundata._number(m.get("env_steps")) is not None and (v := run.vlm_calls_of(m)) is not None)
    if not pts:
        return np.zeros(0), np.zeros(0)
    return np.array([p[0] for p in pts]), np.array([p[1] for p in pts])


def calls_over_steps(runs: list[Run]) -> dict:
    series = [calls_curve(r) for r in runs]
    series = [s for s in series if len(s[0])]
    grid = offset_grid(series)
    if not series or not len(grid):
        return {"env_steps": np.zeros(0), "mean": np.zeros(0), "std": np.zeros(0), "count": np.zeros(0, int)}
    mean, std, n = _nan_mean_std(on_grid(series, grid))
    return {"env_steps": grid, "mean": mean, "std": std, "count": n}


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------
class Saver:
    def __init__(self, out: pathlib.Path, formats, dpi: int):
        self.out, self.formats, self.dpi = out, list(formats), dpi

    def __call__(self, fig, name: str) -> list[pathlib.Path]:
        paths = []
        for ext in self.formats:
            p = self.out / f"{name}.{ext}"
            fig.savefig(p, dpi=self.dpi, bbox_inches="tight", **({"metadata": {"Software": None}} if ext == "png" else {}))
            paths.append(p)
        plt.close(fig)
        return paths


def short_number(v: float) -> str:
    """A bar's value in a few characters (neighbouring labels must not run into each other):
    19,840 -> '19.8k', 9,920 -> '9.9k', 1,000 -> '1k', 98.6 -> '98.6', 0.372 -> '0.37'."""
    a = abs(v)
    if a >= 1e6:
        return f"{v / 1e6:.3g}M"
    if a >= 1e3:
        return f"{v / 1e3:.3g}k"
    if a >= 10 or a == 0:
        return f"{v:.3g}"
    return f"{v:.2g}"


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def _write_csv(path: pathlib.Path, rows: list[dict], fields: list[str]) -> pathlib.Path:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None or (isinstance(r.get(k), float) and math.isnan(r[k])) else r[k])
                        for k in fields})
    return path


def _labels(runs: list[Run], paper: dict | None) -> list[str]:
    labels = {r.label for r in runs}
    if paper is not None:
        bases = {rundata.paper_config(lab) for lab in labels}
        labels |= {c for c in rundata.PRESETS if c not in bases}
    return rundata.label_order(labels)


def _colors(labels) -> dict:
    """One colour per configuration: tab10's up to ten of them, tab20's (paired shades) beyond, so
    that no two lines of one figure share a colour below twenty configurations."""
    labels = list(labels)
    cmap, n = (plt.get_cmap("tab10"), 10) if len(labels) <= 10 else (plt.get_cmap("tab20"), 20)
    return {c: cmap(i % n) for i, c in enumerate(labels)}


MARKERS = "osD^v<>phXP*d"   # twelve marker shapes: configurations (or tasks) of one figure apart


def _markers(keys) -> dict:
    return {k: MARKERS[i % len(MARKERS)] for i, k in enumerate(keys)}


TICK_WIDTH = 6       # configuration names up to this long (C1 ... C5, C3-two) go under a bar as they are; longer ones by number


def _ticks(labels) -> list[str]:
    """Tick names for bars, one per configuration: a short name (C1 ... C5, C3-two) as it is, a long
    one (a labeller or a variant in brackets) as its number in :func:`_key`'s list."""
    return [c if len(c) <= TICK_WIDTH else f"({i + 1})" for i, c in enumerate(labels)]


def _key(fig, labels, y: float = 0.0) -> float:
    """Under the panels, the long configuration names that the ticks give by number (two columns);
    returns the share of the figure's height it takes (0 when every name fits its tick). The
    figure grows by that much, so the panels keep their size."""
    long = [f"({i + 1}) {c}" for i, c in enumerate(labels) if len(c) > TICK_WIDTH]
    if not long:
        return 0.0
    half = (len(long) + 1) // 2
    cols = [long[:half], long[half:]]
    w, h = fig.get_size_inches()
    extra = 0.16 * half + 0.15                  # inches: one line of 6.5 pt text a row, and a margin
    fig.set_size_inches(w, h + extra)
    share = extra / (h + extra)
    for k, col in enumerate(cols):
        fig.text(0.02 + 0.5 * k, y + share - 0.02 / (h + extra), "\n".join(col), ha="left", va="top",
                 fontsize=6.5, color="0.15")
    return share


def _wrap(label: str, width: int = 48) -> str:
    """A long legend entry over several lines, so that a legend in one panel's space stays in it."""
    return "\n".join(textwrap.wrap(label, width)) if len(label) > width else label


def _success_panels(runs: list[Run], paper: dict | None, x_key: str, grid_step: float, scale: float, xlabel: str,
                    paper_point, col: str, grid_col: str, log_x: bool = False):
    """One panel per task, one line per configuration: success vs ``x_key`` (``wall_s`` or
    ``env_steps``) interpolated on a grid of ``grid_step``, mean ± sample std over seeds, drawn
    at x / ``scale``; ``paper_point(task, config)`` gives the paper's hollow marker, (x, entry) or
    None, beside the first group of each preset; ``log_x``: a log x axis (for x values decades
    apart). Returns the figure and the CSV rows (x in ``col``, the grid step in ``grid_col``)."""
    tasks = rundata.task_order({r.env for r in runs} | (set(rundata.TASKS) if paper is not None else set()))
    labels = _labels(runs, paper)
    colors = _colors(labels)
    beside = rundata.paper_beside(labels)
    n = max(1, len(tasks))
    cols = min(n, 3)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(4.2 * cols, 3.2 * math.ceil(n / cols)),
                             squeeze=False)
    rows = []
    handles: dict[str, object] = {}          # one legend for all panels: label -> a line of it
    seeds: dict[str, set[int]] = {}          # ours: the seed counts per task, for the legend's (n=...)
    for ax, task in zip(axes.flat, tasks):
        fallback, drawn = False, 0
        for c in labels:
            g = [r for r in runs if r.env == task and r.label == c]
            if g:
                d = interpolated(g, grid_step, x_key)
                for i, t in enumerate(d["t"]):
                    rows.append({"task": task, "config": c, "source": "ours", col: float(t),
                                 "success_mean": float(d["mean"][i]), "success_std": float(d["std"][i]),
                                 "seeds": d["n"], grid_col: d["step_s"]})
                if len(d["t"]):
                    drawn += 1
                    fallback |= d["step_s"] != grid_step
                    xs = d["t"] / scale
                    (line,) = ax.plot(xs, 100 * d["mean"], color=colors[c], marker="." if len(xs) < 30 else None)
                    handles.setdefault(c, line)
                    seeds.setdefault(c, set()).add(d["n"])
                    if d["n"] >= 2:
                        ax.fill_between(xs, 100 * (d["mean"] - d["std"]), 100 * (d["mean"] + d["std"]),
                                        color=colors[c], alpha=0.2)
            point = paper_point(task, beside[c]) if paper is not None and c in beside else None
            if point is not None:
                x, e = point
                (mark,) = ax.plot([x / scale], [e["value"]], marker="o", mfc="none", ms=7, color=colors[c],
                                  linestyle="none")
                handles.setdefault(f"{beside[c]} paper", mark)
                rows.append({"task": task, "config": beside[c], "source": "paper", col: x,
                             "success_mean": e["value"] / 100.0, "success_std": (e.get("std") or 0) / 100.0,
                             "seeds": e.get("n")})
        if not drawn:
            ax.text(0.5, 0.5, "no runs of ours yet", ha="center", va="center", transform=ax.transAxes, fontsize=9,
                    color="0.3")
        ax.set_title(rundata.TASK_SHORT.get(task, task))
        ax.set_xlabel(xlabel + (" [short runs: 20-step grid]" if fallback else ""))
        ax.set_ylabel("success (%)")
        ax.set_ylim(-3, 103)
        if log_x:
            ax.set_xscale("log")
        else:
            ax.set_xlim(left=0)
        ax.grid(alpha=0.3, which="both" if log_x else "major")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    if not tasks:
        _empty(axes.flat[0], "no runs found")
    if handles:
        # ours first, in the configurations' order, then the paper's markers; one legend, where no
        # panel's curves are (the grid's spare cell, else under the panels)
        def name(label: str) -> str:
            if label not in seeds:
                return label
            lo, hi = min(seeds[label]), max(seeds[label])
            return f"{label} (n={lo})" if lo == hi else f"{label} (n={lo}-{hi} per task)"

        keys = [k for k in handles if k in seeds] + [k for k in handles if k not in seeds]
        spare = list(axes.flat)[len(tasks):]
        where = dict(loc="center", fontsize=7, ncol=1 if len(keys) <= 12 else 2, frameon=False)
        if spare:
            spare[0].legend([handles[k] for k in keys], [_wrap(name(k), 40 if len(keys) > 12 else 56) for k in keys],
                            **where)
        else:
            fig.legend([handles[k] for k in keys], [name(k) for k in keys], loc="lower center", fontsize=7,
                       ncol=min(4, len(keys)), frameon=False, bbox_to_anchor=(0.5, -0.02 * math.ceil(len(keys) / 4)))
    return fig, rows


def time_axis(runs: list[Run], paper: dict | None = None) -> tuple[str, float, bool]:
    """The wall-clock axis of success_vs_time: (unit, seconds per unit, log scale). Hours where the
    longest time drawn (a run's last evaluation, or the paper's mean run time) passes one, else
    minutes; a log scale where that longest time is over 20x the shortest run's (our GPU runs take
    minutes where the paper's take hours)."""
    ends = [float(curve(r)[0][-1]) for r in runs if len(curve(r)[0])]
    longest = max(ends, default=0.0)
    if paper is not None:
        longest = max([longest] + [3600.0 * e["value"] for e in rundata.paper_entries(paper, "components", metric="time_h")])
    unit, scale = ("h", 3600.0) if longest > 3600 else ("min", 60.0)
    positive = [e for e in ends if e > 0]
    return unit, scale, bool(positive) and longest > 20 * min(positive)


def fig_success_vs_time(runs: list[Run], save: Saver, grid_min: float, paper: dict | None = None) -> list[pathlib.Path]:
    # a task's configuration on a GPU and on a CPU: the curve is the GPU runs' (rundata.timed_runs)
    runs = [r for g in rundata.group(runs, lambda r: (r.env, r.label)).values() for r in rundata.timed_runs(g)]
    unit, scale, log_x = time_axis(runs, paper)

    def paper_point(task, config):
        s = rundata.paper_value(paper, "success_by_task", "success_pct", task=task, config=config)
        h = rundata.paper_value(paper, "components", "time_h", config=config)
        return (3600.0 * h["value"], s) if s is not None and h is not None else None

    fig, rows = _success_panels(runs, paper, "wall_s", grid_min * 60, scale,
                                f"wall-clock time ({unit}{', log scale' if log_x else ''})", paper_point,
                                "t_s", "grid_step_s", log_x=log_x)
    cards = rundata.devices(runs)
    fig.suptitle("Success vs wall-clock time (mean ± sample std over seeds" + (f"; {cards}" if cards else "") + ")"
                 + ("; hollow: the paper's final success at its mean run time" if paper is not None else ""), fontsize=10)
    fig.tight_layout()
    paths = save(fig, "success_vs_time")
    paths.append(_write_csv(save.out / "success_vs_time.csv", rows,
                            ["task", "config", "source", "t_s", "success_mean", "success_std", "seeds", "grid_step_s"]))
    return paths


def fig_learning_curves(runs: list[Run], save: Saver, grid_steps: float,
                        paper: dict | None = None) -> list[pathlib.Path]:
    """Success vs env steps per task, mean ± sample std over seeds on a shared grid of env steps;
    the paper's final success (its runs: 1M env steps) as a hollow marker at its run length."""
    paper_steps = float((paper or {}).get("env_steps", 1_000_000))

    def paper_point(task, config):
        e = rundata.paper_value(paper, "success_by_task", "success_pct", task=task, config=config)
        return (paper_steps, e) if e is not None else None

    fig, rows = _success_panels(runs, paper, "env_steps", grid_steps, 1000.0, "env steps (K)", paper_point,
                                "env_steps", "grid_step")
    fig.suptitle("Learning curves: success vs env steps (mean ± sample std over seeds)"
                 + ("; hollow: the paper's final success at 1M env steps" if paper is not None else ""), fontsize=10)
    fig.tight_layout()
    paths = save(fig, "learning_curves")
    paths.append(_write_csv(save.out / "learning_curves.csv", rows,
                            ["task", "config", "source", "env_steps", "success_mean", "success_std", "seeds",
                             "grid_step"]))
    return paths


def fig_success_vs_calls(runs: list[Run], save: Saver, paper: dict | None = None) -> list[pathlib.Path]:
    """Final success against VLM API calls: one dot per run, and per configuration the mean ± sample
    std of both over its task-seed runs; the paper's configurations as hollow markers (its ablation
    table's success and API calls). Runs without calls (the privileged bound) have no place on the log
    axis and are named in the CSV only."""
    labels = _labels(runs, paper)
    colors = _colors(labels)
    beside = rundata.paper_beside(labels)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    rows, drawn = [], 0
    for c in labels:
        g = [r for r in runs if r.label == c]
        pts = [(r.vlm_calls, 100 * r.final_success) for r in g if r.vlm_calls is not None and r.final_success is not None]
        for r in g:
            rows.append({"config": c, "source": "ours", "run": r.path.name, "task": r.env, "seed": r.seed,
                         "vlm_calls": r.vlm_calls, "success_pct": None if r.final_success is None else 100 * r.final_success,
                         "on_axis": bool(r.vlm_calls) and r.final_success is not None})
        pts = [p for p in pts if p[0] > 0]
        if pts:
            drawn += 1
            xs, ys = np.array(pts, dtype=float).T
            ax.scatter(xs, ys, s=12, color=colors[c], alpha=0.45)
            ex = xs.std(ddof=1) if len(xs) >= 2 else 0.0
            ey = ys.std(ddof=1) if len(ys) >= 2 else 0.0
            ax.errorbar([xs.mean()], [ys.mean()], xerr=[ex], yerr=[ey], marker="s", ms=6, color=colors[c], capsize=3,
                        label=f"{c} (runs={len(xs)})")
            rows.append({"config": c, "source": "ours mean", "vlm_calls": float(xs.mean()), "success_pct": float(ys.mean()),
                         "vlm_calls_std": ex if len(xs) >= 2 else None, "success_std": ey if len(ys) >= 2 else None,
                         "runs": len(xs)})
        if paper is not None and c in beside:
            calls = rundata.paper_value(paper, "components", "api_calls", config=beside[c])
            succ = rundata.paper_value(paper, "components", "success_pct", config=beside[c])
            if calls is not None and succ is not None:
                ax.plot([calls["value"]], [succ["value"]], marker="o", mfc="none", ms=9, color=colors[c],
                        linestyle="none", label=f"{beside[c]} paper")
                rows.append({"config": beside[c], "source": "paper", "vlm_calls": calls["value"],
                             "success_pct": succ["value"], "vlm_calls_std": calls.get("std"),
                             "success_std": succ.get("std"), "runs": succ.get("n")})
    if drawn or paper is not None:
        ax.set_xscale("log")
    if not drawn:
        ax.text(0.5, 0.5, "no runs of ours yet", ha="center", va="center", transform=ax.transAxes, fontsize=9,
                color="0.3")
    ax.set_xlabel("VLM API calls per run (made, or that a VLM would have made)")
    ax.set_ylabel("final success (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:     # beside the axes: the runs' dots fill its corners
        handles, names = ax.get_legend_handles_labels()
        ax.legend(handles, [_wrap(n, 44) for n in names], fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  frameon=False)
    ax.set_title("Success vs VLM API calls (dots: runs; squares: mean ± sample std over task-seed runs"
                 + ("; hollow: the paper" if paper is not None else "") + ")", fontsize=9)
    fig.tight_layout()
    paths = save(fig, "success_vs_calls")
    paths.append(_write_csv(save.out / "success_vs_calls.csv", rows,
                            ["config", "source", "run", "task", "seed", "vlm_calls", "success_pct", "vlm_calls_std",
                             "success_std", "runs", "on_axis"]))
    return paths


def fig_freeze(runs: list[Run], save: Saver, paper: dict | None = None) -> list[pathlib.Path]:
    items = [x for x in (freeze_numbers(r) for r in runs) if x is not None]
    items.sort(key=lambda x: (rundata.task_order([x["run"].env]), x["run"].label, str(x["run"].seed)))
    keys = [("before", "last before freeze"), ("first_after", "first after"), ("lowest_after", "lowest after"),
            ("final10", "mean of final 10")]
    labels = rundata.label_order({it["run"].label for it in items})
    colors = _colors(labels)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    aligned_rows = []
    # long configuration names go under the bars by number, the legend (below the panels) gives both
    tick = dict(zip(labels, _ticks(labels)))
    for c in labels:
        d = freeze_aligned([it["run"] for it in items if it["run"].label == c])
        if not len(d["offset"]):
            continue
        x = d["offset"] / 1000.0
        ax1.plot(x, 100 * d["mean"], color=colors[c], label=(f"{tick[c]} " if tick[c] != c else "") + f"{c} ({d['runs']} frozen runs)",
                 marker="." if len(x) < 30 else None)
        ok = d["count"] >= 2
        if ok.any():
            ax1.fill_between(x, 100 * (d["mean"] - np.nan_to_num(d["std"])), 100 * (d["mean"] + np.nan_to_num(d["std"])),
                             where=ok, color=colors[c], alpha=0.2)
        for i in range(len(d["offset"])):
            aligned_rows.append({"config": c, "offset_env_steps": float(d["offset"][i]), "success_mean": float(d["mean"][i]),
                                 "success_std": float(d["std"][i]), "runs": int(d["count"][i])})
    if items:
        ax1.axvline(0, color="k", lw=0.8, ls="--")
        ax1.set_xlabel("env steps since the freeze (K)")
        ax1.set_ylabel("success (%)")
        ax1.set_ylim(-3, 103)
        ax1.grid(alpha=0.3)
        width = 0.8 / len(keys)
        x = np.arange(len(labels))
        for k, (key, name) in enumerate(keys):
            vals = []
            for c in labels:
                v = [it[key] for it in items if it["run"].label == c and it[key] is not None]
                vals.append(100 * float(np.mean(v)) if v else np.nan)
            bars = ax2.bar(x + (k - 1.5) * width, vals, width, label=name)
            ax2.bar_label(bars, labels=["-" if np.isnan(v) else f"{v:.0f}" for v in vals], fontsize=6)
        ticks = []
        for c in labels:
            g = [it for it in items if it["run"].label == c and it["before"] is not None and it["first_after"] is not None]
            dips = sum(it["first_after"] < it["before"] for it in g)
            ticks.append(f"{tick[c]}\n{dips}/{len(g)} dipped")
        ax2.set_xticks(x, ticks, fontsize=7)
        ax2.set_ylabel("success (%), mean over frozen runs")
        ax2.set_ylim(0, 112)
        ax2.legend(fontsize=6, ncol=2)
        ax2.grid(axis="y", alpha=0.3)
    else:
        _empty(ax1, f"no run of ours froze yet ({len(runs)} runs found)")
        _empty(ax2, "")
    ax1.set_title("Success around the freeze", fontsize=10)
    ax2.set_title("Before and after the freeze", fontsize=10)
    handles, names = ax1.get_legend_handles_labels()
    below = 0.0
    if handles:           # under both panels, two columns: long configuration names fit
        rows_needed = (len(handles) + 1) // 2
        below = 0.05 + 0.045 * rows_needed
        fig.legend(handles, names, loc="lower center", ncol=2, fontsize=7, frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
        fig.set_size_inches(11, 3.8 + 0.2 * rows_needed)
    if paper is not None:
        p = {e["metric"]: e["value"] for e in rundata.paper_entries(paper, "stability", config="C5", task="all tasks")}
        if {"froze_runs", "freeze_step_min", "freeze_step_max", "freeze_step_mean", "dip_after_freeze_runs"} <= set(p):
            fig.text(0.5, -0.04, f"Paper, C5: froze in {p['froze_runs']}/15 runs at {p['freeze_step_min'] / 1000:.0f}K-"
                     f"{p['freeze_step_max'] / 1000:.0f}K env steps (mean {p['freeze_step_mean'] / 1000:.1f}K); "
                     f"{p['dip_after_freeze_runs']} of 15 dip right after the freeze; all end at "
                     f"{p.get('final_success_min_pct', float('nan')):.0f}-{p.get('final_success_max_pct', float('nan')):.0f}%.",
                     ha="center", fontsize=8, color="0.25")
    fig.tight_layout(rect=(0, below, 1, 1))
    paths = save(fig, "freeze_success")
    rows = [{"task": it["run"].env, "config": it["run"].label, "seed": it["run"].seed, "freeze_step": it["freeze_step"],
             **{k: it[k] for k, _ in keys}} for it in items]
    paths.append(_write_csv(save.out / "freeze_success.csv", rows,
                            ["task", "config", "seed", "freeze_step"] + [k for k, _ in keys]))
    paths.append(_write_csv(save.out / "freeze_aligned.csv", aligned_rows,
                            ["config", "offset_env_steps", "success_mean", "success_std", "runs"]))
    return paths


LEARNED = 0.5     # label_gaps: a run whose final success reaches this counts as having learned


def fig_label_gaps(runs: list[Run], save: Saver) -> list[pathlib.Path]:
    """What each run's labeller was asked: (a) the share of near ties (progress gap < NEAR_TIE) per
    label round vs env steps, a line per run, by whether the run learned; (b) per run, its frozen
    reward's r with progress vs the near-tie share of its pairs up to the freeze."""
    items = [(r, r.label_rounds(), r.label_facts()) for r in runs if not r.privileged]
    items = [(r, rounds, facts) for r, rounds, facts in items if rounds and facts is not None]
    items.sort(key=lambda x: (x[0].label, rundata.task_order([x[0].env]), str(x[0].seed)))
    labels = rundata.label_order({r.label for r, _, _ in items})
    markers = _markers(labels)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    round_rows, run_rows = [], []
    for r, rounds, facts in items:
        final = r.final_success
        learned = final is not None and final >= LEARNED
        color = "tab:blue" if learned else "tab:red"
        x = [d["env_steps"] / 1000 for d in rounds if d["env_steps"] is not None]
        y = [100 * d["near_ties"] for d in rounds if d["env_steps"] is not None]
        ax1.plot(x, y, color=color, alpha=0.6, lw=1, marker=markers[r.label], ms=2.5)
        if r.freeze_step is not None:
            ax1.plot([r.freeze_step / 1000], [y[-1] if y else 0], "|", color=color, ms=9)
        frozen_r = r.frozen_reward_r
        if frozen_r is not None:
            ax2.scatter(100 * facts["near_ties"], frozen_r, color=color, marker=markers[r.label], s=28)
            ax2.annotate(f"{rundata.TASK_SHORT.get(r.env, r.env)} s{r.seed}", (100 * facts["near_ties"], frozen_r),
                         fontsize=6, xytext=(3, 2), textcoords="offset points")
        for d in rounds:
            round_rows.append({"task": r.env, "config": r.label, "seed": r.seed, "round": d["round"],
                               "env_steps": d["env_steps"], "pairs": d["pairs"], "answered": d["answered"],
                               "near_ties": d["near_ties"], "agree": d["agree"], "median_gap": d["median_gap"]})
        run_rows.append({"task": r.env, "config": r.label, "seed": r.seed, "final_success": final,
                         "freeze_step": r.freeze_step, "frozen_reward_r": frozen_r, "pairs": facts["pairs"],
                         "near_ties": facts["near_ties"], "agree": facts["agree"], "median_gap": facts["median_gap"]})
    if items:
        from matplotlib.lines import Line2D
        handles = [Line2D([], [], color="tab:blue", label=f"final success >= {100 * LEARNED:.0f}%"),
                   Line2D([], [], color="tab:red", label=f"final success < {100 * LEARNED:.0f}%")]
        handles += [Line2D([], [], color="0.3", marker=markers[c], ls="", label=c) for c in labels]
        ax1.legend(handles=handles, fontsize=6, loc="upper left", bbox_to_anchor=(-0.02, -0.24), ncol=2,
                   frameon=False)       # under the panel: the runs' lines fill it
        ax1.set_xlabel("env steps (K); | = the freeze")
        ax1.set_ylabel(f"near ties among the round's pairs (%)")
        ax1.set_ylim(-3, 103)
        ax1.grid(alpha=0.3)
        ax2.set_xlabel(f"near ties among the pairs up to the freeze (%)")
        ax2.set_ylabel("frozen reward's r with progress")
        ax2.grid(alpha=0.3)
        if not run_rows or all(x["frozen_reward_r"] is None for x in run_rows):
            _empty(ax2, "no run with labels froze")
    else:
        _empty(ax1, f"no run with labels.jsonl ({len(runs)} runs found)")
        _empty(ax2, "")
    ax1.set_title(f"Near ties (progress gap < {rundata.NEAR_TIE:g}) per label round", fontsize=10)
    ax2.set_title("The frozen reward vs the near ties it was taught on", fontsize=10)
    fig.tight_layout()
    paths = save(fig, "label_gaps")
    paths.append(_write_csv(save.out / "label_gaps_rounds.csv", round_rows,
                            ["task", "config", "seed", "round", "env_steps", "pairs", "answered", "near_ties", "agree",
                             "median_gap"]))
    paths.append(_write_csv(save.out / "label_gaps.csv", run_rows,
                            ["task", "config", "seed", "final_success", "freeze_step", "frozen_reward_r", "pairs",
                             "near_ties", "agree", "median_gap"]))
    return paths


def label_worth_rows(runs: list[Run]) -> list[dict]:
    """Per run with a known worth (:attr:`rundata.Run.label_worth`): what its reward's labels carried
    in noiseless labels, and how it did (final success, and the mean after its first tenth from
    :meth:`rundata.Run.success_profile`), in task, configuration and seed order."""
    rows = []
    for r in runs:
        worth = r.label_worth
        if worth is None:
            continue
        prof = r.success_profile() or {}
        fit = r.reward_fit() or {}
        rows.append({"task": r.env, "config": r.label, "seed": r.seed, "run": r.path.name,
                     "total_steps": r.total_steps, "flip_rate": r.label_flip_rate, "labels": fit.get("last_pairs"),
                     "worth": round(worth, 2), "froze": r.freeze_step is not None, "freeze_step": r.freeze_step,
                     "final_success_pct": None if r.final_success is None else round(100 * r.final_success, 2),
                     "mean_after_pct": None if prof.get("mean_after") is None else round(100 * prof["mean_after"], 2)})
    rows.sort(key=lambda x: (rundata.task_order([x["task"]]), x["config"], str(x["seed"])))
    return rows


def fig_label_worth(runs: list[Run], save: Saver) -> list[pathlib.Path]:
    """Success against what the labels carried: per run, the answered labels its reward last trained
    on (up to the freeze) counted in noiseless labels (x, log axis), against (a) its final success
    and (b) its mean success after the first tenth of the run; colour: configuration, marker: task,
    filled: the reward froze, hollow: it never did. Runs of a labeller whose flip rate is unknown (a
    VLM) or without labels (the privileged bound) have no place on the axis."""
    rows = label_worth_rows(runs)
    labels = rundata.label_order({x["config"] for x in rows})
    colors = _colors(labels)
    tasks = rundata.task_order({x["task"] for x in rows})
    markers = _markers(tasks)
    fig, axes = plt.subplots(1, 2, figsize=(12.5, 4.0), sharey=True)
    for ax, key, ylabel in ((axes[0], "final_success_pct", "final success (%, last 10 evaluations)"),
                            (axes[1], "mean_after_pct", "mean success after the first tenth (%)")):
        for x in rows:
            if x[key] is None or not x["worth"] > 0:
                continue
            c = colors[x["config"]]
            ax.plot([x["worth"]], [x[key]], ls="none", marker=markers[x["task"]], ms=6, mec=c, mew=1.3,
                    mfc=c if x["froze"] else "none", alpha=0.85)
        ax.set_xscale("log")
        ax.set_xlabel("labels the reward trained on, in noiseless labels' worth (log)")
        ax.set_ylabel(ylabel)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3, which="both")
        if not rows:
            ax.text(0.5, 0.5, f"no run with a known flip rate ({len(runs)} runs found)", ha="center", va="center",
                    transform=ax.transAxes, fontsize=9, color="0.3")
    if rows:
        from matplotlib.lines import Line2D
        handles = [Line2D([], [], color=colors[c], marker="o", ls="", label=c) for c in labels]
        handles += [Line2D([], [], color="0.3", marker=markers[t], ls="", mfc="none",
                           label=rundata.TASK_SHORT.get(t, t)) for t in tasks]
        handles += [Line2D([], [], color="0.3", marker="o", ls="", label="froze"),
                    Line2D([], [], color="0.3", marker="o", ls="", mfc="none", label="never froze")]
        axes[1].legend(handles=handles, fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    lengths = sorted({x["total_steps"] for x in rows if x["total_steps"]})
    span = ", ".join(f"{s / 1e6:g}M" if s >= 1e6 else f"{s / 1e3:g}k" for s in lengths)
    fig.suptitle("Success vs what the labels carried (a flipped label counted at (1 - 2 x flip rate)^2 of a noiseless "
                 "one)" + (f"; runs of {span} env steps" if span else ""), fontsize=9)
    fig.tight_layout()
    paths = save(fig, "label_worth")
    paths.append(_write_csv(save.out / "label_worth.csv", rows,
                            ["task", "config", "seed", "run", "total_steps", "flip_rate", "labels", "worth", "froze",
                             "freeze_step", "final_success_pct", "mean_after_pct"]))
    return paths


TRACK_WINDOW = 10   # reward_tracking: label rounds pooled for the new-label panels (40 pairs a round in C5)


def pooled_window(values: list, weights: list, window: int = TRACK_WINDOW) -> list:
    """Per position i, the weighted mean of ``values`` over the last ``window`` positions up to i
    (entries whose value or weight is None or whose weight is not positive left out; None where
    none is left): a round's 20-40 new pairs score a reward too coarsely to read alone."""
    out = []
    for i in range(len(values)):
        pairs = [(v, w) for v, w in zip(values[max(0, i - window + 1):i + 1], weights[max(0, i - window + 1):i + 1])
                 if v is not None and w is not None and w > 0]
        total = sum(w for _, w in pairs)
        out.append(sum(v * w for v, w in pairs) / total if total > 0 else None)
    return out


def reward_tracking_rows(runs: list[Run], window: int = TRACK_WINDOW) -> list[dict]:
    """Per run with trained reward updates (:meth:`rundata.Run.reward_track`), one row per update:
    the buffer's r with progress, and the new labels' scores pooled over the last ``window`` rounds
    (:func:`pooled_window`; ``new_acc_pooled``, ``progress_acc_pooled``) beside the round's own; with
    the run's final success and freeze step. In configuration, task and seed order."""
    rows = []
    items = [(r, r.reward_track()) for r in runs]
    items = [(r, t) for r, t in items if t]
    order = rundata.label_order({r.label for r, _ in items})
    items.sort(key=lambda x: (order.index(x[0].label), rundata.task_order([x[0].env]), str(x[0].seed)))
    for r, track in items:
        acc = pooled_window([d["new_acc"] for d in track], [d["new_pairs"] for d in track], window)
        prog = pooled_window([d["progress_acc"] for d in track], [d["progress_pairs"] for d in track], window)
        for d, a, p in zip(track, acc, prog):
            rows.append({"task": r.env, "config": r.label, "seed": r.seed, "run": r.path.name,
                         "final_success": r.final_success, "freeze_step": r.freeze_step, **d,
                         "new_acc_pooled": a, "progress_acc_pooled": p})
    return rows


def fig_reward_tracking(runs: list[Run], save: Saver, window: int = TRACK_WINDOW) -> list[pathlib.Path]:
    """How each run's learned reward tracked the task while it was trained: vs env steps, (a) the
    replay buffer's r with progress after each update, (b) how often the reward, before a round's
    update, ordered that round's new pairs as the labeller answered (label-free; pooled over
    ``window`` rounds; chance 50 %), (c) how often it ordered those of unequal progress as the
    progress does (privileged; pooled likewise); a log axis of env steps. A line per run, blue when its final success reached
    50 %, red when not; marker: configuration; a bar at the freeze. A reward the policy exploits
    shows in (b) and (c) below chance: new states it rates high that the labeller rates low."""
    rows = reward_tracking_rows(runs, window)
    by_run: dict = {}
    for x in rows:
        by_run.setdefault(x["run"], []).append(x)
    labels = rundata.label_order({x["config"] for x in rows})
    markers = _markers(labels)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.0), sharex=True)
    panels = (("r", "buffer's r with progress", (-1.0, 1.0), 0.0, 1.0),
              ("new_acc_pooled", f"new labels ordered as answered (%, {window} rounds)", (0, 100), 50.0, 100.0),
              ("progress_acc_pooled", f"new pairs in progress order (%, {window} rounds)", (0, 100), 50.0, 100.0))
    for ax, (key, ylabel, ylim, chance, scale) in zip(axes, panels):
        for name, pts in by_run.items():
            final = pts[0]["final_success"]
            color = "tab:blue" if final is not None and final >= LEARNED else "tab:red"
            xy = [(p["env_steps"] / 1000, scale * p[key]) for p in pts if p[key] is not None and p["env_steps"] is not None]
            if not xy:
                continue
            ax.plot(*zip(*xy), color=color, alpha=0.55, lw=1, marker=markers[pts[0]["config"]], ms=2, markevery=5)
            if pts[0]["freeze_step"] is not None:
                ax.plot([xy[-1][0]], [xy[-1][1]], "|", color=color, ms=9)
        ax.axhline(chance, color="0.4", lw=0.8, ls=":")
        ax.set_ylim(*ylim)
        if rows:
            ax.set_xscale("log")          # the paper's freezes come at 20-300k, runs without one go to 1M
        ax.set_xlabel("env steps (k, log)" if rows else "env steps (k)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        if not rows:
            ax.text(0.5, 0.5, f"no run with trained reward updates ({len(runs)} runs found)", ha="center",
                    va="center", transform=ax.transAxes, fontsize=9, color="0.3")
    if rows:
        from matplotlib.lines import Line2D
        handles = [Line2D([], [], color="tab:blue", label=f"final success >= {100 * LEARNED:.0f}%"),
                   Line2D([], [], color="tab:red", label=f"final success < {100 * LEARNED:.0f}%")]
        handles += [Line2D([], [], color="0.3", marker=markers[c], ls="", label=c) for c in labels]
        handles.append(Line2D([], [], color="0.3", marker="|", ls="", ms=9, label="freeze"))
        axes[2].legend(handles=handles, fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle("The learned reward while it was trained: the buffer's r with progress, and the new labels of each "
                 "round scored before the reward trained on them", fontsize=9)
    fig.tight_layout()
    paths = save(fig, "reward_tracking")
    paths.append(_write_csv(save.out / "reward_tracking.csv", rows,
                            ["task", "config", "seed", "run", "final_success", "freeze_step", "env_steps", "r",
                             "new_pairs", "new_acc", "new_acc_pooled", "progress_pairs", "progress_acc",
                             "progress_acc_pooled"]))
    return paths


def fig_calls(runs: list[Run], save: Saver, paper: dict | None = None) -> list[pathlib.Path]:
    labels = _labels(runs, paper)
    colors = _colors(labels)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.0))
    x = np.arange(len(labels))
    rows = []
    series = [("labeller calls (ours)", lambda r: r.labeler_calls, OURS_COLOR, None),
              ("VLM API calls (ours: made, or a VLM would have made)", lambda r: r.vlm_calls, VLM_COLOR, None)]
    width = 0.27
    for k, (name, getter, color, _) in enumerate(series):
        st = [stat([r for r in runs if r.label == c], getter) for c in labels]
        mean = [np.nan if s.mean is None else s.mean for s in st]
        err = [0 if s.std is None else s.std for s in st]
        bars = ax1.bar(x + (k - 1) * width, mean, width, yerr=err, capsize=2, color=color, label=name)
        ax1.bar_label(bars, labels=["" if np.isnan(v) else f"{v:,.0f}" for v in mean], fontsize=6, rotation=90, padding=2)
        for c, s in zip(labels, st):
            rows.append({"config": c, "source": "ours", "metric": "labeller_calls" if k == 0 else "vlm_calls",
                         "mean": s.mean, "std": s.std, "n": s.n})
    if paper is not None:
        beside = rundata.paper_beside(labels)
        ent = [rundata.paper_value(paper, "components", "api_calls", config=beside[c]) if c in beside else None
               for c in labels]
        vals = [np.nan if e is None else e["value"] for e in ent]
        err = [0 if e is None or e.get("std") is None else e["std"] for e in ent]
        bars = ax1.bar(x + width, vals, width, yerr=err, capsize=2, color=PAPER_COLOR, hatch="//",
                       label="API calls (paper)")
        ax1.bar_label(bars, labels=["" if np.isnan(v) else f"{v:,.0f}" for v in vals], fontsize=6, rotation=90, padding=2)
        for c, e in zip(labels, ent):
            if e is not None:
                rows.append({"config": beside[c], "source": "paper", "metric": "api_calls", "mean": e["value"], "std": e.get("std"),
                             "n": e.get("n")})
    if any(not np.isnan(r["mean"]) and r["mean"] > 0 for r in rows if r["mean"] is not None):
        ax1.set_yscale("log")
        lo, hi = ax1.get_ylim()
        ax1.set_ylim(lo, hi * 4)          # room for the value labels above the bars
    if not any(r["source"] == "ours" and r["n"] for r in rows):
        ax1.text(0.5, 0.92, "no runs of ours yet", ha="center", transform=ax1.transAxes, fontsize=9, color="0.3")
    ax1.set_xticks(x, _ticks(labels), fontsize=7)
    ax1.set_ylabel("calls per run (mean ± std)")
    ax1.set_title("API calls per configuration", fontsize=10)
    ax1.grid(axis="y", alpha=0.3)
    ax1.legend(fontsize=6)
    drawn = 0
    for c in labels:
        d = calls_over_steps([r for r in runs if r.label == c])
        if not len(d["env_steps"]):
            continue
        drawn += 1
        ax2.plot(d["env_steps"] / 1000.0, d["mean"], color=colors[c], label=_wrap(c, 40))
        for i in range(len(d["env_steps"])):
            rows.append({"config": c, "source": "ours", "metric": "vlm_calls_vs_env_steps", "env_steps": float(d["env_steps"][i]),
                         "mean": float(d["mean"][i]), "std": float(d["std"][i]), "n": int(d["count"][i])})
    if drawn:
        ax2.set_xlabel("env steps (K)")
        ax2.set_ylabel("VLM API calls so far (mean over runs)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    else:
        _empty(ax2, "no runs of ours yet")
    ax2.set_title("VLM API calls over a run", fontsize=10)
    below = _key(fig, labels)
    fig.tight_layout(rect=(0, below, 1, 1))
    paths = save(fig, "calls_per_config")
    paths.append(_write_csv(save.out / "calls_per_config.csv", rows,
                            ["config", "source", "metric", "env_steps", "mean", "std", "n"]))
    return paths


def _seed_spread(b: dict, calibrations: list[dict]) -> tuple[float, float] | None:
    """(mean, std) of an oracle-like row's accuracy over labeller seeds, from a calibration file."""
    if b.get("source") != "ours" or not str(b.get("model", "")).startswith("oracle-like "):
        return None
    name = b["model"][len("oracle-like "):]
    for cal in calibrations:
        c = cal.get("presets", {}).get(name, {}).get(b.get("prompt"))
        if c and c.get("accuracy_std") is not None:
            return c["accuracy_mean"], c["accuracy_std"]
    return None


def fig_vlm_benchmark(bench: list[dict], save: Saver, paper: dict | None = None,
                      calibrations: list[dict] | None = None) -> list[pathlib.Path]:
    panels = [("accuracy_clear", "accuracy on clear pairs (%)", 100.0), ("latency_p50_s", "latency p50 (s)", 1.0),
              ("cost_per_comparison_usd", "cost per comparison (USD)", 1.0)]
    rows_in = [dict(b, source="ours") for b in bench]
    if paper is not None:
        for e in rundata.paper_entries(paper, "vlm_benchmark", metric="accuracy_clear_pct"):
            rows_in.append({"model": e["model"], "prompt": e["prompt"], "source": "paper", "accuracy_clear": e["value"] / 100.0,
                            "family": e.get("family")})
    for b in rows_in:
        b.setdefault("family", rundata.labeller_family(b["model"], paper))
    rows_in.sort(key=lambda b: (b.get("family") is None, b.get("family") or "", b["prompt"], b["source"] != "paper",
                                b["model"]))
    fig, axes = plt.subplots(1, 3, figsize=(12, 2.6 + 0.3 * len(rows_in)))
    names = [f"{b['model']}{' (paper)' if b['source'] == 'paper' else ''}"
             f"{', prompt ' + b['prompt'] if b['prompt'] != '-' else ''}" for b in rows_in]
    for ax, (key, title, scale) in zip(axes, panels):
        if not rows_in:
            _empty(ax, "no benchmark results found")
        else:
            vals = [np.nan if b.get(key) is None else scale * b[key] for b in rows_in]
            y = np.arange(len(rows_in))
            bars = ax.barh(y, vals, color=[PAPER_COLOR if b["source"] == "paper" else OURS_COLOR for b in rows_in],
                           hatch=None)
            for bar, b in zip(bars, rows_in):
                if b["source"] == "paper":
                    bar.set_hatch("//")
            ax.bar_label(bars, labels=["" if np.isnan(v) else f"{v:.1f}" if key == "accuracy_clear" else f"{v:.3g}"
                                       for v in vals], fontsize=6, padding=2)
            for yi, (v, b) in enumerate(zip(vals, rows_in)):
                if np.isnan(v):
                    ax.text(0, yi, " n/p" if b["source"] == "paper" else " -", va="center", fontsize=6, color="0.3")
            if key == "accuracy_clear":
                for yi, b in enumerate(rows_in):
                    spread = _seed_spread(b, calibrations or [])
                    if spread is not None:
                        ax.errorbar([100 * spread[0]], [yi], xerr=[100 * spread[1]], fmt="o", color="k", ms=3,
                                    capsize=2, lw=0.8, label="mean ± std over labeller seeds" if yi == min(
                                        i for i, bb in enumerate(rows_in) if _seed_spread(bb, calibrations or []))
                                    else None)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=6, loc="lower right")
            ax.set_yticks(y, names, fontsize=7)
            ax.invert_yaxis()
            ax.grid(axis="x", alpha=0.3)
            if key == "accuracy_clear":
                ax.set_xlim(0, 110)
        ax.set_title(title, fontsize=10)
    fig.suptitle("Offline VLM benchmark (hatched: the paper's published numbers)" if paper is not None
                 else "Offline VLM benchmark", fontsize=10)
    fig.tight_layout()
    paths = save(fig, "vlm_benchmark")
    paths.append(_write_csv(save.out / "vlm_benchmark.csv", rows_in,
                            ["model", "prompt", "source", "path"] + [k for k, _, _ in panels]))
    return paths


def fig_summary_vs_paper(runs: list[Run], paper: dict, save: Saver) -> list[pathlib.Path]:
    labels = _labels(runs, paper)
    panels = [("success (%)", lambda r: None if r.final_success is None else 100 * r.final_success, "success_pct"),
              ("wall time (h)", lambda r: r.wall_h, "time_h"), ("VLM API calls", lambda r: r.vlm_calls, "api_calls")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    x = np.arange(len(labels))
    rows = []
    beside = rundata.paper_beside(labels)
    for ax, (title, getter, key) in zip(axes, panels):
        ours = [stat((rundata.timed_runs if key == "time_h" else list)([r for r in runs if r.label == c]), getter)
                for c in labels]
        mean = [np.nan if s.mean is None else s.mean for s in ours]
        err = [0 if s.std is None else s.std for s in ours]
        ent = [rundata.paper_value(paper, "components", key, config=beside[c]) if c in beside else None
               for c in labels]
        paper_vals = [np.nan if e is None else e["value"] for e in ent]
        paper_err = [0 if e is None or e.get("std") is None else e["std"] for e in ent]
        b1 = ax.bar(x - 0.2, mean, 0.4, yerr=err, capsize=2, color=OURS_COLOR, label="ours (this project)")
        b2 = ax.bar(x + 0.2, paper_vals, 0.4, yerr=paper_err, capsize=2, hatch="//", color=PAPER_COLOR,
                    label="paper (published)")
        for bars, vals in ((b1, mean), (b2, paper_vals)):
            ax.bar_label(bars, labels=["" if np.isnan(v) else short_number(v) for v in vals], fontsize=6,
                         rotation=90, padding=2)
        if key != "success_pct":   # hours and calls of short CPU runs and of the paper differ by decades
            ax.set_yscale("log")
            top = np.nanmax(np.array(mean + paper_vals, dtype=float) + np.array(err + paper_err, dtype=float),
                            initial=1.0)
            ax.set_ylim(top=4 * top)      # room for the rotated value labels above the tallest bar
        else:
            ax.set_ylim(0, 135)           # a success below 0 % is an error bar's artefact, not a value
        ax.set_xticks(x, _ticks(labels), fontsize=7)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        for c, s, e in zip(labels, ours, ent):
            rows.append({"metric": key, "config": c, "ours_mean": s.mean, "ours_std": s.std, "ours_n": s.n,
                         "paper": None if e is None else e["value"], "paper_std": None if e is None else e.get("std")})
    axes[0].legend(fontsize=7)
    cards = rundata.devices(runs)
    fig.suptitle("Ours vs the paper's published numbers (mean ± sample std over task-seed runs; "
                 + (f"ours on {cards}; " if cards else "") + paper.get("cite", "analysis/paper_numbers.json") + ")", fontsize=9)
    below = _key(fig, labels)
    fig.tight_layout(rect=(0, below, 1, 1))
    paths = save(fig, "summary_vs_paper")
    paths.append(_write_csv(save.out / "summary_vs_paper.csv", rows,
                            ["metric", "config", "ours_mean", "ours_std", "ours_n", "paper", "paper_std"]))
    return paths


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=["runs"], help="directories searched for run directories (default runs/)")
    p.add_argument("--bench", nargs="*", default=None,
                   help="VLM-benchmark result files or directories (default: the --runs directories)")
    p.add_argument("--out", default="runs/analysis", help="where the figures go (default runs/analysis)")
    p.add_argument("--grid-min", type=float, default=5.0, help="interpolation grid step in minutes (default 5)")
    p.add_argument("--grid-steps", type=float, default=10_000,
                   help="learning curves: interpolation grid step in env steps (default 10000, rapid.py's evaluations)")
    p.add_argument("--paper", action=argparse.BooleanOptionalAction, default=True,
                   help="draw the paper's published numbers beside ours (default on)")
    p.add_argument("--paper-file", default=str(rundata.PAPER_FILE), help=argparse.SUPPRESS)
    p.add_argument("--formats", default="png,pdf", help="comma-separated image formats (default png,pdf)")
    p.add_argument("--dpi", type=int, default=100, help="PNG resolution (default 100: small files for a README)")
    p.add_argument("--complete-only", action="store_true", help="leave out runs that did not finish")
    return p


def main(argv=None) -> list[pathlib.Path]:
    args = build_parser().parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    if not formats or set(formats) - {"png", "pdf", "svg"}:
        raise SystemExit(f"--formats: choose from png, pdf, svg (got {args.formats!r})")
    save = Saver(out, formats, args.dpi)
    runs = rundata.load_runs(args.runs)
    if args.complete_only:
        runs = [r for r in runs if r.complete]
        rundata.assign_labels(runs)
    bench = rundata.load_benchmarks(rundata.find_benchmark_files(args.runs if args.bench is None else args.bench))
    paper = rundata.load_paper(args.paper_file) if args.paper else None
    paths = fig_learning_curves(runs, save, args.grid_steps, paper)
    paths += fig_success_vs_time(runs, save, args.grid_min, paper)
    paths += fig_success_vs_calls(runs, save, paper)
    paths += fig_freeze(runs, save, paper)
    paths += fig_calls(runs, save, paper)
    paths += fig_label_gaps(runs, save)
    paths += fig_label_worth(runs, save)
    paths += fig_reward_tracking(runs, save)
    calibrations = rundata.load_calibrations(rundata.find_calibration_files(args.runs if args.bench is None else args.bench))
    paths += fig_vlm_benchmark(bench, save, paper, calibrations)
    if paper is not None:
        paths += fig_summary_vs_paper(runs, paper, save)
    print(f"{len(runs)} runs, {len(bench)} benchmark results; wrote {', '.join(map(str, paths))}", file=sys.stderr)
    return paths


if __name__ == "__main__":
    main()
