"""The image reward: an ensemble of 3 CNNs trained from pairwise preferences (Bradley-Terry).

Each member (RL-VLM-F's reward CNN):

    uint8 RGB (H, W, 3) -> /255 -> conv 16 k5 s3 -> ReLU -> conv 32 k3 s2 -> ReLU
    -> conv 64 k3 s2 -> ReLU -> conv 128 k3 s2 -> ReLU -> flatten -> linear -> 1 -> tanh

no padding; a 128x128 image gives 4x4x128 = 2048 features. The last layer starts small (uniform
+-1e-3). The reward of an image is the mean of the three members' outputs.

Bradley-Terry: P(first preferred) = exp(r_a) / (exp(r_a) + exp(r_b)), i.e. a 2-way softmax over
the two predicted rewards; the loss is the cross-entropy with the label (0 = first preferred,
1 = second). Labels -1 ("no preference") never reach training.

Training a round (``RewardEnsemble.train_round``): up to ``epochs`` passes over every stored label,
minibatches of 64, one Adam (lr 3e-4) over all three members, each member with its own shuffling
of the data; stop early once the training accuracy of an epoch (mean over the members) exceeds
0.97.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


def feature_dim(image_size: int) -> int:
    """Number of flattened conv features for a square input of ``image_size`` pixels."""
    s = image_size
    for k, st in ((5, 3), (3, 2), (3, 2), (3, 2)):
        s = (s - k) // st + 1
    return 128 * s * s


class RewardCNN(nn.Module):
    def __init__(self, image_size: int = 128):
        super().__init__()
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
        """x: float (B, 3, H, W) in [0, 1] -> reward (B,) in (-1, 1)."""
        return torch.tanh(self.head(self.convs(x))).squeeze(-1)


def to_input(images, device) -> torch.Tensor:
    """uint8 (B, H, W, 3) numpy/torch -> float (B, 3, H, W) in [0, 1] on ``device``."""
    x = torch.as_tensor(images, device=device)
    if x.dim() == 3:
        x = x.unsqueeze(0)
    return x.permute(0, 3, 1, 2).float().div_(255.0)


def bradley_terry_loss(r_a: torch.Tensor, r_b: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the 2-way softmax over (r_a, r_b) with labels in {0, 1}."""
    logits = torch.stack([r_a, r_b], dim=-1)
    return F.cross_entropy(logits, labels.long())


class RewardEnsemble:
    """Three ``RewardCNN`` members, one Adam over all of them."""

    def __init__(self, n_members: int = 3, image_size: int = 128, lr: float = 3e-4,
                 device: torch.device | str = "cpu", seed: int | None = None, bf16_inference: bool = False):
        self.device = torch.device(device)
        # inference only (scoring, relabelling, pool features): the convolutions under bfloat16
        # autocast, the linear head and tanh in float32; training always runs in float32
        self.bf16_inference = bool(bf16_inference)
        if seed is not None:
            torch.manual_seed(seed)
        self.members = nn.ModuleList([RewardCNN(image_size) for _ in range(n_members)]).to(self.device)
        self.opt = torch.optim.Adam(self.members.parameters(), lr=lr)
        self.image_size = image_size
        self.rounds_trained = 0

    # -- inference
    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16_inference)

    @torch.no_grad()
    def member_rewards(self, images, batch_size: int = 256) -> torch.Tensor:
        """(n_members, B) rewards for uint8 images (B, H, W, 3)."""
        self.members.eval()
        out = []
        for start in range(0, len(images), batch_size):
            x = to_input(images[start:start + batch_size], self.device)
            with self._autocast():
                feats = [m.features(x) for m in self.members]
            out.append(torch.stack([torch.tanh(m.head(f.float())).squeeze(-1) for m, f in zip(self.members, feats)]))
        if not out:
            return torch.zeros((len(self.members), 0), device=self.device)
        return torch.cat(out, dim=1)

    def reward(self, images, batch_size: int = 256) -> torch.Tensor:
        """Ensemble-mean reward (B,) for uint8 images (B, H, W, 3)."""
        return self.member_rewards(images, batch_size).mean(0)

    @torch.no_grad()
    def features(self, images, batch_size: int = 256) -> torch.Tensor:
        """Concatenated conv features of all members, (B, n_members * 2048)."""
        self.members.eval()
        out = []
        for start in range(0, len(images), batch_size):
            x = to_input(images[start:start + batch_size], self.device)
            with self._autocast():
                out.append(torch.cat([m.features(x) for m in self.members], dim=1).float())
        return torch.cat(out) if out else torch.zeros((0, len(self.members) * feature_dim(self.image_size)))

    # -- training
    def train_round(self, images_a, images_b, labels: np.ndarray,
                    epochs: int = 5, batch_size: int = 64, early_stop_acc: float = 0.97,
                    rng: np.random.Generator | None = None) -> dict:
        """Train on every labelled pair (labels -1 are dropped here); images_* uint8 (B, H, W, 3), numpy
        or torch (on any device). Returns training stats."""
        labels = np.asarray(labels)
        keep = labels >= 0
        n = int(keep.sum())
        stats = {"pairs": n, "epochs": 0, "loss": None, "acc": None}
        if n == 0:
            return stats
        rng = rng or np.random.default_rng()
        # the labelled images go to the device once per round (uint8); minibatches are gathered
        # there, and loss/accuracy are summed there and read once per epoch
        a, b = torch.as_tensor(images_a), torch.as_tensor(images_b)
        if not keep.all():
            rows = torch.as_tensor(np.flatnonzero(keep), device=a.device)
            a, b = a[rows], b[rows]
        a, b = a.to(self.device), b.to(self.device)
        y_t = torch.as_tensor(labels[keep], dtype=torch.long, device=self.device)
        self.members.train()
        for epoch in range(epochs):
            orders = [torch.as_tensor(rng.permutation(n), device=self.device) for _ in self.members]
            loss_sum = torch.zeros((), device=self.device)
            correct = torch.zeros((), device=self.device)
            for start in range(0, n, batch_size):
                total_loss = 0.0
                for member, order in zip(self.members, orders):   # each member its own shuffling
                    idx = order[start:start + batch_size]
                    ra, rb = member(to_input(a[idx], self.device)), member(to_input(b[idx], self.device))
                    yi = y_t[idx]
                    total_loss = total_loss + bradley_terry_loss(ra, rb, yi)
                    correct += ((rb > ra).long() == yi).sum()
                self.opt.zero_grad(set_to_none=True)
                total_loss.backward()
                self.opt.step()
                loss_sum += total_loss.detach() * len(idx)
            acc = float(correct) / (n * len(self.members))
            stats.update(epochs=epoch + 1, loss=float(loss_sum) / (n * len(self.members)), acc=acc)
            if acc > early_stop_acc:
                break
        self.rounds_trained += 1
        self.members.eval()
        return stats

    @torch.no_grad()
    def accuracy(self, images_a, images_b, labels) -> float:
        """Accuracy of the ensemble-mean reward on labelled pairs (labels -1 ignored)."""
        labels = np.asarray(labels)
        keep = labels >= 0
        if not keep.any():
            return float("nan")
        ra = self.reward(images_a[keep]).cpu().numpy()
        rb = self.reward(images_b[keep]).cpu().numpy()
        return float(np.mean((rb > ra).astype(int) == labels[keep]))

    # -- checkpointing
    def state_dict(self) -> dict:
        return {"members": self.members.state_dict(), "opt": self.opt.state_dict(),
                "rounds_trained": self.rounds_trained}

    def load_state_dict(self, state: dict) -> None:
        self.members.load_state_dict(state["members"])
        self.opt.load_state_dict(state["opt"])
        self.rounds_trained = int(state["rounds_trained"])
