"""The RAPID components and the label store, as train/rapid.py's loop uses them.

    component 1   ``UpdateBudget`` (``make_schedule``): parallel rollout with the adaptive SAC
                  update budget; the baseline's fixed ratio is ``sac.UpdatesPerTransition``
    component 2   single vs two-stage prompt: the labeller flag ``--prompt one|two``
                  (train/labelers.py)
    component 3   ``StabilityMonitor`` (``make_stability``): stop querying once the reward model
                  is stable on fixed anchor frames; ``drop_replay_images`` after the freeze
    component 4   ``pixel_features``, ``farthest_point_sample``, ``RepresentativePool``: diverse
                  query images; ``FifoPool`` is the baseline's (RL-VLM-F: the most recent images)
    labels        ``LabelStore``: every labelled pair on disk as it arrives (crash-safe)

Each is a small object with ``state_dict``/``load_state_dict`` where it has state, tested on its
own with the paper's numbers (tests/test_rapid_components.py).
"""
import argparse
import math
import pathlib
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402
from replay import VIEW_FIELDS, ReplayBuffer  # noqa: E402
from reward_model import RewardEnsemble  # noqa: E402
from sac import UpdatesPerTransition  # noqa: E402

IMAGE_SIZE = 128   # the side of the frames the loop stores, labels and scores

# --------------------------------------------------------------------------------------------
# component 1: parallel rollout with the adaptive update budget
# --------------------------------------------------------------------------------------------
class UpdateBudget:
    """RAPID's SAC update budget for N parallel envs.

    One loop iteration steps all envs once; it earns ``alpha`` updates per new transition, but
    never runs more than ``u_max`` of them, and at most one update of credit is carried over:

        b~ = min(b + alpha * dN, u_max + 1)
        n  = floor(min(b~, u_max))           SAC updates run in this iteration
        b  = b~ - n                          credit kept for the next one

    dN = transitions stored since the previous budgeted iteration. The seed-phase transitions
    count (``counts_seed_transitions``): with 50 envs and 10k seed steps the first budgeted
    iteration runs 50 updates and keeps 1 credit, the next runs 26, then 25 each.
    """

    counts_seed_transitions = True

    def __init__(self, alpha: float = 0.5, u_max: int = 50):
        if alpha < 0 or u_max < 1:
            raise ValueError(f"the update budget needs alpha >= 0 and u_max >= 1 (got {alpha}, {u_max})")
        self.alpha, self.u_max = float(alpha), int(u_max)
        self.credit = 0.0   # b

    def updates_for(self, new_transitions: int) -> int:
        b_tilde = min(self.credit + self.alpha * new_transitions, self.u_max + 1)
        n = int(math.floor(min(b_tilde, self.u_max)))
        self.credit = b_tilde - n
        return n

    def state_dict(self) -> dict:
        return {"credit": self.credit}

    def load_state_dict(self, state: dict) -> None:
        self.credit = float(state["credit"])


def make_schedule(args: argparse.Namespace):
    """``--update-cap 0``: the baseline's fixed ratio; else the RAPID budget."""
    if args.update_cap and args.update_cap > 0:
        return UpdateBudget(args.updates_per_step, args.update_cap)
    return UpdatesPerTransition(args.updates_per_step)


# --------------------------------------------------------------------------------------------
# component 2: single-request vs two-stage prompt
# --------------------------------------------------------------------------------------------
# The labeller owns the prompt (train/labelers.py, flag --prompt): 'two' = RL-VLM-F's analysis
# call then a text-only label call (two requests per comparison); 'one' = RAPID's single request
# that ends with 'LABEL: <0|1|-1>'. The presets above set it; config.json records it as 'prompt'.


# --------------------------------------------------------------------------------------------
# component 3: stability stopping
# --------------------------------------------------------------------------------------------
def pair_view(pairs: dict, side: str, rows) -> dict | None:
    """The labeller's ``view_a``/``view_b`` for ``rows`` of a round's pairs: the stored
    ``VIEW_FIELDS`` of side ``a`` or ``b`` as a dict of arrays (None for a round written before
    they were stored)."""
    v = pairs.get(f"view_{side}")
    if v is None:
        return None
    v = np.asarray(v)[np.asarray(rows)]
    return {k: v[:, j] for j, k in enumerate(VIEW_FIELDS)}


class StabilityMonitor:
    """Decides when the reward model has stopped changing, so that VLM queries can stop.

    Anchors: ``n_anchors`` images of the replay buffer, evenly spaced over the stored entries
    (oldest to newest), taken at the first check (right after the first labelling) and then
    fixed (copied, so the ring buffer overwriting them changes nothing). After each reward
    update the ensemble-mean rewards r_t on the anchors are compared with those of the previous
    update r_{t-1}:

        rho_t   = Pearson(r_t, r_{t-1})
        delta_t = mean |r_t - r_{t-1}|
        stable  = rho_t >= rho_min  and  delta_t <= delta_max

    ``delta_max`` is in the units of the paper's tanh-bounded reward (a range of width 2). An
    unbounded (linear) reward head has no such units, and Bradley-Terry fixes it only up to an
    additive constant, which drifts from round to round. With ``scale_free`` both anchor vectors
    are first centred on their means and the difference is measured in half-ranges of r_{t-1}:

        delta_t = mean |(r_t - mean r_t) - (r_{t-1} - mean r_{t-1})| / ((max r_{t-1} - min r_{t-1}) / 2)

    so a reward spanning [-1, 1] on the anchors gets the same delta as the paper's, and a shift
    of the whole reward counts as no change (it changes no preference and no policy gradient).

    ``streak`` counts consecutive stable checks (an unstable one resets it to 0); at
    ``streak == patience`` the monitor says freeze. The first check only records r_1. A constant
    prediction has no correlation (NaN) and is never stable.

    A round that gave the model nothing new to learn (no valid label: every answer -1, or the
    first round, which is not trained on) is not a check: :meth:`skip` records it and leaves the
    streak and the reference rewards as they were. Otherwise a labeller that answers mostly -1
    would freeze the run on an untrained reward (nothing moves when nothing is learned).
    """

    def __init__(self, n_anchors: int = 512, rho_min: float = 0.99, delta_max: float = 0.025, patience: int = 2,
                 scale_free: bool = False):
        if n_anchors < 2 or patience < 1:
            raise ValueError(f"stability needs at least 2 anchors and patience >= 1 (got {n_anchors}, {patience})")
        self.n_anchors, self.rho_min, self.delta_max, self.patience = int(n_anchors), rho_min, delta_max, int(patience)
        self.scale_free = bool(scale_free)
        self.anchor_images: torch.Tensor | None = None
        self.anchor_slots: torch.Tensor | None = None
        self.previous: torch.Tensor | None = None
        self.primed_from: int | None = None     # prime(): where the round's new frames start in previous
        self.streak = 0
        self.checks = 0
        self.last: dict = {}

    def set_anchors(self, buffer: ReplayBuffer) -> None:
        self.anchor_slots, self.anchor_images = evenly_spaced(buffer, self.n_anchors)

    def observe(self, predictions: torch.Tensor) -> bool:
        """Record the anchor rewards of one reward update; True once the model counts as stable.
        The frames may grow from check to check (``--stability-frames anchors+labels``: new
        labelled images appended): a check compares the frames both updates scored, the
        previous check's, which come first. After :meth:`prime` (``anchors+labels+round``) the
        previous rewards also cover the frames new since the last check, scored by the model
        before this update; those new frames' own delta (``delta_round``, measured as ``delta``
        is, against the whole previous vector's mean and range) must pass ``delta_max`` too."""
        current = torch.as_tensor(predictions).detach().double().flatten().cpu()
        self.checks += 1
        if self.previous is None:
            self.last = {"check": self.checks, "rho": None, "delta": None, "stable": False, "streak": 0,
                         "frames": len(current)}
        else:
            if len(current) < len(self.previous):
                raise ValueError(f"stability frames shrank from {len(self.previous)} to {len(current)}")
            shared = current[:len(self.previous)]
            rho = float(common.pearson(shared, self.previous))
            delta = self.delta(shared, self.previous)
            stable = rho >= self.rho_min and delta <= self.delta_max   # NaN rho: False
            self.last = {"check": self.checks, "rho": None if math.isnan(rho) else round(rho, 6),
                         "delta": round(delta, 6) if math.isfinite(delta) else None}
            if self.primed_from is not None:
                new = slice(self.primed_from, len(self.previous))
                d_round = self.delta(shared, self.previous, part=new) if new.stop > new.start else 0.0
                stable = stable and d_round <= self.delta_max
                self.last.update(delta_round=round(d_round, 6) if math.isfinite(d_round) else None,
                                 round_frames=new.stop - new.start)
            self.streak = self.streak + 1 if stable else 0
            self.last.update(stable=bool(stable), streak=self.streak, frames=len(self.previous))
        self.previous = current
        self.primed_from = None
        return self.streak >= self.patience

    def prime(self, ensemble: RewardEnsemble, extra: torch.Tensor | None) -> None:
        """``--stability-frames anchors+labels+round``, right before a reward update: score the
        anchors and ``extra`` (every labelled frame, the round's new ones last) with the model as
        it is, i.e. the previous check's model, so that the check after the update also sees how
        the round's labels moved the reward on their own frames. Only once a check has been made
        (the first check has nothing to compare with)."""
        if self.previous is None or self.anchor_images is None:
            return
        frames = self.frames(extra)
        if len(frames) > len(self.previous):
            before = torch.as_tensor(ensemble.reward(frames, centred=False, ragged=True)).detach().double().flatten().cpu()
            self.primed_from = len(self.previous)
            self.previous = torch.cat([self.previous, before[len(self.previous):]])

    def frames(self, extra: torch.Tensor | None) -> torch.Tensor:
        return self.anchor_images if extra is None or not len(extra) else \
            torch.cat([self.anchor_images, extra.to(self.anchor_images.device)])

    def delta(self, current: torch.Tensor, previous: torch.Tensor, part: slice = slice(None)) -> float:
        """delta_t of the class docstring (raw, or centred and in half-ranges with ``scale_free``);
        inf when ``scale_free`` and the previous rewards are constant (no scale to measure in).
        ``part``: the mean over those frames only (centring and range still from all of them)."""
        if not self.scale_free:
            return float((current - previous)[part].abs().mean())
        half_range = float(previous.max() - previous.min()) / 2
        if not half_range > 0:
            return math.inf
        return float(((current - current.mean()) - (previous - previous.mean()))[part].abs().mean()) / half_range

    def update(self, ensemble: RewardEnsemble, buffer: ReplayBuffer, extra: torch.Tensor | None = None) -> bool:
        """The Trainer's seam: called after every reward update. ``extra``: more frames scored
        after the anchors (a prefix of them must be the previous check's extra frames)."""
        if self.anchor_images is None:
            self.set_anchors(buffer)
        return self.observe(ensemble.reward(self.frames(extra), centred=False, ragged=True))

    def skip(self, buffer: ReplayBuffer, reason: str) -> None:
        """A round that is not a check (see the class docstring): the anchors are taken if this
        is the first round, nothing else changes."""
        if self.anchor_images is None:
            self.set_anchors(buffer)
        self.primed_from = None   # the primed frames were scored by the unchanged model: they stay as reference
        self.last = {"check": None, "skipped": reason, "stable": False, "streak": self.streak}

    def state_dict(self) -> dict:
        return {"anchor_images": None if self.anchor_images is None else self.anchor_images.cpu(),
                "anchor_slots": self.anchor_slots, "previous": self.previous, "primed_from": self.primed_from,
                "streak": self.streak, "checks": self.checks, "last": self.last}

    def load_state_dict(self, state: dict, device: torch.device | str = "cpu") -> None:
        images = state["anchor_images"]
        self.anchor_images = None if images is None else images.to(device)
        self.anchor_slots, self.previous = state["anchor_slots"], state["previous"]
        self.streak, self.checks, self.last = int(state["streak"]), int(state["checks"]), dict(state["last"])
        self.primed_from = state.get("primed_from")


def evenly_spaced(buffer: ReplayBuffer, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` stored entries evenly spaced over the replay buffer: their slots (CPU) and a copy of
    their images (the stability anchors, and the frames ``--reward-centre`` centres on)."""
    stored = buffer.stored_indices()
    n = min(int(n), len(stored))
    if n < 2:
        raise RuntimeError("anchor frames need at least two stored images")
    pick = torch.linspace(0, len(stored) - 1, n, device=stored.device).round().long()
    return stored[pick].cpu(), buffer.images[stored[pick]].clone()


STABILITY_FRAMES = ("anchors", "anchors+labels", "anchors+labels+round")


def make_stability(args: argparse.Namespace) -> StabilityMonitor | None:
    if not args.stability:
        return None
    return StabilityMonitor(args.anchors, args.stability_rho, args.stability_delta, args.stability_patience,
                            scale_free=getattr(args, "reward_output", "tanh") == "linear")


class FreezeGuard:
    """Beyond the paper, opt-in (``--freeze-guard A``): the stability check's freeze must also find
    that the reward agrees with the labeller on labels it has not been trained on.

    Each reward update records how often the reward as it was before the update ordered that
    round's new answers as the labeller did (``new_labels`` in events.jsonl: ``acc`` over ``pairs``
    valid answers). When the stability monitor says freeze, the guard pools the last ``rounds`` such
    records (weighted by their pairs) and lets the freeze happen only if the pooled agreement is at
    least ``min_agreement``; with fewer records than ``rounds`` it holds. A held freeze leaves the
    monitor's streak as it is, so the next stable check with enough agreement freezes. The freeze
    rule of the paper asks only whether the reward stopped changing, and a reward can settle on a
    rule that fits noisy labels without following the task (docs/study.md: the failed stand-in
    runs read 47-51 % pooled, those that learned 53-59 %, chance being 50 % and the stand-in's own
    ceiling ~65 %)."""

    def __init__(self, min_agreement: float, rounds: int = 5):
        if not 0.0 < float(min_agreement) <= 1.0:
            raise ValueError(f"--freeze-guard must be in (0, 1], got {min_agreement}")
        if int(rounds) < 1:
            raise ValueError(f"--freeze-guard-rounds must be >= 1, got {rounds}")
        self.min_agreement, self.rounds = float(min_agreement), int(rounds)
        self.history: list[tuple[int, float, int]] = []     # (round, agreement, valid pairs)
        self.held = 0                                       # freezes held so far

    def observe(self, round_: int, new_labels: dict | None) -> None:
        """Record one reward update's agreement with its round's new labels (None: nothing to
        score, e.g. the first trained round or a round without a valid answer)."""
        if new_labels and int(new_labels.get("pairs", 0)) > 0 and new_labels.get("acc") is not None:
            self.history.append((int(round_), float(new_labels["acc"]), int(new_labels["pairs"])))

    def check(self) -> dict:
        """Whether a freeze may happen now, and what that rests on (for the stability event)."""
        last = self.history[-self.rounds:]
        pairs = sum(n for _, _, n in last)
        pooled = sum(a * n for _, a, n in last) / pairs if pairs else None
        allows = len(last) >= self.rounds and pooled is not None and pooled >= self.min_agreement
        if not allows:
            self.held += 1
        return {"pooled": None if pooled is None else round(pooled, 4), "pairs": pairs, "rounds": len(last),
                "min_agreement": self.min_agreement, "allows": bool(allows), "held_so_far": self.held}

    def state_dict(self) -> dict:
        return {"history": [list(h) for h in self.history], "held": self.held}

    def load_state_dict(self, state: dict) -> None:
        self.history = [(int(r), float(a), int(n)) for r, a, n in state["history"]]
        self.held = int(state["held"])


def flip_information_ratio(flip_rate: float) -> float:
    """The most of a noiseless label's information a label flipped at random with probability
    ``flip_rate`` holds: the Fisher information about the reward difference d of
    P = e + (1 - 2e) sigmoid(d) is (1 - 2e)^2 sigmoid'(d)^2 / (P (1 - P)), a share
    (1 - 2e)^2 sigmoid (1 - sigmoid) / (P (1 - P)) of a noiseless label's, largest, (1 - 2e)^2, at
    d = 0 (P being sigmoid pulled towards 1/2, P (1 - P) >= sigmoid (1 - sigmoid)). 0.0912 at 0.349
    (Gemma 3 12B's single-prompt error): eleven such labels carry about what one noiseless one does."""
    e = min(max(float(flip_rate), 0.0), 0.5)
    return (1.0 - 2.0 * e) ** 2


class InformationGuard:
    """Beyond the paper, opt-in (``--freeze-min-worth N``): the stability check's freeze must also
    find that the answered labels so far carry at least what ``N`` noiseless labels carry, each
    label counting :func:`flip_information_ratio` of the labeller's flip rate (docs/study.md, "How
    much a flipped label is worth": C5 froze the stand-in's Soccer runs on 573-760 labels, worth
    52-69 noiseless ones, where the noiseless runs froze on 584-829). The stability rule asks only
    whether the reward stopped changing; with a noisy labeller it stops changing on too little.
    A held freeze leaves the monitor's streak as it is: the next stable check with enough labels
    freezes. With flips at 0.349 and N = 700 the freeze waits for 7,676 answered labels."""

    def __init__(self, min_worth: float, flip_rate: float):
        if not float(min_worth) > 0:
            raise ValueError(f"--freeze-min-worth must be > 0, got {min_worth}")
        if not 0.0 <= float(flip_rate) < 0.5:
            raise ValueError(f"the labeller's flip rate must be in [0, 0.5), got {flip_rate}")
        self.min_worth, self.flip_rate = float(min_worth), float(flip_rate)
        self.ratio = flip_information_ratio(self.flip_rate)
        self.held = 0

    def labels_needed(self) -> int:
        return math.ceil(self.min_worth / self.ratio - 1e-9)

    def check(self, answered: int) -> dict:
        """Whether a freeze may happen with ``answered`` labels (valid answers) so far."""
        worth = int(answered) * self.ratio
        allows = worth >= self.min_worth - 1e-9
        if not allows:
            self.held += 1
        return {"labels": int(answered), "worth": round(worth, 2), "min_worth": self.min_worth,
                "flip_rate": self.flip_rate, "allows": bool(allows), "held_so_far": self.held}

    def state_dict(self) -> dict:
        return {"held": self.held}

    def load_state_dict(self, state: dict) -> None:
        self.held = int(state["held"])


def make_information_guard(args: argparse.Namespace) -> InformationGuard | None:
    worth = getattr(args, "freeze_min_worth", None)
    if worth is None:
        return None
    if not args.stability:
        raise ValueError("--freeze-min-worth guards the stability check's freeze: it needs --stability "
                         "(C4, C5 or --stability)")
    return InformationGuard(worth, args.freeze_flip_rate)


def make_freeze_guard(args: argparse.Namespace) -> FreezeGuard | None:
    guard = getattr(args, "freeze_guard", None)
    if guard is None:
        return None
    if not args.stability:
        raise ValueError("--freeze-guard guards the stability check's freeze: it needs --stability "
                         "(C4, C5 or --stability)")
    return FreezeGuard(guard, getattr(args, "freeze_guard_rounds", 5))


def drop_replay_images(buffer: ReplayBuffer) -> int:
    """After the freeze nothing reads the stored images (no pool, no relabelling, the reward of a
    new transition is computed once before it is stored): free them. Later ``add`` calls ignore
    images, and checkpoints save the buffer without them. Returns the bytes freed. On CUDA the
    freed blocks go back to the device (not only to torch's cache), for other runs on the card."""
    if buffer.images is None:
        return 0
    freed = buffer.images.numel()
    buffer.images = None
    buffer.image_shape = None
    if buffer.device.type == "cuda":
        torch.cuda.empty_cache()
    return int(freed)


# --------------------------------------------------------------------------------------------
# component 4: representative sampling (greedy farthest-point selection of the query pool)
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def pixel_features(images, res: int = 16) -> torch.Tensor:
    """uint8 RGB (B, H, W, 3) -> grayscale, resized to res x res (bilinear, anti-aliased so every
    pixel contributes), flattened and L2-normalised: (B, res*res) float32."""
    x = torch.as_tensor(images)
    luma = torch.tensor([0.299, 0.587, 0.114], device=x.device) / 255.0   # ITU-R BT.601 weights
    gray = (x.float() @ luma).unsqueeze(1)                                  # (B, 1, H, W) in [0, 1]
    small = F.interpolate(gray, size=(res, res), mode="bilinear", align_corners=False, antialias=True)
    return F.normalize(small.flatten(1), dim=1)


@torch.no_grad()
def farthest_point_sample(features: torch.Tensor, k: int) -> torch.Tensor:
    """Greedy farthest-point selection of ``min(k, M)`` rows of ``features`` (M, D).

    Starts at the middle candidate (index M // 2); each step adds the candidate whose minimum L2
    distance to the already selected set is largest. Keeps one running minimum-distance vector,
    so the cost is O(M * K) distance evaluations. Returns the selected row indices in the order
    they were picked, without duplicates (selected rows are excluded even when distances tie at 0).
    """
    features = torch.as_tensor(features).float()
    m = features.shape[0]
    k = min(int(k), m)
    if k <= 0:
        return torch.zeros(0, dtype=torch.long)
    chosen = torch.empty(k, dtype=torch.long, device=features.device)
    chosen[0] = m // 2
    min_dist = torch.linalg.vector_norm(features - features[m // 2], dim=1)
    min_dist[m // 2] = -1.0
    for i in range(1, k):
        nxt = torch.argmax(min_dist)
        chosen[i] = nxt
        min_dist = torch.minimum(min_dist, torch.linalg.vector_norm(features - features[nxt], dim=1))
        min_dist[chosen[:i + 1]] = -1.0
    return chosen.cpu()


# --------------------------------------------------------------------------------------------
# the query pools
# --------------------------------------------------------------------------------------------
PAIR_SCOPES = ("any", "episode")


class FifoPool:
    """RL-VLM-F's query pool: the ``size`` most recently stored images; pairs are two distinct
    entries drawn uniformly from it.

    ``scope="episode"`` (beyond the paper, ``--pair-scope episode``): the first image of a pair is
    drawn from the pool as before, the second uniformly among the other considered images of the
    same episode (``ReplayBuffer.episode``), so both sides show one object placement. A pool image
    whose episode has no other considered image is paired across episodes as with ``any``; the
    round's ``pool`` event counts those (``cross_episode_pairs``)."""

    name = "fifo"

    def __init__(self, size: int, scope: str = "any"):
        if scope not in PAIR_SCOPES:
            raise ValueError(f"unknown --pair-scope {scope!r} ({' or '.join(PAIR_SCOPES)})")
        self.size, self.scope = size, scope
        self.candidates = torch.zeros(0, dtype=torch.long)
        self.considered = self.episodes = None   # all considered slots and their episode keys (scope episode)

    def build(self, buffer: ReplayBuffer, ensemble: RewardEnsemble | None = None) -> None:
        self.candidates = buffer.recent_indices(self.size).cpu()
        self.keep_episodes(buffer, self.candidates)
        self.info = {"sampling": self.name, "pool": len(self.candidates)}

    def keep_episodes(self, buffer: ReplayBuffer, considered: torch.Tensor) -> None:
        if self.scope == "episode":
            self.considered = considered.cpu().numpy()
            self.episodes = buffer.episode[considered.to(buffer.episode.device)].cpu().numpy()

    def sample_pairs(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        m = len(self.candidates)
        if m < 2:
            raise RuntimeError("the query pool needs at least two images")
        a = rng.integers(0, m, size=n)
        b = (a + rng.integers(1, m, size=n)) % m  # never the same entry as a
        slots_a, slots_b = self.candidates[a].numpy(), self.candidates[b].numpy()
        if self.scope == "episode":
            slots_b, cross = self.same_episode(slots_a, slots_b, rng)
            self.info.update(pair_scope="episode", cross_episode_pairs=cross)
        return slots_a, slots_b

    def same_episode(self, slots_a: np.ndarray, fallback: np.ndarray, rng: np.random.Generator):
        """For each slot of ``slots_a``, another considered slot of its episode (uniformly), or
        ``fallback``'s entry where there is none (episode key -1 counts as unknown: none)."""
        key_of = dict(zip(self.considered.tolist(), self.episodes.tolist()))
        out, cross = fallback.copy(), 0
        for i, slot in enumerate(slots_a.tolist()):
            key = key_of.get(slot, -1)
            mates = self.considered[(self.episodes == key) & (self.considered != slot)] if key >= 0 else ()
            if len(mates):
                out[i] = mates[rng.integers(0, len(mates))]
            else:
                cross += 1
        return out, cross


class RepresentativePool(FifoPool):
    """RAPID's query pool: of the ``candidates`` most recently stored images, the ``pool_size``
    most spread out, chosen by ``farthest_point_sample`` on their features (``pixels``: a
    ``feature_res`` x ``feature_res`` grayscale thumbnail, L2-normalised; ``encoder``: the
    current reward ensemble's concatenated conv features, 3 x 2048). Rebuilt before every
    labelling round; pairs are two distinct pool images drawn uniformly (as ``FifoPool``)."""

    name = "representative"

    def __init__(self, candidates: int = 5000, pool_size: int = 50, features: str = "pixels", res: int = 16,
                 batch: int = 512, scope: str = "any"):
        if features not in ("pixels", "encoder"):
            raise ValueError(f"unknown --sample-features {features!r} (pixels or encoder)")
        super().__init__(pool_size, scope)
        self.n_candidates, self.features, self.res, self.batch = int(candidates), features, int(res), int(batch)

    def candidate_features(self, buffer: ReplayBuffer, slots: torch.Tensor, ensemble: RewardEnsemble | None):
        out = []
        for start in range(0, len(slots), self.batch):
            images = buffer.images[slots[start:start + self.batch]]
            if self.features == "pixels":
                out.append(pixel_features(images, self.res))
            else:
                if ensemble is None:
                    raise ValueError("--sample-features encoder needs the reward ensemble")
                out.append(ensemble.features(images).float())
        return torch.cat(out)

    def build(self, buffer: ReplayBuffer, ensemble: RewardEnsemble | None = None) -> None:
        t = time.time()
        slots = buffer.recent_indices(self.n_candidates)
        feats = self.candidate_features(buffer, slots, ensemble)
        picked = farthest_point_sample(feats, self.size)
        self.candidates = slots.cpu()[picked]
        self.keep_episodes(buffer, slots)
        self.info = {"sampling": self.name, "method": "farthest_point", "candidates": len(slots),
                     "pool": len(self.candidates), "features": self.features,
                     "feature_dim": int(feats.shape[1]), "build_s": round(time.time() - t, 3),
                     "slots": self.candidates.tolist()}


SCALE_FRAMES = 4096  # --reward-scale unit: at most this many labelled images enter the scale


def check_reward_options(args: argparse.Namespace) -> None:
    """The reward's post-processing flags that need the centring (they act on the centred reward)."""
    if getattr(args, "reward_scale", "none") != "none" and args.reward_centre != "anchors":
        raise SystemExit("--reward-scale unit needs --reward-centre anchors: the scale is taken after the centring")
    if getattr(args, "reward_clip", "none") != "none" and args.reward_centre != "anchors":
        raise SystemExit("--reward-clip labelled needs --reward-centre anchors: the range is taken after the centring")
    bonus = getattr(args, "success_bonus", 0.0)
    if bonus and args.reward != "privileged":
        raise SystemExit("--success-bonus is a setting of --reward privileged (a learned reward has no success term)")
    if not (bonus >= 0.0 and bonus == bonus and bonus != float("inf")):
        raise SystemExit(f"--success-bonus must be a finite number >= 0, got {bonus}")


def privileged_source(bonus: float) -> str:
    """config.json's ``reward_source`` of a ``--reward privileged`` run."""
    return "privileged progress" if not bonus else f"privileged progress + {bonus:g} x success"


def make_pool(args: argparse.Namespace):
    if args.sampling == "representative":
        return RepresentativePool(args.candidates, args.pool_size, args.sample_features, args.feature_res,
                                  scope=getattr(args, "pair_scope", "any"))
    return FifoPool(args.query_pool, getattr(args, "pair_scope", "any"))


# --------------------------------------------------------------------------------------------
# labelled pairs on disk
# --------------------------------------------------------------------------------------------
class LabelStore:
    """The labelled pairs of a run, on disk as they arrive.

    ``labels/round_NNNN.npz`` holds a round's images (and privileged progress/success) and is
    written *before* the labeller is asked; ``labels.jsonl`` gets one fsync'ed line per answered
    pair. A round whose npz exists is never sampled again: after a crash or resume its stored
    answers are reused and only unanswered pairs go to the labeller.
    """

    def __init__(self, run: common.RunDir, device: torch.device | str = "cpu"):
        self.run = run
        self.dir = run / "labels"
        self.dir.mkdir(exist_ok=True)
        self.answers: dict[int, dict[int, int]] = {}  # round -> pair -> label
        for rec in run.read_jsonl("labels.jsonl"):
            self.answers.setdefault(int(rec["round"]), {})[int(rec["pair"])] = int(rec["label"])
        # the answered pairs of the rounds in self._cached, on the device, for reward training
        self.device = torch.device(device)
        self._cached: list[int] = []
        self._a = self._b = None
        self._n = 0
        self._labels: list[np.ndarray] = []

    def round_path(self, r: int) -> pathlib.Path:
        return self.dir / f"round_{r:04d}.npz"

    def has_round(self, r: int) -> bool:
        return self.round_path(r).exists()

    def save_round(self, r: int, pairs: dict) -> None:
        common.atomic_savez(self.round_path(r), **pairs)

    def load_round(self, r: int) -> dict:
        with np.load(self.round_path(r)) as z:
            return {k: z[k] for k in z.files}

    def append_answers(self, r: int, pairs: dict, labels: np.ndarray, which: np.ndarray, env_steps: int) -> None:
        recs = []
        for i in which:
            recs.append({"round": r, "pair": int(i), "label": int(labels[i]), "env_steps": env_steps,
                         "progress_a": float(pairs["progress_a"][i]), "progress_b": float(pairs["progress_b"][i]),
                         "success_a": bool(pairs["success_a"][i]), "success_b": bool(pairs["success_b"][i]),
                         **{f"{k}_{side}": round(float(v[k][0]), 5) for side in "ab"
                            for v in [pair_view(pairs, side, [i])] if v is not None for k in v}})
            self.answers.setdefault(r, {})[int(i)] = int(labels[i])
        self.run.append_jsonl("labels.jsonl", recs)

    def dataset(self, rounds: range) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """All answered pairs of ``rounds`` (finished rounds): images_a, images_b as uint8 tensors
        on the store's device, and the labels (numpy; -1 included).

        The images live in one growing buffer per side on the device: a round's answered pairs
        are appended once, when a call first includes it (the trainer asks for range(k) with k
        growing), so a round costs its own 40 pairs of copying, not all the labels again. A call
        that is not an extension of the previous one rebuilds the buffer."""
        rounds = list(rounds)
        if rounds[:len(self._cached)] != self._cached:
            self._cached, self._n, self._labels = [], 0, []
        for r in rounds[len(self._cached):]:
            answers = self.answers.get(r, {})
            idx = np.array(sorted(answers), dtype=np.int64)
            if len(idx):
                d = self.load_round(r)
                self._append(d["images_a"][idx], d["images_b"][idx])
                self._labels.append(np.array([answers[i] for i in idx], np.int64))
            self._cached.append(r)
        if self._n == 0:
            empty = torch.zeros((0, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=torch.uint8, device=self.device)
            return empty, empty, np.zeros(0, np.int64)
        return self._a[:self._n], self._b[:self._n], np.concatenate(self._labels)

    def _append(self, images_a: np.ndarray, images_b: np.ndarray) -> None:
        k = len(images_a)
        if self._a is None or self._n + k > len(self._a):      # grow (doubling: amortised copies)
            cap = max(2 * (0 if self._a is None else len(self._a)), self._n + k, 256)
            grown = [torch.empty((cap, *images_a.shape[1:]), dtype=torch.uint8, device=self.device) for _ in range(2)]
            if self._a is not None:
                grown[0][:self._n], grown[1][:self._n] = self._a[:self._n], self._b[:self._n]
            self._a, self._b = grown
        self._a[self._n:self._n + k] = torch.as_tensor(images_a, device=self.device)
        self._b[self._n:self._n + k] = torch.as_tensor(images_b, device=self.device)
        self._n += k

    def count(self, rounds: range) -> tuple[int, int]:
        """(answered pairs, answered with a preference) over ``rounds``."""
        n = v = 0
        for r in rounds:
            ans = self.answers.get(r, {})
            n += len(ans)
            v += sum(1 for x in ans.values() if x >= 0)
        return n, v
