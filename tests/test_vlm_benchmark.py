"""The offline VLM benchmark (train/vlm_benchmark.py): pair selection, build, run and overhead."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))

import vlm_benchmark as vb  # noqa: E402
from vlm_benchmark import LocalChatServer, Reply, chat_body  # noqa: E402


def test_oracle_label():
    lab = vb.oracle_label([0.2, 0.9, 0.5, 0.1], [0.8, 0.1, 0.5, 0.9], [0, 0, 0, 1], [0, 0, 0, 0])
    assert lab.tolist() == [1, 0, -1, 0] and lab.dtype == np.int8


def test_sample_pairs_three_quarters_clear():
    rng = np.random.default_rng(0)
    prog = np.concatenate([rng.random(300), np.zeros(50), np.ones(50)])
    succ = prog > 0.95
    idx, clear = vb.sample_pairs(prog, succ, 200, rng)
    assert idx.shape == (200, 2) and clear.sum() == 150
    i, j = idx[:, 0], idx[:, 1]
    d = np.abs(prog[i] - prog[j])
    assert np.all((succ[i] != succ[j])[clear] | (d[clear] >= 0.2))
    assert np.all((succ[i] == succ[j])[~clear] & (d[~clear] <= 0.03))
    assert np.all(i != j) and len({tuple(sorted(p)) for p in idx.tolist()}) == 200
    labels = vb.oracle_label(prog[i], prog[j], succ[i], succ[j])[clear]
    assert 0.3 < labels.mean() < 0.7  # both orders
    with pytest.raises(RuntimeError, match="more frames"):
        vb.sample_pairs(np.zeros(10), np.zeros(10, bool), 40, rng, max_tries=2000)


def _fake_pairs(path, n_per_task=8, tasks=("FrankaOpenDrawer-v0", "FrankaSoccer-v0")):
    rng = np.random.default_rng(1)
    parts = {k: [] for k in ("images_a", "images_b", "progress_a", "progress_b", "success_a", "success_b",
                             "oracle_label", "clear", "task", "goal")}
    for t, task in enumerate(tasks):
        frames = vb.synthetic_frames(2 * n_per_task, seed=t)
        pa, pb = rng.random(n_per_task), rng.random(n_per_task)
        sa, sb = np.zeros(n_per_task, bool), np.zeros(n_per_task, bool)
        parts["images_a"].append(frames[0::2])
        parts["images_b"].append(frames[1::2])
        parts["progress_a"].append(pa)
        parts["progress_b"].append(pb)
        parts["success_a"].append(sa)
        parts["success_b"].append(sb)
        parts["oracle_label"].append(vb.oracle_label(pa, pb, sa, sb))
        parts["clear"].append(np.abs(pa - pb) >= 0.2)
        parts["task"].append(np.array([task] * n_per_task))
        parts["goal"].append(np.array([f"goal of {task}"] * n_per_task))
    np.savez_compressed(path, meta=np.array(json.dumps({"fake": True})), **{k: np.concatenate(v) for k, v in parts.items()})
    return vb.load_pairs(path)


def test_run_with_the_oracle(tmp_path):
    data = _fake_pairs(tmp_path / "pairs.npz")
    out = tmp_path / "res.json"
    assert vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "oracle", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["overall"]["pairs"] == 16 and res["overall"]["accuracy_clear"] == 1.0
    assert set(res["per_task"]) == {"FrankaOpenDrawer-v0", "FrankaSoccer-v0"}
    assert res["overall"]["requests_per_comparison"] == 1.0 and res["overall"]["cost_usd"] == 0
    assert res["overall"]["clear_pairs"] == int(data["clear"].sum())
    # a noisy oracle is a worse baseline
    assert vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "oracle", "--oracle-mistake", "1.0",
                    "--out", str(out)]) == 0
    assert json.loads(out.read_text())["overall"]["accuracy_clear"] == 0.0


@pytest.mark.parametrize("prompt,per", [("one", 1.0), ("two", 2.0)])
def test_run_with_a_vlm_on_the_local_server(tmp_path, prompt, per):
    data = _fake_pairs(tmp_path / "pairs.npz")
    goals = set()

    def respond(body, index, headers):  # prefers image 2, two-stage label call says "1"
        goals.add(next(g for g in ("FrankaOpenDrawer-v0", "FrankaSoccer-v0") if g in vb.request_text(body)))
        return vb.default_responder(body, index, headers)

    out = tmp_path / "res.json"
    with LocalChatServer(respond) as srv:
        rc = vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "vlm", "--prompt", prompt,
                      "--base-url", srv.base_url, "--api-key-env", "UNSET_TEST_KEY", "--concurrency", "4",
                      "--model", "local/test", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    clear = data["clear"]
    assert res["overall"]["accuracy_clear"] == pytest.approx(np.mean(data["oracle_label"][clear] == 1))
    assert res["overall"]["requests_per_comparison"] == per and res["config"]["vlm_model"] == "local/test"
    assert res["overall"]["latency_p50_s"] > 0
    assert goals == {"FrankaOpenDrawer-v0", "FrankaSoccer-v0"}  # each task's goal phrase in its prompt


def test_run_stops_cleanly_on_402(tmp_path):
    _fake_pairs(tmp_path / "pairs.npz")
    out = tmp_path / "res.json"
    with LocalChatServer(lambda b, i, h: Reply(402, {"error": {"code": 402, "message": "credits"}}) if i >= 3
                         else Reply(body=chat_body("LABEL: 0"))) as srv:
        rc = vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "vlm", "--base-url", srv.base_url,
                      "--api-key-env", "UNSET_TEST_KEY", "--concurrency", "1", "--out", str(out)])
    assert rc == 2
    res = json.loads(out.read_text())
    assert "402" in res["stopped"] and res["overall"]["requests"] == 4


def test_overhead_command(tmp_path):
    out = tmp_path / "oh.json"
    vb.main(["overhead", "--comparisons", "8", "--concurrency", "1", "4", "--prompts", "one", "--out", str(out)])
    res = json.loads(out.read_text())
    assert len(res["runs"]) == 2 and all(r["latency_p50_s"] > 0 for r in res["runs"])


def _drawer_task() -> str:
    """Open Drawer's id, or skip where MuJoCo or the task cannot be built."""
    pytest.importorskip("mujoco")
    fpe = pytest.importorskip("franka_pref_envs")
    task = "FrankaOpenDrawer-v0"
    try:
        fpe.get_task(task)
    except Exception as e:  # the envs are being built concurrently
        pytest.skip(f"{task} not available: {e}")
    return task


def test_build_from_real_env_frames(tmp_path):
    task = _drawer_task()
    out = tmp_path / "pairs.npz"
    vb.main(["build", "--out", str(out), "--tasks", task, "--pairs-per-task", "12", "--num-envs", "4",
             "--episodes", "1", "--frame-every", "4", "--seed", "3"])
    d = vb.load_pairs(out)
    assert d["images_a"].shape == (12, 128, 128, 3) and d["images_a"].dtype == np.uint8
    assert d["clear"].sum() == 9 and set(d["task"].tolist()) == {task}
    assert str(d["goal"][0]) == "open the drawer"
    assert np.array_equal(d["oracle_label"], vb.oracle_label(d["progress_a"], d["progress_b"], d["success_a"], d["success_b"]))
    assert d["meta"]["seed"] == 3
    res_path = tmp_path / "res.json"
    vb.main(["run", "--pairs", str(out), "--labeler", "oracle", "--out", str(res_path)])
    assert json.loads(res_path.read_text())["overall"]["accuracy_clear"] == 1.0


def test_build_in_the_presets_scene(tmp_path):
    """--scene presets renders the pairs as a study run's labeller sees them (robot hidden, gripper
    marker, one object pose); the pairs file records the scene, and its images are not the default's."""
    task = _drawer_task()
    common = ["build", "--tasks", task, "--pairs-per-task", "8", "--num-envs", "4", "--episodes", "1",
              "--frame-every", "4", "--seed", "3"]
    vb.main(common + ["--out", str(tmp_path / "presets.npz"), "--scene", "presets"])
    vb.main(common + ["--out", str(tmp_path / "default.npz")])
    hidden, drawn = vb.load_pairs(tmp_path / "presets.npz"), vb.load_pairs(tmp_path / "default.npz")
    assert hidden["meta"]["scene"] == "presets" and drawn["meta"]["scene"] == "default"
    assert hidden["images_a"].shape == drawn["images_a"].shape
    assert not np.array_equal(hidden["images_a"], drawn["images_a"])


def _twin_task_pairs(path, n=200):
    """Two tasks with the very same pairs (images and progress), all of them clear."""
    rng = np.random.default_rng(2)
    frames = vb.synthetic_frames(4, seed=2)
    pa = rng.random(n)
    pb = np.where(pa > 0.5, pa - rng.uniform(0.2, 0.5, n), pa + rng.uniform(0.2, 0.5, n))
    sa = sb = np.zeros(n, bool)
    parts = {"images_a": np.repeat(frames[:1], 2 * n, 0), "images_b": np.repeat(frames[1:2], 2 * n, 0),
             "progress_a": np.concatenate([pa, pa]), "progress_b": np.concatenate([pb, pb]),
             "success_a": np.zeros(2 * n, bool), "success_b": np.zeros(2 * n, bool),
             "oracle_label": np.concatenate([vb.oracle_label(pa, pb, sa, sb)] * 2), "clear": np.ones(2 * n, bool),
             "task": np.array(["FrankaOpenDrawer-v0"] * n + ["FrankaSoccer-v0"] * n),
             "goal": np.array(["open the drawer"] * n + ["move the soccer ball into the goal"] * n)}
    np.savez_compressed(path, meta=np.array(json.dumps({"fake": True})), **parts)
    return vb.load_pairs(path)


def test_oracle_like_run_and_calibration(tmp_path):
    """The paper's metric (share of the clear pairs answered with the oracle's label, -1 counting as
    wrong); the oracle-like preset labels them with its flip rate per prompt and counts the VLM API
    calls of that prompt; calibrate solves the rates and measures them over seeds."""
    data = _twin_task_pairs(tmp_path / "pairs.npz")
    assert set(data["oracle_label"].tolist()) == {0, 1}
    res = {}
    for prompt in ("one", "two"):
        out = tmp_path / f"like_{prompt}.json"
        assert vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "oracle", "--oracle-like",
                        "gemma-3-12b", "--prompt", prompt, "--out", str(out)]) == 0
        res[prompt] = json.loads(out.read_text())
        ov = res[prompt]["overall"]
        assert res[prompt]["config"]["oracle_like"] == "gemma-3-12b" and res[prompt]["config"]["prompt"] == prompt
        assert ov["requests_per_comparison"] == 1.0 and ov["vlm_calls_per_comparison"] == (2.0 if prompt == "two" else 1.0)
        rate = {"one": 0.349, "two": 0.291}[prompt]
        assert abs(ov["accuracy_clear"] * 400 - 400 * (1 - rate)) <= 5 * (400 * rate * (1 - rate)) ** 0.5
    # each task its own random stream: the very same pairs of two tasks are not flipped alike (with
    # one stream for all tasks, as before, both tasks would score exactly the same)
    assert vb.task_seed(0, 0) != vb.task_seed(0, 1)
    for prompt in ("one", "two"):
        per = [r["accuracy_clear"] for r in res[prompt]["per_task"].values()]
        assert len(per) == 2 and per[0] != per[1]

    cal_out = tmp_path / "cal.json"
    assert vb.main(["calibrate", "--pairs", str(tmp_path / "pairs.npz"), "--seeds", "4", "--check",
                    "--out", str(cal_out)]) == 0
    cal = json.loads(cal_out.read_text())
    assert cal["oracle_at_mistake_0"] == {"clear_pairs": 400, "correct": 1.0, "wrong": 0.0, "no_preference": 0.0}
    g = cal["presets"]["gemma-3-12b"]
    assert g["one"]["mistake_solved"] == pytest.approx(1 - 0.651) and g["two"]["mistake_solved"] == pytest.approx(1 - 0.709)
    assert len(g["one"]["accuracy_per_seed"]) == 4 and cal["mismatch"] == []
    # seed 0 of calibrate is exactly what `run --seed 0` reports
    assert g["one"]["accuracy_per_seed"][0] == pytest.approx(res["one"]["overall"]["accuracy_clear"])
    # an oracle that abstains on some clear pairs needs other rates than the table's: --check says so
    assert vb.main(["calibrate", "--pairs", str(tmp_path / "pairs.npz"), "--seeds", "0", "--check",
                    "--oracle-equal", "0.3", "--out", str(cal_out)]) == 2
    cal = json.loads(cal_out.read_text())
    z = cal["oracle_at_mistake_0"]
    assert z["correct"] < 1 and z["no_preference"] > 0 and cal["mismatch"]
    solved = cal["presets"]["gemma-3-12b"]["one"]["mistake_solved"]
    assert solved == pytest.approx((z["correct"] - 0.651) / (z["correct"] - z["wrong"]))


def test_abstaining_vlm_scores_zero_on_clear_pairs(tmp_path):
    _fake_pairs(tmp_path / "pairs.npz")
    out = tmp_path / "res.json"
    with LocalChatServer(lambda b, i, h: Reply(body=chat_body("Image 1: same.\nImage 2: same.\nLABEL: -1"))) as srv:
        assert vb.main(["run", "--pairs", str(tmp_path / "pairs.npz"), "--labeler", "vlm", "--base-url", srv.base_url,
                        "--api-key-env", "UNSET_TEST_KEY", "--concurrency", "2", "--out", str(out)]) == 0
    ov = json.loads(out.read_text())["overall"]
    assert ov["accuracy_clear"] == 0.0 and ov["accuracy_clear_answered"] is None and ov["no_preference_share"] == 1.0
    assert ov["vlm_calls"] == ov["requests"] == 16
