"""gymnasium's own vector video recorder works on the envs (render() follows gymnasium's vector
convention): it writes an mp4 of the tiled frames of every env."""

import gymnasium as gym
import numpy as np
import pytest

import franka_pref_envs

moviepy = pytest.importorskip("moviepy")

N, STEPS = 4, 8


def test_record_video_of_a_vector_env(tmp_path):
    from gymnasium.wrappers.vector import RecordVideo
    from moviepy import VideoFileClip

    env = RecordVideo(gym.make_vec("FrankaPushButton-v0", num_envs=N, render_mode="rgb_array",
                                   max_episode_steps=STEPS), str(tmp_path))
    env.reset(seed=0)
    first = franka_pref_envs.tile_images(env.unwrapped.render_batch())  # 2 x 2 tiles of 128 px
    rng = np.random.default_rng(0)
    for _ in range(STEPS):
        env.step(rng.uniform(-1, 1, (N, 8)).astype(np.float32))
    env.close()  # the first episode ends with the truncation; close() saves what was recorded

    videos = sorted(tmp_path.glob("*.mp4"))
    assert videos and videos[0].name == "rl-video-episode-0.mp4", [p.name for p in tmp_path.iterdir()]
    clip = VideoFileClip(str(videos[0]))
    try:
        frames = np.stack(list(clip.iter_frames()))
        assert tuple(clip.size) == (256, 256)
        assert clip.fps == env.unwrapped.metadata["render_fps"]
    finally:
        clip.close()
    assert len(frames) == STEPS + 1  # the reset frame and one per step
    # the video shows the envs' frames (up to the codec's loss), and the arm moving in them
    assert np.abs(frames[0].astype(int) - first.astype(int)).mean() < 6.0
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 1.0
