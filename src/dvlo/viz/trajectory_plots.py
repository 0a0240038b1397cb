"""The KITTI devkit's evaluation plots in one figure.

Left: top view of the camera-0 trajectory, x (right) against z (forward), ground truth against one or several
estimates, the start marked with a black square, as the devkit's `plot_path`. Right: translation error (%) and
rotation error (deg/100 m) against segment length 100..800 m, as the devkit's `*_tl` plots (the devkit plots
rotation in deg/m; we use the papers' deg/100 m).

matplotlib's object API with the Agg canvas, so nothing touches pyplot's global state or needs a display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.fileio import atomic_path
from dvlo.metrics import kitti

# The devkit draws ground truth red and the estimate blue; further estimates get distinct colours.
GT_COLOR = "#FF0000"
EST_COLORS = ("#0000FF", "#00A000", "#FF8C00", "#8B00FF", "#00B5B5", "#A0522D", "#E377C2", "#7F7F7F", "#BCBD22",
              "#000000")  # ten distinct colours: the benchmark draws seven estimates


def set_length_axis(ax, longest: float) -> None:
    """The x axis of an error-by-length plot: the devkit's segment lengths, up to the longest one evaluated (all
    eight when none is), so that a 255 m drive's two points do not sit in the first quarter of an empty axis."""
    shown = [L for L in kitti.SEGMENT_LENGTHS if L <= longest] or list(kitti.SEGMENT_LENGTHS)
    ax.set_xlim(shown[0] - 50, shown[-1] + 50)
    ax.set_xticks(shown)


def plot_trajectories(
    out_png: str | Path,
    gt: np.ndarray,
    estimates: dict[str, np.ndarray],
    title: str = "",
    dpi: int = 110,
) -> None:
    """Write the figure to `out_png` (atomically): GT [n,4,4] against each {label: est [n,4,4]} in the same frame."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    gt = np.asarray(gt, dtype=np.float64)
    fig = Figure(figsize=(13.0, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.35, 1.0))
    ax_path = fig.add_subplot(grid[:, 0])
    ax_t = fig.add_subplot(grid[0, 1])
    ax_r = fig.add_subplot(grid[1, 1], sharex=ax_t)

    # Top view: x right, z forward (camera 0 of frame 0), as the devkit's plot_path.
    ax_path.plot(gt[:, 0, 3], gt[:, 2, 3], color=GT_COLOR, lw=1.6, label="Ground Truth")
    path_len = float(kitti.path_distances(gt)[-1])
    any_segments = False
    longest = 0.0  # the longest segment length evaluated, for the length axis
    for k, (label, est) in enumerate(estimates.items()):
        est = np.asarray(est, dtype=np.float64)
        color = EST_COLORS[k % len(EST_COLORS)]
        ax_path.plot(est[:, 0, 3], est[:, 2, 3], color=color, lw=1.2, label=label)
        by_len = kitti.errors_by_length(kitti.kitti_segment_errors(gt, est))
        if by_len:
            any_segments = True
            L = np.array(list(by_len))
            longest = max(longest, float(L.max()))
            ax_t.plot(L, [v["t_rel"] for v in by_len.values()], "-o", color=color, ms=4, label=label)
            ax_r.plot(L, [v["r_rel"] for v in by_len.values()], "-o", color=color, ms=4, label=label)
    ax_path.plot(gt[0, 0, 3], gt[0, 2, 3], "ks", ms=9, label="Sequence Start", zorder=5)
    ax_path.set_xlabel("x [m]")
    ax_path.set_ylabel("z [m]")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.grid(True, alpha=0.3)
    ax_path.legend(loc="best")
    ax_path.set_title(f"Top view ({path_len:.0f} m, {len(gt)} frames)")

    for ax, ylabel in ((ax_t, "Translation Error [%]"), (ax_r, "Rotation Error [deg/100m]")):
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        set_length_axis(ax, longest)
        top = max((float(np.max(line.get_ydata())) for line in ax.get_lines()), default=0.0)
        # Start at 0 like the devkit; headroom above the curves keeps the legend off them.
        ax.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)
        if any_segments:
            ax.legend(loc="best", fontsize="small")
        else:
            # spec: a path shorter than 100 m has no segments: say so rather than draw nothing.
            ax.text(0.5, 0.5, kitti.no_segments_note(path_len), ha="center", va="center", transform=ax.transAxes)
    ax_r.set_xlabel("Path Length [m]")
    ax_t.set_title("Error by segment length")
    if title:
        fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)


def plot_pairs(out_dir: str | Path, pairs: dict[str, tuple[np.ndarray, np.ndarray]], label: str = "Estimate") -> None:
    """out_dir/NAME.png for each {NAME: (gt, est)} of `dvlo.metrics.report.evaluate_trajectories`; `label` names the
    estimate in the legend."""
    for name, (gt, est) in pairs.items():
        plot_trajectories(Path(out_dir) / f"{name}.png", gt, {label: est}, title=f"Sequence {name}")
