"""Batched, differentiable SE(3) and quaternion maths in torch.

Conventions (spec architecture.md): quaternions are (w, x, y, z) with the Hamilton product; a pose (q, t) maps a
point p to q p q^-1 + t, the same map as the 4x4 matrix [R(q) t; 0 1]. Every function broadcasts over leading
dimensions, so `[..., 4]` may be `[B, 4]`, `[B, N, 4]` or just `[4]`.

The numpy twins in `dvlo.geometry.numpy_se3` call these functions on float64 tensors, so both sides share one
implementation.
"""

from __future__ import annotations

import torch
from torch import Tensor


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b of [..., 4] quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate (w, -x, -y, -z); the inverse of a unit quaternion."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_inv(q: Tensor) -> Tensor:
    """Inverse of any non-zero quaternion."""
    return quat_conj(q) / (q * q).sum(-1, keepdim=True)


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    # clamp, not add: keeps unit quaternions exactly unit and avoids a 0/0 on an all-zero head output.
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_rotate(q: Tensor, p: Tensor) -> Tensor:
    """Rotate [..., 3] points by unit [..., 4] quaternions: q [0, p] q^-1 without forming the product twice.

    Uses p' = p + w·t + v × t with t = 2 v × p, which is the sandwich product expanded for |q| = 1.
    """
    w, v = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(v.expand_as(p), p, dim=-1)
    return p + w * t + torch.cross(v.expand_as(t), t, dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """[..., 4] quaternion (normalised here) -> [..., 3, 3] rotation matrix."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: Tensor) -> Tensor:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion with w >= 0.

    Robust everywhere (Shepperd's method): each of the four components can be recovered from a square root of a
    combination of the diagonal; we compute all four candidates and keep, per matrix, the one whose square root
    is largest, so we never divide by a number near zero (rotations near 180° included).
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4·c² for c = w, x, y, z.
    four_sq = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), dim=-1
    )
    # Row k holds 4·c_k·(w, x, y, z); dividing by 4·c_k = 2·sqrt(four_sq[k]) gives the quaternion.
    candidates = torch.stack(
        (
            torch.stack((four_sq[..., 0], m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, four_sq[..., 1], m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, four_sq[..., 2], m12 + m21), dim=-1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, four_sq[..., 3]), dim=-1),
        ),
        dim=-2,
    )  # [..., 4, 4]
    best = four_sq.argmax(dim=-1, keepdim=True)  # [..., 1]
    denom = 2.0 * four_sq.gather(-1, best).clamp_min(1e-12).sqrt()  # [..., 1]
    q = candidates.gather(-2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2) / denom
    q = quat_normalize(q)
    return torch.where(q[..., :1] < 0, -q, q)


def se3_from_qt(q: Tensor, t: Tensor) -> Tensor:
    """(q [..., 4], t [..., 3]) -> [..., 4, 4] homogeneous matrix."""
    T = torch.zeros(*q.shape[:-1], 4, 4, dtype=q.dtype, device=q.device)
    T[..., :3, :3] = quat_to_matrix(q)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def qt_from_se3(T: Tensor) -> tuple[Tensor, Tensor]:
    """[..., 4, 4] -> (q [..., 4] with w >= 0, t [..., 3])."""
    return matrix_to_quat(T[..., :3, :3]), T[..., :3, 3]


def se3_inverse(T: Tensor) -> Tensor:
    """Exact rigid inverse [R^T, -R^T t]: cheaper and better conditioned than a general matrix inverse."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def rows_times(x: Tensor, M: Tensor) -> Tensor:
    """x @ Mᵀ for rows x `[..., N, k]` and a small matrix M `[..., m, k]`, as (M @ xᵀ)ᵀ made contiguous.

    The same numbers, each entry the same k-term dot product (with MKL: the direct alignment's poses were
    bit-identical over 50 simulated frames when it still worked on rows), and faster on CPU for k = 3, where the
    row form's product with 3 columns does not vectorise.
    Contiguous, because the elementwise ops after it keep a transposed layout, and row-wise work on that was slower
    than the copy.
    """
    return (M @ x.mT).mT.contiguous()


def transform_points(T: Tensor, p: Tensor) -> Tensor:
    """Apply [..., 4, 4] poses to [..., N, 3] points."""
    return rows_times(p, T[..., :3, :3]) + T[..., None, :3, 3]


def compose_qt(q1: Tensor, t1: Tensor, q2: Tensor, t2: Tensor) -> tuple[Tensor, Tensor]:
    """(q1, t1) ∘ (q2, t2): first apply pose 2, then pose 1; the same as the matrix product T1 · T2."""
    return quat_mul(q1, q2), quat_rotate(q1, t2) + t1


def invert_qt(q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of the unit-quaternion pose (q, t)."""
    qi = quat_conj(q)
    return qi, -quat_rotate(qi, t)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """[..., 3] rotation vector -> [..., 3, 3] (Rodrigues), exact at zero angle."""
    half = 0.5 * axis_angle.norm(dim=-1, keepdim=True)
    # sin(x)/x via sinc keeps the gradient finite at the identity.
    q = torch.cat((half.cos(), 0.5 * torch.sinc(half / torch.pi) * axis_angle), dim=-1)
    return quat_to_matrix(q)


def rotation_angle(R: Tensor) -> Tensor:
    """Angle in radians of [..., 3, 3] rotations, acos of the clamped trace as the KITTI devkit computes it."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return torch.acos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))
