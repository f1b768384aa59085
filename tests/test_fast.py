"""train/fast.py: SpeedConfig's defaults per device (CUDA's built without touching a GPU), the two
user-facing switches and where they land (the fields they set, config.json of a real tiny CPU
run), the speed flags gone from rapid.py's --help, and config.json files written before
SpeedConfig (flat speed flags, no switches) still read by --resume and analysis/audit_reward.py."""

import json
import pathlib
import shutil
import sys

import numpy as np
import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "train"))
sys.path.insert(0, str(ROOT / "analysis"))
torch.set_num_threads(1)
import fast  # noqa: E402
import rapid  # noqa: E402
import sac  # noqa: E402
from fast import SpeedConfig  # noqa: E402

OLD_CONFIG = ROOT / "results" / "learning" / "h200_scale_button" / "config.json"

# the speed and benchmark flags that rapid.py had before SpeedConfig (issue 24)
REMOVED = ["--cuda-graphs", "--compile", "--compile-mode", "--compile-optimizer", "--stream-priorities",
           "--cudnn-benchmark", "--reward-convs", "--reward-fused-inference", "--reward-channels-last",
           "--reward-first-layer-channels", "--tf32", "--reward-bf16", "--reward-bf16-training", "--overlap-updates",
           "--overlap-eval", "--overlap-reward", "--sync-timers", "--profile-steps",
           "--relabel-batch", "--drop-images-after-freeze"]
# --async-labels came back on its own (--async-labels / --no-async-labels, the study's background-
# labelling arm): config.json records it flat as `async_labels` (None unless given) beside speed's field
FLAGS_BEFORE = 117     # `python train/rapid.py --help` lines starting with "  --" before SpeedConfig

TINY = ["--env", "FrankaOpenDrawer-v0", "--num-envs", "2", "--seed-steps", "200", "--query-every", "100",
        "--pairs-per-round", "8", "--query-pool", "200", "--eval-every", "300", "--eval-episodes", "2",
        "--batch-size", "32", "--first-updates", "5", "--updates-per-step", "0.25", "--total-steps", "400",
        "--max-feedback", "16", "--replay-capacity", "2000", "--reward-epochs", "2", "--device", "cpu",
        "--no-progress-bar", "--no-tensorboard", "--labeler", "oracle", "--oracle-rule", "progress"]


def test_defaults_per_device_without_touching_cuda():
    cpu = SpeedConfig.for_device(torch.device("cpu"))
    cuda = SpeedConfig.for_device(torch.device("cuda"))    # builds on a machine without a GPU
    assert not torch.cuda.is_initialized()
    # CUDA: the measured best of docs/performance.md, no flag needed
    assert cuda.cuda_graphs and cuda.compile and cuda.compile_optimizer and cuda.stream_priorities
    assert cuda.cudnn_benchmark and cuda.reward_fused_inference and cuda.relabel_batch == 4096
    assert cuda.reward_fixed_shapes and not cpu.reward_fixed_shapes
    assert cuda.compile_mode == "default" and cuda.reward_convs == "auto" and not cuda.reward_channels_last
    # the CPU: eager (no graphs, no compiling), per-member convolutions (auto), batches of 256
    assert not (cpu.cuda_graphs or cpu.compile or cpu.stream_priorities or cpu.cudnn_benchmark
                or cpu.reward_fused_inference)
    assert cpu.relabel_batch == 256 and cpu.reward_convs == "auto"
    for s in (cpu, cuda):   # what changes numerics or the schedule is off unless asked for
        assert not (s.tf32 or s.reward_bf16 or s.reward_bf16_training)
        assert not (s.overlap_updates or s.overlap_eval or s.overlap_reward or s.async_labels)
        assert s.drop_images_after_freeze and not s.sync_timers and s.profile_steps is None
    assert SpeedConfig.for_device("cuda:1") == cuda
    # every field has its docstring in the source (one per field, CleanRL's Args style)
    src = (ROOT / "train" / "fast.py").read_text()
    for name in fast.field_names():
        line = next(x for x in src.splitlines() if x.strip().startswith(f"{name}:"))
        after = src.split(line, 1)[1].lstrip()
        assert after.startswith('"""'), name


@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_the_two_switches_map_to_their_fields(device):
    base = SpeedConfig.for_device(device)
    num = SpeedConfig.for_device(device, fast_numerics=True)
    sched = SpeedConfig.for_device(device, fast_schedule=True)
    changed = lambda s: {k for k, v in s.record().items() if v != base.record()[k]}  # noqa: E731
    assert changed(num) == {"tf32", "reward_bf16_training"} == set(fast.NUMERICS_FIELDS)
    assert changed(sched) == {"overlap_updates", "overlap_eval", "async_labels"} == set(fast.SCHEDULE_FIELDS)
    assert not sched.overlap_reward                  # measured no faster: set from bench.py only
    both = SpeedConfig.for_device(device, True, True, overlap_eval=False, compile_mode="max-autotune-no-cudagraphs")
    assert both.tf32 and both.overlap_updates and not both.overlap_eval   # overrides come last
    with pytest.raises(TypeError, match="unknown speed setting"):
        SpeedConfig.for_device(device, tf16=True)
    with pytest.raises(ValueError, match="compile_mode"):
        SpeedConfig.for_device(device, compile_mode="fastest")
    with pytest.raises(ValueError, match="reward_convs"):
        SpeedConfig.for_device(device, reward_convs="fft")


def test_constructors_take_the_device_default_and_overrides():
    agent = sac.SAC(4, 2, sac.SACConfig(hidden=16))
    assert agent.speed == SpeedConfig.for_device("cpu") and not agent.compiled and not agent.cuda_graphs
    traced = sac.SAC(4, 2, sac.SACConfig(hidden=16), compile=True, compile_backend="aot_eager")
    assert traced.compiled and traced.compiled_optimizer
    from reward_model import RewardEnsemble

    ens = RewardEnsemble(3, 64, seed=0, speed=SpeedConfig.for_device("cpu", True), reward_convs="gemm")
    assert ens.bf16_training and ens.net.gemm and not ens.bf16_inference
    assert ens.speed.tf32 and ens.speed.reward_convs == "gemm"


def test_switches_land_in_config_json_of_a_real_run(tmp_path):
    run = tmp_path / "fast"
    tf32 = torch.backends.cuda.matmul.allow_tf32
    try:
        summary = rapid.main(TINY + ["--run-dir", str(run), "--fast-numerics", "--fast-schedule"])
        assert torch.backends.cuda.matmul.allow_tf32        # the process-wide setting it makes
    finally:
        torch.backends.cuda.matmul.allow_tf32 = tf32        # restored for the tests after this one
    assert summary["complete"]
    config = json.loads((run / "config.json").read_text())
    assert config["fast_numerics"] is True and config["fast_schedule"] is True
    speed = config["speed"]
    assert set(speed) == set(fast.field_names())
    assert speed["tf32"] and speed["reward_bf16_training"] and speed["overlap_updates"] and speed["overlap_eval"]
    assert speed["async_labels"] and not speed["overlap_reward"] and speed["relabel_batch"] == 256
    assert not speed["compile"] and not speed["cuda_graphs"]           # the CPU's defaults
    for flag in REMOVED:                                                # no flat speed keys any more
        assert flag[2:].replace("-", "_") not in config, flag
    assert config["async_labels"] is None               # not given: --fast-schedule alone set speed's field
    rounds = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    assert [e["async"] for e in rounds if e["event"] == "label_round"][:2] == [False, True]   # async labels ran
    # without the switches: both recorded off
    args = rapid.parse_args(TINY)
    assert args.fast_numerics is False and args.fast_schedule is False
    assert fast.recorded_switches(config) == {"fast_numerics": True, "fast_schedule": True}
    assert fast.recorded_speed(config) == {k: v for k, v in speed.items() if v is not None}


def _help_flags(parser) -> list[str]:
    return [line.split()[0].rstrip(",") for line in parser.format_help().splitlines() if line.startswith("  --")]


def test_speed_flags_are_gone_from_help(capsys):
    flags = _help_flags(rapid.build_parser())
    print(f"rapid.py --help: {len(flags)} flags (before: {FLAGS_BEFORE})")
    assert len(flags) < FLAGS_BEFORE - 15
    for flag in REMOVED:
        assert flag not in flags, flag
    for flag in ("--fast-numerics", "--fast-schedule", "--device", "--backend"):
        assert flag in flags, flag
    sac_flags = _help_flags(sac.build_parser())
    assert "--fast-schedule" in sac_flags and "--compile" not in sac_flags and "--overlap-updates" not in sac_flags
    with pytest.raises(SystemExit):
        rapid.parse_args(["--compile"])
    capsys.readouterr()


def test_old_config_json_reads_as_before():
    """A real config.json from before SpeedConfig (flat speed flags): its speed fields and the
    switches they map to."""
    old = json.loads(OLD_CONFIG.read_text())
    assert "speed" not in old and "fast_schedule" not in old and old["overlap_updates"] and old["tf32"]
    rec = fast.recorded_speed(old)
    assert rec["compile"] and rec["cuda_graphs"] and rec["overlap_eval"] and "relabel_batch" not in rec   # null: left out
    assert fast.recorded_switches(old) == {"fast_numerics": True, "fast_schedule": True}
    assert fast.recorded_switches({}) == {"fast_numerics": False, "fast_schedule": False}
    assert fast.reward_model_fields(old) == {"reward_bf16": False, "reward_convs": "auto",
                                             "reward_channels_last": False, "reward_first_layer_channels": 3}
    # --resume of such a run: the stored flags map to the switches, unknown old keys are ignored
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        shutil.copy(OLD_CONFIG, pathlib.Path(tmp) / "config.json")
        args = rapid.parse_args(["--resume", tmp])
    assert args.fast_numerics and args.fast_schedule and args.config == "C5" and args.env == "FrankaPushButton-v0"
    assert not hasattr(args, "overlap_updates") and not hasattr(args, "relabel_batch")
    assert SpeedConfig.for_device("cuda", args.fast_numerics, args.fast_schedule).overlap_eval


def test_old_config_json_loads_in_the_audits_builders():
    """analysis/audit_reward.py rebuilds the reward ensemble and the policy of a run from its
    config.json: the old flat form (results/learning/h200_scale_button) and the new one."""
    pytest.importorskip("franka_pref_envs")
    import gymnasium as gym

    import audit_reward
    import franka_pref_envs  # noqa: F401
    from reward_model import RewardEnsemble

    old = json.loads(OLD_CONFIG.read_text())
    trained = RewardEnsemble(3, 128, device="cpu", seed=0, output=old["reward_output"])
    env = gym.make_vec("FrankaPushButton-v0", num_envs=2)
    try:
        obs, _ = env.reset(seed=0)
        agent = sac.SAC(env.single_observation_space.shape[0], env.single_action_space.shape[0],
                        sac.sac_config_from_args(argparse_ns(old)))
        state = {"reward": trained.state_dict(), "sac": agent.state_dict()}
        new = dict({k: v for k, v in old.items() if fast.recorded_speed({k: v}) == {}},
                   fast_numerics=True, fast_schedule=True, speed=SpeedConfig.for_device("cuda", True, True).record())
        images = np.random.default_rng(0).integers(0, 255, (4, 128, 128, 3), dtype=np.uint8)
        for config in (old, new):
            ens = audit_reward.build_ensemble(config, state, "cpu")
            assert ens.net.output == "linear" and not ens.bf16_inference and ens.net.grouped is None
            torch.testing.assert_close(ens.reward(images), trained.reward(images))
            policy = audit_reward.build_policy(config, state, env, "cpu")
            np.testing.assert_array_equal(policy.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    finally:
        env.close()


def argparse_ns(config: dict):
    import argparse

    p = argparse.ArgumentParser()
    sac.add_sac_args(p)
    args = p.parse_args([])
    for k in vars(args):
        if config.get(k) is not None:
            setattr(args, k, config[k])
    return args


def test_bench_speed_settings_are_typed_and_checked():
    import bench

    got = bench.speed_overrides(["compile_mode=max-autotune-no-cudagraphs", "overlap-reward=true",
                                 "relabel_batch=512", "profile_steps=none", "stream_priorities=off"])
    assert got == {"compile_mode": "max-autotune-no-cudagraphs", "overlap_reward": True, "relabel_batch": 512,
                   "profile_steps": None, "stream_priorities": False}
    for bad in (["tf16=true"], ["tf32"], ["tf32=maybe"], ["compile_mode=fastest"]):
        with pytest.raises((SystemExit, ValueError)):
            bench.speed_overrides(bad)


def test_allow_recompiles_scales_dynamos_limits_and_never_lowers_them():
    import torch._dynamo.config as dynamo
    names = [n for n in ("recompile_limit", "cache_size_limit", "accumulated_recompile_limit") if hasattr(dynamo, n)]
    assert "recompile_limit" in names or "cache_size_limit" in names
    saved = {n: getattr(dynamo, n) for n in names}
    try:      # plain setattr both ways: deleting a dynamo setting (monkeypatch's undo) hides it
        for n in names:
            setattr(dynamo, n, 256 if n == "accumulated_recompile_limit" else 8)
        fast.allow_recompiles(4)
        assert all(getattr(dynamo, n) == (1024 if n == "accumulated_recompile_limit" else 32) for n in names)
        fast.allow_recompiles(1)    # a later, smaller group keeps what is already allowed
        assert all(getattr(dynamo, n) == (1024 if n == "accumulated_recompile_limit" else 32) for n in names)
    finally:
        for n, v in saved.items():
            setattr(dynamo, n, v)


def test_prepare_thread_gives_a_thread_its_own_cuda_graph_managers(monkeypatch):
    """Torch before 2.12 found inductor's CUDA-graph managers only in the thread that imported
    them: a compiled optimiser step in a group member's thread failed an assertion (H200, torch
    2.11). Here that older lookup stands in for torch's own: without prepare_thread a new thread
    fails it, with it the thread gets managers of its own (not the main thread's), and a thread
    that has them already is left alone."""
    import threading

    from torch._inductor import cudagraph_trees as trees

    def lookup_without_set_up(local, name):     # the pre-2.12 rule: the attribute or the C TLS key
        if hasattr(local, name):
            return getattr(local, name)
        assert torch._C._is_key_in_tls(name)
        return torch._C._get_obj_in_tls(name)

    monkeypatch.setattr(trees, "get_obj", lookup_without_set_up)
    # the thread that first imported the module has them; when that was another thread (an earlier
    # test's group member in this worker), the main thread is set up as a member's would be
    fast.prepare_thread()
    main_containers = lookup_without_set_up(trees.local, "tree_manager_containers")
    seen = {}

    def member(prepare: bool):
        try:
            seen["prepared"] = fast.prepare_thread() if prepare else None
            seen["containers"] = trees.get_obj(trees.local, "tree_manager_containers")
            seen["lock"] = trees.get_obj(trees.local, "tree_manager_locks")[0]
            seen["again"] = fast.prepare_thread()
        except AssertionError as exc:
            seen["error"] = exc

    for prepare in (False, True):
        seen.clear()
        th = threading.Thread(target=member, args=(prepare,))
        th.start()
        th.join()
        if not prepare:
            assert "error" in seen          # what a member's thread met before the fix
        else:
            assert "error" not in seen and seen["prepared"] is True and seen["again"] is False
            assert seen["containers"] is not main_containers and seen["containers"] == {}
            assert hasattr(seen["lock"], "acquire")
    assert fast.prepare_thread() is False   # the main thread has them (from the import or the set-up above)


def test_gpu_overlap_of_a_trace():
    """fast.gpu_overlap: work summed per stream, busy time as the union of the intervals, and the
    concurrency between them, on a hand-made kineto trace."""
    ev = [{"ph": "X", "cat": "kernel", "ts": 0, "dur": 10, "args": {"stream": 7}},
          {"ph": "X", "cat": "kernel", "ts": 10, "dur": 10, "args": {"stream": 7}},
          {"ph": "X", "cat": "kernel", "ts": 5, "dur": 10, "args": {"stream": 13}},    # beside stream 7
          {"ph": "X", "cat": "gpu_memcpy", "ts": 30, "dur": 10, "tid": 20},            # after a 10 us gap
          {"ph": "X", "cat": "cpu_op", "ts": 0, "dur": 100},                           # host work: not counted
          {"ph": "i", "cat": "kernel", "ts": 50}]                                       # no duration: not counted
    got = fast.gpu_overlap(ev)
    assert got["gpu_events"] == 4 and got["streams"] == 3
    assert got["work_ms"] == 0.04 and got["busy_ms"] == 0.03 and got["window_ms"] == 0.04
    assert got["concurrency"] == round(40 / 30, 3) and got["busy_share"] == 0.75
    assert got["per_stream_ms"] == {"7": 0.02, "13": 0.01, "20": 0.01}
    assert fast.gpu_overlap([{"ph": "X", "cat": "cpu_op", "ts": 0, "dur": 5}]) is None
