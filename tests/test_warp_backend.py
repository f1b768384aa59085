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
        vw, vc = w.unwrapped.visible_state(), c.unwrapped.visible_state()
        for k in ("task_progress", "gripper_distance"):
            assert isinstance(vw[k], torch.Tensor)
            np.testing.assert_allclose(vw[k].numpy(), vc[k], atol=1e-3)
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


def test_blowup_restarts_that_worlds_episode_like_cpu(pair):
    """A non-finite state puts that world back in the initial state of its current episode on
    both backends; its episode clock runs on, so truncation still comes at max_episode_steps."""
    w, c = pair
    vw, vc = w.unwrapped, c.unwrapped
    w.reset(seed=0)
    c.reset(seed=0)
    q0 = vw._qpos.clone()
    goal0 = vw._goal.clone()
    a = np.full((N, 8), 0.4, np.float32)
    w.step(torch.as_tensor(a))
    c.step(a)
    vw._qvel[1, 0] = float("nan")
    vc._datas[1].qvel[0] = np.nan
    ow, _, _, trw, iw = w.step(torch.as_tensor(a))
    oc, _, _, trc, ic = c.step(a)
    assert iw["physics_reset"].tolist() == [False, True] and iw["_physics_reset"].tolist() == [False, True]
    assert ic["physics_reset"].tolist() == [False, True]
    assert torch.isfinite(ow).all()
    assert vw._elapsed.tolist() == [2, 2] and vc._elapsed.tolist() == [2, 2] and vw._mirror_matches()
    # world 1: its episode's initial state (same goal, at rest, last action zero)
    torch.testing.assert_close(vw._qpos[1], q0[1], atol=1e-6, rtol=0)
    assert torch.all(vw._qvel[1] == 0) and torch.all(ow[1, -8:] == 0)
    torch.testing.assert_close(vw._goal, goal0)
    # world 0 undisturbed, and both backends agree on both worlds
    np.testing.assert_allclose(vw._qpos.numpy(), cpu_qpos(c), atol=2e-4)
    np.testing.assert_allclose(ow.numpy(), oc, atol=2e-3)
    assert not trw.any() and not trc.any()
    for t in (3, 4):
        ow, _, _, trw, iw = w.step(torch.as_tensor(a))
        oc, _, _, trc, ic = c.step(a)
        assert iw["physics_reset"].tolist() == [False, False] and "physics_reset" not in ic
        assert trw.tolist() == trc.tolist() == [t == 4] * N
    np.testing.assert_allclose(ow.numpy(), oc, atol=2e-3)


def test_next_step_resets_match_cpu_backend(pair):
    """Truncation timing and the observations of the reset steps (from the host's episode
    clocks on warp) equal the CPU backend's over two episodes."""
    w, c = pair
    w.reset(seed=21)
    c.reset(seed=21)
    rng = np.random.default_rng(1)
    for t in range(10):
        a = rng.uniform(-1, 1, (N, 8)).astype(np.float32)
        ow, _, tw, trw, _ = w.step(torch.as_tensor(a))
        oc, _, tc, trc, _ = c.step(a)
        assert trw.tolist() == trc.tolist() == [t % 5 == 3] * N
        assert not tw.any() and not tc.any()
        np.testing.assert_allclose(ow.numpy(), oc, atol=2e-3)
        if t % 5 == 4:  # a reset step: fresh initial states, last action zero
            assert torch.all(ow[:, -8:] == 0)
        assert w.unwrapped._mirror_matches()


def test_same_step_autoreset_matches_cpu_backend():
    kw = dict(num_envs=N, max_episode_steps=3, autoreset_mode="SameStep")
    w = gym.make_vec("FrankaOpenDrawer-v0", backend="warp", device="cpu", **kw)
    c = gym.make_vec("FrankaOpenDrawer-v0", **kw)
    w.reset(seed=4)
    c.reset(seed=4)
    a = np.full((N, 8), -0.3, np.float32)
    for t in range(4):
        ow, _, _, trw, iw = w.step(torch.as_tensor(a))
        oc, _, _, trc, ic = c.step(a)
        assert trw.tolist() == trc.tolist() == [t == 2] * N
        assert ("final_obs" in iw) == ("final_obs" in ic) == (t == 2)
        np.testing.assert_allclose(ow.numpy(), oc, atol=2e-3)
        if t == 2:
            np.testing.assert_allclose(iw["final_obs"].numpy(), ic["final_obs"], atol=2e-3)
    assert w.unwrapped._mirror_matches()
    w.close(), c.close()


def test_asynchronous_nan_check(pair, monkeypatch):
    """The CUDA device's asynchronous check of non-finite actions, driven here on warp's CPU
    device with a stand-in for its CUDA event: the row is ignored at once (that world keeps its
    control and last action), the error comes from a later step() once the check has landed,
    once; reset() waits for a check still in flight."""
    w, _ = pair
    vw = w.unwrapped

    class Event:  # completes only when the test says so
        done = False

        def record(self, stream=None):
            self.done = False

        def query(self):
            return self.done

        def synchronize(self):
            self.done = True

    ev = Event()
    monkeypatch.setattr(torch.cuda, "current_stream", lambda *a, **k: None)
    for name, value in (("_async_nan", True), ("_bad_event", ev), ("_bad_pending", False),
                        ("_bad_step", torch.full((N,), -1, dtype=torch.int64)),
                        ("_bad_host", torch.full((N,), -1, dtype=torch.int64))):
        monkeypatch.setattr(vw, name, value, raising=False)
    w.reset(seed=0)
    a = torch.full((N, 8), 0.2)
    w.step(a)
    ctrl = vw._ctrl.clone()
    bad = a.clone()
    bad[1, 0] = float("inf")
    k = vw._nsteps
    obs, *_ = w.step(bad)  # no error yet: the check has not reached the host
    assert torch.isfinite(obs).all()
    torch.testing.assert_close(vw._ctrl[1], ctrl[1])
    torch.testing.assert_close(obs[1, -8:], a[1])
    torch.testing.assert_close(obs[0, -8:], a[0])
    w.step(a)  # still in flight
    ev.done = True
    with pytest.raises(ValueError, match=rf"NaN or inf \(envs \[1\]\) at step {k} "):
        w.step(a)
    w.step(a)  # raised once; the env goes on
    w.step(bad)
    with pytest.raises(ValueError, match=r"NaN or inf \(envs \[1\]\)"):
        w.reset(seed=0)  # waits for the check
    w.reset(seed=0)
    assert vw._mirror_matches()


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@cuda
def test_cuda_ordinary_steps_never_synchronise():
    """On CUDA an ordinary step (and render_batch) only queues device work: no device-to-host
    synchronisation, also in a step where a world blows up or sends a NaN action."""
    n = 4
    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=n, backend="warp", device="cuda",
                       render_mode="rgb_array", max_episode_steps=1000)
    venv = env.unwrapped
    env.reset(seed=0)
    a = torch.rand(n, 8, device="cuda") * 2 - 1
    for _ in range(2):  # the first steps compile and capture the physics graph; first render
        env.step(a)
        venv.render_batch()
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(20):
            obs, _, _, trunc, info = env.step(a)
            frames = venv.render_batch()
        venv._qvel[2, 0:1].fill_(float("nan"))  # a blow-up in world 2 (a device fill: no host copy)
        obs_b, _, _, _, info_b = env.step(a)
        qpos_b = venv._qpos.clone()
        ctrl_before = venv._ctrl.clone()
        bad = a.clone()
        bad[1, 3:4].fill_(float("nan"))  # a NaN action of world 1 (step 23), checked asynchronously
        obs_n, _, _, _, _ = env.step(bad)
        frames_n = venv.render_batch()
    finally:
        torch.cuda.set_sync_debug_mode(0)
    torch.cuda.synchronize()
    assert frames.shape == (n, 128, 128, 3) and frames_n.shape == (n, 128, 128, 3)
    assert not trunc.any() and info["physics_reset"].tolist() == [False] * n
    # the blow-up: world 2 back at its episode's initial state, at rest, clock running on
    assert info_b["physics_reset"].tolist() == [False, False, True, False]
    assert torch.isfinite(obs_b).all() and torch.isfinite(obs_n).all()
    torch.testing.assert_close(qpos_b[2], venv._init_qpos[2], atol=1e-6, rtol=0)
    assert torch.all(obs_b[2, 7:14] == 0) and torch.all(obs_b[2, -8:] == 0)
    assert venv._elapsed.tolist() == [24] * n and venv._mirror_matches()
    # the NaN row was ignored: world 1 kept its control and last action
    torch.testing.assert_close(venv._ctrl[1], ctrl_before[1])
    torch.testing.assert_close(obs_n[1, -8:], a[1])
    with pytest.raises(ValueError, match=r"NaN or inf \(envs \[1\]\) at step 23"):
        env.step(a)
    env.step(a)  # raised once; the env goes on
    env.close()


def test_unknown_device_kwargs_rejected():
    with pytest.raises(TypeError, match="colour"):
        gym.make_vec("FrankaOpenDrawer-v0", num_envs=1, backend="warp", device="cpu", colour=1)


def test_stream_priority_is_checked():
    """stream_priority: 0 (default) or -1 (high) for the env's CUDA stream; anything else is refused."""
    with pytest.raises(ValueError, match="stream_priority"):
        gym.make_vec("FrankaOpenDrawer-v0", num_envs=1, backend="warp", device="cpu", stream_priority=3)
    with pytest.raises(TypeError, match="stream_priority"):     # a warp-backend kwarg only
        gym.make_vec("FrankaOpenDrawer-v0", num_envs=1, stream_priority=-1)
