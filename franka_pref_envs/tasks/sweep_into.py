"""Sweep Into (after MetaWorld's sweep-into).

A small cube lies on the table; the table top has a square hole farther from the robot, with a
shallow pocket (a bin) under it that catches the cube. The robot sweeps the cube across the
table into the hole.

What is kept from MetaWorld: the cube (half-size 0.02 m, mass 0.01 kg, on a free joint), a cube
x range of [-0.1, 0.1] and a y range 0.1 m wide, at least 0.15 m between the cube and the hole,
and the success test (cube within 0.05 m of the hole centre, in the table plane). What is
adapted, and why:

* MetaWorld's table top is raised to z = 0.05 and its hole is 0.16 m square. Our table top is the
  plane z = 0 (the shared scene), so the top is rebuilt here from four boxes framing the hole.
* The hole is 0.10 m square (``HOLE_HALF``) and the pocket under it has the same opening, so a
  cube lying in it has its centre at most 0.03 m from the hole centre along each axis, i.e. at
  most 0.042 m away: a cube resting in the hole always counts as a success (0.05 m), and a cube
  merely touching the rim does not. The pocket is 0.05 m deep: the cube (0.04 m) sinks below the
  table top, which a camera shows plainly.
* Everything is moved 0.16 m toward the robot (as in Open Drawer): hole centre at y = 0.68, cube
  y in [0.42, 0.52], so the hole is always 0.16-0.26 m away and the whole sweep stays inside the
  Panda's comfortable reach. The hole is fixed (as in MetaWorld); the cube's x and y are random.

Progress: reaching the cube (a quarter) and the cube's approach to the hole (the rest).

Camera: from behind the hole and to the right, 45 degrees above the table, looking back at the
robot: the cube is always between the camera and the paddle that sweeps it, the inside of the
pocket is in view, and the gripper is in view from the home pose on. In a 128x128 frame (min /
mean over 50 seeded resets, ``python -m franka_pref_envs.bench --camera``): the cube covers 63 /
71 pixels, the hole with its rim 498; at success the cube covers 61 / 82 pixels, of which the
arm leaves at least 98% visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import Camera, State, Task, geoms_of, tolerance, uniform, xp_clip, xp_concat, xp_norm

CUBE_HALF = 0.02  # m, cube half-size (MetaWorld)
CUBE_MASS = 0.01  # kg (MetaWorld)
HOLE_X, HOLE_Y = 0.0, 0.68  # hole centre on the table
HOLE_HALF = 0.05  # m, half the side of the square hole (see the module docstring)
POCKET_DEPTH = 0.05  # m, the bin under the hole; its floor is at z = -POCKET_DEPTH
CUBE_X = (-0.1, 0.1)
CUBE_Y = (0.42, 0.52)
MIN_DIST = 0.15  # m, cube to hole centre at reset (always met by the ranges above)
SUCCESS_DIST = 0.05  # m, cube to hole centre in the xy plane (MetaWorld)
# table extent (the shared scene's table: x in [-0.7, 0.7], y in [-0.3, 1.0], 0.05 m thick)
TABLE_X, TABLE_Y0, TABLE_Y1, TABLE_T = 0.7, -0.3, 1.0, 0.05

# scripted expert: the closed fingers form a paddle ~0.055 m wide (x) and ~0.028 m thick (y)
PUSH_Z = 0.016  # gripper-centre height while sweeping (fingertips ~8 mm above the table)
HOVER_Z = 0.09  # height for moving over the cube (fingertips clear its top)
CONTACT = CUBE_HALF + 0.011  # gripper centre behind the cube centre when the paddle touches it
BEHIND = CONTACT + 0.015  # where the paddle comes down, clear of the cube
PUSH_LEAD = 0.04  # m the sweep target leads the contact point (sets the sweep speed)


@dataclass
class SweepInto(Task):
    name: str = "sweep_into"
    goal_phrase: str = "sweep the cube into the hole in the table"
    camera: Camera = field(default_factory=lambda: Camera((0.162, 1.075, 0.726), (-0.132, 0.567, 0.139), 45.0))
    sites: tuple = ("cube_center",)
    free_joints: tuple = ("cube_free",)
    # near home: above the cube and 5 cm on the side away from the hole
    near_home_offset: tuple = (0.0, -0.05, 0.08)

    def assets_xml(self) -> str:
        return (
            '<material name="cube_mat" rgba="0.15 0.55 1.0 1" specular="0.3"/>'
            '<material name="hole_mat" rgba="0.06 0.06 0.07 1" specular="0.0"/>'
            '<material name="rim_mat" rgba="0.95 0.85 0.15 1" specular="0.1"/>'
        )

    def table_xml(self) -> str:
        """The table top framing a square hole, and the pocket under the hole."""
        h, t = HOLE_HALF, TABLE_T
        col = 'contype="1" conaffinity="3"'
        y_lo, y_hi = HOLE_Y - h, HOLE_Y + h
        parts = []

        def box(name, x0, x1, y0, y1, z0, z1, mat, extra=col):
            c = ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2)
            s = ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2)
            parts.append(
                f'<geom name="{name}" type="box" pos="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}" '
                f'size="{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}" material="{mat}" {extra}/>'
            )

        # four boxes around the hole (the name "table" is kept for the part nearest the robot)
        box("table", -TABLE_X, TABLE_X, TABLE_Y0, y_lo, -t, 0.0, "table_mat")
        box("table_back", -TABLE_X, TABLE_X, y_hi, TABLE_Y1, -t, 0.0, "table_mat")
        box("table_left", -TABLE_X, HOLE_X - h, y_lo, y_hi, -t, 0.0, "table_mat")
        box("table_right", HOLE_X + h, TABLE_X, y_lo, y_hi, -t, 0.0, "table_mat")
        # the pocket: its walls are the faces of the boxes above; a floor closes it
        box("pocket_floor", HOLE_X - h - 0.01, HOLE_X + h + 0.01, y_lo - 0.01, y_hi + 0.01,
            -POCKET_DEPTH - 0.01, -POCKET_DEPTH, "hole_mat")
        # visual only: a dark lining inside the pocket and a yellow rim on the table around it
        vis = 'contype="0" conaffinity="0"'
        e = 0.002
        box("pocket_lining_f", HOLE_X - h, HOLE_X + h, y_lo, y_lo + e, -POCKET_DEPTH, -e, "hole_mat", vis)
        box("pocket_lining_b", HOLE_X - h, HOLE_X + h, y_hi - e, y_hi, -POCKET_DEPTH, -e, "hole_mat", vis)
        box("pocket_lining_l", HOLE_X - h, HOLE_X - h + e, y_lo, y_hi, -POCKET_DEPTH, -e, "hole_mat", vis)
        box("pocket_lining_r", HOLE_X + h - e, HOLE_X + h, y_lo, y_hi, -POCKET_DEPTH, -e, "hole_mat", vis)
        r = 0.012
        box("rim_f", HOLE_X - h - r, HOLE_X + h + r, y_lo - r, y_lo, 0.0, 0.001, "rim_mat", vis)
        box("rim_b", HOLE_X - h - r, HOLE_X + h + r, y_hi, y_hi + r, 0.0, 0.001, "rim_mat", vis)
        box("rim_l", HOLE_X - h - r, HOLE_X - h, y_lo, y_hi, 0.0, 0.001, "rim_mat", vis)
        box("rim_r", HOLE_X + h, HOLE_X + h + r, y_lo, y_hi, 0.0, 0.001, "rim_mat", vis)
        return "\n    ".join(parts)

    def objects_xml(self) -> str:
        c = CUBE_HALF
        return f"""
    <body name="cube" pos="0 {CUBE_Y[0]} {c}">
      <freejoint name="cube_free"/>
      <geom type="box" size="{c} {c} {c}" mass="{CUBE_MASS}" material="cube_mat" friction="1 0.005 0.0001" contype="1" conaffinity="3"/>
      <site name="cube_center" pos="0 0 0" size="0.005" group="3"/>
    </body>"""

    def sample(self, rng, randomize=True):
        """The cube's x and y in CUBE_X, CUBE_Y, at least MIN_DIST from the (fixed) hole. Not
        ``randomize``: the ranges' centre, (0, 0.47), 0.21 m from the hole."""
        hole = np.array([HOLE_X, HOLE_Y])
        while True:  # the ranges already keep MIN_DIST; the loop guards against edits
            xy = np.array([uniform(rng, *CUBE_X, randomize), uniform(rng, *CUBE_Y, randomize)])
            if np.linalg.norm(xy - hole) >= MIN_DIST:
                break
            if not randomize:
                raise RuntimeError("sweep_into: the nominal cube is closer to the hole than MIN_DIST")
        # resting on the table, faces aligned with the table edges
        return {
            "free": {"cube_free": (xy[0], xy[1], CUBE_HALF, 1.0, 0.0, 0.0, 0.0)},
            "goal": (HOLE_X, HOLE_Y, 0.0),
        }

    # -- batched evaluation -----------------------------------------------------------------
    def object_obs(self, s: State):
        parts = [s.site_pos[:, 0], s.goal]
        vel = getattr(s, "free_qvel", None)  # (N, n_free, 6) where the State provides it
        if vel is not None:
            parts.append(vel[:, 0, :3])
        return xp_concat(parts)

    def _hole_dist(self, s: State):
        return xp_norm(s.site_pos[:, 0, :2] - s.goal[:, :2])

    def success(self, s: State):
        return self._hole_dist(s) <= SUCCESS_DIST

    def progress(self, s: State):
        cube = s.site_pos[:, 0]
        reach = tolerance(xp_norm(s.ee - cube) - (BEHIND + 0.01), 0.15)
        placed = tolerance(self._hole_dist(s) - SUCCESS_DIST, 0.10)
        p = 0.25 * reach * (1.0 - placed) + placed
        return xp_clip(p, 0.0, 1.0)

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Come down behind the cube (from above, so it is not knocked), then sweep it toward
        the hole with the closed fingers as a paddle, keeping the paddle centred on the cube."""
        cube = s.site_pos[:, 0]
        ee = s.ee
        n = len(ee)
        d = s.goal[:, :2] - cube[:, :2]
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-9
        # approach: a point behind the cube (on the robot's side); the target height falls as
        # the gripper closes in, so it comes down from above, never onto the cube
        behind = cube.copy()
        behind[:, 1] -= BEHIND
        err = np.linalg.norm((ee - behind)[:, :2], axis=1)
        target = behind.copy()
        target[:, 2] = PUSH_Z + np.minimum(HOVER_Z - PUSH_Z, 2.0 * err)
        # sweeping: the paddle low, behind the cube's back face and centred on it; the target
        # leads the contact point along the cube-to-hole direction
        gap = cube[:, 1] - ee[:, 1]
        pushing = (np.abs(ee[:, 0] - cube[:, 0]) < 0.02) & (gap > 0.02) & (gap < 0.06) & (ee[:, 2] < PUSH_Z + 0.015)
        sweep = cube.copy()
        sweep[:, 1] -= CONTACT
        sweep[:, :2] += d * PUSH_LEAD
        sweep[:, 2] = PUSH_Z
        target[pushing] = sweep[pushing]
        # once the cube has dropped into the pocket, lift clear of the rim and back off toward
        # the robot, so the camera sees the cube in the hole
        done = cube[:, 2] < 0.0
        lift = ee.copy()
        lift[:, 1] = s.goal[:, 1] - 0.15
        lift[:, 2] = HOVER_Z + 0.05
        target[done] = lift[done]
        return target, np.ones(n)

    # -- what the camera must show ---------------------------------------------------------
    def view_geoms(self, model):
        return {
            "object": geoms_of(model, ["cube"]),
            "goal": geoms_of(model, prefixes=["pocket_", "rim_"]),
            "evidence": geoms_of(model, ["cube"]),
        }
