"""Trajectory metrics beside the KITTI segment metric (spec/evaluation.md "Other metrics to report beside it").

- ATE: RMSE of the position error, with and without SE(3) alignment (Umeyama 1991, rotation + translation, no
  scale), in m.
- RPE: per-frame (frame i -> i+1) relative translation error in m and rotation error in degrees, mean and median.
- RPE per axis: the same per-frame error split into camera-0 axes (x right, y down, z forward), mean and standard
  deviation of each. A mean far from zero is a bias (a speed scale, a steady roll) that drifts the trajectory
  however small the noise; the magnitudes above cannot tell a bias from noise.

float64 numpy; no matplotlib.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvlo.metrics.kitti import rotation_error


def umeyama_se3(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rigid T [4, 4] (no scale) minimising sum_i |dst_i - (R src_i + t)|^2 for points [n, 3] (Umeyama 1991)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)  # [3]
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)  # [3, 3]
    U, _, Vt = np.linalg.svd(cov)
    # The sign correction keeps R a rotation (det +1) when the best orthogonal fit would be a reflection.
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt  # [3, 3]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_d - R @ mu_s
    return T


def position_errors(gt: np.ndarray, est: np.ndarray, align: bool) -> np.ndarray:
    """|t(G_i) - t(A E_i)| per frame, in m, with A the Umeyama SE(3) alignment of est onto gt or I.  # [n]"""
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]  # [n, 3]
    if align:
        A = umeyama_se3(p_est, p_gt)
        p_est = p_est @ A[:3, :3].T + A[:3, 3]  # [n, 3]
    return np.linalg.norm(p_gt - p_est, axis=1)


def ate_rmse(gt: np.ndarray, est: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error: RMSE of the position error in m, after SE(3) alignment (default) or none."""
    e = position_errors(np.asarray(gt, np.float64), np.asarray(est, np.float64), align)
    return float(np.sqrt(np.mean(e**2)))


def frame_errors(gt: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Per-frame relative pose errors Err_i = (G_i^-1 G_{i+1})^-1 (E_i^-1 E_{i+1}), [n-1, 4, 4].

    General 4x4 inverses, for the reason given in `dvlo.metrics.kitti.kitti_segment_errors`.
    """
    return np.linalg.inv(relative_motions(gt)) @ relative_motions(est)  # [n-1, 4, 4]


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """The motion between consecutive poses, P_i^-1 P_{i+1}: [n, 4, 4] -> [n-1, 4, 4] (float64)."""
    poses = np.asarray(poses, np.float64)
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def rpe_errors(gt: np.ndarray, est: np.ndarray, err: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame relative pose errors: translation |t| in m and rotation angle in degrees, each [n-1].

    `err`: the `frame_errors(gt, est)` if already computed.
    """
    err = frame_errors(gt, est) if err is None else err  # [n-1, 4, 4]
    return np.linalg.norm(err[:, :3, 3], axis=1), np.degrees(rotation_error(err[:, :3, :3]))


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis·angle, radians) of each [..., 3, 3] rotation; exact below 180°."""
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.linalg.norm(w, axis=-1)  # sin(angle)
    angle = np.arctan2(s, (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) / 2.0)
    # angle / sin(angle) -> 1 at the identity, where w itself is the (vanishing) rotation vector.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 1.0)
    return w * scale[..., None]


def rpe_axes(gt: np.ndarray, est: np.ndarray, err: np.ndarray | None = None) -> dict[str, list[float | None]]:
    """Per-frame relative errors per camera-0 axis (x, y, z): translation in m and rotation-vector components in
    degrees (about x: pitch, y: yaw, z: roll), each as mean and standard deviation over the frame pairs.

    Also the gain per axis, `t_gain` and `r_gain`: the least-squares slope of the estimated relative motion's
    component on the true one. 1 follows the motion; below 1 the estimates shrink towards their mean (a network
    that turns 0.67° where the car turns 1° has a yaw gain of 0.67). None where the true component barely varies
    (standard deviation under 1 cm or 0.05° per frame, e.g. the near-constant speed of a simulated drive): there
    the slope would fit noise.
    `err`: the `frame_errors(gt, est)` if already computed.
    """
    rel_gt, rel_est = relative_motions(gt), relative_motions(est)  # [n-1, 4, 4] each
    err = np.linalg.inv(rel_gt) @ rel_est if err is None else err  # [n-1, 4, 4], as `frame_errors`
    t = err[:, :3, 3]  # [n-1, 3]
    r = np.degrees(rotation_vectors(err[:, :3, :3]))  # [n-1, 3]
    r_gt, r_est = (np.degrees(rotation_vectors(m[:, :3, :3])) for m in (rel_gt, rel_est))  # [n-1, 3] each
    return {
        "t_mean": t.mean(0).tolist(),
        "t_std": t.std(0).tolist(),
        "r_mean_deg": r.mean(0).tolist(),
        "r_std_deg": r.std(0).tolist(),
        "t_gain": _gains(rel_gt[:, :3, 3], rel_est[:, :3, 3], 0.01),
        "r_gain": _gains(r_gt, r_est, 0.05),
    }


def _gains(true: np.ndarray, est: np.ndarray, min_std: float) -> list[float | None]:
    """Slope of `est` on `true` per column `[n, 3]`, None where the true column's std is below `min_std`."""
    dt, de = true - true.mean(0), est - est.mean(0)
    var = (dt**2).mean(0)  # [3]
    return [float((dt[:, i] * de[:, i]).mean() / var[i]) if var[i] >= min_std**2 else None for i in range(3)]


@dataclass(frozen=True)
class RpeStats:
    trans_mean: float  # mean per-frame translation error, m
    trans_median: float  # median per-frame translation error, m
    rot_mean: float  # mean per-frame rotation error, degrees
    rot_median: float  # median per-frame rotation error, degrees


def rpe_stats(gt: np.ndarray, est: np.ndarray) -> RpeStats:
    """Mean and median of the per-frame RPE; needs at least two poses."""
    if len(gt) < 2:
        raise ValueError("RPE needs at least two poses")
    t, r = rpe_errors(gt, est)
    return RpeStats(float(np.mean(t)), float(np.median(t)), float(np.mean(r)), float(np.median(r)))
