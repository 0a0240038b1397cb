"""Property tests for the SE(3) / quaternion maths and the projections (spec architecture.md §1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dvlo.geometry import (
    CylindricalGrid,
    compose_qt,
    cylindrical_index,
    cylindrical_pixels,
    cylindrical_pixels_planar,
    fusion_mask,
    gather_to_grid,
    invert_qt,
    matrix_to_quat,
    project_planar,
    project_to_image,
    quat_conj,
    quat_inv,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    range_image,
    rotation_angle,
    se3_from_qt,
    se3_inverse,
    transform_points,
)
from dvlo.geometry import numpy_se3 as nse3

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
vecs = arrays(np.float64, (3,), elements=finite)
T = torch.as_tensor


def unit(q):
    return quat_normalize(T(q))


@given(quats, quats, quats)
def test_hamilton_product_is_associative_and_norm_multiplicative(a, b, c):
    a, b, c = T(a), T(b), T(c)
    torch.testing.assert_close(quat_mul(quat_mul(a, b), c), quat_mul(a, quat_mul(b, c)), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(quat_mul(a, b).norm(), a.norm() * b.norm(), rtol=1e-9, atol=1e-9)


def test_hamilton_convention_i_j_is_k():
    i, j, k = T([0.0, 1, 0, 0]), T([0.0, 0, 1, 0]), T([0.0, 0, 0, 1])
    torch.testing.assert_close(quat_mul(i, j), k)
    torch.testing.assert_close(quat_mul(j, i), -k)


@given(quats, vecs)
def test_rotate_matches_matrix_and_sandwich(q, p):
    q, p = unit(q), T(p)
    via_matrix = quat_to_matrix(q) @ p
    sandwich = quat_mul(quat_mul(q, torch.cat((p.new_zeros(1), p))), quat_conj(q))[1:]
    torch.testing.assert_close(quat_rotate(q, p), via_matrix, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(quat_rotate(q, p), sandwich, rtol=1e-9, atol=1e-9)


@given(quats)
def test_matrix_quaternion_round_trip(q):
    q = unit(q)
    R = quat_to_matrix(q)
    torch.testing.assert_close(R @ R.T, torch.eye(4 - 1, dtype=R.dtype), atol=1e-12, rtol=0)
    assert torch.det(R) == pytest.approx(1.0, abs=1e-12)
    q2 = matrix_to_quat(R)
    assert q2[0] >= 0
    # q and -q are the same rotation; at w = 0 either sign is canonical.
    assert min((q2 - q).abs().max(), (q2 + q).abs().max()) < 1e-9


@pytest.mark.parametrize("axis", range(3))
def test_matrix_to_quat_is_robust_near_180_degrees(axis):
    # The naive w = sqrt(1 + trace)/2 formula divides by ~0 here; Shepperd's method must not.
    for angle in (math.pi, math.pi - 1e-9, math.pi - 1e-4):
        rv = torch.zeros(3, dtype=torch.float64)
        rv[axis] = angle
        R = torch.as_tensor([nse3.rot_x, nse3.rot_y, nse3.rot_z][axis](angle))
        q = matrix_to_quat(R)
        torch.testing.assert_close(quat_to_matrix(q), R, atol=1e-9, rtol=0)


@given(quats, vecs, quats, vecs, vecs)
def test_compose_and_invert_match_matrices(q1, t1, q2, t2, p):
    q1, q2 = unit(q1), unit(q2)
    t1, t2, p = T(t1), T(t2), T(p)
    M1, M2 = se3_from_qt(q1, t1), se3_from_qt(q2, t2)
    qc, tc = compose_qt(q1, t1, q2, t2)
    torch.testing.assert_close(se3_from_qt(qc, tc), M1 @ M2, atol=1e-9, rtol=1e-9)
    qi, ti = invert_qt(q1, t1)
    torch.testing.assert_close(se3_from_qt(qi, ti), se3_inverse(M1), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(se3_inverse(M1) @ M1, torch.eye(4, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(transform_points(M1, p[None])[0], quat_rotate(q1, p) + t1, atol=1e-9, rtol=1e-9)


def test_batched_broadcasting_and_gradients():
    q = torch.randn(2, 5, 4, dtype=torch.float64, requires_grad=True)
    p = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    out = quat_rotate(quat_normalize(q), p)
    assert out.shape == (2, 5, 3)
    out.square().sum().backward()
    assert torch.isfinite(q.grad).all() and torch.isfinite(p.grad).all()
    assert quat_inv(q.detach()).shape == (2, 5, 4)
    # Points [B, N, 3] with one pose per batch element [B, 4]: the caller adds the N axis.
    qb = quat_normalize(torch.randn(2, 4, dtype=torch.float64))
    pts = torch.randn(2, 7, 3, dtype=torch.float64)
    torch.testing.assert_close(quat_rotate(qb[:, None], pts), pts @ quat_to_matrix(qb).mT)
    assert torch.autograd.gradcheck(lambda x: quat_to_matrix(quat_normalize(x)), (q[0, :2].detach().clone().requires_grad_(),))


@given(arrays(np.float64, (3,), elements=st.floats(-3, 3)))
def test_rotation_angle_and_numpy_twins(rv):
    angle = float(np.linalg.norm(rv))
    if angle < 1e-6 or angle > math.pi - 1e-6:
        return
    R = nse3.rot_z(0.0) @ __import__("scipy.spatial.transform", fromlist=["Rotation"]).Rotation.from_rotvec(rv).as_matrix()
    assert nse3.rotation_angle(R) == pytest.approx(angle, abs=1e-6)
    q = nse3.matrix_to_quat(R)
    assert isinstance(q, np.ndarray) and q.dtype == np.float64
    np.testing.assert_allclose(nse3.quat_to_matrix(q), R, atol=1e-12)
    assert float(rotation_angle(T(R))) == pytest.approx(angle, abs=1e-6)


# --- cylindrical projection (spec §1) ---------------------------------------------------------------------


def test_cylindrical_columns_and_rows():
    grid = CylindricalGrid()
    # Forward (+x) lands near column 900; the azimuth step is 0.2°.
    pts = torch.tensor([[10.0, 0.0, 0.0], [10.0, 0.01, 0.0], [-10.0, -1e-9, 0.0], [0.0, 10.0, 0.0]])
    v, u = cylindrical_pixels(pts, grid)
    assert u.tolist()[:2] == [900, 899]
    assert u[2] in (0, 1799)
    assert u[3] == 450  # +y (left) is a quarter turn before forward
    # Rows: +2° is the top beam (row 0), −24.8° the bottom (row 63); each beam its own row ("fixed").
    elev = torch.deg2rad(torch.linspace(-24.8, 2.0, 64, dtype=torch.float64))
    beams = torch.stack((torch.cos(elev), torch.zeros(64, dtype=torch.float64), torch.sin(elev)), -1) * 20
    beams[:, 2] += 1e-9  # floor() on the exact beam angle is a tie; nudge up into the beam's bin
    v, _ = cylindrical_pixels(beams, grid)
    assert v.tolist() == list(range(63, -1, -1))
    # The public code's literal form shifts every beam one row down and folds the bottom two into row 63.
    v_lit, _ = cylindrical_pixels(beams, CylindricalGrid(row_mode="literal"))
    assert v_lit.tolist() == [63] + list(range(63, 0, -1))


def test_planar_coordinates_match_norm_and_keep_the_wrap():
    from dvlo.geometry import coordinates

    g = torch.Generator().manual_seed(0)
    xyz = torch.randn(2, 1000, 3, generator=g) * 20
    x, y, z, r = coordinates(xyz)
    assert all(c.is_contiguous() and c.shape == (2, 1000) for c in (x, y, z, r))
    assert torch.equal(torch.stack((x, y, z), -1), xyz)
    torch.testing.assert_close(r, xyz.norm(dim=-1), rtol=2e-7, atol=0)
    # Straight behind (atan2 = ±π, or just under π in float32) lands in column 0 or W − 1, never outside.
    behind = torch.tensor([[-10.0, 0.0, 0.0], [-10.0, -1e-7, 0.0], [-10.0, 1e-7, 0.0]])
    _, u = cylindrical_pixels(behind, CylindricalGrid())
    assert set(u.tolist()) <= {0, 1799}
    # the planar form (the direct alignment's) gives the same pixels, the wrap included
    pts = torch.cat((xyz[0], behind))
    planar = cylindrical_pixels_planar(pts.T.contiguous(), CylindricalGrid())
    for a, b in zip(planar, cylindrical_pixels(pts, CylindricalGrid())):
        assert torch.equal(a, b)


def test_nearest_point_wins_deterministically():
    grid = CylindricalGrid(height=4, width=8)
    far = torch.tensor([20.0, 0.0, 0.0])
    near = far / 2
    xyz = torch.stack((far, near, near, far * 0.9))[None]  # two equally near points: the lower index wins
    valid = torch.ones(1, 4, dtype=torch.bool)
    idx = cylindrical_index(xyz, valid, grid)
    assert (idx >= 0).sum() == 1
    assert idx.max() == 1
    # Order of the input must not matter (only which point is nearest).
    perm = torch.tensor([3, 2, 0, 1])
    idx2 = cylindrical_index(xyz[:, perm], valid, grid)
    assert perm[idx2.max()] in (1, 2)
    torch.testing.assert_close(xyz[0, perm][idx2.max()], near)
    # Invalid points never fill a pixel, and the grid gathers zeros there.
    none = cylindrical_index(xyz, torch.zeros_like(valid), grid)
    assert (none == -1).all()
    assert gather_to_grid(xyz, none).abs().sum() == 0


def test_range_image_of_real_scan_fills_like_kitti(real_data):
    from conftest import RAW_DATE, RAW_DRIVE
    from dvlo.data.kitti import read_scan

    scan = read_scan(RAW_DATE / RAW_DRIVE / "velodyne_points" / "data" / "0000000000.bin")
    xyz = torch.from_numpy(scan[:, :3])[None]
    idx = cylindrical_index(xyz, xyz.norm(dim=-1) > 0, CylindricalGrid())
    fill = (idx >= 0).float().mean().item()
    # The brief quotes 73 % for this frame; every filled pixel holds its nearest point.
    assert 0.65 < fill < 0.8, fill
    grid_xyz = gather_to_grid(xyz, idx)  # [1, 3, 64, 1800]
    assert grid_xyz.shape == (1, 3, 64, 1800)
    # Each filled pixel holds its point, each empty one zeros (the planar gather against plain indexing).
    filled = idx[0] >= 0
    torch.testing.assert_close(grid_xyz[0].permute(1, 2, 0)[filled], xyz[0, idx[0][filled]], rtol=0, atol=0)
    assert not grid_xyz[0].permute(1, 2, 0)[~filled].any()
    grid_again, idx_again = range_image(xyz, xyz.norm(dim=-1) > 0, CylindricalGrid())
    assert torch.equal(idx_again, idx) and torch.equal(grid_again, grid_xyz)


def test_camera_projection_and_fusion_mask():
    P2 = torch.tensor([[700.0, 0, 600, 40], [0, 700, 180, 0], [0, 0, 1, 0]], dtype=torch.float64)
    Tr = torch.eye(4, dtype=torch.float64)
    # LiDAR axes -> camera axes (x fwd, y left, z up -> x right, y down, z fwd), as KITTI's Tr roughly does.
    Tr[:3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    pts = torch.tensor([[10.0, 0, 0], [10.0, 2, -0.5], [-10.0, 0, 0], [10.0, -100, 0], [50, 0, 10]], dtype=torch.float64)
    uv, depth, cam = project_to_image(pts, P2, Tr)
    torch.testing.assert_close(uv[0], torch.tensor([604.0, 180.0], dtype=torch.float64))  # (700*0+600*10+40)/10
    torch.testing.assert_close(depth[1], torch.tensor(10.0, dtype=torch.float64))
    torch.testing.assert_close(uv[1], torch.tensor([(600 * 10 - 700 * 2 + 40) / 10, (700 * 0.5 + 1800) / 10], dtype=torch.float64))
    mask = fusion_mask(uv, depth, cam, (376, 1241))
    # in front and inside / in front and inside / behind / outside the image / outside the box (y = -10 < -1)
    assert mask.tolist() == [True, True, False, False, False]
    assert fusion_mask(uv, depth, cam, (376, 1241), box=None).tolist() == [True, True, False, False, True]
    # Batched: per-sample image sizes.
    m2 = fusion_mask(uv[None].expand(2, -1, -1), depth[None].expand(2, -1), cam[None].expand(2, -1, -1), torch.tensor([[376, 1241], [100, 100]]), box=None)
    assert m2[1].tolist() == [False, False, False, False, False]
    # The planar form (the network's inputs) gives the same projection, for a batch of two poses.
    Tr2 = torch.stack((Tr, Tr @ torch.tensor([[1.0, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)))
    uv_p, depth_p, cam_p = project_planar(pts.mT[None].expand(2, 3, 5), P2[None].expand(2, 3, 4), Tr2)
    for b in range(2):
        want = project_to_image(pts, P2, Tr2[b])
        for got, ref in zip((uv_p[b].mT, depth_p[b], cam_p[b].mT), want):
            torch.testing.assert_close(got, ref)
