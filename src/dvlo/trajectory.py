"""Trajectory files: KITTI (12 numbers a line, 3x4 row-major) and TUM ("t x y z qx qy qz qw").

Both are what evo and the KITTI devkit read. Poses are `[n, 4, 4]` float64 arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.fileio import read_lines, write_text_atomic
from dvlo.geometry import numpy_se3 as se3


def _number_rows(path: Path, what: str, count: int, layout: str = "", comments: bool = False) -> list[list[float]]:
    """Every non-blank line (and, with `comments`, not starting with #) of a text file as `count` numbers;
    DvloInputError naming the line otherwise."""
    rows = []
    for k, line in enumerate(read_lines(path, what), start=1):
        if not line.strip() or (comments and line.startswith("#")):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise DvloInputError(path, f"line {k}: not a number") from None
        if len(values) != count:
            raise DvloInputError(path, f"line {k}: expected {count} numbers{layout}, found {len(values)}")
        rows.append(values)
    if not rows:
        raise DvloInputError(path, "no poses in file")
    return rows


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI poses file; each line must hold 12 finite numbers."""
    path = Path(path)
    rows = _number_rows(path, "poses file", 12)
    arr = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr).all(axis=1))[0, 0]) + 1
        raise DvloInputError(path, f"pose {bad}: NaN or inf")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = arr.reshape(-1, 3, 4)
    return poses


def check_rotations(poses: np.ndarray, path: str | Path | None, what: str = "pose") -> None:
    """Refuse a pose whose 3x3 part is not (nearly) a rotation: every metric and every training target inverts or
    composes the poses, so a singular, mirrored or scaled matrix means a broken file, not a large motion."""
    bad, det, skew = se3.rotation_defects(np.asarray(poses)[:, :3, :3])
    if len(bad):
        i = int(bad[0])
        raise DvloInputError(path, f"{what} {i + 1}: the 3x3 part is not a rotation (determinant {det[i]:.6g}, "
                                   f"|RᵀR − I| {skew[i]:.3g})")


def format_kitti_poses(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in T[:3, :].reshape(-1)) + "\n" for T in np.asarray(poses))


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    write_text_atomic(path, format_kitti_poses(poses))


def write_tum_poses(path: str | Path, poses: np.ndarray, times: np.ndarray | None = None) -> None:
    """TUM format; without timestamps the frame index is used (10 Hz KITTI would be index / 10)."""
    poses = np.asarray(poses, dtype=np.float64)
    times = np.arange(len(poses), dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
    q = se3.matrix_to_quat(poses[:, :3, :3])  # (w, x, y, z)
    lines = [
        f"{t:.9f} {T[0, 3]:.12e} {T[1, 3]:.12e} {T[2, 3]:.12e} {qq[1]:.12e} {qq[2]:.12e} {qq[3]:.12e} {qq[0]:.12e}\n"
        for t, T, qq in zip(times, poses, q)
    ]
    write_text_atomic(path, "".join(lines))


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file -> (times [n], poses [n, 4, 4]). Lines starting with # are comments."""
    path = Path(path)
    rows = _number_rows(path, "TUM file", 8, " (t x y z qx qy qz qw)", comments=True)
    arr = np.asarray(rows, dtype=np.float64)
    quat = arr[:, [7, 4, 5, 6]]  # -> (w, x, y, z)
    return arr[:, 0], se3.se3_from_qt(quat, arr[:, 1:4])
