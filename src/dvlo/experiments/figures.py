"""Benchmark figures beyond the devkit plot: the 3D trajectory (paper fig. 5-6) and the errors against path length
pooled over sequences, one curve per variant. matplotlib object API on the Agg canvas (no pyplot state)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.fileio import atomic_path
from dvlo.metrics import kitti
from dvlo.viz.trajectory_plots import EST_COLORS, GT_COLOR, set_length_axis


def _save(fig, out_png: Path, dpi: int) -> None:
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def plot_trajectories_3d(out_png: str | Path, gt: np.ndarray, estimates: dict[str, np.ndarray], title: str = "",
                         dpi: int = 110) -> None:
    """Camera-0 positions (x right, z forward, y down as KITTI; drawn with -y up) of GT and every estimate."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    curves = [("Ground Truth", np.asarray(gt), GT_COLOR, 1.8)]
    curves += [(k, np.asarray(e), EST_COLORS[i % len(EST_COLORS)], 1.2) for i, (k, e) in enumerate(estimates.items())]
    for label, poses, color, lw in curves:
        p = poses[:, :3, 3]  # [n, 3]
        ax.plot(p[:, 0], p[:, 2], -p[:, 1], color=color, lw=lw, label=label)
    ax.scatter([gt[0, 0, 3]], [gt[0, 2, 3]], [-gt[0, 1, 3]], color="k", marker="s", s=40, label="Sequence Start")
    allp = np.concatenate([c[1][:, :3, 3] for c in curves])
    span = max(float(np.ptp(allp, axis=0).max()), 1.0)
    mid = (allp.max(0) + allp.min(0)) / 2
    # Equal scale on all axes: height drift must look as large as it is, not stretched to fill the box.
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[2] - span / 2, mid[2] + span / 2)
    ax.set_zlim(-mid[1] - span / 2, -mid[1] + span / 2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_zlabel("height -y [m]")
    ax.legend(loc="upper left", fontsize="small")
    ax.set_title(title)
    _save(fig, Path(out_png), dpi)


def plot_errors_by_length(out_png: str | Path, errors: dict[str, np.ndarray], title: str = "",
                          dpi: int = 110) -> None:
    """{variant: pooled segment errors [S, 4] (devkit rows)} -> t_rel and r_rel against segment length."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_t, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    drawn = False
    longest = 0.0
    for i, (label, err) in enumerate(errors.items()):
        by_len = kitti.errors_by_length(err) if len(err) else {}
        if not by_len:
            continue
        drawn = True
        L = np.array([float(k) for k in by_len])
        longest = max(longest, float(L.max()))
        color = EST_COLORS[i % len(EST_COLORS)]
        ax_t.plot(L, [v["t_rel"] for v in by_len.values()], "-o", color=color, ms=4, label=label)
        ax_r.plot(L, [v["r_rel"] for v in by_len.values()], "-o", color=color, ms=4, label=label)
    for ax, ylabel in ((ax_t, "Translation Error [%]"), (ax_r, "Rotation Error [deg/100m]")):
        ax.set_xlabel("Path Length [m]")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        set_length_axis(ax, longest)
        if drawn:
            ax.legend(loc="best", fontsize="small")
            ax.set_ylim(bottom=0.0)
        else:
            ax.text(0.5, 0.5, "no segments: every path is shorter than 100 m", ha="center", va="center",
                    transform=ax.transAxes)
    fig.suptitle(title)
    _save(fig, Path(out_png), dpi)
