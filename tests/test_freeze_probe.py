"""analysis/freeze_probe.py: the offline replay of the labelling rounds and the stability rule,
on real Push Button rollouts (tiny: 2 envs, one episode, two rounds)."""

import json
import pathlib
import sys

import pytest

ANALYSIS = pathlib.Path(__file__).resolve().parents[1] / "analysis"
sys.path.insert(0, str(ANALYSIS))
pytest.importorskip("franka_pref_envs")
import freeze_probe  # noqa: E402


def test_probe_rounds_on_real_frames(tmp_path):
    out = tmp_path / "rounds.jsonl"
    rows = freeze_probe.main(["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "2",
                              "--pairs", "8", "--held-out", "40", "--anchors", "32",
                              "--variants", "noiseless,equal0.02", "--out", str(out)])
    assert [json.loads(line) for line in out.read_text().splitlines()] == rows
    assert [(r["variant"], r["round"]) for r in rows] == [("noiseless", 0), ("noiseless", 1),
                                                          ("equal0.02", 0), ("equal0.02", 1)]
    by = {(r["variant"], r["round"]): r for r in rows}
    for v in ("noiseless", "equal0.02"):
        assert 0 < by[v, 0]["labels"] <= by[v, 1]["labels"] <= 16       # labels accumulate, -1 dropped
        assert by[v, 0]["rho"] is None and by[v, 0]["streak"] == 0        # nothing to compare with yet
        assert -1 <= by[v, 1]["rho"] <= 1 and by[v, 1]["delta"] >= 0
        assert all(0 <= by[v, r][k] <= 1 for r in (0, 1) for k in ("train_acc", "clear_acc", "hard_acc"))
    # the near-tie rule answers a subset of the same pairs
    assert by["equal0.02", 1]["labels"] <= by["noiseless", 1]["labels"]


def test_nal_variant_trains_with_the_noise_aware_loss(tmp_path):
    rows = freeze_probe.main(["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "1",
                              "--pairs", "8", "--held-out", "40", "--anchors", "32",
                              "--variants", "gemma-one,gemma-one+nal,gemma-one+es", "--reward-output", "linear"])
    plain, aware, stopped = rows
    assert {r["output"] for r in rows} == {"linear"}
    assert stopped["labels"] == plain["labels"] and stopped["epochs"] <= plain["epochs"]
    assert plain["labels"] == aware["labels"]                      # the same labels, another loss
    assert -1 <= plain["progress_r"] <= 1 and -1 <= aware["progress_r"] <= 1
    assert all(-1 <= r["progress_rho"] <= 1 for r in rows)         # the rank correlation beside r
    keys = ("anchor_mean", "anchor_std", "progress_r", "clear_acc", "hard_acc")
    assert [aware[k] for k in keys] != [plain[k] for k in keys]    # trained another way
    assert (plain["loss_noise"], aware["loss_noise"], stopped["loss_noise"]) == (0.0, 0.349, 0.0)
    with pytest.raises(SystemExit):                                 # no flip rate to allow for
        freeze_probe.main(["--variants", "noiseless+nal"])
    with pytest.raises(SystemExit):
        freeze_probe.main(["--variants", "noiseless+es"])


def test_abstain_variants_answer_fewer_pairs_and_flip_fewer(tmp_path):
    rows = freeze_probe.main(["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "1",
                              "--pairs", "40", "--held-out", "40", "--anchors", "32", "--reward-output", "linear",
                              "--variants", "noiseless,gemma-one,gemma-one+abst0.5,gemma-one+abst1,gemma-one+abst0.5+nal"])
    clean, flips, half, every, half_nal = rows
    # the same mistake draws: each abstention takes an answer away, never adds one
    assert every["labels"] <= half["labels"] <= flips["labels"] <= clean["labels"]
    assert every["labels"] < flips["labels"]          # 40 pairs at 34.9 %: some mistakes are certain
    assert half_nal["labels"] == half["labels"]
    # the noise-aware loss allows for the flips among the answered labels, not the mistakes
    assert half_nal["loss_noise"] == pytest.approx(0.1745 / 0.8255, abs=1e-4)


def test_unknown_variant_is_an_error():
    with pytest.raises(SystemExit):
        freeze_probe.main(["--variants", "noiseless,nope"])


def test_presets_scene_frames(tmp_path, monkeypatch):
    """--scene presets renders the frames in the presets' scene (robot hidden, gripper marker, one
    object pose): the env is made with those options, and the rows record the scene."""
    import vlm_benchmark
    made = []
    real = vlm_benchmark.collect_frames

    def spy(*args, **kw):
        made.append(kw.get("scene"))
        return real(*args, **kw)
    monkeypatch.setattr(freeze_probe, "collect_frames", spy)
    args = ["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "1", "--pairs", "8",
            "--held-out", "40", "--anchors", "32", "--variants", "noiseless"]
    hidden = freeze_probe.main(args + ["--scene", "presets"])
    drawn = freeze_probe.main(args)
    assert made[0] == {"hide_robot": True, "randomize_objects": False, "home_noise": 0.1, "home_pose": "near",
                       "gripper_marker": True} and made[1] is None
    assert hidden[0]["scene"] == "presets" and drawn[0]["scene"] == "default"
    # another scene, other pixels: the two rewards differ on their frames
    assert hidden[0]["anchor_mean"] != drawn[0]["anchor_mean"]


def test_rollout_kinds(tmp_path):
    """--rollouts picks the policies the envs cycle through; frames without a clear pair to score on
    (two envs of random actions: the button never moves) and an unknown kind are usage errors."""
    small = ["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "1", "--pairs", "8",
             "--held-out", "40", "--anchors", "32", "--variants", "noiseless"]
    rows = freeze_probe.main(small + ["--rollouts", "random,expert"])
    assert rows[0]["rollouts"] == "random,expert" and rows[0]["labels"] > 0 and 0 <= rows[0]["clear_acc"] <= 1
    with pytest.raises(SystemExit):
        freeze_probe.main(small + ["--rollouts", "random"])
    with pytest.raises(SystemExit):
        freeze_probe.main(["--rollouts", "expert,sloppy"])
    with pytest.raises(SystemExit):
        freeze_probe.main(["--rollouts", "noisyX"])


def test_fresh_pairs_use_every_frame_once():
    """--sampling fresh: no frame in two pairs, in any round; too few frames is a usage error."""
    import numpy as np
    pairs = freeze_probe.fresh_pairs(100, 3, 10, np.random.default_rng(0))
    assert len(pairs) == 3 and all(len(a) == len(b) == 10 for a, b in pairs)
    used = np.concatenate([np.concatenate([a, b]) for a, b in pairs])
    assert len(used) == 60 == len(set(used.tolist())) and used.min() >= 0 and used.max() < 100
    with pytest.raises(ValueError):
        freeze_probe.fresh_pairs(100, 6, 10, np.random.default_rng(0))
    rows = freeze_probe.main(["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "2",
                              "--pairs", "4", "--held-out", "40", "--anchors", "32", "--variants", "noiseless",
                              "--rollouts", "random,expert", "--sampling", "fresh"])
    assert [r["sampling"] for r in rows] == ["fresh", "fresh"] and 0 < rows[0]["labels"] <= rows[1]["labels"] <= 8
    with pytest.raises(SystemExit):
        freeze_probe.main(["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "500",
                           "--pairs", "40", "--variants", "noiseless", "--rollouts", "random,expert",
                           "--sampling", "fresh"])


def test_pessimistic_readout_leaves_training_alone(tmp_path):
    """--pessimism K reads each round's reward as --reward-pessimism K would give it (on a copy):
    the rows without it are the same numbers, the *_pess columns are there, and the readout itself
    equals the ensemble's own pessimistic reward computed by hand."""
    base = ["--num-envs", "2", "--episodes", "1", "--frame-every", "10", "--rounds", "2", "--pairs", "8",
            "--held-out", "40", "--anchors", "32", "--variants", "gemma-one", "--reward-output", "linear"]
    plain = freeze_probe.main(base)
    pess = freeze_probe.main(base + ["--pessimism", "1"])
    shared = [k for k in plain[0] if k != "train_s"]
    assert [[r[k] for k in shared] for r in pess] == [[r[k] for k in shared] for r in plain]
    for r in pess:
        assert r["pessimism"] == 1.0 and -1 <= r["progress_r_pess"] <= 1 and r["spread_ratio"] > 0
        assert 0 <= r["clear_acc_pess"] <= 1 and 0 <= r["hard_acc_pess"] <= 1
    with pytest.raises(SystemExit):
        freeze_probe.main(base + ["--pessimism", "0"])
    import numpy as np
    from reward_model import RewardEnsemble
    rng = np.random.default_rng(0)
    anchors = rng.integers(0, 256, (8, 128, 128, 3), dtype=np.uint8)
    frames = rng.integers(0, 256, (12, 128, 128, 3), dtype=np.uint8)
    progress = rng.uniform(size=12)
    model = RewardEnsemble(3, 128, seed=0, output="linear")
    out = freeze_probe.pessimistic_readout(model, anchors, frames, progress, 2.0,
                                           (frames[:3], frames[3:6], np.array([0, 1, 1])),
                                           (frames[6:9], frames[9:], np.array([1, 0, 1])))
    m, off = model.member_rewards(frames).double(), model.member_rewards(anchors).double().mean(1, keepdim=True)
    score = (m.mean(0) - 2.0 * (m - off).std(0, unbiased=False)).numpy()
    assert out["progress_r_pess"] == pytest.approx(float(np.corrcoef(score, progress)[0, 1]), abs=2e-4)
    assert model.pessimism == 0.0 and model.member_offsets is None       # the model itself untouched
