"""Tests of the two freeze guards (beyond the paper), each with unit tests and one tiny CPU run of
C4 with the stand-in labeller: ``--freeze-guard``, the stability check's freeze waits until the
reward agrees often enough with the labeller on the last rounds' new labels (components.FreezeGuard;
the run is held, then resumed with a guard that lets it freeze), and ``--freeze-min-worth``, it
waits until the answered labels carry what N noiseless labels carry, each counting (1 - 2 eps)^2 of
one (components.InformationGuard)."""

import json
import math
import pathlib
import sys

import pytest
import torch

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
torch.set_num_threads(1)
import components  # noqa: E402
import rapid  # noqa: E402


def _jsonl(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


def test_guard_pools_the_last_rounds_weighted_by_their_pairs():
    g = components.FreezeGuard(0.55, rounds=3)
    g.observe(0, None)                                  # nothing to score: not a record
    g.observe(1, {"acc": 0.9, "pairs": 0})              # no valid answer: not a record
    g.observe(2, {"acc": 0.2, "pairs": 40})             # falls out of the window below
    assert g.check() == {"pooled": 0.2, "pairs": 40, "rounds": 1, "min_agreement": 0.55, "allows": False,
                         "held_so_far": 1}            # fewer rounds than asked for: held
    for r, acc, n in ((3, 0.5, 40), (4, 0.6, 40), (5, 0.7, 20)):
        g.observe(r, {"acc": acc, "pairs": n})
    c = g.check()                                       # (0.5*40 + 0.6*40 + 0.7*20) / 100
    assert c["pooled"] == pytest.approx(0.58) and c["pairs"] == 100 and c["rounds"] == 3 and c["allows"]
    assert c["held_so_far"] == 1
    g.observe(6, {"acc": 0.3, "pairs": 40})             # (0.6*40 + 0.7*20 + 0.3*40) / 100 = 0.50
    c = g.check()
    assert c["pooled"] == pytest.approx(0.50) and not c["allows"] and c["held_so_far"] == 2
    again = components.FreezeGuard(0.55, rounds=3)
    again.load_state_dict(json.loads(json.dumps(g.state_dict())))    # what a checkpoint keeps
    assert again.check() == {**c, "held_so_far": 3}
    exact = components.FreezeGuard(0.5, rounds=1)
    exact.observe(0, {"acc": 0.5, "pairs": 10})
    assert exact.check()["allows"]                      # at the threshold: allowed


@pytest.mark.parametrize("bad", [(0.0, 5), (1.2, 5), (-0.5, 5), (0.55, 0)])
def test_guard_refuses_meaningless_settings(bad):
    with pytest.raises(ValueError):
        components.FreezeGuard(*bad)


def test_guard_flags_are_checked_when_parsed(capsys):
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C3", "--freeze-guard", "0.55"])     # no stability check to guard
    assert "needs --stability" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C5", "--freeze-guard", "1.5"])
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C5", "--freeze-guard", "0.55", "--freeze-guard-rounds", "0"])
    args = rapid.parse_args(["--config", "C5", "--freeze-guard", "0.55"])
    assert args.freeze_guard == 0.55 and args.freeze_guard_rounds == 5
    assert rapid.parse_args(["--config", "C5"]).freeze_guard is None       # off by default: the paper's rule


TINY = ["--env", "FrankaOpenDrawer-v0", "--pairs-per-round", "8", "--eval-episodes", "2", "--eval-envs", "2",
        "--batch-size", "16", "--first-updates", "2", "--replay-capacity", "1500", "--reward-epochs", "1",
        "--reward-batch", "16", "--anchors", "64", "--candidates", "300", "--pool-size", "10", "--device", "cpu",
        "--no-progress-bar", "--no-tensorboard", "--labeler", "oracle", "--oracle-like", "gemma-3-12b",
        "--seed-steps", "250", "--query-every", "150", "--eval-every", "10000",
        # permissive thresholds: every check after the first is stable, so only the guard stands in the way
        "--stability-rho", "-1", "--stability-delta", "100", "--no-hide-robot"]


def _own_pool(events, upto_round, rounds):
    """The test's own pooling of the events' new_labels up to a round."""
    recs = [(e["round"], e["new_labels"]["acc"], e["new_labels"]["pairs"]) for e in events
            if e["event"] == "reward_update" and e.get("new_labels") and e["round"] <= upto_round]
    last = recs[-rounds:]
    n = sum(p for _, _, p in last)
    return (sum(a * p for _, a, p in last) / n if n else None), n, len(last)


def test_guard_holds_the_freeze_in_a_run_and_lets_it_happen_on_resume(tmp_path):
    run = tmp_path / "c4"
    s = rapid.main(TINY + ["--config", "C4", "--total-steps", "1000", "--freeze-guard", "0.99",
                           "--freeze-guard-rounds", "2", "--run-dir", str(run)])
    events = _jsonl(run / "events.jsonl")
    checks = [e for e in events if e["event"] == "stability" and e.get("check") is not None]
    guarded = [c for c in checks if "guard" in c]
    # the monitor said freeze at every check from the third on (streak >= patience 2); each time the
    # guard decided, on the pooled agreement of the last two rounds' new labels, as computed here
    assert [c["streak"] for c in checks] == [0, 1, 2, 3, 4]
    assert [c["round"] for c in guarded] == [3, 4, 5]
    for c in guarded:
        pooled, pairs, n = _own_pool(events, c["round"], 2)
        g = c["guard"]
        assert g["pairs"] == pairs and g["rounds"] == n and g["min_agreement"] == 0.99
        assert g["pooled"] == (None if pooled is None else pytest.approx(pooled, abs=1e-4))
        assert g["allows"] == (n >= 2 and pooled is not None and pooled >= 0.99)
    assert not any(c["guard"]["allows"] for c in guarded)        # the stand-in's flips: never 99 %
    assert "freeze" not in [e["event"] for e in events] and s["freeze_step"] is None
    assert s["freeze_guard"] == {"min_agreement": 0.99, "rounds": 2, "held": 3}
    config = json.loads((run / "config.json").read_text())
    assert config["freeze_guard"] == 0.99 and config["freeze_guard_rounds"] == 2
    # resumed with a guard that any agreement passes: its history came back with the checkpoint,
    # so the next stable check (round 6, a streak of 5) freezes the reward
    s2 = rapid.main(["--resume", str(run), "--total-steps", "1150", "--freeze-guard", "0.01"])
    events = _jsonl(run / "events.jsonl")
    last = [e for e in events if e["event"] == "stability" and e.get("check") is not None][-1]
    assert last["round"] == 6 and last["streak"] == 5 and last["guard"]["allows"]
    assert last["guard"]["rounds"] == 2 and last["guard"]["held_so_far"] == 3
    assert s2["freeze_step"] == 1150 and [e["event"] for e in events].count("freeze") == 1
    assert s2["freeze_guard"]["held"] == 3


def test_information_ratio_by_hand():
    """(1 - 2 eps)^2: 1 without flips, 0 at a coin, 0.091204 at Gemma 3 12B's 0.349, 0.174724 at
    its two-stage 0.291; equal to the Fisher information ratio at d = 0, computed here directly."""
    assert components.flip_information_ratio(0.0) == 1.0 and components.flip_information_ratio(0.5) == 0.0
    assert components.flip_information_ratio(0.349) == pytest.approx(0.091204)
    assert components.flip_information_ratio(0.291) == pytest.approx(0.174724)

    def fisher(e, d):        # of P = e + (1 - 2e) sigmoid(d) about d
        s = 1 / (1 + math.exp(-d))
        p = e + (1 - 2 * e) * s
        return ((1 - 2 * e) * s * (1 - s)) ** 2 / (p * (1 - p))
    assert fisher(0.349, 0.0) / fisher(0.0, 0.0) == pytest.approx(components.flip_information_ratio(0.349))
    for d in (0.5, 2.0, 5.0):                            # the ratio only falls away from d = 0
        assert fisher(0.349, d) / fisher(0.0, d) < components.flip_information_ratio(0.349)


def test_guard_counts_labels_by_their_worth():
    g = components.InformationGuard(700, 0.349)
    assert g.labels_needed() == 7676                     # 700 / 0.091204 = 7675.1
    held = g.check(7675)
    assert held == {"labels": 7675, "worth": pytest.approx(699.99, abs=0.01), "min_worth": 700.0,
                    "flip_rate": 0.349, "allows": False, "held_so_far": 1}
    ok = g.check(7676)
    assert ok["allows"] and ok["held_so_far"] == 1 and ok["worth"] == pytest.approx(700.08, abs=0.01)
    clean = components.InformationGuard(700, 0.0)        # a noiseless labeller: a label is a label
    assert clean.labels_needed() == 700 and clean.check(700)["allows"] and not clean.check(699)["allows"]
    again = components.InformationGuard(700, 0.349)
    again.load_state_dict(json.loads(json.dumps(g.state_dict())))
    assert again.check(10)["held_so_far"] == 2
    for bad in ((0, 0.349), (-5, 0.1), (700, 0.5), (700, -0.1)):
        with pytest.raises(ValueError):
            components.InformationGuard(*bad)


def test_flag_is_checked_and_gets_the_labellers_rate(capsys):
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C3", "--freeze-min-worth", "700"])        # nothing to guard
    assert "needs --stability" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rapid.parse_args(["--config", "C5", "--freeze-min-worth", "0"])
    like = rapid.parse_args(["--config", "C5", "--oracle-like", "gemma-3-12b", "--freeze-min-worth", "700"])
    assert like.freeze_min_worth == 700 and like.freeze_flip_rate == pytest.approx(0.349)
    two = rapid.parse_args(["--config", "C5", "--oracle-like", "gemma-3-12b", "--prompt", "two",
                            "--freeze-min-worth", "700"])
    assert two.freeze_flip_rate == pytest.approx(0.291)
    assert rapid.parse_args(["--config", "C5", "--freeze-min-worth", "700"]).freeze_flip_rate == 0.0   # noiseless
    vlm = ["--config", "C5", "--labeler", "vlm", "--vlm-model", "local/unknown", "--freeze-min-worth", "700"]
    with pytest.raises(SystemExit):
        rapid.parse_args(vlm)                            # no published accuracy, no rate given
    assert "flip rate" in capsys.readouterr().err
    assert rapid.parse_args(vlm + ["--reward-label-noise", "0.2"]).freeze_flip_rate == 0.2
    known = rapid.parse_args(["--config", "C5", "--labeler", "vlm", "--vlm-model", "google/gemma-3-12b-it",
                              "--freeze-min-worth", "700"])
    assert known.freeze_flip_rate == pytest.approx(0.349)
    assert rapid.parse_args(["--config", "C5"]).freeze_min_worth is None     # off by default: the paper's rule


def test_guard_holds_the_freeze_until_the_labels_are_worth_enough(tmp_path):
    """A worth of 3 noiseless labels at 0.349 needs 33 answered labels: the stability check says
    freeze from its third check on, and the guard lets it once the answered count reaches 33."""
    run = tmp_path / "c4"
    s = rapid.main(TINY + ["--config", "C4", "--total-steps", "1300", "--freeze-min-worth", "3",
                           "--run-dir", str(run)])
    events = _jsonl(run / "events.jsonl")
    valid = {e["round"]: e["labels_valid_total"] for e in events if e["event"] == "reward_update"}
    checks = [e for e in events if e["event"] == "stability" and e.get("check") is not None]
    guarded = [c for c in checks if "information" in c]
    assert guarded and all(c["streak"] >= 2 for c in guarded)
    for c in guarded:
        info = c["information"]
        assert info["labels"] == valid[c["round"]] and info["min_worth"] == 3.0
        assert info["worth"] == pytest.approx(valid[c["round"]] * 0.091204, abs=0.01)
        assert info["allows"] == (valid[c["round"]] >= 33)
    assert not guarded[0]["information"]["allows"]               # held at least once
    frozen = [e for e in events if e["event"] == "freeze"]
    assert len(frozen) == 1 and frozen[0]["env_steps"] == s["freeze_step"]      # at the first check allowed
    assert guarded[-1]["information"]["allows"] and not any(c["information"]["allows"] for c in guarded[:-1])
    held = len(guarded) - 1
    assert s["freeze_min_worth"]["labels_needed"] == 33 and s["freeze_min_worth"]["held"] == held >= 1
    config = json.loads((run / "config.json").read_text())
    assert config["freeze_min_worth"] == 3 and config["freeze_flip_rate"] == pytest.approx(0.349)
