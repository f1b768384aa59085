"""StackedSAC: K members' updates as one stacked update are each member's own SAC update (same
minibatch, same noise), per-member gradient clipping included; weights round-trip to SAC agents;
the replay-sampling path and acting."""

import pathlib
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
torch.set_num_threads(1)
from replay import ReplayBuffer  # noqa: E402
from sac import SAC, SACConfig  # noqa: E402
from stacked_sac import StackedSAC  # noqa: E402

OBS, ACT, B = 5, 2, 32


def _batch(seed: int, device="cpu") -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(B, OBS, generator=g), "action": torch.rand(B, ACT, generator=g) * 2 - 1,
            "reward": torch.randn(B, generator=g) * 3, "next_obs": torch.randn(B, OBS, generator=g),
            "terminated": torch.zeros(B)}


def _members(cfg: SACConfig, k: int) -> list[SAC]:
    agents = []
    for i in range(k):
        torch.manual_seed(100 + i)
        agents.append(SAC(OBS, ACT, cfg))
    return agents


def _stack(batches: list[dict]) -> dict:
    return {key: torch.stack([b[key] for b in batches]) for key in batches[0]}


@pytest.mark.parametrize("critic_norm,grad_clip", [("none", 1.0), ("layer", 0.05), ("none", 0.0)])
def test_stacked_update_is_each_members_own_update(critic_norm, grad_clip):
    """Three members, four updates (two target steps): after them every member's actor, critics,
    targets and temperature equal those of its own SAC given the same minibatches and noise. A
    clip of 0.05 binds on every update (the members' norms differ), so the clip is per member."""
    cfg = SACConfig(hidden=32, depth=2, critic_norm=critic_norm, grad_clip=grad_clip)
    k = 3
    agents = _members(cfg, k)
    stacked = StackedSAC(k, OBS, ACT, cfg)
    for i, a in enumerate(agents):
        stacked.load_member(i, a)
    for step in range(4):
        batches = [_batch(10 * step + i) for i in range(k)]
        noise_next, noise = [], []
        for i, a in enumerate(agents):
            torch.manual_seed(1000 * step + i)    # SAC._update_step draws noise_next, then noise
            noise_next.append(torch.randn(B, ACT))
            noise.append(torch.randn(B, ACT))
            torch.manual_seed(1000 * step + i)
            a.update(batches[i])
        info = stacked.update(_stack(batches), torch.stack(noise_next), torch.stack(noise))
    for i, a in enumerate(agents):
        ref = SAC(OBS, ACT, cfg)
        stacked.member_into(i, ref)
        for name, mine, theirs in (("actor", ref.actor, a.actor), ("critic", ref.critic, a.critic),
                                   ("target", ref.critic_target, a.critic_target)):
            for p, q in zip(mine.parameters(), theirs.parameters()):
                assert torch.allclose(p, q, atol=2e-5, rtol=1e-4), (name, i)
        assert torch.allclose(ref.log_alpha, a.log_alpha, atol=1e-6)
        assert float(info["critic_loss"][i]) == pytest.approx(float(a.info["critic_loss"]), rel=1e-4)
        assert float(info["entropy"][i]) == pytest.approx(float(a.info["entropy"]), rel=1e-4)
    assert stacked.num_updates == 4 and stacked.critic_updates == 4
    # the members did move apart from one another (the test is not of k identical agents)
    assert not torch.allclose(stacked.actor.weights[0][0], stacked.actor.weights[0][1])


def test_weights_round_trip_and_shapes_are_checked():
    cfg = SACConfig(hidden=16, depth=1)
    a, b = _members(cfg, 2)
    stacked = StackedSAC(2, OBS, ACT, cfg)
    stacked.load_member(1, a)
    stacked.member_into(1, b)
    for p, q in zip(list(a.actor.parameters()) + list(a.critic.parameters()),
                    list(b.actor.parameters()) + list(b.critic.parameters())):
        assert torch.equal(p, q)
    with pytest.raises(ValueError, match="shape"):
        stacked.load_member(0, SAC(OBS, ACT, SACConfig(hidden=8, depth=1)))
    with pytest.raises(ValueError):
        StackedSAC(0, OBS, ACT, cfg)


def test_update_from_samples_each_members_buffer_and_act_matches_the_member():
    """``update_from`` draws member k's minibatch from buffer k: a member whose buffer holds
    only zero rewards and one whose rewards are 10 end with Q estimates far apart. ``act`` of a
    member is its own SAC's action (deterministic: tanh of the mean; sampled: the same draw)."""
    cfg = SACConfig(hidden=16, depth=1, batch_size=16, critic_lr=3e-3)
    stacked = StackedSAC(2, OBS, ACT, cfg)
    buffers = []
    for reward in (0.0, 10.0):
        buf = ReplayBuffer(200, OBS, ACT, image_shape=None)
        n = 100
        buf.add(np.random.randn(n, OBS).astype(np.float32), np.zeros((n, ACT), np.float32),
                      np.full(n, reward, np.float32), np.random.randn(n, OBS).astype(np.float32),
                      np.zeros(n, bool))
        buffers.append(buf)
    info = stacked.update_from(buffers, 100)
    assert stacked.num_updates == 100
    assert float(info["q"][1]) > float(info["q"][0]) + 1.0
    with pytest.raises(ValueError, match="buffers"):
        stacked.update_from(buffers[:1], 1)
    agent = SAC(OBS, ACT, cfg)
    stacked.member_into(1, agent)
    obs = np.random.randn(7, OBS).astype(np.float32)
    assert np.allclose(stacked.act(1, obs, deterministic=True), agent.act(obs, deterministic=True), atol=1e-6)
    torch.manual_seed(4)
    got = stacked.act(1, obs)
    torch.manual_seed(4)
    assert np.allclose(got, agent.act(obs), atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_stacked_update_through_cuda_graphs_matches_eager():
    cfg = SACConfig(hidden=32, depth=2, batch_size=64)
    torch.manual_seed(0)
    graphed = StackedSAC(2, OBS, ACT, cfg, device="cuda")
    eager = StackedSAC(2, OBS, ACT, cfg, device="cuda", speed=None)
    eager.cuda_graphs, eager._graphs = False, None
    for mine, theirs in ((graphed.actor, eager.actor), (graphed.critic, eager.critic),
                         (graphed.critic_target, eager.critic_target)):
        theirs.load_state_dict(mine.state_dict())
    buffers = []
    for reward in (0.0, 1.0):
        buf = ReplayBuffer(500, OBS, ACT, image_shape=None, device="cuda")
        buf.add(np.random.randn(300, OBS).astype(np.float32), np.zeros((300, ACT), np.float32),
                      np.full(300, reward, np.float32), np.random.randn(300, OBS).astype(np.float32),
                      np.zeros(300, bool))
        buffers.append(buf)
    torch.manual_seed(1)
    graphed.update_from(buffers, 12)
    torch.manual_seed(1)
    eager.update_from(buffers, 12)
    for p, q in zip(graphed.critic.parameters(), eager.critic.parameters()):
        assert torch.allclose(p, q, atol=1e-4)
