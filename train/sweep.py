"""The paper's study grid for train/rapid.py: list it, run it from a queue, or write a SLURM array.

    python train/sweep.py --dry-run                          # the 135 commands
    python train/sweep.py                                    # run them: one process per local GPU, or on the CPU
    python train/sweep.py --tasks FrankaSoccer-v0 --configs C3 C5 --seeds 0 --jobs 2
    python train/sweep.py --slurm                            # write runs/sweep/sweep.sbatch (a job array)
    python train/sweep.py -- --total-steps 200000            # flags after '--' go to every rapid.py run
    python train/sweep.py --configs C5 --seeds 0 1 2 --together 3   # a task's three runs in one process
    python train/sweep.py --tasks FrankaOpenDrawer-v0 --only C4:0 C5:1 C5:2 --together 3   # chosen pairs

The grid: 5 tasks x 3 seeds x 9 configurations = 135 runs. The configurations are the presets of
rapid.py (C1, C2, C3, C4, C5, C3-two) and three variants of C5 with other pool features:
C5-px32 (32 x 32 grayscale), C5-px64 (64 x 64) and C5-encoder (the reward ensemble's features).

Each run has a fixed directory ``<root>/<task>-<name>-s<seed>`` (the run-dir contract of rapid.py;
a variant's config.json says config "C5" with its feature flags; ``--tag NAME`` makes it
``<task>-<name>-NAME-s<seed>``, for runs with other flags after ``--``), so the sweep can be stopped and
started again at any time. A directory that holds another run than the one asked for (its
config.json differs in the seed, the labeller's noise, the reward or a variant flag such as
``--freeze-guard``: ``RUN_IDENTITY``) is refused, never skipped as done or resumed:

* summary.json with ``complete: true``  -> finished, skipped
* checkpoint.pt                          -> interrupted, continued with ``rapid.py --resume DIR``
* a directory without a checkpoint       -> it died before its first evaluation: moved aside to
                                            ``DIR.failed-<time>`` (its paid labels stay there) and
                                            started again
* nothing                                -> started

The sweep exits 0 when every selected run has finished, 1 when a run failed, and otherwise with
the code of the first run that stopped early (3 --max-wall-s, 4 the labeller, 143 SIGTERM): run
the same command again to resume those.

Local runs: a queue, ``--jobs`` runs at a time (default: one per visible GPU, each pinned with
CUDA_VISIBLE_DEVICES and ``--device cuda``; one on a machine without a GPU). stdout/stderr of a run
go to ``<root>/logs/<task>-<name>-s<seed>.log``.

``--together K``: up to K runs of one task with the same env count (in the order above) go to
one process, ``train/group.py``, which steps their training envs as one batch (on a
GPU one physics launch and one render for all of them; each run keeps everything else its own).
The skip / resume / restart rules apply to each member; the group's log is
``<root>/logs/group-<first run>-x<K>.log``.

SLURM: ``--slurm`` writes ``<root>/sweep.sbatch``, an array job with one task per selected run; each
task calls ``sweep.py --run-index $SLURM_ARRAY_TASK_ID`` with the same filters, which applies the
same skip / resume rules to that one run. Submit it with ``sbatch <root>/sweep.sbatch``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import pathlib
import queue
import shlex
import subprocess
import sys
import threading
import time

TRAIN_DIR = pathlib.Path(__file__).resolve().parent
REPO_DIR = TRAIN_DIR.parent
TASKS = ["FrankaOpenDrawer-v0", "FrankaOpenWindow-v0", "FrankaPushButton-v0", "FrankaSoccer-v0",
         "FrankaSweepInto-v0"]
SEEDS = [0, 1, 2]
# name -> (rapid.py preset, extra flags)
CONFIGS: dict[str, tuple[str, list[str]]] = {
    "C1": ("C1", []),
    "C2": ("C2", []),
    "C3": ("C3", []),
    "C4": ("C4", []),
    "C5": ("C5", []),
    "C3-two": ("C3-two", []),
    "C5-px32": ("C5", ["--feature-res", "32"]),
    "C5-px64": ("C5", ["--feature-res", "64"]),
    "C5-encoder": ("C5", ["--sample-features", "encoder"]),
}


# what makes a run directory the run asked for: an existing directory whose config.json differs in
# one of these (another seed, labeller noise, reward, a variant beyond the paper) is another run, which
# the sweep neither skips as done nor resumes (analysis/collect_runs.py keeps results apart by them too)
RUN_IDENTITY = ("env", "config", "seed", "oracle_like", "prompt", "labeler", "vlm_model", "oracle_mistake",
                "oracle_equal", "reward", "success_bonus", "freeze_guard", "freeze_guard_rounds", "reward_label_noise",
                "reward_early_stop", "freeze_min_worth", "reward_pessimism", "oracle_abstain")


@dataclasses.dataclass(frozen=True)
class Run:
    task: str
    name: str
    seed: int
    tag: str = ""      # --tag: names a variant's runs apart from the grid's ("<task>-C5-guard-s1")

    @property
    def label(self) -> str:
        return f"{self.task}-{self.name}" + (f"-{self.tag}" if self.tag else "") + f"-s{self.seed}"


def parse_only(items) -> list[tuple[str, int]]:
    """``--only CONFIG:SEED ...`` -> [(config, seed), ...], each checked (a known configuration,
    an integer seed), duplicates refused."""
    pairs: list[tuple[str, int]] = []
    for item in items:
        name, sep, seed = str(item).rpartition(":")
        if not sep or not name:
            raise SystemExit(f"--only {item!r}: expected CONFIG:SEED, e.g. C5:1")
        if name not in CONFIGS:
            raise SystemExit(f"--only {item!r}: unknown configuration {name!r}; choose from {', '.join(CONFIGS)}")
        try:
            pair = (name, int(seed))
        except ValueError:
            raise SystemExit(f"--only {item!r}: the seed must be an integer") from None
        if pair in pairs:
            raise SystemExit(f"--only {item!r} is given twice")
        pairs.append(pair)
    return pairs


def grid(tasks=None, configs=None, seeds=None, tag: str = "", only=None) -> list[Run]:
    """The selected runs, in a fixed order (seed, then task, then configuration: a partial sweep
    first covers every task and configuration once). ``only``, a list of (configuration, seed)
    pairs, keeps just those of each task (``--only C5:1 C5:2 C4:0``: a group can then hold
    several configurations and seeds of one task without the rest of their cross product)."""
    if only:
        if configs or seeds is not None:
            raise SystemExit("--only names configurations and seeds itself; leave out --configs and --seeds")
        only = list(only)
        configs = list(dict.fromkeys(c for c, _ in only))
        seeds = sorted(dict.fromkeys(s for _, s in only))
    tasks = list(tasks or TASKS)
    configs = list(configs or CONFIGS)
    seeds = list(SEEDS if seeds is None else seeds)
    for name in configs:
        if name not in CONFIGS:
            raise SystemExit(f"unknown configuration {name!r}; choose from {', '.join(CONFIGS)}")
    for task in tasks:
        if task not in TASKS:
            raise SystemExit(f"unknown task {task!r}; choose from {', '.join(TASKS)}")
    runs = [Run(t, c, s, tag) for s in seeds for t in tasks for c in configs]
    return [r for r in runs if (r.name, r.seed) in only] if only else runs


def check_same_run(run: Run, root: pathlib.Path, extra: list[str]) -> None:
    """Refuse a run directory that holds another run than ``run`` with ``extra`` would make (see
    ``RUN_IDENTITY``): a variant swept into the root of the grid would otherwise count the grid's
    finished runs as its own, or resume them with its flags."""
    cfg = run_dir(root, run) / "config.json"
    if not cfg.exists():
        return
    import rapid_config   # the resolved flags of the command (imports torch, so only here)
    try:
        stored = json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError):
        return            # unreadable: the resume or restart rules deal with it
    wanted = vars(rapid_config.parse_args(member_argv(run, root, extra, "new")))
    defaults = vars(rapid_config.build_parser().parse_args([]))     # keys newer than the stored run
    diff = [f"{k}: {stored.get(k, defaults.get(k))!r} there, {wanted.get(k)!r} asked" for k in RUN_IDENTITY
            if k in wanted and stored.get(k, defaults.get(k)) != wanted.get(k)]
    if diff:
        raise SystemExit(f"{cfg.parent} holds another run than the one asked for ({'; '.join(diff)}): "
                         "sweep a variant into a --root of its own or name it with --tag")


def run_dir(root: pathlib.Path, run: Run) -> pathlib.Path:
    return pathlib.Path(root) / run.label


def state_of(path: pathlib.Path) -> str:
    """'done', 'resume', 'failed' (a directory that cannot be resumed) or 'new'."""
    summary = path / "summary.json"
    if summary.exists():
        try:
            if json.loads(summary.read_text()).get("complete"):
                return "done"
        except (OSError, json.JSONDecodeError):
            pass
    if (path / "checkpoint.pt").exists():
        return "resume"
    if path.exists() and any(path.iterdir()):
        return "failed"
    return "new"


def command(run: Run, root: pathlib.Path, extra: list[str], python: str = sys.executable,
            state: str | None = None, script: str | None = None) -> list[str]:
    """The rapid.py command line of ``run`` (fresh start, or --resume for an interrupted one)."""
    path = run_dir(root, run)
    state = state or state_of(path)
    script = script or str(TRAIN_DIR / "rapid.py")
    if state == "resume":
        return [python, script, "--resume", str(path), *extra]
    preset, flags = CONFIGS[run.name]
    return [python, script, "--config", preset, *flags, "--env", run.task, "--seed", str(run.seed),
            "--run-dir", str(path), *extra]


def execute(run: Run, root: pathlib.Path, extra: list[str], env: dict | None = None,
            runner=None) -> tuple[str, int | None]:
    """Apply the skip / resume / restart rules to one run and run it. Returns (state, returncode)."""
    runner = runner or subprocess.run
    path = run_dir(root, run)
    state = state_of(path)
    if state in ("done", "resume"):
        check_same_run(run, root, extra)
    if state == "done":
        return state, None
    if state == "failed":
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        path.rename(path.with_name(f"{path.name}.failed-{stamp}"))
    cmd = command(run, root, extra, state="resume" if state == "resume" else "new")
    logs = pathlib.Path(root) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    with open(logs / f"{run.label}.log", "a") as log:
        log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {state}: {shlex.join(cmd)}\n")
        log.flush()
        proc = runner(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    return state, proc.returncode


def member_argv(run: Run, root: pathlib.Path, extra: list[str], state: str) -> list[str]:
    """``run``'s rapid.py flags (its command without python and the script)."""
    return command(run, root, extra, python="python", state=state, script="rapid.py")[2:]


def groups(runs: list[Run], root: pathlib.Path, extra: list[str], size: int) -> list[list[Run]]:
    """``runs`` in groups of at most ``size`` (``--together``): runs of one task and env count go
    together, each joining the earliest such group with room, so groups are in the order of their
    first run."""
    import rapid_config   # the presets' env counts (imports torch, so only here)

    out: list[list[Run]] = []
    open_group: dict = {}
    for r in runs:
        key = (r.task, rapid_config.parse_args(member_argv(r, root, extra, "new")).num_envs)
        g = open_group.get(key)
        if g is None or len(g) >= size:
            g = open_group[key] = []
            out.append(g)
        g.append(r)
    return out


def group_options(stall_s: float | None = None, stacked_updates: bool = False) -> list[str]:
    """group.py's own flags for a sweep's groups (``--stall-s``, ``--stacked-updates``)."""
    return ([] if stall_s is None else ["--stall-s", f"{stall_s:g}"]) + (["--stacked-updates"] if stacked_updates else [])


def execute_group(members: list[Run], root: pathlib.Path, extra: list[str], env: dict | None = None,
                  runner=None, group_opts: list[str] | None = None) -> dict:
    """The skip / resume / restart rules for each member, then the ones left in one
    ``train/group.py`` process (with ``group_opts``, see ``group_options``). Returns
    {label: (state, returncode)}: a member's own exit code (its summary.json) where it wrote one,
    else the group's."""
    if len(members) == 1:
        return {members[0].label: execute(members[0], root, extra, env=env, runner=runner)}
    runner = runner or subprocess.run
    out, todo = {}, []
    for r in members:
        path = run_dir(root, r)
        state = state_of(path)
        if state in ("done", "resume"):
            check_same_run(r, root, extra)
        if state == "done":
            out[r.label] = (state, None)
            continue
        if state == "failed":
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            path.rename(path.with_name(f"{path.name}.failed-{stamp}"))
        todo.append((r, "resume" if state == "resume" else "new"))
    if not todo:
        return out
    if len(todo) == 1:
        r = todo[0][0]
        out[r.label] = execute(r, root, extra, env=env, runner=runner)
        return out
    cmd = [sys.executable, str(TRAIN_DIR / "group.py")] + list(group_opts or [])
    for r, state in todo:
        cmd += ["--run", shlex.join(member_argv(r, root, extra, state))]
    logs = pathlib.Path(root) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    name = f"group-{todo[0][0].label}-x{len(todo)}.log"
    for r, state in todo:
        with open(logs / f"{r.label}.log", "a") as log:
            log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {state}: in a group of {len(todo)}, log {name}\n")
    began = time.time()
    with open(logs / name, "a") as log:
        log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')}: {shlex.join(cmd)}\n")
        log.flush()
        proc = runner(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    for r, state in todo:
        summary = run_dir(root, r) / "summary.json"
        rc = proc.returncode
        try:
            if summary.stat().st_mtime >= began:
                rc = int(json.loads(summary.read_text()).get("exit_code") or 0)
        except (OSError, ValueError):
            pass
        out[r.label] = (state, rc)
    return out


def stopped_early(returncode: int | None) -> bool:
    """A run that stopped before its last step but left a checkpoint (--max-wall-s, the labeller,
    SIGTERM / Ctrl-C): the sweep run again resumes it. Any other non-zero code is a failure."""
    if not returncode:
        return False
    import common   # the exit codes live with the scripts (imports torch, so only here)
    return returncode in (common.EXIT_WALL_CLOCK, common.EXIT_LABELER) or returncode > 128 and \
        returncode - 128 in (int(s) for s in common.StopRequests.SIGNALS)


def outcome(state: str, returncode: int | None) -> str:
    if returncode is None:
        return state
    note = " (stopped early; run the sweep again to resume it)" if stopped_early(returncode) else ""
    return f"{state} -> exit {returncode}{note}"


def visible_gpus() -> list[str]:
    """Ids of the local GPUs (CUDA_VISIBLE_DEVICES when set, else torch's count; none without torch/CUDA)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g for g in env.split(",") if g.strip() and g.strip() != "-1"]
    try:
        import torch
        return [str(i) for i in range(torch.cuda.device_count())]
    except Exception:   # noqa: BLE001 -- no torch or a broken CUDA: CPU
        return []


def run_queue(runs: list[Run], root: pathlib.Path, extra: list[str], jobs: int | None = None,
              gpus: list[str] | None = None, runner=None, together: int = 1,
              group_opts: list[str] | None = None) -> dict:
    """Run ``runs`` from a queue: one worker per GPU (pinned), or ``jobs`` CPU workers; with
    ``together`` > 1 each queue entry is a group of runs for one process (``groups``; group.py's
    own flags ``group_opts``)."""
    gpus = visible_gpus() if gpus is None else gpus
    slots = gpus if gpus else [None] * max(1, jobs or 1)
    if gpus and jobs:
        slots = [gpus[i % len(gpus)] for i in range(jobs)]
    todo: queue.Queue = queue.Queue()
    for g in (groups(runs, root, extra, together) if together > 1 else [[r] for r in runs]):
        todo.put(g)
    results: dict = {}
    lock = threading.Lock()

    def worker(gpu):
        env = dict(os.environ)
        more = list(extra)
        if gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = gpu
            if "--device" not in more:
                more += ["--device", "cuda"]
        elif "--device" not in more:
            more += ["--device", "cpu"]
        while True:
            try:
                members = todo.get_nowait()
            except queue.Empty:
                return
            for label, (state, rc) in execute_group(members, root, more, env=env, runner=runner,
                                                        group_opts=group_opts).items():
                with lock:
                    results[label] = {"state": state, "returncode": rc, "gpu": gpu}
                    print(f"{label}: {outcome(state, rc)}", flush=True)

    threads = [threading.Thread(target=worker, args=(g,), daemon=True) for g in slots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def slurm_script(runs: list[Run], root: pathlib.Path, filters: list[str], extra: list[str],
                 partition: str | None = None, time_limit: str = "24:00:00", gpus_per_task: int = 1,
                 cpus_per_task: int = 8, mem: str = "64G") -> str:
    """An sbatch array script: task i runs ``sweep.py --run-index i`` with the same filters."""
    lines = ["#!/bin/bash", "#SBATCH --job-name=rapid-sweep", f"#SBATCH --array=0-{len(runs) - 1}",
             f"#SBATCH --time={time_limit}", f"#SBATCH --cpus-per-task={cpus_per_task}", f"#SBATCH --mem={mem}",
             f"#SBATCH --output={root}/logs/slurm-%A_%a.out"]
    if gpus_per_task:
        lines.append(f"#SBATCH --gres=gpu:{gpus_per_task}")
    if partition:
        lines.append(f"#SBATCH --partition={partition}")
    lines += ["", "# one selected run per array task (see the list below); finished runs are skipped,",
              "# interrupted ones resumed", f"cd {shlex.quote(str(REPO_DIR))}",
              shlex.join(["python", "train/sweep.py", "--root", str(root), *filters, "--run-index"])
              + ' "$SLURM_ARRAY_TASK_ID"' + (" -- " + shlex.join(extra) if extra else ""), ""]
    lines += [f"# {i}: {r.label}" for i, r in enumerate(runs)]
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="runs/sweep", help="where the run directories go")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help=f"subset of {', '.join(TASKS)}")
    p.add_argument("--configs", nargs="+", default=None, metavar="NAME", help=f"subset of {', '.join(CONFIGS)}")
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="SEED", help="subset of seeds (default 0 1 2)")
    p.add_argument("--only", nargs="+", default=None, metavar="CONFIG:SEED",
                   help="just these configuration/seed pairs of each task (e.g. C5:1 C5:2 C4:0), instead of "
                        "--configs x --seeds")
    p.add_argument("--tag", default="", metavar="NAME",
                   help="a variant's name in its run directories (<task>-<config>-NAME-s<seed>), so that it can "
                        "share a --root with the grid's runs")
    p.add_argument("--dry-run", action="store_true", help="print the commands (with their state) and exit")
    p.add_argument("--jobs", type=int, default=None, help="runs at a time (default: one per GPU, else 1)")
    p.add_argument("--together", type=int, default=1, metavar="K",
                   help="up to K runs of one task in one process (train/group.py: their envs one batch)")
    p.add_argument("--stall-s", type=float, default=None, metavar="S",
                   help="with --together: group.py --stall-s (a group whose batch stands still S seconds exits)")
    p.add_argument("--stacked-updates", action="store_true",
                   help="with --together: group.py --stacked-updates (the members' SAC updates as one stacked "
                        "update; needs --fast-schedule and equal update schedules)")
    p.add_argument("--slurm", action="store_true", help="write <root>/sweep.sbatch (a job array) instead of running")
    p.add_argument("--partition", default=None, help="SLURM partition")
    p.add_argument("--time-limit", default="24:00:00", help="SLURM time limit per run")
    p.add_argument("--run-index", type=int, default=None, help="run only the i-th selected run (SLURM array tasks)")
    return p


def main(argv=None) -> dict | list:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    args = build_parser().parse_args(argv)
    root = pathlib.Path(args.root)
    if args.tag and (not all(c.isalnum() or c in "._" for c in args.tag)):
        raise SystemExit(f"--tag {args.tag!r}: letters, digits, '.' and '_' only (it goes into directory names)")
    runs = grid(args.tasks, args.configs, args.seeds, args.tag, only=parse_only(args.only) if args.only else None)
    filters = ["--tag", args.tag] if args.tag else []
    for flag, values in (("--tasks", args.tasks), ("--configs", args.configs), ("--seeds", args.seeds),
                         ("--only", args.only)):
        if values:
            filters += [flag, *map(str, values)]

    if args.together < 1:
        raise SystemExit("--together must be >= 1")
    if args.together == 1 and (args.stall_s is not None or args.stacked_updates):
        raise SystemExit("--stall-s and --stacked-updates are group.py's: they need --together K (K > 1)")
    group_opts = group_options(args.stall_s, args.stacked_updates)
    if args.dry_run:
        lines = []
        for members in (groups(runs, root, extra, args.together) if args.together > 1 else [[r] for r in runs]):
            states = [state_of(run_dir(root, r)) for r in members]
            for r, st in zip(members, states):
                if st in ("done", "resume"):
                    check_same_run(r, root, extra)
            if len(members) == 1:
                script = os.path.relpath(TRAIN_DIR / "rapid.py")
                lines.append(f"[{states[0]}] " + shlex.join(command(members[0], root, extra, python="python",
                                                                      state=states[0], script=script)))
                continue
            cmd = ["python", os.path.relpath(TRAIN_DIR / "group.py")] + group_opts
            for r, state in zip(members, states):
                cmd += ["--run", shlex.join(member_argv(r, root, extra, state))]
            lines.append(f"[{' '.join(states)}] " + shlex.join(cmd))
        print("\n".join(lines))
        print(f"# {len(runs)} runs", file=sys.stderr)
        return lines
    if args.slurm:
        root.mkdir(parents=True, exist_ok=True)
        (root / "logs").mkdir(exist_ok=True)
        path = root / "sweep.sbatch"
        path.write_text(slurm_script(runs, root.resolve(), filters, extra, args.partition, args.time_limit))
        print(f"wrote {path} ({len(runs)} array tasks); submit with: sbatch {path}")
        return {"sbatch": str(path), "runs": len(runs)}
    if args.run_index is not None:
        if not 0 <= args.run_index < len(runs):
            raise SystemExit(f"--run-index {args.run_index} is outside 0..{len(runs) - 1}")
        r = runs[args.run_index]
        state, rc = execute(r, root, extra)
        print(f"{r.label}: {outcome(state, rc)}")
        if rc:
            raise SystemExit(rc)
        return {r.label: {"state": state, "returncode": rc}}
    results = run_queue(runs, root, extra, jobs=args.jobs, together=args.together, group_opts=group_opts)
    stopped = [k for k, v in results.items() if stopped_early(v["returncode"])]
    failed = [k for k, v in results.items() if v["returncode"] and k not in stopped]
    print(f"{len(results)} runs: {sum(v['state'] == 'done' for v in results.values())} already done, "
          f"{len(stopped)} stopped early" + (f" ({', '.join(stopped)})" if stopped else "")
          + f", {len(failed)} failed" + (f" ({', '.join(failed)})" if failed else ""))
    return results


def sweep_exit_code(results) -> int:
    """0 when every run finished; 1 when one failed; else the first early stop's code (resumable)."""
    if not isinstance(results, dict) or not all(isinstance(v, dict) and "returncode" in v for v in results.values()):
        return 0                              # --dry-run, --slurm: nothing was run here
    codes = [v["returncode"] for v in results.values() if v["returncode"]]
    if any(not stopped_early(c) for c in codes):
        return 1
    return codes[0] if codes else 0


if __name__ == "__main__":
    sys.exit(sweep_exit_code(main()))
