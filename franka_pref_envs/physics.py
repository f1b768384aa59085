"""The physics behind ``FrankaVectorEnv``: what a backend is, and the CPU one.

``FrankaVectorEnv`` (vector_env.py) owns the gymnasium contract once: spaces, seeding, the
reset distribution, the action mapping, the observation, autoreset, truncation and ``info``
(docs/environments.md, "Contract" and "Backends"). It composes one physics object, which holds
the batch of simulated envs and knows where their arrays live:

* ``MujocoPhysics`` (here, ``backend="mujoco"``): one ``MjData`` per env sharing one
  ``MjModel``, stepped by MuJoCo in a thread pool; numpy arrays;
* ``WarpPhysics`` (warp_env.py, ``backend="warp"``): every env a world of one MuJoCo Warp model
  on a GPU (or warp's CPU device); torch tensors on that device.

Every physics has the interface of ``Physics`` below, and an ``xp`` (``NumpyArrays`` here,
``TorchArrays`` in warp_env.py): the few array operations the env's batched logic needs, in
the physics' array type, so that the env writes each piece of that logic once.
"""

from __future__ import annotations

import abc
import os
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

_BAD_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)


def _default_threads(num_envs: int) -> int:
    return max(1, min(num_envs, os.cpu_count() or 1))


class Physics(abc.ABC):
    """A batch of ``num_envs`` simulations of one compiled ``MjModel``.

    Constructed as ``cls(model, num_envs, frame_skip=..., width=..., height=..., **options)``,
    ``options`` among ``cls.OPTIONS`` (the backend's own keyword arguments, which the env
    passes through). Attributes: ``xp`` (the array operations of this physics' array type),
    ``last_action`` ((num_envs, 8) float32, the action each env last applied: written by
    ``apply``, zeroed by ``load`` and by a blow-up's restart), ``metadata`` (what the env adds
    to its ``metadata``: ``backend``, ``array_namespace``, ...) and ``asynchronous`` (True where
    the env must not read device values on the host in an ordinary step: its action check
    then runs asynchronously).

    Index arguments (``skip``) are in the physics' array type (``xp.index``); ``load`` takes host
    (numpy) arrays, as drawn by the env.
    """

    OPTIONS: tuple[str, ...] = ()
    xp: object
    last_action: object
    metadata: dict
    asynchronous: bool = False

    @abc.abstractmethod
    def load(self, idx: np.ndarray, qpos: np.ndarray, ctrl: np.ndarray, mocap: np.ndarray) -> None:
        """Put the envs ``idx`` (host int array, not empty) in the given initial states (host
        float64 arrays (k, nq), (k, nu), (k, nmocap, 3)), at rest, recomputing what the state
        implies (positions of bodies and sites); remember them as the initial states of those
        envs' episodes (where a blow-up restarts them) and zero their ``last_action``."""

    @abc.abstractmethod
    def apply(self, actions, q_target, grip, keep) -> None:
        """Set the actuator targets of the envs in the bool mask ``keep``: the seven arm joints
        to ``q_target`` (N, 7), the gripper to ``grip`` (N,); their ``last_action`` to
        ``actions`` (N, 8). The other envs keep both."""

    @abc.abstractmethod
    def step(self, skip=None):
        """One control step (``frame_skip`` physics steps) of every env but those in ``skip``
        (an index, or None), which keep their state. An env whose state became non-finite (a
        physics blow-up) goes back to the initial state of its current episode (``load``'s), at
        rest, its ``last_action`` zeroed. Returns the bool mask (N,) of the envs that blew up,
        or None where none did and the physics knows it without waiting for a device."""

    @abc.abstractmethod
    def batch(self):
        """The batched state: ``qpos`` (N, nq), ``qvel`` (N, nv), ``site_xpos`` (N, nsite, 3)."""

    @abc.abstractmethod
    def render(self):
        """Every env's frame from the task camera in one array, (N, height, width, 3) uint8."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release renderers, threads and device graphs."""


class NumpyArrays:
    """The array operations of ``FrankaVectorEnv``'s batched logic, on host numpy arrays."""

    bool = np.bool_
    int64 = np.int64
    float = np.float64  # progress and reward
    float32 = np.float32

    @staticmethod
    def actions(actions) -> np.ndarray:
        """Actions as the physics takes them (float64; torch tensors are copied to the host)."""
        if hasattr(actions, "detach"):
            actions = actions.detach().cpu().numpy()
        return np.asarray(actions, dtype=np.float64)

    @staticmethod
    def asarray(x):
        return np.asarray(x)

    @staticmethod
    def index(x):
        return x

    @staticmethod
    def to_numpy(x) -> np.ndarray:
        return np.asarray(x)

    @staticmethod
    def zeros(shape, dtype):
        return np.zeros(shape, dtype=dtype)

    @staticmethod
    def zeros_like(x):
        return np.zeros_like(x)

    @staticmethod
    def copy(x):
        return x.copy()

    @staticmethod
    def astype(x, dtype):
        return np.asarray(x, dtype=dtype)

    @staticmethod
    def where(cond, x, y):
        return np.where(cond, x, y)

    @staticmethod
    def clip(x, lo, hi):
        return np.clip(x, lo, hi)

    @staticmethod
    def cat(parts):
        """Concatenation along the last axis of (N, k) arrays."""
        return np.concatenate([np.asarray(p) for p in parts], axis=1)

    @staticmethod
    def finite_rows(a):
        return np.isfinite(a).all(axis=1)


class MujocoPhysics(Physics):
    """Backend ``mujoco``: one ``MjData`` per env sharing one ``MjModel``; a control step runs
    ``frame_skip`` physics steps per env inside MuJoCo (``mj_step(..., nstep=...)``, which
    releases the GIL), the envs split over a thread pool of ``num_threads`` (default: the
    machine's cores). Blow-ups are what MuJoCo flags with its instability warnings (it then
    resets the ``MjData`` to the model's defaults) or a non-finite ``qpos``/``qvel``."""

    OPTIONS = ("num_threads",)
    xp = NumpyArrays()
    metadata = {"backend": "mujoco", "array_namespace": "numpy"}

    def __init__(self, model: mujoco.MjModel, num_envs: int, *, frame_skip: int, width: int, height: int,
                 num_threads: int | None = None):
        self.model, self.num_envs, self.frame_skip = model, int(num_envs), int(frame_skip)
        self.width, self.height = int(width), int(height)
        self._datas = [mujoco.MjData(model) for _ in range(self.num_envs)]
        self._threads = int(num_threads or _default_threads(self.num_envs))
        self._pool = ThreadPoolExecutor(self._threads) if self._threads > 1 else None
        bounds = np.linspace(0, self.num_envs, self._threads + 1).astype(int)
        self._bounds = [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        self._renderer = None
        n, m = self.num_envs, model
        self.last_action = np.zeros((n, 8), dtype=np.float32)
        # each env's initial state of its current episode, where a physics blow-up restarts it
        self._init_qpos = np.zeros((n, m.nq))
        self._init_ctrl = np.zeros((n, m.nu))
        self._init_mocap = np.zeros((n, m.nmocap, 3))

    def _put(self, d: mujoco.MjData, qpos, ctrl, mocap):
        m = self.model
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.ctrl[:], d.mocap_pos[:] = qpos, ctrl, mocap
        mujoco.mj_forward(m, d)
        for w in _BAD_WARNINGS:
            d.warning[w].number = 0

    def load(self, idx, qpos, ctrl, mocap):
        for j, i in enumerate(idx):
            i = int(i)
            self._put(self._datas[i], qpos[j], ctrl[j], mocap[j])
            self._init_qpos[i], self._init_ctrl[i], self._init_mocap[i] = qpos[j], ctrl[j], mocap[j]
            self.last_action[i] = 0.0

    def apply(self, actions, q_target, grip, keep):
        for i, d in enumerate(self._datas):
            if keep[i]:
                d.ctrl[:7] = q_target[i]
                d.ctrl[7] = grip[i]
        self.last_action[keep] = actions[keep].astype(np.float32)

    def _physics(self, chunk):
        m, n = self.model, self.frame_skip
        for d in chunk:
            mujoco.mj_step(m, d, nstep=n)

    def step(self, skip=None):
        skipped = np.zeros(self.num_envs, dtype=bool)
        if skip is not None:
            skipped[skip] = True
        stepping = [[self._datas[i] for i in range(a, b) if not skipped[i]] for a, b in self._bounds]
        if self._pool is not None:
            list(self._pool.map(self._physics, stepping))
        else:
            for c in stepping:
                self._physics(c)
        # MuJoCo flags non-finite state/acceleration with a warning and resets the MjData to the
        # model's defaults; such an env goes back to the initial state of its current episode
        blowup = np.zeros(self.num_envs, dtype=bool)
        for i, d in enumerate(self._datas):
            if skipped[i]:
                continue
            if any(d.warning[w].number for w in _BAD_WARNINGS) or not (
                np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
            ):
                blowup[i] = True
                self._put(d, self._init_qpos[i], self._init_ctrl[i], self._init_mocap[i])
                self.last_action[i] = 0.0
        return blowup if blowup.any() else None

    def batch(self):
        datas = self._datas
        return (np.stack([d.qpos for d in datas]), np.stack([d.qvel for d in datas]),
                np.stack([d.site_xpos for d in datas]))

    def render(self):
        if self._renderer is None:
            from .render import TiledRenderer

            self._renderer = TiledRenderer(self.model, self.num_envs, self.width, self.height, "task_cam")
        return self._renderer.render(self._datas)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
