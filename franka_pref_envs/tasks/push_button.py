"""Push Button (after MetaWorld's button-press-topdown).

A box stands on the table with a round red button on its top, in a yellow bezel. The button
slides down along -z on a slide joint with a preloaded spring that pushes it back up; the robot
presses it from above with its closed fingers.

What was changed from MetaWorld: its button travels 0.06 m, but its success threshold
(|dz| <= 0.024 to a goal that lies below the joint's limit) is only met by pushing the button
past that limit. Here the button travels 0.04 m and the task counts as solved once it is pressed
0.03 m down (three quarters of the travel, 1 cm short of the limit), so a firm press solves it
and the threshold can be met inside the joint range. The box's x is random in [-0.1, 0.1]
(MetaWorld's range); its y in [0.60, 0.70], a 0.1 m range like MetaWorld's [0.8, 0.9] but nearer
the base, inside the Panda's comfortable top-down reach.

Progress: reaching the button top (a quarter) and the pressing (the rest), 1 at success.

Camera: beside the robot's base on its right, 20 degrees above the table, looking past the
arm at the box: the gripper is large in the frame from the home pose on, and the button's height
above its bezel (4.5 cm up, 0.5 cm when fully pressed) reads as a side profile. In a 128x128
frame (min / mean over 50 seeded resets, ``python -m franka_pref_envs.bench --camera``): the red
button covers 85 / 108 pixels, the box with its bezel 580 / 731. At success the closed fingers
rest on the button, so they cover part of it: of the button and bezel (56 / 79 pixels) at least
65% (mean 74%) stay visible, a yellow ring with no red cylinder above it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import Camera, State, Task, geoms_of, tolerance, uniform, xp_clip, xp_concat, xp_norm

TRAVEL = 0.04  # m, button slide range (down)
SUCCESS_DEPTH = 0.03  # m, pressed at least this far
BOX_X = (-0.1, 0.1)
BOX_Y = (0.60, 0.70)
BOX_HALF = (0.06, 0.06, 0.05)  # box half sizes; its top is at z = 0.10
BOX_TOP = 2 * BOX_HALF[2]
BUTTON_R = 0.025
BUTTON_PROUD = 0.045  # button top above the box top when released
BUTTON_TOP = BOX_TOP + BUTTON_PROUD
SPRING_K = 150.0  # N/m
SPRING_PRELOAD = 0.015  # m: the spring's rest position lies this far above the top limit
FINGER_BELOW = 0.007  # the closed fingertips reach this far below the gripper centre
PRESS_PAST = 0.01  # the expert aims the fingertips this far below the button's lower limit


@dataclass
class PushButton(Task):
    name: str = "push_button"
    goal_phrase: str = "push the button down"
    camera: Camera = field(default_factory=lambda: Camera((0.421, 0.049, 0.484), (-0.117, 0.588, 0.207), 45.0))
    joints: tuple = ("button_slide",)
    sites: tuple = ("button_top",)
    mocap_bodies: tuple = ("button_box",)

    def assets_xml(self) -> str:
        return (
            '<material name="bbox_mat" rgba="0.22 0.28 0.40 1" specular="0.2"/>'
            '<material name="bezel_mat" rgba="0.95 0.80 0.15 1" specular="0.2"/>'
            '<material name="button_mat" rgba="0.85 0.10 0.10 1" specular="0.4"/>'
        )

    def objects_xml(self) -> str:
        # box: origin at the bottom centre; only the robot touches it and the button
        bx, by, bz = BOX_HALF
        cap_half = (BUTTON_PROUD + 0.01) / 2  # the cap reaches 1 cm into the box
        return f"""
    <body name="button_box" mocap="true" pos="0 {np.mean(BOX_Y)} 0">
      <geom type="box" size="{bx} {by} {bz}" pos="0 0 {bz}" material="bbox_mat" contype="0" conaffinity="2"/>
      <geom type="cylinder" size="{BUTTON_R + 0.012} 0.001" pos="0 0 {BOX_TOP + 0.001}" material="bezel_mat" contype="0" conaffinity="0"/>
      <body name="button" pos="0 0 {BOX_TOP}">
        <inertial pos="0 0 {BUTTON_PROUD / 2}" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <joint name="button_slide" type="slide" axis="0 0 -1" range="0 {TRAVEL}" stiffness="{SPRING_K}"
               springref="{-SPRING_PRELOAD}" damping="1" armature="0.005" solreflimit="0.01 1"/>
        <geom type="cylinder" size="{BUTTON_R} {cap_half:.4f}" pos="0 0 {BUTTON_PROUD - cap_half:.4f}" material="button_mat" contype="0" conaffinity="2"/>
        <site name="button_top" pos="0 0 {BUTTON_PROUD}" size="0.005" group="3"/>
      </body>
    </body>"""

    def sample(self, rng, randomize=True):
        """The box's x and y in BOX_X, BOX_Y (their centres when not ``randomize``)."""
        x = uniform(rng, *BOX_X, randomize)
        y = uniform(rng, *BOX_Y, randomize)
        return {
            "mocap": {"button_box": (x, y, 0.0)},
            "qpos": {"button_slide": 0.0},
            "goal": (x, y, BUTTON_TOP - TRAVEL),  # the button top, fully pressed
        }

    # -- batched evaluation -----------------------------------------------------------------
    def object_obs(self, s: State):
        return xp_concat([s.site_pos[:, 0], s.qpos[:, :1], s.goal])

    def success(self, s: State):
        return s.qpos[:, 0] >= SUCCESS_DEPTH

    def progress(self, s: State):
        top = s.site_pos[:, 0]
        reach = tolerance(xp_norm(s.ee - top) - FINGER_BELOW - 0.005, 0.15)
        pressed = xp_clip(s.qpos[:, 0] / SUCCESS_DEPTH, 0.0, 1.0)
        p = 0.25 * reach * (1.0 - pressed) + pressed
        return xp_clip(p, 0.0, 1.0)

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Closed fingers: line up above the button, then press it down to its limit (aiming a
        little past it, so the arm holds it there against the spring)."""
        top = s.site_pos[:, 0]
        ee = s.ee
        target = top.copy()
        target[:, 2] += FINGER_BELOW + 0.05
        dxy = np.linalg.norm((ee - top)[:, :2], axis=1)
        pressing = dxy < 0.012
        press = top.copy()
        # aim the fingertips 2 cm below the button's top (a gentle, gradual press), down to
        # 1 cm below its lower limit: the arm's position servo then holds it there against the
        # spring
        press[:, 2] = np.maximum(s.goal[:, 2] - PRESS_PAST, top[:, 2] - 0.02) + FINGER_BELOW
        target[pressing] = press[pressing]
        return target, np.ones(len(ee))

    # -- what the camera must show ---------------------------------------------------------
    def view_geoms(self, model):
        import mujoco

        cap = geoms_of(model, ["button"])
        box = geoms_of(model, ["button_box"], exclude=["button"])
        bezel = box[model.geom_type[box] == mujoco.mjtGeom.mjGEOM_CYLINDER]
        return {"object": cap, "goal": box, "evidence": np.concatenate([cap, bezel])}
