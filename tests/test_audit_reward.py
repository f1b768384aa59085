"""analysis/audit_reward.py on a real tiny run of train/rapid.py (Push Button with the robot
hidden, 2 envs, 600 env steps, three label rounds of the scripted oracle): audit.json's structure
and sanity, the figure, the run's scene reaching the audit's env, clean errors on directories that
are no run, and the privileged-reward runs it skips."""

import json
import pathlib
import sys

import numpy as np
import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
torch.set_num_threads(1)
pytest.importorskip("franka_pref_envs")
import audit_reward  # noqa: E402
import rapid  # noqa: E402

TINY = ["--env", "FrankaPushButton-v0", "--num-envs", "2", "--total-steps", "600", "--seed-steps", "200",
        "--query-every", "200", "--pairs-per-round", "8", "--query-pool", "200", "--eval-every", "600",
        "--eval-episodes", "2", "--batch-size", "32", "--first-updates", "5", "--updates-per-step", "0.25",
        "--replay-capacity", "2000", "--reward-epochs", "2", "--device", "cpu", "--no-progress-bar",
        "--no-tensorboard", "--labeler", "oracle", "--oracle-rule", "progress", "--hide-robot"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("audit") / "run"
    rapid.main(TINY + ["--run-dir", str(run)])
    assert (run / "checkpoint.pt").exists()
    return run


@pytest.mark.slow
def test_audit_of_a_tiny_run(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    audit_reward.main([str(run_dir), "--episodes", "2", "--num-envs", "2", "--seed", "3", "--out", str(out)])
    printed = capsys.readouterr().out
    assert "reached, not done" in printed and "margin" in printed
    assert not (run_dir / "audit.json").exists()           # --out: nothing in the run directory
    report = json.loads((out / "audit.json").read_text())
    assert set(report) >= {"run", "audit", "classes", "margin", "spearman", "policy", "labels", "buffer_pearson",
                           "figure"}
    assert report["run"]["env"] == "FrankaPushButton-v0" and report["run"]["env_steps"] == 600
    assert report["run"]["label_rounds"] == 3
    hidden = dict(audit_reward.SCENE_DEFAULTS, hide_robot=True)
    assert report["run"]["scene"] == hidden and report["audit"]["env_scene"] == hidden   # what the env was made with
    assert report["audit"]["episodes"] == 2 and report["audit"]["episode_steps"] == 125

    classes = report["classes"]
    assert list(classes) == list(audit_reward.CLASSES)
    for name, c in classes.items():
        assert c["n"] > 0, name
        assert np.isfinite(c["reward_mean"]) and c["reward_std"] >= 0 and -1 < c["reward_mean"] < 1
    assert classes["random"]["n"] == 2 * 125
    # the classes are what they say: done at progress 1, hovering at full reach without progress
    assert classes["done"]["progress_mean"] == 1.0
    assert classes["reached, not done"]["reach_mean"] > 0.9 and classes["reached, not done"]["progress_mean"] < 0.26
    assert classes["random"]["progress_mean"] < classes["reached, not done"]["progress_mean"]

    m = report["margin"]
    done, hover = classes["done"]["reward_mean"], classes["reached, not done"]["reward_mean"]
    assert m["done_minus_reached"] == pytest.approx(done - hover, abs=1e-4)
    assert m["reward_std_all"] > 0 and np.isfinite(m["in_reward_std"]) and 0 <= m["p_done_above_reached"] <= 1

    s = report["spearman"]
    for rho in (s["scripted_frames"], s["policy"], s["labelled_pairs"]["rho"]):
        assert rho is None or -1 <= rho <= 1
    assert s["scripted_frames"] is not None
    assert s["labelled_pairs"]["images"] == 2 * 24 and s["labelled_pairs"]["rounds"] == 3
    assert report["policy"]["n"] == 2 * 125 and report["policy"]["episodes"] == 2
    assert 0 <= report["policy"]["success"] <= 1

    labels = report["labels"]
    assert labels["overall"]["pairs"] == 24 and [r["round"] for r in labels["per_round"]] == [0, 1, 2]
    for row in [labels["overall"], *labels["per_round"]]:
        for key in ("no_preference", "progress_gap_lt_0.005", "progress_gap_lt_0.02", "success_either"):
            assert 0 <= row[key] <= 1, key
        assert row["progress_gap_lt_0.005"] <= row["progress_gap_lt_0.02"]
    assert labels["overall"]["no_preference"] == 0.0            # the oracle always prefers one side
    rapid_labels = [json.loads(x) for x in (run_dir / "labels.jsonl").read_text().splitlines() if x.strip()]
    moved_pairs = [r for r in rapid_labels if max(r["task_progress_a"], r["task_progress_b"]) > audit_reward.MOVED]
    assert labels["overall"]["object_moved"] == pytest.approx(len(moved_pairs) / 24, abs=1e-4)
    assert labels["first_object_moved_step"] == (min(r["env_steps"] for r in moved_pairs) if moved_pairs else None)
    assert labels["freeze_step"] is None and labels["before_freeze"]["pairs"] == 24      # never frozen: every label
    assert labels["before_freeze"]["object_moved_pairs"] == len(moved_pairs)
    curve = report["buffer_pearson"]
    assert [c["round"] for c in curve] == [0, 1, 2] and [c["env_steps"] for c in curve] == [200, 400, 600]
    assert (out / "audit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "audit_frames.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    e = report["exploit"]
    assert e["done_mean"] == pytest.approx(classes["done"]["reward_mean"], abs=1e-4)
    assert e["policy_mean"] == pytest.approx(report["policy"]["reward_mean"], abs=1e-4)
    assert 0 <= e["policy_above_done_median"] <= 1 and 0 <= e["policy_above_labelled_max"] <= 1
    assert e["policy_top_decile"]["reward_mean"] >= e["policy_mean"] - 1e-5
    assert 0 <= e["policy_top_decile"]["progress_mean"] <= 1
    assert len(e["members_policy_minus_done"]) == 3 and 0 <= e["members_policy_above_done"] <= 3
    # the members' gaps average to the ensemble's (the per-member centring cancels in a difference)
    assert np.mean(e["members_policy_minus_done"]) == pytest.approx(e["policy_mean"] - e["done_mean"], abs=1e-3)
    assert e["labelled_reward_max"] >= e["policy_mean"] or e["policy_above_labelled_max"] > 0

    d = report["disagreement"]
    assert d["centred_on"] == "labelled images" and list(d["classes"]) == list(audit_reward.CLASSES)
    assert all(v >= 0 for v in d["classes"].values()) and d["policy"] >= 0
    beta = d["beta_done_above_policy"]
    gap = e["policy_mean"] - e["done_mean"]
    if gap < 0:
        assert beta == 0.0
    elif d["classes"]["done"] > d["policy"]:      # the bonus it names closes the gap exactly
        assert beta * (d["classes"]["done"] - d["policy"]) == pytest.approx(gap, rel=1e-2, abs=1e-4)
    else:
        assert beta is None
    assert "member spread (centred on the labelled images)" in printed


def test_progress_parts_recompose_the_progress():
    """reach and done recompose the task's progress (0.25 reach (1 - done) + done) on expert frames."""
    from franka_pref_envs import experts
    from franka_pref_envs.tasks import TASK_IDS

    for task_id in TASK_IDS:
        import gymnasium

        env = gymnasium.make_vec(task_id, num_envs=2)
        env.reset(seed=0)
        for _ in range(40):
            env.step(experts.expert_action(env))
        venv = env.unwrapped
        p, reach, done = audit_reward.progress_parts(venv.task, venv.state())
        assert np.allclose(0.25 * reach * (1 - done) + done, p, atol=1e-6), task_id
        assert np.all((0 <= reach) & (reach <= 1) & (0 <= done) & (done <= 1))
        env.close()


def test_rank_statistics():
    assert audit_reward.spearman([1, 2, 3, 4], [10, 20, 25, 100]) == pytest.approx(1.0)
    assert audit_reward.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert audit_reward.spearman([1, 1, 1, 1], [1, 2, 3, 4]) is None
    assert list(audit_reward.ranks([3.0, 1.0, 3.0])) == [1.5, 0.0, 1.5]
    assert audit_reward.share_above([2, 3], [0, 1]) == 1.0 and audit_reward.share_above([1], [1]) == 0.5


def test_member_spread_ignores_the_members_constants():
    # two members that agree up to a constant of 10 have no spread once each is centred
    ref = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]])
    frames = np.array([[5.0, -1.0], [15.0, 9.0]])
    assert np.allclose(audit_reward.member_spread(frames, ref), 0.0)
    assert np.allclose(frames.std(0), 5.0)                      # what an uncentred std would say
    # a member that ranks a frame 2 units higher than the other (after centring) spreads by 1
    assert np.allclose(audit_reward.member_spread(np.array([[3.0], [11.0]]), ref), 1.0)


def test_disagreement_section_names_the_bonus_that_would_reach_done():
    members = np.array([[0.0, 0.0, 4.0, 4.0], [0.0, 0.0, 0.0, 0.0]])   # done frames (last two): spread 2
    frames = {"members": members, "reward": members.mean(0),
              "cls": np.array(["random", "random", "done", "done"])}
    pol_members = np.array([[9.0, 9.0], [1.0, 1.0]])                   # policy: mean 5
    pol = {"members": pol_members, "reward": pol_members.mean(0)}
    d = audit_reward.disagreement_section(frames, pol, {})
    assert d["centred_on"] == "scripted frames"
    # members centred on the scripted frames (means 2 and 0): done spread 1, policy (7 and 1) 3
    assert d["classes"]["done"] == pytest.approx(1.0) and d["policy"] == pytest.approx(3.0)
    assert d["beta_done_above_policy"] is None                          # the policy is less agreed on
    pol_members = np.array([[7.0, 7.0], [3.0, 3.0]])                    # mean 5, centred: 5 and 3, spread 1
    d = audit_reward.disagreement_section(frames, {"members": pol_members, "reward": pol_members.mean(0)}, {})
    assert d["classes"]["random"] == pytest.approx(1.0) and d["policy"] == pytest.approx(1.0)
    assert d["beta_done_above_policy"] is None
    frames["members"] = np.array([[0.0, 0.0, 8.0, 8.0], [0.0, 0.0, 0.0, 0.0]])   # done mean 4, spread 2
    frames["reward"] = frames["members"].mean(0)
    d = audit_reward.disagreement_section(frames, {"members": pol_members, "reward": pol_members.mean(0)}, {})
    assert d["classes"]["done"] == pytest.approx(2.0) and d["policy"] == pytest.approx(0.0)
    assert d["beta_done_above_policy"] == pytest.approx((5.0 - 4.0) / 2.0)


def test_bad_run_dirs_are_clear_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        audit_reward.main([str(tmp_path / "missing")])
    assert e.value.code == 2 and "not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        audit_reward.main([str(tmp_path)])
    assert e.value.code == 2 and "config.json" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"env": "FrankaPushButton-v0"}))
    with pytest.raises(SystemExit) as e:
        audit_reward.main([str(tmp_path)])
    assert e.value.code == 2 and "checkpoint.pt" in capsys.readouterr().err


def test_privileged_runs_are_skipped(tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"env": "FrankaPushButton-v0", "reward": "privileged"}))
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    assert audit_reward.main([str(tmp_path)]) is None
    assert "privileged" in capsys.readouterr().out
    assert not (tmp_path / "audit.json").exists() and not (tmp_path / "audit.png").exists()


def test_scene_of_reads_both_layouts():
    assert audit_reward.scene_of({}) == audit_reward.SCENE_DEFAULTS
    assert audit_reward.scene_of({"hide_robot": True, "home_noise": 0.1})["hide_robot"] is True
    nested = audit_reward.scene_of({"scene": {"randomize_objects": False}})
    assert nested == {"hide_robot": False, "randomize_objects": False, "home_noise": 0.0, "gripper_marker": False,
                      "hide_arm": False, "home_pose": "standard"}
    assert audit_reward.scene_of({"scene": {"home_pose": "near"}})["home_pose"] == "near"
    assert audit_reward.scene_of({"scene": {"hide_arm": True}})["hide_arm"] is True
    # runs from before the marker existed read as drawn without it; newer ones keep it
    assert audit_reward.scene_of({"scene": {"hide_robot": True, "gripper_marker": True}})["gripper_marker"] is True


def test_hidden_robot_scene_reaches_the_env():
    """The scene flags reach the audit's env: with the robot hidden the hover still hovers
    (physics unchanged), the frames differ."""
    hidden = audit_reward.make_env("FrankaPushButton-v0", 1, dict(audit_reward.SCENE_DEFAULTS, hide_robot=True))
    shown = audit_reward.make_env("FrankaPushButton-v0", 1, audit_reward.SCENE_DEFAULTS)
    try:
        h = audit_reward.rollout(hidden, "hover", 1, seed=5)
        s = audit_reward.rollout(shown, "hover", 1, seed=5)
    finally:
        hidden.close()
        shown.close()
    assert np.allclose(h["progress"], s["progress"])
    assert (audit_reward.classify(h, "hover") == "reached, not done").sum() > 50
    assert not np.array_equal(h["images"], s["images"])


def test_the_ensemble_is_rebuilt_with_the_runs_output():
    # a run with --reward-output linear: its checkpoint loads into a linear ensemble (a tanh one
    # would refuse it), and scores as the trained model did
    from reward_model import RewardEnsemble

    trained = RewardEnsemble(3, 128, device="cpu", seed=0, output="linear")
    state = {"reward": trained.state_dict()}
    ens = audit_reward.build_ensemble({"reward_output": "linear"}, state, "cpu")
    assert ens.net.output == "linear"
    images = np.random.default_rng(0).integers(0, 255, (4, 128, 128, 3), dtype=np.uint8)
    torch.testing.assert_close(ens.reward(images), trained.reward(images))
    with pytest.raises(ValueError, match="output"):
        RewardEnsemble(3, 128, device="cpu").load_state_dict(state["reward"])


def test_a_weights_only_checkpoint_scores_and_acts_as_the_full_one(run_dir):
    # the stripped form (no optimisers, critics or anchors) rebuilds the same reward and policy
    import gymnasium as gym

    import franka_pref_envs  # noqa: F401

    config = json.loads((run_dir / "config.json").read_text())
    full = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    slim = audit_reward.weights_only(full)
    assert set(slim["sac"]) == {"actor", "num_updates", "config"} and "opt" not in slim["reward"]
    assert "stability" not in slim and slim["counters"] == full["counters"]
    slim = _roundtrip(slim)
    images = np.random.default_rng(1).integers(0, 255, (6, 128, 128, 3), dtype=np.uint8)
    a, b = audit_reward.build_ensemble(config, full, "cpu"), audit_reward.build_ensemble(config, slim, "cpu")
    torch.testing.assert_close(a.reward(images), b.reward(images))
    assert b.offset == full["reward"].get("offset", 0.0) and b.rounds_trained == full["reward"]["rounds_trained"]
    env = gym.make_vec("FrankaPushButton-v0", num_envs=2)
    try:
        obs, _ = env.reset(seed=0)
        pa = audit_reward.build_policy(config, full, env, "cpu")
        pb = audit_reward.build_policy(config, slim, env, "cpu")
        np.testing.assert_array_equal(pa.act(obs, deterministic=True), pb.act(obs, deterministic=True))
        assert full["sac"]["num_updates"] > 0
    finally:
        env.close()


def _roundtrip(state: dict) -> dict:
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, map_location="cpu", weights_only=False)


def test_labels_before_the_freeze(tmp_path):
    """Hand-made labels and a freeze at 20k: what the labels had seen when the reward froze."""
    def rec(step, tp_a, tp_b, succ_b=False):
        return {"round": step // 10000, "pair": 0, "label": 1, "env_steps": step, "progress_a": 0.1, "progress_b": 0.2,
                "success_a": False, "success_b": succ_b, "task_progress_a": tp_a, "task_progress_b": tp_b,
                "gripper_distance_a": 0.1, "gripper_distance_b": 0.05}
    records = [rec(10000, 0.0, 0.0), rec(20000, 0.0, 0.3), rec(30000, 0.0, 1.0, succ_b=True)]
    (tmp_path / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (tmp_path / "events.jsonl").write_text(json.dumps({"event": "freeze", "env_steps": 20000}) + "\n")
    s = audit_reward.labels_section(tmp_path)
    assert s["freeze_step"] == 20000 and s["first_object_moved_step"] == 20000 and s["first_success_step"] == 30000
    assert s["before_freeze"] == {"pairs": 2, "success_pairs": 0, "object_moved_pairs": 1}
    assert s["overall"]["object_moved"] == pytest.approx(2 / 3, abs=1e-4)
    for r in records:                      # labels without the env's view: no object statistics
        del r["task_progress_a"], r["task_progress_b"]
    (tmp_path / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    s = audit_reward.labels_section(tmp_path)
    assert s["overall"]["object_moved"] is None and s["first_object_moved_step"] is None
    assert s["before_freeze"]["object_moved_pairs"] is None and s["before_freeze"]["success_pairs"] == 0
