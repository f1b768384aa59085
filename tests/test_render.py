"""The tiled camera: one call renders every env; frames show the task state."""

import gymnasium as gym
import numpy as np
import pytest

import franka_pref_envs
from franka_pref_envs.render import grid_shape, gl_backend


def test_render_batch_shape_and_not_blank():
    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=5, render_mode="rgb_array")
    env.reset(seed=0)
    frames = env.unwrapped.render_batch()
    assert frames.shape == (5, 128, 128, 3) and frames.dtype == np.uint8
    for f in frames:
        assert f.std() > 10, "a frame is blank"
        assert len(np.unique(f.reshape(-1, 3), axis=0)) > 20
    # envs differ (random cabinet x), so do their frames
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).mean() > 0.5
    env.close()


def test_render_follows_gymnasium_vector_convention():
    """render(): a tuple with one (H, W, 3) frame per env, each a view of one batch array (no
    copies), with the pixels render_batch() gives for the same state."""
    env = gym.make_vec("FrankaPushButton-v0", num_envs=3, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frames = env.render()
    assert isinstance(frames, tuple) and len(frames) == 3
    base = frames[0].base
    assert base is not None and base.shape == (3, 48, 64, 3) and base.dtype == np.uint8
    for i, f in enumerate(frames):
        assert f.shape == (48, 64, 3) and f.dtype == np.uint8
        assert f.base is base and np.shares_memory(f, base[i])
    batch = env.unwrapped.render_batch()
    np.testing.assert_array_equal(np.stack(frames), batch)
    env.close()


def test_render_size_configurable_and_none_without_mode():
    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    assert env.unwrapped.render_batch().shape == (2, 48, 64, 3)
    env.close()
    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2)
    env.reset(seed=0)
    assert env.render() is None and env.unwrapped.render_batch() is None
    env.close()


def test_tiles_equal_individual_renders():
    """Each tile of the shared buffer is exactly the frame of that env drawn alone."""
    big = gym.make_vec("FrankaOpenDrawer-v0", num_envs=4, render_mode="rgb_array")
    big.reset(seed=3)
    frames = big.unwrapped.render_batch()
    for i in (0, 3):
        one = gym.make_vec("FrankaOpenDrawer-v0", num_envs=1, render_mode="rgb_array")
        one.reset(seed=0)
        src, dst = big.unwrapped._datas[i], one.unwrapped._datas[0]
        dst.qpos[:], dst.mocap_pos[:] = src.qpos, src.mocap_pos
        import mujoco

        mujoco.mj_forward(one.unwrapped.model, dst)
        assert np.abs(one.unwrapped.render_batch()[0].astype(int) - frames[i].astype(int)).mean() < 1.0
        one.close()
    big.close()


def test_frames_differ_when_drawer_is_open():
    import mujoco

    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2, render_mode="rgb_array")
    env.reset(seed=0)
    venv = env.unwrapped
    venv._datas[1].mocap_pos[:] = venv._datas[0].mocap_pos  # same cabinet place
    adr = venv._task_qadr[0]
    venv._datas[1].qpos[adr] = 0.16  # drawer fully out
    for d in venv._datas:
        mujoco.mj_forward(venv.model, d)
    frames = env.unwrapped.render_batch().astype(int)
    diff = np.abs(frames[0] - frames[1]).max(axis=-1)
    assert (diff > 30).mean() > 0.01, "an open drawer must be visible"
    env.close()


def test_many_envs_use_several_framebuffer_chunks():
    from franka_pref_envs import render

    old = render.MAX_TILES
    render.MAX_TILES = 4
    try:
        env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=6, render_mode="rgb_array", width=32, height=32)
        env.reset(seed=0)
        frames = env.unwrapped.render_batch()
        assert frames.shape == (6, 32, 32, 3)
        assert all(f.std() > 5 for f in frames)
        env.close()
    finally:
        render.MAX_TILES = old


def test_tile_images():
    frames = np.stack([np.full((4, 5, 3), i, np.uint8) for i in range(5)])
    mosaic = franka_pref_envs.tile_images(frames)
    assert grid_shape(5) == (2, 3) and mosaic.shape == (8, 15, 3)
    assert mosaic[0, 0, 0] == 0 and mosaic[0, 5, 0] == 1 and mosaic[4, 0, 0] == 3
    assert mosaic[4, 10, 0] == 0  # unused tile is black
    assert franka_pref_envs.tile_images(frames, cols=5).shape == (4, 25, 3)
    with pytest.raises(ValueError, match="N, H, W, C"):
        franka_pref_envs.tile_images(np.zeros((4, 4, 3)))


def test_gl_backend_respects_user_choice(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl_backend() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("DISPLAY", raising=False)
    assert gl_backend() == "egl"


def _has_osmesa():
    import ctypes.util

    return ctypes.util.find_library("OSMesa") is not None


@pytest.mark.skipif(not _has_osmesa(), reason="libOSMesa not installed (Debian: libosmesa6)")
def test_osmesa_backend_renders_same_frames(tmp_path):
    """MUJOCO_GL=osmesa (chosen before anything imports mujoco) gives the same picture as EGL."""
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, numpy as np, franka_pref_envs;"
        "e=gym.make_vec('FrankaOpenDrawer-v0', num_envs=2, render_mode='rgb_array'); e.reset(seed=0);"
        "np.save(sys.argv[1], e.unwrapped.render_batch())"
    )
    out = {}
    for backend in ("osmesa", "egl"):
        path = str(tmp_path / f"{backend}.npy")
        env = dict(__import__("os").environ, MUJOCO_GL=backend)
        env.pop("PYOPENGL_PLATFORM", None)
        r = subprocess.run([sys.executable, "-c", "import sys;" + code, path], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "Exception ignored" not in r.stderr, r.stderr
        out[backend] = np.load(path)
    assert out["osmesa"].std() > 10
    assert np.abs(out["osmesa"].astype(int) - out["egl"].astype(int)).mean() < 2.0
