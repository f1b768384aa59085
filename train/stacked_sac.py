"""K SAC agents of one shape trained as one stacked network: one set of kernels per update for
all K, where K separate agents launch K sets (docs/performance.md, "Several runs in one process").

A group of runs in one process (train/group.py) is bound by how many small kernels the card
starts per loop iteration (~2.3-2.4 us each on an H200: 13.9 ms for a lone C5 run's ~6,100,
38.6 ms for a group of three's ~16,200), and each member's 25 SAC updates are ~3,400 of a
member's ~5,400. ``StackedSAC`` holds the K members' actors as one ``StackedMLP(K)``, their
twin critics and targets as one ``StackedMLP(2K)`` (member k's twins are rows 2k and 2k+1) and
their temperatures as one (K,) tensor, so one update of all K is the kernels of one update on K
times the rows. Each member's loss is its own (the total is a sum of per-member terms over
disjoint parameters), its gradient norm is clipped over its own slices, and Adam is elementwise,
so each member's update is what its own ``SAC`` would do with the same minibatch and noise (up to
the rounding of a batched matmul; tests/test_stacked_sac.py).

What is built: the stacked update (``update`` on (K, B, ...) minibatches, ``update_from`` sampling
each member's minibatch from its own replay, CUDA graphs as ``SAC``'s), loading a member's
weights from a ``SAC`` and writing them back (``load_member``, ``member_into``), and acting for one
member (``act``). Not built yet: the group's coordinator that runs the members' queued updates as
one stacked update, per-member masks (members granted different update counts, or resetting
their critics at different steps), and per-member optimiser state in checkpoints; until then
``train/group.py`` keeps one ``SAC`` per member.
"""

from __future__ import annotations

import copy
import math
import pathlib
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import fast  # noqa: E402
from sac import GRAPH_WARMUP, SAC, SACConfig, StackedMLP, tanh_gaussian  # noqa: E402


class StackedSAC:
    """``k`` SAC agents with one ``SACConfig`` whose networks are stacked (module docstring).

    ``update(batch)``: one update of every member; ``batch`` holds (K, B, ...) tensors, member k's
    minibatch in row k. The schedule (actor update every ``actor_update_every`` critic updates,
    target step every ``target_update_every``) is shared: the members update together."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, config: SACConfig | None = None,
                 device: torch.device | str = "cpu", speed: fast.SpeedConfig | None = None):
        if k < 1:
            raise ValueError("StackedSAC needs at least one member")
        self.k = int(k)
        self.cfg = c = config or SACConfig()
        self.device = torch.device(device)
        self.speed = fast.resolve(self.device, speed, {})
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = StackedMLP(self.k, obs_dim, 2 * act_dim, c.hidden, c.depth).to(self.device)
        self.critic = StackedMLP(2 * self.k, obs_dim + act_dim, 1, c.hidden, c.depth,
                                 c.critic_norm == "layer").to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.full((self.k,), math.log(c.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self._bounds = (c.log_std_min, c.log_std_max)
        self.actor_opt = fast.adam(self.actor.parameters(), c.actor_lr, self.device)
        self.critic_opt = fast.adam(self.critic.parameters(), c.critic_lr, self.device)
        self.alpha_opt = fast.adam([self.log_alpha], c.alpha_lr, self.device)
        self.num_updates = 0
        self.critic_updates = 0
        self.info: dict = {}
        self.cuda_graphs = bool(self.speed.cuda_graphs) and self.device.type == "cuda"
        self._graphs = fast.CudaGraphs(self.device, GRAPH_WARMUP) if self.cuda_graphs else None

    # -- members' weights to and from their own SAC agents
    @staticmethod
    def _linears(sac: SAC) -> list:
        return [m for m in sac.actor.net if isinstance(m, torch.nn.Linear)]

    @torch.no_grad()
    def load_member(self, i: int, sac: SAC) -> None:
        """Member ``i`` takes ``sac``'s actor, critics, target critics and temperature (not its
        optimiser state: call this before the first update)."""
        self._check(sac)
        for layer, lin in enumerate(self._linears(sac)):
            self.actor.weights[layer][i].copy_(lin.weight.T)
            self.actor.biases[layer][i, 0].copy_(lin.bias)
        rows = slice(2 * i, 2 * i + 2)
        for mine, theirs in ((self.critic, sac.critic.q), (self.critic_target, sac.critic_target.q)):
            for p_mine, p_theirs in zip(mine.parameters(), theirs.parameters()):
                p_mine[rows].copy_(p_theirs)
        self.log_alpha[i] = sac.log_alpha.detach()
        self._drop_graphs()

    @torch.no_grad()
    def member_into(self, i: int, sac: SAC) -> None:
        """Write member ``i``'s actor, critics, target critics and temperature into ``sac``."""
        self._check(sac)
        for layer, lin in enumerate(self._linears(sac)):
            lin.weight.copy_(self.actor.weights[layer][i].T)
            lin.bias.copy_(self.actor.biases[layer][i, 0])
        rows = slice(2 * i, 2 * i + 2)
        for mine, theirs in ((self.critic, sac.critic.q), (self.critic_target, sac.critic_target.q)):
            for p_mine, p_theirs in zip(mine.parameters(), theirs.parameters()):
                p_theirs.copy_(p_mine[rows])
        sac.log_alpha.copy_(self.log_alpha[i].detach())

    def _check(self, sac: SAC) -> None:
        if (sac.obs_dim, sac.act_dim, sac.cfg.hidden, sac.cfg.depth, sac.cfg.critic_norm) != \
                (self.obs_dim, self.act_dim, self.cfg.hidden, self.cfg.depth, self.cfg.critic_norm):
            raise ValueError("the SAC agent's shape differs from the stacked members'")

    # -- networks
    def _policy(self, obs: torch.Tensor, noise: torch.Tensor | None, detach: bool = False):
        """Every member's sampled action and its log-probability, (K, B, A) and (K, B), as
        ``sac.Actor.forward`` computes them (``noise`` (K, B, A) or drawn here)."""
        action, log_prob, _ = tanh_gaussian(self.actor(obs, detach), noise, self._bounds)
        return action, log_prob

    def _q(self, net: StackedMLP, obs: torch.Tensor, action: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """Member k's twin Q values as row k of (K, 2, B)."""
        x = torch.cat([obs, action], dim=-1).repeat_interleave(2, dim=0)
        return net(x, detach).view(self.k, 2, -1)

    @torch.no_grad()
    def act(self, i: int, obs, deterministic: bool = False):
        """Member ``i``'s actions for a batch of its observations (numpy in, numpy out)."""
        h = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        last = len(self.actor.weights) - 1
        for layer, (w, b) in enumerate(zip(self.actor.weights, self.actor.biases)):
            h = torch.addmm(b[i, 0], h, w[i])
            if layer < last:
                h = F.relu(h)
        if deterministic:
            return torch.tanh(h.chunk(2, dim=-1)[0]).cpu().numpy()
        return tanh_gaussian(h, None, self._bounds, log_prob=False)[0].cpu().numpy()

    # -- the update
    def _schedule(self) -> tuple[bool, bool]:
        c = self.cfg
        return ((self.num_updates + 1) % c.actor_update_every == 0,
                (self.critic_updates + 1) % c.target_update_every == 0)

    def _clip(self, params: list, members_per_row: int) -> None:
        """Scale each member's gradients so that their norm over its own slices is at most
        ``grad_clip`` (``torch.nn.utils.clip_grad_norm_``'s rule, per member)."""
        clip = self.cfg.grad_clip
        if not clip:
            return
        sq = sum(p.grad.square().flatten(1).sum(1) for p in params)        # (rows,)
        norm = sq.view(self.k, members_per_row).sum(1).sqrt()              # (K,)
        coef = (clip / (norm + 1e-6)).clamp(max=1.0).repeat_interleave(members_per_row)
        for p in params:
            p.grad.mul_(coef.view(-1, *([1] * (p.grad.dim() - 1))))

    def _update_step(self, batch: dict, update_actor: bool, update_target: bool,
                     noise_next: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> dict:
        """One update of every member on ``batch`` ((K, B, ...) tensors), without host
        synchronisation. ``noise_next`` / ``noise``: the (K, B, A) standard-normal draws of the
        target's next action and of the actor update (drawn here when None)."""
        c = self.cfg
        obs, action, reward = batch["obs"], batch["action"], batch["reward"]
        k, b = obs.shape[0], obs.shape[1]
        if noise_next is None:
            noise_next = torch.randn(k, b, self.act_dim, device=obs.device)
        if update_actor and noise is None:
            noise = torch.randn(k, b, self.act_dim, device=obs.device)
        alpha = self.log_alpha.exp()
        with torch.no_grad():
            next_action, next_logp = self._policy(batch["next_obs"], noise_next)
            target_v = self._q(self.critic_target, batch["next_obs"], next_action).min(1).values \
                - alpha[:, None] * next_logp
            target_q = reward + c.discount * (1.0 - batch["terminated"].float()) * target_v
        q = self._q(self.critic, obs, action)
        critic_losses = (q - target_q[:, None]).square().mean(2).sum(1)       # (K,): MSE1 + MSE2
        self.critic_opt.zero_grad(set_to_none=True)
        critic_losses.sum().backward()
        self._clip(list(self.critic.parameters()), 2)
        self.critic_opt.step()
        info = {"critic_loss": critic_losses.detach(), "q": q[:, 0].detach().mean(1)}
        if update_actor:
            new_action, logp = self._policy(obs, noise)
            q_new = self._q(self.critic, obs, new_action, detach=True).min(1).values
            actor_losses = (alpha.detach()[:, None] * logp - q_new).mean(1)
            alpha_losses = (alpha[:, None] * (-logp.detach() - self.target_entropy)).mean(1)
            self.actor_opt.zero_grad(set_to_none=True)
            self.alpha_opt.zero_grad(set_to_none=True)
            (actor_losses.sum() + alpha_losses.sum()).backward()
            self._clip(list(self.actor.parameters()), 1)
            self.actor_opt.step()
            self.alpha_opt.step()
            info.update(actor_loss=actor_losses.detach(), alpha=self.log_alpha.detach().exp(),
                        entropy=-logp.detach().mean(1))
        if update_target:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), c.tau)
        return info

    def _count(self) -> None:
        self.num_updates += 1
        self.critic_updates += 1

    def update(self, batch: dict, noise_next: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> dict:
        """One update of every member on a given (K, B, ...) minibatch (eager). Diagnostics are
        (K,) tensors, member k's in row k."""
        info = self._update_step(batch, *self._schedule(), noise_next=noise_next, noise=noise)
        self._count()
        self.info.update(info)
        return self.info

    def update_from(self, buffers: list, n: int) -> dict:
        """``n`` updates of every member, member k's minibatches drawn from ``buffers[k]`` (each
        ``ReplayBuffer.sample``, on the device); through CUDA graphs where enabled, as
        ``SAC.update_from``."""
        if len(buffers) != self.k:
            raise ValueError(f"{len(buffers)} buffers for {self.k} members")

        def batch():
            parts = [buf.sample(self.cfg.batch_size) for buf in buffers]
            return {key: torch.stack([p[key] for p in parts]) for key in parts[0]}

        for _ in range(int(n)):
            if not self.cuda_graphs:
                self.update(batch())
                continue
            flags = self._schedule()
            out = self._graphs((tuple(id(buf) for buf in buffers), flags),
                               lambda: self._update_step(batch(), *flags))
            self._count()
            self.info.update(out)
        return self.info

    def _drop_graphs(self) -> None:
        if self._graphs is not None:
            self._graphs.drop()
