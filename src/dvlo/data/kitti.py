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
from dvlo.trajectory import check_rotations, read_kitti_poses, write_kitti_poses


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
    finite = np.isfinite(scan).all()
    if not finite or _plausible_share(scan) < PLAUSIBLE_SHARE:
        if _looks_float64(raw):
            raise DvloInputError(path, f"holds float64 values ({len(raw) // 32} points read as float64 look right, "
                                       "as float32 they do not): write float32 x, y, z, reflectance")
        if not finite:
            bad = int(np.argwhere(~np.isfinite(scan).all(axis=1))[0, 0])
            raise DvloInputError(path, f"point {bad} holds NaN or inf")
        raise DvloInputError(path, "not a float32 x, y, z, reflectance scan: over 1 % of its points lie beyond "
                                   "1e5 m or within 1e-10 m of an axis without being 0")
    return scan.copy()  # frombuffer views read-only bytes


# A coordinate of a real scan is 0 (no return) or between 1e-10 and 1e5 m. Bytes of another type read as float32
# are not: float64's low words are random bits or, for float32 values cast to float64, near-zero denormals and
# 2^±65, so under half of such "points" pass, where every point of a real scan does.
PLAUSIBLE_SHARE = 0.99


def _plausible_share(points: np.ndarray) -> float:
    """Share of points `[N, ≥3]` whose x, y, z are each 0 or of a magnitude a scanner can measure."""
    mag = np.abs(points[:, :3])  # [N, 3] in the points' own dtype: a float64 copy took 2/3 of read_scan's time
    if mag.dtype == np.float32:  # float32(1e-10) lies just above 1e-10, so ">=" it is exactly float64's "> 1e-10"
        measurable = mag >= np.float32(1e-10)
    else:
        measurable = mag > 1e-10
    ok = (mag == 0) | (measurable & (mag < 1e5))  # 1e5 is a float32: "<" is exact in either dtype
    return float(ok.all(axis=1).mean())


def _looks_float64(raw: bytes) -> bool:
    if len(raw) % 32:
        return False
    as64 = np.frombuffer(raw, dtype=np.float64).reshape(-1, 4)
    return bool(np.isfinite(as64).all()) and _plausible_share(as64) >= PLAUSIBLE_SHARE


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
    times = np.asarray(values, dtype=np.float64)
    if not np.isfinite(times).all():
        raise DvloInputError(path, f"timestamp {int(np.flatnonzero(~np.isfinite(times))[0])} is NaN or inf")
    # Frames come one after the other: a time that repeats or goes back means a mixed-up or corrupt file.
    back = np.flatnonzero(np.diff(times) <= 0)
    if len(back):
        i = int(back[0]) + 1
        raise DvloInputError(path, f"timestamp {i} ({times[i]:g} s) does not follow timestamp {i - 1} "
                                   f"({times[i - 1]:g} s): times must increase")
    return times


def write_times(path: str | Path, times: np.ndarray) -> None:
    # KITTI writes %e (7 digits); 10 keep sub-microsecond resolution over hours of recording.
    write_text_atomic(path, "".join(f"{t:.9e}\n" for t in np.asarray(times)))


class KittiOdometrySequence:
    """One sequence of a KITTI odometry root. Frames load lazily; the layout is checked on construction."""

    def __init__(self, root: str | Path, sequence: str):
        self.root = Path(root)
        self.name = sequence
        self.dir = self.root / "sequences" / sequence
        if not sequence.strip() or Path(sequence).name != sequence:
            raise DvloInputError(self.root / "sequences", f"{sequence!r} is not a sequence name (e.g. 00)")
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
        if self.poses is not None:
            check_rotations(self.poses, self.poses_path)
        self._check_frames()

    def _check_frames(self) -> None:
        """Every scan has its image, by name, and times.txt and the poses one line per frame."""
        scans = {p.stem: p for p in self.scan_paths}
        images = {p.stem: p for p in self.image_paths}
        for stem in sorted(scans.keys() ^ images.keys()):  # the first frame missing on either side
            if stem in scans:
                raise DvloInputError(self.dir / "image_2" / f"{stem}.png", f"frame {stem}'s image is missing "
                                     f"(velodyne has {scans[stem].name})")
            raise DvloInputError(self.dir / "velodyne" / f"{stem}.bin", f"frame {stem}'s scan is missing "
                                 f"(image_2 has {images[stem].name})")
        n = len(self.scan_paths)
        counts = {self.dir / "times.txt": len(self.times)}
        if self.poses is not None:
            counts[self.poses_path] = len(self.poses)
        for path, count in counts.items():
            if count != n:
                raise DvloInputError(path, f"has {count} frames but velodyne/ has {n} scans")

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
