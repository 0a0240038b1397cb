"""The cluster visualisation of the paper's fig. 7: which image pixels the clustering Local Fuser (spec §4) assigns
to which projected LiDAR point.

`cluster_assignment` runs the model's image branch and the level's `ClusterLocalFuser.assign` on one frame (the
point branch is not needed: the image pyramid and the centres' (u', v') do not depend on it, spec §1-§4).
`plot_clusters` draws the image with every centre marked, the pixels of a few well-separated large clusters in
distinct colours and the other assigned pixels faintly tinted; the level's assignment map (one entry per image
feature pixel) is upsampled to the image by nearest neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.fileio import atomic_path

# Well-separated colours (ColorBrewer Set1 with cyan for its brown), for the highlighted clusters.
CLUSTER_COLORS = ("#E41A1C", "#377EB8", "#4DAF4A", "#984EA3", "#FF7F00", "#FFFF33", "#00CED1", "#F781BF")


@dataclass
class ClusterView:
    """One frame's clusters at one level."""

    level: int
    assignment: np.ndarray  # [H_I, W_I] int64: flat LiDAR-grid index h·W_l + w of the assigned centre, -1 if none
    pixel_assignment: np.ndarray  # [H, W] the same upsampled to the (visible) image, nearest neighbour
    centres_flat: np.ndarray  # [N] flat LiDAR-grid index of every centre (fusable point)
    centres_uv: np.ndarray  # [N, 2] its (u', v') in image pixels
    image: np.ndarray  # [H, W, 3] uint8 the visible image the model saw (resized by image_scale, cropped to
    # config.image_hw)
    highlighted: list[int]  # flat indices of the centres drawn in colour, largest cluster first
    resized_hw: tuple[int, int]  # the image's size after the image_scale resize, before the crop to image_hw


def cluster_assignment(model, scan: np.ndarray, image: np.ndarray, calib, level: int = 0) -> ClusterView:
    """Assignment of every image-feature pixel of `level` to a cluster centre, for one frame."""
    import torch

    from dvlo.model.inputs import batch_frames, range_image_inputs, resize_image
    from dvlo.model.local_fuser import ClusterLocalFuser

    cfg = model.config
    if cfg.modality != "fused" or cfg.local_fusion != "cluster":
        raise DvloInputError(None, f"the checkpoint has no clustering Local Fuser (modality {cfg.modality}, "
                                   f"local_fusion {cfg.local_fusion}); fig. 7 needs modality fused, local_fusion "
                                   "cluster")
    if not 0 <= level < len(model.local_fusers):
        raise DvloInputError(None, f"--level {level}: use 0..{len(model.local_fusers) - 1}")
    fuser = model.local_fusers[level]
    assert isinstance(fuser, ClusterLocalFuser)
    with torch.inference_mode():
        batch = batch_frames([scan], [image], calib, cfg)
        grid = range_image_inputs(batch, cfg)
        feats = model.image_branch(batch.image)  # 4 × [1, C_l, H_I, W_I]
        sh, sw = cfg.level_strides[level]
        uv, fusable = grid.uv[:, ::sh, ::sw], grid.fusable[:, ::sh, ::sw]  # [1, H_l, W_l, 2], [1, H_l, W_l]
        assign = fuser.assign(feats[level], uv, fusable, cfg.image_hw)[0].numpy()  # [H_I, W_I]
        h, w = fusable.nonzero(as_tuple=True)[1:]
        centres_flat = (h * fusable.shape[2] + w).numpy()  # [N]
        centres_uv = uv[0, h, w].numpy()  # [N, 2]
    vis_h, vis_w = (int(x) for x in batch.image_hw[0].tolist())
    Hp, Wp = cfg.image_hw
    hi, wi = assign.shape
    # Nearest upsampling: image pixel (y, x) lies in feature pixel floor(y·H_I/Hp), floor(x·W_I/Wp) (every level map
    # covers the padded image, local_fuser.py "coordinate convention").
    rows = np.minimum(np.arange(vis_h) * hi // Hp, hi - 1)
    cols = np.minimum(np.arange(vis_w) * wi // Wp, wi - 1)
    pixel = assign[rows[:, None], cols[None, :]]  # [H, W]
    # The same resize the network's input went through, so centres and pixels line up with what is drawn.
    seen = resize_image(torch.from_numpy(np.array(image)).permute(2, 0, 1).float(), cfg.image_scale)
    seen = seen.round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()  # [h, w, 3]
    return ClusterView(level, assign, pixel, centres_flat, centres_uv, seen[:vis_h, :vis_w],
                       pick_clusters(assign, centres_flat, centres_uv, min_sep=max(vis_w, vis_h) / 20),
                       (seen.shape[0], seen.shape[1]))


def pick_clusters(assign: np.ndarray, centres_flat: np.ndarray, centres_uv: np.ndarray, count: int = 8,
                  min_sep: float = 60.0) -> list[int]:
    """Up to `count` centres, each at least `min_sep` image pixels from those already picked.

    Shaped clusters come first (largest first): a centre alone in its region takes the whole rectangle, which
    shows the region fold, not the clustering. A cluster is "shaped" when it fills under 95 % of its bounding box.
    """
    ids, sizes = np.unique(assign[assign >= 0], return_counts=True)
    if len(ids) == 0:
        return []
    ys, xs = np.nonzero(assign >= 0)
    lab = np.searchsorted(ids, assign[ys, xs])  # [P] cluster of each assigned pixel, as an index into ids
    box = np.zeros((len(ids), 4), dtype=np.int64)
    box[:, 0], box[:, 1] = assign.shape  # start above every row / column, then take the minima
    np.minimum.at(box[:, 0], lab, ys)
    np.minimum.at(box[:, 1], lab, xs)
    np.maximum.at(box[:, 2], lab, ys)
    np.maximum.at(box[:, 3], lab, xs)
    fill = sizes / ((box[:, 2] - box[:, 0] + 1) * (box[:, 3] - box[:, 1] + 1))
    order = np.lexsort((-sizes, fill >= 0.95))  # shaped first, then by size
    uv_of = dict(zip(centres_flat.tolist(), centres_uv.tolist()))
    picked: list[int] = []
    for k in order:
        c = int(ids[k])
        if all(np.hypot(*np.subtract(uv_of[c], uv_of[p])) >= min_sep for p in picked):
            picked.append(c)
        if len(picked) == count:
            break
    return picked


def plot_clusters(out_png: str | Path, view: ClusterView, title: str = "", dpi: int = 110) -> None:
    """The image, faint tint on every assigned pixel, the highlighted clusters in colour, centres marked."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import to_rgb
    from matplotlib.figure import Figure

    img = view.image.astype(np.float32) / 255.0  # [H, W, 3]
    px = view.pixel_assignment  # [H, W]
    out = img.copy()
    assigned = px >= 0
    out[assigned] = 0.8 * out[assigned] + 0.2 * np.array([1.0, 1.0, 1.0])  # faint: assigned to another centre
    for c, color in zip(view.highlighted, CLUSTER_COLORS):
        sel = px == c
        out[sel] = 0.35 * img[sel] + 0.65 * np.array(to_rgb(color))
    h, w = px.shape
    fig = Figure(figsize=(14.0, 14.0 * h / w + 1.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.imshow(out, interpolation="nearest")
    uv = view.centres_uv
    ax.scatter(uv[:, 0], uv[:, 1], s=3, c="white", edgecolors="none", alpha=0.7, label="cluster centres (points)")
    uv_of = dict(zip(view.centres_flat.tolist(), uv.tolist()))
    for k, (c, color) in enumerate(zip(view.highlighted, CLUSTER_COLORS)):
        ax.scatter([uv_of[c][0]], [uv_of[c][1]], s=140, marker="*", c=color, edgecolors="black", linewidths=1.0,
                   label="highlighted centres and their pixels" if k == 0 else None, zorder=5)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, fontsize="small", frameon=False)
    n_assigned = int(assigned.sum())
    ax.set_title(title or f"Level {view.level}: {len(uv)} centres, {n_assigned} of {px.size} pixels assigned "
                          f"({len(view.highlighted)} clusters coloured)")
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


__all__ = ["CLUSTER_COLORS", "ClusterView", "cluster_assignment", "pick_clusters", "plot_clusters"]
