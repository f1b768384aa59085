"""Backend ``warp``: every env is a world of one MuJoCo Warp model, on a GPU (or warp's CPU device).

    envs = gymnasium.make_vec("FrankaSoccer-v0", num_envs=4096, backend="warp", device="cuda",
                              render_mode="rgb_array")

The same MJCF and the same task modules as the CPU backend. What differs is where arrays live:

* physics: one control step (``frame_skip`` substeps of ``mujoco_warp.step``, then the check for
  physics blow-ups) is captured once in a CUDA graph and replayed; on warp's CPU device it runs
  uncaptured;
* arrays: actions in and observations, success, progress and frames out are torch tensors on
  the env's device that view warp's arrays without copies (``wp.to_torch``); the task functions
  (observations, success, progress) run on them unchanged (they are written for numpy and torch);
* no waiting for the GPU: an ordinary ``step()`` (NextStep autoreset, no world resetting) only
  queues work on the device and never reads a device value on the host, so the host can run
  ahead of the GPU. Which worlds reset comes from a host copy of the episode clocks (every
  episode lasts ``max_episode_steps``: the tasks never terminate, and a physics blow-up does not
  restart the clock, see below); blow-ups and non-finite actions are handled on the device;
* resets: masked, per world, on the device (``reset_data`` with a world mask, then a scatter of
  the new initial states into the worlds being reset). The initial states themselves are drawn
  on the host by the very function the CPU backend uses (``_initial_state``, per-env numpy
  generators), so both backends share one reset distribution and a seed gives both the same
  initial states. Initial states cross to the device only for worlds that reset (a reset step,
  once per episode for all worlds together, does wait for the device);
* physics blow-ups: a world whose ``qpos``/``qvel`` become non-finite goes back to the initial
  state of its current episode (kept on the device since its reset: same goal, zero velocities,
  last action zero) and its episode clock runs on, as on the CPU backend. A warp kernel flags
  such worlds inside the captured graph and a conditional graph node (``wp.capture_if``) runs the
  restore (``reset_data`` on those worlds, the saved state, ``kinematics``) only when one blew
  up. ``info["physics_reset"]`` (and ``info["_physics_reset"]``) is always there, a device bool
  per world;
* the tiled camera: MuJoCo Warp's batch ray tracer renders the task camera of every world into
  ``(num_envs, height, width, 3)`` uint8 on the device.

Contact and constraint buffers are sized per world (``nconmax``/``njmax`` kwargs).
"""

from __future__ import annotations

import contextlib
import gc
import warnings

import mujoco
import numpy as np
from gymnasium.vector import AutoresetMode

from . import panda
from .tasks.base import State
from .vector_env import FrankaVectorEnv

NCONMAX = 24  # contacts per world
NJMAX = 160  # constraint rows per world
_KERNELS = None


def _import_warp():
    try:
        import mujoco_warp as mjw
        import torch
        import warp as wp
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "backend='warp' needs mujoco-warp, warp-lang and torch: pip install -e '.[gpu,train]'"
        ) from exc
    return wp, mjw, torch


# What ``mjw.kinematics`` writes: body, inertia, joint, geom and site poses. mujoco-warp 4.1
# stores orientations as quaternions only (``xiquat``, ``geom_xquat``, ``site_xquat``; the
# rotation matrices ``xmat``, ``ximat``, ``geom_xmat`` and ``site_xmat`` are gone), 4.0 holds
# both; the fields are looked up by name so that either release works.
_KINEMATICS_FIELDS = (
    "xpos", "xquat", "xmat", "xipos", "xiquat", "ximat", "xanchor", "xaxis",
    "geom_xpos", "geom_xquat", "geom_xmat", "site_xpos", "site_xquat", "site_xmat",
)


def _kinematics_outputs(d):
    """The arrays of ``d`` that kinematics writes, in this mujoco-warp release."""
    return [getattr(d, name) for name in _KINEMATICS_FIELDS if getattr(d, name, None) is not None]


def _kernels(wp):
    """The env's own warp kernels (built once, on first use, since warp is imported lazily)."""
    global _KERNELS
    if _KERNELS is not None:
        return _KERNELS

    @wp.kernel(module="unique", enable_backward=False)
    def flag_nonfinite(
        qpos: wp.array2d(dtype=wp.float32),
        qvel: wp.array2d(dtype=wp.float32),
        blown: wp.array(dtype=wp.bool),
        any_blown: wp.array(dtype=wp.int32),
    ):
        # one thread per (world, coordinate); blown and any_blown are zeroed before the launch
        w, i = wp.tid()
        nq = qpos.shape[1]
        x = float(0.0)
        if i < nq:
            x = qpos[w, i]
        else:
            x = qvel[w, i - nq]
        if not wp.isfinite(x):
            blown[w] = True
            any_blown[0] = 1

    @wp.kernel(module="unique", enable_backward=False)
    def restore_initial(
        blown: wp.array(dtype=wp.bool),
        init_qpos: wp.array2d(dtype=wp.float32),
        init_ctrl: wp.array2d(dtype=wp.float32),
        init_mocap: wp.array2d(dtype=wp.vec3),
        qpos: wp.array2d(dtype=wp.float32),
        ctrl: wp.array2d(dtype=wp.float32),
        mocap_pos: wp.array2d(dtype=wp.vec3),
        last_action: wp.array2d(dtype=wp.float32),
    ):
        # one thread per (world, element); only the worlds that blew up are written
        w, i = wp.tid()
        if not blown[w]:
            return
        if i < qpos.shape[1]:
            qpos[w, i] = init_qpos[w, i]
        if i < ctrl.shape[1]:
            ctrl[w, i] = init_ctrl[w, i]
        if i < mocap_pos.shape[1]:
            mocap_pos[w, i] = init_mocap[w, i]
        if i < last_action.shape[1]:
            last_action[w, i] = 0.0

    @wp.kernel(module="unique", enable_backward=False)
    def keep_unblown(blown: wp.array(dtype=wp.bool), saved: wp.array2d(dtype=wp.float32),
                     out: wp.array2d(dtype=wp.float32)):
        # worlds that did not blow up get back what they had before the restore's kinematics
        w, i = wp.tid()
        if not blown[w]:
            out[w, i] = saved[w, i]

    _KERNELS = {"flag_nonfinite": flag_nonfinite, "restore_initial": restore_initial,
                "keep_unblown": keep_unblown}
    return _KERNELS


class WarpVectorEnv(FrankaVectorEnv):
    """``FrankaVectorEnv`` on MuJoCo Warp. Extra kwargs: ``device`` ("cuda" when available,
    else "cpu"; any torch/warp device string such as "cuda:1"), ``nconmax``/``njmax`` (contact and
    constraint-row capacity per world), ``stream_priority`` (CUDA: the priority of the env's own
    stream, 0 the default or -1 high; with other work on the GPU, a high-priority env's physics
    kernels are scheduled first whenever the GPU has a free SM).

    Non-finite actions: on warp's CPU device ``step()`` raises ``ValueError`` at once, as the CPU
    backend does. On a CUDA device the check is asynchronous, so that ``step()`` never waits for
    the GPU: the rows with NaN or inf are ignored on the device (those worlds keep their previous
    control and last action, as a resetting world does, and step on), and the ``ValueError``
    ("actions contain NaN or inf (envs [...]) at step k") is raised by a later ``step()`` call,
    the first that finds the check of step k finished, or at the latest by the next ``reset()``,
    which waits for it. It is raised once; the env stays usable.

    Physics blow-ups (non-finite ``qpos``/``qvel`` after a step) put that world back in the initial
    state of its current episode, on the device; its episode clock runs on (``info["physics_reset"]``
    marks it; on this backend the key is always there, a device tensor).
    """

    _is_warp = True
    metadata = dict(FrankaVectorEnv.metadata, backend="warp", array_namespace="torch", zero_copy=True)

    def __init__(self, task, num_envs=1, *, device=None, nconmax=NCONMAX, njmax=NJMAX, stream_priority=0, **kwargs):
        kwargs.pop("backend", None)
        if stream_priority not in (0, -1):
            raise ValueError(f"stream_priority must be 0 (default) or -1 (high), got {stream_priority!r}")
        self._stream_priority = int(stream_priority)
        self._wp, self._mjw, self._torch = _import_warp()
        torch = self._torch
        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("device='cuda' asked for but torch sees no CUDA device")
        self._nconmax, self._njmax = int(nconmax), int(njmax)
        if self._nconmax < 1 or self._njmax < 1:
            raise ValueError("nconmax and njmax (per world) must be >= 1")
        super().__init__(task, num_envs, backend="warp", **kwargs)
        self.metadata["device"] = str(self.device)

    # ------------------------------------------------------------------------------ setup
    def _init_backend(self, num_threads=None, **_):
        wp, mjw, torch = self._wp, self._mjw, self._torch
        wp.init()
        wdev = "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index or 0}"
        self._wdev = wp.get_device(wdev)
        n, m = self.num_envs, self.model
        self._host = mujoco.MjData(m)  # scratch data on the host: initial states are drawn into it
        mujoco.mj_forward(m, self._host)
        with wp.ScopedDevice(self._wdev):
            self._m = mjw.put_model(m)
            self._d = mjw.put_data(m, self._host, nworld=n, nconmax=self._nconmax, njmax=self._njmax)
            # the initial state of each world's current episode (a blow-up restarts from it)
            self._init_qpos_wp = wp.zeros((n, m.nq), dtype=wp.float32)
            self._init_ctrl_wp = wp.zeros((n, m.nu), dtype=wp.float32)
            self._init_mocap_wp = wp.zeros((n, m.nmocap), dtype=wp.vec3)
            self._blown_wp = wp.zeros(n, dtype=bool)  # per world: blew up in the last step
            self._any_blown = wp.zeros(1, dtype=wp.int32)  # the condition of the restore branch
            self._reset_mask_wp = wp.zeros(n, dtype=bool)
        d = self._d
        # what the restore's kinematics writes, as float32 (world, k) views, and room to keep the
        # other worlds' values (kinematics runs on every world; only the blown-up ones may change)
        self._kin_views, self._kin_saved = [], []
        for a in _kinematics_outputs(d):
            if a.size == 0:
                continue
            assert a.is_contiguous and a.shape[0] == n
            k = a.size // n * (wp.types.type_size_in_bytes(a.dtype) // 4)
            self._kin_views.append(wp.array(ptr=a.ptr, dtype=wp.float32, shape=(n, k), device=self._wdev))
            self._kin_saved.append(wp.zeros((n, k), dtype=wp.float32, device=self._wdev))
        t = wp.to_torch
        self._qpos, self._qvel, self._ctrl = t(d.qpos), t(d.qvel), t(d.ctrl)
        self._mocap_pos = t(d.mocap_pos)
        self._site_xpos = t(d.site_xpos)
        self._act = t(d.act) if m.na else None
        self._init_qpos, self._init_ctrl = t(self._init_qpos_wp), t(self._init_ctrl_wp)
        self._init_mocap = t(self._init_mocap_wp)
        self._blown = t(self._blown_wp)
        dev = self.device
        self._elapsed = torch.zeros(n, dtype=torch.int64, device=dev)
        self._needs_reset = torch.zeros(n, dtype=torch.bool, device=dev)
        # host mirror of the episode clocks: exact, since every episode lasts max_episode_steps
        # (no task terminates; a blow-up does not restart the clock). NextStep resets read it.
        self._elapsed_host = np.zeros(n, dtype=np.int64)
        self._needs_reset_host = np.zeros(n, dtype=bool)
        self._no_world = torch.zeros(n, dtype=torch.bool, device=dev)  # never written
        self._last_action = torch.zeros((n, 8), dtype=torch.float32, device=dev)
        self._last_action_wp = wp.from_torch(self._last_action)
        self._goal = torch.zeros((n, 3), dtype=torch.float32, device=dev)
        self._home = torch.as_tensor(self.home_qpos, dtype=torch.float32, device=dev)
        self._scale = torch.as_tensor(panda.ACTION_SCALE, dtype=torch.float32, device=dev)
        self._lo = torch.as_tensor(self._q_lo, dtype=torch.float32, device=dev)
        self._hi = torch.as_tensor(self._q_hi, dtype=torch.float32, device=dev)
        self._graph = None
        self._graph_conditional = False
        self._stream = None
        self._nsteps = 0  # step() calls so far (names the step of a late NaN report)
        self._async_nan = self.device.type == "cuda"
        if self._async_nan:
            # warp works on a stream of its own (CUDA graphs cannot be captured on torch's legacy
            # default stream); events order it after torch's writes and torch's reads after it
            try:
                self._stream = wp.Stream(self._wdev, priority=self._stream_priority)
            except TypeError:  # pragma: no cover - a warp without stream priorities
                warnings.warn("warp backend: this warp has no stream priorities; stream_priority ignored")
                self._stream = wp.Stream(self._wdev)
            self._stream_t = wp.stream_to_torch(self._stream)
            # asynchronous NaN check: per world, the first step whose action was not finite
            # (-1: none), copied each step into pinned host memory behind an event
            self._bad_step = torch.full((n,), -1, dtype=torch.int64, device=dev)
            self._bad_host = torch.full((n,), -1, dtype=torch.int64).pin_memory()
            self._bad_event = torch.cuda.Event()
            self._bad_pending = False

    @contextlib.contextmanager
    def _scoped(self):
        wp = self._wp
        if self._stream is None:
            with wp.ScopedDevice(self._wdev):
                yield
            return
        torch = self._torch
        current = torch.cuda.current_stream(self.device)
        self._stream_t.wait_stream(current)
        with wp.ScopedStream(self._stream):
            yield
        current.wait_stream(self._stream_t)

    # ------------------------------------------------------------------------------ physics
    def _physics_body(self, conditional: bool):
        """One control step and the blow-up check; with ``conditional``, the restore of the
        worlds that blew up too (a conditional node when captured; evaluated on the host when
        not: at once on the CPU device, with a wait on a CUDA device)."""
        wp, mjw = self._wp, self._mjw
        n, m, d = self.num_envs, self.model, self._d
        for _ in range(self.frame_skip):
            mjw.step(self._m, d)
        self._blown_wp.zero_()
        self._any_blown.zero_()
        wp.launch(_kernels(wp)["flag_nonfinite"], dim=(n, m.nq + m.nv), inputs=[d.qpos, d.qvel],
                  outputs=[self._blown_wp, self._any_blown])
        if conditional:
            wp.capture_if(self._any_blown, on_true=self._restore_blown)

    def _restore_blown(self):
        """Worlds flagged in ``_blown_wp``: back to the initial state of their current episode.
        No allocation here (a conditional graph body may not allocate), hence ``kinematics``
        (what observations and frames read: body, geom and site poses), not ``forward`` (which
        allocates); the next ``mjw.step`` computes the rest from qpos/qvel/ctrl. The other worlds
        keep the poses the step left them (as on the CPU backend)."""
        wp, mjw = self._wp, self._mjw
        n, m, d = self.num_envs, self.model, self._d
        k = _kernels(wp)
        for view, saved in zip(self._kin_views, self._kin_saved):
            wp.copy(saved, view)
        mjw.reset_data(self._m, d, reset=self._blown_wp)
        wp.launch(
            k["restore_initial"], dim=(n, max(m.nq, m.nu, m.nmocap, 8)),
            inputs=[self._blown_wp, self._init_qpos_wp, self._init_ctrl_wp, self._init_mocap_wp],
            outputs=[d.qpos, d.ctrl, d.mocap_pos, self._last_action_wp],
        )
        mjw.kinematics(self._m, d)
        for view, saved in zip(self._kin_views, self._kin_saved):
            wp.launch(k["keep_unblown"], dim=view.shape, inputs=[self._blown_wp, saved], outputs=[view])

    def _capture_physics(self):
        """Capture ``_physics_body`` in a CUDA graph, with the restore as a conditional node
        where warp and the driver support it; else without it (``_physics_all`` then checks for
        blow-ups after each launch, which waits for the GPU). Returns (graph, conditional)."""
        wp = self._wp
        gc.collect()  # no garbage collection (frees of warp arrays) inside the capture
        enabled = gc.isenabled()
        gc.disable()
        try:
            if wp.is_conditional_graph_supported():
                try:
                    with wp.ScopedCapture() as cap:
                        self._physics_body(conditional=True)
                    return cap.graph, True
                except Exception as exc:  # pragma: no cover - depends on driver and warp
                    warnings.warn(f"warp backend: no conditional graph node for the blow-up restore "
                                  f"({exc}); each step now waits for the GPU to check for blow-ups")
            else:  # pragma: no cover - depends on driver and warp
                warnings.warn("warp backend: conditional graph nodes unsupported (CUDA 12.4+ needed); "
                              "each step waits for the GPU to check for physics blow-ups")
            with wp.ScopedCapture() as cap:
                self._physics_body(conditional=False)
            return cap.graph, False
        finally:
            if enabled:
                gc.enable()

    def _physics_all(self):
        wp = self._wp
        with self._scoped():
            if not self._wdev.is_cuda:
                self._physics_body(conditional=True)
                return
            if self._graph is None:
                self._physics_body(conditional=True)  # eager: compiles every kernel before capture
                self._graph, self._graph_conditional = self._capture_physics()
                return "warmup"
            wp.capture_launch(self._graph)
            if not self._graph_conditional:  # fallback: the host reads the flag (a wait)
                wp.capture_if(self._any_blown, on_true=self._restore_blown)

    # ------------------------------------------------------------------------------ state
    def _state(self, datas=None, goal=None):
        if datas is not None:  # host MjData (model indexing at construction)
            return super()._state(datas, goal)
        qpos, qvel, sites = self._qpos, self._qvel, self._site_xpos
        s = State(
            site_pos=sites[:, self._site_ids_t],
            qpos=qpos[:, self._task_qadr_t],
            qvel=qvel[:, self._task_dadr_t],
            ee=sites[:, self._grip_site_i],
            grip=qpos[:, self._finger_qadr_i],
            goal=self._goal if goal is None else goal,
            free_qvel=qvel[:, self._free_dadr_t],
        )
        return s, qpos, qvel

    def _index_model(self):
        super()._index_model()
        torch = self._torch
        dev = self.device
        self._site_ids_t = torch.as_tensor(self._site_ids, dtype=torch.long, device=dev)
        self._task_qadr_t = torch.as_tensor(self._task_qadr, dtype=torch.long, device=dev)
        self._task_dadr_t = torch.as_tensor(self._task_dadr, dtype=torch.long, device=dev)
        self._arm_qadr_t = torch.as_tensor(self._arm_qadr, dtype=torch.long, device=dev)
        self._arm_dadr_t = torch.as_tensor(self._arm_dadr, dtype=torch.long, device=dev)
        self._free_dadr_t = torch.as_tensor(self._free_dadr, dtype=torch.long, device=dev)
        # plain ints index without building an index tensor on the host
        self._grip_site_i, self._finger_qadr_i = int(self._grip_site), int(self._finger_qadr)

    def _observe(self):
        torch = self._torch
        s, qpos, qvel = self._state()
        obs = torch.cat(
            [
                qpos[:, self._arm_qadr_t],
                qvel[:, self._arm_dadr_t],
                s.grip[:, None],
                s.ee,
                self.task.object_obs(s),
                self._last_action,
            ],
            dim=1,
        ).float()
        return obs, self.task.success(s).bool(), self.task.progress(s).float()

    def _mirror_matches(self) -> bool:
        """Whether the host's episode clocks equal the device's (reads the device: for tests)."""
        return bool(np.array_equal(self._elapsed.cpu().numpy(), self._elapsed_host))

    # ------------------------------------------------------------------------------ reset
    def _reset_worlds(self, idx: np.ndarray):
        """Give the worlds ``idx`` (host int array) fresh initial states, on the device. (A rare
        path: it copies from pageable host memory and runs an uncaptured ``forward``, so it
        waits for the device.)"""
        idx = np.asarray(idx, dtype=np.int64)
        if len(idx) == 0:
            return
        torch, mjw, wp = self._torch, self._mjw, self._wp
        m, h = self.model, self._host
        k = len(idx)
        qpos = np.empty((k, m.nq), np.float32)
        ctrl = np.empty((k, m.nu), np.float32)
        mocap = np.empty((k, m.nmocap, 3), np.float32)
        goal = np.empty((k, 3), np.float32)
        for j, i in enumerate(idx):
            goal[j] = self._initial_state(h, self._rngs[int(i)])
            qpos[j], ctrl[j], mocap[j] = h.qpos, h.ctrl, h.mocap_pos
        dev = self.device
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)
        ti = torch.as_tensor(idx, dtype=torch.long, device=dev)
        mask[ti] = True
        with self._scoped():
            wp.copy(self._reset_mask_wp, wp.from_torch(mask))
            mjw.reset_data(self._m, self._d, reset=self._reset_mask_wp)
        qpos_t, ctrl_t = torch.as_tensor(qpos, device=dev), torch.as_tensor(ctrl, device=dev)
        self._qpos[ti] = qpos_t
        self._qvel[ti] = 0.0
        self._ctrl[ti] = ctrl_t
        self._init_qpos[ti], self._init_ctrl[ti] = qpos_t, ctrl_t
        if m.nmocap:
            mocap_t = torch.as_tensor(mocap, device=dev)
            self._mocap_pos[ti] = mocap_t
            self._init_mocap[ti] = mocap_t
        self._goal[ti] = torch.as_tensor(goal, device=dev)
        self._elapsed[ti] = 0
        self._last_action[ti] = 0.0
        self._needs_reset[ti] = False
        self._elapsed_host[idx] = 0
        self._needs_reset_host[idx] = False
        with self._scoped():
            mjw.forward(self._m, self._d)

    def _reset_one(self, i: int):
        self._reset_worlds(np.array([i]))

    def _reset_many(self, idx: np.ndarray):
        self._reset_worlds(np.asarray(idx))

    def reset(self, *, seed=None, options=None):
        """As ``FrankaVectorEnv.reset``; on CUDA it first waits for the asynchronous check of the
        actions of earlier steps and raises its ``ValueError`` if one was not finite."""
        self._raise_late_nan(wait=True)
        return super().reset(seed=seed, options=options)

    # ------------------------------------------------------------------------------ step
    def _check_action(self, actions):
        """Actions as a (num_envs, 8) float32 tensor on the device, clipped to [-1, 1], and the
        per-world mask of finite rows (None where the check is immediate and raises)."""
        torch = self._torch
        a = torch.as_tensor(actions, device=self.device, dtype=torch.float32)
        if tuple(a.shape) != (self.num_envs, 8):
            if self.num_envs == 1 and tuple(a.shape) == (8,):
                a = a[None]
            else:
                raise ValueError(f"actions must have shape ({self.num_envs}, 8), got {tuple(a.shape)}")
        finite = torch.isfinite(a).all(dim=1)
        if not self._async_nan:
            if not bool(finite.all()):
                bad = torch.nonzero(~finite).flatten().tolist()
                raise ValueError(f"actions contain NaN or inf (envs {bad})")
            return a.clamp(-1.0, 1.0), None
        # CUDA: remember the step of each world's first non-finite action on the device and send
        # that record to pinned host memory; a later call reads it once its event has completed
        self._raise_late_nan(wait=False)
        first = (~finite) & (self._bad_step < 0)
        self._bad_step.copy_(torch.where(first, self._nsteps, self._bad_step))
        self._bad_host.copy_(self._bad_step, non_blocking=True)
        self._bad_event.record(torch.cuda.current_stream(self.device))
        self._bad_pending = True
        a = torch.where(finite[:, None], a, torch.zeros_like(a)).clamp(-1.0, 1.0)
        return a, finite

    def _raise_late_nan(self, wait: bool):
        """CUDA: raise the ``ValueError`` of an earlier step whose actions were not finite, once
        its check has reached the host (``wait``: wait for it; else only if it already has)."""
        if not self._async_nan or not self._bad_pending:
            return
        if wait:
            self._bad_event.synchronize()
        elif not self._bad_event.query():
            return
        self._bad_pending = False  # the copy has landed and no later one is queued
        rec = self._bad_host.numpy()
        if (rec < 0).all():
            return
        step = int(rec[rec >= 0].min())
        envs = np.flatnonzero(rec == step).tolist()
        rec[:] = -1
        self._bad_step.fill_(-1)  # raised once; the env stays usable
        raise ValueError(
            f"actions contain NaN or inf (envs {envs}) at step {step} (counting step() calls from 0; "
            f"this is step {self._nsteps}: on CUDA the check is asynchronous, and those rows were "
            "ignored: the worlds kept their previous control)"
        )

    def step(self, actions):
        torch = self._torch
        if not self._ever_reset:
            raise RuntimeError("call reset() before step()")
        a, finite = self._check_action(actions)
        self._nsteps += 1
        n = self.num_envs
        # worlds whose step is only their reset (NextStep): from the host mirror, no device read
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            idx = np.flatnonzero(self._needs_reset_host)
        else:
            idx = np.zeros(0, dtype=np.int64)
        resetting_h = np.zeros(n, dtype=bool)
        resetting_h[idx] = True
        if len(idx):  # rare: once per episode, all worlds together
            self._reset_worlds(idx)
            ti = torch.as_tensor(idx, dtype=torch.long, device=self.device)
            resetting = torch.zeros(n, dtype=torch.bool, device=self.device)
            resetting[ti] = True
        else:
            resetting = self._no_world
        keep = ~resetting if finite is None else finite & ~resetting
        q_target = torch.minimum(torch.maximum(self._home + a[:, :7] * self._scale, self._lo), self._hi)
        grip = torch.where(a[:, 7] > 0, panda.FINGER_CLOSED, panda.FINGER_OPEN).to(torch.float32)
        ctrl = torch.cat([q_target, grip[:, None]], dim=1)
        self._ctrl.copy_(torch.where(keep[:, None], ctrl, self._ctrl))
        self._last_action.copy_(torch.where(keep[:, None], a, self._last_action))
        # worlds being reset this step are restored after the shared physics step
        if len(idx):
            saved = (self._qpos[ti].clone(), self._qvel[ti].clone())
        self._physics_all()  # includes the blow-up restore (zeroes those worlds' last action)
        if len(idx):
            self._qpos[ti], self._qvel[ti] = saved
            with self._scoped():
                self._mjw.forward(self._m, self._d)

        self._elapsed += (~resetting).long()
        self._elapsed_host[~resetting_h] += 1
        truncated_h = (self._elapsed_host >= self.max_episode_steps) & ~resetting_h
        obs, success, progress = self._observe()
        truncated = (self._elapsed >= self.max_episode_steps) & ~resetting
        terminated = torch.zeros(n, dtype=torch.bool, device=self.device)
        reward = torch.zeros(n, dtype=torch.float32, device=self.device)
        blowup = self._blown & ~resetting  # physics blow-ups: back at their episode's start
        info = {"success": success, "progress": progress,
                "physics_reset": blowup, "_physics_reset": blowup.clone()}
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = truncated | terminated
            self._needs_reset_host = truncated_h
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and truncated_h.any():
            done = truncated | terminated
            info["final_obs"] = torch.where(done[:, None], obs, torch.zeros_like(obs))
            info["_final_obs"] = done.clone()
            info["final_info"] = {
                "success": success & done, "_success": done.clone(),
                "progress": torch.where(done, progress, torch.zeros_like(progress)),
                "_progress": done.clone(),
            }
            info["_final_info"] = done.clone()
            self._reset_worlds(np.flatnonzero(truncated_h))
            obs2, success2, progress2 = self._observe()
            obs = torch.where(done[:, None], obs2, obs)
            success = torch.where(done, success2, success)
            progress = torch.where(done, progress2, progress)
            info["success"], info["progress"] = success, progress
        return obs, reward, terminated, truncated, info

    def state(self) -> State:
        return self._state()[0]

    def joint_targets(self, actions):
        torch = self._torch
        a = torch.as_tensor(actions, device=self.device, dtype=torch.float32)
        return torch.minimum(torch.maximum(self._home + a[:, :7] * self._scale, self._lo), self._hi)

    # ------------------------------------------------------------------------------ render
    def _init_renderer(self):
        wp, mjw, torch = self._wp, self._mjw, self._torch
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "task_cam")
        with self._scoped():
            self._rc = mjw.create_render_context(
                self.model, nworld=self.num_envs, cam_res=(self.width, self.height),
                render_rgb=True, render_depth=False, use_textures=True, use_shadows=False,
                enabled_geom_groups=[0, 1, 2], cam_active=[cam],
                background_color=(0.0, 0.0, 0.0, 1.0),
            )
            self._rgb_wp = wp.zeros((self.num_envs, self.height, self.width), dtype=wp.vec3f, device=self._wdev)
        self._rgb_t = wp.to_torch(self._rgb_wp)  # (N, H, W, 3) float32 view
        self._cam_index = 0

    def render(self):
        """gymnasium's vector convention (see ``FrankaVectorEnv.render``): a tuple of
        ``num_envs`` numpy frames (height, width, 3) uint8. Here they are views of one host copy
        of the batch (one device-to-host transfer per call), because gymnasium's wrappers turn
        frames into numpy arrays; ``render_batch()`` keeps the batch on the device, no copy."""
        batch = self.render_batch()
        return None if batch is None else tuple(batch.cpu().numpy())

    def render_batch(self):
        """Frames of every world, (num_envs, height, width, 3) uint8 torch tensor on the env's
        device, or None without render_mode. What train/ reads: one ray-tracing call, no copy to
        the host."""
        if self.render_mode is None:
            import gymnasium as gym

            gym.logger.warn("render() called without render_mode='rgb_array'; returning None")
            return None
        if getattr(self, "_rc", None) is None:
            self._init_renderer()
        mjw = self._mjw
        with self._scoped():
            mjw.refit_bvh(self._m, self._d, self._rc)
            mjw.render(self._m, self._d, self._rc)
            mjw.get_rgb(self._rc, self._cam_index, self._rgb_wp)
        return (self._rgb_t.clamp(0.0, 1.0) * 255.0 + 0.5).to(self._torch.uint8)

    def close_extras(self, **kwargs):
        self._rc = None
        self._graph = None
