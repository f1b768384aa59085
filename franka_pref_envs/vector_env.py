"""One native gymnasium vector env for every task; the single-env view on top of it.

``FrankaVectorEnv`` owns the gymnasium contract once, for both backends; the simulation is a
physics object it composes (physics.py, docs/environments.md, "Backends"): ``MujocoPhysics``
for ``backend="mujoco"`` (the default, CPU: one ``MjData`` per env sharing one ``MjModel``, a
thread pool), ``WarpPhysics`` (warp_env.py) for ``backend="warp"`` (MuJoCo Warp on a GPU; torch
tensors on the device). Task logic (observations, success, progress, the expert's targets) is
batched over envs and written once in the task modules.

Contract (docs/environments.md, "Contract"): actions ``Box(-1, 1, (8,))`` -- seven joint-position targets as scaled
offsets from the home pose, then the gripper (> 0 closes); observations float32 state; reward
always 0; ``info["success"]``/``info["progress"]`` per env; truncation at ``max_episode_steps``.

Reset: the arm at its home pose (``panda.HOME_QPOS``; see ``home_pose``) with the position-actuator targets there, the fingers
open, the task's objects placed by ``Task.sample`` from the env's own generator (one per env,
spawned from the reset seed). Scene options (kwargs, the same on both backends, recorded in
``metadata["scene"]``):

* ``randomize_objects=False``: every reset puts the objects at the task's one nominal pose (the
  centre of its sampling ranges) instead of a random draw;
* ``home_noise`` (rad, default 0): each arm joint starts at its home angle plus U(-home_noise,
  home_noise), drawn from the env's generator after the objects and clipped to the joint range;
  the actuator targets start at that pose. 0 draws nothing (resets as without the option);
* ``hide_robot=True``: the camera does not draw the robot (arm, hand, fingers). Its drawn geoms
  are moved to a geom group that no renderer draws (``HIDDEN_GROUP``) right after the model is
  compiled; geom groups play no part in collisions or dynamics, so the physics, observations,
  success and progress are those of the visible robot.
* ``gripper_marker=True``: the camera also draws a small green ball (1.2 cm radius) at the
  gripper's centre, a visual-only geom (no contact, no mass: the physics are unchanged). With
  ``hide_robot=True`` it is all the frames show of the robot: where the gripper is, with nothing
  of the arm to occlude the objects or to stand in for the task's state.
* ``home_pose="near"``: the arm's home pose (where every episode starts, and the centre of the
  action mapping) puts the gripper a few centimetres from the task's object at its nominal pose
  (``Task.near_home_offset``, solved by inverse kinematics once at construction) instead of
  ``panda.HOME_QPOS``'s 25-33 cm above it. Random actions then touch the objects: the paper's
  scene has its objects where the seed phase's exploration goes (docs/learning.md, "The scene a
  labeller sees"). ``"standard"`` (default) is ``panda.HOME_QPOS``. The pose is ``home_qpos``.
* ``hide_arm=True``: the camera draws the hand and fingers only; the arm's links go to
  ``HIDDEN_GROUP`` as with ``hide_robot``. The frames show where the gripper is and, from its size
  and what it covers, how far away, but not the pose of the arm behind it. Physics unchanged;
  it cannot be combined with ``hide_robot``.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from . import panda
from .physics import MujocoPhysics, Physics
from .tasks import get_task
from .tasks.base import State, geoms_of, scene_xml

TIMESTEP = 0.005  # s, physics step
FRAME_SKIP = 8  # physics steps per control step -> 40 ms control period (25 Hz)
_MODES = {m.value: m for m in AutoresetMode}
HOME_POSES = ("standard", "near")
ROBOT_ROOT_BODY = "panda_base"  # the Panda's root body (panda.panda_parts): arm, hand, fingers
HAND_BODY = "right_hand"  # the hand's body (panda.panda_parts): the hand and fingers hang below it
HIDDEN_GROUP = 5  # a geom group that neither camera draws (both draw groups 0-2 only)
_GENERAL_KWARGS = ("num_envs, render_mode, width, height, max_episode_steps, autoreset_mode, backend, "
                   "num_threads, frame_skip, render_samples, hide_robot, randomize_objects, home_noise, "
                   "gripper_marker, hide_arm, home_pose")


def physics_class(backend: str) -> type[Physics]:
    """The physics of a backend: ``MujocoPhysics`` or (imported on demand) ``WarpPhysics``."""
    if backend == "warp":
        from .warp_env import WarpPhysics

        return WarpPhysics
    return MujocoPhysics


class FrankaVectorEnv(VectorEnv):
    """``num_envs`` copies of one Franka task, stepped together.

    Keyword arguments (all optional): ``render_mode`` (None or "rgb_array"), ``width``/``height``
    of each frame (128), ``max_episode_steps`` (the task's default), ``autoreset_mode``
    ("NextStep" default, "SameStep" or "Disabled", or an ``AutoresetMode``), ``backend``
    ("mujoco"; "warp" where MuJoCo Warp is installed), ``num_threads`` (CPU threads stepping the
    physics; default: the machine's cores), ``frame_skip`` (physics steps per control step, 8),
    ``render_samples`` (multisample anti-aliasing of the CPU camera: 0 (default, fastest), 2, 4 or 8).
    The warp backend's own (``WarpPhysics``): ``device``, ``nconmax``, ``njmax``, ``stream_priority``.

    Scene options (see the module docstring; recorded in ``metadata["scene"]``): ``hide_robot``
    (False; True: the camera does not draw the robot, physics unchanged), ``randomize_objects``
    (True; False: the objects at the task's nominal pose at every reset), ``home_noise`` (0.0;
    radians: the arm starts at the home pose plus per-joint uniform noise in [-home_noise,
    home_noise], drawn from the env's seeded generator, clipped to the joint range),
    ``gripper_marker`` (False; True: a small green ball drawn at the gripper's centre),
    ``hide_arm`` (False; True: of the robot the camera draws the hand and fingers only),
    ``home_pose`` ("standard"; "near": the arm starts with the gripper a few cm from the object).
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": int(round(1.0 / (TIMESTEP * FRAME_SKIP))),
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "backend": "mujoco",
        "array_namespace": "numpy",
    }

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        *,
        render_mode: str | None = None,
        width: int = 128,
        height: int = 128,
        max_episode_steps: int | None = None,
        autoreset_mode=AutoresetMode.NEXT_STEP,
        backend: str = "mujoco",
        num_threads: int | None = None,
        frame_skip: int = FRAME_SKIP,
        render_samples: int = 0,
        hide_robot: bool = False,
        randomize_objects: bool = True,
        home_noise: float = 0.0,
        gripper_marker: bool = False,
        hide_arm: bool = False,
        home_pose: str = "standard",
        **options,
    ):
        if backend not in ("mujoco", "warp"):
            raise ValueError(f"backend must be 'mujoco' or 'warp', got {backend!r}")
        physics_cls = physics_class(backend)
        unknown = sorted(k for k in options if k not in physics_cls.OPTIONS)
        if unknown:
            extra = "".join(f", {k}" for k in physics_cls.OPTIONS if k != "num_threads")
            raise TypeError(
                f"unknown keyword argument(s) for Franka envs: {', '.join(unknown)}; "
                f"accepted: {_GENERAL_KWARGS}{extra}"
            )
        for name, v in (("hide_robot", hide_robot), ("randomize_objects", randomize_objects),
                        ("gripper_marker", gripper_marker), ("hide_arm", hide_arm)):
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"{name} must be True or False, got {v!r}")
        if hide_robot and hide_arm:
            raise ValueError("hide_arm (draw the hand only) and hide_robot (draw none of the robot) "
                             "exclude each other: pass one of them")
        if isinstance(home_noise, (bool, np.bool_)) or not isinstance(home_noise, (int, float, np.integer, np.floating)):
            raise TypeError(f"home_noise must be a number (radians), got {home_noise!r}")
        if not np.isfinite(home_noise) or home_noise < 0:
            raise ValueError(f"home_noise must be finite and >= 0 (radians), got {home_noise!r}")
        if home_pose not in HOME_POSES:
            raise ValueError(f"home_pose must be one of {HOME_POSES}, got {home_pose!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        for name, v in (("width", width), ("height", height)):
            if not isinstance(v, (int, np.integer)) or not 8 <= v <= 2048:
                raise ValueError(f"{name} must be an integer in [8, 2048], got {v!r}")
        if not isinstance(frame_skip, (int, np.integer)) or frame_skip < 1:
            raise ValueError(f"frame_skip must be an integer >= 1, got {frame_skip!r}")
        if isinstance(autoreset_mode, str):
            if autoreset_mode not in _MODES:
                raise ValueError(f"autoreset_mode must be one of {list(_MODES)}, got {autoreset_mode!r}")
            autoreset_mode = _MODES[autoreset_mode]
        if not isinstance(autoreset_mode, AutoresetMode):
            raise ValueError(f"autoreset_mode must be an AutoresetMode, got {autoreset_mode!r}")

        self.task = get_task(task)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.frame_skip = int(frame_skip)
        self.max_episode_steps = int(max_episode_steps or self.task.max_episode_steps)
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps!r}")
        self.autoreset_mode = autoreset_mode
        self.metadata = dict(self.metadata)
        self.metadata["autoreset_mode"] = autoreset_mode
        self.hide_robot = bool(hide_robot)
        self.randomize_objects = bool(randomize_objects)
        self.home_noise = float(home_noise)
        self.gripper_marker = bool(gripper_marker)
        self.hide_arm = bool(hide_arm)
        self.home_pose = str(home_pose)
        self.metadata["scene"] = {"hide_robot": self.hide_robot, "randomize_objects": self.randomize_objects,
                                  "home_noise": self.home_noise, "gripper_marker": self.gripper_marker,
                                  "hide_arm": self.hide_arm, "home_pose": self.home_pose}
        self.goal_phrase = self.task.goal_phrase
        self.control_dt = TIMESTEP * self.frame_skip

        if render_samples not in (0, 1, 2, 4, 8):
            raise ValueError(f"render_samples (multisampling) must be 0, 1, 2, 4 or 8, got {render_samples!r}")
        self.model = mujoco.MjModel.from_xml_string(
            scene_xml(self.task, TIMESTEP, (self.width, self.height), offsamples=render_samples,
                      gripper_marker=self.gripper_marker)
        )
        # the robot's drawn geoms; hide_robot moves them to a group no camera draws, on the host
        # model, before the warp backend copies it (put_model) and before any renderer exists
        self._robot_geoms = geoms_of(self.model, [ROBOT_ROOT_BODY])
        if self.hide_robot:
            self.model.geom_group[self._robot_geoms] = HIDDEN_GROUP
        if self.hide_arm:           # the arm's links only: the hand's subtree stays drawn
            arm = np.setdiff1d(self._robot_geoms, geoms_of(self.model, [HAND_BODY]))
            self.model.geom_group[arm] = HIDDEN_GROUP
        if self.gripper_marker:     # part of the robot's subtree, but drawn whatever hide_robot says
            self.model.geom_group[self.model.geom("grip_marker").id] = 0
        self._index_model()
        self.home_qpos = self._solve_home()

        obs_dim = 7 + 7 + 1 + 3 + self._obj_dim + 8
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (8,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

        self._rngs = None
        self._ever_reset = False
        self.physics = physics_cls(
            self.model, self.num_envs, frame_skip=self.frame_skip, width=self.width, height=self.height,
            **options, **({"num_threads": num_threads} if "num_threads" in physics_cls.OPTIONS else {}),
        )
        self.metadata.update(self.physics.metadata)
        self._init_batch()

    def _init_batch(self):
        """The env's own per-env arrays and constants, in the physics' array type."""
        xp, n = self.physics.xp, self.num_envs
        self.xp = xp
        ix = self._ix_host
        self._ix = SimpleNamespace(**{k: xp.index(v) for k, v in vars(ix).items()})
        # the action mapping's constants (joint_targets)
        self._home_b, self._scale_b = xp.asarray(self.home_qpos), xp.asarray(panda.ACTION_SCALE)
        self._lo_b, self._hi_b = xp.asarray(self._q_lo), xp.asarray(self._q_hi)
        # a scratch MjData on the host: every initial state is drawn into it (_initial_state)
        self._host = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self._host)
        # episode clocks: on the host (what decides which envs reset and truncate; exact, since
        # every episode lasts max_episode_steps: no task terminates and a blow-up does not restart
        # the clock), and in the physics' arrays (what step() returns; no device read on the host)
        self._elapsed_host = np.zeros(n, dtype=np.int64)
        self._needs_reset = np.zeros(n, dtype=bool)
        self._elapsed = xp.zeros(n, xp.int64)
        self._goal = xp.zeros((n, 3), xp.float)
        self._last_action = self.physics.last_action
        self._no_env = xp.zeros(n, xp.bool)  # never written: the mask of a step without resets
        self._nsteps = 0  # step() calls so far (names the step of a late NaN report)
        self._async_nan = bool(self.physics.asynchronous)
        if self._async_nan:
            # asynchronous NaN check: per env, the first step whose action was not finite (-1:
            # none), copied each step into pinned host memory behind an event
            torch = self._torch
            self._bad_step = torch.full((n,), -1, dtype=torch.int64, device=self.device)
            self._bad_host = torch.full((n,), -1, dtype=torch.int64).pin_memory()
            self._bad_event = torch.cuda.Event()
            self._bad_pending = False

    # the physics' own arrays and handles, reached through the env by tests and tools (e.g.
    # ``envs.unwrapped._datas`` on the CPU backend, ``._qpos``, ``._scoped()``, ``._graph`` on warp)
    _PHYSICS_NAMES = frozenset({
        "_datas", "_qpos", "_qvel", "_ctrl", "_mocap_pos", "_site_xpos", "_init_qpos", "_init_ctrl",
        "_init_mocap", "_blown", "_m", "_d", "_mjw", "_wp", "_torch", "_scoped", "_graph", "_stream",
        "_wdev", "device",
    })

    def __getattr__(self, name):  # only called for names the env itself does not have
        if name in FrankaVectorEnv._PHYSICS_NAMES and "physics" in self.__dict__:
            try:
                return getattr(self.__dict__["physics"], name)
            except AttributeError:
                pass  # not this backend's
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------------------ model
    def _index_model(self):
        m, t = self.model, self.task
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        self._arm_qadr = np.array([m.jnt_qposadr[jid(j)] for j in panda.ARM_JOINTS])
        self._arm_dadr = np.array([m.jnt_dofadr[jid(j)] for j in panda.ARM_JOINTS])
        self._finger_qadr = m.jnt_qposadr[jid("finger_joint1")]
        lo_hi = np.array([m.jnt_range[jid(j)] for j in panda.ARM_JOINTS])
        self._q_lo, self._q_hi = lo_hi[:, 0], lo_hi[:, 1]
        self._grip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grip_site")
        self._task_qadr = np.array([m.jnt_qposadr[jid(j)] for j in t.joints], dtype=int)
        self._task_dadr = np.array([m.jnt_dofadr[jid(j)] for j in t.joints], dtype=int)
        self._site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in t.sites], dtype=int)
        for name, ids in (("joint", [jid(j) for j in t.joints]), ("site", self._site_ids)):
            if any(i < 0 for i in ids):
                raise RuntimeError(f"task {t.name}: a {name} it names is missing from its MJCF")
        self._mocap = {b: m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b)] for b in t.mocap_bodies}
        self._free = {j: (m.jnt_qposadr[jid(j)], m.jnt_dofadr[jid(j)]) for j in t.free_joints}
        self._free_dadr = np.array([[m.jnt_dofadr[jid(j)] + k for k in range(6)] for j in t.free_joints],
                                   dtype=int).reshape(len(t.free_joints), 6)
        self._ix_host = SimpleNamespace(
            site_ids=self._site_ids, task_qadr=self._task_qadr, task_dadr=self._task_dadr, grip_site=self._grip_site,
            finger_qadr=self._finger_qadr, free_dadr=self._free_dadr, arm_qadr=self._arm_qadr, arm_dadr=self._arm_dadr,
        )
        # size of the task's object features: evaluate once on a dummy state
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        dummy = self._make_state(d.qpos[None], d.qvel[None], d.site_xpos[None], np.zeros((1, 3)), self._ix_host)
        self._obj_dim = int(np.asarray(t.object_obs(dummy)).shape[1])

    def _solve_home(self) -> np.ndarray:
        """The arm's home pose (7,): ``panda.HOME_QPOS``, or with ``home_pose="near"`` the pose
        that puts the gripper centre at the task's object (site 0, objects at their nominal
        pose) plus ``Task.near_home_offset``, gripper pointing down."""
        if self.home_pose == "standard":
            return panda.HOME_QPOS.copy()
        from .experts import pose_for

        d = mujoco.MjData(self.model)
        self.home_qpos = panda.HOME_QPOS.copy()
        self._initial_state(d, np.random.default_rng(0), nominal=True)
        target = d.site_xpos[self._site_ids[0]] + np.asarray(self.task.near_home_offset, dtype=np.float64)
        q, err = pose_for(self.model, d, self._grip_site, self._arm_dadr, self._arm_qadr, self._q_lo, self._q_hi,
                          target)
        if err > 0.005:
            raise RuntimeError(f"task {self.task.name}: no arm pose puts the gripper at {target.round(3).tolist()} "
                               f"(near_home_offset {tuple(self.task.near_home_offset)}; {err:.3f} m off)")
        return q

    # ------------------------------------------------------------------------------ state
    @staticmethod
    def _make_state(qpos, qvel, sites, goal, ix) -> State:
        return State(
            site_pos=sites[:, ix.site_ids],
            qpos=qpos[:, ix.task_qadr],
            qvel=qvel[:, ix.task_dadr],
            ee=sites[:, ix.grip_site],
            grip=qpos[:, ix.finger_qadr],
            goal=goal,
            free_qvel=qvel[:, ix.free_dadr],
        )

    def _state(self):
        qpos, qvel, sites = self.physics.batch()
        return self._make_state(qpos, qvel, sites, self._goal, self._ix), qpos, qvel

    def _observe(self):
        xp, ix = self.xp, self._ix
        s, qpos, qvel = self._state()
        obs = xp.astype(xp.cat([
            qpos[:, ix.arm_qadr],
            qvel[:, ix.arm_dadr],
            s.grip[:, None],
            s.ee,
            self.task.object_obs(s),
            self._last_action,
        ]), xp.float32)
        return obs, xp.astype(self.task.success(s), xp.bool), xp.astype(self.task.progress(s), xp.float)

    def state(self) -> State:
        """The batched privileged state the task functions read (for experts and tools)."""
        return self._state()[0]

    def visible_state(self) -> dict:
        """What the camera shows of the task now, as numbers, for a scripted labeller that stands
        in for a VLM (train/labelers.py's ``visible`` rule): per env the object's part of the
        progress (``task_progress``, ``Task.task_progress``) and the gripper's distance to the
        task's object in metres (``gripper_distance``). Privileged, like ``info["progress"]``;
        arrays of the backend (numpy here, device tensors on the warp backend)."""
        s = self.state()
        return {"task_progress": self.task.task_progress(s), "gripper_distance": self.task.gripper_distance(s)}

    def _mirror_matches(self) -> bool:
        """Whether the host's episode clocks equal the physics' arrays' (reads the device: for tests)."""
        return bool(np.array_equal(self.xp.to_numpy(self._elapsed), self._elapsed_host))

    # ------------------------------------------------------------------------------ reset
    def _seed(self, seed):
        root = np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(s) for s in root.spawn(self.num_envs)]

    def _seed_groups(self, seeds):
        """``reset(options={"group_seeds": seeds})``: the envs split into ``len(seeds)`` equal
        consecutive groups, group ``k`` seeded as a vector env of its size alone would be with
        ``seeds[k]`` (train/group.py: several runs' envs in one batch, each run's initial states
        those it would get alone)."""
        seeds = [int(s) for s in seeds]
        if not seeds or self.num_envs % len(seeds):
            raise ValueError(f"group_seeds: {len(seeds)} groups do not split {self.num_envs} envs evenly")
        size = self.num_envs // len(seeds)
        self._rngs = [np.random.default_rng(s) for seed in seeds for s in np.random.SeedSequence(seed).spawn(size)]

    def _initial_state(self, d: mujoco.MjData, rng: np.random.Generator, nominal: bool = False) -> np.ndarray:
        """Put ``d`` in a fresh initial state drawn from the task's reset distribution (robot
        at ``home_qpos``, or near it with ``home_noise``; fingers open; objects placed, at their
        nominal pose without ``randomize_objects``); returns the episode's goal point. Both
        backends draw their initial states through this one function. Draws from ``rng``: the
        objects first (none when not randomized), then the seven joint offsets (only if
        home_noise > 0). ``nominal``: the objects at their nominal pose and no joint noise,
        whatever the scene options say."""
        m, t = self.model, self.task
        mujoco.mj_resetData(m, d)
        cfg = t.sample(rng, randomize=self.randomize_objects and not nominal)
        q0 = self.home_qpos
        if self.home_noise > 0 and not nominal:
            noise = rng.uniform(-self.home_noise, self.home_noise, len(q0))
            q0 = np.clip(q0 + noise, self._q_lo, self._q_hi)
        d.qpos[self._arm_qadr] = q0
        d.qpos[self._finger_qadr] = panda.FINGER_OPEN
        d.qpos[self._finger_qadr + 1] = -panda.FINGER_OPEN
        d.ctrl[:7] = q0
        d.ctrl[7] = panda.FINGER_OPEN
        for body, pos in cfg.get("mocap", {}).items():
            d.mocap_pos[self._mocap[body]] = pos
        for joint, pose in cfg.get("free", {}).items():
            qa, _ = self._free[joint]
            d.qpos[qa : qa + 7] = pose
        for joint, value in cfg.get("qpos", {}).items():
            d.qpos[self._task_qadr[list(t.joints).index(joint)]] = value
        mujoco.mj_forward(m, d)
        return np.asarray(cfg.get("goal", (0.0, 0.0, 0.0)), dtype=np.float64)

    def _reset_envs(self, idx: np.ndarray):
        """Give the envs ``idx`` (host int array) fresh initial states, drawn on the host by
        ``_initial_state`` from each env's own generator (the one reset distribution of both
        backends), and restart their episodes. On a device a rare path: it copies from
        pageable host memory and waits for the device."""
        idx = np.asarray(idx, dtype=np.int64)
        if len(idx) == 0:
            return
        m, h, k = self.model, self._host, len(idx)
        qpos, ctrl = np.empty((k, m.nq)), np.empty((k, m.nu))
        mocap, goal = np.empty((k, m.nmocap, 3)), np.empty((k, 3))
        for j, i in enumerate(idx):
            goal[j] = self._initial_state(h, self._rngs[int(i)])
            qpos[j], ctrl[j], mocap[j] = h.qpos, h.ctrl, h.mocap_pos
        self.physics.load(idx, qpos, ctrl, mocap)
        ti = self.xp.index(idx)
        self._goal[ti] = self.xp.asarray(goal)
        self._elapsed[ti] = 0
        self._elapsed_host[idx] = 0
        self._needs_reset[idx] = False

    def reset(self, *, seed=None, options=None):
        """Reset every env (or, with ``options={"reset_mask": mask}``, the masked ones). With
        ``options={"group_seeds": [s0, s1, ...]}`` instead of ``seed``, the envs are seeded in
        equal consecutive groups, each as an env of that size alone with its seed. With the
        asynchronous action check, first waits for the check of earlier steps and raises its
        ``ValueError`` if one was not finite."""
        self._raise_late_nan(wait=True)
        group_seeds = None if options is None else options.get("group_seeds")
        if group_seeds is not None:
            if seed is not None:
                raise TypeError("pass either seed or options['group_seeds'], not both")
            self._seed_groups(group_seeds)
        elif seed is not None or self._rngs is None:
            if isinstance(seed, (list, tuple, np.ndarray)):
                raise TypeError("seed must be one int for the whole batch (envs get spawned seeds)")
            self._seed(seed)
        mask = None if options is None else options.get("reset_mask")
        if mask is None:
            idx = np.arange(self.num_envs)
        else:
            if hasattr(mask, "detach"):  # a torch mask
                mask = mask.detach().cpu().numpy()
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
            idx = np.flatnonzero(mask)
        self._reset_envs(idx)
        self._ever_reset = True
        obs, success, progress = self._observe()
        return obs, {"success": success, "progress": progress}

    # ------------------------------------------------------------------------------ step
    def _check_action(self, actions):
        """Actions as a (num_envs, 8) array of the physics, clipped to [-1, 1], and the per-env
        mask of finite rows (None where the check is immediate: non-finite rows raise)."""
        xp = self.xp
        a = xp.actions(actions)
        if tuple(a.shape) != (self.num_envs, 8):
            if self.num_envs == 1 and tuple(a.shape) == (8,):
                a = a[None]
            else:
                raise ValueError(f"actions must have shape ({self.num_envs}, 8), got {tuple(a.shape)}")
        finite = xp.finite_rows(a)
        if not self._async_nan:
            if not bool(finite.all()):
                bad = np.flatnonzero(~xp.to_numpy(finite)).tolist()
                raise ValueError(f"actions contain NaN or inf (envs {bad})")
            return xp.clip(a, -1.0, 1.0), None
        # on a CUDA device: remember the step of each env's first non-finite action on the device
        # and send that record to pinned host memory; a later call reads it once its event has
        # completed. Those rows are ignored (the env keeps its control and last action).
        torch = self._torch
        self._raise_late_nan(wait=False)
        first = (~finite) & (self._bad_step < 0)
        self._bad_step.copy_(torch.where(first, self._nsteps, self._bad_step))
        self._bad_host.copy_(self._bad_step, non_blocking=True)
        self._bad_event.record(torch.cuda.current_stream(self.device))
        self._bad_pending = True
        a = torch.where(finite[:, None], a, torch.zeros_like(a)).clamp(-1.0, 1.0)
        return a, finite

    def _raise_late_nan(self, wait: bool):
        """Asynchronous check: raise the ``ValueError`` of an earlier step whose actions were
        not finite, once its check has reached the host (``wait``: wait for it; else only if it
        already has)."""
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

    def joint_targets(self, actions):
        """Joint-position targets (N, 7) that actions (N, 8) command (arrays of the backend)."""
        a = self.xp.asarray(actions)
        return self.xp.clip(self._home_b + a[:, :7] * self._scale_b, self._lo_b, self._hi_b)

    def actions_for(self, q_target: np.ndarray, grip: np.ndarray) -> np.ndarray:
        """Inverse of ``joint_targets``: actions that command joint targets (N, 7) and gripper
        commands (N,) (> 0 closes)."""
        a = (np.asarray(q_target) - self.home_qpos) / panda.ACTION_SCALE
        return np.concatenate([np.clip(a, -1, 1), np.where(np.asarray(grip) > 0, 1.0, -1.0)[:, None]], 1).astype(np.float32)

    def step(self, actions):
        if not self._ever_reset:
            raise RuntimeError("call reset() before step()")
        xp, n = self.xp, self.num_envs
        a, finite = self._check_action(actions)
        self._nsteps += 1
        # envs whose step is only their reset (NextStep): from the host's clocks, no device read
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            idx = np.flatnonzero(self._needs_reset)
        else:
            idx = np.zeros(0, dtype=np.int64)
        resetting_h = np.zeros(n, dtype=bool)
        resetting_h[idx] = True
        if len(idx):  # rare: once per episode, all envs together
            self._reset_envs(idx)
            ti = xp.index(idx)
            resetting = xp.zeros(n, xp.bool)
            resetting[ti] = True
        else:
            ti, resetting = None, self._no_env
        keep = ~resetting if finite is None else finite & ~resetting
        grip = xp.where(a[:, 7] > 0, panda.FINGER_CLOSED, panda.FINGER_OPEN)
        self.physics.apply(a, self.joint_targets(a), grip, keep)
        # the resetting envs keep their fresh initial states; a blow-up puts that env back at the
        # initial state of its current episode (its episode clock runs on, so every episode still
        # lasts max_episode_steps) and zeroes its last action
        blown = self.physics.step(skip=ti)

        self._elapsed += xp.astype(~resetting, xp.int64)
        self._elapsed_host[~resetting_h] += 1
        truncated_h = (self._elapsed_host >= self.max_episode_steps) & ~resetting_h
        obs, success, progress = self._observe()
        truncated = (self._elapsed >= self.max_episode_steps) & ~resetting
        terminated = xp.zeros(n, xp.bool)
        reward = xp.zeros(n, xp.float)
        info = {"success": success, "progress": progress}
        if blown is not None:  # the CPU backend says so when some env blew up; warp always
            blowup = blown & ~resetting
            info["physics_reset"], info["_physics_reset"] = blowup, xp.copy(blowup)

        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = truncated_h  # no task terminates
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and truncated_h.any():
            done = truncated | terminated
            info["final_obs"] = xp.where(done[:, None], obs, xp.zeros_like(obs))
            info["_final_obs"] = xp.copy(done)
            info["final_info"] = {
                "success": success & done, "_success": xp.copy(done),
                "progress": xp.where(done, progress, xp.zeros_like(progress)), "_progress": xp.copy(done),
            }
            info["_final_info"] = xp.copy(done)
            self._reset_envs(np.flatnonzero(truncated_h))
            obs2, success2, progress2 = self._observe()
            obs = xp.where(done[:, None], obs2, obs)
            info["success"] = success = xp.where(done, success2, success)
            info["progress"] = progress = xp.where(done, progress2, progress)
        # DISABLED: the caller resets with reset(options={"reset_mask": ...})
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------------------ render
    def render(self):
        """Frames of every env in gymnasium's vector convention: a tuple of ``num_envs`` numpy
        frames (height, width, 3) uint8, one per env, or None without render_mode. On the CPU
        backend they are views of the one array that ``render_batch()`` fills (one render call,
        no per-env copies); on the warp backend views of one host copy of the batch (one
        device-to-host transfer per call), because gymnasium's wrappers turn frames into numpy
        arrays. So gymnasium's vector wrappers (``gymnasium.wrappers.vector.RecordVideo``) work.
        For the whole batch as one array, call ``render_batch()``."""
        batch = self.render_batch()
        return None if batch is None else tuple(self.xp.to_numpy(batch))

    def render_batch(self):
        """Frames of every env in one array, (num_envs, height, width, 3) uint8 (numpy on the
        CPU backend, a torch tensor on the env's device for the warp backend, no copy to the
        host), or None without render_mode. This is what train/ reads: one call, no per-env
        copies."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode='rgb_array'; returning None")
            return None
        return self.physics.render()

    def close_extras(self, **kwargs):
        physics = self.__dict__.get("physics")
        if physics is not None:
            physics.close()


class FrankaEnv(gym.Env):
    """Single-env view of a task (for ``gymnasium.make`` and ``check_env``): a vector env of one,
    with autoreset disabled; ``gymnasium.make`` adds the ``TimeLimit``. Takes the vector env's
    kwargs (``hide_robot``, ``randomize_objects``, ``home_noise``, ...) but ``num_envs``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FrankaVectorEnv.metadata["render_fps"]}

    def __init__(self, task: str, render_mode: str | None = None, **kwargs):
        if "num_envs" in kwargs:
            raise TypeError("num_envs is for gymnasium.make_vec; gymnasium.make gives one env")
        if kwargs.get("backend") == "warp":
            raise ValueError("backend='warp' is for gymnasium.make_vec; gymnasium.make gives one env of "
                             "the CPU backend")
        if kwargs.pop("max_episode_steps", None) is not None:
            pass  # truncation is TimeLimit's job here
        self._venv = FrankaVectorEnv(
            task, 1, render_mode=render_mode, autoreset_mode=AutoresetMode.DISABLED,
            max_episode_steps=10**9, num_threads=1, **kwargs,
        )
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, scene=dict(self._venv.metadata["scene"]))
        self.goal_phrase = self._venv.goal_phrase
        self.observation_space = self._venv.single_observation_space
        self.action_space = self._venv.single_action_space

    @property
    def unwrapped_vector(self) -> FrankaVectorEnv:
        return self._venv

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, info = self._venv.reset(seed=seed)
        return obs[0], {k: v[0] for k, v in info.items()}

    def step(self, action):
        a = np.asarray(action)
        if a.shape != (8,):
            raise ValueError(f"action must have shape (8,), got {a.shape}")
        obs, r, term, trunc, info = self._venv.step(a[None])
        return obs[0], float(r[0]), bool(term[0]), False, {
            k: v[0] for k, v in info.items() if not k.startswith("_")
        }

    def render(self):
        """The env's frame, (height, width, 3) uint8, or None without render_mode."""
        frames = self._venv.render_batch()
        return None if frames is None else frames[0]

    def close(self):
        self._venv.close()
