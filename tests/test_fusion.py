"""Image pyramid, Local Fuser and Global Fuser (spec §3-5, §8; paper eq. 3-7, tables 5-6)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from dvlo.model.global_fuser import AdaptiveGlobalFuser, build_global_fuser
from dvlo.model.image_pyramid import ImagePyramid, pyramid_shapes
from dvlo.model.local_fuser import (
    AttentionLocalFuser,
    ClusterLocalFuser,
    NoLocalFuser,
    build_local_fuser,
    group_centres,
    sample_at_grid,
)

LOCAL_KINDS = ["cluster", "attention", "conv", "none"]
GLOBAL_KINDS = ["adaptive", "gated", "none"]
FOLDS = [(8, 8), (4, 4), (2, 2), (1, 1)]  # spec §4, l0..l3


# ------------------------------------------------------------------------------------------------ image pyramid
def test_pyramid_default_grids_fold_evenly():
    net = ImagePyramid().eval()
    with torch.no_grad():
        feats = net(torch.randn(1, 3, 384, 1296))
    assert [tuple(f.shape[1:]) for f in feats] == [(16, 64, 216), (32, 32, 108), (64, 16, 54), (128, 8, 27)]
    assert net.total_strides == (6, 12, 24, 48)
    for f, (fh, fw) in zip(feats, FOLDS):  # 8×27 feature pixels per region at every level (spec §4)
        assert (f.shape[2] // fh, f.shape[3] // fw) == (8, 27) and f.shape[2] % fh == 0 and f.shape[3] % fw == 0


@pytest.mark.parametrize("hw", [(376, 1241), (370, 1226), (97, 333)])
def test_pyramid_odd_sizes(hw):
    net = ImagePyramid().eval()
    with torch.no_grad():
        feats = net(torch.randn(1, 3, *hw))
    assert [tuple(f.shape[2:]) for f in feats] == pyramid_shapes(hw)
    assert all(torch.isfinite(f).all() for f in feats)


# ------------------------------------------------------------------------------- cluster vs brute-force reference
def _bilinear_border(feat: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """Textbook bilinear interpolation at pixel-centre coordinates (x, y), clamped to the border. feat [C, H, W]."""
    _, h, w = feat.shape
    x, y = min(max(x, 0.0), w - 1.0), min(max(y, 0.0), h - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    top = (1 - ax) * feat[:, y0, x0] + ax * feat[:, y0, x1]
    bottom = (1 - ax) * feat[:, y1, x0] + ax * feat[:, y1, x1]
    return (1 - ay) * top + ay * bottom


def _reference_cluster(m: ClusterLocalFuser, img, uv, fusable, input_hw):
    """Spec §4 steps 1-5 with plain Python loops: returns (F_L [B, C, H_l, W_l], assignment [B, H_I, W_I])."""
    bsz, c, hi, wi = img.shape
    _, hl, wl = fusable.shape
    fh, fw = m.regions
    rh, rw = -(-hi // fh), -(-wi // fw)
    wf, bf = m.fv.weight[:c, :, 0, 0], m.fv.bias[:c]
    wv, bv = m.fv.weight[c:, :, 0, 0], m.fv.bias[c:]
    out = torch.zeros(bsz, c, hl, wl, dtype=img.dtype)
    assignment = torch.full((bsz, hi, wi), -1, dtype=torch.long)
    for b in range(bsz):
        centres = []  # (flat grid index, region, f(F_c), v(F_c))
        for h in range(hl):
            for w in range(wl):
                if not fusable[b, h, w]:
                    continue
                u, v = float(uv[b, h, w, 0]), float(uv[b, h, w, 1])
                x = (u + 0.5) * wi / input_hw[1] - 0.5
                y = (v + 0.5) * hi / input_hw[0] - 0.5
                f_c = _bilinear_border(img[b], x, y)  # F_c: F_I bilinearly at (u', v')
                ix = min(max(int(math.floor(x + 0.5)), 0), wi - 1)
                iy = min(max(int(math.floor(y + 0.5)), 0), hi - 1)
                centres.append((h * wl + w, (iy // rh, ix // rw), wf @ f_c + bf, wv @ f_c + bv))
        num = [cv.clone() for *_, cv in centres]
        den = [1.0 for _ in centres]
        for i in range(hi):
            for j in range(wi):
                mine = [k for k, cen in enumerate(centres) if cen[1] == (i // rh, j // rw)]
                if not mine:
                    continue
                f_pp = wf @ img[b, :, i, j] + bf
                sims = [float(F.cosine_similarity(centres[k][2], f_pp, dim=0)) for k in mine]
                best = max(range(len(mine)), key=lambda t: sims[t])
                k = mine[best]
                assignment[b, i, j] = centres[k][0]
                wgt = 1.0 / (1.0 + math.exp(-(float(m.alpha) * sims[best] + float(m.beta))))
                num[k] = num[k] + wgt * (wv @ img[b, :, i, j] + bv)
                den[k] += wgt
        for k, (flat, *_rest) in enumerate(centres):
            out[b, :, flat // wl, flat % wl] = m.proj(num[k] / den[k])
    return out, assignment


def _centres_in_regions(counts, hi, wi, fold, input_hw, grid_hw, gen):
    """uv and fusable for one frame with counts[r] centres inside region r; other pixels hold NaN (not fusable)."""
    fh, fw = fold
    rh, rw = -(-hi // fh), -(-wi // fw)
    hl, wl = grid_hw
    uv = torch.full((hl * wl, 2), float("nan"), dtype=torch.float64)
    fusable = torch.zeros(hl * wl, dtype=torch.bool)
    slots = torch.randperm(hl * wl, generator=gen).tolist()
    for r, n in enumerate(counts):
        ry, rx = divmod(r, fw)
        for _ in range(n):
            # a real feature pixel of region r, then an offset that keeps it the nearest pixel
            i = ry * rh + int(torch.randint(0, min(rh, hi - ry * rh), (1,), generator=gen))
            j = rx * rw + int(torch.randint(0, min(rw, wi - rx * rw), (1,), generator=gen))
            x, y = (torch.rand(2, generator=gen, dtype=torch.float64) * 0.9 - 0.45).tolist()
            s = slots.pop()
            uv[s, 0] = (j + x + 0.5) * input_hw[1] / wi - 0.5
            uv[s, 1] = (i + y + 0.5) * input_hw[0] / hi - 0.5
            fusable[s] = True
    return uv.view(hl, wl, 2), fusable.view(hl, wl)


def _tiny_case(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    hi, wi, fold = 7, 11, (2, 3)  # odd map: padded to 8×12, regions of 4×4, some padding pixels in regions 3..5
    input_hw, grid_hw = (28, 44), (4, 6)
    # frame 0: several, one, zero, two, zero, one centres; frame 1: only regions 0 (one) and 4 (many)
    counts = [[3, 1, 0, 2, 0, 1], [1, 0, 0, 0, 6, 0]]
    uv, fus = zip(*(_centres_in_regions(cs, hi, wi, fold, input_hw, grid_hw, gen) for cs in counts))
    img = torch.randn(2, 4, hi, wi, generator=gen, dtype=torch.float64)
    return img, torch.stack(uv), torch.stack(fus), input_hw, fold, counts


def test_cluster_matches_brute_force_reference():
    torch.manual_seed(0)
    img, uv, fus, input_hw, fold, _ = _tiny_case()
    m = ClusterLocalFuser(4, fold).double()
    with torch.no_grad():
        m.alpha.fill_(1.7)
        m.beta.fill_(-0.3)
        got = m(img, uv, fus, input_hw)
        got_assign = m.assign(img, uv, fus, input_hw)
        want, want_assign = _reference_cluster(m, img, uv, fus, input_hw)
    assert torch.equal(got_assign, want_assign)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10)
    assert (got.abs().sum(1) > 0).eq(fus).all()  # F_L at every centre, zeros elsewhere (spec §4 step 6)


def test_cluster_dummies_never_win_and_empty_regions_stay_unassigned():
    img, uv, fus, input_hw, fold, counts = _tiny_case(seed=1)
    m = ClusterLocalFuser(4, fold).double()
    a = m.assign(img, uv, fus, input_hw)  # [B, H_I, W_I]
    rh, rw = 4, 4
    for b, cs in enumerate(counts):
        for r, n in enumerate(cs):
            ry, rx = divmod(r, fold[1])
            block = a[b, ry * rh : (ry + 1) * rh, rx * rw : (rx + 1) * rw]
            if n == 0:
                assert (block == -1).all()
            else:
                # K = 6 slots per region here, so one-centre regions carry 5 zero dummies (cosine 0): with random
                # features many pixels have negative cosine to the real centre, and would pick a dummy if unmasked.
                assert (block >= 0).all()
                assert fus[b].flatten()[block.flatten()].all()  # only real, fusable centres are ever assigned
                if n == 1:
                    assert block.unique().numel() == 1


def test_attention_matches_brute_force_reference():
    img, uv, fus, input_hw, fold, _ = _tiny_case(seed=2)
    torch.manual_seed(0)
    m = AttentionLocalFuser(4, fold, head_dim=2).double()  # 2 heads
    with torch.no_grad():
        got = m(img, uv, fus, input_hw)
        bsz, c, hi, wi = img.shape
        rh, rw = -(-hi // fold[0]), -(-wi // fold[1])
        k_map, v_map = m.k(img), m.v(img)
        want = torch.zeros_like(got)
        for b, h, w in fus.nonzero().tolist():
            x = (float(uv[b, h, w, 0]) + 0.5) * wi / input_hw[1] - 0.5
            y = (float(uv[b, h, w, 1]) + 0.5) * hi / input_hw[0] - 0.5
            f_c = _bilinear_border(img[b], x, y)
            ry = min(max(int(math.floor(y + 0.5)), 0), hi - 1) // rh
            rx = min(max(int(math.floor(x + 0.5)), 0), wi - 1) // rw
            rows, cols = range(ry * rh, min((ry + 1) * rh, hi)), range(rx * rw, min((rx + 1) * rw, wi))
            pix = [(i, j) for i in rows for j in cols]  # the real pixels of the centre's region
            keys = torch.stack([k_map[b, :, i, j] for i, j in pix])  # [P, C]
            vals = torch.stack([v_map[b, :, i, j] for i, j in pix])  # [P, C]
            q = m.q(f_c)
            heads = []
            for hd in range(2):
                sl = slice(2 * hd, 2 * hd + 2)
                att = torch.softmax(keys[:, sl] @ q[sl] / math.sqrt(2), dim=0)  # softmax over the region
                heads.append(att @ vals[:, sl])
            want[b, :, h, w] = m.proj(f_c + m.out(torch.cat(heads)))
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10)


def test_group_centres_is_dynamic():
    g = group_centres(torch.tensor([3, 0, 3, 3, 1, 0]), num_groups=5)
    assert g.table.shape == (5, 3)  # K is the largest count in this batch, no cap
    assert g.valid.sum(1).tolist() == [2, 1, 0, 3, 0]
    assert torch.equal(g.table.flatten()[g.cell], torch.arange(6))


def test_group_centres_static_leaves_non_members_out_and_buckets_k():
    # ids >= num_groups are non-members (static shapes: the non-fusable pixels); K rounds up to a power of two >= 8
    g = group_centres(torch.tensor([3, 5, 0, 3, 9, 3, 1, 0]), num_groups=5, bucket=True)
    assert g.table.shape == (5, 8)
    assert g.valid.sum(1).tolist() == [2, 1, 0, 3, 0]
    members = torch.tensor([0, 2, 3, 5, 6, 7])
    assert torch.equal(g.table.flatten()[g.cell[members]], members)
    assert set(g.table[g.valid].tolist()) == set(members.tolist())  # non-members hold no slot


# ---------------------------------------------------------------------------------- gradients, every variant
def _fusion_stack(local_kind: str, global_kind: str):
    torch.manual_seed(0)
    pyramid = ImagePyramid()
    chans = pyramid.channels
    locals_ = torch.nn.ModuleList(build_local_fuser(local_kind, c, f) for c, f in zip(chans, FOLDS))
    globals_ = torch.nn.ModuleList(build_global_fuser(global_kind, c, c) for c in chans)
    return pyramid, locals_, globals_


def _run_stack(pyramid, locals_, globals_, image, fusable_p: float, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    bsz, _, hp, wp = image.shape
    grids = [(8, 32), (4, 16), (4, 8), (4, 4)]
    feats = pyramid(image)
    outs, f_ls, masks = [], [], []
    for f_i, lf, gf, (hl, wl) in zip(feats, locals_, globals_, grids):
        d = f_i.shape[1]
        uv = torch.rand(bsz, hl, wl, 2, generator=gen) * torch.tensor([wp - 1.0, hp - 1.0])
        fusable = torch.rand(bsz, hl, wl, generator=gen) < fusable_p
        uv = torch.where(fusable[..., None], uv, float("nan"))  # non-fusable points may be behind the camera
        f_p = torch.randn(bsz, d, hl, wl, generator=gen)
        f_l = lf(f_i, uv, fusable, (hp, wp))
        outs.append(gf(f_p, f_l, fusable))
        f_ls.append(f_l)
        masks.append(fusable)
    return outs, f_ls, masks


@pytest.mark.parametrize("global_kind", GLOBAL_KINDS)
@pytest.mark.parametrize("local_kind", LOCAL_KINDS)
def test_every_parameter_gets_gradient(local_kind, global_kind):
    pyramid, locals_, globals_ = _fusion_stack(local_kind, global_kind)
    image = torch.randn(2, 3, 48, 162)  # maps 8×27, 4×14, 2×7, 1×4: all but l3 padded to their fold
    outs, f_ls, masks = _run_stack(pyramid, locals_, globals_, image, fusable_p=0.6)
    gen = torch.Generator().manual_seed(2)
    loss = sum((o * torch.randn(o.shape, generator=gen)).sum() for o in outs)
    loss.backward()
    for f_l, mask in zip(f_ls, masks):
        assert torch.isfinite(f_l).all()
        assert (f_l.abs().sum(1)[~mask] == 0).all()  # zeros where not fusable
    for name, mod in [("pyramid", pyramid), ("local", locals_), ("global", globals_)]:
        for pname, p in mod.named_parameters():
            assert p.grad is not None, f"{name}.{pname} got no gradient"
            assert torch.isfinite(p.grad).all(), f"{name}.{pname} has a non-finite gradient"
            assert p.grad.abs().sum() > 0, f"{name}.{pname} has an all-zero gradient"


@pytest.mark.parametrize("local_kind", LOCAL_KINDS)
def test_no_fusable_point_gives_zeros_and_finite_gradients(local_kind):
    pyramid, locals_, globals_ = _fusion_stack(local_kind, "adaptive")
    image = torch.zeros(2, 3, 48, 162)  # a black image
    outs, f_ls, _ = _run_stack(pyramid, locals_, globals_, image, fusable_p=0.0)  # all-False mask, uv all NaN
    for f_l in f_ls:
        assert (f_l == 0).all()
    loss = sum(o.square().sum() for o in outs)
    assert torch.isfinite(loss)
    loss.backward()
    for mod in (pyramid, locals_, globals_):
        for p in mod.parameters():
            assert p.grad is None or torch.isfinite(p.grad).all()


# ------------------------------------------------------------------------------------------------ global fusers
def test_adaptive_is_eq7_and_average_when_weights_equal():
    torch.manual_seed(0)
    m = AdaptiveGlobalFuser(8, 4)
    f_p, f_l = torch.randn(2, 8, 3, 5), torch.randn(2, 4, 3, 5)
    fus = torch.ones(2, 3, 5, dtype=torch.bool)
    with torch.no_grad():
        a_p = torch.sigmoid(m.mlp_p(f_p))
        f_l2 = m.align(f_l)
        a_l = torch.sigmoid(m.mlp_l(f_l2))
        torch.testing.assert_close(m(f_p, f_l, fus), (a_p * f_p + a_l * f_l2) / (a_p + a_l))  # eq. 7 literally
        for mlp in (m.mlp_p, m.mlp_l):  # A_P = A_L = sigmoid(0.3) everywhere
            mlp.weight.zero_()
            mlp.bias.fill_(0.3)
        torch.testing.assert_close(m(f_p, f_l, fus), 0.5 * (f_p + f_l2))


def test_adaptive_division_guarded_when_both_weights_vanish():
    m = AdaptiveGlobalFuser(8, 8)
    f_p = torch.randn(1, 8, 2, 3, requires_grad=True)
    f_l = torch.randn(1, 8, 2, 3, requires_grad=True)
    with torch.no_grad():
        for mlp, b in ((m.mlp_p, -200.0), (m.mlp_l, -201.0)):  # sigmoid underflows to exactly 0 in float32
            mlp.weight.zero_()
            mlp.bias.fill_(b)
        assert torch.sigmoid(torch.tensor(-200.0)) == 0  # the literal ratio would be 0/0 here
    out = m(f_p, f_l, torch.ones(1, 2, 3, dtype=torch.bool))
    w_p = 1.0 / (1.0 + math.exp(-1.0))  # A_P / (A_P + A_L) -> e^-200 / (e^-200 + e^-201)
    torch.testing.assert_close(out, w_p * f_p + (1 - w_p) * m.align(f_l))
    out.sum().backward()
    assert torch.isfinite(f_p.grad).all() and torch.isfinite(f_l.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters())


def test_gated_weights_form_a_convex_combination():
    torch.manual_seed(0)
    m = build_global_fuser("gated", 8, 4)
    f_p, f_l = torch.randn(2, 8, 3, 5), torch.randn(2, 4, 3, 5)
    with torch.no_grad():
        out = m(f_p, f_l, torch.ones(2, 3, 5, dtype=torch.bool))
        a_l, a_p = m.align_l(f_l), m.align_p(f_p)
        w = torch.softmax(m.head_l(a_l) + m.head_p(a_p), dim=1)
    assert out.shape == (2, 8, 3, 5)
    lo, hi = torch.minimum(a_l, a_p), torch.maximum(a_l, a_p)
    assert ((out >= lo - 1e-6) & (out <= hi + 1e-6)).all()  # per-pixel weights, each in (0, 1), summing to 1
    torch.testing.assert_close(out, w[:, :1] * a_l + w[:, 1:] * a_p)


@pytest.mark.parametrize("c", [8, 4])
def test_no_global_fuser_uses_local_features_where_fusable(c):
    m = build_global_fuser("none", 8, c)
    f_p, f_l = torch.randn(1, 8, 3, 5), torch.randn(1, c, 3, 5)
    fus = torch.rand(1, 3, 5) < 0.5
    out = m(f_p, f_l, fus)
    f_l2 = f_l if c == 8 else m.align(f_l)
    assert torch.equal(out, torch.where(fus[:, None], f_l2, f_p))


def test_unknown_kinds_are_rejected():
    with pytest.raises(ValueError, match="local fuser"):
        build_local_fuser("swin", 16, (8, 8))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="global fuser"):
        build_global_fuser("sum", 16, 16)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------ half-pixel convention
def test_sampling_convention_is_half_pixel_consistent():
    hi, wi, s = 4, 5, 6  # level scale 1/6: each feature pixel covers a 6×6 block of the padded image
    ys, xs = torch.meshgrid(torch.arange(hi, dtype=torch.float32), torch.arange(wi, dtype=torch.float32), indexing="ij")
    feat = torch.stack((xs, ys))[None]  # [1, 2, H_I, W_I]: each pixel holds its own (x, y)
    input_hw = (hi * s, wi * s)
    u = torch.tensor([2.5, 8.5, 5.5, 0.0, 13.25, -0.5, 29.5, 20.0])  # 2.5 = centre of image pixels 0..5
    v = torch.tensor([2.5, 14.5, 8.5, 23.5, 0.0, 0.0, 23.0, 11.5])
    uv = torch.stack((u, v), -1).view(1, 1, -1, 2)  # [B, H_l, W_l, 2]
    got = sample_at_grid(feat, uv, input_hw)[0, :, 0]  # [2, N]
    want_x = ((u + 0.5) / s - 0.5).clamp(0, wi - 1)  # x_f = (u' + 0.5)·s_l - 0.5, border-clamped
    want_y = ((v + 0.5) / s - 0.5).clamp(0, hi - 1)
    torch.testing.assert_close(got, torch.stack((want_x, want_y)))
    assert got[:, 0].tolist() == [0.0, 0.0] and got[:, 1].tolist() == [1.0, 2.0]  # block centres hit pixel centres

    # the Local Fusers read the same coordinates: with an identity projection "none" returns them unchanged
    m = NoLocalFuser(2, (1, 1))
    with torch.no_grad():
        m.proj.weight.copy_(torch.eye(2)[:, :, None, None])
        m.proj.bias.zero_()
        out = m(feat, uv, torch.ones(1, 1, u.numel(), dtype=torch.bool), input_hw)
    torch.testing.assert_close(out[0, :, 0], torch.stack((want_x, want_y)))
