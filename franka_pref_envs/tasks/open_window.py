"""Open Window (after MetaWorld's window-open).

A window stands upright on the table, its pane facing the robot: an outer frame, a fixed glass
pane on the rear track over the right half of the opening, and a sash on the front track that
covers the left half when shut. The sash slides 0.2 m along +x (MetaWorld's travel and damping 2)
on a slide joint, until it sits in front of the fixed pane and the left half of the frame is
open. Its handle is a horizontal peg that sticks 10 cm out of the sash towards the robot: the
open fingers (spread along x) straddle it and the finger on its -x side pushes it. MetaWorld's
handle is a thin capsule close to the pane, which suits the Sawyer's gripper; the Panda's hand
is 20 cm wide, so the peg is long enough that the hand and the wrist clear the sash and the
frame while they push.

Reset: the window's x is random in [-0.1, 0.1] (MetaWorld's range); its y in [0.58, 0.78], a 0.2
m range like MetaWorld's [0.7, 0.9] but moved towards the base so the handle, which reaches
x = +0.2 when open, stays within the Panda's comfortable top-down reach.

Success: MetaWorld's tolerance, the handle within 0.05 m (in x) of its fully-open position, i.e.
the sash slid at least 0.15 m of its 0.2 m (three quarters; MetaWorld measures from a goal whose
offsets make it demand nearly the full travel, which here would leave no margin short of the
joint limit). Progress: reaching the handle (a quarter) and the sliding (the rest), 1 at success.

Camera: from behind the window, to the right and 45 degrees above the table, looking back at
the robot. From the robot's side the arm, which works in front of the sash, would hide the part
of the frame that opens; from behind, the sash and the opening are always in full view and the
arm is seen above the frame, through the glass and through the opening (the gripper, hand
included, is in view from the home pose on). In a 128x128 frame (min / mean over 50 seeded
resets, ``python -m franka_pref_envs.bench --camera``): the sash covers 516 / 552 pixels, the
frame with the fixed pane 1254 / 1485; at success the arm hides none of the sash.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import Camera, State, Task, geoms_of, tolerance, uniform, xp_clip, xp_concat, xp_norm

TRAVEL = 0.20  # m, sash slide range (along +x)
SUCCESS_DIST = 0.05  # m, handle x to its fully-open x
WINDOW_X = (-0.1, 0.1)  # range of the window's x
WINDOW_Y = (0.58, 0.78)  # range of the window's y (its pane plane)
HALF_W = 0.20  # half the width of the opening (the sash is half of it wide)
SILL_Z = 0.03  # top of the bottom rail
HEAD_Z = 0.23  # bottom of the top rail
FRAME_DEPTH = 0.022  # half the frame's depth along y
SASH_FRONT = -0.016  # y of the sash's front face, in the window's frame
HANDLE_LEN = 0.10  # peg length out of the sash
HANDLE_R = 0.01
HANDLE_Z = 0.12
GRIP_Y = SASH_FRONT - 0.065  # where along the peg the fingers go (the handle site)
REACH_SLACK = 0.04  # m, gripper-to-handle distance that counts as reached


@dataclass
class OpenWindow(Task):
    name: str = "open_window"
    goal_phrase: str = "slide the window open as much as possible"
    camera: Camera = field(default_factory=lambda: Camera((0.217, 1.254, 0.824), (-0.006, 0.641, 0.172), 45.0))
    joints: tuple = ("window_slide",)
    sites: tuple = ("window_handle",)
    mocap_bodies: tuple = ("window",)

    def assets_xml(self) -> str:
        return (
            '<material name="wframe_mat" rgba="0.92 0.92 0.88 1" specular="0.2"/>'
            '<material name="sash_mat" rgba="0.90 0.35 0.10 1" specular="0.2"/>'
            '<material name="sash_glass_mat" rgba="0.20 0.55 0.85 0.75" specular="0.4"/>'
            '<material name="fixed_glass_mat" rgba="0.70 0.85 0.95 0.30" specular="0.4"/>'
            '<material name="whandle_mat" rgba="0.10 0.10 0.10 1" specular="0.5"/>'
        )

    def objects_xml(self) -> str:
        # window frame: origin at the bottom centre, the pane plane at y = 0, the front (with
        # the sash and its handle) towards the robot (-y). Only the robot touches it.
        fr = 'material="wframe_mat" contype="0" conaffinity="2"'
        sa = 'material="sash_mat" contype="0" conaffinity="2"'
        post = 0.015
        top = HEAD_Z + 0.02
        mid_z = (SILL_Z + HEAD_Z) / 2
        half_h = (HEAD_Z - SILL_Z) / 2
        d = FRAME_DEPTH
        # sash: a half-width panel of four bars and glass, shut over x in [-HALF_W, 0]
        sw = HALF_W / 2
        bar = 0.012
        sy = SASH_FRONT + 0.006  # sash centre plane (1.2 cm thick)
        fy = 0.010  # fixed pane plane (rear track)
        peg_y0, peg_y1 = SASH_FRONT, SASH_FRONT - HANDLE_LEN
        return f"""
    <body name="window" mocap="true" pos="0 {np.mean(WINDOW_Y)} 0">
      <geom type="box" size="{HALF_W + 2 * post} {d} {SILL_Z / 2}" pos="0 0 {SILL_Z / 2}" {fr}/>
      <geom type="box" size="{HALF_W + 2 * post} {d} 0.01" pos="0 0 {top - 0.01}" {fr}/>
      <geom type="box" size="{post} {d} {half_h}" pos="{-HALF_W - post} 0 {mid_z}" {fr}/>
      <geom type="box" size="{post} {d} {half_h}" pos="{HALF_W + post} 0 {mid_z}" {fr}/>
      <geom type="box" size="0.006 0.006 {half_h}" pos="{HALF_W - 0.006} {fy} {mid_z}" {fr}/>
      <geom type="box" size="{sw - 0.006} 0.002 {half_h}" pos="{sw} {fy} {mid_z}" material="fixed_glass_mat" contype="0" conaffinity="0"/>
      <body name="sash" pos="{-sw} {sy} 0">
        <inertial pos="0 0 {mid_z}" mass="0.5" diaginertia="0.004 0.004 0.004"/>
        <joint name="window_slide" type="slide" axis="1 0 0" range="0 {TRAVEL}" damping="2" armature="0.01"/>
        <geom type="box" size="{bar} 0.006 {half_h}" pos="{-sw + bar} 0 {mid_z}" {sa}/>
        <geom type="box" size="{bar} 0.006 {half_h}" pos="{sw - bar} 0 {mid_z}" {sa}/>
        <geom type="box" size="{sw} 0.006 {bar}" pos="0 0 {SILL_Z + bar}" {sa}/>
        <geom type="box" size="{sw} 0.006 {bar}" pos="0 0 {HEAD_Z - bar}" {sa}/>
        <geom type="box" size="{sw - 2 * bar} 0.003 {half_h - 2 * bar}" pos="0 0 {mid_z}" material="sash_glass_mat" contype="0" conaffinity="0"/>
        <geom type="capsule" fromto="0 {peg_y0 - sy} {HANDLE_Z} 0 {peg_y1 - sy} {HANDLE_Z}" size="{HANDLE_R}" material="whandle_mat" contype="0" conaffinity="2"/>
        <site name="window_handle" pos="0 {GRIP_Y - sy} {HANDLE_Z}" size="0.005" group="3"/>
      </body>
    </body>"""

    def sample(self, rng, randomize=True):
        """The window's x and y in WINDOW_X, WINDOW_Y (their centres when not ``randomize``)."""
        x = uniform(rng, *WINDOW_X, randomize)
        y = uniform(rng, *WINDOW_Y, randomize)
        return {
            "mocap": {"window": (x, y, 0.0)},
            "qpos": {"window_slide": 0.0},
            "goal": (x - HALF_W / 2 + TRAVEL, y + GRIP_Y, HANDLE_Z),
        }

    # -- batched evaluation -----------------------------------------------------------------
    def object_obs(self, s: State):
        return xp_concat([s.site_pos[:, 0], s.qpos[:, :1], s.goal])

    def success(self, s: State):
        return (s.goal[:, 0] - s.site_pos[:, 0, 0]) <= SUCCESS_DIST

    def progress(self, s: State):
        handle = s.site_pos[:, 0]
        # the open fingers straddle the peg and push it with a finger 2-4 cm from their centre
        reach = tolerance(xp_norm(s.ee - handle) - REACH_SLACK, 0.15)
        opened = xp_clip(s.qpos[:, 0] / (TRAVEL - SUCCESS_DIST), 0.0, 1.0)
        p = 0.25 * reach * (1.0 - opened) + opened
        return xp_clip(p, 0.0, 1.0)

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Open fingers: come down over the peg so they straddle it, then sweep +x (the finger
        on the peg's -x side pushes it) until the sash is fully open."""
        handle = s.site_pos[:, 0]
        ee = s.ee
        above = handle.copy()
        above[:, 2] += 0.08
        target = above
        # the fingers clear the peg by 2.3 cm in x; along y the peg is long, so y may lag more
        lowering = (np.abs(ee[:, 0] - handle[:, 0]) < 0.012) & (np.abs(ee[:, 1] - handle[:, 1]) < 0.03)
        target[lowering] = handle[lowering]
        # engaged: at peg height, on the peg, and not past its -x side
        dx = ee[:, 0] - handle[:, 0]
        engaged = (np.abs(ee[:, 2] - handle[:, 2]) < 0.015) & (np.abs(ee[:, 1] - handle[:, 1]) < 0.03) & (dx > -0.012) & (dx < 0.08)
        push = handle.copy()
        # the finger's inner face is 3.3 cm from the gripper centre, the peg's radius 1 cm: the
        # gripper centre sits 2.3 cm ahead of the peg while it pushes; lead by a few cm more
        push[:, 0] = np.minimum(handle[:, 0] + 0.023 + 0.05, s.goal[:, 0] + 0.023 + 0.01)
        target[engaged] = push[engaged]
        done = s.qpos[:, 0] > TRAVEL - 0.005
        target[done] = ee[done]
        return target, -np.ones(len(ee))

    # -- what the camera must show ---------------------------------------------------------
    def view_geoms(self, model):
        return {
            "object": geoms_of(model, ["sash"]),
            "goal": geoms_of(model, ["window"], exclude=["sash"]),
            "evidence": geoms_of(model, ["sash"]),
        }
