"""`dvlo simulate`: write simulated KITTI odometry sequences (spec simulator.md), the project's default data."""

from __future__ import annotations

import dataclasses
import enum
import re
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from dvlo.cli.app import app
from dvlo.cli.options import split_names, writable_dir
from dvlo.errors import DvloInputError

if TYPE_CHECKING:  # the simulator's imports stay lazy (command start-up)
    from dvlo.sim.config import LidarConfig

_SEQUENCE = re.compile(r"^[A-Za-z0-9_-]+$")


class Preset(str, enum.Enum):
    urban = "urban"
    suburban = "suburban"
    highway = "highway"
    tunnel = "tunnel"
    mixed = "mixed"


@app.command(
    "simulate",
    epilog=(
        "Examples:  dvlo simulate --out data/sim --sequences 00,01 --frames 200 --seed 0 --workers 2 "
        "--preview sim.png\n\n"
        "  dvlo simulate --out data/sim --sequences 05 --frames 300 --trajectory poses/05.txt --with-flow\n\n"
        "  dvlo simulate --out data/tunnel --sequences 00 --frames 100 --preset tunnel\n\n"
        "  dvlo simulate --out data/vlp16 --sequences 00 --lidar-beams 16 --lidar-fov 15,-15 --lidar-firings 1800"
    ),
)
def simulate_cmd(
    out: Path = typer.Option(..., "--out", help="KITTI odometry root to write (sequences/XX/..., poses/XX.txt)."),
    sequences: str = typer.Option("00", "--sequences", help="Comma-separated sequence names, e.g. 00,01."),
    frames: int = typer.Option(100, "--frames", min=1, help="Frames per sequence (10 Hz)."),
    seed: int = typer.Option(0, "--seed", help="Master seed: same seed and arguments give byte-identical files."),
    preset: Preset = typer.Option(Preset.urban, "--preset", help="Mix of scene types along the road."),
    trajectory: Path = typer.Option(
        None, "--trajectory", help="KITTI poses file (cam0, 12 numbers a line) to replay instead of driving."
    ),
    with_flow: bool = typer.Option(False, "--with-flow", help="Also write extras/XX: depth, optical and scene flow."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes rendering frames in parallel."),
    preview: Path = typer.Option(None, "--preview", help="Write a contact-sheet PNG of the first sequence."),
    lidar_beams: int = typer.Option(
        64, "--lidar-beams", min=2,
        help="Another scanner: its beams, spread evenly over --lidar-fov (64 with the default field: the HDL-64E's "
        "two blocks of lasers).",
    ),
    lidar_fov: str = typer.Option("2.0,-24.8", "--lidar-fov", help="Another scanner: top,bottom beam in degrees."),
    lidar_firings: int = typer.Option(
        2000, "--lidar-firings", min=16, help="Another scanner: firings a ring (the azimuth step is 360° / this)."
    ),
) -> None:
    """Simulate LiDAR + camera sequences in the exact KITTI odometry layout (an HDL-64E unless told another scanner,
    image_2, calib, poses)."""
    from dvlo.sim import SimConfig, simulate
    from dvlo.sim.pipeline import SimulationInterrupted

    names = split_names(sequences, "--sequences")
    if any(not _SEQUENCE.match(s) for s in names):
        raise typer.BadParameter(f"{sequences!r} is not a comma-separated list of names like 00,01",
                                 param_hint="--sequences")  # fmt: skip
    if len(set(names)) != len(names):
        raise typer.BadParameter(f"{sequences!r} names a sequence twice", param_hint="--sequences")
    if trajectory is not None and not trajectory.is_file():
        raise DvloInputError(trajectory, "trajectory file not found")
    cfg = SimConfig.for_preset(preset.value, seed=seed, frames=frames)
    cfg = dataclasses.replace(cfg, lidar=_scanner(cfg.lidar, lidar_beams, lidar_fov, lidar_firings))
    writable_dir(out)
    try:
        stats = simulate(out, names, cfg, trajectory, with_flow, workers, preview)
    except SimulationInterrupted as e:
        done = f"sequences {', '.join(e.complete)} are complete in {out}" if e.complete else "no sequence is complete"
        typer.echo(f"interrupted: {done}; {', '.join(e.missing)} not written (rerun with --sequences "
                   f"{','.join(e.missing)})", err=True)
        raise typer.Exit(130) from None
    for st in stats:
        typer.echo(f"sequence {st.sequence}: {st.frames} frames, {st.points_mean:.0f} points per scan, "
                   f"{st.seconds:.1f} s -> {out / 'sequences' / st.sequence}")  # fmt: skip
    if preview is not None:
        typer.echo(f"contact sheet -> {preview}")


def _scanner(lidar: LidarConfig, beams: int, fov: str, firings: int) -> LidarConfig:
    """The HDL-64E of `lidar`, or another scanner: `beams` spread evenly over `fov` ("top,bottom" degrees)."""
    try:
        up, down = (float(v) for v in fov.split(","))
    except ValueError:
        raise typer.BadParameter(f"{fov!r} is not two angles top,bottom in degrees", param_hint="--lidar-fov") from None
    if not -90 < down < up < 90:
        raise typer.BadParameter(f"{fov!r}: need -90 < bottom < top < 90", param_hint="--lidar-fov")
    hdl64 = beams == lidar.beams and (up, down) == (lidar.fov_up_deg, lidar.fov_down_deg)
    return dataclasses.replace(lidar, beams=beams, fov_up_deg=up, fov_down_deg=down, azimuth_steps=firings,
                               layout=lidar.layout if hdl64 else "uniform")
