"""Every task is solvable: its scripted expert succeeds in >= 90% of 20 seeded episodes within
60% of an episode (75 of 125 control steps)."""

import gymnasium as gym
import numpy as np
import pytest

from franka_pref_envs import experts
from franka_pref_envs.tasks import EPISODE_STEPS, TASK_IDS

EPISODES = 20
LIMIT = int(0.6 * EPISODE_STEPS)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_expert_solves_task(task_id):
    env = gym.make_vec(task_id, num_envs=EPISODES)
    obs, info = env.reset(seed=123)
    assert not info["success"].any()
    solved = np.zeros(EPISODES, bool)
    start_progress = info["progress"].copy()
    start_view = env.unwrapped.visible_state()
    s = env.unwrapped.state()
    np.testing.assert_allclose(start_view["gripper_distance"], np.linalg.norm(s.ee - s.site_pos[:, 0], axis=1))
    assert start_view["gripper_distance"].min() > 0.1          # the arm starts away from the object
    assert (start_view["task_progress"] < start_progress).all()  # the reach term is taken out
    for _ in range(LIMIT):
        obs, _, _, trunc, info = env.step(experts.expert_action(env))
        assert not trunc.any()
        solved |= info["success"]
        if solved.all():
            break
    assert solved.mean() >= 0.9, f"{task_id}: expert solved {solved.sum()}/{EPISODES}"
    # progress is privileged shaping: it must end higher than it started and reach 1 on success
    assert info["progress"][info["success"]].min(initial=1.0) > 0.95
    assert info["progress"].mean() > start_progress.mean() + 0.3
    # the object's part: what the visible oracle reads; near 1 where solved, whatever the gripper does
    view = env.unwrapped.visible_state()
    assert view["task_progress"][info["success"]].min(initial=1.0) > 0.9
    assert view["gripper_distance"][info["success"]].max(initial=0.0) < 0.25   # Soccer: the ball rolled on
    env.close()


def test_expert_accepts_single_env():
    env = gym.make("FrankaOpenDrawer-v0")
    env.reset(seed=0)
    a = experts.expert_action(env)
    assert a.shape == (1, 8) and np.all(np.abs(a) <= 1)
    with pytest.raises(TypeError, match="Franka vector env"):
        experts.expert_action(object())
