"""Speed of the training loop's parts, in one process on one device, as a table and JSON lines.

    python train/bench.py --device cuda                      # everything (needs MuJoCo Warp for 'loop')
    python train/bench.py --device cpu --parts sac,reward    # what runs anywhere

Parts (``--parts``, comma separated):

  sac     ms per SAC update (batch ``--batch-size``, 256x3 nets, minibatches sampled from a
          replay buffer on the device): the eager update vs the CUDA-graph path that the loops
          use (``SAC.update_from``). Median over ``--repeats`` timed blocks of ``--updates``.
  sac_streams  K agents' SAC updates (``--stream-members``, e.g. 1,2,3), each agent with its own
          replay buffer, as a group's members make them: one after another on one stream
          (``serial``) and each queued on its own CUDA stream (``SAC.queue_updates``, ``streams``);
          ms per round of ``--updates`` updates of every agent. Whether the card runs the agents'
          small kernels side by side (``streams`` well under ``serial`` at K > 1) or in turns
          decides what a group of runs (train/group.py) gains without stacking their networks;
          ``one_agent_m_rows``: one agent's updates on K times the batch, what stacking the K
          agents' networks into one set of kernels would come near; ``stacked``: the K agents as
          one ``StackedSAC`` (train/stacked_sac.py: each member's minibatch from its own buffer,
          CUDA graphs and torch.compile as SAC's), one update of all K at a time.
  reward  the reward ensemble's inference: scoring one step's frames (``--num-envs`` images)
          and relabelling ``--relabel-images`` stored images (images/s); float32 and bfloat16
          autocast, contiguous and channels-last (the last three on CUDA only).
  reward_train  one training epoch over ``--train-pairs`` pairs (what each label round repeats
          up to 5 times): eager vs the CUDA-graph step (+ channels-last; ``--cudnn-benchmark``).
  reward_rounds  a never-freezing run's growing label rounds (``--rounds`` of ``--round-pairs``
          new pairs; held-out check, 5 epochs, stability-style scoring), padded (fixed shapes, the
          CUDA default) against unpadded (each round's own sizes, which cuDNN tunes anew).
  env     the training env alone (``--env-counts`` envs, camera on): ms per step waiting for the
          GPU after each step and queued, render_batch, and the captured physics alone (warp).
  labels  the labelled-pair store: gathering all labels for a reward-training round, after
          ``--label-rounds`` rounds of 40 pairs.
  pool    building RAPID's representative query pool (farthest-point sampling over
          ``--candidates`` images; pixel and encoder features).
  loop    the whole loop: ``train/rapid.py --config C5`` (``--loop-config``) with the oracle for
          ``--loop-steps`` env steps (``--num-envs`` envs), env steps/s after the first labelling, once per
          ``--loop-variants`` flag set; then the first set with synchronised timers for an honest
          per-phase breakdown (GPU work charged to the phase that queued it). ``--speed
          FIELD=VALUE`` sets any field of train/fast.py's ``SpeedConfig`` for these runs (the
          knobs that are no rapid.py flag, e.g. ``compile_mode=max-autotune-no-cudagraphs``);
          ``--profile-steps START:STOP`` records torch.profiler in that window of each run;
          ``--loop-run-dir DIR`` keeps the runs' directories. Each row also projects the wall clock
          of the same run at full length (``--project-steps``, 1M) from the short run's own files
          (``project_full_run``): does a config fit a machine held 30 minutes?

Profiling lives here, not in rapid.py: ``--sync-timers`` (loop part: summary.json's timers charge
GPU work to the phase that queued it; ``--loop-sync`` adds such a run of the first variant),
``--profile-steps`` (loop part) and ``--profile-dir`` (kernel tables of the sac and reward_train
parts).

Every timing synchronises the device before reading the clock. Numbers depend on the card:
quote them with the device name the output gives.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
from replay import ReplayBuffer  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
from sac import SAC, SACConfig  # noqa: E402
from stacked_sac import StackedSAC  # noqa: E402

OBS_DIM, ACT_DIM, IMAGE = 33, 8, (128, 128, 3)


def timed(fn, device, repeats: int) -> list[float]:
    """Seconds of ``fn()`` per repeat, the device synchronised around each."""
    out = []
    for _ in range(repeats):
        common.synchronize(device)
        t = time.perf_counter()
        fn()
        common.synchronize(device)
        out.append(time.perf_counter() - t)
    return out


def profile_block(args, device, label: str, fn) -> None:
    """``--profile-dir``: run ``fn()`` once more under torch.profiler and write its table of
    kernels (device time, most first; host time on the CPU) to ``<dir>/<label>.txt``."""
    if not getattr(args, "profile_dir", None):
        return
    acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if device.type == "cuda" else [])
    common.synchronize(device)
    with torch.profiler.profile(activities=acts) as prof:
        fn()
        common.synchronize(device)
    key = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    out = pathlib.Path(args.profile_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = prof.key_averages().table(sort_by=key, row_limit=50, max_name_column_width=100)
    (out / f"{label}.txt").write_text(f"{label} on {device_name(device)}\n{table}\n")


def device_name(device: torch.device) -> str:
    """The card, or the CPU with the torch threads the bench used (common.device_name names runs)."""
    name = common.device_name(device)
    return name if device.type == "cuda" else f"{name}, {torch.get_num_threads()} torch threads"


def bench_sac(args, device) -> list[dict]:
    torch.manual_seed(0)
    buf = ReplayBuffer(100_000, OBS_DIM, ACT_DIM, image_shape=None, device=device)
    n = 100_000
    buf.add(torch.randn(n, OBS_DIM, device=device), torch.rand(n, ACT_DIM, device=device) * 2 - 1,
            torch.randn(n, device=device), torch.randn(n, OBS_DIM, device=device),
            torch.zeros(n, dtype=torch.bool, device=device))
    cfg = SACConfig(batch_size=args.batch_size)
    rows = []
    modes = [("eager", False, False)]
    if device.type == "cuda":
        modes += [("cuda_graphs", True, False), ("compile+cuda_graphs", True, True),
                  ("compile+cuda_graphs+tf32", True, True), ("compile-autotune+cuda_graphs+tf32", True, True)]
        # the same with torch's fused Adam kernel and eager clipping (SpeedConfig.compile_optimizer=False)
        modes += [(m + "+fused-adam", g, c) for m, g, c in modes if c]
    modes = [m for m in modes if m[0] in args.sac_modes.split(",")]
    for name, graphs, compiled in modes:
        parts = name.split("+")
        torch.backends.cuda.matmul.allow_tf32 = "tf32" in parts   # TF32 tensor-core matmuls
        mode = "max-autotune-no-cudagraphs" if "autotune" in name else "default"
        agent = SAC(OBS_DIM, ACT_DIM, cfg, device, cuda_graphs=graphs, compile=compiled, compile_mode=mode,
                    compile_optimizer="fused-adam" not in parts)
        t = time.perf_counter()
        agent.update_from(buf, 10)          # warm-up (and, with graphs, the captures)
        common.synchronize(device)
        setup_s = time.perf_counter() - t
        k = args.updates if graphs or device.type == "cuda" else max(5, args.updates // 10)
        secs = timed(lambda: agent.update_from(buf, k), device, args.repeats)
        ms = 1000 * statistics.median(secs) / k
        profile_block(args, device, f"sac_{name}", lambda: agent.update_from(buf, k))
        torch.backends.cuda.matmul.allow_tf32 = False
        rows.append({"part": "sac", "mode": name, "batch": args.batch_size, "updates_per_block": k,
                     "setup_s": round(setup_s, 2),
                     "ms_per_update": round(ms, 4), "updates_per_s": round(1000 / ms, 1)})
    return rows


def bench_sac_streams(args, device) -> list[dict]:
    """The ``sac_streams`` part (module docstring)."""
    torch.manual_seed(0)
    counts = sorted({int(x) for x in str(args.stream_members).split(",") if x.strip()})
    if not counts or counts[0] < 1:
        raise SystemExit("--stream-members: agent counts >= 1, e.g. 1,2,3")
    speed = fast.SpeedConfig.for_device(device, fast_numerics=args.stream_fast_numerics)
    cfg = SACConfig(batch_size=args.batch_size)
    n = 20_000
    agents, buffers = [], []
    for _ in range(max(counts)):
        buf = ReplayBuffer(n, OBS_DIM, ACT_DIM, image_shape=None, device=device)
        buf.add(torch.randn(n, OBS_DIM, device=device), torch.rand(n, ACT_DIM, device=device) * 2 - 1,
                torch.randn(n, device=device), torch.randn(n, OBS_DIM, device=device),
                torch.zeros(n, dtype=torch.bool, device=device))
        buffers.append(buf)
        agents.append(SAC(OBS_DIM, ACT_DIM, cfg, device, speed=speed))
    fast.allow_recompiles(2 * len(agents))
    fast.apply_process_settings(speed, device)
    t = time.perf_counter()
    for agent, buf in zip(agents, buffers):
        agent.update_from(buf, 10)               # warm-up, captures, compiles
    common.synchronize(device)
    setup_s = time.perf_counter() - t
    k = args.updates if device.type == "cuda" else max(2, args.updates // 25)

    def serial(m):
        for agent, buf in zip(agents[:m], buffers[:m]):
            agent.update_from(buf, k)

    def streams(m):
        for agent, buf in zip(agents[:m], buffers[:m]):
            agent.queue_updates(buf, k)
        for agent in agents[:m]:
            agent.join_updates()

    rows = []
    for m in counts:
        row = {"part": "sac_streams", "agents": m, "batch": args.batch_size, "updates_per_agent": k,
               "fast_numerics": bool(args.stream_fast_numerics), "setup_s": round(setup_s, 2)}
        for name, fn in (("serial", serial), ("streams", streams)):
            secs = timed(lambda: fn(m), device, args.repeats)
            row[f"{name}_ms_per_round"] = round(1000 * statistics.median(secs), 3)
        row["streams_speedup"] = round(row["serial_ms_per_round"] / row["streams_ms_per_round"], 3)
        if m > 1:    # what stacking m agents' networks would approach: one agent's kernels on m times the rows
            wide = SAC(OBS_DIM, ACT_DIM, SACConfig(batch_size=m * args.batch_size), device, speed=speed)
            wide.update_from(buffers[0], 10)
            secs = timed(lambda: wide.update_from(buffers[0], k), device, args.repeats)
            row["one_agent_m_rows_ms_per_round"] = round(1000 * statistics.median(secs), 3)
        stacked = StackedSAC(m, OBS_DIM, ACT_DIM, cfg, device, speed=speed)
        stacked.update_from(buffers[:m], 10)     # warm-up and captures
        secs = timed(lambda: stacked.update_from(buffers[:m], k), device, args.repeats)
        row["stacked_ms_per_round"] = round(1000 * statistics.median(secs), 3)
        row["stacked_speedup"] = round(row["serial_ms_per_round"] / row["stacked_ms_per_round"], 3)
        rows.append(row)
    torch.backends.cuda.matmul.allow_tf32 = False
    one = rows[0]["serial_ms_per_round"] / rows[0]["agents"]
    for r in rows:       # a round of m agents against m times one agent alone (1.0: no overlap at all)
        r["streams_vs_m_alone"] = round(r["streams_ms_per_round"] / (r["agents"] * one), 3)
    return rows


def _convs(variant: str) -> str:
    """The ``reward_convs`` of a variant name: "+gemm", "+per-member", else auto."""
    parts = variant.split("+")
    return "gemm" if "gemm" in parts else "per-member" if "per-member" in parts else "auto"


def _pad(variant: str) -> int:
    """"+padN" in a variant name: the first layer's input zero-padded to N channels."""
    return next((int(p[3:]) for p in variant.split("+") if p.startswith("pad")), 3)


REWARD_LAYOUTS = ("float32", "bf16-autocast", "float32+channels-last", "bf16-autocast+channels-last",
                  "float32+per-member", "bf16-autocast+per-member", "bf16-autocast+per-member+channels-last",
                  "float32+channels-last+pad4", "bf16-autocast+channels-last+pad8", "float32+gemm",
                  "float32+gemm+tf32", "bf16-autocast+gemm", "float32+fused", "float32+channels-last+fused")


def bench_reward(args, device) -> list[dict]:
    """Inference of the stacked ensemble: one step's frames and a relabel of
    ``--relabel-images`` stored images, per dtype/layout (bf16 and channels-last only on CUDA)."""
    torch.backends.cudnn.benchmark = bool(args.cudnn_benchmark)
    rows = []
    gen = torch.Generator(device="cpu").manual_seed(0)
    frames = torch.randint(0, 256, (args.num_envs, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    stored = torch.randint(0, 256, (args.relabel_images, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    batch = 4096 if device.type == "cuda" else 256
    layouts = REWARD_LAYOUTS if device.type == "cuda" else REWARD_LAYOUTS[:1]   # bf16 is slow on CPUs
    if args.reward_layouts:
        layouts = [x for x in layouts if x in args.reward_layouts.split(",")]
    for layout in layouts:
        torch.backends.cuda.matmul.allow_tf32 = "tf32" in layout.split("+")   # the gemm path's products
        ens = RewardEnsemble(3, IMAGE[0], device=device, seed=0, reward_bf16="bf16" in layout,
                             reward_channels_last="channels-last" in layout, reward_convs=_convs(layout),
                             reward_first_layer_channels=_pad(layout), reward_fused_inference="fused" in layout,
                             compile=False)
        ens.reward(frames)
        step = timed(lambda: ens.reward(frames), device, max(args.repeats, 20))
        ens.reward(stored[:batch], batch)
        rel = timed(lambda: ens.reward(stored, batch), device, args.repeats)
        rows.append({"part": "reward", "dtype": layout, "cudnn_benchmark": bool(args.cudnn_benchmark),
                     "score_step_ms": round(1000 * statistics.median(step), 3), "step_images": args.num_envs,
                     "relabel_images_per_s": round(args.relabel_images / statistics.median(rel)),
                     "relabel_images": args.relabel_images, "relabel_batch": batch})
    torch.backends.cudnn.benchmark = False
    torch.backends.cuda.matmul.allow_tf32 = False
    return rows


REWARD_TRAIN_VARIANTS = ("eager", "cuda-graph", "cuda-graph+channels-last", "cuda-graph+bf16",
                         "cuda-graph+channels-last+bf16", "cuda-graph+per-member", "cuda-graph+per-member+bf16",
                         "cuda-graph+per-member+channels-last", "cuda-graph+per-member+channels-last+bf16",
                         "cuda-graph+channels-last+pad4", "cuda-graph+channels-last+bf16+pad8", "cuda-graph+gemm",
                         "cuda-graph+gemm+tf32", "cuda-graph+gemm+bf16", "cuda-graph+compiled-adam",
                         "cuda-graph+bf16+compiled-adam")


def bench_reward_train(args, device) -> list[dict]:
    """One reward-training epoch over ``--train-pairs`` labelled pairs (minibatches of 64, 3
    members; what every label round repeats up to 5 times), per variant: "eager" (every kernel
    launched from Python), "cuda-graph" (the loops' path on CUDA: one graph replay per
    minibatch), "+channels-last" (NHWC convolutions), "+bf16" (bfloat16 autocast), "+per-member"
    (one dense convolution per member instead of grouped ones), "+padN" (the first layer's input
    zero-padded to N channels), "+gemm" (every layer one matrix product on gathered patches),
    "+tf32" (those products on TF32 tensor cores, as rapid.py's ``--fast-numerics``), "+compiled-adam" (the
    Adam step through torch.compile, as rapid.py does on CUDA). ``--cudnn-benchmark`` lets
    cuDNN time its algorithms first."""
    torch.backends.cudnn.benchmark = bool(args.cudnn_benchmark)
    gen = torch.Generator(device="cpu").manual_seed(2)
    n = args.train_pairs
    a = torch.randint(0, 256, (n, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    b = torch.randint(0, 256, (n, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    y = (torch.rand(n, generator=gen) > 0.5).long().numpy()
    variants = [v for v in REWARD_TRAIN_VARIANTS if v in args.reward_train_variants.split(",")]
    if device.type != "cuda":
        variants = [v for v in variants if v == "eager"]
    rows = []
    for variant in variants:
        torch.backends.cuda.matmul.allow_tf32 = "tf32" in variant.split("+")
        ens = RewardEnsemble(3, IMAGE[0], device=device, seed=0, cuda_graphs="graph" in variant,
                             reward_channels_last="channels-last" in variant, reward_bf16_training="bf16" in variant,
                             reward_convs=_convs(variant), reward_first_layer_channels=_pad(variant),
                             reward_fused_inference=False, compile="compiled-adam" in variant.split("+"),
                             compile_optimizer=True)
        rng = np.random.default_rng(0)
        fit = lambda: ens.train_round(a, b, y, epochs=1, batch_size=64, early_stop_acc=2.0, rng=rng)  # noqa: E731
        fit()   # warm-up and capture
        secs = timed(fit, device, max(2, args.repeats // 2))
        profile_block(args, device, f"reward_train_{variant}", fit)
        rows.append({"part": "reward_train", "variant": variant, "cudnn_benchmark": bool(args.cudnn_benchmark),
                     "pairs": n, "epoch_s": round(statistics.median(secs), 4),
                     "ms_per_minibatch": round(1000 * statistics.median(secs) / math.ceil(n / 64), 3)})
    torch.backends.cudnn.benchmark = False
    torch.backends.cuda.matmul.allow_tf32 = False
    return rows


def bench_reward_rounds(args, device) -> list[dict]:
    """A never-freezing run's label rounds as they grow (C3): ``--rounds`` rounds, each adding
    ``--round-pairs`` answered pairs, each scoring the round's new pairs with the model as it is
    (the held-out check, ``RewardEnsemble.accuracy``), training 5 epochs on every pair so far
    (early stop off) and scoring a growing set of frames (the stability check's anchors and
    labelled frames), with the loop's settings on CUDA (CUDA graphs, bfloat16 training, cuDNN's
    benchmark mode). Per variant: "padded" (``SpeedConfig.reward_fixed_shapes``: the last minibatch and the
    ragged scoring in fixed shapes, CUDA's default since 2026-12-25h) and "unpadded" (each round's
    own sizes, as before); timed first, so that the full minibatch's tuning is not charged to the
    second. On the CPU both run the same work but padded adds the padding's rows (no tuning to
    save there)."""
    torch.backends.cudnn.benchmark = device.type == "cuda"
    gen = torch.Generator(device="cpu").manual_seed(3)
    per, rounds = int(args.round_pairs), int(args.rounds)
    if per < 1 or rounds < 1:
        raise SystemExit("--round-pairs and --rounds must be at least 1")
    n = per * rounds
    a = torch.randint(0, 256, (n, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    b = torch.randint(0, 256, (n, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    y = (torch.rand(n, generator=gen) > 0.5).long().numpy()
    anchors = min(512, n)
    rows = []
    for variant in ("padded", "unpadded"):
        ens = RewardEnsemble(3, IMAGE[0], device=device, seed=0, cuda_graphs=device.type == "cuda",
                             reward_bf16_training=device.type == "cuda", reward_fused_inference=False,
                             reward_fixed_shapes=variant == "padded")
        rng = np.random.default_rng(0)
        per_round = []
        for r in range(1, rounds + 1):
            k = r * per
            common.synchronize(device)
            t = time.perf_counter()
            ens.accuracy(a[k - per:k], b[k - per:k], y[k - per:k])
            ens.train_round(a[:k], b[:k], y[:k], epochs=5, batch_size=64, early_stop_acc=2.0, rng=rng)
            ens.reward(torch.cat([a[:anchors], a[:k], b[:k]]), centred=False, ragged=True)
            common.synchronize(device)
            per_round.append(time.perf_counter() - t)
        half = rounds // 2
        rows.append({"part": "reward_rounds", "variant": variant, "rounds": rounds, "round_pairs": per,
                     "cudnn_benchmark": bool(torch.backends.cudnn.benchmark), "total_s": round(sum(per_round), 3),
                     "first_half_s": round(sum(per_round[:half]), 3), "second_half_s": round(sum(per_round[half:]), 3),
                     "median_round_s": round(statistics.median(per_round), 4)})
    torch.backends.cudnn.benchmark = False
    return rows


def bench_env(args, device) -> list[dict]:
    """The training env alone: ms per ``env.step`` with actions already on the device, per
    ``--env-counts``; "synced" waits for the GPU after every step (its latency), "queued" only
    at the end (what the loop sees when nothing else syncs); plus the tiled camera's
    ``render_batch`` and the physics graph alone (warp backend)."""
    from sac import make_vec_env

    backend = common.resolve_backend(args.backend, device)
    rows = []
    for n in [int(x) for x in args.env_counts.split(",") if x.strip()]:
        env = make_vec_env(args.env, n, render=True, image_size=IMAGE[0], backend=backend, device=device)
        obs, _ = env.reset(seed=0)
        act = (torch.rand(n, ACT_DIM, device=device) * 2 - 1) if torch.is_tensor(obs) else \
            np.random.default_rng(0).uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
        u = env.unwrapped
        steps = args.env_steps
        for _ in range(5):
            env.step(act)
            u.render_batch()
        synced = timed(lambda: [(env.step(act), common.synchronize(device)) for _ in range(steps)], device, args.repeats)
        queued = timed(lambda: [env.step(act) for _ in range(steps)], device, args.repeats)
        render = timed(lambda: [u.render_batch() for _ in range(steps)], device, args.repeats)
        row = {"part": "env", "env": args.env, "backend": backend, "num_envs": n,
               "step_ms_synced": round(1000 * statistics.median(synced) / steps, 3),
               "step_ms_queued": round(1000 * statistics.median(queued) / steps, 3),
               "render_ms": round(1000 * statistics.median(render) / steps, 3)}
        if getattr(u, "_graph", None) is not None:
            wp = u._wp
            def physics():
                for _ in range(steps):
                    with u._scoped():
                        wp.capture_launch(u._graph)
            physics()
            row["physics_graph_ms"] = round(1000 * statistics.median(timed(physics, device, args.repeats)) / steps, 3)
        rows.append(row)
        env.close()
    return rows


def bench_labels(args, device) -> list[dict]:
    """The labelled-pair store: ``--label-rounds`` rounds of 40 pairs written to a run
    directory; after each, ``LabelStore.dataset`` gathers every label so far onto the device
    (what each reward-training round starts with). Reported: ms per round over the last 10."""
    import components

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        store = components.LabelStore(common.RunDir(pathlib.Path(tmp) / "run"), device)
        secs = []
        for r in range(args.label_rounds):
            pairs = {"images_a": rng.integers(0, 256, (40, *IMAGE), dtype=np.uint8),
                     "images_b": rng.integers(0, 256, (40, *IMAGE), dtype=np.uint8),
                     "progress_a": np.zeros(40), "progress_b": np.zeros(40),
                     "success_a": np.zeros(40, bool), "success_b": np.zeros(40, bool)}
            store.save_round(r, pairs)
            store.append_answers(r, pairs, rng.integers(0, 2, 40), np.arange(40), 0)
            common.synchronize(device)
            t = time.perf_counter()
            a, _, _ = store.dataset(range(r + 1))
            common.synchronize(device)
            secs.append(time.perf_counter() - t)
    return [{"part": "labels", "rounds": args.label_rounds, "labels": int(len(a)),
             "dataset_ms_per_round": round(1000 * float(np.mean(secs[-10:])), 2)}]


def bench_pool(args, device) -> list[dict]:
    import components

    rows = []
    buf = ReplayBuffer(args.candidates, OBS_DIM, ACT_DIM, IMAGE, device=device)
    gen = torch.Generator(device="cpu").manual_seed(1)
    imgs = torch.randint(0, 256, (args.candidates, *IMAGE), dtype=torch.uint8, generator=gen).to(device)
    z = torch.zeros(args.candidates, device=device)
    buf.add(torch.zeros(args.candidates, OBS_DIM, device=device), torch.zeros(args.candidates, ACT_DIM, device=device),
            z, torch.zeros(args.candidates, OBS_DIM, device=device), z.bool(), images=imgs)
    ens = RewardEnsemble(3, IMAGE[0], device=device, seed=0)
    for features in ("pixels", "encoder"):
        pool = components.RepresentativePool(args.candidates, 50, features, 16)
        pool.build(buf, ens)
        secs = timed(lambda: pool.build(buf, ens), device, args.repeats)
        rows.append({"part": "pool", "features": features, "candidates": args.candidates, "pool": 50,
                     "build_s": round(statistics.median(secs), 4)})
    return rows


def loop_variants(spec: str) -> list[list[str]]:
    """``--loop-variants``: ';'-separated sets of extra rapid.py flags ('' = none)."""
    return [v.split() for v in spec.split(";")]


def speed_overrides(items) -> dict:
    """``--speed FIELD=VALUE`` items -> SpeedConfig fields, typed as the dataclass declares them
    (bool: true/false/1/0/on/off; int; str, or none for an optional one)."""
    types = {f.name: str(f.type) for f in dataclasses.fields(fast.SpeedConfig)}
    out = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in types:
            raise SystemExit(f"--speed {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(types)}")
        kind, text = types[name], text.strip()
        if kind == "bool":
            if text.lower() not in ("true", "false", "1", "0", "on", "off"):
                raise SystemExit(f"--speed {item!r}: {name} is true or false")
            out[name] = text.lower() in ("true", "1", "on")
        elif kind == "int":
            out[name] = int(text)
        else:
            out[name] = None if "None" in kind and text.lower() in ("none", "null", "") else text
    fast.SpeedConfig(**out).checked()      # names and values valid
    return out


def fit_round_cost(labels: list, seconds: list) -> tuple[float, float]:
    """(fixed seconds per round, seconds per labelled pair): the least-squares line through the
    rounds' (labels, training seconds), neither part negative (a negative slope: the mean as the
    fixed cost; a negative intercept: the line through the origin). One distinct label count:
    all of it fixed."""
    n = len(labels)
    mx, my = sum(labels) / n, sum(seconds) / n
    var = sum((x - mx) ** 2 for x in labels)
    if var == 0:
        return my, 0.0
    slope = sum((x - mx) * (y - my) for x, y in zip(labels, seconds)) / var
    if slope <= 0:
        return my, 0.0
    if my - slope * mx < 0:
        return 0.0, sum(x * y for x, y in zip(labels, seconds)) / sum(x * x for x in labels)
    return my - slope * mx, slope


def _run_files(run_dir) -> tuple[dict, dict, list[dict]]:
    run_dir = pathlib.Path(run_dir)
    cfg = json.loads((run_dir / "config.json").read_text())
    summ = json.loads((run_dir / "summary.json").read_text())
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines() if x.strip()]
    return cfg, summ, events


def round_costs(run_dir) -> dict | None:
    """A short run's label-round costs after its first round: reward training as a fixed cost per
    round plus a cost per valid labelled pair (:func:`fit_round_cost`), relabelling per stored image
    (median over the rounds). None before a second round. From a run with synchronised timers
    (``sync_timers``) these are the rounds' own costs; in a free-running run each round's timers
    also hold the wait for the GPU work queued before it (on a GPU, many times the relabelling)."""
    _, _, events = _run_files(run_dir)
    later = [e for e in events if e.get("event") == "reward_update"][1:]
    if not later:
        return None
    fixed, per_pair = fit_round_cost([e["labels_valid_total"] for e in later], [e["train_s"] for e in later])
    per_image = statistics.median(e["relabel_s"] / max(e["relabelled"], 1) for e in later)
    return {"fixed_train_s": fixed, "train_s_per_pair": per_pair, "relabel_s_per_image": per_image}


def project_full_run(run_dir, total_steps: int = 1_000_000, capacity: int | None = None,
                     costs: dict | None = None, costs_from: str = "this run") -> dict:
    """The wall clock of a run's configuration at full length (``total_steps`` env steps), from
    a short run of it: what each part cost per unit in the short run, times how many units the
    full run has.

    - up to the end of the first labelling (start-up, compiling, seed phase, first reward fit):
      as measured;
    - every later env step (acting, physics, camera, reward scoring, SAC updates): the short
      run's seconds per step after the first labelling, less the label rounds in that window;
    - label rounds (one per ``query_every`` env steps until ``max_feedback`` pairs were asked;
      no freeze assumed, so for C4/C5 an upper bound): reward training as a fixed cost per round
      plus a cost per valid labelled pair (it trains on every label so far, up to
      ``reward_epochs`` epochs), both fitted (least squares, neither negative) to the short run's
      rounds after the first; relabelling at the measured seconds per stored image (the whole
      buffer, up to ``capacity``: the full run's replay size, by default rapid.py's for the run's
      device). A short run's rounds hold few labels, so the fixed part (the stability check, the
      centring, graph captures) dominates them; a cost per pair alone, scaled to the thousands of
      labels of a full run's late rounds, overstated C1's reward training 30-fold on an H100
      (6,479 s against ~200 s measured in 1M runs). The first run of a process also pays
      compilation and captures in its rounds: ``--loop-variants 'X;X'`` and read the second;
    - evaluations: the measured seconds per evaluation, one per ``eval_every``.
    ``costs`` (:func:`round_costs` of another run, named by ``costs_from``) prices the full run's
    label rounds instead of this run's own: bench's loop part passes those of the same flags run
    with synchronised timers, whose rounds cost what they cost rather than what the GPU had queued.
    With ``async_labels`` (``--fast-schedule``) the reward work partly overlaps the loop, so the
    projection is then an upper bound. ``None`` values and a ``reason`` where the short run did
    not reach a second label round."""
    cfg, summ, events = _run_files(run_dir)
    rounds = [e for e in events if e.get("event") == "reward_update"]
    rate = summ.get("env_steps_per_s_after_first_labelling")
    out = {"projected_steps": total_steps, "projected_s": None, "reason": None}
    if not rounds or not rate or len(rounds) < 2:
        out["reason"] = "the short run ended before its second label round: run it longer (--loop-steps)"
        return out
    if capacity is None:
        capacity = 500_000 if str(summ.get("device", "cpu")).startswith("cuda") else 100_000
    capacity = min(capacity, total_steps)
    s0 = rounds[0]["env_steps"]
    window_steps = summ["env_steps"] - s0
    window_s = window_steps / rate
    first_s = summ["wall_s"] - window_s
    later = rounds[1:]
    round_s = sum(e["train_s"] + e["relabel_s"] for e in later)      # this run's window held them
    own = round_costs(run_dir)
    use = costs if costs is not None else own
    fixed_train, per_train, per_image = use["fixed_train_s"], use["train_s_per_pair"], use["relabel_s_per_image"]
    valid = rounds[-1]["labels_valid_total"] / max(rounds[-1]["labels_total"], 1)
    n_evals = int(summ.get("evaluations") or 0)
    eval_each = summ["timers_s"].get("eval", 0.0) / n_evals if n_evals else 0.0
    per_step = max(window_s - round_s - eval_each * n_evals, 0.0) / max(window_steps, 1)
    pairs, every = int(cfg["pairs_per_round"]), int(cfg["query_every"])
    n_rounds = min(int(cfg["max_feedback"]) // pairs, (total_steps - s0) // every + 1)
    label_s = sum(fixed_train + per_train * valid * pairs * (r + 1) + per_image * min(s0 + r * every, capacity)
                  for r in range(1, n_rounds))
    eval_s = eval_each * (total_steps // int(cfg["eval_every"]))
    steps_s = per_step * (total_steps - s0)
    out.update(projected_s=round(first_s + steps_s + label_s + eval_s, 1), first_labelling_s=round(first_s, 1),
               steps_s=round(steps_s, 1), ms_per_env_step=round(1000 * per_step, 3), label_rounds=n_rounds,
               label_rounds_s=round(label_s, 1), reward_train_s_per_round=round(fixed_train, 4),
               reward_train_ms_per_pair=round(1000 * per_train, 4),
               relabel_us_per_image=round(1e6 * per_image, 2), eval_s=round(eval_s, 1), replay_capacity=capacity,
               no_freeze=bool(cfg.get("stability")), async_labels=bool((cfg.get("speed") or {}).get("async_labels")),
               round_costs_from=costs_from if costs is not None else "this run")
    return out


def bench_loop(args, device) -> list[dict]:
    import rapid

    runs = [(flags, False) for flags in loop_variants(args.loop_variants)]
    if args.loop_sync:
        runs.append((runs[0][0], True))     # the per-phase profile, of the first variant
    speed = speed_overrides(args.speed)
    if args.profile_steps:
        speed["profile_steps"] = args.profile_steps
    with tempfile.TemporaryDirectory() as tmp:
        return _loop_runs(args, device, rapid, runs, speed, pathlib.Path(tmp))


def _loop_runs(args, device, rapid, runs, speed, tmp: pathlib.Path) -> list[dict]:
    """The loop part's runs (``runs``: (flags, synchronised timers)), their directories under
    ``--loop-run-dir`` or ``tmp``; then the free-running rows of the synchronised run's flags
    projected again with that run's label-round costs (:func:`round_costs`)."""
    rows, dirs = [], []
    for i, (flags, sync) in enumerate(runs):
        run_dir = (pathlib.Path(args.loop_run_dir) if args.loop_run_dir else tmp) / f"loop_{i}{'_sync' if sync else ''}"
        n_envs = 1 if args.loop_config in ("C1", "C2") else args.num_envs     # their one env
        argv = ["--env", args.env, "--config", args.loop_config, "--num-envs", str(n_envs),
                "--total-steps", str(args.loop_steps), "--seed-steps", str(args.seed_steps),
                "--eval-every", str(args.loop_eval_every or 10 * args.loop_steps), "--eval-episodes", "10",
                "--device", str(device), "--backend", args.backend, "--run-dir", str(run_dir),
                "--no-progress-bar", "--no-tensorboard", "--replay-capacity", str(args.replay_capacity),
                "--checkpoint-buffer-gb", "0", *flags]
        t = time.perf_counter()
        summary = rapid.main(argv, speed=dict(speed, sync_timers=True) if sync or args.sync_timers else speed)
        wall = time.perf_counter() - t
        projection = project_full_run(run_dir, args.project_steps)
        rows.append({"part": "loop", "config": args.loop_config, "flags": " ".join(flags), "speed": speed,
                     "sync_timers": bool(sync or args.sync_timers), "env": args.env,
                     "num_envs": n_envs, "env_steps": summary["env_steps"], "backend": summary["backend"],
                     "steps_per_s_after_first_labelling": summary["env_steps_per_s_after_first_labelling"],
                     "wall_s": summary["wall_s"], "process_wall_s": round(wall, 1), "timers_s": summary["timers_s"],
                     "sac_updates": summary["sac_updates"], "labeler_calls": summary["labeler_calls"],
                     "gpu_queue": summary.get("gpu_queue"), "projection": projection,
                     "run_dir": str(run_dir) if args.loop_run_dir else None})
        dirs.append(run_dir)
    # free-running rows of the synchronised run's flags: their label rounds priced at its costs
    synced = [(i, f) for i, (f, sync) in enumerate(runs) if sync and not args.sync_timers]
    if synced:
        i_sync, flags = synced[0]
        costs = round_costs(dirs[i_sync])
        if costs is not None:
            for row, d, (f, sync) in zip(rows, dirs, runs):
                if not sync and f == flags:
                    row["projection"] = project_full_run(d, args.project_steps, costs=costs,
                                                         costs_from="the synchronised run")
    return rows


def table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        p = r["part"]
        if p == "sac":
            lines.append(f"SAC update ({r['mode']}, batch {r['batch']}): {r['ms_per_update']:.3f} ms "
                         f"({r['updates_per_s']:,.0f} updates/s; first 10 updates incl. capture/compile {r['setup_s']} s)")
        elif p == "sac_streams":
            lines.append(f"SAC updates of {r['agents']} agent(s) x {r['updates_per_agent']} (batch {r['batch']}, "
                         f"fast numerics {r['fast_numerics']}): one after another {r['serial_ms_per_round']:.2f} ms, "
                         f"each on its own stream {r['streams_ms_per_round']:.2f} ms ({r['streams_speedup']:.2f}x; "
                         f"{r['streams_vs_m_alone']:.2f} of {r['agents']} x one agent alone)"
                         + (f"; one agent on {r['agents']}x the rows {r['one_agent_m_rows_ms_per_round']:.2f} ms"
                            if "one_agent_m_rows_ms_per_round" in r else "")
                         + f"; stacked (StackedSAC) {r['stacked_ms_per_round']:.2f} ms ({r['stacked_speedup']:.2f}x)")
        elif p == "reward":
            lines.append(f"reward model ({r['dtype']}, cudnn.benchmark {r['cudnn_benchmark']}): scoring {r['step_images']} frames {r['score_step_ms']:.2f} ms; "
                         f"relabel {r['relabel_images_per_s']:,} images/s")
        elif p == "reward_train":
            lines.append(f"reward training ({r['variant']}, cudnn.benchmark {r['cudnn_benchmark']}): one epoch over "
                         f"{r['pairs']:,} pairs {r['epoch_s']:.3f} s ({r['ms_per_minibatch']:.3f} ms per minibatch "
                         f"of 64 pairs, 3 members)")
        elif p == "reward_rounds":
            lines.append(f"reward rounds ({r['variant']}, cudnn.benchmark {r['cudnn_benchmark']}): {r['rounds']} rounds of "
                         f"+{r['round_pairs']} pairs, 5 epochs each, {r['total_s']:.2f} s ({r['first_half_s']:.2f} + "
                         f"{r['second_half_s']:.2f}; median round {r['median_round_s']:.3f} s)")
        elif p == "env":
            extra = f", physics graph alone {r['physics_graph_ms']:.3f} ms" if "physics_graph_ms" in r else ""
            lines.append(f"env {r['env']} x{r['num_envs']} ({r['backend']}): step {r['step_ms_synced']:.3f} ms synced, "
                         f"{r['step_ms_queued']:.3f} ms queued; render_batch {r['render_ms']:.3f} ms{extra}")
        elif p == "labels":
            lines.append(f"label store: gathering {r['labels']:,} labelled pairs for reward training "
                         f"{r['dataset_ms_per_round']:.1f} ms a round")
        elif p == "pool":
            lines.append(f"representative pool ({r['features']}, {r['candidates']} candidates): {r['build_s']:.3f} s")
        elif p == "loop":
            what = "with synchronised timers" if r["sync_timers"] else "free-running"
            flags = f" {r['flags']}" if r.get("flags") else ""
            flags += "".join(f" {k}={v}" for k, v in (r.get("speed") or {}).items())
            lines.append(f"loop {r.get('config', 'C5')}{flags} {r['env']} x{r['num_envs']} ({r['backend']}, {what}): "
                         f"{r['steps_per_s_after_first_labelling']} env steps/s after the first labelling; "
                         f"timers {r['timers_s']}")
            pr = r.get("projection") or {}
            if pr.get("projected_s") is not None:
                bound = " (no freeze assumed: an upper bound)" if pr["no_freeze"] else ""
                lines.append(f"  projected to {pr['projected_steps']:,} env steps: {pr['projected_s']:,.0f} s{bound} = "
                             f"{pr['first_labelling_s']} s to the first labelling + {pr['steps_s']:,.0f} s of steps "
                             f"({pr['ms_per_env_step']} ms each) + {pr['label_rounds_s']:,.0f} s for {pr['label_rounds']} "
                             f"label rounds (training {pr['reward_train_s_per_round']} s a round + {pr['reward_train_ms_per_pair']} ms "
                             f"per labelled pair, "
                             f"{pr['relabel_us_per_image']} us per image relabelled, replay {pr['replay_capacity']:,}) "
                             f"+ {pr['eval_s']:,.0f} s of evaluations"
                             + (f"; label rounds priced from {pr['round_costs_from']}"
                                if pr.get("round_costs_from", "this run") != "this run" else ""))
            elif pr.get("reason"):
                lines.append(f"  no projection: {pr['reason']}")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="auto")
    p.add_argument("--parts", default="sac,reward,reward_train,env,labels,pool,loop")
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--sac-modes", default="eager,cuda_graphs,compile+cuda_graphs+tf32+fused-adam,compile+cuda_graphs+tf32",
                   help="sac part: which update paths to time (the CUDA ones only on CUDA; also "
                        "compile-autotune+cuda_graphs+tf32: compile_mode max-autotune-no-cudagraphs, minutes to tune; "
                        "a compile mode + '+fused-adam': compile_optimizer off, torch's fused Adam kernel)")
    p.add_argument("--updates", type=int, default=250, help="SAC updates per timed block")
    p.add_argument("--stream-members", default="1,2,3", help="sac_streams part: agent counts to time")
    p.add_argument("--stream-fast-numerics", action="store_true",
                   help="sac_streams part: the agents with --fast-numerics' settings (TF32, compiled optimiser)")
    p.add_argument("--profile-dir", default=None,
                   help="sac and reward_train parts: after timing, one more block of each mode/variant under "
                        "torch.profiler; its kernel table goes to DIR/<part>_<mode>.txt")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--num-envs", type=int, default=50)
    p.add_argument("--relabel-images", type=int, default=20_000)
    p.add_argument("--candidates", type=int, default=5000)
    p.add_argument("--label-rounds", type=int, default=60, help="labels part: rounds of 40 pairs")
    p.add_argument("--reward-train-variants", default=",".join(REWARD_TRAIN_VARIANTS),
                   help="reward_train part: which training paths to time (the CUDA ones only on CUDA)")
    p.add_argument("--reward-layouts", default=None,
                   help=f"reward part: which inference layouts to time (default all on CUDA: {','.join(REWARD_LAYOUTS)})")
    p.add_argument("--cudnn-benchmark", action="store_true", help="reward and reward_train parts: torch.backends.cudnn.benchmark")
    p.add_argument("--train-pairs", type=int, default=2000, help="reward_train part: labelled pairs of the timed epoch")
    p.add_argument("--rounds", type=int, default=60, help="reward_rounds part: label rounds")
    p.add_argument("--round-pairs", type=int, default=35,
                   help="reward_rounds part: answered pairs each round adds (a C3 run: ~35 of 40)")
    p.add_argument("--env-counts", default="10,50", help="env part: env counts to time")
    p.add_argument("--env-steps", type=int, default=100, help="env part: steps per timed block")
    p.add_argument("--env", default="FrankaPushButton-v0")
    p.add_argument("--backend", default="auto")
    p.add_argument("--loop-steps", type=int, default=20_000, help="env steps of each loop run (seed phase included)")
    p.add_argument("--loop-config", default="C5", choices=["C1", "C2", "C3", "C4", "C5", "C3-two"],
                   help="loop part: the preset of the runs (C1 and C2 run their one env; --num-envs sets the others')")
    p.add_argument("--project-steps", type=int, default=1_000_000,
                   help="loop part: project each run's wall clock to this many env steps (project_full_run)")
    p.add_argument("--seed-steps", type=int, default=10_000)
    p.add_argument("--loop-variants", default="",
                   help="loop part: ';'-separated sets of extra rapid.py flags, one run each, in one process "
                        "(e.g. ';--fast-numerics;--fast-numerics --fast-schedule')")
    p.add_argument("--speed", action="append", default=[], metavar="FIELD=VALUE",
                   help="loop part: set a field of train/fast.py's SpeedConfig in every run (repeatable; e.g. "
                        "compile_mode=max-autotune-no-cudagraphs, overlap_reward=true, stream_priorities=false)")
    p.add_argument("--profile-steps", default=None, metavar="START:STOP", type=fast.step_window,
                   help="loop part: record torch.profiler (CPU and, on CUDA, every stream's kernels, MuJoCo Warp's "
                        "included) from env step START to STOP of each run; profile.txt (operators and kernels by "
                        "device time) and profile.json.gz (a Chrome/Perfetto trace) in its run directory "
                        "(keep it with --loop-run-dir)")
    p.add_argument("--sync-timers", action="store_true",
                   help="loop part: every run with synchronised timers (the GPU is synchronised at every phase "
                        "boundary, so summary.json's timers_s charge GPU work to the phase that queued it; slower)")
    p.add_argument("--loop-run-dir", default=None, metavar="DIR",
                   help="loop part: keep each run's directory as DIR/loop_<i> (DIR/loop_0_sync for --loop-sync's run)")
    p.add_argument("--loop-sync", action=argparse.BooleanOptionalAction, default=True,
                   help="loop part: also run the first variant with synchronised timers (SpeedConfig.sync_timers: "
                        "summary.json's timers_s charge GPU work to the phase that queued it; a per-phase profile)")
    p.add_argument("--loop-eval-every", type=int, default=None,
                   help="loop part: env steps between evaluations (default: none before the end)")
    p.add_argument("--replay-capacity", type=int, default=100_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also append the rows as JSON lines to this file")
    args = p.parse_args(argv)
    device = common.resolve_device(args.device)
    common.set_threads(args.threads)
    header = {"part": "device", "device": str(device), "name": device_name(device), "torch": torch.__version__,
              "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    print(f"device: {header['name']} ({device}), torch {torch.__version__}", flush=True)
    rows = [header]
    parts = {"sac": bench_sac, "sac_streams": bench_sac_streams, "reward": bench_reward, "reward_train": bench_reward_train,
             "reward_rounds": bench_reward_rounds, "env": bench_env,
             "labels": bench_labels, "pool": bench_pool, "loop": bench_loop}
    for name in [x.strip() for x in args.parts.split(",") if x.strip()]:
        if name not in parts:
            raise SystemExit(f"unknown part {name!r}; choose from {', '.join(parts)}")
        got = parts[name](args, device)
        print(table(got), flush=True)
        rows += got
    if args.out:
        with open(args.out, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    return rows


if __name__ == "__main__":
    main()
