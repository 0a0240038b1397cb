"""Shapes at the paper size (64×1800 grid, 384×1296 image; spec §2-§3 tables) and at the small preset, on real
KITTI frames; batches with different N and image sizes; CPU vs CUDA agreement where a GPU exists."""

from __future__ import annotations

import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE

from dvlo.model import DVLO, DVLOConfig, batch_frames
from dvlo.model.inputs import range_image_inputs


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def drive(real_data):
    from dvlo.data.kitti_raw import KittiRawDrive

    return KittiRawDrive(RAW_DATE, RAW_DRIVE)


def check_levels(levels, B, hw, channels):
    for level, (h, w), c in zip(levels, hw, channels):
        assert level.xyz.shape == (B, 3, h, w)
        assert level.valid.shape == (B, h, w)
        assert level.feat.shape == (B, c, h, w)
        assert torch.isfinite(level.feat).all()


def test_paper_size_shapes(drive):
    torch.manual_seed(0)
    cfg = DVLOConfig.paper()
    assert cfg.level_hw == ((16, 225), (8, 113), (4, 57), (4, 29))  # spec §2 table
    model = DVLO(cfg).eval()
    src = batch_frames([drive.scan(1)], [drive.image(1)], drive.calib, cfg)
    tgt = batch_frames([drive.scan(0)], [drive.image(0)], drive.calib, cfg)
    assert src.image.shape == (1, 3, 384, 1296)
    with torch.no_grad():
        grid = range_image_inputs(src, cfg)
        assert grid.xyz.shape == (1, 3, 64, 1800) and grid.uv.shape == (1, 64, 1800, 2)
        assert grid.fusable.any() and (grid.fusable <= grid.valid).all()
        feats = [f.shape for f in model.image_branch(src.image)]
        assert feats == [(1, 16, 64, 216), (1, 32, 32, 108), (1, 64, 16, 54), (1, 128, 8, 27)]  # spec §3
        f1, f2 = model.encode(src), model.encode(tgt)
        check_levels(f1, 1, cfg.level_hw, (16, 32, 64, 128))
        out = model.estimate(f1, f2)
    assert len(out.quats) == len(out.trans) == 4
    for q, t in zip(out.quats, out.trans):
        assert q.shape == (1, 4) and t.shape == (1, 3)
        # Finite, not unit-norm: the pose head normalises q, so only a NaN or inf could break that.
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
    assert out.matrix.shape == (1, 4, 4)


def test_small_preset_batch_of_different_sizes(drive):
    """Two frames with different N and different image sizes in one batch; the 30 m filter as a config value."""
    torch.manual_seed(0)
    cfg = DVLOConfig.small()
    assert cfg.level_hw == ((8, 113), (4, 57), (2, 29), (2, 15))
    model = DVLO(cfg).eval()
    s0, s1 = drive.scan(0), drive.scan(1)[::3]
    i0, i1 = drive.image(0), drive.image(1)[:150, :500]
    src = batch_frames([s1, s0], [i1, i0], drive.calib, cfg)
    tgt = batch_frames([s0, s1[:1000]], [i0, i1], drive.calib, cfg)
    assert src.points.shape == (2, len(s0), 3) and src.valid.sum(1).tolist() == [len(s1), len(s0)]
    # Visible size after the small preset's 0.5 resize (375x1242 -> 188x621); the rest is padding.
    assert src.image_hw.tolist() == [[75, 250], [188, 621]]
    with torch.no_grad():
        f1 = model.encode(src)
        check_levels(f1, 2, cfg.level_hw, (8, 16, 32, 64))
        out = model.estimate(f1, model.encode(tgt))
    assert out.matrix.shape == (2, 4, 4) and torch.isfinite(out.matrix).all()
    # The early exit (a speed option) returns the same coarser poses, and its prediction is level 1's.
    with torch.no_grad():
        early = model.estimate(f1, model.encode(tgt), finest_level=1)
    assert len(early.quats) == len(early.trans) == 3
    for a, b in zip(early.quats + early.trans, out.quats[1:] + out.trans[1:]):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="finest_level"):
        model.estimate(f1, f1, finest_level=4)
    # the radius filter is a config value: with no filter more pixels are filled
    near = range_image_inputs(src, cfg).valid.sum()
    far = range_image_inputs(src, cfg.replace(max_radius_xy=None)).valid.sum()
    assert far > near


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device in this environment (CPU-only torch)")
def test_cpu_and_cuda_agree(drive):
    torch.manual_seed(0)
    cfg = DVLOConfig.small()
    model = DVLO(cfg).eval()
    src = batch_frames([drive.scan(1)], [drive.image(1)], drive.calib, cfg)
    tgt = batch_frames([drive.scan(0)], [drive.image(0)], drive.calib, cfg)
    with torch.no_grad():
        cpu = model(src, tgt)
        model.cuda()
        gpu = model(src.to("cuda"), tgt.to("cuda"))
    for a, b in zip(cpu.quats + cpu.trans, gpu.quats + gpu.trans):
        assert torch.allclose(a, b.cpu(), atol=1e-3), (a, b)


def _randomise_batch_norms(module) -> None:
    """Running statistics and affine parameters away from their identity defaults, so that folding BN matters."""
    with torch.no_grad():
        for bn in (m for m in module.modules() if isinstance(m, torch.nn.BatchNorm2d)):
            bn.running_mean.normal_()
            bn.running_var.uniform_(0.5, 2.0)
            bn.weight.normal_()
            bn.bias.normal_()


def test_shared_mlp_eval_folds_batch_norm():
    """The folded-BN eval path (grids and channels-last rows) equals conv + BN + ReLU done the textbook way."""
    from dvlo.model.set_conv import SharedMLP

    torch.manual_seed(0)
    mlp = SharedMLP(8, (16, 8)).eval()
    _randomise_batch_norms(mlp)
    x = torch.randn(2, 8, 4, 7)  # [B, C, K, L]
    ref = x
    for conv, bn in zip(mlp.convs, mlp.norms):
        ref = torch.relu(bn(conv(ref)))
    with torch.no_grad():
        assert torch.allclose(mlp(x), ref, atol=1e-5)
        rows = mlp.rows(x.permute(0, 2, 3, 1).reshape(-1, 8))  # [B·K·L, D]
        assert torch.allclose(rows, ref.permute(0, 2, 3, 1).reshape(-1, 8), atol=1e-5)


def test_shared_mlp_folded_weights_follow_every_change():
    """The eval fold is kept between calls without autograd, and redone whenever a weight or BN statistic changes
    (in place, by load_state_dict, by a move), with autograd (gradients reach the parameters), and for parameters
    made in inference mode (no version counter)."""
    from dvlo.model.set_conv import SharedMLP

    def textbook(mlp, x):
        for conv, bn in zip(mlp.convs, mlp.norms):
            x = torch.relu(bn(conv(x)))
        return x

    torch.manual_seed(0)
    mlp = SharedMLP(8, (16, 8)).eval()
    _randomise_batch_norms(mlp)
    x = torch.randn(2, 8, 4, 7)
    with torch.no_grad():
        assert torch.allclose(mlp(x), textbook(mlp, x), atol=1e-5)
        mlp.norms[0].running_mean.add_(0.5)  # in place
        mlp.convs[1].weight.mul_(-1.0)
        assert torch.allclose(mlp(x), textbook(mlp, x), atol=1e-5)
        other = SharedMLP(8, (16, 8)).eval()
        _randomise_batch_norms(other)
        mlp.load_state_dict(other.state_dict())  # copies into the same storage: versions change
        assert torch.allclose(mlp(x), textbook(other, x), atol=1e-5)
        mlp.double()  # new storage
        assert torch.allclose(mlp(x.double()), textbook(other, x).double(), atol=1e-5)
    mlp.float()
    out = mlp(x)  # eval with autograd: a fresh, differentiable fold
    out.sum().backward()
    assert mlp.convs[0].weight.grad is not None and mlp.norms[0].weight.grad is not None
    with torch.inference_mode():
        made = SharedMLP(8, (16, 8)).eval()
        _randomise_batch_norms(made)
        first = made(x)
        made.norms[1].bias.add_(1.0)  # an inference tensor: no version counter to notice this
        assert torch.allclose(made(x), textbook(made, x), atol=1e-5) and not torch.allclose(made(x), first)


def _literal_cost_volume(net, f1, f2):
    """The cost volume as its formulas read (module docstring): the 10-d geometry and every MLP's input built per
    slot and concatenated, channel-first, with the module's own neighbour search and layers."""
    from dvlo.model.neighbors import gather_points, select_knn, select_random_k, window_candidates, window_table

    B, C1, H, W = f1.feat.shape
    L = H * W
    p, v1 = f1.xyz.reshape(B, 3, L), f1.valid.reshape(B, L)

    def geometry(q):  # [B, 3, K, L] -> [B, 10, K, L]
        pk = p[:, :, None].expand_as(q)
        return torch.cat((pk, q, q - pk, (q - pk).square().sum(1, keepdim=True).clamp_min(1e-12).sqrt()), 1)

    def softmax(logits, ok):
        w = logits.masked_fill(~ok[:, None], torch.finfo(logits.dtype).min).softmax(2)
        return w * ok[:, None]

    win = window_candidates(f2.xyz.reshape(B, 3, L), f2.valid.reshape(B, L), p,
                            window_table((H, W), (H, W), net.window))
    idx, ok = select_knn(win, net.k)
    ok = ok & v1[:, None]
    K = idx.shape[1]
    nbr = gather_points(torch.cat((f2.xyz.reshape(B, 3, L), f2.feat.reshape(B, -1, L)), 1), idx)
    geo = geometry(nbr[:, :3])
    f1_k = f1.feat.reshape(B, C1, 1, L).expand(B, C1, K, L)
    h = net.h_mlp(torch.cat((geo, nbr[:, 3:], f1_k), 1))  # [geo, f2_q, f1_p]
    e = (softmax(net.attn1(torch.cat((net.geo1(geo), h), 1)), ok) * h).sum(2) * v1[:, None]  # [B, 64, L]
    win2 = window_candidates(p, v1, p, window_table((H, W), (H, W), net.stage2_window), net.stage2_radius)
    idx2, ok2 = select_random_k(win2, net.stage2_k, net.training, net.seed)
    ok2 = ok2 & v1[:, None]
    nbr2 = gather_points(torch.cat((p, e), 1), idx2)
    f1_k2 = f1.feat.reshape(B, C1, 1, L).expand(B, C1, idx2.shape[1], L)
    logits = net.attn2(torch.cat((net.geo2(geometry(nbr2[:, :3])), nbr2[:, 3:], f1_k2), 1))  # [FC, e_nbr, f1_p]
    return (softmax(logits, ok2) * nbr2[:, 3:]).sum(2).view(B, -1, H, W)


@pytest.mark.parametrize("training", [True, False])
def test_cost_volume_equals_its_formulas(training):
    """The cost volume's factored first layers (a product per point and per centre, gathered per slot) and its
    channels-last slots give the literal formulas' outputs and gradients; in training BatchNorm included (its
    statistics see every slot's full product), in eval with BN folded and only the valid centres computed."""
    from dvlo.model.cost_volume import AttentiveCostVolume
    from dvlo.model.set_conv import PointLevel

    torch.manual_seed(0)

    def level(c):
        valid = torch.rand(2, 4, 10) > 0.35  # [B, H, W]
        valid[1, :2] = False
        xyz = torch.randn(2, 3, 4, 10) * 5 * valid[:, None]
        return PointLevel(xyz, valid, torch.randn(2, c, 4, 10) * valid[:, None])

    net = AttentiveCostVolume(8, 6, (3, 7), 4, (16, 8, 8), (16, 8), stage2_radius=6.0).train(training)
    _randomise_batch_norms(net)
    f1, f2 = level(8), level(6)
    torch.manual_seed(1)  # training draws the stage-2 random neighbours: the same draws for both
    got = net(f1, f2)
    torch.manual_seed(1)
    want = _literal_cost_volume(net, f1, f2)
    assert want.abs().sum() > 0
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    weights = torch.randn_like(want)
    g_got = torch.autograd.grad((got * weights).sum(), list(net.parameters()))
    g_want = torch.autograd.grad((want * weights).sum(), list(net.parameters()))
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-3)
    empty = PointLevel(f1.xyz * 0, torch.zeros_like(f1.valid), f1.feat * 0)  # no valid centre (eval: M = 0)
    out = net(empty, f2)
    assert out.shape == want.shape and not out.any()


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("k, centres", [(4, 7), (8, 50)])  # the first form gathers first, the second transforms
def test_shared_mlp_pooled_equals_gather_first(training, k, centres):
    """Applying the first layer to the source points before the gather (set conv, set upconv) is the MLP of the
    gathered, centred and masked slots, BatchNorm statistics included: slots reading pixel 0 through index −1 and
    slots with ok False count as the zero input they are in the gather-first form."""
    from dvlo.model.neighbors import gather_points
    from dvlo.model.set_conv import SharedMLP, masked_max, transform_first

    torch.manual_seed(0)
    mlp = SharedMLP(3 + 5, (16, 8)).train(training)
    _randomise_batch_norms(mlp)
    src = torch.randn(2, 3 + 5, 30) * torch.tensor([10.0, 10, 10, 1, 1, 1, 1, 1])[:, None]  # [B, 3+C, N]
    assert transform_first(30, 3 + 5, k, centres) == (k == 8)
    index = torch.randint(-1, 30, (2, k, centres))  # [B, K, L]
    ok = (torch.rand(2, k, centres) > 0.3) & (index >= 0)
    centre = torch.randn(2, 3, centres) * 10  # [B, 3, L]
    nbr = gather_points(src, index)  # [B, 3+C, K, L]
    x = torch.cat((nbr[:, :3] - centre[:, :, None], nbr[:, 3:]), 1) * ok[:, None]
    want, want_no_centre = masked_max(mlp(x), ok), masked_max(mlp(nbr * ok[:, None]), ok)
    for grad in (True, False):  # without autograd, eval works in place
        with torch.set_grad_enabled(grad):
            torch.testing.assert_close(mlp.pooled(src, index, ok, centre), want, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(mlp.pooled(src, index, ok), want_no_centre, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("dim", [1, 2])
def test_max_of_relu_gradient_through_the_relu_equals_amax(dim):
    """`max_of_relu`'s one-pass backward gives each slot equal to the max the whole gradient instead of a share;
    behind the ReLU it is fed by, whose zeros are the only ties, the gradients equal `amax`'s. Empty slots (zeroed
    by a mask, as the set convs do) and centres with no positive slot included."""
    from dvlo.model.set_conv import max_of_relu

    torch.manual_seed(0)
    z = torch.randn(2, 6, 9, 11, requires_grad=True)
    ok = (torch.rand(2, 6, 9, 11) > 0.4).to(z.dtype)
    ok[0, :, :, 0] = 0.0  # one centre with no slot
    g = torch.randn(z.amax(dim).shape)
    grads = [torch.autograd.grad(f(z.relu() * ok, dim), z, g)[0] for f in (max_of_relu, torch.amax)]
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=0)
    torch.testing.assert_close(max_of_relu(z.relu(), dim), z.relu().amax(dim), rtol=0, atol=0)


@pytest.mark.parametrize("batch", [1, 3])
def test_channel_matmul_equals_matmul(batch):
    """W·x per position, value and both gradients, for the one-item (mm) and the batched (bmm) form."""
    from dvlo.model.set_conv import channel_matmul

    torch.manual_seed(0)
    w = torch.randn(8, 20, requires_grad=True)
    x = torch.randn(batch, 12, 17, requires_grad=True)
    g = torch.randn(batch, 8, 17)
    w_part = w[:, 4:16]  # a column slice, as the context path uses, is not contiguous
    outs = [channel_matmul(w_part, x), torch.matmul(w_part, x)]
    grads = [torch.autograd.grad(y, (w, x), g) for y in outs]
    torch.testing.assert_close(outs[0], outs[1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_image_pyramid_eval_folds_batch_norm():
    """The eval path (BN folded into the conv, channels-last memory) gives what conv + BN + ReLU give unfolded, on
    a planar input and on the channels-last batch `batch_frames` builds."""
    from dvlo.model.image_pyramid import ImagePyramid

    torch.manual_seed(0)
    pyramid = ImagePyramid((8, 16, 32, 64)).eval()
    _randomise_batch_norms(pyramid)
    x = torch.randn(2, 3, 50, 70)
    ref, want = x, []
    for block in pyramid.blocks:
        for seq in (block.conv1, block.conv2):
            ref = torch.nn.Sequential.forward(seq, ref)  # the unfolded modules, BN on its running statistics
        want.append(ref)
    for image in (x, x.contiguous(memory_format=torch.channels_last)):
        got = pyramid(image)
        for g, w in zip(got, want):
            assert g.is_contiguous()  # the fusers index [B, C, H, W] memory
            torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-4)


def test_centres_take_and_put_round_trip():
    """`Centres` lists the valid centres of a batch on one flat axis and puts results back, zero elsewhere; its
    neighbour indices address the batch items side by side, −1 reading point 0 of its own item."""
    from dvlo.model.compaction import Centres, flat_source
    from dvlo.model.neighbors import gather_points

    torch.manual_seed(0)
    valid = torch.rand(2, 9) > 0.4  # [B, L]
    x = torch.randn(2, 5, 9)  # [B, C, L]
    for compact in (True, False):
        centres = Centres(valid, compact)
        assert centres.take(x).shape == (1, 5, int(valid.sum()) if compact else 18)
        back = centres.put(centres.take(x))  # [B, C, L]
        torch.testing.assert_close(back, x * valid[:, None] if compact else x)
        src = torch.randn(2, 4, 6)  # [B, C, N]
        index = torch.randint(-1, 6, (2, 3, 9))  # [B, K, L]
        got = gather_points(flat_source(src), centres.take_index(index, 6))  # [1, C, K, M]
        want = gather_points(src, index)  # [B, C, K, L]
        torch.testing.assert_close(centres.put(got.flatten(1, 2)).view(2, 4, 3, 9),
                                   want * valid[:, None, None] if compact else want)


@pytest.mark.parametrize("module", ["cost_volume", "set_upconv"])
def test_eval_compaction_equals_dense(module, monkeypatch):
    """In eval the cost volume and the set upconv compute only the valid centres; that is exact: the same outputs as
    the dense computation over every centre, with centres invalid in one batch item and an item with none valid."""
    import dvlo.model.compaction as compaction
    from dvlo.model import cost_volume, set_upconv
    from dvlo.model.set_conv import PointLevel

    torch.manual_seed(0)

    def level(h, w, c):
        valid = torch.rand(3, h, w) > 0.35  # [B, H, W]
        valid[2] = False  # the last item: no valid centre at all
        xyz = torch.randn(3, 3, h, w) * 5 * valid[:, None]
        return PointLevel(xyz, valid, torch.randn(3, c, h, w) * valid[:, None])

    if module == "cost_volume":
        net = cost_volume.AttentiveCostVolume(8, 8, (3, 7), 4, (16, 8, 8), (16, 8), stage2_radius=6.0).eval()
        f1, f2 = level(4, 10, 8), level(4, 10, 8)
        run = lambda: net(f1, f2)  # noqa: E731
    else:
        net = set_upconv.SetUpConv(8, 6, (2, 2), window=(3, 5), k=4, radius=6.0, mlp=(16, 8), mlp2=(8,)).eval()
        coarse, fine = level(2, 5, 8), level(4, 10, 6)
        run = lambda: net(coarse, coarse.feat, fine)  # noqa: E731
    _randomise_batch_norms(net)
    with torch.no_grad():
        compacted = run()
        home = cost_volume if module == "cost_volume" else set_upconv
        monkeypatch.setattr(home, "Centres", lambda valid, compact: compaction.Centres(valid, compact=False))
        dense = run()
    assert compacted.abs().sum() > 0
    torch.testing.assert_close(compacted, dense, atol=1e-5, rtol=1e-5)
