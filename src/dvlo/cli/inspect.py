"""`dvlo inspect`: validate one sequence and print a summary before a long run."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.bag_options import open_data, with_bag_options
from dvlo.data.bag import BagOptions


@app.command(
    "inspect",
    epilog=(
        "Examples:  dvlo inspect --data data/sim --sequence 00\n\n"
        "  dvlo inspect --data mine --sequence 00 --config mine.json\n\n"
        "  dvlo inspect --data drive.bag --lidar-topic /velodyne_points --image-topic /camera/color/image_raw"
    ),
)
@with_bag_options
def inspect_cmd(
    data: Path = typer.Option(..., "--data", help="KITTI odometry root (holds sequences/ and poses/), or a ROS "
                              "1/2 bag or .mcap file."),
    sequence: str = typer.Option(None, "--sequence", help="Sequence name, e.g. 00 (with a bag: only names it)."),
    all_frames: bool = typer.Option(
        True, "--all-frames/--sample", help="Read every scan and image (default) or only the first, middle, last."
    ),
    config: str = typer.Option(
        None, "--config",
        help="A model config (paper, small, or a JSON file): the range-image fill on its grid, and whether its "
        "image_hw crops the images. Default: the HDL-64E's 64x1800 grid.",
    ),
    bag: BagOptions = None,
) -> None:
    """Validate a sequence (layout, calibration, every scan and image, frame counts) and print a summary."""
    from dvlo.data.inspect import inspect_sequence

    model_cfg = None
    if config is not None:
        from dvlo.train.trainer import resolve_model_config

        model_cfg = resolve_model_config(config)
    summary = inspect_sequence(data, sequence, read_all=all_frames, grid=None if model_cfg is None else model_cfg.grid,
                               seq=open_data(data, sequence, bag))
    typer.echo(summary.format())
    if model_cfg is not None:
        from dvlo.model.inputs import crop_note

        note = crop_note(summary.image_sizes[-1], model_cfg)
        typer.echo(f"  model input      {'the whole image' if note is None else note}")
