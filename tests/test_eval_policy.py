"""analysis/eval_policy.py on a real tiny run of train/rapid.py (the privileged reward, which
audit_reward.py skips): the report's structure and arithmetic, seeds that reproduce, the Wilson
interval against its textbook values, and clean errors on directories that are no run."""

import json
import math
import pathlib
import sys

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
torch.set_num_threads(1)
pytest.importorskip("franka_pref_envs")
import eval_policy  # noqa: E402
import rapid  # noqa: E402

TINY = ["--env", "FrankaPushButton-v0", "--num-envs", "2", "--total-steps", "400", "--seed-steps", "200",
        "--eval-every", "400", "--eval-episodes", "2", "--batch-size", "32", "--first-updates", "5",
        "--updates-per-step", "0.25", "--replay-capacity", "2000", "--device", "cpu", "--no-progress-bar",
        "--no-tensorboard", "--reward", "privileged", "--hide-robot"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("evalpol") / "run"
    rapid.main(TINY + ["--run-dir", str(run)])
    assert (run / "checkpoint.pt").exists()
    return run


def test_wilson_interval_textbook_values():
    assert eval_policy.wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    lo, hi = eval_policy.wilson(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)
    lo, hi = eval_policy.wilson(50, 100)        # symmetric around 0.5: 0.5 +- 0.0962
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert eval_policy.wilson(0, 0) == (0.0, 1.0)


def test_eval_of_a_tiny_run(run_dir, tmp_path, capsys):
    out = tmp_path / "ev.json"
    report = eval_policy.main([str(run_dir), "--episodes", "3", "--num-envs", "2", "--seeds", "5", "9",
                               "--out", str(out)])
    printed = capsys.readouterr().out
    assert "pooled: success" in printed and "seed 5:" in printed and "seed 9:" in printed
    assert not (run_dir / "eval_policy.json").exists()     # --out: nothing in the run directory
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    assert report["run"]["env"] == "FrankaPushButton-v0" and report["run"]["reward"] == "privileged"
    assert report["run"]["env_steps"] == 400 and report["run"]["scene"]["hide_robot"] is True
    assert [s["seed"] for s in report["per_seed"]] == [5, 9]
    for s in report["per_seed"]:
        assert s["episodes"] == 3 and 0.0 <= s["success_final"] <= 1.0 and 0.0 <= s["final_progress"] <= 1.0
        hits = round(s["success"] * 3)
        assert len(s["success_per_episode"]) == 3 and sum(s["success_per_episode"]) == hits
        assert math.isclose(s["success"], hits / 3) and tuple(s["success_ci95"]) == eval_policy.wilson(hits, 3)
    pooled = report["pooled"]
    assert pooled["episodes"] == 6
    assert math.isclose(pooled["success"], sum(s["success"] for s in report["per_seed"]) / 2)
    assert math.isclose(pooled["final_progress"], sum(s["final_progress"] for s in report["per_seed"]) / 2)
    # the same seed gives the same episodes: the policy is deterministic and the resets seeded
    again = eval_policy.evaluate(run_dir, 3, (5,), 2, tmp_path / "again.json", quiet=True)
    assert again["per_seed"][0] == report["per_seed"][0]


def test_errors_on_directories_that_are_no_run(tmp_path, run_dir):
    with pytest.raises(SystemExit) as e:
        eval_policy.main([str(tmp_path / "missing")])
    assert e.value.code == 2
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "config.json").write_text((run_dir / "config.json").read_text())
    with pytest.raises(SystemExit) as e:         # config.json but no checkpoint
        eval_policy.main([str(bare)])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        eval_policy.main([str(run_dir), "--episodes", "0"])
