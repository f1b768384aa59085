"""train/rapid.py on the warp backend, on warp's CPU device (CI has no GPU): the loop's device
path end to end, where observations, actions, frames, rewards and the replay buffer are torch
tensors from the env, transitions are chosen by the host-side episode clock (checked against
the env's flags at every evaluation) and the C5 components all run.

Slow: MuJoCo Warp's kernels compile for the CPU the first time (cached in ~/.cache/warp, shared
with tests/test_warp_backend.py)."""

import json
import pathlib
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco_warp")
TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
torch.set_num_threads(1)
import rapid  # noqa: E402

pytestmark = pytest.mark.slow


def test_c5_on_warp_cpu(tmp_path):
    run = tmp_path / "run"
    summary = rapid.main([
        "--env", "FrankaPushButton-v0", "--config", "C5", "--backend", "warp", "--device", "cpu",
        "--num-envs", "2", "--total-steps", "300", "--seed-steps", "100", "--query-every", "100",
        "--pairs-per-round", "6", "--candidates", "200", "--pool-size", "12", "--anchors", "64",
        "--eval-every", "300", "--eval-episodes", "2", "--eval-envs", "2", "--batch-size", "32",
        "--hidden", "32", "--first-updates", "4", "--update-cap", "4", "--replay-capacity", "1000",
        "--reward-epochs", "1", "--run-dir", str(run), "--no-progress-bar", "--no-tensorboard"])
    config = json.loads((run / "config.json").read_text())
    assert config["backend_resolved"] == "warp" and config["config"] == "C5"
    assert summary["complete"] and summary["env_steps"] == 300 and summary["backend"] == "warp"
    # 125-step episodes over 2 envs: the two reset steps (after step 125 of each episode) store nothing
    assert summary["label_rounds"] == 3 and summary["labels"] == 18    # at 100 (first), 200, 300
    assert summary["sac_updates"] > 4 and summary["env_steps_per_s_after_first_labelling"] > 0
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["env_steps"] for m in metrics] == [300] and np.isfinite(metrics[0]["critic_loss"])
    with np.load(run / "labels" / "round_0000.npz") as z:
        assert z["images_a"].dtype == np.uint8 and z["images_a"].shape == (6, 128, 128, 3)
        assert z["images_a"].std() > 1.0          # real ray-traced frames, not blanks
    pool = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()
            if json.loads(x)["event"] == "pool"]
    assert pool[0]["sampling"] == "representative" and pool[0]["pool"] == 12


def test_privileged_on_warp_cpu_draws_nothing(tmp_path):
    # the upper bound on the device path: rewards are the env's progress tensors (plus the
    # success bonus), the env has no camera and the buffer no images
    run = tmp_path / "run"
    trainer = rapid.Trainer(rapid.parse_args([
        "--env", "FrankaPushButton-v0", "--config", "C5", "--backend", "warp", "--device", "cpu",
        "--num-envs", "2", "--total-steps", "200", "--seed-steps", "100", "--eval-every", "200",
        "--eval-episodes", "2", "--eval-envs", "2", "--batch-size", "32", "--hidden", "32",
        "--first-updates", "4", "--update-cap", "4", "--replay-capacity", "1000", "--reward", "privileged",
        "--success-bonus", "0.5", "--run-dir", str(run), "--no-progress-bar", "--no-tensorboard"]))
    summary = trainer.train()
    assert summary["complete"] and summary["labels"] == 0 and summary["backend"] == "warp"
    buf = trainer.buffer
    assert buf.images is None and trainer.env.unwrapped.render_mode is None
    idx = buf.stored_indices()
    expect = buf.progress[idx] + 0.5 * buf.success[idx].float()
    torch.testing.assert_close(buf.reward[idx], expect)


def test_group_on_warp_cpu(tmp_path):
    """train/group.py on the device path: two C5 members' training envs one warp batch of 4
    worlds (actions joined as tensors, each member's rows copied out of the batch's tensors,
    frames rendered once per step for both); each member labels, trains and evaluates as alone."""
    import group

    tiny = ["--env", "FrankaPushButton-v0", "--config", "C5", "--backend", "warp", "--device", "cpu",
            "--num-envs", "2", "--total-steps", "300", "--seed-steps", "100", "--query-every", "100",
            "--pairs-per-round", "6", "--candidates", "200", "--pool-size", "12", "--anchors", "64",
            "--eval-every", "300", "--eval-episodes", "2", "--eval-envs", "2", "--batch-size", "32",
            "--hidden", "32", "--first-updates", "4", "--update-cap", "4", "--replay-capacity", "1000",
            "--reward-epochs", "1", "--no-progress-bar", "--no-tensorboard"]
    results = group.main(["--run", f"--seed 0 --run-dir {tmp_path / 'a'}",
                          "--run", f"--seed 1 --run-dir {tmp_path / 'b'}", "--", *tiny])
    assert group.group_exit_code(results) == 0
    for r, name in zip(results, "ab"):
        assert r["complete"] and r["env_steps"] == 300 and r["backend"] == "warp"
        assert r["label_rounds"] == 3 and r["labels"] == 18 and r["group"]["envs_in_batch"] == 4
        with np.load(tmp_path / name / "labels" / "round_0000.npz") as z:
            assert z["images_a"].shape == (6, 128, 128, 3) and z["images_a"].std() > 1.0
    with np.load(tmp_path / "a" / "labels" / "round_0000.npz") as a, \
            np.load(tmp_path / "b" / "labels" / "round_0000.npz") as b:
        assert not np.array_equal(a["images_a"], b["images_a"])     # each member its own worlds
