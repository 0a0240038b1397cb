"""`dvlo inspect`: validate one sequence and print a summary before a long run."""

from __future__ import annotations

from pathlib import Path

import typer

from dvlo.cli.app import app


@app.command(
    "inspect",
    epilog="Example:  dvlo inspect --data data/sim --sequence 00",
)
def inspect_cmd(
    data: Path = typer.Option(..., "--data", help="KITTI odometry root (holds sequences/ and poses/)."),
    sequence: str = typer.Option(..., "--sequence", help="Sequence name, e.g. 00."),
    all_frames: bool = typer.Option(
        True, "--all-frames/--sample", help="Read every scan and image (default) or only the first, middle, last."
    ),
) -> None:
    """Validate a sequence (layout, calibration, every scan and image, frame counts) and print a summary."""
    from dvlo.data.inspect import inspect_sequence

    summary = inspect_sequence(data, sequence, read_all=all_frames)
    typer.echo(summary.format())
