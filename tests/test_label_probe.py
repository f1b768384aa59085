"""train/label_probe.py on the real env, oracle and reward ensemble (a tiny probe)."""

import json
import pathlib
import sys

import numpy as np
import pytest

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
pytest.importorskip("franka_pref_envs")
import label_probe  # noqa: E402


def test_spearman_matches_ranks():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    assert label_probe.spearman(x, x ** 3) == pytest.approx(1.0)
    assert label_probe.spearman(x, -x) == pytest.approx(-1.0)
    assert label_probe.spearman(np.array([1.0, 1.0, 2.0]), np.array([0.0, 0.0, 5.0])) == pytest.approx(1.0)
    assert np.isnan(label_probe.spearman(x, np.ones(4)))


def test_task_progress_is_the_object_part():
    import gymnasium

    from franka_pref_envs.experts import expert_action

    env = gymnasium.make_vec("FrankaPushButton-v0", num_envs=2, randomize_objects=False)
    try:
        _, info = env.reset(seed=0)
        assert np.allclose(label_probe.task_progress(env.unwrapped), 0.0, atol=1e-6)  # nothing pressed yet
        assert (info["progress"] > 0).all()                                   # but the reach term counts
        for _ in range(90):
            _, _, _, _, info = env.step(expert_action(env))
        task = label_probe.task_progress(env.unwrapped)
        assert info["success"].all() and np.allclose(task, info["progress"])  # solved: all of it is the task
    finally:
        env.close()


def test_tiny_probe_writes_rounds(tmp_path):
    out = tmp_path / "probe.jsonl"
    label_probe.main(["--task", "FrankaPushButton-v0", "--scenes", "drawn-fixed", "--rules", "progress,object",
                      "--phases", "seed", "--envs", "5", "--rounds", "2", "--threads", "1", "--out", str(out)])
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["rule"], r["round"]) for r in rows] == [("progress", 0), ("progress", 1), ("object", 0), ("object", 1)]
    prog = rows[1]
    assert prog["informative"] == 1.0 and 0 <= prog["train_acc"] <= 1 and -1 <= prog["rho_progress"] <= 1
    assert prog["randomize_objects"] is False and prog["home_noise"] == 0.1 and prog["hide_robot"] is False
    assert rows[3]["informative"] == 0.0 and rows[3]["train_acc"] is None     # nothing moved: every pair -1


def test_envelope_of_random_actions(tmp_path):
    out = tmp_path / "env.jsonl"
    label_probe.main(["--envelope", "--task", "FrankaOpenDrawer-v0", "--scenes", "drawn-fixed", "--envs", "2",
                      "--out", str(out)])
    row = json.loads(out.read_text())
    assert row["frames"] == 2 * 2 * 125 and len(row["ee_mean"]) == 3 and all(s > 0 for s in row["ee_std"])
    assert 0 < row["dist_min"] <= row["dist_q01"] <= row["dist_median"]
    assert row["randomize_objects"] is False
    assert row["mapping"] == "ours" and row["envs_moved"] == 0 and row["task_gain_max"] < 1e-3   # the drawer stays shut


def test_envelope_with_the_papers_mapping(tmp_path):
    out = tmp_path / "env.jsonl"
    for mapping in ("ours", "paper"):
        label_probe.main(["--envelope", "--task", "FrankaPushButton-v0", "--scenes", "drawn-fixed", "--envs", "2",
                          "--mapping", mapping, "--out", str(out)])
    ours, paper = [json.loads(line) for line in out.read_text().splitlines()]
    assert paper["mapping"] == "paper" and paper["frames"] == ours["frames"]
    # the paper's random targets average to the middle of the joint ranges, not to our home pose
    assert np.abs(np.array(paper["ee_mean"]) - np.array(ours["ee_mean"])).max() > 0.02


def test_papers_joint_mapping_numbers():
    lo, hi = np.array([-2.0] * 7), np.array([1.0] * 7)
    prev = np.zeros((3, 7))
    a = np.array([[-1.0] * 8, [1.0] * 8, [0.0] * 8])
    np.testing.assert_allclose(label_probe.paper_joint_targets(prev, a, lo, hi)[:, 0], [-1.0, 0.5, -0.25])
    prev = np.full((1, 7), 1.0)
    np.testing.assert_allclose(label_probe.paper_joint_targets(prev, a[1:2], lo, hi), np.ones((1, 7)))
