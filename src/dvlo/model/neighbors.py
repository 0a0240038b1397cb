"""Projection-aware neighbour search on cylindrical grids (spec architecture.md §2, §6).

Every neighbourhood in DVLO is a kh×kw window of a range-image grid, never a global kNN:
- columns wrap around (the grid is a 360° cylinder), rows do not (zero padding: slots above/below are empty);
- a slot counts only if its source pixel is valid (and, for set convs, within the radius of the centre).

The spec's pure-PyTorch route pads W circularly, H with zeros and calls `F.unfold`. We build the same window as a
static index table instead: `table[s, l]` is the flat source pixel of window slot s of output pixel l (−1 for a
padded row). The slot order is unfold's (row-major over the kh×kw window), and the centre of output pixel (h, w) is
source pixel (h·s_h, w·s_w), exactly unfold's centring. The table form has two advantages: one table serves both
downsampling (set conv) and upsampling (set upconv, centre (h // s_h, w // s_w)), and after selecting K slots we
gather only the K chosen features instead of unfolding all kh·kw of them (the l0 refinement window has 451 slots).

A window wider than the grid would list a column twice; the effective width is clamped to the largest odd number
≤ W so that every slot is a distinct pixel (this only happens on tiny test grids).

Selection:
- random-K: rank the eligible slots by a random key and `topk` (spec §2). In training the keys are fresh each call;
  in eval they are a fixed random order of window slots (seeded), i.e. "the first K valid ones in a random order of
  window slots", so inference is deterministic and reproducible from a checkpoint.
- exact kNN (cost volume): `topk` of the smallest d², ineligible slots ranked last.

Distances: for a downsampling or same-grid window (set conv, cost volume) the slots of all centres are a strided
view of the padded source grid (`Tensor.as_strided`, no copy), so d² is a few elementwise passes that read the grid
in order, one window row at a time; empty pixels and padded rows get coordinates `_FAR` (1e8 m) away, which puts
every ineligible slot far without a separate mask pass. On the paper's l0 refinement window (451 slots × 3600
centres) search plus top-K took 28 ms of CPU instead of 43 ms with the slots gathered through the index table (one
thread, busy machine), before the row-at-a-time d². An upsampling window (centre h // s_h) is not a strided view
and keeps the gather.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from dvlo.model.compaction import Centres, flat_source


def effective_window(window: tuple[int, int], src_w: int) -> tuple[int, int]:
    """Clamp the window width so wrapped columns never repeat a pixel (largest odd width ≤ src_w)."""
    kh, kw = window
    max_w = src_w if src_w % 2 == 1 else src_w - 1
    return kh, max(1, min(kw, max_w))


class WindowTable(NamedTuple):
    """A window as flat source indices, with the clamped form the strided search returns, computed once and
    cached, and its geometry (for the strided-view search)."""

    index: Tensor  # [S, L] long flat source pixel, −1 on padded rows
    flat: Tensor  # [1, 1, S·L] the same, clamped to 0 (ready for gather; padded slots are never eligible)
    src_hw: tuple[int, int]
    out_hw: tuple[int, int]
    window: tuple[int, int]  # effective (kh, kw), see `effective_window`
    stride: tuple[int, int]
    upsample: bool


# The architecture's constant tables (window tables, slot orders), by their arguments and device. A plain dict, not
# an lru_cache: torch.compile reads the tensors of a filled dict as constants, where it would trace through an
# lru_cache's builder on every call (and break its graph at the seeded generator); `DVLO.build_tables` fills it
# eagerly before a compile.
_TABLES: dict[tuple, object] = {}


def _cached(key: tuple, build: Callable[[], object]):
    table = _TABLES.get(key)
    if table is None:
        # Built outside inference mode even when first asked for inside it (the streaming API): a cached inference
        # tensor could not be saved for backward when the same shapes are later used in training.
        with torch.inference_mode(False):
            table = _TABLES[key] = build()
    return table


def _build_table(src_hw, out_hw, window, stride, upsample, device) -> WindowTable:
    hs, ws = src_hw
    ho, wo = out_hw
    kh, kw = effective_window(window, ws)
    sh, sw = stride
    rows_o = torch.arange(ho, device=device)
    cols_o = torch.arange(wo, device=device)
    # Centre pixel in the source grid: strided indexing for a set conv, integer division for an upconv (§6.4).
    ch = rows_o // sh if upsample else rows_o * sh  # [Ho]
    cw = cols_o // sw if upsample else cols_o * sw  # [Wo]
    dh = torch.arange(kh, device=device) - kh // 2  # [kh]
    dw = torch.arange(kw, device=device) - kw // 2  # [kw]
    rows = ch[None, None, :, None] + dh[:, None, None, None]  # [kh, 1, Ho, 1]
    cols = (cw[None, None, None, :] + dw[None, :, None, None]) % ws  # [1, kw, 1, Wo]: columns wrap
    flat = rows * ws + cols  # [kh, kw, Ho, Wo]
    inside = (rows >= 0) & (rows < hs)  # rows are zero-padded, never wrapped
    flat = torch.where(inside, flat, torch.full_like(flat, -1)).reshape(kh * kw, ho * wo).contiguous()  # [S, L]
    return WindowTable(flat, flat.clamp_min(0).reshape(1, 1, -1), (hs, ws), (ho, wo), (kh, kw), (sh, sw), upsample)


def window_table(
    src_hw: tuple[int, int],
    out_hw: tuple[int, int],
    window: tuple[int, int],
    stride: tuple[int, int] = (1, 1),
    upsample: bool = False,
    device: torch.device | str = "cpu",
) -> WindowTable:
    """Flat source-pixel index of every window slot of every output pixel: `.index` `[S, L]`, −1 for padded rows.

    S = kh·kw (width clamped, see `effective_window`), L = H_out·W_out. Cached per shape and device: the table is
    a constant of the architecture, so the streaming path never rebuilds it.
    """
    args = (tuple(src_hw), tuple(out_hw), tuple(window), tuple(stride), bool(upsample), str(torch.device(device)))
    return _cached(("window", *args), lambda: _build_table(*args))


def _slot_order(slots: int, seed: int, device: str) -> Tensor:
    """The eval-mode order of window slots: descending seeded random keys, one order for every centre."""
    def build() -> Tensor:
        g = torch.Generator().manual_seed(seed * 1_000_003 + slots)
        return torch.rand(slots, generator=g).argsort(descending=True).to(device)  # [S]

    return _cached(("slots", slots, seed, device), build)


@dataclass
class Window:
    """The candidate neighbours of L centres: source index `[B, S, L]`, squared distance and eligibility."""

    index: Tensor  # [1 or B, S, L] long flat source pixel (clamped: padded rows read pixel 0 and are not ok)
    d2: Tensor  # [B, S, L] squared distance to the centre; every ineligible slot ranks after every eligible one
    limit: float  # a slot is eligible (inside the grid, source valid, within the radius) iff its d² ≤ limit
    _ok: Tensor | None = None

    @property
    def ok(self) -> Tensor:
        """`[B, S, L]` bool eligibility, computed on first use (the exact kNN needs it only at its K picks)."""
        if self._ok is None:
            self._ok = self.d2 <= self.limit
        return self._ok


def gather_points(x: Tensor, index: Tensor) -> Tensor:
    """Gather grid values at flat pixel indices: `[B, C, HW]` with `[B, S, L]` -> `[B, C, S, L]` (−1 reads pixel 0)."""
    B, C, _ = x.shape
    S, L = index.shape[-2:]
    flat = index.clamp_min(0).reshape(index.shape[0], 1, S * L).expand(B, C, S * L)  # [B, C, S·L]
    return x.gather(2, flat).view(B, C, S, L)


# Coordinate (m) of empty pixels and padded rows in the strided search: their d² (≥ 1e16 for any real point) can
# never be within a radius or beat an eligible slot, yet stays far below float32's overflow.
_FAR = 1e8
_ELIGIBLE_D2 = 1e15  # d² below this is a real neighbour (points within ~3·10⁷ m of each other)


def window_view(grid: Tensor, table: WindowTable, fill: float) -> Tensor:
    """The window slots of every centre as a strided view: `[B, C, Hs, Ws]` -> `[B, C, kh, kw, Ho, Wo]`.

    Columns wrap and rows are padded with `fill`, as in `window_table`; slot (i, j) of output pixel (h, w) reads
    padded pixel (h·s_h + i, w·s_w + j). Only the (small) padded grid is allocated, never the windows.
    """
    kh, kw = table.window
    sh, sw = table.stride
    ho, wo = table.out_hw
    ph, pw = kh // 2, kw // 2
    x = torch.cat((grid[..., grid.shape[-1] - pw:], grid, grid[..., :pw]), -1) if pw else grid  # columns wrap
    pad = x.new_full((*x.shape[:-2], ph, x.shape[-1]), fill)
    x = torch.cat((pad, x, pad), -2).contiguous()  # [B, C, Hs + 2ph, Ws + 2pw]
    b, c, row, col = x.stride()
    return x.as_strided((x.shape[0], x.shape[1], kh, kw, ho, wo), (b, c, row, col, sh * row, sw * col))


def window_candidates(
    src_xyz: Tensor,
    src_valid: Tensor,
    ctr_xyz: Tensor,
    table: WindowTable,
    radius: float | None = None,
) -> Window:
    """Eligible window slots for each centre of a downsampling or same-grid window (set conv, cost volume).

    `src_xyz` `[B, 3, HW_src]`, `src_valid` `[B, HW_src]`, `ctr_xyz` `[B, 3, L]`, `table` from `window_table`.
    A slot is eligible when it is inside the grid, its source pixel is valid and (if `radius` is given) it lies
    within `radius` of the centre. Ineligible slots always rank after eligible ones by d².
    """
    if table.upsample:
        raise ValueError("an upsampling window is searched by upsample_candidates")
    B = src_xyz.shape[0]
    S, L = table.index.shape
    # Selection is discrete, so d² needs no gradient (and the in-place ops below need no autograd history).
    src_xyz, ctr_xyz = src_xyz.detach(), ctr_xyz.detach()
    grid = torch.where(src_valid[:, None], src_xyz, _FAR).view(B, 3, *table.src_hw)  # empty pixels far away
    slots = window_view(grid, table, _FAR)  # [B, 3, kh, kw, Ho, Wo]
    ctr = ctr_xyz.view(B, 3, 1, 1, *table.out_hw)
    # Written into a contiguous [B, kh, kw, Ho, Wo] == [B, S, L] buffer (an elementwise op on the overlapping
    # view would otherwise pick its output layout from the view's strides), one window row at a time through a
    # row-sized buffer that stays in cache: 2.5 instead of 8.1 ms for the l0 refinement window (one thread).
    d2 = src_xyz.new_empty(B, *slots.shape[2:])  # [B, kh, kw, Ho, Wo]
    diff = src_xyz.new_empty(B, *slots.shape[3:])  # [B, kw, Ho, Wo]
    sx, sy, sz = slots.unbind(1)  # [B, kh, kw, Ho, Wo] each (views taken once: each is a dispatched op)
    cx, cy, cz = ctr[:, :, 0].unbind(1)  # [B, 1, Ho, Wo] each
    for i, row in enumerate(d2.unbind(1)):
        torch.sub(sx[:, i], cx, out=row).square_()
        torch.sub(sy[:, i], cy, out=diff)
        row.addcmul_(diff, diff)
        torch.sub(sz[:, i], cz, out=diff)
        row.addcmul_(diff, diff)
    limit = radius * radius if radius is not None else _ELIGIBLE_D2
    return Window(table.flat.view(1, S, L), d2.view(B, S, L), limit)


def upsample_candidates(
    src_xyz: Tensor,
    src_valid: Tensor,
    ctr_xyz: Tensor,
    table: WindowTable,
    radius: float,
    centres: Centres,
) -> Window:
    """Eligible slots of an upsampling window (set upconv), for the listed centres only.

    `src_xyz` `[B, 3, HW_src]` (the coarse grid), `src_valid` `[B, HW_src]`, `ctr_xyz` `[B, 3, L]` (the fine
    grid), `centres` the fine pixels to search for (`Centres`: in eval the valid ones). Returns a Window of
    `[1, S, M]` whose source indices address the batch items side by side (`flat_source`). The centre of fine pixel
    (h, w) is coarse pixel (h // s_h, w // s_w), so the slots are not a strided view and are gathered.
    """
    B, _, N = src_xyz.shape
    L = table.index.shape[1]
    rows = centres.rows if centres.rows is not None else torch.arange(B * L, device=src_xyz.device)  # [M]
    index = table.index[:, rows % L]  # [S, M] flat coarse pixel of each listed centre's slots, −1 on padded rows
    flat = index.clamp_min(0) + N * (rows // L)  # [S, M] into the B·N coarse points side by side
    S, M = flat.shape
    # gather with an expanded index: several times faster on CPU than index_select along the last dim (profiled).
    nbr = flat_source(src_xyz.detach()).gather(2, flat.view(1, 1, S * M).expand(1, 3, S * M)).view(1, 3, S, M)
    d2 = nbr.sub_(centres.take(ctr_xyz.detach())[:, :, None]).square_().sum(1)  # [1, S, M]
    ok = (src_valid.reshape(-1)[flat] & (index >= 0))[None] & (d2 <= radius * radius)  # [1, S, M]
    return Window(flat[None], d2.masked_fill_(~ok, torch.inf), radius * radius, ok)


def select_random_k(win: Window, k: int, training: bool, seed: int = 0) -> tuple[Tensor, Tensor]:
    """K random eligible slots per centre (spec §2): (source index `[B, K, L]`, selected-and-eligible `[B, K, L]`).

    Eligible slots are ranked by a random key (fresh in training, a fixed seeded order of window slots in eval);
    ineligible slots get key −1, so they are picked only when fewer than K slots are eligible, and then come back
    with `ok = False` so the caller masks them out of the max-pool / softmax.
    """
    B, S, L = win.ok.shape
    k = min(k, S)
    if not training:
        return _first_k_in_order(win, k, _slot_order(S, seed, str(win.ok.device)))
    key = torch.rand(B, S, L, device=win.ok.device)  # [B, S, L]
    score = torch.where(win.ok, key, torch.full_like(key, -1.0))  # [B, S, L]
    slot = score.topk(k, dim=1).indices  # [B, K, L]
    return _source_index(win, slot), win.ok.gather(1, slot)


def _first_k_in_order(win: Window, k: int, order: Tensor) -> tuple[Tensor, Tensor]:
    """The first K eligible slots in a fixed slot order, the same for every centre: what a top-K over fixed keys
    picks, without the top-K, which is slow along the slot axis (one thread: 7 ms for 105 slots × 3600 centres).
    The l0 set upconv's whole neighbour search went from 11-14 ms to 7-10 ms with it.

    With `rank` the running count of eligible slots in that order, the j-th pick is the first slot where rank
    reaches j: a binary search in each centre's row. A centre with fewer than K eligible slots gets `ok = False`
    for the rest.
    """
    B, S, L = win.ok.shape
    # rows picked along S, then one transposing copy: 4× faster than indexing the transposed view's last axis
    ok_in_order = win.ok.index_select(1, order).transpose(1, 2).contiguous()  # [B, L, S]
    count = torch.int16 if S < 2**15 else torch.int32  # int16: the cumsum 0.9 -> 0.36 ms at l0 (135 slots)
    rank = ok_in_order.cumsum(-1, dtype=count)  # [B, L, S], non-decreasing along S
    want = torch.arange(1, k + 1, dtype=count, device=rank.device).expand(B, L, k).contiguous()  # [B, L, K]
    pos = torch.searchsorted(rank, want)  # [B, L, K]: S where the j-th eligible slot does not exist
    slot = order[pos.clamp_max(S - 1)]  # [B, L, K]
    # Gathered along the last axis of the transposed [B, L, S] view with this [B, L, K] index, then copied to
    # [B, K, L]: gathering along S with a transposed index was 2× slower, and handing on transposed views made the
    # set conv's later ops 6 % slower than these copies do. A pick that exists is eligible (rank rises only at
    # eligible slots), so ok needs no gather. The l0 set conv: 0.88 of its time (in-process, alternated).
    index = win.index.expand(B, -1, -1).transpose(1, 2).gather(2, slot)  # [B, L, K]
    return index.transpose(1, 2).contiguous(), (pos < S).transpose(1, 2).contiguous()


def select_knn(win: Window, k: int) -> tuple[Tensor, Tensor]:
    """The K nearest eligible slots per centre (exact within the window, spec §6): same outputs as `select_random_k`."""
    S = win.d2.shape[1]
    k = min(k, S)
    d2, slot = win.d2.topk(k, dim=1, largest=False)  # [B, K, L]; ineligible slots rank last (window_candidates)
    return _source_index(win, slot), d2 <= win.limit


def _source_index(win: Window, slot: Tensor) -> Tensor:
    """The flat source pixel `[B, K, L]` of each picked slot `[B, K, L]`."""
    return win.index.expand(slot.shape[0], -1, -1).gather(1, slot)


def strided_centres(xyz: Tensor, valid: Tensor, stride: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Output grid of a strided set conv: pixel (h, w) is input pixel (h·s_h, w·s_w) (spec §2)."""
    sh, sw = stride
    return xyz[:, :, ::sh, ::sw], valid[:, ::sh, ::sw]  # [B, 3, Ho, Wo], [B, Ho, Wo]


__all__ = [
    "Window",
    "WindowTable",
    "effective_window",
    "gather_points",
    "select_knn",
    "select_random_k",
    "strided_centres",
    "upsample_candidates",
    "window_candidates",
    "window_table",
    "window_view",
]
