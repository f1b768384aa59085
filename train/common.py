"""Small helpers shared by the training scripts in train/.

Everything here is about the plumbing around learning, not learning itself:

* ``resolve_device``   -- "auto" / "cpu" / "cuda" to a ``torch.device``.
* ``seed_everything``  -- seed python, numpy and torch in one call.
* ``RunDir``           -- the crash-safe run directory (README.md, "Where results go"):
                          atomic JSON writes, fsync'ed JSON-lines appends.
* ``code_version``     -- the git commit (and whether the tree is dirty) for config.json.
* ``available_memory`` -- free RAM (or free GPU memory) in bytes, for the replay memory check.
* ``ScalarLogger``     -- TensorBoard scalars when tensorboard is installed, a no-op otherwise.
* ``make_progress``    -- a tqdm progress bar (env steps/s and ETA), quiet when not on a terminal.
* ``StopRequests``     -- SIGTERM / Ctrl-C become a clean stop at the loop's next step.
* ``pearson``          -- Pearson's r of two tensors, on their device.
* ``EXIT_*``, ``exit_status`` -- the exit codes of a run that stopped before its last step.

Speed (CUDA graphs, torch.compile, streams, timers, the profiler) lives in train/fast.py.

The scripts in train/ are flat and import each other by putting train/ on ``sys.path``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import pathlib
import random
import signal
import subprocess
import threading
import sys
from typing import Any, Iterable

import numpy as np
import torch

TRAIN_DIR = pathlib.Path(__file__).resolve().parent
REPO_DIR = TRAIN_DIR.parent

# Flag names whose values must never be written to disk (config.json, events, ...): a name
# equal to one of these words or ending in "_<word>" ("api_key", "hf_token"; not "max_tokens"
# and not "api_key_env", which holds the *name* of an environment variable).
SECRET_WORDS = ("key", "api_key", "token", "secret", "password", "authorization")


# --------------------------------------------------------------------------------------------
# exit codes and stop requests
# --------------------------------------------------------------------------------------------
# A training script exits 0 only when it ran to its last step. Every early stop leaves a
# checkpoint to --resume from (rapid.py) and says why on stderr and in summary.json.
EXIT_COMPLETE = 0
EXIT_WALL_CLOCK = 3     # --max-wall-s reached
EXIT_LABELER = 4        # the labeller stopped the run: out of credit (402), circuit breaker, ...
# a signal: 128 + its number, as a shell reports a process killed by it (SIGINT 130, SIGTERM 143)


def pearson(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of two tensors (flattened), in float64, as a 0-d tensor on their
    device (no host sync); NaN when either side is (numerically) constant."""
    x, y = x.double().flatten(), y.double().flatten()
    xc, yc = x - x.mean(), y - y.mean()
    den = torch.sqrt((xc * xc).sum() * (yc * yc).sum())
    return torch.where(den > 1e-12, (xc * yc).sum() / den.clamp_min(1e-300), torch.full_like(den, float("nan")))


def signal_exit_code(signum: int) -> int:
    return 128 + int(signum)


class StopRequests:
    """SIGTERM and SIGINT (Ctrl-C) turn into a stop request that the training loop reads between
    steps, so a job scheduler's or a user's stop still saves a checkpoint and summary.json.

    A second signal of either kind gets the default behaviour (KeyboardInterrupt for Ctrl-C,
    termination for SIGTERM): a loop stuck in a long call can still be stopped at once.
    Handlers can only be installed from the main thread; elsewhere this is inert.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.reason: str | None = None
        self.code = EXIT_COMPLETE
        self._old: dict = {}

    def __enter__(self) -> "StopRequests":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}

    def _handle(self, signum, frame) -> None:
        if self.reason is not None:          # the second one: stop now
            self.__exit__()
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            os.kill(os.getpid(), signum)
            return
        name = signal.Signals(signum).name
        self.reason = f"{name} received"
        self.code = signal_exit_code(signum)
        print(f"{name}: stopping at the next step (checkpoint and summary.json first; "
              f"send it again to stop at once)", file=sys.stderr, flush=True)


def exit_status(summary: dict, script: str) -> int:
    """The exit code of a finished script run, with the stop's reason on stderr when it is not 0."""
    code = int(summary.get("exit_code") or 0)
    if code:
        print(f"{script}: stopped at {summary.get('env_steps')} env steps before the last step: "
              f"{summary.get('stopped_reason')} (exit {code})", file=sys.stderr, flush=True)
    return code


# --------------------------------------------------------------------------------------------
# device and seeding
# --------------------------------------------------------------------------------------------
class _HelpAll(argparse.Action):
    """``--help-all``: the help with every flag, the advanced ones included."""

    def __init__(self, option_strings, dest, hidden=(), **kwargs):
        self.hidden = list(hidden)
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        for action, text in self.hidden:
            action.help = text
        parser.print_help()
        parser.exit()


def hide_advanced(parser: argparse.ArgumentParser, advanced: Iterable[str], what: str) -> None:
    """Keep the flags whose ``dest`` is in ``advanced`` out of ``--help`` (they still work, and
    their defaults are the paper's values); ``--help-all`` prints every flag. ``what`` names the
    hidden ones in ``--help-all``'s own line."""
    advanced = set(advanced)
    unknown = advanced - {a.dest for a in parser._actions}
    if unknown:
        raise ValueError(f"hide_advanced: no such flags {sorted(unknown)}")
    hidden = []
    for action in parser._actions:
        if action.dest in advanced and action.help is not argparse.SUPPRESS:
            hidden.append((action, action.help))
            action.help = argparse.SUPPRESS
    parser.add_argument("--help-all", action=_HelpAll, hidden=hidden,
                        help=f"show every flag, with the {len(hidden)} advanced ones ({what})")


def resolve_device(name: str = "auto") -> torch.device:
    """Map ``--device`` to a torch device. "auto" picks CUDA when it is available."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {name} was asked for, but torch sees no CUDA device")
    return torch.device(name)


def device_name(device: torch.device) -> str:
    """What ran the run, for config.json (figures name their card): the CUDA card's name, or the
    CPU's model and the cores this process may use."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            model = next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), model)
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model} ({cores} cores)"


class CardShare:
    """How many GPU processes shared this run's card: a daemon thread asks ``nvidia-smi`` every
    ``every_s`` seconds for the compute processes on the card (by UUID, so a multi-GPU host
    counts this card only) and keeps the counts. Runs time-slice a shared card, so a run's hours
    are only comparable with those of runs that shared it alike; ``stats()`` goes to summary.json.
    Without ``nvidia-smi`` (or on the CPU) it records nothing and says why."""

    def __init__(self, uuid: str | None, every_s: float = 30.0, command: str = "nvidia-smi"):
        import threading

        self.uuid = (uuid or "").lower().removeprefix("gpu-")
        self.every_s, self.command = every_s, command
        self.counts: list[int] = []
        self.error: str | None = None if uuid else "no CUDA card"
        self._stop = threading.Event()
        self._thread = None
        if uuid:
            self._thread = threading.Thread(target=self._loop, name="card-share", daemon=True)
            self._thread.start()

    @classmethod
    def of(cls, device: torch.device, every_s: float = 30.0) -> "CardShare":
        uuid = None
        if device.type == "cuda":
            try:
                uuid = str(torch.cuda.get_device_properties(device).uuid)
            except (AttributeError, RuntimeError):
                uuid = None
        share = cls(uuid, every_s)
        if device.type == "cuda" and uuid is None:
            share.error = "the card's UUID is unknown to torch"
        return share

    def sample(self) -> int | None:
        """One count of the compute processes on the card (this one included), or None."""
        import subprocess

        try:
            out = subprocess.run([self.command, "--query-compute-apps=gpu_uuid,pid", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError) as e:
            self.error = f"{self.command}: {e}"
            return None
        if out.returncode != 0:
            self.error = f"{self.command} exited {out.returncode}: {out.stderr.strip()[:200]}"
            return None
        pids = {line.split(",")[1].strip() for line in out.stdout.splitlines()
                if line.count(",") >= 1 and line.split(",")[0].strip().lower().removeprefix("gpu-") == self.uuid}
        return len(pids)

    def _loop(self) -> None:
        while True:
            n = self.sample()
            if n is not None:
                self.counts.append(n)
            if self._stop.wait(self.every_s):
                return

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=15)

    def stats(self) -> dict:
        """{'samples', 'max', 'mean', 'every_s'} of the counts, or {'samples': 0, 'error'}."""
        if not self.counts:
            return {"samples": 0, "error": self.error or "no sample yet"}
        if max(self.counts) == 0:      # not even this process: the card's process list is hidden here
            return {"samples": len(self.counts), "error": f"{self.command} lists no process on the card, not even "
                                                          "this one (a container without the host's process table?)"}
        return {"samples": len(self.counts), "max": max(self.counts),
                "mean": round(sum(self.counts) / len(self.counts), 3), "every_s": self.every_s}


def resolve_backend(name: str, device: torch.device) -> str:
    """Map ``--backend`` to an env backend: "auto" is MuJoCo Warp on a CUDA device when it
    imports, else the CPU engine ("mujoco")."""
    import importlib.util

    has_warp = importlib.util.find_spec("mujoco_warp") is not None and importlib.util.find_spec("warp") is not None
    if name == "auto":
        return "warp" if device.type == "cuda" and has_warp else "mujoco"
    if name == "warp" and not has_warp:
        raise SystemExit("--backend warp needs MuJoCo Warp: pip install -e '.[gpu]' (mujoco-warp, warp-lang)")
    if name not in ("mujoco", "warp"):
        raise SystemExit(f"--backend must be auto, mujoco or warp, not {name!r}")
    return name


def to_numpy(x) -> np.ndarray:
    """Env outputs as numpy (the warp backend returns torch tensors; this copies them to the host)."""
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (CUDA); a no-op on the CPU. For honest timers only."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def set_threads(n: int) -> None:
    """Torch intra-op threads. 0 = one thread: SAC's small MLPs gain little from more, and on a
    busy machine several spinning threads per process make updates many times slower."""
    torch.set_num_threads(max(1, n))


def seed_everything(seed: int) -> np.random.Generator:
    """Seed python's, numpy's and torch's global generators; return a numpy Generator."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def load_optimizer_state(opt: torch.optim.Optimizer, state: dict) -> None:
    """``opt.load_state_dict(state)`` keeping ``opt``'s own implementation flags (foreach, fused,
    capturable): a state dict carries those of the optimiser it came from, which may differ
    (a checkpoint of a compiled run loaded into an uncompiled agent, or the reverse)."""
    impl = [{k: g[k] for k in ("foreach", "fused", "capturable") if k in g} for g in opt.param_groups]
    opt.load_state_dict(state)
    for g, flags in zip(opt.param_groups, impl):
        g.update(flags)


# --------------------------------------------------------------------------------------------
# memory
# --------------------------------------------------------------------------------------------
def available_memory(device: torch.device | str = "cpu") -> int:
    """Bytes that can still be allocated on ``device``: MemAvailable for RAM, free GPU memory
    (``torch.cuda.mem_get_info``) for CUDA."""
    device = torch.device(device)
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    # Non-Linux fallback: free physical pages.
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


# --------------------------------------------------------------------------------------------
# run directory
# --------------------------------------------------------------------------------------------
def code_digest() -> str:
    """SHA-256 over the source that runs (train/*.py and franka_pref_envs/**/*.py, by relative
    path and content): identifies the code even where git cannot (an archive, a copied tree)."""
    import hashlib

    h = hashlib.sha256()
    files = sorted(REPO_DIR.glob("train/*.py")) + sorted(REPO_DIR.glob("franka_pref_envs/**/*.py"))
    for f in files:
        h.update(str(f.relative_to(REPO_DIR)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def code_version() -> dict:
    """The git commit of the repository, whether the working tree had local changes, and a
    digest of the source files themselves (``code_sha256``)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO_DIR, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD") or None
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"git_commit": commit, "git_dirty": dirty, "code_sha256": code_digest()}


def strip_secrets(config: dict, secret_values: tuple = ()) -> dict:
    """Drop every entry whose name is a credential's (api_key, token, ...) or whose value is one
    of ``secret_values`` (e.g. the API key read from the environment)."""
    def secret_name(name: str) -> bool:
        name = name.lower()
        return any(name == w or name.endswith("_" + w) for w in SECRET_WORDS)
    secrets = {v for v in secret_values if v}
    return {k: v for k, v in config.items()
            if not secret_name(k) and not (isinstance(v, str) and v in secrets)}


def to_jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, pathlib.Path):
        return str(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def default_run_dir(env_id: str, config_name: str, seed: int) -> pathlib.Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return pathlib.Path("runs") / f"{env_id}-{config_name}-s{seed}-{stamp}"


class RunDir:
    """One run's directory. Writes are crash safe:

    * ``write_json`` writes to a temporary file, fsyncs it and renames it over the target, so a
      reader (or a resume after kill -9) sees either the old or the new file, never half of one.
    * ``append_jsonl`` appends one line and fsyncs, so a line that was reported written survives a
      crash of the process.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    def __truediv__(self, name: str) -> pathlib.Path:
        return self.path / name

    def write_json(self, name: str, obj: Any) -> pathlib.Path:
        target = self.path / name
        atomic_write_bytes(target, (json.dumps(to_jsonable(obj), indent=2) + "\n").encode())
        return target

    def read_json(self, name: str) -> Any:
        with open(self.path / name) as fh:
            return json.load(fh)

    def append_jsonl(self, name: str, record: dict | Iterable[dict]) -> None:
        records = [record] if isinstance(record, dict) else list(record)
        if not records:
            return
        text = "".join(json.dumps(to_jsonable(r)) + "\n" for r in records)
        with open(self.path / name, "a") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    def read_jsonl(self, name: str) -> list[dict]:
        """All complete lines of a JSON-lines file (a torn last line from a crash is skipped)."""
        path = self.path / name
        if not path.exists():
            return []
        out = []
        with open(path) as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
        return out

    def rewrite_jsonl(self, name: str, records: list[dict]) -> None:
        text = "".join(json.dumps(to_jsonable(r)) + "\n" for r in records)
        atomic_write_bytes(self.path / name, text.encode())


def atomic_write_bytes(target: pathlib.Path, data: bytes) -> None:
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)


def atomic_torch_save(obj: Any, target: pathlib.Path) -> None:
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)


def atomic_savez(target: pathlib.Path, **arrays: np.ndarray) -> None:
    """``np.savez`` to ``target`` atomically (``target`` should end in .npz)."""
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)


# --------------------------------------------------------------------------------------------
# logging
# --------------------------------------------------------------------------------------------
class ScalarLogger:
    """TensorBoard scalars under ``<run_dir>/tb`` when tensorboard is installed; else nothing.
    metrics.jsonl is always written by the scripts themselves."""

    def __init__(self, run_dir: pathlib.Path, enabled: bool = True):
        self.writer = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter  # needs the tensorboard package
        except Exception:  # ImportError, or tensorboard missing inside torch's import
            return
        self.writer = SummaryWriter(log_dir=str(pathlib.Path(run_dir) / "tb"))

    def scalars(self, step: int, values: dict) -> None:
        if self.writer is None:
            return
        for name, value in values.items():
            if isinstance(value, (bool, int, float, np.integer, np.floating)) and value is not None:
                self.writer.add_scalar(name, float(value), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def make_progress(total: int, initial: int = 0, enabled: bool | None = None, desc: str = "env steps"):
    """A tqdm bar counting env steps (shows steps/s and ETA). ``enabled=None``: only on a tty."""
    from tqdm import tqdm
    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, initial=initial, disable=not enabled, unit="step", desc=desc,
                dynamic_ncols=True, smoothing=0.05)
