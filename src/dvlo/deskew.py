"""De-skewing: move every point of a sweep to the sweep's reference time under constant velocity (as KISS-ICP does).

A spinning LiDAR measures its points over a whole sweep (0.1 s at 10 Hz) while the vehicle moves: at 12 m/s the
first and last azimuths see the scene from 1.2 m apart. With the velocity of the previous motion estimate, a point
measured at time t (relative to the reference) in the sensor frame of that instant is moved into the reference
frame by the pose the sensor had then:

    p_ref = exp(t · ξ) · p_t,      ξ = log(T_{k-1}⁻¹ T_k) / (t_k − t_{k−1})  (a twist per second, SE(3))

Reference time: the middle of the sweep. For KITTI that is when the scanner faces forward, which is when the
cameras are triggered and what velodyne_points/timestamps.txt records, so the de-skewed scan agrees with the image
and with the OXTS poses. (KISS-ICP 1.3 de-skews to the end of the sweep; the odometry it returns is the same up to
where in the sweep each pose sits.)

Per-point times come from the cloud's own time field, else from the azimuth of a spinning scanner (`azimuth_times`):
a Velodyne HDL-64E (KITTI) turns clockwise seen from above, its sweep starts and ends behind the car (azimuth ±180°)
and reaches the front (azimuth 0, the x axis) half-way, the same relation KISS-ICP's KITTI raw loader assumes.
Pure numpy; SE(3) maths here in closed form (Rodrigues), vectorised over points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def azimuth_times(xyz: np.ndarray, period_s: float) -> np.ndarray:
    """[N] seconds of each point relative to the middle of its sweep, from the azimuth of a clockwise scanner whose
    sweep starts at the back: t = −atan2(y, x) / 2π · period (front 0, left −period/4, right +period/4)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return -np.arctan2(xyz[:, 1], xyz[:, 0]) / (2 * np.pi) * period_s


def field_times(times_s: np.ndarray) -> np.ndarray:
    """Per-point times in seconds from a cloud's time field -> seconds relative to the middle of the sweep."""
    t = np.asarray(times_s, dtype=np.float64)
    return t - 0.5 * (t.min() + t.max()) if t.size else t


def _hat(w: np.ndarray) -> np.ndarray:
    """[..., 3] -> [..., 3, 3] skew-symmetric matrices."""
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1), np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def se3_log(T: np.ndarray) -> np.ndarray:
    """[4, 4] rigid transform -> twist [6] = (ρ, ω): T = exp(ξ^), with t = V(ω) ρ."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(w))
    W = _hat(w)
    if theta < 1e-8:
        V_inv = np.eye(3) - 0.5 * W + W @ W / 12.0
    else:
        V_inv = np.eye(3) - 0.5 * W + (1 - theta * np.sin(theta) / (2 * (1 - np.cos(theta)))) / theta**2 * W @ W
    return np.concatenate([V_inv @ T[:3, 3], w])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist [6] = (ρ, ω) -> [4, 4]."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(xi[3:]).as_matrix()
    out[:3, 3] = transform_by_twists(np.zeros((1, 3)), xi[None])[0]  # exp(ξ) · 0 = V ρ
    return out


def transform_by_twists(p: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """exp(ξ_i^) · p_i for [N, 3] points and [N, 6] twists (ρ, ω), without forming matrices: Rodrigues for the
    rotation, and t = ρ + (1 − cos θ)/θ² ω×ρ + (θ − sin θ)/θ³ ω×(ω×ρ)."""
    rho, w = xi[:, :3], xi[:, 3:]
    theta = np.linalg.norm(w, axis=1, keepdims=True)  # [N, 1]
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    s, c = np.sin(th), np.cos(th)
    a = np.where(small, 1.0, s / th)  # sin θ / θ
    b = np.where(small, 0.5, (1 - c) / th**2)  # (1 − cos θ) / θ²
    cc = np.where(small, 1.0 / 6.0, (th - s) / th**3)  # (θ − sin θ) / θ³
    wxp = np.cross(w, p)
    rotated = p + a * wxp + b * np.cross(w, wxp)  # R p = p + sinθ/θ ω×p + (1−cosθ)/θ² ω×(ω×p)
    wxr = np.cross(w, rho)
    return rotated + rho + b * wxr + cc * np.cross(w, wxr)


def deskew(scan: np.ndarray, times_s: np.ndarray, twist_per_s: np.ndarray) -> np.ndarray:
    """Move each point of `scan` ([N, 3+] float, extra columns kept) measured `times_s` ([N] s) after the reference
    time into the reference frame: p_ref = exp(t · ξ) · p. `twist_per_s` [6] is (ρ, ω) per second. Points at the
    origin stay there: they are missing returns (`dvlo.data.dropouts`), not measurements."""
    scan = np.asarray(scan)
    out = np.array(scan, dtype=np.float32, copy=True)
    hit = np.any(scan[:, :3] != 0, axis=1)  # [N]
    # Boolean indexing copies the scan (4-5 ms a KITTI scan): only where some return is missing.
    sel = slice(None) if hit.all() else hit
    xi = np.asarray(times_s, dtype=np.float64)[sel, None] * np.asarray(twist_per_s, dtype=np.float64)[None]  # [M, 6]
    out[sel, :3] = transform_by_twists(scan[sel, :3].astype(np.float64), xi)
    return out


class ConstantVelocity:
    """The motion model of the de-skewing: the twist per second of the last motion estimate.

    `update(pose, time)` after each frame's odometry step (pose: 4x4 LiDAR pose in frame 0); `twist` is None until
    two frames have been seen, and the first two sweeps stay as recorded (KISS-ICP starts the same way)."""

    def __init__(self):
        self._last: tuple[np.ndarray, float] | None = None
        self.twist: np.ndarray | None = None

    def update(self, pose: np.ndarray, time_s: float) -> None:
        if self._last is not None:
            prev, t_prev = self._last
            dt = time_s - t_prev
            if dt > 0:
                self.twist = se3_log(np.linalg.inv(prev) @ pose) / dt
        self._last = (np.asarray(pose, dtype=np.float64), float(time_s))

    def __call__(self, scan: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        return scan if self.twist is None else deskew(scan, times_s, self.twist)
