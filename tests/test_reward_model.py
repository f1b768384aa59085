"""The CNN preference-reward ensemble: architecture, Bradley-Terry gradient, learning a synthetic
preference, early stopping."""

import math
import pathlib
import sys
import time

import numpy as np
import pytest
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))
torch.set_num_threads(1)  # small nets: more threads only spin on a busy 2-core machine
from reward_model import (RewardCNN, RewardEnsemble, StackedRewardCNN, bradley_terry_loss, feature_dim,  # noqa: E402
                          member_input, to_input)


def test_architecture_matches_rl_vlm_f():
    assert feature_dim(128) == 2048
    assert feature_dim(300) == 11 * 11 * 128  # RL-VLM-F's input size
    net = RewardCNN(128)
    convs = [m for m in net.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [16, 32, 64, 128]
    assert [c.kernel_size[0] for c in convs] == [5, 3, 3, 3]
    assert [c.stride[0] for c in convs] == [3, 2, 2, 2]
    assert all(c.padding == (0, 0) for c in convs)
    assert net.head.in_features == 2048 and net.head.weight.abs().max() <= 1e-3
    ens = RewardEnsemble(3, 128, seed=0)
    imgs = np.random.default_rng(0).integers(0, 256, (5, 128, 128, 3), dtype=np.uint8)
    r = ens.member_rewards(imgs)
    assert r.shape == (3, 5) and bool((r.abs() < 1).all())
    assert ens.reward(imgs).shape == (5,)
    assert ens.features(imgs).shape == (5, 3 * 2048)
    x = to_input(imgs, "cpu")
    assert x.shape == (5, 3, 128, 128) and float(x.max()) <= 1.0 and float(x.min()) >= 0.0


@pytest.mark.parametrize("label", [0, 1])
def test_bradley_terry_gradient_raises_preferred_reward(label):
    torch.manual_seed(0)
    net = RewardCNN(128)
    rng = np.random.default_rng(1)
    img_a, img_b = rng.integers(0, 256, (2, 1, 128, 128, 3), dtype=np.uint8)
    xa, xb = to_input(img_a, "cpu"), to_input(img_b, "cpu")
    opt = torch.optim.SGD(net.parameters(), lr=1.0)
    with torch.no_grad():
        before = (net(xa) - net(xb)).item()
    loss = bradley_terry_loss(net(xa), net(xb), torch.tensor([label]))
    # BT is the 2-way softmax cross-entropy: at equal rewards it is log 2
    assert abs(loss.item() - np.log(2)) < 1e-2
    opt.zero_grad()
    loss.backward()
    opt.step()
    with torch.no_grad():
        after = (net(xa) - net(xb)).item()
    if label == 0:
        assert after > before   # the first image's reward rose relative to the second's
    else:
        assert after < before


def test_noise_aware_loss_with_hand_numbers():
    """P(b) = eps + (1 - 2 eps) sigmoid(r_b - r_a): at r_b - r_a = ln 3 (sigmoid 0.75) and eps 0.35,
    P(b) = 0.575; the loss of label 1 is -ln 0.575, of label 0 -ln 0.425."""
    ra, rb = torch.zeros(2), torch.full((2,), float(np.log(3.0)))
    got = bradley_terry_loss(ra, rb, torch.tensor([1, 0]), label_noise=0.35)
    assert abs(got.item() - 0.5 * (-np.log(0.575) - np.log(0.425))) < 1e-6
    assert abs(bradley_terry_loss(ra[:1], rb[:1], torch.tensor([1]), 0.35).item() + np.log(0.575)) < 1e-6
    # a vanishing flip rate is the paper's loss
    d = torch.linspace(-3, 3, 7)
    y = torch.tensor([0, 1, 0, 1, 1, 0, 1])
    assert abs(bradley_terry_loss(torch.zeros(7), d, y, 1e-9).item() - bradley_terry_loss(torch.zeros(7), d, y).item()) < 1e-6


def test_noise_aware_loss_stops_pulling_on_confident_disagreements():
    """A label the model disagrees with by a wide margin pulls with ~1 under the plain loss and with
    ~(1 - 2 eps) sigmoid(d) / eps (nearly 0) under the noise-aware one; finite at any margin."""
    for margin, plain_grad, aware_max in ((20.0, 1.0, 1e-6), (50.0, 1.0, 1e-12)):
        grads = []
        for eps in (0.0, 0.35):
            d = torch.tensor([-margin], requires_grad=True)       # the model says a, the label says b
            loss = bradley_terry_loss(torch.zeros(1), d, torch.tensor([1]), eps)
            loss.backward()
            assert torch.isfinite(loss) and torch.isfinite(d.grad).all()
            grads.append(abs(d.grad.item()))
        assert abs(grads[0] - plain_grad) < 1e-6 and grads[1] < aware_max
    # on a label it agrees with, the pull is the plain one's times (1 - 2 eps), divided by P(label)
    d = torch.tensor([0.0], requires_grad=True)
    bradley_terry_loss(torch.zeros(1), d, torch.tensor([1]), 0.35).backward()
    assert abs(d.grad.item() + 0.3 * 0.25 / 0.5) < 1e-6


def test_noise_aware_ensemble_learns_through_flipped_labels():
    """The loss inside RewardEnsemble's training step (the CPU path): with 30% of the labels flipped
    at random and the loss allowing for it, the held-out ordering is still learned."""
    rng = np.random.default_rng(4)
    a, b, y = _brightness_pairs(192, rng)
    flip = rng.random(len(y)) < 0.3
    ens = RewardEnsemble(3, 128, seed=0, label_noise=0.3)
    for r in range(3):
        stats = ens.train_round(a, b, np.where(flip, 1 - y, y), epochs=5, batch_size=64, rng=np.random.default_rng(r))
    assert stats["pairs"] == 192 and np.isfinite(stats["loss"])
    ta, tb, ty = _brightness_pairs(200, np.random.default_rng(123))
    assert ens.accuracy(ta, tb, ty) > 0.85


@pytest.mark.parametrize("eps", [-0.1, 0.5, 0.7])
def test_label_noise_outside_0_to_half_is_refused(eps):
    with pytest.raises(ValueError, match="label_noise"):
        RewardEnsemble(3, 128, label_noise=eps)


def _brightness_pairs(n, rng, size=128):
    """Textured images whose mean brightness is the 'progress'; brighter is better."""
    level = rng.uniform(20, 235, size=(2, n))
    noise = rng.normal(0, 15, size=(2, n, size, size, 1))
    imgs = np.clip(level[..., None, None, None] + noise, 0, 255).repeat(3, -1).astype(np.uint8)
    labels = (level[1] > level[0]).astype(np.int64)  # 1 = second image brighter = preferred
    return imgs[0], imgs[1], labels


def test_ensemble_learns_synthetic_preference_quickly():
    rng = np.random.default_rng(0)
    a, b, y = _brightness_pairs(192, rng)
    y_noisy = y.copy()
    y_noisy[:16] = -1                       # "no preference": must be dropped, not learned
    ens = RewardEnsemble(3, 128, seed=0)
    t = time.time()
    stats = ens.train_round(a, b, y_noisy, epochs=5, batch_size=64, rng=rng)
    assert time.time() - t < 60
    assert stats["pairs"] == 176
    ta, tb, ty = _brightness_pairs(200, np.random.default_rng(123))
    before = RewardEnsemble(3, 128, seed=0).accuracy(ta, tb, ty)
    held_out = ens.accuracy(ta, tb, ty)
    assert held_out > 0.9, (before, held_out, stats)


def test_early_stop_above_097_training_accuracy():
    rng = np.random.default_rng(2)
    a, b, y = _brightness_pairs(128, rng)
    ens = RewardEnsemble(3, 128, seed=1)
    stats = ens.train_round(a, b, y, epochs=40, batch_size=64, rng=rng)
    assert stats["acc"] > 0.97
    assert stats["epochs"] < 40          # it stopped as soon as an epoch passed 0.97
    # with nothing to learn from, training is skipped (all -1)
    assert ens.train_round(a, b, np.full(len(y), -1), rng=rng)["pairs"] == 0


def test_state_dict_roundtrip():
    ens = RewardEnsemble(3, 128, seed=0)
    imgs = np.random.default_rng(0).integers(0, 256, (4, 128, 128, 3), dtype=np.uint8)
    other = RewardEnsemble(3, 128, seed=5)
    assert not torch.allclose(ens.reward(imgs), other.reward(imgs))
    other.load_state_dict(ens.state_dict())
    assert torch.allclose(ens.reward(imgs), other.reward(imgs))


# CUDA's grouped convolutions, the CPU's per-member ones, and the matrix-product path (reward_convs="gemm")
@pytest.mark.parametrize("grouped", [True, False, "gemm"])
def test_stacked_network_equals_separate_members(grouped):
    """The stacked ensemble computes exactly what three separate RewardCNNs compute: on shared
    images (scoring) and on per-member images (training), outputs and gradients."""
    torch.manual_seed(0)
    members = [RewardCNN(64) for _ in range(3)]
    for m in members:   # heads with real weights, so outputs and gradients are not ~0
        torch.nn.init.normal_(m.head.weight, std=0.05)
    net = StackedRewardCNN(members)
    net.grouped, net.gemm = grouped is True, grouped == "gemm"
    rng = np.random.default_rng(0)
    imgs = torch.as_tensor(rng.integers(0, 256, (3, 5, 64, 64, 3), dtype=np.uint8))   # member k's at [k]
    x_shared = to_input(imgs[0], "cpu")
    ref = torch.stack([m(x_shared) for m in members])
    torch.testing.assert_close(net(x_shared), ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(net.features(x_shared).flatten(1),
                               torch.cat([m.features(x_shared) for m in members], 1), rtol=1e-5, atol=1e-6)
    # per member: each its own images
    out = net(member_input(imgs.transpose(0, 1)), shared=False)
    ref = torch.stack([m(to_input(imgs[k], "cpu")) for k, m in enumerate(members)])
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    (out * torch.arange(15.0).view(3, 5)).sum().backward()
    ref_loss = sum((r * torch.arange(5.0) + 5.0 * k * r).sum() for k, r in enumerate(ref))
    ref_loss.backward()
    for k, m in enumerate(members):
        back = net.member(k, 64)
        torch.testing.assert_close(back.head.weight, m.head.weight)
        convs = [c for c in m.convs if isinstance(c, torch.nn.Conv2d)]
        o = convs[0].out_channels
        for i, conv in enumerate(convs):
            o = conv.out_channels
            torch.testing.assert_close(net.conv_w[i].grad[k * o:(k + 1) * o], conv.weight.grad, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(net.conv_b[i].grad[k * o:(k + 1) * o], conv.bias.grad, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(net.head_w.grad[k], m.head.weight.grad[0], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("grouped,pair_batch,padded", [(True, False, False), (False, False, False), (False, True, False),
                                                       ("gemm", False, False), (True, False, True), (False, True, True)])
def test_train_round_matches_separate_members_reference(grouped, pair_batch, padded):
    """A round of the stacked ensemble (both images of a pair in one batch, the members'
    minibatches stacked) takes the same Adam steps as the reference: three separate networks,
    each on its own shuffling, the loss the sum of their Bradley-Terry losses. Two epochs over
    150 pairs: full minibatches and a partial last one. ``padded``: that last minibatch padded
    to the full 64 pairs with rows of weight 0 (``pad_last_minibatch``, CUDA's default), the
    same steps, loss and accuracy."""
    rng = np.random.default_rng(3)
    a, b, y = _brightness_pairs(150, rng)
    y[:6] = -1
    ens = RewardEnsemble(3, 128, seed=4)
    ens.net.grouped, ens.net.gemm, ens.pair_batch = grouped is True, grouped == "gemm", pair_batch
    ens.pad_last_minibatch = padded
    shapes = []
    step = ens._step
    ens._step = lambda images, labels, weight=None: (shapes.append(tuple(images.shape)), step(images, labels, weight))
    members = [ens.net.member(k) for k in range(3)]
    params = [p for m in members for p in m.parameters()]
    # plain SGD on both sides: Adam would turn float rounding of near-zero gradients into
    # differences of a whole step; with SGD the parameters must agree to rounding
    ens.opt = torch.optim.SGD(ens.net.parameters(), lr=0.05)
    opt = torch.optim.SGD(params, lr=0.05)
    stats = ens.train_round(a, b, y, epochs=2, batch_size=64, early_stop_acc=2.0, rng=np.random.default_rng(9))
    # the reference, on the same shufflings
    ref_rng = np.random.default_rng(9)
    keep = y >= 0
    ka, kb, ky = a[keep], b[keep], torch.as_tensor(y[keep])
    n = int(keep.sum())
    correct = 0
    for _ in range(2):
        orders = [ref_rng.permutation(n) for _ in members]
        correct = 0
        for start in range(0, n, 64):
            total = 0.0
            for m, order in zip(members, orders):
                idx = order[start:start + 64]
                ra, rb = m(to_input(ka[idx], "cpu")), m(to_input(kb[idx], "cpu"))
                total = total + bradley_terry_loss(ra, rb, ky[idx])
                correct += int(((rb > ra).long() == ky[idx]).sum())
            opt.zero_grad()
            total.backward()
            opt.step()
    assert stats["pairs"] == n == 144 and stats["epochs"] == 2
    assert abs(stats["acc"] - correct / (3 * n)) < 1e-9
    # 144 pairs: two full minibatches and one of 16 a member, padded to 64 or not
    assert sorted(set(s[1] for s in shapes)) == ([192] if padded else [48, 192])
    for k, m in enumerate(members):
        got = ens.net.member(k)
        for p_got, p_ref in zip(got.parameters(), m.parameters()):
            torch.testing.assert_close(p_got, p_ref, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("gemm", [False, True], ids=["grouped", "gemm"])
def test_cuda_graph_training_matches_eager_on_cuda(gemm):
    """On CUDA the full minibatches replay a captured graph, and the last, smaller one, padded
    to the full size with rows of weight 0 (``pad_last_minibatch``, CUDA's default), a graph of
    its own: the same steps as the eager path on the unpadded minibatches (plain SGD, so the
    parameters must agree to rounding), and with the fused capturable Adam of the loops the same
    accuracy and nearly the same parameters."""
    rng = np.random.default_rng(5)
    a, b, y = _brightness_pairs(200, rng)          # 3 full minibatches and a partial one an epoch
    for opt in ("sgd", "adam"):
        runs = []
        for graphs in (False, True):
            ens = RewardEnsemble(3, 128, device="cuda", seed=7, cuda_graphs=graphs, compile=False,
                                 reward_convs="gemm" if gemm else "auto")
            if opt == "sgd":
                ens.opt = torch.optim.SGD(ens.net.parameters(), lr=0.05)
            assert ens.pad_last_minibatch            # CUDA's default
            ens.pad_last_minibatch = graphs          # the eager reference on the unpadded minibatches
            stats = ens.train_round(a, b, y, epochs=3, early_stop_acc=2.0, rng=np.random.default_rng(1))
            runs.append((ens, stats))
        (e0, s0), (e1, s1) = runs
        # the graphs were captured and replayed: the full minibatch's and the padded last one's
        assert len(e1._graphs) == 2 and e0._graphs is None
        assert abs(s0["acc"] - s1["acc"]) < 0.02
        tol = dict(rtol=1e-3, atol=1e-5) if opt == "sgd" else dict(rtol=1e-2, atol=3e-4)
        for p0, p1 in zip(e0.net.parameters(), e1.net.parameters()):
            torch.testing.assert_close(p0, p1, **tol)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
@pytest.mark.parametrize("layout", ["grouped", "per-member", "channels-last"])
def test_fused_inference_computes_the_same_rewards(device, layout):
    """SpeedConfig.reward_fused_inference (on by default on CUDA): scoring and pool features through cuDNN's fused convolution +
    bias + ReLU on CUDA give the plain path's numbers (rounding aside); on the CPU the flag
    falls back to the plain path; training (autograd) never takes the fused kernels, so a
    fused ensemble still trains to the same parameters."""
    rng = np.random.default_rng(3)
    imgs = torch.as_tensor(rng.integers(0, 256, (37, 128, 128, 3), dtype=np.uint8), device=device)
    kw = dict(reward_convs="per-member" if layout == "per-member" else "auto",
              reward_channels_last=layout == "channels-last")
    plain = RewardEnsemble(3, 128, device=device, seed=2, reward_fused_inference=False, **kw)
    fused = RewardEnsemble(3, 128, device=device, seed=2, reward_fused_inference=True, **kw)
    for ens in (plain, fused):   # heads with real weights, so the rewards are not ~0
        with torch.no_grad():
            ens.net.head_w.normal_(0, 0.05, generator=torch.Generator(device=device).manual_seed(0))
    torch.testing.assert_close(fused.member_rewards(imgs, 16), plain.member_rewards(imgs, 16), rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(fused.features(imgs), plain.features(imgs), rtol=1e-3, atol=1e-4)
    a, b, y = _brightness_pairs(64, rng)
    for ens in (plain, fused):
        ens.train_round(a, b, y, epochs=1, early_stop_acc=2.0, rng=np.random.default_rng(4))
    for p0, p1 in zip(plain.net.parameters(), fused.net.parameters()):
        torch.testing.assert_close(p0, p1, rtol=1e-2, atol=3e-4)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_round_job_polled_alongside_other_work_trains_like_train_round(device, monkeypatch):
    """RewardEnsemble.start_round (SpeedConfig.overlap_reward): polled without waiting, one epoch
    per call (on CUDA on a stream of its own while other work is queued on the current stream),
    it takes the same steps as train_round: the same stats and parameters, early stop
    included; an inference_copy keeps scoring with the weights it was made from."""
    # cuDNN's deterministic algorithms on CUDA: its default ones may reduce in a different order
    # from run to run (an H200 showed 2% on single weights after 4 epochs)
    monkeypatch.setattr(torch.backends.cudnn, "deterministic", True)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    rng = np.random.default_rng(11)
    a, b, y = _brightness_pairs(150, rng)
    imgs = torch.as_tensor(a[:20], device=device)
    ref = RewardEnsemble(3, 128, device=device, seed=4)
    ens = RewardEnsemble(3, 128, device=device, seed=4)
    before = ens.inference_copy()
    r0 = before.reward(imgs)
    stats = ref.train_round(a, b, y, epochs=4, early_stop_acc=0.9, rng=np.random.default_rng(2))
    stream = torch.cuda.Stream() if device == "cuda" else None
    job = ens.start_round(a, b, y, epochs=4, early_stop_acc=0.9, rng=np.random.default_rng(2), stream=stream)
    polls, busy = 0, torch.zeros(256, 256, device=device)
    while not job.poll():
        polls += 1
        busy = busy @ busy.T + 1.0      # work on the current stream meanwhile
        assert polls < 10_000
    assert job.done and job.stats == stats and polls >= stats["epochs"]
    assert ens.rounds_trained == ref.rounds_trained == 1
    # on CUDA cuDNN's algorithms may differ between the two (nondeterministic reductions)
    tol = dict(rtol=1e-4, atol=1e-6) if device == "cpu" else dict(rtol=1e-3, atol=1e-5)
    for p0, p1 in zip(ref.net.parameters(), ens.net.parameters()):
        torch.testing.assert_close(p0, p1, **tol)
    torch.testing.assert_close(before.reward(imgs), r0)          # the copy did not move
    before.copy_weights_from(ens)
    torch.testing.assert_close(before.reward(imgs), ens.reward(imgs))


@pytest.mark.parametrize("gemm", [False, True], ids=["grouped", "gemm"])
def test_bf16_training_path_learns(gemm):
    """SpeedConfig.reward_bf16_training (rapid.py --fast-numerics): the grouped (CUDA) path's convolutions, or the gemm path's
    products, under bfloat16 autocast, run here on the CPU; it still learns the synthetic
    preference. 64 x 64 images: the same kernels at a quarter of the CPU time."""
    rng = np.random.default_rng(0)
    a, b, y = _brightness_pairs(128, rng, size=64)
    ens = RewardEnsemble(3, 64, seed=0, reward_bf16_training=True, reward_convs="gemm" if gemm else "auto")
    ens.net.grouped = True
    stats = ens.train_round(a, b, y, epochs=4, batch_size=64, rng=rng)
    assert stats["epochs"] >= 1 and np.isfinite(stats["loss"])
    ta, tb, ty = _brightness_pairs(100, np.random.default_rng(7), size=64)
    assert ens.accuracy(ta, tb, ty) > 0.8


@pytest.mark.parametrize("channels", [4, 8])
def test_zero_padded_first_layer_is_the_same_network(channels):
    """SpeedConfig.reward_first_layer_channels: the grouped path with each image's channels zero-padded
    (and zero filter channels) computes the same outputs and gradients, shared and per member,
    in either memory layout."""
    torch.manual_seed(0)
    net = StackedRewardCNN([RewardCNN(64) for _ in range(3)])
    torch.nn.init.normal_(net.head_w, std=0.05)
    net.grouped = True
    rng = np.random.default_rng(1)
    imgs = torch.as_tensor(rng.integers(0, 256, (3, 4, 64, 64, 3), dtype=np.uint8))
    shared, per = to_input(imgs[0], "cpu"), member_input(imgs.transpose(0, 1))
    ref_s, ref_p = net(shared), net(per, shared=False)
    ref_p.sum().backward()
    ref_grad = net.conv_w[0].grad.clone()
    net.zero_grad()
    net.first_layer_channels = channels
    for layout in (torch.contiguous_format, torch.channels_last):
        torch.testing.assert_close(net(shared.contiguous(memory_format=layout)), ref_s, rtol=1e-5, atol=1e-6)
        out = net(per.contiguous(memory_format=layout), shared=False)
        torch.testing.assert_close(out, ref_p, rtol=1e-5, atol=1e-6)
    net.zero_grad()
    net(per, shared=False).sum().backward()
    torch.testing.assert_close(net.conv_w[0].grad, ref_grad, rtol=1e-4, atol=1e-6)
    assert net.conv_w[0].shape == (48, 3, 5, 5)    # the parameters keep their shape


def test_gemm_path_rejects_first_layer_padding():
    with pytest.raises(ValueError, match="gemm"):
        RewardEnsemble(3, 64, seed=0, reward_convs="gemm", reward_first_layer_channels=4)


def test_conv_gemm_is_a_grouped_convolution_in_both_layouts():
    """conv_gemm = ReLU(conv2d) for groups 1 and 3, strides 3 and 2, on NCHW and channels-last
    inputs (its input is an NHWC view of either)."""
    from reward_model import conv_gemm

    torch.manual_seed(1)
    for groups, c, o, k, stride in ((1, 3, 12, 5, 3), (3, 4, 6, 3, 2)):
        x = torch.randn(2, groups * c, 23, 19)
        w, b = torch.randn(groups * o, c, k, k), torch.randn(groups * o)
        ref = torch.relu(torch.nn.functional.conv2d(x, w, b, stride=stride, groups=groups))
        for layout in (torch.contiguous_format, torch.channels_last):
            got = conv_gemm(x.contiguous(memory_format=layout).permute(0, 2, 3, 1), w, b, stride, groups)
            torch.testing.assert_close(got.permute(0, 3, 1, 2), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_compiled_adam_step_trains_like_the_plain_one(device, monkeypatch):
    """compile + compile_optimizer (SpeedConfig; on by default on CUDA): the Adam step through torch.compile (on the CPU the
    aot_eager backend, which traces like the GPU path without generating kernels; on CUDA inductor,
    inside the captured minibatch step) takes the same training round as the plain (fused) step;
    a checkpoint moves between the two keeping each one's Adam."""
    import torch._dynamo

    monkeypatch.setattr(torch.backends.cudnn, "deterministic", True)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    rng = np.random.default_rng(5)
    a, b, y = _brightness_pairs(80 if device == "cpu" else 200, rng)
    torch._dynamo.reset()
    plain = RewardEnsemble(3, 128, seed=3, device=device, compile=False)
    compiled = RewardEnsemble(3, 128, seed=3, device=device, compile=True, compile_optimizer=True,
                              compile_backend="aot_eager" if device == "cpu" else None)
    assert compiled.compiled_optimizer and not plain.compiled_optimizer
    assert all(g["foreach"] for g in compiled.opt.param_groups)
    s0 = plain.train_round(a, b, y, epochs=2, early_stop_acc=2.0, rng=np.random.default_rng(1))
    s1 = compiled.train_round(a, b, y, epochs=2, early_stop_acc=2.0, rng=np.random.default_rng(1))
    assert s1["epochs"] == s0["epochs"] == 2 and s1["acc"] == pytest.approx(s0["acc"])
    assert s1["loss"] == pytest.approx(s0["loss"], rel=1e-5)
    # the same function: rewards of held-out images agree
    held = torch.as_tensor(_brightness_pairs(16, np.random.default_rng(9))[0], device=device)
    torch.testing.assert_close(compiled.reward(held), plain.reward(held), rtol=1e-3, atol=1e-4)
    # and the same weights up to rounding. Adam divides by sqrt(v): where a gradient is at noise
    # level (a weight whose feature is nearly always zero) a last-bit difference can flip the sign
    # of its step, so a few weights may sit one step (lr) apart; an H100 showed 18 of 6,144 head
    # weights after 8 steps, a second run 1.1% of one conv layer's. Everything else matches to
    # float32 rounding, and no weight drifts further than the steps taken allow.
    lr = compiled.opt.param_groups[0]["lr"]
    steps = 2 * math.ceil(len(y) / 64)
    for p0, p1 in zip(plain.net.parameters(), compiled.net.parameters()):
        off = ~torch.isclose(p1, p0, rtol=1e-3, atol=1e-5)
        assert off.float().mean() <= 0.05 and (p1 - p0).abs().max() <= 2 * lr * steps
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > 0     # it did go through Dynamo
    plain.load_state_dict(compiled.state_dict())
    assert not any(g["foreach"] for g in plain.opt.param_groups)
    compiled.load_state_dict(plain.state_dict())
    assert all(g["foreach"] for g in compiled.opt.param_groups)


def test_pessimism_is_the_mean_less_k_times_the_centred_spread():
    """--reward-pessimism K: after centre_on the reward is the members' mean less K times their
    std with each member centred on the reference frames (by hand from member_rewards); centring,
    scaling and clipping then act on that reward; before any centre_on it is the plain mean; an
    inference copy and a saved state carry K; a negative K is refused."""
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (16, 128, 128, 3), dtype=np.uint8)
    imgs = rng.integers(0, 256, (6, 128, 128, 3), dtype=np.uint8)
    plain, pess = RewardEnsemble(3, 128, seed=0, output="linear"), RewardEnsemble(3, 128, seed=0, output="linear",
                                                                                  pessimism=2.0)
    a, b, y = _brightness_pairs(128, np.random.default_rng(1))
    pess.train_round(a, b, y, epochs=5, batch_size=32, rng=np.random.default_rng(0))   # members that now differ
    imgs = np.concatenate([a[:3], b[:3]])                   # frames like the taught ones, scored apart
    plain.copy_weights_from(pess)
    plain.pessimism = 0.0
    pess_members = pess.member_rewards(imgs)
    torch.testing.assert_close(pess.reward(imgs), pess_members.mean(0))          # no offsets yet: the mean
    pess.centre_on(ref)
    m, mref = pess.member_rewards(imgs).double(), pess.member_rewards(ref).double()
    own = mref.mean(1, keepdim=True)                         # each member's mean on the reference frames
    spread = (m - own).std(0, unbiased=False)
    raw = m.mean(0) - 2.0 * spread
    ref_raw = mref.mean(0) - 2.0 * (mref - own).std(0, unbiased=False)
    assert pess.offset == pytest.approx(float(ref_raw.mean()), rel=1e-5)
    torch.testing.assert_close(pess.reward(imgs).double(), raw - ref_raw.mean(), rtol=1e-4, atol=1e-6)
    assert float(spread.min()) > 1e-3                        # the penalty acts on every frame
    # against K = 0 with the same weights, a frame gains what the reference frames' mean spread
    # was and loses its own: pess - plain = -K (spread - mean reference spread)
    pess.scale_on(ref)
    assert float(pess.reward(ref).double().std(unbiased=False)) == pytest.approx(1.0, rel=1e-4)
    lo, hi = pess.clip_on(ref)
    r = pess.reward(imgs)
    assert float(r.min()) >= lo - 1e-6 and float(r.max()) <= hi + 1e-6
    assert pess.reward(imgs, centred=False).numpy() == pytest.approx(m.mean(0).numpy(), rel=1e-5)  # stability's view
    plain.centre_on(ref)                                     # K = 0: the mean less the offset, as before
    torch.testing.assert_close(plain.reward(imgs).double(),
                               plain.member_rewards(imgs).double().mean(0) - plain.offset, rtol=1e-5, atol=1e-6)
    ref_spread = (mref - own).std(0, unbiased=False).mean()
    torch.testing.assert_close(raw - ref_raw.mean() - (plain.reward(imgs).double()),
                               -2.0 * (spread - ref_spread), rtol=1e-4, atol=1e-6)
    copy_ = pess.inference_copy()
    torch.testing.assert_close(copy_.reward(imgs), pess.reward(imgs))
    other = RewardEnsemble(3, 128, seed=1, output="linear")
    other.load_state_dict(pess.state_dict())
    assert other.pessimism == 2.0
    torch.testing.assert_close(other.reward(imgs), pess.reward(imgs))
    with pytest.raises(ValueError):
        RewardEnsemble(3, 128, pessimism=-1.0)


@pytest.mark.parametrize("n", [1, 5, 16, 17, 40, 100, 256, 300, 513])
def test_ragged_scoring_takes_few_shapes_and_the_same_rewards(n):
    """``reward(..., ragged=True)`` with ``pad_last_minibatch`` (``SpeedConfig.reward_fixed_shapes``,
    CUDA's default; set here on the CPU): the batches the network sees take a few shapes whatever the count (powers of two from
    16 below the batch size, the batch size above it), so cuDNN's benchmark mode does not tune
    again for every round's count, and the rewards are those of the plain call."""
    rng = np.random.default_rng(n)
    imgs = rng.integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)
    plain = RewardEnsemble(3, 128, seed=2).reward(imgs, batch_size=64)
    ens = RewardEnsemble(3, 128, seed=2, reward_fixed_shapes=True)      # the SpeedConfig field sets it
    assert ens.pad_last_minibatch and not RewardEnsemble(3, 128, seed=2).pad_last_minibatch
    seen = []
    features = ens.net.features
    ens.net.features = lambda x, **kw: (seen.append(x.shape[0]), features(x, **kw))[1]
    got = ens.reward(imgs, batch_size=64, ragged=True)
    torch.testing.assert_close(got, plain, rtol=1e-5, atol=1e-6)
    assert set(seen) <= {16, 32, 64}
    assert seen == ([64] * -(-n // 64) if n >= 64 else [max(16, 1 << (n - 1).bit_length())])
    # the default stays the plain call (a fixed count, as the loop's per-step scoring, is not padded)
    seen.clear()
    ens.reward(imgs[:min(n, 50)], batch_size=64)
    assert seen == [min(n, 50)]
    # a scoring copy (the loop's scorer, the probes' readouts) scores ragged calls the same way
    copy_ = ens.inference_copy()
    assert copy_.pad_last_minibatch
    torch.testing.assert_close(copy_.reward(imgs, batch_size=64, ragged=True), plain, rtol=1e-5, atol=1e-6)
