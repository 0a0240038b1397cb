"""`dvlo convert-raw`: a KITTI raw drive -> one sequence of the KITTI odometry layout (spec data-formats.md)."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from dvlo.cli.app import app
from dvlo.cli.options import writable_dir
from dvlo.errors import DvloInputError

_SEQUENCE = re.compile(r"^[A-Za-z0-9_-]+$")


def parse_frames(text: str | None, n: int, where: Path) -> tuple[int, int]:
    """"A:B" (B exclusive, either side may be empty) -> (start, stop) within a drive of n frames."""
    if text is None:
        return 0, n
    m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", text)
    if m is None:
        raise typer.BadParameter(f"{text!r} is not A:B (e.g. 0:100, 50:, :200)", param_hint="--frames")
    start = int(m.group(1)) if m.group(1) else 0
    stop = int(m.group(2)) if m.group(2) else n
    if not 0 <= start < stop <= n:
        raise DvloInputError(where, f"--frames {text} is outside the drive's {n} frames (0:{n}) or empty")
    return start, stop


@app.command(
    "convert-raw",
    epilog=(
        "Example:  dvlo convert-raw data/raw/2011_09_26 2011_09_26_drive_0013_sync data/odom --sequence 13 "
        "--frames 0:100   (then: dvlo inspect --data data/odom --sequence 13)"
    ),
)
def convert_raw_cmd(
    date_dir: Path = typer.Argument(..., help="KITTI raw date folder holding the calib_*.txt files, e.g. 2011_09_26."),
    drive: str = typer.Argument(..., help="Drive folder inside DATE_DIR (2011_09_26_drive_0013_sync) or its number."),
    out: Path = typer.Argument(..., help="KITTI odometry root to write (sequences/XX/..., poses/XX.txt)."),
    sequence: str = typer.Option(..., "--sequence", help="Sequence name to write, e.g. 13."),
    frames: str | None = typer.Option(
        None, "--frames", help="Frame range A:B of the drive (B exclusive); all by default."
    ),
) -> None:
    """Convert a KITTI raw drive into the KITTI odometry layout: velodyne/, image_2/, calib.txt, times.txt and
    OXTS-derived cam0 poses in poses/XX.txt (pose 0 = I).

    The whole output is built in a temporary folder and moved into place at the end, so a bad frame leaves
    nothing half-written. Raw scans are NOT motion-compensated (odometry scans are); they are copied as recorded.
    """
    from tqdm import tqdm

    from dvlo.data.kitti import KittiOdometryWriter, write_image, write_scan
    from dvlo.data.kitti_raw import KittiRawDrive
    from dvlo.errors import FrameError
    from dvlo.fileio import atomic_dir, write_bytes_atomic

    if not _SEQUENCE.match(sequence):
        raise typer.BadParameter(f"{sequence!r}: use letters, digits, '_' or '-' (e.g. 13)", param_hint="--sequence")
    raw = KittiRawDrive(date_dir, drive)  # checks calibration, OXTS, timestamps and counts before writing
    start, stop = parse_frames(frames, len(raw), raw.dir)
    writable_dir(out, "OUT")
    poses = raw.poses_for(start, stop)  # [n, 4, 4], relative to frame `start`
    times = raw.times[start:stop] - raw.times[start]
    expected_hw = raw.cam_to_cam.image_size_02  # S_rect_02: the size the P_rect matrices are valid for

    with atomic_dir(out) as tmp:
        writer = KittiOdometryWriter(tmp, sequence)
        for k, i in enumerate(tqdm(range(start, stop), desc=f"convert {raw.name}", unit="frame", disable=None)):
            scan = raw.scan(i)  # read_scan validates size (multiple of 16) and finiteness
            image = raw.image(i)  # decoding the whole PNG proves it is not truncated
            hw = image.shape[:2]
            if expected_hw is not None and hw != expected_hw:
                raise FrameError(raw.image_paths[i], i, f"image is {hw[0]}x{hw[1]}, calibration S_rect_02 says "
                                 f"{expected_hw[0]}x{expected_hw[1]}")
            write_scan(writer.dir / "velodyne" / f"{k:06d}.bin", scan)
            png = raw.image_paths[i].read_bytes()
            if png.startswith(b"\x89PNG\r\n\x1a\n") and _is_rgb(raw.image_paths[i]):
                write_bytes_atomic(writer.dir / "image_2" / f"{k:06d}.png", png)  # already an RGB PNG: copy bytes
            else:
                write_image(writer.dir / "image_2" / f"{k:06d}.png", image)  # grey/RGBA/palette: re-encode as RGB
        writer.write_meta(raw.calib, times, poses)

    seq_dir = out / "sequences" / sequence
    typer.echo(f"wrote {stop - start} frames of {raw.name} (drive frames {start}:{stop}) to {seq_dir}")
    typer.echo(f"  poses {out / 'poses' / f'{sequence}.txt'} (OXTS, cam0, pose 0 = I), calib {seq_dir / 'calib.txt'}")
    typer.echo("  note: raw scans are not motion-compensated (no de-skewing was applied)")


def _is_rgb(path: Path) -> bool:
    """True when the PNG is RGB (header only), i.e. already what image_2 holds."""
    from PIL import Image

    with Image.open(path) as im:
        return im.mode == "RGB"
