"""End-to-end tests of train/rapid.py on the real MuJoCo env with the scripted oracle: the run
directory contract, kill -9 + --resume (labels reused, never asked twice), a labeller that
stops the run (LabelingStopped) followed by a resume, and the exit codes of early stops
(SIGTERM, --max-wall-s)."""

import importlib.util
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
torch.set_num_threads(1)
pytest.importorskip("franka_pref_envs")
import common  # noqa: E402
import labelers  # noqa: E402
import rapid  # noqa: E402

SECRET = "sk-test-secret-value-never-on-disk"

# tiny but complete: 2 envs, seed phase 200, a round every 100 steps, evaluation every 300
TINY = ["--env", "FrankaOpenDrawer-v0", "--num-envs", "2", "--seed-steps", "200", "--query-every", "100",
        "--pairs-per-round", "8", "--query-pool", "200", "--eval-every", "300", "--eval-episodes", "2",
        "--batch-size", "32", "--first-updates", "5", "--updates-per-step", "0.25",
        "--replay-capacity", "2000", "--reward-epochs", "2", "--device", "cpu", "--no-progress-bar",
        "--no-tensorboard", "--labeler", "oracle", "--oracle-rule", "progress"]


def _jsonl(path):
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line.strip()]


def _run(args, **kw):
    env = dict(os.environ, OPENROUTER_API_KEY=SECRET, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(TRAIN / "rapid.py"), *args], env=env, capture_output=True,
                          text=True, timeout=300, **kw)


def test_tiny_run_writes_every_file(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENROUTER_API_KEY", SECRET)
    run = tmp_path / "run"
    summary = rapid.main(TINY + ["--total-steps", "600", "--max-feedback", "36", "--run-dir", str(run)])

    config = json.loads((run / "config.json").read_text())
    assert config["env"] == "FrankaOpenDrawer-v0" and config["total_steps"] == 600
    assert config["labeler"] == "oracle" and "git_commit" in config and config["pool"] == "fifo"
    assert config["device_resolved"] == "cpu" and config["device_name"].endswith("cores)")   # what ran it
    assert config["api_key_env"] == "OPENROUTER_API_KEY" and "vlm_max_tokens" in config  # flags kept
    assert not any(k.lower().endswith("api_key") for k in config)
    for f in run.rglob("*"):               # the secret is nowhere in the run directory
        if f.is_file():
            assert SECRET.encode() not in f.read_bytes(), f

    metrics = _jsonl(run / "metrics.jsonl")
    assert [m["env_steps"] for m in metrics] == [300, 600]
    for m in metrics:
        for key in ("env_steps", "wall_s", "success", "labeler_calls", "labels", "frozen"):
            assert key in m
        assert 0 <= m["success"] <= 1 and m["frozen"] is False

    events = _jsonl(run / "events.jsonl")
    rounds = [e for e in events if e["event"] == "label_round"]
    # first labelling at 200, then every 100 steps until --max-feedback 36 pairs: 8+8+8+8+4
    assert [e["env_steps"] for e in rounds] == [200, 300, 400, 500, 600]
    assert [e["pairs"] for e in rounds] == [8, 8, 8, 8, 4]
    assert all(e["source"] == "labeler" and e["new_calls"] == e["pairs"] for e in rounds)
    assert [e["event"] for e in events][:5] == ["start", "pool", "label_round", "reward_update", "critic_reset"]
    updates = [e for e in events if e["event"] == "reward_update"]
    assert [u["labels_total"] for u in updates] == [8, 16, 24, 32, 36]
    assert updates[-1]["relabelled"] == 600          # the whole buffer
    for e in updates:   # the relabelled buffer's rewards and their correlation with the progress
        r = e["buffer_reward"]
        assert -1.0 <= r["mean"] <= 1.0 and r["std"] >= 0.0
        assert r["pearson_progress"] is None or -1.0 <= r["pearson_progress"] <= 1.0
    # how far each relabelling moved the buffer's rewards: round 0 is not trained on, so the first
    # relabelling scores with the model that scored the stored entries (no change); each later one
    # writes a newly trained reward
    changes = [u["relabel_change"] for u in updates]
    assert changes[0]["pearson"] == pytest.approx(1.0, abs=1e-4) and changes[0]["mean_abs"] < 1e-4
    assert all(-1.0 <= c["pearson"] <= 1.0 and c["mean_abs"] > 0.0 for c in changes[1:])
    assert events[-1]["event"] == "finish"

    labels = _jsonl(run / "labels.jsonl")
    # the reward's agreement with each round's answers before training on them: from the third
    # round on (round 0 waits for round 1, which trains the first model)
    assert ["new_labels" in u for u in updates] == [False, False, True, True, True]
    for u in updates[2:]:
        valid = sum(1 for x in labels if x["round"] == u["round"] and x["label"] >= 0)
        held = u["new_labels"]
        assert held["pairs"] == valid and 0.0 <= held["acc"] <= 1.0
        assert held["acc"] * valid == pytest.approx(round(held["acc"] * valid), abs=2e-3)   # k of valid
    assert len(labels) == 36 and {r["label"] for r in labels} <= {0, 1, -1}
    for r in labels:                                 # the oracle's rule: more progress wins
        if abs(r["progress_a"] - r["progress_b"]) > 1e-6 and r["success_a"] == r["success_b"]:
            assert r["label"] == int(r["progress_b"] > r["progress_a"])
    with np.load(run / "labels" / "round_0000.npz") as z:
        assert z["images_a"].shape == (8, 128, 128, 3) and z["images_a"].dtype == np.uint8
    assert len(list((run / "labels").glob("round_*.npz"))) == 5
    assert (run / "checkpoint.pt").exists() and (run / "replay.npz").exists()

    s = json.loads((run / "summary.json").read_text())
    assert s == json.loads(json.dumps(summary))
    for key in ("final_success", "wall_s", "labeler_calls", "labels", "freeze_step", "complete", "timers_s"):
        assert key in s
    assert s["complete"] and s["freeze_step"] is None and s["labels"] == 36 and s["labeler_calls"] == 36
    per = 2 if config["prompt"] == "two" else 1      # a VLM would have made 2 requests per two-stage comparison
    assert s["vlm_calls"] == 36 * per and metrics[-1]["vlm_calls"] == 36 * per
    assert s["final_success"] == pytest.approx(np.mean([m["success"] for m in metrics]))


def test_kill_and_resume_reuses_stored_labels(tmp_path):
    run = tmp_path / "run"
    args = TINY + ["--total-steps", "900", "--run-dir", str(run)]
    # rounds at 200, 300 (then the checkpoint at 300), 400, 500: a real SIGKILL right after round 3
    first = _run(args + ["--debug-kill-after-round", "3"])
    assert first.returncode == -9, first.stderr[-2000:]
    assert not (run / "summary.json").exists()
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["env_steps"] == 300 and ckpt["rounds_done"] == 2
    before = _jsonl(run / "labels.jsonl")
    assert sorted({r["round"] for r in before}) == [0, 1, 2, 3] and len(before) == 32

    second = _run(["--resume", str(run)])
    assert second.returncode == 0, second.stderr[-3000:]
    assert "empty replay buffer" not in second.stderr          # the small buffer was kept
    labels = _jsonl(run / "labels.jsonl")
    keys = [(r["round"], r["pair"]) for r in labels]
    assert len(keys) == len(set(keys))                      # no pair was labelled twice
    assert labels[:32] == before                            # the stored answers are untouched
    events = _jsonl(run / "events.jsonl")
    resume_at = [e["event"] for e in events].index("resume")
    after = [e for e in events[resume_at:] if e["event"] == "label_round"]
    # rounds 2 and 3 came from disk with no labeller call; the label count then continues
    assert [(e["round"], e["source"], e["new_calls"]) for e in after[:2]] == [(2, "stored", 0), (3, "stored", 0)]
    assert [e["round"] for e in after] == list(range(2, 8))     # rounds at 400 .. 900
    assert all(e["source"] == "labeler" and e["new_calls"] == 8 for e in after[2:])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["env_steps"] == 900
    assert summary["labels"] == len(labels) == 8 * 8
    assert summary["labeler_calls"] == len(labels)          # oracle: one call per pair, none repeated
    steps = [m["env_steps"] for m in _jsonl(run / "metrics.jsonl")]
    assert steps == [300, 600, 900]                         # no evaluation line twice


def test_sigterm_stops_with_a_checkpoint_and_exit_143(tmp_path):
    """A real SIGTERM (what a job scheduler sends) once the loop is past its first rounds: the run
    saves a checkpoint and summary.json, exits 128 + 15, and --resume finishes it with exit 0."""
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(TRAIN / "rapid.py"), *TINY, "--total-steps", "3000",
                             "--run-dir", str(run)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            events = run / "events.jsonl"
            if events.exists() and sum('"label_round"' in line for line in events.read_text().splitlines()) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be stopped"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, err[-3000:]
    assert "SIGTERM received" in err and "exit 143" in err
    s = json.loads((run / "summary.json").read_text())
    assert not s["complete"] and s["exit_code"] == 143 and s["stopped_reason"] == "SIGTERM received"
    assert 200 <= s["env_steps"] < 3000
    assert json.loads((run / "checkpoint.json").read_text())["env_steps"] == s["env_steps"]
    assert _jsonl(run / "events.jsonl")[-2] == {"event": "stopped", "reason": "SIGTERM received",
                                                 "env_steps": s["env_steps"]}
    done = _run(["--resume", str(run), "--total-steps", str(s["env_steps"] + 200)])
    assert done.returncode == 0, done.stderr[-3000:]
    final = json.loads((run / "summary.json").read_text())
    assert final["complete"] and final["exit_code"] == 0 and final["stopped_reason"] is None


def test_max_wall_s_exits_3(tmp_path):
    run = tmp_path / "run"
    r = _run(TINY + ["--total-steps", "100000", "--max-wall-s", "15", "--run-dir", str(run)])
    assert r.returncode == common.EXIT_WALL_CLOCK == 3, r.stderr[-3000:]
    assert "--max-wall-s 15.0 reached (exit 3)" in r.stderr
    s = json.loads((run / "summary.json").read_text())
    assert not s["complete"] and s["exit_code"] == 3 and 0 < s["env_steps"] < 100000
    assert (run / "checkpoint.pt").exists()


class StoppingOracle(labelers.OracleLabeler):
    """The oracle, but it 'runs out of credits' halfway through its third batch."""

    def __init__(self):
        super().__init__()
        self.batches = 0

    def _label(self, n, *arrays):
        self.batches += 1
        labels = super()._label(n, *arrays)
        if self.batches == 3:
            done = np.arange(n) < n // 2
            raise labelers.LabelingStopped("402: out of credits", labels=np.where(done, labels, -1), done=done)
        return labels


def test_resume_without_the_buffer_says_so(tmp_path):
    run = tmp_path / "run"
    first = _run(TINY + ["--total-steps", "900", "--run-dir", str(run), "--checkpoint-buffer-gb", "0",
                         "--debug-kill-after-round", "3"])
    assert first.returncode == -9, first.stderr[-2000:]
    assert not (run / "replay.npz").exists()
    second = _run(["--resume", str(run)])
    assert second.returncode == 0, second.stderr[-3000:]
    assert "empty replay buffer" in second.stderr and "--checkpoint-buffer-gb 0" in second.stderr
    resume = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "resume"][0]
    assert resume["buffer_restored"] == 0


def test_labeler_stop_then_resume(tmp_path, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setattr(labelers, "make_labeler", lambda args, goal, run_dir: StoppingOracle())
    s = rapid.main(TINY + ["--total-steps", "600", "--run-dir", str(run)])
    assert not s["complete"] and "credits" in s["stopped_reason"] and s["env_steps"] == 400
    assert s["exit_code"] == common.EXIT_LABELER == 4          # the script exits 4, never 0
    assert common.exit_status(s, "rapid.py") == 4
    assert s["label_rounds"] == 2 and s["labels"] == 16
    assert len(_jsonl(run / "labels.jsonl")) == 20          # the 4 answered pairs of round 2 are kept
    assert json.loads((run / "checkpoint.json").read_text())["env_steps"] == 400
    assert _jsonl(run / "events.jsonl")[-2]["event"] == "stopped"

    monkeypatch.undo()
    s2 = rapid.main(["--resume", str(run)])
    assert s2["complete"] and s2["env_steps"] == 600
    labels = _jsonl(run / "labels.jsonl")
    assert len({(r["round"], r["pair"]) for r in labels}) == len(labels) == 4 * 8
    rounds = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "label_round"]
    resumed = [e for e in rounds if e["round"] == 2]
    # the stopping batch cost 8 oracle calls (it computed all 8 before failing); after the resume
    # only the 4 unanswered pairs of round 2 went to the labeller
    assert [(e["complete"], e["new_calls"], e["answered"]) for e in resumed] == [(False, 8, 4), (True, 4, 8)]
    assert resumed[-1]["source"] == "mixed"
    assert s2["labeler_calls"] == 8 + 8 + 8 + 4 + 8


def test_async_labels_same_rounds_less_waiting(tmp_path):
    """async_labels (SpeedConfig; rapid.py --fast-schedule turns it on): the same rounds, pairs and
    labels as the synchronous loop, the labeller's
    (simulated) latency overlapped with rollout and SAC instead of stalling them."""
    common = TINY + ["--total-steps", "600", "--max-feedback", "36", "--oracle-latency", "0.4"]
    sync = rapid.main(common + ["--run-dir", str(tmp_path / "sync")])
    asyn = rapid.main(common + ["--run-dir", str(tmp_path / "async")], speed={"async_labels": True})
    assert sync["complete"] and asyn["complete"]
    assert asyn["labels"] == sync["labels"] == 36 and asyn["label_rounds"] == sync["label_rounds"] == 5
    rounds = [e for e in _jsonl(tmp_path / "async" / "events.jsonl") if e["event"] == "label_round"]
    assert [e["async"] for e in rounds] == [False, True, True, True, True]   # the first labelling waits
    assert [e["asked_at_steps"] for e in rounds] == [200, 300, 400, 500, 600]
    assert all(e["env_steps"] >= e["asked_at_steps"] for e in rounds)
    assert any(e["env_steps"] > e["asked_at_steps"] for e in rounds[1:])   # the loop went on meanwhile
    assert all(e["label_s"] >= 0.4 for e in rounds)
    # the synchronous loop waits out every round; the asynchronous one at most the last
    assert sync["timers_s"]["label"] >= 5 * 0.4
    assert asyn["timers_s"]["label_wait"] < 4 * 0.4
    labels = _jsonl(tmp_path / "async" / "labels.jsonl")
    assert len({(r["round"], r["pair"]) for r in labels}) == len(labels) == 36


def test_async_labels_flag_alone_and_against_fast_schedule(tmp_path):
    """--async-labels turns the background labelling on without the rest of --fast-schedule;
    --fast-schedule --no-async-labels keeps the overlaps and waits for every round (the study's
    'waiting for the labels' arm). Both are recorded in config.json."""
    common = TINY + ["--total-steps", "400"]
    rapid.main(common + ["--run-dir", str(tmp_path / "alone"), "--async-labels"])
    rapid.main(common + ["--run-dir", str(tmp_path / "waits"), "--fast-schedule", "--no-async-labels"])
    alone = json.loads((tmp_path / "alone" / "config.json").read_text())
    waits = json.loads((tmp_path / "waits" / "config.json").read_text())
    assert alone["async_labels"] is True and alone["speed"]["async_labels"] is True
    assert not alone["speed"]["overlap_updates"] and not alone["fast_schedule"]
    assert waits["async_labels"] is False and waits["speed"]["async_labels"] is False
    assert waits["speed"]["overlap_updates"] and waits["speed"]["overlap_eval"] and waits["fast_schedule"]
    rounds = {name: [e["async"] for e in _jsonl(tmp_path / name / "events.jsonl") if e["event"] == "label_round"]
              for name in ("alone", "waits")}
    assert rounds["alone"][0] is False and all(rounds["alone"][1:]) and len(rounds["alone"]) >= 2
    assert not any(rounds["waits"]) and len(rounds["waits"]) == len(rounds["alone"])


def test_kill_and_resume_with_async_labels(tmp_path):
    """kill -9 while rounds are labelled in the background (--fast-schedule: async labels, and the
    evaluation overlapped, so the first checkpoint lands ~250 env steps after step 300): resume
    keeps the switch and reuses every stored answer."""
    run = tmp_path / "run"
    args = TINY + ["--total-steps", "900", "--run-dir", str(run), "--fast-schedule"]
    first = _run(args + ["--debug-kill-after-round", "5"])
    assert first.returncode == -9, first.stderr[-2000:]
    assert json.loads((run / "checkpoint.json").read_text())["env_steps"] < 700   # rounds after it are replayed
    before = _jsonl(run / "labels.jsonl")
    assert sorted({r["round"] for r in before}) == [0, 1, 2, 3, 4, 5] and len(before) == 48
    second = _run(["--resume", str(run)])
    assert second.returncode == 0, second.stderr[-3000:]
    labels = _jsonl(run / "labels.jsonl")
    keys = [(r["round"], r["pair"]) for r in labels]
    assert len(keys) == len(set(keys)) and labels[:48] == before
    rounds = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "label_round"]
    assert rounds[-1]["async"] is True          # the resumed process kept --fast-schedule
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["labeler_calls"] == len(labels) == summary["labels"]


def test_overlapped_evaluation_gives_the_same_run(tmp_path):
    """overlap_eval (SpeedConfig; in --fast-schedule) plays each evaluation one env step per loop iteration alongside training
    (a frozen copy of the policy, no random numbers drawn): the same metrics records (under the
    env steps they evaluated) and the same final policy as evaluating on the spot."""
    base = TINY + ["--total-steps", "900", "--max-feedback", "36"]
    rapid.main(base + ["--run-dir", str(tmp_path / "now")])
    rapid.main(base + ["--run-dir", str(tmp_path / "overlap")], speed={"overlap_eval": True})
    now, overlap = (_jsonl(tmp_path / d / "metrics.jsonl") for d in ("now", "overlap"))
    assert [r["env_steps"] for r in now] == [300, 600, 900] == [r["env_steps"] for r in overlap]
    for a, b in zip(now, overlap):
        a.pop("wall_s"), b.pop("wall_s")
        assert a == b
    sa, sb = (torch.load(tmp_path / d / "checkpoint.pt", weights_only=False)["sac"] for d in ("now", "overlap"))
    for k in sa["actor"]:
        assert torch.equal(sa["actor"][k], sb["actor"][k])
    assert (_jsonl(tmp_path / "overlap" / "events.jsonl")[-1]["event"] == "finish")


def test_overlapped_reward_update_lands_later_and_complete(tmp_path):
    """overlap_reward (SpeedConfig, set from train/bench.py): each round's reward update (after the first labelling) is advanced
    alongside rollout and lands some env steps later; every round gets exactly one update, in
    order; the update budget is untouched; at the end the scoring copy holds the trained weights
    and every stored reward is the final model's reward of its image (the entries stored while
    an update was in flight were scored again)."""
    base = TINY + ["--total-steps", "900", "--max-feedback", "48"]
    plain = rapid.main(base + ["--run-dir", str(tmp_path / "plain")])
    args = rapid.parse_args(base + ["--run-dir", str(tmp_path / "over")])
    trainer = rapid.Trainer(args, speed={"overlap_reward": True})
    over = trainer.train()
    assert over["complete"] and over["sac_updates"] == plain["sac_updates"] > 0
    assert over["label_rounds"] == plain["label_rounds"] == 6
    updates = [e for e in _jsonl(tmp_path / "over" / "events.jsonl") if e["event"] == "reward_update"]
    assert [e["round"] for e in updates] == list(range(6))
    assert "overlap" not in updates[0]                 # the first labelling: synchronous
    lagged = [e["overlap"] for e in updates[1:]]
    for o in lagged:
        assert o["started_at_steps"] <= o["trained_at_steps"] <= o["applied_at_steps"]
    assert any(o["applied_at_steps"] > o["started_at_steps"] for o in lagged)
    assert any(o["rescored"] > 0 for o in lagged)
    for e in updates[1:]:
        assert e["reward_train"]["epochs"] >= 1 and e["relabelled"] > 0
    assert trainer.reward_job is None and trainer.scorer is not trainer.ensemble
    for p0, p1 in zip(trainer.scorer.net.parameters(), trainer.ensemble.net.parameters()):
        assert torch.equal(p0, p1)
    buf = trainer.buffer
    torch.testing.assert_close(buf.reward[:len(buf)], trainer.ensemble.reward(buf.images[:len(buf)]),
                               rtol=1e-5, atol=1e-6)


def test_profile_window_writes_tables_and_trace(tmp_path):
    """profile_steps START:STOP (train/bench.py --profile-steps) records torch.profiler over that
    window of env steps only."""
    import gzip
    run = tmp_path / "prof"
    rapid.main(TINY + ["--total-steps", "400", "--max-feedback", "16", "--run-dir", str(run)],
               speed={"profile_steps": "250:300"})
    text = (run / "profile.txt").read_text()
    assert text.startswith("env steps 250..300") and "aten::" in text
    trace = json.loads(gzip.open(run / "profile.json.gz").read())
    assert trace["traceEvents"] and not (run / "profile.json").exists()
    ev = [e for e in _jsonl(run / "events.jsonl") if e["event"] == "profile"]
    assert ev == [{"event": "profile", "from_steps": 250, "to_steps": 300}]
    import bench

    with pytest.raises(SystemExit):
        bench.main(["--parts", "loop", "--profile-steps", "300:200"])
    with pytest.raises(SystemExit):             # no longer a flag of rapid.py
        rapid.parse_args(["--profile-steps", "250:300"])


def test_overlapped_updates_see_the_buffer_before_the_step(tmp_path, monkeypatch):
    """overlap_updates (SpeedConfig; in --fast-schedule): each iteration's SAC updates are queued
    before its env step and sample
    the buffer without that step's transitions; the update budget is the same as without it."""
    import replay
    import sac

    trace = []
    queue, add = sac.SAC.queue_updates, replay.ReplayBuffer.add

    def queued(self, buffer, n):
        trace.append(("updates", buffer.total_added, n))
        return queue(self, buffer, n)

    def added(self, obs, *rest, **kw):
        trace.append(("add", self.total_added, len(obs)))
        return add(self, obs, *rest, **kw)

    base = TINY + ["--total-steps", "600", "--max-feedback", "24"]
    plain = rapid.main(base + ["--run-dir", str(tmp_path / "plain")])
    monkeypatch.setattr(sac.SAC, "queue_updates", queued)
    monkeypatch.setattr(replay.ReplayBuffer, "add", added)
    over = rapid.main(base + ["--run-dir", str(tmp_path / "over")], speed={"overlap_updates": True})
    assert over["complete"] and over["sac_updates"] == plain["sac_updates"] > 0
    calls = [i for i, t in enumerate(trace) if t[0] == "updates"]
    assert len(calls) > 100
    for i in calls:   # the next write of the buffer is this step's transitions, after the updates
        nxt = next(t for t in trace[i + 1:] if t[0] == "add")
        assert nxt[1] == trace[i][1]
    events = [e for e in _jsonl(tmp_path / "over" / "events.jsonl") if e["event"] == "sac_updates"]
    ref = [e for e in _jsonl(tmp_path / "plain" / "events.jsonl") if e["event"] == "sac_updates"]
    strip = lambda es: [{k: e[k] for k in ("env_steps", "transitions", "updates")} for e in es]  # noqa: E731
    assert strip(events) == strip(ref)


def test_stream_priorities_change_nothing_on_the_cpu(tmp_path):
    """stream_priorities is a CUDA scheduling hint (on by default there): on the CPU no stream is
    made and the run is the same run (same metrics, same stored rewards) as without it."""
    import fast

    base = TINY + ["--total-steps", "400", "--max-feedback", "16"]
    assert fast.SpeedConfig.for_device(torch.device("cuda")).stream_priorities     # on by default on CUDA
    plain = rapid.main(base + ["--run-dir", str(tmp_path / "plain")], speed={"stream_priorities": False})
    trainer = rapid.Trainer(rapid.parse_args(base + ["--run-dir", str(tmp_path / "prio")]),
                            speed={"stream_priorities": True})
    assert trainer.streams.loop is None and trainer.agent.stream_priority == 0
    prio = trainer.train()
    assert prio["sac_updates"] == plain["sac_updates"] and prio["gpu_queue"] is None and prio["card_processes"] is None
    strip = lambda m: {k: v for k, v in m.items() if k != "wall_s"}  # noqa: E731
    assert [strip(m) for m in _jsonl(tmp_path / "prio" / "metrics.jsonl")] == \
        [strip(m) for m in _jsonl(tmp_path / "plain" / "metrics.jsonl")]


def test_staged_transitions_are_scored_and_stored_together(tmp_path, monkeypatch):
    """--stage-transitions N: the new transitions reach the buffer N at a time (and before every
    label round, and at the end), scored in one batch by the reward model of that moment; the
    update budget and the label rounds are those of the unstaged run, nothing is lost, and every
    stored reward is the final model's reward of its frame."""
    import replay

    base = TINY + ["--total-steps", "600", "--max-feedback", "48"]
    plain = rapid.main(base + ["--run-dir", str(tmp_path / "plain")])
    sizes = []
    add = replay.ReplayBuffer.add

    def added(self, obs, *rest, **kw):
        sizes.append(len(obs))
        return add(self, obs, *rest, **kw)

    monkeypatch.setattr(replay.ReplayBuffer, "add", added)
    args = rapid.parse_args(base + ["--run-dir", str(tmp_path / "staged"), "--stage-transitions", "16"])
    trainer = rapid.Trainer(args)
    staged = trainer.train()
    assert staged["complete"] and staged["env_steps"] == 600
    assert staged["sac_updates"] == plain["sac_updates"] > 0 and staged["label_rounds"] == plain["label_rounds"]
    # 2 envs a step: writes of 16 (8 steps), shorter ones only where a label round or the end flushed
    assert sum(sizes) == 600 and sizes.count(16) >= 30 and max(sizes) == 16 and len(sizes) < 600 // 2
    config = json.loads((tmp_path / "staged" / "config.json").read_text())
    assert config["speed"]["stage_transitions"] == 16 and config["stage_transitions"] == 16
    buf = trainer.buffer
    assert len(buf) == 600 and trainer.stage.count == 0
    torch.testing.assert_close(buf.reward[:len(buf)], trainer.ensemble.reward(buf.images[:len(buf)]),
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="use the buffer itself"):
        replay.TransitionStage(1)


def test_act_on_host_in_the_loop(tmp_path, monkeypatch):
    """--act-on-host: the CPU backend's steps are acted on by the host copy of the actor (the
    weights of two update calls ago); the run keeps the plain run's budget of updates and label
    rounds and records the setting; the warp backend, whose observations stay on the GPU, is
    refused."""
    import sac as sac_module

    base = TINY + ["--total-steps", "600", "--max-feedback", "48"]
    plain = rapid.main(base + ["--run-dir", str(tmp_path / "plain")])
    calls, acts = [], []
    host_actor, act = sac_module.SAC.host_actor, sac_module.SAC.act

    def counted(self):
        calls.append(self._publishes)
        return host_actor(self)

    def acted(self, obs, deterministic=False):
        acts.append(type(obs))
        return act(self, obs, deterministic)

    monkeypatch.setattr(sac_module.SAC, "host_actor", counted)
    monkeypatch.setattr(sac_module.SAC, "act", acted)
    out = rapid.main(base + ["--run-dir", str(tmp_path / "host"), "--act-on-host"])
    assert out["complete"] and out["env_steps"] == 600
    assert out["sac_updates"] == plain["sac_updates"] > 0 and out["label_rounds"] == plain["label_rounds"]
    # every policy step after the seed phase (200 of the 300 iterations of 2 envs) acted on numpy
    # observations with the host copy, from published weights once the updates had begun
    assert len(calls) == len(acts) >= 190 and set(acts) == {np.ndarray} and max(calls) > 2
    config = json.loads((tmp_path / "host" / "config.json").read_text())
    assert config["speed"]["act_on_host"] is True
    assert json.loads((tmp_path / "plain" / "config.json").read_text())["speed"]["act_on_host"] is False
    if importlib.util.find_spec("mujoco_warp") is not None:
        with pytest.raises(SystemExit, match="needs --backend mujoco"):
            rapid.Trainer(rapid.parse_args(base + ["--run-dir", str(tmp_path / "warp"), "--act-on-host",
                                                   "--backend", "warp"]))
