"""rapid.py's options of the learning issue, on the real env and oracle: the privileged upper
bound (--reward privileged), the first round trained on only with the second (as the paper's
code), rounds without a valid label not counted by the stability rule, and the scene flags."""

import json
import pathlib
import sys

import numpy as np
import pytest
import torch

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
torch.set_num_threads(1)
pytest.importorskip("franka_pref_envs")
import components  # noqa: E402
import rapid  # noqa: E402
from replay import ReplayBuffer  # noqa: E402

TINY = ["--env", "FrankaPushButton-v0", "--num-envs", "2", "--seed-steps", "200", "--query-every", "100",
        "--pairs-per-round", "8", "--eval-every", "400", "--eval-episodes", "2", "--eval-envs", "2",
        "--batch-size", "32", "--first-updates", "5", "--updates-per-step", "0.25",
        "--replay-capacity", "2000", "--reward-epochs", "2", "--device", "cpu", "--no-progress-bar",
        "--no-tensorboard", "--labeler", "oracle", "--oracle-rule", "progress", "--anchors", "32"]


def _jsonl(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


def _trainer(argv):
    return rapid.Trainer(rapid.parse_args(argv))


def test_privileged_reward_is_the_progress_and_asks_no_one(tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "400", "--reward", "privileged", "--run-dir", str(run)])
    summary = trainer.train()
    assert summary["complete"] and summary["labeler_calls"] == 0 and summary["labels"] == 0
    assert summary["sac_updates"] > 0                      # SAC trained after the seed phase
    config = json.loads((run / "config.json").read_text())
    assert config["reward"] == "privileged" and config["reward_source"] == "privileged progress"
    events = _jsonl(run / "events.jsonl")
    assert not [e for e in events if e["event"] in ("label_round", "reward_update")]
    assert [e for e in events if e["event"] == "critic_reset"]
    buf = trainer.buffer
    idx = buf.stored_indices()
    assert len(idx) == 400
    torch.testing.assert_close(buf.reward[idx], buf.progress[idx])  # stored reward = progress
    assert float(buf.progress[idx].std()) > 0                     # and it is not a constant
    # no frame is ever scored or labelled: the envs draw nothing and the buffer holds no images
    assert buf.images is None and trainer.timers.totals["render"] == 0.0
    assert trainer.env.unwrapped.render_mode is None


def test_success_bonus_adds_to_the_privileged_progress(tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "200", "--reward", "privileged", "--success-bonus", "2",
                               "--run-dir", str(run)])
    config = json.loads((run / "config.json").read_text())
    assert config["success_bonus"] == 2.0 and config["reward_source"] == "privileged progress + 2 x success"
    env = trainer.env
    obs, _ = env.reset(seed=0)
    action = np.zeros((2,) + env.single_action_space.shape, np.float32)
    next_obs, _, term, _, info = env.step(action)
    info = dict(info, progress=np.array([0.3, 1.0]), success=np.array([False, True]))
    fields = trainer.transitions(np.array([True, True]), obs, action, next_obs, term, info)
    np.testing.assert_allclose(np.asarray(fields["reward"]), [0.3, 3.0], rtol=1e-6)
    assert fields["images"] is None
    trainer.env.close()
    trainer.eval_env.close()


@pytest.mark.parametrize("extra, message", [
    (["--success-bonus", "1"], "setting of --reward privileged"),
    (["--reward", "privileged", "--success-bonus", "-1"], "finite number >= 0"),
])
def test_success_bonus_is_checked(tmp_path, extra, message):
    with pytest.raises(SystemExit, match=message):
        _trainer(TINY + ["--total-steps", "200", "--run-dir", str(tmp_path / "run")] + extra)
    assert not (tmp_path / "run" / "config.json").exists()


def test_learned_first_round_waits_and_no_label_rounds_never_freeze(tmp_path):
    # every answer -1 (the oracle's tie margin covers the whole progress range): the reward model
    # never learns anything, so no round may count as a stable check, however small the patience
    run = tmp_path / "run"
    summary = _trainer(TINY + ["--total-steps", "600", "--stability", "--stability-patience", "1",
                               "--oracle-equal", "10", "--run-dir", str(run)]).train()
    assert summary["freeze_step"] is None and summary["labels_valid"] == 0 and summary["label_rounds"] == 5
    events = _jsonl(run / "events.jsonl")
    updates = [e for e in events if e["event"] == "reward_update"]
    assert updates[0]["reward_train"]["trained"] is False          # the first round waits
    checks = [e for e in events if e["event"] == "stability"]
    assert len(checks) == 5 and all(c["stable"] is False for c in checks)
    assert checks[0]["skipped"].startswith("not trained")
    assert all(c["skipped"] == "no valid label this round" for c in checks[1:])


def test_learned_rounds_with_labels_are_checked(tmp_path):
    run = tmp_path / "run"
    _trainer(TINY + ["--total-steps", "500", "--stability", "--run-dir", str(run)]).train()
    events = _jsonl(run / "events.jsonl")
    updates = [e for e in events if e["event"] == "reward_update"]
    assert updates[0]["reward_train"]["trained"] is False
    assert updates[1]["reward_train"]["pairs"] == 16              # rounds 0 and 1 together
    checks = [e for e in events if e["event"] == "stability"]
    assert checks[0].get("skipped") and checks[1]["check"] == 1 and checks[2]["check"] == 2
    assert checks[2]["rho"] is not None


def test_visible_rule_through_the_loop(tmp_path):
    """The loop stores what the camera shows per frame and the visible oracle answers from it:
    every labelled pair's record carries both states' view, and the -1 answers are exactly the
    pairs that look alike (same success, same object state, gripper within 2 cm)."""
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "400", "--oracle-rule", "visible", "--run-dir", str(run)])
    summary = trainer.train()
    assert summary["complete"]
    recs = _jsonl(run / "labels.jsonl")
    assert len(recs) >= 16
    for r in recs:
        alike = (r["success_a"] == r["success_b"] and abs(r["task_progress_a"] - r["task_progress_b"]) <= 1e-3
                 and abs(r["gripper_distance_a"] - r["gripper_distance_b"]) < 0.02)
        if alike:
            assert r["label"] == -1
        else:
            assert r["label"] == int(r["progress_b"] > r["progress_a"] or (r["success_b"] and not r["success_a"]))
    assert 0.0 < r["gripper_distance_a"] < 1.5
    assert 0 < sum(r["label"] == -1 for r in recs) < len(recs)     # 7 of 24 with this seed
    assert json.loads((run / "config.json").read_text())["oracle_rule"] == "visible"


def test_buffer_view_is_the_envs_visible_state(tmp_path):
    trainer = _trainer(TINY + ["--total-steps", "10", "--seed-steps", "10", "--run-dir", str(tmp_path / "run")])
    obs, _ = trainer.env.reset(seed=3)
    autoreset = np.zeros(2, bool)
    trainer.step(obs, autoreset, _NoBar())
    want = trainer.env.unwrapped.visible_state()
    got = trainer.buffer.view[:2].numpy()
    np.testing.assert_allclose(got[:, 0], want["task_progress"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got[:, 1], want["gripper_distance"], rtol=1e-5)
    trainer.env.close(), trainer.eval_env.close()


class _NoBar:
    def update(self, n):
        pass


def test_train_first_round_flag(tmp_path):
    run = tmp_path / "run"
    _trainer(TINY + ["--total-steps", "300", "--train-first-round", "--run-dir", str(run)]).train()
    first = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "reward_update"][0]
    assert first["reward_train"]["pairs"] == 8


def test_skip_leaves_streak_and_reference():
    buf = ReplayBuffer(64, 3, 8, image_shape=(8, 8, 3))
    buf.add(np.zeros((10, 3)), np.zeros((10, 8)), np.zeros(10), np.zeros((10, 3)), np.zeros(10, bool),
            images=np.random.default_rng(0).integers(0, 255, (10, 8, 8, 3), dtype=np.uint8))
    mon = components.StabilityMonitor(n_anchors=5, patience=2)
    mon.skip(buf, "not trained on (first round)")
    assert mon.anchor_images is not None and mon.previous is None and mon.checks == 0
    x = torch.linspace(0, 1, 5)
    assert not mon.observe(x) and not mon.observe(x)          # streak 1
    mon.skip(buf, "no valid label this round")
    assert mon.streak == 1 and torch.equal(mon.previous, x.double()) and mon.last["stable"] is False
    assert mon.observe(x)                                     # the skip neither broke nor added


def test_scale_free_stability_ignores_shifts_and_measures_in_half_ranges():
    x = torch.linspace(-40.0, -30.0, 512, dtype=torch.float64)     # a linear head's rewards: range 10
    raw = components.StabilityMonitor(patience=1)
    free = components.StabilityMonitor(patience=1, scale_free=True)
    # a shift by 3 changes no preference: stable when scale-free, a change of 3 in raw units
    assert raw.delta(x + 3.0, x) == pytest.approx(3.0)
    assert free.delta(x + 3.0, x) == pytest.approx(0.0, abs=1e-12)
    # a 1% change of scale about the mean: mean |0.01 (x - mean)| = 0.01 * 2.5, over a half-range of 5
    y = x.mean() + 1.01 * (x - x.mean())
    assert free.delta(y, x) == pytest.approx(0.01 * 2.5 / 5.0, rel=1e-2)
    # on rewards that span [-1, 1] the two agree (zero-mean, symmetric anchors)
    u = torch.linspace(-1.0, 1.0, 512, dtype=torch.float64)
    assert free.delta(0.97 * u, u) == pytest.approx(raw.delta(0.97 * u, u), rel=1e-9)
    assert free.delta(u, torch.zeros(512, dtype=torch.float64)) == float("inf")
    assert not free.observe(x) and free.observe(x + 100.0)         # shifted only: stable, freezes
    assert not raw.observe(x) and not raw.observe(x + 100.0)
    assert raw.last["delta"] == pytest.approx(100.0)
    flat = components.StabilityMonitor(patience=1, scale_free=True)
    flat.observe(torch.zeros(512)), flat.observe(torch.zeros(512))
    assert flat.last["delta"] is None and flat.last["stable"] is False   # no inf in events.jsonl


def test_linear_head_makes_the_stability_check_scale_free():
    args = rapid.parse_args(["--config", "C5", "--reward-output", "linear"])
    assert components.make_stability(args).scale_free
    assert not components.make_stability(rapid.parse_args(["--config", "C5", "--reward-output", "tanh"])).scale_free


def test_scene_flags_reach_the_envs_and_the_config(tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "200", "--hide-robot", "--no-randomize-objects",
                               "--home-noise", "0.1", "--gripper-marker", "--oracle-rule", "visible",
                               "--home-pose", "near", "--run-dir", str(run)])
    config = json.loads((run / "config.json").read_text())
    assert config["scene"] == {"hide_robot": True, "randomize_objects": False, "home_noise": 0.1,
                               "gripper_marker": True, "hide_arm": False, "home_pose": "near"}
    for env in (trainer.env, trainer.eval_env):
        assert env.unwrapped.metadata["scene"] == config["scene"]
    assert trainer.labeler.gripper_visible          # the marker shows the gripper to the visible rule
    trainer.env.close(), trainer.eval_env.close()


def test_hide_arm_flag_reaches_the_envs_and_the_config(tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "200", "--hide-arm", "--run-dir", str(run)])
    config = json.loads((run / "config.json").read_text())
    assert config["scene"]["hide_arm"] is True and config["scene"]["hide_robot"] is False
    for env in (trainer.env, trainer.eval_env):
        assert env.unwrapped.metadata["scene"] == config["scene"]
    assert trainer.labeler.gripper_visible          # the hand is drawn: the visible rule sees the gripper
    trainer.env.close(), trainer.eval_env.close()


def test_replay_capacity_default_follows_the_device(tmp_path):
    argv = [a for a in TINY]
    i = argv.index("--replay-capacity")
    del argv[i:i + 2]
    trainer = _trainer(argv + ["--total-steps", "200", "--run-dir", str(tmp_path / "run")])
    assert trainer.args.replay_capacity == 100_000 and trainer.buffer.capacity == 100_000
    trainer.env.close(), trainer.eval_env.close()


def test_centre_on_shifts_the_reward_and_survives_copies_and_checkpoints():
    from reward_model import RewardEnsemble
    ens = RewardEnsemble(3, 128, seed=0, output="linear")
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (6, 128, 128, 3), dtype=np.uint8)
    other = rng.integers(0, 256, (4, 128, 128, 3), dtype=np.uint8)
    raw_ref, raw_other = ens.reward(ref), ens.reward(other)
    offset = ens.centre_on(ref)
    assert offset == pytest.approx(float(raw_ref.double().mean()), abs=1e-7)
    assert float(ens.reward(ref).double().mean()) == pytest.approx(0.0, abs=1e-6)
    torch.testing.assert_close(ens.reward(other), raw_other - offset)            # the same shift for every frame
    torch.testing.assert_close(ens.reward(other, centred=False), raw_other)      # the raw path is unchanged
    assert ens.accuracy(ref[:4], other, np.array([0, 1, 1, 0])) == ens.accuracy(ref[:4], other, np.array([0, 1, 1, 0]))
    copy = ens.inference_copy()
    torch.testing.assert_close(copy.reward(other), ens.reward(other))
    fresh = RewardEnsemble(3, 128, seed=1, output="linear")
    fresh.load_state_dict(ens.state_dict())
    assert fresh.offset == offset
    copy.offset = 0.0
    copy.copy_weights_from(ens)
    assert copy.offset == offset


def test_scale_on_gives_unit_std_and_survives_copies_and_checkpoints():
    from reward_model import RewardEnsemble
    ens = RewardEnsemble(3, 128, seed=0, output="linear")
    rng = np.random.default_rng(1)
    ref = rng.integers(0, 256, (8, 128, 128, 3), dtype=np.uint8)
    other = rng.integers(0, 256, (4, 128, 128, 3), dtype=np.uint8)
    raw_other = ens.reward(other, centred=False)
    offset = ens.centre_on(ref)
    centred_other = ens.reward(other)
    scale = ens.scale_on(ref)
    assert scale > 0 and scale != 1.0
    assert float(ens.reward(ref).double().std(unbiased=False)) == pytest.approx(1.0, rel=1e-4)
    assert float(ens.reward(ref).double().mean()) == pytest.approx(0.0, abs=1e-5)       # still centred
    torch.testing.assert_close(ens.reward(other), centred_other * scale)               # one factor for every frame
    torch.testing.assert_close(ens.reward(other, centred=False), raw_other)            # the raw path is unchanged
    assert (ens.reward(other).argsort() == centred_other.argsort()).all()              # no preference changes
    copy = ens.inference_copy()
    torch.testing.assert_close(copy.reward(other), ens.reward(other))
    copy.scale = 1.0
    copy.copy_weights_from(ens)
    assert copy.scale == scale
    fresh = RewardEnsemble(3, 128, seed=1, output="linear")
    fresh.load_state_dict(ens.state_dict())
    assert (fresh.offset, fresh.scale) == (offset, scale)
    assert ens.scale_on(ref[:1]) == 1.0 and ens.scale == 1.0                          # too few frames: no scale


def test_reward_scale_unit_and_clip_labelled_through_the_loop(tmp_path):
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "600", "--reward-output", "linear", "--reward-centre", "anchors",
                               "--reward-scale", "unit", "--reward-clip", "labelled", "--no-stability",
                               "--run-dir", str(run)])
    trainer.train()
    updates = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "reward_update"]
    scales = [u["reward_train"]["reward_scale"] for u in updates[1:]]
    clips = [u["reward_train"]["reward_clip"] for u in updates[1:]]
    assert len(scales) == 4 and all(x > 0 for x in scales)
    assert len(clips) == 4 and all(lo < hi for lo, hi in clips)
    assert trainer.ensemble.scale == pytest.approx(scales[-1], rel=1e-5)
    lo, hi = trainer.ensemble.clip
    assert [lo, hi] == pytest.approx(clips[-1], abs=1e-5)
    ia, ib, _ = trainer.labels.dataset(range(trainer.rounds_done))
    assert 2 * len(ia) < components.SCALE_FRAMES          # all labelled images enter the scale and the range here
    frames = torch.cat([trainer.centre_images, ia, ib])
    scaled = trainer.ensemble.reward(frames)           # the range is these frames' own: clamping changes none of them
    assert float(scaled.double().std(unbiased=False)) == pytest.approx(1.0, rel=1e-3)
    assert (float(scaled.min()), float(scaled.max())) == (pytest.approx(lo, abs=1e-5), pytest.approx(hi, abs=1e-5))
    idx = trainer.buffer.stored_indices()     # SAC's rewards are the scaled and clamped ones
    torch.testing.assert_close(trainer.buffer.reward[idx], trainer.ensemble.reward(trainer.buffer.images[idx]),
                               atol=1e-5, rtol=1e-5)
    assert float(trainer.buffer.reward[idx].min()) >= lo - 1e-5 and float(trainer.buffer.reward[idx].max()) <= hi + 1e-5
    metrics = _jsonl(run / "metrics.jsonl")
    assert all(m["reward_recent_max"] <= hi + 1e-4 and m["reward_recent_mean"] <= m["reward_recent_max"] for m in metrics)
    # every evaluation after the first labelling says where the critics' TD error lies (td_profile)
    assert metrics and all(m["td_mse"] >= 0 and 0 < m["td_top_share"] <= 1 for m in metrics)
    assert all(m["td_reward_corr"] is None or -1 <= m["td_reward_corr"] <= 1 for m in metrics)
    config = json.loads((run / "config.json").read_text())
    assert (config["reward_scale"], config["reward_clip"]) == ("unit", "labelled")
    resumed = _trainer(["--resume", str(run)])
    resumed.load_checkpoint()
    assert (resumed.ensemble.scale, resumed.ensemble.clip) == (trainer.ensemble.scale, trainer.ensemble.clip)
    trainer.env.close(), trainer.eval_env.close()
    for flag, value in (("--reward-scale", "unit"), ("--reward-clip", "labelled")):
        with pytest.raises(SystemExit, match="--reward-centre anchors"):
            _trainer(TINY + [flag, value, "--run-dir", str(tmp_path / "bad")])


def test_clip_on_bounds_the_reward_to_its_frames_range_and_survives_copies_and_checkpoints():
    from reward_model import RewardEnsemble
    ens = RewardEnsemble(3, 128, seed=0, output="linear")
    rng = np.random.default_rng(2)
    ref = rng.integers(0, 256, (8, 128, 128, 3), dtype=np.uint8)
    ens.centre_on(ref)
    ens.scale_on(ref)
    unclipped = ens.reward(ref)
    # frames far outside the reference: an all-white and an all-black image, and the references themselves
    out = np.concatenate([np.full((1, 128, 128, 3), 255, np.uint8), np.zeros((1, 128, 128, 3), np.uint8), ref])
    raw = ens.reward(out)
    lo, hi = ens.clip_on(ref)
    assert (lo, hi) == (pytest.approx(float(unclipped.min()), abs=1e-6), pytest.approx(float(unclipped.max()), abs=1e-6))
    clipped = ens.reward(out)
    torch.testing.assert_close(clipped, raw.clamp(lo, hi))
    torch.testing.assert_close(ens.reward(ref), unclipped)             # the frames it was taken on are unchanged
    assert bool(((raw < lo) | (raw > hi))[:2].any())                   # the test's outliers did lie outside
    torch.testing.assert_close(ens.reward(out, centred=False), ens.member_rewards(out).mean(0))   # raw path unclipped
    copy = ens.inference_copy()
    torch.testing.assert_close(copy.reward(out), clipped)
    copy.clip = None
    copy.copy_weights_from(ens)
    assert copy.clip == (lo, hi)
    fresh = RewardEnsemble(3, 128, seed=1, output="linear")
    fresh.load_state_dict(ens.state_dict())
    assert fresh.clip == (lo, hi)
    assert ens.clip_on(ref[:0]) is None and ens.clip is None              # no frames: unbounded again


@pytest.mark.parametrize("stability", [True, False])
def test_reward_centre_keeps_the_anchor_frames_at_zero(tmp_path, stability):
    run = tmp_path / "run"
    argv = TINY + ["--total-steps", "600", "--reward-output", "linear", "--reward-centre", "anchors",
                   "--run-dir", str(run)] + (["--stability"] if stability else ["--no-stability"])
    trainer = _trainer(argv)
    trainer.train()
    updates = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "reward_update"]
    assert "centre_offset" not in updates[0]["reward_train"]                  # the first round is not trained on
    offsets = [u["reward_train"]["centre_offset"] for u in updates[1:]]
    assert len(offsets) == 4 and len(set(offsets)) == 4                       # set again after every update
    assert trainer.ensemble.offset == pytest.approx(offsets[-1], abs=1e-6)
    images = trainer.centre_images
    assert images is not None and len(images) == 32
    if stability:
        assert images is trainer.stability.anchor_images                     # the same frames as the anchors
    assert float(trainer.ensemble.reward(images).double().mean()) == pytest.approx(0.0, abs=1e-5)
    # what SAC learns from is centred too: the whole buffer was relabelled after the last update
    idx = trainer.buffer.stored_indices()
    torch.testing.assert_close(trainer.buffer.reward[idx], trainer.ensemble.reward(trainer.buffer.images[idx]),
                               atol=1e-5, rtol=1e-5)
    # a resumed run centres on the same frames
    resumed = _trainer(["--resume", str(run)])
    resumed.load_checkpoint()
    torch.testing.assert_close(resumed.centre_images.cpu(), images.cpu())
    assert resumed.ensemble.offset == trainer.ensemble.offset


def test_stability_on_growing_frames_compares_what_both_checks_scored():
    mon = components.StabilityMonitor(patience=1)
    base = torch.linspace(-1, 1, 10, dtype=torch.float64)
    assert not mon.observe(base) and mon.last["frames"] == 10
    # four new frames, the old ten unchanged: stable however the new ones score
    assert mon.observe(torch.cat([base, torch.tensor([5.0, -5.0, 3.0, 9.0], dtype=torch.float64)]))
    assert mon.last["frames"] == 10 and mon.last["delta"] == pytest.approx(0.0)
    # the next check compares all fourteen: frames 10-13 changed a lot, so it is not stable
    grown = torch.cat([base, torch.tensor([-5.0, 5.0, -3.0, -9.0], dtype=torch.float64)])
    assert not mon.observe(grown) and mon.last["frames"] == 14 and mon.last["delta"] > 0.025
    with pytest.raises(ValueError, match="shrank"):
        mon.observe(base)


def _loop_checks(tmp_path, frames_mode):
    """A tiny C5-like run with the stability check on ``frames_mode``: the trainer and its checks."""
    run = tmp_path / "run"
    trainer = _trainer(TINY + ["--total-steps", "600", "--stability", "--stability-frames", frames_mode,
                               "--run-dir", str(run)])
    trainer.train()
    return trainer, [e for e in _jsonl(run / "events.jsonl") if e["event"] == "stability" and e.get("check")]


def test_stability_frames_with_labels_through_the_loop(tmp_path):
    trainer, checks = _loop_checks(tmp_path, "anchors+labels")
    # round 1 is the first check (round 0 is not trained on): 32 anchors + 2 x 16 labelled images;
    # each later check compares the previous check's frames, 8 pairs (16 images) more each round
    assert [c["frames"] for c in checks[:3]] == [32 + 32, 32 + 32, 32 + 48]
    assert len(trainer.labelled_frames()) == 2 * 8 * trainer.rounds_done
    ia, ib, _ = trainer.labels.dataset(range(trainer.rounds_done))
    torch.testing.assert_close(trainer.labelled_frames()[1::2], ib)     # a, b of each pair side by side


class _TableReward:
    """A reward 'model' that scores a frame by its first pixel from a lookup table (the raw
    path the stability check uses), so a test sets what an update did to each frame."""

    def __init__(self, table):
        self.table = torch.as_tensor(table, dtype=torch.float64)

    def reward(self, images, batch_size=256, centred=True, ragged=False):
        return self.table[torch.as_tensor(images)[:, 0, 0, 0].long()]


def test_stability_round_frames_must_not_move_either():
    mon = components.StabilityMonitor(n_anchors=2, patience=1, scale_free=True)
    frames = torch.zeros(20, 2, 2, 3, dtype=torch.uint8)
    frames[:, 0, 0, 0] = torch.arange(20, dtype=torch.uint8)       # frame i scores table[i]
    mon.anchor_images, extra = frames[:2], frames[2:]
    table = torch.linspace(-1, 1, 20, dtype=torch.float64)
    assert mon.prime(_TableReward(table), extra[:8]) is None and mon.previous is None   # nothing to compare yet
    assert not mon.observe(_TableReward(table).reward(frames[:10]))                      # first check: 10 frames
    # the round adds frames 10-19; its update leaves frames 0-9 alone and moves the new ones a lot
    mon.prime(_TableReward(table), extra)
    assert mon.primed_from == 10 and len(mon.previous) == 20
    moved = table.clone()
    moved[16:] += 3.0
    assert not mon.observe(_TableReward(moved).reward(frames))
    assert mon.last["delta_round"] > 0.025 and mon.last["round_frames"] == 10 and mon.last["frames"] == 20
    assert mon.primed_from is None
    # without the prime (anchors+labels) the same update compares only the ten old frames: stable
    plain = components.StabilityMonitor(n_anchors=2, patience=1, scale_free=True)
    plain.observe(table[:10])
    assert plain.observe(moved) and "delta_round" not in plain.last
    # a round that leaves its own frames where the old model put them is stable under the prime too
    mon2 = components.StabilityMonitor(n_anchors=2, patience=1, scale_free=True)
    mon2.anchor_images = frames[:2]
    mon2.observe(table[:10])
    mon2.prime(_TableReward(table), extra)
    assert mon2.observe(table) and mon2.last["delta_round"] == pytest.approx(0.0)
    # the prime survives a checkpoint
    mon3 = components.StabilityMonitor(n_anchors=2, patience=1, scale_free=True)
    mon3.anchor_images = frames[:2]
    mon3.observe(table[:10])
    mon3.prime(_TableReward(table), extra)
    restored = components.StabilityMonitor(n_anchors=2, patience=1, scale_free=True)
    restored.load_state_dict(mon3.state_dict())
    assert restored.primed_from == 10 and not restored.observe(moved)


def test_stability_round_frames_through_the_loop(tmp_path):
    _, checks = _loop_checks(tmp_path, "anchors+labels+round")
    # the first check records its frames only; every later one compares all frames, the round's
    # new 16 images (8 pairs) scored before the update included, and reports their own delta
    assert "delta_round" not in checks[0] and checks[0]["frames"] == 32 + 32
    assert [c["frames"] for c in checks[1:3]] == [32 + 48, 32 + 64]
    assert all(c["round_frames"] == 16 and c["delta_round"] is not None for c in checks[1:])
    assert all(c["stable"] == (c["rho"] >= 0.99 and c["delta"] <= 0.025 and c["delta_round"] <= 0.025)
               for c in checks[1:])


def test_stability_replay_of_a_run(tmp_path):
    """analysis/stability_replay.py on a real (tiny) run: every mode checks the same models."""
    sys.path.insert(0, str(TRAIN.parent / "analysis"))
    import stability_replay
    run = tmp_path / "run"
    _trainer(TINY + ["--total-steps", "700", "--stability", "--stability-rho", "-1", "--stability-delta", "100",
                     "--stability-patience", "2", "--run-dir", str(run)]).train()
    report = stability_replay.replay(run, out=tmp_path / "replay.json", quiet=True)
    assert json.loads((tmp_path / "replay.json").read_text())["frozen"] == report["frozen"]
    rows = report["rounds"]
    assert [r["round"] for r in rows][0] == 1                                # round 0 is not trained on
    checked = [r for r in rows if "skipped" not in r]
    # thresholds that pass every check: the first check only records, the next two are stable,
    # so each mode freezes at its third check (patience 2), and the frozen modes stop checking
    for m in stability_replay.MODES:
        assert report["frozen"][m] == {"round": checked[2]["round"], "env_steps": checked[2]["env_steps"]}
        assert checked[0][m]["rho"] is None and checked[2][m]["streak"] == 2
        assert all(m not in r for r in checked[3:])
    assert checked[1]["anchors+labels+round"]["delta_round"] is not None
    assert checked[1]["anchors"]["delta_round"] is None
    assert report["run"]["freeze_step"] is not None                         # the run froze too
    assert report["run"]["anchors"] == "stability anchors"
    # --until-steps: the same replay cut after the second checked round; the rounds it keeps are
    # the full replay's, number for number (same seed, same models)
    cut = checked[1]["env_steps"]
    short = stability_replay.replay(run, out=tmp_path / "short.json", quiet=True, until_steps=cut)
    assert [r["round"] for r in short["rounds"]] == [r["round"] for r in rows if r["env_steps"] <= cut]
    assert short["rounds"] == rows[:len(short["rounds"])] and short["until_steps"] == cut
    assert all(f is None for f in short["frozen"].values())                  # cut before the freeze
    assert stability_replay.main([str(run), "--until-steps", "0"]) == 2
    assert stability_replay.main([str(run), "--device", "nonsense"]) == 2
    if not torch.cuda.is_available():
        assert stability_replay.main([str(run), "--device", "cuda"]) == 2
    # a run without the check that centred its reward replays on its centring frames
    centred = tmp_path / "centred"
    _trainer(TINY + ["--total-steps", "700", "--no-stability", "--reward-centre", "anchors",
                     "--run-dir", str(centred)]).train()
    state = torch.load(centred / "checkpoint.pt", map_location="cpu", weights_only=False)
    rep2 = stability_replay.replay(centred, out=tmp_path / "replay2.json", quiet=True)
    assert rep2["run"]["anchors"].startswith("centring frames") and rep2["run"]["freeze_step"] is None
    labelled = sorted({rec["round"] for rec in _jsonl(centred / "labels.jsonl")})
    assert [r["round"] for r in rep2["rounds"]] == labelled[1:] and len(labelled) > len(rows)   # never froze
    assert len(state["centre_images"]) == len(stability_replay.load(centred)[1])
    # errors a user meets: a run with neither anchors nor centring frames, a missing directory
    plain = tmp_path / "plain"
    _trainer(TINY + ["--total-steps", "300", "--no-stability", "--run-dir", str(plain)]).train()
    assert stability_replay.main([str(plain)]) == 2
    assert stability_replay.main([str(tmp_path / "nothing")]) == 2


def test_member_spread_is_centred_per_member():
    """The members' disagreement (the audit's ``disagreement`` section): each member less its own
    mean on the centre frames, so that their free Bradley-Terry constants are not read as spread."""
    from reward_model import RewardEnsemble
    ens = RewardEnsemble(device="cpu", seed=0, output="linear")
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 255, (6, 128, 128, 3), dtype=np.uint8)
    other = rng.integers(0, 255, (5, 128, 128, 3), dtype=np.uint8)
    with torch.no_grad():                         # members that differ by large constants
        ens.net.head_b.add_(torch.tensor([5.0, -7.0, 2.0]))
    m_ref = ens.member_rewards(ref).double()
    ens.centre_on(ref)
    assert torch.allclose(ens.member_offsets.double(), m_ref.mean(1), atol=1e-5)
    assert ens.offset == pytest.approx(float(m_ref.mean()), abs=1e-5)
    m = ens.member_rewards(other).double()
    want = (m - m_ref.mean(1, keepdim=True)).std(0, unbiased=False)
    assert torch.allclose(ens.spread(ens.member_rewards(other)).double(), want, atol=1e-5)
    assert float(m.std(0, unbiased=False).mean()) > float(want.mean())   # the constants are not disagreement
    # the scorer's copy and a checkpoint carry the member offsets
    assert torch.equal(ens.inference_copy().member_offsets, ens.member_offsets)
    again = RewardEnsemble(device="cpu", seed=1, output="linear")
    again.load_state_dict(ens.state_dict())
    assert torch.allclose(again.spread(again.member_rewards(other)), ens.spread(ens.member_rewards(other)), atol=1e-5)


def test_pair_scope_episode_through_the_loop(tmp_path):
    """With random placements, --pair-scope episode asks only about two frames of one episode:
    both sides of every labelled pair show the same object placement (the goal in the stored
    observations, which is fixed within an episode and drawn anew at each reset)."""
    def goals(run):
        trainer = _trainer(TINY + ["--total-steps", "600", "--randomize-objects", "--run-dir", str(run)] + extra)
        trainer.train()
        buf = trainer.buffer
        out = []
        for r in range(trainer.rounds_done):
            pairs = trainer.labels.load_round(r)
            goal = lambda slots: buf.next_obs[torch.as_tensor(slots)][:, -11:-8].numpy()   # noqa: E731
            out.append((goal(pairs["slots"]), goal(pairs["slots_b"]),
                        buf.episode[torch.as_tensor(pairs["slots"])].numpy(),
                        buf.episode[torch.as_tensor(pairs["slots_b"])].numpy()))
        trainer.env.close(), trainer.eval_env.close()
        return out
    extra = ["--pair-scope", "episode"]
    rounds = goals(tmp_path / "episode")
    assert len(rounds) >= 3
    for ga, gb, ea, eb in rounds:
        assert np.all(ea >= 0) and np.all(ea == eb)
        np.testing.assert_allclose(ga, gb)                 # one placement on both sides
    pools = [e for e in _jsonl(tmp_path / "episode" / "events.jsonl") if e["event"] == "pool"]
    assert pools and all(p["pair_scope"] == "episode" and p["cross_episode_pairs"] == 0 for p in pools)
    assert json.loads((tmp_path / "episode" / "config.json").read_text())["pair_scope"] == "episode"
    extra = []                                              # the paper's scope: placements differ
    rounds = goals(tmp_path / "any")
    assert any(not np.allclose(ga, gb) for ga, gb, _, _ in rounds)
    assert all(np.all(ea == -1) for _, _, ea, _ in rounds)  # keys are stored only where they are read


def test_reward_label_noise_flag_reaches_the_loss_and_the_config(tmp_path):
    """--reward-label-noise (beyond the paper, off by default) is the ensemble's loss setting through
    the loop, recorded in config.json; a rate of 0.5 or more is refused."""
    assert rapid.parse_args(["--config", "C5"]).reward_label_noise == 0.0
    for bad in ("0.5", "-0.1", "x"):
        with pytest.raises(SystemExit):
            rapid.parse_args(["--config", "C5", "--reward-label-noise", bad])
    run = tmp_path / "run"
    t = _trainer(TINY + ["--total-steps", "300", "--oracle-mistake", "0.3", "--reward-label-noise", "0.3",
                         "--run-dir", str(run)])
    assert t.ensemble.label_noise == 0.3
    t.train()
    assert json.loads((run / "config.json").read_text())["reward_label_noise"] == 0.3
    trained = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "reward_update" and e["reward_train"].get("pairs")]
    assert trained and all(np.isfinite(e["reward_train"]["loss"]) for e in trained)


def test_reward_pessimism_reaches_the_reward_sac_is_given(tmp_path):
    """--reward-pessimism K (beyond the paper, off by default): the ensemble's setting through the
    loop, recorded in config.json and named by the analysis as a variant; the buffer's rewards after
    a round are the ensemble's pessimistic reward of their images; refused without the anchors'
    centring, for the privileged reward, and below 0."""
    assert rapid.parse_args(["--config", "C5"]).reward_pessimism == 0.0
    for bad in (["--reward-pessimism", "-1"], ["--reward-pessimism", "nan"],
                ["--reward-pessimism", "1", "--reward-centre", "none"],
                ["--reward-pessimism", "1", "--reward", "privileged"]):
        with pytest.raises(SystemExit):
            rapid.parse_args(["--config", "C5", *bad])
    run = tmp_path / "run"
    t = _trainer(TINY + ["--config", "C5", "--num-envs", "2", "--total-steps", "500", "--reward-pessimism", "1.5",
                         "--no-stability", "--run-dir", str(run)])           # no freeze: the images stay
    assert t.ensemble.pessimism == 1.5 and t.scorer.pessimism == 1.5
    t.train()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["reward_pessimism"] == 1.5 and cfg["reward_centre"] == "anchors"
    n = t.buffer.size
    with torch.no_grad():
        m = t.ensemble.member_rewards(t.buffer.images[:n])
        want = t.ensemble._centred(m.mean(0) - 1.5 * t.ensemble.spread(m))
    assert t.ensemble.rounds_trained >= 2 and float(t.ensemble.spread(m).mean()) > 0
    torch.testing.assert_close(t.buffer.reward[:n], want, rtol=1e-4, atol=1e-5)
    t.env.close(), t.eval_env.close()
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "analysis"))
    import rundata
    (loaded,) = rundata.load_runs([tmp_path])
    assert "pessimism 1.5" in (loaded.variant or "")


def test_oracle_abstain_reaches_the_labels_a_run_trains_on(tmp_path):
    """--oracle-abstain (beyond the paper): with every one of the stand-in's mistakes answered -1,
    the answered labels of a real run are the noiseless rule's (each names the side of higher
    progress, none flipped), the -1s it drew are counted in summary.json, config.json records the
    share, and the analysis names the labeller apart from the stand-in's."""
    run = tmp_path / "run"
    t = _trainer(TINY + ["--config", "C5", "--num-envs", "2", "--total-steps", "500", "--no-stability",
                         "--oracle-like", "gemma-3-12b", "--oracle-rule", "progress", "--oracle-abstain", "1",
                         "--run-dir", str(run)])
    assert t.labeler.abstain == 1.0 and t.labeler.mistake == pytest.approx(0.349)
    t.train()
    t.env.close(), t.eval_env.close()
    assert json.loads((run / "config.json").read_text())["oracle_abstain"] == 1.0
    recs = [json.loads(line) for line in (run / "labels.jsonl").read_text().splitlines()]
    answered = [r for r in recs if r["label"] in (0, 1) and r["progress_a"] != r["progress_b"]]
    assert len(answered) >= 10
    assert all(r["label"] == int(r["progress_b"] > r["progress_a"]) for r in answered)   # none flipped
    stats = json.loads((run / "summary.json").read_text())["labeler_stats"]
    assert stats["flipped"] == 0 and stats["abstained"] > 0 and stats["abstain"] == 1.0
    assert sum(r["label"] == -1 for r in recs) >= stats["abstained"]
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "analysis"))
    import rundata
    (loaded,) = rundata.load_runs([tmp_path])
    assert loaded.labeller == "oracle-like gemma-3-12b (1 of mistakes -1)" and loaded.label_flip_rate == 0.0


@pytest.mark.parametrize("flags, eps", [
    (["--oracle-like", "gemma-3-12b"], 0.349),
    (["--oracle-like", "gemma-3-12b", "--prompt", "two"], 0.291),
    (["--oracle-mistake", "0.2"], 0.2),
    # half of the preset's mistakes answered -1: 0.1745 of the answers flipped, of 0.8255 answered
    (["--oracle-like", "gemma-3-12b", "--oracle-abstain", "0.5"], 0.1745 / 0.8255),
    ([], 0.0),                                                           # the noiseless oracle: the paper's loss
    (["--labeler", "vlm", "--vlm-model", "google/gemma-3-12b-it"], 0.349),   # 1 - the published 65.1 %
    (["--labeler", "vlm", "--vlm-model", "openai/gpt-4.1-mini", "--prompt", "two"], 0.28),
])
def test_reward_label_noise_auto_is_the_labellers_rate(flags, eps):
    args = rapid.parse_args(["--config", "C5", "--reward-label-noise", "auto", *flags])
    assert args.reward_label_noise == pytest.approx(eps, abs=1e-6)


def test_reward_label_noise_auto_refuses_a_vlm_without_a_published_accuracy(capsys):
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C5", "--reward-label-noise", "auto", "--labeler", "vlm",
                          "--vlm-model", "someone/unmeasured-vl"])
    err = capsys.readouterr().err
    assert "no published accuracy" in err and "vlm_benchmark.py run" in err
