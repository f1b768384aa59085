"""The scripted oracle labeller and the shared labeller interface (train/labelers.py)."""

import argparse
import math
import pathlib
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))

import labelers  # noqa: E402
from labelers import OracleLabeler, add_labeler_args, make_labeler  # noqa: E402


def _imgs(n):
    return np.zeros((n, 8, 8, 3), np.uint8)


def _label(lab, pa, pb, sa=None, sb=None):
    n = len(pa)
    sa = np.zeros(n, bool) if sa is None else np.asarray(sa)
    sb = np.zeros(n, bool) if sb is None else np.asarray(sb)
    return lab.label(_imgs(n), _imgs(n), np.asarray(pa, float), np.asarray(pb, float), sa, sb)


def _binomial_ok(k, n, p, z=5.0):
    """k successes out of n are consistent with probability p (z standard deviations)."""
    sd = math.sqrt(n * p * (1 - p)) + 1e-9
    return abs(k - n * p) <= z * sd + 1


def test_rational_oracle_success_first_then_progress():
    lab = OracleLabeler()
    labels = _label(lab,
                    pa=[0.2, 0.9, 0.5, 0.1, 0.9, 0.4],
                    pb=[0.8, 0.1, 0.5, 0.9, 0.1, 0.4],
                    sa=[0, 0, 0, 1, 0, 1],
                    sb=[0, 0, 0, 0, 1, 0])
    assert labels.dtype == np.int8
    # higher progress wins; exact tie -> -1; success beats progress both ways
    assert labels.tolist() == [1, 0, -1, 0, 1, 0]
    s = lab.stats()
    assert s["comparisons"] == 6 and s["requests"] == 6 and lab.calls == 6
    assert s["labels"] == {"0": 3, "1": 2, "-1": 1}


def test_equal_threshold_gives_no_preference():
    lab = OracleLabeler(equal=0.1)
    labels = _label(lab, pa=[0.50, 0.50, 0.50, 0.50], pb=[0.55, 0.61, 0.40, 0.39], sa=[0, 0, 0, 1], sb=[0, 0, 0, 0])
    assert labels.tolist() == [-1, 1, -1, 0]  # success differs -> never "equal"


def _view(task, dist):
    return {"task_progress": np.asarray(task, float), "gripper_distance": np.asarray(dist, float)}


def test_visible_rule_answers_only_pairs_that_look_different():
    lab = OracleLabeler(rule="visible")
    pa, pb = [0.20, 0.20, 0.20, 0.20, 0.20, 0.30], [0.21, 0.21, 0.21, 0.21, 0.21, 0.10]
    sa, sb = [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0]
    # 1: same object, gripper 1 cm apart -> alike; 2: 3 cm apart -> progress decides;
    # 3: the object moved (task part 0.0 vs 0.01) -> decides; 4: exactly 2 cm apart -> decides
    # (alike is strictly closer than visible_dist); 5: success differs -> decides; 6: 3 cm -> 0
    va = _view([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.10, 0.10, 0.10, 0.10, 0.10, 0.10])
    vb = _view([0.0, 0.0, 0.01, 0.0, 0.0, 0.0], [0.11, 0.13, 0.10, 0.125, 0.10, 0.13])
    labels = lab.label(_imgs(6), _imgs(6), np.asarray(pa), np.asarray(pb), np.asarray(sa, bool),
                       np.asarray(sb, bool), va, vb)
    assert labels.tolist() == [-1, 1, 1, 1, 0, 0]
    s = lab.stats()
    assert s["unseen"] == 1 and s["rule"] == "visible" and s["visible_dist"] == 0.02
    # the progress rule answers all of them from the same inputs
    assert OracleLabeler().label(_imgs(6), _imgs(6), np.asarray(pa), np.asarray(pb), np.asarray(sa, bool),
                                 np.asarray(sb, bool), va, vb).tolist() == [1, 1, 1, 1, 0, 0]
    # robot not drawn: the gripper shows nothing; only the moved object (3) and the success (5) count
    hidden = OracleLabeler(rule="visible", gripper_visible=False)
    assert hidden.label(_imgs(6), _imgs(6), np.asarray(pa), np.asarray(pb), np.asarray(sa, bool),
                        np.asarray(sb, bool), va, vb).tolist() == [-1, -1, 1, -1, 0, -1]


def test_visible_rule_needs_the_views_and_valid_settings():
    with pytest.raises(ValueError, match="visible_state"):
        _label(OracleLabeler(rule="visible"), [0.1], [0.2])
    with pytest.raises(ValueError, match="--oracle-rule"):
        OracleLabeler(rule="pixels")
    with pytest.raises(ValueError, match="visible-dist"):
        OracleLabeler(rule="visible", visible_dist=-1)


def test_visible_rule_flag_reaches_the_oracle():
    p = argparse.ArgumentParser()
    add_labeler_args(p)
    lab = make_labeler(p.parse_args(["--oracle-rule", "visible", "--oracle-visible-dist", "0.05",
                                     "--oracle-like", "gemma-3-12b"]), "push the button down", None)
    assert lab.rule == "visible" and lab.visible_dist == 0.05 and lab.gripper_visible
    assert lab.mistake == pytest.approx(0.349)           # the flips apply on top of the rule
    args = p.parse_args(["--oracle-rule", "visible"])
    args.hide_robot = True
    assert not make_labeler(args, "push the button down", None).gripper_visible
    args.gripper_marker = True          # the robot hidden, its gripper's position drawn
    assert make_labeler(args, "push the button down", None).gripper_visible


def test_skip_threshold():
    lab = OracleLabeler(skip=0.3)
    labels = _label(lab, pa=[0.1, 0.1, 0.1, 0.1], pb=[0.2, 0.5, 0.2, 0.29], sa=[0, 0, 1, 0], sb=[0, 0, 0, 0])
    assert labels.tolist() == [-1, 1, 0, -1]


def test_mistake_rate_matches_probability():
    n = 20000
    rng = np.random.default_rng(1)
    pa, pb = rng.random(n), rng.random(n)
    truth = _label(OracleLabeler(), pa, pb)
    for eps in (0.1, 0.3):
        noisy = _label(OracleLabeler(mistake=eps, seed=7), pa, pb)
        flips = int(np.sum(noisy != truth))
        assert _binomial_ok(flips, n, eps), (eps, flips / n)
    # seeded: reproducible
    a = _label(OracleLabeler(mistake=0.2, seed=3), pa, pb)
    b = _label(OracleLabeler(mistake=0.2, seed=3), pa, pb)
    assert np.array_equal(a, b)


def test_boltzmann_rate_matches_softmax():
    n = 20000
    for beta, (ua, ub) in [(1.0, (0.2, 0.7)), (5.0, (0.4, 0.5)), (2.0, (0.9, 0.1))]:
        lab = OracleLabeler(beta=beta, seed=11)
        labels = _label(lab, np.full(n, ua), np.full(n, ub))
        p_second = math.exp(beta * ub) / (math.exp(beta * ua) + math.exp(beta * ub))
        assert _binomial_ok(int(np.sum(labels == 1)), n, p_second), (beta, labels.mean(), p_second)
        assert np.all(labels >= 0)
    # success counts as one unit of utility
    lab = OracleLabeler(beta=1.0, seed=2)
    labels = _label(lab, np.full(n, 0.5), np.full(n, 0.5), np.ones(n, bool), np.zeros(n, bool))
    p_second = 1 / (1 + math.exp(1.0))
    assert _binomial_ok(int(np.sum(labels == 1)), n, p_second)


def test_boltzmann_and_mistake_combine():
    n = 20000
    lab = OracleLabeler(beta=1.0, mistake=0.25, seed=5)
    labels = _label(lab, np.full(n, 0.0), np.full(n, 1.0))
    q = 1 / (1 + math.exp(-1.0))
    p_second = q * 0.75 + (1 - q) * 0.25
    assert _binomial_ok(int(np.sum(labels == 1)), n, p_second)


def test_noise_never_touches_no_preference():
    lab = OracleLabeler(mistake=0.5, equal=0.05, seed=0)
    labels = _label(lab, np.full(1000, 0.5), np.full(1000, 0.52))
    assert np.all(labels == -1)


def test_simulated_latency_is_concurrency_aware():
    lab = OracleLabeler(latency=0.05, concurrency=4)
    t0 = time.perf_counter()
    _label(lab, np.zeros(8), np.ones(8))  # 2 waves of 4
    dt = time.perf_counter() - t0
    assert 0.09 <= dt < 0.5
    assert lab.stats()["latency_p50_s"] == pytest.approx(0.05)
    assert lab.last_batch["comparisons"] == 8 and lab.last_batch["wall_s"] >= 0.09


def test_bad_input_is_rejected():
    with pytest.raises(ValueError):
        OracleLabeler(mistake=1.5)
    with pytest.raises(ValueError):
        OracleLabeler(beta=0)
    with pytest.raises(ValueError):
        _label(OracleLabeler(), [0.1, np.nan], [0.2, 0.3])
    with pytest.raises(ValueError):
        OracleLabeler().label(_imgs(2), _imgs(3), np.zeros(2), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool))
    assert OracleLabeler().label(_imgs(0), _imgs(0), np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0, bool)).shape == (0,)


def test_cli_and_factory(tmp_path):
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    add_labeler_args(p)
    args = p.parse_args(["--oracle-mistake", "0.1", "--oracle-beta", "2", "--oracle-equal", "0.01", "--oracle-skip", "0.2"])
    lab = make_labeler(args, "open the drawer", tmp_path)
    assert isinstance(lab, OracleLabeler)
    assert (lab.mistake, lab.beta, lab.equal, lab.skip) == (0.1, 2.0, 0.01, 0.2)
    s = lab.stats()
    for key in ("comparisons", "requests", "labels", "unparseable", "prompt_tokens", "completion_tokens", "cost_usd",
                "latency_mean_s", "latency_p50_s", "latency_p95_s"):
        assert key in s
    lab.close()


def test_labeling_stopped_carries_labels():
    e = labelers.LabelingStopped("no credits", np.array([0, -1, 1]), np.array([True, False, True]))
    assert e.labels.dtype == np.int8 and e.done.tolist() == [True, False, True] and "credits" in str(e)


# --------------------------------------------------------------------------------------------
# --oracle-like: the oracle standing in for a VLM; the VLM API calls it would have made
# --------------------------------------------------------------------------------------------
PAPER = __import__("json").loads((pathlib.Path(__file__).resolve().parents[1] / "analysis" / "paper_numbers.json").read_text())


def _paper_accuracy(model, prompt):
    (e,) = [e for e in PAPER["entries"] if e["table"] == "vlm_benchmark" and e["metric"] == "accuracy_clear_pct"
            and e["model"] == model and e["prompt"] == prompt]
    return e["value"] / 100


def test_oracle_like_presets_are_the_papers_accuracies_solved_for_the_flip_rate():
    """Gemma 3 12B: 65.1% single request, 70.9% two-stage; GPT-4.1 mini: 74.0% / 72.0% (the paper's
    offline benchmark). The noiseless oracle answers every clear pair correctly (correct 1, wrong 0),
    so the flip rate is 1 - accuracy: 0.349 and 0.291 for Gemma."""
    for name, model in (("gemma-3-12b", "Gemma 3 12B"), ("gpt-4.1-mini", "GPT-4.1 mini")):
        preset = labelers.ORACLE_LIKE[name]
        assert preset["model"] in {e.get("model_id") for e in PAPER["entries"]}
        for prompt in ("one", "two"):
            acc = _paper_accuracy(model, prompt)
            assert preset["accuracy"][prompt] == pytest.approx(acc)
            assert preset["mistake"][prompt] == pytest.approx(labelers.mistake_rate_for(acc, 1.0, 0.0), abs=5e-4)
    assert labelers.ORACLE_LIKE["gemma-3-12b"]["mistake"] == {"one": pytest.approx(0.349), "two": pytest.approx(0.291)}


def test_mistake_rate_formula_with_abstentions_and_errors():
    # accuracy(eps) = correct (1 - eps) + wrong eps, solved for eps
    assert labelers.mistake_rate_for(0.7, 0.9, 0.05) == pytest.approx(0.2 / 0.85)
    assert labelers.mistake_rate_for(0.9, 0.9, 0.05) == 0.0
    with pytest.raises(ValueError):
        labelers.mistake_rate_for(0.95, 0.9, 0.05)      # flips cannot raise accuracy
    with pytest.raises(ValueError):
        labelers.mistake_rate_for(0.5, 0.4, 0.5)
    # with a real oracle whose 'equal' threshold makes it abstain on some pairs: the solved rate
    # gives the target accuracy (binomial check over many pairs)
    n = 40000
    rng = np.random.default_rng(4)
    pa = rng.random(n)
    pb = np.clip(pa + rng.choice([-1, 1], n) * rng.uniform(0.0, 0.3, n), 0, 1)
    truth = np.where(pb > pa, 1, 0)
    base = _label(OracleLabeler(equal=0.05), pa, pb)
    correct, wrong = np.mean(base == truth), np.mean((base >= 0) & (base != truth))
    assert 0.1 < 1 - correct < 0.3 and wrong == 0
    eps = labelers.mistake_rate_for(0.6, correct, wrong)
    noisy = _label(OracleLabeler(equal=0.05, mistake=eps, seed=9), pa, pb)
    assert _binomial_ok(int(np.sum(noisy == truth)), n, 0.6)


def _args(*argv):
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    add_labeler_args(p)
    return p.parse_args(list(argv))


def test_oracle_like_flag_picks_the_rate_by_prompt(tmp_path):
    for prompt, rate in (("one", 0.349), ("two", 0.291)):
        lab = make_labeler(_args("--oracle-like", "gemma-3-12b", "--prompt", prompt), "open the drawer", tmp_path)
        assert isinstance(lab, OracleLabeler) and lab.mistake == pytest.approx(rate) and lab.oracle_like == "gemma-3-12b"
        s = lab.stats()
        assert s["oracle_like"] == "gemma-3-12b" and s["mistake"] == pytest.approx(rate) and s["prompt"] == prompt
    with pytest.raises(ValueError, match="drop --oracle-mistake"):
        make_labeler(_args("--oracle-like", "gemma-3-12b", "--oracle-mistake", "0.1"), "g", tmp_path)
    with pytest.raises(ValueError, match="--oracle-beta"):
        make_labeler(_args("--oracle-like", "gemma-3-12b", "--oracle-beta", "1"), "g", tmp_path)
    with pytest.raises(ValueError, match="scripted oracle"):
        make_labeler(_args("--oracle-like", "gemma-3-12b", "--labeler", "vlm"), "g", tmp_path)
    with pytest.raises(SystemExit):
        _args("--oracle-like", "no-such-model")
    with pytest.raises(ValueError, match="unknown preset"):
        labelers.oracle_like_mistake("no-such-model", "one")
    # without the preset the plain flags work as before
    assert make_labeler(_args("--oracle-mistake", "0.2"), "g", tmp_path).mistake == 0.2


def test_answered_flip_rate_by_hand():
    # the flips among the answered labels when a share of the mistakes is answered -1
    assert labelers.answered_flip_rate(0.349) == pytest.approx(0.349)
    assert labelers.answered_flip_rate(0.349, 0.5) == pytest.approx(0.1745 / 0.8255)     # 0.2114
    assert labelers.answered_flip_rate(0.349, 1.0) == 0.0
    assert labelers.answered_flip_rate(1.0, 1.0) == 0.0          # nothing answered: nothing flipped
    assert labelers.answered_flip_rate(0.0, 0.7) == 0.0
    for bad in ((0.3, 1.5), (-0.1, 0.0)):
        with pytest.raises(ValueError):
            labelers.answered_flip_rate(*bad)


def test_abstain_answers_a_share_of_the_mistakes_with_no_preference(tmp_path):
    n = 40000
    rng = np.random.default_rng(2)
    pa, pb = rng.random(n), rng.random(n)
    truth = _label(OracleLabeler(), pa, pb)
    # the Gemma 3 12B preset (34.9 % wrong on clear pairs) with half its mistakes as -1: the benchmark's
    # accuracy, which counts a -1 as wrong, is the paper's 65.1 % still; 17.45 % flipped, 17.45 % -1
    lab = make_labeler(_args("--oracle-like", "gemma-3-12b", "--oracle-abstain", "0.5", "--seed", "4",
                             "--oracle-rule", "progress"), "g", tmp_path)
    assert lab.abstain == 0.5 and lab.mistake == pytest.approx(0.349) and lab.stats()["abstain"] == 0.5
    got = _label(lab, pa, pb)
    assert _binomial_ok(int(np.sum(got == truth)), n, 0.651)
    assert _binomial_ok(int(np.sum(got == -1)), n, 0.1745)
    assert _binomial_ok(int(np.sum((got != truth) & (got != -1))), n, 0.1745)
    assert lab.noise_counts["abstained"] == int(np.sum(got == -1))
    assert lab.noise_counts["flipped"] == int(np.sum((got != truth) & (got != -1)))
    answered = got != -1
    flipped_share = float(np.mean(got[answered] != truth[answered]))
    assert flipped_share == pytest.approx(labelers.answered_flip_rate(0.349, 0.5), abs=0.01)
    # every mistake -1: no flips at all, 34.9 % unanswered
    every = _label(OracleLabeler(mistake=0.349, abstain=1.0, seed=4), pa, pb)
    assert np.all((every == truth) | (every == -1)) and _binomial_ok(int(np.sum(every == -1)), n, 0.349)
    # abstain 0 is the plain flip model, draw for draw (no extra random numbers)
    assert np.array_equal(_label(OracleLabeler(mistake=0.3, abstain=0.0, seed=9), pa, pb),
                          _label(OracleLabeler(mistake=0.3, seed=9), pa, pb))
    # the other -1 rules keep their pairs: an equal pair is -1 whatever the mistakes say
    eq = _label(OracleLabeler(mistake=0.5, abstain=0.5, equal=0.1, seed=1), [0.5] * 200, [0.55] * 200)
    assert np.all(eq == -1)
    with pytest.raises(ValueError, match="needs"):
        make_labeler(_args("--oracle-abstain", "0.5"), "g", tmp_path)      # no mistakes to split
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        make_labeler(_args("--oracle-mistake", "0.2", "--oracle-abstain", "1.5"), "g", tmp_path)
    with pytest.raises(ValueError, match="oracle-abstain"):
        OracleLabeler(mistake=0.2, abstain=-0.1)


def test_oracle_counts_the_vlm_calls_a_vlm_would_have_made():
    n = 30
    rng = np.random.default_rng(0)
    for prompt, per in (("one", 1), ("two", 2)):
        lab = OracleLabeler(prompt=prompt, mistake=0.3, seed=1)
        _label(lab, rng.random(n), rng.random(n))
        _label(lab, rng.random(10), rng.random(10))
        assert lab.calls == n + 10                       # the oracle's own calls: one per pair
        assert lab.vlm_calls == per * (n + 10)          # what a VLM would have made
        s = lab.stats()
        assert s["requests"] == n + 10 and s["vlm_calls"] == per * (n + 10) and s["vlm_calls_per_comparison"] == per
        assert lab.last_batch["vlm_calls"] == per * 10
    with pytest.raises(ValueError):
        OracleLabeler(prompt="three")
