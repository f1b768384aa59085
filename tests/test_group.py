"""Tests of train/group.py: several rapid.py runs in one process, their training envs one batch.
Real MuJoCo, real trainers, real threads; the members are compared with the same commands run
alone."""

import json
import pathlib
import sys
import threading

import gymnasium
import numpy as np
import pytest

import franka_pref_envs  # noqa: F401

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
import group  # noqa: E402
import rapid  # noqa: E402
import sweep  # noqa: E402

TINY = ["--env", "FrankaPushButton-v0", "--num-envs", "2", "--total-steps", "600", "--seed-steps", "200",
        "--query-every", "200", "--pairs-per-round", "8", "--eval-every", "200", "--eval-episodes", "2",
        "--batch-size", "32", "--hidden", "32", "--device", "cpu", "--no-tensorboard", "--config", "C5",
        "--update-cap", "4"]
PRIVILEGED = TINY + ["--reward", "privileged"]


def records(run: pathlib.Path, name: str = "metrics.jsonl") -> list[dict]:
    """A run's jsonl records without the wall-clock fields."""
    out = []
    for line in (run / name).read_text().splitlines():
        rec = json.loads(line)
        for k in ("wall_s", "time"):
            rec.pop(k, None)
        out.append(rec)
    return out


def test_group_seeds_give_each_group_the_initial_states_of_an_env_alone():
    big = gymnasium.make_vec("FrankaSoccer-v0", num_envs=6)
    obs, info = big.reset(options={"group_seeds": [4, 9, 4]})
    for k, seed in enumerate([4, 9, 4]):
        alone = gymnasium.make_vec("FrankaSoccer-v0", num_envs=2)
        o, i = alone.reset(seed=seed)
        assert np.array_equal(o, obs[2 * k:2 * k + 2])
        assert np.array_equal(i["progress"], info["progress"][2 * k:2 * k + 2])
        alone.close()
    assert not np.array_equal(obs[0:2], obs[2:4]) and np.array_equal(obs[0:2], obs[4:6])
    with pytest.raises(ValueError, match="do not split 6 envs"):
        big.reset(options={"group_seeds": [1, 2, 3, 4]})
    with pytest.raises(TypeError, match="not both"):
        big.reset(seed=1, options={"group_seeds": [1, 2]})
    big.close()


@pytest.mark.parametrize("extra", [[], ["--act-on-host"]], ids=["plain", "act-on-host"])
def test_members_make_the_runs_they_make_alone(tmp_path, extra):
    """Without a camera (the privileged reward) a member's run on the CPU is the same command's
    run alone, number for number, at every place in the group; members of one seed too; also
    with the policy acting on the host from published weights (``--act-on-host``)."""
    seeds = [1, 0, 1]
    for s in sorted(set(seeds)):
        rapid.main(PRIVILEGED + extra + ["--seed", str(s), "--run-dir", str(tmp_path / f"alone{s}")])
    argv = []
    for i, s in enumerate(seeds):
        argv += ["--run", f"--seed {s} --run-dir {tmp_path / f'm{i}'}"]
    results = group.main(argv + ["--", *PRIVILEGED, *extra])
    assert group.group_exit_code(results) == 0
    for i, s in enumerate(seeds):
        member, alone = tmp_path / f"m{i}", tmp_path / f"alone{s}"
        assert records(member) == records(alone) and len(records(member)) == 3
        summary = json.loads((member / "summary.json").read_text())
        assert summary["complete"] and summary["group"]["size"] == 3 and summary["group"]["index"] == i
        config = json.loads((member / "config.json").read_text())
        assert config["group"]["run_dirs"][i] == str(member) and config["group"]["envs_in_batch"] == 6
        assert config["speed"]["act_on_host"] is bool(extra)
        start = [e for e in records(member, "events.jsonl") if e["event"] == "start"][0]
        assert start["num_envs"] == 2 and start["group"]["index"] == i


def test_learned_reward_members_of_different_configurations(tmp_path):
    """Members may differ in everything but the batch of training envs: here C5 and C3 on
    learned rewards; each labels, trains and evaluates as its configuration does alone."""
    alone = tmp_path / "alone"
    rapid.main(TINY + ["--config", "C3", "--seed", "2", "--run-dir", str(alone)])
    results = group.main(["--run", f"--seed 0 --run-dir {tmp_path / 'c5'}",
                          "--run", f"--config C3 --seed 2 --run-dir {tmp_path / 'c3'}", "--", *TINY])
    assert [r["complete"] for r in results] == [True, True]
    c3 = json.loads((tmp_path / "c3" / "summary.json").read_text())
    ref = json.loads((alone / "summary.json").read_text())
    for key in ("env_steps", "labeler_calls", "vlm_calls", "labels", "label_rounds", "evaluations"):
        assert c3[key] == ref[key], key
    assert json.loads((tmp_path / "c3" / "config.json").read_text())["stability"] is False
    assert json.loads((tmp_path / "c5" / "config.json").read_text())["stability"] is True
    assert (tmp_path / "c5" / "labels.jsonl").exists() and (tmp_path / "c3" / "labels.jsonl").exists()


def test_a_member_that_ends_early_leaves_and_the_others_go_on(tmp_path):
    """A shorter member and one stopped at once by --max-wall-s leave the batch; the member
    that goes on is still the run it makes alone; the stopped one resumes in a new group, beside
    a fresh member."""
    rapid.main(PRIVILEGED + ["--seed", "3", "--run-dir", str(tmp_path / "alone")])
    results = group.main(["--run", f"--seed 3 --run-dir {tmp_path / 'long'}",
                          "--run", f"--seed 4 --total-steps 200 --run-dir {tmp_path / 'short'}",
                          "--run", f"--seed 5 --max-wall-s 0 --run-dir {tmp_path / 'stopped'}",
                          "--", *PRIVILEGED])
    assert [r["env_steps"] for r in results] == [600, 200, 0]
    assert [r["exit_code"] for r in results] == [0, 0, 3] and group.group_exit_code(results) == 3
    assert records(tmp_path / "long") == records(tmp_path / "alone")
    assert (tmp_path / "stopped" / "checkpoint.pt").exists()
    # summary.json counts who really stepped beside each member: all three at the first call (the
    # reset), then two until the short one left, then the long one alone
    share = [json.loads((tmp_path / d / "summary.json").read_text())["group"] for d in ("long", "short", "stopped")]
    c_long, c_short, c_stop = (g["batch_calls"] for g in share)
    assert c_stop == 1 and c_stop < c_short < c_long
    expect = lambda c: round((3 * c_stop + 2 * (min(c, c_short) - c_stop) + max(c - c_short, 0)) / c, 3)  # noqa: E731
    assert [g["members_stepping_mean"] for g in share] == [expect(c_long), expect(c_short), 3.0]
    assert all(g["size"] == 3 for g in share)

    results = group.main(["--run", f"--resume {tmp_path / 'stopped'} --max-wall-s 600",
                          "--run", " ".join(PRIVILEGED) + f" --seed 6 --run-dir {tmp_path / 'fresh'}"])
    assert [(r["env_steps"], r["complete"]) for r in results] == [(600, True), (600, True)]
    events = records(tmp_path / "stopped", "events.jsonl")
    resumed = [e for e in events if e["event"] == "resume"]
    assert resumed and resumed[0]["env_steps"] == 0 and resumed[0]["group"]["size"] == 2


def test_members_must_share_the_batch(tmp_path):
    with pytest.raises(SystemExit, match="--num-envs"):
        group.main(["--run", "--num-envs 4", "--run", "", "--", *PRIVILEGED])
    with pytest.raises(SystemExit, match="--env"):
        group.main(["--run", "--env FrankaSoccer-v0", "--run", "", "--", *PRIVILEGED])
    with pytest.raises(SystemExit, match="share a run directory"):
        group.main(["--run", f"--run-dir {tmp_path / 'x'}", "--run", f"--seed 1 --run-dir {tmp_path / 'x'}",
                    "--", *PRIVILEGED])
    with pytest.raises(SystemExit, match="--fast-numerics"):
        group.main(["--run=--fast-numerics", "--run", "", "--", *PRIVILEGED])
    with pytest.raises(SystemExit, match="--root goes with --seeds"):
        group.main(["--root", str(tmp_path)])


def test_seeds_and_root_name_the_members(tmp_path):
    results = group.main(["--seeds", "0", "1", "--root", str(tmp_path), "--", *PRIVILEGED, "--total-steps", "200"])
    assert [r["complete"] for r in results] == [True, True]
    for s in (0, 1):
        config = json.loads((tmp_path / f"FrankaPushButton-v0-C5-s{s}" / "config.json").read_text())
        assert config["seed"] == s and config["group"]["size"] == 2


def test_profile_window_of_a_group_lands_in_member_zero(tmp_path):
    """--profile-steps: one profiler for the process, driven by member 0's env steps; its files and
    event in member 0's run only, and the members' runs still complete (on the CPU: no GPU events,
    so no gpu_overlap)."""
    results = group.main(["--seeds", "0", "1", "--root", str(tmp_path), "--profile-steps", "200:230", "--",
                          *PRIVILEGED, "--total-steps", "300"])
    assert [r["complete"] for r in results] == [True, True]
    first, second = tmp_path / "FrankaPushButton-v0-C5-s0", tmp_path / "FrankaPushButton-v0-C5-s1"
    assert (first / "profile.txt").exists() and (first / "profile.json.gz").exists()
    assert not (second / "profile.txt").exists()
    prof = [e for e in records(first, "events.jsonl") if e["event"] == "profile"]
    assert len(prof) == 1 and 200 <= prof[0]["from_steps"] < 230 <= prof[0]["to_steps"] and "gpu_overlap" not in prof[0]
    assert "aten::" in (first / "profile.txt").read_text()
    with pytest.raises(SystemExit):
        group.main(["--seeds", "0", "--profile-steps", "300:100", "--", *PRIVILEGED])


def test_out_of_step_calls_are_an_error_not_a_hang():
    """Two members asking the batch for different things at once (reset and step) get
    ``OutOfStep``, each in its own thread, instead of waiting for ever."""
    env = gymnasium.make_vec("FrankaPushButton-v0", num_envs=4)
    turns = group.Turns(2, own_random_streams=False)
    shared = group.SharedEnv(env, 2, 2, turns)
    parts = [group.EnvSlice(shared, k) for k in range(2)]
    errors = []

    def member(k, first_call):
        try:
            turns.start(k)
            first_call(parts[k])
        except group.OutOfStep as exc:
            errors.append((k, str(exc)))
        finally:
            turns.finish(k, [shared])

    threads = [threading.Thread(target=member, args=(0, lambda p: p.reset(seed=0))),
               threading.Thread(target=member, args=(1, lambda p: p.step(np.zeros((2, 8), np.float32))))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not any(t.is_alive() for t in threads)
    assert sorted(k for k, _ in errors) == [0, 1] and "at once" in errors[0][1] + errors[1][1]
    env.close()


def test_sweep_together_runs_groups_and_keeps_the_rules(tmp_path, capsys):
    extra = PRIVILEGED[2:] + ["--total-steps", "200"]   # without --env: the sweep sets each run's task
    extra.remove("--config"), extra.remove("C5")
    cut = extra.index("--num-envs")
    presets = extra[:cut] + extra[cut + 2:]     # the presets' env counts: C5's 50 and C1's one keep apart
    lines = sweep.main(["--root", str(tmp_path), "--tasks", "FrankaPushButton-v0", "FrankaSoccer-v0",
                        "--configs", "C5", "C1", "--seeds", "0", "1", "--together", "2", "--dry-run", "--", *presets])
    assert len(lines) == 4 and all(line.startswith("[new new] python train/group.py --run ") for line in lines)
    assert "FrankaPushButton-v0-C5-s0" in lines[0] and "FrankaPushButton-v0-C5-s1" in lines[0]
    assert "FrankaPushButton-v0-C1-s0" in lines[1] and "FrankaPushButton-v0-C1-s1" in lines[1]

    runs = ["--root", str(tmp_path), "--tasks", "FrankaPushButton-v0", "--configs", "C5", "--seeds", "0", "1", "2",
            "--together", "2", "--jobs", "1"]
    results = sweep.main(runs + ["--", *extra])
    assert {k: v["returncode"] for k, v in results.items()} == {f"FrankaPushButton-v0-C5-s{s}": 0 for s in (0, 1, 2)}
    logs = sorted(p.name for p in (tmp_path / "logs").iterdir())
    assert "group-FrankaPushButton-v0-C5-s0-x2.log" in logs and "FrankaPushButton-v0-C5-s2.log" in logs
    config = json.loads((tmp_path / "FrankaPushButton-v0-C5-s1" / "config.json").read_text())
    assert config["group"]["size"] == 2 and config["group"]["index"] == 1
    again = sweep.main(runs + ["--", *extra])
    assert {v["state"] for v in again.values()} == {"done"}


def test_a_batch_that_stands_still_exits_with_the_threads_stacks(tmp_path):
    """--stall-s: a member held up (here a labeller answering every request after 5 s) keeps
    the others from stepping; past the limit the process prints every thread's stack and exits
    with EXIT_STALLED instead of holding the machine."""
    import subprocess

    cmd = [sys.executable, str(TRAIN / "group.py"), "--stall-s", "3",
           "--run", f"--seed 0 --oracle-latency 5 --run-dir {tmp_path / 'slow'}",
           "--run", f"--seed 1 --run-dir {tmp_path / 'other'}", "--", *TINY]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == group.EXIT_STALLED, proc.stderr[-2000:]
    assert "not stepped for 3 s" in proc.stderr and "member-0" not in proc.stdout
    assert "Thread 0x" in proc.stderr and "in label" in proc.stderr


def test_compiled_members_on_the_fast_schedule(tmp_path, monkeypatch):
    """Members whose SAC updates are compiled (torch.compile in each member's thread, as on
    CUDA; here the CPU's aot_eager backend) and overlapped (``--fast-schedule``): each thread is
    prepared for inductor's thread-local state before its loop starts, every frame dynamo tried
    compiled, and both runs finish."""
    import fast
    import torch
    from torch._dynamo.utils import counters

    # a fresh process's compile caches: earlier tests' SAC instances (same code objects) would count
    # toward dynamo's recompile limit, which group.py raises for its own K members only
    torch._dynamo.reset()

    prepared = []
    real = fast.prepare_thread
    monkeypatch.setattr(fast, "prepare_thread", lambda: prepared.append(threading.current_thread().name) or real())
    before = dict(counters["frames"])
    speed = {"compile": True, "compile_backend": "aot_eager", "compile_optimizer": True}
    results = group.main(["--run", f"--seed 0 --run-dir {tmp_path / 'a'}", "--run", f"--seed 1 --run-dir {tmp_path / 'b'}",
                          "--", *TINY, "--fast-schedule", "--total-steps", "400"], speed=speed)
    assert [(r["complete"], r["env_steps"]) for r in results] == [(True, 400), (True, 400)]
    assert all(r["sac_updates"] > 0 for r in results)
    assert sorted(prepared) == ["member-0", "member-1"]
    tried = counters["frames"]["total"] - before.get("total", 0)
    assert tried > 0 and counters["frames"]["ok"] - before.get("ok", 0) == tried
    for d in ("a", "b"):
        rec = json.loads((tmp_path / d / "config.json").read_text())["speed"]
        assert rec["compile"] and rec["overlap_updates"] and rec["compile_backend"] == "aot_eager"


def test_stacked_updates_group_runs_its_members_schedules(tmp_path):
    """``--stacked-updates``: the members' SAC updates as one StackedSAC (train/stacked_sac.py).
    Each member still labels, trains its reward and evaluates as alone, and makes the same number
    of SAC updates as its run alone (the numbers differ: one batched update rounds otherwise and the
    round draws from one generator); members of different schedules, or without the updates queued
    before the env step, are refused."""
    fast_tiny = TINY + ["--fast-schedule"]
    rapid.main(fast_tiny + ["--seed", "1", "--run-dir", str(tmp_path / "alone")])
    results = group.main(["--stacked-updates", "--run", f"--seed 0 --run-dir {tmp_path / 'm0'}",
                          "--run", f"--seed 1 --run-dir {tmp_path / 'm1'}", "--", *fast_tiny])
    assert group.group_exit_code(results) == 0
    ref = json.loads((tmp_path / "alone" / "summary.json").read_text())
    for m in ("m0", "m1"):
        summary = json.loads((tmp_path / m / "summary.json").read_text())
        assert summary["complete"]
        for key in ("env_steps", "sac_updates", "labels", "label_rounds", "evaluations"):
            assert summary[key] == ref[key], (m, key)
    # the members' own networks moved (their checkpoints hold trained, differing actors)
    import torch
    a0, a1 = (torch.load(tmp_path / m / "checkpoint.pt", weights_only=False)["sac"] for m in ("m0", "m1"))
    assert not torch.equal(a0["actor"]["net.0.weight"], a1["actor"]["net.0.weight"])
    assert a0["actor_opt"]["state"][0]["exp_avg"].shape == a0["actor"]["net.0.weight"].shape
    with pytest.raises(SystemExit, match="fast-schedule"):
        group.main(["--stacked-updates", "--run", f"--seed 0 --run-dir {tmp_path / 'x0'}",
                    "--run", f"--seed 1 --run-dir {tmp_path / 'x1'}", "--", *TINY, "--no-fast-schedule"])
    with pytest.raises(SystemExit, match="schedules differ"):
        group.main(["--stacked-updates", "--run", f"--seed 0 --run-dir {tmp_path / 'y0'}",
                    "--run", f"--seed 1 --update-cap 2 --run-dir {tmp_path / 'y1'}", "--", *fast_tiny])
