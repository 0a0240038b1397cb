"""`dvlo odometry`: run DVLO or KISS-ICP over a whole sequence, write the trajectory, evaluate if GT exists."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app, note_cropped_images
from dvlo.cli.bag_options import open_data, with_bag_options
from dvlo.cli.options import check_device, writable_dir
from dvlo.data.bag import BagOptions


@app.command(
    "odometry",
    epilog=(
        "Examples:\n\n"
        "  dvlo odometry --data data/sim --sequence 09 --out out/odo\n\n"
        "  dvlo odometry --data data/sim --sequence 09 --out out/kiss --method kiss-icp\n\n"
        "  dvlo odometry --data mine --sequence 00 --out out/mine --checkpoint runs/mine/best.pt "
        "--align-config vlp16-align.json\n\n"
        "  dvlo odometry --data drive.bag --out out/drive --lidar-topic /velodyne_points "
        "--image-topic /camera/color/image_raw --deskew"
    ),
)
@with_bag_options
def odometry_cmd(
    data: Path = typer.Option(..., "--data", help="KITTI odometry root, or a ROS 1/2 bag or .mcap file."),
    sequence: str = typer.Option(None, "--sequence", help="Sequence name, e.g. 09 (with a bag: only names the "
                                 "output, default 00)."),
    out: Path = typer.Option(..., "--out", help="Output folder: XX.txt (KITTI, cam0), timing.json, metrics."),
    checkpoint: Path = typer.Option(
        None, "--checkpoint", help="DVLO checkpoint; default: the one shipped in the repository."
    ),
    method: str = typer.Option("dvlo", "--method", help="dvlo or kiss-icp."),
    device: str = typer.Option("cpu", "--device", callback=check_device, help="cpu or cuda."),
    frames: int = typer.Option(None, "--frames", min=2, help="Only the first N frames (at least 2)."),
    finest_level: int = typer.Option(
        0, "--finest-level", min=0, max=3,
        help="DVLO: stop the pose refinement at this level (0: the paper's; 1 skips the l0 refinement: a third of "
        "the CPU time, and less accurate where the checkpoint's l0 refinement refines).",
    ),
    align: bool = typer.Option(
        False, "--align",
        help="DVLO: refine each pose by direct alignment of the camera images and LiDAR scans (dvlo.direct_alignment; "
        "not the paper's network; README, 'Direct alignment').",
    ),
    align_config: Path = typer.Option(
        None, "--align-config",
        help="DVLO: settings of the direct alignment (implies --align), a JSON object of AlignmentConfig fields, "
        "e.g. {\"lidar_grid\": [16, 1800], \"lidar_fov_deg\": [15.0, -15.0]} for a 16-beam scanner; the fields "
        "left out keep their defaults.",
    ),
    strict: bool = typer.Option(
        False, "--strict",
        help="Stop at a dropped scan (almost no returns) instead of warning and keeping the previous motion for it.",
    ),
    compile_step: bool = typer.Option(
        False, "--compile",
        help="DVLO: run the network through torch.compile with static shapes (minutes to compile the first time, "
        "cached in ~/.cache/dvlo/inductor; on a 2-core CPU slower than eager, docs/performance-log.md).",
    ),
    deskew: bool = typer.Option(
        False, "--deskew",
        help="Move each scan's points to the middle of its sweep under constant velocity before either method "
        "(dvlo.deskew); per-point times from the cloud's time field or the azimuth. For raw, not motion-compensated "
        "scans (KITTI raw, bags), never KITTI odometry's.",
    ),
    bag: BagOptions = None,
) -> None:
    """Stream a sequence through the odometry, write DIR/XX.txt and DIR/timing.json, evaluate against GT."""
    from dvlo.errors import DvloInputError
    from dvlo.machine import format_steal
    from dvlo.metrics.report import evaluate_trajectories, format_table
    from dvlo.viz.trajectory_plots import plot_pairs
    from dvlo.pipeline import make_odometry, run_sequence, write_run

    if method not in ("dvlo", "kiss-icp"):
        raise DvloInputError(None, f"--method must be dvlo or kiss-icp, not {method!r}")
    alignment = None
    if align_config is not None:
        from dvlo.direct_alignment import AlignmentConfig
        from dvlo.fileio import read_config_file

        alignment = read_config_file(align_config, AlignmentConfig.from_json, "alignment")
        align = True
    seq = open_data(data, sequence, bag)  # load: validates the layout (a bag: topics, calibration) and the ground
    sequence = seq.name  #   truth before any work
    n = len(seq) if frames is None else min(frames, len(seq))
    if n < 2:
        raise DvloInputError(seq.dir, f"{n} frame: odometry needs at least 2")
    writable_dir(out)
    if method == "dvlo" and checkpoint is None:
        from dvlo.checkpoint import shipped_checkpoint

        checkpoint = shipped_checkpoint()
    odo = make_odometry(method, seq.calib, checkpoint, device, finest_level, align, alignment, compile_step)
    if method == "dvlo":
        note_cropped_images([seq], odo.config)
        if compile_step:
            from dvlo.compiled import cache_dir

            typer.echo(f"compiling the network (torch.compile, static shapes) in its first frames: minutes on a CPU, "
                       f"less once inductor's cache in {cache_dir()} holds it", err=True)
    run = run_sequence(seq, odo, method, device, frames, strict=strict, deskew=deskew)  # run
    path = write_run(run, out)  # write poses
    timing = run.timing()
    typer.echo(f"wrote {path} ({len(run.poses_cam0)} poses); {timing['ms_per_frame_median']:.1f} ms/frame median "
               f"on {device}, {timing['threads']} threads, host steal {format_steal(timing['host_steal'])}")
    if seq.poses is not None:  # evaluate, write results
        gt = seq.poses[: len(run.poses_cam0)]
        pair = {sequence: (gt, run.poses_cam0)}
        metrics = evaluate_trajectories(pair, out)
        plot_pairs(out, pair, label=method)
        typer.echo(format_table(metrics))
        typer.echo(f"metrics: {out / 'metrics.json'}, plot: {out / (sequence + '.png')}")
