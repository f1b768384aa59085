"""Five reward-free Franka Panda manipulation tasks as native gymnasium vector envs.

    import gymnasium, franka_pref_envs
    envs = gymnasium.make_vec("FrankaSoccer-v0", num_envs=50, render_mode="rgb_array")
    obs, info = envs.reset(seed=0)
    frames = envs.unwrapped.render_batch()   # (50, 128, 128, 3) uint8, one call for all envs
    views = envs.render()                    # gymnasium's convention: a tuple of 50 frames (views)

Scene options, kwargs of ``make_vec`` and ``make`` on both backends (``FrankaVectorEnv`` has the
full list; ``env.metadata["scene"]`` records them): ``hide_robot=True`` (the camera does not draw
the robot; physics unchanged), ``randomize_objects=False`` (the objects at the task's nominal pose
at every reset), ``home_noise=0.1`` (radians of uniform noise on each arm joint's start angle),
``gripper_marker=True`` (a small green ball at the gripper's centre), ``hide_arm=True`` (of the
robot the camera draws the hand and fingers only).

Rewards are always 0: the reward is what you learn (from images and preferences).
``info["success"]`` and ``info["progress"]`` are privileged, for evaluation and scripted oracles.
"""

from __future__ import annotations

import os as _os
import sys as _sys

# Headless rendering: EGL when there is no display and the user chose nothing (set before
# mujoco is imported, which reads MUJOCO_GL once). Only where the library exists: with
# MUJOCO_GL=egl and no libEGL, ``import mujoco`` itself fails (GPU boxes without GL libraries).
def _default_gl():
    if not _sys.platform.startswith("linux") or _os.environ.get("MUJOCO_GL") or _os.environ.get("DISPLAY"):
        return
    import ctypes.util

    if ctypes.util.find_library("EGL"):
        _os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        _os.environ["MUJOCO_GL"] = "osmesa"


_default_gl()

from gymnasium.envs.registration import register as _register, registry as _registry  # noqa: E402

from .tasks import EPISODE_STEPS, TASK_IDS, get_task  # noqa: E402
from .render import tile_images  # noqa: E402

__version__ = "0.1.0"
__all__ = ["TASK_IDS", "get_task", "tile_images", "make_vec", "FrankaVectorEnv", "FrankaEnv"]


def _vector_entry(task):
    def create(num_envs=1, backend="mujoco", **kwargs):
        if backend == "warp":
            from .warp_env import WarpVectorEnv

            return WarpVectorEnv(task, num_envs, **kwargs)
        from .vector_env import FrankaVectorEnv

        return FrankaVectorEnv(task, num_envs, backend=backend, **kwargs)

    return create


def _single_entry(task):
    def create(**kwargs):
        from .vector_env import FrankaEnv

        return FrankaEnv(task, **kwargs)

    return create


for _id in TASK_IDS:
    if _id not in _registry:
        _register(
            id=_id,
            entry_point=_single_entry(_id),
            vector_entry_point=_vector_entry(_id),
            max_episode_steps=EPISODE_STEPS,
            disable_env_checker=False,
        )


def __getattr__(name):
    if name in ("FrankaVectorEnv", "FrankaEnv"):
        from . import vector_env

        return getattr(vector_env, name)
    raise AttributeError(name)


def make_vec(task: str, num_envs: int = 1, **kwargs):
    """Shortcut for ``gymnasium.make_vec(task, num_envs, **kwargs)``."""
    import gymnasium

    return gymnasium.make_vec(task, num_envs=num_envs, **kwargs)
