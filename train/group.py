"""Several runs of train/rapid.py in one process, their training envs one batch.

    python train/group.py --seeds 0 1 2 --root runs/g -- --env FrankaPushButton-v0 --config C5 --num-envs 50
    python train/group.py --run "--seed 0 --run-dir runs/a" --run "--config C3 --seed 0 --run-dir runs/b" \\
        -- --env FrankaPushButton-v0 --num-envs 50 --device cuda
    python train/group.py --run "--resume runs/a" --run "--resume runs/b"       # continue a stopped group

Each member is an ordinary run: its own flags (``--run``: a rapid.py command line; the flags after
``--`` go before every member's own, which win), seed, networks, replay buffer, reward model, labeller,
label rounds, freeze, evaluation envs and run directory; analysis/ reads it like any other. What
the members share is the training env: one vector env of ``K x --num-envs`` worlds, member ``k``
driving worlds ``k*N .. (k+1)*N - 1``, stepped once per loop iteration for all of them. On a GPU
(the warp backend) that is one physics graph launch and one render for K runs, where K processes
would each launch their own and time-slice the card; the members' own GPU work goes on CUDA
streams of their own threads, where the card can run it side by side.

How they take turns: each member's loop runs in a thread of its own, but only one runs at a time.
A member runs until its next env step (or the reset at its start), leaves its actions and hands
over to the next member in a fixed order; the last of a round steps the whole batch. So every
member's loop is exactly the loop of ``rapid.py`` (nothing is reordered inside a run), and on the
CPU each member keeps its own python, numpy and torch random streams across the turns: **a member
of a group on the CPU makes the same run, number for number, as the same command alone** (tests).
Each member's worlds are seeded as its env alone would be (``reset(options={"group_seeds": ...})``
of franka_pref_envs). On CUDA the members draw from one CUDA generator (captured graphs read the
generator's state, so it is not swapped between turns), and the card's sums are not deterministic
anyway: there a member is a sample of its configuration, as every GPU run is.

What a group needs of its members (checked before anything starts): the same task, scene,
``--num-envs``, device and backend; fresh runs and resumed runs may be mixed, and their step
counts, lengths, configurations and stops may differ (but not ``--fast-numerics``, whose TF32
products are a setting of the process): a member whose loop ends (its last step,
``--max-wall-s``, a labeller that stopped it, an error) stops waiting for the others and the others
go on without it (its worlds are then stepped with zero actions). ``config.json`` records the group
(``group``: size, this member's index, the members' run directories); ``summary.json``'s ``group``
adds ``members_stepping_mean``, how many members took part in this member's batch steps on average
(the size while none has left; analysis/ counts it as the runs that shared the card). ``wall_s`` and the timers of
a member count the group's wall clock: K runs were made in that time.

The exit code is 0 when every member reached its last step, else the first non-zero exit code of
a member in the order given (README, "Exit codes"); a member that raised an error makes it 1, and
``--stall-s`` (a batch that stood still that long) 70.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import os
import pathlib
import random
import shlex
import sys
import threading
import time
import traceback

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
import rapid  # noqa: E402
from components import IMAGE_SIZE  # noqa: E402
from sac import SCENE_DEFAULTS, make_vec_env, scene_from_args  # noqa: E402
from stacked_sac import StackedUpdates  # noqa: E402

EXIT_STALLED = 70    # --stall-s: the batch stood still that long

# flags the members must agree on: they describe the one batch of training envs
SHARED_FLAGS = ("env", "num_envs") + tuple(SCENE_DEFAULTS)


class OutOfStep(RuntimeError):
    """The members of a group asked the shared env for different things at once (a bug: the
    protocol lets a member only step or reset the batch)."""


# --------------------------------------------------------------------------------------------
# turns
# --------------------------------------------------------------------------------------------
class Turns:
    """One member's thread runs at a time, in a fixed cyclic order; a member hands over only
    inside a call on a shared env (``SharedEnv.call``) or when its thread ends. With
    ``own_random_streams`` (the CPU) each member's python, numpy and torch generators are saved
    when it hands over and restored when its turn comes back, so that each keeps the random
    stream it would have alone."""

    def __init__(self, members: int, own_random_streams: bool):
        self.cond = threading.Condition()
        self.members = int(members)
        self.turn = 0
        self.running = [True] * self.members
        self.own_random_streams = bool(own_random_streams)
        self.streams: list = [None] * self.members
        self.error: str | None = None

    def keep_streams(self, k: int) -> None:
        """Save member ``k``'s random generators (at its hand-over; and once after it was built)."""
        if self.own_random_streams:
            self.streams[k] = (random.getstate(), np.random.get_state(), torch.get_rng_state())

    def _take_streams(self, k: int) -> None:
        if self.own_random_streams and self.streams[k] is not None:
            py, npy, th = self.streams[k]
            random.setstate(py)
            np.random.set_state(npy)
            torch.set_rng_state(th)

    def wait_turn(self, k: int, ready=None) -> None:
        """Block until it is member ``k``'s turn (the condition held) and, if given, ``ready()``
        holds; its turn without ``ready()`` means the members went out of step."""
        while True:
            if self.error is not None:
                raise OutOfStep(self.error)
            if self.turn == k:
                if ready is None or ready():
                    break
                self.error = f"member {k}'s turn came back before its env call was served"
                self.cond.notify_all()
                raise OutOfStep(self.error)
            self.cond.wait()
        self._take_streams(k)

    def hand_over(self, k: int) -> None:
        """Member ``k`` (the condition held) gives the turn to the next running member after it."""
        self.keep_streams(k)
        for step in range(1, self.members + 1):
            j = (k + step) % self.members
            if self.running[j]:
                self.turn = j
                break
        self.cond.notify_all()

    def start(self, k: int) -> None:
        with self.cond:
            self.wait_turn(k)

    def finish(self, k: int, envs) -> None:
        """Member ``k``'s thread ends: it no longer takes part in ``envs`` (which may then serve
        the others' pending calls) and the turn moves on."""
        with self.cond:
            self.running[k] = False
            for env in envs:
                env.detach(k)
            if self.turn == k:
                self.hand_over(k)


# --------------------------------------------------------------------------------------------
# the shared training env
# --------------------------------------------------------------------------------------------
def _event(cuda: bool):
    """A CUDA event recorded on the current stream (None on the CPU)."""
    if not cuda:
        return None
    ev = torch.cuda.Event()
    ev.record()
    return ev


def _wait(ev) -> None:
    """The current CUDA stream waits for ``ev`` (nothing on the CPU)."""
    if ev is not None:
        torch.cuda.current_stream().wait_event(ev)


def _rows(value, start: int, stop: int, total: int):
    """``value`` with every array of ``total`` rows (numpy or torch, also inside dicts, tuples and
    lists) cut to a copy of rows ``start:stop``; anything else as it is. A copy, not a view: the
    member's arrays are then laid out in memory as an env of its own would give them (a view
    into the batch starts at an offset, and the CPU's matrix kernels round differently for
    differently aligned inputs), and nothing of the batch is held past its step."""
    if torch.is_tensor(value) and value.ndim and value.shape[0] == total:
        return value[start:stop].clone()
    if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == total:
        return value[start:stop].copy()
    if isinstance(value, dict):
        return {k: _rows(v, start, stop, total) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(_rows(v, start, stop, total) for v in value)
    if isinstance(value, list):
        return [_rows(v, start, stop, total) for v in value]
    return value


class SharedEnv:
    """A vector env of ``members x per_member`` worlds that the members step together: each call
    (``reset`` with the member's seed, ``step`` with its actions) waits until every member still
    taking part has made the same call, the last of them runs it for the batch, and each gets
    its own rows back. Frames and the ``visible`` state are taken once per step for the batch,
    by the first member that asks. On CUDA, events order the batch's work after each member's
    actions and each member's reads after the batch's work."""

    def __init__(self, env, members: int, per_member: int, turns: Turns, device="cpu"):
        self.env, self.members, self.per_member, self.turns = env, int(members), int(per_member), turns
        self.cuda = torch.device(device).type == "cuda"
        self.total = self.members * self.per_member
        if env.num_envs != self.total:
            raise ValueError(f"the shared env has {env.num_envs} worlds, not {members} x {per_member}")
        self.taking_part = set(range(self.members))
        self.pending: dict[int, tuple] = {}
        self.served = 0            # calls served so far (one per round)
        self.result = None
        self.result_event = None
        self.fill = None           # the actions of members that left: zeros
        self.once: dict = {}       # per step: frames, visible state
        # per member: the batch calls it took part in, and the members taking part summed over them
        self.calls = [0] * self.members
        self.company = [0] * self.members

    def rows(self, k: int, value):
        return _rows(value, k * self.per_member, (k + 1) * self.per_member, self.total)

    def call(self, k: int, op: str, payload):
        t = self.turns
        with t.cond:
            if t.error is not None:
                raise OutOfStep(t.error)
            if k not in self.taking_part:
                raise RuntimeError(f"member {k} left the shared env and cannot {op} it again")
            self.pending[k] = (op, payload, _event(self.cuda))
            mine = self.served
            self._serve_if_ready()
            t.hand_over(k)
            t.wait_turn(k, ready=lambda: self.served > mine)
            result, event = self.result, self.result_event
        _wait(event)                  # the copies of this member's rows: after the batch's step
        return self.rows(k, result)

    def stats(self, k: int) -> dict:
        """Member ``k``'s share of the batch so far: ``batch_calls`` (resets and steps it took
        part in) and ``members_stepping_mean``, how many members (itself included) took part in
        them on average: the runs that really shared the card with it, which is less than the
        group's size once members have left (ended early or failed)."""
        n = self.calls[k]
        return {"batch_calls": n, "members_stepping_mean": round(self.company[k] / n, 3) if n else None}

    def detach(self, k: int) -> None:
        """Member ``k`` takes no more part (its loop ended): the others no longer wait for it.
        Called with the turns' condition held."""
        if k in self.taking_part:
            self.taking_part.discard(k)
            self.pending.pop(k, None)
            self._serve_if_ready()

    def _serve_if_ready(self) -> None:
        if not self.taking_part or any(k not in self.pending for k in self.taking_part):
            return
        ops = {self.pending[k][0] for k in self.taking_part}
        if len(ops) != 1:
            self.turns.error = f"the members asked for {sorted(ops)} at once"
            self.turns.cond.notify_all()
            raise OutOfStep(self.turns.error)
        op = ops.pop()
        for _, _, ev in self.pending.values():
            _wait(ev)                 # the batch's step: after every member's actions
        if op == "reset":
            seeds = [int(self.pending[k][1]) if k in self.pending and self.pending[k][1] is not None else k
                     for k in range(self.members)]
            self.result = self.env.reset(options={"group_seeds": seeds})
        else:
            self.result = self.env.step(self._actions())
        self.result_event = _event(self.cuda)
        self.served += 1
        for k in self.taking_part:
            self.calls[k] += 1
            self.company[k] += len(self.taking_part)
        self.pending.clear()
        self.once.clear()

    def _actions(self):
        parts = {k: v[1] for k, v in self.pending.items()}
        like = next(iter(parts.values()))
        if self.fill is None:
            self.fill = torch.zeros_like(like) if torch.is_tensor(like) else np.zeros_like(np.asarray(like))
        rows = [parts.get(k, self.fill) for k in range(self.members)]
        if torch.is_tensor(like):
            for r in rows:
                if r.is_cuda:
                    r.record_stream(torch.cuda.current_stream())
            return torch.cat([torch.as_tensor(r, device=like.device) for r in rows])
        return np.concatenate([np.asarray(r) for r in rows])

    def per_step(self, k: int, name: str, make):
        """What ``make()`` returns for the batch now (made once per step, by the first member to
        ask), member ``k``'s rows of it. Only the member whose turn it is runs: no lock needed."""
        if name not in self.once:
            self.once[name] = (make(), _event(self.cuda))
        value, event = self.once[name]
        _wait(event)
        return self.rows(k, value)

    def close(self) -> None:
        self.env.close()


class _SliceUnwrapped:
    """``env.unwrapped`` of a member's slice: the task's constants and the two per-step reads of
    train/rapid.py (frames, visible state), for the member's worlds only."""

    CONSTANTS = ("max_episode_steps", "goal_phrase", "render_mode", "task_id", "backend")

    def __init__(self, part: "EnvSlice"):
        self._part = part
        real = part.shared.env.unwrapped
        for name in self.CONSTANTS:
            if hasattr(real, name):
                setattr(self, name, getattr(real, name))
        self.num_envs = part.num_envs

    def render_batch(self):
        p = self._part
        return p.shared.per_step(p.k, "frames", p.shared.env.unwrapped.render_batch)

    def visible_state(self):
        p = self._part
        return p.shared.per_step(p.k, "visible", p.shared.env.unwrapped.visible_state)


class EnvSlice:
    """Member ``k``'s view of a ``SharedEnv``: a vector env of ``per_member`` worlds with the API
    train/rapid.py uses (``reset(seed=)``, ``step``, the single spaces, ``unwrapped``'s
    constants, ``render_batch``, ``visible_state``). ``release()``: the member's loop is done
    with it; ``close()`` does nothing (the group closes the batch)."""

    def __init__(self, shared: SharedEnv, k: int):
        self.shared, self.k = shared, int(k)
        self.num_envs = shared.per_member
        self.single_observation_space = shared.env.single_observation_space
        self.single_action_space = shared.env.single_action_space
        self.unwrapped = _SliceUnwrapped(self)

    def reset(self, *, seed=None, options=None):
        if options:
            raise ValueError("a group member's envs reset all together, with a seed only")
        return self.shared.call(self.k, "reset", seed)

    def step(self, actions):
        return self.shared.call(self.k, "step", actions)

    def release(self) -> None:
        with self.shared.turns.cond:
            self.shared.detach(self.k)

    def group_stats(self) -> dict:
        """What the member's summary.json adds to its ``group`` record (``SharedEnv.stats``)."""
        with self.shared.turns.cond:
            return self.shared.stats(self.k)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------------------------
# the group
# --------------------------------------------------------------------------------------------
def check_members(members: list[argparse.Namespace]) -> None:
    """The members must describe one batch of training envs: raise SystemExit saying where not."""
    if not members:
        raise SystemExit("group.py: no members (give --run or --seeds)")
    first = members[0]
    for i, a in enumerate(members[1:], 1):
        for flag in SHARED_FLAGS:
            if getattr(a, flag, None) != getattr(first, flag, None):
                raise SystemExit(f"group.py: member {i} has --{flag.replace('_', '-')} {getattr(a, flag, None)!r}, "
                                 f"member 0 {getattr(first, flag, None)!r}: a group's members share one batch of "
                                 "training envs, so they must agree on it")
        dev_a, dev_0 = common.resolve_device(a.device), common.resolve_device(first.device)
        if dev_a != dev_0:
            raise SystemExit(f"group.py: member {i} runs on {dev_a}, member 0 on {dev_0}")
        if common.resolve_backend(a.backend, dev_a) != common.resolve_backend(first.backend, dev_0):
            raise SystemExit(f"group.py: member {i} and member 0 use different physics backends")
        if bool(a.fast_numerics) != bool(first.fast_numerics):
            raise SystemExit(f"group.py: member {i} and member 0 differ in --fast-numerics: its TF32 matrix "
                             "products are a setting of the whole process, so the members of a group must agree on it")
    dirs = [str(pathlib.Path(a.run_dir).resolve()) for a in members if a.run_dir]
    if len(set(dirs)) != len(dirs):
        raise SystemExit("group.py: two members share a run directory")


def member_argvs(opts: argparse.Namespace, shared_argv: list[str]) -> list[list[str]]:
    """Each member's rapid.py command line: the flags after ``--``, then its own (which win): its
    ``--run`` text, or one member per ``--seeds`` seed (under ``--root`` as
    ``<root>/<env>-<config>-s<seed>``)."""
    out = [list(shared_argv) + shlex.split(text) for text in opts.run or []]
    for seed in opts.seeds or []:
        argv = list(shared_argv) + ["--seed", str(seed)]
        if opts.root:
            probe = rapid.parse_args(argv)
            argv += ["--run-dir", str(pathlib.Path(opts.root) / f"{probe.env}-{probe.config or 'custom'}-s{seed}")]
        out.append(argv)
    return out


class Group:
    """The members' trainers over one ``SharedEnv``; ``train()`` runs them and returns their
    summaries (an exception of a member stands in for its summary)."""

    def __init__(self, members: list[argparse.Namespace], speed: dict | None = None,
                 profile_steps: str | None = None, stacked_updates: bool = False):
        """``profile_steps`` ``START:STOP``: torch.profiler over member 0's env steps START to STOP;
        the profiler sees the whole process, so member 0's profile.txt / profile.json.gz hold
        every member's GPU work in that window, and its ``gpu_overlap`` (events.jsonl) how far
        the members' streams ran side by side."""
        check_members(members)
        first = members[0]
        self.device = common.resolve_device(first.device)
        backend = common.resolve_backend(first.backend, self.device)
        k, n = len(members), first.num_envs
        self.turns = Turns(k, own_random_streams=self.device.type == "cpu")
        fast.allow_recompiles(k)    # where torch.compile runs, each member's SAC compiles its losses once more
        images = any(a.reward != "privileged" for a in members)
        priority = fast.Streams(self.device, rapid.speed_config(first, self.device, speed)).env_priority
        env = make_vec_env(first.env, k * n, render=images, image_size=IMAGE_SIZE, backend=backend,
                           device=self.device, stream_priority=priority, scene=scene_from_args(first))
        self.shared = SharedEnv(env, k, n, self.turns, self.device)
        self.trainers = []
        for i, a in enumerate(members):
            if a.run_dir is None and a.resume is None:
                a.run_dir = str(common.default_run_dir(a.env, a.config, a.seed)) + f"-m{i}"
        record = {"size": k, "run_dirs": [str(a.resume or a.run_dir) for a in members],
                  "envs_in_batch": k * n, "stacked_updates": bool(stacked_updates)}
        for i, a in enumerate(members):
            own = dict(speed or {}, profile_steps=profile_steps) if i == 0 and profile_steps else speed
            trainer = rapid.Trainer(a, own, env=EnvSlice(self.shared, i), group=dict(record, index=i))
            self.turns.keep_streams(i)      # its generators as its construction left them
            self.trainers.append(trainer)
        self.updates = None
        if stacked_updates:
            self._stack_updates(members)

    def _stack_updates(self, members: list[argparse.Namespace]) -> None:
        """``--stacked-updates``: the members' SAC updates as one ``StackedSAC`` (train/stacked_sac.py);
        they must update in lockstep: one SAC shape and config, one update schedule, the updates
        queued before the env step (``--fast-schedule``)."""
        keys = ("updates_per_step", "update_cap", "seed_steps", "first_updates", "query_every", "reward")
        first = members[0]
        for a, t in zip(members, self.trainers):
            if not t.speed.overlap_updates:
                raise SystemExit("group.py --stacked-updates: every member needs its updates queued before "
                                 "the env step (--fast-schedule)")
            differ = [k for k in keys if getattr(a, k, None) != getattr(first, k, None)]
            if differ:
                raise SystemExit(f"group.py --stacked-updates: the members' update schedules differ ({', '.join(differ)})")
        try:
            self.updates = StackedUpdates([t.agent for t in self.trainers])
        except ValueError as exc:
            raise SystemExit(f"group.py --stacked-updates: {exc}") from None
        for i, t in enumerate(self.trainers):
            t.agent = self.updates.member(i)

    def train(self, stops=None, stall_s: float | None = None) -> list:
        """Run the members to their ends. ``stall_s``: if the batch was not stepped for that long
        while a member still runs, print every thread's stack and exit the process (code
        ``EXIT_STALLED``): a group that hangs says where instead of holding its machine."""
        out: list = [None] * len(self.trainers)

        def member(i: int) -> None:
            try:
                # torch's thread count is a setting of each thread (OpenMP): the member's own
                common.set_threads(self.trainers[i].args.threads)
                fast.prepare_thread()   # torch.compile's CUDA-graph managers for this thread (CUDA)
                self.turns.start(i)
                out[i] = self.trainers[i].train()
            except BaseException as exc:   # noqa: BLE001 -- reported with the member's index
                out[i] = exc
                traceback.print_exc()
            finally:
                if self.updates is not None:     # still its turn: the others' rounds stop waiting for it
                    self.updates.leave(i)
                self.turns.finish(i, [self.shared])

        for t in self.trainers:
            t.stops = stops
        threads = [threading.Thread(target=member, args=(i,), name=f"member-{i}") for i in range(len(self.trainers))]
        for th in threads:
            th.start()
        seen, since = (self.shared.served, 0), time.time()
        for th in threads:
            while th.is_alive():
                th.join(0.5)     # the main thread stays free for SIGTERM / Ctrl-C
                now = (self.shared.served, sum(not t.is_alive() for t in threads))
                if now != seen:
                    seen, since = now, time.time()
                elif stall_s is not None and time.time() - since > stall_s:
                    print(f"group.py: the batch was not stepped for {stall_s:g} s (--stall-s); the threads' "
                          "stacks follow, then the process exits", file=sys.stderr, flush=True)
                    faulthandler.dump_traceback(all_threads=True)
                    os._exit(EXIT_STALLED)
        self.shared.close()
        return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="group.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", action="append", default=None, metavar="FLAGS",
                   help="a member: its rapid.py flags in one string (repeat for each member)")
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="SEED",
                   help="a member per seed, all with the flags after '--'")
    p.add_argument("--root", default=None, help="with --seeds: the members' run directories go here")
    p.add_argument("--stall-s", type=float, default=None, metavar="S",
                   help=f"exit (code {EXIT_STALLED}, the threads' stacks on stderr) when the batch was not "
                        "stepped for S seconds while a member still runs (default: never)")
    p.add_argument("--stacked-updates", action="store_true",
                   help="run the members' SAC updates as one stacked update (train/stacked_sac.py: one set of "
                        "kernels for all members); needs members of one SAC config and update schedule and "
                        "--fast-schedule; beyond the paper's code path, not its method")
    p.add_argument("--profile-steps", default=None, metavar="START:STOP", type=fast.step_window,
                   help="torch.profiler from member 0's env step START to STOP: every member's work in that "
                        "window (the profiler sees the whole process) in member 0's profile.txt and "
                        "profile.json.gz, and how far the GPU ran their streams side by side (gpu_overlap, "
                        "its events.jsonl); keep the window short (a few thousand env steps)")
    return p


def group_exit_code(results: list) -> int:
    """0 when every member reached its last step; 1 when one raised; else the first member's
    non-zero exit code."""
    if any(isinstance(r, BaseException) or r is None for r in results):
        return 1
    for r in results:
        if r.get("exit_code"):
            return int(r["exit_code"])
    return 0


def main(argv=None, speed: dict | None = None) -> list:
    argv = list(sys.argv[1:] if argv is None else argv)
    shared_argv: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, shared_argv = argv[:cut], argv[cut + 1:]
    opts = build_parser().parse_args(argv)
    if opts.root and not opts.seeds:
        raise SystemExit("group.py: --root goes with --seeds")
    members = [rapid.parse_args(m) for m in member_argvs(opts, shared_argv)]
    group = Group(members, speed, profile_steps=opts.profile_steps, stacked_updates=opts.stacked_updates)
    with common.StopRequests() as stops:
        results = group.train(stops, opts.stall_s)
    for i, r in enumerate(results):
        line = ({"error": f"{type(r).__name__}: {r}"} if isinstance(r, BaseException) else
                {k: r[k] for k in ("env_steps", "wall_s", "final_success", "vlm_calls", "complete", "exit_code")})
        print(json.dumps({"member": i, "run_dir": group.trainers[i].run.path.as_posix(), **line}))
    return results


if __name__ == "__main__":
    sys.exit(group_exit_code(main()))
