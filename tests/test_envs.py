"""The vector-env contract (docs/environments.md), on the real MuJoCo simulation (CPU backend)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import franka_pref_envs
from franka_pref_envs import experts
from franka_pref_envs.tasks import TASK_IDS

N = 3


@pytest.fixture(params=TASK_IDS)
def task_id(request):
    return request.param


def make(task_id, n=N, **kw):
    return gym.make_vec(task_id, num_envs=n, **kw)


def test_registered_with_both_entry_points():
    for tid in TASK_IDS:
        spec = gym.spec(tid)
        assert spec.entry_point is not None and spec.vector_entry_point is not None
        assert spec.max_episode_steps == franka_pref_envs.tasks.EPISODE_STEPS


def test_check_env_single(task_id):
    env = gym.make(task_id, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=1)
    assert isinstance(info["success"], (bool, np.bool_)) and 0.0 <= info["progress"] <= 1.0
    frame = env.render()
    assert frame.shape == (128, 128, 3) and frame.dtype == np.uint8
    env.close()


def test_single_env_truncates_at_registered_length():
    env = gym.make("FrankaOpenDrawer-v0", max_episode_steps=4)
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[3] for _ in range(4)]
    assert flags == [False, False, False, True]
    env.close()


def test_spaces_dtypes_and_reward_free(task_id):
    env = make(task_id)
    assert env.single_action_space == gym.spaces.Box(-1, 1, (8,), np.float32)
    assert env.action_space.shape == (N, 8)
    assert env.single_observation_space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs.shape == (N,) + env.single_observation_space.shape and obs.dtype == np.float32
    assert info["success"].shape == (N,) and info["success"].dtype == bool
    assert info["progress"].shape == (N,)
    assert not info["success"].any(), "no task may start solved"
    assert (info["progress"] >= 0).all() and (info["progress"] < 0.5).all()
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and np.all(rew == 0) and not term.any() and not trunc.any()
    assert np.isfinite(obs).all()
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert isinstance(env.unwrapped.goal_phrase, str) and env.unwrapped.goal_phrase
    env.close()


def test_observation_holds_last_action():
    env = make("FrankaOpenDrawer-v0")
    env.reset(seed=0)
    a = np.random.default_rng(0).uniform(-1, 1, (N, 8)).astype(np.float32)
    obs, *_ = env.step(a)
    np.testing.assert_allclose(obs[:, -8:], a, atol=1e-6)
    env.close()


def rollout(env, actions, seed):
    obs0, _ = env.reset(seed=seed)
    out = [obs0]
    for a in actions:
        out.append(env.step(a)[0])
    return np.stack(out)


def test_seeding_same_seed_same_trajectory_and_envs_differ():
    acts = np.random.default_rng(1).uniform(-1, 1, (10, 4, 8)).astype(np.float32)
    e1, e2 = make("FrankaSoccer-v0", 4), make("FrankaSoccer-v0", 4)
    t1, t2 = rollout(e1, acts, seed=7), rollout(e2, acts, seed=7)
    np.testing.assert_array_equal(t1, t2)
    # envs in one batch start from different states; another seed gives other states
    assert len({tuple(np.round(o, 6)) for o in t1[0]}) == 4
    t3 = rollout(e1, acts, seed=8)
    assert not np.allclose(t1[0], t3[0])
    # reset without a seed continues the env's random stream: a new initial state
    o_next, _ = e1.reset()
    assert not np.allclose(o_next, t3[0])
    e1.close(), e2.close()


def test_next_step_autoreset_and_final_observation():
    env = make("FrankaOpenDrawer-v0", 2, max_episode_steps=3)
    env.reset(seed=0)
    a = np.full((2, 8), 0.3, np.float32)
    for t in range(3):
        obs, _, term, trunc, info = env.step(a)
    assert trunc.all() and not term.any()
    final = obs.copy()
    # the final observation is the true last state: the last action is in it
    np.testing.assert_allclose(final[:, -8:], a)
    # next step is the reset step: the action is ignored, a fresh first observation comes back
    obs, _, term, trunc, info = env.step(np.full((2, 8), -0.9, np.float32))
    assert not trunc.any() and not term.any()
    np.testing.assert_array_equal(obs[:, -8:], 0.0)
    assert not np.allclose(obs, final)
    obs, _, _, trunc, _ = env.step(a)
    assert not trunc.any()
    env.close()


def test_same_step_autoreset_final_obs_in_info():
    env = make("FrankaOpenDrawer-v0", 2, max_episode_steps=2, autoreset_mode="SameStep")
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    env.reset(seed=0)
    a = np.full((2, 8), 0.5, np.float32)
    env.step(a)
    obs, _, _, trunc, info = env.step(a)
    assert trunc.all() and info["_final_obs"].all()
    np.testing.assert_allclose(info["final_obs"][:, -8:], a)
    np.testing.assert_array_equal(obs[:, -8:], 0.0)  # already the next episode
    assert "success" in info["final_info"]
    env.close()


def test_disabled_autoreset_with_reset_mask():
    env = make("FrankaOpenDrawer-v0", 3, max_episode_steps=2, autoreset_mode=AutoresetMode.DISABLED)
    env.reset(seed=0)
    a = np.full((3, 8), 0.5, np.float32)
    env.step(a)
    obs, *_ = env.step(a)
    obs2, _ = env.reset(options={"reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(obs2[0, -8:], 0.0)
    np.testing.assert_array_equal(obs2[1:], obs[1:])
    env.close()


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        ({"num_envs": 0}, ValueError, "num_envs"),
        ({"num_envs": 2, "colour": "red"}, TypeError, "colour"),
        ({"num_envs": 2, "render_mode": "human"}, ValueError, "render_mode"),
        ({"num_envs": 2, "autoreset_mode": "sometimes"}, ValueError, "autoreset_mode"),
        ({"num_envs": 2, "width": 0}, ValueError, "width"),
        ({"num_envs": 2, "backend": "bullet"}, ValueError, "backend"),
    ],
)
def test_bad_construction(kwargs, exc, words):
    with pytest.raises(exc, match=words):
        gym.make_vec("FrankaSoccer-v0", **kwargs)


def test_unknown_task_name():
    with pytest.raises(ValueError, match="unknown task"):
        franka_pref_envs.get_task("FrankaJuggle-v0")


def test_bad_actions():
    env = make("FrankaSweepInto-v0", 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 8)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 8\)"):
        env.step(np.zeros((2, 7)))
    with pytest.raises(ValueError, match=r"shape \(2, 8\)"):
        env.step(np.zeros(8))
    bad = np.zeros((2, 8))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf \(envs \[1\]\)"):
        env.step(bad)
    bad[1, 3] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(bad)
    env.close()
    single = gym.make("FrankaSweepInto-v0")
    single.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        single.step(np.zeros(3))


def test_physics_blowup_resets_only_that_env():
    """A non-finite state puts that env back in the initial state of its current episode (same
    goal, at rest); its episode clock runs on, so it truncates with the others."""
    env, ref = make("FrankaOpenDrawer-v0", 3, max_episode_steps=8), make("FrankaOpenDrawer-v0", 3, max_episode_steps=8)
    env.reset(seed=0)
    ref.reset(seed=0)
    venv = env.unwrapped
    q0 = np.stack([d.qpos.copy() for d in venv._datas])
    goal0 = venv._goal.copy()
    a = np.full((3, 8), 0.4, np.float32)
    for _ in range(5):
        env.step(a)
        ref.step(a)
    venv._datas[1].qvel[0] = np.nan  # inject a non-finite state into env 1
    obs, _, term, trunc, info = env.step(a)
    obs_ref = ref.step(a)[0]
    assert info["physics_reset"].tolist() == [False, True, False]
    assert info["_physics_reset"].tolist() == [False, True, False]
    assert np.isfinite(obs).all()
    assert venv._elapsed.tolist() == [6, 6, 6]  # the episode clock runs on
    np.testing.assert_array_equal(venv._datas[1].qpos, q0[1])  # its episode's initial state
    np.testing.assert_array_equal(venv._datas[1].qvel, 0.0)
    np.testing.assert_array_equal(venv._goal, goal0)
    np.testing.assert_array_equal(obs[1, -8:], 0.0)
    assert not term.any() and not trunc.any()
    # the other envs went on undisturbed (as in an env without the blow-up)
    np.testing.assert_array_equal(obs[[0, 2]], obs_ref[[0, 2]])
    obs, _, _, trunc, info = env.step(a)
    assert "physics_reset" not in info and not trunc.any()
    obs, _, _, trunc, info = env.step(a)
    assert trunc.tolist() == [True, True, True]  # all at max_episode_steps
    env.close(), ref.close()


def test_actions_map_to_joint_targets_and_back():
    env = make("FrankaOpenDrawer-v0", 2)
    venv = env.unwrapped
    a = np.random.default_rng(0).uniform(-1, 1, (2, 8)).astype(np.float32)
    a[:, 7] = [1.0, -1.0]
    q = venv.joint_targets(a.astype(np.float64))
    back = venv.actions_for(q, a[:, 7])
    inside = (q > venv._q_lo + 1e-9) & (q < venv._q_hi - 1e-9)
    np.testing.assert_allclose(back[:, :7][inside], a[:, :7][inside], atol=1e-6)
    np.testing.assert_array_equal(back[:, 7], [1.0, -1.0])


def test_position_actuators_track_without_oscillation():
    env = make("FrankaOpenDrawer-v0", 1)
    env.reset(seed=0)
    venv = env.unwrapped
    a = np.zeros((1, 8), np.float32)
    a[0, :7] = [0.3, 0.2, -0.2, 0.2, 0.3, -0.2, 0.3]
    target = venv.joint_targets(a.astype(np.float64))[0]
    errs = []
    for _ in range(30):
        env.step(a)
        errs.append(np.abs(venv._datas[0].qpos[:7] - target).max())
    assert errs[-1] < 0.01, errs[-1]          # tracks the target
    assert max(errs[15:]) < 0.02              # and stays there: no ringing
    assert np.abs(venv._datas[0].qvel[:7]).max() < 0.05
    env.close()


def test_gripper_binary_command_closes_and_opens():
    env = make("FrankaOpenDrawer-v0", 1)
    env.reset(seed=0)
    venv = env.unwrapped
    a = np.zeros((1, 8), np.float32)
    a[0, 7] = 1.0
    for _ in range(10):
        env.step(a)
    closed = venv.state().grip[0]
    a[0, 7] = -1.0
    for _ in range(10):
        env.step(a)
    opened = venv.state().grip[0]
    assert closed < 0.005 and opened > 0.035
    q = venv._datas[0].qpos
    assert abs(q[venv._finger_qadr] + q[venv._finger_qadr + 1]) < 1e-3  # fingers coupled


def test_task_functions_run_on_torch_tensors(task_id):
    """The batched task functions are written once for numpy and torch (the warp backend feeds
    them torch tensors); both give the same numbers."""
    torch = pytest.importorskip("torch")
    env = make(task_id, 4)
    env.reset(seed=2)
    for _ in range(3):
        env.step(experts.expert_action(env))
    s = env.unwrapped.state()
    t = type(s)(**{k: None if v is None else torch.as_tensor(np.asarray(v), dtype=torch.float32)
                   for k, v in vars(s).items()})
    task = env.unwrapped.task
    for fn in (task.object_obs, task.progress, task.task_progress, task.gripper_distance):
        np.testing.assert_allclose(fn(t).numpy(), np.asarray(fn(s)), atol=1e-5)
    assert fn(t).dtype == torch.float32
    assert task.success(t).numpy().tolist() == np.asarray(task.success(s)).tolist()
    env.close()
