"""The window neighbour search (spec §2, §6) against brute-force Python loops on small random grids."""

from __future__ import annotations

import math

import pytest
import torch

from dvlo.model.neighbors import (
    effective_window,
    gather_points,
    select_knn,
    select_random_k,
    upsample_candidates,
    window_candidates,
    window_table,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def random_grid(B: int, H: int, W: int, seed: int, fill: float = 0.7):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(B, 3, H, W, generator=g) * 2.0
    valid = torch.rand(B, H, W, generator=g) < fill
    xyz = xyz * valid[:, None]
    return xyz, valid


def brute_window(src_hw, out_hw, window, stride, upsample):
    """slot list per output pixel: [(row, col) or None], rows zero-padded, columns wrapping."""
    hs, ws = src_hw
    kh, kw = effective_window(window, ws)
    out = {}
    for h in range(out_hw[0]):
        for w in range(out_hw[1]):
            ch, cw = (h // stride[0], w // stride[1]) if upsample else (h * stride[0], w * stride[1])
            slots = []
            for dh in range(-(kh // 2), kh // 2 + 1):
                for dw in range(-(kw // 2), kw // 2 + 1):
                    r, c = ch + dh, (cw + dw) % ws
                    slots.append((r, c) if 0 <= r < hs else None)
            out[(h, w)] = slots
    return out


CASES = [
    # src_hw, out_hw, window, stride, upsample
    ((7, 13), (4, 7), (3, 5), (2, 2), False),  # set conv at stride, odd width
    ((8, 12), (2, 3), (5, 7), (4, 4), False),
    ((5, 11), (5, 11), (3, 9), (1, 1), False),  # cost-volume window (same grid)
    ((3, 6), (6, 12), (3, 5), (2, 2), True),  # set upconv: centre (h // 2, w // 2)
    ((4, 6), (4, 6), (3, 15), (1, 1), False),  # window wider than the grid: width clamped to 5
]


@pytest.mark.parametrize("src_hw,out_hw,window,stride,upsample", CASES)
def test_window_table_matches_brute_force(src_hw, out_hw, window, stride, upsample):
    table = window_table(src_hw, out_hw, window, stride, upsample).index
    ref = brute_window(src_hw, out_hw, window, stride, upsample)
    ws = src_hw[1]
    for (h, w), slots in ref.items():
        got = table[:, h * out_hw[1] + w].tolist()
        want = [-1 if s is None else s[0] * ws + s[1] for s in slots]
        assert got == want, (h, w)
    # no repeated pixel in any window (the clamp), and rows never wrap
    for l in range(table.shape[1]):
        col = [i for i in table[:, l].tolist() if i >= 0]
        assert len(col) == len(set(col))


def test_columns_wrap_rows_do_not():
    table = window_table((4, 10), (4, 10), (3, 3), (1, 1)).index
    # pixel (0, 0): the left neighbour is column 9 of the same row; the row above is padding
    slots = table[:, 0].tolist()
    assert slots[:3] == [-1, -1, -1]
    assert slots[3:6] == [9, 0, 1]
    assert slots[6:] == [19, 10, 11]
    # last row: the row below is padding, not row 0
    assert table[:, 3 * 10 + 5].tolist()[6:] == [-1, -1, -1]


def test_unfold_equivalence():
    """The table reproduces F.unfold on a W-circularly / H-zero padded grid (the spec's pure-PyTorch route)."""
    xyz, _ = random_grid(2, 9, 20, seed=3)
    kh, kw, sh, sw = 5, 7, 2, 4
    padded = torch.nn.functional.pad(xyz, (kw // 2, kw // 2, 0, 0), mode="circular")
    padded = torch.nn.functional.pad(padded, (0, 0, kh // 2, kh // 2))
    unf = torch.nn.functional.unfold(padded, (kh, kw), stride=(sh, sw))  # [B, 3·S, L]
    Ho, Wo = -(-9 // sh), -(-20 // sw)
    table = window_table((9, 20), (Ho, Wo), (kh, kw), (sh, sw)).index
    got = gather_points(xyz.reshape(2, 3, -1), table[None].expand(2, -1, -1))  # [B, 3, S, L]
    got = got * (table >= 0)[None, None]
    assert torch.equal(got.reshape(2, -1, Ho * Wo), unf)


def _candidates(B, H, W, window, stride, radius, seed):
    xyz, valid = random_grid(B, H, W, seed)
    ctr = xyz[:, :, :: stride[0], :: stride[1]]
    Ho, Wo = ctr.shape[-2:]
    table = window_table((H, W), (Ho, Wo), window, stride)
    win = window_candidates(xyz.reshape(B, 3, -1), valid.reshape(B, -1), ctr.reshape(B, 3, -1), table, radius)
    return xyz, valid, ctr, table.index, win


def brute_eligible(xyz, valid, ctr, table, radius):
    """For each (b, l): the set of flat source pixels that are valid and within the radius."""
    B = xyz.shape[0]
    src = xyz.reshape(B, 3, -1)
    v = valid.reshape(B, -1)
    c = ctr.reshape(B, 3, -1)
    out = {}
    for b in range(B):
        for l in range(table.shape[1]):
            s = set()
            for i in table[:, l].tolist():
                if i < 0 or not v[b, i]:
                    continue
                d = math.dist(src[b, :, i].tolist(), c[b, :, l].tolist())
                if radius is None or d * d <= radius * radius:
                    s.add(i)
            out[(b, l)] = s
    return out


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("k", [3, 40])
def test_random_k_validity_radius_subset(training, k):
    radius = 2.5
    xyz, valid, ctr, table, win = _candidates(2, 8, 14, (3, 7), (2, 2), radius, seed=11)
    ref = brute_eligible(xyz, valid, ctr, table, radius)
    idx, ok = select_random_k(win, k, training=training, seed=0)
    assert idx.shape[1] == min(k, table.shape[0])
    for (b, l), eligible in ref.items():
        chosen = [i for i, o in zip(idx[b, :, l].tolist(), ok[b, :, l].tolist()) if o]
        assert len(chosen) == len(set(chosen))
        assert set(chosen) <= eligible  # subset property: only valid, in-radius pixels
        if k >= len(eligible):  # K ≥ count: exactly the eligible set
            assert set(chosen) == eligible
        else:
            assert len(chosen) == k


def test_random_k_eval_is_deterministic_and_train_is_random():
    _, _, _, _, win = _candidates(1, 8, 14, (5, 9), (1, 1), None, seed=5)
    a, _ = select_random_k(win, 4, training=False, seed=0)
    b, _ = select_random_k(win, 4, training=False, seed=0)
    assert torch.equal(a, b)
    torch.manual_seed(0)
    c, _ = select_random_k(win, 4, training=True)
    d, _ = select_random_k(win, 4, training=True)
    assert not torch.equal(c, d)


@pytest.mark.parametrize("k", [3, 40])
def test_random_k_eval_takes_the_first_eligible_slots_of_one_fixed_order(k):
    """Eval mode: every centre takes, in order, the first K eligible slots of the same seeded slot order."""
    from dvlo.model.neighbors import _slot_order

    xyz, valid, ctr, table, win = _candidates(2, 8, 14, (3, 7), (2, 2), 2.5, seed=3)
    idx, ok = select_random_k(win, k, training=False, seed=7)
    order = _slot_order(table.shape[0], 7, "cpu").tolist()
    assert sorted(order) == list(range(table.shape[0]))
    for b in range(2):
        for l in range(table.shape[1]):
            want = [table[s, l].item() for s in order if win.ok[b, s, l]][:k]
            got = [i for i, o in zip(idx[b, :, l].tolist(), ok[b, :, l].tolist()) if o]
            assert got == want, (b, l)


def test_knn_exact_in_window():
    """Cost-volume kNN: the K nearest valid f2 points of the window, in order; columns wrap."""
    B, H, W, K = 2, 6, 12, 5
    g = torch.Generator().manual_seed(2)
    p1 = torch.randn(B, 3, H, W, generator=g)
    p2 = torch.randn(B, 3, H, W, generator=g)
    v2 = torch.rand(B, H, W, generator=g) < 0.6
    table = window_table((H, W), (H, W), (3, 7))
    win = window_candidates(p2.reshape(B, 3, -1), v2.reshape(B, -1), p1.reshape(B, 3, -1), table)
    table = table.index
    idx, ok = select_knn(win, K)
    src, ctr, vv = p2.reshape(B, 3, -1), p1.reshape(B, 3, -1), v2.reshape(B, -1)
    for b in range(B):
        for l in range(H * W):
            cands = [i for i in table[:, l].tolist() if i >= 0 and vv[b, i]]
            dist = sorted(((src[b, :, i] - ctr[b, :, l]).square().sum().item(), i) for i in cands)
            want = [i for _, i in dist[:K]]
            got = [i for i, o in zip(idx[b, :, l].tolist(), ok[b, :, l].tolist()) if o]
            assert got == want, (b, l)


def test_invalid_everywhere_gives_no_selection():
    xyz = torch.zeros(1, 3, 4, 8)
    valid = torch.zeros(1, 4, 8, dtype=torch.bool)
    table = window_table((4, 8), (4, 8), (3, 5))
    win = window_candidates(xyz.reshape(1, 3, -1), valid.reshape(1, -1), xyz.reshape(1, 3, -1), table, 1.0)
    for sel in (select_random_k(win, 4, training=True), select_random_k(win, 4, training=False), select_knn(win, 4)):
        assert not sel[1].any()


@pytest.mark.parametrize("compact", [True, False])
def test_upsample_search_of_listed_centres_matches_brute_force(compact):
    """The set upconv's search (centre (h // s_h, w // s_w) in the coarse grid) for a list of fine pixels: each
    listed pixel's eligible slots are the valid coarse pixels of its window within the radius, its picks are
    among them, and the indices address the batch items side by side."""
    from dvlo.model.compaction import Centres

    B, (Hc, Wc), (Hf, Wf), radius = 2, (4, 7), (8, 14), 3.0
    coarse, coarse_valid = random_grid(B, Hc, Wc, seed=21)
    fine, fine_valid = random_grid(B, Hf, Wf, seed=22)
    table = window_table((Hc, Wc), (Hf, Wf), (3, 5), (2, 2), upsample=True)
    centres = Centres(fine_valid.reshape(B, -1), compact)
    win = upsample_candidates(coarse.reshape(B, 3, -1), coarse_valid.reshape(B, -1), fine.reshape(B, 3, -1), table,
                              radius, centres)
    rows = centres.rows.tolist() if compact else list(range(B * Hf * Wf))
    assert win.ok.shape == (1, table.index.shape[0], len(rows))
    ref = brute_eligible(coarse, coarse_valid, fine, table.index, radius)  # {(b, l): flat coarse pixels}
    idx, ok = select_random_k(win, 3, training=False, seed=0)  # [1, K, M]
    N = Hc * Wc
    for m, row in enumerate(rows):
        b, l = divmod(row, Hf * Wf)
        eligible = {b * N + i for i in ref[(b, l)]}
        assert {i for i, o in zip(win.index[0, :, m].tolist(), win.ok[0, :, m].tolist()) if o} == eligible
        chosen = [i for i, o in zip(idx[0, :, m].tolist(), ok[0, :, m].tolist()) if o]
        assert set(chosen) <= eligible and len(chosen) == min(3, len(eligible))
