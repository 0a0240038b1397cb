"""`dvlo viz`: figures. `dvlo viz clusters` draws the paper's fig. 7, `dvlo viz training` a run's training curve."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.errors import DvloInputError

viz_app = typer.Typer(help="Figures: the model's internals (paper fig. 7) and training curves.", no_args_is_help=True,
                      rich_markup_mode=None)
app.add_typer(viz_app, name="viz")


@viz_app.command(
    "clusters",
    epilog="Example:  dvlo viz clusters --data data/simtest --sequence 21 --frame 100 --out clusters.png",
)
def clusters_cmd(
    data: Path = typer.Option(..., "--data", metavar="ROOT", help="KITTI odometry root."),
    sequence: str = typer.Option(..., "--sequence", help="Sequence, e.g. 21."),
    frame: int = typer.Option(0, "--frame", min=0, help="Frame index."),
    checkpoint: Path = typer.Option(None, "--checkpoint", help="DVLO checkpoint (default: the shipped one)."),
    level: int = typer.Option(0, "--level", min=0, help="Pyramid level l0..l3 of the Local Fuser."),
    out: Path = typer.Option(..., "--out", metavar="PNG", help="Output PNG."),
) -> None:
    """The image with the projected cluster centres (fusable LiDAR points) marked and the pixels the clustering
    Local Fuser assigns to a few well-separated centres coloured; other assigned pixels are faintly tinted
    (paper fig. 7)."""
    from dvlo.checkpoint import load_checkpoint, shipped_checkpoint
    from dvlo.data.kitti import KittiOdometrySequence
    from dvlo.viz.clusters import cluster_assignment, plot_clusters

    if out.exists() and out.is_dir():
        raise DvloInputError(out, "--out is a folder; give a PNG file name")
    seq = KittiOdometrySequence(data, sequence)
    if frame >= len(seq):
        raise DvloInputError(seq.dir, f"--frame {frame} is out of range: the sequence has {len(seq)} frames")
    model, _ = load_checkpoint(checkpoint if checkpoint is not None else shipped_checkpoint())
    view = cluster_assignment(model, seq.scan(frame), seq.image(frame), seq.calib, level)
    title = (f"Sequence {sequence} frame {frame}, level {level}: {len(view.centres_flat)} centres, "
             f"{len(view.highlighted)} clusters coloured")
    # Say what the model saw: batch_frames resizes by config.image_scale, then crops to config.image_hw.
    full_h, full_w = seq.image(frame).shape[:2]
    (rh, rw), (vis_h, vis_w) = view.resized_hw, view.image.shape[:2]
    seen = [] if (rh, rw) == (full_h, full_w) else [f"resized from {full_h}×{full_w} to {rh}×{rw}"]
    if (vis_h, vis_w) != (rh, rw):
        seen.append(f"its top-left {vis_h}×{vis_w} only")
    if seen:
        title += f"\n(the model sees the image {', '.join(seen)})"
    plot_clusters(out, view, title=title)
    typer.echo(f"wrote {out}")


@viz_app.command(
    "training",
    epilog="Example:  dvlo viz training runs/small runs/small-more --out curve.png",
)
def training_cmd(
    runs: list[Path] = typer.Argument(..., metavar="RUN...", help="Run folders (with log.csv), in training order."),
    out: Path = typer.Option(..., "--out", metavar="PNG", help="Output PNG."),
    title: str = typer.Option("", "--title"),
    curves: bool = typer.Option(False, "--curves", help="Instead: validation RPE and t_rel against the pairs seen "
                                "and the training hours (run folders with their config.json; several are compared)."),
    processes: list[int] = typer.Option([], "--processes", min=1, help="With --curves: DDP processes of each run, "
                                        "once per run in order, for run folders whose config.json does not record "
                                        "them (written before 2026-12-25; default: the recorded number, else 1)."),
) -> None:
    """The training curve: loss terms per level and validation t_rel / r_rel over the steps. Several runs, each
    started with --init from the one before, are drawn end to end with their boundaries marked. With --curves, the
    learning curves of one run, or of several side by side."""
    from dvlo.viz.training_plots import plot_learning_curves, plot_training_log

    logs = [r / "log.csv" for r in runs]
    for log in logs:
        if not log.is_file():
            raise DvloInputError(log, "no training log here (is this a `dvlo train` run folder?)")
    if curves:
        for run in runs:
            if not (run / "config.json").is_file():
                raise DvloInputError(run, "--curves needs the run's config.json (is this a `dvlo train` run folder?)")
        if processes and len(processes) != len(runs):
            raise DvloInputError(runs[-1], f"{len(processes)} --processes for {len(runs)} run folders "
                                 "(give one per run)")
        plot_learning_curves(runs, out, title=title, processes=processes or None)
    else:
        plot_training_log(logs, out, title=title, phase_names=[r.name for r in runs])
    typer.echo(f"wrote {out}")
