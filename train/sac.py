"""Soft Actor-Critic with the actor/critic of RL-VLM-F (and of the RAPID paper).

The agent (``SAC``) is used by train/rapid.py, which gives it a learned image reward. Run on its
own, this script trains on the env's *privileged* progress score as the reward: an upper bound
for the preference-learning runs and a check that SAC and the envs work together::

    python train/sac.py --env FrankaOpenDrawer-v0 --num-envs 8 --reward progress

Hyperparameters (RL-VLM-F / paper defaults, see ../shared/REFERENCES.md):
  actor and twin critics: MLPs 256 wide, 3 hidden layers, ReLU
  policy: tanh-squashed Gaussian; log-std bounded to [-5, 2] (a tanh maps the raw output
          smoothly into that interval, so the bound never kills the gradient)
  temperature: learned, init 0.1, Adam lr 1e-4, target entropy -|A|
  actor and critic: Adam lr 3e-4, gradient-norm clip 1.0
  batch 512, discount 0.99, Polyak tau 0.005, target update every 2 critic updates,
  actor (and temperature) update every critic update

Truncation is not termination: the env never terminates, so every transition bootstraps.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import math
import pathlib
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
import fast  # noqa: E402
from fast import SpeedConfig  # noqa: E402


# --------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------
def mlp(in_dim: int, out_dim: int, hidden: int, depth: int) -> nn.Sequential:
    """``depth`` hidden layers of ``hidden`` units with ReLU, then a linear output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


def orthogonal_init(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)


def tanh_gaussian(out: torch.Tensor, noise: torch.Tensor | None, log_std_bounds: tuple[float, float],
                  log_prob: bool = True):
    """The tanh-Gaussian policy head on a network's output ``out`` (..., 2A: mean, raw log-std):
    ``(action, log_prob or None, mu)``. The raw log-std is bounded smoothly into ``log_std_bounds``
    (a tanh, so the bound never kills the gradient); ``noise`` is the standard-normal sample
    (drawn here when None). Shared by ``Actor`` and train/stacked_sac.py."""
    mu, raw_log_std = out.chunk(2, dim=-1)
    lo, hi = log_std_bounds
    log_std = lo + 0.5 * (hi - lo) * (torch.tanh(raw_log_std) + 1)
    std = log_std.exp()
    pre_tanh = mu + std * (torch.randn_like(mu) if noise is None else noise)
    action = torch.tanh(pre_tanh)
    if not log_prob:
        return action, None, mu
    # log N(pre_tanh; mu, std) minus the log-det of the tanh Jacobian (numerically stable form:
    # log(1 - tanh(x)^2) = 2 * (log 2 - x - softplus(-2x))).
    gauss = -0.5 * ((pre_tanh - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return action, (gauss - log_det).sum(-1), mu


class Actor(nn.Module):
    """Tanh-Gaussian policy. ``forward`` returns (action, log_prob, deterministic action)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int,
                 log_std_bounds: tuple[float, float]):
        super().__init__()
        self.net = mlp(obs_dim, 2 * act_dim, hidden, depth)
        self.log_std_min, self.log_std_max = log_std_bounds
        self.apply(orthogonal_init)

    def forward(self, obs: torch.Tensor, noise: torch.Tensor | None = None):
        """``noise``: the standard-normal sample (B, act_dim) to use (drawn here when None)."""
        action, log_prob, mu = tanh_gaussian(self.net(obs), noise, (self.log_std_min, self.log_std_max))
        return action, log_prob, torch.tanh(mu)

    def sample_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The sampled action of ``forward`` (the same random draw, the same value) without its
        log-probability: what acting needs, at about half the work (fewer kernels on a GPU, ~half
        the host time of a one-env step on the CPU)."""
        return tanh_gaussian(self.net(obs), None, (self.log_std_min, self.log_std_max), log_prob=False)[0]

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mu) (draws no random numbers)."""
        return torch.tanh(self.net(obs).chunk(2, dim=-1)[0])


class StackedMLP(nn.Module):
    """``n`` independent MLPs of the same shape, evaluated together.

    Layer ``i`` of all members is one weight tensor ``(n, d_in, d_out)`` and one bias ``(n, 1,
    d_out)``, so a forward pass is one batched matmul (``baddbmm``) per layer for all members
    instead of ``n`` separate ones. Each member is initialised like ``mlp`` + ``orthogonal_init``
    (orthogonal weights, zero biases). ``forward(x)`` takes ``(B, d)`` (the same input for every
    member) or ``(n, B, d)`` and returns ``(n, B, out_dim)``.

    ``layer_norm``: each hidden layer's pre-activations are normalised over their features (per
    member and sample) and given a learned per-member gain and shift, before the ReLU. This bounds
    the last layer's input, so Q cannot grow by extrapolation faster than the output weights do."""

    def __init__(self, n: int, in_dim: int, out_dim: int, hidden: int, depth: int, layer_norm: bool = False):
        super().__init__()
        self.n = n
        dims = [in_dim] + [hidden] * depth + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            w = torch.empty(n, d_in, d_out)
            for k in range(n):
                m = torch.empty(d_out, d_in)   # nn.Linear's layout, so the init is the same
                nn.init.orthogonal_(m)
                w[k] = m.T
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(n, 1, d_out)))
        self.norm_gains = nn.ParameterList()
        self.norm_shifts = nn.ParameterList()
        if layer_norm:
            for _ in range(depth):
                self.norm_gains.append(nn.Parameter(torch.ones(n, 1, hidden)))
                self.norm_shifts.append(nn.Parameter(torch.zeros(n, 1, hidden)))

    def forward(self, x: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        """``detach_params``: use the weights as constants (gradients reach ``x`` only), e.g. for
        the actor loss, which must not spend work on critic weight gradients."""
        h = x if x.dim() == 3 else x.unsqueeze(0).expand(self.n, *x.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if detach_params:
                w, b = w.detach(), b.detach()
            h = torch.baddbmm(b, h, w)
            if i < last:
                if len(self.norm_gains):
                    g, s = self.norm_gains[i], self.norm_shifts[i]
                    if detach_params:
                        g, s = g.detach(), s.detach()
                    h = torch.addcmul(s, F.layer_norm(h, h.shape[-1:]), g)
                h = F.relu(h)
        return h


class TwinCritic(nn.Module):
    """The twin Q networks Q1(s, a), Q2(s, a) as one ``StackedMLP``: both in one batched matmul
    per layer. ``forward`` returns ``(2, B)``: row 0 is Q1, row 1 is Q2."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, depth: int, layer_norm: bool = False):
        super().__init__()
        self.q = StackedMLP(2, obs_dim + act_dim, 1, hidden, depth, layer_norm)

    def forward(self, obs: torch.Tensor, action: torch.Tensor, detach_params: bool = False) -> torch.Tensor:
        return self.q(torch.cat([obs, action], dim=-1), detach_params).squeeze(-1)


# --------------------------------------------------------------------------------------------
# the agent
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class SACConfig:
    hidden: int = 256
    depth: int = 3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    discount: float = 0.99
    tau: float = 0.005
    target_update_every: int = 2
    actor_update_every: int = 1
    batch_size: int = 512
    grad_clip: float = 1.0
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    critic_norm: str = "none"     # "layer": LayerNorm in the critics' hidden layers (beyond the paper)


def add_sac_args(parser: argparse.ArgumentParser) -> None:
    """SAC flags shared by sac.py and rapid.py (defaults: RL-VLM-F / the paper)."""
    d = SACConfig()
    g = parser.add_argument_group("SAC")
    g.add_argument("--batch-size", type=int, default=d.batch_size, help="SAC minibatch (paper 512)")
    g.add_argument("--hidden", type=int, default=d.hidden, help="MLP width of actor and critics")
    g.add_argument("--depth", type=int, default=d.depth, help="hidden layers of actor and critics")
    g.add_argument("--actor-lr", type=float, default=d.actor_lr, help="actor Adam learning rate")
    g.add_argument("--critic-lr", type=float, default=d.critic_lr, help="critic Adam learning rate")
    g.add_argument("--alpha-lr", type=float, default=d.alpha_lr, help="temperature Adam learning rate")
    g.add_argument("--init-temperature", type=float, default=d.init_temperature, help="initial entropy temperature")
    g.add_argument("--discount", type=float, default=d.discount, help="gamma")
    g.add_argument("--tau", type=float, default=d.tau, help="Polyak rate of the target critics")
    g.add_argument("--target-update-every", type=int, default=d.target_update_every, help="SAC updates between target updates")
    g.add_argument("--grad-clip", type=float, default=d.grad_clip, help="gradient norm clip (0 = none)")
    g.add_argument("--critic-norm", choices=["none", "layer"], default=d.critic_norm,
                   help="beyond the paper: 'layer' = LayerNorm in the critics' hidden layers, against Q diverging")


def sac_config_from_args(args: argparse.Namespace) -> SACConfig:
    return SACConfig(hidden=args.hidden, depth=args.depth, actor_lr=args.actor_lr,
                     critic_lr=args.critic_lr, alpha_lr=args.alpha_lr,
                     init_temperature=args.init_temperature, discount=args.discount, tau=args.tau,
                     target_update_every=args.target_update_every, batch_size=args.batch_size,
                     grad_clip=args.grad_clip, critic_norm=getattr(args, "critic_norm", "none"))


GRAPH_WARMUP = 3   # eager updates (real, counted ones) on the capture stream before the first capture


def compile_update_fns(agent, speed: SpeedConfig) -> None:
    """The one site where an agent's pure update functions are wrapped (LeanRL's way; ``SAC`` and
    train/stacked_sac.py's ``StackedSAC``): sets ``compiled``, ``compiled_optimizer`` and
    ``_critic_fn``, ``_actor_fn``, ``_critic_step_fn``, ``_actor_step_fn``, ``_target_fn`` from the
    agent's ``_critic_loss``, ``_actor_losses``, ``_critic_opt_step``, ``_actor_opt_step`` and
    ``_target_step``. torch.compile on CUDA (inductor); on any device where a backend is named
    (tests use "aot_eager": Dynamo and AOTAutograd trace the functions, no kernels are generated).
    With compile the gradient clipping and the optimiser steps are compiled too (foreach Adam that
    inductor fuses, instead of the fused kernel, whose few thread blocks leave the GPU idle)."""
    agent.compiled = fast.compiles(speed, agent.device)
    agent.compiled_optimizer = agent.compiled and bool(speed.compile_optimizer)
    agent._critic_fn, agent._actor_fn = agent._critic_loss, agent._actor_losses
    agent._critic_step_fn, agent._actor_step_fn, agent._target_fn = \
        agent._critic_opt_step, agent._actor_opt_step, agent._target_step
    if agent.compiled:
        agent._critic_fn = fast.compile_fn(agent._critic_loss, speed)
        agent._actor_fn = fast.compile_fn(agent._actor_losses, speed)
        if agent.compiled_optimizer:     # elementwise work only: the default mode
            agent._critic_step_fn = fast.compile_fn(agent._critic_opt_step, speed, elementwise=True)
            agent._actor_step_fn = fast.compile_fn(agent._actor_opt_step, speed, elementwise=True)
            agent._target_fn = fast.compile_fn(agent._target_step, speed, elementwise=True)


class SAC:
    """Soft Actor-Critic on state observations.

    ``update(batch)`` does one critic update and, on schedule, one actor + temperature update and
    one Polyak step of the target critic. ``batch`` is a dict of tensors ``obs, action, reward,
    next_obs, terminated`` as ``ReplayBuffer.sample`` returns it.

    ``update_from(buffer, n)`` does ``n`` such updates, each on a fresh minibatch that
    ``buffer.sample`` draws on the device. This is what the training loops call. On CUDA (and
    with ``cuda_graphs``) the whole update, sampling included, is captured once in a CUDA graph
    (two graphs: with and without the target-critic step) and replayed: one launch per update
    instead of hundreds of kernel launches, and no host synchronisation (the optimisers are
    ``capturable`` and fused; the schedule of actor/target updates comes from host counters).

    The update returns its diagnostics as 0-dim tensors on the device (``critic_loss``, ``q``,
    ``actor_loss``, ``alpha``, ``entropy``): reading them (``float(v)``) synchronises, so the
    loops read them only when they log.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig | None = None,
                 device: torch.device | str = "cpu", speed: SpeedConfig | None = None, stream_priority: int = 0,
                 **speed_fields):
        """``speed``: how the update runs (train/fast.py; default the device's measured best),
        ``speed_fields`` overriding its fields (``cuda_graphs``, ``compile``, ``compile_mode``,
        ``compile_optimizer``, ``compile_backend``). ``stream_priority``: of ``queue_updates``'
        CUDA stream (0 default, negative higher)."""
        self.cfg = config or SACConfig()
        self.device = torch.device(device)
        self.speed = speed = fast.resolve(self.device, speed, speed_fields)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.cuda_graphs = bool(speed.cuda_graphs) and self.device.type == "cuda"
        compile_update_fns(self, speed)
        c = self.cfg
        self.actor = Actor(obs_dim, act_dim, c.hidden, c.depth, (c.log_std_min, c.log_std_max)).to(self.device)
        self.actor_opt = self._adam(self.actor.parameters(), c.actor_lr)
        self.log_alpha = torch.tensor(math.log(c.init_temperature), device=self.device, requires_grad=True)
        self.alpha_opt = self._adam([self.log_alpha], c.alpha_lr)
        self.target_entropy = -float(act_dim)
        self.num_updates = 0
        self.info: dict = {}
        self._graphs = fast.CudaGraphs(self.device, GRAPH_WARMUP) if self.cuda_graphs else None
        self._update_stream = None   # queue_updates: the CUDA stream the updates run on
        self.stream_priority = int(stream_priority)   # its priority: 0 default, negative higher
        self.critic = None
        self.reset_critic()
        # act_on_host: a host copy of the actor that acts on host observations with published weights
        self.act_on_host = bool(speed.act_on_host)
        if self.act_on_host:
            self._host_actor = copy.deepcopy(self.actor).to("cpu").requires_grad_(False)
            n = sum(p.numel() for p in self.actor.parameters())
            pin = self.device.type == "cuda"
            self._host_flats = [torch.empty(n, pin_memory=pin) for _ in range(2)]
            self._dev_flats = [torch.empty(n, device=self.device) for _ in range(2)] if pin else None
            self._published: list[tuple[int, int, object]] = []  # (publish number, slot, CUDA event or None), newest last
            self._publishes = 0
            self._host_loaded = None                           # the publish the host actor holds ("current": none)

    def _adam(self, params, lr: float) -> torch.optim.Adam:
        return fast.adam(params, lr, self.device, compiled_step=self.compiled_optimizer)

    # -- critic reset (used after the first labelling: the critic learned from an untrained reward)
    def reset_critic(self) -> None:
        """Fresh critic weights (and target, and optimiser). After the first call the weights
        are overwritten in place, so compiled functions keep their parameters."""
        c = self.cfg
        fresh = TwinCritic(self.obs_dim, self.act_dim, c.hidden, c.depth, c.critic_norm == "layer").to(self.device)
        if getattr(self, "critic", None) is None:
            self.critic = fresh
            self.critic_target = copy.deepcopy(fresh)
            for p in self.critic_target.parameters():
                p.requires_grad_(False)
        else:
            self.critic.load_state_dict(fresh.state_dict())
            self.critic_target.load_state_dict(fresh.state_dict())
        self.critic_opt = self._adam(self.critic.parameters(), c.critic_lr)
        self.critic_updates = 0
        self._drop_graphs()

    def _drop_graphs(self) -> None:
        """Forget captured graphs (they refer to tensors that were just replaced); the next
        ``GRAPH_WARMUP`` updates run eagerly, then the graphs are captured again."""
        if self.cuda_graphs:
            self._graphs.drop()

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False):
        """Actions in [-1, 1] for a batch of observations: a numpy array for numpy input, a
        tensor on the agent's device for tensor input (the GPU env path stays on the device).
        With ``act_on_host`` numpy input is acted on by the host copy of the actor
        (:meth:`host_actor`), the weights of two publishes ago."""
        if self.act_on_host and not torch.is_tensor(obs):
            actor = self.host_actor()
            obs_t = torch.as_tensor(obs, dtype=torch.float32)
            out = actor.mean_action(obs_t) if deterministic else actor.sample_action(obs_t)
            return out.numpy()
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        out = self.actor.mean_action(obs_t) if deterministic else self.actor.sample_action(obs_t)
        return out if torch.is_tensor(obs) else out.cpu().numpy()

    # -- act_on_host: the actor's weights published by the updates, acted on by a host copy
    def publish_actor(self) -> None:
        """Queue a copy of the actor's weights to host memory behind the work queued so far on the
        current stream (the updates' own, in ``update_from``): one flat device copy, then a
        non-blocking device-to-host copy into one of two pinned slots, and an event. On the CPU the
        copy is made now. The slot written is the one the oldest kept publish holds: the host
        copy acts on the second-newest, which by then has been read or is waited for."""
        slot = self._publishes % 2
        params = [p.detach().reshape(-1) for p in self.actor.parameters()]
        if self._dev_flats is None:
            torch.cat(params, out=self._host_flats[slot])
            event = None
        else:
            torch.cat(params, out=self._dev_flats[slot])
            self._host_flats[slot].copy_(self._dev_flats[slot], non_blocking=True)
            event = torch.cuda.Event()
            event.record()
        self._published = [x for x in self._published if x[1] != slot] + [(self._publishes, slot, event)]
        self._publishes += 1

    def host_actor(self) -> Actor:
        """The host copy of the actor holding the second-newest published weights (the newest when
        only one was published; the actor's current ones, copied now, when none was), waiting for
        that publish's copy to land if it has not."""
        if not self._published:
            if self._host_loaded != "current":
                self._host_actor.load_state_dict({k: v.detach().cpu() for k, v in self.actor.state_dict().items()})
                self._host_loaded = "current"
            return self._host_actor
        number, slot, event = self._published[0]      # two kept: [0] is the second-newest
        if self._host_loaded != number:
            if event is not None:
                event.synchronize()
            flat, at = self._host_flats[slot], 0
            for p in self._host_actor.parameters():    # copies: the slot is written again later
                p.copy_(flat[at:at + p.numel()].view_as(p))
                at += p.numel()
            self._host_loaded = number
        return self._host_actor

    # -- the update
    def _schedule(self) -> tuple[bool, bool]:
        """(actor update, target step) for the next update, from the host counters."""
        c = self.cfg
        return ((self.num_updates + 1) % c.actor_update_every == 0,
                (self.critic_updates + 1) % c.target_update_every == 0)

    def _count(self) -> None:
        self.num_updates += 1
        self.critic_updates += 1

    # The two loss computations are pure functions of the batch and the noise, so that on CUDA
    # they can be compiled (``compile=True``: torch.compile fuses their elementwise work, forward
    # and backward); the optimiser steps stay outside them.
    def _q_and_target(self, obs, action, reward, next_obs, terminated, noise):
        """Both critics' Q (2, B) and the soft Bellman target (B,): the min of the twin targets at
        the policy's next action, less the temperature's share of its log-probability."""
        c = self.cfg
        with torch.no_grad():
            next_action, next_logp, _ = self.actor(next_obs, noise)
            target_v = self.critic_target(next_obs, next_action).min(0).values - self.log_alpha.exp() * next_logp
            target_q = reward + c.discount * (1.0 - terminated.float()) * target_v
        return self.critic(obs, action), target_q

    def _critic_loss(self, obs, action, reward, next_obs, terminated, noise):
        """Soft Bellman error of both critics against the min of the twin targets."""
        q, target_q = self._q_and_target(obs, action, reward, next_obs, terminated, noise)
        return (q - target_q).square().mean(1).sum(), q[0].detach().mean()   # MSE of Q1 + MSE of Q2

    @torch.no_grad()
    def td_profile(self, batch: dict, generator: torch.Generator | None = None, top: float = 0.01) -> dict:
        """Where the critics' error lies on ``batch`` (a replay sample; no update, no host sync:
        0-d device tensors). Per transition the squared TD error, the mean over the two critics;
        ``td_mse`` its mean (half the ``critic_loss`` of an update's batch), ``td_top_share`` the
        share of it that the worst ``top`` of the transitions hold (1 % of 4,096: ~0.01 when the
        error is spread evenly, near 1 when a few transitions carry it), ``td_reward_corr`` the
        Pearson r of the absolute TD error with the reward's distance from the batch's mean reward
        (near 0 when the error is not where the rewards are extreme; NaN for a constant side).
        ``generator`` draws the next-action noise, so that a diagnostic leaves the training's
        random stream alone."""
        obs = batch["obs"]
        noise = torch.randn(obs.shape[0], self.act_dim, device=obs.device, generator=generator)
        q, target_q = self._q_and_target(obs, batch["action"], batch["reward"], batch["next_obs"],
                                         batch["terminated"], noise)
        err2 = (q - target_q).square().mean(0)
        k = max(1, int(round(top * err2.numel())))
        total = err2.sum()
        dev = (batch["reward"] - batch["reward"].mean()).abs()
        return {"td_mse": err2.mean(), "td_top_share": err2.topk(k).values.sum() / total.clamp_min(1e-30),
                "td_reward_corr": common.pearson(err2.sqrt(), dev)}

    def _actor_losses(self, obs, noise):
        """Actor loss (critic weights as constants) and temperature loss; they share no
        parameters, so one backward of their sum gives each its own gradients."""
        new_action, logp, _ = self.actor(obs, noise)
        q_new = self.critic(obs, new_action, detach_params=True).min(0).values
        alpha = self.log_alpha.exp()
        actor_loss = (alpha.detach() * logp - q_new).mean()
        # temperature: push the policy entropy towards the target entropy
        alpha_loss = (alpha * (-logp.detach() - self.target_entropy)).mean()
        return actor_loss, alpha_loss, -logp.detach().mean()

    # The optimiser steps, gradient clipping included, as functions that ``compile`` compiles too.
    def _critic_opt_step(self) -> None:
        if self.cfg.grad_clip:    # 0 = no clipping (a max norm of 0 would zero every gradient)
            nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.grad_clip, foreach=True)
        self.critic_opt.step()

    def _actor_opt_step(self) -> None:
        if self.cfg.grad_clip:
            nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.grad_clip, foreach=True)
        self.actor_opt.step()
        self.alpha_opt.step()

    @torch.no_grad()
    def _target_step(self) -> None:
        """Polyak step of the target critic towards the critic."""
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.cfg.tau)

    def _update_step(self, batch: dict, update_actor: bool, update_target: bool) -> dict:
        """One SAC update on ``batch`` without any host synchronisation (capturable)."""
        obs = batch["obs"]
        b = obs.shape[0]
        noise_next = torch.randn(b, self.act_dim, device=obs.device)
        noise = torch.randn(b, self.act_dim, device=obs.device) if update_actor else None
        critic_loss, q1_mean = self._critic_fn(obs, batch["action"], batch["reward"], batch["next_obs"],
                                               batch["terminated"], noise_next)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self._critic_step_fn()
        info = {"critic_loss": critic_loss.detach(), "q": q1_mean}

        if update_actor:
            actor_loss, alpha_loss, entropy = self._actor_fn(obs, noise)
            self.actor_opt.zero_grad(set_to_none=True)
            self.alpha_opt.zero_grad(set_to_none=True)
            (actor_loss + alpha_loss).backward()
            self._actor_step_fn()
            info.update(actor_loss=actor_loss.detach(), alpha=self.log_alpha.detach().exp(), entropy=entropy)

        if update_target:
            self._target_fn()
        return info

    def update(self, batch: dict) -> dict:
        """One update on a given minibatch (eager)."""
        info = self._update_step(batch, *self._schedule())
        self._count()
        self.info.update(info)
        return self.info

    def update_from(self, buffer, n: int) -> dict:
        """``n`` updates, each on a minibatch of ``cfg.batch_size`` that ``buffer`` samples on the
        device; through CUDA graphs where enabled (one per (actor, target) schedule pattern,
        sampling included). Returns the diagnostics of the last one."""
        if not self.cuda_graphs:
            for _ in range(int(n)):
                self.update(buffer.sample(self.cfg.batch_size))
        else:
            for _ in range(int(n)):
                flags = self._schedule()
                out = self._graphs((id(buffer), flags),
                                   lambda: self._update_step(buffer.sample(self.cfg.batch_size), *flags))
                self._count()
                self.info.update(out)
        if self.act_on_host and int(n) > 0:
            self.publish_actor()
        return self.info

    def queue_updates(self, buffer, n: int) -> dict:
        """``update_from(buffer, n)`` on the agent's own CUDA stream: the updates are ordered
        after the work queued so far on the current stream and the GPU may run them alongside
        what the current stream gets next, up to ``join_updates()``. Until then the current
        stream must neither write ``buffer`` nor touch the networks (acting included). On the CPU
        the updates simply run now (``join_updates`` does nothing)."""
        if self.device.type != "cuda":
            return self.update_from(buffer, n)
        if self._update_stream is None:
            self._update_stream = torch.cuda.Stream(self.device, priority=self.stream_priority)
        self._update_stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(self._update_stream):
            return self.update_from(buffer, n)

    def join_updates(self) -> None:
        """Order the current stream's later work after the updates ``queue_updates`` queued."""
        if self._update_stream is not None:
            torch.cuda.current_stream(self.device).wait_stream(self._update_stream)

    # -- checkpointing
    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "log_alpha": self.log_alpha.detach().cpu(),
                "num_updates": self.num_updates, "critic_updates": self.critic_updates,
                "config": dataclasses.asdict(self.cfg)}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        for opt, key in ((self.actor_opt, "actor_opt"), (self.critic_opt, "critic_opt"), (self.alpha_opt, "alpha_opt")):
            common.load_optimizer_state(opt, state[key])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"].to(self.device))
        self.num_updates = int(state["num_updates"])
        self.critic_updates = int(state["critic_updates"])
        self._drop_graphs()   # the optimisers' state tensors are new
        if self.act_on_host:  # the published weights are of the actor before the load
            self._published, self._host_loaded = [], None


class UpdatesPerTransition:
    """The baseline update schedule: ``ratio`` SAC updates per stored transition, with the
    fractional part carried over (ratio 1 = RL-VLM-F's one update per env step).

    The RAPID update budget (issue 6) offers the same ``updates_for`` / ``state_dict`` interface.
    """

    def __init__(self, ratio: float = 1.0):
        self.ratio = float(ratio)
        self.credit = 0.0

    def updates_for(self, new_transitions: int) -> int:
        self.credit += self.ratio * new_transitions
        n = int(self.credit)
        self.credit -= n
        return n

    def state_dict(self) -> dict:
        return {"credit": self.credit}

    def load_state_dict(self, state: dict) -> None:
        self.credit = float(state["credit"])


# --------------------------------------------------------------------------------------------
# env helpers and evaluation (shared with rapid.py)
# --------------------------------------------------------------------------------------------
class EpisodeClock:
    """Which envs' next ``step()`` only resets them (gymnasium's NextStep autoreset), known on
    the host without reading the env's device arrays.

    Every episode of these reward-free tasks lasts ``max_steps``: they never terminate, and an env
    whose physics blew up goes back to its episode's initial state with its episode clock running
    on (``info["physics_reset"]``). So the host can count, and the GPU loop need not copy
    ``terminated | truncated`` back every step.
    ``check(terminated, truncated)`` compares the count with the env's own flags (the loops call
    it when they synchronise anyway, at evaluation) and raises if they ever disagree.

    ``keys`` names each env's current episode with an integer unique within the run (env ``i``'s
    episodes are ``i, i + num_envs, i + 2 num_envs, ...`` from ``first_key``): the replay buffer
    stores it with every transition, so that query pairs can be drawn within one episode.
    """

    def __init__(self, num_envs: int, max_steps: int, first_key: int = 0):
        self.max_steps, self.num_envs = int(max_steps), int(num_envs)
        self.steps = np.zeros(num_envs, np.int64)
        self.pending = np.zeros(num_envs, bool)   # True: this env's next step is a reset step
        self.keys = int(first_key) + np.arange(num_envs, dtype=np.int64)

    def reset(self) -> None:
        """Every env starts a new episode (new keys: entries stored before keep theirs)."""
        self.steps[:] = 0
        self.pending[:] = False
        self.keys = self.keys + self.num_envs

    def step(self, info: dict) -> np.ndarray:
        """Advance after one ``env.step``; returns (and keeps) the autoreset mask for the next."""
        self.keys = np.where(self.pending, self.keys + self.num_envs, self.keys)
        self.steps = np.where(self.pending, 0, self.steps + 1)
        self.pending = self.steps >= self.max_steps
        return self.pending

    def check(self, terminated, truncated) -> None:
        done = common.to_numpy(terminated).astype(bool) | common.to_numpy(truncated).astype(bool)
        if not np.array_equal(done, self.pending):
            raise RuntimeError(f"episode bookkeeping disagrees with the env: env done {np.flatnonzero(done)}, "
                               f"counted {np.flatnonzero(self.pending)} (an env that terminates early?)")


def random_actions(num_envs: int, act_dim: int, like, rng: np.random.Generator):
    """Uniform actions in [-1, 1]: numpy from ``rng`` for numpy observations ``like``; a tensor
    drawn on the observations' device (torch's generator) for tensor observations."""
    if torch.is_tensor(like):
        return torch.rand(num_envs, act_dim, device=like.device) * 2 - 1
    return rng.uniform(-1, 1, size=(num_envs, act_dim)).astype(np.float32)


def rollout_step(env, agent: "SAC", buffer, obs, keep: np.ndarray, explore: bool, rng: np.random.Generator,
                 overlap: bool, updates, transitions, timers=None):
    """One step of every env: the loop body that train/sac.py and train/rapid.py share.

    Acts (uniform random while ``explore``, the seed phase), steps the envs, stores the step's
    transitions (those of the envs where ``keep``: a step after an episode's last one only
    resets that env) and runs the SAC updates the caller's schedule grants them:

    * ``updates(run_updates, n_new)`` runs the granted updates through ``run_updates(buffer, n)``:
      ``agent.update_from`` after the store, or with ``overlap`` ``agent.queue_updates`` before
      the physics, on the buffer without this step's transitions (on CUDA alongside the step);
    * ``transitions(keep, obs, action, next_obs, terminated, info)`` returns what ``buffer.add``
      takes for the kept rows (called only when there are some, before the queued updates are
      joined: rapid.py renders and scores the frames there).

    ``timers``: a ``fast.Timers`` (``env``, ``update``, ``store``). Returns ``(next_obs,
    terminated, truncated, info, n_new)``."""
    timers = timers or _no_timer
    n_new = int(keep.sum())
    with timers("env"):
        action = random_actions(len(keep), agent.act_dim, obs, rng) if explore else agent.act(obs)
    if overlap:
        updates(agent.queue_updates, n_new)
    with timers("env"):
        next_obs, _, term, trunc, info = env.step(action)
    fields = transitions(keep, obs, action, next_obs, term, info) if n_new else None
    with timers("update"):
        agent.join_updates()   # the buffer is written from here on
    if fields is not None:
        with timers("store"):
            buffer.add(**fields)
    if not overlap:
        updates(agent.update_from, n_new)
    return next_obs, term, trunc, info, n_new


@contextlib.contextmanager
def _no_timer(name: str):
    yield


def take_rows(keep: np.ndarray, *arrays):
    """``arrays`` restricted to the rows where the host mask ``keep`` is True (numpy or device
    tensors). All rows kept (the common case): the arrays themselves, no copy, no index tensor."""
    if keep.all():
        return arrays
    rows = np.flatnonzero(keep)
    out = []
    for x in arrays:
        if torch.is_tensor(x):
            out.append(x[torch.as_tensor(rows, device=x.device)])
        else:
            out.append(np.asarray(x)[rows])
    return tuple(out)


class Evaluation:
    """``episodes`` deterministic episodes on the vector env ``eval_env`` (either backend) with a
    frozen copy of the agent's policy, taken when the evaluation is created: ``advance()`` plays
    one env step (or the reset that starts a round of ``num_envs`` episodes) and returns True
    once every episode is done; ``result()`` then gives the scores.

    Played to the end at once (``evaluate``), it is an ordinary evaluation. Advanced one step per
    training iteration (rapid.py ``--fast-schedule``, ``SpeedConfig.overlap_eval``), it runs alongside training: the copy keeps
    training's later updates out of it, acting draws no random numbers (the mean action), so
    training takes exactly the steps it would take without it, and on CUDA (``own_stream``) its
    work is queued on a CUDA stream of its own, where the GPU can run it in the gaps that the
    training stream's small kernels leave.

    All envs start together and, with a fixed episode length, end together; nothing is read back
    from the device before that length (on the GPU backend success and progress accumulate on
    the device). Success of an episode: the env reported success at any step of it (MetaWorld's
    convention); ``success_final``: at its last step."""

    def __init__(self, agent: SAC, eval_env, episodes: int, seed: int, own_stream: bool = False):
        self.env, self.episodes, self.seed = eval_env, int(episodes), int(seed)
        self.actor = copy.deepcopy(agent.actor).requires_grad_(False)
        self.device = agent.device
        self.stream = None
        if own_stream and self.device.type == "cuda":
            self.stream = torch.cuda.Stream(self.device)
            self.stream.wait_stream(torch.cuda.current_stream(self.device))   # after the copy
        n = eval_env.num_envs
        self.rounds = math.ceil(self.episodes / n)
        self.min_steps = int(getattr(eval_env.unwrapped, "max_episode_steps", 1) or 1)
        self.round, self.obs = 0, None
        self.ever, self.final, self.progress = [], [], []
        self.done_all = False

    def _act(self, obs):
        with torch.no_grad():
            out = self.actor.mean_action(torch.as_tensor(obs, dtype=torch.float32, device=self.device))
        return out if torch.is_tensor(obs) else out.cpu().numpy()

    def advance(self) -> bool:
        if self.done_all:
            return True
        with (torch.cuda.stream(self.stream) if self.stream is not None else contextlib.nullcontext()):
            self._advance()
        return self.done_all

    def _advance(self) -> None:
        np_ = common.to_numpy
        if self.obs is None:      # a round starts
            self.obs, _ = self.env.reset(seed=self.seed + self.round * self.env.num_envs)
            self.hit = self.last_success = self.last_progress = self.done = None
            self.steps = 0
            return
        self.obs, _, term, trunc, info = self.env.step(self._act(self.obs))
        self.steps += 1
        succ, prog, ended = info["success"] != 0, info["progress"], (term != 0) | (trunc != 0)
        if self.done is None:
            self.hit, self.last_success, self.last_progress, self.done = succ, succ, prog, ended
        else:   # envs whose episode already ended keep their values
            self.hit = self.hit | (succ & ~self.done)
            self.last_success = (self.done & self.last_success) | (~self.done & succ)
            self.last_progress = self.last_progress * self.done + prog * ~self.done
            self.done = self.done | ended
        if self.steps >= self.min_steps and bool(self.done.all()):
            self.ever += np_(self.hit).astype(bool).tolist()
            self.final += np_(self.last_success).astype(bool).tolist()
            self.progress += np_(self.last_progress).astype(np.float32).tolist()
            self.round += 1
            self.obs = None
            self.done_all = self.round >= self.rounds

    def run(self) -> dict:
        while not self.advance():
            pass
        return self.result()

    def result(self) -> dict:
        if not self.done_all:
            raise RuntimeError("the evaluation is not finished: advance() it first")
        if self.stream is not None:
            torch.cuda.current_stream(self.device).wait_stream(self.stream)
        ever, final, progress = (x[:self.episodes] for x in (self.ever, self.final, self.progress))
        return {"success": float(np.mean(ever)), "success_final": float(np.mean(final)),
                "final_progress": float(np.mean(progress)), "episodes": len(ever)}


def evaluate(agent: SAC, eval_env, episodes: int, seed: int) -> dict:
    """Run ``episodes`` deterministic episodes on the vector env ``eval_env`` now (see ``Evaluation``)."""
    return Evaluation(agent, eval_env, episodes, seed).run()


def make_vec_env(env_id: str, num_envs: int, render: bool = False, image_size: int = 128,
                 backend: str = "mujoco", device: torch.device | str | None = None, stream_priority: int = 0,
                 scene: dict | None = None):
    """``gymnasium.make_vec`` for the franka_pref_envs ids (imports the package to register them).
    ``backend="warp"`` builds the MuJoCo Warp env on ``device`` (its arrays are torch tensors
    there; ``stream_priority`` -1 gives its CUDA stream high priority); ``mujoco`` the CPU one
    (numpy). ``scene``: the env's scene options (``hide_robot``, ``randomize_objects``,
    ``home_noise``, ``gripper_marker``, ``hide_arm``, ``home_pose``; see :func:`scene_from_args`), passed on as
    keyword arguments."""
    import gymnasium
    try:
        import franka_pref_envs  # noqa: F401  (registers the ids)
    except ImportError:
        pass
    kwargs = dict(scene or {})
    if render:
        kwargs.update(render_mode="rgb_array", width=image_size, height=image_size)
    if backend == "warp":
        kwargs.update(backend="warp", device=str(device or "cpu"))
        if stream_priority:
            kwargs.update(stream_priority=int(stream_priority))
    return gymnasium.make_vec(env_id, num_envs=num_envs, **kwargs)


SCENE_DEFAULTS = {"hide_robot": False, "randomize_objects": True, "home_noise": 0.0, "gripper_marker": False,
                  "hide_arm": False, "home_pose": "standard"}


def add_scene_args(parser: argparse.ArgumentParser) -> None:
    """The scene flags: what the camera draws and how episodes start (see the README's "The
    scene"). They decide what a labeller can see, so every run records them in config.json."""
    g = parser.add_argument_group("scene (what the camera and the labeller see; recorded in config.json)")
    g.add_argument("--hide-robot", action=argparse.BooleanOptionalAction, default=SCENE_DEFAULTS["hide_robot"],
                   help="the camera does not draw the robot (physics unchanged), as the paper's --hide_robot")
    g.add_argument("--randomize-objects", action=argparse.BooleanOptionalAction,
                   default=SCENE_DEFAULTS["randomize_objects"],
                   help="random object placement per episode (--no-randomize-objects: one fixed pose, as the paper)")
    g.add_argument("--home-noise", type=float, default=SCENE_DEFAULTS["home_noise"],
                   help="rad: uniform offset of each arm joint at reset (the paper: 0.1)")
    g.add_argument("--gripper-marker", action=argparse.BooleanOptionalAction, default=SCENE_DEFAULTS["gripper_marker"],
                   help="draw a small green ball at the gripper's centre (visual only; shows it with --hide-robot)")
    g.add_argument("--hide-arm", action=argparse.BooleanOptionalAction, default=SCENE_DEFAULTS["hide_arm"],
                   help="of the robot draw the hand and fingers only (physics unchanged): where the gripper is "
                        "and how near, without the arm's pose; excludes --hide-robot")
    g.add_argument("--home-pose", choices=["standard", "near"], default=SCENE_DEFAULTS["home_pose"],
                   help="where the arm starts: 'near' = the gripper 8 cm above the object (random actions touch it)")


def scene_record(args) -> dict:
    """Every scene flag's value (config.json's ``scene``), typed as in SCENE_DEFAULTS."""
    return {k: type(v)(getattr(args, k, v)) for k, v in SCENE_DEFAULTS.items()}


def scene_from_args(args) -> dict:
    """The env keyword arguments of the scene flags (only those that differ from the envs'
    defaults, so older envs without them keep working for default scenes)."""
    return {k: v for k, v in scene_record(args).items() if v != SCENE_DEFAULTS[k]}


# --------------------------------------------------------------------------------------------
# standalone training on the privileged progress reward
# --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="FrankaOpenDrawer-v0")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--reward", choices=["progress", "success"], default="progress",
                   help="privileged reward: the env's progress score in [0, 1], or success (0/1)")
    p.add_argument("--total-steps", type=int, default=200_000, help="env steps, all envs counted")
    p.add_argument("--seed-steps", type=int, default=5_000, help="uniform random actions first")
    p.add_argument("--updates-per-step", type=float, default=1.0, help="SAC updates per env transition")
    p.add_argument("--replay-capacity", type=int, default=500_000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--backend", default="auto", choices=["auto", "mujoco", "warp"],
                   help="env backend: auto = MuJoCo Warp on a CUDA device (when installed), else MuJoCo on the CPU")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--max-wall-s", type=float, default=None,
                   help="stop (evaluate, write the summary) after this many seconds")
    p.add_argument("--run-dir", default=None)
    p.add_argument("--progress-bar", action=argparse.BooleanOptionalAction, default=None)
    add_scene_args(p)
    add_sac_args(p)
    fast.add_speed_args(p, schedule_help="beyond the paper's order: each step's SAC updates queued before the env "
                                         "step, on the buffer without its transitions (on CUDA on a stream of their "
                                         "own); recorded in config.json")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv=None) -> dict:
    from replay import ReplayBuffer  # noqa: E402 (flat script import)

    args = parse_args(argv)
    device = common.resolve_device(args.device)
    common.set_threads(args.threads)
    speed = SpeedConfig.for_device(device, args.fast_numerics, args.fast_schedule)
    fast.apply_process_settings(speed, device)
    rng = common.seed_everything(args.seed)
    run = common.RunDir(args.run_dir or common.default_run_dir(args.env, f"sac-{args.reward}", args.seed))
    config = dict(vars(args), device=str(device), speed=speed.record(), script="train/sac.py", **common.code_version())

    backend = common.resolve_backend(args.backend, device)
    config["backend_resolved"] = backend
    run.write_json("config.json", common.strip_secrets(config))
    env = make_vec_env(args.env, args.num_envs, backend=backend, device=device, scene=scene_from_args(args))
    eval_env = make_vec_env(args.env, min(args.eval_episodes, 10), backend=backend, device=device,
                            scene=scene_from_args(args))
    obs_dim = env.single_observation_space.shape[0]
    act_dim = env.single_action_space.shape[0]
    agent = SAC(obs_dim, act_dim, sac_config_from_args(args), device, speed=speed)
    buffer = ReplayBuffer(args.replay_capacity, obs_dim, act_dim, image_shape=None, device=device)
    schedule = UpdatesPerTransition(args.updates_per_step)
    logger = common.ScalarLogger(run.path)
    bar = common.make_progress(args.total_steps, enabled=args.progress_bar)

    t0 = time.time()
    obs, _ = env.reset(seed=args.seed)
    clock = EpisodeClock(args.num_envs, env.unwrapped.max_episode_steps)
    keep = np.ones(args.num_envs, bool)   # False: this env's step only resets it (no transition)
    env_steps, next_eval, metrics = 0, args.eval_every, []
    train_info: dict = {}
    out_of_time = False
    stopped_reason, exit_code = None, common.EXIT_COMPLETE

    def updates(run_updates, n_new):         # after the seed phase: the fixed ratio
        nonlocal train_info
        if env_steps + n_new >= args.seed_steps and len(buffer) >= args.batch_size:
            train_info = run_updates(buffer, schedule.updates_for(n_new))

    def transitions(keep, obs, action, next_obs, term, info):
        reward = info["progress"] if args.reward == "progress" else info["success"]
        o, act, r, no, te = take_rows(keep, obs, action, reward, next_obs, term)
        return dict(obs=o, action=act, reward=r, next_obs=no, terminated=te)

    with common.StopRequests() as stops:   # SIGTERM / Ctrl-C: a last evaluation, then stop
        while env_steps < args.total_steps and not out_of_time:
            next_obs, term, trunc, info, n_new = rollout_step(
                env, agent, buffer, obs, keep, explore=env_steps < args.seed_steps, rng=rng,
                overlap=speed.overlap_updates, updates=updates, transitions=transitions)
            keep = ~clock.step(info)
            obs = next_obs
            env_steps += n_new
            bar.update(n_new)

            if stops.reason is not None:
                stopped_reason, exit_code = stops.reason, stops.code
            elif args.max_wall_s is not None and time.time() - t0 > args.max_wall_s:
                stopped_reason, exit_code = f"--max-wall-s {args.max_wall_s} reached", common.EXIT_WALL_CLOCK
            out_of_time = stopped_reason is not None and env_steps < args.total_steps
            if env_steps >= next_eval or env_steps >= args.total_steps or out_of_time:
                next_eval += args.eval_every
                clock.check(term, trunc)
                ev = evaluate(agent, eval_env, args.eval_episodes, seed=args.seed + 1_000_000)
                scalars = {k: round(float(v), 5) for k, v in train_info.items()}
                rec = {"env_steps": env_steps, "wall_s": round(time.time() - t0, 2), **ev,
                       "sac_updates": agent.num_updates, **scalars}
                metrics.append(rec)
                run.append_jsonl("metrics.jsonl", rec)
                logger.scalars(env_steps, {f"eval/{k}": v for k, v in ev.items()})
                logger.scalars(env_steps, {f"train/{k}": v for k, v in scalars.items()})
                bar.write(f"steps {env_steps:>8d}  success {ev['success']:.2f}  "
                          f"progress {ev['final_progress']:.3f}  wall {rec['wall_s']:.0f}s")
                common.atomic_torch_save({"sac": agent.state_dict(), "env_steps": env_steps},
                                         run / "checkpoint.pt")
    bar.close()
    logger.close()
    last = metrics[-10:]
    summary = {"env_steps": env_steps, "wall_s": round(time.time() - t0, 2),
               "complete": env_steps >= args.total_steps, "stopped_reason": stopped_reason if out_of_time else None,
               "exit_code": exit_code if out_of_time else common.EXIT_COMPLETE,
               "final_success": float(np.mean([m["success"] for m in last])) if last else None,
               "best_success": max((m["success"] for m in metrics), default=None),
               "sac_updates": agent.num_updates}
    run.write_json("summary.json", summary)
    env.close()
    eval_env.close()
    return summary


if __name__ == "__main__":
    sys.exit(common.exit_status(main(), "sac.py"))
