"""Speed: everything that makes the training loop fast, in one place.

Nothing here is part of the algorithm. The loop (train/rapid.py), the agent (train/sac.py) and
the reward model (train/reward_model.py) are written as plain PyTorch; this module decides, once
per run, how they run on the device, in the manner of LeanRL's ``*_torchcompile.py`` scripts:
the pure update functions are wrapped at one site (``compile_fn``, ``CudaGraphs``) and the rest
of the code calls them as before.

``SpeedConfig`` holds every speed choice, one docstring per field. ``SpeedConfig.for_device``
gives the measured best for a device (docs/performance.md has every measurement); two opt-ins
change more than speed and are the only speed switches of rapid.py and sac.py:

  --fast-numerics   TF32 matrix products and bfloat16 reward-model training (other rounding)
  --fast-schedule   overlapped SAC updates and evaluation, labels asked in the background (an
                    order of work beyond the paper's)

Both are recorded in config.json (``fast_numerics``, ``fast_schedule``, and the resolved
``speed`` dict). The other fields are fixed per device; train/bench.py sets them for
measurements (``--speed FIELD=VALUE``), together with the profiling fields (``sync_timers``,
``profile_steps``).

Also here: the Adam variants for graphs and compiled steps (``adam``), the CUDA-graph wrapper
(``CudaGraphs``), CUDA streams and priorities (``Streams``, ``on_stream``), the host-vs-GPU queue
depth (``QueueDepth``), phase timers (``Timers``), the profiler window (``StepProfiler``), and the
reward model's alternative convolution kernels (``conv_gemm``, ``conv_relu``, ``pad_first_layer``).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import gzip
import json
import shutil
import threading
import time

import torch
import torch.nn.functional as F

import common


# --------------------------------------------------------------------------------------------
# the configuration
# --------------------------------------------------------------------------------------------
COMPILE_MODES = {"default": None, "max-autotune-no-cudagraphs": "max-autotune-no-cudagraphs"}
REWARD_CONVS = ("auto", "grouped", "per-member", "gemm")

# the fields each opt-in turns on (on every device: on the CPU the numerics fields change nothing)
NUMERICS_FIELDS = ("tf32", "reward_bf16_training")
SCHEDULE_FIELDS = ("overlap_updates", "overlap_eval", "async_labels")


@dataclasses.dataclass
class SpeedConfig:
    """How the loop runs on its device. The defaults of the dataclass are the plain eager path;
    ``for_device`` gives the measured best for a device (use that)."""

    # ---- fixed per device (the measured best; train/bench.py may set them)
    cuda_graphs: bool = False
    """CUDA: capture the SAC update (minibatch sampling included) and the reward model's
    minibatch step in CUDA graphs and replay them (0.82 ms per SAC update against 6-10 ms eager,
    H100). On by default on CUDA; nothing on the CPU."""
    compile: bool = False
    """CUDA: torch.compile the SAC loss functions (and, with ``compile_optimizer``, the gradient
    clipping, the Adam steps and the Polyak step, and the reward model's Adam step); a minute of
    compiling once. On by default on CUDA (0.82 -> 0.36 ms per update with the rest, H100)."""
    compile_mode: str = "default"
    """torch.compile's mode for the SAC losses: ``default`` or ``max-autotune-no-cudagraphs``
    (Triton matmuls timed and fused with bias and ReLU: 15% faster updates, but ~200 s of tuning
    per machine, more than it saves in one 1M run unless inductor's cache is warm)."""
    compile_optimizer: bool = True
    """With ``compile``: the clipping and Adam steps compiled too (foreach Adam fused by inductor)
    instead of torch's fused Adam kernel, whose few thread blocks leave the GPU idle (0.44 ->
    0.37 ms per update, H100)."""
    compile_backend: str | None = None
    """torch.compile's backend: None = inductor, on CUDA only; a named backend compiles on any
    device (the tests use ``aot_eager`` on the CPU: traced like the GPU path, no kernels)."""
    stream_priorities: bool = False
    """CUDA: the loop's own work, its SAC updates and the training env's physics on
    high-priority streams; evaluation and the reward update on default-priority ones (1.45x the
    loop's env steps/s, H100). On by default on CUDA; nothing on the CPU."""
    cudnn_benchmark: bool = False
    """CUDA: cuDNN times its convolution algorithms once per input shape (the reward model's
    shapes are fixed). On by default on CUDA."""
    reward_convs: str = "auto"
    """The reward ensemble's convolutions: ``grouped`` (one kernel per layer for all members),
    ``per-member`` (one dense convolution per member), ``gemm`` (each layer one matrix product
    on gathered patches, no cuDNN), ``auto`` = grouped on CUDA, per member on the CPU (measured
    fastest on each; gemm was no faster on an H200 and 4-5x slower on the CPU)."""
    reward_fused_inference: bool = False
    """CUDA, float32 scoring and relabelling: cuDNN's fused convolution + bias + ReLU kernels
    (the same function; +3% relabelling, H200). On by default on CUDA."""
    reward_fixed_shapes: bool = False
    """The reward model's ragged work in fixed shapes: each epoch's last, smaller minibatch padded
    to the full size with rows of weight 0 (and replayed from a CUDA graph), the round's held-out
    check and stability frames scored in a few batch sizes (``RewardEnsemble.pad_last_minibatch``;
    the same numbers). With ``cudnn_benchmark`` every new shape was tuned again: 0.7-1 s on each
    round with a new last-minibatch size, ~56-60 s per never-freezing run (H200, 2026-12-25h). On
    by default on CUDA (on a CPU it only adds the padding's work)."""
    reward_channels_last: bool = False
    """The reward model's convolutions in NHWC layout (measured: no gain, H100)."""
    reward_first_layer_channels: int = 3
    """Grouped path: zero-pad each image's RGB to this many channels before the first layer
    (the same numbers; 4 or 8 suit cuDNN's tensor-core kernels; not measured)."""
    relabel_batch: int = 256
    """Images per reward-model batch when relabelling and scoring (256 on the CPU, 4096 on CUDA)."""
    drop_images_after_freeze: bool = True
    """Free the replay buffer's images at the freeze (nothing reads them afterwards; memory)."""

    # ---- --fast-numerics (changes the rounding)
    tf32: bool = False
    """CUDA: float32 matrix products on TF32 tensor cores (10-bit mantissa inputs, float32
    accumulation): 0.57 -> 0.49 ms per SAC update (H100). ``--fast-numerics``."""
    reward_bf16_training: bool = False
    """The reward model's training convolutions under bfloat16 autocast (weights, optimiser and
    loss stay float32); on the CUDA paths only. ``--fast-numerics``."""
    reward_bf16: bool = False
    """Reward-model inference (scoring, relabelling, features) under bfloat16 autocast (measured:
    within the float32 path's range, so not part of ``--fast-numerics``)."""

    # ---- --fast-schedule (changes the order of the work, beyond the paper)
    overlap_updates: bool = False
    """An iteration's SAC updates are queued before its env step (on the buffer without that
    step's transitions), on CUDA on a stream of their own, alongside the physics, rendering and
    scoring. The update budget and the acting policy are unchanged. ``--fast-schedule``."""
    overlap_eval: bool = False
    """Each evaluation is played one env step per loop iteration alongside training, by a frozen
    copy of the policy (on CUDA on a stream of its own); training takes the same steps.
    ``--fast-schedule`` (with ``overlap_updates``: 720 -> 633 s for 1M C5 steps, H100)."""
    async_labels: bool = False
    """A round's pairs go to the labeller in a background thread while rollout and SAC go on
    (the first labelling stays synchronous; at most one round in flight). ``--fast-schedule``."""
    stage_transitions: int = 1
    """Hold back this many transitions (at least), then score their frames in one batch and store
    them in one write (``replay.TransitionStage``); 1: every step, as the paper. For one-env runs
    (C1, C2), where a step scores and stores a single frame: the buffer lags the envs by fewer than
    this + num_envs transitions. ``rapid.py --stage-transitions N``; not in ``--fast-schedule``."""
    act_on_host: bool = False
    """Host observations (the CPU backend; one-env runs, C1 and C2): the policy acts on the host
    from a copy of the actor's weights that each step's SAC updates publish (queued behind them,
    copied to host memory without blocking), using the second-newest copy, i.e. the weights of
    two steps' updates ago; so acting never waits for the GPU's updates, which run alongside the
    physics and rendering, and the host runs at most two steps ahead of them. Beyond the paper
    (the acting policy lags by up to two steps of updates: one each in C1/C2); on the CPU the
    same lag, so a CPU run shows what a GPU run does. ``rapid.py --act-on-host``."""
    overlap_reward: bool = False
    """The reward training and relabelling of each round (after the first) on a CUDA stream of
    their own while rollout and SAC go on (measured: no faster, 633.95 vs 633.25 s, H100)."""

    # ---- profiling (train/bench.py)
    sync_timers: bool = False
    """Synchronise the GPU at every phase boundary, so summary.json's ``timers_s`` charge GPU
    work to the phase that queued it (slower: host and GPU no longer overlap)."""
    profile_steps: str | None = None
    """``START:STOP`` env steps: record torch.profiler over that window; profile.txt (operators
    and kernels by device time) and profile.json.gz (a Chrome/Perfetto trace) in the run dir."""

    @classmethod
    def for_device(cls, device, fast_numerics: bool = False, fast_schedule: bool = False,
                   **overrides) -> "SpeedConfig":
        """The measured best for ``device`` (a ``torch.device`` or its name; CUDA is never
        touched), with the two opt-ins and then ``overrides`` (field names) applied."""
        cuda = torch.device(device).type == "cuda"
        fields = dict(cuda_graphs=cuda, compile=cuda, stream_priorities=cuda, cudnn_benchmark=cuda,
                      reward_fused_inference=cuda, reward_fixed_shapes=cuda, relabel_batch=4096 if cuda else 256)
        if fast_numerics:
            fields.update(dict.fromkeys(NUMERICS_FIELDS, True))
        if fast_schedule:
            fields.update(dict.fromkeys(SCHEDULE_FIELDS, True))
        unknown = sorted(set(overrides) - set(field_names()))
        if unknown:
            raise TypeError(f"unknown speed setting(s) {', '.join(unknown)}; SpeedConfig has {', '.join(field_names())}")
        fields.update(overrides)
        return cls(**fields).checked()

    def checked(self) -> "SpeedConfig":
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {', '.join(COMPILE_MODES)}, not {self.compile_mode!r}")
        if self.reward_convs not in REWARD_CONVS:
            raise ValueError(f"reward_convs must be one of {', '.join(REWARD_CONVS)}, not {self.reward_convs!r}")
        if self.reward_first_layer_channels < 3:
            raise ValueError("first_layer_channels must be >= 3 (the RGB channels)")
        if self.profile_steps is not None:
            step_window(self.profile_steps)
        if self.stage_transitions < 1:
            raise ValueError(f"stage_transitions must be >= 1 (1: no staging), not {self.stage_transitions}")
        return self

    def record(self) -> dict:
        """The fields as config.json's ``speed`` dict."""
        return dataclasses.asdict(self)


def field_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(SpeedConfig))


def resolve(device, speed: SpeedConfig | None, overrides: dict) -> SpeedConfig:
    """A constructor's speed: ``speed`` (default: the device's measured best) with ``overrides``."""
    if speed is None:
        return SpeedConfig.for_device(device, **overrides)
    return dataclasses.replace(speed, **overrides).checked() if overrides else speed


def add_speed_args(parser: argparse.ArgumentParser, schedule_help: str | None = None) -> None:
    """The two user-facing speed switches (rapid.py and sac.py)."""
    g = parser.add_argument_group("speed (the measured best for --device is the default; docs/performance.md)")
    g.add_argument("--fast-numerics", action=argparse.BooleanOptionalAction, default=False,
                   help="CUDA: TF32 matrix products and bfloat16 reward training (other rounding; recorded)")
    g.add_argument("--fast-schedule", action=argparse.BooleanOptionalAction, default=False,
                   help=schedule_help or "beyond the paper's order: updates, evaluation and labels overlapped (recorded)")


def step_window(text: str) -> str:
    """``START:STOP`` env steps, 0 <= START < STOP (``profile_steps``); an argparse type."""
    try:
        start, stop = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP (two integers), not {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"need 0 <= START < STOP, not {text!r}")
    return text


# config.json of runs before SpeedConfig recorded these fields as flat flags of the same names
OLD_NUMERICS_KEYS = ("tf32", "reward_bf16", "reward_bf16_training")
OLD_SCHEDULE_KEYS = ("overlap_updates", "overlap_eval", "async_labels", "overlap_reward")


def recorded_speed(config: dict) -> dict:
    """The speed fields a run's config.json records: its ``speed`` dict (runs since SpeedConfig),
    else the flat flags of older runs (same names). Fields it does not record (or recorded as
    null, like an old ``relabel_batch``) are left out."""
    nested = config.get("speed")
    src = nested if isinstance(nested, dict) else config
    return {k: src[k] for k in field_names() if src.get(k) is not None}


def recorded_switches(config: dict) -> dict:
    """``fast_numerics`` and ``fast_schedule`` of a run's config.json; for older runs, on where
    any of the flags they replace was on."""
    out = {}
    for name, old in (("fast_numerics", OLD_NUMERICS_KEYS), ("fast_schedule", OLD_SCHEDULE_KEYS)):
        out[name] = bool(config[name]) if config.get(name) is not None else any(bool(config.get(k)) for k in old)
    return out


def reward_model_fields(config: dict) -> dict:
    """The recorded speed fields that change what a run's reward model computes or how it is laid
    out (for rebuilding it from config.json, e.g. analysis/audit_reward.py)."""
    rec = recorded_speed(config)
    keys = ("reward_bf16", "reward_convs", "reward_channels_last", "reward_first_layer_channels")
    return {k: rec[k] for k in keys if k in rec}


def apply_process_settings(speed: SpeedConfig, device) -> None:
    """The process-wide torch settings: TF32 matmuls, and on CUDA cuDNN's benchmark mode."""
    torch.backends.cuda.matmul.allow_tf32 = bool(speed.tf32)
    if torch.device(device).type == "cuda":
        torch.backends.cudnn.benchmark = bool(speed.cudnn_benchmark)


# --------------------------------------------------------------------------------------------
# wrappers of pure functions: torch.compile and CUDA graphs
# --------------------------------------------------------------------------------------------
def compiles(speed: SpeedConfig, device) -> bool:
    """Whether ``compile`` applies on ``device``: inductor on CUDA, a named backend anywhere."""
    return bool(speed.compile) and (torch.device(device).type == "cuda" or speed.compile_backend is not None)


def compile_fn(fn, speed: SpeedConfig, elementwise: bool = False):
    """``fn`` through torch.compile (call only where ``compiles``): static shapes, the backend
    of ``speed`` (inductor by default) and its mode, or the default mode for ``elementwise``
    work (optimiser steps: clipping, Adam, Polyak)."""
    backend = speed.compile_backend or "inductor"
    mode = None if elementwise else COMPILE_MODES[speed.compile_mode]
    kw = dict(dynamic=False, backend=backend, **({"mode": mode} if backend == "inductor" and not elementwise else {}))
    return torch.compile(fn, **kw)


def allow_recompiles(copies: int) -> None:
    """Let torch.compile keep ``copies`` times its default number of compiled versions of a
    function. A compiled bound method (the SAC losses) is guarded on its object, so every
    further SAC instance in a process (``train/group.py``'s members) compiles it once more; past
    dynamo's limit (8 versions) it would silently fall back to eager for the rest of the run."""
    import torch._dynamo.config as dynamo
    for name, default in (("recompile_limit", 8), ("cache_size_limit", 8), ("accumulated_recompile_limit", 256)):
        if hasattr(dynamo, name):
            setattr(dynamo, name, max(int(getattr(dynamo, name)), default * int(copies)))


def prepare_thread() -> bool:
    """Make torch.compile usable on CUDA in the calling thread (``train/group.py`` runs each
    member's loop in a thread of its own). Inductor keeps its CUDA-graph tree managers in
    thread-local storage; torch releases before 2.12 set that storage up only in the thread that
    first imported ``torch._inductor.cudagraph_trees`` (and the autograd threads it starts), so a
    compiled optimiser step in any other thread failed an assertion on its first call (seen on
    an H200 with torch 2.11, 2026-12-24: the second member of a group died at its first SAC
    update). This gives the calling thread managers of its own, as newer torch does by itself
    and as a process of its own would have. Returns whether it set anything up (False: the
    thread had them already, or inductor is not available)."""
    try:
        from torch._inductor import cudagraph_trees as trees
    except Exception:  # noqa: BLE001 -- a torch without inductor: nothing to prepare
        return False
    local = trees.local
    if hasattr(local, "tree_manager_containers") or torch._C._is_key_in_tls("tree_manager_containers"):
        return False
    local.tree_manager_containers = {}
    local.tree_manager_locks = collections.defaultdict(threading.Lock)
    # what the thread's autograd threads copy from it
    torch._C._stash_obj_in_tls("tree_manager_containers", local.tree_manager_containers)
    torch._C._stash_obj_in_tls("tree_manager_locks", local.tree_manager_locks)
    return True


def adam(params, lr: float, device: torch.device | str, compiled_step: bool = False) -> torch.optim.Adam:
    """Adam as the training scripts use it. On CUDA capturable (the step count lives on the
    device, so a CUDA graph can replay the step) and fused (one kernel for all parameters); when
    the caller compiles the step (``compiled_step``), the foreach implementation instead, which
    torch.compile turns into a few kernels spread over the whole GPU. (The fused kernel gives
    each 64k-element chunk of the parameters one thread block: ~10 blocks for a SAC net or the
    reward ensemble, ~70 us per step on an H100.) On the CPU torch's default."""
    cuda = torch.device(device).type == "cuda"
    if compiled_step:
        return torch.optim.Adam(params, lr=lr, foreach=True, capturable=cuda)
    if cuda:
        return torch.optim.Adam(params, lr=lr, fused=True, capturable=True)
    return torch.optim.Adam(params, lr=lr)


class CudaGraphs:
    """Training steps captured once in CUDA graphs and replayed, one graph per key.

    ``graphs(key, fn)`` runs ``fn()`` (a whole training step: forward, backward, optimiser step,
    on tensors whose addresses do not change between calls) and returns its outputs. The first
    ``warmup`` calls (over all keys) run it eagerly on the capture stream: they are real steps,
    and they let autograd, cuBLAS/cuDNN and the optimisers allocate their state before a capture.
    After that a key's first call records ``fn`` into a graph (its own memory pool) and every
    call replays it: one launch instead of hundreds, no host synchronisation. ``fn`` returns
    None, a tensor, or a dict of tensors; a graph's outputs are copied inside it (a dict of
    same-dtype scalars as one stacked tensor, the values views of it), so they hold the
    values of the latest replay.

    Optimisers in ``fn`` must be ``capturable`` (their step counts on the device), random numbers
    come from torch's CUDA generator (graph-safe), and nothing in ``fn`` may read the device on
    the host. ``drop()`` forgets the graphs (after tensors they captured were replaced, e.g. on
    loading optimiser state); the next calls warm up and capture again."""

    def __init__(self, device: torch.device | str, warmup: int = 3):
        self.device = torch.device(device)
        if self.device.type != "cuda":
            raise ValueError("CUDA graphs need a CUDA device")
        self.warmup = int(warmup)
        self._stream = None
        self.drop()

    def drop(self) -> None:
        self._graphs: dict = {}
        self._warm = 0

    def __contains__(self, key) -> bool:
        return key in self._graphs

    def __len__(self) -> int:
        return len(self._graphs)

    def on_side_stream(self, fn):
        """``fn()`` on the capture stream, ordered after the current stream's queued work and
        before its later work (eager warm-up must run on the stream that is later captured)."""
        if self._stream is None:
            self._stream = torch.cuda.Stream(self.device)
        current = torch.cuda.current_stream(self.device)
        self._stream.wait_stream(current)
        with torch.cuda.stream(self._stream):
            out = fn()
        current.wait_stream(self._stream)
        return out

    def __call__(self, key, fn):
        if key in self._graphs:
            graph, out = self._graphs[key]
            graph.replay()
            return out
        if self._warm < self.warmup:
            self._warm += 1
            return self.on_side_stream(fn)
        graph = torch.cuda.CUDAGraph()

        def record():
            with torch.cuda.graph(graph, stream=self._stream):
                out = fn()
                if torch.is_tensor(out):
                    out = out.clone()
                elif out:
                    vals = list(out.values())
                    if all(v.dim() == 0 and v.dtype == vals[0].dtype for v in vals):
                        # scalars (SAC's diagnostics): one stacked copy, the outputs views of it
                        packed = torch.stack(vals)
                        out = {k: packed[i] for i, k in enumerate(out)}
                    else:
                        out = {k: v.clone() for k, v in out.items()}
            return out

        torch.cuda.synchronize(self.device)
        out = self.on_side_stream(record)   # recording runs nothing: replay once for this call
        self._graphs[key] = (graph, out)
        graph.replay()
        return out


# --------------------------------------------------------------------------------------------
# streams, queue depth, timers, profiler
# --------------------------------------------------------------------------------------------
def high_stream_priority() -> int:
    """A CUDA stream priority that torch maps to the highest one it offers (priorities count
    down: 0 is the default and lowest; a value beyond the range is clamped to its end)."""
    return -(1 << 20)


@contextlib.contextmanager
def on_stream(stream, device):
    """Run the block on ``stream`` (None: on the current stream), ordered after the current
    stream's queued work and before its later work."""
    if stream is None:
        yield
        return
    current = torch.cuda.current_stream(device)
    stream.wait_stream(current)
    try:
        with torch.cuda.stream(stream):
            yield
    finally:
        current.wait_stream(stream)


class Streams:
    """The loop's CUDA streams (all None on the CPU): with ``stream_priorities`` the loop runs
    on a high-priority stream of its own (``loop``), the SAC updates and the training env's
    physics get high priority too (``high``, ``env_priority``); with ``overlap_reward`` the
    reward update gets a default-priority stream (``reward``)."""

    def __init__(self, device, speed: SpeedConfig):
        self.device = torch.device(device)
        cuda = self.device.type == "cuda"
        prioritise = bool(speed.stream_priorities) and cuda
        self.high = high_stream_priority() if prioritise else 0
        self.env_priority = -1 if prioritise else 0
        self.loop = torch.cuda.Stream(self.device, priority=self.high) if prioritise else None
        self.reward = torch.cuda.Stream(self.device) if speed.overlap_reward and cuda else None

    def on_loop(self):
        return on_stream(self.loop, self.device)


class QueueDepth:
    """How far the host runs ahead of the GPU, sampled once per loop iteration (``tick()``): an
    event is recorded on the current stream at every tick, and each tick counts the earlier
    events that the GPU has not reached yet. A depth of one or more at most ticks means the GPU
    is the limit (the host is queueing work for later iterations while it computes); a depth of
    zero means the GPU had caught up and was waiting for the host. Non-blocking (event queries);
    nothing on the CPU, where ``stats()`` is None."""

    def __init__(self, device: torch.device | str, cap: int = 64):
        self.enabled = torch.device(device).type == "cuda"
        self.cap = int(cap)
        self._events: collections.deque = collections.deque()
        self.ticks = self.depth_sum = self.behind = 0
        self.max_depth = 0

    def tick(self) -> None:
        if not self.enabled:
            return
        ev = self._events
        while ev and ev[0].query():
            ev.popleft()
        depth = len(ev)
        self.ticks += 1
        self.depth_sum += depth
        self.behind += depth > 0
        self.max_depth = max(self.max_depth, depth)
        if len(ev) >= self.cap:      # far behind: forget the oldest (the depth stays at the cap)
            ev.popleft()
        e = torch.cuda.Event()
        e.record()
        ev.append(e)

    def stats(self) -> dict | None:
        if not self.enabled or not self.ticks:
            return None
        return {"ticks": self.ticks, "mean_depth": round(self.depth_sum / self.ticks, 3),
                "share_gpu_behind": round(self.behind / self.ticks, 4), "max_depth": self.max_depth}


class Timers:
    """Wall seconds spent per phase of a loop, accumulated: ``with timers("env"): ...``.

    On a GPU most work is queued asynchronously, so a phase's host time says little about its
    GPU time. With ``sync=True`` the device is synchronised at every phase boundary, which
    charges GPU work to the phase that queued it (for profiling: it removes the overlap of host
    and device work, so the whole loop runs slower)."""

    def __init__(self, names, device: torch.device | str = "cpu", sync: bool = False):
        self.totals = {k: 0.0 for k in names}
        self.device, self.sync = torch.device(device), bool(sync)

    @contextlib.contextmanager
    def __call__(self, name: str):
        if self.sync:
            common.synchronize(self.device)
        t = time.perf_counter()
        try:
            yield
        finally:
            if self.sync:
                common.synchronize(self.device)
            self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - t

    def rounded(self, digits: int = 2) -> dict:
        return {k: round(v, digits) for k, v in self.totals.items()}


GPU_TRACE_CATEGORIES = ("kernel", "gpu_memcpy", "gpu_memset")


def gpu_overlap(trace_events: list, top_streams: int = 8) -> dict | None:
    """How the GPU's work in a torch.profiler (kineto) trace overlapped: its kernels, copies and
    fills (``cat`` kernel / gpu_memcpy / gpu_memset, complete events with ``ts`` and ``dur`` in
    microseconds) per CUDA stream (``args.stream``, else ``tid``). ``work_ms``: their durations
    summed; ``busy_ms``: the union of their intervals (the time anything ran on the card);
    ``concurrency`` = work / busy (1.0: one thing at a time, k: k streams' work side by side on
    average); ``busy_share``: busy over the window from the first start to the last end;
    ``per_stream_ms``: the ``top_streams`` busiest streams' summed durations. None without GPU events
    (a CPU run)."""
    items = []
    for e in trace_events:
        if e.get("ph") != "X" or e.get("cat") not in GPU_TRACE_CATEGORIES:
            continue
        try:
            start, dur = float(e["ts"]), float(e.get("dur", 0.0))
        except (KeyError, TypeError, ValueError):
            continue
        stream = (e.get("args") or {}).get("stream", e.get("tid"))
        items.append((start, start + max(dur, 0.0), stream))
    if not items:
        return None
    items.sort()
    busy, cur_s, cur_e = 0.0, items[0][0], items[0][1]
    per_stream: dict = {}
    for start, end, stream in items:
        per_stream[stream] = per_stream.get(stream, 0.0) + (end - start)
        if start > cur_e:
            busy += cur_e - cur_s
            cur_s, cur_e = start, end
        else:
            cur_e = max(cur_e, end)
    busy += cur_e - cur_s
    work = sum(per_stream.values())
    window = max(e for _, e, _ in items) - items[0][0]
    top = sorted(per_stream.items(), key=lambda kv: -kv[1])[:top_streams]
    return {"gpu_events": len(items), "streams": len(per_stream), "window_ms": round(window / 1000, 3),
            "busy_ms": round(busy / 1000, 3), "work_ms": round(work / 1000, 3),
            "concurrency": round(work / busy, 3) if busy > 0 else None,
            "busy_share": round(busy / window, 4) if window > 0 else None,
            "mean_event_us": round(work / len(items), 3),
            "per_stream_ms": {str(k): round(v / 1000, 3) for k, v in top}}


class StepProfiler:
    """``profile_steps`` ``START:STOP``: torch.profiler from env step START to STOP (or the end
    of the run); then profile.txt, profile.json.gz and a ``profile`` event in ``run``. ``at``
    is called once per loop iteration; without a window it does nothing."""

    def __init__(self, spec: str | None, device, run: common.RunDir):
        self.spec, self.device, self.run = spec, torch.device(device), run
        self._profiler, self._profiled, self._from = None, False, None

    def at(self, env_steps: int, end: bool = False) -> None:
        if not self.spec:
            return
        start, stop = (int(x) for x in self.spec.split(":"))
        prof = self._profiler
        if prof is None and not end and start <= env_steps < stop and not self._profiled:
            acts = [torch.profiler.ProfilerActivity.CPU]
            if self.device.type == "cuda":
                acts.append(torch.profiler.ProfilerActivity.CUDA)
            self._profiler = torch.profiler.profile(activities=acts)
            self._profiler.__enter__()
            self._from = env_steps
        elif prof is not None and (end or env_steps >= stop):
            common.synchronize(self.device)
            prof.__exit__(None, None, None)
            self._profiler, self._profiled = None, True
            key = "self_device_time_total" if self.device.type == "cuda" else "self_cpu_time_total"
            table = prof.key_averages().table(sort_by=key, row_limit=60, max_name_column_width=90)
            trace = self.run.path / "profile.json"
            prof.export_chrome_trace(str(trace))
            try:
                overlap = gpu_overlap(json.loads(trace.read_text()).get("traceEvents", []))
            except (OSError, ValueError, AttributeError):
                overlap = None
            head = f"env steps {self._from}..{env_steps}, device {self.device}\n"
            if overlap is not None:
                head += ("GPU work (kernels, copies, fills) of the whole process, every stream: " +
                         json.dumps(overlap) + "\n")
            (self.run.path / "profile.txt").write_text(f"{head}{table}\n")
            with open(trace, "rb") as src, gzip.open(str(trace) + ".gz", "wb") as dst:
                shutil.copyfileobj(src, dst)
            trace.unlink()
            self.run.append_jsonl("events.jsonl", {"event": "profile", "from_steps": self._from,
                                                   "to_steps": env_steps,
                                                   **({"gpu_overlap": overlap} if overlap is not None else {})})


# --------------------------------------------------------------------------------------------
# the reward model's alternative convolution kernels (train/reward_model.py picks them)
# --------------------------------------------------------------------------------------------
def conv_relu(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, stride: int, groups: int,
              fused: bool = False) -> torch.Tensor:
    """ReLU(conv2d(x, w, b)). With ``fused``, outside autograd and autocast on CUDA in float32:
    cuDNN's fused convolution + bias + ReLU (one kernel where the plain path runs three passes
    over the output); the same function, rounding aside."""
    if (fused and x.is_cuda and x.dtype == torch.float32 and not torch.is_grad_enabled()
            and not torch.is_autocast_enabled(x.device.type)):
        return torch.cudnn_convolution_relu(x, w, b, (stride, stride), (0, 0), (1, 1), groups)
    return F.relu(F.conv2d(x, w, b, stride=stride, groups=groups))


def pad_first_layer(x: torch.Tensor, w: torch.Tensor, groups: int, channels: int):
    """x (B, 3g, H, W) -> (B, cg, H, W) and w (o, 3, k, k) -> (o, c, k, k), the added
    channels zero (c = ``channels``), in x's memory layout."""
    c, (b, _, h, wd) = channels, x.shape
    nhwc = x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
    fmt = torch.channels_last if nhwc else torch.contiguous_format
    xp = x.new_zeros((b, groups, c, h, wd))
    xp[:, :, :3] = x.unflatten(1, (groups, 3))
    wp_ = F.pad(w, (0, 0, 0, 0, 0, c - 3))
    return xp.view(b, groups * c, h, wd).contiguous(memory_format=fmt), wp_.contiguous(memory_format=fmt)


def conv_gemm(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, stride: int, groups: int) -> torch.Tensor:
    """ReLU(convolution) without padding as one matrix product: x (B, H, W, groups*C) NHWC (any
    strides), w (groups*O, C, k, k), b (groups*O,) -> (B, Ho, Wo, groups*O) NHWC, contiguous.

    The patches are gathered once into a (B*Ho*Wo, groups*C*k*k) matrix whose column order,
    (channel, row, column) of the patch, is the filters' own; group g's columns are the g-th
    block, so with groups > 1 the product is with the block-diagonal matrix of the groups'
    filters (its zero blocks cost multiplications, not kernels: one dense product that the
    tensor cores run, where cuDNN's grouped kernels for these small channel counts are slow).
    Bias add and ReLU follow in place."""
    if torch.is_autocast_enabled(x.device.type):   # gather the patches in the product's dtype
        x = x.to(torch.get_autocast_dtype(x.device.type))
    bsz, _, _, ch = x.shape
    o, c, k, _ = w.shape
    patches = x.unfold(1, k, stride).unfold(2, k, stride)     # (B, Ho, Wo, groups*C, k, k), a view
    ho, wo = patches.shape[1], patches.shape[2]
    cols = patches.reshape(bsz * ho * wo, ch * k * k)
    wg = w.reshape(groups, o // groups, c * k * k).transpose(1, 2)   # (groups, C*k*k, O)
    wt = wg[0] if groups == 1 else torch.block_diag(*wg.unbind(0))
    out = torch.addmm(b, cols, wt)
    return out.relu_().view(bsz, ho, wo, o)
