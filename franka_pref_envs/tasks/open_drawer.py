"""Open Drawer (after MetaWorld's drawer-open).

A cabinet stands on the table in front of the robot, its drawer facing the robot; the drawer
slides 0.16 m on a slide joint (damping 2, as in MetaWorld) and has a bar handle that sticks out
7 cm, so the closed gripper can hook behind it. The cabinet's x is random in [-0.1, 0.1]
(MetaWorld's range); it stands 0.16 m farther from the robot's base than MetaWorld's y = 0.9
would put it relative to the Sawyer, which keeps the pull inside the Panda's comfortable reach.

Success (MetaWorld): the handle within 0.03 m of its fully-open position, i.e. the drawer pulled
out at least 0.13 m. Progress: reaching the handle (a quarter) and the opening (the rest).

Camera: to the robot's right and on its side of the cabinet, 35 degrees above the table, so the
drawer front, its sides coming out of the cabinet and the gripper (from the home pose, which is
in view with its hand, to the pull) are all seen. In a 128x128 frame (min / mean over 50 seeded
resets, ``python -m franka_pref_envs.bench --camera``): the drawer (front and handle) covers
500 / 634 pixels, the cabinet 1514 / 1815; at success the pulled-out drawer covers 1322 / 1734
pixels, of which the arm at the handle leaves at least 84% (mean 89%) visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import Camera, State, Task, geoms_of, tolerance, uniform, xp_clip, xp_concat, xp_norm

TRAVEL = 0.16  # m, drawer slide range
SUCCESS_DIST = 0.03  # m, handle to fully-open goal
CABINET_Y = 0.74  # y of the cabinet's centre
CABINET_X = (-0.1, 0.1)  # range of the cabinet's x
HANDLE_OUT = 0.07  # handle bar in front of the drawer face
HANDLE_Z = 0.075


@dataclass
class OpenDrawer(Task):
    name: str = "open_drawer"
    goal_phrase: str = "open the drawer"
    camera: Camera = field(default_factory=lambda: Camera((0.586, 0.325, 0.615), (-0.024, 0.677, 0.122), 45.0))
    joints: tuple = ("drawer_slide",)
    sites: tuple = ("drawer_handle",)
    mocap_bodies: tuple = ("cabinet",)
    # near home: above the handle and 3 cm on the pulling side (toward the robot)
    near_home_offset: tuple = (0.0, -0.03, 0.08)

    def assets_xml(self) -> str:
        return (
            '<material name="cabinet_mat" rgba="0.30 0.45 0.65 1" specular="0.2"/>'
            '<material name="drawer_mat" rgba="0.85 0.55 0.20 1" specular="0.2"/>'
            '<material name="handle_mat" rgba="0.15 0.15 0.15 1" specular="0.5"/>'
        )

    def objects_xml(self) -> str:
        # cabinet frame: origin at the bottom centre; the opening faces -y (the robot)
        wall = 'material="cabinet_mat" contype="0" conaffinity="2"'
        dr = 'material="drawer_mat" contype="0" conaffinity="2"'
        face_y = -0.10
        bar_y = face_y - 0.006 - HANDLE_OUT
        post_len = HANDLE_OUT / 2
        return f"""
    <body name="cabinet" mocap="true" pos="0 {CABINET_Y} 0">
      <geom type="box" size="0.13 0.10 0.006" pos="0 0 0.006" {wall}/>
      <geom type="box" size="0.13 0.10 0.006" pos="0 0 0.164" {wall}/>
      <geom type="box" size="0.006 0.10 0.085" pos="-0.124 0 0.085" {wall}/>
      <geom type="box" size="0.006 0.10 0.085" pos="0.124 0 0.085" {wall}/>
      <geom type="box" size="0.13 0.006 0.085" pos="0 0.094 0.085" {wall}/>
      <body name="drawer" pos="0 0 0">
        <inertial pos="0 0 0.06" mass="0.5" diaginertia="0.004 0.004 0.004"/>
        <joint name="drawer_slide" type="slide" axis="0 -1 0" range="0 {TRAVEL}" damping="2" armature="0.01"/>
        <geom type="box" size="0.112 0.09 0.004" pos="0 0 0.018" {dr}/>
        <geom type="box" size="0.004 0.09 0.035" pos="-0.108 0 0.05" {dr}/>
        <geom type="box" size="0.004 0.09 0.035" pos="0.108 0 0.05" {dr}/>
        <geom type="box" size="0.112 0.004 0.035" pos="0 0.086 0.05" {dr}/>
        <geom type="box" size="0.117 0.006 0.075" pos="0 {face_y} 0.085" {dr}/>
        <geom type="box" size="0.007 {post_len:.4f} 0.007" pos="-0.065 {face_y - 0.006 - post_len:.4f} {HANDLE_Z}" material="handle_mat" contype="0" conaffinity="2"/>
        <geom type="box" size="0.007 {post_len:.4f} 0.007" pos="0.065 {face_y - 0.006 - post_len:.4f} {HANDLE_Z}" material="handle_mat" contype="0" conaffinity="2"/>
        <geom type="capsule" fromto="-0.072 {bar_y} {HANDLE_Z} 0.072 {bar_y} {HANDLE_Z}" size="0.01" material="handle_mat" contype="0" conaffinity="2"/>
        <site name="drawer_handle" pos="0 {bar_y} {HANDLE_Z}" size="0.005" group="3"/>
      </body>
    </body>"""

    def sample(self, rng, randomize=True):
        """The cabinet's x in CABINET_X (its centre, 0, when not ``randomize``)."""
        x = uniform(rng, *CABINET_X, randomize)
        handle_closed_y = CABINET_Y - 0.10 - 0.006 - HANDLE_OUT
        return {
            "mocap": {"cabinet": (x, CABINET_Y, 0.0)},
            "qpos": {"drawer_slide": 0.0},
            "goal": (x, handle_closed_y - TRAVEL, HANDLE_Z),
        }

    # -- batched evaluation -----------------------------------------------------------------
    def object_obs(self, s: State):
        return xp_concat([s.site_pos[:, 0], s.qpos[:, :1]])

    def success(self, s: State):
        return xp_norm(s.site_pos[:, 0] - s.goal) <= SUCCESS_DIST

    def progress(self, s: State):
        handle = s.site_pos[:, 0]
        reach = tolerance(xp_norm(s.ee - handle) - 0.02, 0.15)
        opened = xp_clip(s.qpos[:, 0] / (TRAVEL - SUCCESS_DIST), 0.0, 1.0)
        p = 0.25 * reach * (1.0 - opened) + opened
        return xp_clip(p, 0.0, 1.0)

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Hook the closed fingers between the handle bar and the drawer face, then pull."""
        handle = s.site_pos[:, 0]
        hook = handle.copy()
        hook[:, 1] += 0.035  # between the bar and the face
        hook[:, 2] -= 0.005
        above = hook.copy()
        above[:, 2] += 0.10
        ee = s.ee
        dxy = np.linalg.norm((ee - hook)[:, :2], axis=1)
        dz = ee[:, 2] - hook[:, 2]
        target = above.copy()
        lowering = dxy < 0.02
        target[lowering] = hook[lowering]
        hooked = lowering & (dz < 0.025)
        pull = hook.copy()
        pull[:, 1] -= 0.10
        target[hooked] = pull[hooked]
        # once the drawer is fully out, hold still (pulling on at the joint limit would only
        # make the hook slip over the bar)
        done = s.qpos[:, 0] > TRAVEL - 0.01
        target[done] = ee[done]
        return target, np.ones(len(ee))

    # -- what the camera must show ---------------------------------------------------------
    def view_geoms(self, model):
        return {
            "object": geoms_of(model, ["drawer"]),
            "goal": geoms_of(model, ["cabinet"], exclude=["drawer"]),
            "evidence": geoms_of(model, ["drawer"]),
        }
