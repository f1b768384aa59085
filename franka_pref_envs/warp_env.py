"""Backend ``warp``: every env is a world of one MuJoCo Warp model, on a GPU (or warp's CPU device).

    envs = gymnasium.make_vec("FrankaSoccer-v0", num_envs=4096, backend="warp", device="cuda",
                              render_mode="rgb_array")

``WarpPhysics`` is the physics that ``FrankaVectorEnv`` composes for ``backend="warp"``
(physics.py has the interface; the env's contract, autoreset and observations are written once
in vector_env.py); ``WarpVectorEnv`` is ``FrankaVectorEnv`` with this physics. The same MJCF and
the same task modules as the CPU backend. What differs is where arrays live:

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

from .physics import Physics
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


class TorchArrays:
    """The array operations of ``FrankaVectorEnv``'s batched logic, on torch tensors on one device."""

    def __init__(self, torch, device):
        self._torch, self.device = torch, device
        self.bool, self.int64 = torch.bool, torch.int64
        self.float = self.float32 = torch.float32  # progress and reward in float32 too

    def actions(self, actions):
        """Actions as the physics takes them: float32 on the device."""
        return self._torch.as_tensor(actions, device=self.device, dtype=self._torch.float32)

    def asarray(self, x):
        """Float values as float32 on the device (host arrays rounded to float32 on the host)."""
        if isinstance(x, np.ndarray):
            x = np.asarray(x, dtype=np.float32)
        return self._torch.as_tensor(x, device=self.device, dtype=self._torch.float32)

    def index(self, x):
        """Host indices on the device; a single index as a plain int (no index tensor)."""
        if np.ndim(x) == 0:
            return int(x)
        return self._torch.as_tensor(x, dtype=self._torch.long, device=self.device)

    @staticmethod
    def to_numpy(x) -> np.ndarray:
        return x.cpu().numpy()

    def zeros(self, shape, dtype):
        return self._torch.zeros(shape, dtype=dtype, device=self.device)

    def zeros_like(self, x):
        return self._torch.zeros_like(x)

    @staticmethod
    def copy(x):
        return x.clone()

    @staticmethod
    def astype(x, dtype):
        return x.to(dtype)

    def where(self, cond, x, y):
        return self._torch.where(cond, x, y)

    def clip(self, x, lo, hi):
        if isinstance(lo, float) and isinstance(hi, float):
            return x.clamp(lo, hi)
        return self._torch.minimum(self._torch.maximum(x, lo), hi)

    def cat(self, parts):
        """Concatenation along the last axis of (N, k) tensors."""
        return self._torch.cat(parts, dim=1)

    @staticmethod
    def finite_rows(a):
        return a.isfinite().all(dim=1)


class WarpPhysics(Physics):
    """Backend ``warp``: every env a world of one MuJoCo Warp model (module docstring). Options:
    ``device`` ("cuda" when available, else "cpu"; any torch/warp device string such as
    "cuda:1"), ``nconmax``/``njmax`` (contact and constraint-row capacity per world),
    ``stream_priority`` (CUDA: the priority of the physics' own stream, 0 the default or -1 high;
    with other work on the GPU, a high-priority env's physics kernels are scheduled first
    whenever the GPU has a free SM). On a CUDA device ``asynchronous``: the env's action check
    then never waits for the GPU."""

    OPTIONS = ("device", "nconmax", "njmax", "stream_priority")

    def __init__(self, model, num_envs, *, frame_skip, width, height, device=None, nconmax=NCONMAX, njmax=NJMAX,
                 stream_priority=0):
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
        self.model, self.num_envs, self.frame_skip = model, int(num_envs), int(frame_skip)
        self.width, self.height = int(width), int(height)
        self.xp = TorchArrays(torch, self.device)
        self.metadata = {"backend": "warp", "array_namespace": "torch", "zero_copy": True,
                         "device": str(self.device)}
        self._init_device()

    # ------------------------------------------------------------------------------ setup
    def _init_device(self):
        wp, mjw, torch = self._wp, self._mjw, self._torch
        wp.init()
        wdev = "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index or 0}"
        self._wdev = wp.get_device(wdev)
        n, m = self.num_envs, self.model
        host = mujoco.MjData(m)  # the initial data that put_data copies into every world
        mujoco.mj_forward(m, host)
        with wp.ScopedDevice(self._wdev):
            self._m = mjw.put_model(m)
            self._d = mjw.put_data(m, host, nworld=n, nconmax=self._nconmax, njmax=self._njmax)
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
        self._last_action = torch.zeros((n, 8), dtype=torch.float32, device=dev)
        self._last_action_wp = wp.from_torch(self._last_action)
        self._graph = None
        self._graph_conditional = False
        self._stream = None
        self.asynchronous = self.device.type == "cuda"
        if self.asynchronous:
            # warp works on a stream of its own (CUDA graphs cannot be captured on torch's legacy
            # default stream); events order it after torch's writes and torch's reads after it
            try:
                self._stream = wp.Stream(self._wdev, priority=self._stream_priority)
            except TypeError:  # pragma: no cover - a warp without stream priorities
                warnings.warn("warp backend: this warp has no stream priorities; stream_priority ignored")
                self._stream = wp.Stream(self._wdev)
            self._stream_t = wp.stream_to_torch(self._stream)

    @property
    def last_action(self):
        return self._last_action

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

    # ------------------------------------------------------------------------------ interface
    def load(self, idx, qpos, ctrl, mocap):
        """Masked, per world, on the device: ``reset_data`` with a world mask, then a scatter of
        the new initial states into the worlds being reset, then ``forward``. (A rare path: it
        copies from pageable host memory and runs an uncaptured ``forward``, so it waits for the
        device.)"""
        torch, mjw, wp = self._torch, self._mjw, self._wp
        m, dev = self.model, self.device
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=dev)
        ti = torch.as_tensor(idx, dtype=torch.long, device=dev)
        mask[ti] = True
        with self._scoped():
            wp.copy(self._reset_mask_wp, wp.from_torch(mask))
            mjw.reset_data(self._m, self._d, reset=self._reset_mask_wp)
        qpos_t = torch.as_tensor(np.asarray(qpos, np.float32), device=dev)
        ctrl_t = torch.as_tensor(np.asarray(ctrl, np.float32), device=dev)
        self._qpos[ti] = qpos_t
        self._qvel[ti] = 0.0
        self._ctrl[ti] = ctrl_t
        self._init_qpos[ti], self._init_ctrl[ti] = qpos_t, ctrl_t
        if m.nmocap:
            mocap_t = torch.as_tensor(np.asarray(mocap, np.float32), device=dev)
            self._mocap_pos[ti] = mocap_t
            self._init_mocap[ti] = mocap_t
        self._last_action[ti] = 0.0
        with self._scoped():
            mjw.forward(self._m, self._d)

    def apply(self, actions, q_target, grip, keep):
        torch = self._torch
        ctrl = torch.cat([q_target, grip.to(torch.float32)[:, None]], dim=1)
        self._ctrl.copy_(torch.where(keep[:, None], ctrl, self._ctrl))
        self._last_action.copy_(torch.where(keep[:, None], actions, self._last_action))

    def step(self, skip=None):
        """Every world steps (one captured graph); the worlds in ``skip`` get their state back
        after it. Returns the device's blow-up flags, always (reading them would wait).

        The ``forward`` after a restore runs on every world: the other worlds' body and site
        poses then match their current ``qpos``, where after ``mjw.step`` (and ``mj_step`` on
        the CPU backend) they lag the last substep's integration, so in a step where only some
        worlds reset, the others' gripper position can differ from the CPU backend's by one
        substep of motion (a few mm)."""
        if skip is not None:
            saved = (self._qpos[skip].clone(), self._qvel[skip].clone())
        self._physics_all()  # includes the blow-up restore (zeroes those worlds' last action)
        if skip is not None:
            self._qpos[skip], self._qvel[skip] = saved
            with self._scoped():
                self._mjw.forward(self._m, self._d)
        return self._blown

    def batch(self):
        return self._qpos, self._qvel, self._site_xpos

    # ------------------------------------------------------------------------------ render
    def _init_renderer(self):
        wp, mjw = self._wp, self._mjw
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
        """MuJoCo Warp's batch ray tracer: the task camera of every world, a (N, height, width, 3)
        uint8 tensor on the device (one ray-tracing call, no copy to the host)."""
        if getattr(self, "_rc", None) is None:
            self._init_renderer()
        mjw = self._mjw
        with self._scoped():
            mjw.refit_bvh(self._m, self._d, self._rc)
            mjw.render(self._m, self._d, self._rc)
            mjw.get_rgb(self._rc, self._cam_index, self._rgb_wp)
        return (self._rgb_t.clamp(0.0, 1.0) * 255.0 + 0.5).to(self._torch.uint8)

    def close(self):
        self._rc = None
        self._graph = None


class WarpVectorEnv(FrankaVectorEnv):
    """``FrankaVectorEnv`` with the warp physics (``backend="warp"``; the same as
    ``FrankaVectorEnv(task, num_envs, backend="warp", ...)``). Extra kwargs (``WarpPhysics``):
    ``device``, ``nconmax``/``njmax``, ``stream_priority``.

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

    metadata = dict(FrankaVectorEnv.metadata, backend="warp", array_namespace="torch", zero_copy=True)

    def __init__(self, task, num_envs=1, **kwargs):
        kwargs.pop("backend", None)
        super().__init__(task, num_envs, backend="warp", **kwargs)
