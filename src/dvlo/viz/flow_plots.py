"""The scene-flow figure (`dvlo flow plot`): paper fig. 8 style 3D panel and the 2D flow beside its ground truth.

Top row: bird's-eye (x right, z forward) and camera views of the source points (pc1, grey), the target points (pc2,
blue) and the source moved by the predicted flow, coloured by its EPE3D (green: < 5 cm, red: >= the colour-bar
end). Bottom row: predicted optical flow, ground-truth optical flow (same colour wheel and scale; invalid pixels
black) and the per-pixel EPE2D.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.fileio import atomic_path
from dvlo.flow.sample import FlowPrediction, FlowSample


def flow_to_color(flow: np.ndarray, max_norm: float, valid: np.ndarray | None = None) -> np.ndarray:
    """[H, W, 2] -> [H, W, 3] float RGB: direction as hue, magnitude / max_norm as saturation (white = still)."""
    from matplotlib.colors import hsv_to_rgb

    u, v = flow[..., 0], flow[..., 1]
    hue = (np.arctan2(-v, -u) / np.pi + 1.0) / 2.0  # [0, 1)
    sat = np.clip(np.hypot(u, v) / max(max_norm, 1e-6), 0, 1)
    rgb = hsv_to_rgb(np.stack((hue, sat, np.ones_like(hue)), -1))
    if valid is not None:
        rgb[~valid] = 0.0
    return rgb


def plot_flow_pair(sample: FlowSample, pred: FlowPrediction, out: str | Path, title: str = "",
                   max_points: int = 4000, err_max: float = 0.3) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap

    from dvlo.flow.metrics import sample_metrics

    out = Path(out)
    rng = np.random.default_rng(0)
    n = len(sample.pc1)
    keep = rng.choice(n, size=min(n, max_points), replace=False)
    pc1, pc2 = sample.pc1[keep], sample.pc2[rng.choice(len(sample.pc2), size=min(len(sample.pc2), max_points),
                                                        replace=False)]
    moved = pc1 + pred.flow3d[keep]
    err3 = np.linalg.norm(pred.flow3d[keep] - sample.flow3d[keep], axis=1)
    cmap = LinearSegmentedColormap.from_list("err", [(0.0, "#1a9850"), (0.05 / err_max, "#fee08b"), (1.0, "#d73027")])
    m = sample_metrics(sample, pred)

    fig = plt.figure(figsize=(16, 9.5), dpi=110)
    gs = fig.add_gridspec(2, 3, height_ratios=[1.25, 1])
    views = [("bird's-eye view", 0, 2, "x (m, right)", "z (m, forward)"),
             ("camera view", 0, 1, "x (m, right)", "y (m, down)")]
    for col, (name, a, b, xl, yl) in enumerate(views):
        ax = fig.add_subplot(gs[0, col if col == 0 else 1])
        ax.scatter(pc1[:, a], pc1[:, b], s=1.5, c="0.6", label="source pc1", rasterized=True)
        ax.scatter(pc2[:, a], pc2[:, b], s=1.5, c="#4575b4", alpha=0.5, label="target pc2", rasterized=True)
        sc = ax.scatter(moved[:, a], moved[:, b], s=2.5, c=err3, cmap=cmap, vmin=0, vmax=err_max,
                        label="pc1 + predicted flow", rasterized=True)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(name)
        if b == 1:  # camera view: image orientation, y down
            ax.invert_yaxis()
        else:
            ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="upper right", fontsize=8, markerscale=4)
    cax = fig.add_subplot(gs[0, 2])
    cax.axis("off")
    fig.colorbar(sc, ax=cax, fraction=0.12, location="left", label="EPE3D of the moved source point (m)")
    fmt = lambda v, f: "n/a" if v is None else f.format(v)  # noqa: E731
    cax.text(0.25, 0.05, f"pair {sample.name}\nEPE3D {fmt(m['epe3d'], '{:.3f}')} m, ACC.05 "
             f"{fmt(m['acc05'], '{:.1%}')}\nEPE2D {fmt(m['epe2d'], '{:.2f}')} px, ACC1px "
             f"{fmt(m['acc1px'], '{:.1%}')}", transform=cax.transAxes, fontsize=10, va="bottom")

    valid = sample.flow2d_valid
    gt_norm = np.linalg.norm(sample.flow2d, axis=-1)
    scale = float(np.percentile(gt_norm[valid], 99)) if valid.any() else 1.0
    err2 = np.linalg.norm(pred.flow2d - sample.flow2d, axis=-1)
    panels = [("predicted optical flow", flow_to_color(pred.flow2d, scale)),
              ("ground-truth optical flow (black: invalid)", flow_to_color(sample.flow2d, scale, valid))]
    for col, (name, img) in enumerate(panels):
        ax = fig.add_subplot(gs[1, col])
        ax.imshow(img)
        ax.set_title(f"{name}; saturation at {scale:.1f} px")
        ax.axis("off")
    ax = fig.add_subplot(gs[1, 2])
    im = ax.imshow(np.where(valid, err2, np.nan), cmap="magma", vmin=0, vmax=max(3.0, scale / 4))
    ax.set_title("EPE2D (px), valid pixels")
    ax.axis("off")
    fig.colorbar(im, ax=ax, fraction=0.03)
    fig.suptitle(title or "scene flow", fontsize=13)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return out
