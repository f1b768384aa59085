"""The two results beyond the paper, from their run directories: scaling the env count, and
labelling in the background (matplotlib, Agg backend).

    python analysis/beyond_paper.py envs  --runs results/scaling     --out results/scaling
    python analysis/beyond_paper.py async --runs results/async_labels --out results/async_labels

``envs``: runs of one task at several ``--num-envs`` (and ``--update-cap`` variants, e.g.
u_max = num_envs / 2), one row per (task, env count, u_max, labeller):

  env_scaling.md/.csv   wall clock to the run's last env step, env steps per second, SAC updates per
                        stored transition, final success (mean of the last 10 evaluations), VLM API
                        calls and the freeze step; mean +- sample std over seeds where there are
                        several, and each group's speed-up over the smallest env count of its task.
  env_scaling.png       four panels against the env count (log scale): wall clock, final success,
                        VLM calls, freeze step; a line per task and u_max rule. The numbers are in
                        env_scaling.csv.

``async``: runs with and without ``async_labels`` (``--async-labels``, or ``--fast-schedule``, against
``--no-async-labels``), paired by task, configuration, seed and labeller latency:

  async_labels.md/.csv  per pair: the wall clock of both, the time the loop blocked on the labeller
                        (``timers_s``: ``label`` when it waited for every round, ``label_wait`` in the
                        background), final success, freeze step and VLM calls, and the wall clock saved.

Run directories are found under ``--runs`` as by make_tables.py; runs that did not finish are
listed in a footnote and kept (their numbers are what they reached). Only what the runs say is
reported: a missing value is '-'.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import rundata  # noqa: E402
from make_tables import MISSING, Table, fmt_stat, write  # noqa: E402
from rundata import Run, stat  # noqa: E402


# --------------------------------------------------------------------------------------------
# what a run says
# --------------------------------------------------------------------------------------------
def update_cap(run: Run):
    """u_max: SAC updates per loop iteration at most (None: no budget)."""
    cap = run.config.get("update_cap")
    return int(cap) if cap else None


def updates_per_transition(run: Run) -> float | None:
    updates, steps = (run.summary or {}).get("sac_updates"), run.env_steps
    return None if updates is None or not steps else float(updates) / float(steps)


def env_steps_per_s(run: Run) -> float | None:
    return None if not run.wall_s or not run.env_steps else run.env_steps / run.wall_s


def async_labels(run: Run) -> bool | None:
    """Whether the run labelled in the background (config.json's ``speed``; older runs: the flat flag)."""
    speed = run.config.get("speed") if isinstance(run.config.get("speed"), dict) else run.config
    value = speed.get("async_labels")
    return None if value is None else bool(value)


def blocked_on_labels_s(run: Run) -> float | None:
    """Seconds the loop stood still for the labeller: every round's labelling when it waited, the
    waits for answers still in flight when it labelled in the background."""
    timers = (run.summary or {}).get("timers_s") or {}
    if "label" not in timers and "label_wait" not in timers:
        return None
    return float(timers.get("label", 0.0)) + float(timers.get("label_wait", 0.0))


def _fmt(x, spec: str) -> str:
    return MISSING if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _incomplete(runs: list[Run]) -> list[str]:
    out = [f"{r.env} {r.label} seed {r.seed}, {r.num_envs} envs: {r.incomplete_reason()} at "
           f"{_fmt(r.env_steps, ',.0f')} env steps" for r in runs if not r.complete]
    return ["Not finished (their numbers are what they reached): " + "; ".join(out) + "."] if out else []


# --------------------------------------------------------------------------------------------
# scaling the env count
# --------------------------------------------------------------------------------------------
def scaling_groups(runs: list[Run]) -> dict:
    """(task, labeller, u_max rule, env count) -> runs. The u_max rule is 'fixed' when the cap is the
    same at every env count of that task and labeller, else each group says its cap per env."""
    groups: dict = {}
    for r in runs:
        if r.num_envs is None:
            continue
        groups.setdefault((r.env, r.labeller, update_cap(r), int(r.num_envs)), []).append(r)
    return groups


def u_max_rule(cap, num_envs: int) -> str:
    if cap is None:
        return "no budget"
    if cap * 2 == num_envs:
        return "u_max = envs / 2"
    return f"u_max = {cap}"


def _series_key(task, labeller, cap, n) -> tuple:
    rule = u_max_rule(cap, n)
    return task, labeller, ("u_max = envs / 2" if rule == "u_max = envs / 2" else rule)


def table_env_scaling(runs: list[Run]) -> Table:
    groups = scaling_groups(runs)
    base_rate: dict = {}
    for (task, lab, cap, n), g in sorted(groups.items(), key=lambda kv: kv[0][3]):
        rate = stat(g, env_steps_per_s).mean
        if rate is not None:
            base_rate.setdefault((task, lab), (n, rate))
    cols = ["task", "labeller", "device", "envs", "u_max", "runs", "env steps", "wall clock (min)", "env steps/s",
            "speed-up", "updates per transition", "final success (%)", "VLM calls", "freeze step (k)"]
    rows, records = [], []
    order = sorted(groups, key=lambda k: (rundata.task_order([k[0]]) and rundata.TASKS.index(k[0])
                                          if k[0] in rundata.TASKS else 99, k[0], k[1], k[3], k[2] or 0))
    for key in order:
        task, lab, cap, n = key
        g = groups[key]
        rate = stat(g, env_steps_per_s)
        base = base_rate.get((task, lab))
        speedup = None if rate.mean is None or base is None else rate.mean / base[1]
        wall, succ = stat(g, lambda r: r.wall_s), stat(g, lambda r: r.final_success)
        calls, freeze = stat(g, lambda r: r.vlm_calls), stat(g, lambda r: r.freeze_step)
        upt, steps = stat(g, updates_per_transition), stat(g, lambda r: r.env_steps)
        device = rundata.devices(g)
        rows.append([rundata.TASK_SHORT.get(task, task), lab, device, str(n), u_max_rule(cap, n), str(len(g)),
                     _fmt(steps.mean, ",.0f"), fmt_stat(wall, lambda x: f"{x / 60:.1f}"),
                     fmt_stat(rate, lambda x: f"{x:,.0f}"),
                     MISSING if speedup is None else f"{speedup:.2f}x (vs {base[0]})",
                     fmt_stat(upt, lambda x: f"{x:.3f}"), fmt_stat(succ, lambda x: f"{100 * x:.1f}"),
                     fmt_stat(calls, lambda x: f"{x:,.0f}"), fmt_stat(freeze, lambda x: f"{x / 1000:.0f}")])
        records.append({"task": task, "labeller": lab, "device": device, "num_envs": n, "update_cap": cap, "runs": len(g),
                        "env_steps": steps.mean, "wall_s_mean": wall.mean, "wall_s_std": wall.std,
                        "env_steps_per_s": rate.mean, "speedup": speedup, "speedup_base_envs": base and base[0],
                        "updates_per_transition": upt.mean, "success_mean": succ.mean, "success_std": succ.std,
                        "vlm_calls_mean": calls.mean, "freeze_step_mean": freeze.mean,
                        "frozen_runs": sum(1 for r in g if r.freeze_step is not None)})
    notes = ["Wall clock: each run's own (summary.json), to its last env step. Speed-up: env steps/s over "
             "the smallest env count of the same task and labeller. Updates per transition: SAC updates / "
             "env steps (the budget's u_max caps the updates per loop iteration, so with more envs each "
             "transition gets fewer). Final success: mean of the last 10 evaluations; mean ± sample std "
             "over seeds."] + _incomplete([r for g in groups.values() for r in g])
    return Table("env_scaling", "Scaling the env count: wall clock, success, VLM calls and freeze step per env count",
                 cols, rows, records, notes)


def fig_env_scaling(runs: list[Run], out: pathlib.Path, formats, dpi: int) -> list[pathlib.Path]:
    groups = scaling_groups(runs)
    series: dict = {}
    for (task, lab, cap, n), g in groups.items():
        series.setdefault(_series_key(task, lab, cap, n), []).append((n, g))
    panels = [("wall clock to the end (min)", lambda r: None if r.wall_s is None else r.wall_s / 60),
              ("final success (%)", lambda r: None if r.final_success is None else 100 * r.final_success),
              ("VLM API calls", lambda r: r.vlm_calls),
              ("freeze step (k env steps)", lambda r: None if r.freeze_step is None else r.freeze_step / 1000)]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    if not series:
        for ax in axes:
            ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
    tasks = rundata.task_order({k[0] for k in series})
    colors = {t: plt.get_cmap("tab10")(i) for i, t in enumerate(tasks)}
    for (task, lab, rule), pts in sorted(series.items()):
        pts.sort(key=lambda p: p[0])
        xs = [n for n, _ in pts]
        dashed = rule == "u_max = envs / 2"
        label = f"{rundata.TASK_SHORT.get(task, task)}, {rule}" + (f" [{lab}]" if len({k[1] for k in series}) > 1 else "")
        for ax, (_, get) in zip(axes, panels):
            means = [stat(g, get).mean for _, g in pts]
            xy = [(x, y) for x, y in zip(xs, means) if y is not None]
            if xy:
                ax.plot(*zip(*xy), marker="o", ls="--" if dashed else "-", color=colors[task],
                        mfc="none" if dashed else colors[task], label=label)
    for ax, (title, _) in zip(axes, panels):
        if series and not ax.lines:
            ax.text(0.5, 0.5, "no run has this value" if "freeze" not in title else "no run froze",
                    ha="center", va="center", transform=ax.transAxes)
        if series:
            ax.set_xscale("log", base=2)
            ax.set_xlabel("parallel envs")
        ax.set_title(title, fontsize=10)
    if series:
        axes[0].legend(fontsize=7)
    cards = [rundata.devices([r for g in groups.values() for r in g])] if groups else []
    fig.suptitle("Scaling the env count (" + ", ".join(cards) + ")" if cards else "Scaling the env count", fontsize=11)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in formats:
        p = out / f"env_scaling.{ext}"
        fig.savefig(p, dpi=dpi, bbox_inches="tight", **({"metadata": {"Software": None}} if ext == "png" else {}))
        paths.append(p)
    plt.close(fig)
    return paths


# --------------------------------------------------------------------------------------------
# labelling in the background
# --------------------------------------------------------------------------------------------
def async_pairs(runs: list[Run]) -> dict:
    """(task, config label, seed, latency, env count) -> {True: run, False: run} (either may be missing)."""
    pairs: dict = {}
    for r in runs:
        mode = async_labels(r)
        if mode is None:
            continue
        key = (r.env, r.config_name, r.seed, r.config.get("oracle_latency"), r.num_envs)
        pairs.setdefault(key, {})[mode] = r
    return pairs


def table_async_labels(runs: list[Run]) -> Table:
    pairs = async_pairs(runs)
    cols = ["task", "config", "seed", "latency (s)", "labels", "wall clock (s)", "blocked on labels (s)",
            "final success (%)", "freeze step (k)", "VLM calls", "wall clock saved"]
    rows, records = [], []
    for key in sorted(pairs, key=lambda k: (rundata.task_order([k[0]])[0], str(k[1]), str(k[2]))):
        task, config, seed, latency, n = key
        both = pairs[key]
        waits, background = both.get(False), both.get(True)
        for mode, r in ((False, waits), (True, background)):
            if r is None:
                continue
            saved = None
            if mode and waits is not None and waits.wall_s and r.wall_s:
                saved = 1.0 - r.wall_s / waits.wall_s
            rows.append([rundata.TASK_SHORT.get(task, task), config, str(seed), _fmt(latency, "g"),
                         "background" if mode else "waits", _fmt(r.wall_s, ",.1f"), _fmt(blocked_on_labels_s(r), ",.1f"),
                         _fmt(None if r.final_success is None else 100 * r.final_success, ".1f"),
                         _fmt(None if r.freeze_step is None else r.freeze_step / 1000, ".0f"),
                         _fmt(r.vlm_calls, ",.0f"), MISSING if saved is None else f"{100 * saved:.1f} %"])
            records.append({"task": task, "config": config, "seed": seed, "oracle_latency": latency, "num_envs": n,
                            "async_labels": mode, "wall_s": r.wall_s, "blocked_on_labels_s": blocked_on_labels_s(r),
                            "final_success": r.final_success, "freeze_step": r.freeze_step, "vlm_calls": r.vlm_calls,
                            "wall_saved_fraction": saved, "complete": r.complete})
    unpaired = [f"{rundata.TASK_SHORT.get(k[0], k[0])} {k[1]} seed {k[2]}" for k, v in pairs.items() if len(v) < 2]
    notes = ["Blocked on labels: summary.json's timers, `label` (the loop waited for every round) plus "
             "`label_wait` (it waited for answers still in flight). Wall clock saved: 1 - background / waits."]
    if unpaired:
        notes.append("Without a partner run (no saving computed): " + "; ".join(unpaired) + ".")
    notes += _incomplete([r for v in pairs.values() for r in v.values()])
    return Table("async_labels", "Labels in the background against waiting for them: wall clock, success, freeze",
                 cols, rows, records, notes)


# --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="beyond_paper.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["envs", "async"], help="envs: scaling the env count; async: background labels")
    p.add_argument("--runs", nargs="+", default=["runs"], help="directories searched for run directories")
    p.add_argument("--out", default="runs/analysis", help="where the tables (and figure) go")
    p.add_argument("--formats", default="png", help="image formats of the figure (png, pdf, svg)")
    p.add_argument("--dpi", type=int, default=100)
    return p


def main(argv=None) -> list[pathlib.Path]:
    args = build_parser().parse_args(argv)
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    if not formats or set(formats) - {"png", "pdf", "svg"}:
        raise SystemExit(f"--formats: choose from png, pdf, svg (got {args.formats!r})")
    runs = rundata.load_runs(args.runs)
    if not runs:
        raise SystemExit(f"no run directories under {' '.join(args.runs)}")
    out = pathlib.Path(args.out)
    if args.what == "envs":
        paths = write([table_env_scaling(runs)], out, {"md", "csv"})
        paths += fig_env_scaling(runs, out, formats, args.dpi)
    else:
        paths = write([table_async_labels(runs)], out, {"md", "csv"})
    print(f"{len(runs)} runs; wrote {', '.join(map(str, paths))}", file=sys.stderr)
    return paths


if __name__ == "__main__":
    main()
