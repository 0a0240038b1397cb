"""KITTI odometry layout: read sequences lazily, write the same layout (the simulator and convert-raw use it).

```
ROOT/sequences/XX/velodyne/NNNNNN.bin   float32 N×4 (x, y, z, reflectance), velodyne frame
ROOT/sequences/XX/image_2/NNNNNN.png    rectified left colour image, any size
ROOT/sequences/XX/calib.txt             P0..P3, Tr
ROOT/sequences/XX/times.txt             one timestamp (s) a line
ROOT/poses/XX.txt                       3×4 row-major cam0 poses (only where ground truth exists)
```
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from dvlo.data.calib import Calib, read_calib, write_calib
from dvlo.errors import DvloInputError, FrameError
from dvlo.fileio import write_bytes_atomic, write_text_atomic
from dvlo.trajectory import read_kitti_poses, write_kitti_poses


@dataclass
class Frame:
    """What one sample of any odometry dataset holds: the contract every loader fulfils."""

    index: int
    scan: np.ndarray  # [N, 4] float32 x, y, z, reflectance in the velodyne frame
    image: np.ndarray  # [H, W, 3] uint8, rectified left colour (image_2)
    time: float  # s
    pose: np.ndarray | None  # [4, 4] float64 cam0 pose in cam0 of frame 0, None without ground truth


def read_scan(path: str | Path) -> np.ndarray:
    """Read a velodyne .bin as [N, 4] float32; refuse corrupt, empty or non-finite scans."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DvloInputError(path, f"cannot read scan ({e.strerror or e.__class__.__name__})") from None
    if len(raw) == 0:
        raise DvloInputError(path, "empty scan (0 points)")
    if len(raw) % 16:
        raise DvloInputError(path, f"size {len(raw)} bytes is not a multiple of 16 (float32 x, y, z, reflectance)")
    scan = np.frombuffer(raw, dtype=np.float32).reshape(-1, 4)
    if not np.isfinite(scan).all():
        bad = int(np.argwhere(~np.isfinite(scan).all(axis=1))[0, 0])
        raise DvloInputError(path, f"point {bad} holds NaN or inf")
    return scan.copy()  # frombuffer views read-only bytes


def write_scan(path: str | Path, scan: np.ndarray) -> None:
    scan = np.ascontiguousarray(scan, dtype=np.float32)
    if scan.ndim != 2 or scan.shape[1] != 4:
        raise ValueError(f"scan must be [N, 4], got {scan.shape}")
    write_bytes_atomic(path, scan.tobytes())


def read_image(path: str | Path) -> np.ndarray:
    """Read a colour PNG as [H, W, 3] uint8 (grey or RGBA files are converted)."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
        raise DvloInputError(path, f"unreadable image ({e.__class__.__name__})") from None


def encode_png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def write_image(path: str | Path, image: np.ndarray) -> None:
    write_bytes_atomic(path, encode_png(image))


def read_times(path: str | Path) -> np.ndarray:
    path = Path(path)
    try:
        values = [float(v) for v in path.read_text().split()]
    except (OSError, UnicodeDecodeError):
        raise DvloInputError(path, "cannot read timestamps") from None
    except ValueError:
        raise DvloInputError(path, "a timestamp is not a number") from None
    return np.asarray(values, dtype=np.float64)


def write_times(path: str | Path, times: np.ndarray) -> None:
    # KITTI writes %e (7 digits); 10 keep sub-microsecond resolution over hours of recording.
    write_text_atomic(path, "".join(f"{t:.9e}\n" for t in np.asarray(times)))


class KittiOdometrySequence:
    """One sequence of a KITTI odometry root. Frames load lazily; the layout is checked on construction."""

    def __init__(self, root: str | Path, sequence: str):
        self.root = Path(root)
        self.name = sequence
        self.dir = self.root / "sequences" / sequence
        if not self.dir.is_dir():
            raise DvloInputError(self.dir, "sequence folder not found")
        self.scan_paths = sorted((self.dir / "velodyne").glob("*.bin"))
        self.image_paths = sorted((self.dir / "image_2").glob("*.png"))
        if not self.scan_paths:
            raise DvloInputError(self.dir / "velodyne", "no .bin scans")
        self.calib: Calib = read_calib(self.dir / "calib.txt")
        times_path = self.dir / "times.txt"
        self.times = read_times(times_path) if times_path.exists() else np.arange(len(self.scan_paths)) * 0.1
        self.poses_path = self.root / "poses" / f"{sequence}.txt"
        self.poses = read_kitti_poses(self.poses_path) if self.poses_path.exists() else None
        self._check_counts()

    def _check_counts(self) -> None:
        n = len(self.scan_paths)
        counts = {self.dir / "image_2": len(self.image_paths), self.dir / "times.txt": len(self.times)}
        if self.poses is not None:
            counts[self.poses_path] = len(self.poses)
        for path, count in counts.items():
            if count != n:
                raise DvloInputError(path, f"has {count} frames but velodyne/ has {n} scans")
        for scan, image in zip(self.scan_paths, self.image_paths):
            if scan.stem != image.stem:
                raise DvloInputError(image, f"frame names disagree: velodyne has {scan.name}")

    def __len__(self) -> int:
        return len(self.scan_paths)

    @cached_property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the first image, read from the header only."""
        try:
            with Image.open(self.image_paths[0]) as im:
                return im.height, im.width
        except (OSError, UnidentifiedImageError) as e:
            raise DvloInputError(self.image_paths[0], f"unreadable image ({e.__class__.__name__})") from None

    def scan(self, i: int) -> np.ndarray:
        return frame_call(i, read_scan, self.scan_paths[i])

    def image(self, i: int) -> np.ndarray:
        return frame_call(i, read_image, self.image_paths[i])

    def frame(self, i: int) -> Frame:
        pose = None if self.poses is None else self.poses[i]
        return Frame(i, self.scan(i), self.image(i), float(self.times[i]), pose)

    def __getitem__(self, i: int) -> Frame:
        return self.frame(i)


def frame_call(i: int, fn, path: Path):
    """Run a per-frame reader; a bad file becomes a FrameError that says which frame it was (a long run must say
    which frame failed, spec data-formats.md)."""
    try:
        return fn(path)
    except FrameError:
        raise
    except DvloInputError as e:
        raise FrameError(e.path, i, e.problem) from None


def list_sequences(root: str | Path) -> list[str]:
    seq_dir = Path(root) / "sequences"
    return sorted(p.name for p in seq_dir.iterdir() if p.is_dir()) if seq_dir.is_dir() else []


class KittiOdometryWriter:
    """Writes one sequence in the KITTI odometry layout, file by file, each file atomically."""

    def __init__(self, root: str | Path, sequence: str):
        self.root = Path(root)
        self.name = sequence
        self.dir = self.root / "sequences" / sequence
        (self.dir / "velodyne").mkdir(parents=True, exist_ok=True)
        (self.dir / "image_2").mkdir(parents=True, exist_ok=True)

    def write_frame(self, i: int, scan: np.ndarray, image: np.ndarray) -> None:
        write_scan(self.dir / "velodyne" / f"{i:06d}.bin", scan)
        write_image(self.dir / "image_2" / f"{i:06d}.png", image)

    def write_meta(self, calib: Calib, times: np.ndarray, poses: np.ndarray | None) -> None:
        write_calib(self.dir / "calib.txt", calib)
        write_times(self.dir / "times.txt", times)
        if poses is not None:
            write_kitti_poses(self.root / "poses" / f"{self.name}.txt", poses)
