"""Backend ``warp``: every env is a world of one MuJoCo Warp model, on a GPU (or warp's CPU device).

    envs = gymnasium.make_vec("FrankaSoccer-v0", num_envs=4096, backend="warp", device="cuda",
                              render_mode="rgb_array")

The same MJCF and the same task modules as the CPU backend. What differs is where arrays live:

* physics: one control step (``frame_skip`` substeps of ``mujoco_warp.step``) is captured once
  in a CUDA graph and replayed; on warp's CPU device it runs uncaptured;
* arrays: actions in and observations, success, progress and frames out are torch tensors on
  the env's device that view warp's arrays without copies (``wp.to_torch``); the task functions
  (observations, success, progress) run on them unchanged (they are written for numpy and torch);
* resets: masked, per world, on the device (``reset_data`` with a world mask, then a scatter of
  the new initial states into the worlds being reset). The initial states themselves are drawn
  on the host by the very function the CPU backend uses (``_initial_state``, per-env numpy
  generators), so both backends share one reset distribution and a seed gives both the same
  initial states. What crosses to the host each step is the ``(num_envs,)`` done mask; initial
  states cross to the device only for worlds that reset;
* the tiled camera: MuJoCo Warp's batch ray tracer renders the task camera of every world into
  ``(num_envs, height, width, 3)`` uint8 on the device.

Contact and constraint buffers are sized per world (``nconmax``/``njmax`` kwargs).
"""

from __future__ import annotations

import contextlib

import mujoco
import numpy as np
from gymnasium.vector import AutoresetMode

from . import panda
from .tasks.base import State
from .vector_env import FrankaVectorEnv

NCONMAX = 24  # contacts per world
NJMAX = 160  # constraint rows per world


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


class WarpVectorEnv(FrankaVectorEnv):
    """``FrankaVectorEnv`` on MuJoCo Warp. Extra kwargs: ``device`` ("cuda" when available,
    else "cpu"; any torch/warp device string such as "cuda:1"), ``nconmax``/``njmax`` (contact and
    constraint-row capacity per world)."""

    _is_warp = True
    metadata = dict(FrankaVectorEnv.metadata, backend="warp", array_namespace="torch", zero_copy=True)

    def __init__(self, task, num_envs=1, *, device=None, nconmax=NCONMAX, njmax=NJMAX, **kwargs):
        kwargs.pop("backend", None)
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
        t = wp.to_torch
        d = self._d
        self._qpos, self._qvel, self._ctrl = t(d.qpos), t(d.qvel), t(d.ctrl)
        self._mocap_pos = t(d.mocap_pos)
        self._site_xpos = t(d.site_xpos)
        self._act = t(d.act) if m.na else None
        dev = self.device
        self._elapsed = torch.zeros(n, dtype=torch.int64, device=dev)
        self._needs_reset = torch.zeros(n, dtype=torch.bool, device=dev)
        self._last_action = torch.zeros((n, 8), dtype=torch.float32, device=dev)
        self._goal = torch.zeros((n, 3), dtype=torch.float32, device=dev)
        self._home = torch.as_tensor(panda.HOME_QPOS, dtype=torch.float32, device=dev)
        self._scale = torch.as_tensor(panda.ACTION_SCALE, dtype=torch.float32, device=dev)
        self._lo = torch.as_tensor(self._q_lo, dtype=torch.float32, device=dev)
        self._hi = torch.as_tensor(self._q_hi, dtype=torch.float32, device=dev)
        self._graph = None
        self._reset_mask_wp = wp.zeros(n, dtype=bool, device=self._wdev)
        self._stream = None
        if self.device.type == "cuda":
            # warp works on a stream of its own (CUDA graphs cannot be captured on torch's legacy
            # default stream); events order it after torch's writes and torch's reads after it
            self._stream = wp.Stream(self._wdev)
            self._stream_t = wp.stream_to_torch(self._stream)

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

    def _physics_all(self):
        wp, mjw = self._wp, self._mjw
        with self._scoped():
            if self._wdev.is_cuda:
                if self._graph is None:
                    for _ in range(self.frame_skip):  # compiles every kernel before capture
                        mjw.step(self._m, self._d)
                    with wp.ScopedCapture() as cap:
                        for _ in range(self.frame_skip):
                            mjw.step(self._m, self._d)
                    self._graph = cap.graph
                    return "warmup"
                wp.capture_launch(self._graph)
            else:
                for _ in range(self.frame_skip):
                    mjw.step(self._m, self._d)

    # ------------------------------------------------------------------------------ state
    def _state(self, datas=None, goal=None):
        if datas is not None:  # host MjData (model indexing at construction)
            return super()._state(datas, goal)
        qpos, qvel, sites = self._qpos, self._qvel, self._site_xpos
        s = State(
            site_pos=sites[:, self._site_ids_t],
            qpos=qpos[:, self._task_qadr_t],
            qvel=qvel[:, self._task_dadr_t],
            ee=sites[:, self._grip_site],
            grip=qpos[:, self._finger_qadr],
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

    # ------------------------------------------------------------------------------ reset
    def _reset_worlds(self, idx: np.ndarray):
        """Give the worlds ``idx`` (host int array) fresh initial states, on the device."""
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
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        ti = torch.as_tensor(idx, dtype=torch.long, device=self.device)
        mask[ti] = True
        with self._scoped():
            wp.copy(self._reset_mask_wp, wp.from_torch(mask))
            mjw.reset_data(self._m, self._d, reset=self._reset_mask_wp)
        dev = self.device
        self._qpos[ti] = torch.as_tensor(qpos, device=dev)
        self._qvel[ti] = 0.0
        self._ctrl[ti] = torch.as_tensor(ctrl, device=dev)
        if m.nmocap:
            self._mocap_pos[ti] = torch.as_tensor(mocap, device=dev)
        self._goal[ti] = torch.as_tensor(goal, device=dev)
        self._elapsed[ti] = 0
        self._last_action[ti] = 0.0
        self._needs_reset[ti] = False
        with self._scoped():
            mjw.forward(self._m, self._d)

    def _reset_one(self, i: int):
        self._reset_worlds(np.array([i]))

    def _reset_many(self, idx: np.ndarray):
        self._reset_worlds(np.asarray(idx))

    # ------------------------------------------------------------------------------ step
    def _check_action(self, actions):
        torch = self._torch
        a = torch.as_tensor(actions, device=self.device, dtype=torch.float32)
        if tuple(a.shape) != (self.num_envs, 8):
            if self.num_envs == 1 and tuple(a.shape) == (8,):
                a = a[None]
            else:
                raise ValueError(f"actions must have shape ({self.num_envs}, 8), got {tuple(a.shape)}")
        finite = torch.isfinite(a).all(dim=1)
        if not bool(finite.all()):
            bad = torch.nonzero(~finite).flatten().tolist()
            raise ValueError(f"actions contain NaN or inf (envs {bad})")
        return a.clamp(-1.0, 1.0)

    def step(self, actions):
        torch = self._torch
        if not self._ever_reset:
            raise RuntimeError("call reset() before step()")
        a = self._check_action(actions)
        n = self.num_envs
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            resetting = self._needs_reset.clone()
            idx = torch.nonzero(resetting).flatten().cpu().numpy()
            self._reset_worlds(idx)
        else:
            resetting = torch.zeros(n, dtype=torch.bool, device=self.device)
            idx = np.zeros(0, dtype=int)
        keep = ~resetting[:, None]
        q_target = torch.minimum(torch.maximum(self._home + a[:, :7] * self._scale, self._lo), self._hi)
        grip = torch.where(a[:, 7] > 0, panda.FINGER_CLOSED, panda.FINGER_OPEN).to(torch.float32)
        ctrl = torch.cat([q_target, grip[:, None]], dim=1)
        self._ctrl.copy_(torch.where(keep, ctrl, self._ctrl))
        # worlds being reset this step are restored after the shared physics step
        if len(idx):
            saved = (self._qpos[resetting].clone(), self._qvel[resetting].clone())
        self._physics_all()
        if len(idx):
            self._qpos[resetting], self._qvel[resetting] = saved
            with self._scoped():
                self._mjw.forward(self._m, self._d)
        self._last_action.copy_(torch.where(keep, a, self._last_action))

        # physics blow-ups: a non-finite state resets that world alone
        finite = torch.isfinite(self._qpos).all(dim=1) & torch.isfinite(self._qvel).all(dim=1)
        blowup = ~finite & ~resetting
        blow_idx = torch.nonzero(blowup).flatten().cpu().numpy()
        if len(blow_idx):
            self._reset_worlds(blow_idx)

        self._elapsed += (~resetting & ~blowup).long()
        obs, success, progress = self._observe()
        truncated = (self._elapsed >= self.max_episode_steps) & ~resetting
        terminated = torch.zeros(n, dtype=torch.bool, device=self.device)
        reward = torch.zeros(n, dtype=torch.float32, device=self.device)
        info = {"success": success, "progress": progress}
        if len(blow_idx):
            info["physics_reset"] = blowup
            info["_physics_reset"] = blowup.clone()
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = truncated | terminated
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            done = truncated | terminated
            done_idx = torch.nonzero(done).flatten().cpu().numpy()
            if len(done_idx):
                info["final_obs"] = torch.where(done[:, None], obs, torch.zeros_like(obs))
                info["_final_obs"] = done.clone()
                info["final_info"] = {
                    "success": success & done, "_success": done.clone(),
                    "progress": torch.where(done, progress, torch.zeros_like(progress)),
                    "_progress": done.clone(),
                }
                info["_final_info"] = done.clone()
                self._reset_worlds(done_idx)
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
