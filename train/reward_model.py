"""The image reward: an ensemble of 3 CNNs trained from pairwise preferences (Bradley-Terry).

Each member (RL-VLM-F's reward CNN, ``RewardCNN``):

    uint8 RGB (H, W, 3) -> /255 -> conv 16 k5 s3 -> ReLU -> conv 32 k3 s2 -> ReLU
    -> conv 64 k3 s2 -> ReLU -> conv 128 k3 s2 -> ReLU -> flatten -> linear -> 1 -> tanh

no padding; a 128x128 image gives 4x4x128 = 2048 features. The last layer starts small (uniform
+-1e-3). The reward of an image is the mean of the three members' outputs.

The ensemble runs as one network (``StackedRewardCNN``): member k's filters are the k-th block of
each layer's output channels, the later layers are grouped convolutions (groups = members), and
the heads are one batched product. When every member sees the same images (scoring, relabelling,
features) the first layer is a plain convolution with all members' filters; in training each
member sees its own minibatch, stacked along the channels, and the first layer is grouped too.
Same weights, same arithmetic as three separate networks: a fraction of the kernel launches.
With ``gemm`` (``SpeedConfig.reward_convs = "gemm"``) each layer is instead one matrix product on
the explicitly gathered patches (``fast.conv_gemm``), block-diagonal over the members: no cuDNN.
The alternative kernels live in train/fast.py; which one runs is the ``SpeedConfig``'s choice.

Bradley-Terry: P(first preferred) = exp(r_a) / (exp(r_a) + exp(r_b)), i.e. a 2-way softmax over
the two predicted rewards; the loss is the cross-entropy with the label (0 = first preferred,
1 = second). Labels -1 ("no preference") never reach training.

Training a round (``RewardEnsemble.train_round``): up to ``epochs`` passes over every stored label,
minibatches of 64, one Adam (lr 3e-4) over all three members, each member with its own shuffling
of the data; the loss is the sum of the members' mean losses. Stop early once the training
accuracy of an epoch (mean over the members) exceeds 0.97. On CUDA the minibatch step (both
images of every pair in one batch, forward, backward, Adam) is one CUDA graph replay; the
minibatch images are gathered into its input buffers on the device.
"""

from __future__ import annotations

import contextlib
import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import fast
from fast import SpeedConfig, conv_gemm  # noqa: F401  (conv_gemm: the gemm path's kernel, train/fast.py)


def feature_dim(image_size: int) -> int:
    """Number of flattened conv features for a square input of ``image_size`` pixels."""
    s = image_size
    for k, st in ((5, 3), (3, 2), (3, 2), (3, 2)):
        s = (s - k) // st + 1
    return 128 * s * s


class RewardCNN(nn.Module):
    def __init__(self, image_size: int = 128, output: str = "tanh"):
        super().__init__()
        self.output = output
        self.convs = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=3), nn.ReLU(inplace=True),
            nn.Conv2d(16, 32, 3, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, 3, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(64, 128, 3, stride=2), nn.ReLU(inplace=True),
            nn.Flatten(),
        )
        self.head = nn.Linear(feature_dim(image_size), 1)
        nn.init.uniform_(self.head.weight, -1e-3, 1e-3)
        nn.init.uniform_(self.head.bias, -1e-3, 1e-3)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: float (B, 3, H, W) in [0, 1] -> reward (B,) (in (-1, 1) under the tanh output)."""
        z = self.head(self.convs(x)).squeeze(-1)
        return z if self.output == "linear" else torch.tanh(z)


def to_input(images, device) -> torch.Tensor:
    """uint8 (B, H, W, 3) numpy/torch -> float (B, 3, H, W) in [0, 1] on ``device``."""
    x = torch.as_tensor(images, device=device)
    if x.dim() == 3:
        x = x.unsqueeze(0)
    return x.permute(0, 3, 1, 2).float().div_(255.0)


def bradley_terry_loss(r_a: torch.Tensor, r_b: torch.Tensor, labels: torch.Tensor,
                       label_noise: float = 0.0, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of the 2-way softmax over (r_a, r_b) with labels in {0, 1} (1: b preferred),
    the mean over the pairs; with ``weight`` (one per pair, 0 or 1: a minibatch padded to a fixed
    size) the mean over the pairs of weight 1, the others contributing nothing.

    ``label_noise`` eps > 0: the labeller is taken to flip each answer at random with probability
    eps, so the label's likelihood is P(b) = eps + (1 - 2 eps) sigmoid(r_b - r_a) (the standard
    forward correction for symmetric label noise). A label the model confidently disagrees with
    then pulls it less than under the plain loss (which eps = 0 is, exactly), so a labeller's random
    mistakes are not memorised as fast; the ordering the model learns is unchanged in expectation."""
    if label_noise == 0.0:
        logits = torch.stack([r_a, r_b], dim=-1)
        if weight is None:
            return F.cross_entropy(logits, labels.long())
        per_pair = F.cross_entropy(logits, labels.long(), reduction="none")
    else:
        eps = float(label_noise)
        d = r_b - r_a
        y = labels.to(d.dtype)
        # log P(b) and log P(a) from log-sigmoids (stable for any margin)
        log_pb = torch.logaddexp(torch.full_like(d, math.log(eps)), math.log1p(-2 * eps) + F.logsigmoid(d))
        log_pa = torch.logaddexp(torch.full_like(d, math.log(eps)), math.log1p(-2 * eps) + F.logsigmoid(-d))
        per_pair = -(y * log_pb + (1 - y) * log_pa)
        if weight is None:
            return per_pair.mean()
    w = weight.to(per_pair.dtype)
    return (per_pair * w).sum() / w.sum()


def check_pessimism(k: float) -> float:
    """``pessimism`` is a count of the members' standard deviations, >= 0 and finite."""
    k = float(k)
    if not (k >= 0.0 and math.isfinite(k)):
        raise ValueError(f"pessimism is a number of standard deviations >= 0, got {k}")
    return k


def check_label_noise(eps: float) -> float:
    """``label_noise`` must be in [0, 0.5): at 0.5 a label carries no information."""
    eps = float(eps)
    if not 0.0 <= eps < 0.5:
        raise ValueError(f"label_noise is a flip probability in [0, 0.5), got {eps}")
    return eps


CONV_STRIDES = (3, 2, 2, 2)


class StackedRewardCNN(nn.Module):
    """``n`` ``RewardCNN`` members as one network (see the module docstring). Built from members
    (their weights are copied: a seed gives the same initial ensemble as separate networks)."""

    def __init__(self, members: list[RewardCNN]):
        super().__init__()
        self.n = len(members)
        convs = [[c for c in m.convs if isinstance(c, nn.Conv2d)] for m in members]
        self.conv_w = nn.ParameterList(
            [nn.Parameter(torch.cat([cs[i].weight.detach() for cs in convs])) for i in range(len(CONV_STRIDES))])
        self.conv_b = nn.ParameterList(
            [nn.Parameter(torch.cat([cs[i].bias.detach() for cs in convs])) for i in range(len(CONV_STRIDES))])
        self.head_w = nn.Parameter(torch.cat([m.head.weight.detach() for m in members]))   # (n, F)
        self.head_b = nn.Parameter(torch.cat([m.head.bias.detach() for m in members]))     # (n,)
        self.grouped: bool | None = None   # grouped convolutions: None = on CUDA only (see features)
        # every layer as one matrix product on explicitly gathered patches (``conv_gemm``)
        # instead of cuDNN's convolutions
        self.gemm = False
        # grouped path: each image's 3 channels zero-padded to this many before the first layer
        # (and the first filters with zero input channels): the same numbers, a channel count
        # that cuDNN's tensor-core kernels handle better (multiples of 4 or 8)
        self.first_layer_channels = 3
        # inference (no autograd, float32, CUDA): cuDNN's fused convolution + bias + ReLU
        self.fused_inference = False

    def use_grouped(self, x: torch.Tensor) -> bool:
        """Whether the stacked layout (all members in one batch) runs: grouped convolutions or
        the matrix-product path; else one convolution per member."""
        if self.gemm:
            return True
        return x.is_cuda if self.grouped is None else bool(self.grouped)

    def features(self, x: torch.Tensor, shared: bool = True) -> torch.Tensor:
        """Conv features (B, n, F). ``shared``: x is (B, 3, H, W), seen by every member; else x
        is (B, 3n, H, W), channels 3k..3k+2 being member k's image. On CUDA the layers run as
        grouped convolutions; on the CPU, where oneDNN's grouped convolutions are slower than
        separate ones, as one convolution per member on its slice of the same weights
        (``grouped`` = True/False forces either)."""
        if self.gemm:
            x = x.permute(0, 2, 3, 1)   # NHWC (a view; to_input's and member_input's layouts)
            for i, (w, b) in enumerate(zip(self.conv_w, self.conv_b)):
                x = conv_gemm(x, w, b, CONV_STRIDES[i], 1 if (i == 0 and shared) else self.n)
            # member k's features in the convolution path's order: its (C, H, W) flattened
            bsz, h, wd, _ = x.shape
            return x.reshape(bsz, h, wd, self.n, -1).permute(0, 3, 4, 1, 2).reshape(bsz, self.n, -1)
        if self.use_grouped(x):
            for i, (w, b) in enumerate(zip(self.conv_w, self.conv_b)):
                groups = 1 if (i == 0 and shared) else self.n
                if i == 0 and self.first_layer_channels > 3:
                    x, w = fast.pad_first_layer(x, w, groups, self.first_layer_channels)
                x = self._conv_relu(x, w, b, CONV_STRIDES[i], groups)
            return x.reshape(x.shape[0], self.n, -1)
        return torch.stack([self.member_features(k, x if shared else x[:, 3 * k:3 * k + 3].contiguous())
                            for k in range(self.n)], dim=1)

    def member_features(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Member ``k``'s conv features (B, F) of x (B, 3, H, W), on its slice of the weights."""
        for i, (w, b) in enumerate(zip(self.conv_w, self.conv_b)):
            o = w.shape[0] // self.n
            x = self._conv_relu(x, w[k * o:(k + 1) * o], b[k * o:(k + 1) * o], CONV_STRIDES[i], 1)
        return x.flatten(1)

    def _conv_relu(self, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, stride: int, groups: int) -> torch.Tensor:
        """ReLU(conv2d(x, w, b)); with ``fused_inference`` cuDNN's fused kernel (``fast.conv_relu``)."""
        return fast.conv_relu(x, w, b, stride, groups, self.fused_inference)

    def member_reward(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Member ``k``'s rewards (B,) of x (B, 3, H, W)."""
        return self.squash(self.member_features(k, x) @ self.head_w[k] + self.head_b[k])

    def head(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, n, F) features -> (n, B) rewards (in (-1, 1) under the default tanh output)."""
        return self.squash(torch.einsum("bnf,nf->nb", feats.float(), self.head_w) + self.head_b[:, None])

    def squash(self, z: torch.Tensor) -> torch.Tensor:
        """The output nonlinearity: tanh (the paper's, RL-VLM-F's), or none (``output = "linear"``)."""
        return z if getattr(self, "output", "tanh") == "linear" else torch.tanh(z)

    def forward(self, x: torch.Tensor, shared: bool = True) -> torch.Tensor:
        return self.head(self.features(x, shared))

    def member(self, k: int, image_size: int = 128) -> RewardCNN:
        """Member ``k`` as a separate ``RewardCNN`` (a copy of its weights)."""
        net = RewardCNN(image_size, getattr(self, "output", "tanh")).to(self.head_w.device)
        convs = [c for c in net.convs if isinstance(c, nn.Conv2d)]
        with torch.no_grad():
            for c, w, b in zip(convs, self.conv_w, self.conv_b):
                o = c.out_channels
                c.weight.copy_(w[k * o:(k + 1) * o])
                c.bias.copy_(b[k * o:(k + 1) * o])
            net.head.weight.copy_(self.head_w[k:k + 1])
            net.head.bias.copy_(self.head_b[k:k + 1])
        return net


def member_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., n, H, W, 3), one image per member in the n axis (any strides) -> float
    (B, 3n, H, W) in [0, 1], B the product of the leading axes: the input of
    ``StackedRewardCNN.features(x, shared=False)``."""
    *lead, n, h, w, c = images.shape
    x = torch.empty((*lead, n, c, h, w), dtype=torch.float32, device=images.device)
    x.copy_(images.movedim(-1, -3))
    return x.view(-1, n * c, h, w).div_(255.0)


class RewardEnsemble:
    """Three ``RewardCNN`` members (one ``StackedRewardCNN``), one Adam over all of them."""

    def __init__(self, n_members: int = 3, image_size: int = 128, lr: float = 3e-4,
                 device: torch.device | str = "cpu", seed: int | None = None, output: str = "tanh",
                 speed: SpeedConfig | None = None, label_noise: float = 0.0, pessimism: float = 0.0,
                 **speed_fields):
        """``speed``: how the model runs (train/fast.py; default the device's measured best),
        ``speed_fields`` overriding its fields (``cuda_graphs``, ``reward_convs``, ``reward_bf16``,
        ``reward_bf16_training``, ``reward_channels_last``, ``reward_fused_inference``,
        ``reward_first_layer_channels``, ``compile``, ``compile_optimizer``, ``compile_backend``).
        ``label_noise``: the labeller's flip rate the training loss allows for (see
        ``bradley_terry_loss``); 0, the default, is the paper's plain Bradley-Terry loss.
        ``pessimism`` k >= 0 (beyond the paper): the reward SAC is given (``reward``) is the members'
        mean less k times their disagreement (``spread``), so that frames the members score apart,
        unlike those they were taught on, pay less; it needs ``centre_on`` (the members' own
        offsets) before it applies. 0, the default, is the paper's mean."""
        self.device = torch.device(device)
        # the labeller's flip rate the loss allows for (``bradley_terry_loss``); 0 = the paper's loss
        self.label_noise = check_label_noise(label_noise)
        self.pessimism = check_pessimism(pessimism)
        if output not in ("tanh", "linear"):
            raise ValueError(f"output must be 'tanh' (bounded, the paper's) or 'linear', got {output!r}")
        self.speed = speed = fast.resolve(self.device, speed, speed_fields)
        grouped = {"grouped": True, "per-member": False}.get(speed.reward_convs)
        gemm = speed.reward_convs == "gemm"
        first_layer_channels = speed.reward_first_layer_channels
        channels_last = speed.reward_channels_last
        # inference only (scoring, relabelling, pool features): the convolutions under bfloat16
        # autocast, the linear head and tanh in float32; training always runs in float32
        self.bf16_inference = bool(speed.reward_bf16)
        # training's forward and backward convolutions under bfloat16 autocast (float32 weights,
        # optimiser and loss): mixed precision, off by default
        self.bf16_training = bool(speed.reward_bf16_training)
        if seed is not None:
            torch.manual_seed(seed)
        self.n_members = int(n_members)
        self.net = StackedRewardCNN([RewardCNN(image_size) for _ in range(n_members)]).to(self.device)
        self.net.output = output     # the head's nonlinearity: tanh (rewards in (-1, 1)) or linear (unbounded)
        self.net.grouped = grouped   # None: grouped convolutions on CUDA, per member on the CPU
        self.net.gemm = bool(gemm)    # or every layer as one matrix product (conv_gemm)
        # scoring, relabelling and features on CUDA in float32: fused convolution + bias + ReLU
        self.net.fused_inference = bool(speed.reward_fused_inference)
        if gemm and first_layer_channels != 3:
            raise ValueError("first_layer_channels pads the input of cuDNN's grouped convolutions; the matrix-product "
                             "path (gemm) has no use for it")
        self.net.first_layer_channels = int(first_layer_channels)
        # per-member convolutions: both images of every pair in one batch (CUDA), or the first and
        # the second images as two batches (the CPU, where oneDNN is faster on batches of 64)
        self.pair_batch = self.device.type == "cuda"
        self.image_size = image_size
        # NHWC layout for the convolutions (inputs and filters), which cuDNN's tensor-core
        # kernels prefer; the same numbers either way
        self.channels_last = bool(channels_last)
        if channels_last:
            for w in self.net.conv_w:
                w.data = w.data.contiguous(memory_format=torch.channels_last)
        # on CUDA: capturable Adam (a CUDA graph replays the whole minibatch step), fused, or with
        # ``compile`` and ``compile_optimizer`` its foreach form with the step through torch.compile
        # (on CUDA, or on any device where ``compile_backend`` is named: tests use "aot_eager")
        self.cuda_graphs = bool(speed.cuda_graphs) and self.device.type == "cuda"
        self.compiled_optimizer = bool(speed.compile_optimizer) and fast.compiles(speed, self.device)
        self.opt = fast.adam(self.net.parameters(), lr, self.device, compiled_step=self.compiled_optimizer)
        self._opt_step = self._adam_step
        if self.compiled_optimizer:
            self._opt_step = fast.compile_fn(self._adam_step, speed, elementwise=True)
        self._graphs = fast.CudaGraphs(self.device) if self.cuda_graphs else None
        self._static: dict = {}        # per minibatch size (and padded or not): the graph's input buffers
        # the last, smaller minibatch of an epoch padded to the full size (``_minibatch``) and the
        # ragged scoring in a few shapes: SpeedConfig.reward_fixed_shapes, on by default on CUDA,
        # where each new input shape costs a cuDNN benchmark; elsewhere it would only add work
        self.pad_last_minibatch = bool(speed.reward_fixed_shapes)
        self._loss_sum = torch.zeros((), device=self.device)
        self._correct = torch.zeros((), dtype=torch.long, device=self.device)
        self.rounds_trained = 0
        # subtracted from the ensemble-mean reward that ``reward`` returns (``centre_on``): a
        # Bradley-Terry reward is fixed only up to a constant, so this changes no preference
        self.offset = 0.0
        self.member_offsets = None   # (members,) each member's mean on the same frames (``spread``)
        # multiplies the centred reward that ``reward`` returns (``scale_on``): a positive factor,
        # so it changes no preference either; 1.0 leaves the reward as the head gives it
        self.scale = 1.0
        # (low, high): the centred reward is clamped to it (``clip_on``); None = unbounded
        self.clip: tuple[float, float] | None = None

    def _adam_step(self) -> None:
        self.opt.step()

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    # -- inference
    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16_inference)

    @torch.no_grad()
    def member_rewards(self, images, batch_size: int = 256, ragged: bool = False) -> torch.Tensor:
        """(n_members, B) rewards for uint8 images (B, H, W, 3).

        ``ragged``: a call whose B changes from call to call (the labelled pairs of a round, the
        stability check's growing frames). With ``pad_last_minibatch`` (on CUDA) its batches then
        take a few shapes only, so cuDNN's benchmark mode does not tune the convolutions for
        every new B: a last batch that would be smaller ends at B and overlaps the one before
        (as ``ReplayBuffer.relabel_values``), and a B below ``batch_size`` is padded (with copies
        of its first image, their rewards dropped) to the next power of two. The same rewards."""
        n = len(images)
        if not n:
            return torch.zeros((self.n_members, 0), device=self.device)
        fixed = ragged and self.pad_last_minibatch
        if fixed and n < batch_size:
            size = min(batch_size, max(16, 1 << (n - 1).bit_length()))
            if size > n:
                x = torch.as_tensor(images)
                pad = x[:1].expand(size - n, *x.shape[1:])
                return self.member_rewards(torch.cat([x, pad.to(x.device)]), batch_size)[:, :n]
        out = []
        for start in range(0, n, batch_size):
            stop = min(start + batch_size, n)
            first = max(0, stop - batch_size) if fixed else start
            x = self._layout(to_input(images[first:stop], self.device))
            with self._autocast():
                feats = self.net.features(x)
            out.append(self.net.head(feats)[:, start - first:])
        return torch.cat(out, dim=1)

    def reward(self, images, batch_size: int = 256, centred: bool = True, ragged: bool = False) -> torch.Tensor:
        """Ensemble-mean reward (B,) for uint8 images (B, H, W, 3), less ``pessimism`` times the
        members' ``spread`` (once ``centre_on`` has set their offsets), less ``offset`` and times
        ``scale``, clamped to ``clip`` (unless not ``centred``: the head's raw mean). ``ragged``:
        as ``member_rewards``."""
        m = self.member_rewards(images, batch_size, ragged)
        return self._centred(self._pessimistic(m)) if centred else m.mean(0)

    def _pessimistic(self, member_rewards: torch.Tensor) -> torch.Tensor:
        """The members' mean less ``pessimism`` x ``spread`` (the plain mean at 0, or before the
        first ``centre_on``: without the members' offsets their constants would read as spread)."""
        r = member_rewards.mean(0)
        if self.pessimism and self.member_offsets is not None:
            r = r - self.pessimism * self.spread(member_rewards)
        return r

    def _centred(self, r: torch.Tensor) -> torch.Tensor:
        """The head's ensemble mean less ``offset``, times ``scale``, clamped to ``clip``."""
        if self.offset:
            r = r - self.offset
        if self.scale != 1.0:
            r = r * self.scale
        return r.clamp(*self.clip) if self.clip is not None else r

    def spread(self, member_rewards: torch.Tensor) -> torch.Tensor:
        """Per image, the std over members of their rewards, each member less its own mean on the
        frames of the last ``centre_on`` (``member_offsets``). A Bradley-Terry reward is fixed only
        up to a constant per member, and those constants differ by several reward units: without
        the per-member centring they would read as disagreement on every image."""
        off = self.member_offsets
        if off is not None:
            member_rewards = member_rewards - off.to(member_rewards.device, member_rewards.dtype)[:, None]
        return member_rewards.std(0, unbiased=False)

    def centre_on(self, images, batch_size: int = 256) -> float:
        """Set ``offset`` to the mean raw reward of ``images`` (fixed reference frames), so that
        they score 0 on average from now on, and ``member_offsets`` to each member's mean on them;
        returns the offset."""
        if not len(images):
            self.offset, self.member_offsets = 0.0, None
            return 0.0
        m = self.member_rewards(images, batch_size)
        means = m.double().mean(1)
        self.member_offsets = means.float()
        self.offset = float(self._pessimistic(m).double().mean()) if self.pessimism else float(means.mean())
        return self.offset

    def scale_on(self, images, batch_size: int = 256) -> float:
        """Set ``scale`` so that the centred reward has unit standard deviation over ``images``
        (1.0 when they are fewer than two or score alike); returns the scale."""
        if len(images) < 2:
            self.scale = 1.0
            return 1.0
        r = self._pessimistic(self.member_rewards(images, batch_size)).double()
        std = float(r.std(unbiased=False))
        self.scale = 1.0 / std if std > 1e-6 else 1.0
        return self.scale

    def clip_on(self, images, batch_size: int = 256) -> tuple[float, float] | None:
        """Set ``clip`` to the range of the centred (and scaled) reward over ``images``, the
        frames the model was trained and centred on, so that frames unlike any of them (which an
        unbounded head may score far above every labelled frame) score no higher than the best
        and no lower than the worst of them; returns it (None, unbounded, for no frames)."""
        self.clip = None
        if not len(images):
            return None
        r = self._centred(self._pessimistic(self.member_rewards(images, batch_size)))
        self.clip = (float(r.min()), float(r.max()))
        return self.clip

    @torch.no_grad()
    def features(self, images, batch_size: int = 256) -> torch.Tensor:
        """Concatenated conv features of all members, (B, n_members * 2048)."""
        out = []
        for start in range(0, len(images), batch_size):
            x = self._layout(to_input(images[start:start + batch_size], self.device))
            with self._autocast():
                out.append(self.net.features(x).flatten(1).float())
        return torch.cat(out) if out else torch.zeros((0, self.n_members * feature_dim(self.image_size)))

    # -- training
    def _step(self, images: torch.Tensor, labels: torch.Tensor, weight: torch.Tensor | None = None) -> None:
        """One Adam step on one minibatch per member. images: uint8 (2, n*b, H, W, 3), [0] the
        first and [1] the second images of the pairs, member-major (member k's b pairs at rows
        k*b..k*b+b-1); labels (n*b,). ``weight`` (n*b,), 0 or 1, the same count of ones for
        every member: a padded minibatch, whose rows of weight 0 change nothing (loss, gradient,
        counts). Loss and correct answers accumulate on the device."""
        n = self.n_members
        b = labels.shape[0] // n
        h, w, c = images.shape[2:]
        if self.net.use_grouped(images):   # every member and both images of every pair in one batch
            x = member_input(images.view(2, n, b, h, w, c).transpose(1, 2))   # (2b, 3n, H, W)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16_training):
                feats = self.net.features(self._layout(x), shared=False)
            r = self.net.head(feats)                 # (n, 2b): per member, b first images then b second
        elif self.pair_batch:  # per member: both images of its pairs in one batch
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16_training):
                feats = torch.stack([self.net.member_features(k, self._layout(to_input(
                    images[:, k * b:(k + 1) * b].reshape(2 * b, h, w, c), images.device))) for k in range(n)], dim=1)
            r = self.net.head(feats)
        else:                  # oneDNN is faster on separate batches of 64
            r = torch.stack([torch.cat([self.net.member_reward(k, to_input(images[j, k * b:(k + 1) * b], images.device))
                                        for j in (0, 1)]) for k in range(n)])
        ra, rb = r[:, :b], r[:, b:]
        y = labels.view(n, b)
        # the sum over members of each member's mean Bradley-Terry loss (over its real pairs)
        loss = bradley_terry_loss(ra.reshape(-1), rb.reshape(-1), labels, self.label_noise, weight) * n
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self._opt_step()
        with torch.no_grad():
            right = (rb > ra).long() == y
            if weight is None:
                self._loss_sum += loss.detach() * b
                self._correct += right.sum()
            else:
                real = weight.view(n, b) > 0
                self._loss_sum += loss.detach() * real.sum() / n
                self._correct += (right & real).sum()

    def _minibatch(self, a: torch.Tensor, b: torch.Tensor, y: torch.Tensor, idx: torch.Tensor,
                   full: bool, batch_size: int | None = None) -> None:
        """Gather the pairs ``idx`` (member-major, (n*bs,)) and take one step. Full-size
        minibatches are gathered into fixed input buffers, and on CUDA the step is the replay of
        a graph captured on them. The last, smaller minibatch of an epoch (``full`` False) runs
        eagerly on its own size, or, with ``pad_last_minibatch`` (``SpeedConfig.reward_fixed_shapes``,
        on by default on CUDA), padded to
        ``batch_size`` pairs a member with rows of weight 0 and replayed from a graph of its own:
        the same step (the loss is the mean over the real pairs, the padding adds no gradient),
        but one input shape for every round, where each new size of that minibatch had cuDNN's
        benchmark mode tune its convolutions again (0.7-1 s a round on an H200, 2026-12-25h)."""
        size = idx.shape[0]
        weight = None
        if not full:
            if not (self.pad_last_minibatch and batch_size and size < batch_size * self.n_members):
                self._step(torch.stack([a[idx], b[idx]]), y[idx])
                return
            n = self.n_members
            k = size // n
            rows = idx.view(n, k)
            idx = torch.cat([rows, rows[:, :1].expand(n, batch_size - k)], dim=1).reshape(-1)
            size = idx.shape[0]
        key = (size, not full)
        if key not in self._static:
            self._static[key] = (torch.empty((2, size, *a.shape[1:]), dtype=torch.uint8, device=self.device),
                                 torch.empty(size, dtype=torch.long, device=self.device),
                                 torch.empty(size, dtype=torch.float32, device=self.device) if not full else None)
        images, labels, weight = self._static[key]
        torch.index_select(a, 0, idx, out=images[0])
        torch.index_select(b, 0, idx, out=images[1])
        torch.index_select(y, 0, idx, out=labels)
        if weight is not None:
            weight.view(self.n_members, -1).copy_(
                (torch.arange(size // self.n_members, device=self.device) < k).float().expand(self.n_members, -1))
        if self._graphs is None:
            self._step(images, labels, weight)
        else:
            self._graphs(("step", *key), lambda: self._step(images, labels, weight))

    def train_round(self, images_a, images_b, labels: np.ndarray,
                    epochs: int = 5, batch_size: int = 64, early_stop_acc: float = 0.97,
                    rng: np.random.Generator | None = None) -> dict:
        """Train on every labelled pair (labels -1 are dropped here); images_* uint8 (B, H, W, 3), numpy
        or torch (on any device). Returns training stats."""
        job = self.start_round(images_a, images_b, labels, epochs, batch_size, early_stop_acc, rng)
        while not job.poll(wait=True):
            pass
        return job.stats

    def start_round(self, images_a, images_b, labels: np.ndarray, epochs: int = 5, batch_size: int = 64,
                    early_stop_acc: float = 0.97, rng: np.random.Generator | None = None,
                    stream: "torch.cuda.Stream | None" = None) -> "RoundTraining":
        """``train_round`` as a job that queues one epoch at a time (on CUDA on ``stream``, after
        the current stream's queued work) and is advanced by ``poll()``; see ``RoundTraining``."""
        return RoundTraining(self, images_a, images_b, labels, epochs, batch_size, early_stop_acc,
                             rng or np.random.default_rng(), stream)

    def inference_copy(self) -> "RewardEnsemble":
        """A scoring-only ensemble with a copy of the current weights (``reward``, ``member_rewards``
        and ``features`` work; it cannot train). ``copy_weights_from`` refreshes it."""
        c = object.__new__(RewardEnsemble)
        for k in ("device", "bf16_inference", "bf16_training", "n_members", "image_size", "channels_last", "offset",
                  "member_offsets", "scale", "clip", "pessimism", "pad_last_minibatch"):
            setattr(c, k, getattr(self, k))
        c.net = copy.deepcopy(self.net).eval()
        for p_ in c.net.parameters():
            p_.requires_grad_(False)
        return c

    @torch.no_grad()
    def copy_weights_from(self, other: "RewardEnsemble") -> None:
        for mine, theirs in zip(self.net.parameters(), other.net.parameters()):
            mine.copy_(theirs)
        self.offset = other.offset
        self.member_offsets = other.member_offsets
        self.scale = other.scale
        self.clip = other.clip
        self.pessimism = other.pessimism

    @torch.no_grad()
    def accuracy(self, images_a, images_b, labels) -> float:
        """Accuracy of the ensemble-mean reward on labelled pairs (labels -1 ignored)."""
        labels = np.asarray(labels)
        keep = labels >= 0
        if not keep.any():
            return float("nan")
        ra = self.reward(images_a[keep], ragged=True).cpu().numpy()
        rb = self.reward(images_b[keep], ragged=True).cpu().numpy()
        return float(np.mean((rb > ra).astype(int) == labels[keep]))

    # -- checkpointing
    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "opt": self.opt.state_dict(),
                "rounds_trained": self.rounds_trained, "output": self.net.output, "offset": self.offset,
                "member_offsets": None if self.member_offsets is None else self.member_offsets.cpu(),
                "scale": self.scale, "clip": self.clip, "pessimism": self.pessimism}

    def load_state_dict(self, state: dict) -> None:
        if "members" in state:
            raise ValueError("this reward-model state is from before the stacked ensemble (2026-12-14); "
                             "it cannot be loaded by this version")
        if state.get("output", "tanh") != self.net.output:
            raise ValueError(f"this reward-model state has output {state.get('output', 'tanh')!r}, "
                             f"the model {self.net.output!r}")
        self.net.load_state_dict(state["net"])
        common.load_optimizer_state(self.opt, state["opt"])
        self.rounds_trained = int(state["rounds_trained"])
        self.offset = float(state.get("offset", 0.0))
        self.scale = float(state.get("scale", 1.0))
        # the reward the run gave SAC: the state's own pessimism (an audit scores as the run did)
        self.pessimism = check_pessimism(state.get("pessimism", 0.0))
        clip = state.get("clip")
        self.clip = None if clip is None else (float(clip[0]), float(clip[1]))
        mo = state.get("member_offsets")
        self.member_offsets = None if mo is None else mo.to(self.device)
        if self._graphs is not None:
            self._graphs.drop()    # the optimiser's state tensors were replaced


class RoundTraining:
    """One reward-training round (``RewardEnsemble.train_round``) as a job that never makes the
    host wait unless asked to: ``poll()`` queues the next epoch's minibatch steps (on CUDA on
    ``stream``, else on the current stream) and returns at once; a later ``poll()`` reads the
    epoch's loss and accuracy once its CUDA event has completed, then stops (accuracy above
    ``early_stop_acc``, or ``epochs`` done) or queues the next epoch. ``poll(wait=True)`` blocks
    until the queued epoch is done. ``done`` / ``stats`` as ``train_round`` returns them.

    The same steps, in the same order, with the same shuffles (drawn from ``rng`` as each epoch
    is queued) as the synchronous round: ``train_round`` is this job polled with ``wait=True``.
    While a job is in flight the ensemble's weights change under any other reader: score with
    an ``inference_copy`` meanwhile. On the CPU each epoch runs inside the ``poll`` that queues it
    (one per call without ``wait``)."""

    def __init__(self, ens: RewardEnsemble, images_a, images_b, labels, epochs: int, batch_size: int,
                 early_stop_acc: float, rng: np.random.Generator, stream=None):
        self.ens, self.epochs, self.batch_size, self.early_stop_acc, self.rng = ens, int(epochs), int(batch_size), \
            float(early_stop_acc), rng
        self.stream = stream if ens.device.type == "cuda" else None
        labels = np.asarray(labels)
        keep = labels >= 0
        self.n = int(keep.sum())
        self.stats = {"pairs": self.n, "epochs": 0, "loss": None, "acc": None}
        self.done = self.n == 0
        self._event = None
        if self.done:
            return
        # the labelled images go to the device once per round (uint8); minibatches are gathered
        # there, and loss/accuracy are summed there and read once per epoch
        self._host = []     # pinned host arrays of copies in flight
        if self.stream is not None:
            self.stream.wait_stream(torch.cuda.current_stream(ens.device))   # after what is queued now
        with self._on_stream():
            a, b = torch.as_tensor(images_a), torch.as_tensor(images_b)
            if not keep.all():
                rows = self._to_device(np.flatnonzero(keep)).to(a.device)
                a, b = a[rows], b[rows]
            self.a, self.b = a.to(ens.device).contiguous(), b.to(ens.device).contiguous()
            self.y = self._to_device(labels[keep].astype(np.int64))
        ens.net.train()

    def _on_stream(self):
        return contextlib.nullcontext() if self.stream is None else torch.cuda.stream(self.stream)

    def _to_device(self, arr: np.ndarray) -> torch.Tensor:
        """A host array on the ensemble's device. On a side stream through pinned memory: a copy
        from pageable memory would first wait for the stream's queued work, which follows the
        main stream's, and so stall the host."""
        t = torch.from_numpy(np.ascontiguousarray(arr))
        if self.stream is None:
            return t.to(self.ens.device)
        t = t.pin_memory()
        self._host.append(t)
        return t.to(self.ens.device, non_blocking=True)

    def _queue_epoch(self) -> None:
        ens, n, m, bs = self.ens, self.n, self.ens.n_members, self.batch_size
        full = n // bs
        with self._on_stream():
            # each member its own shuffling; minibatch s takes rows s*bs.. of every member's order
            orders = self._to_device(np.stack([self.rng.permutation(n) for _ in range(m)]))
            steps = orders[:, :full * bs].reshape(m, full, bs).transpose(0, 1).reshape(full, m * bs)
            ens._loss_sum.zero_()
            ens._correct.zero_()
            for s in range(full):
                ens._minibatch(self.a, self.b, self.y, steps[s], full=True)
            if full * bs < n:
                ens._minibatch(self.a, self.b, self.y, orders[:, full * bs:].reshape(-1), full=False, batch_size=bs)
            if ens.device.type == "cuda":
                self._event = torch.cuda.Event()
                self._event.record()
            else:
                self._event = True

    def poll(self, wait: bool = False) -> bool:
        """Advance the round as far as it goes without waiting (``wait``: until the epoch in
        flight is done). True once the round is over."""
        while not self.done:
            if self._event is None:
                self._queue_epoch()
                if not wait:       # one epoch per call (on the CPU it ran inside the call)
                    return False
            if self._event is not True:
                if wait:
                    self._event.synchronize()
                elif not self._event.query():
                    return False
            self._event = None
            self._host.clear()
            n, m = self.n, self.ens.n_members
            acc = float(self.ens._correct) / (n * m)
            self.stats.update(epochs=self.stats["epochs"] + 1, loss=float(self.ens._loss_sum) / (n * m), acc=acc)
            if acc > self.early_stop_acc or self.stats["epochs"] >= self.epochs:
                self.done = True
                self.ens.rounds_trained += 1
                self.ens.net.eval()
                self.a = self.b = self.y = None
        return True
