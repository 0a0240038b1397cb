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

    @classmethod
    def single_camera(cls, K: np.ndarray, T_lidar_to_camera: np.ndarray) -> "Calib":
        """A rig of one rectified colour camera (intrinsics K, 3×3) and a LiDAR (its points to camera coordinates,
        4×4 or 3×4). That camera is both camera 0 (the frame of the poses) and image_2 (what the network reads), so
        P2 = [K | 0], P0, P1 and P3 repeat it (dvlo reads only P2; P1 gives no stereo baseline), and Tr is the
        transform."""
        K, T = np.asarray(K, dtype=np.float64), np.asarray(T_lidar_to_camera, dtype=np.float64)
        if K.shape != (3, 3) or T.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"K must be 3×3 and T_lidar_to_camera 4×4 or 3×4, got {K.shape} and {T.shape}")
        if not (np.isfinite(K).all() and np.isfinite(T).all()):
            raise ValueError("K and T_lidar_to_camera must be finite")
        Tr = np.eye(4)
        Tr[:3] = T[:3]
        P = np.hstack((K, np.zeros((3, 1))))
        return cls(P.copy(), P.copy(), P.copy(), P.copy(), Tr)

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
    calib = Calib(values["P0"], values["P1"], values["P2"], values["P3"], Tr)
    problem = calib_problem(calib)
    if problem is not None:
        raise DvloInputError(path, problem)
    return calib


def calib_problem(calib: Calib) -> str | None:
    """What makes a calibration impossible, or None. Only what dvlo reads is checked: P2 projects the points into
    image_2 (its focal lengths cannot be 0), and Tr moves them into the camera and converts every pose, so its 3x3
    part must be a rotation."""
    fx, fy = calib.P2[0, 0], calib.P2[1, 1]
    if fx == 0 or fy == 0 or calib.P2[2, 2] == 0:
        return f"P2 cannot project (fx {fx:g}, fy {fy:g}, P2[2,2] {calib.P2[2, 2]:g}; all must be non-zero)"
    return rotation_problem("Tr", calib.Tr[:3, :3])


def rotation_problem(name: str, R: np.ndarray) -> str | None:
    """"NAME's 3x3 part is not a rotation (...)" for a matrix that is not one, else None."""
    from dvlo.geometry.numpy_se3 import rotation_defects

    bad, det, skew = rotation_defects(R)
    if not len(bad):
        return None
    return f"{name}'s 3x3 part is not a rotation (determinant {det[0]:.6g}, |RᵀR − I| {skew[0]:.3g})"


def format_calib(calib: Calib) -> str:
    rows = [(k, getattr(calib, k)) for k in ("P0", "P1", "P2", "P3")] + [("Tr", calib.Tr[:3, :])]
    return "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).reshape(-1)) + "\n" for k, m in rows)


def write_calib(path: str | Path, calib: Calib) -> None:
    write_text_atomic(path, format_calib(calib))
