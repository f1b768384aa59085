"""Replay buffer for SAC with the camera image of every transition's next state.

Each entry holds ``obs, action, reward, next_obs, terminated`` for SAC, the 128x128x3 uint8
image of the next state (what the reward CNN scores), and the privileged ``progress``/``success``
of the next state (read only by the scripted oracle and by evaluation, never by the learner).

Storage is preallocated torch tensors on one device (CPU RAM by default, or the GPU). Because the
allocation is lazy at the OS level, a too-large buffer would only fail much later, mid-run; so the
constructor first compares ``capacity x bytes_per_entry`` with the free memory of that device and
stops with a ``ReplayMemoryError`` that says how much is needed and how much is there.

The images (49 KB an entry at 128x128, 98% of it) live in an ``ImageStore``: on a GPU, where an
allocation is real at once, in chunks of ``IMAGE_CHUNK`` entries allocated as the buffer first
fills them. A C5 run drops its images at the freeze (60-115k env steps on the GPU runs), so a
500k buffer (the paper's) holds 3-6 GB of images there instead of 24.5 GB, and several runs fit
one card. On the CPU the OS already allocates pages as they are written: one chunk.

SAC's fields (obs, next_obs, action, reward and terminated as 0/1) share one float32 row per
entry, each a column view of it: a minibatch is one gather of 512 rows, not five (on the GPU five
small gathers were ~5% of a SAC update's kernel time).

``relabel(reward_fn)`` rewrites the reward of *every* stored entry, in batches, including the
entries written after the ring buffer wrapped around (BPref issue #7 skipped those).
"""

from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import common  # noqa: E402


# what the camera shows of the task per stored next state, as numbers (the env's visible_state()):
# the columns of ReplayBuffer.view, read by the oracle's "visible" rule only
VIEW_FIELDS = ("task_progress", "gripper_distance")


class ReplayMemoryError(MemoryError):
    """The requested replay capacity does not fit in the free memory of its device."""


def bytes_per_entry(obs_dim: int, act_dim: int, image_shape: tuple | None) -> int:
    """Bytes one stored transition takes (float32 obs/next_obs/action/reward/terminated/progress,
    the two ``VIEW_FIELDS``, the success flag, uint8 image)."""
    n = 4 * (2 * obs_dim + act_dim + 2) + 4 * (1 + len(VIEW_FIELDS)) + 1 + 8  # SAC's row; progress, view; success; episode
    if image_shape is not None:
        n += int(np.prod(image_shape))
    return n


def check_memory(capacity: int, obs_dim: int, act_dim: int, image_shape: tuple | None,
                 device: torch.device | str = "cpu", headroom: float = 0.9,
                 available: int | None = None) -> int:
    """Raise ``ReplayMemoryError`` unless ``capacity`` entries fit into ``headroom`` x the free
    memory of ``device``. Returns the number of bytes needed."""
    per = bytes_per_entry(obs_dim, act_dim, image_shape)
    needed = capacity * per
    free = common.available_memory(device) if available is None else int(available)
    usable = int(free * headroom)
    if needed > usable:
        where = "GPU memory" if torch.device(device).type == "cuda" else "RAM"
        fits = max(usable // per, 0)
        raise ReplayMemoryError(
            f"replay buffer of capacity {capacity:,} needs {common.format_bytes(needed)} "
            f"({per:,} bytes per entry) but only {common.format_bytes(free)} of {where} is free "
            f"({int(headroom * 100)}% of it may be used); lower --replay-capacity to at most "
            f"{fits:,} or free memory")
    return needed


IMAGE_CHUNK = 65_536   # images per chunk of an ImageStore on CUDA (3.2 GB at 128x128x3)


class ImageStore:
    """uint8 images (capacity, H, W, C) in chunks of ``chunk`` entries, each allocated when a slot
    of it is first written. Indexing as a tensor's first dimension: an int, a slice (a view when
    it lies in one chunk) or an index tensor (a gather); writes take contiguous slices. Slots never
    written cannot be read before they are (readers read stored slots only)."""

    def __init__(self, capacity: int, shape: tuple, device: torch.device, chunk: int | None = None):
        self.capacity, self.image_shape, self.device = int(capacity), tuple(shape), torch.device(device)
        self.chunk = max(1, min(int(chunk or self.capacity), self.capacity))
        self.dtype = torch.uint8
        self._chunks: list[torch.Tensor] = []

    @property
    def shape(self) -> tuple:
        return (self.capacity, *self.image_shape)

    def __len__(self) -> int:
        return self.capacity

    def allocated(self) -> int:
        """Entries allocated so far."""
        return sum(len(c) for c in self._chunks)

    def numel(self) -> int:
        """Bytes (uint8 elements) allocated so far."""
        return sum(c.numel() for c in self._chunks)

    def _ensure(self, stop: int) -> None:
        while self.allocated() < stop:
            rows = min(self.chunk, self.capacity - self.allocated())
            try:
                self._chunks.append(torch.empty((rows, *self.image_shape), dtype=self.dtype, device=self.device))
            except torch.OutOfMemoryError as e:
                raise ReplayMemoryError(
                    f"the replay buffer's images could not grow past {self.allocated():,} of {self.capacity:,} "
                    f"entries ({common.format_bytes(rows * int(np.prod(self.image_shape)))} more were needed on "
                    f"{self.device}; another process may hold the memory): lower --replay-capacity") from e

    def __setitem__(self, key: slice, value: torch.Tensor) -> None:
        start, stop, step = key.indices(self.capacity)
        if step != 1:
            raise IndexError("ImageStore writes take contiguous slices")
        self._ensure(stop)
        while start < stop:
            c, off = divmod(start, self.chunk)
            n = min(stop - start, self.chunk - off)
            self._chunks[c][off:off + n] = value[:n]
            value, start = value[n:], start + n

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            c, off = divmod(int(key) % self.capacity, self.chunk)
            return self._chunks[c][off]
        if isinstance(key, slice):
            start, stop, step = key.indices(self.capacity)
            if step == 1 and stop > start and start // self.chunk == (stop - 1) // self.chunk:
                c = start // self.chunk
                return self._chunks[c][start - c * self.chunk:stop - c * self.chunk]
            key = torch.arange(start, stop, step, device=self.device)
        idx = torch.as_tensor(key, device=self.device).long()
        if len(self._chunks) == 1:
            return self._chunks[0][idx]
        out = torch.empty((*idx.shape, *self.image_shape), dtype=self.dtype, device=self.device)
        which = torch.div(idx, self.chunk, rounding_mode="floor")
        for c, t in enumerate(self._chunks):
            m = which == c
            out[m] = t[idx[m] - c * self.chunk]
        return out


class ReplayBuffer:
    """Ring buffer of transitions (plus next-state images when ``image_shape`` is given).
    ``image_chunk``: images per chunk of the ``ImageStore`` (default ``IMAGE_CHUNK`` on CUDA, the
    whole capacity on the CPU)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int,
                 image_shape: tuple | None = (128, 128, 3), device: torch.device | str = "cpu",
                 check: bool = True, image_chunk: int | None = None):
        if capacity <= 0:
            raise ValueError("replay capacity must be positive")
        self.device = torch.device(device)
        self.capacity = int(capacity)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.image_shape = tuple(image_shape) if image_shape is not None else None
        if check:
            check_memory(self.capacity, obs_dim, act_dim, self.image_shape, self.device)
        f32 = dict(dtype=torch.float32, device=self.device)
        o, a = obs_dim, act_dim
        # SAC's fields as column views of one row per entry (see the module docstring)
        self._rows = torch.zeros((capacity, 2 * o + a + 2), **f32)
        self.obs = self._rows[:, :o]
        self.next_obs = self._rows[:, o:2 * o]
        self.action = self._rows[:, 2 * o:2 * o + a]
        self.reward = self._rows[:, 2 * o + a]
        self._terminated_f = self._rows[:, 2 * o + a + 1]    # 0/1, what sample() returns
        self.progress = torch.zeros((capacity,), **f32)
        self.view = torch.zeros((capacity, len(VIEW_FIELDS)), **f32)   # columns: VIEW_FIELDS
        self.success = torch.zeros((capacity,), dtype=torch.bool, device=self.device)
        # which episode of which env each entry came from (a key unique within the run, -1: unknown),
        # for query pairs drawn within one episode (--pair-scope episode)
        self.episode = torch.full((capacity,), -1, dtype=torch.int64, device=self.device)
        if image_chunk is None and self.device.type == "cuda":
            image_chunk = IMAGE_CHUNK
        self.images = (ImageStore(capacity, self.image_shape, self.device, image_chunk)
                       if self.image_shape is not None else None)
        self.pos = 0          # next slot to write
        self.size = 0         # entries stored (<= capacity)
        self._size_t = torch.zeros((), dtype=torch.float64, device=self.device)  # size, for sample()
        self.total_added = 0  # entries ever added (for "recent" queries and logs)

    @property
    def terminated(self) -> torch.Tensor:
        """The terminated flags of every slot as bools (computed from the 0/1 column)."""
        return self._terminated_f != 0

    def __len__(self) -> int:
        return self.size

    def _t(self, x, dtype):
        return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, dtype=dtype, device=self.device)

    def add(self, obs, action, reward, next_obs, terminated, images=None, progress=None, success=None, view=None,
            episode=None):
        """Append a batch of B transitions (arrays with leading dim B, numpy or torch). ``view``:
        (B, 2), the ``VIEW_FIELDS`` of each next state (privileged, like ``progress``); ``episode``:
        (B,) integer keys of the episodes the transitions belong to (``EpisodeClock.keys``)."""
        obs = self._t(obs, torch.float32)
        b = obs.shape[0]
        if b == 0:
            return
        if b > self.capacity:   # only the newest `capacity` entries can stay
            cut = slice(b - self.capacity, b)
            pick = lambda x: None if x is None else x[cut]  # noqa: E731
            self.add(obs[cut], pick(action), pick(reward), pick(next_obs), pick(terminated),
                     pick(images), pick(progress), pick(success), pick(view), pick(episode))
            self.total_added += b - self.capacity
            return
        # at most two contiguous slices (the second when the ring wraps): plain copies, no index
        # tensors, and no host synchronisation for inputs already on the device
        first = min(b, self.capacity - self.pos)
        parts = [(slice(self.pos, self.pos + first), slice(0, first))]
        if first < b:
            parts.append((slice(0, b - first), slice(first, b)))
        fields = [(self.obs, obs), (self.next_obs, self._t(next_obs, torch.float32)),
                  (self.action, self._t(action, torch.float32)),
                  (self.reward, self._t(reward, torch.float32).reshape(b))]
        fields.append((self._terminated_f, self._t(terminated, torch.bool).reshape(b)))
        if progress is not None:
            fields.append((self.progress, self._t(progress, torch.float32).reshape(b)))
        if success is not None:
            fields.append((self.success, self._t(success, torch.bool).reshape(b)))
        if view is not None:
            fields.append((self.view, self._t(view, torch.float32).reshape(b, len(VIEW_FIELDS))))
        if episode is not None:
            fields.append((self.episode, self._t(episode, torch.int64).reshape(b)))
        if self.images is not None:
            if images is None:
                raise ValueError("this buffer stores images: pass images=")
            fields.append((self.images, self._t(images, torch.uint8)))
        for dst, src in parts:
            for store, x in fields:
                store[dst] = x[src]
            if progress is None:
                self.progress[dst] = 0.0
            if success is None:
                self.success[dst] = False
            if view is None:
                self.view[dst] = 0.0
            if episode is None:
                self.episode[dst] = -1
        self.pos = (self.pos + b) % self.capacity
        self.size = min(self.size + b, self.capacity)
        self._size_t.fill_(self.size)
        self.total_added += b

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict:
        """A uniform random minibatch (with replacement) for SAC: dict of tensors on the device
        (``terminated`` as float32 0/1), column views of one gathered block of rows.

        The indices are drawn on the device from the stored size as a device scalar, so the
        call never synchronises with the host and a CUDA graph can capture it (a captured
        sample keeps drawing from the current size as the buffer fills)."""
        u = torch.rand(batch_size, device=self.device, dtype=torch.float64, generator=generator)
        idx = (u * self._size_t).long()
        rows = self._rows[idx]
        o, a = self.obs_dim, self.act_dim
        return {"obs": rows[:, :o], "next_obs": rows[:, o:2 * o], "action": rows[:, 2 * o:2 * o + a],
                "reward": rows[:, 2 * o + a], "terminated": rows[:, 2 * o + a + 1]}

    def recent_indices(self, k: int) -> torch.Tensor:
        """Slot indices of the ``k`` most recently added entries, oldest first."""
        k = min(k, self.size)
        return (torch.arange(self.pos - k, self.pos, device=self.device) % self.capacity)

    def stored_indices(self) -> torch.Tensor:
        """All occupied slots, oldest first (for a wrapped buffer: pos..cap-1, then 0..pos-1)."""
        if self.size < self.capacity:
            return torch.arange(0, self.size, device=self.device)
        return (torch.arange(self.capacity, device=self.device) + self.pos) % self.capacity

    @torch.no_grad()
    def relabel(self, reward_fn, batch_size: int = 256) -> int:
        """Rewrite the reward of every stored entry with ``reward_fn(images uint8 (B,H,W,3)) ->
        (B,)``, in batches of ``batch_size`` (see ``relabel_values``). Returns the number of
        entries relabelled."""
        self.reward[:self.size] = self.relabel_values(reward_fn, batch_size)
        return self.size

    @torch.no_grad()
    def relabel_values(self, reward_fn, batch_size: int = 256) -> torch.Tensor:
        """What ``relabel`` writes, as a new tensor (size,): ``reward_fn`` of every stored image
        (all ``size`` slots, wrapped or not), in batches of ``batch_size``. Every batch has
        ``batch_size`` images once the buffer holds that many (the last one ends at ``size``
        and overlaps the one before), so kernels tuned per input shape (cuDNN's benchmark mode)
        see a single shape."""
        if self.images is None:
            raise ValueError("relabel needs a buffer that stores images")
        out = torch.empty(self.size, dtype=torch.float32, device=self.device)
        for start in range(0, self.size, batch_size):
            stop = min(start + batch_size, self.size)
            start = max(0, stop - batch_size)
            out[start:stop] = torch.as_tensor(reward_fn(self.images[start:stop]), dtype=torch.float32,
                                              device=self.device).reshape(-1)
        return out

    @torch.no_grad()
    def apply_relabel(self, values: torch.Tensor, total_added_then: int, reward_fn, batch_size: int = 256) -> int:
        """Write ``relabel_values``' result, computed when ``total_added`` was ``total_added_then``
        (while more transitions may have been added since, e.g. on another CUDA stream): slots
        written since then get ``reward_fn`` of their own images instead (their images changed
        or are new). Returns how many entries were scored again."""
        self.reward[:len(values)] = values
        k = min(self.total_added - int(total_added_then), self.size)
        if k <= 0:
            return 0
        idx = self.recent_indices(k)
        for start in range(0, k, batch_size):
            part = idx[start:start + batch_size]
            self.reward[part] = torch.as_tensor(reward_fn(self.images[part]), dtype=torch.float32,
                                                device=self.device).reshape(-1)
        return k

    @torch.no_grad()
    def relabel_change(self, values: torch.Tensor) -> dict:
        """How far a relabelling moves the rewards SAC trains on, before ``apply_relabel`` writes
        ``values`` (``relabel_values``' result): the Pearson r between the stored rewards and the
        new ones, and the mean absolute change, over every stored entry (reads the device once).
        Label-free: a reward refitted to noisy labels every round shows it as an r well below 1 from
        round to round. Entries stored while an overlapped update ran compare the previous model's
        score with the new one of their slot; r is None where either side is constant."""
        n = min(int(len(values)), self.size)
        if n == 0:
            return {"pearson": None, "mean_abs": None}
        old, new = self.reward[:n].double(), values[:n].to(self.reward.device).double()
        corr, mad = torch.stack([common.pearson(old, new), (new - old).abs().mean()]).tolist()
        return {"pearson": None if math.isnan(corr) else round(corr, 5), "mean_abs": round(mad, 5)}

    @torch.no_grad()
    def reward_summary(self) -> dict:
        """Mean and std of the stored rewards and their Pearson correlation with the stored
        progress, over every stored entry (reads the device once). The progress is privileged:
        this is a diagnostic of the learned reward for the logs, never an input of the learner.
        The correlation is None where either side is constant (or the buffer is empty)."""
        if self.size == 0:
            return {"mean": None, "std": None, "pearson_progress": None}
        r = self.reward[:self.size].double()
        mean, std, corr = torch.stack([r.mean(), r.std(correction=0),
                                       common.pearson(r, self.progress[:self.size])]).tolist()
        return {"mean": round(mean, 5), "std": round(std, 5),
                "pearson_progress": None if math.isnan(corr) else round(corr, 5)}

    # -- persistence (optional: part of a checkpoint when small enough)
    def stored_bytes(self) -> int:
        return self.size * bytes_per_entry(self.obs_dim, self.act_dim, self.image_shape)

    def save(self, path: pathlib.Path) -> None:
        """Write the stored entries (oldest first) to an .npz, atomically."""
        idx = self.stored_indices()
        arrays = {name: getattr(self, name)[idx].cpu().numpy()
                  for name in ("obs", "next_obs", "action", "reward", "progress", "view", "terminated", "success",
                               "episode")}
        if self.images is not None:
            arrays["images"] = self.images[idx].cpu().numpy()
        arrays["total_added"] = np.array(self.total_added)
        common.atomic_savez(pathlib.Path(path), **arrays)

    def load(self, path: pathlib.Path) -> None:
        """Refill from ``save``'s file (keeps the newest ``capacity`` entries)."""
        with np.load(path) as z:
            n = len(z["obs"])
            keep = slice(max(0, n - self.capacity), n)
            self.pos = self.size = 0
            self._size_t.fill_(0)
            self.add(z["obs"][keep], z["action"][keep], z["reward"][keep], z["next_obs"][keep],
                     z["terminated"][keep], images=z["images"][keep] if "images" in z else None,
                     progress=z["progress"][keep], success=z["success"][keep],
                     view=z["view"][keep] if "view" in z else None,
                     episode=z["episode"][keep] if "episode" in z else None)
            self.total_added = int(z["total_added"])


class TransitionStage:
    """Transitions held back and then scored and stored together (``SpeedConfig.stage_transitions``).

    A one-env run (C1, C2) stores one transition per env step, and on a GPU scoring its one frame
    with the reward ensemble and writing its fields into the buffer cost about as much as for a
    batch (1.46 and 0.49 of a C1 step's 4.6 ms, H100): staged, the frames of ``size`` transitions
    are scored in one batch with the reward model of that moment and written in one ``add``. The
    buffer then lags the envs by fewer than ``size`` + num_envs transitions; SAC samples what is
    stored. ``add`` takes what ``ReplayBuffer.add`` takes and keeps a copy (an env may reuse its
    arrays); ``take`` returns the staged rows concatenated, oldest first, and empties the stage."""

    def __init__(self, size: int):
        if size < 2:
            raise ValueError(f"a stage of {size} transitions: use the buffer itself (stage_transitions=1)")
        self.size = int(size)
        self.rows: list[dict] = []
        self.count = 0

    @staticmethod
    def _copy(x):
        if x is None:
            return None
        return x.clone() if torch.is_tensor(x) else np.array(x, copy=True)

    def add(self, **fields) -> None:
        self.rows.append({k: self._copy(v) for k, v in fields.items()})
        self.count += len(fields["obs"])

    @property
    def full(self) -> bool:
        return self.count >= self.size

    def take(self) -> dict | None:
        if not self.rows:
            return None
        out = {}
        for key in self.rows[0]:
            parts = [r[key] for r in self.rows]
            if any(x is None for x in parts):
                if not all(x is None for x in parts):
                    raise ValueError(f"staged transitions disagree on whether {key!r} is given")
                out[key] = None
            elif torch.is_tensor(parts[0]):
                out[key] = torch.cat([torch.as_tensor(x, device=parts[0].device) for x in parts])
            else:
                out[key] = np.concatenate([np.asarray(x) for x in parts])
        self.rows, self.count = [], 0
        return out


def max_capacity_for(obs_dim: int, act_dim: int, image_shape: tuple | None, device="cpu",
                     headroom: float = 0.9) -> int:
    """The largest capacity ``check_memory`` would accept right now."""
    per = bytes_per_entry(obs_dim, act_dim, image_shape)
    return int(math.floor(common.available_memory(device) * headroom / per))
