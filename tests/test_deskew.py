"""De-skewing (dvlo.deskew): the SE(3) maths against scipy's matrix exponential, a sweep recorded by a moving
sensor put back together, the azimuth-time convention of KITTI's HDL-64E, and agreement with KISS-ICP's own
de-skewing on a real KITTI raw scan."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import RAW_DATE, RAW_DRIVE
from scipy.linalg import expm

from dvlo.deskew import ConstantVelocity, azimuth_times, deskew, field_times, se3_exp, se3_log, transform_by_twists
from dvlo.pipeline import sweep_times


def _twist_matrix(xi: np.ndarray) -> np.ndarray:
    rho, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = rho
    return M


@pytest.mark.parametrize("scale", [1e-10, 1e-3, 0.5])  # rotations under π: the log is unique
def test_exp_and_log_match_the_matrix_exponential(scale):
    rng = np.random.default_rng(1)
    for _ in range(5):
        xi = rng.normal(size=6) * scale
        T = expm(_twist_matrix(xi))
        np.testing.assert_allclose(se3_exp(xi), T, atol=1e-12)
        np.testing.assert_allclose(se3_log(T), xi, atol=1e-9 * max(1.0, scale))
        p = rng.normal(size=(1, 3))
        np.testing.assert_allclose(transform_by_twists(p, xi[None])[0], T[:3, :3] @ p[0] + T[:3, 3], atol=1e-12)


def test_a_moving_sweep_is_put_back_together():
    """A sensor moving at 12 m/s and turning at 20°/s records world points at their own times; de-skewing with
    that velocity returns them to the reference frame (the sweep's middle)."""
    rng = np.random.default_rng(0)
    world = rng.uniform(-40, 40, size=(5000, 3))  # points in the reference-time sensor frame
    xi = np.array([12.0, 0.3, 0.0, 0.0, 0.0, np.radians(20)])  # (ρ, ω) per second
    t = azimuth_times(world, 0.1)  # when the beam passed each point (close enough for the check)
    # The sensor at time t sits at exp(t ξ) in the reference frame: the point it records is exp(t ξ)⁻¹ · p.
    recorded = transform_by_twists(world, -t[:, None] * xi[None])
    assert np.abs(recorded - world).max() > 0.5  # the skew is visible
    scan = np.c_[recorded, np.arange(len(world))].astype(np.float32)  # a fourth column rides along
    out = deskew(scan, t, xi)
    np.testing.assert_allclose(out[:, :3], world, atol=1e-4)
    np.testing.assert_array_equal(out[:, 3], scan[:, 3])
    # A driver's missing returns (zeros) are no points: they stay at the origin, where the dropout rule counts them.
    scan[::2, :3] = 0
    out = deskew(scan, t, xi)
    np.testing.assert_array_equal(out[::2, :3], 0)
    np.testing.assert_allclose(out[1::2, :3], world[1::2], atol=1e-4)


def test_azimuth_times_of_a_clockwise_sweep_from_the_back():
    pts = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0], [-10.0, 1e-9, 0], [-10.0, -1e-9, 0]])
    np.testing.assert_allclose(azimuth_times(pts, 0.1), [0.0, -0.025, 0.025, -0.05, 0.05], atol=1e-9)
    np.testing.assert_allclose(field_times(np.array([0.0, 0.04, 0.1])), [-0.05, -0.01, 0.05])


def test_constant_velocity_model():
    cv = ConstantVelocity()
    scan = np.ones((3, 4), np.float32)
    assert cv(scan, np.zeros(3)) is scan  # nothing known yet: as recorded
    T = se3_exp(np.array([1.2, 0, 0, 0, 0, 0.05]))
    cv.update(np.eye(4), 0.0)
    assert cv.twist is None
    cv.update(T, 0.1)
    np.testing.assert_allclose(cv.twist, se3_log(T) / 0.1)


def test_sweep_times_prefer_the_time_field():
    class Seq:
        times = np.array([0.0, 0.1, 0.2])

        def point_times(self, i):
            return np.array([0.0, 0.1])

    scan = np.array([[10.0, 0, 0, 0], [0, 10.0, 0, 0]], np.float32)
    np.testing.assert_allclose(sweep_times(Seq(), 0, scan), [-0.05, 0.05])
    Seq.point_times = lambda self, i: None
    np.testing.assert_allclose(sweep_times(Seq(), 0, scan), [0.0, -0.025])


def test_agrees_with_kiss_icp_on_a_real_kitti_scan(real_data):
    """KISS-ICP de-skews KITTI raw scans with times 0.5·(1 − atan2(y, x)/π) over the sweep, to its end. Ours goes to
    the middle: moved on by the remaining half sweep, it must be KISS-ICP's, point for point."""
    from kiss_icp.pybind import kiss_icp_pybind

    from dvlo.data.kitti_raw import KittiRawDrive

    raw = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    Tr = raw.calib.Tr
    delta = np.linalg.inv(Tr) @ np.linalg.inv(raw.poses[0]) @ raw.poses[1] @ Tr  # OXTS motion, LiDAR frame
    u, _, vt = np.linalg.svd(delta[:3, :3])
    delta[:3, :3] = u @ vt  # exactly orthonormal: Sophus refuses KITTI's Tr rounding (1e-9)
    scan = raw.scan(1)
    xyz = scan[:, :3].astype(np.float64)
    s = 0.5 * (1 - np.arctan2(xyz[:, 1], xyz[:, 0]) / np.pi)  # KISS-ICP's KITTI raw timestamps
    pre = kiss_icp_pybind._Preprocessor(1000.0, 0.0, True, 1)
    theirs = np.asarray(pre._preprocess(kiss_icp_pybind._Vector3dVector(xyz), s, delta))
    period = 0.1
    ours = deskew(scan, azimuth_times(xyz, period), se3_log(delta) / period)[:, :3].astype(np.float64)
    to_end = se3_exp(-0.5 * se3_log(delta))  # the middle-of-sweep frame, seen from the end-of-sweep frame
    moved = ours @ to_end[:3, :3].T + to_end[:3, 3]
    assert np.abs(theirs - xyz).max() > 0.3  # KISS-ICP moved the points by a visible amount
    np.testing.assert_allclose(moved, theirs, atol=1e-4)
