"""Soccer (after MetaWorld's soccer).

A small ball lies on the table in front of the robot and a goal with a net stands farther away,
its mouth facing the robot. The robot pushes the ball into the goal.

What is kept from MetaWorld: the ball (radius 0.026 m, mass 0.04 kg, on a free joint), the goal
mouth (~0.18 m wide, ~0.15 m tall), the x ranges of ball and goal ([-0.1, 0.1] each), at least
0.15 m between them at reset, and the success test (ball within 0.07 m of the goal point). What
is adapted, and why:

* Both y ranges are moved 0.16 m toward the robot (as in Open Drawer): ball y in [0.44, 0.54]
  instead of [0.6, 0.7], goal y in [0.64, 0.74] instead of [0.8, 0.9], which keeps the whole
  push inside the Panda's comfortable reach.
* The goal point is at ball-centre height, 0.07 m behind the goal line (``LINE_Y``), in the
  middle of the mouth; the net's back wall is 0.05 m behind the goal point (``BACK_Y``). A ball
  counts once its centre is over the line; one resting against the back of the net counts too.
* The ball's free joint has a little damping, standing in for the rolling resistance of turf: a
  pushed ball rolls a few centimetres and stops instead of rolling on forever (MuJoCo's sphere on
  a plane has no rolling friction with the default contact dimensionality).
* The ball's contacts use its own, low friction (it has contact priority): with the fingers'
  default friction of 1, a rolling ball jams between the pushing fingers and the table.
* The goal is a mocap body (placed at reset, never moved by contacts); the ball hits its posts,
  crossbar and nets; the robot touches them too.

Progress: reaching the ball (a quarter) and the ball's approach to the goal point (the rest).

Camera: from the robot's right, between the ball's and the goal's y ranges, 40 degrees above
the table: the push runs across the frame, the ball in the goal is seen through
the side net, and the arm, which pushes from the robot's side and then backs off, never comes
between the camera and the goal mouth. In a 128x128 frame (min / mean over 50 seeded resets,
``python -m franka_pref_envs.bench --camera``): the ball covers 51 / 62 pixels, the goal 848 /
1071; at success the ball covers 22 / 39 pixels (posts and net strings hide part of it) and the
arm hides none of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .base import Camera, State, Task, geoms_of, tolerance, uniform, xp_clip, xp_concat, xp_norm

BALL_R = 0.026  # m, ball radius (MetaWorld)
BALL_MASS = 0.04  # kg (MetaWorld)
BALL_FRICTION = 0.2  # sliding friction of every ball contact (see the module docstring)
BALL_DAMPING = 0.0002  # free-joint damping (rolling resistance, see the module docstring)
BALL_X, BALL_Y = (-0.1, 0.1), (0.44, 0.54)
GOAL_X, GOAL_Y = (-0.1, 0.1), (0.64, 0.74)
MIN_DIST = 0.15  # m, ball to goal point at reset (xy)
SUCCESS_DIST = 0.07  # m, ball centre to goal point (MetaWorld)
# goal, in the frame of its body (origin on the table at the goal point, mouth facing -y)
MOUTH_HALF_W = 0.09  # half the mouth's inner width
MOUTH_H = 0.15  # inner height
LINE_Y = -0.07  # goal line (the posts) relative to the goal point: a ball counts once its centre
# is over the line
BACK_Y = 0.05  # back net relative to the goal point
POST_R = 0.008
NET_CELLS = 5  # the drawn net: strings per side

# scripted expert: the closed fingers form a paddle, tapered toward the tips: ~0.04 m wide (x) at
# the ball's centre height, its front face ~0.011 m ahead of the gripper centre (y)
PADDLE_HALF_W = 0.02
PADDLE_FRONT = 0.011
CORNER_R = 0.0  # the paddle's corners, modelled as rounded with this radius (tuned: sharp is best)
SIDE_SCALE = 0.17  # |d_x| of the shot direction from which the paddle's corner pushes (~10 deg)
PUSH_Z = 0.027  # gripper-centre height while pushing: the fingers span the ball's centre height
# and the hand (0.03 m above the gripper centre) passes over the ball's top
HOVER_Z = 0.10  # height for moving over the ball
PUSH_LEAD = 0.045  # m the push target leads the contact point (sets the push speed)
KICK_LEAD = 0.08  # ... and near the goal line, where the ball must roll on by itself
KICK_DIST = 0.06  # m, ball to goal line where the kick starts
HAND_FRONT = 0.022  # m, front of the hand ahead of the gripper centre (kept out of the goal)


@dataclass
class Soccer(Task):
    name: str = "soccer"
    goal_phrase: str = "move the soccer ball into the goal"
    camera: Camera = field(default_factory=lambda: Camera((0.605, 0.609, 0.68), (-0.012, 0.501, 0.155), 45.0))
    sites: tuple = ("ball_center",)
    mocap_bodies: tuple = ("goal",)
    free_joints: tuple = ("ball_free",)
    # near home: above the ball and 5 cm on the side away from the goal
    near_home_offset: tuple = (0.0, -0.05, 0.08)

    def assets_xml(self) -> str:
        return (
            '<texture name="ball_tex" type="cube" builtin="checker" rgb1="0.97 0.97 0.97" '
            'rgb2="0.08 0.08 0.08" width="64" height="64"/>'
            '<material name="ball_mat" texture="ball_tex" specular="0.3"/>'
            '<material name="net_mat" rgba="0.92 0.92 0.95 1" specular="0"/>'
            '<material name="post_mat" rgba="0.95 0.95 0.95 1" specular="0.3"/>'
            '<material name="pitch_mat" rgba="0.25 0.60 0.28 1" specular="0"/>'
        )

    def objects_xml(self) -> str:
        w, h, t = MOUTH_HALF_W + POST_R, MOUTH_H, 0.002
        col = 'contype="1" conaffinity="3"'
        vis = 'contype="0" conaffinity="0"'
        mid_y, half_d = (LINE_Y + BACK_Y) / 2, (BACK_Y - LINE_Y) / 2
        g = []
        # frame: posts and crossbar (the ball hits them), back posts and top edges (visual)
        for x0, y0, z0, x1, y1, z1, c in (
            (-w, LINE_Y, 0, -w, LINE_Y, h, col), (w, LINE_Y, 0, w, LINE_Y, h, col), (-w, LINE_Y, h, w, LINE_Y, h, col),
            (-w, BACK_Y, 0, -w, BACK_Y, h, vis), (w, BACK_Y, 0, w, BACK_Y, h, vis), (-w, BACK_Y, h, w, BACK_Y, h, vis),
            (-w, LINE_Y, h, -w, BACK_Y, h, vis), (w, LINE_Y, h, w, BACK_Y, h, vis),
        ):
            r = POST_R if c == col else 0.5 * POST_R
            g.append(f'<geom type="capsule" fromto="{x0} {y0} {z0} {x1} {y1} {z1}" size="{r}" material="post_mat" {c}/>')
        # the net: flat boxes the ball collides with, not drawn (group 3) ...
        hidden = f'rgba="1 1 1 0" group="3" {col}'
        g.append(f'<geom type="box" pos="{-w} {mid_y} {h / 2}" size="{t} {half_d} {h / 2}" {hidden}/>')
        g.append(f'<geom type="box" pos="{w} {mid_y} {h / 2}" size="{t} {half_d} {h / 2}" {hidden}/>')
        g.append(f'<geom type="box" pos="0 {BACK_Y + t} {h / 2}" size="{w} {t} {h / 2}" {hidden}/>')
        # ... and drawn as a sparse grid of strings, so the ball stays visible behind it
        s_ = 0.0015
        for k in range(1, NET_CELLS):
            f = k / NET_CELLS
            y, x, z = LINE_Y + f * (BACK_Y - LINE_Y), -w + f * 2 * w, f * h
            for sx in (-w, w):  # side nets: vertical and horizontal strings
                g.append(f'<geom type="box" pos="{sx} {y:.4f} {h / 2}" size="{s_} {s_} {h / 2}" material="net_mat" {vis}/>')
                g.append(f'<geom type="box" pos="{sx} {mid_y} {z:.4f}" size="{s_} {half_d} {s_}" material="net_mat" {vis}/>')
            g.append(f'<geom type="box" pos="{x:.4f} {BACK_Y} {h / 2}" size="{s_} {s_} {h / 2}" material="net_mat" {vis}/>')
            g.append(f'<geom type="box" pos="0 {BACK_Y} {z:.4f}" size="{w} {s_} {s_}" material="net_mat" {vis}/>')
            g.append(f'<geom type="box" pos="{x:.4f} {mid_y} {h}" size="{s_} {half_d} {s_}" material="net_mat" {vis}/>')
            g.append(f'<geom type="box" pos="0 {y:.4f} {h}" size="{w} {s_} {s_}" material="net_mat" {vis}/>')
        # a green patch of turf inside the goal
        g.append(f'<geom type="box" pos="0 {mid_y} 0.0005" size="{w} {half_d} 0.0005" material="pitch_mat" {vis}/>')
        body = "\n      ".join(g)
        return f"""
    <body name="goal" mocap="true" pos="0 {GOAL_Y[0]} 0">
      {body}
    </body>
    <body name="ball" pos="0 {BALL_Y[0]} {BALL_R}">
      <joint name="ball_free" type="free" damping="{BALL_DAMPING}"/>
      <geom type="sphere" size="{BALL_R}" mass="{BALL_MASS}" material="ball_mat" friction="{BALL_FRICTION}" priority="1" {col}/>
      <site name="ball_center" pos="0 0 0" size="0.005" group="3"/>
    </body>"""

    def sample(self, rng, randomize=True):
        """Ball and goal in their x/y ranges, at least MIN_DIST apart (rejection sampling), the
        ball at a random orientation. Not ``randomize``: the ranges' centres (ball (0, 0.49), goal
        (0, 0.69), 0.2 m apart) and the identity orientation."""
        while True:
            ball = np.array([uniform(rng, *BALL_X, randomize), uniform(rng, *BALL_Y, randomize)])
            goal = np.array([uniform(rng, *GOAL_X, randomize), uniform(rng, *GOAL_Y, randomize)])
            if np.linalg.norm(ball - goal) >= MIN_DIST:
                break
            if not randomize:
                raise RuntimeError("soccer: the nominal ball and goal are closer than MIN_DIST")
        if randomize:
            # the ball rests on the table; a random orientation shows a different pattern each time
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
        else:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        return {
            "mocap": {"goal": (goal[0], goal[1], 0.0)},
            "free": {"ball_free": (ball[0], ball[1], BALL_R, *q)},
            "goal": (goal[0], goal[1], BALL_R),
        }

    # -- batched evaluation -----------------------------------------------------------------
    def object_obs(self, s: State):
        parts = [s.site_pos[:, 0], s.goal]
        vel = getattr(s, "free_qvel", None)  # (N, n_free, 6) where the State provides it
        if vel is not None:
            parts.append(vel[:, 0, :3])
        return xp_concat(parts)

    def success(self, s: State):
        return xp_norm(s.site_pos[:, 0] - s.goal) <= SUCCESS_DIST

    def progress(self, s: State):
        ball = s.site_pos[:, 0]
        reach = tolerance(xp_norm(s.ee - ball) - (BALL_R + PADDLE_FRONT + 0.01), 0.15)
        scored = tolerance(xp_norm(ball - s.goal) - SUCCESS_DIST, 0.10)
        p = 0.25 * reach * (1.0 - scored) + scored
        return xp_clip(p, 0.0, 1.0)

    # -- scripted expert --------------------------------------------------------------------
    def expert_targets(self, s: State):
        """Come down behind the ball (from above, so it is not knocked), then push it toward the
        goal point with the closed fingers as a paddle. The paddle's front face only pushes along
        +y, so for a slanted shot the ball is pushed with the paddle's corner, placed where the
        ball's surface faces the goal: the contact normal then points at the goal."""
        ball = s.site_pos[:, 0]
        ee = s.ee
        n = len(ee)
        d = s.goal[:, :2] - ball[:, :2]
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-9
        side = np.clip(d[:, 0] / SIDE_SCALE, -1.0, 1.0)  # 0: face-on, +-1: the paddle's corner
        contact = ball[:, :2] - (BALL_R + CORNER_R) * d  # centre of the rounded corner
        des = np.empty((n, 3))
        des[:, 0] = contact[:, 0] - side * (PADDLE_HALF_W - CORNER_R)
        des[:, 1] = contact[:, 1] - (PADDLE_FRONT - CORNER_R)
        des[:, 2] = PUSH_Z
        # position relative to the contact pose, along the shot (u) and across it (v)
        rel = ee[:, :2] - des[:, :2]
        u = (rel * d).sum(1)
        v = rel[:, 0] * d[:, 1] - rel[:, 1] * d[:, 0]
        aligned = (u < 0.006) & (np.abs(v) < 0.015) & (ee[:, 2] < PUSH_Z + 0.015)
        # approach: 4 cm behind the contact pose; the target height falls as the gripper
        # closes in, so it comes down from above, never onto the ball
        back = des.copy()
        back[:, :2] -= 0.04 * d
        err = np.linalg.norm(ee[:, :2] - back[:, :2], axis=1)
        target = back
        target[:, 2] = PUSH_Z + np.minimum(HOVER_Z - PUSH_Z, 2.0 * np.maximum(err - 0.01, 0.0))
        # pushing: lead the contact pose along the shot; close to the goal line, faster, so the
        # ball rolls on into the goal after the hand has to stop short of the posts
        to_line = s.goal[:, 1] + LINE_Y - ball[:, 1]
        lead = np.where(to_line < KICK_DIST, KICK_LEAD, PUSH_LEAD)
        push = des.copy()
        push[:, :2] += lead[:, None] * d
        target[aligned] = push[aligned]
        # never drive the hand into the goal mouth (it is wider than the mouth)
        target[:, 1] = np.minimum(target[:, 1], s.goal[:, 1] + LINE_Y - POST_R - HAND_FRONT)
        # once the ball is in, back off up and toward the robot, leaving the camera a clear view
        done = self.success(s)
        target[done] = (ball[done] + np.array([0.0, -0.15, 0.0])) * (1, 1, 0) + (0, 0, HOVER_Z + 0.05)
        return target, np.ones(n)

    # -- what the camera must show ---------------------------------------------------------
    def view_geoms(self, model):
        return {
            "object": geoms_of(model, ["ball"]),
            "goal": geoms_of(model, ["goal"]),
            "evidence": geoms_of(model, ["ball"]),
        }
