"""`dvlo convert-bag`: a ROS 1 / ROS 2 bag or an .mcap -> one sequence of the KITTI odometry layout."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.bag_options import open_data, with_bag_options
from dvlo.cli.options import writable_dir
from dvlo.data.bag import BagOptions, is_bag
from dvlo.errors import DvloInputError

_SEQUENCE = re.compile(r"^[A-Za-z0-9_-]+$")


@app.command(
    "convert-bag",
    epilog=(
        "Example:  dvlo convert-bag drive.bag data/odom --sequence 00 --lidar-topic /velodyne_points "
        "--image-topic /camera/color/image_raw   (camera info from /camera/color/camera_info, extrinsics from "
        "/tf_static; then: dvlo inspect --data data/odom --sequence 00)"
    ),
)
@with_bag_options
def convert_bag_cmd(
    bag_file: Path = typer.Argument(..., help="A ROS 1 .bag, a ROS 2 bag folder, or an .mcap file."),
    out: Path = typer.Argument(..., help="KITTI odometry root to write (sequences/XX/...)."),
    sequence: str = typer.Option("00", "--sequence", help="Sequence name to write, e.g. 00."),
    bag: BagOptions = None,
) -> None:
    """Convert a bag into the KITTI odometry layout: velodyne/ (float32 x, y, z, intensity; 0 where the cloud has
    none), image_2/ (rectified PNGs), a one-camera calib.txt, times.txt (s from the first scan) and, with
    --pose-topic, poses/XX.txt.

    Each scan is paired with the image nearest in time; scans without one within --pair-tolerance-ms are skipped
    and counted in one line. The bag is checked whole (topics, camera info, transform, overlap, every message's
    layout) before anything is written, and the output is built in a temporary folder and moved into place at the
    end, so a bad bag leaves nothing half-written. Scans are written as recorded, not de-skewed.
    """
    from tqdm import tqdm

    from dvlo.data.kitti import KittiOdometryWriter
    from dvlo.fileio import atomic_dir

    if not _SEQUENCE.match(sequence):
        raise typer.BadParameter(f"{sequence!r}: use letters, digits, '_' or '-' (e.g. 00)", param_hint="--sequence")
    if not is_bag(bag_file):
        raise DvloInputError(bag_file, "not a bag (.bag, .mcap, or a ROS 2 folder with metadata.yaml)")
    seq = open_data(bag_file, sequence, bag)  # checks the whole bag before anything is written
    writable_dir(out, "OUT")
    with atomic_dir(out) as tmp:
        writer = KittiOdometryWriter(tmp, sequence)
        for i in tqdm(range(len(seq)), desc=f"convert {bag_file.name}", unit="frame", disable=None):
            writer.write_frame(i, seq.scan(i), seq.image(i))
        writer.write_meta(seq.calib, seq.times, seq.poses)

    seq_dir = out / "sequences" / sequence
    typer.echo(f"wrote {len(seq)} frames of {bag_file.name} ({seq.lidar.topic} + {seq.image_stream.topic}) "
               f"to {seq_dir}")
    typer.echo(f"  calib {seq_dir / 'calib.txt'} (one camera{', rectified with D' if seq.rectifier else ''})"
               + ("" if seq.poses is None else f", poses {out / 'poses' / f'{sequence}.txt'}"))
