"""analysis/beyond_paper.py on real tiny runs: the env-scaling table and figure, and the
background-labels table, each cell checked against the runs' own files."""

import csv
import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "analysis"))
pytest.importorskip("franka_pref_envs")
import beyond_paper  # noqa: E402
import rundata  # noqa: E402

TINY = ["--env", "FrankaOpenDrawer-v0", "--seed-steps", "200", "--query-every", "100", "--pairs-per-round", "8",
        "--query-pool", "200", "--eval-every", "200", "--eval-episodes", "2", "--eval-envs", "2", "--batch-size", "32",
        "--first-updates", "5", "--replay-capacity", "2000", "--reward-epochs", "1", "--device", "cpu",
        "--no-progress-bar", "--no-tensorboard", "--labeler", "oracle", "--anchors", "64", "--candidates", "200",
        "--pool-size", "16", "--total-steps", "400"]
PLAN = {
    "scaling/e2": ["--config", "C5", "--num-envs", "2", "--update-cap", "4"],
    "scaling/e4": ["--config", "C5", "--num-envs", "4", "--update-cap", "1"],
    "scaling/e4half": ["--config", "C5", "--num-envs", "4", "--update-cap", "2"],
    "async/waits": ["--config", "C3", "--num-envs", "2", "--update-cap", "4", "--oracle-latency", "0.3"],
    "async/background": ["--config", "C3", "--num-envs", "2", "--update-cap", "4", "--oracle-latency", "0.3",
                         "--async-labels"],
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("beyond")
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    procs = []
    for name, args in PLAN.items():     # two at a time (CI has 2 cores)
        if len(procs) == 2:
            p = procs.pop(0)
            assert p.wait(timeout=600) == 0, p.args
        procs.append(subprocess.Popen([sys.executable, str(ROOT / "train" / "rapid.py"), *TINY, *args,
                                       "--run-dir", str(root / name)], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
    for p in procs:
        assert p.wait(timeout=600) == 0, p.args
    return root


def _summary(path):
    return json.loads((path / "summary.json").read_text())


def _csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_env_scaling_table_and_figure(runs, tmp_path):
    out = tmp_path / "out"
    paths = beyond_paper.main(["envs", "--runs", str(runs / "scaling"), "--out", str(out)])
    assert {p.name for p in paths} == {"tables.md", "env_scaling.csv", "env_scaling.png"}
    rows = {(int(r["num_envs"]), int(r["update_cap"])): r for r in _csv(out / "env_scaling.csv")}
    assert set(rows) == {(2, 4), (4, 1), (4, 2)}
    base = _summary(runs / "scaling/e2")
    base_rate = base["env_steps"] / base["wall_s"]
    for key, name in {(2, 4): "e2", (4, 1): "e4", (4, 2): "e4half"}.items():
        s, r = _summary(runs / "scaling" / name), rows[key]
        assert float(r["wall_s_mean"]) == pytest.approx(s["wall_s"])
        assert float(r["updates_per_transition"]) == pytest.approx(s["sac_updates"] / s["env_steps"])
        assert float(r["speedup"]) == pytest.approx(s["env_steps"] / s["wall_s"] / base_rate)
        assert int(r["speedup_base_envs"]) == 2 and r["device"].endswith("cores)")
        assert float(r["vlm_calls_mean"]) == s["vlm_calls"]
    # u_max 1 binds at 4 envs (C5's 0.5 updates per transition ask for 2 per iteration); u_max = envs / 2 does not
    assert float(rows[(4, 1)]["updates_per_transition"]) < float(rows[(4, 2)]["updates_per_transition"])
    md = (out / "tables.md").read_text()
    assert "u_max = envs / 2" in md and "u_max = 4" in md and "u_max = 1" in md and "1.00x (vs 2)" in md
    assert (out / "env_scaling.png").stat().st_size > 10_000


def test_async_labels_table(runs, tmp_path):
    out = tmp_path / "out"
    beyond_paper.main(["async", "--runs", str(runs / "async"), "--out", str(out)])
    rows = {r["async_labels"]: r for r in _csv(out / "async_labels.csv")}
    assert set(rows) == {"True", "False"}
    waits, background = _summary(runs / "async/waits"), _summary(runs / "async/background")
    assert float(rows["False"]["blocked_on_labels_s"]) == pytest.approx(
        waits["timers_s"]["label"] + waits["timers_s"]["label_wait"])
    assert float(rows["True"]["wall_saved_fraction"]) == pytest.approx(1 - background["wall_s"] / waits["wall_s"])
    assert rows["False"]["wall_saved_fraction"] == ""
    # the background run blocked less on the 0.3 s labeller than the one that waited for every round
    assert float(rows["True"]["blocked_on_labels_s"]) < float(rows["False"]["blocked_on_labels_s"])
    assert float(rows["True"]["oracle_latency"]) == 0.3
    runs_ = rundata.load_runs([runs / "async"])
    assert sorted(beyond_paper.async_labels(r) for r in runs_) == [False, True]


def test_no_runs_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="no run directories"):
        beyond_paper.main(["envs", "--runs", str(tmp_path), "--out", str(tmp_path / "out")])
