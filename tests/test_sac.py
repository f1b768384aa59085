"""SAC: the tanh-Gaussian log-probability, hyperparameters, target-update schedule, learning a
bandit, checkpoints, and the standalone script on the real env."""

import copy
import json
import math
import pathlib
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
torch.set_num_threads(1)  # small nets: more threads only spin on a busy 2-core machine
import sac  # noqa: E402
from sac import SAC, SACConfig, UpdatesPerTransition  # noqa: E402


def test_defaults_are_the_papers():
    c = SACConfig()
    assert (c.hidden, c.depth, c.batch_size) == (256, 3, 512)
    assert (c.actor_lr, c.critic_lr, c.alpha_lr, c.init_temperature) == (3e-4, 3e-4, 1e-4, 0.1)
    assert (c.discount, c.tau, c.target_update_every, c.grad_clip) == (0.99, 0.005, 2, 1.0)
    assert (c.log_std_min, c.log_std_max) == (-5.0, 2.0)
    agent = SAC(30, 8)
    linears = [m for m in agent.actor.net if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [256, 256, 256, 16]
    assert agent.target_entropy == -8.0 and abs(agent.alpha.item() - 0.1) < 1e-6


def test_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = sac.Actor(6, 3, 64, 2, (-5.0, 2.0))
    obs = torch.randn(256, 6)
    torch.manual_seed(1)
    action, logp, mean_action = actor(obs)
    assert action.abs().max() < 1 and mean_action.shape == (256, 3)
    mu, raw = actor.net(obs).chunk(2, -1)
    log_std = -5.0 + 3.5 * (torch.tanh(raw) + 1)
    assert log_std.min() >= -5 and log_std.max() <= 2
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform()])
    ref = dist.log_prob(action.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1)
    ok = action.abs().max(-1).values < 0.999  # away from tanh saturation, where atanh is ill-posed
    assert torch.allclose(logp[ok], ref[ok], atol=1e-3)


def test_sample_action_is_the_forward_action_with_the_same_draws():
    """Acting uses ``sample_action`` (no log-probability): the same action as ``forward`` from the
    same generator state, and the generator left where ``forward`` leaves it, so a run's random
    stream is unchanged by the shortcut."""
    torch.manual_seed(0)
    actor = sac.Actor(6, 3, 64, 2, (-5.0, 2.0))
    obs = torch.randn(17, 6)
    torch.manual_seed(5)
    ref = actor(obs)[0]
    after_ref = torch.randn(4)
    torch.manual_seed(5)
    got = actor.sample_action(obs)
    after_got = torch.randn(4)
    assert torch.equal(got, ref) and torch.equal(after_got, after_ref)
    agent = SAC(6, 3, SACConfig(hidden=64, depth=2))
    agent.actor.load_state_dict(actor.state_dict())
    torch.manual_seed(9)
    acted = agent.act(obs.numpy())
    torch.manual_seed(9)
    assert np.array_equal(acted, actor(obs)[0].detach().numpy())


def _batch(n, obs_dim=4, act_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(n, obs_dim, generator=g), "action": torch.rand(n, act_dim, generator=g) * 2 - 1,
            "reward": torch.randn(n, generator=g), "next_obs": torch.randn(n, obs_dim, generator=g),
            "terminated": torch.zeros(n, dtype=torch.bool)}


def test_grad_clip_zero_means_no_clipping():
    """``--grad-clip 0`` is documented as no clipping; a max norm of 0 passed to torch's
    clip_grad_norm_ would zero every gradient and leave the networks where they were."""
    torch.manual_seed(0)
    agent = SAC(4, 2, SACConfig(hidden=16, depth=1, grad_clip=0.0))
    before = [p.detach().clone() for p in list(agent.critic.parameters()) + list(agent.actor.parameters())]
    agent.update(_batch(64))
    after = list(agent.critic.parameters()) + list(agent.actor.parameters())
    assert all(float((p - q).abs().max()) > 0 for p, q in zip(after, before) if p.dim() > 1)


def test_target_critic_updates_every_second_step():
    agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16))
    target0 = [p.clone() for p in agent.critic_target.parameters()]
    agent.update(_batch(16))
    assert all(torch.equal(a, b) for a, b in zip(target0, agent.critic_target.parameters()))
    agent.update(_batch(16, seed=1))
    assert not all(torch.equal(a, b) for a, b in zip(target0, agent.critic_target.parameters()))
    agent.reset_critic()
    assert agent.critic_updates == 0


def test_td_profile_by_hand():
    """td_profile: the per-transition squared TD error (mean over the twin critics) of the batch,
    its mean (half the critic loss on the same noise), the share of the worst 1 %, and the r of the
    absolute error with the reward's distance from its mean; its generator leaves the global random
    stream alone."""
    agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16))
    g = torch.Generator().manual_seed(0)
    n = 400
    batch = {"obs": torch.randn(n, 4, generator=g), "action": torch.rand(n, 2, generator=g) * 2 - 1,
             "reward": torch.randn(n, generator=g), "next_obs": torch.randn(n, 4, generator=g),
             "terminated": (torch.rand(n, generator=g) < 0.1).float()}
    batch["reward"][:3] += 40.0                                  # three transitions with extreme rewards
    state = torch.get_rng_state()
    out = agent.td_profile(batch, torch.Generator().manual_seed(5))
    assert torch.equal(torch.get_rng_state(), state)             # the training's stream is untouched
    noise = torch.randn(n, 2, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        loss, _ = agent._critic_loss(batch["obs"], batch["action"], batch["reward"], batch["next_obs"],
                                     batch["terminated"], noise)
        nxt, logp, _ = agent.actor(batch["next_obs"], noise)
        tv = agent.critic_target(batch["next_obs"], nxt).min(0).values - agent.log_alpha.exp() * logp
        target = batch["reward"] + agent.cfg.discount * (1 - batch["terminated"]) * tv
        err2 = (agent.critic(batch["obs"], batch["action"]) - target).square().mean(0)
    assert float(out["td_mse"]) == pytest.approx(float(err2.mean()), rel=1e-5)
    assert float(out["td_mse"]) == pytest.approx(float(loss) / 2, rel=1e-5)
    assert float(out["td_top_share"]) == pytest.approx(float(err2.sort(descending=True).values[:4].sum() / err2.sum()),
                                                       rel=1e-5)                 # 1 % of 400 = the worst 4
    assert float(out["td_top_share"]) > 0.5                       # the three extreme rewards carry the error
    dev = (batch["reward"] - batch["reward"].mean()).abs().double()
    assert float(out["td_reward_corr"]) == pytest.approx(float(np.corrcoef(err2.sqrt().double(), dev)[0, 1]), abs=1e-6)


def test_sac_learns_a_bandit():
    """One-step task: reward -(a - target)^2, terminated, so Q needs no bootstrap."""
    torch.manual_seed(0)
    target = torch.tensor([0.5, -0.3])
    agent = SAC(4, 2, SACConfig(hidden=64, depth=2, batch_size=128, actor_lr=3e-3, critic_lr=3e-3,
                                init_temperature=0.01))
    for i in range(600):
        obs = torch.randn(128, 4)
        action = torch.rand(128, 2) * 2 - 1
        reward = -((action - target) ** 2).sum(-1)
        agent.update({"obs": obs, "action": action, "reward": reward, "next_obs": obs,
                      "terminated": torch.ones(128, dtype=torch.bool)})
    act = agent.act(np.random.default_rng(0).normal(size=(64, 4)), deterministic=True)
    assert np.abs(act.mean(0) - target.numpy()).max() < 0.15, act.mean(0)


def test_state_dict_roundtrip_and_schedule():
    a, b = SAC(4, 2, SACConfig(hidden=32)), SAC(4, 2, SACConfig(hidden=32))
    a.update(_batch(32))
    b.load_state_dict(a.state_dict())
    obs = np.random.default_rng(0).normal(size=(5, 4))
    assert np.allclose(a.act(obs, deterministic=True), b.act(obs, deterministic=True))
    assert b.num_updates == 1
    s = UpdatesPerTransition(0.5)
    assert [s.updates_for(1) for _ in range(4)] == [0, 1, 0, 1]
    assert s.updates_for(7) == 3 and abs(s.credit - 0.5) < 1e-9
    s2 = UpdatesPerTransition(0.5)
    s2.load_state_dict(s.state_dict())
    assert s2.updates_for(1) == 1


@pytest.mark.parametrize("overlap", [False, True], ids=["updates-after-step", "fast-schedule"])
def test_standalone_script_on_real_env(tmp_path, overlap):
    pytest.importorskip("franka_pref_envs")
    run = tmp_path / "sac_run"
    summary = sac.main(["--env", "FrankaOpenDrawer-v0", "--num-envs", "2", "--reward", "progress",
                        "--total-steps", "300", "--seed-steps", "100", "--eval-every", "150",
                        "--eval-episodes", "2", "--batch-size", "32", "--hidden", "32",
                        "--updates-per-step", "0.5", "--device", "cpu", "--run-dir", str(run),
                        "--no-progress-bar"] + (["--fast-schedule"] if overlap else []))
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["env_steps"] for m in lines] == [150, 300]
    assert all(0.0 <= m["success"] <= 1.0 and m["episodes"] == 2 for m in lines)
    assert 90 <= summary["sac_updates"] <= 110 and (run / "checkpoint.pt").exists()
    assert json.loads((run / "config.json").read_text())["reward"] == "progress"
    assert math.isfinite(lines[-1]["critic_loss"])
    assert summary["complete"] and summary["exit_code"] == 0 and summary["stopped_reason"] is None


def test_standalone_script_wall_clock_stop_exits_3(tmp_path, capsys):
    pytest.importorskip("franka_pref_envs")
    run = tmp_path / "sac_run"
    summary = sac.main(["--env", "FrankaOpenDrawer-v0", "--num-envs", "2", "--reward", "progress",
                        "--total-steps", "100000", "--seed-steps", "100", "--eval-episodes", "2",
                        "--hidden", "32", "--device", "cpu", "--run-dir", str(run), "--no-progress-bar",
                        "--max-wall-s", "0"])
    assert not summary["complete"] and summary["exit_code"] == sac.common.EXIT_WALL_CLOCK == 3
    assert summary["env_steps"] == 2 and "--max-wall-s 0.0 reached" in summary["stopped_reason"]
    assert [json.loads(x)["env_steps"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [2]
    assert sac.common.exit_status(summary, "sac.py") == 3
    assert "sac.py: stopped at 2 env steps" in capsys.readouterr().err


class ReferenceSAC:
    """The SAC update as it was written before the fused path: two separate critic MLPs, one
    Linear layer at a time, plain Adam, a Python loop for the Polyak step. The fused agent must
    reproduce it number for number."""

    def __init__(self, agent: SAC):
        c = agent.cfg
        self.cfg, self.target_entropy = c, agent.target_entropy
        self.actor = copy.deepcopy(agent.actor)
        dims = [agent.obs_dim + agent.act_dim] + [c.hidden] * c.depth + [1]

        def unstack(stacked, k):
            layers = []
            for i, (w, b) in enumerate(zip(stacked.weights, stacked.biases)):
                lin = torch.nn.Linear(dims[i], dims[i + 1])
                with torch.no_grad():
                    lin.weight.copy_(w[k].T)
                    lin.bias.copy_(b[k, 0])
                layers += [lin, torch.nn.ReLU()]
            return torch.nn.Sequential(*layers[:-1])

        self.q = [unstack(agent.critic.q, k) for k in range(2)]
        self.q_target = [copy.deepcopy(q) for q in self.q]
        self.log_alpha = agent.log_alpha.detach().clone().requires_grad_(True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_params = [p for q in self.q for p in q.parameters()]
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=c.critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr)
        self.updates = 0

    def update(self, batch):
        c = self.cfg
        obs, action, reward, next_obs = batch["obs"], batch["action"], batch["reward"], batch["next_obs"]
        alpha = self.log_alpha.exp()
        with torch.no_grad():
            na, nlogp, _ = self.actor(next_obs)
            x = torch.cat([next_obs, na], -1)
            tv = torch.min(self.q_target[0](x), self.q_target[1](x)).squeeze(-1) - alpha * nlogp
            tq = reward + c.discount * (1.0 - batch["terminated"].float()) * tv
        x = torch.cat([obs, action], -1)
        q1, q2 = self.q[0](x).squeeze(-1), self.q[1](x).squeeze(-1)
        loss = torch.nn.functional.mse_loss(q1, tq) + torch.nn.functional.mse_loss(q2, tq)
        self.critic_opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic_params, c.grad_clip)
        self.critic_opt.step()
        self.updates += 1
        new_a, logp, _ = self.actor(obs)
        x = torch.cat([obs, new_a], -1)
        actor_loss = (alpha.detach() * logp - torch.min(self.q[0](x), self.q[1](x)).squeeze(-1)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        alpha_loss = (self.log_alpha.exp() * (-logp.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        if self.updates % c.target_update_every == 0:
            with torch.no_grad():
                for q, qt in zip(self.q, self.q_target):
                    for p, tp in zip(q.parameters(), qt.parameters()):
                        tp.lerp_(p, c.tau)
        return loss.item(), actor_loss.item()


def test_fused_update_matches_the_reference_update():
    """Stacked twin critics + foreach clipping + Polyak by foreach + on-device sampling: the
    same numbers as the straightforward update, over several updates (same seed, same batches)."""
    torch.manual_seed(0)
    agent = SAC(6, 3, SACConfig(hidden=64, depth=3, batch_size=64))
    ref = ReferenceSAC(agent)
    for i in range(6):
        batch = _batch(64, obs_dim=6, act_dim=3, seed=i)
        torch.manual_seed(100 + i)
        info = agent.update(batch)
        torch.manual_seed(100 + i)
        critic_loss, actor_loss = ref.update(batch)
        assert float(info["critic_loss"]) == pytest.approx(critic_loss, rel=1e-5, abs=1e-6)
        assert float(info["actor_loss"]) == pytest.approx(actor_loss, rel=1e-5, abs=1e-6)
    for p, r in zip(agent.actor.parameters(), ref.actor.parameters()):
        torch.testing.assert_close(p, r, rtol=1e-5, atol=1e-6)
    for k in range(2):
        for i, lin in enumerate(m for m in ref.q[k] if isinstance(m, torch.nn.Linear)):
            torch.testing.assert_close(agent.critic.q.weights[i][k].T, lin.weight, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(agent.critic.q.biases[i][k, 0], lin.bias, rtol=1e-5, atol=1e-6)
        for i, lin in enumerate(m for m in ref.q_target[k] if isinstance(m, torch.nn.Linear)):
            torch.testing.assert_close(agent.critic_target.q.weights[i][k].T, lin.weight, rtol=1e-5, atol=1e-6)
    assert float(agent.log_alpha.detach()) == pytest.approx(float(ref.log_alpha.detach()), rel=1e-6)
    assert agent.num_updates == 6 and agent.critic_updates == 6


def test_update_from_samples_the_buffer_on_its_device():
    from replay import ReplayBuffer

    agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16))
    buf = ReplayBuffer(64, 4, 2, image_shape=None)
    b = _batch(40)
    buf.add(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])
    target0 = [p.clone() for p in agent.critic_target.parameters()]
    info = agent.update_from(buf, 5)
    assert agent.num_updates == 5 and set(info) >= {"critic_loss", "q", "actor_loss", "alpha", "entropy"}
    assert all(torch.is_tensor(v) and v.dim() == 0 for v in info.values())   # no host reads inside
    assert not all(torch.equal(a, p) for a, p in zip(target0, agent.critic_target.parameters()))
    # sampled indices stay inside the stored part, also after the ring wraps
    buf2 = ReplayBuffer(8, 4, 2, image_shape=None)
    for start in (0, 5):
        x = torch.arange(start, start + 5, dtype=torch.float32)[:, None].repeat(1, 4)
        buf2.add(x, torch.zeros(5, 2), torch.zeros(5), x, torch.zeros(5, dtype=torch.bool))
    got = buf2.sample(4096)["obs"][:, 0].unique().tolist()
    assert got == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]   # slots of ids 0, 1 were overwritten


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_queued_updates_match_updates_in_place(device):
    """queue_updates (on CUDA: the agent's own stream, CUDA graphs replayed there) + join_updates
    give the same parameters as update_from on the current stream (same seeds, same buffer)."""
    from replay import ReplayBuffer

    def trained(queued: bool):
        torch.manual_seed(0)
        agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16), device=device)
        buf = ReplayBuffer(64, 4, 2, image_shape=None, device=device)
        b = _batch(40)
        buf.add(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])
        torch.manual_seed(1)
        for n in (5, 7):          # warm-up, capture and replays (CUDA graphs on CUDA)
            info = agent.queue_updates(buf, n) if queued else agent.update_from(buf, n)
            agent.join_updates()
        return agent, {k: v.clone() for k, v in info.items()}

    (a, ia), (b, ib) = trained(False), trained(True)
    assert a.num_updates == b.num_updates == 12
    for pa, pb in zip([*a.actor.parameters(), *a.critic.parameters(), *a.critic_target.parameters()],
                      [*b.actor.parameters(), *b.critic.parameters(), *b.critic_target.parameters()]):
        assert torch.equal(pa, pb)
    assert all(torch.equal(ia[k], ib[k]) for k in ia)
    if device == "cpu":
        assert b._update_stream is None       # no streams on the CPU
    else:
        assert b._update_stream is not None


def test_compiled_update_matches_the_eager_update():
    """compile=True (losses, gradient clipping and Adam steps through torch.compile; here with the
    aot_eager backend, which traces with Dynamo and AOTAutograd but generates no kernels, so it
    runs on the CPU): the same numbers as the eager update over updates with and without the
    actor and target steps, and no recompilation once every function has been traced."""
    import torch._dynamo

    def agents():
        torch.manual_seed(0)
        return SAC(6, 3, SACConfig(hidden=32, depth=3, batch_size=32), compile=True, compile_backend="aot_eager")

    eager = SAC(6, 3, SACConfig(hidden=32, depth=3, batch_size=32)) if torch.manual_seed(0) else None
    compiled = agents()
    assert compiled.compiled and compiled.compiled_optimizer and not eager.compiled
    assert all(g["foreach"] for g in compiled.critic_opt.param_groups)      # the implementation inductor fuses
    torch._dynamo.reset()
    frames = []
    for i in range(6):
        batch = _batch(32, obs_dim=6, act_dim=3, seed=i)
        out = []
        for agent in (eager, compiled):
            torch.manual_seed(100 + i)
            out.append({k: float(v) for k, v in agent.update(batch).items()})
        assert out[1] == pytest.approx(out[0], rel=1e-5, abs=1e-5)
        frames.append(torch._dynamo.utils.counters["stats"]["unique_graphs"])
    assert frames[-1] == frames[2] > 0          # updates 1-2 traced everything; nothing since
    for p, r in zip([*compiled.actor.parameters(), *compiled.critic.parameters(), *compiled.critic_target.parameters()],
                    [*eager.actor.parameters(), *eager.critic.parameters(), *eager.critic_target.parameters()]):
        torch.testing.assert_close(p, r, rtol=1e-5, atol=1e-6)
    # a checkpoint of the compiled agent loads into an eager one (and back) keeping each one's Adam
    eager.load_state_dict(compiled.state_dict())
    assert not any(g["foreach"] for g in eager.critic_opt.param_groups)
    compiled.load_state_dict(eager.state_dict())
    assert all(g["foreach"] for g in compiled.critic_opt.param_groups)
    torch.manual_seed(7)
    a = float(eager.update(_batch(32, obs_dim=6, act_dim=3, seed=9))["critic_loss"])
    torch.manual_seed(7)
    assert float(compiled.update(_batch(32, obs_dim=6, act_dim=3, seed=9))["critic_loss"]) == pytest.approx(a, rel=1e-5)
    # compile_optimizer off: the losses compiled, the optimiser steps eager
    torch.manual_seed(0)
    partial = SAC(6, 3, SACConfig(hidden=32), compile=True, compile_optimizer=False, compile_backend="aot_eager")
    assert partial.compiled and not partial.compiled_optimizer
    assert partial._critic_step_fn == partial._critic_opt_step


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_compiled_optimizer_on_cuda_matches_the_fused_adam_path():
    """On CUDA, inductor's kernels for clipping + foreach Adam inside the captured update: the same
    training as torch's fused Adam kernel (compile_optimizer off), to float32 rounding."""
    from replay import ReplayBuffer

    def trained(compile_optimizer: bool):
        torch.manual_seed(0)
        agent = SAC(6, 3, SACConfig(hidden=32, batch_size=64), device="cuda", compile=True,
                    compile_optimizer=compile_optimizer)
        buf = ReplayBuffer(256, 6, 3, image_shape=None, device="cuda")
        b = _batch(200, obs_dim=6, act_dim=3)
        buf.add(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])
        torch.manual_seed(1)
        for n in (5, 20):            # eager warm-up, capture, replays
            info = agent.update_from(buf, n)
        torch.cuda.synchronize()
        return agent, {k: float(v) for k, v in info.items()}

    (a, ia), (b, ib) = trained(True), trained(False)
    assert a.compiled_optimizer and not b.compiled_optimizer and a.num_updates == b.num_updates == 25
    assert ia == pytest.approx(ib, rel=1e-3, abs=1e-4)
    for pa, pb in zip([*a.actor.parameters(), *a.critic.parameters(), *a.critic_target.parameters()],
                      [*b.actor.parameters(), *b.critic.parameters(), *b.critic_target.parameters()]):
        torch.testing.assert_close(pa, pb, rtol=1e-3, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_queued_updates_run_on_a_stream_of_the_asked_priority():
    from replay import ReplayBuffer

    buf = ReplayBuffer(64, 4, 2, image_shape=None, device="cuda")
    b = _batch(40)
    buf.add(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])
    import fast

    got = []
    for prio in (0, fast.high_stream_priority()):
        agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16), device="cuda", stream_priority=prio, compile=False)
        agent.queue_updates(buf, 2)
        agent.join_updates()
        got.append(agent._update_stream.priority)
    assert got[0] == 0 and got[1] < 0          # clamped to the highest priority torch offers


def test_compile_mode_is_checked():
    """SpeedConfig.compile_mode names one of torch.compile's modes (compiling itself happens on CUDA only)."""
    agent = SAC(4, 2, SACConfig(hidden=16), compile=True, compile_mode="max-autotune-no-cudagraphs")
    assert not agent.compiled                     # the CPU runs the eager functions
    with pytest.raises(ValueError, match="compile_mode"):
        SAC(4, 2, SACConfig(hidden=16), compile=True, compile_mode="fastest")


def test_layer_norm_critic_matches_per_member_layer_norm_mlps_and_bounds_q():
    """``--critic-norm layer``: each member is Linear -> LayerNorm -> ReLU per hidden layer, then
    Linear; the stacked forward equals that member by member, its gains and shifts learn, it
    survives a checkpoint, and Q stays bounded however far the input lies from the data."""
    torch.manual_seed(0)
    agent = SAC(4, 2, SACConfig(hidden=32, depth=2, batch_size=16, critic_norm="layer"))
    stacked = agent.critic.q
    assert len(stacked.norm_gains) == 2 and stacked.norm_gains[0].shape == (2, 1, 32)
    with torch.no_grad():                       # non-trivial gains and shifts
        for g, s in zip(stacked.norm_gains, stacked.norm_shifts):
            g.uniform_(0.5, 1.5)
            s.uniform_(-0.2, 0.2)
    x = torch.randn(9, 6)
    out = stacked(x)
    for k in range(2):
        h = x
        for i in range(3):
            h = h @ stacked.weights[i][k] + stacked.biases[i][k, 0]
            if i < 2:
                h = torch.nn.functional.layer_norm(h, (32,), stacked.norm_gains[i][k, 0], stacked.norm_shifts[i][k, 0])
                h = torch.relu(h)
        torch.testing.assert_close(out[k], h, rtol=1e-5, atol=1e-5)
    # without the option the critic has no norm parameters (checkpoints of earlier runs load)
    assert len(SAC(4, 2, SACConfig(hidden=32, depth=2)).critic.q.norm_gains) == 0
    before = [p.clone() for p in stacked.norm_gains.parameters()]
    for i in range(3):
        agent.update(_batch(16, seed=i))
    assert any(not torch.equal(a, b) for a, b in zip(before, stacked.norm_gains.parameters()))
    other = SAC(4, 2, SACConfig(hidden=32, depth=2, critic_norm="layer"))
    other.load_state_dict(agent.state_dict())
    obs, act = torch.randn(5, 4), torch.rand(5, 2) * 2 - 1
    torch.testing.assert_close(other.critic(obs, act), agent.critic(obs, act))
    # the last layer sees normalised features: |Q| <= sum |w_out| * max feature + |b_out|
    far = torch.randn(5, 4) * 1e6
    with torch.no_grad():
            bound = max(float(stacked.weights[2][k].abs().sum() * (stacked.norm_gains[1][k].abs().max() * math.sqrt(32)
                    + stacked.norm_shifts[1][k].abs().max()) + stacked.biases[2][k].abs().max()) for k in range(2))
    assert agent.critic(far, act).abs().max() <= bound
    plain = SAC(4, 2, SACConfig(hidden=32, depth=2))
    assert plain.critic(far, act).abs().max() > 1e3 * bound     # the plain critic extrapolates linearly


def test_critic_norm_flag_reaches_the_agent():
    args = sac.parse_args(["--env", "FrankaPushButton-v0", "--critic-norm", "layer"])
    assert sac.sac_config_from_args(args).critic_norm == "layer"
    assert sac.sac_config_from_args(sac.parse_args(["--env", "FrankaPushButton-v0"])).critic_norm == "none"


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_act_on_host_acts_with_the_weights_of_two_publishes_ago(device):
    """``act_on_host``: numpy observations are acted on by a host copy of the actor holding the
    weights the updates published two calls of ``update_from`` ago (the newest after the first;
    the current ones before any), with the same random draws as the actor itself would make."""
    from replay import ReplayBuffer

    torch.manual_seed(0)
    agent = SAC(4, 2, SACConfig(hidden=32, batch_size=16), device=device, act_on_host=True)
    buf = ReplayBuffer(64, 4, 2, image_shape=None, device=device)
    b = _batch(40)
    buf.add(b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"])
    obs = np.random.default_rng(0).standard_normal((3, 4)).astype(np.float32)
    ref = sac.Actor(4, 2, 32, 3, (-5.0, 2.0))

    def snapshot():
        return {k: v.detach().cpu().clone() for k, v in agent.actor.state_dict().items()}

    def check(weights):
        ref.load_state_dict(weights)
        for deterministic in (False, True):
            torch.manual_seed(7)
            got = agent.act(obs, deterministic=deterministic)
            torch.manual_seed(7)
            with torch.no_grad():
                o = torch.as_tensor(obs)
                want = (ref.mean_action(o) if deterministic else ref(o)[0]).numpy()
            assert isinstance(got, np.ndarray) and got.shape == (3, 2)
            np.testing.assert_array_equal(got, want)

    w = [snapshot()]
    check(w[0])                                   # nothing published: the current weights
    agent.update_from(buf, 0)                     # no update, no publish
    check(w[0])
    for n in (1, 2, 1, 3):
        agent.update_from(buf, n)
        agent.join_updates()
        w.append(snapshot())
        check(w[-1] if len(w) == 2 else w[-2])    # one publish: it; then the second-newest
    assert not all(torch.equal(w[1][k], w[-1][k]) for k in w[1])   # the weights did move
    # tensor observations (the GPU env path) use the actor on the device, as without the option
    t = torch.as_tensor(obs, device=device)
    torch.manual_seed(3)
    got = agent.act(t)
    torch.manual_seed(3)
    with torch.no_grad():
        want = agent.actor(t)[0]
    assert torch.is_tensor(got) and torch.equal(got, want)
    # a loaded checkpoint replaces the weights: the published ones are forgotten
    other = SAC(4, 2, SACConfig(hidden=32, batch_size=16), device=device)
    agent.load_state_dict(other.state_dict())
    check({k: v.detach().cpu() for k, v in other.actor.state_dict().items()})
    # without the option numpy observations use the device actor too
    plain = SAC(4, 2, SACConfig(hidden=32, batch_size=16), device=device)
    assert not plain.act_on_host and not hasattr(plain, "_host_actor")
