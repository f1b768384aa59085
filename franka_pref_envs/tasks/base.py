"""What every task defines, and the scene they share (table, lights, the Panda).

A task is data plus a few *batched* functions. Batched means the functions see arrays with a
leading env axis, e.g. ``site_pos`` of shape ``(num_envs, n_sites, 3)``, and return one value per
env. The CPU backend gathers those arrays from its MjData objects; a GPU backend can pass torch
tensors of its worlds. The functions only use operators and the helpers below (``xp_*``) that work
for numpy arrays and torch tensors alike, so the task logic exists once.

World frame (MetaWorld's convention): the table top is the plane z = 0, the robot's base is at
the origin and faces +y, x points to the robot's right.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import panda


# ----------------------------------------------------------------------------- array helpers
def xp_norm(x, axis=-1):
    """Euclidean norm along an axis (numpy or torch)."""
    if isinstance(x, np.ndarray):
        return np.sqrt((x * x).sum(axis=axis))
    return (x * x).sum(dim=axis).sqrt()


def xp_clip(x, lo, hi):
    if isinstance(x, np.ndarray):
        return np.clip(x, lo, hi)
    return x.clamp(lo, hi)


def xp_minimum(a, b):
    if isinstance(a, np.ndarray):
        return np.minimum(a, b)
    import torch

    return torch.minimum(a, b if not isinstance(b, (int, float)) else torch.full_like(a, b))


def xp_concat(parts, axis=-1):
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(parts, axis=axis)
    import torch

    return torch.cat(parts, dim=axis)


def uniform(rng, lo: float, hi: float, randomize: bool = True) -> float:
    """One draw from U(lo, hi), or, with ``randomize=False``, the range's centre without touching
    ``rng`` (a task's nominal placement; see ``Task.sample``)."""
    return float(rng.uniform(lo, hi)) if randomize else 0.5 * (lo + hi)


def tolerance(dist, margin):
    """1 at dist <= 0, falling smoothly to ~0.1 at ``margin`` with a long tail (a reward-shaping
    kernel in the spirit of MetaWorld's ``tolerance`` with a long-tail sigmoid)."""
    d = xp_clip(dist, 0.0, None) / margin
    return 1.0 / (1.0 + 9.0 * d * d)


def hamacher(a, b):
    """Hamacher product of two scores in [0, 1] (a soft AND, as MetaWorld combines its terms)."""
    den = a + b - a * b
    safe = den + (den == 0) * 1.0
    return (a * b) / safe


# ----------------------------------------------------------------------------- task definition
FAR_AWAY = 100.0  # m: a gripper this far from the object has no reach term left in any progress


@dataclass
class State:
    """Batched state a task's functions read. ``site_pos``: (N, n_sites, 3) in the order of
    ``Task.sites``; ``qpos``/``qvel``: (N, n_task_joints) in the order of ``Task.joints``;
    ``ee``: (N, 3) gripper centre; ``grip``: (N,) finger opening (m, per finger);
    ``goal``: (N, 3) per-env goal (a task-defined point); ``free_qvel``: (N, n_free, 6) linear
    and angular velocity of the task's free joints in the order of ``Task.free_joints``."""

    site_pos: object
    qpos: object
    qvel: object
    ee: object
    grip: object
    goal: object
    free_qvel: object = None


@dataclass
class Camera:
    """A fixed camera: position and the point it looks at (world frame), vertical field of view
    (degrees). The image's horizontal axis stays level (no roll)."""

    pos: tuple
    lookat: tuple
    fovy: float = 45.0

    def axes(self):
        """World-frame unit vectors (right, up, forward) of the camera."""
        p = np.asarray(self.pos, dtype=float)
        fwd = np.asarray(self.lookat, dtype=float) - p
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        return right, np.cross(right, fwd), fwd

    def xml(self, name="task_cam") -> str:
        right, up, _ = self.axes()
        xy = " ".join(f"{v:.5f}" for v in np.concatenate([right, up]))
        return (
            f'<camera name="{name}" mode="fixed" pos="{" ".join(f"{v:.4f}" for v in self.pos)}" '
            f'xyaxes="{xy}" fovy="{self.fovy}"/>'
        )

    def project(self, points, width: int = 128, height: int = 128):
        """Pinhole projection of world points (..., 3) into a ``width x height`` image of this
        camera, as MuJoCo draws it (square pixels, ``fovy`` spans the image height). Returns
        ``(col, row, depth)``: pixel coordinates from the top-left corner of the image (the
        centre of pixel (r, c) is at (c + 0.5, r + 0.5)) and the distance along the view axis
        (> 0 in front of the camera)."""
        right, up, fwd = self.axes()
        rel = np.asarray(points, dtype=float) - np.asarray(self.pos, dtype=float)
        depth = rel @ fwd
        f = 0.5 * height / np.tan(np.deg2rad(self.fovy) / 2)
        return width / 2 + f * (rel @ right) / depth, height / 2 - f * (rel @ up) / depth, depth

    def margin(self, points, width: int = 128, height: int = 128):
        """Pixels between each point's projection and the nearest image border (negative
        outside the image or behind the camera)."""
        col, row, depth = self.project(points, width, height)
        m = np.minimum(np.minimum(col, width - col), np.minimum(row, height - row))
        return np.where(depth > 0, m, -np.inf)


def geoms_of(model, bodies=(), exclude=(), prefixes=()) -> np.ndarray:
    """Ids of the drawn geoms (groups 0-2) that belong to the named bodies or their descendants,
    leaving out the subtrees of the bodies in ``exclude``, plus the geoms whose names start with
    one of ``prefixes``. (Used to say which pixels show a task's object, goal and evidence.)"""
    import mujoco

    def bid(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise ValueError(f"no body {name!r} in the model")
        return i

    want, skip = {bid(b) for b in bodies}, {bid(b) for b in exclude}
    out = []
    for g in range(model.ngeom):
        if model.geom_group[g] > 2:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if prefixes and name.startswith(tuple(prefixes)):
            out.append(g)
            continue
        b = int(model.geom_bodyid[g])
        while b != 0 and b not in want and b not in skip:
            b = int(model.body_parentid[b])
        if b in want:
            out.append(g)
    return np.array(out, dtype=int)


@dataclass
class Task:
    """Base class. Subclasses fill in the class attributes and the methods below."""

    name: str = ""
    goal_phrase: str = ""
    camera: Camera = field(default_factory=lambda: Camera((0.9, 0.2, 0.6), (0.0, 0.6, 0.05)))
    # names of the task's MJCF joints whose qpos/qvel enter the State (hinge/slide only)
    joints: tuple = ()
    # names of sites whose world positions enter the State
    sites: tuple = ()
    # mocap bodies the reset places (their names); reset() returns their positions
    mocap_bodies: tuple = ()
    # free joints the reset places (their names); reset() returns 7-vectors (pos + quat)
    free_joints: tuple = ()
    # episode length in control steps (the same for every task, see tasks/__init__.py)
    max_episode_steps: int = 125
    # home_pose="near": where the gripper centre starts, relative to site 0 at the nominal pose (m);
    # on the object's approach side, so that the seed phase's random actions reach it
    near_home_offset: tuple = (0.0, 0.0, 0.08)

    # -- scene ------------------------------------------------------------------------------
    def objects_xml(self) -> str:
        """Worldbody MJCF of the task's objects (without the table)."""
        raise NotImplementedError

    def assets_xml(self) -> str:
        return ""

    def table_xml(self) -> str:
        """The table top: a box whose upper face is z = 0. Tasks with a hole override this."""
        return (
            '<geom name="table" type="box" pos="0 0.35 -0.025" size="0.7 0.65 0.025" '
            'material="table_mat" contype="1" conaffinity="3"/>'
        )

    # -- reset ------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, randomize: bool = True) -> dict:
        """Initial configuration of one env's objects: {"mocap": {body: xyz}, "free": {joint:
        7-vector}, "qpos": {joint: value}, "goal": xyz}.

        ``randomize=True`` (the default): a random draw from the task's reset distribution.
        ``randomize=False`` (the env's ``randomize_objects=False``): the task's one nominal
        placement, the centre of each of its sampling ranges (free bodies at the identity
        orientation), the same for every env and every reset; ``rng`` is not used, and the
        task's placement rules (minimum distances) hold for it. With ``randomize=True`` the
        draws are exactly those of the task's sampler before the option existed, so seeded
        resets are unchanged."""
        raise NotImplementedError

    # -- evaluation (batched) ---------------------------------------------------------------
    def object_obs(self, s: State):
        """(N, k) object features for the observation."""
        raise NotImplementedError

    def success(self, s: State):
        raise NotImplementedError

    def progress(self, s: State):
        """Privileged score in [0, 1]: reaching and task completion; 1 when solved."""
        raise NotImplementedError

    # -- what a camera shows, in numbers (the oracle's "visible" rule) ------------------------
    def task_progress(self, s: State):
        """The object's part of the progress: ``progress`` with the gripper moved out of reach
        (every task's reach term is a kernel of the gripper's distance, ~0 at ``FAR_AWAY``), i.e.
        what the object's state alone scores. 0 while nothing has moved in the Open tasks and
        Push Button; Soccer and Sweep Into score the object's distance to its goal."""
        return self.progress(replace(s, ee=s.ee * 0.0 + FAR_AWAY))

    def gripper_distance(self, s: State):
        """(N,) metres from the gripper centre to the task's object (its first site,
        ``sites[0]``: the handle, the button top, the ball, the cube)."""
        return xp_norm(s.ee - s.site_pos[:, 0])

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Per env: desired gripper-centre position (N, 3) and gripper command (N,) in {-1, 1}
        (1 closes) for a scripted expert; the env's IK turns them into joint targets."""
        raise NotImplementedError

    # -- what the camera must show ----------------------------------------------------------
    def view_geoms(self, model) -> dict:
        """Geom ids (arrays) of what the camera must show: ``object`` (the thing the robot
        moves), ``goal`` (where it goes, or what it moves relative to) and ``evidence`` (what shows
        success, which the arm must not hide once the task is solved). See ``geoms_of``."""
        raise NotImplementedError


# gripper_marker: a small green ball drawn at the gripper's centre (grip_site), visual only: no
# collisions (contype/conaffinity 0) and no mass (its body's inertia comes from its other geoms)
MARKER_RADIUS = 0.012   # m: about 5 px across in a 128 px frame at the objects
MARKER_XML = (f'<geom name="grip_marker" type="sphere" size="{MARKER_RADIUS}" pos="0 0 0" rgba="0.1 0.85 0.2 1" '
              'contype="0" conaffinity="0" mass="0" group="0"/>')


def scene_xml(task: Task, timestep: float, offscreen: tuple[int, int], offsamples: int = 0,
              gripper_marker: bool = False) -> str:
    """Full MJCF of one env: table, lights, the Panda and the task's objects.

    Rendering settings are chosen for speed on software OpenGL: no shadows, coarse tessellation
    of round primitives, and ``offsamples`` multisampling (anti-aliasing) of the offscreen buffer.
    ``gripper_marker`` adds ``MARKER_XML`` at the gripper's centre (what a robot-free camera shows
    of the gripper)."""
    robot_assets, robot_body, robot_ctrl = panda.panda_parts()
    if gripper_marker:
        if robot_body.count(panda.GRIP_SITE_XML) != 1:
            raise RuntimeError("the Panda body XML has no single grip_site to put the gripper marker at")
        robot_body = robot_body.replace(panda.GRIP_SITE_XML, panda.GRIP_SITE_XML + MARKER_XML)
    return f"""<mujoco model="franka_{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="2">
    <flag warmstart="enable"/>
  </option>
  <visual>
    <global offwidth="{offscreen[0]}" offheight="{offscreen[1]}"/>
    <quality shadowsize="0" offsamples="{offsamples}" numslices="12" numstacks="6" numquads="1"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    {robot_assets}
    <material name="table_mat" rgba="0.55 0.42 0.30 1" specular="0.1"/>
    {task.assets_xml()}
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.2 1.6" dir="-0.1 0.35 -1" directional="true" diffuse="0.55 0.55 0.55" castshadow="false"/>
    <!-- a plain room (floor and four walls) so frames have a neutral background, not black -->
    <geom name="floor" type="box" pos="0 0.4 -0.76" size="3 3 0.01" rgba="0.42 0.42 0.45 1" contype="0" conaffinity="0"/>
    <geom name="wall_back" type="box" pos="0 2.4 0.6" size="3 0.01 1.4" rgba="0.78 0.80 0.83 1" contype="0" conaffinity="0"/>
    <geom name="wall_front" type="box" pos="0 -1.6 0.6" size="3 0.01 1.4" rgba="0.78 0.80 0.83 1" contype="0" conaffinity="0"/>
    <geom name="wall_left" type="box" pos="-2.4 0.4 0.6" size="0.01 3 1.4" rgba="0.72 0.74 0.78 1" contype="0" conaffinity="0"/>
    <geom name="wall_right" type="box" pos="2.4 0.4 0.6" size="0.01 3 1.4" rgba="0.72 0.74 0.78 1" contype="0" conaffinity="0"/>
    {task.table_xml()}
    {task.camera.xml()}
    {robot_body}
    {task.objects_xml()}
  </worldbody>
  {robot_ctrl}
</mujoco>"""
