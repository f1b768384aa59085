"""Replay buffer: storage, wrap-around relabelling, the free-memory check, save/load."""

import pathlib
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
torch.set_num_threads(1)  # small nets: more threads only spin on a busy 2-core machine
import replay  # noqa: E402
from replay import ReplayBuffer, ReplayMemoryError, bytes_per_entry, check_memory  # noqa: E402

OBS, ACT, IMG = 5, 8, (16, 16, 3)


def _add(buf, ids):
    ids = np.asarray(ids)
    n = len(ids)
    images = np.broadcast_to((ids % 256).astype(np.uint8)[:, None, None, None], (n, *IMG)).copy()
    buf.add(np.tile(ids[:, None], (1, OBS)).astype(np.float32), np.zeros((n, ACT), np.float32),
            np.full(n, -99.0, np.float32), np.zeros((n, OBS), np.float32), np.zeros(n, bool),
            images=images, progress=ids / 100.0, success=ids % 2 == 0)


def test_add_sample_recent():
    buf = ReplayBuffer(100, OBS, ACT, IMG)
    _add(buf, range(30))
    assert len(buf) == 30 and buf.total_added == 30
    batch = buf.sample(64)
    assert batch["obs"].shape == (64, OBS) and batch["action"].shape == (64, ACT)
    assert batch["reward"].shape == (64,) and batch["terminated"].dtype == torch.float32
    # every row of the minibatch is one stored entry, its fields together (one gather of rows)
    rows = ReplayBuffer(50, OBS, ACT, image_shape=None)
    ids = torch.arange(40, dtype=torch.float32)
    rows.add(ids[:, None].repeat(1, OBS), -ids[:, None].repeat(1, ACT), ids * 10, ids[:, None].repeat(1, OBS) + 0.5,
             ids % 3 == 0)
    b = rows.sample(256)
    got = b["obs"][:, 0]
    assert torch.equal(b["obs"], got[:, None].expand(-1, OBS)) and torch.equal(b["next_obs"], b["obs"] + 0.5)
    assert torch.equal(b["action"], -got[:, None].expand(-1, ACT)) and torch.equal(b["reward"], got * 10)
    assert torch.equal(b["terminated"], (got % 3 == 0).float()) and got.unique().numel() > 20
    assert torch.equal(rows.terminated[:40], ids % 3 == 0)      # the bool field too
    recent = buf.recent_indices(5)
    assert buf.obs[recent, 0].tolist() == [25, 26, 27, 28, 29]


def test_relabel_covers_wrapped_buffer():
    buf = ReplayBuffer(10, OBS, ACT, IMG)
    for start in range(0, 25, 4):                 # 25 entries in batches of 4 into 10 slots
        _add(buf, range(start, min(start + 4, 25)))
    assert len(buf) == 10 and buf.pos == 5
    calls = []

    def reward_fn(images):
        calls.append(len(images))
        return images.float().mean(dim=(1, 2, 3))   # the id written into the image

    n = buf.relabel(reward_fn, batch_size=3)
    # batches of exactly 3 (one shape for shape-tuned kernels): the last one overlaps
    assert n == 10 and calls == [3, 3, 3, 3]
    # every slot, before and after the write position, got the reward of its own image
    assert torch.equal(buf.reward, buf.obs[:, 0])
    assert sorted(buf.reward.tolist()) == list(range(15, 25))
    assert (buf.reward != -99).all()
    # stored_indices lists them oldest first
    assert buf.obs[buf.stored_indices(), 0].tolist() == list(range(15, 25))
    small = ReplayBuffer(10, OBS, ACT, IMG)
    _add(small, range(2))
    calls.clear()
    assert small.relabel(reward_fn, batch_size=3) == 2 and calls == [2]   # fewer than a batch stored


@pytest.mark.parametrize("added_since", [0, 3, 8, 14])
def test_relabel_values_applied_after_more_transitions(added_since):
    """rapid.py --overlap-reward: the relabel is computed for the buffer as it was, more
    transitions arrive (overwriting slots of a full ring, or filling new ones), then it is
    applied: every stored entry ends with the reward of its own current image."""
    fn = lambda im: im.float().mean(dim=(1, 2, 3)) + 1000.0   # noqa: E731  the id, shifted: not the -99 stored
    for first in (7, 12):                      # the buffer not yet full / already wrapped
        buf = ReplayBuffer(10, OBS, ACT, IMG)
        _add(buf, range(first))
        then, size_then = buf.total_added, len(buf)
        values = buf.relabel_values(fn, batch_size=4)
        assert values.shape == (size_then,) and (buf.reward == -99).sum() == size_then   # nothing written yet
        _add(buf, range(100, 100 + added_since))   # stored with the old reward (-99)
        rescored = buf.apply_relabel(values, then, fn, batch_size=4)
        assert rescored == min(added_since, len(buf))
        assert torch.equal(buf.reward[:len(buf)], buf.obs[:len(buf), 0] + 1000.0)


def test_memory_check_refuses_impossible_capacity():
    per = bytes_per_entry(39, 8, (128, 128, 3))
    assert per == 4 * (2 * 39 + 8 + 2) + 4 * 3 + 1 + 8 + 128 * 128 * 3   # + progress, the two view fields, success, episode
    with pytest.raises(ReplayMemoryError) as err:
        ReplayBuffer(10**9, 39, 8, (128, 128, 3))
    msg = str(err.value)
    assert "capacity 1,000,000,000 needs" in msg and "of RAM is free" in msg and "--replay-capacity" in msg
    need_gib = 10**9 * per / 2**30
    assert f"{need_gib / 1024:.1f} TiB" in msg      # 10^9 entries: about 45 TiB
    # deterministic: 1 GiB free, 100k image entries (4.6 GiB) do not fit; the advice fits
    with pytest.raises(ReplayMemoryError) as err:
        check_memory(100_000, 39, 8, (128, 128, 3), available=2**30)
    assert "needs 4.6 GiB" in str(err.value) and "only 1.0 GiB" in str(err.value)
    fits = int(2**30 * 0.9) // per
    assert f"at most {fits:,}" in str(err.value)
    assert check_memory(fits, 39, 8, (128, 128, 3), available=2**30) == fits * per
    assert replay.max_capacity_for(39, 8, (128, 128, 3)) > 0


def test_save_load_roundtrip(tmp_path):
    buf = ReplayBuffer(8, OBS, ACT, IMG)
    _add(buf, range(13))
    buf.relabel(lambda im: im.float().mean(dim=(1, 2, 3)) * 2)
    buf.save(tmp_path / "replay.npz")
    other = ReplayBuffer(8, OBS, ACT, IMG)
    other.load(tmp_path / "replay.npz")
    assert len(other) == 8 and other.total_added == 13
    order = buf.stored_indices()
    for name in ("obs", "reward", "progress", "success", "images"):
        assert torch.equal(getattr(other, name)[:8], getattr(buf, name)[order]), name


def test_stateless_buffer_needs_no_images():
    buf = ReplayBuffer(4, OBS, ACT, image_shape=None)
    buf.add(np.zeros((3, OBS)), np.zeros((3, ACT)), np.ones(3), np.zeros((3, OBS)), np.zeros(3))
    assert len(buf) == 3 and buf.images is None
    with pytest.raises(ValueError):
        buf.relabel(lambda im: im)


def test_reward_summary_correlates_rewards_with_progress():
    """reward_summary: mean, std and the Pearson r of the stored rewards with the stored
    (privileged) progress; None where a side is constant."""
    buf = ReplayBuffer(50, 3, 2, image_shape=None)
    assert buf.reward_summary() == {"mean": None, "std": None, "pearson_progress": None}
    rng = np.random.default_rng(0)
    prog = rng.uniform(0, 1, 40).astype(np.float32)
    z = np.zeros((40, 3), np.float32)
    buf.add(z, np.zeros((40, 2), np.float32), 2 * prog - 1, z, np.zeros(40, bool), progress=prog)
    s = buf.reward_summary()
    assert s["pearson_progress"] == pytest.approx(1.0, abs=1e-5)
    assert s["mean"] == pytest.approx(float(np.mean(2 * prog - 1)), abs=1e-5)
    assert s["std"] == pytest.approx(float(np.std(2 * prog - 1)), abs=1e-5)
    noise = rng.normal(size=40).astype(np.float32)
    buf.reward[:40] = torch.as_tensor(-prog + 0.5 * noise)
    ref = float(np.corrcoef(-prog + 0.5 * noise, prog)[0, 1])
    assert buf.reward_summary()["pearson_progress"] == pytest.approx(ref, abs=1e-4) and ref < -0.3
    buf.reward[:40] = 0.25
    assert buf.reward_summary()["pearson_progress"] is None


def test_relabel_change_compares_stored_and_new_rewards():
    """relabel_change: Pearson r and mean |change| between the stored rewards and a relabelling's
    values, over the stored entries only; None r where the stored rewards are constant."""
    buf = ReplayBuffer(50, 3, 2, image_shape=None)
    assert buf.relabel_change(torch.zeros(0)) == {"pearson": None, "mean_abs": None}
    z = np.zeros((30, 3), np.float32)
    buf.add(z, np.zeros((30, 2), np.float32), np.zeros(30, np.float32), z, np.zeros(30, bool))
    rng = np.random.default_rng(1)
    new = rng.normal(size=30).astype(np.float32)
    first = buf.relabel_change(torch.as_tensor(new))
    assert first["pearson"] is None and first["mean_abs"] == pytest.approx(float(np.abs(new).mean()), abs=1e-5)
    buf.reward[:30] = torch.as_tensor(new)
    assert buf.relabel_change(torch.as_tensor(2 * new + 3)) == {
        "pearson": pytest.approx(1.0, abs=1e-5), "mean_abs": pytest.approx(float(np.abs(new + 3).mean()), abs=1e-4)}
    other = rng.normal(size=30).astype(np.float32)
    mixed = 0.6 * new + 0.8 * other
    got = buf.relabel_change(torch.as_tensor(np.concatenate([mixed, np.full(20, 99.0, np.float32)])))
    assert got["pearson"] == pytest.approx(float(np.corrcoef(new, mixed)[0, 1]), abs=1e-4)   # the 30 stored only
    assert got["mean_abs"] == pytest.approx(float(np.abs(mixed - new).mean()), abs=1e-4)


@pytest.mark.parametrize("chunk", [7, 16, 100])
def test_chunked_images_grow_as_written_and_read_like_one_tensor(chunk):
    one = ReplayBuffer(40, OBS, ACT, IMG)                     # CPU default: one chunk of the whole capacity
    parts = ReplayBuffer(40, OBS, ACT, IMG, image_chunk=chunk)
    assert one.images.chunk == 40 and parts.images.allocated() == 0 and parts.images.numel() == 0
    _add(one, range(10)), _add(parts, range(10))
    assert parts.images.allocated() == min(40, -(-10 // min(chunk, 40)) * min(chunk, 40))   # only what was written
    for ids in (range(10, 33), range(33, 61)):                  # the second batch wraps the ring
        _add(one, ids), _add(parts, ids)
    assert parts.images.allocated() == 40 and parts.images.numel() == 40 * int(np.prod(IMG))
    idx = torch.tensor([0, 6, 7, 15, 16, 39, 20, 3])
    assert torch.equal(parts.images[idx], one.images[idx])                           # a gather across chunks
    assert torch.equal(parts.images[5:35], one.images[5:35])                          # a slice across chunks
    assert torch.equal(parts.images[3], one.images[3]) and parts.images[3].shape == IMG
    assert torch.equal(parts.images[0:len(parts)], one.images[0:40])
    fn = lambda im: im.float().mean(dim=(1, 2, 3))   # noqa: E731
    torch.testing.assert_close(parts.relabel_values(fn, batch_size=9), one.relabel_values(fn, batch_size=9))
    stored = one.stored_indices()
    assert (one.images[stored][:, 0, 0, 0].long() == torch.arange(21, 61) % 256).all()   # oldest first, after the wrap
    with pytest.raises(IndexError):
        parts.images[0:10:2] = one.images[0:10:2]


def test_cuda_buffers_chunk_their_images_by_default():
    assert replay.IMAGE_CHUNK * int(np.prod((128, 128, 3))) < 4 * 2 ** 30     # a chunk stays a few GB
    buf = ReplayBuffer(10, OBS, ACT, IMG)
    assert buf.images.chunk == 10                                  # CPU: pages are allocated as written anyway
    if torch.cuda.is_available():
        big = ReplayBuffer(500_000, OBS, ACT, (128, 128, 3), device="cuda")
        assert big.images.chunk == replay.IMAGE_CHUNK and big.images.numel() == 0   # nothing until written


def test_episode_keys_are_stored_saved_and_default_to_unknown(tmp_path):
    buf = ReplayBuffer(6, 2, 1, image_shape=None, check=False)
    z = lambda n: np.zeros((n, 2))   # noqa: E731
    buf.add(z(3), np.zeros((3, 1)), np.zeros(3), z(3), np.zeros(3, bool), episode=np.array([4, 4, 5]))
    buf.add(z(2), np.zeros((2, 1)), np.zeros(2), z(2), np.zeros(2, bool))            # no keys given
    assert buf.episode[:5].tolist() == [4, 4, 5, -1, -1]
    buf.add(z(3), np.zeros((3, 1)), np.zeros(3), z(3), np.zeros(3, bool), episode=np.array([9, 9, 9]))  # wraps
    assert buf.episode.tolist() == [9, 9, 5, -1, -1, 9]
    buf.save(tmp_path / "b.npz")
    back = ReplayBuffer(6, 2, 1, image_shape=None, check=False)
    back.load(tmp_path / "b.npz")
    assert back.episode[:6].tolist() == [5, -1, -1, 9, 9, 9]   # oldest first
