"""Tests of the RAPID components of train/rapid.py: the update budget, the stability monitor,
farthest-point sampling and the representative pool, the presets, and one tiny CPU run per
preset (oracle labeller) that shows each component acting in the run directory."""

import json
import pathlib
import sys

import numpy as np
import pytest
import torch

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
torch.set_num_threads(1)
import common  # noqa: E402
import components  # noqa: E402
import rapid  # noqa: E402
import rapid_config  # noqa: E402
from replay import ReplayBuffer  # noqa: E402
from sac import UpdatesPerTransition  # noqa: E402


def _jsonl(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------------------------
# component 1: the update budget
# --------------------------------------------------------------------------------------------
def test_budget_with_the_papers_numbers():
    """50 envs, 10k seed steps, alpha 0.5, u_max 50: 50 updates (1 credit kept), then 26, then 25."""
    budget = components.UpdateBudget(alpha=0.5, u_max=50)
    assert budget.counts_seed_transitions
    assert budget.updates_for(10_000 + 50) == 50 and budget.credit == pytest.approx(1.0)
    assert budget.updates_for(50) == 26 and budget.credit == pytest.approx(0.0)
    assert [budget.updates_for(50) for _ in range(5)] == [25] * 5
    assert budget.credit == pytest.approx(0.0)


def test_budget_caps_and_carries_at_most_one_credit():
    budget = components.UpdateBudget(alpha=0.5, u_max=50)
    for dn in (10_000, 500, 101, 1_000_000):
        assert budget.updates_for(dn) == 50 and budget.credit == pytest.approx(1.0)
    # one env, alpha 0.5: the fractional credit accumulates, an update every other step
    one = components.UpdateBudget(alpha=0.5, u_max=50)
    assert [one.updates_for(1) for _ in range(6)] == [0, 1, 0, 1, 0, 1]
    # alpha 0.3 with 7 new transitions per iteration: 2.1 -> 2 (0.1 kept) ... credit stays < 1
    frac = components.UpdateBudget(alpha=0.3, u_max=50)
    got = [frac.updates_for(7) for _ in range(10)]
    assert sum(got) == 21 and set(got) <= {2, 3} and 0 <= frac.credit < 1
    state = frac.state_dict()
    again = components.UpdateBudget(alpha=0.3, u_max=50)
    again.load_state_dict(state)
    assert again.updates_for(7) == frac.updates_for(7)
    with pytest.raises(ValueError):
        components.UpdateBudget(alpha=0.5, u_max=0)


def test_make_schedule_picks_budget_only_with_a_cap():
    args = rapid.parse_args(["--updates-per-step", "0.5", "--update-cap", "50"])
    assert isinstance(components.make_schedule(args), components.UpdateBudget)
    args = rapid.parse_args([])
    sched = components.make_schedule(args)
    assert isinstance(sched, UpdatesPerTransition) and not getattr(sched, "counts_seed_transitions", False)


# --------------------------------------------------------------------------------------------
# component 3: the stability monitor
# --------------------------------------------------------------------------------------------
def _stable_sequence(n, seed=0, noise=1e-4):
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 0.3, 512)
    return [torch.tensor(base + rng.normal(0, noise, 512)) for _ in range(n)]


@pytest.mark.parametrize("patience", [1, 2, 3])
def test_monitor_freezes_after_exactly_patience_stable_checks(patience):
    mon = components.StabilityMonitor(512, 0.99, 0.025, patience)
    seq = _stable_sequence(patience + 3)
    out = [mon.observe(p) for p in seq]
    # check 1 only records; checks 2 .. patience+1 are stable; the freeze comes at check patience+1
    assert out.index(True) == patience
    assert not any(out[:patience])
    assert mon.last["stable"] and mon.last["rho"] > 0.99 and mon.last["delta"] < 0.025


def test_monitor_a_single_unstable_check_resets_the_count():
    mon = components.StabilityMonitor(512, 0.99, 0.025, 2)
    a, b, c, d, e = _stable_sequence(5)
    shifted = b + 0.2                              # rho 1 but delta 0.2 > 0.025: unstable
    assert not mon.observe(a)
    assert not mon.observe(b) and mon.streak == 1
    assert not mon.observe(shifted) and mon.streak == 0 and not mon.last["stable"]
    assert not mon.observe(shifted + 1e-5 * c) and mon.streak == 1
    assert mon.observe(shifted + 1e-5 * d) and mon.streak == 2


def test_monitor_never_freezes_on_anticorrelation_or_constants():
    x = torch.tensor(np.random.default_rng(1).normal(0, 1e-3, 512))   # tiny values: delta always small
    mon = components.StabilityMonitor(512, 0.99, 0.025, 2)
    for i in range(20):
        assert not mon.observe(x if i % 2 == 0 else -x)
    assert mon.last["rho"] == pytest.approx(-1.0) and mon.last["delta"] < 0.025
    flat = components.StabilityMonitor(512, 0.99, 0.025, 1)
    for _ in range(5):
        assert not flat.observe(torch.zeros(512))   # constant: no correlation (NaN), never stable
    assert flat.last["rho"] is None
    assert np.isnan(float(common.pearson(torch.ones(4), torch.arange(4.0))))
    assert float(common.pearson(torch.arange(5.0), 2 * torch.arange(5.0) + 1)) == pytest.approx(1.0)
    assert float(common.pearson(torch.arange(5.0), -torch.arange(5.0))) == pytest.approx(-1.0)
    assert np.isnan(float(common.pearson(torch.full((6,), 0.3), torch.arange(6.0))))   # constant float32 side


def _buffer(n, capacity, shape=(4, 4, 3)):
    buf = ReplayBuffer(capacity, 2, 1, image_shape=shape, check=False)
    for i in range(n):   # image value = insertion number (mod 256), so anchors can be identified
        buf.add(np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 2)), np.zeros(1, bool),
                images=np.full((1, *shape), i % 256, np.uint8))
    return buf


def test_monitor_anchors_spread_evenly_and_stay_fixed():
    buf = _buffer(150, capacity=100)                # wrapped: holds insertions 50..149
    mon = components.StabilityMonitor(n_anchors=5)
    mon.set_anchors(buf)
    values = mon.anchor_images[:, 0, 0, 0].tolist()
    assert values == [50, 75, 100, 124, 149]        # oldest .. newest, evenly spaced
    for i in range(150, 250):                       # the ring buffer overwrites every slot
        buf.add(np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 2)), np.zeros(1, bool),
                images=np.full((1, 4, 4, 3), 0, np.uint8))
    assert mon.anchor_images[:, 0, 0, 0].tolist() == values

    class FakeEnsemble:   # reward = mean pixel value: a function of the image only
        def reward(self, images, centred=True, ragged=False):
            return torch.as_tensor(images).float().mean(dim=(1, 2, 3)) / 255.0
    fixed = components.StabilityMonitor(n_anchors=5, patience=1)
    small = _buffer(3, capacity=10)
    assert not fixed.update(FakeEnsemble(), small)          # first check: records only
    assert len(fixed.anchor_images) == 3                    # fewer stored than asked: all of them
    assert fixed.update(FakeEnsemble(), small)              # same model again: rho 1, delta 0
    state = fixed.state_dict()
    restored = components.StabilityMonitor(n_anchors=5, patience=1)
    restored.load_state_dict(state)
    assert torch.equal(restored.anchor_images, fixed.anchor_images) and restored.streak == 1


def test_drop_replay_images_keeps_the_buffer_working(tmp_path):
    buf = _buffer(10, capacity=20)
    assert components.drop_replay_images(buf) == 20 * 4 * 4 * 3   # the whole preallocated image store
    buf.add(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 2)), np.zeros(2, bool),
            images=np.zeros((2, 4, 4, 3), np.uint8))     # images ignored from now on
    assert len(buf) == 12 and buf.sample(4)["obs"].shape == (4, 2)
    buf.save(tmp_path / "r.npz")
    with np.load(tmp_path / "r.npz") as z:
        assert "images" not in z.files
    assert components.drop_replay_images(buf) == 0


# --------------------------------------------------------------------------------------------
# component 4: farthest-point sampling and the representative pool
# --------------------------------------------------------------------------------------------
def _naive_fps(points, k):
    chosen = [len(points) // 2]
    while len(chosen) < min(k, len(points)):
        best, best_d = None, -1.0
        for i in range(len(points)):
            if i in chosen:
                continue
            d = min(float(np.linalg.norm(points[i] - points[j])) for j in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return chosen


def test_fps_starts_at_the_middle_and_picks_the_extremes():
    line = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 20.0]).unsqueeze(1)
    assert components.farthest_point_sample(line, 3).tolist() == [5, 10, 0]
    # a square's four corners among interior points: the four picks after the start are the corners
    rng = np.random.default_rng(0)
    inner = rng.uniform(0.3, 0.7, (40, 2))
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1.0]])
    pts = np.concatenate([corners, inner])        # the middle candidate (22) is an interior point
    got = components.farthest_point_sample(torch.tensor(pts), 5).tolist()
    assert got[0] == len(pts) // 2 and set(got[1:]) == {0, 1, 2, 3}


def test_fps_matches_a_naive_reference_and_has_no_duplicates():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(60, 8))
    assert components.farthest_point_sample(torch.tensor(pts), 12).tolist() == _naive_fps(pts, 12)
    same = torch.ones(10, 4)                      # all distances 0: still 10 distinct rows
    got = components.farthest_point_sample(same, 10).tolist()
    assert sorted(got) == list(range(10)) and got[0] == 5
    dup = torch.tensor([[0.0], [0.0], [1.0], [1.0]])
    assert len(set(components.farthest_point_sample(dup, 4).tolist())) == 4


def test_fps_k_larger_than_m_and_empty():
    pts = torch.randn(7, 3)
    got = components.farthest_point_sample(pts, 50)
    assert got.dtype == torch.long and sorted(got.tolist()) == list(range(7))
    assert components.farthest_point_sample(pts, 0).numel() == 0
    assert components.farthest_point_sample(torch.zeros(0, 3), 5).numel() == 0


def test_pixel_features_grayscale_thumbnail_unit_norm():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (6, 128, 128, 3), dtype=np.uint8)
    for res in (16, 32, 64):
        f = components.pixel_features(images, res)
        assert f.shape == (6, res * res) and f.dtype == torch.float32
        assert torch.allclose(f.norm(dim=1), torch.ones(6), atol=1e-5)
    # colour only matters through its luminance: two images of equal gray level match
    gray = np.full((1, 128, 128, 3), 100, np.uint8)
    half = np.concatenate([gray, gray], 0)
    half[1, :64] = 200                           # a brighter top half
    f = components.pixel_features(half, 16)
    assert not torch.allclose(f[0], f[1])
    assert torch.allclose(components.pixel_features(np.full((1, 8, 8, 3), 50, np.uint8), 4),
                          components.pixel_features(np.full((1, 8, 8, 3), 200, np.uint8), 4))   # scale-free


def _cluster_buffer():
    """A buffer of 200 images in 4 clusters of a distinct pattern each (slots 0..199)."""
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(400, 2, 1, image_shape=(32, 32, 3), check=False)
    for i in range(200):
        img = np.zeros((32, 32, 3), np.uint8)
        c = i % 4
        img[(c // 2) * 16:(c // 2) * 16 + 16, (c % 2) * 16:(c % 2) * 16 + 16] = 255
        img = np.clip(img.astype(int) + rng.integers(0, 5, img.shape), 0, 255).astype(np.uint8)
        buf.add(np.zeros((1, 2)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 2)), np.zeros(1, bool), images=img[None])
    return buf


def test_representative_pool_covers_every_cluster():
    buf = _cluster_buffer()
    pool = components.RepresentativePool(candidates=120, pool_size=4, features="pixels", res=8, batch=50)
    pool.build(buf)
    slots = pool.candidates.tolist()
    assert len(set(slots)) == 4 and all(80 <= s < 200 for s in slots)   # the 120 most recent only
    assert {s % 4 for s in slots} == {0, 1, 2, 3}                       # one image of each cluster
    assert pool.info["method"] == "farthest_point" and pool.info["candidates"] == 120
    assert pool.info["slots"] == slots
    a, b = pool.sample_pairs(40, np.random.default_rng(0))
    assert len(a) == 40 and np.all(a != b) and set(a) | set(b) <= set(slots)

    class FakeEncoder:   # 'features' as the reward ensemble exposes them
        def features(self, images):
            return torch.as_tensor(images).float().flatten(1)
    enc = components.RepresentativePool(candidates=120, pool_size=4, features="encoder")
    enc.build(buf, FakeEncoder())
    assert {s % 4 for s in enc.candidates.tolist()} == {0, 1, 2, 3} and enc.info["features"] == "encoder"


def test_make_pool_follows_the_sampling_flag():
    args = rapid.build_parser().parse_args(["--config", "C5", "--candidates", "300"])
    rapid_config.apply_preset(args, {"candidates"})
    pool = components.make_pool(args)
    assert isinstance(pool, components.RepresentativePool) and (pool.n_candidates, pool.size) == (300, 50)
    args = rapid.build_parser().parse_args(["--config", "C3", "--query-pool", "123"])
    rapid_config.apply_preset(args, {"query_pool"})
    pool = components.make_pool(args)
    assert type(pool) is components.FifoPool and pool.size == 123


# --------------------------------------------------------------------------------------------
# presets
# --------------------------------------------------------------------------------------------
EXPECTED = {  # config: (num_envs, prompt, update_cap, updates_per_step, stability, sampling)
    "C1": (1, "two", 0, 1.0, False, "fifo"),
    "C2": (1, "one", 0, 1.0, False, "fifo"),
    "C3": (50, "one", 50, 0.5, False, "fifo"),
    "C4": (50, "one", 50, 0.5, True, "fifo"),
    "C5": (50, "one", 50, 0.5, True, "representative"),
    "C3-two": (50, "two", 50, 0.5, False, "fifo"),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_preset_resolves_to_the_papers_row(name):
    a = rapid.parse_args(["--config", name])
    assert a.config == name and a.preset_overrides == []
    assert (a.num_envs, a.prompt, a.update_cap, a.updates_per_step, a.stability, a.sampling) == EXPECTED[name]
    # every row in the scene and with the head that learned (results/learning/README.md)
    assert (a.randomize_objects, a.home_noise, a.hide_robot, a.home_pose, a.reward_output, a.reward_centre,
            a.reward_scale) == (False, 0.1, True, "near", "linear", "anchors", "unit")
    assert (a.gripper_marker, a.critic_norm, a.reward_clip) == (True, "layer", "labelled")
    if a.stability:
        assert (a.anchors, a.stability_rho, a.stability_delta, a.stability_patience, a.stability_frames) == \
            (512, 0.99, 0.025, 2, "anchors+labels")
    else:
        assert a.stability_frames == "anchors"   # no check to widen
    if a.sampling == "representative":
        assert (a.candidates, a.pool_size, a.sample_features, a.feature_res) == (5000, 50, "pixels", 16)


def test_hide_arm_replaces_the_presets_robot_free_camera():
    a = rapid.parse_args(["--config", "C5", "--hide-arm"])
    assert a.hide_arm and not a.hide_robot and "hide_robot" in a.preset_overrides
    a = rapid.parse_args(["--config", "C5", "--no-hide-robot"])
    assert not a.hide_robot and a.preset_overrides == ["hide_robot"]


def _help(argv) -> str:
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        rapid.build_parser().parse_args(argv)
    return out.getvalue()


def _help_entries(text: str) -> dict[str, str]:
    """flag -> its help text, from argparse's help output."""
    entries, flag = {}, None
    for line in text.split("options:", 1)[1].splitlines():
        if line.startswith("  -"):
            head, _, rest = line.strip().partition("  ")
            flag = head.split()[0].rstrip(",")
            entries[flag] = rest.strip()
        elif line.startswith("    ") and flag is not None:
            entries[flag] = (entries[flag] + " " + line.strip()).strip()
        else:
            flag = None
    return entries


def test_help_lists_the_common_flags_in_groups_and_help_all_every_flag():
    shown, every = _help_entries(_help(["--help"])), _help_entries(_help(["--help-all"]))
    print(f"rapid.py --help: {len(shown)} flags; --help-all: {len(every)}")
    assert len(shown) < 60
    assert all(text for text in shown.values()), [f for f, t in shown.items() if not t]   # each has its help
    parser = rapid.build_parser()
    options = {s for a in parser._actions for s in a.option_strings if s.startswith("--") and not s.startswith("--no-")}
    assert set(every) - {"-h"} == options - {"--help", "--debug-kill-after-round"}
    hidden = set(every) - set(shown)
    assert {"--discount", "--vlm-timeout", "--oracle-mistake", "--stability-rho"} <= hidden
    assert len(hidden) == len(rapid_config.ADVANCED)
    assert {"--config", "--env", "--labeler", "--fast-schedule", "--reward-clip", "--help-all"} <= set(shown)
    # a hidden flag still works
    args = rapid.parse_args(["--config", "C5", "--discount", "0.9", "--stability-rho", "0.5"])
    assert (args.discount, args.stability_rho) == (0.9, 0.5)
    with pytest.raises(ValueError, match="no such flags"):
        import common
        common.hide_advanced(rapid.build_parser(), {"not_a_flag"}, "x")


def test_explicit_flags_override_a_preset_and_names_without_one():
    a = rapid.parse_args(["--config", "C5", "--feature-res", "32", "--num-envs", "50"])
    assert a.feature_res == 32 and a.config == "C5" and a.preset_overrides == ["feature_res"]
    a = rapid.parse_args(["--config", "C1", "--prompt", "one"])
    assert a.prompt == "one" and a.num_envs == 1 and a.preset_overrides == ["prompt"]
    assert rapid.parse_args([]).config == "baseline"
    assert rapid.parse_args(["--num-envs", "8"]).config == "baseline"
    assert rapid.parse_args(["--stability"]).config == "custom"
    assert rapid.parse_args(["--update-cap", "50"]).config == "custom"
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C9"])


# --------------------------------------------------------------------------------------------
# a tiny CPU run per preset: the components act in the run directory
# --------------------------------------------------------------------------------------------
pytest.importorskip("franka_pref_envs")

TINY = ["--env", "FrankaOpenDrawer-v0", "--pairs-per-round", "6", "--eval-episodes", "2", "--eval-envs", "2",
        "--batch-size", "16", "--first-updates", "2", "--replay-capacity", "1500", "--reward-epochs", "1",
        "--reward-batch", "16", "--anchors", "64", "--candidates", "300",
        "--pool-size", "10", "--device", "cpu", "--no-progress-bar", "--no-tensorboard", "--labeler", "oracle"]
PARALLEL = ["--seed-steps", "250", "--query-every", "150", "--total-steps", "700", "--eval-every", "10000"]
SINGLE = ["--seed-steps", "60", "--query-every", "40", "--total-steps", "140", "--eval-every", "10000"]


@pytest.mark.parametrize("name", list(EXPECTED))
def test_tiny_run_per_preset(name, tmp_path):
    run = tmp_path / name
    extra = SINGLE if EXPECTED[name][0] == 1 else PARALLEL
    if name == "C4":   # permissive thresholds: every check after the first is stable; the robot drawn
        # (in so short a run the presets' robot-free frames hardly differ: a reward constant on
        # the anchors has no rank correlation, and a round without a valid label is not stable)
        extra = extra + ["--stability-rho", "-1", "--stability-delta", "100", "--no-hide-robot"]
    s = rapid.main(TINY + extra + ["--config", name, "--run-dir", str(run)])
    num_envs, prompt, cap, alpha, stability, sampling = EXPECTED[name]

    config = json.loads((run / "config.json").read_text())
    for key in ("config", "env", "seed", "num_envs", "prompt", "stability", "sampling", "sample_features",
                "feature_res", "updates_per_step", "update_cap"):
        assert key in config, key
    assert (config["config"], config["num_envs"], config["prompt"], config["update_cap"], config["stability"],
            config["sampling"]) == (name, num_envs, prompt, cap, stability, sampling)
    for key in ("final_success", "wall_s", "labeler_calls", "labels", "freeze_step", "env_steps", "env",
                "config", "seed", "complete"):
        assert key in s, key
    assert s["complete"] and s["config"] == name
    events = _jsonl(run / "events.jsonl")
    kinds = [e["event"] for e in events]
    sched = [e for e in events if e["event"] == "sac_updates"]
    rounds = [e for e in events if e["event"] == "label_round"]
    pools = [e for e in events if e["event"] == "pool"]
    assert len(pools) == len(rounds) and all(p["sampling"] == sampling for p in pools)

    # component 1: the budget (seed transitions counted, capped, 1 credit kept) or 1 update per step
    if cap:
        assert [(e["transitions"], e["updates"], e["credit"]) for e in sched[:3]] == \
            [(300, 50, 1.0), (50, 26, 0.0), (50, 25, 0.0)]
        assert all(e["schedule"] == "UpdateBudget" for e in sched)
    else:
        assert [(e["transitions"], e["updates"]) for e in sched] == [(1, 1)] * len(sched)
        assert sched[0]["schedule"] == "UpdatesPerTransition"

    # component 3: stability checks after every reward update; C4 freezes at the third
    checks = [e for e in events if e["event"] == "stability"]
    if not stability:
        assert not checks and "freeze" not in kinds and s["freeze_step"] is None
    if name == "C4":
        # the first round is not trained on (as the paper's code), so it is no check
        assert checks[0]["skipped"].startswith("not trained") and checks[0]["check"] is None
        assert [c["streak"] for c in checks] == [0, 0, 1, 2]
        freeze = events[kinds.index("freeze")]
        assert freeze["env_steps"] == 700 == s["freeze_step"] and freeze["image_bytes_freed"] > 0
        assert [r["env_steps"] for r in rounds] == [250, 400, 550, 700]
        assert s["labels"] == 24 and s["labeler_calls"] == 24
        metrics = _jsonl(run / "metrics.jsonl")
        assert metrics[-1]["frozen"] is True
        with np.load(run / "replay.npz") as z:
            assert "images" not in z.files and len(z["obs"]) == 700
        # resuming a frozen run: stays frozen, buffer without images, no more queries
        s2 = rapid.main(["--resume", str(run), "--total-steps", "850"])
        assert s2["complete"] and s2["env_steps"] == 850 and s2["freeze_step"] == 700 and s2["labeler_calls"] == 24
        assert [e["event"] for e in _jsonl(run / "events.jsonl")].count("label_round") == 4

    # component 4: every round's pairs come from a pool of 10 chosen by farthest-point sampling
    if sampling == "representative":
        for p, r in zip(pools, range(len(rounds))):
            assert p["method"] == "farthest_point" and p["pool"] == 10 and p["candidates"] == min(300, p["env_steps"])
            with np.load(run / "labels" / f"round_{r:04d}.npz") as z:
                used = set(z["slots"].tolist()) | set(z["slots_b"].tolist())
            assert used <= set(p["slots"])


def test_label_store_dataset_grows_on_the_device(tmp_path):
    """dataset(range(k)) holds every answered pair of rounds 0..k-1, in round and pair order,
    appended round by round (one copy per round) and rebuilt for a range that is no extension."""
    store = components.LabelStore(common.RunDir(tmp_path / "run"))
    rng = np.random.default_rng(0)
    expect_a, expect_y = [], []
    for r in range(5):
        n = 30 + 10 * r                                    # crosses the first capacity (256)
        ids = (np.arange(n) + 100 * r) % 256
        img = np.broadcast_to(ids.astype(np.uint8)[:, None, None, None], (n, 128, 128, 3)).copy()
        pairs = {"images_a": img, "images_b": 255 - img, "progress_a": np.zeros(n), "progress_b": np.zeros(n),
                 "success_a": np.zeros(n, bool), "success_b": np.zeros(n, bool)}
        store.save_round(r, pairs)
        labels = rng.integers(-1, 2, n)
        answered = np.arange(0, n, 2) if r == 2 else np.arange(n)   # round 2: half its pairs answered
        store.append_answers(r, pairs, labels, answered, 0)
        expect_a.append(ids[answered]); expect_y.append(labels[answered])
        a, b, y = store.dataset(range(r + 1))
        assert torch.is_tensor(a) and a.dtype == torch.uint8 and a.shape[1:] == (128, 128, 3)
        assert a[:, 0, 0, 0].tolist() == np.concatenate(expect_a).tolist()
        assert (b[:, 0, 0, 0] == 255 - a[:, 0, 0, 0]).all() and y.tolist() == np.concatenate(expect_y).tolist()
    a, b, y = store.dataset(range(1, 3))                     # not a prefix extension: rebuilt
    assert a[:, 0, 0, 0].tolist() == np.concatenate(expect_a[1:3]).tolist()
    assert len(store.dataset(range(0))[0]) == 0


def _episode_buffer(keys):
    """A buffer of len(keys) tiny images, entry i stored with episode key keys[i]."""
    buf = ReplayBuffer(64, 2, 1, image_shape=(8, 8, 3), check=False)
    n = len(keys)
    img = np.arange(n, dtype=np.uint8)[:, None, None, None] * np.ones((1, 8, 8, 3), np.uint8)
    buf.add(np.zeros((n, 2)), np.zeros((n, 1)), np.zeros(n), np.zeros((n, 2)), np.zeros(n, bool), images=img,
            episode=np.asarray(keys))
    return buf


@pytest.mark.parametrize("kind", ["fifo", "representative"])
def test_pair_scope_episode_pairs_frames_of_one_episode(kind):
    keys = [7] * 10 + [8] * 10 + [9] + [-1] * 3       # episode 9 has one frame, -1: unknown
    buf = _episode_buffer(keys)
    pool = (components.FifoPool(len(keys), scope="episode") if kind == "fifo" else
            components.RepresentativePool(candidates=len(keys), pool_size=len(keys), res=4, scope="episode"))
    pool.build(buf)
    a, b = pool.sample_pairs(200, np.random.default_rng(0))
    ka, kb = np.asarray(keys)[a], np.asarray(keys)[b]
    mates = np.isin(ka, [7, 8])
    assert np.all(a != b)
    assert np.all(ka[mates] == kb[mates])                        # both sides of one episode
    assert len(set(b[ka == 7])) > 5                              # drawn across the episode, not one frame
    assert pool.info["cross_episode_pairs"] == int((~mates).sum()) > 0   # the lone frame and the unknowns
    # the paper's scope on the same buffer pairs across episodes
    any_pool = components.FifoPool(len(keys))
    any_pool.build(buf)
    a, b = any_pool.sample_pairs(200, np.random.default_rng(0))
    assert np.any(np.asarray(keys)[a] != np.asarray(keys)[b]) and "cross_episode_pairs" not in any_pool.info
    with pytest.raises(ValueError, match="pair-scope"):
        components.FifoPool(10, scope="env")


def test_make_pool_passes_the_pair_scope():
    args = rapid.build_parser().parse_args(["--config", "C5", "--pair-scope", "episode"])
    rapid_config.apply_preset(args, set())
    assert components.make_pool(args).scope == "episode"
    args = rapid.build_parser().parse_args(["--config", "C3"])
    rapid_config.apply_preset(args, set())
    assert components.make_pool(args).scope == "any"
