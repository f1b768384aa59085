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
the rounding of a batched matmul; tests/test_stacked_sac.py). The losses and optimiser steps go
through torch.compile and the update through CUDA graphs as ``SAC``'s do.

``StackedUpdates`` runs a train/group.py process's members' updates this way
(``group.py --stacked-updates``): each member keeps its ``SAC``, whose networks become aliases of
its slices (acting, evaluation and checkpointed weights read them with no copies), and a facade
(``StackedMember``) queues its update calls; whenever every member still running has one waiting,
they run as one stacked update. The members must update in lockstep (one SAC config and update
schedule, the updates queued before the env step: ``--fast-schedule``); a member's checkpoint holds
its slices of the stacked Adam state in ``SAC.state_dict``'s layout, so it resumes alone or stacked.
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
from sac import GRAPH_WARMUP, SAC, SACConfig, StackedMLP, compile_update_fns, tanh_gaussian  # noqa: E402


class StackedSAC:
    """``k`` SAC agents with one ``SACConfig`` whose networks are stacked (module docstring).

    ``update(batch)``: one update of every member; ``batch`` holds (K, B, ...) tensors, member k's
    minibatch in row k. The schedule (actor update every ``actor_update_every`` critic updates,
    target step every ``target_update_every``) is shared: the members update together."""

    def __init__(self, k: int, obs_dim: int, act_dim: int, config: SACConfig | None = None,
                 device: torch.device | str = "cpu", speed: fast.SpeedConfig | None = None, **speed_fields):
        if k < 1:
            raise ValueError("StackedSAC needs at least one member")
        self.k = int(k)
        self.cfg = c = config or SACConfig()
        self.device = torch.device(device)
        self.speed = speed = fast.resolve(self.device, speed, speed_fields)
        compile_update_fns(self, speed)   # torch.compile as SAC uses it: the same fused kernels, K times the rows
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = StackedMLP(self.k, obs_dim, 2 * act_dim, c.hidden, c.depth).to(self.device)
        self.critic = StackedMLP(2 * self.k, obs_dim + act_dim, 1, c.hidden, c.depth,
                                 c.critic_norm == "layer").to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.full((self.k,), math.log(c.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self._bounds = (c.log_std_min, c.log_std_max)
        self.actor_opt = self._adam(self.actor.parameters(), c.actor_lr)
        self.critic_opt = self._adam(self.critic.parameters(), c.critic_lr)
        self.alpha_opt = self._adam([self.log_alpha], c.alpha_lr)
        self.num_updates = 0
        self.critic_updates = 0
        self.info: dict = {}
        self.cuda_graphs = bool(self.speed.cuda_graphs) and self.device.type == "cuda"
        self._graphs = fast.CudaGraphs(self.device, GRAPH_WARMUP) if self.cuda_graphs else None

    def _adam(self, params, lr: float) -> torch.optim.Adam:
        return fast.adam(params, lr, self.device, compiled_step=self.compiled_optimizer)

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

    # the pure parts of an update (what ``compile`` compiles), as SAC's
    def _critic_loss(self, obs, action, reward, next_obs, terminated, noise_next):
        """Per member the soft Bellman error of its twin critics (K,) and its Q1 mean (K,)."""
        c = self.cfg
        with torch.no_grad():
            next_action, next_logp = self._policy(next_obs, noise_next)
            target_v = self._q(self.critic_target, next_obs, next_action).min(1).values \
                - self.log_alpha.exp()[:, None] * next_logp
            target_q = reward + c.discount * (1.0 - terminated.float()) * target_v
        q = self._q(self.critic, obs, action)
        return (q - target_q[:, None]).square().mean(2).sum(1), q[:, 0].detach().mean(1)   # MSE1 + MSE2

    def _actor_losses(self, obs, noise):
        """Per member the actor loss (critics as constants), the temperature loss and the entropy."""
        new_action, logp = self._policy(obs, noise)
        q_new = self._q(self.critic, obs, new_action, detach=True).min(1).values
        alpha = self.log_alpha.exp()
        actor_losses = (alpha.detach()[:, None] * logp - q_new).mean(1)
        alpha_losses = (alpha[:, None] * (-logp.detach() - self.target_entropy)).mean(1)
        return actor_losses, alpha_losses, -logp.detach().mean(1)

    def _critic_opt_step(self) -> None:
        self._clip(list(self.critic.parameters()), 2)
        self.critic_opt.step()

    def _actor_opt_step(self) -> None:
        self._clip(list(self.actor.parameters()), 1)
        self.actor_opt.step()
        self.alpha_opt.step()

    @torch.no_grad()
    def _target_step(self) -> None:
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.cfg.tau)

    def _update_step(self, batch: dict, update_actor: bool, update_target: bool,
                     noise_next: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> dict:
        """One update of every member on ``batch`` ((K, B, ...) tensors), without host
        synchronisation. ``noise_next`` / ``noise``: the (K, B, A) standard-normal draws of the
        target's next action and of the actor update (drawn here when None)."""
        obs = batch["obs"]
        k, b = obs.shape[0], obs.shape[1]
        if noise_next is None:
            noise_next = torch.randn(k, b, self.act_dim, device=obs.device)
        if update_actor and noise is None:
            noise = torch.randn(k, b, self.act_dim, device=obs.device)
        critic_losses, q1_mean = self._critic_fn(obs, batch["action"], batch["reward"], batch["next_obs"],
                                                 batch["terminated"], noise_next)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_losses.sum().backward()
        self._critic_step_fn()
        info = {"critic_loss": critic_losses.detach(), "q": q1_mean}
        if update_actor:
            actor_losses, alpha_losses, entropy = self._actor_fn(obs, noise)
            self.actor_opt.zero_grad(set_to_none=True)
            self.alpha_opt.zero_grad(set_to_none=True)
            (actor_losses.sum() + alpha_losses.sum()).backward()
            self._actor_step_fn()
            info.update(actor_loss=actor_losses.detach(), alpha=self.log_alpha.detach().exp(), entropy=entropy)
        if update_target:
            self._target_fn()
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


# --------------------------------------------------------------------------------------------
# a group's members updated as one StackedSAC (train/group.py --stacked-updates)
# --------------------------------------------------------------------------------------------
def _alias(tensor: torch.Tensor) -> torch.nn.Parameter:
    """A parameter that shares ``tensor``'s storage (no gradient of its own)."""
    return torch.nn.Parameter(tensor.detach(), requires_grad=False)


class StackedUpdates:
    """The SAC updates of a group's members (one ``SAC`` each, of one shape and config) run as
    one ``StackedSAC``. Each member's networks become aliases of its slices of the stacked
    tensors, so its acting, evaluation, ``td_profile`` and checkpointed weights read the stacked
    values without copies; its update calls go through ``member(i)``, a facade that queues them
    here. Every member issues the same sequence of update calls; whenever every member still
    running has one waiting, all of them run as one stacked update (differing counts are an
    error: the members went out of step). Needs the updates queued before the env step and joined
    after it (``overlap_updates``, ``--fast-schedule``), so that a member's deferred updates land
    before it reads its networks again. A member that ends stops counting (its slices go on
    being updated from its buffer, which costs the others nothing)."""

    def __init__(self, agents: list[SAC]):
        first = agents[0]
        for a in agents[1:]:
            if (a.obs_dim, a.act_dim, a.cfg) != (first.obs_dim, first.act_dim, first.cfg):
                raise ValueError("stacked updates need members of one SAC shape and config")
        self.agents = list(agents)
        self.k = len(agents)
        self.device = first.device
        self.stacked = StackedSAC(self.k, first.obs_dim, first.act_dim, first.cfg, first.device, first.speed)
        for i, a in enumerate(agents):
            self.stacked.load_member(i, a)
            self._alias_member(i, a)
        self.queues: list[list] = [[] for _ in agents]
        self.running = set(range(self.k))
        self.buffers: list = [None] * self.k
        self.resets: set[int] = set()
        self.rounds = 0
        self._stream = None

    def _alias_member(self, i: int, sac: SAC) -> None:
        s = self.stacked
        for layer, lin in enumerate(StackedSAC._linears(sac)):
            lin.weight = _alias(s.actor.weights[layer][i].T)
            lin.bias = _alias(s.actor.biases[layer][i, 0])
        rows = slice(2 * i, 2 * i + 2)
        for mine, theirs in ((s.critic, sac.critic.q), (s.critic_target, sac.critic_target.q)):
            for name, lst in (("weights", mine.weights), ("biases", mine.biases),
                              ("norm_gains", mine.norm_gains), ("norm_shifts", mine.norm_shifts)):
                target = getattr(theirs, name)
                for j in range(len(lst)):
                    target[j] = _alias(lst[j][rows])
        sac.log_alpha = s.log_alpha.detach()[i]
        if sac.act_on_host:
            sac._published, sac._host_loaded = [], None

    def member(self, i: int) -> "StackedMember":
        return StackedMember(self, i)

    # -- the members' calls
    def request(self, i: int, buffer, n: int) -> None:
        self.queues[i].append((buffer, int(n)))
        self._run_ready()

    def reset_critic(self, i: int) -> None:
        self.agents[i].reset_critic()      # fresh weights through the aliases (its own generator)
        self.resets.add(i)

    def join(self, i: int) -> None:
        if self._stream is not None:
            torch.cuda.current_stream(self.device).wait_stream(self._stream)

    def leave(self, i: int) -> None:
        """Member ``i``'s loop ended: the others' rounds no longer wait for it."""
        self.running.discard(i)
        self.queues[i].clear()
        self.resets.discard(i)
        self._run_ready()

    # -- the rounds
    def _run_ready(self) -> None:
        while self.running and all(self.queues[j] for j in self.running):
            heads = {j: self.queues[j].pop(0) for j in sorted(self.running)}
            counts = {n for _, n in heads.values()}
            if len(counts) != 1:
                raise RuntimeError(f"stacked updates: the members asked for different update counts at once "
                                   f"({ {j: n for j, (_, n) in heads.items()} }): they went out of step")
            n = counts.pop()
            for j, (buf, _) in heads.items():
                self.buffers[j] = buf
            stand_in = self.buffers[min(heads)]
            buffers = [b if b is not None else stand_in for b in self.buffers]
            if self.resets:
                if not self.resets >= self.running:
                    raise RuntimeError("stacked updates: some members reset their critics and others did not")
                self._reset_critic_state()
            if n > 0:
                self._update(buffers, n, sorted(heads))
            self.rounds += 1

    def _reset_critic_state(self) -> None:
        s = self.stacked
        s.critic_opt = s._adam(s.critic.parameters(), s.cfg.critic_lr)
        s.critic_updates = 0
        s._drop_graphs()
        self.resets.clear()

    def _update(self, buffers: list, n: int, members: list[int]) -> None:
        cuda = self.device.type == "cuda"
        if cuda:
            if self._stream is None:
                self._stream = torch.cuda.Stream(self.device)
            self._stream.wait_stream(torch.cuda.current_stream(self.device))
        with torch.cuda.stream(self._stream) if cuda else _nothing():
            self.stacked.update_from(buffers, n)
            for j in members:
                a = self.agents[j]
                a.num_updates += n
                a.critic_updates += n
                a.info.update({key: v[j] for key, v in self.stacked.info.items()})
                if a.act_on_host:
                    a.publish_actor()

    # -- checkpoints: a member's optimiser state in its own SAC's layout
    def member_optimizer_states(self, i: int) -> dict:
        """``actor_opt``, ``critic_opt`` and ``alpha_opt`` state dicts of member ``i`` as its own
        ``SAC`` would hold them (its slices of the stacked Adam moments; the shared step)."""
        s, sac = self.stacked, self.agents[i]
        out = {}
        for key, opt, pairs in self._layouts(i):
            state = getattr(sac, key).state_dict()
            stacked_state = opt.state
            state["state"] = {}
            for idx, (param, view) in enumerate(pairs):
                st = stacked_state.get(param)
                if st:
                    state["state"][idx] = {name: (v.clone() if name == "step" else view(v).clone())
                                           for name, v in st.items()}
            out[key] = state
        return out

    def load_member_optimizer_states(self, i: int, states: dict) -> None:
        """Write member ``i``'s optimiser states (``SAC.state_dict``'s layout) into its slices."""
        for key, opt, pairs in self._layouts(i):
            per_param = states[key]["state"]
            for idx, (param, view) in enumerate(pairs):
                if idx not in per_param:
                    continue
                st = opt.state[param]
                for name, v in per_param[idx].items():
                    if name == "step":
                        st["step"] = v.clone().to(param.device) if torch.is_tensor(v) else torch.tensor(float(v))
                        continue
                    if name not in st:
                        st[name] = torch.zeros_like(param)
                    with torch.no_grad():
                        view(st[name]).copy_(v.to(param.device))
        self.stacked._drop_graphs()

    def _layouts(self, i: int):
        """Per optimiser of member ``i``'s SAC: (its attribute, the stacked optimiser, for each of
        its parameters in order (stacked parameter, the view of a stacked tensor that is its))."""
        s = self.stacked
        actor = []
        for layer in range(len(s.actor.weights)):
            actor.append((s.actor.weights[layer], lambda t, l=layer: t[i].T))
            actor.append((s.actor.biases[layer], lambda t: t[i, 0]))
        rows = slice(2 * i, 2 * i + 2)
        critic = [(p, lambda t: t[rows]) for p in s.critic.parameters()]
        alpha = [(s.log_alpha, lambda t: t[i])]
        return (("actor_opt", s.actor_opt, actor), ("critic_opt", s.critic_opt, critic),
                ("alpha_opt", s.alpha_opt, alpha))


class _nothing:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


class StackedMember:
    """Member ``i``'s agent in a stacked group: its ``SAC`` (every attribute and method) but for
    the update calls, which ``StackedUpdates`` queues and runs stacked, and the checkpoints, whose
    optimiser state is the member's slice of the stacked optimisers."""

    def __init__(self, updates: StackedUpdates, i: int):
        self._updates, self._i = updates, i
        self._sac = updates.agents[i]

    def __getattr__(self, name):
        return getattr(self._sac, name)

    def update_from(self, buffer, n: int) -> dict:
        self._updates.request(self._i, buffer, n)
        return self._sac.info

    queue_updates = update_from

    def join_updates(self) -> None:
        self._updates.join(self._i)

    def reset_critic(self) -> None:
        self._updates.reset_critic(self._i)

    def state_dict(self) -> dict:
        """``SAC.state_dict`` of the member: its weights copied out of the stacked tensors (a
        view would save the whole stack), its optimiser states from the stacked optimisers."""
        state = self._sac.state_dict()
        for key in ("actor", "critic", "critic_target"):
            state[key] = {name: v.clone() for name, v in state[key].items()}
        state["log_alpha"] = state["log_alpha"].clone()
        state.update(self._updates.member_optimizer_states(self._i))
        return state

    def load_state_dict(self, state: dict) -> None:
        self._sac.load_state_dict(state)
        self._updates.load_member_optimizer_states(self._i, state)
