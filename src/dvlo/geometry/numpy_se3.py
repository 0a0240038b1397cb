"""numpy twins of `dvlo.geometry.se3` for the data side (file I/O, metrics, the simulator), in float64.

They run the torch implementation on float64 tensors, so there is one implementation to test and trust.
"""

from __future__ import annotations

import numpy as np
import torch

from dvlo.geometry import se3 as _t


def _np(fn):
    def wrapped(*arrays):
        out = fn(*(torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in arrays))
        if isinstance(out, tuple):
            return tuple(o.numpy() for o in out)
        return out.numpy()

    wrapped.__name__ = fn.__name__
    wrapped.__doc__ = f"numpy float64 twin of dvlo.geometry.se3.{fn.__name__}."
    return wrapped


quat_mul = _np(_t.quat_mul)
quat_conj = _np(_t.quat_conj)
quat_rotate = _np(_t.quat_rotate)
quat_to_matrix = _np(_t.quat_to_matrix)
matrix_to_quat = _np(_t.matrix_to_quat)
se3_from_qt = _np(_t.se3_from_qt)
qt_from_se3 = _np(_t.qt_from_se3)
se3_inverse = _np(_t.se3_inverse)
transform_points = _np(_t.transform_points)
rotation_angle = _np(_t.rotation_angle)


def rotation_defects(R: np.ndarray, tol: float = 1e-2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which of the matrices `R` `[n, 3, 3]` are not (nearly) rotations: (indices, determinants, ‖RᵀR − I‖max).
    The default tolerance passes matrices printed to 6-7 digits, as KITTI's (off a rotation by ~1e-6), and refuses
    singular, mirrored, scaled or sheared ones."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    det = np.linalg.det(R)  # [n]
    skew = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))  # [n]
    return np.flatnonzero(~((np.abs(det - 1.0) < tol) & (skew < tol))), det, skew


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def se3(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """4x4 homogeneous matrix from an optional rotation and translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T
