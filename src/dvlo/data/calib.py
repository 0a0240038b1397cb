"""The KITTI odometry calib.txt: P0..P3 (3x4 rectified projections) and Tr (velodyne -> cam0)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.fileio import write_text_atomic

REQUIRED_KEYS = ("P0", "P1", "P2", "P3", "Tr")


@dataclass(frozen=True)
class Calib:
    """Calibration of one sequence. `P[k]` is the 3x4 projection of camera k; `Tr` is the 4x4 velodyne -> cam0."""

    P0: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    P3: np.ndarray
    Tr: np.ndarray

    @property
    def Tr_inv(self) -> np.ndarray:
        # A general inverse, not [R^T, -R^T t]: KITTI's Tr is printed to ~7 digits and is not exactly rigid
        # (errors ~1e-7), and the frame conversions must round-trip exactly.
        return np.linalg.inv(self.Tr)

    def cam_to_lidar(self, T_cam: np.ndarray) -> np.ndarray:
        """Camera-frame motion(s) [..., 4, 4] -> LiDAR frame: Tr^-1 · T_cam · Tr (spec evaluation.md, Frames)."""
        return self.Tr_inv @ T_cam @ self.Tr

    def lidar_to_cam(self, T_lidar: np.ndarray) -> np.ndarray:
        """LiDAR-frame motion(s) [..., 4, 4] -> camera frame: Tr · T_lidar · Tr^-1."""
        return self.Tr @ T_lidar @ self.Tr_inv


def read_calib(path: str | Path) -> Calib:
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DvloInputError(path, f"cannot read calibration ({e.__class__.__name__})") from None
    values: dict[str, np.ndarray] = {}
    for k, line in enumerate(text.splitlines(), start=1):
        if ":" not in line:
            continue
        key, rest = line.split(":", 1)
        key = key.strip()
        if key not in REQUIRED_KEYS:
            continue  # KITTI raw-derived files may carry extra keys (e.g. Tr_imu_velo)
        try:
            nums = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DvloInputError(path, f"line {k}: {key} holds a value that is not a number") from None
        if nums.size != 12:
            raise DvloInputError(path, f"line {k}: {key} needs 12 numbers, found {nums.size}")
        if not np.isfinite(nums).all():
            raise DvloInputError(path, f"line {k}: {key} holds NaN or inf")
        values[key] = nums.reshape(3, 4)
    missing = [k for k in REQUIRED_KEYS if k not in values]
    if missing:
        raise DvloInputError(path, f"calibration is missing {', '.join(missing)}")
    Tr = np.eye(4)
    Tr[:3, :] = values["Tr"]
    return Calib(values["P0"], values["P1"], values["P2"], values["P3"], Tr)


def format_calib(calib: Calib) -> str:
    rows = [(k, getattr(calib, k)) for k in ("P0", "P1", "P2", "P3")] + [("Tr", calib.Tr[:3, :])]
    return "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).reshape(-1)) + "\n" for k, m in rows)


def write_calib(path: str | Path, calib: Calib) -> None:
    write_text_atomic(path, format_calib(calib))
