"""The pieces of the GPU training path, on the CPU (CI has no GPU): the host-side episode
clock, row selection for numpy and tensors, tensor-in/tensor-out acting, buffer inputs that are
already tensors, bfloat16 reward inference, the backend choice and the phase timers."""

import pathlib
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
torch.set_num_threads(1)
import common  # noqa: E402
import fast  # noqa: E402
from replay import ReplayBuffer  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
from sac import SAC, SACConfig, EpisodeClock, random_actions, take_rows  # noqa: E402


def test_episode_clock_matches_the_real_env():
    """The host count of NextStep autoresets agrees with the env's own truncation flags."""
    gym = pytest.importorskip("gymnasium")
    import franka_pref_envs  # noqa: F401

    env = gym.make_vec("FrankaPushButton-v0", num_envs=3, max_episode_steps=4)
    env.reset(seed=0)
    clock = EpisodeClock(3, env.unwrapped.max_episode_steps)
    pattern = []
    for _ in range(11):
        _, _, term, trunc, info = env.step(np.zeros((3, 8), np.float32))
        pending = clock.step(info).copy()
        clock.check(term, trunc)                     # raises on any disagreement
        pattern.append(bool(pending[0]))
    # 4 steps, then one reset step, repeated: done after steps 4 and 9
    assert pattern == [False, False, False, True, False, False, False, False, True, False, False]
    env.close()


def test_episode_clock_ignores_physics_resets_and_catches_disagreement():
    clock = EpisodeClock(2, max_steps=3)
    clock.step({})
    clock.step({"physics_reset": torch.tensor([True, False])})   # a blow-up: the episode clock runs on
    assert clock.step({}).tolist() == [True, True]
    with pytest.raises(RuntimeError, match="bookkeeping"):
        clock.check(np.zeros(2, bool), np.zeros(2, bool))


def test_episode_clock_keys_name_each_episode_once():
    clock = EpisodeClock(2, max_steps=3)
    seen = [clock.keys.tolist()]
    for _ in range(8):                     # 3 steps, one reset step, 3 steps, one reset step
        clock.step({})
        seen.append(clock.keys.tolist())
    # the keys the next step's transitions are stored with: they change with the reset step (whose
    # transition is not kept), so the next kept one is the new episode's; env i's episodes are
    # i, i + 2, i + 4, ...
    assert seen == [[0, 1]] * 4 + [[2, 3]] * 4 + [[4, 5]]
    clock.reset()
    assert clock.keys.tolist() == [6, 7]   # a reset of every env starts new episodes too
    assert EpisodeClock(2, 3, first_key=10).keys.tolist() == [10, 11]


def test_take_rows_numpy_and_tensors():
    keep = np.array([True, False, True])
    a, t = np.arange(6).reshape(3, 2), torch.arange(3)
    ra, rt = take_rows(keep, a, t)
    assert ra.tolist() == [[0, 1], [4, 5]] and rt.tolist() == [0, 2]
    same_a, same_t = take_rows(np.ones(3, bool), a, t)
    assert same_a is a and same_t is t                # all kept: no copies


def test_acting_and_storing_stay_in_the_input_type():
    agent = SAC(5, 8, SACConfig(hidden=16, batch_size=4))
    obs_t = torch.randn(3, 5)
    act_t = agent.act(obs_t)
    assert torch.is_tensor(act_t) and act_t.shape == (3, 8) and act_t.abs().max() <= 1
    assert isinstance(agent.act(obs_t.numpy()), np.ndarray)
    rnd = random_actions(3, 8, obs_t, np.random.default_rng(0))
    assert torch.is_tensor(rnd) and rnd.min() >= -1 and rnd.max() <= 1
    assert isinstance(random_actions(3, 8, obs_t.numpy(), np.random.default_rng(0)), np.ndarray)
    buf = ReplayBuffer(4, 5, 8, image_shape=(8, 8, 3))
    imgs = torch.randint(0, 256, (3, 8, 8, 3), dtype=torch.uint8)
    for _ in range(2):   # 6 entries into 4 slots: the second add wraps
        buf.add(obs_t, act_t, torch.ones(3), obs_t, torch.zeros(3, dtype=torch.bool), images=imgs,
                progress=torch.full((3,), 0.5), success=torch.ones(3, dtype=torch.bool))
    assert len(buf) == 4 and buf.pos == 2 and float(buf._size_t) == 4
    assert torch.equal(buf.images[0], imgs[1]) and torch.equal(buf.images[3], imgs[0])
    assert buf.success.all() and torch.allclose(buf.progress, torch.full((4,), 0.5))


@pytest.mark.parametrize("gemm", [False, True], ids=["convolutions", "gemm"])
def test_bf16_inference_is_close_to_float32(gemm):
    ens = RewardEnsemble(3, 64, seed=0, reward_convs="gemm" if gemm else "auto")
    imgs = torch.randint(0, 256, (6, 64, 64, 3), dtype=torch.uint8)
    torch.nn.init.normal_(ens.net.head_w, std=1.0)   # heads with real weight, so rewards are not all ~0
    r32 = ens.reward(imgs)
    ens.bf16_inference = True
    r16 = ens.reward(imgs)
    assert r16.dtype == torch.float32
    assert (r16 - r32).abs().max() < 0.02 and r32.std() > 0.01


def test_backend_choice():
    cpu = torch.device("cpu")
    assert common.resolve_backend("auto", cpu) == "mujoco"
    assert common.resolve_backend("mujoco", cpu) == "mujoco"
    with pytest.raises(SystemExit):
        common.resolve_backend("vulkan", cpu)


def test_timers_accumulate():
    timers = fast.Timers(["a"], "cpu", sync=True)
    for _ in range(2):
        with timers("a"):
            sum(range(1000))
    with timers("b"):
        pass
    assert timers.totals["a"] > 0 and "b" in timers.totals and set(timers.rounded()) == {"a", "b"}


def test_bench_script_reports_every_part(tmp_path):
    import json

    import bench

    out = tmp_path / "bench.jsonl"
    rows = bench.main(["--device", "cpu", "--parts", "sac,reward,reward_train,env,labels,pool", "--label-rounds", "3",
                       "--updates", "2", "--repeats", "1", "--relabel-images", "8", "--train-pairs", "8",
                       "--candidates", "64", "--num-envs", "4", "--env-counts", "2", "--env-steps", "3",
                       "--profile-dir", str(tmp_path / "prof"), "--out", str(out)])
    parts = [r["part"] for r in rows]
    tables = sorted(p.name for p in (tmp_path / "prof").iterdir())
    assert tables == ["reward_train_eager.txt", "sac_eager.txt"]
    assert "aten::addmm" in (tmp_path / "prof" / "sac_eager.txt").read_text()
    assert parts[0] == "device" and {"sac", "reward", "reward_train", "env", "labels", "pool"} <= set(parts)
    assert all(r["ms_per_update"] > 0 for r in rows if r["part"] == "sac")
    env = next(r for r in rows if r["part"] == "env")
    assert env["backend"] == "mujoco" and env["step_ms_synced"] > 0 and env["render_ms"] > 0
    assert [json.loads(x)["part"] for x in out.read_text().splitlines()] == parts


def test_bench_reward_rounds_part_times_growing_rounds_padded_and_not():
    """reward_rounds: real ensembles trained over growing rounds, padded and unpadded, each
    round's held-out check, 5 epochs and the stability-style scoring timed."""
    import bench

    rows = bench.main(["--device", "cpu", "--parts", "reward_rounds", "--rounds", "3", "--round-pairs", "5"])
    got = [r for r in rows if r["part"] == "reward_rounds"]
    assert [r["variant"] for r in got] == ["padded", "unpadded"]
    assert all(r["rounds"] == 3 and r["round_pairs"] == 5 and r["total_s"] > 0 for r in got)
    assert all(abs(r["first_half_s"] + r["second_half_s"] - r["total_s"]) < 0.01 for r in got)
    assert not got[0]["cudnn_benchmark"]           # the CPU has no cuDNN to tune
    with pytest.raises(SystemExit, match="at least 1"):
        bench.main(["--device", "cpu", "--parts", "reward_rounds", "--rounds", "0"])


def test_bench_sac_streams_part_times_each_agent_count():
    """sac_streams: real SAC agents with their own buffers, serial and queued per agent; on the CPU
    queueing runs the updates inline, so both orders do the same work (and every agent trains)."""
    import bench

    rows = bench.main(["--device", "cpu", "--parts", "sac_streams", "--stream-members", "2,1",
                       "--updates", "50", "--repeats", "1", "--batch-size", "32"])
    got = [r for r in rows if r["part"] == "sac_streams"]
    assert [r["agents"] for r in got] == [1, 2] and all(r["updates_per_agent"] == 2 for r in got)
    assert all(r["serial_ms_per_round"] > 0 and r["streams_ms_per_round"] > 0 for r in got)
    assert got[0]["streams_vs_m_alone"] > 0 and got[1]["streams_speedup"] > 0
    assert "one_agent_m_rows_ms_per_round" not in got[0] and got[1]["one_agent_m_rows_ms_per_round"] > 0
    assert all(r["stacked_ms_per_round"] > 0 and r["stacked_speedup"] > 0 for r in got)   # StackedSAC of m
    with pytest.raises(SystemExit, match="agent counts"):
        bench.main(["--device", "cpu", "--parts", "sac_streams", "--stream-members", "0"])


def test_bench_loop_part_runs_each_flag_set(tmp_path):
    """The loop part: one real rapid.py C5 run per --loop-variants flag set, in one process, with
    bench's SpeedConfig settings and profiler window."""
    import json

    import bench

    runs = tmp_path / "runs"
    rows = bench.main(["--device", "cpu", "--parts", "loop", "--loop-steps", "500", "--seed-steps", "200",
                       "--num-envs", "2", "--replay-capacity", "2000", "--no-loop-sync",
                       "--loop-variants", "--batch-size 32;--batch-size 32 --fast-schedule",
                       "--speed", "relabel_batch=128", "--profile-steps", "300:310", "--loop-run-dir", str(runs)])
    loops = [r for r in rows if r["part"] == "loop"]
    # the SpeedConfig fields bench sets (rapid.py has no flag for them) reach each run's config.json
    for i, r in enumerate(loops):
        assert r["speed"] == {"relabel_batch": 128, "profile_steps": "300:310"} and r["run_dir"] == str(runs / f"loop_{i}")
        speed = json.loads((runs / f"loop_{i}" / "config.json").read_text())["speed"]
        assert speed["relabel_batch"] == 128 and speed["overlap_updates"] == (i == 1)
        assert (runs / f"loop_{i}" / "profile.txt").read_text().startswith("env steps 300..310")
    assert [r["flags"] for r in loops] == ["--batch-size 32", "--batch-size 32 --fast-schedule"]
    assert all(r["env_steps"] == 500 and r["backend"] == "mujoco" and not r["sync_timers"] for r in loops)
    assert loops[0]["sac_updates"] == loops[1]["sac_updates"] > 0   # the same update budget
    assert loops[0]["steps_per_s_after_first_labelling"] > 0


def test_bench_loop_projects_a_c1_run_to_full_length(tmp_path):
    """--loop-config C1 runs the one-env preset; its row projects the run's wall clock to
    --project-steps from the run's own files (its label rounds priced at the synchronised copy's). Projected to its own length the projection gives
    back the run's wall clock; to a longer run it grows with the label rounds' quadratic training."""
    import json

    import bench

    runs = tmp_path / "runs"
    rows = bench.main(["--device", "cpu", "--parts", "loop", "--loop-config", "C1", "--loop-steps", "400",
                       "--seed-steps", "200", "--replay-capacity", "2000", "--project-steps", "5000",
                       "--loop-variants", "--query-every 100 --batch-size 32 --eval-episodes 2 --eval-envs 2",
                       "--loop-run-dir", str(runs)])
    loop, synced = [r for r in rows if r["part"] == "loop"]
    # the free-running row's label rounds are priced at the synchronised run's costs, its own at its own
    assert not loop["sync_timers"] and synced["sync_timers"] and (runs / "loop_1_sync" / "summary.json").exists()
    assert loop["projection"]["round_costs_from"] == "the synchronised run"
    assert synced["projection"]["round_costs_from"] == "this run"
    assert loop["config"] == "C1" and loop["num_envs"] == 1 and loop["env_steps"] == 400
    config = json.loads((runs / "loop_0" / "config.json").read_text())
    assert config["config"] == "C1" and config["num_envs"] == 1 and config["prompt"] == "two"
    pr = loop["projection"]
    assert pr["reason"] is None and pr["projected_steps"] == 5000 and pr["label_rounds"] == 49   # 200, 300, ..., 5000
    assert pr["projected_s"] == pytest.approx(pr["first_labelling_s"] + pr["steps_s"] + pr["label_rounds_s"] + pr["eval_s"], abs=0.5)
    wall = json.loads((runs / "loop_0" / "summary.json").read_text())["wall_s"]
    own = bench.project_full_run(runs / "loop_0", 400)
    assert own["label_rounds"] == 3 and own["projected_s"] == pytest.approx(wall, rel=0.25)
    assert pr["projected_s"] > 10 * own["projected_s"] * 0.5        # ten times the steps, more rounds on more labels
    # too short for a second label round: no projection, and why
    short = bench.main(["--device", "cpu", "--parts", "loop", "--loop-config", "C2", "--loop-steps", "250",
                        "--seed-steps", "200", "--replay-capacity", "2000", "--no-loop-sync",
                        "--loop-variants", "--batch-size 32 --eval-episodes 2 --eval-envs 2"])
    (row,) = [r for r in short if r["part"] == "loop"]
    assert row["projection"]["projected_s"] is None and "second label round" in row["projection"]["reason"]


def test_projection_fits_a_fixed_and_a_per_pair_cost_to_the_rounds(tmp_path):
    """The label rounds' reward training is projected as a fixed cost per round plus a cost per
    labelled pair, fitted to the short run's rounds after the first: rounds of 0.5 s + 1 ms per
    pair project exactly, rounds of equal cost (a fixed cost only) do not grow with the labels."""
    import json

    import bench

    assert bench.fit_round_cost([80, 120, 160], [0.58, 0.62, 0.66]) == pytest.approx((0.5, 0.001))
    assert bench.fit_round_cost([80, 120], [0.7, 0.6]) == pytest.approx((0.65, 0.0))    # falling: the mean, fixed
    assert bench.fit_round_cost([100, 200], [0.1, 0.5]) == pytest.approx((0.0, 110 / 50_000))  # through the origin
    assert bench.fit_round_cost([40], [0.3]) == (0.3, 0.0)

    def run_dir(name, train_s):
        d = tmp_path / name
        d.mkdir()
        cfg = dict(pairs_per_round=40, query_every=1000, max_feedback=20_000, eval_every=10_000, stability=False)
        (d / "config.json").write_text(json.dumps(cfg))
        (d / "summary.json").write_text(json.dumps(dict(env_steps=4000, wall_s=30.0, device="cpu", evaluations=0,
                                                        env_steps_per_s_after_first_labelling=200.0, timers_s={})))
        events = [dict(event="reward_update", env_steps=1000 * (i + 1), labels_total=40 * (i + 1),
                       labels_valid_total=40 * (i + 1), train_s=train_s(40 * (i + 1)), relabel_s=0.0,
                       relabelled=1000 * (i + 1)) for i in range(4)]
        (d / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
        return d

    linear = bench.project_full_run(run_dir("linear", lambda n: 0.5 + 0.001 * n), 10_000)
    assert linear["label_rounds"] == 10 and linear["reward_train_s_per_round"] == pytest.approx(0.5)
    # rounds 2..10 (the first is in the time to the first labelling) on 80, 120, ..., 400 labels
    assert linear["label_rounds_s"] == pytest.approx(sum(0.5 + 0.001 * 40 * (r + 1) for r in range(1, 10)), abs=0.05)
    flat = bench.project_full_run(run_dir("flat", lambda n: 0.6), 10_000)
    assert flat["reward_train_ms_per_pair"] == 0 and flat["label_rounds_s"] == pytest.approx(9 * 0.6, abs=0.05)
    assert flat["round_costs_from"] == "this run"
    # another run's round costs (the loop part passes the synchronised run's): the rounds priced at
    # them, the steps still this run's own
    costs = bench.round_costs(run_dir("synced", lambda n: 0.1))
    assert costs == pytest.approx({"fixed_train_s": 0.1, "train_s_per_pair": 0.0, "relabel_s_per_image": 0.0})
    priced = bench.project_full_run(tmp_path / "flat", 10_000, costs=costs, costs_from="the synchronised run")
    assert priced["label_rounds_s"] == pytest.approx(9 * 0.1, abs=0.05) and priced["round_costs_from"] == "the synchronised run"
    assert priced["steps_s"] == flat["steps_s"] and priced["first_labelling_s"] == flat["first_labelling_s"]
    one = run_dir("one", lambda n: 0.1)
    first = (one / "events.jsonl").read_text().splitlines()[0]
    (one / "events.jsonl").write_text(first + "\n")            # a first round only: nothing to price with
    assert bench.round_costs(one) is None


def test_code_digest_follows_the_source(tmp_path):
    """config.json's code_sha256 names the code even without git (an archived copy): the same
    for the same files, different once a file changes."""
    import shutil
    import subprocess

    root = pathlib.Path(__file__).resolve().parents[1]
    for sub in ("train", "franka_pref_envs"):
        shutil.copytree(root / sub, tmp_path / sub, ignore=shutil.ignore_patterns("__pycache__"))
    probe = "import sys; sys.path.insert(0, 'train'); import common; print(common.code_version()['code_sha256'])"

    def digest():
        return subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                              check=True).stdout.strip()

    assert digest() == common.code_digest() and len(digest()) == 16
    with open(tmp_path / "train" / "sac.py", "a") as f:
        f.write("\n# changed\n")
    assert digest() != common.code_digest()


def test_evaluate_matches_a_step_by_step_reference():
    """evaluate() reads nothing back before the episode length; its success / success_final /
    final_progress equal a plain per-step reference on the same seeded episodes (3 episodes on 2
    envs: two rounds, the second only partly counted)."""
    import gymnasium

    import franka_pref_envs  # noqa: F401
    from sac import evaluate

    agent = SAC(33, 8, SACConfig(hidden=16), "cpu")
    env = gymnasium.make_vec("FrankaPushButton-v0", num_envs=2, max_episode_steps=12)
    got = evaluate(agent, env, 3, seed=5)
    ever, final, prog = [], [], []
    for r in range(2):
        obs, _ = env.reset(seed=5 + 2 * r)
        hit = np.zeros(2, bool)
        for _ in range(12):
            obs, _, term, trunc, info = env.step(agent.act(obs, deterministic=True))
            hit |= info["success"]
        assert trunc.all() and not term.any()
        ever += hit.tolist()
        final += info["success"].tolist()
        prog += info["progress"].tolist()
    assert got["episodes"] == 3
    assert got["success"] == np.mean(ever[:3]) and got["success_final"] == np.mean(final[:3])
    assert abs(got["final_progress"] - np.mean(np.float32(prog[:3]))) < 1e-6
    env.close()


def test_queue_depth_is_off_on_the_cpu():
    q = fast.QueueDepth("cpu")
    for _ in range(5):
        q.tick()
    assert q.stats() is None and q.ticks == 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_queue_depth_sees_the_gpu_behind_and_caught_up():
    """Ticks between big queued matmuls: the GPU is behind the host (depth >= 1); ticks after a
    synchronize each: it has caught up (depth 0)."""
    x = torch.randn(4096, 4096, device="cuda")
    behind = fast.QueueDepth("cuda")
    for _ in range(6):
        behind.tick()
        for _ in range(4):
            x = (x @ x).clamp_(-1, 1)
    torch.cuda.synchronize()
    s = behind.stats()
    assert s["ticks"] == 6 and s["max_depth"] >= 2 and s["share_gpu_behind"] >= 0.5
    idle = fast.QueueDepth("cuda")
    for _ in range(4):
        idle.tick()
        torch.cuda.synchronize()
    assert idle.stats()["mean_depth"] == 0.0


def test_card_share_counts_the_processes_on_its_own_card(tmp_path):
    """CardShare asks a real nvidia-smi-like program (a script here: CI has no card) for the
    compute processes, counts those on its card's UUID only, and says why when it cannot."""
    fake = tmp_path / "nvidia-smi"
    fake.write_text("#!/bin/sh\n"
                    "echo 'GPU-ab12cd, 101'\necho 'GPU-AB12CD, 102'\necho 'GPU-ffff00, 103'\necho 'GPU-ab12cd, 102'\n")
    fake.chmod(0o755)
    share = common.CardShare("ab12cd", every_s=0.02, command=str(fake))
    assert share.sample() == 2                      # pids 101 and 102; the other card's 103 is not counted
    import time
    deadline = time.time() + 10
    while len(share.counts) < 3 and time.time() < deadline:
        time.sleep(0.02)
    share.close()
    st = share.stats()
    assert st["samples"] >= 3 and st["max"] == 2 and st["mean"] == 2.0
    broken = tmp_path / "broken-smi"
    broken.write_text("#!/bin/sh\necho 'NVIDIA-SMI has failed' >&2\nexit 9\n")
    broken.chmod(0o755)
    share = common.CardShare("GPU-ab12cd", every_s=60, command=str(broken))
    share.close()
    assert share.stats() == {"samples": 0, "error": "%s exited 9: NVIDIA-SMI has failed" % broken}
    missing = common.CardShare("ab12cd", every_s=60, command=str(tmp_path / "absent"))
    missing.close()
    assert missing.stats()["samples"] == 0 and "absent" in missing.stats()["error"]
    hidden = tmp_path / "hidden-smi"
    hidden.write_text("#!/bin/sh\nexit 0\n")          # a container that sees no process, not even its own
    hidden.chmod(0o755)
    share = common.CardShare("ab12cd", every_s=60, command=str(hidden))
    share.close()
    assert share.stats()["samples"] == 1 and "max" not in share.stats() and "not even this one" in share.stats()["error"]
    cpu = common.CardShare.of(torch.device("cpu"))
    assert cpu.stats() == {"samples": 0, "error": "no CUDA card"}
