"""Scripted experts: privileged state in, actions out, through inverse kinematics.

Each task's ``expert_targets`` names, per env, where the gripper centre should go next and
whether the fingers should close; this module turns that into joint-position targets with a
damped least-squares step on MuJoCo's site Jacobian (position and a gripper-pointing-down
orientation; a null-space pull keeps the arm near its home posture) and then into the env's
actions. The experts prove the tasks solvable and make demonstrations for benchmarks.
"""

from __future__ import annotations

import mujoco
import numpy as np

from . import panda

MAX_STEP = 0.06  # m, Cartesian step per control step the IK aims for
DAMPING = 1e-3
# gripper pointing down with its fingers spread along world x (the home orientation)
R_DOWN = np.diag([-1.0, 1.0, -1.0])


def _vector(env):
    venv = getattr(env, "unwrapped", env)
    if hasattr(venv, "unwrapped_vector"):
        venv = venv.unwrapped_vector
    if not hasattr(venv, "_datas"):
        raise TypeError(f"expert_action needs a Franka vector env (CPU backend), got {type(env).__name__}")
    return venv


def _ik_step(m, d, sid: int, dof: np.ndarray, qadr: np.ndarray, ee_target: np.ndarray, max_step: float,
             posture: np.ndarray) -> np.ndarray:
    """One damped least-squares step (7,) of the arm's joints in ``d`` that moves the site ``sid``
    toward ``ee_target`` (at most ``max_step`` metres), gripper pointing down; a null-space pull
    toward ``posture`` keeps the elbow up and away from the limits."""
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, sid)
    J = np.vstack([jacp[:, dof], jacr[:, dof]])
    pos_err = ee_target - d.site_xpos[sid]
    n = np.linalg.norm(pos_err)
    if n > max_step:
        pos_err = pos_err * (max_step / n)
    R = d.site_xmat[sid].reshape(3, 3)
    # rotation error as an axis-angle vector (small-angle form of R_des R^T)
    Rerr = R_DOWN @ R.T
    rot_err = 0.5 * np.array([Rerr[2, 1] - Rerr[1, 2], Rerr[0, 2] - Rerr[2, 0], Rerr[1, 0] - Rerr[0, 1]])
    err = np.concatenate([pos_err, rot_err])
    JJt = J @ J.T + DAMPING * np.eye(6)
    dq = J.T @ np.linalg.solve(JJt, err)
    q = d.qpos[qadr]
    N = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
    return q + dq + N @ (0.1 * (posture - q))


def ik_joint_targets(venv, ee_target: np.ndarray, max_step: float = MAX_STEP) -> np.ndarray:
    """Joint targets (N, 7) that move each env's gripper centre toward ``ee_target`` (N, 3),
    gripper pointing down (the null-space pull goes toward the env's home pose)."""
    home = getattr(venv, "home_qpos", panda.HOME_QPOS)
    q_out = np.empty((venv.num_envs, 7))
    for i, d in enumerate(venv._datas):
        q_out[i] = _ik_step(venv.model, d, venv._grip_site, venv._arm_dadr, venv._arm_qadr,
                            np.asarray(ee_target[i], dtype=np.float64), max_step, home)
    return np.clip(q_out, venv._q_lo, venv._q_hi)


def pose_for(m, d, sid: int, dof: np.ndarray, qadr: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             ee_target: np.ndarray, iters: int = 400, tol: float = 1e-4) -> tuple[np.ndarray, float]:
    """Arm joint angles (7,) that put site ``sid`` at ``ee_target`` with the gripper pointing
    down, by kinematics only (``d`` is a scratch MjData, its arm moved in place; the rest of
    the scene as ``d`` holds it), starting from and pulled toward ``panda.HOME_QPOS``. Returns
    the angles and the remaining position error (m)."""
    d.qpos[qadr] = panda.HOME_QPOS
    mujoco.mj_kinematics(m, d)
    for _ in range(int(iters)):
        mujoco.mj_comPos(m, d)
        d.qpos[qadr] = np.clip(_ik_step(m, d, sid, dof, qadr, ee_target, 0.02, panda.HOME_QPOS), lo, hi)
        mujoco.mj_kinematics(m, d)
        if np.linalg.norm(d.site_xpos[sid] - ee_target) < tol:
            break
    return d.qpos[qadr].copy(), float(np.linalg.norm(d.site_xpos[sid] - ee_target))


def expert_action(env) -> np.ndarray:
    """Actions (num_envs, 8) of the task's scripted expert for the current state of ``env``
    (a Franka vector env from ``gymnasium.make_vec``, or a single env from ``gymnasium.make``)."""
    venv = _vector(env)
    target, grip = venv.task.expert_targets(venv.state())
    q = ik_joint_targets(venv, np.asarray(target, dtype=np.float64))
    return venv.actions_for(q, np.asarray(grip))
