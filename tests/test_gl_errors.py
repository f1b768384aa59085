"""The CPU camera without a usable OpenGL: a clear error that names the missing pieces and the
ways out (EGL, OSMesa, or the warp backend), instead of a crash deep inside PyOpenGL."""

import os
import subprocess
import sys

from franka_pref_envs.render import gl_help


def test_message_names_the_fixes():
    msg = gl_help("egl", "AttributeError: 'NoneType' object has no attribute 'eglQueryString'")
    assert "MUJOCO_GL=egl" in msg and "eglQueryString" in msg
    for fix in ("apt-get install libegl1", "libosmesa6", "backend='warp'", "--backend warp"):
        assert fix in msg


def test_glfw_without_display_raises_opengl_unavailable(tmp_path):
    """A real failure: GLFW with no display gives a context MuJoCo cannot use."""
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"
    code = ("import gymnasium, franka_pref_envs\n"
            "from franka_pref_envs.render import OpenGLUnavailable\n"
            "e = gymnasium.make_vec('FrankaPushButton-v0', num_envs=1, render_mode='rgb_array')\n"
            "e.reset(seed=0)\n"
            "try:\n"
            "    e.unwrapped.render_batch()\n"
            "except OpenGLUnavailable as exc:\n"
            "    print('UNAVAILABLE', exc)\n"
            "else:\n"
            "    print('RENDERED')\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    text = out.stdout + out.stderr
    if "RENDERED" in text:   # a machine where GLFW works headless (e.g. a virtual display)
        return
    assert "UNAVAILABLE" in text, text
    assert "MUJOCO_GL=glfw" in text and "--backend warp" in text and "libegl1" in text
