"""KITTI raw drives (e.g. `2011_09_26/2011_09_26_drive_0013_sync`): calibration, OXTS poses, lazy frames.

```
DATE/calib_cam_to_cam.txt    K_xx, D_xx, R_xx, T_xx, S_rect_xx, R_rect_xx, P_rect_xx (xx = 00..03)
DATE/calib_velo_to_cam.txt   R (3x3), T (3): velodyne -> unrectified cam0
DATE/calib_imu_to_velo.txt   R, T: imu -> velodyne
DATE/DRIVE/velodyne_points/data/NNNNNNNNNN.bin
DATE/DRIVE/image_02/data/NNNNNNNNNN.png      rectified colour
DATE/DRIVE/oxts/data/NNNNNNNNNN.txt          30 fields (oxts/dataformat.txt)
DATE/DRIVE/*/timestamps.txt                  "2011-09-26 13:02:25.964389445"
```

The conversion to the odometry layout follows spec data-formats.md, "KITTI raw" (as the KITTI devkit and
pykitti do): P0..P3 = P_rect_00..03, Tr = R_rect_00 · [R|T]_velo_to_cam, poses from OXTS by a Mercator
projection, T_w_cam0 = T_w_imu · inv(Tr · T_velo_imu), all relative to the first frame.

Known limitation: raw velodyne scans are NOT motion-compensated (odometry-benchmark scans are). At ~12 m/s a
sweep of 0.1 s smears the scene by ~1.2 m between the first and last azimuth. This reader returns the scans as
recorded; nothing here de-skews them.
"""

from __future__ import annotations

import calendar
import re
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from dvlo.data.calib import Calib, rotation_problem
from dvlo.data.kitti import Frame, frame_call, read_image, read_scan
from dvlo.errors import DvloInputError
from dvlo.fileio import read_lines

# The 30 OXTS fields in file order (oxts/dataformat.txt; that file names the z acceleration "ay" twice).
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
OXTS = {name: k for k, name in enumerate(OXTS_FIELDS)}  # field name -> column

EARTH_RADIUS_M = 6378137.0  # spec data-formats.md, KITTI raw step 2 (WGS84 equatorial radius)

CAM_TO_CAM_FILE = "calib_cam_to_cam.txt"
VELO_TO_CAM_FILE = "calib_velo_to_cam.txt"
IMU_TO_VELO_FILE = "calib_imu_to_velo.txt"


# ----------------------------------------------------------------------------------------------- calibration


def read_key_values(path: str | Path) -> dict[str, str]:
    """Read a KITTI raw calib file ("key: values" lines) as raw strings; lines without ':' are ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DvloInputError(path, f"cannot read calibration ({e.__class__.__name__})") from None
    out: dict[str, str] = {}
    for line in text.splitlines():
        if ":" in line:
            key, rest = line.split(":", 1)
            out[key.strip()] = rest.strip()
    return out


def _numbers(path: Path, values: dict[str, str], key: str, count: int) -> np.ndarray:
    """The `count` float64 numbers under `key`; refuse a missing key, a wrong count, text or NaN/inf."""
    if key not in values:
        raise DvloInputError(path, f"calibration is missing key {key}")
    try:
        nums = np.array([float(v) for v in values[key].split()], dtype=np.float64)
    except ValueError:
        raise DvloInputError(path, f"{key} holds a value that is not a number") from None
    if nums.size != count:
        raise DvloInputError(path, f"{key} needs {count} numbers, found {nums.size}")
    if not np.isfinite(nums).all():
        raise DvloInputError(path, f"{key} holds NaN or inf")
    return nums


@dataclass(frozen=True)
class CamToCam:
    """What the odometry conversion needs from calib_cam_to_cam.txt."""

    P_rect: tuple[np.ndarray, ...]  # P_rect_00..03, each [3, 4]: rectified projections of cameras 0..3
    R_rect_00: np.ndarray  # [3, 3] rectifying rotation of cam0 (unrectified cam0 -> rectified cam0)
    image_size_02: tuple[int, int] | None  # (H, W) of rectified image_02 from S_rect_02, None if absent


def read_cam_to_cam(path: str | Path) -> CamToCam:
    path = Path(path)
    values = read_key_values(path)
    P_rect = tuple(_numbers(path, values, f"P_rect_0{k}", 12).reshape(3, 4) for k in range(4))
    R_rect_00 = _numbers(path, values, "R_rect_00", 9).reshape(3, 3)
    size = None
    if "S_rect_02" in values:
        w, h = _numbers(path, values, "S_rect_02", 2)  # the file stores width, height
        size = (int(round(h)), int(round(w)))
    return CamToCam(P_rect, R_rect_00, size)


def read_rigid(path: str | Path) -> np.ndarray:
    """A calib file with R (3x3 row-major) and T (3) -> [4, 4] float64 [R | T] (calib_velo_to_cam, _imu_to_velo)."""
    path = Path(path)
    values = read_key_values(path)
    T = np.eye(4)
    T[:3, :3] = _numbers(path, values, "R", 9).reshape(3, 3)
    T[:3, 3] = _numbers(path, values, "T", 3)
    problem = rotation_problem("R", T[:3, :3])
    if problem is not None:
        raise DvloInputError(path, problem)
    return T


def odometry_calib(cam: CamToCam, T_cam0unrect_velo: np.ndarray) -> Calib:
    """The odometry calib.txt (spec data-formats.md, KITTI raw step 1).

    P0..P3 = P_rect_00..03; Tr = R_rect_00 (made 4x4) · [R|T]_velo_to_cam, i.e. velodyne -> rectified cam0.
    """
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam.R_rect_00
    return Calib(*(p.copy() for p in cam.P_rect), R_rect @ T_cam0unrect_velo)


# ------------------------------------------------------------------------------------------ OXTS and timestamps


def read_oxts_packet(path: str | Path) -> np.ndarray:
    """One OXTS file -> [30] float64 (fields in `OXTS_FIELDS` order)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DvloInputError(path, f"cannot read OXTS packet ({e.__class__.__name__})") from None
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) != 1:
        raise DvloInputError(path, f"an OXTS packet is one line of {len(OXTS_FIELDS)} fields, found {len(lines)} lines")
    fields = lines[0].split()
    if len(fields) != len(OXTS_FIELDS):
        raise DvloInputError(path, f"OXTS line has {len(fields)} fields, expected {len(OXTS_FIELDS)}")
    try:
        packet = np.array([float(v) for v in fields], dtype=np.float64)
    except ValueError:
        raise DvloInputError(path, "OXTS line holds a field that is not a number") from None
    if not np.isfinite(packet[: OXTS["wu"] + 1]).all():  # the accuracy/status fields are not used
        raise DvloInputError(path, "OXTS line holds NaN or inf")
    return packet


_STAMP = re.compile(r"^(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?$")


def parse_timestamp_ns(text: str) -> int:
    """"2011-09-26 13:02:25.964389445" -> integer nanoseconds since the epoch (the clock is taken as UTC).

    Integers keep all nine digits: a float64 of epoch seconds holds only ~0.2 µs at 1.3e9 s.
    Raises ValueError on a malformed stamp.
    """
    m = _STAMP.match(text.strip())
    if m is None:
        raise ValueError(text)
    seconds = calendar.timegm(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S"))
    frac = (m.group(2) or "").ljust(9, "0")
    return seconds * 1_000_000_000 + int(frac)


def read_timestamps_ns(path: str | Path) -> np.ndarray:
    """A timestamps.txt -> [n] int64 nanoseconds since the epoch."""
    path = Path(path)
    lines = read_lines(path, "timestamps")
    stamps = []
    for k, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            stamps.append(parse_timestamp_ns(line))
        except ValueError:
            raise DvloInputError(path, f"line {k}: not a timestamp like '2011-09-26 13:02:25.964389445'") from None
    if not stamps:
        raise DvloInputError(path, "no timestamps")
    return np.asarray(stamps, dtype=np.int64)


def read_timestamps(path: str | Path) -> np.ndarray:
    """A timestamps.txt -> [n] float64 seconds relative to the first line (exact to the nanosecond)."""
    ns = read_timestamps_ns(path)
    return (ns - ns[0]).astype(np.float64) / 1e9  # subtract in int64 first, so no digit is lost


# --------------------------------------------------------------------------------------------------- poses


def _rot_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll), vectorised over frames: [n] x 3 -> [n, 3, 3]."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(roll.shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def oxts_imu_poses(packets: np.ndarray) -> np.ndarray:
    """OXTS packets [n, 30] -> T_w_imu [n, 4, 4] (spec data-formats.md, KITTI raw step 2).

    Mercator scale s = cos(lat_0) from the first packet; x = s·r·lon, y = s·r·ln(tan((90 + lat)·π/360)), z = alt.
    The world origin is moved to the first position (a pure translation, so relative poses are unchanged) to
    keep the numbers small.
    """
    packets = np.asarray(packets, dtype=np.float64)  # [n, 30]
    lat, lon, alt = packets[:, OXTS["lat"]], packets[:, OXTS["lon"]], packets[:, OXTS["alt"]]
    scale = np.cos(lat[0] * np.pi / 180.0)
    x = scale * EARTH_RADIUS_M * lon * np.pi / 180.0
    y = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    t = np.stack([x, y, alt], axis=-1)  # [n, 3]
    T = np.tile(np.eye(4), (len(packets), 1, 1))  # [n, 4, 4]
    T[:, :3, :3] = _rot_zyx(packets[:, OXTS["roll"]], packets[:, OXTS["pitch"]], packets[:, OXTS["yaw"]])
    T[:, :3, 3] = t - t[0]
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) [..., 4, 4]."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def cam0_poses(T_w_imu: np.ndarray, Tr: np.ndarray, T_velo_imu: np.ndarray) -> np.ndarray:
    """T_w_imu [n, 4, 4] -> cam0 poses relative to frame 0 [n, 4, 4] (spec data-formats.md, KITTI raw step 3).

    T_w_cam0 = T_w_imu · inv(T_cam0_imu) with T_cam0_imu = Tr · T_velo_imu; then P_i = inv(T_w_cam0_0) · T_w_cam0_i.
    """
    T_w_cam0 = T_w_imu @ _inv(Tr @ T_velo_imu)  # [n, 4, 4]
    poses = _inv(T_w_cam0[0]) @ T_w_cam0
    poses[0] = np.eye(4)  # exactly I, not I up to rounding
    return poses


# --------------------------------------------------------------------------------------------------- drive


class KittiRawDrive:
    """One KITTI raw drive. Calibration, OXTS and timestamps are read and checked on construction; scans and
    images load lazily per frame.

    The scans are the raw velodyne sweeps: NOT motion-compensated (see the module docstring); no de-skewing.
    `drive` is the folder name (`2011_09_26_drive_0013_sync`) or just its number (`0013`, `13`).
    """

    def __init__(self, date_dir: str | Path, drive: str):
        self.date_dir = Path(date_dir)
        if not self.date_dir.is_dir():
            raise DvloInputError(self.date_dir, "date folder not found")
        self.dir = self._find_drive(drive)
        self.name = self.dir.name
        self.scan_paths = self._list(self.dir / "velodyne_points" / "data", "*.bin")
        self.image_paths = self._list(self.dir / "image_02" / "data", "*.png")
        self.oxts_paths = self._list(self.dir / "oxts" / "data", "*.txt")
        self._check_counts()
        self.cam_to_cam = read_cam_to_cam(self.date_dir / CAM_TO_CAM_FILE)
        self.T_cam0unrect_velo = read_rigid(self.date_dir / VELO_TO_CAM_FILE)
        self.T_velo_imu = read_rigid(self.date_dir / IMU_TO_VELO_FILE)
        self.calib: Calib = odometry_calib(self.cam_to_cam, self.T_cam0unrect_velo)
        self.oxts = np.stack([read_oxts_packet(p) for p in self.oxts_paths])  # [n, 30], small text files
        self.times = self._times()  # [n] s relative to frame 0

    def _find_drive(self, drive: str) -> Path:
        path = self.date_dir / drive
        if not path.is_dir() and drive.isdigit():  # "0013" -> 2011_09_26_drive_0013_sync
            alt = self.date_dir / f"{self.date_dir.name}_drive_{int(drive):04d}_sync"
            path = alt if alt.is_dir() else path
        if not path.is_dir():
            raise DvloInputError(path, "drive folder not found")
        return path

    @staticmethod
    def _list(folder: Path, pattern: str) -> list[Path]:
        if not folder.is_dir():
            raise DvloInputError(folder, "folder not found")
        paths = sorted(folder.glob(pattern))
        if not paths:
            raise DvloInputError(folder, f"no {pattern} files")
        return paths

    def _check_counts(self) -> None:
        """The three streams must pair frame by frame (a _sync drive has one file of each per frame)."""
        n = len(self.scan_paths)
        for paths in (self.image_paths, self.oxts_paths):
            folder = paths[0].parent
            if len(paths) != n:
                raise DvloInputError(folder, f"has {len(paths)} frames but velodyne_points/data has {n} scans")
            for scan, other in zip(self.scan_paths, paths):
                if scan.stem != other.stem:
                    raise DvloInputError(other, f"frame names disagree: velodyne_points/data has {scan.name}")

    def _times(self) -> np.ndarray:
        """Frame times from velodyne_points/timestamps.txt (the LiDAR is the sensor the network steps on),
        else from oxts/timestamps.txt; relative to frame 0."""
        for sub in ("velodyne_points", "oxts"):
            path = self.dir / sub / "timestamps.txt"
            if path.exists():
                times = read_timestamps(path)
                if len(times) != len(self):
                    raise DvloInputError(path, f"has {len(times)} timestamps but the drive has {len(self)} frames")
                return times
        raise DvloInputError(self.dir / "velodyne_points" / "timestamps.txt", "timestamps file not found")

    def __len__(self) -> int:
        return len(self.scan_paths)

    @cached_property
    def imu_poses(self) -> np.ndarray:
        """T_w_imu [n, 4, 4], Mercator scale from frame 0."""
        return oxts_imu_poses(self.oxts)

    @cached_property
    def poses(self) -> np.ndarray:
        """cam0 poses [n, 4, 4] in cam0 of frame 0 (poses[0] = I), the odometry poses/XX.txt convention."""
        return self.poses_for(0, len(self))

    def poses_for(self, start: int, stop: int) -> np.ndarray:
        """cam0 poses of frames start..stop-1, relative to frame `start`, with the Mercator scale taken from
        frame `start` (spec: "taken from the first frame" -- the first frame written)."""
        return cam0_poses(oxts_imu_poses(self.oxts[start:stop]), self.calib.Tr, self.T_velo_imu)

    @property
    def T_cam0_imu(self) -> np.ndarray:
        """imu -> rectified cam0, Tr · T_velo_imu."""
        return self.calib.Tr @ self.T_velo_imu

    def scan(self, i: int) -> np.ndarray:
        """[N, 4] float32 raw (not de-skewed) sweep of frame i."""
        return frame_call(i, read_scan, self.scan_paths[i])

    def image(self, i: int) -> np.ndarray:
        """[H, W, 3] uint8 rectified image_02 of frame i."""
        return frame_call(i, read_image, self.image_paths[i])

    def frame(self, i: int) -> Frame:
        return Frame(i, self.scan(i), self.image(i), float(self.times[i]), self.poses[i])

    def __getitem__(self, i: int) -> Frame:
        return self.frame(i)
