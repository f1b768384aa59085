"""backend="warp" (MuJoCo Warp) on warp's CPU device: parity with the CPU backend and the same
env contract. CI has no GPU, so this is where the warp code path is checked.

Slow: the first use compiles MuJoCo Warp's kernels for the CPU (about 2-3 minutes on 2 cores;
warp caches them in ~/.cache/warp, so later runs take seconds). One module-scoped env pair is
shared by the tests to pay that once.
"""

import numpy as np
import pytest

pytest.importorskip("mujoco_warp")
torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import franka_pref_envs  # noqa: E402,F401

pytestmark = pytest.mark.slow
N = 2
FRAME_MAD_BOUND = 3.0  # mean absolute difference of uint8 frames, warp ray tracer vs OpenGL


@pytest.fixture(scope="module")
def pair():
    w = gym.make_vec("FrankaOpenDrawer-v0", num_envs=N, backend="warp", device="cpu",
                     render_mode="rgb_array", max_episode_steps=4)
    c = gym.make_vec("FrankaOpenDrawer-v0", num_envs=N, render_mode="rgb_array", max_episode_steps=4)
    yield w, c
    w.close(), c.close()


def cpu_qpos(c):
    return np.stack([d.qpos for d in c.unwrapped._datas])


def test_metadata_and_spaces(pair):
    w, c = pair
    assert w.metadata["backend"] == "warp" and w.metadata["zero_copy"] is True
    assert w.metadata["array_namespace"] == "torch" and w.metadata["device"] == "cpu"
    assert w.single_observation_space == c.single_observation_space
    assert w.single_action_space == c.single_action_space


def test_parity_with_cpu_backend(pair):
    """Same seed -> same initial states; same actions -> states within float32 tolerance."""
    w, c = pair
    ow, iw = w.reset(seed=11)
    oc, ic = c.reset(seed=11)
    assert isinstance(ow, torch.Tensor) and ow.dtype == torch.float32 and ow.device.type == "cpu"
    np.testing.assert_allclose(ow.numpy(), oc, atol=1e-5)
    rng = np.random.default_rng(0)
    for t in range(3):
        a = rng.uniform(-1, 1, (N, 8)).astype(np.float32)
        ow, rw, tw, trw, iw = w.step(torch.as_tensor(a))
        oc, rc, tc, trc, ic = c.step(a)
        np.testing.assert_allclose(w.unwrapped._qpos.numpy(), cpu_qpos(c), atol=2e-4)
        np.testing.assert_allclose(ow.numpy(), oc, atol=2e-3)
        np.testing.assert_allclose(iw["progress"].numpy(), ic["progress"], atol=1e-3)
        assert iw["success"].tolist() == ic["success"].tolist()
        assert torch.all(rw == 0) and not tw.any()
    # frames: the same scene from the same task camera, drawn by the ray tracer and by OpenGL
    fw, fc = w.unwrapped.render_batch(), c.unwrapped.render_batch()
    assert fw.shape == (N, 128, 128, 3) and fw.dtype == torch.uint8
    mad = np.abs(fw.numpy().astype(int) - fc.astype(int)).mean()
    assert mad < FRAME_MAD_BOUND, mad
    assert fw.numpy().std() > 10
    # render(): gymnasium's vector convention, numpy frames that view one host copy of the batch
    views = w.render()
    assert isinstance(views, tuple) and len(views) == N
    assert all(isinstance(v, np.ndarray) and v.shape == (128, 128, 3) and v.dtype == np.uint8 for v in views)
    assert all(v.base is views[0].base for v in views)
    np.testing.assert_array_equal(np.stack(views), fw.numpy())


def test_autoreset_final_obs_and_reset_step(pair):
    w, c = pair
    w.reset(seed=3)
    a = torch.full((N, 8), 0.3)
    for _ in range(4):
        ow, _, term, trunc, _ = w.step(a)
    assert trunc.all() and not term.any()
    torch.testing.assert_close(ow[:, -8:], a)
    ow2, _, _, trunc2, _ = w.step(torch.full((N, 8), -0.9))
    assert not trunc2.any()
    assert torch.all(ow2[:, -8:] == 0)


def test_seeding(pair):
    w, _ = pair
    o1, _ = w.reset(seed=5)
    o2, _ = w.reset(seed=5)
    o3, _ = w.reset(seed=6)
    torch.testing.assert_close(o1, o2)
    assert not torch.allclose(o1, o3)
    assert not torch.allclose(o1[0], o1[1])


def test_bad_actions(pair):
    w, _ = pair
    w.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 8\)"):
        w.step(torch.zeros(2, 7))
    bad = torch.zeros(N, 8)
    bad[0, 2] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or inf \(envs \[0\]\)"):
        w.step(bad)


def test_blowup_resets_only_that_world(pair):
    w, _ = pair
    w.reset(seed=0)
    a = torch.zeros(N, 8)
    w.step(a)
    w.unwrapped._qvel[1, 0] = float("nan")
    ow, _, _, _, info = w.step(a)
    assert info["physics_reset"].tolist() == [False, True]
    assert torch.isfinite(ow).all()
    assert w.unwrapped._elapsed.tolist() == [2, 0]


def test_unknown_device_kwargs_rejected():
    with pytest.raises(TypeError, match="colour"):
        gym.make_vec("FrankaOpenDrawer-v0", num_envs=1, backend="warp", device="cpu", colour=1)
