"""One vector env, two physics (physics.py, docs/environments.md, "Backends"): ``FrankaVectorEnv``
owns the gymnasium contract once and composes ``MujocoPhysics`` (CPU) or ``WarpPhysics`` (MuJoCo
Warp; here on warp's CPU device, slowly: the warp tests are small).

The reference rollouts were recorded from the code before the physics were split out of the env
(the CPU backend's observations, progress, success, truncation and blow-up flags of seeded
rollouts); the refactor had to keep them bit for bit.
"""

import hashlib
import inspect
import platform

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import franka_pref_envs  # noqa: F401
from franka_pref_envs import vector_env, warp_env
from franka_pref_envs.physics import MujocoPhysics, NumpyArrays, Physics
from franka_pref_envs.vector_env import FrankaVectorEnv
from franka_pref_envs.warp_env import TorchArrays, WarpPhysics, WarpVectorEnv

INTERFACE = ("load", "apply", "step", "batch", "render", "close")


# ------------------------------------------------------------------------------ structure
def test_both_physics_have_the_one_interface():
    assert set(Physics.__abstractmethods__) == set(INTERFACE)
    for cls in (MujocoPhysics, WarpPhysics):
        assert issubclass(cls, Physics) and not cls.__abstractmethods__, cls
        for name in INTERFACE:
            ours, base = inspect.signature(getattr(cls, name)), inspect.signature(getattr(Physics, name))
            assert list(ours.parameters) == list(base.parameters), (cls.__name__, name, ours)
        assert "num_threads" not in cls.OPTIONS or cls is MujocoPhysics
    # the array operations the env's batched logic uses exist for both array types
    ops = lambda cls: {k for k, _ in inspect.getmembers(cls, inspect.isfunction) if not k.startswith("_")}
    assert ops(NumpyArrays) == ops(TorchArrays) and len(ops(NumpyArrays)) >= 12


def test_no_backend_checks_and_one_step():
    """The env never asks which backend it runs: no ``_is_warp``, no class-name checks; step,
    reset, autoreset and observations are defined once, in ``FrankaVectorEnv``."""
    assert not hasattr(FrankaVectorEnv, "_is_warp") and not hasattr(WarpVectorEnv, "_is_warp")
    src = inspect.getsource(vector_env)
    assert "_is_warp" not in src and "WarpVectorEnv" not in src and "isinstance(self" not in src
    # WarpVectorEnv only selects the warp physics
    assert {k for k in vars(WarpVectorEnv) if not k.startswith("__")} == {"metadata"}
    assert set(inspect.signature(WarpVectorEnv.__init__).parameters) == {"self", "task", "num_envs", "kwargs"}
    for name in ("step", "reset", "_observe", "_reset_envs", "render", "render_batch", "joint_targets"):
        owners = [c.__name__ for c in WarpVectorEnv.__mro__ if name in vars(c)]
        assert owners[0] == "FrankaVectorEnv", (name, owners)
    assert "AutoresetMode" not in inspect.getsource(warp_env)
    assert "final_obs" not in inspect.getsource(warp_env)


def test_cpu_env_composes_mujoco_physics():
    env = gym.make_vec("FrankaOpenDrawer-v0", num_envs=2)
    u = env.unwrapped
    assert type(u) is FrankaVectorEnv and isinstance(u.physics, MujocoPhysics)
    assert u._datas is u.physics._datas and u._last_action is u.physics.last_action
    assert u.metadata["backend"] == "mujoco" and u.metadata["array_namespace"] == "numpy"
    assert not hasattr(u, "_qpos") and getattr(u, "_graph", None) is None  # warp's, not here
    env.close()


def test_backend_options_are_the_physics_own():
    with pytest.raises(TypeError, match="device"):  # a warp option, not the CPU backend's
        FrankaVectorEnv("FrankaOpenDrawer-v0", 1, device="cpu")
    with pytest.raises(ValueError, match="make_vec"):  # the single-env view is the CPU backend's
        gym.make("FrankaOpenDrawer-v0", backend="warp")


# ------------------------------------------------------------------------------ reference rollouts
def summarize(task, n, steps, seed, blow_at=None, **kw):
    """A seeded rollout of uniform random actions: a hash of every step's outputs and, per step,
    the sum of the observations, the sum of the progress and the flags (T truncated, S success,
    B physics reset, per env)."""
    env = gym.make_vec(task, num_envs=n, **kw)
    u = env.unwrapped
    h = hashlib.sha256()
    obs, info = env.reset(seed=seed)
    h.update(obs.tobytes()), h.update(info["progress"].tobytes())
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(steps):
        if t == blow_at:
            u._datas[n - 1].qvel[0] = np.nan  # a physics blow-up in the last env
        a = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
        obs, _, _, trunc, info = env.step(a)
        for x in (obs, info["success"], info["progress"], trunc):
            h.update(np.ascontiguousarray(x).tobytes())
        if "final_obs" in info:
            h.update(info["final_obs"].tobytes())
        flags = ("".join("T" if x else "." for x in trunc) + "".join("S" if x else "." for x in info["success"])
                 + "".join("B" if x else "." for x in info.get("physics_reset", np.zeros(n, bool))))
        rows.append((float(obs.astype(np.float64).sum()), float(info["progress"].sum()), flags))
    env.close()
    return h.hexdigest(), rows


REFERENCE = {
    "drawer_next_step": (
        ("FrankaOpenDrawer-v0", 3, 30, 7), dict(max_episode_steps=12),
        "27724675630a44794a11ea05f6195d05ed09915b0cc9a921b8a36013b82ba1ba",
        [(6.281709408853203, 0.026300896420689224, "........."),
         (3.51280622696504, 0.02654339925665511, "........."),
         (4.94997512846021, 0.026131973609356693, "........."),
         (13.862877848790959, 0.025907419033743176, "........."),
         (6.079809902701527, 0.024822934075615144, "........."),
         (11.363905458012596, 0.022981764726466535, "........."),
         (9.3264319463633, 0.02360196626964036, "........."),
         (4.881934681441635, 0.025480595328591975, "........."),
         (4.280668372754008, 0.02565013745178476, "........."),
         (14.902276317123324, 0.024662871969543608, "........."),
         (-6.686729435576126, 0.02419762512951172, "........."),
         (3.3787727730814368, 0.02385520605832866, "TTT......"),
         (5.867794975405559, 0.024624576288787225, "........."),
         (7.669580015703104, 0.02402031141296839, "........."),
         (-3.3093669226946076, 0.023937328550739143, "........."),
         (1.476562547730282, 0.02437993567147962, "........."),
         (15.852133471285924, 0.024386633437495156, "........."),
         (12.077766597212758, 0.025052009064275946, "........."),
         (17.107730263960548, 0.025906578836933286, "........."),
         (14.126215847209096, 0.0266222420215991, "........."),
         (7.408182877348736, 0.02628092776846349, "........."),
         (2.2747451558243483, 0.026192145066111967, "........."),
         (-1.785511706257239, 0.02590287496838615, "........."),
         (-8.633378268335946, 0.02586155823436245, "........."),
         (20.454532222589478, 0.026100281290626345, "TTT......"),
         (5.917572997510433, 0.02499046754827361, "........."),
         (10.072863888635766, 0.024268946858563893, "........."),
         (-5.401252802927047, 0.0229412549301663, "........."),
         (-0.7149910787120461, 0.022601925427554397, "........."),
         (11.96962008648552, 0.024212844712621542, ".........")],
    ),
    "soccer_same_step_blowup": (
        ("FrankaSoccer-v0", 2, 20, 13, 3), dict(max_episode_steps=7, autoreset_mode="SameStep"),
        "373cb216f6c0a9a46c61c5cacf94fe922b03ccbd6e1e33b7f5b6c7345dc129e8",
        [(11.519063487648964, 0.11874538834118609, "......"),
         (8.742075606132858, 0.11866412878525429, "......"),
         (7.053127233943087, 0.1189241832227168, "......"),
         (8.99324423179678, 0.11940331219844147, ".....B"),
         (2.741797408420098, 0.11959591043958667, "......"),
         (13.237325304290543, 0.11907684665112148, "......"),
         (5.255308219697326, 0.08722655389435885, "TT...."),
         (4.374891136772931, 0.08816238863073353, "......"),
         (4.58325660682749, 0.08903261951867888, "......"),
         (-1.5956437111453852, 0.08773046561591898, "......"),
         (10.678203699881124, 0.08716031452977266, "......"),
         (7.35537123746326, 0.08815345608238431, "......"),
         (13.970848868107943, 0.08743334931223859, "......"),
         (5.216328606009483, 0.12384634203845005, "TT...."),
         (-0.13436037837527692, 0.124926482329479, "......"),
         (2.1001744181849062, 0.12621913647704325, "......"),
         (3.2140964344871463, 0.1252076536068888, "......"),
         (-1.0296235370879003, 0.12265463193478766, "......"),
         (3.349324496484769, 0.12066362089785929, "......"),
         (5.485832158681529, 0.11980958614015444, "......")],
    ),
}
# the hashes are of MuJoCo 4.1.0's arithmetic on x86-64 (where they were recorded)
SAME_BUILD = mujoco.__version__ == "4.1.0" and platform.machine() in ("x86_64", "AMD64")


@pytest.mark.parametrize("case", sorted(REFERENCE))
def test_cpu_rollouts_match_the_reference(case):
    args, kw, digest, rows = REFERENCE[case]
    got_digest, got = summarize(*args, **kw)
    assert [r[2] for r in got] == [r[2] for r in rows]
    # loose enough for another CPU's or build's rounding over 30 contact-rich steps, tight enough
    # for any change of what a step computes (those move the sums by 1e-3 or more)
    np.testing.assert_allclose(np.array([r[:2] for r in got]), np.array([r[:2] for r in rows]), rtol=1e-6, atol=1e-6)
    if SAME_BUILD:
        assert got_digest == digest, "not bit for bit the observations recorded before the refactor"


# ------------------------------------------------------------------------------ episode boundaries
def boundaries(env, steps, rng_seed=0):
    """Per step of a rollout whose envs' episodes are out of phase (env 0 reset by mask after the
    first step): the truncation flags, the info keys, the final-observation mask and whether
    each env's last action is zero (a reset step's), as plain lists; the observations."""
    n = env.num_envs
    u = env.unwrapped
    np_ = u.xp.to_numpy
    rng = np.random.default_rng(rng_seed)
    env.reset(seed=5)
    acts = rng.uniform(-1, 1, (steps + 1, n, 8)).astype(np.float32)
    env.step(u.xp.actions(acts[0]))
    env.reset(options={"reset_mask": np.arange(n) == 0})
    rec, obs_all, final_all = [], [], []
    for t in range(steps):
        obs, rew, term, trunc, info = env.step(u.xp.actions(acts[t + 1]))
        final = info.get("_final_obs")
        rec.append((np_(trunc).tolist(), np_(term).tolist(), sorted(k for k in info if k != "physics_reset"
                    and k != "_physics_reset"), None if final is None else np_(final).tolist(),
                    (np_(obs)[:, -8:] == 0).all(axis=1).tolist(), float(np_(rew).sum())))
        obs_all.append(np_(obs))
        final_all.append(None if final is None else np_(info["final_obs"]))
        assert u._mirror_matches()
    return rec, np.stack(obs_all), final_all


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_cpu_episode_boundaries(mode):
    """Out-of-phase episodes (max 3 steps): each env truncates at its own step; NextStep resets it
    on the next step (action ignored, last action zero), SameStep at once with ``final_obs``."""
    env = gym.make_vec("FrankaPushButton-v0", num_envs=2, max_episode_steps=3, autoreset_mode=mode)
    rec, _, _ = boundaries(env, 7)
    trunc = [r[0] for r in rec]
    zero_last_action = [r[4] for r in rec]
    # clocks before the first step: env 0 at 0 (reset by mask), env 1 at 1
    if mode == "NextStep":  # a truncated env's next step is its reset step (not counted)
        assert trunc == [[False, False], [False, True], [True, False], [False, False], [False, False],
                         [False, True], [True, False]]
        assert zero_last_action[2] == [False, True] and zero_last_action[3] == [True, False]
        assert zero_last_action[:2] == zero_last_action[4:6] == [[False, False]] * 2
        assert all(r[3] is None and "final_obs" not in r[2] for r in rec)
    else:  # reset at once: the observation is already the next episode's, final_obs in info
        assert trunc == [[False, False], [False, True], [True, False], [False, False], [False, True],
                         [True, False], [False, False]]
        for r in rec:
            assert r[3] == (r[0] if any(r[0]) else None)
            assert r[4] == r[0]
            assert ("final_info" in r[2]) == any(r[0])
    assert all(r[1] == [False, False] and r[5] == 0.0 for r in rec)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_warp_episode_boundaries_match_cpu(mode):
    """The same autoreset on the warp physics (warp's CPU device): the same truncations, info
    keys, final-observation masks and reset steps as the CPU backend, observations within the
    float32 tolerance of tests/test_warp_backend.py."""
    pytest.importorskip("mujoco_warp")
    torch = pytest.importorskip("torch")
    kw = dict(num_envs=2, max_episode_steps=2, autoreset_mode=mode)
    w = FrankaVectorEnv("FrankaOpenDrawer-v0", backend="warp", device="cpu", **kw)  # no subclass needed
    c = gym.make_vec("FrankaOpenDrawer-v0", **kw)
    assert isinstance(w.physics, WarpPhysics) and w._qpos is w.physics._qpos
    assert w.metadata["backend"] == "warp" and w.metadata["device"] == "cpu"
    rec_w, obs_w, fin_w = boundaries(w, 4)
    rec_c, obs_c, fin_c = boundaries(c, 4)
    assert rec_w == rec_c
    assert any(any(r[0]) for r in rec_w)
    # all but the gripper-centre position (obs 15:18) within the float32 tolerance. That one can
    # be a physics substep (a few mm) apart here, as before the physics were split out: on warp,
    # a step in which some worlds reset ends with ``forward`` on every world, which brings the
    # other worlds' site positions up to their current qpos, where after ``mj_step`` (either
    # backend) they lag the last substep's integration. With every world resetting together (the
    # usual case, tests/test_warp_backend.py) nothing differs.
    ee = np.zeros(obs_w.shape[-1], bool)
    ee[15:18] = True
    np.testing.assert_allclose(obs_w[..., ~ee], obs_c[..., ~ee], atol=2e-3)
    np.testing.assert_allclose(obs_w[..., ee], obs_c[..., ee], atol=1e-2)
    for a, b in zip(fin_w, fin_c):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(a[:, ~ee], b[:, ~ee], atol=2e-3)
    _, _, _, _, info = w.step(torch.zeros(2, 8))
    assert isinstance(info["physics_reset"], torch.Tensor)  # always there on warp
    w.close(), c.close()
