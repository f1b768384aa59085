"""Tests of analysis/make_tables.py and analysis/make_figures.py on real run directories.

A session fixture runs train/rapid.py at tiny scale on the CPU with the study's labeller (the
oracle standing in for Gemma 3 12B, ``--oracle-like gemma-3-12b``): two configurations x two seeds
on one task, one more configuration variant, and a two-stage-prompt run (C3-two) on a second task
(so that a table has missing and partial cells, and the oracle's VLM API calls are twice its own
calls), and the offline VLM benchmark (oracle, oracle-like, and a VLM on the local chat server with
both prompt formats). Every table cell is then checked against numbers this file computes itself
from metrics.jsonl, summary.json and events.jsonl with plain json, and every paper cell against
analysis/paper_numbers.json.
"""

import csv
import gzip
import json
import math
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TRAIN, ANALYSIS = ROOT / "train", ROOT / "analysis"
for p in (str(TRAIN), str(ANALYSIS)):
    if p not in sys.path:
        sys.path.insert(0, p)
pytest.importorskip("franka_pref_envs")
pytest.importorskip("matplotlib")
import make_figures  # noqa: E402
import make_tables  # noqa: E402
import rapid  # noqa: E402
import rundata  # noqa: E402
import vlm_benchmark as vb  # noqa: E402

DRAWER, BUTTON = "FrankaOpenDrawer-v0", "FrankaPushButton-v0"
TINY = ["--num-envs", "2", "--seed-steps", "200", "--query-every", "200", "--pairs-per-round", "8",
        "--query-pool", "200", "--eval-every", "40", "--eval-episodes", "2", "--eval-envs", "2",
        "--batch-size", "32", "--first-updates", "5", "--updates-per-step", "0.25", "--replay-capacity", "2000",
        "--reward-epochs", "1", "--device", "cpu", "--no-progress-bar", "--no-tensorboard", "--labeler", "oracle",
        "--oracle-like", "gemma-3-12b"]


def _flags() -> dict:
    return {s: a for a in rapid.build_parser()._actions for s in a.option_strings}


def _presets_available() -> bool:
    a = _flags().get("--config")
    return a is not None and a.choices is not None and {"C3", "C5", "C3-two"} <= set(a.choices)


def _plan():
    """(run name, args) of the tiny runs. With the presets: C3 and C5 (both with 2 envs, small
    budget, pool and anchors; C5 with permissive stability thresholds so that it freezes); without
    them (an older rapid.py): two explicit flag combinations."""
    flags = _flags()
    if _presets_available():
        small = ["--update-cap", "4", "--anchors", "64", "--candidates", "200", "--pool-size", "16"]
        a = ["--config", "C3"] + small
        # C5 trains on its first round at once here, so that its second round is already a check; the
        # robot drawn, since in so short a run the presets' robot-free anchors look alike (a reward
        # constant on them has no rank correlation, and the check cannot pass)
        b = ["--config", "C5"] + small + ["--stability-rho", "-1", "--stability-delta", "100", "--stability-patience", "1",
                                          "--train-first-round", "--no-hide-robot"]
        variant = b + ["--feature-res", "32"]
        button = ["--config", "C3-two"] + small
    else:
        a = []
        b = ["--config", "custom", "--num-envs", "3"] if "--config" in flags else ["--num-envs", "3"]
        variant = (["--config", "variant"] if "--config" in flags else []) + ["--num-envs", "3", "--prompt", "two"]
        button = a + ["--prompt", "two"]
    plan = []
    for seed in (0, 1):
        plan.append((f"a-s{seed}", ["--env", DRAWER, "--seed", str(seed), "--total-steps", "500"] + a))
        plan.append((f"b-s{seed}", ["--env", DRAWER, "--seed", str(seed), "--total-steps", "500"] + b))
    plan.append(("variant-s0", ["--env", DRAWER, "--seed", "0", "--total-steps", "400"] + variant))
    plan.append(("button-a-s0", ["--env", BUTTON, "--seed", "0", "--total-steps", "300"] + button))
    return plan


def _fake_pairs(path, n=12):
    rng = np.random.default_rng(3)
    frames = vb.synthetic_frames(2 * n, seed=3)
    pa, pb = rng.random(n), rng.random(n)
    sa = sb = np.zeros(n, bool)
    np.savez_compressed(path, meta=np.array(json.dumps({"fake": True})), images_a=frames[0::2], images_b=frames[1::2],
                        progress_a=pa, progress_b=pb, success_a=sa, success_b=sb,
                        oracle_label=vb.oracle_label(pa, pb, sa, sb), clear=np.abs(pa - pb) >= 0.2,
                        task=np.array([DRAWER] * n), goal=np.array(["open the drawer"] * n))


@pytest.fixture(scope="session")
def runs_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis_runs")
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    pending, procs = list(_plan()), []
    t0 = time.time()
    while pending or procs:                # two at a time (the CI machine has 2 cores)
        while pending and len(procs) < 2:
            name, args = pending.pop(0)
            log = open(root / f"{name}.log", "w")
            procs.append((name, log, subprocess.Popen([sys.executable, str(TRAIN / "rapid.py"), *TINY, *args,
                                                       "--run-dir", str(root / "runs" / name)],
                                                      stdout=log, stderr=subprocess.STDOUT, env=env)))
        for item in list(procs):
            name, log, proc = item
            if proc.poll() is not None:
                log.close()
                assert proc.returncode == 0, (root / f"{name}.log").read_text()[-3000:]
                procs.remove(item)
        assert time.time() - t0 < 600, "tiny runs took too long"
        time.sleep(0.2)
    # the offline VLM benchmark: the oracle, and a VLM on the local server (both prompt formats)
    bench = root / "runs" / "bench"
    bench.mkdir()
    _fake_pairs(bench / "pairs.npz")
    assert vb.main(["run", "--pairs", str(bench / "pairs.npz"), "--labeler", "oracle", "--out", str(bench / "oracle.json")]) == 0
    assert vb.main(["run", "--pairs", str(bench / "pairs.npz"), "--labeler", "oracle", "--oracle-like", "gemma-3-12b",
                    "--prompt", "two", "--out", str(bench / "like_two.json")]) == 0
    assert vb.main(["calibrate", "--pairs", str(bench / "pairs.npz"), "--presets", "gemma-3-12b", "--seeds", "3",
                    "--out", str(bench / "calibration.json")]) == 0

    def respond(body, index, headers):     # prefers image 2, reports a cost per request
        r = vb.default_responder(body, index, headers)
        r.body["usage"]["cost"] = 0.0002
        return r

    for prompt in ("one", "two"):
        with vb.LocalChatServer(respond) as srv:
            assert vb.main(["run", "--pairs", str(bench / "pairs.npz"), "--labeler", "vlm", "--prompt", prompt,
                            "--base-url", srv.base_url, "--api-key-env", "UNSET_TEST_KEY", "--concurrency", "4",
                            "--model", "local/test-vlm", "--out", str(bench / f"vlm_{prompt}.json")]) == 0
    return root / "runs"


@pytest.fixture(scope="session")
def tables_out(runs_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("tables")
    tables = make_tables.main(["--runs", str(runs_root), "--out", str(out), "--quiet",
                               "--readme", str(out / "RESULTS.md")])
    return out, {t.name: t for t in tables}


# --------------------------------------------------------------------------------------------
# the test's own reading of the run directories (plain json, no analysis code)
# --------------------------------------------------------------------------------------------
def _jsonl(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


def own_runs(root):
    out = []
    for cfg in sorted(pathlib.Path(root).glob("*/config.json")):
        d = cfg.parent
        config = json.loads(cfg.read_text())
        summary = json.loads((d / "summary.json").read_text())
        metrics = _jsonl(d / "metrics.jsonl")
        events = _jsonl(d / "events.jsonl")
        last = [m["success"] for m in metrics][-10:]
        freeze = [e["env_steps"] for e in events if e.get("event") == "freeze"]
        name = config["config"]
        if config.get("sampling") == "representative" and config.get("sample_features") == "pixels" \
                and config.get("feature_res") != 16:
            name += f" ({config['feature_res']} px)"
        factor = 2 if config.get("prompt") == "two" else 1        # the oracle: one call per comparison
        vlm_calls = summary.get("vlm_calls", summary["labeler_calls"] * factor)
        before = [m["success"] for m in metrics if not m["frozen"]]
        after = [m["success"] for m in metrics if m["frozen"]]
        out.append({"dir": d, "env": config["env"], "label": name, "seed": config["seed"], "config": config,
                    "summary": summary, "final": sum(last) / len(last), "hours": summary["wall_s"] / 3600,
                    "calls": summary["labeler_calls"], "vlm_calls": vlm_calls,
                    "freeze": summary["freeze_step"], "freeze_event": freeze[0] if freeze else None,
                    "dip": (after[0] < before[-1]) if freeze and before and after else None,
                    # the buffer reward's r with progress at the last reward update up to the freeze
                    "frozen_r": ([e["buffer_reward"]["pearson_progress"] for e in events
                                  if e.get("event") == "reward_update" and e["env_steps"] <= freeze[0]
                                  and (e.get("buffer_reward") or {}).get("pearson_progress") is not None]
                                 or [None])[-1] if freeze else None,
                    # the reward's agreement with the new labels of the last round it saw before the freeze
                    "frozen_acc": ([e["new_labels"]["acc"] for e in events
                                    if e.get("event") == "reward_update" and e["env_steps"] <= freeze[0]
                                    and "new_labels" in e] or [None])[-1] if freeze else None,
                    # the largest critic loss over the evaluations after the freeze
                    "critic_after": max([m["critic_loss"] for m in metrics if m["frozen"] and "critic_loss" in m]
                                        or [None], key=lambda x: -1 if x is None else x) if freeze else None,
                    "n_metrics": len(metrics)})
    return out


PAPER = json.loads((ANALYSIS / "paper_numbers.json").read_text())


def paper_entry(table, metric, **match):
    found = [e for e in PAPER["entries"] if e["table"] == table and e["metric"] == metric
             and all(e.get(k) == v for k, v in match.items())]
    assert len(found) <= 1
    return found[0] if found else None


def paper_cell(e, fmt):
    if e is None:
        return "n/p"
    return fmt(e["value"]) + (f" ± {fmt(e['std'])}" if e.get("std") is not None else "")


def _pm(values, scale, fmt):
    if len(values) == 1:
        return f"{fmt(scale * values[0])} (n=1)"
    return f"{fmt(scale * statistics.mean(values))} ± {fmt(scale * statistics.stdev(values))}"


def pct(x):
    return f"{x:.1f}"


def hours(x):
    return f"{x:.2f}" if abs(x) >= 0.1 else f"{x:.4f}"


def whole(x):
    return f"{x:.0f}"


def md_table(text: str, title_start: str) -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows, note lines) of the Markdown table whose bold title starts with title_start."""
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("**" + title_start))
    j = i + 2
    table = []
    while j < len(lines) and lines[j].startswith("|"):
        table.append([c.strip() for c in lines[j].strip("|").split(" | ")])
        j += 1
    notes = []
    while j < len(lines) and not lines[j].startswith("**"):
        if lines[j].strip():
            notes.append(lines[j].strip())
        j += 1
    return table[0], table[2:], notes


# --------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------
PRESETS = ["C1", "C2", "C3", "C4", "C5", "C3-two"]
TASKS = ["FrankaOpenDrawer-v0", "FrankaOpenWindow-v0", "FrankaPushButton-v0", "FrankaSoccer-v0", "FrankaSweepInto-v0"]


def base(label):
    return label.split(" ")[0]


def ordered_labels(own):
    """Our labels plus the presets without runs, in the paper's order (variants after their preset)."""
    labels = {o["label"] for o in own}
    labels |= {c for c in PRESETS if c not in {base(x) for x in labels}}
    return sorted(labels, key=lambda x: (PRESETS.index(base(x)), x))


def test_runs_are_real_and_grouped(runs_root):
    runs = rundata.load_runs([runs_root])
    own = own_runs(runs_root)
    assert len(runs) == len(own) == 6
    assert sorted(r.label for r in runs) == sorted(o["label"] for o in own)
    for r in runs:
        assert not r.notes and r.complete and len(r.metrics) >= 6
        assert r.labeller == "oracle-like gemma-3-12b"
    # the study's labeller through rapid.py: the preset's flip rate for the run's prompt, and the
    # VLM API calls the labeller counts (Labeler.vlm_calls, in the summary's labeler_stats)
    for o in own:
        st = o["summary"]["labeler_stats"]
        two = o["config"]["prompt"] == "two"
        assert o["config"]["oracle_like"] == "gemma-3-12b" and st["oracle_like"] == "gemma-3-12b"
        assert st["mistake"] == (0.291 if two else 0.349)
        assert st["vlm_calls"] == st["comparisons"] * (2 if two else 1) == o["calls"] * (2 if two else 1)
    assert any(o["config"]["prompt"] == "two" for o in own) and any(o["config"]["prompt"] == "one" for o in own)


def test_success_by_task_every_cell(runs_root, tables_out):
    out, tables = tables_out
    own = own_runs(runs_root)
    header, rows, notes = md_table((out / "tables.md").read_text(), "Final success")
    labels = header[2:]
    assert header[:2] == ["task", "source"] and labels == ordered_labels(own)
    assert [(r[0], r[1]) for r in rows] == [(t, s) for t in TASKS + ["Aggregate"] for s in ("ours", "paper")]
    csv_rows = {(r["task"], r["config"], r["source"]): r for r in tables["success_by_task"].records}
    for row in rows:
        task, source = row[0], row[1]
        for label, cell in zip(labels, row[2:]):
            if source == "paper":
                e = paper_entry("success_by_task", "success_pct", task=task, config=base(label))
                assert cell == paper_cell(e, pct), (task, label)
                assert csv_rows[(task, label, "paper")]["success_pct_mean"] == (None if e is None else e["value"])
                continue
            vals = [o["final"] for o in own if (o["env"] == task or task == "Aggregate") and o["label"] == label]
            if not vals:
                assert cell == "- (0 runs)"
                assert csv_rows[(task, label, "ours")]["n"] == 0 and csv_rows[(task, label, "ours")]["success_pct_mean"] is None
                continue
            expect = _pm(vals, 100, pct)
            assert cell.split(" (n=")[0] == expect.split(" (n=")[0], (task, label)
            if len(vals) == 1:
                assert cell.endswith("(n=1)")
            rec = csv_rows[(task, label, "ours")]
            assert rec["n"] == len(vals)
            assert rec["success_pct_mean"] == pytest.approx(100 * statistics.mean(vals))
    # the task with one run: a missing cell everywhere else and a footnote about the short group
    button = next(r for r in rows if r[0] == BUTTON and r[1] == "ours")
    assert sum(c == "- (0 runs)" for c in button[2:]) == len(labels) - 1
    assert any(f"{BUTTON} / " in n and "1 of 2 runs" in n for n in notes)
    # a task without any run of ours: all cells missing, the paper's numbers beside them
    soccer = next(r for r in rows if r[0] == "FrankaSoccer-v0" and r[1] == "ours")
    assert set(soccer[2:]) == {"- (0 runs)"}
    assert any("published numbers" in n and "n/p" in n for n in notes)


def test_success_at_the_shortest_run_length(runs_root, tables_out):
    """Configurations that ran for different lengths (the study's C1 and C2 are shortened to fit a
    machine) are also compared at the shortest length: every cell is the mean over runs of the
    success of their last 10 evaluations up to that step; both tables name each length."""
    out, tables = tables_out
    own = own_runs(runs_root)
    lengths = {}
    for o in own:
        lengths.setdefault(o["label"], []).append(o["config"]["total_steps"])
    lengths = {label: statistics.median(v) for label, v in lengths.items()}
    assert len(set(lengths.values())) > 1            # the fixture: 500, 400 and 300 env steps
    steps = min(lengths.values())
    text = (out / "tables.md").read_text()
    header, rows, notes = md_table(text, f"Success (%) at {steps:,.0f} env steps")
    assert header[0] == "task" and set(header[1:]) == set(lengths)
    assert [r[0] for r in rows] == [t for t in TASKS if any(o["env"] == t for o in own)] + ["Aggregate"]
    for row in rows:
        for label, cell in zip(header[1:], row[1:]):
            vals = []
            for o in own:
                if (o["env"] == row[0] or row[0] == "Aggregate") and o["label"] == label:
                    upto = [m["success"] for m in _jsonl(o["dir"] / "metrics.jsonl") if m["env_steps"] <= steps][-10:]
                    vals.append(sum(upto) / len(upto))
            if not vals:
                assert cell == "- (0 runs)", (row[0], label)
                continue
            assert cell.split(" (n=")[0] == _pm(vals, 100, pct).split(" (n=")[0], (row[0], label)
    recs = [r for r in tables["success_at_steps"].records if r["n"]]
    assert recs and all(r["env_steps"] == steps for r in recs)
    for ns in (notes, md_table(text, "Final success")[2]):
        note = next(n for n in ns if n.startswith("Run length"))
        assert all(f"{label} {n:,.0f}" in note for label, n in lengths.items())


def test_components_every_cell(runs_root, tables_out):
    out, tables = tables_out
    own = own_runs(runs_root)
    header, rows, notes = md_table((out / "tables.md").read_text(), "Ablation summary")
    assert header == ["config", "source", "labeller", "envs", "prompt", "stability", "representative", "runs",
                      "success (%)", "time (h)", "labeller calls", "VLM API calls"]
    ours = [r for r in rows if r[1] == "ours"]
    assert [r[0] for r in ours] == ordered_labels(own)
    for row in ours:
        g = [o for o in own if o["label"] == row[0]]
        if not g:
            assert row[2:7] == ["-"] * 5 and row[7] == "0" and row[8:] == ["- (0 runs)"] * 4
            continue
        cfg = g[0]["config"]

        def flag(key, fn=lambda v: v):
            return "-" if cfg.get(key) is None else str(fn(cfg[key]))
        assert row[2] == "oracle-like gemma-3-12b"
        assert row[3] == str(cfg["num_envs"]) and row[4] == cfg["prompt"]
        assert row[5] == flag("stability", lambda v: "yes" if v else "no")
        assert row[6] == flag("sampling", lambda v: "yes" if v == "representative" else "no")
        assert row[7] == str(len(g))
        assert row[8].split(" (n=")[0] == _pm([o["final"] for o in g], 100, pct).split(" (n=")[0]
        assert row[9].split(" (n=")[0] == _pm([o["hours"] for o in g], 1, hours).split(" (n=")[0]
        assert row[10].split(" (n=")[0] == _pm([o["calls"] for o in g], 1, whole).split(" (n=")[0]
        assert row[11].split(" (n=")[0] == _pm([o["vlm_calls"] for o in g], 1, whole).split(" (n=")[0]
        rec = next(r for r in tables["components"].records if r["config"] == row[0] and r["source"] == "ours")
        assert rec["labeller_calls_mean"] == pytest.approx(statistics.mean(o["calls"] for o in g))
        assert rec["vlm_calls_mean"] == pytest.approx(statistics.mean(o["vlm_calls"] for o in g))
        assert rec["time_h_mean"] == pytest.approx(statistics.mean(o["hours"] for o in g))
    two = next(r for r in ours if r[0] == "C3-two")                      # two VLM calls per comparison
    assert int(two[11].split(" ")[0]) == 2 * int(two[10].split(" ")[0]) > 0
    # the paper's rows: one per preset, right after the last of our rows of that preset, every number
    # exactly the data file's
    paper_rows = [(i, r) for i, r in enumerate(rows) if r[1] == "paper"]
    assert [r[0] for _, r in paper_rows] == PRESETS
    for i, row in paper_rows:
        c = row[0]
        assert base(rows[i - 1][0]) == c and (i + 1 == len(rows) or base(rows[i + 1][0]) != c)
        get = lambda m: paper_entry("components", m, config=c)  # noqa: E731
        assert row[3] == str(get("envs")["value"]) and row[4] == get("prompt")["value"]
        assert row[5] == ("yes" if get("stability")["value"] else "no")
        assert row[6] == ("yes" if get("representative")["value"] else "no")
        assert row[7] == "15"
        assert row[8] == paper_cell(get("success_pct"), pct)
        assert row[9] == paper_cell(get("time_h"), lambda x: f"{x:.2f}")
        assert row[10] == row[11] == paper_cell(get("api_calls"), lambda x: f"{x:,.0f}")
    assert any("VLM API calls are what a VLM made" in n for n in notes)


def test_features_and_stability_cells(runs_root, tables_out):
    out, tables = tables_out
    own = own_runs(runs_root)
    text = (out / "tables.md").read_text()
    rep = [o for o in own if o["config"].get("sampling") == "representative"]
    assert rep
    header, rows, _ = md_table(text, "Sampling-feature ablation")
    assert header == ["features", "source", "configs", "runs", "success (%)", "time (h)", "labeller calls",
                      "VLM API calls", "froze / runs"]
    assert [(r[0], r[1]) for r in rows] == [(f, s) for f in ("16 px", "32 px", "64 px", "encoder") for s in ("ours", "paper")]
    for row in rows:
        if row[1] == "paper":
            get = lambda m: paper_entry("features", m, features=row[0])  # noqa: E731
            assert row[2] == "C5" and row[3] == "15" and row[4] == paper_cell(get("success_pct"), pct)
            assert row[5] == f"{get('time_h')['value']:.2f}" and row[6] == row[7] == f"{get('api_calls')['value']:,.0f}"
            fr = get("froze_runs")
            assert row[8] == (f"{fr['value']} / 15" if fr else "n/p")
            continue
        g = [o for o in rep if f"{o['config']['feature_res']} px" == row[0] and o["config"]["sample_features"] == "pixels"]
        assert row[3] == str(len(g))
        if not g:
            assert row[4:8] == ["- (0 runs)"] * 4 and row[8] == "-"
            continue
        assert row[4].split(" (n=")[0] == _pm([o["final"] for o in g], 100, pct).split(" (n=")[0]
        assert row[5].split(" (n=")[0] == _pm([o["hours"] for o in g], 1, hours).split(" (n=")[0]
        assert row[6].split(" (n=")[0] == _pm([o["calls"] for o in g], 1, whole).split(" (n=")[0]
        assert row[7].split(" (n=")[0] == _pm([o["vlm_calls"] for o in g], 1, whole).split(" (n=")[0]
        assert row[8] == f"{sum(o['freeze'] is not None for o in g)} / {len(g)}"

    header, rows, _ = md_table(text, "Stability stopping")
    assert header == ["config", "task", "source", "froze / runs", "freeze step min", "mean", "max",
                      "dip right after the freeze", "final success of frozen runs (%)", "frozen reward's r with progress",
                      "frozen reward's agreement with new labels (%)", "critic loss after the freeze, max"]
    stab = [o for o in own if o["config"].get("stability") is True or o["freeze"] is not None]
    assert {r[0] for r in rows if r[2] == "ours"} == {o["label"] for o in stab} | {"C4"}

    def k(x):
        return f"{x / 1000:.1f}K" if x >= 1000 else f"{x:.0f}"
    for row in rows:
        if row[2] == "paper":
            get = lambda m: paper_entry("stability", m, config=row[0], task="all tasks")  # noqa: E731
            assert row[1] == "all tasks" and row[3] == f"{get('froze_runs')['value']} / 15"
            assert row[4] == k(get("freeze_step_min")["value"]) and row[6] == k(get("freeze_step_max")["value"])
            assert row[5] == (k(get("freeze_step_mean")["value"]) if get("freeze_step_mean") else "n/p")
            if row[0] == "C5":
                assert row[7] == "11 / 15" and row[8] == "92-100"
            assert row[9] == row[10] == row[11] == "n/p"
            continue
        g = [o for o in stab if o["label"] == row[0] and (row[1] == "all tasks" or o["env"] == row[1])]
        if not g:
            assert row[0] == "C4" and row[3] == "- (0 runs)"
            continue
        steps = [o["freeze"] for o in g if o["freeze"] is not None]
        assert all(o["freeze"] == o["freeze_event"] for o in g)          # summary and events agree
        assert row[3] == f"{len(steps)} / {len(g)}"
        assert row[4:7] == ([k(min(steps)), k(statistics.mean(steps)), k(max(steps))] if steps else ["-"] * 3)
        dips = [o["dip"] for o in g if o["dip"] is not None]
        assert row[7] == (f"{sum(dips)} / {len(dips)}" if dips else "-")
        finals = [o["final"] for o in g if o["freeze"] is not None]
        assert row[8] == (f"{100 * min(finals):.1f}-{100 * max(finals):.1f}" if finals else "-")
        rs = [o["frozen_r"] for o in g if o["frozen_r"] is not None]
        assert row[9] == ("-" if not rs else f"{rs[0]:.2f}" if len(rs) == 1 else f"{min(rs):.2f} to {max(rs):.2f}")
        accs = [100 * o["frozen_acc"] for o in g if o["frozen_acc"] is not None]
        assert row[10] == ("-" if not accs else f"{accs[0]:.0f}" if len(accs) == 1 else
                           f"{min(accs):.0f}-{max(accs):.0f}")
        cl = [o["critic_after"] for o in g if o["critic_after"] is not None]
        assert row[11] == ("-" if not cl else f"{cl[0]:.1f}" if len(cl) == 1 else f"{min(cl):.1f} to {max(cl):.1f}")
    assert any(o["frozen_r"] is not None for o in stab)       # the cell is tested on a real value
    assert any(o["frozen_acc"] is not None for o in stab)
    assert any(o["critic_after"] is not None for o in stab)
    assert any(o["freeze"] is not None for o in stab)                   # the permissive C5 froze
    # the paper's row of a preset follows our rows of it (and of its variants)
    i = next(i for i, r in enumerate(rows) if r[0] == "C5" and r[2] == "paper")
    assert all(base(r[0]) != "C5" for r in rows[i + 1:])


def test_pair_facts_by_hand():
    """pair_facts on four hand-made pairs: one -1 answer, one answered pair showing a success,
    one near tie (gap 0.01 < 0.02), one answer against the progress order."""
    recs = [dict(progress_a=0.1, progress_b=0.5, label=1, success_a=False, success_b=False),    # follows progress
            dict(progress_a=0.9, progress_b=1.0, label=1, success_a=False, success_b=True),     # success shown
            dict(progress_a=0.30, progress_b=0.31, label=-1, success_a=False, success_b=False),  # near tie, -1
            dict(progress_a=0.6, progress_b=0.2, label=1, success_a=False, success_b=False)]    # against progress
    f = rundata.pair_facts(recs)
    assert (f["pairs"], f["answered"]) == (4, 3)
    assert f["success_shown"] == pytest.approx(1 / 3)
    assert f["agree"] == pytest.approx(2 / 3)
    assert f["near_ties"] == pytest.approx(1 / 4)
    assert f["median_gap"] == pytest.approx((0.1 + 0.4) / 2)
    # records without success fields (older labels.jsonl) leave the share unknown, not 0
    bare = [{k: v for k, v in r.items() if not k.startswith("success")} for r in recs]
    assert rundata.pair_facts(bare)["success_shown"] is None
    assert rundata.pair_facts([dict(progress_a=0.1, progress_b=0.2, label=-1)])["success_shown"] is None


def test_labels_table_every_cell(runs_root, tables_out):
    """The per-run labels table against the test's own reading of labels.jsonl: the pairs up to the
    freeze, their answers against the env's progress order, and the near ties (gap < 0.02)."""
    out, tables = tables_out
    header, rows, notes = md_table((out / "tables.md").read_text(), "The labels of each run")
    assert header == ["config", "task", "seed", "final success (%)", "freeze step", "success at the freeze (%)",
                      "frozen reward's r with progress",
                      "agreement with new labels (%)", "... with their progress order (%)", "pairs", "answered",
                      "answered showing a success (%)", "answers following progress (%)", "near ties, progress gap < 0.02 (%)", "median progress gap"]
    own = [o for o in own_runs(runs_root) if (o["dir"] / "labels.jsonl").exists()]
    assert len(rows) == len(own) >= 6
    seen, seen_progress_acc, seen_success, seen_at_freeze = set(), [], [], []
    for row in rows:
        o = next(o for o in own if o["label"] == row[0] and o["env"] == row[1] and str(o["seed"]) == row[2])
        seen.add(o["dir"])
        recs = [r for r in _jsonl(o["dir"] / "labels.jsonl") if o["freeze"] is None or r["env_steps"] <= o["freeze"]]
        gaps = [abs(r["progress_a"] - r["progress_b"]) for r in recs]
        answered = [r for r in recs if r["label"] in (0, 1)]
        ordered = [r for r in answered if r["progress_a"] != r["progress_b"]]
        right = sum((r["label"] == 0) == (r["progress_a"] > r["progress_b"]) for r in ordered)
        assert row[3] == pct(100 * o["final"])
        assert row[4] == ("no freeze" if o["freeze"] is None else
                          f"{o['freeze'] / 1000:.1f}K" if o["freeze"] >= 1000 else str(o["freeze"]))
        evals = [m for m in _jsonl(o["dir"] / "metrics.jsonl") if m.get("success") is not None]
        if o["freeze"] is None:
            assert row[5] == "-"
        else:                     # the last evaluation before the freeze, by the frozen flag the metrics carry
            before = [m for m in evals if not m["frozen"]]
            assert row[5] == (f"{100 * before[-1]['success']:.0f}" if before else "-")
            seen_at_freeze.append(row[5])
        assert row[6] == ("-" if o["frozen_r"] is None else f"{o['frozen_r']:.2f}")
        assert row[7] == ("-" if o["frozen_acc"] is None else f"{100 * o['frozen_acc']:.0f}")
        events = _jsonl(o["dir"] / "events.jsonl")
        pacc = ([e["new_labels"]["progress_acc"] for e in events if e["event"] == "reward_update"
                 and o["freeze"] is not None and e["env_steps"] <= o["freeze"]
                 and "progress_acc" in (e.get("new_labels") or {})] or [None])[-1]
        assert row[8] == ("-" if pacc is None else f"{100 * pacc:.0f}")
        for e in events:          # the progress order covers the round's answered pairs but near ties
            if e["event"] == "reward_update" and "progress_pairs" in (e.get("new_labels") or {}):
                mine = [x for x in _jsonl(o["dir"] / "labels.jsonl") if x["round"] == e["round"]]
                assert e["new_labels"]["progress_pairs"] == sum(abs(x["progress_a"] - x["progress_b"]) >= 0.02
                                                                for x in mine)
                assert 0.0 <= e["new_labels"]["progress_acc"] <= 1.0
        seen_progress_acc.append(pacc)
        assert row[9:11] == [str(len(recs)), str(len(answered))]
        shown = sum(r["success_a"] or r["success_b"] for r in answered)
        assert row[11] == (f"{100 * shown / len(answered):.0f}" if answered else "-")
        seen_success.append(shown)
        assert row[12] == (pct(100 * right / len(ordered)) if ordered else "-")
        assert row[13] == f"{100 * sum(g < 0.02 for g in gaps) / len(gaps):.0f}"
        assert row[14] == f"{statistics.median(gaps):.3f}"
    assert len(seen) == len(own)
    assert any(r[4] != "no freeze" for r in rows) and any(r[4] == "no freeze" for r in rows)   # both cases met
    assert any(x is not None for x in seen_progress_acc)          # the progress-order cell met a real value
    assert len(seen_success) == len(rows)
    assert any(x != "-" for x in seen_at_freeze)                  # a frozen run with an evaluation before it
    # the stand-in's flips: some answers go against the progress order, most follow it (pooled over runs)
    scored = [(float(r[12]), int(r[10])) for r in rows if r[12] != "-"]
    pooled = sum(a * n for a, n in scored) / sum(n for _, n in scored)
    assert 50 < pooled < 100 and min(a for a, _ in scored) < 100, scored


def test_vlm_benchmark_cells(runs_root, tables_out):
    out, _ = tables_out
    header, rows, notes = md_table((out / "tables.md").read_text(), "Offline VLM benchmark")
    assert header == ["model", "source", "prompt", "pairs", "accuracy (%)", "accuracy answered (%)", "-1 share (%)",
                      "latency p50 (s)", "latency p95 (s)", "requests / comparison", "VLM API calls / comparison",
                      "cost / comparison (USD)"]
    files = {("oracle", "-"): "oracle.json", ("oracle-like gemma-3-12b", "two"): "like_two.json",
             ("local/test-vlm", "one"): "vlm_one.json", ("local/test-vlm", "two"): "vlm_two.json"}
    ours = [r for r in rows if r[1] == "ours"]
    assert {(r[0], r[2]) for r in ours} == set(files)
    for row in ours:
        res = json.loads((runs_root / "bench" / files[(row[0], row[2])]).read_text())["overall"]
        assert row[3] == f"{res['pairs']:,}"
        assert row[4] == pct(100 * res["accuracy_clear"]) and row[6] == pct(100 * res["no_preference_share"])
        assert row[7] == f"{res['latency_p50_s']:.2f}" and row[9] == f"{res['requests_per_comparison']:.2f}"
        assert row[10] == f"{res['vlm_calls_per_comparison']:.2f}" and row[11] == f"{res['cost_per_comparison_usd']:.6f}"
    assert {(r[0], r[2]): (r[9], r[10]) for r in ours} == {
        ("oracle", "-"): ("1.00", "1.00"), ("oracle-like gemma-3-12b", "two"): ("1.00", "2.00"),
        ("local/test-vlm", "one"): ("1.00", "1.00"), ("local/test-vlm", "two"): ("2.00", "2.00")}
    paper = [r for r in rows if r[1] == "paper"]
    assert {(r[0], r[2]) for r in paper} == {(m, p) for m in ("Gemma 3 12B", "GPT-4.1 mini") for p in ("one", "two")}
    for row in paper:
        e = paper_entry("vlm_benchmark", "accuracy_clear_pct", model=row[0], prompt=row[2])
        assert row[4] == f"{e['value']:.1f}" and row[3] == "1,000" and row[9] == ("1.00" if row[2] == "one" else "2.00")
        assert row[5] == row[7] == row[11] == "n/p"
    # the stand-in sits right after the paper's row of the model and prompt it stands for
    i = next(i for i, r in enumerate(rows) if r[0] == "oracle-like gemma-3-12b")
    assert rows[i - 1][:3] == ["Gemma 3 12B", "paper", "two"]
    cal = json.loads((runs_root / "bench" / "calibration.json").read_text())["presets"]["gemma-3-12b"]
    assert any("Over 3 labeller seeds" in n and f"{100 * cal['one']['accuracy_mean']:.1f} ± " in n for n in notes)


def test_coverage_of_the_study_grid(runs_root, tables_out):
    out, tables = tables_out
    own = own_runs(runs_root)
    header, rows, notes = md_table((out / "tables.md").read_text(), "Runs here")
    assert header == ["config"] + [rundata.TASK_SHORT[t] for t in TASKS]
    assert [r[0] for r in rows] == PRESETS + ["C5 (32 px)", "C5 (64 px)", "C5 (encoder)"]
    for row in rows:
        for task, cell in zip(TASKS, row[1:]):
            seeds = sorted(o["seed"] for o in own if o["label"] == row[0] and o["env"] == task)
            assert cell == (" ".join(f"s{x}" for x in seeds) or "-"), (row[0], task)
    assert f"{135 - len(own)} of them are not here yet" in notes[0]


def test_differences_beyond_spread(runs_root, tables_out):
    out, tables = tables_out
    own = own_runs(runs_root)
    want = set()
    for key in {(o["env"], o["label"]) for o in own} | {("Aggregate", o["label"]) for o in own}:
        vals = [100 * o["final"] for o in own if o["label"] == key[1] and key[0] in (o["env"], "Aggregate")]
        e = paper_entry("success_by_task", "success_pct", task=key[0], config=base(key[1]))
        if e is None:
            continue
        spread = max(([statistics.stdev(vals)] if len(vals) >= 2 else []) + [e["std"]])
        if abs(statistics.mean(vals) - e["value"]) > spread:
            want.add((rundata.TASK_SHORT.get(key[0], key[0]) + f" / {key[1]}"))
    got = {r["where"] for r in tables["differences"].records if r["metric"] == "success (%)"}
    assert got == want and want                                          # tiny runs learn nothing: far below the paper
    header, rows, notes = md_table((out / "tables.md").read_text(), "Ours vs the paper")
    assert len(rows) == len(tables["differences"].records) and "differ by more than the spread" in notes[0]


def test_formats_written(tables_out):
    out, tables = tables_out
    tex = (out / "tables.tex").read_text()
    # eight tables (the labels one: the fixture's runs keep labels.jsonl), the success at the
    # shortest run length (the fixture's runs differ in length), the reward fit (their rewards
    # trained) and the curve (they were evaluated)
    assert "reward_fit" in tables and tables["reward_fit"].rows and tables["curve"].rows
    assert tex.count("\\toprule") == 11 and tex.count("\\bottomrule") == 11 and "$\\pm$" in tex
    assert "±" not in tex and "success (\\%)" in tex and "paper\\_numbers.json" in tex
    for name in tables:
        csv_text = (out / f"{name}.csv").read_text()
        assert csv_text.splitlines()[0]
    readme = (out / "RESULTS.md").read_text()
    assert readme.startswith("## Results") and "python analysis/make_tables.py --runs" in readme
    assert "**Ablation summary" in readme


def test_truncated_metrics_read_to_last_whole_line(runs_root, tmp_path):
    src = runs_root / "a-s0"
    dst = tmp_path / "killed" / "a-s0"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.pt", "*.npz", "labels"))
    (dst / "summary.json").unlink()                  # killed: no summary
    lines = (src / "metrics.jsonl").read_text().splitlines()
    kept = lines[:5]
    (dst / "metrics.jsonl").write_text("\n".join(kept) + "\n" + lines[5][: len(lines[5]) // 2])
    with pytest.warns(rundata.TruncatedFileWarning, match="last line is torn"):
        run = rundata.load_run(dst)
    assert len(run.metrics) == 5 and not run.complete
    expect = statistics.mean(json.loads(x)["success"] for x in kept)
    assert run.final_success == pytest.approx(expect)
    last = json.loads(kept[-1])
    assert run.wall_s == last["wall_s"] and run.labeler_calls == last["labeler_calls"]
    assert run.vlm_calls == last.get("vlm_calls", last["labeler_calls"])        # C3: single request
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tables = make_tables.main(["--runs", str(tmp_path / "killed"), "--out", str(tmp_path / "t"), "--quiet",
                                   "--no-paper"])
    assert any(issubclass(w.category, rundata.TruncatedFileWarning) for w in caught)
    comp = {t.name: t for t in tables}["components"]
    assert comp.rows[0][6] == "1" and comp.rows[0][7].startswith(pct(100 * expect))
    assert any("no summary.json" in n for n in comp.notes)
    # --complete-only leaves the killed run out: every cell is then missing
    with pytest.warns(rundata.TruncatedFileWarning):
        tables = make_tables.main(["--runs", str(tmp_path / "killed"), "--out", str(tmp_path / "t2"), "--quiet",
                                   "--complete-only", "--no-paper"])
    assert {t.name: t for t in tables}["components"].rows == []


def test_jsonl_read_the_same_gzip_compressed(tmp_path):
    import gzip
    recs = [{"round": 0, "pair": i, "label": i % 2} for i in range(5)]
    text = "".join(json.dumps(r) + "\n" for r in recs).encode()
    (tmp_path / "labels.jsonl.gz").write_bytes(gzip.compress(text))
    assert rundata.read_jsonl(tmp_path / "labels.jsonl") == (recs, [])       # the plain name finds it
    assert rundata.read_jsonl(tmp_path / "labels.jsonl.gz") == (recs, [])
    # a torn last line inside the archive is dropped as in a plain file
    (tmp_path / "torn.jsonl.gz").write_bytes(gzip.compress(text + b'{"round": 1, "pa'))
    with pytest.warns(rundata.TruncatedFileWarning, match="last line is torn"):
        assert rundata.read_jsonl(tmp_path / "torn.jsonl")[0] == recs
    # an archive cut off mid-stream is not trusted at all
    (tmp_path / "cut.jsonl.gz").write_bytes(gzip.compress(text)[:-12])
    with pytest.warns(rundata.TruncatedFileWarning, match="not a whole gzip file"):
        assert rundata.read_jsonl(tmp_path / "cut.jsonl")[0] == []
    assert rundata.read_jsonl(tmp_path / "absent.jsonl") == ([], [])


def _hand_run(d, config, metrics, summary=None):
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(config))
    (d / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))


def test_missing_keys_are_missing_cells(tmp_path):
    _hand_run(tmp_path / "r", {"env": DRAWER, "config": "C2", "seed": 0}, [{"env_steps": 10, "success": 0.5}])
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                                                   "--no-paper"])}
    row = tables["components"].rows[0]
    assert row[:6] == ["C2", "oracle", "-", "-", "-", "-"] and row[7] == "50.0 (n=1)"
    assert row[8:] == ["- (1 run)"] * 3     # no wall_s, no calls anywhere: nothing invented


def test_labellers_are_never_pooled_and_vlm_calls_of_older_runs(tmp_path):
    """Runs of one preset with different labellers form separate groups; runs written before
    rapid.py recorded vlm_calls get them from labeler_calls and the prompt; a recorded value wins."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 0.0, "labeler_calls": 40}]
    common = {"env": DRAWER, "config": "C1", "seed": 0, "prompt": "two", "num_envs": 1}
    _hand_run(tmp_path / "oracle", {**common, "labeler": "oracle"}, m)
    _hand_run(tmp_path / "like", {**common, "labeler": "oracle", "oracle_like": "gemma-3-12b"}, m)
    _hand_run(tmp_path / "vlm", {**common, "labeler": "vlm", "vlm_model": "google/gemma-3-12b-it"}, m)
    _hand_run(tmp_path / "new", {**common, "labeler": "oracle", "oracle_like": "gemma-3-12b", "seed": 1}, m,
              {"labeler_calls": 40, "vlm_calls": 80, "wall_s": 10.0, "complete": True})
    runs = {r.path.name: r for r in rundata.load_runs([tmp_path])}
    assert runs["oracle"].label == "C1 [oracle]" and runs["vlm"].label == "C1 [google/gemma-3-12b-it]"
    assert runs["like"].label == runs["new"].label == "C1 [oracle-like gemma-3-12b]"
    assert runs["oracle"].vlm_calls == runs["like"].vlm_calls == 80        # two requests per comparison
    assert runs["vlm"].vlm_calls == 40                                     # a VLM's calls are its API calls
    assert runs["new"].vlm_calls_recorded and not runs["like"].vlm_calls_recorded
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    comp = tables["components"]
    ours = {r[0]: r for r in comp.rows if r[1] == "ours"}
    assert ours["C1 [oracle-like gemma-3-12b]"][7] == "2" and ours["C1 [oracle-like gemma-3-12b]"][11] == "80 ± 0"
    assert ours["C1 [google/gemma-3-12b-it]"][11] == "40 (n=1)"
    assert [r[0] for r in comp.rows if r[1] == "paper"][0] == "C1"
    assert any("derived" in n for n in comp.notes)


def test_the_privileged_bound_is_never_pooled_with_learned_rewards(tmp_path):
    """A ``--reward privileged`` run labels nothing: it is its own row, named by its reward (and
    its success bonus), beside the learned-reward runs of the same preset and oracle."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 1.0}]
    done = {"complete": True}
    common = {"env": DRAWER, "config": "C5", "seed": 0, "labeler": "oracle", "num_envs": 50}
    _hand_run(tmp_path / "learned", {**common, "reward": "learned"}, [{**m[0], "success": 0.5}], done)
    _hand_run(tmp_path / "priv", {**common, "reward": "privileged", "success_bonus": 0.0}, m, done)
    _hand_run(tmp_path / "bonus", {**common, "reward": "privileged", "success_bonus": 1.0}, m, done)
    runs = {r.path.name: r for r in rundata.load_runs([tmp_path])}
    assert runs["learned"].label == "C5 [oracle]"
    assert runs["priv"].label == "C5 [privileged progress]"
    assert runs["bonus"].label == "C5 [privileged progress + 1 x success]"
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                                                   "--no-paper"])}
    ours = {r[0]: r for r in tables["components"].rows}           # --no-paper: no source column
    assert ours["C5 [oracle]"][7] == "50.0 (n=1)"          # not pooled with the bound's 100
    assert ours["C5 [privileged progress]"][1] == "privileged progress"
    assert ours["C5 [privileged progress + 1 x success]"][7] == "100.0 (n=1)"
    # the study's grid counts the study labeller's runs only; the rest are rows beside it
    cov = {r[0]: r for r in tables["coverage"].rows}
    assert set(cov["C5"][1:]) == {"-"}
    assert cov["C5 [oracle]"][1] == cov["C5 [privileged progress]"][1] == "s0"       # Open Drawer
    like = tmp_path / "like"
    _hand_run(like, {**common, "reward": "learned", "oracle_like": "gemma-3-12b"}, m, done)
    tables = {t.name: t for t in make_tables.main(["--runs", str(like), "--out", str(tmp_path / "o2"), "--quiet",
                                                   "--no-paper"])}
    assert {r[0]: r for r in tables["coverage"].rows}["C5"][1] == "s0"
    # with the paper: the bound alone is still its own column, and the paper has none like it
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path / "priv"), "--out", str(tmp_path / "o3"),
                                                   "--quiet"])}
    by_task = tables["success_by_task"]
    col = by_task.columns.index("C5 [privileged progress]")
    ours, paper = [r for r in by_task.rows if r[0] == DRAWER]
    assert ours[col] == "100.0 (n=1)" and paper[col] == "n/p" and paper[by_task.columns.index("C5")] != "n/p"
    assert not any("privileged" in r[0] for r in tables["differences"].rows)
    # the figures draw the paper beside the first C5 group only, and the bound (no calls) off the log axis
    import csv
    make_figures.main(["--runs", str(tmp_path / "learned"), str(tmp_path / "priv"), "--out", str(tmp_path / "f"),
                       "--formats", "png", "--dpi", "40"])
    rows = list(csv.DictReader(open(tmp_path / "f" / "success_vs_calls.csv")))
    assert [r["on_axis"] for r in rows if r["config"] == "C5 [privileged progress]"] == ["False"]
    assert [r["config"] for r in rows if r["source"] == "paper"].count("C5") == 1
    curves = list(csv.DictReader(open(tmp_path / "f" / "learning_curves.csv")))
    assert {r["config"] for r in curves if r["source"] == "ours"} == {"C5 [oracle]", "C5 [privileged progress]"}


def test_the_feature_ablation_never_pools_labellers(tmp_path):
    """Representative-sampling runs of one feature but different labellers are separate rows of
    the feature table, the paper's row once after them; with one labeller the rows keep the
    feature's plain name."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 1.0}]
    rep = {"env": DRAWER, "config": "C5", "seed": 0, "labeler": "oracle", "num_envs": 50,
           "sampling": "representative", "sample_features": "pixels", "feature_res": 16}
    _hand_run(tmp_path / "noiseless", rep, [{**m[0], "success": 0.5}], {"complete": True})
    _hand_run(tmp_path / "like", {**rep, "oracle_like": "gemma-3-12b"}, m, {"complete": True})
    rows = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"),
                                                 "--quiet"])}["features"].rows
    names = [(r[0], r[1]) for r in rows]
    assert names[:3] == [("16 px [oracle-like gemma-3-12b]", "ours"), ("16 px [oracle]", "ours"), ("16 px", "paper")]
    assert rows[0][4] == "100.0 (n=1)" and rows[1][4] == "50.0 (n=1)"
    alone = {t.name: t for t in make_tables.main(["--runs", str(tmp_path / "like"), "--out", str(tmp_path / "o2"),
                                                  "--quiet"])}["features"].rows
    assert [(r[0], r[1]) for r in alone[:2]] == [("16 px", "ours"), ("16 px", "paper")]


def test_a_freeze_guard_run_is_never_pooled_with_the_papers_rule(tmp_path):
    """--freeze-guard (beyond the paper) makes a row of its own in every table, a cell of its own in
    the coverage grid, and stays out of the paper's sampling-feature ablation."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 1.0}]
    rep = {"env": DRAWER, "config": "C5", "seed": 0, "labeler": "oracle", "oracle_like": "gemma-3-12b",
           "num_envs": 50, "sampling": "representative", "sample_features": "pixels", "feature_res": 16,
           "stability": True}
    _hand_run(tmp_path / "paper_rule", rep, m, {"complete": True})
    _hand_run(tmp_path / "guarded", {**rep, "freeze_guard": 0.55}, [{**m[0], "success": 0.0}], {"complete": True})
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    comp = {r[0]: r for r in tables["components"].rows if r[1] == "ours"}
    assert comp["C5"][8] == "100.0 (n=1)" and comp["C5 (freeze guard 0.55)"][8] == "0.0 (n=1)"
    cov = {r[0]: r for r in tables["coverage"].rows}
    assert cov["C5"][1] == "s0" and cov["C5 (freeze guard 0.55)"][1] == "s0"
    feats = [r for r in tables["features"].rows if r[1] == "ours" and r[0] == "16 px"]
    assert len(feats) == 1 and feats[0][3] == "1" and feats[0][4] == "100.0 (n=1)"
    assert any("variants beyond the paper (freeze guard 0.55: 1)" in n for n in tables["features"].notes)


def test_a_noise_aware_loss_run_has_a_row_of_its_own(tmp_path):
    """--reward-label-noise (beyond the paper) is never pooled with the paper's loss; 0 is the paper's."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 1.0}]
    rep = {"env": DRAWER, "config": "C5", "seed": 0, "labeler": "oracle", "oracle_like": "gemma-3-12b",
           "num_envs": 50, "sampling": "representative", "sample_features": "pixels", "feature_res": 16,
           "stability": True, "reward_label_noise": 0.0}
    _hand_run(tmp_path / "paper_loss", rep, m, {"complete": True})
    _hand_run(tmp_path / "aware", {**rep, "reward_label_noise": 0.349}, [{**m[0], "success": 0.0}], {"complete": True})
    _hand_run(tmp_path / "both", {**rep, "reward_label_noise": 0.349, "freeze_guard": 0.55}, m, {"complete": True})
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    comp = {r[0]: r for r in tables["components"].rows if r[1] == "ours"}
    assert comp["C5"][8] == "100.0 (n=1)" and comp["C5 (noise-aware loss 0.349)"][8] == "0.0 (n=1)"
    assert comp["C5 (freeze guard 0.55, noise-aware loss 0.349)"][8] == "100.0 (n=1)"
    _hand_run(tmp_path / "stopped", {**rep, "reward_early_stop": 0.651}, m, {"complete": True})
    _hand_run(tmp_path / "paper_stop", {**rep, "seed": 1, "reward_early_stop": 0.97}, m, {"complete": True})
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    comp = {r[0]: r for r in tables["components"].rows if r[1] == "ours"}
    assert comp["C5 (early stop 0.651)"][7] == "1" and comp["C5"][7] == "2"     # 0.97 is the paper's


def test_two_runs_of_one_seed_are_named_in_the_coverage_notes(tmp_path):
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 1.0}]
    cfg = {"env": DRAWER, "config": "C5", "seed": 0, "labeler": "oracle", "oracle_like": "gemma-3-12b"}
    _hand_run(tmp_path / "a", cfg, m, {"complete": True})
    _hand_run(tmp_path / "b", {**cfg, "seed": 1}, m, {"complete": True})
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    assert not any("sample of its own" in n for n in tables["coverage"].notes)
    _hand_run(tmp_path / "a-again", cfg, [{**m[0], "success": 0.0}], {"complete": True})
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"])}
    note = next(n for n in tables["coverage"].notes if "sample of its own" in n)
    assert "C5 / Open Drawer / s0: a, a-again" in note and "s1" not in note.split("drop a copy")[1]
    comp = next(r for r in tables["components"].rows if r[0] == "C5" and r[1] == "ours")
    assert comp[7] == "3"                                  # both copies counted, as the note says


def test_empty_results_directory_shows_the_paper(tmp_path):
    """What is committed before any study run: every table with the paper's numbers and our cells
    missing, every figure, and a README section that shows the figures."""
    study = tmp_path / "study"
    study.mkdir()
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{make_tables.RESULTS_START}\nold\n{make_tables.RESULTS_END}\n")
    paths = make_figures.main(["--runs", str(study), "--out", str(study / "figures"), "--formats", "png", "--dpi", "60"])
    assert {p.name for p in paths if p.suffix == ".png"} == {f"{s}.png" for s, _ in make_tables.FIGURES}
    tables = {t.name: t for t in make_tables.main(["--runs", str(study), "--out", str(study), "--format", "md,csv",
                                                   "--quiet", "--readme", str(readme), "--figures",
                                                   str(study / "figures")])}
    rows = tables["success_by_task"].rows
    assert [r[0] for r in rows[::2]] == TASKS + ["Aggregate"]
    assert all(set(r[2:]) == {"- (0 runs)"} for r in rows if r[1] == "ours")
    n_paper = sum(c != "n/p" for r in rows if r[1] == "paper" for c in r[2:])
    assert n_paper == len([e for e in PAPER["entries"] if e["table"] == "success_by_task"])
    assert [r[0] for r in tables["components"].rows if r[1] == "paper"] == PRESETS
    text = readme.read_text()
    assert "old" not in text and "No run has been found yet" in text
    for stem, _ in make_tables.FIGURES:
        assert f"![{stem}](study/figures/{stem}.png)" in text
    assert (study / "tables.md").exists() and (study / "success_by_task.csv").exists()
    assert all(set(r[1:]) == {"-"} for r in tables["coverage"].rows) and "135 of them are not here yet" in \
        tables["coverage"].notes[0]
    # --readme-tables: the README shows two tables and points to tables.md for the rest
    make_tables.main(["--runs", str(study), "--out", str(study), "--format", "md,csv", "--quiet", "--readme", str(readme),
                      "--readme-tables", "success_by_task", "components"])
    short = readme.read_text()
    assert tables["success_by_task"].title in short and tables["components"].title in short
    assert tables["stability"].title not in short and f"are in `{study / 'tables.md'}`" in short
    assert len(short) < len(text)
    with pytest.raises(SystemExit, match="unknown"):
        make_tables.main(["--runs", str(study), "--out", str(study), "--quiet", "--readme", str(readme),
                          "--readme-tables", "nope"])


def test_figures_written_and_their_numbers(runs_root, tmp_path):
    out = tmp_path / "fig"
    paths = make_figures.main(["--runs", str(runs_root), "--out", str(out)])
    for stem, _ in make_tables.FIGURES:
        png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
        assert png in paths and pdf in paths
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
        assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 1000
    import csv
    own = own_runs(runs_root)
    # the interpolated curve of one configuration, computed here from metrics.jsonl
    rows = [r for r in csv.DictReader(open(out / "success_vs_time.csv")) if r["source"] == "ours"]
    label = sorted({o["label"] for o in own if o["env"] == DRAWER})[0]
    group = [o for o in own if o["env"] == DRAWER and o["label"] == label]
    curves = []
    for o in group:
        m = _jsonl(o["dir"] / "metrics.jsonl")
        curves.append((np.array([x["wall_s"] for x in m]), np.array([x["success"] for x in m])))
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    grid = np.linspace(lo, hi, 21)           # tiny runs are shorter than two 5-minute steps
    ys = np.stack([np.interp(grid, t, s) for t, s in curves])
    mine = [r for r in rows if r["task"] == DRAWER and r["config"] == label]
    assert len(mine) == 21 and all(int(r["seeds"]) == 2 for r in mine)
    assert np.allclose([float(r["t_s"]) for r in mine], grid)
    assert np.allclose([float(r["success_mean"]) for r in mine], ys.mean(0))
    assert np.allclose([float(r["success_std"]) for r in mine], ys.std(0, ddof=1))
    # label_gaps: per run and per round, the near ties of its labels.jsonl (gap < 0.02), read here
    with_labels = [o for o in own if (o["dir"] / "labels.jsonl").exists()]
    per_run = list(csv.DictReader(open(out / "label_gaps.csv")))
    per_round = list(csv.DictReader(open(out / "label_gaps_rounds.csv")))
    assert len(per_run) == len(with_labels) and with_labels
    for o in with_labels:
        recs = _jsonl(o["dir"] / "labels.jsonl")
        row = next(r for r in per_run if r["config"] == o["label"] and r["task"] == o["env"] and r["seed"] == str(o["seed"]))
        upto = [x for x in recs if o["freeze"] is None or x["env_steps"] <= o["freeze"]]
        near = lambda xs: sum(abs(x["progress_a"] - x["progress_b"]) < 0.02 for x in xs) / len(xs)  # noqa: E731
        assert float(row["near_ties"]) == pytest.approx(near(upto)) and int(row["pairs"]) == len(upto)
        mine = [r for r in per_round if r["config"] == o["label"] and r["task"] == o["env"] and r["seed"] == str(o["seed"])]
        rounds = sorted({x["round"] for x in recs})
        assert [int(r["round"]) for r in mine] == rounds
        for r in mine:
            g = [x for x in recs if x["round"] == int(r["round"])]
            assert int(r["pairs"]) == len(g) and float(r["near_ties"]) == pytest.approx(near(g))
            assert float(r["env_steps"]) == max(x["env_steps"] for x in g)
    # the paper's markers: its final success on the task at its mean run time of the configuration
    prow = [r for r in csv.DictReader(open(out / "success_vs_time.csv")) if r["source"] == "paper"]
    for r in prow:
        assert float(r["success_mean"]) * 100 == pytest.approx(
            paper_entry("success_by_task", "success_pct", task=r["task"], config=r["config"])["value"])
        assert float(r["t_s"]) == pytest.approx(3600 * paper_entry("components", "time_h", config=r["config"])["value"])
    assert len(prow) == len([e for e in PAPER["entries"] if e["table"] == "success_by_task" and e["task"] in TASKS])
    # learning curves: the same seeds on a shared grid of env steps (tiny runs: 20 steps over their range)
    lrows = [r for r in csv.DictReader(open(out / "learning_curves.csv")) if r["source"] == "ours"]
    steps = []
    for o in group:
        m = _jsonl(o["dir"] / "metrics.jsonl")
        steps.append((np.array([x["env_steps"] for x in m], float), np.array([x["success"] for x in m])))
    lo, hi = max(c[0][0] for c in steps), min(c[0][-1] for c in steps)
    grid = np.linspace(lo, hi, 21)
    ys = np.stack([np.interp(grid, t, s) for t, s in steps])
    mine = [r for r in lrows if r["task"] == DRAWER and r["config"] == label]
    assert len(mine) == 21 and np.allclose([float(r["env_steps"]) for r in mine], grid)
    assert np.allclose([float(r["success_mean"]) for r in mine], ys.mean(0))
    assert np.allclose([float(r["success_std"]) for r in mine], ys.std(0, ddof=1))
    lpaper = [r for r in csv.DictReader(open(out / "learning_curves.csv")) if r["source"] == "paper"]
    assert all(float(r["env_steps"]) == 1_000_000 for r in lpaper) and len(lpaper) == len(prow)
    # success vs VLM API calls: a row per run and the mean over each configuration's runs
    vrows = list(csv.DictReader(open(out / "success_vs_calls.csv")))
    for lab in {o["label"] for o in own}:
        g = [o for o in own if o["label"] == lab]
        per_run = [r for r in vrows if r["config"] == lab and r["source"] == "ours"]
        assert len(per_run) == len(g)
        mean = next(r for r in vrows if r["config"] == lab and r["source"] == "ours mean")
        assert float(mean["vlm_calls"]) == pytest.approx(statistics.mean(o["vlm_calls"] for o in g))
        assert float(mean["success_pct"]) == pytest.approx(100 * statistics.mean(o["final"] for o in g))
        assert int(mean["runs"]) == len(g)
    vpaper = {r["config"]: r for r in vrows if r["source"] == "paper"}
    assert set(vpaper) == set(PRESETS)
    assert float(vpaper["C5"]["vlm_calls"]) == paper_entry("components", "api_calls", config="C5")["value"]
    # success around the freeze, from metrics.jsonl and the freeze step
    frows = list(csv.DictReader(open(out / "freeze_success.csv")))
    froze = [o for o in own if o["freeze"] is not None]
    assert len(frows) == len(froze)
    for r in frows:
        o = next(x for x in froze if x["label"] == r["config"] and str(x["seed"]) == r["seed"] and x["env"] == r["task"])
        m = _jsonl(o["dir"] / "metrics.jsonl")
        before = [x["success"] for x in m if not x["frozen"]]
        after = [x["success"] for x in m if x["frozen"]]
        assert int(r["freeze_step"]) == o["freeze"]
        assert float(r["before"]) == before[-1] and float(r["first_after"]) == after[0]
        assert float(r["lowest_after"]) == min(after) and float(r["final10"]) == pytest.approx(o["final"])
    # aligned at the freeze: evaluations every 40 steps and freezes at label rounds, so every grid
    # offset is an evaluation of each run that reaches it; the mean is over those runs
    arows = list(csv.DictReader(open(out / "freeze_aligned.csv")))
    for label in {o["label"] for o in froze}:
        per_run = []
        for o in (x for x in froze if x["label"] == label):
            per_run.append({x["env_steps"] - o["freeze"]: x["success"] for x in _jsonl(o["dir"] / "metrics.jsonl")})
        mine = [r for r in arows if r["config"] == label]
        assert mine
        for r in mine:
            off = float(r["offset_env_steps"])
            vals = [d[off] for d in per_run if min(d) <= off <= max(d)]
            assert int(r["runs"]) == len(vals) and float(r["success_mean"]) == pytest.approx(statistics.mean(vals))
    # calls per configuration: the labeller's and the VLM API calls, mean over the runs
    crows = list(csv.DictReader(open(out / "calls_per_config.csv")))
    for label in {o["label"] for o in own}:
        g = [o for o in own if o["label"] == label]
        lab = next(r for r in crows if r["config"] == label and r["metric"] == "labeller_calls")
        vlm = next(r for r in crows if r["config"] == label and r["metric"] == "vlm_calls")
        assert float(lab["mean"]) == pytest.approx(statistics.mean(o["calls"] for o in g))
        assert float(vlm["mean"]) == pytest.approx(statistics.mean(o["vlm_calls"] for o in g))
    assert {r["config"] for r in crows if r["source"] == "paper"} == set(PRESETS)


def test_paper_numbers_hang_together():
    """The transcribed tables agree with each other the way the paper's own numbers must: an
    aggregate is the mean of its five task cells (3 seeds each) and its std the pooled sample std of
    the 15 runs; the 16-px row of the feature ablation is C5; 9,920 calls = 248 label rounds x 40
    pairs (1M steps, first round at 10K, one every 4K) and the two-stage prompt doubles them."""
    for c in ("C1", "C2", "C3", "C4", "C5"):
        cells = [paper_entry("success_by_task", "success_pct", task=t, config=c) for t in TASKS]
        agg = paper_entry("success_by_task", "success_pct", task="Aggregate", config=c)
        means = [e["value"] for e in cells]
        m = statistics.mean(means)
        assert agg["value"] == pytest.approx(m, abs=0.06)
        ss = sum(2 * e["std"] ** 2 + 3 * (e["value"] - m) ** 2 for e in cells)
        assert agg["std"] == pytest.approx(math.sqrt(ss / 14), abs=0.2), c
        assert paper_entry("components", "success_pct", config=c)["value"] == agg["value"]
    c5 = {m: paper_entry("components", m, config="C5")["value"] for m in ("success_pct", "time_h", "api_calls")}
    assert {m: paper_entry("features", m, features="16 px")["value"] for m in c5} == c5
    rounds = len(range(10_000, 1_000_000, 4_000))
    assert rounds == 248 and paper_entry("components", "api_calls", config="C2")["value"] == rounds * 40
    for c, per in (("C1", 2), ("C2", 1), ("C3", 1), ("C3-two", 2)):
        assert paper_entry("components", "api_calls", config=c)["value"] == rounds * 40 * per
    assert all(e["source"] and e["table"] for e in PAPER["entries"])


def test_interpolation_grid_on_long_runs():
    """The 5-minute grid over the shared range, on curves of hand-made evaluation points."""
    a = (np.array([100.0, 1000.0, 2000.0]), np.array([0.0, 0.5, 1.0]))
    b = (np.array([250.0, 1800.0]), np.array([0.2, 0.6]))
    grid, step = make_figures.time_grid([a, b], 300.0)
    assert step == 300.0 and grid.tolist() == [300.0, 600.0, 900.0, 1200.0, 1500.0, 1800.0]
    assert make_figures.time_grid([a, (np.array([3000.0, 4000.0]), np.array([0.0, 1.0]))], 300.0)[0].size == 0


def test_aligned_mean_ignores_runs_outside_their_range():
    a = (np.array([-20.0, -10.0, 0.0, 10.0]), np.array([0.0, 0.2, 0.4, 0.6]))
    b = (np.array([0.0, 10.0, 20.0]), np.array([1.0, 0.8, 0.6]))
    grid = make_figures.offset_grid([a, b])
    assert grid.tolist() == [-20.0, -10.0, 0.0, 10.0, 20.0]
    mean, std, n = make_figures._nan_mean_std(make_figures.on_grid([a, b], grid))
    assert n.tolist() == [1, 1, 2, 2, 1]
    assert np.allclose(mean, [0.0, 0.2, 0.7, 0.7, 0.6])
    assert np.isnan(std[0]) and std[2] == pytest.approx(statistics.stdev([0.4, 1.0]))


def test_stat_sample_std():
    st = rundata.Stat([0.2, 0.4, 0.9], 4)
    assert st.mean == pytest.approx(0.5) and st.std == pytest.approx(statistics.stdev([0.2, 0.4, 0.9]))
    assert make_tables.fmt_stat(st, make_tables.fmt_pct) == "50.0 ± 36.1 (n=3 of 4)"
    assert make_tables.fmt_stat(rundata.Stat([], 3), make_tables.fmt_pct) == "- (3 runs)"


def test_readme_section_replaced_between_markers(tmp_path):
    mt = make_tables
    readme = tmp_path / "README.md"
    readme.write_text(f"# top\n\n{mt.RESULTS_START}\nold\n{mt.RESULTS_END}\n\n## after\n")
    mt.write_results(readme, "## Results\n\nnew table\n")
    text = readme.read_text()
    assert text.startswith("# top") and text.rstrip().endswith("## after")
    assert "new table" in text and "old" not in text
    plain = tmp_path / "RESULTS.md"
    mt.write_results(plain, "## Results\n")
    assert plain.read_text() == "## Results\n"
    # a README without the markers keeps every line: the section is appended, then replaced in place
    bare = tmp_path / "BARE.md"
    bare.write_text("# project\n\nintro\n")
    mt.write_results(bare, "## Results\n\nfirst\n")
    mt.write_results(bare, "## Results\n\nsecond\n")
    text = bare.read_text()
    assert text.startswith("# project\n\nintro\n") and "second" in text and "first" not in text
    assert text.count(mt.RESULTS_START) == 1 and text.rstrip().endswith(mt.RESULTS_END)
    broken = tmp_path / "BROKEN.md"
    broken.write_text(f"# project\n{mt.RESULTS_START}\nno end marker\n")
    with pytest.raises(SystemExit, match="only one of the markers"):
        mt.write_results(broken, "## Results\n")
    assert broken.read_text() == f"# project\n{mt.RESULTS_START}\nno end marker\n"   # untouched


def test_collect_runs_copies_the_small_files_only(runs_root, tmp_path):
    import collect_runs
    src = tmp_path / "sweep"
    shutil.copytree(runs_root, src, ignore=shutil.ignore_patterns("bench"))
    shutil.copytree(src / "a-s0", src / "unfinished")
    (src / "unfinished" / "summary.json").unlink()
    to = tmp_path / "study"
    done = collect_runs.main([str(src), "--to", str(to)])
    assert len(done["copied"]) == 6 and done["skipped_incomplete"] == [str((src / "unfinished").resolve())]
    for d in to.iterdir():
        assert sorted(p.name for p in d.iterdir()) == sorted(collect_runs.SMALL_FILES + ("events.jsonl.gz", "labels.jsonl.gz"))
        for f in collect_runs.SMALL_FILES:
            assert (d / f).read_bytes() == (src / d.name / f).read_bytes()
        # the events and the labelled pairs, compressed: the same records, read by the analysis under either name
        for f in collect_runs.COMPRESSED_FILES:
            assert gzip.decompress((d / (f + ".gz")).read_bytes()) == (src / d.name / f).read_bytes()
        assert rundata.load_run(d).labels == _jsonl(src / d.name / "labels.jsonl")
        assert rundata.load_run(d).events == _jsonl(src / d.name / "events.jsonl")
    assert any((src / "a-s0").glob("checkpoint.pt"))                  # what stays behind
    assert collect_runs.main([str(src), "--to", str(to)])["unchanged"] and not collect_runs.main(
        [str(src), "--to", str(to)])["copied"]
    # a collected run collected again (a results directory merged into another) stays compressed,
    # and a plain events.jsonl left in the destination from before is replaced, not read instead
    again = tmp_path / "again"
    assert collect_runs.main([str(to), "--to", str(again)])["copied"]
    assert sorted(p.name for p in (again / "a-s0").iterdir()) == sorted(p.name for p in (to / "a-s0").iterdir())
    (to / "a-s0" / "events.jsonl").write_text('{"event": "stale"}\n')
    assert collect_runs.main([str(src), "--to", str(to)])["copied"] and not (to / "a-s0" / "events.jsonl").exists()
    # the copies are what analysis reads: the same tables as from the originals
    t1 = {t.name: t.rows for t in make_tables.main(["--runs", str(to), "--out", str(tmp_path / "o1"), "--quiet"])}
    t2 = {t.name: t.rows for t in make_tables.main(["--runs", str(runs_root), "--bench", str(to), "--out",
                                                    str(tmp_path / "o2"), "--quiet"])}
    assert t1["success_by_task"] == t2["success_by_task"] and t1["stability"] == t2["stability"]
    assert t1["labels"] == t2["labels"]
    # another run under a name already taken is refused: another seed, or a variant of the same seed
    cfg = json.loads((to / "a-s1" / "config.json").read_text())
    for other in (dict(cfg, seed=99), dict(cfg, freeze_guard=0.55), dict(cfg, oracle_equal=0.02),
                  dict(cfg, oracle_abstain=0.5), dict(cfg, reward_pessimism=1.0)):
        (to / "a-s1" / "config.json").write_text(json.dumps(other))
        with pytest.raises(SystemExit, match="another run"):
            collect_runs.main([str(src), "--to", str(to)])
    # ... but an option newer than the stored run, off in the new one, is the same run
    (to / "a-s1" / "config.json").write_text(json.dumps({k: v for k, v in cfg.items()
                                                         if k not in ("oracle_abstain", "reward_pessimism")}))
    (src / "a-s1" / "config.json").write_text(json.dumps(dict(cfg, oracle_abstain=0.0, reward_pessimism=0.0)))
    assert collect_runs.main([str(src), "--to", str(to)])["copied"]


def test_labeller_with_abstentions_is_named_and_its_flip_rate_is_among_the_answered():
    base = {"labeler": "oracle", "oracle_like": "gemma-3-12b", "prompt": "one", "config": "C5"}
    assert rundata.labeller_name(base) == "oracle-like gemma-3-12b"
    name = rundata.labeller_name(dict(base, oracle_abstain=0.5))
    assert name == "oracle-like gemma-3-12b (0.5 of mistakes -1)"
    assert rundata.labeller_family(name) == "gemma-3-12b"          # the same VLM it stands for
    assert rundata.labeller_name({"labeler": "oracle", "oracle_mistake": 0.2, "oracle_abstain": 0.25}) == \
        "oracle (mistake 0.2, abstain 0.25)"
    run = lambda c: rundata.Run(path=pathlib.Path("x"), config=c, summary=None, metrics=[], events=[])
    assert run(base).label_flip_rate == pytest.approx(0.349)
    assert run(dict(base, oracle_abstain=0.5)).label_flip_rate == pytest.approx(0.1745 / 0.8255)
    assert run({"labeler": "oracle", "oracle_mistake": 0.2, "oracle_abstain": 1.0}).label_flip_rate == 0.0


def test_collect_runs_states_the_card_of_older_runs(runs_root, tmp_path):
    """--card writes card.json beside a run whose config.json does not name its card, and the
    analysis then names that card; a run that records another card is refused."""
    import collect_runs
    src = tmp_path / "old"
    shutil.copytree(runs_root / "a-s0", src / "a-s0")
    cfg = json.loads((src / "a-s0" / "config.json").read_text())
    cfg.pop("device_name", None)
    (src / "a-s0" / "config.json").write_text(json.dumps(cfg))
    to = tmp_path / "study"
    assert rundata.load_run(src / "a-s0").device.endswith("card not recorded")
    collect_runs.main([str(src), "--to", str(to), "--card", "NVIDIA H100 80GB HBM3"])
    stated = json.loads((to / "a-s0" / "card.json").read_text())
    assert stated["device_name"] == "NVIDIA H100 80GB HBM3"
    assert rundata.load_run(to / "a-s0").device == "NVIDIA H100 80GB HBM3"
    assert rundata.devices(rundata.load_runs([to])) == "NVIDIA H100 80GB HBM3"
    assert collect_runs.main([str(src), "--to", str(to), "--card", "NVIDIA H100 80GB HBM3"])["unchanged"]
    (src / "a-s0" / "config.json").write_text(json.dumps(dict(cfg, device_name="NVIDIA H200")))
    with pytest.raises(SystemExit, match="records 'NVIDIA H200'"):
        collect_runs.main([str(src), "--to", str(tmp_path / "other"), "--card", "NVIDIA H100 80GB HBM3"])
    # how many runs shared the card: stated for a run that does not count it, read by the tables
    (src / "a-s0" / "config.json").write_text(json.dumps(dict(cfg, device="cuda", device_resolved="cuda")))
    collect_runs.main([str(src), "--to", str(to), "--card", "NVIDIA H100 80GB HBM3", "--runs-at-once", "4"])
    assert json.loads((to / "a-s0" / "card.json").read_text())["processes_max"] == 4
    run = rundata.load_run(to / "a-s0")
    assert run.runs_on_card == 4 and run.card_processes_recorded is None
    tables = {t.name: t for t in make_tables.main(["--runs", str(to), "--out", str(tmp_path / "o"), "--quiet"])}
    note = next(n for n in tables["components"].notes if n.startswith("Time on a GPU"))
    assert f"{run.label}: 0 of 1 alone, 1 sharing it (4 runs at once)" in note
    # a run that counted it itself (summary.json card_processes) wins over any statement
    summ = json.loads((to / "a-s0" / "summary.json").read_text())
    (to / "a-s0" / "summary.json").write_text(json.dumps(dict(summ, card_processes={"samples": 12, "max": 1,
                                                                                      "mean": 1.0, "every_s": 30})))
    assert rundata.load_run(to / "a-s0").runs_on_card == 1
    # a member of a train/group.py process of three: one process on the card, three runs
    conf = json.loads((to / "a-s0" / "config.json").read_text())
    (to / "a-s0" / "config.json").write_text(json.dumps(dict(conf, group={"size": 3, "index": 0})))
    grouped = rundata.load_run(to / "a-s0")
    assert grouped.group_size == 3 and grouped.runs_on_card == 3
    # a group beside single runs: the processes (card_processes max 3: the group and two single
    # runs) times the group's size would say 9; the count stated when collected wins over both
    collect_runs.main([str(to / "a-s0"), "--to", str(tmp_path / "mixed"), "--runs-on-card", "5"])
    (tmp_path / "mixed" / "a-s0" / "summary.json").write_text(json.dumps(dict(summ, card_processes={
        "samples": 12, "max": 3, "mean": 3.0, "every_s": 30})))
    mixed = rundata.load_run(tmp_path / "mixed" / "a-s0")
    assert mixed.card_processes_recorded == 3 and mixed.group_size == 3 and mixed.runs_on_card == 5
    with pytest.raises(SystemExit):
        collect_runs.main([str(to / "a-s0"), "--to", str(tmp_path / "m2"), "--runs-on-card", "0"])
    # ... whose summary counts who stepped beside it: the others left early (one at once), so it
    # mostly ran alone; the measured share wins over the group's size
    summ = json.loads((to / "a-s0" / "summary.json").read_text())
    for share, runs in ((1.337, 1), (2.01, 2), (3.0, 3)):
        (to / "a-s0" / "summary.json").write_text(json.dumps(dict(summ, group={
            "size": 3, "index": 0, "batch_calls": 303, "members_stepping_mean": share})))
        assert rundata.load_run(to / "a-s0").runs_on_card == runs
    # a member whose summary predates that count: stated when collected (its partners failed at once)
    src_conf = json.loads((src / "a-s0" / "config.json").read_text())
    (src / "a-s0" / "config.json").write_text(json.dumps(dict(src_conf, group={"size": 2, "index": 0})))
    (src / "a-s0" / "summary.json").write_text(json.dumps(dict(summ, card_processes={"samples": 9, "max": 1})))
    collect_runs.main([str(src), "--to", str(tmp_path / "g"), "--card", "NVIDIA H100 80GB HBM3"])
    assert rundata.load_run(tmp_path / "g" / "a-s0").runs_on_card == 2      # the group's size
    collect_runs.main([str(src), "--to", str(tmp_path / "g"), "--card", "NVIDIA H100 80GB HBM3", "--group-members", "1"])
    assert json.loads((tmp_path / "g" / "a-s0" / "card.json").read_text())["group_members"] == 1
    assert rundata.load_run(tmp_path / "g" / "a-s0").runs_on_card == 1
    with pytest.raises(SystemExit):
        collect_runs.main([str(src), "--to", str(tmp_path / "g"), "--group-members", "0"])


def test_wall_clock_figures_name_the_card(runs_root, tmp_path):
    """The figures that show wall-clock time or hours name the card (or CPU) of their runs, from
    config.json's device_name."""
    runs = rundata.load_runs([runs_root])
    rundata.assign_labels(runs)
    names = {json.loads((r.path / "config.json").read_text())["device_name"] for r in runs}
    assert names and all(names)
    titles = {}

    class Capture(make_figures.Saver):
        def __call__(self, fig, name):
            titles[name] = fig._suptitle.get_text()
            return super().__call__(fig, name)

    save = Capture(tmp_path, ["png"], 40)
    make_figures.fig_success_vs_time(runs, save, 5.0)
    make_figures.fig_summary_vs_paper(runs, rundata.load_paper(), save)
    for name in ("success_vs_time", "summary_vs_paper"):
        assert all(n in titles[name] for n in names), titles[name]
    assert rundata.devices(runs) == ", ".join(sorted(names)) and rundata.devices([]) == ""


def test_learning_curves_have_one_legend_naming_every_configuration(runs_root, tmp_path):
    """The per-task panels share one legend (in the grid's spare cell, else under them): every
    configuration drawn once with its seed counts, then the paper's markers; no panel has its own."""
    runs = rundata.load_runs([runs_root])
    rundata.assign_labels(runs)
    figs = {}

    class Capture(make_figures.Saver):
        def __call__(self, fig, name):
            figs[name] = fig
            return super().__call__(fig, name)

    make_figures.fig_learning_curves(runs, Capture(tmp_path, ["png"], 40), 10_000.0, rundata.load_paper())
    fig = figs["learning_curves"]
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)
    assert len(legends) == 1
    texts = [t.get_text() for t in legends[0].get_texts()]
    assert len(texts) == len(set(texts))
    ours = {r.label for r in runs}
    for label in ours:
        assert sum(t.startswith(label + " (n=") for t in texts) == 1, (label, texts)
    assert any(t.endswith(" paper") for t in texts)
    first_paper = next(i for i, t in enumerate(texts) if t.endswith(" paper"))
    assert all(not t.endswith(" paper") for t in texts[:first_paper]) and first_paper == len(ours)


def test_curve_table_by_hand(tmp_path):
    """The curve table: mean success over the run and after its first tenth, the shares of those
    evaluations at >= 80 % and <= 30 %, the final (last-10) value, and the relabelling r's median
    and lowest round after the first tenth and up to the freeze; by hand on two runs."""
    cfg = {"env": DRAWER, "config": "C3", "labeler": "oracle", "total_steps": 200}
    # evaluations every 10 steps; the first 2 are inside the first tenth (<= 20 steps)
    a = [0.0, 1.0] + [1.0, 0.0, 0.9, 0.2, 0.5, 1.0, 0.8, 0.3, 0.0, 1.0, 1.0, 0.6, 0.1, 0.9, 1.0, 0.0, 0.7, 0.8]
    b = [0.0] * 2 + [1.0] * 18
    for seed, succ in ((0, a), (1, b)):       # the reward SAC was given: 2 x success, in run a only
        _hand_run(tmp_path / f"s{seed}", {**cfg, "seed": seed},
                  [{"env_steps": 10 * (i + 1), "success": x, **({"reward_recent_mean": 2 * x} if seed == 0 else {})}
                   for i, x in enumerate(succ)], {"complete": True})
    events = [{"event": "reward_update", "env_steps": st, "relabel_change": {"pearson": r, "mean_abs": 0.1},
               "reward_train": {"acc": 0.8}} for st, r in ((10, 0.2), (40, 0.9), (80, 0.5), (120, 0.7), (160, None))]
    events.insert(1, {"event": "reward_update", "env_steps": 30, "relabel_change": {"pearson": 0.1, "mean_abs": 0.0},
                      "reward_train": {"trained": False}})     # not trained on: no change of the reward
    (tmp_path / "s0" / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                                                   "--no-paper"])}
    (row,) = tables["curve"].rows
    late_a = a[2:]
    means = [sum(a) / 20, sum(b) / 20]
    after = [sum(late_a) / 18, 1.0]
    finals = [sum(a[-10:]) / 10, 1.0]
    assert row[:3] == ["C3", DRAWER, "2"]
    assert row[3] == f"{100 * statistics.mean(finals):.1f} ± {100 * statistics.stdev(finals):.1f}"
    assert row[4] == f"{100 * statistics.mean(means):.1f} ± {100 * statistics.stdev(means):.1f}"
    assert row[5] == f"{100 * statistics.mean(after):.1f} ± {100 * statistics.stdev(after):.1f}"
    high_a = 100 * sum(x >= 0.8 for x in late_a) / 18
    low_a = 100 * sum(x <= 0.3 for x in late_a) / 18
    assert row[6] == f"{high_a:.0f} to 100" and row[7] == f"0 to {low_a:.0f}"
    # rounds after step 20 with an r: 0.9, 0.5, 0.7 (the first is inside the first tenth, the last has none)
    assert row[8] == "0.700 (0.500)"
    # the reward given in run a's late evaluations at <= 30 % and >= 80 % (run b has no dip: left out)
    given_low = statistics.mean(2 * x for x in late_a if x <= 0.3)
    given_high = statistics.mean(2 * x for x in late_a if x >= 0.8)
    assert row[9] == f"{given_low:.2f} / {given_high:.2f} (1)"
    rec = tables["curve"].records[0]
    assert rec["relabel_r_min"] == 0.5 and rec["share_low_pct_max"] == pytest.approx(low_a)
    assert rec["reward_given_low_mean"] == pytest.approx(given_low) and rec["runs_with_both"] == 1


def test_flip_loss_floor_by_hand():
    """The coin's entropy at 34.9 % flips, 0 without flips, the noise-aware loss's clamp above the rate."""
    h = -(0.651 * math.log(0.651) + 0.349 * math.log(0.349))
    assert rundata.flip_loss_floor(0.349) == pytest.approx(h) == pytest.approx(0.6468, abs=1e-4)
    assert rundata.flip_loss_floor(0.349, 0.349) == pytest.approx(h)          # the loss at the true rate
    assert rundata.flip_loss_floor(0.2, 0.349) == pytest.approx(-(0.8 * math.log(0.651) + 0.2 * math.log(0.349)))
    assert rundata.flip_loss_floor(0.0) == 0.0 and rundata.flip_loss_margin(0.0, 100) == 0.0
    # three standard errors of a mean of 700 such losses: |ln(0.651/0.349)| sqrt(0.349 * 0.651) 3 / sqrt(700)
    assert rundata.flip_loss_margin(0.349, 700) == pytest.approx(3 * 0.62347 * 0.47664 / math.sqrt(700), rel=1e-3)
    # a randomly flipped label's information, at most: (1 - 2 x 0.349)^2 = 0.0912; none at a coin; all at 0
    assert rundata.flip_information_ratio(0.349) == pytest.approx(0.302 ** 2)
    assert rundata.flip_information_ratio(0.5) == 0.0 and rundata.flip_information_ratio(0.0) == 1.0


def _reward_update(steps, acc, loss, pairs, r):
    return {"event": "reward_update", "env_steps": steps,
            "reward_train": {"pairs": pairs, "epochs": 5, "loss": loss, "acc": acc},
            "buffer_reward": {"mean": 0.0, "std": 1.0, "pearson_progress": r}}


def test_reward_fit_table_peak_last_and_the_flip_floor(tmp_path):
    """Peak and last r up to the freeze (an update after it is left out), the last round's train
    accuracy and loss, and whether that loss lies below the flips' floor beyond three standard errors."""
    m = [{"env_steps": 100, "wall_s": 10.0, "success": 0.5}]
    rep = {"env": DRAWER, "config": "C5", "labeler": "oracle", "oracle_like": "gemma-3-12b", "prompt": "one",
           "num_envs": 50, "sampling": "representative", "sample_features": "pixels", "feature_res": 16,
           "stability": True}
    untrained = {"event": "reward_update", "env_steps": 10000, "reward_train": {"trained": False}}
    runs = {"fits": [_reward_update(14000, 0.70, 0.68, 80, 0.50), _reward_update(30000, 0.85, 0.40, 700, 0.20),
                     {"event": "freeze", "env_steps": 30000}, _reward_update(34000, 0.99, 0.01, 740, 0.99)],
            "honest": [_reward_update(14000, 0.66, 0.66, 80, 0.30), _reward_update(30000, 0.65, 0.64, 700, 0.60),
                       {"event": "freeze", "env_steps": 30000}]}
    for seed, (name, events) in enumerate(runs.items()):
        _hand_run(tmp_path / name, {**rep, "seed": seed}, m, {"complete": True, "freeze_step": 30000})
        (tmp_path / name / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in [untrained, *events]))
    _hand_run(tmp_path / "clean", {**rep, "oracle_like": None, "seed": 0}, m, {"complete": True})
    (tmp_path / "clean" / "events.jsonl").write_text(json.dumps(_reward_update(20000, 0.97, 0.1, 100, 0.9)) + "\n")
    loaded = {r.path.name: r for r in rundata.load_runs([tmp_path])}
    assert loaded["fits"].label_flip_rate == 0.349 and loaded["clean"].label_flip_rate == 0.0
    fit = loaded["fits"].reward_fit()
    assert (fit["updates"], fit["peak_r"], fit["peak_steps"], fit["last_r"], fit["last_loss"]) == (2, 0.5, 14000, 0.2, 0.4)
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                                                   "--no-paper"])}
    rows = {r[0]: r for r in tables["reward_fit"].rows}
    like = rows["C5 [oracle-like gemma-3-12b]"]
    assert like[2:] == ["2", "0.349", "700", "64", "0.50 to 0.60", "14.0K to 30.0K", "0.20 to 0.60", "65 to 85", "0.40 to 0.64",
                        "0.647", "1 / 2"]     # 0.64 > 0.647 - 0.034: within chance of the floor
    assert rows["C5 [oracle]"][2:] == ["1", "0.000", "100", "100", "0.90", "20.0K", "0.90", "97", "0.10", "-", "-"]
    csv_rows = list(csv.DictReader(open(tmp_path / "o" / "reward_fit.csv")))
    assert {r["config"]: r["runs_below_floor"] for r in csv_rows}["C5 [oracle-like gemma-3-12b]"] == "1"


def test_reward_fit_cells_of_real_runs(runs_root, tables_out):
    """The fixture's real runs: each reward_fit record's peak and last r are those plain json reads
    from events.jsonl (trained updates up to the freeze)."""
    _, tables = tables_out
    recs = {(r["config"], r["task"]): r for r in tables["reward_fit"].records}
    seen = {}
    for run in own_runs(runs_root):
        events = _jsonl(run["dir"] / "events.jsonl")
        fs = run["freeze"]
        ups = [e for e in events if e.get("event") == "reward_update" and "acc" in e.get("reward_train", {})
               and (fs is None or e["env_steps"] <= fs)]
        if not ups:
            continue
        rs = [e["buffer_reward"]["pearson_progress"] for e in ups]
        key = next(k for k in recs if k[1] == run["env"] and rundata.base_config(k[0]) == run["config"]["config"]
                   and (k[0].endswith("px)") == run["label"].endswith("px)")))
        seen.setdefault(key, []).append((max(rs), rs[-1], ups[-1]["reward_train"]["loss"]))
    assert seen
    for key, vals in seen.items():
        r = recs[key]
        assert r["runs"] == len(vals)
        assert r["peak_r_max"] == max(v[0] for v in vals) and r["peak_r_min"] == min(v[0] for v in vals)
        assert r["last_r_min"] == min(v[1] for v in vals) and r["last_loss_max"] == max(v[2] for v in vals)


def test_flip_information_ratio_is_the_fisher_bound():
    """The Fisher information a flipped label carries about the reward difference d, against a
    noiseless one's, computed on a grid: at most (1 - 2e)^2, reached at d = 0."""
    for e in (0.1, 0.291, 0.349):
        ratios = []
        for d in [x / 10 for x in range(-60, 61)]:
            s = 1 / (1 + math.exp(-d))
            ds = s * (1 - s)
            p = e + (1 - 2 * e) * s
            ratios.append(((1 - 2 * e) ** 2 * ds ** 2 / (p * (1 - p))) / (ds ** 2 / (s * (1 - s))))
        assert max(ratios) == pytest.approx(rundata.flip_information_ratio(e))
        assert ratios[60] == max(ratios) and ratios[0] < 0.1 * ratios[60]


def test_label_worth_figure_by_hand(tmp_path):
    """label_worth: per run with a known flip rate, the labels of the last trained update up to the
    freeze times (1 - 2 x flip rate)^2, beside its final success and its mean after the first tenth;
    the two-stage prompt's own rate; a VLM run and the privileged bound have no place; the CSV and
    the PNG are written."""
    rep = {"env": DRAWER, "config": "C5", "labeler": "oracle", "oracle_like": "gemma-3-12b", "prompt": "one",
           "num_envs": 50, "sampling": "representative", "sample_features": "pixels", "feature_res": 16,
           "stability": True, "total_steps": 100}
    succ = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0, 1.0, 1.0]          # evaluations every 10 steps
    m = [{"env_steps": 10 * (i + 1), "wall_s": float(i), "success": x} for i, x in enumerate(succ)]
    runs = {"frozen": ({**rep, "seed": 0}, [_reward_update(20, 0.7, 0.6, 300, 0.4), {"event": "freeze", "env_steps": 40},
                                           _reward_update(40, 0.8, 0.5, 500, 0.5), _reward_update(60, 0.9, 0.4, 900, 0.6)],
                        {"complete": True, "freeze_step": 40}),
            "two": ({**rep, "config": "C3", "prompt": "two", "stability": False, "seed": 1},
                    [_reward_update(20, 0.7, 0.6, 300, 0.4), _reward_update(90, 0.8, 0.5, 2000, 0.5)], {"complete": True}),
            "vlm": ({**rep, "labeler": "vlm", "oracle_like": None, "seed": 2}, [_reward_update(20, 0.7, 0.6, 300, 0.4)],
                    {"complete": True}),
            "bound": ({**rep, "reward": "privileged", "seed": 3}, [], {"complete": True})}
    for name, (cfg, events, summary) in runs.items():
        _hand_run(tmp_path / "runs" / name, cfg, m, summary)
        (tmp_path / "runs" / name / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    loaded = rundata.load_runs([tmp_path / "runs"])
    rows = {x["run"]: x for x in make_figures.label_worth_rows(loaded)}
    assert set(rows) == {"frozen", "two"}
    one, two = rundata.flip_information_ratio(0.349), rundata.flip_information_ratio(0.291)
    assert rows["frozen"]["labels"] == 500 and rows["frozen"]["worth"] == pytest.approx(500 * one, abs=0.01)
    assert rows["frozen"]["froze"] is True and rows["frozen"]["freeze_step"] == 40
    assert rows["two"]["worth"] == pytest.approx(2000 * two, abs=0.01) and rows["two"]["froze"] is False
    assert rows["two"]["final_success_pct"] == pytest.approx(100 * sum(succ) / 10, abs=0.01)
    assert rows["two"]["mean_after_pct"] == pytest.approx(100 * sum(succ[1:]) / 9, abs=0.01)   # after step 10
    assert [r.label_worth for r in loaded if r.path.name in ("vlm", "bound")] == [None, None]
    out = tmp_path / "fig"
    out.mkdir()
    paths = make_figures.fig_label_worth(loaded, make_figures.Saver(out, ["png"], 60))
    assert out / "label_worth.png" in paths and (out / "label_worth.png").read_bytes()[:4] == b"\x89PNG"
    csv_rows = list(csv.DictReader(open(out / "label_worth.csv")))
    assert [r["run"] for r in csv_rows] == ["two", "frozen"]          # C3 before C5 in the label order
    assert float(csv_rows[1]["worth"]) == pytest.approx(500 * one, abs=0.01)


def test_reward_tracking_figure_by_hand(tmp_path):
    """reward_tracking: per trained reward update, the buffer's r and the round's new-label scores,
    pooled over the last rounds weighted by their pairs (a round without new labels adds nothing);
    an untrained update and a run without updates are left out; the CSV and the PNG are written."""
    rep = {"env": DRAWER, "config": "C5", "labeler": "oracle", "oracle_like": "gemma-3-12b", "prompt": "one",
           "num_envs": 50, "sampling": "representative", "sample_features": "pixels", "feature_res": 16,
           "stability": True, "total_steps": 100}

    def up(steps, r, new=None):
        e = _reward_update(steps, 0.7, 0.6, 100, r)
        if new is not None:
            e["new_labels"] = {"acc": new[0], "pairs": new[1], "progress_acc": new[2], "progress_pairs": new[3]}
        return e
    events = [up(10, 0.5), {"event": "reward_update", "env_steps": 15, "reward_train": {"trained": False}},
              up(20, 0.4, (0.6, 40, 0.75, 20)), up(30, -0.2, (0.3, 20, 0.0, 10)), {"event": "freeze", "env_steps": 30},
              up(40, -0.1, (0.5, 40, None, 0))]
    m = [{"env_steps": 10 * (i + 1), "wall_s": float(i), "success": 0.2} for i in range(10)]
    _hand_run(tmp_path / "runs" / "a", {**rep, "seed": 0}, m, {"complete": True, "freeze_step": 30})
    (tmp_path / "runs" / "a" / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    _hand_run(tmp_path / "runs" / "bound", {**rep, "reward": "privileged", "seed": 1}, m, {"complete": True})
    loaded = rundata.load_runs([tmp_path / "runs"])
    track = {r.path.name: r.reward_track() for r in loaded}
    assert track["bound"] == [] and [d["env_steps"] for d in track["a"]] == [10, 20, 30, 40]
    assert track["a"][0]["new_acc"] is None and track["a"][2]["progress_acc"] == 0.0
    assert make_figures.pooled_window([None, 0.6, 0.3, 0.5], [None, 40, 20, 40], 2) == \
        pytest.approx([None, 0.6, (0.6 * 40 + 0.3 * 20) / 60, (0.3 * 20 + 0.5 * 40) / 60])
    rows = make_figures.reward_tracking_rows(loaded, window=2)
    assert [x["run"] for x in rows] == ["a"] * 4 and [x["r"] for x in rows] == [0.5, 0.4, -0.2, -0.1]
    assert [x["progress_acc_pooled"] for x in rows] == pytest.approx([None, 0.75, 0.5, 0.0])   # 0 pairs: no weight
    assert rows[3]["new_acc_pooled"] == pytest.approx(26 / 60) and rows[0]["freeze_step"] == 30
    out = tmp_path / "fig"
    out.mkdir()
    paths = make_figures.fig_reward_tracking(loaded, make_figures.Saver(out, ["png"], 60), window=2)
    assert out / "reward_tracking.png" in paths and (out / "reward_tracking.png").read_bytes()[:4] == b"\x89PNG"
    csv_rows = list(csv.DictReader(open(out / "reward_tracking.csv")))
    assert len(csv_rows) == 4 and float(csv_rows[2]["new_acc_pooled"]) == pytest.approx(0.5)


def test_time_axis_is_logarithmic_when_times_lie_decades_apart(tmp_path):
    """success_vs_time's axis: minutes for runs of minutes, linear; hours and a log scale once the
    paper's hours sit beside runs of minutes; the axes drawn are the ones chosen."""
    for name, minutes in (("a", 4), ("b", 6)):
        m = [{"env_steps": 10 * (i + 1), "wall_s": 60.0 * minutes * (i + 1) / 5, "success": 0.2 * i} for i in range(5)]
        _hand_run(tmp_path / "runs" / name, {"env": DRAWER, "config": "C5", "seed": int(name == "b")}, m,
                  {"complete": True})
    runs = rundata.load_runs([tmp_path / "runs"])
    paper = rundata.load_paper()
    assert make_figures.time_axis(runs) == ("min", 60.0, False)
    assert make_figures.time_axis(runs, paper) == ("h", 3600.0, True)       # the paper's runs take hours
    assert make_figures.time_axis([]) == ("min", 60.0, False)
    scales = {}

    class Capture(make_figures.Saver):
        def __call__(self, fig, name):
            scales[name] = {ax.get_xscale() for ax in fig.axes if ax.has_data()}
            return super().__call__(fig, name)

    (tmp_path / "f").mkdir()
    make_figures.fig_success_vs_time(runs, Capture(tmp_path / "f", ["png"], 40), 5.0, paper)
    assert scales["success_vs_time"] == {"log"}
    make_figures.fig_success_vs_time(runs, Capture(tmp_path / "f", ["png"], 40), 5.0)
    assert scales["success_vs_time"] == {"linear"}


def test_label_order_puts_the_plain_labeller_first_and_figures_name_long_labels_by_number():
    """Within a preset the plain labels come first (the study's own row, which the paper's numbers
    are drawn beside), then variants; bars give long names by number, listed under the panels."""
    labels = ["C5 [oracle-like gemma-3-12b (1 of mistakes -1)]", "C5 [oracle]", "C3-two",
              "C5 [oracle-like gemma-3-12b] (pessimism 1)", "C5 [oracle-like gemma-3-12b]", "C1"]
    order = rundata.label_order(labels)
    assert order == ["C1", "C5 [oracle-like gemma-3-12b]", "C5 [oracle]",
                     "C5 [oracle-like gemma-3-12b (1 of mistakes -1)]", "C5 [oracle-like gemma-3-12b] (pessimism 1)",
                     "C3-two"]
    assert rundata.paper_beside(order) == {"C1": "C1", "C5 [oracle-like gemma-3-12b]": "C5", "C3-two": "C3-two"}
    assert make_figures._ticks(order) == ["C1", "(2)", "(3)", "(4)", "(5)", "C3-two"]
    fig = make_figures.plt.figure(figsize=(10, 4))
    share = make_figures._key(fig, order)
    texts = [t.get_text() for t in fig.texts]
    assert 0 < share < 0.5 and fig.get_size_inches()[1] > 4
    assert "(2) C5 [oracle-like gemma-3-12b]" in "\n".join(texts) and "C1" not in "\n".join(texts)
    make_figures.plt.close(fig)
    fig = make_figures.plt.figure(figsize=(10, 4))
    assert make_figures._key(fig, ["C1", "C2"]) == 0.0 and not fig.texts       # every name fits its tick
    make_figures.plt.close(fig)
    # no two of up to twenty configurations share a colour
    for n in (3, 10, 11, 20):
        cols = make_figures._colors([f"C{i}" for i in range(n)])
        assert len(set(cols.values())) == n


def test_readme_without_variants(runs_root, tmp_path):
    """--readme-no-variants: the README's tables leave out a variant's runs (its name has a remedy
    in parentheses) and say so; OUT/tables.md keeps them."""
    root = tmp_path / "runs"
    for name in ("a-s0", "a-s1"):
        shutil.copytree(runs_root / name, root / name)
    shutil.copytree(runs_root / "a-s0", root / "pess-s0")
    cfg = json.loads((root / "pess-s0" / "config.json").read_text())
    cfg["reward_pessimism"] = 1.0
    (root / "pess-s0" / "config.json").write_text(json.dumps(cfg))
    labels = {r.label for r in rundata.load_runs([str(root)])}
    variants = [lab for lab in labels if make_tables.is_variant(lab)]
    assert len(variants) == 1 and "(pessimism 1)" in variants[0], labels
    readme, out = tmp_path / "README.md", tmp_path / "out"
    readme.write_text(f"# project\n\n{make_tables.RESULTS_START}\n{make_tables.RESULTS_END}\n")   # replaced in place

    def table_lines(text):
        return [line for line in text.splitlines() if line.startswith("|")]

    make_tables.main(["--runs", str(root), "--out", str(out), "--format", "md", "--readme", str(readme),
                      "--readme-tables", "success_by_task", "components", "--readme-no-variants", "--quiet"])
    text = readme.read_text()
    assert table_lines(text) and not any(variants[0] in line for line in table_lines(text))
    assert "3 run directories" in text
    assert f"leave out the runs of 1 variant beyond the paper (1 runs: {variants[0]})" in text
    assert any(variants[0] in line for line in table_lines((out / "tables.md").read_text()))
    make_tables.main(["--runs", str(root), "--out", str(out), "--format", "md", "--readme", str(readme),
                      "--readme-tables", "success_by_task", "components", "--quiet"])
    text = readme.read_text()                                        # without the flag: in the tables
    assert any(variants[0] in line for line in table_lines(text)) and "leave out the runs" not in text


def test_short_number_keeps_bar_labels_short():
    """The summary figure's value labels: a few characters each, thousands as k, so that
    neighbouring bars' labels do not run into each other."""
    cases = {19840: "19.8k", 9920: "9.92k", 1000: "1k", 1888: "1.89k", 1234567: "1.23M", 98.6: "98.6",
             100: "100", 0: "0", 0.372: "0.37", 3.13: "3.1", -2500: "-2.5k"}
    for value, text in cases.items():
        assert make_figures.short_number(value) == text, value
    assert all(len(make_figures.short_number(v)) <= 6 for v in (0.05, 7.5, 12345.6, 99999, 5e8))


def _set_act_on_host(cfg: dict, on: bool) -> None:
    cfg.setdefault("speed", {})["act_on_host"] = on


def _set_stacked(cfg: dict, on: bool) -> None:
    cfg["group"] = {**(cfg.get("group") or {}), "size": 2, "stacked_updates": on}


@pytest.mark.parametrize("setting,flag,note", [
    (_set_act_on_host, "acted_on_host",
     "(--act-on-host, a speed setting for one-env runs on the CPU backend, beyond the paper): {label} 1 of 2."),
    (_set_stacked, "stacked_updates",
     "(group.py --stacked-updates, a speed setting; the same updates, batched): {label} 1 of 2."),
], ids=["act-on-host", "stacked-updates"])
def test_runs_with_a_speed_setting_are_named_in_a_note(runs_root, tmp_path, setting, flag, note):
    """A run with a speed setting that keeps its configuration but changes its arithmetic
    (config.json ``speed.act_on_host``: ``--act-on-host``; ``group.stacked_updates``: group.py
    ``--stacked-updates``) stays in its configuration's row; the success, success-at-steps and
    ablation tables name it in a note; without it no such note."""
    root = tmp_path / "runs"
    for name in ("a-s0", "a-s1"):
        shutil.copytree(runs_root / name, root / name)
    cfg_path = root / "a-s1" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    setting(cfg, True)
    cfg_path.write_text(json.dumps(cfg))
    runs = rundata.load_runs([str(root)])
    assert sorted(getattr(r, flag) for r in runs) == [False, True] and len({r.label for r in runs}) == 1
    out = tmp_path / "out"
    make_tables.main(["--runs", str(root), "--out", str(out), "--format", "md", "--quiet"])
    text = (out / "tables.md").read_text()
    assert text.count(note.format(label=runs[0].label)) >= 2, text   # the success table and the ablation summary
    setting(cfg, False)
    cfg_path.write_text(json.dumps(cfg))
    make_tables.main(["--runs", str(root), "--out", str(out), "--format", "md", "--quiet"])
    assert note.split(":")[0] not in (out / "tables.md").read_text()


def test_time_pools_the_gpu_runs_of_a_configuration_and_names_the_cpu_ones(tmp_path):
    """A configuration run on a card and on a CPU: its time is the card runs' (a CPU run's hours
    would make the mean a statement about the mix), the CPU run is named under the table, and a
    configuration run on a CPU only keeps its own time."""
    done = {"complete": True}
    common = {"env": DRAWER, "labeler": "oracle", "num_envs": 1}
    gpu = {"device": "cuda", "device_resolved": "cuda:0", "device_name": "NVIDIA H100 80GB HBM3"}
    cpu = {"device": "cpu", "device_resolved": "cpu", "device_name": "cpu (2 threads)"}
    for seed, dev, wall in [(0, gpu, 720.0), (1, gpu, 1080.0), (2, cpu, 9000.0)]:
        _hand_run(tmp_path / f"c1-s{seed}", {**common, **dev, "config": "C1", "seed": seed},
                  [{"env_steps": 100, "wall_s": wall, "success": 1.0}], {**done, "wall_s": wall})
    _hand_run(tmp_path / "c2-s0", {**common, **cpu, "config": "C2", "seed": 0},
              [{"env_steps": 100, "wall_s": 3600.0, "success": 1.0}], {**done, "wall_s": 3600.0})
    runs = {r.path.name: r for r in rundata.load_runs([tmp_path])}
    c1 = [runs[f"c1-s{s}"] for s in range(3)]
    assert rundata.timed_runs(c1) == c1[:2]
    assert rundata.timed_runs([runs["c2-s0"]]) == [runs["c2-s0"]]
    assert rundata.cpu_time_note({"C1": c1, "C2": [runs["c2-s0"]]}).count(" on cpu (2 threads), ") == 1
    assert rundata.cpu_time_note({"C1": c1[:2]}) is None
    tables = {t.name: t for t in make_tables.main(["--runs", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet",
                                                   "--no-paper"])}
    comp = tables["components"]
    ours = {r[0]: r for r in comp.rows}
    assert ours["C1"][6] == "3" and ours["C1"][8].startswith("0.25 ± 0.07")   # 0.2 h and 0.3 h, not 2.5 h
    assert ours["C2"][8] == "1.00 (n=1)"
    note = [n for n in comp.notes if n.startswith("Time pools")]
    assert len(note) == 1 and "C1 FrankaOpenDrawer-v0 seed 2 on cpu (2 threads), 2.50 h" in note[0]
    assert "C2" not in note[0]
