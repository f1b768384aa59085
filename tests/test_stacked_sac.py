"""StackedSAC: K members' updates as one stacked update are each member's own SAC update (same
minibatch, same noise), per-member gradient clipping included; weights round-trip to SAC agents;
the replay-sampling path and acting."""

import copy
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


# -- the group's coordinator (StackedUpdates) and its member facades
from stacked_sac import StackedUpdates  # noqa: E402


def _filled(reward: float, n: int = 120) -> ReplayBuffer:
    buf = ReplayBuffer(200, OBS, ACT, image_shape=None)
    g = np.random.default_rng(int(reward * 10) + 1)
    buf.add(g.standard_normal((n, OBS)).astype(np.float32), np.zeros((n, ACT), np.float32),
            np.full(n, reward, np.float32), g.standard_normal((n, OBS)).astype(np.float32), np.zeros(n, bool))
    return buf


def _coordinated(cfg: SACConfig, k: int = 2):
    agents = _members(cfg, k)
    start = [(copy.deepcopy(a.actor.state_dict()), copy.deepcopy(a.critic.state_dict())) for a in agents]
    updates = StackedUpdates(agents)
    return agents, updates, [updates.member(i) for i in range(k)], start


def test_members_updates_run_as_one_stacked_round_once_every_member_has_asked():
    cfg = SACConfig(hidden=16, depth=1, batch_size=16)
    agents, updates, members, start = _coordinated(cfg)
    ref = StackedSAC(2, OBS, ACT, cfg)
    for i, a in enumerate(_members(cfg, 2)):
        ref.load_member(i, a)
    bufs = [_filled(0.0), _filled(1.0)]
    before = agents[0].actor.net[0].weight.clone()
    members[0].queue_updates(bufs[0], 3)
    assert agents[0].num_updates == 0 and torch.equal(agents[0].actor.net[0].weight, before)   # deferred
    torch.manual_seed(7)
    members[1].queue_updates(bufs[1], 3)                                                       # the round
    torch.manual_seed(7)
    ref.update_from(bufs, 3)
    assert [a.num_updates for a in agents] == [3, 3] and updates.rounds == 1
    for i, a in enumerate(agents):   # the members' own networks are the stacked slices
        probe = SAC(OBS, ACT, cfg)
        ref.member_into(i, probe)
        for p, q in zip(list(a.actor.parameters()) + list(a.critic.parameters()) + list(a.critic_target.parameters()),
                        list(probe.actor.parameters()) + list(probe.critic.parameters()) + list(probe.critic_target.parameters())):
            assert torch.allclose(p, q, atol=1e-6)
        assert float(a.info["critic_loss"]) == pytest.approx(float(ref.info["critic_loss"][i]))
    assert not torch.equal(agents[0].actor.net[0].weight, before)
    obs = np.zeros((3, OBS), np.float32)
    assert members[1].act(obs, deterministic=True).shape == (3, ACT)   # the SAC's own act, on the aliases
    # out of step: different counts at once
    members[0].queue_updates(bufs[0], 2)
    with pytest.raises(RuntimeError, match="out of step"):
        members[1].queue_updates(bufs[1], 5)


def test_a_member_that_leaves_no_longer_holds_the_round_and_resets_are_joint():
    cfg = SACConfig(hidden=16, depth=1, batch_size=16)
    agents, updates, members, start = _coordinated(cfg, 3)
    bufs = [_filled(0.0), _filled(1.0), _filled(2.0)]
    for i in range(3):
        members[i].update_from(bufs[i], 2)
    for i in range(3):
        members[i].reset_critic()
    assert updates.resets == {0, 1, 2}
    critic_before = agents[1].critic.q.weights[0].clone()
    assert not torch.equal(critic_before, torch.as_tensor(start[1][1]["q.weights.0"]))    # fresh weights, aliased
    assert torch.equal(updates.stacked.critic.weights[0][2:4], critic_before)
    for i in range(3):
        members[i].update_from(bufs[i], 2)
    s = updates.stacked
    assert updates.resets == set() and s.critic_updates == 2
    step = lambda opt: float(next(iter(opt.state.values()))["step"])   # noqa: E731
    assert step(s.critic_opt) == 2 and step(s.actor_opt) == 4          # the critics' Adam restarted, the actors' not
    updates.leave(2)
    members[0].update_from(bufs[0], 1)
    members[1].update_from(bufs[1], 1)
    assert [a.num_updates for a in agents] == [5, 5, 4]
    members[0].reset_critic()
    members[0].update_from(bufs[0], 1)
    with pytest.raises(RuntimeError, match="reset their critics"):
        members[1].update_from(bufs[1], 1)


def test_a_members_checkpoint_holds_its_slices_and_resumes_exactly():
    """A member's ``state_dict`` is ``SAC.state_dict``'s layout with its slices of the stacked Adam
    state; loaded into a fresh stacked group, the next round makes the same weights."""
    cfg = SACConfig(hidden=16, depth=1, batch_size=16)
    agents, updates, members, _ = _coordinated(cfg)
    bufs = [_filled(0.0), _filled(1.0)]
    for _ in range(2):
        members[0].update_from(bufs[0], 2)
        members[1].update_from(bufs[1], 2)
    states = [m.state_dict() for m in members]
    w = states[0]["actor"]["net.0.weight"]
    assert w.untyped_storage().nbytes() == w.numel() * 4          # a copy, not a view of the stack
    assert states[1]["actor_opt"]["state"][0]["exp_avg"].shape == agents[1].actor.net[0].weight.shape
    # the same SAC layout loads into a lone agent too
    lone = SAC(OBS, ACT, cfg)
    lone.load_state_dict(states[1])
    assert torch.equal(lone.actor.net[0].weight, agents[1].actor.net[0].weight)
    agents2, updates2, members2, _ = _coordinated(cfg)
    for m, st in zip(members2, states):
        m.load_state_dict(st)
    for p, q in zip(updates.stacked.critic.parameters(), updates2.stacked.critic.parameters()):
        assert torch.equal(p, q)
    for opt, opt2 in ((updates.stacked.actor_opt, updates2.stacked.actor_opt),
                      (updates.stacked.critic_opt, updates2.stacked.critic_opt)):
        for p, p2 in zip(opt.param_groups[0]["params"], opt2.param_groups[0]["params"]):
            for name in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(opt.state[p][name], opt2.state[p2][name])
    for u, ms in ((updates, members), (updates2, members2)):
        torch.manual_seed(3)
        ms[0].update_from(bufs[0], 2)
        ms[1].update_from(bufs[1], 2)
    for p, q in zip(updates.stacked.actor.parameters(), updates2.stacked.actor.parameters()):
        assert torch.allclose(p, q, atol=1e-7)
    assert agents2[0].num_updates == agents[0].num_updates == 6


def test_compiled_stacked_update_matches_the_eager_one():
    """With ``compile`` (here the aot_eager backend, which traces without generating kernels) the
    stacked losses and optimiser steps go through torch.compile as SAC's do; the update is the
    eager one's."""
    cfg = SACConfig(hidden=16, depth=1, critic_norm="layer", grad_clip=0.05)
    torch.manual_seed(0)
    eager = StackedSAC(2, OBS, ACT, cfg)
    compiled = StackedSAC(2, OBS, ACT, cfg, compile=True, compile_backend="aot_eager")
    assert compiled.compiled and compiled.compiled_optimizer and not eager.compiled
    for mine, theirs in ((eager.actor, compiled.actor), (eager.critic, compiled.critic),
                         (eager.critic_target, compiled.critic_target)):
        theirs.load_state_dict(mine.state_dict())
    for step in range(3):
        batch = _stack([_batch(50 + 2 * step), _batch(51 + 2 * step)])
        g = torch.Generator().manual_seed(step)
        nn_, n = torch.randn(2, B, ACT, generator=g), torch.randn(2, B, ACT, generator=g)
        eager.update(batch, nn_, n)
        compiled.update(batch, nn_, n)
    for p, q in zip(list(eager.actor.parameters()) + list(eager.critic.parameters()),
                    list(compiled.actor.parameters()) + list(compiled.critic.parameters())):
        assert torch.allclose(p, q, atol=1e-6)
