"""`dvlo evaluate`: the KITTI odometry metric, ATE and RPE for one or several (ground truth, estimate) pairs."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.options import writable_dir


@app.command(
    "evaluate",
    epilog=(
        "Example:  dvlo evaluate --gt data/kitti/poses/09.txt --est runs/dvlo/09.txt "
        "--gt data/kitti/poses/10.txt --est runs/dvlo/10.txt --out runs/dvlo/eval"
    ),
)
def evaluate_cmd(
    gt: list[Path] = typer.Option(
        ...,
        "--gt",
        metavar="GT.txt",
        help="Ground-truth KITTI poses file (camera 0, 12 numbers a line). Repeat, once per --est.",
    ),
    est: list[Path] = typer.Option(
        ...,
        "--est",
        metavar="EST.txt",
        help="Estimated KITTI poses file, same length as its --gt. Its stem names the sequence.",
    ),
    out: Path = typer.Option(
        ..., "--out", metavar="DIR", help="Output folder: metrics.json and NAME.png per sequence."
    ),
    tum: bool = typer.Option(False, "--tum", help="Also write each estimate as DIR/NAME.tum.txt (TUM format)."),
) -> None:
    """Evaluate estimated trajectories against ground truth, as the KITTI devkit does.

    The k-th --gt pairs with the k-th --est. Per sequence: t_rel (%) and r_rel (deg/100 m) over segments of
    100..800 m, ATE RMSE (m) with SE(3) alignment and without, per-frame RPE (m, deg), and in metrics.json
    the per-frame error's mean and spread per camera axis (a bias drifts the path however small the noise).
    Over several sequences, "mean" is the plain mean of the per-sequence values (the papers' column) and
    "pooled" the mean over all segments (the KITTI leaderboard). Writes DIR/metrics.json (full precision, null
    where a path under 100 m has no segments) and DIR/NAME.png (top view x-z, errors against segment length),
    and prints a table. Every input is checked before anything is written.
    """
    from dvlo.fileio import atomic_dir
    from dvlo.metrics.report import evaluate_trajectories, format_table, load_pairs
    from dvlo.viz.trajectory_plots import plot_pairs
    from dvlo.trajectory import write_tum_poses

    pairs, sources = load_pairs(gt, est)
    writable_dir(out)
    # Build the folder's files under a temporary name and move them in at the end: nothing half-written.
    with atomic_dir(out) as tmp:
        metrics = evaluate_trajectories(pairs, tmp, sources=sources)
        plot_pairs(tmp, pairs)
        if tum:
            for name, (_, e) in pairs.items():
                write_tum_poses(tmp / f"{name}.tum.txt", e)
    typer.echo(format_table(metrics))
    typer.echo(f"wrote {out / 'metrics.json'} and {len(pairs)} plot(s) to {out}")
